//! Generates the emulated sample (a Φ* map at the pixel centres) and, on the
//! host and in `f64`, the image the firmware's loop must produce, into
//! `$OUT_DIR/map_tables.rs` (included by `src/map.rs`).
//!
//! The expectation is computed independently of the control loop, with the
//! core functions the firmware uses: sqdm-core's
//! `ControllerParams::operating_point` (through `config::operating_point`)
//! gives the nominal tracker's operating point at the first sample and what
//! its bias stands for, `ImageReference::DipParameter { offset }`: the
//! tracker removes the background, so its bias settles at the dip parameter
//! plus that fixed offset wherever the dip moves. For every map cell the
//! expected bias is therefore `V⁻(cell) + offset` (in `f64`); the build
//! script walks sqdm-hal's `ScanGenerator` over the raster, exactly as the
//! firmware's front end does, and averages it per image pixel over the
//! forward-pass samples, exactly as the firmware averages Vb. Geometry and
//! configuration come from `src/geometry.rs` and `src/config.rs`, compiled
//! in here.

use std::fmt::Write as _;
use std::{env, fs, path::PathBuf};

#[allow(dead_code)]
#[path = "src/geometry.rs"]
mod geometry;

#[allow(dead_code)]
#[path = "src/config.rs"]
mod config;

use geometry::{LINES, MAP_COLUMNS, PIXELS, SUB};
use sqdm_core::spectrum::DipPositions;
use sqdm_core::{Direction, ImageReference};
use sqdm_hal::emulation::ScanGenerator;

/// Peak of the potential bump, V.
const BUMP_V: f64 = 0.030;
/// Centre of the bump, pixel coordinates (off-centre: the image is not symmetric).
const BUMP_CENTRE: (f64, f64) = (9.0, 7.0);
/// Standard deviation of the bump, pixels.
const BUMP_SIGMA: f64 = 3.0;
/// A tilt of the background potential across the line, V (left to right).
const TILT_V: f64 = 0.006;

/// Φ* at the centre of map cell `(c, j)`, V: a Gaussian bump on a tilted
/// plane (coordinates in image pixels).
fn phi_model(c: usize, j: usize) -> f64 {
    let (x, y) = ((c as f64 + 0.5) / SUB as f64, j as f64 + 0.5);
    let (dx, dy) = (x - BUMP_CENTRE.0, y - BUMP_CENTRE.1);
    let r2 = dx * dx + dy * dy;
    BUMP_V * (-r2 / (2.0 * BUMP_SIGMA * BUMP_SIGMA)).exp() + TILT_V * (x / PIXELS as f64 - 0.5)
}

fn dips_at(phi: f32) -> DipPositions {
    let (v_neg, v_pos) = geometry::dips_for_phi(phi);
    DipPositions { v_neg, v_pos }
}

fn write_table<const W: usize>(
    out: &mut String,
    name: &str,
    width: &str,
    doc: &str,
    t: &[[f32; W]; LINES],
) {
    writeln!(out, "/// {doc}").unwrap();
    writeln!(out, "pub const {name}: [[f32; {width}]; LINES] = [").unwrap();
    for row in t {
        out.push_str("    [");
        for v in row {
            // `{:?}` of f32 is the shortest representation that round-trips.
            write!(out, "{v:?}, ").unwrap();
        }
        out.push_str("],\n");
    }
    out.push_str("];\n\n");
}

