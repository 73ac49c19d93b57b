//! The tuning console: a terminal UI (ratatui) on a board link, with live
//! plots of Vb, Δf and the controller error, the spectrum sweep view,
//! parameter editing with the board's validation messages, start/stop,
//! the feedforward switch and the fault display.
//!
//! Keys: `s` start, `x` stop, `f` feedforward on/off, `a` arm at the
//! current Vb, `w` sweep ±`SWEEP_SPAN` around Vb (loop stopped), `r`
//! reset counters, `↑`/`↓` select a parameter, `Enter` edit it (type the
//! value, `Enter` applies, `Esc` cancels), `q` quit.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use ratatui::crossterm::event::{self, Event as TermEvent, KeyCode, KeyEventKind, KeyModifiers};
use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::{Color, Modifier, Style};
use ratatui::symbols::Marker;
use ratatui::text::{Line, Span};
use ratatui::widgets::{
    Axis, Block, Chart, Dataset, GraphType, List, ListItem, ListState, Paragraph,
};
use ratatui::Frame;
use sqdm_hal::protocol::{BoardParams, BoardStatus, Event, Identity, StateCode, SweepRequest};
use sqdm_hal::sample_loop::Mode;

use crate::link::names;
use crate::link::{Client, LinkError};

/// A telemetry point of the plots: (t, Vb, Δf, error).
type Point = (f64, f64, f64, f64);
/// A plot: title, unit, which value, colour.
type Series = (&'static str, &'static str, fn(&Point) -> f64, Color);

/// Half width of the sweep started with `w`, V.
pub const SWEEP_SPAN: f32 = 0.1;

/// The console's state (independent of the terminal, so it can be drawn
/// into a test buffer).
pub struct Console {
    client: Client,
    identity: Identity,
    params: BoardParams,
    names: Vec<String>,
    selected: usize,
    editing: Option<String>,
    message: (String, bool),
    status: Option<BoardStatus>,
    /// (t, Vb, Δf, error).
    samples: VecDeque<Point>,
    sweep: Vec<(f64, f64)>,
    /// The last lock's measured PLL (a relock reuses it).
    pll: Option<crate::tune::PllFit>,
    /// The last lock's advice, shown where the sweep is until the next
    /// sweep.
    advice: Option<crate::link::advise::Advice>,
    window: f64,
    last_status: Instant,
    rate: f64,
    rate_count: usize,
    rate_since: Instant,
    /// A sweep the `w` key started runs: its end is announced (a lock's
    /// sweeps are not, their result is the lock's message).
    own_sweep: bool,
}

impl Console {
    /// A console on a connected client; subscribes to ~100 samples/s.
    pub fn new(mut client: Client, window: f64) -> Result<Self, LinkError> {
        let identity = client.identify()?;
        let params = client.get_params()?;
        let decimation = ((0.01 / f64::from(params.controller.ts)).round() as u16).max(1);
        client.subscribe(decimation)?;
        let now = Instant::now();
        Ok(Self {
            names: names::names(&params),
            client,
            identity,
            params,
            selected: 0,
            editing: None,
            message: ("ready".into(), false),
            status: None,
            samples: VecDeque::new(),
            sweep: Vec::new(),
            pll: None,
            advice: None,
            window,
            last_status: now - Duration::from_secs(1),
            rate: 0.0,
            rate_count: 0,
            rate_since: now,
            own_sweep: false,
        })
    }

    fn say(&mut self, text: impl Into<String>, error: bool) {
        self.message = (text.into(), error);
    }

    fn report<T>(&mut self, what: &str, r: Result<T, LinkError>) -> Option<T> {
        match r {
            Ok(v) => {
                self.say(format!("{what}: ok"), false);
                Some(v)
            }
            Err(e) => {
                self.say(format!("{what}: {e}"), true);
                None
            }
        }
    }

