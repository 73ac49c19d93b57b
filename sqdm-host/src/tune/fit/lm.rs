//! The least-squares problem and its Levenberg–Marquardt solver.

#![allow(clippy::neg_cmp_op_on_partial_ord, clippy::needless_range_loop)]

use super::*;

// ---------------------------------------------------------------------------
// The least-squares problem.

pub(super) struct Problem<'a> {
    pub(super) vb: &'a [f64],
    pub(super) df: &'a [f64],
    pub(super) lag: f64,
    pub(super) layout: Layout,
    pub(super) range: (f64, f64),
}

impl Problem<'_> {
    /// Residual sum of squares at `free` (model through the lag).
    pub(super) fn rss(&self, free: &[f64]) -> f64 {
        let m = self.layout.spectrum(free);
        let mut pred: Vec<f64> = self.vb.iter().map(|&v| m.value(v)).collect();
        apply_lag(&mut pred, self.lag);
        pred.iter().zip(self.df).map(|(p, y)| (y - p).powi(2)).sum()
    }

    /// Residuals and the Jacobian of the model (row-major N×P).
    pub(super) fn residuals_and_jacobian(&self, free: &[f64]) -> (Vec<f64>, Vec<f64>) {
        let m = self.layout.spectrum(free);
        let np = self.layout.len();
        let n = self.vb.len();
        let mut pred = Vec::with_capacity(n);
        let mut jac = vec![0.0; n * np];
        let mut g = [0.0; 12];
        for (i, &v) in self.vb.iter().enumerate() {
            pred.push(m.value_and_gradient(v, &mut g));
            for (j, col) in self.layout.columns.iter().enumerate() {
                jac[i * np + j] = col.iter().zip(&g).map(|(c, gi)| c * gi).sum();
            }
        }
        if self.lag > 0.0 {
            let r = self.lag;
            apply_lag(&mut pred, r);
            for i in 1..n {
                for j in 0..np {
                    jac[i * np + j] = r * jac[(i - 1) * np + j] + (1.0 - r) * jac[i * np + j];
                }
            }
        }
        let res = pred.iter().zip(self.df).map(|(p, y)| y - p).collect();
        (res, jac)
    }
}

pub(super) struct LmResult {
    pub(super) free: Vec<f64>,
    pub(super) rss: f64,
    pub(super) iterations: usize,
    pub(super) converged: bool,
}

pub(super) fn normal_equations(res: &[f64], jac: &[f64], np: usize) -> (Vec<f64>, Vec<f64>) {
    let mut a = vec![0.0; np * np];
    let mut g = vec![0.0; np];
    for (row, r) in jac.chunks_exact(np).zip(res) {
        for j in 0..np {
            g[j] += row[j] * r;
            for k in 0..=j {
                a[j * np + k] += row[j] * row[k];
            }
        }
    }
    for j in 0..np {
        for k in 0..j {
            a[k * np + j] = a[j * np + k];
        }
    }
    (a, g)
}

pub(super) fn levenberg_marquardt(
    pr: &Problem,
    start: Vec<f64>,
    max_iterations: usize,
) -> LmResult {
    let np = pr.layout.len();
    let mut p = start;
    let (mut res, mut jac) = pr.residuals_and_jacobian(&p);
    let mut rss: f64 = res.iter().map(|r| r * r).sum();
    let mut mu = -1.0;
    let mut nu = 2.0;
    let mut converged = false;
    let mut iterations = 0;
    while iterations < max_iterations {
        iterations += 1;
        if rss <= 1e-300 {
            converged = true;
            break;
        }
        let (a, g) = normal_equations(&res, &jac, np);
        let diag: Vec<f64> = (0..np).map(|j| a[j * np + j].max(1e-300)).collect();
        if mu < 0.0 {
            mu = 1e-3;
        }
        // Gradient test, scaled: cosine between residual and each column.
        let gmax = (0..np)
            .map(|j| g[j].abs() / (diag[j] * rss).sqrt())
            .fold(0.0, f64::max);
        if gmax < 1e-10 {
            converged = true;
            break;
        }
        let mut accepted = false;
        while mu < 1e20 {
            let mut m = a.clone();
            for j in 0..np {
                m[j * np + j] += mu * diag[j];
            }
            let Some(l) = cholesky(&m, np) else {
                mu *= nu;
                nu *= 2.0;
                continue;
            };
            let delta = cholesky_solve(&l, np, &g);
            let trial: Vec<f64> = p.iter().zip(&delta).map(|(x, d)| x + d).collect();
            if !pr.layout.feasible(&trial, pr.range) {
                mu *= nu;
                nu *= 2.0;
                continue;
            }
            let rss_new = pr.rss(&trial);
            let predicted: f64 = (0..np)
                .map(|j| delta[j] * (mu * diag[j] * delta[j] + g[j]))
                .sum();
            let rho = if predicted > 0.0 {
                (rss - rss_new) / predicted
            } else {
                -1.0
            };
            if rss_new.is_finite() && rho > 0.0 {
                let decrease = rss - rss_new;
                // Step small against the parameters' uncertainty scale:
                // δ_j²·A_jj is the χ² change along j.
                let step_small = (0..np).all(|j| delta[j] * delta[j] * diag[j] <= 1e-16 * rss);
                p = trial;
                (res, jac) = pr.residuals_and_jacobian(&p);
                rss = res.iter().map(|r| r * r).sum();
                mu *= f64::max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0).powi(3));
                nu = 2.0;
                accepted = true;
                if decrease <= 1e-14 * rss || step_small {
                    converged = true;
                }
                break;
            }
            mu *= nu;
            nu *= 2.0;
        }
        if !accepted {
            // No feasible descent direction left: a (possibly constrained)
            // minimum.
            converged = true;
        }
        if converged {
            break;
        }
    }
    LmResult {
        free: p,
        rss,
        iterations,
        converged,
    }
}
