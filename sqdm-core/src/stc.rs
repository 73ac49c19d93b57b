//! Slope tracking control (Sec. III-B).
//!
//! An integral controller holds Δf at a reference point on the dip's inner
//! slope:
//!
//! ```text
//! e_f = Δf_ref − Δf,     dVb/dt = K_STC · e_f
//! ```
//!
//! **Sign convention.** With this law the loop is stable where
//! `K_STC · Δf′ > 0`: a positive gain on a rising slope (the negative dip's
//! inner, right-hand slope) and a negative gain on a falling one (the
//! positive dip's inner, left-hand slope). Tab. III's values,
//! `K_STC = 0.04` (negative dip) and `−0.003` (positive dip), are used as
//! they are. The linearised loop rate is `K_STC·Δf′(V_ref)`.
//!
//! The reference is given either as Δf_ref directly or as an offset from
//! the dip minimum in dip widths (Tab. III: `+1.0·w⁻`, `−0.9·w⁺`); either
//! way it is resolved against a spectrum model to the bias `V_ref` on the
//! inner slope, and a set-up that would sit on the outer slope (from which
//! a lost dip runs down the parabola) is rejected. The systematic offset
//! `e_STC = V_ref − V_min` is reported so images can correct it.

use crate::error::{ParamError, Problem};
use crate::num::{coefficient, level, Real};
use crate::spectrum::{Dip, DipPositions, Spectrum};

/// How the STC reference point is given.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "snake_case"))]
pub enum StcReference {
    /// Δf_ref in Hz; the operating point is where the inner slope reaches it.
    DeltaF(f32),
    /// Offset from the dip minimum in dip widths (signed: positive is to the
    /// right). Inner slope: positive for the negative dip, negative for the
    /// positive dip.
    DipWidths(f32),
}

/// STC parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(deny_unknown_fields))]
pub struct StcParams {
    /// The reference point.
    pub reference: StcReference,
    /// Integral gain K_STC in V/(Hz·s); its sign must match the slope.
    pub gain: f32,
}

impl StcParams {
    /// Tab. III for `dip`.
    pub const fn paper(dip: Dip) -> Self {
        match dip {
            Dip::Negative => Self {
                reference: StcReference::DipWidths(1.0),
                gain: 0.04,
            },
            Dip::Positive => Self {
                reference: StcReference::DipWidths(-0.9),
                gain: -0.003,
            },
        }
    }
}

/// STC configuration in the loop's numeric type.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Stc<T> {
    reference: T,
    step_gain: T,
    reference_hz: f32,
    v_ref: f32,
    offset: f32,
    slope: f32,
    params: StcParams,
}

/// What one STC step produces.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StcStep<T> {
    /// Increment of the bias integrator, V.
    pub dvb: T,
    /// Control error e_f = Δf_ref − Δf, Hz.
    pub error: T,
}

impl<T: Real> Stc<T> {
    /// Builds the STC for `dip`, resolving the reference against `spectrum`
    /// with the dips at `dips` (the first pixel), at sample period `ts`.
    ///
    /// The per-sample gain `K_STC·Ts` must fit the numeric type `T`
    /// ([`Problem::NotRepresentable`] on `stc.gain` otherwise).
    pub fn new(
        params: &StcParams,
        spectrum: &Spectrum,
        dip: Dip,
        dips: DipPositions,
        ts: f32,
    ) -> Result<Self, ParamError> {
        ParamError::check(
            "ts",
            ts,
            crate::filter::TS_RANGE.0,
            crate::filter::TS_RANGE.1,
        )?;
        if !(params.gain.is_finite() && params.gain != 0.0 && params.gain.abs() <= 100.0) {
            return Err(ParamError::range("stc.gain", params.gain, -100.0, 100.0));
        }
        let vmin = spectrum.dip_minimum(dip, dips)?;
        let w = spectrum.params().width(dip) as f64;
        let v_ref = match params.reference {
            StcReference::DipWidths(m) => {
                ParamError::check("stc.reference", m, -5.0, 5.0)?;
                if (m as f64) * dip.inner_sign() <= 0.0 {
                    return Err(ParamError::new("stc.reference", m, Problem::OuterSlope));
                }
                vmin + m as f64 * w
            }
            StcReference::DeltaF(f) => {
                ParamError::check("stc.reference", f, -1e3, 1e3)?;
                spectrum
                    .inner_crossing(dip, dips, f as f64)
                    .ok_or(ParamError::new(
                        "stc.reference",
                        f,
                        Problem::NoInnerSlopeCrossing,
                    ))?
            }
        };
        let (f_ref, slope, _) = spectrum.with_derivatives(v_ref, dips);
        if slope * dip.inner_sign() <= 0.0 {
            // The offset went past the inner shoulder onto the background.
            return Err(ParamError::new(
                "stc.reference",
                match params.reference {
                    StcReference::DeltaF(f) | StcReference::DipWidths(f) => f,
                },
                Problem::OuterSlope,
            ));
        }
        if slope * params.gain as f64 <= 0.0 {
            return Err(ParamError::new(
                "stc.gain",
                params.gain,
                Problem::WrongGainSign,
            ));
        }
        let reference_value = match params.reference {
            StcReference::DeltaF(f) | StcReference::DipWidths(f) => f,
        };
        Ok(Self {
            reference: level("stc.reference", reference_value, f_ref as f32)?,
            step_gain: coefficient("stc.gain", params.gain, params.gain * ts)?,
            reference_hz: f_ref as f32,
            v_ref: v_ref as f32,
            offset: (v_ref - vmin) as f32,
            slope: slope as f32,
            params: *params,
        })
    }