    /// Reads the link for up to `wait` and updates plots and status.
    pub fn update(&mut self, wait: Duration) -> Result<(), LinkError> {
        self.client.poll(wait)?;
        let ts = f64::from(self.params.controller.ts);
        for e in self.client.take_events() {
            match e {
                Event::Telemetry { samples, .. } => {
                    for s in samples {
                        self.rate_count += 1;
                        self.samples.push_back((
                            f64::from(s.tick) * ts,
                            f64::from(s.vb),
                            f64::from(s.delta_f),
                            f64::from(s.error),
                        ));
                    }
                }
                Event::Sweep(p) => self.sweep.push((f64::from(p.vb), f64::from(p.delta_f))),
                Event::SweepEnd(s) if self.own_sweep => {
                    self.own_sweep = false;
                    self.say(format!("sweep {:?}: {} points", s.state, s.done), false)
                }
                Event::SweepEnd(_) => {}
                Event::LineDone { .. } => {}
            }
        }
        if let Some(&(t_last, ..)) = self.samples.back() {
            while self
                .samples
                .front()
                .is_some_and(|s| s.0 < t_last - self.window)
            {
                self.samples.pop_front();
            }
        }
        let dt = self.rate_since.elapsed().as_secs_f64();
        if dt >= 1.0 {
            self.rate = self.rate_count as f64 / dt;
            self.rate_count = 0;
            self.rate_since = Instant::now();
        }
        if self.last_status.elapsed() > Duration::from_millis(250) {
            self.last_status = Instant::now();
            self.status = Some(self.client.status()?);
        }
        Ok(())
    }

    fn value_of(&self, name: &str) -> String {
        let value = names::named_values(&self.params)
            .ok()
            .and_then(|v| v.into_iter().find(|(k, _)| k == name).map(|(_, v)| v));
        match value {
            Some(serde_json::Value::String(s)) => s,
            Some(other) => other.to_string(),
            None => String::new(),
        }
    }

    /// Handles one key; returns `false` to quit.
    pub fn key(&mut self, code: KeyCode) -> bool {
        if let Some(buf) = &mut self.editing {
            match code {
                KeyCode::Esc => {
                    self.editing = None;
                    self.say("edit cancelled", false);
                }
                KeyCode::Enter => {
                    let value = buf.clone();
                    self.editing = None;
                    self.apply_edit(&value);
                }
                KeyCode::Backspace => {
                    buf.pop();
                }
                KeyCode::Char(c) => buf.push(c),
                _ => {}
            }
            return true;
        }
        match code {
            KeyCode::Char('q') | KeyCode::Esc => return false,
            KeyCode::Char('s') => {
                let r = self.client.start();
                self.report("start", r);
            }
            KeyCode::Char('x') => {
                let r = self.client.stop();
                self.report("stop", r);
            }
            KeyCode::Char('f') => {
                let on = !self.status.as_ref().is_some_and(|s| s.feedforward);
                let r = self.client.set_feedforward(on);
                self.report(
                    if on {
                        "feedforward on"
                    } else {
                        "feedforward off"
                    },
                    r,
                );
            }
            KeyCode::Char('a') => {
                // At the law's operating point on the board's model.
                let r = self.client.arm(None);
                self.report("arm at the operating point", r);
            }
            KeyCode::Char('w') => {
                let vb = self.status.as_ref().map(|s| s.vb).unwrap_or(0.0);
                self.sweep.clear();
                self.advice = None;
                let r = self.client.start_sweep(SweepRequest {
                    from: vb - SWEEP_SPAN,
                    to: vb + SWEEP_SPAN,
                    points: 41,
                    settle: 60,
                    average: 10,
                });
                self.own_sweep = r.is_ok();
                self.report("sweep", r);
            }
            KeyCode::Char('l') => self.lock(),
            KeyCode::Char('r') => {
                let r = self.client.reset_counters();
                self.report("reset counters", r);
            }
            KeyCode::Up => self.selected = self.selected.saturating_sub(1),
            KeyCode::Down => {
                self.selected = (self.selected + 1).min(self.names.len().saturating_sub(1))
            }
            KeyCode::Enter => {
                if let Some(name) = self.names.get(self.selected) {
                    self.editing = Some(self.value_of(name));
                }
            }
            _ => {}
        }
        true
    }

