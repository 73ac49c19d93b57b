//! Generates the emulated sample (a Φ* map at the pixel centres) and, on the
//! host and in `f64`, the image the firmware's loop must produce, into
//! `$OUT_DIR/map_tables.rs` (included by `src/map.rs`).
//!
//! The expectation is computed independently of the control loop: for every
//! map cell it solves the spectrum model for the STC operating point
//! (`Spectrum::inner_crossing` at the STC's Δf_ref, bisection in `f64`) and
//! the dip minimum (`Spectrum::dip_minimum`, Newton in `f64`); then it walks
//! sqdm-hal's `ScanGenerator` over the raster, exactly as the firmware's
//! front end does, and averages those values per image pixel over the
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
use sqdm_core::spectrum::{DipPositions, Spectrum};
use sqdm_core::{FeedbackParams, Stc};
use sqdm_hal::emulation::ScanGenerator;
use sqdm_hal::frontend::Direction;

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

    // The STC exactly as the firmware builds it: reference resolved at the
    // dips under the first sample.
    let plant = config::plant_params();
    let spectrum = Spectrum::new(plant.spectrum).expect("plant spectrum");
    let params = config::controller_params(config::Variant::Nominal);
    let FeedbackParams::Stc(stc_params) = params.feedback else {
        panic!("the nominal configuration is STC");
    };
    let mut scan = ScanGenerator::new(config::scan_params(), params.ts).expect("scan");
    assert_eq!(scan.samples_per_frame(), geometry::TOTAL_SAMPLES as u64);
    let p0 = scan.point();
    let first = dips_at(phi[p0.py as usize][p0.px as usize]);
    let stc = Stc::<f32>::new(&stc_params, &spectrum, params.dip, first, params.ts)
        .expect("nominal STC parameters");
    let f_ref = stc.reference_hz() as f64;
    // The dip minimum at Φ* = 0: the reference of the Φ* image.
    let vmin_ref = spectrum
        .dip_minimum(params.dip, dips_at(0.0))
        .expect("reference dip minimum");

    // Per map cell: operating point and dip minimum.
    let mut op = [[0.0f64; MAP_COLUMNS]; LINES];
    let mut mins = [[0.0f64; MAP_COLUMNS]; LINES];
    let mut worst_offset = (f64::MAX, f64::MIN);
    for j in 0..LINES {
        for c in 0..MAP_COLUMNS {
            let dips = dips_at(phi[j][c]);
            let v = spectrum
                .inner_crossing(params.dip, dips, f_ref)
                .expect("operating point on the inner slope");
            let m = spectrum.dip_minimum(params.dip, dips).expect("dip minimum");
            worst_offset = (worst_offset.0.min(v - m), worst_offset.1.max(v - m));
            op[j][c] = v;
            mins[j][c] = m;
        }
    }

    // Per image pixel: means over the forward-pass samples of the raster.
    let mut sums = [[(0.0f64, 0.0f64, 0.0f64, 0u32); PIXELS]; LINES];
    while !scan.is_finished() {
        let p = scan.point();
        if p.direction == Direction::Forward {
            let (j, c) = (p.py as usize, p.px as usize);
            let s = &mut sums[j][geometry::image_pixel(p.px)];
            s.0 += op[j][c];
            s.1 += mins[j][c];
            s.2 += phi[j][c] as f64;
            s.3 += 1;
        }
        scan.advance();
    }
    let mut vb = [[0.0f32; PIXELS]; LINES];
    let mut vmin = [[0.0f32; PIXELS]; LINES];
    let mut phi_mean = [[0.0f32; PIXELS]; LINES];
    let mut counts = (u32::MAX, 0u32);
    for j in 0..LINES {
        for i in 0..PIXELS {
            let (a, b, c, n) = sums[j][i];
            assert!(n > 0, "pixel ({i}, {j}) has no forward sample");
            counts = (counts.0.min(n), counts.1.max(n));
            let n = n as f64;
            vb[j][i] = (a / n) as f32;
            vmin[j][i] = (b / n) as f32;
            phi_mean[j][i] = (c / n) as f32;
        }
    }

    // The Φ* image a perfect loop (no lag, no noise) would give, against
    // the potential: the STC's systematic error on this map.
    let (mut s2, mut smax) = (0.0f64, 0.0f64);
    for j in 0..LINES {
        for i in 0..PIXELS {
            let img = vmin_ref - (vb[j][i] as f64 - stc.offset() as f64);
            let d = img - phi_mean[j][i] as f64;
            s2 += d * d;
            smax = smax.max(d.abs());
        }
    }
    let sys_rms = (s2 / (PIXELS * LINES) as f64).sqrt();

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
        "The nominal STC's operating point (Δf = Δf_ref on the inner slope, f64 \
         bisection) averaged over each pixel's forward-pass samples, V: the image \
         a loop without lag or noise produces.",
        &vb,
    );
    write_table(
        &mut out,
        "EXPECTED_VMIN",
        "PIXELS",
        "The dip minimum (f64 Newton) averaged over each pixel's forward-pass samples, V.",
        &vmin,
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
        "/// Δf_ref of the nominal STC, Hz (resolved at the first sample's dips).\n\
         pub const F_REF_HZ: f32 = {:?};\n\
         /// The nominal STC's operating point at the first sample, V.\n\
         pub const V_REF_FIRST: f32 = {:?};\n\
         /// e_STC = V_ref − V_min at the first sample, V.\n\
         pub const STC_OFFSET_FIRST: f32 = {:?};\n\
         /// The dip minimum at Φ* = 0 (dips at V0∓), V: Φ*_image = VMIN_REF − (Vb − e_STC).\n\
         pub const VMIN_REF: f32 = {:?};\n\
         /// Range of V_op − V_min over all forward samples, V: how far the STC's\n\
         /// systematic offset varies over this map (the background is curved).\n\
         pub const STC_OFFSET_RANGE: (f32, f32) = ({:?}, {:?});\n\
         /// RMS and max over the pixels of the Φ* image a perfect STC loop gives\n\
         /// (VMIN_REF − (EXPECTED_VB − STC_OFFSET_FIRST)) against PHI_MEAN, V:\n\
         /// the STC's systematic error on this map.\n\
         pub const PHI_STC_SYSTEMATIC: (f32, f32) = ({:?}, {:?});",
        stc.reference_hz(),
        stc.operating_point(),
        stc.offset(),
        vmin_ref as f32,
        worst_offset.0 as f32,
        worst_offset.1 as f32,
        sys_rms as f32,
        smax as f32,
    )
    .unwrap();

    let path = PathBuf::from(env::var_os("OUT_DIR").unwrap()).join("map_tables.rs");
    fs::write(path, out).unwrap();
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-changed=src/geometry.rs");
    println!("cargo:rerun-if-changed=src/config.rs");
}
