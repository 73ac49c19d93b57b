//! The effective surface potential Φ* from the two dip positions (eq. SQDM).
//!
//! ```text
//! Φ* = V0⁻ · ΔV / ΔV0 − V⁻,   ΔV = V⁺ − V⁻
//! ```
//!
//! `V0⁻` and `ΔV0` are the dip position and separation at a reference point
//! (Tab. I: V0⁻ = −1.3 V, ΔV0 = V0⁺ − V0⁻ = 5.6 V).

use crate::error::ParamError;

/// Reference point of eq. (SQDM).
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct PotentialReference {
    /// V0⁻ in V.
    pub v0_neg: f32,
    /// ΔV0 in V (must not be zero).
    pub dv0: f32,
}

impl PotentialReference {
    /// Tab. I: V0⁻ = −1.3 V, ΔV0 = 5.6 V.
    pub const fn paper() -> Self {
        Self {
            v0_neg: -1.3,
            dv0: 5.6,
        }
    }

    /// A validated reference (ΔV0 at least 1 mV in magnitude).
    pub fn new(v0_neg: f32, dv0: f32) -> Result<Self, ParamError> {
        ParamError::check("potential.v0_neg", v0_neg, -100.0, 100.0)?;
        if !(dv0.is_finite() && dv0.abs() >= 1e-3 && dv0.abs() <= 100.0) {
            return Err(ParamError::range("potential.dv0", dv0, 1e-3, 100.0));
        }
        Ok(Self { v0_neg, dv0 })
    }

    /// Φ* in V from V⁻ and V⁺ (f64, for images).
    #[inline]
    pub fn phi_star(&self, v_neg: f64, v_pos: f64) -> f64 {
        self.v0_neg as f64 * (v_pos - v_neg) / self.dv0 as f64 - v_neg
    }

    /// The inverse for a sample with known Φ*: the dip positions that give
    /// `phi` when the dip separation is `dv` (used to build synthetic maps).
    #[inline]
    pub fn dips_for(&self, phi: f64, dv: f64) -> (f64, f64) {
        let v_neg = self.v0_neg as f64 * dv / self.dv0 as f64 - phi;
        (v_neg, v_neg + dv)
    }
}

impl Default for PotentialReference {
    fn default() -> Self {
        Self::paper()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reference_point_has_zero_potential() {
        let r = PotentialReference::paper();
        assert!(r.phi_star(-1.3, 4.3).abs() < 1e-6);
    }

    #[test]
    fn recovers_known_potential() {
        // A potential φ shifts both dips by −φ when ΔV is unchanged
        // (Φ* = V0⁻ − V⁻ for ΔV = ΔV0).
        let r = PotentialReference::paper();
        let phi = 0.0731;
        let (vn, vp) = (-1.3 - phi, 4.3 - phi);
        assert!((r.phi_star(vn, vp) - phi).abs() < 1e-6);
        // And with a changed separation, through the inverse.
        let (vn, vp) = r.dips_for(-0.042, 5.5);
        assert!((r.phi_star(vn, vp) + 0.042).abs() < 1e-12);
        assert!((vp - vn - 5.5).abs() < 1e-12);
    }

    #[test]
    fn rejects_zero_separation() {
        assert_eq!(
            PotentialReference::new(-1.3, 0.0).unwrap_err().field,
            "potential.dv0"
        );
    }
}
