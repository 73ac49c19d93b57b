//! [`Core`]: what the sample interrupt owns.

use heapless::Deque;
use sqdm_core::{Direction, Real, Status};

use super::lines::LineStore;
use super::sweep::{Phase, Sweep};
use super::TELEMETRY_RING;
use crate::frontend::AnalogFrontEnd;
use crate::protocol::messages::{
    BoardStatus, LineStatus, LinkCounters, PilBias, PilSample, StateCode, SweepPoint, SweepState,
    TelemetrySample, TelemetryStatus,
};
use crate::protocol::pil::PilFrontEnd;
use crate::sample_loop::{Deadline, Events, Mode, NoDeadline, SampleLoop, TickReport};

/// What the sample interrupt owns: the [`SampleLoop`] (feedforward and
/// line capacity `N`), the last `L` completed lines, the telemetry ring
/// and the sweep. Shared with the [`Handler`](super::Handler) through a [`Lock`](super::Lock).
#[derive(Clone, Debug)]
pub struct Core<T, const N: usize, const L: usize> {
    pub(super) sample_loop: SampleLoop<T, N>,
    pub(super) ticks: u64,
    pub(super) dac_v: f32,
    pub(super) pending_bias: Option<f32>,
    pub(super) decimation: u16,
    pub(super) decimation_count: u16,
    pub(super) telemetry: Deque<TelemetrySample, TELEMETRY_RING>,
    pub(super) telemetry_sent: u32,
    pub(super) telemetry_dropped: u32,
    pub(super) lines: LineStore<N, L>,
    pub(super) sweep: Sweep,
    pub(super) arms: u32,
    pub(super) last_pil: Option<PilBias>,
    /// The last step was a re-acquisition (the tracker's recovery).
    pub(super) recovering: bool,
    /// The last step's re-acquisition had searched its whole range.
    pub(super) dip_lost: bool,
    /// Longest tick in core cycles, from the board's own measurement
    /// ([`Core::record_tick_cycles`]); `None` while it reports none.
    pub(super) tick_cycles_max: Option<u32>,
}

impl<T: Real, const N: usize, const L: usize> Core<T, N, L> {
    /// A core around a loop (normally built by [`board`](super::board)).
    pub fn new(sample_loop: SampleLoop<T, N>) -> Self {
        Self {
            sample_loop,
            ticks: 0,
            dac_v: f32::NAN,
            pending_bias: None,
            decimation: 0,
            decimation_count: 0,
            telemetry: Deque::new(),
            telemetry_sent: 0,
            telemetry_dropped: 0,
            lines: LineStore::new(),
            sweep: Sweep::new(),
            arms: 0,
            last_pil: None,
            recovering: false,
            dip_lost: false,
            tick_cycles_max: None,
        }
    }

    /// Records how long one tick took, in core clock cycles (a board with
    /// a cycle counter calls this after each [`Core::tick`]); the longest
    /// is reported in [`BoardStatus::tick_cycles_max`]. A board that never
    /// calls it reports `None`.
    pub fn record_tick_cycles(&mut self, cycles: u32) {
        self.tick_cycles_max = Some(self.tick_cycles_max.map_or(cycles, |m| m.max(cycles)));
    }

    /// The longest tick recorded, in core clock cycles.
    pub fn tick_cycles_max(&self) -> Option<u32> {
        self.tick_cycles_max
    }

    /// Processor in the loop: one [`Core::tick`] on a sample measured by
    /// the host (a [`PilFrontEnd`] over it, the loop's safe window, no
    /// deadline: the tick runs in lockstep with the host). A sample with
    /// the index of the one answered last is a retry and gets the same
    /// answer without a tick; `Arm` forgets the last answer.
    pub fn pil_tick(&mut self, sample: &PilSample) -> PilBias {
        if let Some(last) = self.last_pil.filter(|l| l.tick == sample.tick) {
            return last;
        }
        let mut fe = PilFrontEnd::new(*sample, self.sample_loop.config().window);
        let report = self.tick(&mut fe, &mut NoDeadline);
        let bias = PilBias {
            tick: sample.tick,
            wrote: fe.written().is_some(),
            vb_mod: self.dac_v,
            vb: report.vb,
            state: StateCode::of_tick(report.mode, self.sweeping(), report.status),
            faults: report.faults.0,
            passes: report.passes,
        };
        self.last_pil = Some(bias);
        bias
    }

