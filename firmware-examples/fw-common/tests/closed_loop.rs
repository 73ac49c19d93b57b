//! The firmware's closed loop on the host: the same code the QEMU images
//! run (sqdm-hal's SampleLoop on the emulated front end), judged by the
//! same self-check bounds.

use fw_common::config::Variant;
use fw_common::emulation::{ScanLoop, SetupError};
use fw_common::geometry::TOTAL_SAMPLES;
use fw_common::map;
use fw_common::selfcheck::{map_error, MapError, BOUNDS};
use sqdm_core::{Fx, Problem, Real};
use sqdm_hal::sample_loop::{Mode, NoDeadline};

fn run<T: Real>(variant: Variant) -> (MapError, MapError, ScanLoop<T>) {
    let mut l = ScanLoop::<T>::new(variant).expect("parameters");
    let mut n = 0;
    while l.tick(&mut NoDeadline, &mut ()).is_some() {
        n += 1;
    }
    assert_eq!(n, TOTAL_SAMPLES);
    let img = l.image();
    let vb = map_error(&img, &map::EXPECTED_VB);
    let mut phi = img;
    for v in phi.iter_mut().flatten() {
        *v = map::VMIN_REF - (*v - map::STC_OFFSET_FIRST);
    }
    let phi = map_error(&phi, &map::PHI_MEAN);
    println!(
        "{variant:?} {}: vb {vb:?}\n  phi {phi:?}\n  mode {:?} counters {:?}",
        core::any::type_name::<T>(),
        l.mode(),
        l.counters()
    );
    (vb, phi, l)
}

fn nominal<T: Real>() {
    let (vb, phi, l) = run::<T>(Variant::Nominal);
    assert_eq!(l.mode(), Mode::Running);
    assert_eq!(l.counters().holds, 0);
    assert!(vb.rms <= BOUNDS.vb_rms && vb.max <= BOUNDS.vb_max, "{vb:?}");
    // Φ* error = −(Vb error) + STC systematic error (triangle inequality).
    let (sys_rms, sys_max) = map::PHI_STC_SYSTEMATIC;
    assert!(phi.rms <= vb.rms + sys_rms + 1e-6, "{phi:?}");
    assert!(phi.max <= vb.max + sys_max + 1e-6, "{phi:?}");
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
fn too_high_gain_fails_the_check() {
    let (vb, _, _) = run::<f32>(Variant::GainTooHigh);
    assert!(vb.rms > 10.0 * BOUNDS.vb_rms, "{vb:?}");
}

#[test]
fn wrong_sign_is_rejected() {
    let Err(SetupError::Param(e)) = ScanLoop::<f32>::new(Variant::WrongSign) else {
        panic!("accepted");
    };
    assert_eq!((e.field, e.problem), ("stc.gain", Problem::WrongGainSign));
}
