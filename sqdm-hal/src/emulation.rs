//! The microscope as a front end: [`PlantFrontEnd`] implements
//! [`AnalogFrontEnd`] over sqdm-core's [`Plant`], the raster
//! [`ScanGenerator`] and a [`DipMap`], so the firmware can emulate the
//! microscope and the host's simulator and emulated board run the very
//! same [`SampleLoop`] on it.
//!
//! # Noise streams
//!
//! [`scan_seed`] is the one definition of a scan's noise stream: a scan of
//! dip `d` with seed `s` draws the plant noise from `scan_seed(s, d)`,
//! starting at the scan's first sample (the front end is made when the
//! scan starts). Whatever runs before it (a sweep, a parked tip) draws from
//! its own front end, so it never shifts the scan's stream.
//!
//! # Timing (the one-sample loop delay)
//!
//! Each call of [`DeltaFInput::read_delta_f`] is one **sample instant**,
//! exactly as the [`AnalogFrontEnd`] call order (`read_delta_f`,
//! `read_position`, `write_bias`, once per tick) implies. At the instant
//! of tick n (n ≥ 1) the front end first finishes period n−1 — the PLL
//! follows the spectrum at the bias the DAC held during it, with the dips
//! of the pixel the tip was over ([`Plant::apply`]) — then moves the scan
//! to sample n and reads the PLL ([`Plant::measure`]). So a bias written at
//! tick n is first seen by the read at tick n+1, and a tick that writes
//! nothing (SafeHold) leaves the DAC's last value applied. For the same
//! seed the readings are bit-identical to `Plant::step(v[n-1], dips[n-1])`
//! driven by the written biases `v` (tested).
//!
//! # Exact or quantised
//!
//! Without converters the readings are the plant's `f32` values and a
//! bias is applied as requested (after the safe-window check). With
//! [`Converters`] every value goes through the code scales and
//! calibrations of [`crate::frontend`]: Δf and x/y are converted to the
//! voltage the PLL or scan monitor would output, rounded to an ADC code
//! (an end code is reported as [`ReadError::Saturated`], as the ADS8688
//! glue does) and back; a bias is rounded to a DAC code, and the plant sees
//! that code's voltage.
//!
//! # Drift
//!
//! A front end made with [`PlantFrontEnd::drifting`] moves the sample
//! under the tip at a constant velocity ([`Drift`]): the dips at sample n
//! are the map's at the tip's position minus v·(t0 + n·Ts), clamped to the
//! raster. Without drift (or with a still one) nothing of this runs: the
//! per-sample path is the one above.
//!
//! [`SampleLoop`]: crate::sample_loop::SampleLoop
//! [`AnalogFrontEnd`]: crate::frontend::AnalogFrontEnd

use sqdm_core::{Dip, DipPositions, ParamError, Plant, PlantParams};

use crate::frontend::{
    AxisCalibration, BiasError, BiasOutput, BiasRange, CalibrationError, CodeScale,
    DeltaFCalibration, DeltaFInput, Position, PositionCalibration, PositionInput, ReadError,
    Saturated, Signal, ToCodeError,
};
pub use crate::scan::{ScanGenerator, ScanParams, ScanPoint};

/// The noise seed of a scan of `dip` with seed `seed`: `seed` for V⁻,
/// `seed + 1` for V⁺ (see the module docs).
pub const fn scan_seed(seed: u64, dip: Dip) -> u64 {
    match dip {
        Dip::Negative => seed,
        Dip::Positive => seed.wrapping_add(1),
    }
}

// ---- dip maps -------------------------------------------------------------

/// The sample: the dip positions V∓ under the tip.
pub trait DipMap {
    /// The dip positions where the tip is (a map of pixels looks up
    /// `point.px`, `point.py`; one that interpolates uses `point.x`).
    fn dips_at(&self, point: &ScanPoint) -> DipPositions;

    /// Whether [`Self::dips_at`] depends on `point.px` and `point.py` alone
    /// (for the map's lifetime): then [`PlantFrontEnd`] looks the dips up
    /// only when the tip enters another pixel, not at every sample. The
    /// default, `false`, looks up every sample.
    fn pixel_only(&self) -> bool {
        false
    }
}

/// Any `Fn(px, py) -> DipPositions` is a map of pixels.
impl<F: Fn(u16, u16) -> DipPositions> DipMap for F {
    fn dips_at(&self, point: &ScanPoint) -> DipPositions {
        self(point.px, point.py)
    }

    fn pixel_only(&self) -> bool {
        true
    }
}

/// The same dip positions everywhere.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct ConstantMap(pub DipPositions);

