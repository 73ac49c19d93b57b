//! The advisor: what the parameters a lock chose will do, before the scan
//! relies on them. It runs sqdm-core's own loop (the pushed
//! [`ControllerParams`] and model, [`TwoDof`]) on the plant model built
//! from what the lock measured: the fitted spectrum, the measured ω_PLL
//! and the measured noise per sample. (The plant has no dead time: the
//! measured delay is reported beside, not modelled.)
//!
//! * **Step response**: the noise-free loop settled on the dip, then the
//!   dip moves by 1 mV; the bias's response, its 10–90 % rise time and the
//!   bandwidth of a first-order loop with that rise time, 2.2/t_r.
//! * **Noise-limited error**: the loop on a fixed dip with the measured
//!   noise: the RMS of the bias about its mean per sample, and averaged
//!   over one pixel when the pixel dwell is known.

use serde::Serialize;
use sqdm_core::plant::{Plant, PlantParams};
use sqdm_core::{ControllerParams, DipPositions, SpectrumModel, TwoDof, TwoDofState};

/// What the advisor predicts.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Advice {
    /// The bias's response to a 1 mV dip step, as (time s, fraction of
    /// the step), up to 40 points.
    pub step_response: Vec<(f64, f64)>,
    /// 10–90 % rise time of the bias, s.
    pub rise_time_s: f64,
    /// Bandwidth of a first-order loop with that rise time, 2.2/t_r, s⁻¹.
    pub bandwidth_s: f64,
    /// RMS bias noise per sample with the measured noise, V.
    pub noise_rms_v: f64,
    /// The same averaged over a pixel of `pixel_dwell_s` (when given), V:
    /// the noise-limited image error at that scan speed.
    pub pixel_noise_rms_v: Option<f64>,
    /// The pixel dwell used, s.
    pub pixel_dwell_s: Option<f64>,
}

const N: usize = 4;

fn run(
    controller: &ControllerParams,
    model: &SpectrumModel,
    plant: &PlantParams,
    start: f32,
    seconds: f64,
    dips_at: impl Fn(usize) -> DipPositions,
    mut each: impl FnMut(usize, f32),
) -> Result<(), String> {
    let mut c = *controller;
    // One bin: the advisor judges the feedback alone.
    c.feedforward.bins = 1;
    c.feedforward.window = 1;
    let spectrum = model.build().map_err(|e| e.to_string())?;
    let loop_ = TwoDof::<f32>::new(&c, &spectrum, model.dips, N).map_err(|e| e.to_string())?;
    let mut state = TwoDofState::<f32, N>::new(start);
    let mut p = Plant::new(plant, c.ts, 11, start, dips_at(0)).map_err(|e| e.to_string())?;
    let samples = (seconds / f64::from(c.ts)).ceil() as usize;
    for n in 0..samples {
        let out = loop_.step(&mut state, p.measure(), 0.0);
        p.apply(out.vb_mod, dips_at(n));
        each(n, out.vb);
    }
    Ok(())
}

