//! Analog front end: converter codes, calibrations, and the traits the sample
//! loop calls once per sample.
//!
//! embedded-hal 1.0 has no ADC/DAC traits (0.2's `adc::OneShot` was removed),
//! so this module defines the few we need, in the style of quartiq
//! stabilizer's `convert.rs`: converter codes are newtypes, and every
//! volts↔code conversion reports saturation instead of clamping silently.
//!
//! # Units
//!
//! | quantity                 | unit | type  |
//! |--------------------------|------|-------|
//! | converter pin voltage    | V    | `f32` |
//! | frequency shift Δf       | Hz   | `f32` |
//! | tip position x, y        | Å    | `f32` |
//! | converter code           | LSB  | [`Code`] (straight binary) |
//!
//! Volts↔code arithmetic is done in `f64`: a 20-bit code over a 20 V span
//! needs 21 significant bits *after* the offset is applied, which is more
//! than `f32`'s 24-bit mantissa keeps once rounding of the multiply and add
//! is counted. On an FPU-less or single-precision core this costs a few
//! soft-float operations per conversion (well under a microsecond on a
//! Cortex-M4 at 100+ MHz), which the per-sample budget can afford.
//!
//! # Layout
//!
//! * [`Code`], [`CodeScale`], [`Saturated`], [`ToCodeError`]: converter codes.
//! * [`DeltaFCalibration`], [`AxisCalibration`], [`PositionCalibration`],
//!   [`BiasRange`], [`CalibrationError`]: validated plain-data calibrations.
//! * [`DeltaFInput`], [`PositionInput`], [`BiasOutput`], [`AnalogFrontEnd`],
//!   [`FrontEnd`]: what the sample loop calls.
//! * [`LineDetector`]: pure logic turning the x stream into scan passes.

pub use calibration::{
    AxisCalibration, BiasRange, CalibrationError, CalibrationField, DeltaFCalibration,
    PositionCalibration,
};
pub use code::{Code, CodeScale, RangeEnd, Saturated, ToCodeError};
pub use io::{
    AnalogFrontEnd, BiasError, BiasOutput, DeltaFInput, FrontEnd, Position, PositionInput,
    ReadError, Signal,
};
pub use line::{Direction, LineDetector, PassStart};

mod code {
    use super::calibration::{CalibrationError, CalibrationField};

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
}

mod calibration {
    use super::code::CodeScale;

    /// Names a calibration or configuration field, so an error says which
    /// number was wrong.
    #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
    #[cfg_attr(feature = "defmt", derive(defmt::Format))]
    pub enum CalibrationField {
        /// [`DeltaFCalibration`] gain, Hz/V.
        HzPerVolt,
        /// [`DeltaFCalibration`] offset, Hz.
        OffsetHz,
        /// [`AxisCalibration`] gain, Å/V.
        AngstromPerVolt,
        /// [`AxisCalibration`] offset, Å.
        OffsetAngstrom,
        /// [`BiasRange`] lower limit, V.
        MinVolts,
        /// [`BiasRange`] upper limit, V.
        MaxVolts,
        /// Lower end of a [`CodeScale`] span, V.
        SpanLowVolts,
        /// Upper end of a [`CodeScale`] span, V.
        SpanHighVolts,
        /// [`LineDetector`](super::LineDetector) hysteresis, Å.
        HysteresisAngstrom,
        /// An ADC reference voltage, V (ADS8688 `REFIO`).
        ReferenceVolts,
        /// A DAC's positive reference, V (AD5791 `VREFP`).
        PositiveReferenceVolts,
        /// A DAC's negative reference, V (AD5791 `VREFN`).
        NegativeReferenceVolts,
    }

    /// Why a calibration or configuration was rejected.
    #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
    #[cfg_attr(feature = "defmt", derive(defmt::Format))]
    pub enum CalibrationError {
        /// The field is NaN or ±∞.
        NotFinite(CalibrationField),
        /// The field is zero where that would make the conversion
        /// non-invertible (a gain).
        Zero(CalibrationField),
        /// The field must be strictly positive.
        NotPositive(CalibrationField),
        /// `lower` must be strictly below `upper`.
        NotBelow {
            /// The field that should be the smaller.
            lower: CalibrationField,
            /// The field that should be the larger.
            upper: CalibrationField,
        },
        /// The field lies outside what the converter can produce or measure.
        OutsideConverterSpan(CalibrationField),
        /// The field lies outside the limits stated in the datasheet (see the
        /// docs of the constructor that returned this).
        OutsideDatasheetLimits(CalibrationField),
    }

    pub(crate) fn finite(value: f32, field: CalibrationField) -> Result<f32, CalibrationError> {
        if value.is_finite() {
            Ok(value)
        } else {
            Err(CalibrationError::NotFinite(field))
        }
    }

    fn finite_nonzero(value: f32, field: CalibrationField) -> Result<f32, CalibrationError> {
        if finite(value, field)? == 0.0 {
            Err(CalibrationError::Zero(field))
        } else {
            Ok(value)
        }
    }

