//! The firmware's closed loop on the host: the same code the QEMU images
//! run (sqdm-hal's SampleLoop on the emulated front end), judged by the
//! same self-check bounds.

use fw_common::config::{self, Variant};
use fw_common::emulation::{ScanLoop, SetupError};
use fw_common::geometry::{TOTAL_SAMPLES, V0_NEG};
use fw_common::map;
use fw_common::selfcheck::{map_error, MapError, BOUNDS};
use sqdm_core::{ControllerParams, FeedbackParams, Fx, Problem, Real, TrackerParams};
use sqdm_hal::sample_loop::{Mode, NoDeadline};

fn run_params<T: Real>(name: &str, params: &ControllerParams) -> (MapError, MapError, ScanLoop<T>) {
    let mut l = ScanLoop::<T>::with_params(params).expect("parameters");
    let mut n = 0;
    while l.tick(&mut NoDeadline, &mut ()).is_some() {
        n += 1;
    }
    assert_eq!(n, TOTAL_SAMPLES);
    let img = l.image();
    let vb = map_error(&img, &map::EXPECTED_VB);
    let mut phi = img;
    for v in phi.iter_mut().flatten() {
        *v = V0_NEG - (*v - map::OP_OFFSET);
    }
    let phi = map_error(&phi, &map::PHI_MEAN);
    println!(
        "{name} {}: vb rms {:.4} mV max {:.4} mV ({vb:?})\n  phi {phi:?}\n  mode {:?} counters {:?}",
        core::any::type_name::<T>(),
        vb.rms * 1e3,
        vb.max * 1e3,
        l.mode(),
        l.counters()
    );
    (vb, phi, l)
}

fn run<T: Real>(variant: Variant) -> (MapError, MapError, ScanLoop<T>) {
    run_params(&format!("{variant:?}"), &config::controller_params(variant))
}

fn nominal<T: Real>() -> MapError {
    let (vb, phi, l) = run::<T>(Variant::Nominal);
    assert_eq!(l.mode(), Mode::Running);
    assert_eq!(l.counters().holds, 0);
    assert!(vb.rms <= BOUNDS.vb_rms && vb.max <= BOUNDS.vb_max, "{vb:?}");
    // The tracker's bias stands for the dip parameter: the Φ* image error
    // is the Vb error with the sign flipped (up to f32 rounding).
    assert!((phi.rms - vb.rms).abs() < 1e-6, "{phi:?} vs {vb:?}");
    assert!((phi.mean + vb.mean).abs() < 1e-6, "{phi:?} vs {vb:?}");
    vb
}

#[test]
fn nominal_f32_image_within_bounds() {
    nominal::<f32>();
}

#[test]
fn nominal_fixed_point_image_within_bounds() {
    nominal::<Fx>();
}

#[test]
fn the_loop_starts_at_the_build_time_operating_point() {
    let l = ScanLoop::<f32>::new(Variant::Nominal).expect("parameters");
    let op = l.controller().operating_point();
    assert_eq!(op.bias.to_bits(), map::OP_BIAS.to_bits());
    assert_eq!(op.image.offset().to_bits(), map::OP_OFFSET.to_bits());
    assert_eq!(l.sample_loop().vb().to_bits(), map::OP_BIAS.to_bits());
}

#[test]
fn the_pll_model_too_slow_fails_the_check() {
    let (vb, _, _) = run::<f32>(Variant::PllModelTooSlow);
    assert!(vb.rms > 10.0 * BOUNDS.vb_rms, "{vb:?}");
}

fn tracker_with(f: impl Fn(&mut TrackerParams)) -> ControllerParams {
    let mut p = config::controller_params(Variant::Nominal);
    if let FeedbackParams::Tracker(t) = &mut p.feedback {
        f(t);
    }
    p
}

#[test]
fn no_accepted_bandwidth_is_unstable() {
    // Why `broken-params` mis-sets the PLL model and not λ: the linearised
    // loop is stable up to λ ≈ 330 s⁻¹, TwoDof::new accepts λ ≤ 0.2/Ts.
    // Fixed bandwidths (the adaptive one off), then the adaptive one
    // between the widest bounds accepted.
    let fixed = |bandwidth: f32| {
        tracker_with(move |t| {
            t.bandwidth = bandwidth;
            t.adaptive = None;
        })
    };
    let widest = tracker_with(|t| {
        t.bandwidth = 40.0;
        if let Some(a) = &mut t.adaptive {
            a.bandwidth_min = 1.0;
        }
    });
    let cases = [5.0, 10.0, 20.0, 30.0, 40.0]
        .map(|b| (format!("bandwidth {b}"), fixed(b)))
        .into_iter()
        .chain([("adaptive 1 … 40".to_string(), widest)]);
    for (name, params) in cases {
        let bandwidth = &name;
        let (vb, _, l) = run_params::<f32>(&name, &params);
        assert_eq!(l.mode(), Mode::Running);
        assert_eq!(l.counters().holds, 0);
        // Stable: the bias stays within a few dip widths' worth of mV.
        assert!(vb.max < 2e-3, "bandwidth {bandwidth}: {vb:?}");
    }
    let e = ScanLoop::<f32>::with_params(&tracker_with(|t| t.bandwidth = 40.1));
    assert!(
        matches!(e, Err(SetupError::Param(ref p)) if p.field == "tracker.bandwidth"),
        "40.1 s⁻¹ accepted"
    );
}

#[test]
fn the_bounds_fail_without_feedforward() {
    let mut p = config::controller_params(Variant::Nominal);
    p.feedforward.engage_after_passes = u16::MAX;
    let (vb, _, _) = run_params::<f32>("feedforward never engages", &p);
    assert!(vb.rms > BOUNDS.vb_rms && vb.max > BOUNDS.vb_max, "{vb:?}");
}

#[test]
fn outer_slope_is_rejected() {
    let Err(SetupError::Param(e)) = ScanLoop::<f32>::new(Variant::OuterSlope) else {
        panic!("accepted");
    };
    assert_eq!(
        (e.field, e.problem),
        ("tracker.offset_widths", Problem::OuterSlope)
    );
}
