//! The tuning console drawn into a test terminal against an in-process
//! emulated board: live status, sweep view, parameter editing with the
//! board's validation message, start/stop and the feedforward switch.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::{Duration, Instant};

use ratatui::backend::TestBackend;
use ratatui::crossterm::event::KeyCode;
use ratatui::Terminal;
use sqdm_hal::sample_loop::Mode;
use sqdm_host::console::Console;
use sqdm_host::link::{Client, EmulatedBoard, EmulatorConfig, Pace};
use sqdm_host::sim::sample::BuiltIn;

fn screen(console: &Console, term: &mut Terminal<TestBackend>) -> String {
    term.draw(|f| console.draw(f)).unwrap();
    let buf = term.backend().buffer();
    let area = buf.area;
    let mut out = String::new();
    for y in 0..area.height {
        for x in 0..area.width {
            out.push_str(buf[(x, y)].symbol());
        }
        out.push('\n');
    }
    out
}

fn run_for(console: &mut Console, d: Duration) {
    let t = Instant::now();
    while t.elapsed() < d {
        console.update(Duration::from_millis(20)).unwrap();
    }
}

#[test]
fn console_drives_the_board_and_shows_its_answers() {
    let cfg = EmulatorConfig::small(BuiltIn::Island, 20, 1.0, Pace::Speedup(10.0)).unwrap();
    let mut board = EmulatedBoard::start(cfg).unwrap();
    let pipe = board.connect_in_process();
    let mut console = Console::new(Client::connect(Box::new(pipe)).unwrap(), 10.0).unwrap();
    let mut term = Terminal::new(TestBackend::new(150, 46)).unwrap();

    run_for(&mut console, Duration::from_millis(300));
    assert!(screen(&console, &mut term).contains("IDLE"));

    // Sweep (loop stopped): the sweep view fills.
    console.key(KeyCode::Char('w'));
    let t = Instant::now();
    while !screen(&console, &mut term).contains("41 points") {
        assert!(
            t.elapsed() < Duration::from_secs(20),
            "sweep never finished"
        );
        console.update(Duration::from_millis(20)).unwrap();
    }

    // Start, feedforward on.
    console.key(KeyCode::Char('s'));
    run_for(&mut console, Duration::from_millis(300));
    console.key(KeyCode::Char('f'));
    run_for(&mut console, Duration::from_millis(400));
    let s = screen(&console, &mut term);
    assert!(s.contains("RUNNING"), "{s}");
    assert!(s.contains("FF on"), "{s}");
    assert_eq!(board.with_core(|k| k.sample_loop().mode()), Mode::Running);
    assert!(board.with_core(|k| k.sample_loop().state().feedforward_enabled()));
    assert!(s.contains("Vb = "));

    // Edit a parameter out of range: the board's typed error is shown and
    // nothing changes.
    let names = sqdm_host::link::names::names(&board.config().params);
    let i = names.iter().position(|n| n == "tracker.bandwidth").unwrap();
    for _ in 0..i {
        console.key(KeyCode::Down);
    }
    console.key(KeyCode::Enter);
    for _ in 0..10 {
        console.key(KeyCode::Backspace);
    }
    for c in "1000".chars() {
        console.key(KeyCode::Char(c));
    }
    console.key(KeyCode::Enter);
    let s = screen(&console, &mut term);
    assert!(
        s.contains("tracker.bandwidth = 1000: must lie in [0.001, 40]"),
        "{s}"
    );
    // A valid one is applied on the board.
    console.key(KeyCode::Enter);
    for _ in 0..10 {
        console.key(KeyCode::Backspace);
    }
    for c in "12".chars() {
        console.key(KeyCode::Char(c));
    }
    console.key(KeyCode::Enter);
    assert!(screen(&console, &mut term).contains("tracker.bandwidth = 12 applied"));

    // Stop: SafeHold (commanded).
    console.key(KeyCode::Char('x'));
    run_for(&mut console, Duration::from_millis(400));
    assert!(screen(&console, &mut term).contains("HOLD (Commanded)"));
    assert!(!console.key(KeyCode::Char('q')));
}