    /// Maps the PLL's Δf output voltage to Hz:
    /// `Δf [Hz] = hz_per_volt · V + offset_hz`.
    ///
    /// Example: a PLL whose ±10 V output spans ±100 Hz has
    /// `hz_per_volt = 10.0`; a negative gain models an inverting output.
    #[derive(Clone, Copy, Debug, PartialEq)]
    #[cfg_attr(feature = "defmt", derive(defmt::Format))]
    pub struct DeltaFCalibration {
        hz_per_volt: f32,
        offset_hz: f32,
    }

    impl DeltaFCalibration {
        /// Validates: both finite (`NotFinite`), gain non-zero (`Zero`).
        pub fn new(hz_per_volt: f32, offset_hz: f32) -> Result<Self, CalibrationError> {
            Ok(Self {
                hz_per_volt: finite_nonzero(hz_per_volt, CalibrationField::HzPerVolt)?,
                offset_hz: finite(offset_hz, CalibrationField::OffsetHz)?,
            })
        }

        /// PLL output scale, Hz/V.
        pub fn hz_per_volt(&self) -> f32 {
            self.hz_per_volt
        }

        /// Δf at 0 V, Hz.
        pub fn offset_hz(&self) -> f32 {
            self.offset_hz
        }

        /// Δf for a PLL output voltage, Hz.
        pub fn hz(&self, volts: f32) -> f32 {
            self.hz_per_volt * volts + self.offset_hz
        }
    }

    /// Maps one scan-generator monitor voltage to tip position:
    /// `pos [Å] = angstrom_per_volt · V + offset_angstrom`.
    #[derive(Clone, Copy, Debug, PartialEq)]
    #[cfg_attr(feature = "defmt", derive(defmt::Format))]
    pub struct AxisCalibration {
        angstrom_per_volt: f32,
        offset_angstrom: f32,
    }

    impl AxisCalibration {
        /// Validates: both finite (`NotFinite`), gain non-zero (`Zero`).
        pub fn new(angstrom_per_volt: f32, offset_angstrom: f32) -> Result<Self, CalibrationError> {
            Ok(Self {
                angstrom_per_volt: finite_nonzero(
                    angstrom_per_volt,
                    CalibrationField::AngstromPerVolt,
                )?,
                offset_angstrom: finite(offset_angstrom, CalibrationField::OffsetAngstrom)?,
            })
        }

        /// Monitor scale, Å/V.
        pub fn angstrom_per_volt(&self) -> f32 {
            self.angstrom_per_volt
        }

        /// Position at 0 V, Å.
        pub fn offset_angstrom(&self) -> f32 {
            self.offset_angstrom
        }

        /// Position for a monitor voltage, Å.
        pub fn angstrom(&self, volts: f32) -> f32 {
            self.angstrom_per_volt * volts + self.offset_angstrom
        }
    }

    /// Calibration of both scan axes. Each axis is validated on its own by
    /// [`AxisCalibration::new`], so combining them cannot fail.
    #[derive(Clone, Copy, Debug, PartialEq)]
    #[cfg_attr(feature = "defmt", derive(defmt::Format))]
    pub struct PositionCalibration {
        /// Fast (line) axis.
        pub x: AxisCalibration,
        /// Slow (frame) axis.
        pub y: AxisCalibration,
    }

    impl PositionCalibration {
        /// Combines two validated axis calibrations.
        pub const fn new(x: AxisCalibration, y: AxisCalibration) -> Self {
            Self { x, y }
        }
    }

    /// The safe bias window `[min_v, max_v]`, V, enforced by
    /// [`BiasOutput`](super::BiasOutput) implementations as the last line of
    /// defence: a request outside it is refused with an error, never clamped.
    #[derive(Clone, Copy, Debug, PartialEq)]
    #[cfg_attr(feature = "defmt", derive(defmt::Format))]
    pub struct BiasRange {
        min_v: f32,
        max_v: f32,
    }

    impl BiasRange {
        /// Validates: both finite (`NotFinite`), `min_v < max_v`
        /// (`NotBelow`), and both within the voltages of code 0 and code MAX
        /// of `dac` (`OutsideConverterSpan`), so every voltage in the window
        /// has a code.
        pub fn new<const BITS: u32>(
            min_v: f32,
            max_v: f32,
            dac: &CodeScale<BITS>,
        ) -> Result<Self, CalibrationError> {
            let range = Self {
                min_v: finite(min_v, CalibrationField::MinVolts)?,
                max_v: finite(max_v, CalibrationField::MaxVolts)?,
            };
            if min_v >= max_v {
                return Err(CalibrationError::NotBelow {
                    lower: CalibrationField::MinVolts,
                    upper: CalibrationField::MaxVolts,
                });
            }
            range.check_within(dac)
        }