impl DipMap for ConstantMap {
    fn dips_at(&self, _point: &ScanPoint) -> DipPositions {
        self.0
    }

    fn pixel_only(&self) -> bool {
        true
    }
}

/// A small `W × H` pixel map embedded in flash, repeated over the scan (a
/// periodic surface): pixel `(px, py)` has `cells[py % H][px % W]`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PeriodicMap<const W: usize, const H: usize> {
    /// Rows of the unit cell, `cells[row][column]`.
    pub cells: [[DipPositions; W]; H],
}

impl<const W: usize, const H: usize> DipMap for PeriodicMap<W, H> {
    fn dips_at(&self, point: &ScanPoint) -> DipPositions {
        let (px, py) = (point.px, point.py);
        let row = usize::from(py)
            .checked_rem(H)
            .and_then(|r| self.cells.get(r));
        let cell = row.and_then(|row| usize::from(px).checked_rem(W).and_then(|c| row.get(c)));
        // W or H = 0 has no cell; the paper's positions stand in.
        cell.copied()
            .unwrap_or(sqdm_core::SpectrumParams::paper_positions())
    }

    fn pixel_only(&self) -> bool {
        true
    }
}

// ---- drift ------------------------------------------------------------------

/// A constant drift of the sample under the tip: at time `t` after the
/// drift's clock started the tip at (x, y) sees what the map has at
/// (x − vx·t, y − vy·t). Beyond the map's edge the edge is seen (the
/// shifted position is clamped to the raster, so to the edge pixel).
///
/// The clock is the front end's sample clock, `t = t0 + n·Ts` at sample n
/// (paused samples count: the sample drifts while the scan waits), `t0`
/// the time the sample had already drifted when the front end was made:
/// a scan of V⁺ after one of V⁻ starts where that one's time ended.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Drift {
    /// Velocity along x (the fast axis), Å/s.
    pub vx: f32,
    /// Velocity along y (the slow axis), Å/s.
    pub vy: f32,
    /// Time already drifted at the front end's first sample, s.
    pub t0: f64,
}

impl Drift {
    /// No drift.
    pub const NONE: Self = Self {
        vx: 0.0,
        vy: 0.0,
        t0: 0.0,
    };

    /// A drift of `vx`, `vy` Å/min (as the command line takes it), its
    /// clock at 0.
    pub fn per_minute(vx: f32, vy: f32) -> Self {
        Self {
            vx: vx / 60.0,
            vy: vy / 60.0,
            t0: 0.0,
        }
    }

    /// The same velocity, its clock at `t0` s at the front end's first
    /// sample.
    pub const fn starting_at(self, t0: f64) -> Self {
        Self { t0, ..self }
    }

    /// No velocity: the sample stays put (a front end then does no drift
    /// work at all).
    pub fn is_still(&self) -> bool {
        self.vx == 0.0 && self.vy == 0.0
    }

    /// How far the sample has moved `t` s after the front end's first
    /// sample, Å: v·(t0 + t).
    pub fn displacement(&self, t: f64) -> (f32, f32) {
        let t = self.t0 + t;
        (
            (f64::from(self.vx) * t) as f32,
            (f64::from(self.vy) * t) as f32,
        )
    }

    /// The point of the map under the tip at `point`, `t` s after the front
    /// end's first sample, on the raster `scan`: the position moved by
    /// −[`Self::displacement`], clamped to the raster (0 … L along x, 0 …
    /// lines·pitch along y), its pixel [`pixel_of`](crate::scan::pixel_of)
    /// that position (the rest of the point unchanged).
    pub fn shifted(&self, point: &ScanPoint, t: f64, scan: &ScanParams) -> ScanPoint {
        let (dx, dy) = self.displacement(t);
        let pitch = scan.pitch();
        let height = pitch * f32::from(scan.lines);
        let x = (point.x - dx).clamp(0.0, scan.length);
        let y = (point.y - dy).clamp(0.0, height);
        let ppa = crate::scan::pixels_per_angstrom(scan.pixels, scan.length);
        ScanPoint {
            x,
            y,
            px: crate::scan::pixel_of(x, 0.0, ppa, scan.pixels),
            py: crate::scan::pixel_of(y, 0.0, ppa, scan.lines),
            ..*point
        }
    }

    /// The dips `map` has under the tip at `point`, `t` s after the front
    /// end's first sample (see [`Self::shifted`]).
    pub fn dips_at<M: DipMap>(
        &self,
        map: &M,
        point: &ScanPoint,
        t: f64,
        scan: &ScanParams,
    ) -> DipPositions {
        map.dips_at(&self.shifted(point, t, scan))
    }
}

