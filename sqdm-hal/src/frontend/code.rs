//! Converter codes: straight-binary newtypes and the volts↔code scales.

use super::error::{CalibrationError, CalibrationField};

/// A `BITS`-wide converter code in straight (offset) binary: `0` is the
/// most negative voltage of the converter's span and [`Code::MAX`] the
/// most positive. Drivers translate to the chip's wire coding.
///
/// The invariant `raw <= MAX` holds for every value of this type.
/// `BITS` must be 1..=24; other widths fail to compile when used:
///
/// ```compile_fail
/// let _ = sqdm_hal::frontend::Code::<25>::MAX;
/// ```
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Code<const BITS: u32>(u32);

impl<const BITS: u32> Code<BITS> {
    /// Evaluated (at compile time) by every constant below, so an
    /// unsupported width is a build error rather than a run-time surprise.
    const WIDTH_IS_SUPPORTED: () = assert!(BITS >= 1 && BITS <= 24, "codes are 1..=24 bits");

    /// Bit width of the code.
    pub const WIDTH: u32 = {
        let () = Self::WIDTH_IS_SUPPORTED;
        BITS
    };
    /// Number of distinct codes, 2^BITS.
    pub const COUNT: u32 = 1 << Self::WIDTH;
    /// The lowest code (most negative voltage).
    pub const MIN: Self = Self(0);
    /// The highest code (most positive voltage), 2^BITS − 1.
    pub const MAX: Self = Self(Self::COUNT - 1);
    /// Mid-scale, 2^(BITS−1): 0 V for a symmetric half-open span.
    pub const MID: Self = Self(Self::COUNT / 2);

    /// The code with this raw value, or `None` if `raw` needs more than
    /// `BITS` bits.
    pub const fn from_raw(raw: u32) -> Option<Self> {
        if raw <= Self::MAX.0 {
            Some(Self(raw))
        } else {
            None
        }
    }

    /// The code made of the low `BITS` bits of `word`, for unpacking a
    /// data field out of a wider SPI frame. Higher bits are discarded.
    pub const fn from_low_bits(word: u32) -> Self {
        Self(word & Self::MAX.0)
    }

    /// The raw value, `0..=2^BITS − 1`.
    pub const fn raw(self) -> u32 {
        self.0
    }

    /// Which end of the range this code sits at, if any. An ADC returning
    /// an end code may have clipped: the input can lie beyond it.
    pub const fn range_end(self) -> Option<RangeEnd> {
        if self.0 == 0 {
            Some(RangeEnd::Low)
        } else if self.0 == Self::MAX.0 {
            Some(RangeEnd::High)
        } else {
            None
        }
    }
}

/// Which end of a converter's range a value ran into.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum RangeEnd {
    /// The most negative end (code 0).
    Low,
    /// The most positive end (code MAX).
    High,
}

/// A value that fell outside a converter's range, reported together with
/// the nearest representable value so the caller can decide what to do.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Saturated<T> {
    /// The representable value nearest to the requested one (the end of
    /// the range it ran past).
    pub nearest: T,
    /// The end of the range that was exceeded.
    pub end: RangeEnd,
}

/// Why a voltage has no code.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum ToCodeError<const BITS: u32> {
    /// The voltage (or ±∞) lies beyond the span by more than half an LSB.
    Saturated(Saturated<Code<BITS>>),
    /// The voltage is NaN, which has no nearest code.
    NotANumber,
}

/// The linear transfer function of a `BITS`-wide converter:
/// `V(code) = V(0) + code · LSB`.
///
/// Two conventions exist in datasheets and both are supported:
/// * [`CodeScale::from_half_open_span`]: the span `[low, high)` is split
///   into 2^BITS steps, `LSB = (high − low) / 2^BITS`, and `high` itself is
///   one LSB above the top code (ADS8688: ±10.24 V, LSB 312.5 µV).
/// * [`CodeScale::from_end_codes`]: code 0 and code MAX sit exactly on the
///   two given voltages, `LSB = (high − low) / (2^BITS − 1)` (AD5791:
///   `VOUT = VREFN + (VREFP − VREFN) · D / (2^20 − 1)`).
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct CodeScale<const BITS: u32> {
    /// Voltage of code 0, V.
    zero_code_volts: f64,
    /// Volts per LSB; finite and > 0.
    volts_per_lsb: f64,
}

impl<const BITS: u32> CodeScale<BITS> {
    /// Scale whose 2^BITS codes tile the half-open span `[low_v, high_v)`;
    /// `low_v` is code 0 and `high_v − LSB` is code MAX.
    ///
    /// Errors name the offending argument: `SpanLowVolts`/`SpanHighVolts`
    /// if not finite, or both if `low_v >= high_v`.
    pub fn from_half_open_span(low_v: f32, high_v: f32) -> Result<Self, CalibrationError> {
        let span = checked_span(low_v, high_v)?;
        Ok(Self {
            zero_code_volts: f64::from(low_v),
            volts_per_lsb: span / f64::from(Code::<BITS>::COUNT),
        })
    }

