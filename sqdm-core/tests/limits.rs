//! Property tests: whatever the inputs (NaN, ±inf, huge, random), the
//! output stays inside the configured safe range, moves no faster than the
//! slew limit, and a bad sample never reaches it.

use proptest::prelude::*;
use sqdm_core::feedforward::Direction;
use sqdm_core::num::Real;
use sqdm_core::*;

const N: usize = 64;

fn input() -> impl Strategy<Value = f32> {
    prop_oneof![
        4 => -3.0f32..3.0,
        1 => Just(f32::NAN),
        1 => Just(f32::INFINITY),
        1 => Just(f32::NEG_INFINITY),
        1 => any::<f32>(),
        1 => prop_oneof![Just(1e30f32), Just(-1e30f32), Just(f32::MAX), Just(f32::MIN)],
    ]
}

fn controller<T: Real>(esc: bool) -> TwoDof<T> {
    let dip = Dip::Negative;
    let feedback = if esc {
        // An aggressive gain so the clamps are exercised.
        FeedbackParams::Esc(EscParams {
            gain: 1.0,
            ..EscParams::paper(dip)
        })
    } else {
        FeedbackParams::Stc(StcParams {
            gain: 5.0,
            ..StcParams::paper(dip)
        })
    };
    let p = ControllerParams {
        ts: 5e-3,
        dip,
        feedback,
        feedforward: FeedforwardParams::per_pixel(600.0, 60, 3),
        limits: LimitParams {
            vb_min: -1.5,
            vb_max: -1.1,
            slew_rate: 2.0,
            delta_f_limit: 50.0,
        },
    };
    TwoDof::new(&p, &Spectrum::paper(), SpectrumParams::paper_positions(), N).unwrap()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

    #[test]
    fn output_is_clamped_slewed_and_faults_hold(
        esc in any::<bool>(),
        samples in proptest::collection::vec((input(), input(), any::<bool>(), any::<bool>()), 1..400),
    ) {
        let ctrl = controller(esc);
        let mut st = TwoDofState::<f32, N>::new(-1.3);
        let max_step = 2.0 * 5e-3 * 1.0001 + 1e-3 + 1e-6; // slew + dither amplitude
        let mut prev_vb = st.vb();
        let mut faulted = false;
        for (i, (df, x, turn, ff)) in samples.into_iter().enumerate() {
            if turn {
                ctrl.begin_pass(&mut st, if i % 2 == 0 { Direction::Forward } else { Direction::Backward });
            }
            ctrl.set_feedforward(&mut st, ff);
            let bad = !df.is_finite() || df.abs() > 50.0 || !x.is_finite();
            let o = ctrl.step(&mut st, df, x);
            prop_assert!(o.vb_mod.is_finite() && o.vb.is_finite());
            prop_assert!((-1.5..=-1.1).contains(&o.vb_mod), "vb_mod {}", o.vb_mod);
            prop_assert!((-1.5..=-1.1).contains(&o.vb), "vb {}", o.vb);
            prop_assert!((o.vb - prev_vb).abs() <= max_step, "slew {} -> {}", prev_vb, o.vb);
            faulted |= bad;
            if faulted {
                // Held at the last good bias, no dither, flag latched.
                prop_assert!(o.status.has(Status::HOLDING));
                prop_assert_eq!(o.vb_mod, prev_vb);
                prop_assert!(!st.faults().is_clear());
            }
            prev_vb = o.vb;
        }
    }

    #[test]
    fn clearing_faults_resumes_inside_the_range(values in proptest::collection::vec(input(), 1..100)) {
        let ctrl = controller(false);
        let mut st = TwoDofState::<f32, N>::new(-1.3);
        for v in values {
            let _ = ctrl.step(&mut st, v, 10.0);
            ctrl.clear_faults(&mut st);
            let o = ctrl.step(&mut st, -1.2, 10.0);
            prop_assert!(st.faults().is_clear());
            prop_assert!((-1.5..=-1.1).contains(&o.vb_mod));
        }
    }

    /// The same properties for the fixed-point loop fed raw f32 readings
    /// (a NaN must be a fault, not a zero): every product and conversion
    /// saturates, and the clamps hold.
    #[test]
    fn fixed_point_output_is_clamped_slewed_and_faults_hold(
        esc in any::<bool>(),
        samples in proptest::collection::vec((input(), input(), any::<bool>(), any::<bool>()), 1..400),
    ) {
        let ctrl = controller::<Fx>(esc);
        let mut st = TwoDofState::<Fx, N>::new(Fx::from_f32(-1.3));
        let max_step = 2.0 * 5e-3 * 1.0001 + 1e-3 + 1e-6;
        let (lo, hi) = (Fx::from_f32(-1.5), Fx::from_f32(-1.1));
        let mut prev_vb = st.vb();
        let mut faulted = false;
        for (i, (df, x, turn, ff)) in samples.into_iter().enumerate() {
            if turn {
                ctrl.begin_pass(&mut st, if i % 2 == 0 { Direction::Forward } else { Direction::Backward });
            }
            ctrl.set_feedforward(&mut st, ff);
            let bad = !df.is_finite() || df.abs() > 50.0 || !x.is_finite();
            let o = ctrl.step_f32(&mut st, df, x);
            prop_assert!(lo <= o.vb_mod && o.vb_mod <= hi, "vb_mod {}", o.vb_mod);
            prop_assert!(lo <= o.vb && o.vb <= hi, "vb {}", o.vb);
            prop_assert!((o.vb - prev_vb).abs_val().to_f32() <= max_step, "slew {} -> {}", prev_vb, o.vb);
            faulted |= bad;
            if faulted {
                prop_assert!(o.status.has(Status::HOLDING));
                prop_assert_eq!(o.vb_mod, prev_vb);
                prop_assert!(!st.faults().is_clear());
            }
            prev_vb = o.vb;
        }
    }
}