// ---- converters -----------------------------------------------------------

/// The converter model of a quantised [`PlantFrontEnd`]: code scales and
/// calibrations of the Δf and position ADC channels and of the bias DAC.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Converters {
    /// ADC scale of the Δf channel.
    pub delta_f_scale: CodeScale<16>,
    /// PLL output calibration, Hz/V.
    pub delta_f: DeltaFCalibration,
    /// ADC scale of the x monitor channel.
    pub x_scale: CodeScale<16>,
    /// ADC scale of the y monitor channel.
    pub y_scale: CodeScale<16>,
    /// Scan monitor calibrations, Å/V.
    pub position: PositionCalibration,
    /// DAC scale of the bias output.
    pub bias_scale: CodeScale<20>,
}

impl Converters {
    /// The intended board: ADS8688 inputs at ±2.5·4.096 V = ±10.24 V
    /// (LSB 312.5 µV) and an AD5791 on the board's references
    /// ([`BOARD_REFERENCES_V`](crate::drivers::ad5791::BOARD_REFERENCES_V),
    /// ±10 V: LSB ≈ 19.07 µV).
    pub fn ads8688_ad5791(
        delta_f: DeltaFCalibration,
        position: PositionCalibration,
    ) -> Result<Self, CalibrationError> {
        let adc = CodeScale::bipolar(10.24)?;
        Ok(Self {
            delta_f_scale: adc,
            delta_f,
            x_scale: adc,
            y_scale: adc,
            position,
            bias_scale: *crate::drivers::ad5791::Ad5791Config::board()?.scale(),
        })
    }
}

/// An ADC conversion of `volts`: the nearest code (clipped to the end code
/// beyond the span), back to volts; an end code is reported as saturated.
fn adc<const B: u32>(scale: &CodeScale<B>, volts: f32) -> Result<f32, Saturated<f32>> {
    let code = match scale.to_code(volts) {
        Ok(code) => code,
        Err(ToCodeError::Saturated(s)) => s.nearest,
        // No voltage, no code: let the NaN through (only an injection or a
        // broken model produces one).
        Err(ToCodeError::NotANumber) => return Ok(f32::NAN),
    };
    scale.to_volts_checked(code)
}

fn read_channel<const B: u32, E>(
    scale: &CodeScale<B>,
    volts: f32,
    signal: Signal,
    to_unit: impl Fn(f32) -> f32,
) -> Result<f32, ReadError<E>> {
    adc(scale, volts)
        .map(&to_unit)
        .map_err(|s| ReadError::Saturated {
            signal,
            end: s.end,
            clipped: to_unit(s.nearest),
        })
}

fn axis_volts(cal: &AxisCalibration, angstrom: f32) -> f32 {
    (angstrom - cal.offset_angstrom()) / cal.angstrom_per_volt()
}

// ---- the front end --------------------------------------------------------

/// The error an injected converter failure reports.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct EmulatedBusError;

/// A one-shot failure for the next matching call (see
/// [`PlantFrontEnd::inject`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Injection {
    /// The next Δf read fails with a bus error (the sample instant still
    /// passes).
    DeltaFBusError,
    /// The next Δf read returns NaN (a broken PLL or driver).
    DeltaFNotANumber,
    /// The next position read fails with a bus error.
    PositionBusError,
    /// The next bias write fails with a bus error (nothing is applied).
    BiasBusError,
}

impl Injection {
    const fn bit(self) -> u8 {
        match self {
            Injection::DeltaFBusError => 1 << 0,
            Injection::DeltaFNotANumber => 1 << 1,
            Injection::PositionBusError => 1 << 2,
            Injection::BiasBusError => 1 << 3,
        }
    }
}

/// The emulated microscope behind converters: plant, scan and dip map as
/// an [`AnalogFrontEnd`](crate::frontend::AnalogFrontEnd) (see the module
/// docs for the timing).
#[derive(Clone, Debug)]
pub struct PlantFrontEnd<M> {
    plant: Plant,
    scan: ScanGenerator,
    map: M,
    window: BiasRange,
    converters: Option<Converters>,
    /// `injected != 0 || converters.is_some()`: the per-sample paths test
    /// this one flag and leave the exact, fault-free case straight.
    special: bool,
    /// `map.pixel_only()`, asked once.
    pixel_only: bool,
    dips: DipPositions,
    /// The pixel `dips` was looked up at.
    dips_pixel: (u16, u16),
    applied: f32,
    started: bool,
    /// The scan holds the tip where it is ([`Self::set_paused`]).
    paused: bool,
    samples: u64,
    injected: u8,
    /// The sample's drift (its clock at sample 0).
    drift: Drift,
    /// `!drift.is_still()`: then `pixel_only` is false and every lookup
    /// goes through [`Self::drifted_dips`].
    drifting: bool,
}