    /// The parameters this configuration was built from.
    pub fn params(&self) -> &StcParams {
        &self.params
    }

    /// Δf_ref in Hz.
    pub fn reference_hz(&self) -> f32 {
        self.reference_hz
    }

    /// The operating bias V_ref on the inner slope at the first pixel, V.
    pub fn operating_point(&self) -> f32 {
        self.v_ref
    }

    /// The systematic offset e_STC = V_ref − V_min at the first pixel, V.
    pub fn offset(&self) -> f32 {
        self.offset
    }

    /// Slope Δf′ at the operating point, Hz/V.
    pub fn slope(&self) -> f32 {
        self.slope
    }

    /// Linearised loop rate `K_STC·Δf′(V_ref)`, s⁻¹.
    pub fn loop_rate(&self) -> f32 {
        self.params.gain * self.slope
    }

    /// One sample.
    #[inline]
    pub fn step(&self, delta_f: T) -> StcStep<T> {
        let error = self.reference - delta_f;
        StcStep {
            dvb: self.step_gain * error,
            error,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spectrum::SpectrumParams;

    fn build(p: StcParams, dip: Dip) -> Result<Stc<f32>, ParamError> {
        Stc::new(
            &p,
            &Spectrum::paper(),
            dip,
            SpectrumParams::paper_positions(),
            5e-3,
        )
    }

    #[test]
    fn paper_parameters_sit_on_inner_slopes() {
        let n = build(StcParams::paper(Dip::Negative), Dip::Negative).unwrap();
        assert!(n.offset() > 0.0 && (n.offset() - 0.022).abs() < 1e-6);
        assert!(n.slope() > 0.0);
        let p = build(StcParams::paper(Dip::Positive), Dip::Positive).unwrap();
        assert!(p.offset() < 0.0 && (p.offset() + 0.9 * 0.087).abs() < 1e-6);
        assert!(p.slope() < 0.0);
        assert!(n.loop_rate() > 0.0 && p.loop_rate() > 0.0);
    }

    #[test]
    fn outer_slope_and_wrong_sign_are_rejected() {
        let e = build(
            StcParams {
                reference: StcReference::DipWidths(-1.0),
                gain: 0.04,
            },
            Dip::Negative,
        )
        .unwrap_err();
        assert_eq!((e.field, e.problem), ("stc.reference", Problem::OuterSlope));
        let e = build(
            StcParams {
                reference: StcReference::DipWidths(0.9),
                gain: -0.003,
            },
            Dip::Positive,
        )
        .unwrap_err();
        assert_eq!(e.problem, Problem::OuterSlope);
        let e = build(
            StcParams {
                reference: StcReference::DipWidths(1.0),
                gain: -0.04,
            },
            Dip::Negative,
        )
        .unwrap_err();
        assert_eq!((e.field, e.problem), ("stc.gain", Problem::WrongGainSign));
        let e = build(
            StcParams {
                reference: StcReference::DeltaF(50.0),
                gain: 0.04,
            },
            Dip::Negative,
        )
        .unwrap_err();
        assert_eq!(e.problem, Problem::NoInnerSlopeCrossing);
    }

    #[test]
    fn delta_f_reference_resolves_to_the_inner_crossing() {
        let by_width = build(StcParams::paper(Dip::Negative), Dip::Negative).unwrap();
        let by_df = build(
            StcParams {
                reference: StcReference::DeltaF(by_width.reference_hz()),
                gain: 0.04,
            },
            Dip::Negative,
        )
        .unwrap();
        assert!((by_df.operating_point() - by_width.operating_point()).abs() < 1e-6);
    }
}