    /// One sample, called by the timer every Ts: the loop's tick, then the
    /// sweep step (if one runs), the line recorder and telemetry. Never
    /// blocks, never allocates, never panics.
    pub fn tick<F: AnalogFrontEnd, D: Deadline>(
        &mut self,
        fe: &mut F,
        deadline: &mut D,
    ) -> TickReport {
        let report = self.sample_loop.tick(fe, deadline);
        self.ticks = self.ticks.wrapping_add(1);
        if report.events.has(Events::WROTE) {
            self.dac_v = report.vb_mod;
        }
        let running = report.mode == Mode::Running;
        if !running {
            if let Some(vb) = self.pending_bias.take() {
                if let Ok(v) = fe.write_bias(vb) {
                    self.dac_v = v;
                }
            }
            if self.sweep.state == SweepState::Running {
                self.sweep_step(fe, report.delta_f);
            }
        } else {
            self.pending_bias = None;
        }

        if report.events.has(Events::DIP_SWITCH) {
            // An interleaved scan's dip ends its pass at the line's start:
            // the rest that follows is no pass (nothing is recorded until
            // the next turn).
            self.lines.finish();
        }
        if report.events.has(Events::PASS_START) {
            let layout = self.sample_loop.controller().params().feedforward;
            let direction = self
                .sample_loop
                .detector()
                .direction()
                .unwrap_or(Direction::Forward);
            self.lines.begin(
                report.passes.saturating_sub(1),
                direction,
                layout.x_start,
                layout.x_end,
                layout.bins,
            );
        }
        if report.events.has(Events::STEPPED) {
            self.recovering = report.status.has(Status::RECOVERING);
            self.dip_lost = report.status.has(Status::DIP_LOST);
            if !report.status.has(Status::HOLDING) {
                self.lines.record(report.x, report.y, report.vb);
            }
            if report.status.0 & (Status::RECOVERING | Status::HOLDING) != 0 {
                self.lines.interrupt();
            }
        } else if report.mode != Mode::Switching && !report.events.has(Events::DIP_SWITCH) {
            // Held or stopped while a pass runs: the pass is interrupted (an
            // interleaved scan's planned dip switch is not).
            self.lines.interrupt();
        }

        if self.decimation > 0 {
            self.decimation_count = self.decimation_count.saturating_add(1);
            if self.decimation_count >= self.decimation {
                self.decimation_count = 0;
                let sample = TelemetrySample {
                    tick: report.t as u32,
                    vb: report.vb,
                    vb_mod: report.vb_mod,
                    delta_f: report.delta_f,
                    x: report.x,
                    y: report.y,
                    error: report.error,
                    state: StateCode::of_tick(
                        report.mode,
                        self.sweep.state == SweepState::Running,
                        report.status,
                    ),
                    faults: report.faults.0,
                };
                if self.telemetry.push_back(sample).is_err() {
                    self.telemetry_dropped = self.telemetry_dropped.saturating_add(1);
                }
            }
        }
        report
    }