impl<M: DipMap> PlantFrontEnd<M> {
    /// An exact (unquantised) front end at the scan's first sample, the DAC
    /// holding `vb0` (V, inside `window`) and the PLL settled there; noise
    /// seed `seed`, sample period the scan's.
    pub fn new(
        plant: &PlantParams,
        seed: u64,
        vb0: f32,
        scan: ScanGenerator,
        map: M,
        window: BiasRange,
    ) -> Result<Self, ParamError> {
        Self::drifting(plant, seed, vb0, scan, map, window, Drift::NONE)
    }

    /// [`Self::new`] over a sample that drifts by `drift` (the dips at
    /// the first sample, where the PLL settles, already drifted by
    /// `drift.t0`). A still drift is exactly [`Self::new`].
    pub fn drifting(
        plant: &PlantParams,
        seed: u64,
        vb0: f32,
        scan: ScanGenerator,
        map: M,
        window: BiasRange,
        drift: Drift,
    ) -> Result<Self, ParamError> {
        if !window.contains(vb0) {
            return Err(ParamError::range(
                "vb0",
                vb0,
                window.min_v(),
                window.max_v(),
            ));
        }
        let drifting = !drift.is_still();
        let point = scan.point();
        let dips = if drifting {
            drift.dips_at(&map, &point, 0.0, scan.params())
        } else {
            map.dips_at(&point)
        };
        Ok(Self {
            plant: Plant::new(plant, scan.ts(), seed, vb0, dips)?,
            scan,
            pixel_only: map.pixel_only() && !drifting,
            map,
            window,
            converters: None,
            special: false,
            dips,
            dips_pixel: (point.px, point.py),
            applied: vb0,
            started: false,
            paused: false,
            samples: 0,
            injected: 0,
            drift,
            drifting,
        })
    }

    /// Quantises every value through `converters` from now on. The window
    /// must fit the DAC scale (`OutsideConverterSpan`); the bias already
    /// held is rounded to its DAC code.
    pub fn with_converters(mut self, converters: Converters) -> Result<Self, CalibrationError> {
        self.window = self.window.check_within(&converters.bias_scale)?;
        if let Ok(code) = converters.bias_scale.to_code(self.applied) {
            self.applied = converters.bias_scale.to_volts(code);
        }
        self.converters = Some(converters);
        self.special = true;
        Ok(self)
    }

    /// Arms a one-shot failure of the next matching call (several kinds
    /// may be armed at once).
    pub fn inject(&mut self, injection: Injection) {
        self.injected |= injection.bit();
        self.special = true;
    }

    fn take(&mut self, injection: Injection) -> bool {
        let armed = self.injected & injection.bit() != 0;
        self.injected &= !injection.bit();
        self.special = self.injected != 0 || self.converters.is_some();
        armed
    }

    /// Pauses or resumes the scan: while paused the tip stays where it is
    /// (the sample instants, the PLL and the noise go on). What an SPM
    /// controller's scan does when its bias loop holds and the lock is
    /// re-established before the scan goes on.
    pub fn set_paused(&mut self, paused: bool) {
        self.paused = paused;
    }

    /// The plant (spectrum, noise-free PLL output).
    pub fn plant(&self) -> &Plant {
        &self.plant
    }

    /// The scan generator.
    pub fn scan(&self) -> &ScanGenerator {
        &self.scan
    }

    /// The dip map.
    pub fn map(&self) -> &M {
        &self.map
    }

    /// The converter model, if quantised.
    pub fn converters(&self) -> Option<&Converters> {
        self.converters.as_ref()
    }

    /// The tip position at the current sample.
    pub fn point(&self) -> ScanPoint {
        self.scan.point()
    }

    /// The pixel (column, row) under the tip at the current sample.
    #[inline]
    pub fn pixel(&self) -> (u16, u16) {
        let p = self.scan.point_ref();
        (p.px, p.py)
    }

    /// The dip positions under the tip at the current sample.
    pub fn dips(&self) -> DipPositions {
        self.dips
    }

    /// The bias the DAC holds (applied during the current period), V.
    pub fn applied_bias(&self) -> f32 {
        self.applied
    }

    /// The noise-free PLL output at the current sample instant, Hz.
    pub fn true_delta_f(&self) -> f32 {
        self.plant.pll_output()
    }