    /// `l`: `sqdm ctl lock` on the dip the board tracks (the loop is
    /// stopped first), through the same [`crate::link::lock`]; when the
    /// board reports the dip lost after a lock, the relock of `ctl lock
    /// --hold` ([`crate::link::relock`]) instead. The console waits for it.
    fn lock(&mut self) {
        let dip = self.params.controller.dip;
        let lost = self
            .status
            .as_ref()
            .is_some_and(|s| s.dip_lost || s.faults.has(sqdm_core::Faults::DIP_LOST));
        // An interleaved board is locked on both dips again (a relock
        // moves one dip).
        let lost = lost && self.params.interleave.is_none();
        if let (true, Some(pll), Some(vb)) = (lost, self.pll, self.status.as_ref().map(|s| s.vb)) {
            match crate::link::relock(&mut self.client, &self.params, &pll, vb) {
                Ok((r, p)) => {
                    self.params = p;
                    self.say(
                        format!(
                            "relocked on {}: dip at {:.4} V, resumed at {:.4} V",
                            dip.name(),
                            r.fit.v_min,
                            r.resumed_at
                        ),
                        false,
                    );
                }
                Err(e) => self.say(format!("relock: {e}"), true),
            }
            return;
        }
        if let Err(e) = self.client.stop() {
            self.say(format!("lock: {e}"), true);
            return;
        }
        let opts = crate::link::LockOptions {
            dip,
            around: None,
            span: None,
            bandwidth: None,
            ff_after_lines: 1,
            // The board's source if it runs the tracker (the list edits
            // it), else the tracker's own.
            feedforward_source: None,
            start: true,
            hold_when_lost: false,
            pass_time: None,
            reuse_model: false,
            // A board set to scan both dips is locked on both again.
            interleaved: self.params.interleave.is_some(),
        };
        match crate::link::lock(&mut self.client, &opts) {
            Ok(r) => {
                self.params = r.params;
                self.pll = Some(r.pll);
                self.advice = r.advice.clone();
                self.sweep.clear();
                self.names = names::names(&r.params);
                self.selected = self.selected.min(self.names.len().saturating_sub(1));
                self.say(
                    format!(
                        "locked on {}: dip at {:.4} V, ω_PLL {:.2} s⁻¹, armed at {:.4} V, {:.0} s",
                        dip.name(),
                        r.fit.v_min,
                        r.pll.omega,
                        r.operating_point,
                        r.seconds
                    ),
                    false,
                );
            }
            Err(e) => self.say(e.to_string(), true),
        }
    }

    fn apply_edit(&mut self, value: &str) {
        let Some(name) = self.names.get(self.selected).cloned() else {
            return;
        };
        let result = names::set(&self.params, &name, value).and_then(|p| {
            let applied = self.client.set_params(p)?;
            Ok((p, applied))
        });
        match result {
            Ok((p, a)) => {
                let warning = crate::laws::board_predictor_warning(&p);
                self.params = p;
                // A law or dip switch changes which parameters exist.
                self.names = names::names(&p);
                self.selected = self.selected.min(self.names.len().saturating_sub(1));
                self.say(
                    format!(
                        "{name} = {value} applied{}{}{}",
                        if a.feedforward_cleared {
                            ", feedforward cleared"
                        } else {
                            ""
                        },
                        if a.ts_changed { ", Ts changed" } else { "" },
                        warning
                            .as_deref()
                            .map(|w| format!("; warning: {w}"))
                            .unwrap_or_default()
                    ),
                    warning.is_some(),
                );
            }
            Err(e) => self.say(format!("{name} = {value} refused: {e}"), true),
        }
    }