/// Predicts the loop of `controller` on `model` (see the module docs),
/// with the plant's ω_PLL `pll_omega` and noise `noise_sigma` per sample.
pub fn advise(
    controller: &ControllerParams,
    model: &SpectrumModel,
    pll_omega: f32,
    noise_sigma: f32,
    pixel_dwell_s: Option<f64>,
) -> Result<Advice, String> {
    let ts = f64::from(controller.ts);
    let dip = controller.dip;
    let quiet = PlantParams {
        spectrum: model.spectrum,
        pll_omega,
        noise_sigma: 0.0,
    };
    let op = controller
        .operating_point(&model.build().map_err(|e| e.to_string())?, model.dips)
        .map_err(|e| e.to_string())?
        .bias;
    // Settle 2 s, then the dip steps by 1 mV; 2 s more recorded.
    let settle = (2.0 / ts).ceil() as usize;
    let step = 1e-3f32;
    let mut moved = model.dips;
    match dip {
        sqdm_core::Dip::Negative => moved.v_neg += step,
        sqdm_core::Dip::Positive => moved.v_pos += step,
    }
    let mut trace = Vec::new();
    let mut before = f64::NAN;
    run(
        controller,
        model,
        &quiet,
        op,
        4.0,
        |n| if n < settle { model.dips } else { moved },
        |n, vb| {
            if n + 1 == settle {
                before = f64::from(vb);
            }
            if n >= settle {
                trace.push(((n - settle + 1) as f64 * ts, f64::from(vb)));
            }
        },
    )?;
    let response: Vec<(f64, f64)> = trace
        .iter()
        .map(|(t, v)| (*t, (v - before) / f64::from(step)))
        .collect();
    let cross = |level: f64| {
        response
            .iter()
            .find(|(_, r)| *r >= level)
            .map_or(f64::NAN, |(t, _)| *t)
    };
    let rise = cross(0.9) - cross(0.1);
    let every = (response.len() / 40).max(1);
    let step_response = response.iter().step_by(every).copied().collect();

    let noisy = PlantParams {
        noise_sigma,
        ..quiet
    };
    let mut values = Vec::new();
    run(
        controller,
        model,
        &noisy,
        op,
        6.0,
        |_| model.dips,
        |n, vb| {
            if n >= settle {
                values.push(f64::from(vb));
            }
        },
    )?;
    let rms = |v: &[f64]| {
        let m = v.iter().sum::<f64>() / v.len().max(1) as f64;
        (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len().max(1) as f64).sqrt()
    };
    let noise_rms_v = rms(&values);
    let pixel_noise_rms_v = pixel_dwell_s.map(|d| {
        let k = ((d / ts).round() as usize).max(1);
        let means: Vec<f64> = values
            .chunks_exact(k)
            .map(|c| c.iter().sum::<f64>() / k as f64)
            .collect();
        rms(&means)
    });
    Ok(Advice {
        step_response,
        rise_time_s: rise,
        bandwidth_s: 2.2 / rise,
        noise_rms_v,
        pixel_noise_rms_v,
        pixel_dwell_s,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use sqdm_core::{Dip, FeedbackParams, FeedforwardParams, LimitParams, TrackerParams};

    /// The tracker's slowest closed-loop pole is at 1.12·λ (its docs): a
    /// first-order response at that rate has t_r = 2.2/(1.12·λ). And its
    /// noise falls with a lower bandwidth.
    #[test]
    fn the_predicted_step_matches_the_trackers_design_rate() {
        let model = SpectrumModel::paper();
        let mk = |lambda: f32| ControllerParams {
            ts: 5e-3,
            dip: Dip::Negative,
            feedback: FeedbackParams::Tracker(TrackerParams::for_dip(Dip::Negative, lambda)),
            feedforward: FeedforwardParams::per_pixel(600.0, 20, 5),
            limits: LimitParams::default(),
        };
        let a20 = advise(&mk(20.0), &model, 10.0, 0.03, Some(0.05)).unwrap();
        let a5 = advise(&mk(5.0), &model, 10.0, 0.03, Some(0.05)).unwrap();
        for (a, lambda) in [(&a20, 20.0), (&a5, 5.0)] {
            let expected = 2.2 / (1.12 * lambda);
            assert!(
                (a.rise_time_s / expected - 1.0).abs() < 0.25,
                "λ {lambda}: rise {} s, first-order at 1.12λ {expected} s",
                a.rise_time_s
            );
            // It settles on the step.
            let last = a.step_response.last().unwrap().1;
            assert!((last - 1.0).abs() < 0.02, "settles at {last}");
        }
        assert!(a5.noise_rms_v < a20.noise_rms_v);
        assert!(a20.pixel_noise_rms_v.unwrap() < a20.noise_rms_v);
    }
}