        /// Re-checks that the window fits `dac`, for glue code that receives a
        /// range built against another scale.
        pub fn check_within<const BITS: u32>(
            self,
            dac: &CodeScale<BITS>,
        ) -> Result<Self, CalibrationError> {
            if !dac.contains(self.min_v) {
                return Err(CalibrationError::OutsideConverterSpan(
                    CalibrationField::MinVolts,
                ));
            }
            if !dac.contains(self.max_v) {
                return Err(CalibrationError::OutsideConverterSpan(
                    CalibrationField::MaxVolts,
                ));
            }
            Ok(self)
        }

        /// Lowest allowed bias, V.
        pub fn min_v(&self) -> f32 {
            self.min_v
        }

        /// Highest allowed bias, V.
        pub fn max_v(&self) -> f32 {
            self.max_v
        }

        /// Whether `volts` is inside the window (inclusive). NaN is not.
        pub fn contains(&self, volts: f32) -> bool {
            volts >= self.min_v && volts <= self.max_v
        }
    }
}

mod io {
    use core::fmt::Debug;

    use super::calibration::BiasRange;
    use super::code::RangeEnd;

    /// Which measured signal an error concerns.
    #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
    #[cfg_attr(feature = "defmt", derive(defmt::Format))]
    pub enum Signal {
        /// Frequency shift from the PLL.
        DeltaF,
        /// Fast-axis position monitor.
        X,
        /// Slow-axis position monitor.
        Y,
    }

    /// Why an input sample could not be delivered.
    #[derive(Clone, Copy, Debug, PartialEq)]
    #[cfg_attr(feature = "defmt", derive(defmt::Format))]
    pub enum ReadError<E> {
        /// The converter or its bus failed.
        Converter(E),
        /// The converter returned an end code, so the true input may be
        /// beyond it; the sample must not be trusted as a measurement.
        Saturated {
            /// The signal that saturated.
            signal: Signal,
            /// The converter end hit, in voltage sense (with a negative
            /// calibration gain, `Low` volts is the high end in Hz or Å).
            end: RangeEnd,
            /// The end code's value in the signal's unit (Hz or Å).
            clipped: f32,
        },
    }

    /// Why a bias write was refused. Nothing was written to the DAC unless
    /// the variant is `Converter` (the bus failed mid-write).
    #[derive(Clone, Copy, Debug, PartialEq)]
    #[cfg_attr(feature = "defmt", derive(defmt::Format))]
    pub enum BiasError<E> {
        /// The DAC or its bus failed.
        Converter(E),
        /// The request was NaN.
        NotANumber,
        /// The request lies outside the configured safe window.
        OutsideSafeRange {
            /// What was asked for, V.
            requested_v: f32,
            /// The window that refused it.
            range: BiasRange,
        },
        /// The request is inside the safe window but the DAC cannot produce
        /// it. Unreachable when the window was validated against this DAC's
        /// scale; kept so an inconsistent configuration is reported, not
        /// clamped.
        Saturated(RangeEnd),
    }

    impl BiasRange {
        /// Checks a bias request against the window, for [`BiasOutput`]
        /// implementations.
        pub fn check<E>(&self, requested_v: f32) -> Result<f32, BiasError<E>> {
            if requested_v.is_nan() {
                Err(BiasError::NotANumber)
            } else if self.contains(requested_v) {
                Ok(requested_v)
            } else {
                Err(BiasError::OutsideSafeRange {
                    requested_v,
                    range: *self,
                })
            }
        }
    }

    /// Tip position, Å.
    #[derive(Clone, Copy, Debug, PartialEq)]
    #[cfg_attr(feature = "defmt", derive(defmt::Format))]
    pub struct Position {
        /// Fast-axis position, Å.
        pub x_angstrom: f32,
        /// Slow-axis position, Å.
        pub y_angstrom: f32,
    }

    /// Source of Δf samples.
    pub trait DeltaFInput {
        /// Converter or bus error.
        type Error: Debug;

        /// Acquires one Δf sample, Hz (converter code → V → Hz).
        fn read_delta_f(&mut self) -> Result<f32, ReadError<Self::Error>>;
    }

    /// Source of tip-position samples.
    pub trait PositionInput {
        /// Converter or bus error.
        type Error: Debug;

        /// Acquires one x/y sample, Å (codes → V → Å per axis).
        fn read_position(&mut self) -> Result<Position, ReadError<Self::Error>>;
    }

    /// Sink for the bias voltage Vb.
    pub trait BiasOutput {
        /// Converter or bus error.
        type Error: Debug;

        /// Sets Vb, V. Refuses (with an error, writing nothing) requests that
        /// are NaN or outside [`BiasOutput::bias_range`]; on success returns
        /// the voltage of the code actually written (the request quantised
        /// to one DAC LSB).
        fn write_bias(&mut self, volts: f32) -> Result<f32, BiasError<Self::Error>>;

        /// The safe window enforced by [`BiasOutput::write_bias`].
        fn bias_range(&self) -> BiasRange;
    }

    /// Everything the sample loop needs, called once per sample in the
    /// order `read_delta_f()`, `read_position()`, `write_bias(v)`.
    /// Implemented for every type that implements the three traits.
    pub trait AnalogFrontEnd: DeltaFInput + PositionInput + BiasOutput {}