    /// Draws the whole console into `frame`.
    pub fn draw(&self, frame: &mut Frame) {
        let area = frame.area();
        // The header's third line: the predictor's noise estimates.
        let header_rows = if self.status.is_some_and(|s| s.predictor.is_some()) {
            5
        } else {
            4
        };
        let rows = Layout::vertical([
            Constraint::Length(header_rows),
            Constraint::Min(10),
            Constraint::Length(3),
        ])
        .split(area);
        frame.render_widget(self.header(), rows[0]);
        let cols = Layout::horizontal([Constraint::Percentage(60), Constraint::Percentage(40)])
            .split(rows[1]);
        let plots = Layout::vertical([
            Constraint::Ratio(1, 3),
            Constraint::Ratio(1, 3),
            Constraint::Ratio(1, 3),
        ])
        .split(cols[0]);
        let series: [Series; 3] = [
            ("Vb", "V", |s| s.1, Color::Yellow),
            ("Δf", "Hz", |s| s.2, Color::Cyan),
            ("error", "", |s| s.3, Color::Magenta),
        ];
        for (i, (name, unit, f, color)) in series.iter().enumerate() {
            let pts: Vec<(f64, f64)> = self
                .samples
                .iter()
                .map(|s| (s.0, f(s)))
                .filter(|p| p.1.is_finite())
                .collect();
            self.time_plot(frame, plots[i], name, unit, &pts, *color);
        }
        let right = Layout::vertical([Constraint::Percentage(45), Constraint::Percentage(55)])
            .split(cols[1]);
        self.sweep_plot(frame, right[0]);
        self.param_list(frame, right[1]);
        frame.render_widget(self.footer(), rows[2]);
    }