    /// Sample instants so far (calls of `read_delta_f`).
    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// The sample's drift.
    pub fn drift(&self) -> &Drift {
        &self.drift
    }

    /// The dips under the tip at sample `self.samples` on a drifting
    /// sample (out of line: the still sample's path stays as it was).
    #[cold]
    #[inline(never)]
    fn drifted_dips(&self) -> DipPositions {
        let t = self.samples as f64 * f64::from(self.scan.ts());
        self.drift
            .dips_at(&self.map, self.scan.point_ref(), t, self.scan.params())
    }
}

impl<M: DipMap> DeltaFInput for PlantFrontEnd<M> {
    type Error = EmulatedBusError;

    /// A sample instant: finishes the previous period, moves the scan on,
    /// reads the PLL (see the module docs).
    #[inline(always)]
    fn read_delta_f(&mut self) -> Result<f32, ReadError<EmulatedBusError>> {
        if self.started {
            self.plant.apply(self.applied, self.dips);
            if !self.paused {
                self.scan.advance();
                let point = self.scan.point_ref();
                let pixel = (point.px, point.py);
                if !(self.pixel_only && pixel == self.dips_pixel) {
                    self.dips = if self.drifting {
                        self.drifted_dips()
                    } else {
                        self.map.dips_at(point)
                    };
                    self.dips_pixel = pixel;
                }
            } else if self.drifting {
                // The tip waits, the sample drifts on.
                self.dips = self.drifted_dips();
            }
        }
        self.started = true;
        self.samples += 1;
        // Always drawn, so injections do not shift the noise sequence.
        let hz = self.plant.measure();
        if self.special {
            self.delta_f_special(hz)
        } else {
            Ok(hz)
        }
    }
}

impl<M: DipMap> PlantFrontEnd<M> {
    /// The Δf reading with an injection armed or converters.
    #[cold]
    #[inline(never)]
    fn delta_f_special(&mut self, hz: f32) -> Result<f32, ReadError<EmulatedBusError>> {
        if self.injected != 0 {
            if self.take(Injection::DeltaFBusError) {
                return Err(ReadError::Converter(EmulatedBusError));
            }
            if self.take(Injection::DeltaFNotANumber) {
                return Ok(f32::NAN);
            }
        }
        match &self.converters {
            None => Ok(hz),
            Some(c) => {
                let cal = c.delta_f;
                let volts = (hz - cal.offset_hz()) / cal.hz_per_volt();
                read_channel(&c.delta_f_scale, volts, Signal::DeltaF, |v| cal.hz(v))
            }
        }
    }
}

impl<M: DipMap> PositionInput for PlantFrontEnd<M> {
    type Error = EmulatedBusError;

    #[inline(always)]
    fn read_position(&mut self) -> Result<Position, ReadError<EmulatedBusError>> {
        if self.special {
            return self.position_special();
        }
        let p = self.scan.point_ref();
        Ok(Position {
            x_angstrom: p.x,
            y_angstrom: p.y,
        })
    }
}

impl<M: DipMap> PlantFrontEnd<M> {
    /// The position reading with an injection armed or converters.
    #[cold]
    #[inline(never)]
    fn position_special(&mut self) -> Result<Position, ReadError<EmulatedBusError>> {
        if self.injected != 0 && self.take(Injection::PositionBusError) {
            return Err(ReadError::Converter(EmulatedBusError));
        }
        let p = self.scan.point_ref();
        let (x, y) = (p.x, p.y);
        match &self.converters {
            None => Ok(Position {
                x_angstrom: x,
                y_angstrom: y,
            }),
            Some(c) => {
                let (cx, cy) = (c.position.x, c.position.y);
                Ok(Position {
                    x_angstrom: read_channel(&c.x_scale, axis_volts(&cx, x), Signal::X, |v| {
                        cx.angstrom(v)
                    })?,
                    y_angstrom: read_channel(&c.y_scale, axis_volts(&cy, y), Signal::Y, |v| {
                        cy.angstrom(v)
                    })?,
                })
            }
        }
    }
}

impl<M: DipMap> BiasOutput for PlantFrontEnd<M> {
    type Error = EmulatedBusError;

    /// Checks the window (refusing, never clamping), rounds to a DAC code
    /// if quantised, and holds the result from this sample instant to the
    /// next.
    #[inline]
    fn write_bias(&mut self, volts: f32) -> Result<f32, BiasError<EmulatedBusError>> {
        // (NaN fails `contains`.)
        if !self.special && self.window.contains(volts) {
            self.applied = volts;
            return Ok(volts);
        }
        self.write_bias_special(volts)
    }

