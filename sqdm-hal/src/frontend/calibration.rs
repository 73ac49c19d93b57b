//! Validated plain-data calibrations: Δf and position scales, the safe bias window.

use super::code::CodeScale;
use super::error::{finite, CalibrationError, CalibrationField};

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