    impl<T: DeltaFInput + PositionInput + BiasOutput> AnalogFrontEnd for T {}

    /// Combines an input side (Δf and position, often one multi-channel
    /// ADC) with a bias output into one [`AnalogFrontEnd`].
    #[derive(Debug)]
    pub struct FrontEnd<I, B> {
        /// Provides [`DeltaFInput`] and [`PositionInput`].
        pub inputs: I,
        /// Provides [`BiasOutput`].
        pub bias: B,
    }

    impl<I, B> FrontEnd<I, B> {
        /// Combines the two halves.
        pub const fn new(inputs: I, bias: B) -> Self {
            Self { inputs, bias }
        }
    }

    impl<I: DeltaFInput, B> DeltaFInput for FrontEnd<I, B> {
        type Error = I::Error;

        fn read_delta_f(&mut self) -> Result<f32, ReadError<Self::Error>> {
            self.inputs.read_delta_f()
        }
    }

    impl<I: PositionInput, B> PositionInput for FrontEnd<I, B> {
        type Error = I::Error;

        fn read_position(&mut self) -> Result<Position, ReadError<Self::Error>> {
            self.inputs.read_position()
        }
    }

    impl<I, B: BiasOutput> BiasOutput for FrontEnd<I, B> {
        type Error = B::Error;

        fn write_bias(&mut self, volts: f32) -> Result<f32, BiasError<Self::Error>> {
            self.bias.write_bias(volts)
        }

        fn bias_range(&self) -> BiasRange {
            self.bias.bias_range()
        }
    }
}

mod line {
    use super::calibration::{finite, CalibrationError, CalibrationField};

    /// Scan direction along the fast axis.
    #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
    #[cfg_attr(feature = "defmt", derive(defmt::Format))]
    pub enum Direction {
        /// x increasing.
        Forward,
        /// x decreasing.
        Backward,
    }

    impl Direction {
        /// The other direction.
        pub const fn reversed(self) -> Self {
            match self {
                Self::Forward => Self::Backward,
                Self::Backward => Self::Forward,
            }
        }
    }

    /// A new scan pass, reported by [`LineDetector::update`].
    #[derive(Clone, Copy, Debug, PartialEq)]
    #[cfg_attr(feature = "defmt", derive(defmt::Format))]
    pub struct PassStart {
        /// Direction of the pass that starts.
        pub direction: Direction,
        /// 0-based index of the pass (the first direction found is pass 0).
        pub index: u32,
        /// x where the pass began, Å: the turning point (the extreme x of the
        /// previous pass), or the first sample for pass 0. The detection
        /// itself happens later, once x has moved `hysteresis` away from it.
        pub from_angstrom: f32,
    }

    impl PassStart {
        /// Whether this pass begins a new scan line: by convention a line is
        /// a forward pass followed by its backward retrace.
        pub fn starts_line(&self) -> bool {
            self.direction == Direction::Forward
        }
    }

    /// Detects scan direction and pass transitions from the stream of measured
    /// x positions (pure logic, no hardware).
    ///
    /// A turn is declared only once x has moved back from the running extreme
    /// of the current pass by **more than `hysteresis_angstrom`**; likewise
    /// the first direction is declared once x has left the first sample by
    /// more than that. So position noise of peak-to-peak amplitude below the
    /// hysteresis never counts as a turn. Choose it a few times the x noise
    /// (peak-to-peak, Å) and well below the scan line length; the cost is
    /// that a turn is reported `hysteresis_angstrom` of travel late
    /// ([`PassStart::from_angstrom`] gives the true turning point).
    #[derive(Clone, Copy, Debug, PartialEq)]
    #[cfg_attr(feature = "defmt", derive(defmt::Format))]
    pub struct LineDetector {
        hysteresis_angstrom: f32,
        state: State,
        passes: u32,
    }

    #[derive(Clone, Copy, Debug, PartialEq)]
    #[cfg_attr(feature = "defmt", derive(defmt::Format))]
    enum State {
        /// No finite sample yet.
        Empty,
        /// Direction unknown; first finite sample, Å.
        Undecided { start: f32 },
        /// Moving in `direction`; `extreme` is the furthest x reached in it, Å.
        Moving { direction: Direction, extreme: f32 },
    }

    impl LineDetector {
        /// A detector with the given hysteresis, Å. Errors: `NotFinite` or
        /// `NotPositive` naming `HysteresisAngstrom`.
        pub fn new(hysteresis_angstrom: f32) -> Result<Self, CalibrationError> {
            if finite(hysteresis_angstrom, CalibrationField::HysteresisAngstrom)? <= 0.0 {
                return Err(CalibrationError::NotPositive(
                    CalibrationField::HysteresisAngstrom,
                ));
            }
            Ok(Self {
                hysteresis_angstrom,
                state: State::Empty,
                passes: 0,
            })
        }

        /// The hysteresis, Å.
        pub fn hysteresis_angstrom(&self) -> f32 {
            self.hysteresis_angstrom
        }

