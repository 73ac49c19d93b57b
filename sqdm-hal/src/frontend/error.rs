//! Why a calibration or converter configuration was rejected, and which
//! field it was: shared by the calibrations ([`super::calibration`]) and
//! the converter code scales ([`super::code`]), so neither depends on the
//! other for it.

/// Names a calibration or configuration field, so an error says which
/// number was wrong.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum CalibrationField {
    /// [`DeltaFCalibration`](super::DeltaFCalibration) gain, Hz/V.
    HzPerVolt,
    /// [`DeltaFCalibration`](super::DeltaFCalibration) offset, Hz.
    OffsetHz,
    /// [`AxisCalibration`](super::AxisCalibration) gain, Å/V.
    AngstromPerVolt,
    /// [`AxisCalibration`](super::AxisCalibration) offset, Å.
    OffsetAngstrom,
    /// [`BiasRange`](super::BiasRange) lower limit, V.
    MinVolts,
    /// [`BiasRange`](super::BiasRange) upper limit, V.
    MaxVolts,
    /// Lower end of a [`CodeScale`](super::CodeScale) span, V.
    SpanLowVolts,
    /// Upper end of a [`CodeScale`](super::CodeScale) span, V.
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

/// `value` if finite, else `NotFinite(field)`.
pub(crate) fn finite(value: f32, field: CalibrationField) -> Result<f32, CalibrationError> {
    if value.is_finite() {
        Ok(value)
    } else {
        Err(CalibrationError::NotFinite(field))
    }
}