    fn header(&self) -> Paragraph<'_> {
        let id = &self.identity;
        let mut spans = vec![Span::styled(
            format!(
                " {} {}.{}.{} ",
                id.firmware, id.version[0], id.version[1], id.version[2]
            ),
            Style::default().add_modifier(Modifier::BOLD),
        )];
        if let Some(s) = &self.status {
            let (mode, color) = match s.mode {
                Mode::Idle => ("IDLE".to_string(), Color::Gray),
                Mode::Running => ("RUNNING".to_string(), Color::Green),
                Mode::Switching => ("SWITCHING DIP".to_string(), Color::Yellow),
                Mode::SafeHold(r) => (format!("HOLD ({r:?})"), Color::Red),
            };
            let sweeping = matches!(s.sweep.state, sqdm_hal::protocol::SweepState::Running);
            spans.push(Span::styled(
                format!(
                    " {} ",
                    if sweeping {
                        "SWEEPING".to_string()
                    } else {
                        mode
                    }
                ),
                Style::default()
                    .fg(Color::Black)
                    .bg(if sweeping { Color::Cyan } else { color }),
            ));
            spans.push(Span::raw(format!(
                "  Vb {:+.5} V  DAC {:+.5} V  FF {}  {} dip{}, {}{}  passes {}  lines {}",
                s.vb,
                s.dac_v,
                if s.feedforward {
                    // Which earlier passes it predicts from (a parameter
                    // the list below edits as feedforward.source).
                    format!(
                        "on, {}",
                        crate::params::feedforward_source_name(
                            self.params.controller.feedforward.source
                        )
                    )
                } else {
                    "off".to_string()
                },
                s.dip.name(),
                if self.params.interleave.is_some() {
                    " (both, interleaved)"
                } else {
                    ""
                },
                self.params.controller.law(),
                if s.dip_lost || s.faults.has(sqdm_core::Faults::DIP_LOST) {
                    " DIP LOST (l relocks)"
                } else if s.recovering {
                    " RECOVERING"
                } else {
                    ""
                },
                s.passes,
                s.lines.completed,
            )));
            let faults = if s.faults.is_clear() {
                "none".to_string()
            } else {
                format!("{:#04x}", s.faults.0)
            };
            let c = &s.counters;
            let l = &s.link;
            // Only a board with a cycle counter reports its longest tick.
            let tick = s
                .tick_cycles_max
                .map(|n| format!("  tick max {n} cyc"))
                .unwrap_or_default();
            // What the multi-line predictor has learned of the sample's
            // noise (feedforward source `predicted`).
            let predictor = s.predictor.map(|n| {
                Line::raw(format!(
                    " predictor: {}",
                    crate::sim::output::predictor_noise_text(&n)
                ))
            });
            let line2 = format!(
                " faults {faults}  holds {}  Δf err {}  bias err {}  overruns {}  late turns {}{tick}  | link: req {} crc {} framing {} oversize {} unknown {}  telemetry {:.0}/s dropped {}",
                c.holds, c.delta_f_errors + c.delta_f_saturations, c.bias_errors + c.bias_refusals, c.overruns, c.late_turns,
                l.requests, l.crc_errors, l.framing_errors, l.oversize, l.unknown, self.rate, s.telemetry.dropped
            );
            let fault_style = if s.faults.is_clear() && c.holds == 0 {
                Style::default()
            } else {
                Style::default().fg(Color::Red)
            };
            let lines = [Line::from(spans), Line::styled(line2, fault_style)]
                .into_iter()
                .chain(predictor)
                .collect::<Vec<_>>();
            return Paragraph::new(lines).block(
                Block::bordered().title(format!(" sqdm console — {} ", self.client.port())),
            );
        }
        Paragraph::new(Line::from(spans)).block(Block::bordered().title(" sqdm console "))
    }

    fn time_plot(
        &self,
        frame: &mut Frame,
        area: Rect,
        name: &str,
        unit: &str,
        pts: &[(f64, f64)],
        color: Color,
    ) {
        let (t0, t1) = match (pts.first(), pts.last()) {
            (Some(a), Some(b)) if b.0 > a.0 => (a.0, b.0.max(a.0 + 1e-3)),
            _ => (0.0, 1.0),
        };
        let (lo, hi) = bounds(pts.iter().map(|p| p.1));
        let last = pts.last().map(|p| p.1).unwrap_or(f64::NAN);
        let data = [Dataset::default()
            .marker(Marker::Braille)
            .graph_type(GraphType::Line)
            .style(Style::default().fg(color))
            .data(pts)];
        let chart = Chart::new(data.to_vec())
            .block(Block::bordered().title(format!(" {name} = {last:+.5} {unit} ")))
            .x_axis(
                Axis::default()
                    .bounds([t0, t1])
                    .labels([format!("{t0:.1} s"), format!("{t1:.1} s")]),
            )
            .y_axis(
                Axis::default()
                    .bounds([lo, hi])
                    .labels([format!("{lo:+.4}"), format!("{hi:+.4}")]),
            );
        frame.render_widget(chart, area);
    }

    /// The advisor's predicted step response of the last lock.
    fn advice_plot(&self, frame: &mut Frame, area: Rect, a: &crate::link::advise::Advice) {
        let (x0, x1) = bounds(a.step_response.iter().map(|p| p.0));
        let (y0, y1) = bounds(a.step_response.iter().map(|p| p.1).chain([0.0, 1.0]));
        let data = [Dataset::default()
            .marker(Marker::Braille)
            .graph_type(GraphType::Line)
            .style(Style::default().fg(Color::Yellow))
            .data(&a.step_response)];
        let title = format!(
            " predicted response to a dip step: rise {:.0} ms, {:.1} s⁻¹, noise {:.0} µV RMS ",
            a.rise_time_s * 1e3,
            a.bandwidth_s,
            a.noise_rms_v * 1e6
        );
        let chart = Chart::new(data.to_vec())
            .block(Block::bordered().title(title))
            .x_axis(
                Axis::default()
                    .bounds([x0, x1])
                    .labels([format!("{x0:.2} s"), format!("{x1:.2} s")]),
            )
            .y_axis(
                Axis::default()
                    .bounds([y0, y1])
                    .labels([format!("{y0:.1}"), format!("{y1:.1}")]),
            );
        frame.render_widget(chart, area);
    }

    fn sweep_plot(&self, frame: &mut Frame, area: Rect) {
        if let Some(a) = &self.advice {
            return self.advice_plot(frame, area, a);
        }
        let (x0, x1) = bounds(self.sweep.iter().map(|p| p.0));
        let (y0, y1) = bounds(self.sweep.iter().map(|p| p.1));
        let data = [Dataset::default()
            .marker(Marker::Braille)
            .graph_type(GraphType::Line)
            .style(Style::default().fg(Color::Green))
            .data(&self.sweep)];
        let title = match self.sweep.iter().min_by(|a, b| a.1.total_cmp(&b.1)) {
            Some(m) => format!(
                " sweep Δf(Vb): {} points, min {:+.4} V ",
                self.sweep.len(),
                m.0
            ),
            None => " sweep Δf(Vb): press w (loop stopped) ".to_string(),
        };
        let chart = Chart::new(data.to_vec())
            .block(Block::bordered().title(title))
            .x_axis(
                Axis::default()
                    .bounds([x0, x1])
                    .labels([format!("{x0:+.3} V"), format!("{x1:+.3} V")]),
            )
            .y_axis(
                Axis::default()
                    .bounds([y0, y1])
                    .labels([format!("{y0:+.2}"), format!("{y1:+.2}")]),
            );
        frame.render_widget(chart, area);
    }

    fn param_list(&self, frame: &mut Frame, area: Rect) {
        let items: Vec<ListItem> = self
            .names
            .iter()
            .enumerate()
            .map(|(i, n)| {
                let value = match (&self.editing, i == self.selected) {
                    (Some(buf), true) => format!("{buf}▏"),
                    _ => self.value_of(n),
                };
                ListItem::new(format!("{n:<26} {value}"))
            })
            .collect();
        let mut state = ListState::default().with_selected(Some(self.selected));
        let list = List::new(items)
            .block(Block::bordered().title(" parameters (↑↓, Enter edits) "))
            .highlight_style(Style::default().add_modifier(Modifier::REVERSED));
        frame.render_stateful_widget(list, area, &mut state);
    }

    fn footer(&self) -> Paragraph<'_> {
        let style = if self.message.1 {
            Style::default().fg(Color::Red)
        } else {
            Style::default().fg(Color::Green)
        };
        Paragraph::new(vec![
            Line::styled(format!(" {}", self.message.0), style),
            Line::raw(" s start  x stop  f feedforward  a arm  w sweep  l lock  r reset counters  ↑↓/Enter edit  q quit"),
        ])
        .block(Block::new())
    }
}

