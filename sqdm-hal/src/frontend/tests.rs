//! Unit tests of the front-end types.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::float_cmp)]

extern crate std;

use super::*;
use proptest::prelude::*;
use sqdm_core::Direction;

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
    assert!(r.contains(2.0) && r.contains(-2.0) && !r.contains(2.0001) && !r.contains(f32::NAN));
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