    /// Scale whose code 0 is exactly `v_at_min_code` and whose code MAX is
    /// exactly `v_at_max_code`.
    ///
    /// Errors as for [`CodeScale::from_half_open_span`].
    pub fn from_end_codes(
        v_at_min_code: f32,
        v_at_max_code: f32,
    ) -> Result<Self, CalibrationError> {
        let span = checked_span(v_at_min_code, v_at_max_code)?;
        Ok(Self {
            zero_code_volts: f64::from(v_at_min_code),
            volts_per_lsb: span / f64::from(Code::<BITS>::MAX.raw()),
        })
    }

    /// Symmetric half-open scale `[−half_span_v, +half_span_v)`, the usual
    /// bipolar ADC range (e.g. ±10.24 V); mid-scale is 0 V exactly.
    pub fn bipolar(half_span_v: f32) -> Result<Self, CalibrationError> {
        Self::from_half_open_span(-half_span_v, half_span_v)
    }

    /// Size of one LSB, V.
    pub fn volts_per_lsb(&self) -> f32 {
        self.volts_per_lsb as f32
    }

    /// Voltage of code 0, V.
    pub fn min_volts(&self) -> f32 {
        self.zero_code_volts as f32
    }

    /// Voltage of code MAX, V.
    pub fn max_volts(&self) -> f32 {
        self.volts_of_raw(Code::<BITS>::MAX.raw()) as f32
    }

    /// The code nearest to `volts` (ties round up).
    ///
    /// Voltages up to half an LSB beyond either end still round to the end
    /// code; anything further, including ±∞, is
    /// [`ToCodeError::Saturated`] carrying the end code, and NaN is
    /// [`ToCodeError::NotANumber`]. Never clamps silently, never panics.
    pub fn to_code(&self, volts: f32) -> Result<Code<BITS>, ToCodeError<BITS>> {
        let ideal = (f64::from(volts) - self.zero_code_volts) / self.volts_per_lsb;
        if ideal.is_nan() {
            return Err(ToCodeError::NotANumber);
        }
        // Round half up as floor(ideal + 0.5); the comparisons also catch ±∞.
        let shifted = ideal + 0.5;
        if shifted < 0.0 {
            return Err(ToCodeError::Saturated(Saturated {
                nearest: Code::MIN,
                end: RangeEnd::Low,
            }));
        }
        if shifted >= f64::from(Code::<BITS>::COUNT) {
            return Err(ToCodeError::Saturated(Saturated {
                nearest: Code::MAX,
                end: RangeEnd::High,
            }));
        }
        // 0 <= shifted < 2^BITS, so truncation is floor and fits in BITS bits.
        Ok(Code::from_low_bits(shifted as u32))
    }

    /// The voltage a code stands for, V. Always succeeds: use this for a
    /// DAC code or a read-back, where the end codes are legitimate outputs.
    pub fn to_volts(&self, code: Code<BITS>) -> f32 {
        self.volts_of_raw(code.raw()) as f32
    }

    /// The voltage an ADC code stands for, V, or [`Saturated`] if the code
    /// is an end code, where the input may have been clipped; `nearest`
    /// then holds that end code's voltage.
    pub fn to_volts_checked(&self, code: Code<BITS>) -> Result<f32, Saturated<f32>> {
        let volts = self.to_volts(code);
        match code.range_end() {
            None => Ok(volts),
            Some(end) => Err(Saturated {
                nearest: volts,
                end,
            }),
        }
    }

    /// Whether `volts` lies between the voltages of code 0 and code MAX
    /// (inclusive), i.e. is reproduced without saturation.
    pub fn contains(&self, volts: f32) -> bool {
        volts >= self.min_volts() && volts <= self.max_volts()
    }

    fn volts_of_raw(&self, raw: u32) -> f64 {
        self.zero_code_volts + f64::from(raw) * self.volts_per_lsb
    }
}

fn checked_span(low_v: f32, high_v: f32) -> Result<f64, CalibrationError> {
    if !low_v.is_finite() {
        return Err(CalibrationError::NotFinite(CalibrationField::SpanLowVolts));
    }
    if !high_v.is_finite() {
        return Err(CalibrationError::NotFinite(CalibrationField::SpanHighVolts));
    }
    if low_v >= high_v {
        return Err(CalibrationError::NotBelow {
            lower: CalibrationField::SpanLowVolts,
            upper: CalibrationField::SpanHighVolts,
        });
    }
    Ok(f64::from(high_v) - f64::from(low_v))
}
