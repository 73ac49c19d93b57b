//! The emulated sample and the expected image, generated at build time by
//! `fw-common/build.rs` (tables in flash; see the build script for how the
//! expectation is computed).

use crate::geometry::{self, LINES, MAP_COLUMNS, PIXELS};
use sqdm_core::DipPositions;
use sqdm_hal::emulation::{DipMap, ScanPoint};

include!(concat!(env!("OUT_DIR"), "/map_tables.rs"));

/// The embedded Φ* map ([`PHI`]) as sqdm-hal's dip-map source: the scan
/// point over cell `(px, py)` has the dips of `PHI[py][px]` (clamped to the
/// table).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct EmbeddedMap;

impl DipMap for EmbeddedMap {
    #[inline]
    fn dips_at(&self, point: &ScanPoint) -> DipPositions {
        let (px, py) = (point.px, point.py);
        let row = PHI.get(usize::from(py).min(LINES - 1));
        let phi = row
            .and_then(|r| r.get(usize::from(px).min(MAP_COLUMNS - 1)))
            .copied()
            .unwrap_or(0.0);
        let (v_neg, v_pos) = geometry::dips_for_phi(phi);
        DipPositions { v_neg, v_pos }
    }
}