        /// Current direction, or `None` until the first pass is detected.
        pub fn direction(&self) -> Option<Direction> {
            match self.state {
                State::Moving { direction, .. } => Some(direction),
                State::Empty | State::Undecided { .. } => None,
            }
        }

        /// Number of passes started so far (0 until a direction is known).
        pub fn pass_count(&self) -> u32 {
            self.passes
        }

        /// Forgets all history (e.g. when a new frame is started elsewhere).
        pub fn reset(&mut self) {
            self.state = State::Empty;
            self.passes = 0;
        }

        /// Feeds one measured x sample, Å; returns the pass that starts with
        /// it, if any. Non-finite samples are ignored (they carry no position).
        pub fn update(&mut self, x_angstrom: f32) -> Option<PassStart> {
            if !x_angstrom.is_finite() {
                return None;
            }
            let h = self.hysteresis_angstrom;
            match self.state {
                State::Empty => {
                    self.state = State::Undecided { start: x_angstrom };
                    None
                }
                State::Undecided { start } => {
                    let direction = if x_angstrom - start > h {
                        Direction::Forward
                    } else if start - x_angstrom > h {
                        Direction::Backward
                    } else {
                        return None;
                    };
                    Some(self.start_pass(direction, start, x_angstrom))
                }
                State::Moving { direction, extreme } => {
                    let (further, retreat) = match direction {
                        Direction::Forward => (x_angstrom > extreme, extreme - x_angstrom),
                        Direction::Backward => (x_angstrom < extreme, x_angstrom - extreme),
                    };
                    if further {
                        self.state = State::Moving {
                            direction,
                            extreme: x_angstrom,
                        };
                        None
                    } else if retreat > h {
                        Some(self.start_pass(direction.reversed(), extreme, x_angstrom))
                    } else {
                        None
                    }
                }
            }
        }

        fn start_pass(&mut self, direction: Direction, from: f32, now: f32) -> PassStart {
            let index = self.passes;
            self.passes = self.passes.saturating_add(1);
            self.state = State::Moving {
                direction,
                extreme: now,
            };
            PassStart {
                direction,
                index,
                from_angstrom: from,
            }
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::float_cmp)]
mod tests {
    extern crate std;

    use super::*;
    use proptest::prelude::*;

    type Code20 = Code<20>;
    type Code16 = Code<16>;

    fn ads_bipolar_10v24() -> CodeScale<16> {
        CodeScale::bipolar(10.24).unwrap()
    }

    fn ad5791_10v() -> CodeScale<20> {
        CodeScale::from_end_codes(-10.0, 10.0).unwrap()
    }

    fn saturated<const B: u32>(nearest: Code<B>, end: RangeEnd) -> Result<Code<B>, ToCodeError<B>> {
        Err(ToCodeError::Saturated(Saturated { nearest, end }))
    }

    // ---- Code -------------------------------------------------------------

    #[test]
    fn code_constants_follow_width() {
        assert_eq!(Code16::MAX.raw(), 0xFFFF);
        assert_eq!(Code16::MID.raw(), 0x8000);
        assert_eq!(Code20::MAX.raw(), 0xF_FFFF);
        assert_eq!(Code20::WIDTH, 20);
        assert_eq!(Code20::from_raw(0x10_0000), None);
        assert_eq!(Code20::from_raw(0xF_FFFF), Some(Code20::MAX));
        assert_eq!(Code20::from_low_bits(0x9F_FFFF), Code20::MAX);
        assert_eq!(Code16::MIN.range_end(), Some(RangeEnd::Low));
        assert_eq!(Code16::MAX.range_end(), Some(RangeEnd::High));
        assert_eq!(Code16::MID.range_end(), None);
    }

    // ---- half-open span (ADS8688 ±10.24 V) ---------------------------------

    #[test]
    fn half_open_lsb_and_ends() {
        let s = ads_bipolar_10v24();
        assert_eq!(s.volts_per_lsb(), 312.5e-6);
        assert_eq!(s.min_volts(), -10.24);
        assert_eq!(s.max_volts(), 10.24 - 312.5e-6);
    }

    #[test]
    fn half_open_zero_is_midscale() {
        let s = ads_bipolar_10v24();
        assert_eq!(s.to_code(0.0), Ok(Code16::MID));
        assert_eq!(s.to_volts(Code16::MID), 0.0);
    }

    #[test]
    fn half_open_one_lsb() {
        let s = ads_bipolar_10v24();
        let one = Code16::from_raw(0x8001).unwrap();
        assert_eq!(s.to_code(312.5e-6), Ok(one));
        assert_eq!(s.to_volts(one), 312.5e-6);
        assert_eq!(s.to_code(-312.5e-6), Ok(Code16::from_raw(0x7FFF).unwrap()));
        // 0.4 LSB rounds down, 0.6 LSB rounds up.
        assert_eq!(s.to_code(0.4 * 312.5e-6), Ok(Code16::MID));
        assert_eq!(s.to_code(0.6 * 312.5e-6), Ok(one));
    }