/// `l` locks on the board's dip through the one lock sequence (`sqdm ctl
/// lock`'s): the status line says where, the parameter list shows the
/// measured ω_PLL in the tracker's PLL zero.
#[test]
fn the_lock_key_runs_the_lock_sequence() {
    let cfg = EmulatorConfig::small(BuiltIn::Flat, 20, 1.0, Pace::Fast).unwrap();
    let mut board = EmulatedBoard::start(cfg).unwrap();
    let pipe = board.connect_in_process();
    let mut console = Console::new(Client::connect(Box::new(pipe)).unwrap(), 10.0).unwrap();
    let mut term = Terminal::new(TestBackend::new(150, 46)).unwrap();
    run_for(&mut console, Duration::from_millis(100));
    console.key(KeyCode::Char('l'));
    run_for(&mut console, Duration::from_millis(200));
    let text = screen(&console, &mut term);
    assert!(text.contains("locked on neg: dip at -1.3"), "{text}");
    assert!(
        text.contains("RUNNING") || text.contains("RECOVERING"),
        "{text}"
    );
    // The advisor's prediction, where the sweep was.
    assert!(text.contains("predicted response to a dip step"), "{text}");
}

/// A dip that jumped beyond the search: the header says so, and `l` then
/// relocks (the relock of `ctl lock --hold`), keeping the scan.
#[test]
fn the_lock_key_relocks_a_lost_dip() {
    let cfg = EmulatorConfig::small(BuiltIn::Flat, 20, 1.0, Pace::Fast)
        .unwrap()
        .with_dip_jump(3, 10.0)
        .unwrap();
    let mut board = EmulatedBoard::start(cfg).unwrap();
    let pipe = board.connect_in_process();
    let mut console = Console::new(Client::connect(Box::new(pipe)).unwrap(), 10.0).unwrap();
    let mut term = Terminal::new(TestBackend::new(150, 46)).unwrap();
    console.key(KeyCode::Char('l'));
    let t = Instant::now();
    while !screen(&console, &mut term).contains("DIP LOST (l relocks)") {
        assert!(t.elapsed() < Duration::from_secs(20), "never lost");
        console.update(Duration::from_millis(20)).unwrap();
    }
    console.key(KeyCode::Char('l'));
    run_for(&mut console, Duration::from_millis(100));
    let text = screen(&console, &mut term);
    assert!(text.contains("relocked on neg: dip at -1.08"), "{text}");
}

/// A board whose feedforward predicts (source `predicted`): the header's
/// third line shows the predictor's noise estimates from the board's
/// status, and switching the law to ESC, which tells no on-point bias, is
/// applied with the warning.
#[test]
fn the_header_shows_the_predictor_and_a_blind_law_is_warned_of() {
    let mut cfg = EmulatorConfig::small(BuiltIn::Island, 20, 0.2, Pace::Fast).unwrap();
    cfg.params.controller.feedforward.source = sqdm_core::FeedforwardSource::Predicted;
    let mut board = EmulatedBoard::start(cfg).unwrap();
    let pipe = board.connect_in_process();
    let mut console = Console::new(Client::connect(Box::new(pipe)).unwrap(), 10.0).unwrap();
    let mut term = Terminal::new(TestBackend::new(150, 46)).unwrap();
    console.key(KeyCode::Char('s'));
    let t = Instant::now();
    // The innovations need a few passes: until then the RMS is "—".
    let estimated = |s: &str| s.contains("predictor: innovation RMS ") && !s.contains("RMS —");
    while !estimated(&screen(&console, &mut term)) {
        assert!(
            t.elapsed() < Duration::from_secs(30),
            "{}",
            screen(&console, &mut term)
        );
        console.update(Duration::from_millis(20)).unwrap();
    }
    let s = screen(&console, &mut term);
    assert!(s.contains("measurement noise r̂^½"), "{s}");

    // The law is the first parameter in the list.
    console.key(KeyCode::Enter);
    for _ in 0..10 {
        console.key(KeyCode::Backspace);
    }
    for c in "esc".chars() {
        console.key(KeyCode::Char(c));
    }
    console.key(KeyCode::Enter);
    let s = screen(&console, &mut term);
    assert!(
        s.contains("law = esc applied; warning: esc tells no on-point bias"),
        "{s}"
    );
}
