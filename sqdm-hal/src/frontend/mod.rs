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

pub use calibration::{AxisCalibration, BiasRange, DeltaFCalibration, PositionCalibration};
pub use code::{Code, CodeScale, RangeEnd, Saturated, ToCodeError};
pub use error::{CalibrationError, CalibrationField};
pub use io::{
    AnalogFrontEnd, BiasError, BiasOutput, DeltaFInput, FrontEnd, Position, PositionInput,
    ReadError, Signal,
};
pub use line::{LineDetector, PassStart, DEFAULT_HYSTERESIS_ANGSTROM};

mod calibration;
mod code;
mod error;
mod io;
mod line;

#[cfg(test)]
mod tests;