    #[test]
    fn half_open_full_scale() {
        let s = ads_bipolar_10v24();
        assert_eq!(s.to_code(-10.24), Ok(Code16::MIN));
        assert_eq!(s.to_code(10.24 - 312.5e-6), Ok(Code16::MAX));
        // +10.24 V itself is one LSB above the top code: saturates, reported.
        assert_eq!(s.to_code(10.24), saturated(Code16::MAX, RangeEnd::High));
    }

    #[test]
    fn half_open_beyond_full_scale_both_directions() {
        let s = ads_bipolar_10v24();
        assert_eq!(s.to_code(10.5), saturated(Code16::MAX, RangeEnd::High));
        assert_eq!(s.to_code(-10.5), saturated(Code16::MIN, RangeEnd::Low));
        // Within half an LSB below code 0 still rounds to code 0; beyond is saturation.
        assert_eq!(s.to_code(-10.24 - 0.4 * 312.5e-6), Ok(Code16::MIN));
        assert_eq!(
            s.to_code(-10.24 - 0.6 * 312.5e-6),
            saturated(Code16::MIN, RangeEnd::Low)
        );
    }

    #[test]
    fn non_finite_volts() {
        let s = ads_bipolar_10v24();
        assert_eq!(s.to_code(f32::NAN), Err(ToCodeError::NotANumber));
        assert_eq!(
            s.to_code(f32::INFINITY),
            saturated(Code16::MAX, RangeEnd::High)
        );
        assert_eq!(
            s.to_code(f32::NEG_INFINITY),
            saturated(Code16::MIN, RangeEnd::Low)
        );
        let d = ad5791_10v();
        assert_eq!(d.to_code(f32::NAN), Err(ToCodeError::NotANumber));
        assert_eq!(
            d.to_code(f32::INFINITY),
            saturated(Code20::MAX, RangeEnd::High)
        );
        assert_eq!(
            d.to_code(f32::NEG_INFINITY),
            saturated(Code20::MIN, RangeEnd::Low)
        );
    }

    #[test]
    fn checked_volts_flags_end_codes() {
        let s = ads_bipolar_10v24();
        assert_eq!(
            s.to_volts_checked(Code16::MAX),
            Err(Saturated {
                nearest: 10.24 - 312.5e-6,
                end: RangeEnd::High
            })
        );
        assert_eq!(
            s.to_volts_checked(Code16::MIN),
            Err(Saturated {
                nearest: -10.24,
                end: RangeEnd::Low
            })
        );
        assert_eq!(
            s.to_volts_checked(Code16::from_raw(1).unwrap()),
            Ok(-10.24 + 312.5e-6)
        );
    }

    #[test]
    fn unipolar_and_narrow_spans() {
        let uni = CodeScale::<16>::from_half_open_span(0.0, 5.12).unwrap();
        assert_eq!(uni.to_code(0.0), Ok(Code16::MIN));
        assert_eq!(uni.volts_per_lsb(), 78.125e-6);
        assert_eq!(uni.to_code(-0.001), saturated(Code16::MIN, RangeEnd::Low));
        let five = CodeScale::<16>::bipolar(5.0).unwrap();
        assert_eq!(five.to_code(2.5), Ok(Code16::from_raw(0xC000).unwrap()));
    }

    // ---- end-code span (AD5791 ±10 V refs) --------------------------------

    #[test]
    fn end_codes_hit_references_exactly() {
        let d = ad5791_10v();
        assert_eq!(d.to_code(-10.0), Ok(Code20::MIN));
        assert_eq!(d.to_code(10.0), Ok(Code20::MAX));
        assert_eq!(d.to_volts(Code20::MIN), -10.0);
        assert_eq!(d.to_volts(Code20::MAX), 10.0);
        assert_eq!(d.max_volts(), 10.0);
    }

    #[test]
    fn end_codes_zero_and_one_lsb() {
        let d = ad5791_10v();
        let lsb = 20.0 / f64::from(0xF_FFFFu32);
        assert!((f64::from(d.volts_per_lsb()) - lsb).abs() < 1e-12);
        // 0 V lies half-way between 0x7FFFF and 0x80000 (±0.5 LSB away):
        // either neighbour is a correct nearest code.
        let zero = d.to_code(0.0).unwrap().raw();
        assert!(zero == 0x7_FFFF || zero == 0x8_0000, "{zero:#x}");
        let one_lsb_up = (-10.0 + lsb * 524_289.0) as f32;
        assert_eq!(
            d.to_code(one_lsb_up),
            Ok(Code20::from_raw(0x8_0001).unwrap())
        );
        assert_eq!(
            d.to_code(10.0 + 0.6 * lsb as f32),
            saturated(Code20::MAX, RangeEnd::High)
        );
        assert_eq!(
            d.to_code(-10.0 - 0.6 * lsb as f32),
            saturated(Code20::MIN, RangeEnd::Low)
        );
        assert_eq!(d.to_code(12.0), saturated(Code20::MAX, RangeEnd::High));
        assert_eq!(d.to_code(-12.0), saturated(Code20::MIN, RangeEnd::Low));
    }

