//! A feedforward turn budget too small for the scanner's pass, on the
//! emulated board through the link: the board counts each turn the next
//! pass found unfinished (`Counters::late_turns`), and `record` reports
//! them (`late_turns` in `sqdm ctl record`'s JSON, with a warning). The
//! independent rule is sqdm-core's `FeedforwardParams::turn_samples`
//! against the pass's samples; a budget that fits, or a turn at once,
//! counts none. (At 40 samples per pass the recorder's lead-in check
//! used to take the last pass of line 0, which carries a sample of line
//! 1's y, for the scanner leaving its first line, and refused the
//! recording; see `first_pass_off_the_first_line`.)
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::Duration;

use sqdm_host::link::{Client, EmulatedBoard, EmulatorConfig, Pace};
use sqdm_host::sim::sample::BuiltIn;

mod common;
use common::set_up_and_record;

#[test]
fn a_turn_budget_too_small_for_the_pass_is_counted_and_reported() {
    // 40 px per line, 0.2 s per pass: 40 samples; the tracker's own
    // feedforward, the predictor, works 2 × 40 bins per turn.
    let (pixels, pass_s) = (40u16, 0.2f32);
    for budget in [0u16, 8, 1] {
        let cfg = EmulatorConfig::small(BuiltIn::Flat, pixels, pass_s, Pace::Speedup(5.0)).unwrap();
        let mut board = EmulatedBoard::start(cfg).unwrap();
        let mut c = Client::connect(Box::new(board.connect_in_process())).unwrap();
        let mut params = c.get_params().unwrap();
        params.controller.feedforward.turn_bins_per_sample = budget;
        let ff = params.controller.feedforward;
        let late = ff.turn_samples() > (pass_s / params.controller.ts).round() as u32;
        assert_eq!(late, budget == 1, "budget {budget}: the cases as meant");
        let dir =
            std::env::temp_dir().join(format!("sqdm-turn-budget-{budget}-{}", std::process::id()));
        let rec = set_up_and_record(&mut c, params, &dir, 6, 0, Duration::from_secs(60)).unwrap();
        let _ = std::fs::remove_dir_all(&dir);
        let s = c.status().unwrap();
        if late {
            // Every pass start after the first two found its turn pending
            // (the first ends no pass, the second begins the first turn).
            assert_eq!(
                s.counters.late_turns,
                s.counters.passes - 2,
                "{:?}",
                s.counters
            );
            // The recording saw most of its own 12 passes' turns late.
            assert!(rec.late_turns >= 6, "recorded {}", rec.late_turns);
            assert!(rec.late_turns <= s.counters.late_turns);
        } else {
            assert_eq!(s.counters.late_turns, 0, "budget {budget}");
            assert_eq!(rec.late_turns, 0, "budget {budget}");
        }
        drop(c);
        drop(board);
    }
}