    fn bias_range(&self) -> BiasRange {
        self.window
    }
}

impl<M: DipMap> PlantFrontEnd<M> {
    /// A bias write with an injection armed, converters, or a request the
    /// window refuses.
    #[cold]
    #[inline(never)]
    fn write_bias_special(&mut self, volts: f32) -> Result<f32, BiasError<EmulatedBusError>> {
        if self.injected != 0 && self.take(Injection::BiasBusError) {
            return Err(BiasError::Converter(EmulatedBusError));
        }
        let volts = self.window.check(volts)?;
        let actual = match &self.converters {
            None => volts,
            Some(c) => match c.bias_scale.to_code(volts) {
                Ok(code) => c.bias_scale.to_volts(code),
                Err(ToCodeError::Saturated(s)) => return Err(BiasError::Saturated(s.end)),
                Err(ToCodeError::NotANumber) => return Err(BiasError::NotANumber),
            },
        };
        self.applied = actual;
        Ok(actual)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::float_cmp)]
mod tests {
    extern crate std;

    use super::*;
    use crate::frontend::RangeEnd;
    use sqdm_core::SpectrumParams;

    const TS: f32 = 5e-3;

    fn window() -> BiasRange {
        BiasRange::new(
            -5.0,
            5.0,
            crate::drivers::ad5791::Ad5791Config::board()
                .unwrap()
                .scale(),
        )
        .unwrap()
    }

    fn scan(pixels: u16, lines: u16, pass_time: f32) -> ScanGenerator {
        ScanGenerator::new(ScanParams::new(100.0, pixels, lines, pass_time), TS).unwrap()
    }

    /// Dips that move with the pixel, so a wrong pixel/period pairing shows.
    fn moving(px: u16, py: u16) -> DipPositions {
        DipPositions {
            v_neg: -1.3 + 1e-3 * f32::from(px) - 2e-3 * f32::from(py),
            v_pos: 4.3,
        }
    }

    #[test]
    fn readings_equal_plant_step_with_the_written_bias_one_sample_later() {
        let params = PlantParams::paper(); // with noise
        let s = scan(8, 2, 0.1);
        let mut fe = PlantFrontEnd::new(&params, 42, -1.29, s, moving, window()).unwrap();
        let first = fe.dips();
        let mut reference = Plant::new(&params, TS, 42, -1.29, first).unwrap();
        let mut held = -1.29f32;
        let mut dips = first;
        for n in 0..400u32 {
            let y = fe.read_delta_f().unwrap();
            let expected = if n == 0 {
                reference.measure()
            } else {
                // The bias held during period n−1, over the pixel of n−1.
                reference.step(held, dips)
            };
            assert_eq!(y.to_bits(), expected.to_bits(), "sample {n}");
            let pos = fe.read_position().unwrap();
            assert_eq!(pos.x_angstrom, fe.point().x);
            dips = fe.dips();
            assert_eq!(dips, moving(fe.point().px, fe.point().py));
            // Some periods without a write: the DAC keeps its value.
            if n % 7 != 3 {
                held = -1.29 + 1e-3 * (n as f32 * 0.1).sin();
                assert_eq!(fe.write_bias(held), Ok(held));
            }
            assert_eq!(fe.applied_bias(), held);
        }
        assert_eq!(fe.samples(), 400);
    }

    #[test]
    fn a_bias_step_is_first_seen_at_the_next_sample() {
        let params = PlantParams {
            noise_sigma: 0.0,
            ..PlantParams::paper()
        };
        let map = ConstantMap(SpectrumParams::paper_positions());
        let mut fe = PlantFrontEnd::new(&params, 1, 0.0, scan(4, 1, 1.0), map, window()).unwrap();
        let spectrum = *fe.plant().spectrum();
        let f0 = spectrum.delta_f(0.0f32, map.0);
        let f1 = spectrum.delta_f(1.0f32, map.0);
        assert_eq!(fe.read_delta_f().unwrap(), f0); // tick 0, nothing written
        assert_eq!(fe.read_delta_f().unwrap(), f0); // tick 1: DAC still at 0 V
        fe.write_bias(1.0).unwrap(); // tick 1 writes
        let y1 = fe.read_delta_f().unwrap(); // tick 2 sees one period of it
        let a = (-10.0f64 * f64::from(TS)).exp();
        let expected = f64::from(f1) + (f64::from(f0) - f64::from(f1)) * a;
        assert!(
            (f64::from(y1) - expected).abs() < 1e-5,
            "{y1} vs {expected}"
        );
    }

    /// A map that is a plane in x and y, looked up at every sample.
    struct Plane;