    #[test]
    fn scale_construction_names_bad_field() {
        use CalibrationError::*;
        use CalibrationField::*;
        assert_eq!(
            CodeScale::<16>::bipolar(f32::NAN),
            Err(NotFinite(SpanLowVolts))
        );
        assert_eq!(
            CodeScale::<16>::from_half_open_span(0.0, f32::INFINITY),
            Err(NotFinite(SpanHighVolts))
        );
        assert_eq!(
            CodeScale::<16>::from_end_codes(1.0, 1.0),
            Err(NotBelow {
                lower: SpanLowVolts,
                upper: SpanHighVolts
            })
        );
        assert!(CodeScale::<16>::bipolar(-1.0).is_err());
    }

    fn round_trip_error_ok<const B: u32>(s: &CodeScale<B>, v: f32) -> bool {
        let back = s.to_volts(s.to_code(v).unwrap());
        let err = f64::from((back - v).abs());
        // Half an LSB, plus the f32 rounding of the returned voltage itself.
        err <= 0.5 * f64::from(s.volts_per_lsb())
            + f64::from(f32::EPSILON) * f64::from(v.abs().max(back.abs()))
    }

    proptest! {
        #[test]
        fn round_trip_20bit_within_half_lsb(v in -10.0f32..=10.0f32) {
            prop_assert!(round_trip_error_ok(&ad5791_10v(), v));
        }

        #[test]
        fn round_trip_16bit_within_half_lsb(v in -10.24f32..(10.24 - 312.5e-6)) {
            prop_assert!(round_trip_error_ok(&ads_bipolar_10v24(), v));
        }

        #[test]
        fn round_trip_unipolar_within_half_lsb(v in 0.0f32..(10.24 - 156.25e-6)) {
            let s = CodeScale::<16>::from_half_open_span(0.0, 10.24).unwrap();
            prop_assert!(round_trip_error_ok(&s, v));
        }

        #[test]
        fn code_volts_code_is_identity(raw in 0u32..=0xF_FFFF) {
            let d = ad5791_10v();
            let code = Code20::from_raw(raw).unwrap();
            prop_assert_eq!(d.to_code(d.to_volts(code)), Ok(code));
        }

        #[test]
        fn outside_span_always_reported(v in prop::num::f32::ANY) {
            let d = ad5791_10v();
            match d.to_code(v) {
                Ok(c) => prop_assert!((d.to_volts(c) - v).abs() <= d.volts_per_lsb()),
                Err(ToCodeError::NotANumber) => prop_assert!(v.is_nan()),
                Err(ToCodeError::Saturated(s)) => match s.end {
                    RangeEnd::High => prop_assert!(v > 10.0 && s.nearest == Code20::MAX),
                    RangeEnd::Low => prop_assert!(v < -10.0 && s.nearest == Code20::MIN),
                },
            }
        }
    }

    // ---- calibrations ----------------------------------------------------

    #[test]
    fn delta_f_calibration() {
        let c = DeltaFCalibration::new(10.0, -2.0).unwrap();
        assert_eq!(c.hz(1.5), 13.0);
        assert_eq!(
            DeltaFCalibration::new(0.0, 0.0),
            Err(CalibrationError::Zero(CalibrationField::HzPerVolt))
        );
        assert_eq!(
            DeltaFCalibration::new(f32::NAN, 0.0),
            Err(CalibrationError::NotFinite(CalibrationField::HzPerVolt))
        );
        assert_eq!(
            DeltaFCalibration::new(1.0, f32::INFINITY),
            Err(CalibrationError::NotFinite(CalibrationField::OffsetHz))
        );
    }

    #[test]
    fn axis_calibration() {
        let c = AxisCalibration::new(-100.0, 5.0).unwrap();
        assert_eq!(c.angstrom(0.5), -45.0);
        assert_eq!(
            AxisCalibration::new(0.0, 0.0),
            Err(CalibrationError::Zero(CalibrationField::AngstromPerVolt))
        );
        assert_eq!(
            AxisCalibration::new(1.0, f32::NAN),
            Err(CalibrationError::NotFinite(
                CalibrationField::OffsetAngstrom
            ))
        );
    }

    #[test]
    fn bias_range_validation() {
        use CalibrationError::*;
        use CalibrationField::*;
        let d = ad5791_10v();
        let r = BiasRange::new(-2.0, 2.0, &d).unwrap();
        assert!(
            r.contains(2.0) && r.contains(-2.0) && !r.contains(2.0001) && !r.contains(f32::NAN)
        );
        assert!(BiasRange::new(-10.0, 10.0, &d).is_ok());
        assert_eq!(BiasRange::new(f32::NAN, 1.0, &d), Err(NotFinite(MinVolts)));
        assert_eq!(
            BiasRange::new(0.0, f32::INFINITY, &d),
            Err(NotFinite(MaxVolts))
        );
        assert_eq!(
            BiasRange::new(1.0, 1.0, &d),
            Err(NotBelow {
                lower: MinVolts,
                upper: MaxVolts
            })
        );
        assert_eq!(
            BiasRange::new(-10.5, 1.0, &d),
            Err(OutsideConverterSpan(MinVolts))
        );
        assert_eq!(
            BiasRange::new(-1.0, 10.5, &d),
            Err(OutsideConverterSpan(MaxVolts))
        );
    }

