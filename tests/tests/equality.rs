//! One loop from simulator to board: for the same map, seed and settings,
//! `sqdm simulate` and a recording from the emulated board give the same
//! per-pass dip maps to the bit, the same dip images, and the same Φ* PSNR
//! when `sqdm potential --truth` scores the recording. (The PIL firmware
//! against the simulator is `pil.rs`.)
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::float_cmp)]

use std::time::Duration;

use sqdm_core::{Dip, PotentialReference};
use sqdm_host::console::{potential, PotentialOptions};
use sqdm_host::io::{write_npy, Map2};
use sqdm_host::link::{Client, EmulatedBoard, EmulatorConfig, Pace};
use sqdm_host::sim::run::{simulate, SimConfig};
use sqdm_host::sim::sample::BuiltIn;

mod common;
use common::set_up_and_record;

/// A recording's time limit (the scans here take seconds).
const LIMIT: Duration = Duration::from_secs(300);

fn same_bits(a: &Map2, b: &Map2, what: &str) {
    assert_eq!(a.shape(), b.shape(), "{what}");
    let differ = a
        .data()
        .iter()
        .zip(b.data())
        .filter(|(x, y)| x.to_bits() != y.to_bits())
        .count();
    assert_eq!(differ, 0, "{what}: {differ} pixels differ");
}

