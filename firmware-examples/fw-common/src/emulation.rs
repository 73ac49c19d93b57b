//! The emulated measurement the firmware runs every sample, built from
//! sqdm-hal's pieces so that firmware and host emulator share the loop:
//!
//! * the microscope: [`PlantFrontEnd`] — sqdm-core's plant (spectrum, PLL,
//!   noise) under sqdm-hal's raster [`ScanGenerator`] over the embedded map
//!   ([`EmbeddedMap`]), behind the converter model of the intended board
//!   (ADS8688 inputs, AD5791 bias DAC: every value is quantised to codes);
//! * the loop: [`SampleLoop`] — pass detection from the measured x, the
//!   2DOF controller (`TwoDof::step_f32`: sqdm's tracker + feedforward),
//!   the bias write, safe hold and overrun policy;
//! * the image: the mean Vb per image pixel over its forward-pass samples.
//!
//! Generic over the controller's number type `T` (`f32`, or sqdm-core's
//! fixed-point `Fx`). The plant always runs in `f32`: it stands for the
//! real microscope, not for the controller.

use crate::config::{self, Variant, FF_BINS};
use crate::geometry::{self, LINES, PIXELS, SAMPLES_PER_LINE, TOTAL_SAMPLES};
use crate::map::EmbeddedMap;
use sqdm_core::num::Accumulator;
use sqdm_core::{ControllerParams, Direction, ParamError, Real, TwoDof};
use sqdm_hal::emulation::{Converters, DipMap, PlantFrontEnd, ScanGenerator};
use sqdm_hal::frontend::{
    AxisCalibration, BiasError, BiasOutput, BiasRange, CalibrationError, DeltaFCalibration,
    DeltaFInput, LineDetector, Position, PositionCalibration, PositionInput, ReadError,
};
use sqdm_hal::sample_loop::{
    ConfigError, Counters, Deadline, LoopConfig, Mode, SampleLoop, TickReport,
};

/// Where the time of one sample goes, for timing probes (see [`Probe`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    /// sqdm-hal's `SampleLoop::tick` itself: pass detection, controller,
    /// mode logic (what a board runs, besides its converter transfers).
    Loop,
    /// The emulated converters: plant, scan generator, dip map, code
    /// quantisation (on a board: the SPI transfers instead).
    FrontEnd,
    /// Image bookkeeping of this module.
    Record,
}

/// Told at every boundary between [`Phase`]s of [`ScanLoop::tick`] which
/// phase the time since the previous call belonged to (e.g. to read a
/// cycle counter). `()` is the no-op probe.
pub trait Probe {
    /// The time since the previous call was spent in `phase`.
    fn mark(&mut self, phase: Phase);
}

impl Probe for () {
    #[inline(always)]
    fn mark(&mut self, _phase: Phase) {}
}

/// Why the emulated measurement could not be set up. Every variant is a
/// rejected parameter, reported by the constructor that checked it.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum SetupError {
    /// sqdm-core rejected a controller, plant or scan parameter
    /// (`TwoDof::new`, `Plant::new`, `ScanGenerator::new`).
    Param(ParamError),
    /// sqdm-hal rejected a calibration or converter range.
    Calibration(CalibrationError),
    /// sqdm-hal's `SampleLoop::new` rejected the loop configuration.
    Config(ConfigError),
}

impl From<ParamError> for SetupError {
    fn from(e: ParamError) -> Self {
        SetupError::Param(e)
    }
}

impl From<CalibrationError> for SetupError {
    fn from(e: CalibrationError) -> Self {
        SetupError::Calibration(e)
    }
}

impl From<ConfigError> for SetupError {
    fn from(e: ConfigError) -> Self {
        SetupError::Config(e)
    }
}

/// The emulated microscope as the loop sees it.
pub type EmulatedFrontEnd = PlantFrontEnd<EmbeddedMap>;

/// A front end that tells a [`Probe`] when each converter call starts and
/// ends, so the loop's own time and the front end's can be told apart.
struct Timed<'a, F, P> {
    fe: &'a mut F,
    probe: &'a mut P,
}

impl<F: DeltaFInput, P: Probe> DeltaFInput for Timed<'_, F, P> {
    type Error = F::Error;
    #[inline(always)]
    fn read_delta_f(&mut self) -> Result<f32, ReadError<F::Error>> {
        self.probe.mark(Phase::Loop);
        let r = self.fe.read_delta_f();
        self.probe.mark(Phase::FrontEnd);
        r
    }
}

impl<F: PositionInput, P: Probe> PositionInput for Timed<'_, F, P> {
    type Error = F::Error;
    #[inline(always)]
    fn read_position(&mut self) -> Result<Position, ReadError<F::Error>> {
        self.probe.mark(Phase::Loop);
        let r = self.fe.read_position();
        self.probe.mark(Phase::FrontEnd);
        r
    }
}

impl<F: BiasOutput, P: Probe> BiasOutput for Timed<'_, F, P> {
    type Error = F::Error;
    #[inline(always)]
    fn write_bias(&mut self, volts: f32) -> Result<f32, BiasError<F::Error>> {
        self.probe.mark(Phase::Loop);
        let r = self.fe.write_bias(volts);
        self.probe.mark(Phase::FrontEnd);
        r
    }
    fn bias_range(&self) -> BiasRange {
        self.fe.bias_range()
    }
}

/// Sample loop + emulated front end + image: the whole emulated measurement.
pub struct ScanLoop<T: Real> {
    sl: SampleLoop<T, FF_BINS>,
    fe: EmulatedFrontEnd,
    ticks: u32,
    image: [[Accumulator<f32>; PIXELS]; LINES],
    counts: [[u16; PIXELS]; LINES],
}