fn main() {
    let mut phi = [[0.0f32; MAP_COLUMNS]; LINES];
    for (j, row) in phi.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = phi_model(c, j) as f32;
        }
    }

    // The tracker exactly as the firmware builds it: on the spectrum model
    // at the dips under the first sample, starting at its operating point.
    let params = config::controller_params(config::Variant::Nominal);
    let mut scan = ScanGenerator::new(config::scan_params(), params.ts).expect("scan");
    assert_eq!(scan.samples_per_frame(), geometry::TOTAL_SAMPLES as u64);
    let p0 = scan.point();
    let first = dips_at(phi[p0.py as usize][p0.px as usize]);
    let op = config::operating_point(&params, first).expect("nominal controller parameters");
    let ImageReference::DipParameter { offset } = op.image else {
        panic!(
            "the expected image is for a law whose bias rides with the dip parameter \
             (the tracker); {} gives {:?}",
            params.law(),
            op.image
        );
    };

    // Per map cell: the dip parameter V⁻ and the bias the loop settles at.
    let mut settle = [[0.0f64; MAP_COLUMNS]; LINES];
    for j in 0..LINES {
        for c in 0..MAP_COLUMNS {
            settle[j][c] = dips_at(phi[j][c]).v_neg as f64 + offset as f64;
        }
    }

    // Per image pixel: means over the forward-pass samples of the raster.
    let mut sums = [[(0.0f64, 0.0f64, 0u32); PIXELS]; LINES];
    while !scan.is_finished() {
        let p = scan.point();
        if p.direction == Direction::Forward {
            let (j, c) = (p.py as usize, p.px as usize);
            let s = &mut sums[j][geometry::image_pixel(p.px)];
            s.0 += settle[j][c];
            s.1 += phi[j][c] as f64;
            s.2 += 1;
        }
        scan.advance();
    }
    let mut vb = [[0.0f32; PIXELS]; LINES];
    let mut phi_mean = [[0.0f32; PIXELS]; LINES];
    let mut counts = (u32::MAX, 0u32);
    for j in 0..LINES {
        for i in 0..PIXELS {
            let (a, b, n) = sums[j][i];
            assert!(n > 0, "pixel ({i}, {j}) has no forward sample");
            counts = (counts.0.min(n), counts.1.max(n));
            let n = n as f64;
            vb[j][i] = (a / n) as f32;
            phi_mean[j][i] = (b / n) as f32;
        }
    }

    let mut out = String::new();
    writeln!(
        out,
        "// Generated by fw-common/build.rs: bump {BUMP_V} V at {BUMP_CENTRE:?} px, \
         sigma {BUMP_SIGMA} px, tilt {TILT_V} V. Do not edit.\n"
    )
    .unwrap();
    write_table(
        &mut out,
        "PHI",
        "MAP_COLUMNS",
        "Φ* per map cell, V (the emulated sample).",
        &phi,
    );
    write_table(
        &mut out,
        "PHI_MEAN",
        "PIXELS",
        "Φ* averaged over each pixel's forward-pass samples, V.",
        &phi_mean,
    );
    write_table(
        &mut out,
        "EXPECTED_VB",
        "PIXELS",
        "The nominal tracker's operating point (the dip parameter V⁻ plus \
         OP_OFFSET, f64) averaged over each pixel's forward-pass samples, V: \
         the image a loop without lag or noise produces.",
        &vb,
    );
    writeln!(
        out,
        "/// Fewest and most forward-pass samples an image pixel has.\n\
         pub const SAMPLES_PER_PIXEL: (u32, u32) = ({}, {});",
        counts.0, counts.1
    )
    .unwrap();
    writeln!(
        out,
        "/// The nominal loop's start bias at the first sample \
         (`ControllerParams::operating_point`), V.\n\
         pub const OP_BIAS: f32 = {:?};\n\
         /// Its offset from the dip parameter (`ImageReference::DipParameter`), V:\n\
         /// Φ*_image = V0⁻ − (Vb − OP_OFFSET).\n\
         pub const OP_OFFSET: f32 = {:?};",
        op.bias, offset,
    )
    .unwrap();

    let path = PathBuf::from(env::var_os("OUT_DIR").unwrap()).join("map_tables.rs");
    fs::write(path, out).unwrap();
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-changed=src/geometry.rs");
    println!("cargo:rerun-if-changed=src/config.rs");
}