/// Axis bounds with a margin (a flat or empty series still gets a range).
fn bounds(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values.filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    let pad = ((hi - lo) * 0.05).max(1e-6);
    (lo - pad, hi + pad)
}

/// Whether a key press ends the console whatever it is doing: Ctrl-C or
/// Ctrl-D (the terminal is in raw mode, so Ctrl-C arrives as a key, not
/// as SIGINT).
pub fn is_interrupt(code: KeyCode, modifiers: KeyModifiers) -> bool {
    modifiers.contains(KeyModifiers::CONTROL) && matches!(code, KeyCode::Char('c' | 'd'))
}

/// Runs the console on `client` in the terminal until `q`, Ctrl-C, or
/// SIGTERM/SIGHUP/SIGINT; the terminal is restored whatever happens (a
/// panic too: ratatui's hook).
pub fn run(client: Client, window: f64) -> Result<(), LinkError> {
    let mut console = Console::new(client, window)?;
    // A signal only raises this flag; the loop sees it within one frame
    // and leaves through the same restore as `q`.
    let stop = Arc::new(AtomicBool::new(false));
    for signal in [
        signal_hook::consts::SIGTERM,
        signal_hook::consts::SIGHUP,
        signal_hook::consts::SIGINT,
    ] {
        signal_hook::flag::register(signal, Arc::clone(&stop))
            .map_err(|e| LinkError::Invalid(format!("cannot watch signal {signal}: {e}")))?;
    }
    let mut terminal = ratatui::init();
    let result = (|| -> Result<(), LinkError> {
        while !stop.load(Ordering::Relaxed) {
            console.update(Duration::from_millis(30))?;
            terminal
                .draw(|f| console.draw(f))
                .map_err(|e| LinkError::Invalid(e.to_string()))?;
            while event::poll(Duration::ZERO).unwrap_or(false) {
                if let Ok(TermEvent::Key(k)) = event::read() {
                    if k.kind == KeyEventKind::Press
                        && (is_interrupt(k.code, k.modifiers) || !console.key(k.code))
                    {
                        return Ok(());
                    }
                }
            }
        }
        Ok(())
    })();
    ratatui::restore();
    result
}

/// Which state code a telemetry sample has, as text.
pub fn state_name(code: u8) -> &'static str {
    match code {
        StateCode::IDLE => "idle",
        StateCode::RUNNING => "running",
        StateCode::HOLD => "hold",
        StateCode::SWEEP => "sweep",
        StateCode::RECOVERING => "recovering",
        StateCode::DIP_LOST => "dip lost",
        StateCode::SWITCHING => "switching dip",
        _ => "?",
    }
}
