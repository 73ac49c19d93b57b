//! Raster geometry of the emulated measurement: plain constants and `f32`
//! arithmetic, no dependencies.
//!
//! This file is also compiled into `fw-common/build.rs` (by `#[path]`), so
//! the build script that precomputes the expected image uses the same
//! numbers as the firmware. Keep it free of `crate::` paths.
//!
//! # Geometry
//!
//! sqdm-hal's [`ScanGenerator`](sqdm_hal::emulation::ScanGenerator) scans
//! [`LINES`] lines of [`LINE_ANGSTROM`], forward then backward, one pass in
//! [`SAMPLES_PER_PASS`] samples. Its dip map is piecewise constant per *map cell*
//! (`DipMap::dips_at(point)` looks up `point.px`, `point.py`); to keep the
//! dips from jumping by a whole image pixel at a time, the map has [`SUB`]
//! cells per image pixel along the fast axis ([`MAP_COLUMNS`] in all). The image has [`PIXELS`] ×
//! [`LINES`] pixels: image pixel `i` of line `j` is the mean Vb over the
//! forward-pass samples over map cells `SUB·i .. SUB·i + SUB − 1` of row `j`.
//!
//! # Map
//!
//! A potential Φ* shifts both dips by −Φ* at constant separation (eq. SQDM
//! with ΔV = ΔV0): `V⁻ = V0⁻ − Φ*`, `V⁺ = V0⁺ − Φ*` ([`dips_for_phi`]).

/// Image pixels per line (fast axis, x).
pub const PIXELS: usize = 16;
/// Lines per image (slow axis, y).
pub const LINES: usize = 16;
/// Map cells per image pixel along the fast axis.
pub const SUB: usize = 4;
/// Map cells per line.
pub const MAP_COLUMNS: usize = PIXELS * SUB;
/// Samples per image pixel and pass (100 × 5 ms = 0.5 s per pixel).
pub const DWELL: u32 = 100;
/// Samples per pass (one direction of one line).
pub const SAMPLES_PER_PASS: u32 = PIXELS as u32 * DWELL;
/// Samples per line (forward + backward pass).
pub const SAMPLES_PER_LINE: u32 = 2 * SAMPLES_PER_PASS;
/// Samples of the whole raster.
pub const TOTAL_SAMPLES: u32 = LINES as u32 * SAMPLES_PER_LINE;
/// Image pixel pitch, Å.
pub const PITCH_ANGSTROM: f32 = 10.0;
/// Line length (and image height), Å.
pub const LINE_ANGSTROM: f32 = PIXELS as f32 * PITCH_ANGSTROM;

/// Dip parameter V0⁻ of the reference point (Tab. I), V.
pub const V0_NEG: f32 = -1.3;
/// Dip parameter V0⁺ of the reference point (Tab. I), V.
pub const V0_POS: f32 = 4.3;

/// The two dip positions `(V⁻, V⁺)` over a potential `phi` (V).
#[inline]
pub fn dips_for_phi(phi: f32) -> (f32, f32) {
    (V0_NEG - phi, V0_POS - phi)
}

/// The image pixel a map column belongs to.
#[inline]
pub fn image_pixel(map_column: u16) -> usize {
    usize::from(map_column) / SUB
}
