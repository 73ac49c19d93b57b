//! Typed parameter errors and guideline warnings.
//!
//! Every parameter struct is validated by a constructor that returns a
//! [`ParamError`] naming the bad field, the value it had and the range it
//! must lie in. The paper's tuning guidelines (Sec. III-A) are not hard
//! limits: breaking one gives a [`Guideline`] warning, not an error.

use core::fmt;

/// What is wrong with a parameter value.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub enum Problem {
    /// The value is NaN or infinite.
    NotFinite,
    /// The value lies outside `[min, max]`.
    OutOfRange {
        /// Smallest allowed value.
        min: f32,
        /// Largest allowed value.
        max: f32,
    },
    /// The value would make the STC stabilise the dip's outer slope, from
    /// which the loop runs down the parabola and cannot recover the dip.
    OuterSlope,
    /// The gain's sign does not match the slope at the operating point, so
    /// the loop would be unstable.
    WrongGainSign,
    /// The STC reference Δf is not reached on the dip's inner slope.
    NoInnerSlopeCrossing,
    /// The dip minimum could not be found near the dip parameter.
    NoDipMinimum,
    /// The value does not fit the numeric format the loop runs in.
    NotRepresentable,
    /// The value must be an odd integer.
    NotOdd,
}

/// A rejected parameter: which field, which value, and why.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct ParamError {
    /// Dotted field name, e.g. `esc.dither_amplitude`.
    #[cfg_attr(feature = "serde", serde(skip_deserializing, default))]
    pub field: &'static str,
    /// The offending value (in the field's documented unit).
    pub value: f32,
    /// What is wrong with it.
    pub problem: Problem,
}

impl ParamError {
    /// A value outside `[min, max]` (or not finite).
    pub fn range(field: &'static str, value: f32, min: f32, max: f32) -> Self {
        let problem = if value.is_finite() {
            Problem::OutOfRange { min, max }
        } else {
            Problem::NotFinite
        };
        Self {
            field,
            value,
            problem,
        }
    }

    /// Checks `min <= value <= max` (and finiteness).
    pub fn check(field: &'static str, value: f32, min: f32, max: f32) -> Result<f32, Self> {
        if value.is_finite() && value >= min && value <= max {
            Ok(value)
        } else {
            Err(Self::range(field, value, min, max))
        }
    }

    /// An error with a specific problem.
    pub fn new(field: &'static str, value: f32, problem: Problem) -> Self {
        Self {
            field,
            value,
            problem,
        }
    }
}

impl fmt::Display for ParamError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} = {}: ", self.field, self.value)?;
        match self.problem {
            Problem::NotFinite => write!(f, "must be a finite number"),
            Problem::OutOfRange { min, max } => write!(f, "must lie in [{min}, {max}]"),
            Problem::OuterSlope => write!(
                f,
                "puts the STC on the dip's outer slope (it must sit on the inner slope: \
                 right of the negative dip, left of the positive dip)"
            ),
            Problem::WrongGainSign => write!(
                f,
                "gain sign must match the slope at the operating point \
                 (positive on a rising slope, negative on a falling one)"
            ),
            Problem::NoInnerSlopeCrossing => {
                write!(f, "this Δf is not reached on the dip's inner slope")
            }
            Problem::NoDipMinimum => write!(f, "no dip minimum found near this position"),
            Problem::NotRepresentable => {
                write!(f, "does not fit the numeric format of the loop")
            }
            Problem::NotOdd => write!(f, "must be odd"),
        }
    }
}

/// A paper guideline (Sec. III-A) that a parameter set does not follow.
///
/// These are advice for good tracking, not safety limits.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub enum Guideline {
    /// `a_d <= w`: the dither spans more than the dip width.
    DitherWiderThanDip,
    /// `2 ω_PLL <= ω_d <= 10 ω_PLL` is violated.
    DitherFrequencyOutsidePllBand,
    /// `ω_H >= 0.5 ω_d` is violated.
    HighPassTooLow,
    /// `0.1 ω_d <= ω_L <= 0.5 ω_d` is violated.
    LowPassOutsideBand,
    /// The dither frequency is above a tenth of the sample rate, where the
    /// sampled sine is coarse.
    DitherNearNyquist,
    /// The loop rate is above a tenth of the low-pass cut-off, so the
    /// averaging that ESC relies on no longer holds.
    LoopFasterThanAveraging,
}

impl fmt::Display for Guideline {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let text = match self {
            Guideline::DitherWiderThanDip => "dither amplitude exceeds the dip width (a_d <= w)",
            Guideline::DitherFrequencyOutsidePllBand => {
                "dither frequency outside 2..10 x PLL bandwidth"
            }
            Guideline::HighPassTooLow => "high-pass cut-off below 0.5 x dither frequency",
            Guideline::LowPassOutsideBand => "low-pass cut-off outside 0.1..0.5 x dither frequency",
            Guideline::DitherNearNyquist => "dither frequency above a tenth of the sample rate",
            Guideline::LoopFasterThanAveraging => "loop rate above a tenth of the low-pass cut-off",
        };
        f.write_str(text)
    }
}

/// A small fixed-capacity set of guideline warnings (no allocation).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Guidelines {
    bits: u8,
}

impl Guidelines {
    const ALL: [Guideline; 6] = [
        Guideline::DitherWiderThanDip,
        Guideline::DitherFrequencyOutsidePllBand,
        Guideline::HighPassTooLow,
        Guideline::LowPassOutsideBand,
        Guideline::DitherNearNyquist,
        Guideline::LoopFasterThanAveraging,
    ];

    /// Adds a warning.
    pub fn insert(&mut self, g: Guideline) {
        self.bits |= 1 << (g as u8);
    }

    /// Whether `g` is among the warnings.
    pub fn contains(&self, g: Guideline) -> bool {
        self.bits & (1 << (g as u8)) != 0
    }

    /// Whether there is no warning.
    pub fn is_empty(&self) -> bool {
        self.bits == 0
    }

    /// The warnings, in a fixed order.
    pub fn iter(&self) -> impl Iterator<Item = Guideline> + '_ {
        Self::ALL.into_iter().filter(|g| self.contains(*g))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn check_names_field_and_range() {
        let e = ParamError::check("esc.dither_amplitude", -1.0, 1e-6, 1.0).unwrap_err();
        assert_eq!(e.field, "esc.dither_amplitude");
        assert_eq!(
            e.problem,
            Problem::OutOfRange {
                min: 1e-6,
                max: 1.0
            }
        );
        let nan = ParamError::check("x", f32::NAN, 0.0, 1.0).unwrap_err();
        assert_eq!(nan.problem, Problem::NotFinite);
        assert_eq!(ParamError::check("x", 0.5, 0.0, 1.0), Ok(0.5));
    }

    #[test]
    fn guidelines_set_roundtrip() {
        let mut g = Guidelines::default();
        assert!(g.is_empty());
        g.insert(Guideline::HighPassTooLow);
        g.insert(Guideline::DitherNearNyquist);
        assert!(g.contains(Guideline::HighPassTooLow));
        assert!(!g.contains(Guideline::DitherWiderThanDip));
        assert_eq!(g.iter().count(), 2);
    }
}