    impl DipMap for Plane {
        fn dips_at(&self, point: &ScanPoint) -> DipPositions {
            DipPositions {
                v_neg: -1.3 + 1e-3 * point.x,
                v_pos: 4.3 + 2e-3 * point.y,
            }
        }
    }

    #[test]
    fn drift_moves_the_dips_by_exactly_v_t() {
        let params = PlantParams {
            noise_sigma: 0.0,
            ..PlantParams::paper()
        };
        // 10 px over 100 Å, 4 lines, 0.5 s per pass (100 samples).
        let s = scan(10, 4, 0.5);
        // 6 Å/s along x, −3 Å/s along y, 2 s drifted before the first sample.
        let drift = Drift::per_minute(360.0, -180.0).starting_at(2.0);
        let mut fe = PlantFrontEnd::drifting(&params, 1, -1.3, s, Plane, window(), drift).unwrap();
        // The first read is sample instant 0; every further one moves on.
        fe.read_delta_f().unwrap();
        for n in 0..600u32 {
            if n > 0 {
                fe.read_delta_f().unwrap();
            }
            let p = fe.point();
            let t = 2.0 + f64::from(n) * f64::from(TS);
            // Independently: the plane at (x − vx·t, y − vy·t), clamped to
            // the raster 0 … 100 Å × 0 … 40 Å.
            let x = (f64::from(p.x) - 6.0 * t).clamp(0.0, 100.0);
            let y = (f64::from(p.y) + 3.0 * t).clamp(0.0, 40.0);
            let d = fe.dips();
            assert!((f64::from(d.v_neg) - (-1.3 + 1e-3 * x)).abs() < 1e-5, "{n}");
            assert!((f64::from(d.v_pos) - (4.3 + 2e-3 * y)).abs() < 1e-5, "{n}");
        }
        // A pixel map moves by whole pixels: after 5 s at 6 Å/s the tip over
        // column 8 sees column 5 (30 Å = 3 px), rows clamp at the first.
        let drift = Drift::per_minute(360.0, 0.0).starting_at(5.0);
        let fe = PlantFrontEnd::drifting(&params, 1, -1.29, s, moving, window(), drift).unwrap();
        let p = fe.point();
        let shifted = drift.shifted(&p, 0.0, s.params());
        assert_eq!(shifted.x, (p.x - 30.0).max(0.0));
        let mut at = p;
        at.x = 85.0;
        at.px = 8;
        assert_eq!(drift.shifted(&at, 0.0, s.params()).px, 5);
        assert_eq!(drift.dips_at(&moving, &at, 0.0, s.params()), moving(5, 0));
        // Far beyond the edge: the edge pixel.
        assert_eq!(drift.dips_at(&moving, &at, 1e4, s.params()), moving(0, 0));
        // A still drift is no drift.
        assert!(Drift::NONE.is_still());
        assert_eq!(Drift::NONE.shifted(&at, 1e4, s.params()), at);
    }

    #[test]
    fn periodic_map_repeats_its_cell() {
        let a = DipPositions {
            v_neg: -1.3,
            v_pos: 4.3,
        };
        let b = DipPositions {
            v_neg: -1.2,
            v_pos: 4.2,
        };
        let map = PeriodicMap::<2, 1> { cells: [[a, b]] };
        let at = |px, py| ScanPoint {
            x: 0.0,
            y: 0.0,
            px,
            py,
            pass: 0,
            direction: sqdm_core::Direction::Forward,
            sample_in_pass: 0,
            finished: false,
        };
        assert_eq!(map.dips_at(&at(0, 0)), a);
        assert_eq!(map.dips_at(&at(1, 5)), b);
        assert_eq!(map.dips_at(&at(6, 3)), a);
    }

    fn quantised(noise: f32) -> PlantFrontEnd<ConstantMap> {
        let params = PlantParams {
            noise_sigma: noise,
            ..PlantParams::paper()
        };
        let axis = AxisCalibration::new(10.0, 0.0).unwrap(); // 10 Å/V
        let conv = Converters::ads8688_ad5791(
            DeltaFCalibration::new(1.0, 0.0).unwrap(), // 1 Hz/V
            PositionCalibration::new(axis, axis),
        )
        .unwrap();
        let map = ConstantMap(SpectrumParams::paper_positions());
        PlantFrontEnd::new(&params, 3, -1.3, scan(10, 2, 0.5), map, window())
            .unwrap()
            .with_converters(conv)
            .unwrap()
    }