    #[test]
    fn bias_range_check_refuses_instead_of_clamping() {
        let r = BiasRange::new(-1.0, 1.0, &ad5791_10v()).unwrap();
        assert_eq!(r.check::<()>(0.5), Ok(0.5));
        assert_eq!(r.check::<()>(f32::NAN), Err(BiasError::NotANumber));
        assert_eq!(
            r.check::<()>(1.5),
            Err(BiasError::OutsideSafeRange {
                requested_v: 1.5,
                range: r
            })
        );
        assert!(r.check::<()>(f32::NEG_INFINITY).is_err());
    }

    // ---- line detector ---------------------------------------------------

    fn feed(d: &mut LineDetector, xs: &[f32]) -> std::vec::Vec<PassStart> {
        xs.iter().filter_map(|&x| d.update(x)).collect()
    }

    #[test]
    fn line_detector_rejects_bad_hysteresis() {
        use CalibrationError::*;
        use CalibrationField::HysteresisAngstrom;
        assert_eq!(LineDetector::new(0.0), Err(NotPositive(HysteresisAngstrom)));
        assert_eq!(
            LineDetector::new(-1.0),
            Err(NotPositive(HysteresisAngstrom))
        );
        assert_eq!(
            LineDetector::new(f32::NAN),
            Err(NotFinite(HysteresisAngstrom))
        );
    }

    #[test]
    fn line_detector_finds_first_direction_after_hysteresis() {
        let mut d = LineDetector::new(1.0).unwrap();
        assert_eq!(feed(&mut d, &[0.0, 0.5, 1.0]), []);
        assert_eq!(d.direction(), None);
        assert_eq!(d.pass_count(), 0);
        let events = feed(&mut d, &[1.01]);
        assert_eq!(
            events,
            [PassStart {
                direction: Direction::Forward,
                index: 0,
                from_angstrom: 0.0
            }]
        );
        assert!(events[0].starts_line());
        assert_eq!(d.direction(), Some(Direction::Forward));
        assert_eq!(d.pass_count(), 1);
    }

    #[test]
    fn line_detector_noise_below_hysteresis_is_not_a_turn() {
        let mut d = LineDetector::new(1.0).unwrap();
        feed(&mut d, &[0.0, 5.0]);
        // Forward ramp with ±0.45 Å dither (0.9 Å peak-to-peak < 1 Å).
        let noisy: std::vec::Vec<f32> = (0..200)
            .map(|i| 5.0 + 0.1 * i as f32 + if i % 2 == 0 { 0.45 } else { -0.45 })
            .collect();
        assert_eq!(feed(&mut d, &noisy), []);
        assert_eq!(d.pass_count(), 1);
        assert_eq!(d.direction(), Some(Direction::Forward));
    }

    #[test]
    fn line_detector_counts_turns_and_reports_turning_points() {
        let mut d = LineDetector::new(2.0).unwrap();
        let mut xs = std::vec::Vec::new();
        for _line in 0..3 {
            xs.extend((0..=100).map(|i| i as f32)); // forward 0 → 100 Å
            xs.extend((0..100).rev().map(|i| i as f32)); // backward 99 → 0 Å
        }
        let events = feed(&mut d, &xs);
        let dirs: std::vec::Vec<Direction> = events.iter().map(|e| e.direction).collect();
        use Direction::*;
        assert_eq!(
            dirs,
            [Forward, Backward, Forward, Backward, Forward, Backward]
        );
        assert_eq!(
            events.iter().map(|e| e.index).collect::<std::vec::Vec<_>>(),
            [0, 1, 2, 3, 4, 5]
        );
        assert_eq!(events[1].from_angstrom, 100.0);
        assert_eq!(events[2].from_angstrom, 0.0);
        assert_eq!(events.iter().filter(|e| e.starts_line()).count(), 3);
        assert_eq!(d.pass_count(), 6);
    }

    #[test]
    fn line_detector_backward_start_nan_and_reset() {
        let mut d = LineDetector::new(1.0).unwrap();
        assert_eq!(d.update(f32::NAN), None);
        assert_eq!(feed(&mut d, &[10.0, f32::INFINITY, 8.5]).len(), 1);
        assert_eq!(d.direction(), Some(Direction::Backward));
        d.reset();
        assert_eq!(d.direction(), None);
        assert_eq!(d.pass_count(), 0);
    }

    #[test]
    fn line_detector_reversal_of_exactly_hysteresis_is_not_a_turn() {
        let mut d = LineDetector::new(1.0).unwrap();
        feed(&mut d, &[0.0, 2.0, 4.0]);
        assert_eq!(d.update(3.0), None);
        assert!(d.update(2.99).is_some());
    }
}