    fn sweep_step<F: AnalogFrontEnd>(&mut self, fe: &mut F, delta_f: f32) {
        let s = &mut self.sweep;
        let mut write = false;
        match &mut s.phase {
            Phase::Write => write = true,
            Phase::Measure {
                wait,
                seen,
                got,
                sum,
            } => {
                if *wait > 0 {
                    *wait -= 1;
                } else {
                    *seen = seen.saturating_add(1);
                    if delta_f.is_finite() {
                        *got += 1;
                        *sum += delta_f;
                    }
                    if *seen >= s.request.average {
                        let mean = if *got > 0 {
                            *sum / f32::from(*got)
                        } else {
                            f32::NAN
                        };
                        let index = s.done;
                        if let Some(p) = s.points.get_mut(usize::from(index)) {
                            *p = SweepPoint {
                                index,
                                vb: s.vb,
                                delta_f: mean,
                            };
                        }
                        s.done = s.done.saturating_add(1);
                        if s.done >= s.request.points {
                            s.state = SweepState::Done;
                            self.return_bias(fe);
                            return;
                        }
                        write = true;
                    }
                }
            }
        }
        if write {
            let target = s.target(s.done);
            match fe.write_bias(target) {
                Ok(v) => {
                    s.vb = v;
                    self.dac_v = v;
                    s.phase = Phase::Measure {
                        wait: s.request.settle,
                        seen: 0,
                        got: 0,
                        sum: 0.0,
                    };
                }
                Err(_) => {
                    s.state = SweepState::Aborted;
                    self.return_bias(fe);
                }
            }
        }
    }

    /// After a sweep: the DAC back at the bias the loop resumes from.
    fn return_bias<F: AnalogFrontEnd>(&mut self, fe: &mut F) {
        if let Ok(v) = fe.write_bias(self.sample_loop.vb()) {
            self.dac_v = v;
        }
    }

    /// Closes the pass being recorded, e.g. when the scan frame ends (no
    /// turn follows the last pass, so the detector never starts another).
    pub fn end_pass(&mut self) {
        self.lines.finish();
    }

    /// The loop (read-only).
    pub fn sample_loop(&self) -> &SampleLoop<T, N> {
        &self.sample_loop
    }

    /// The sample period of the running configuration, s (a board whose
    /// timer can change it reads it after every `SetParams`).
    pub fn ts(&self) -> f32 {
        self.sample_loop.controller().params().ts
    }

    /// Ticks since boot.
    pub fn ticks(&self) -> u64 {
        self.ticks
    }

    /// How many times the board was armed (a scan generator restarts its
    /// frame when this changes).
    pub fn arms(&self) -> u32 {
        self.arms
    }

    /// The bias the DAC holds as far as the core knows, V.
    pub fn dac_volts(&self) -> f32 {
        self.dac_v
    }

    /// Whether a sweep runs.
    pub fn sweeping(&self) -> bool {
        self.sweep.state == SweepState::Running
    }

    pub(super) fn abort_sweep(&mut self) {
        if self.sweep.state == SweepState::Running {
            self.sweep.state = SweepState::Aborted;
            // The DAC goes back at the next tick (the tick owns the front end).
            self.pending_bias = Some(self.sample_loop.vb());
        }
    }

    pub(super) fn status(&self, link: LinkCounters, model_required: bool) -> BoardStatus {
        let l = &self.sample_loop;
        BoardStatus {
            mode: l.mode(),
            ticks: self.ticks,
            vb: l.vb(),
            dac_v: self.dac_v,
            faults: l.state().faults(),
            feedforward: l.state().feedforward_enabled(),
            model_required,
            recovering: self.recovering,
            dip_lost: self.dip_lost,
            passes: l.detector().pass_count(),
            dip: l.controller().params().dip,
            counters: *l.counters(),
            link,
            telemetry: TelemetryStatus {
                decimation: self.decimation,
                queued: u16::try_from(self.telemetry.len()).unwrap_or(u16::MAX),
                sent: self.telemetry_sent,
                dropped: self.telemetry_dropped,
            },
            lines: LineStatus {
                completed: self.lines.completed,
                oldest: self.lines.oldest(),
            },
            sweep: self.sweep.status(),
            tick_cycles_max: self.tick_cycles_max,
            predictor: l
                .controller()
                .feedforward()
                .predictor_noise(l.state().feedforward()),
        }
    }
}