#[test]
fn a_recording_from_the_emulated_board_is_the_simulation() {
    // The island at 20×20 px and the paper's scan speed (18 s per 600 Å
    // pass, 2 h per dip map at 200 px), both dips, the sqdm tracker.
    let pixels = 20;
    let sample = BuiltIn::Island
        .build(pixels, 600.0, &PotentialReference::paper())
        .unwrap();
    let mut cfg = SimConfig::paper(sample);
    cfg.scan_time_s = 2.0 * pixels as f64 * 18.0;
    cfg.laws = vec!["tracker"];
    cfg.seed = 4;
    let sim = simulate(&cfg, &|_| {}).unwrap();
    let sim_phi = &sim.potentials[0];

    let dir = std::env::temp_dir().join(format!("sqdm-equality-{}", std::process::id()));
    let mut emu = EmulatorConfig::from_sim(&cfg, Dip::Negative, "tracker", Pace::Fast).unwrap();
    // What the board scans, as `sqdm emulate --truth DIR` writes it.
    let (truth_neg, truth_pos) = emu.truth().unwrap();
    let truth = dir.join("truth");
    std::fs::create_dir_all(&truth).unwrap();
    write_npy(truth.join("vneg.npy"), &truth_neg).unwrap();
    write_npy(truth.join("vpos.npy"), &truth_pos).unwrap();
    emu.vb0 = 0.0;
    let mut board = EmulatedBoard::start(emu).unwrap();
    let mut c = Client::connect(Box::new(board.connect_in_process())).unwrap();
    c.set_timeout(Duration::from_secs(2));

    for dip in [Dip::Negative, Dip::Positive] {
        // The board is set up over the link with the simulation's
        // controller and model for this dip (a SetParams), armed at its
        // operating point, the feedforward on before the start.
        let setup = cfg.setup(dip, "tracker").unwrap();
        c.stop().unwrap();
        let rec =
            set_up_and_record(&mut c, setup.board_params(), &dir, pixels as u32, 0, LIMIT).unwrap();
        let s = sim.dips.iter().find(|d| d.dip == dip).unwrap();
        assert_eq!(rec.passes, 2 * pixels);
        same_bits(&rec.forward, &s.scan.maps.forward, "forward passes");
        same_bits(&rec.backward, &s.scan.maps.backward, "backward passes");
        same_bits(&rec.image, &s.map, "dip image");
        assert_eq!(rec.basis, s.basis);
    }
    board.shutdown();

    // `sqdm potential --vneg neg.npy --vpos pos.npy --truth DIR`.
    let (phi, outcome) = potential(&PotentialOptions {
        vneg: dir.join("neg.npy"),
        vpos: dir.join("pos.npy"),
        out: dir.join("phi"),
        reference: cfg.reference,
        size_angstrom: 600.0,
        truth: Some(truth),
    })
    .unwrap();
    same_bits(&phi, &sim_phi.image, "Φ*");
    let score = outcome.phi_vs_truth.unwrap();
    eprintln!(
        "Φ* PSNR: recording {} dB, simulation {} dB",
        score.psnr_db, sim_phi.record.psnr_db
    );
    assert_eq!(score.psnr_db.to_bits(), sim_phi.record.psnr_db.to_bits());
    // A real image of the island (20 px of 30 Å: the first line, before
    // the feedforward engages, dominates the error).
    assert!(score.psnr_db > 35.0);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn an_interleaved_recording_from_the_emulated_board_is_the_simulation() {
    // Both dips in one frame: the emulated scanner repeats each line and
    // rests at its start, the board switches dips by counting passes, and
    // `ctl record` splits the frame into the two dip maps. The
    // feedforward is the multi-line predictor, one per dip, parked and
    // resumed with its dip's loop. The scanner scans a slow lead-in line
    // first (both dips), which the recording leaves out as the simulation
    // does.
    let pixels = 12;
    let sample = BuiltIn::Island
        .build(pixels, 600.0, &PotentialReference::paper())
        .unwrap();
    let mut cfg = SimConfig::paper(sample);
    cfg.scan_order = sqdm_host::sim::run::ScanOrder::Interleaved;
    cfg.scan_time_s = 2.0 * pixels as f64 * 18.0;
    cfg.laws = vec!["tracker"];
    cfg.seed = 5;
    cfg.params.feedforward_source = Some(sqdm_core::FeedforwardSource::Predicted);
    cfg.lead_in_lines = 1;
    cfg.lead_in_pass_time_s = Some(36.0);
    let sim = simulate(&cfg, &|_| {}).unwrap();
    let sim_phi = &sim.potentials[0];

    let dir = std::env::temp_dir().join(format!("sqdm-equality-il-{}", std::process::id()));
    let mut emu = EmulatorConfig::from_sim_interleaved(&cfg, "tracker", Pace::Fast).unwrap();
    assert_eq!(emu.microscope.scan.repeats, 2);
    assert_eq!(emu.microscope.scan.lead_in_lines, 1);
    assert_eq!(emu.microscope.scan.lead_in_pass_time, 36.0);
    assert!(emu.params.interleave.is_some());
    assert_eq!(
        emu.params.controller.feedforward.source,
        sqdm_core::FeedforwardSource::Predicted
    );
    emu.vb0 = 0.0;
    let mut board = EmulatedBoard::start(emu.clone()).unwrap();
    let mut c = Client::connect(Box::new(board.connect_in_process())).unwrap();
    c.set_timeout(Duration::from_secs(2));
    let rec = set_up_and_record(&mut c, emu.params, &dir, pixels as u32, 1, LIMIT).unwrap();
    board.shutdown();
    // The lead-in's four passes fetched, and left out of the maps.
    assert_eq!(rec.passes, 4 * (pixels + 1));
    let second = rec.second.as_deref().expect("the second dip's recording");
    for (r, dip) in [(&rec, Dip::Negative), (second, Dip::Positive)] {
        let s = sim.dips.iter().find(|d| d.dip == dip).unwrap();
        assert_eq!(r.dip, dip.name());
        same_bits(&r.forward, &s.scan.maps.forward, "forward passes");
        same_bits(&r.backward, &s.scan.maps.backward, "backward passes");
        same_bits(&r.image, &s.map, "dip image");
        assert_eq!(r.basis, s.basis);
        // The lines a re-acquisition touched (12 px of 50 Å are coarse for
        // the island's edge: the sequential scan re-acquires as often), and
        // none a dip switch did.
        assert_eq!(
            r.affected_lines.is_empty(),
            s.scan.recovered_pixels == 0,
            "{:?}",
            r.affected_lines
        );
    }
    let (phi, _) = potential(&PotentialOptions {
        vneg: dir.join("neg.npy"),
        vpos: dir.join("pos.npy"),
        out: dir.join("phi"),
        reference: cfg.reference,
        size_angstrom: 600.0,
        truth: None,
    })
    .unwrap();
    same_bits(&phi, &sim_phi.image, "Φ*");
    let _ = std::fs::remove_dir_all(&dir);
}