    #[test]
    fn quantised_readings_and_writes_go_through_the_code_scales() {
        let mut fe = quantised(0.0);
        let lsb_hz = 312.5e-6; // 1 Hz/V
        let lsb_v = 20.0 / 1_048_575.0;
        for n in 0..300 {
            let y = fe.read_delta_f().unwrap();
            let truth = fe.true_delta_f();
            assert!((y - truth).abs() <= 0.5 * lsb_hz + 1e-6, "{y} vs {truth}");
            let code = (y + 10.24) / lsb_hz;
            assert!((code - code.round()).abs() < 1e-2, "not on a code: {y}");
            let p = fe.read_position().unwrap();
            assert!((p.x_angstrom - fe.point().x).abs() <= 0.5 * 312.5e-6 * 10.0 + 1e-4);
            let want = -1.3 + 1e-3 * (n as f32 * 0.37).sin();
            let got = fe.write_bias(want).unwrap();
            assert!((got - want).abs() <= 0.5 * lsb_v + 1e-6);
            assert_eq!(fe.applied_bias(), got);
        }
        // The window refuses, the DAC keeps its value.
        let held = fe.applied_bias();
        assert!(matches!(
            fe.write_bias(7.0),
            Err(BiasError::OutsideSafeRange { .. })
        ));
        assert_eq!(fe.write_bias(f32::NAN), Err(BiasError::NotANumber));
        assert_eq!(fe.applied_bias(), held);
    }

    #[test]
    fn a_clipped_delta_f_is_reported_as_saturated() {
        // 0.1 Hz/V: the ±10.24 V ADC spans ±1.024 Hz, Δf ≈ −4.8 Hz clips.
        let params = PlantParams {
            noise_sigma: 0.0,
            ..PlantParams::paper()
        };
        let axis = AxisCalibration::new(10.0, 0.0).unwrap();
        let conv = Converters::ads8688_ad5791(
            DeltaFCalibration::new(0.1, 0.0).unwrap(),
            PositionCalibration::new(axis, axis),
        )
        .unwrap();
        let map = ConstantMap(SpectrumParams::paper_positions());
        let mut fe = PlantFrontEnd::new(&params, 3, -1.3, scan(10, 2, 0.5), map, window())
            .unwrap()
            .with_converters(conv)
            .unwrap();
        match fe.read_delta_f() {
            Err(ReadError::Saturated {
                signal: Signal::DeltaF,
                end: RangeEnd::Low,
                clipped,
            }) => assert!((clipped + 1.024).abs() < 1e-4),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn injections_fail_once() {
        let mut fe = quantised(0.03);
        fe.inject(Injection::DeltaFBusError);
        fe.inject(Injection::PositionBusError);
        fe.inject(Injection::BiasBusError);
        assert_eq!(
            fe.read_delta_f(),
            Err(ReadError::Converter(EmulatedBusError))
        );
        assert_eq!(
            fe.read_position(),
            Err(ReadError::Converter(EmulatedBusError))
        );
        let before = fe.applied_bias();
        assert_eq!(
            fe.write_bias(-1.2),
            Err(BiasError::Converter(EmulatedBusError))
        );
        assert_eq!(fe.applied_bias(), before);
        assert!(fe.read_delta_f().unwrap().is_finite());
        assert!(fe.read_position().is_ok());
        assert!(fe.write_bias(-1.2).is_ok());
        fe.inject(Injection::DeltaFNotANumber);
        assert!(fe.read_delta_f().unwrap().is_nan());
        assert!(fe.read_delta_f().unwrap().is_finite());
    }

    #[test]
    fn initial_bias_and_window_are_checked() {
        let map = ConstantMap(SpectrumParams::paper_positions());
        let e = PlantFrontEnd::new(
            &PlantParams::paper(),
            1,
            6.0,
            scan(4, 1, 1.0),
            map,
            window(),
        )
        .unwrap_err();
        assert_eq!(e.field, "vb0");
        let wide = BiasRange::new(
            -12.0,
            12.0,
            &CodeScale::<20>::from_end_codes(-12.0, 12.0).unwrap(),
        )
        .unwrap();
        let fe =
            PlantFrontEnd::new(&PlantParams::paper(), 1, 0.0, scan(4, 1, 1.0), map, wide).unwrap();
        let axis = AxisCalibration::new(10.0, 0.0).unwrap();
        let conv = Converters::ads8688_ad5791(
            DeltaFCalibration::new(1.0, 0.0).unwrap(),
            PositionCalibration::new(axis, axis),
        )
        .unwrap();
        assert!(matches!(
            fe.with_converters(conv),
            Err(CalibrationError::OutsideConverterSpan(_))
        ));
    }
}
