//! The traits the sample loop calls once per sample, and their errors.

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