impl<T: Real> ScanLoop<T> {
    /// Builds front end and loop for `variant` ([`config::controller_params`])
    /// and starts it; see [`ScanLoop::with_params`].
    pub fn new(variant: Variant) -> Result<Self, SetupError> {
        Self::with_params(&config::controller_params(variant))
    }

    /// Builds front end and loop for `params` and starts the loop
    /// (`SampleLoop::resume`) with the feedforward switched on (it engages
    /// by itself after `params.feedforward.engage_after_passes` passes).
    /// The controller is built on [`config::spectrum_model`] at the dips
    /// under the first sample, and the bias starts at its operating point
    /// ([`config::operating_point`], procedure step 2: move to the
    /// reference point), the DAC and the plant's PLL settled there.
    pub fn with_params(params: &ControllerParams) -> Result<Self, SetupError> {
        let scan = ScanGenerator::new(config::scan_params(), params.ts)?;
        let first = EmbeddedMap.dips_at(&scan.point());
        let model = config::spectrum_model(first);
        let controller = TwoDof::<T>::new(params, &model.build()?, model.dips, FF_BINS)?;
        let vb0 = config::operating_point(params, first)?.bias;
        let axis = AxisCalibration::new(config::POSITION_ANGSTROM_PER_VOLT, 0.0)?;
        let converters = Converters::ads8688_ad5791(
            DeltaFCalibration::new(config::DELTA_F_HZ_PER_VOLT, 0.0)?,
            PositionCalibration::new(axis, axis),
        )?;
        let (lo, hi) = config::BIAS_LIMITS_V;
        let window = BiasRange::new(lo, hi, &converters.bias_scale)?;
        let fe = PlantFrontEnd::new(
            &config::plant_params(),
            config::PLANT_SEED,
            vb0,
            scan,
            EmbeddedMap,
            window,
        )?
        .with_converters(converters)?;
        let detector = LineDetector::new(config::LINE_HYSTERESIS_ANGSTROM)?;
        let mut sl = SampleLoop::new(controller, vb0, LoopConfig::new(window, detector))?;
        sl.set_feedforward(true);
        sl.resume();
        Ok(Self {
            sl,
            fe,
            ticks: 0,
            image: [[Accumulator::new(0.0); PIXELS]; LINES],
            counts: [[0; PIXELS]; LINES],
        })
    }

    /// The sample loop (controller, state, counters, mode).
    pub fn sample_loop(&self) -> &SampleLoop<T, FF_BINS> {
        &self.sl
    }

    /// The emulated front end (plant, scan position, converters).
    pub fn front_end(&self) -> &EmulatedFrontEnd {
        &self.fe
    }

    /// The controller configuration.
    pub fn controller(&self) -> &TwoDof<T> {
        self.sl.controller()
    }

    /// The loop's counters.
    pub fn counters(&self) -> &Counters {
        self.sl.counters()
    }

    /// The loop's mode.
    pub fn mode(&self) -> Mode {
        self.sl.mode()
    }

    /// Samples run so far.
    pub fn samples(&self) -> u32 {
        self.ticks
    }

    /// Lines of the raster completed (forward and backward pass).
    pub fn lines_done(&self) -> u32 {
        self.ticks / SAMPLES_PER_LINE
    }

    /// Whether the raster is complete.
    pub fn finished(&self) -> bool {
        self.ticks >= TOTAL_SAMPLES
    }

    /// One sample: `SampleLoop::tick` on the emulated front end, then the
    /// image. `deadline` is the timer's overrun flag. `None` once the
    /// raster is complete (nothing is done then).
    #[inline]
    pub fn tick(
        &mut self,
        deadline: &mut impl Deadline,
        probe: &mut impl Probe,
    ) -> Option<TickReport> {
        if self.finished() {
            return None;
        }
        let report = {
            let mut fe = Timed {
                fe: &mut self.fe,
                probe: &mut *probe,
            };
            self.sl.tick(&mut fe, deadline)
        };
        probe.mark(Phase::Loop);

        self.ticks += 1;
        // The bias of this tick is applied over the point read this tick.
        let point = self.fe.point();
        if point.direction == Direction::Forward {
            let (j, i) = (usize::from(point.py), geometry::image_pixel(point.px));
            if let (Some(acc), Some(n)) = (
                self.image.get_mut(j).and_then(|r| r.get_mut(i)),
                self.counts.get_mut(j).and_then(|r| r.get_mut(i)),
            ) {
                acc.add(report.vb);
                *n = n.saturating_add(1);
            }
        }
        probe.mark(Phase::Record);
        Some(report)
    }

    /// Line `j` of the image so far (see [`ScanLoop::image`]).
    pub fn image_row(&self, j: usize) -> [f32; PIXELS] {
        let mut row = [f32::NAN; PIXELS];
        if let (Some(acc), Some(n)) = (self.image.get(j), self.counts.get(j)) {
            for ((o, a), &n) in row.iter_mut().zip(acc).zip(n) {
                if n > 0 {
                    *o = a.value() / n as f32;
                }
            }
        }
        row
    }

    /// The image so far: mean Vb per pixel over its forward-pass samples
    /// (NaN where a pixel has no sample yet), V.
    pub fn image(&self) -> [[f32; PIXELS]; LINES] {
        let mut img = [[f32::NAN; PIXELS]; LINES];
        for (j, row) in img.iter_mut().enumerate() {
            *row = self.image_row(j);
        }
        img
    }
}
