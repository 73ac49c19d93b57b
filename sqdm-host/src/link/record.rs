//! Recording a scan from a board: completed lines into forward and
//! backward dip maps (`.npy` and `.gsf`, the simulator's writers) and the
//! telemetry into CSV. Survives link drops: it reconnects and fetches the
//! lines completed meanwhile from the board's line store.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use sqdm_hal::protocol::{BoardParams, BoardStatus, TelemetrySample, WireError};

use super::client::{Client, Line};
use super::error::LinkError;
use crate::io::{write_gsf, write_npy, GsfMeta, Map2};
use crate::sim::image::{dip_image, ImageBasis, ImageSource};
use crate::sim::scan::PassMaps;

/// What to record.
#[derive(Clone, Debug)]
pub struct RecordOptions {
    /// Output directory.
    pub out: PathBuf,
    /// Image lines to wait for (each a forward and a backward pass).
    pub lines: u32,
    /// Lead-in lines before them (sqdm-hal's `ScanParams::lead_in_lines`):
    /// their passes, the first the board counts, are fetched (the count
    /// of passes is the board's) but left out of the images.
    pub lead_in_lines: u32,
    /// Telemetry decimation (0: no telemetry).
    pub decimation: u16,
    /// Give up after this long.
    pub limit: Duration,
    /// Send `Start` first.
    pub start: bool,
}

/// A finished recording.
#[derive(Clone, Debug)]
pub struct Recording {
    /// Forward passes, one row per line, V.
    pub forward: Map2,
    /// Backward passes, V.
    pub backward: Map2,
    /// Telemetry received.
    pub telemetry: Vec<TelemetrySample>,
    /// Telemetry samples the board dropped (its count at the end).
    pub telemetry_dropped: u32,
    /// Passes fetched.
    pub passes: usize,
    /// Reconnections after a link failure.
    pub reconnects: u32,
    /// Pass turns the board finished late during the recording
    /// (`Counters::late_turns`: its feedforward's turn budget did not fit
    /// the scanner's pass, so a pass's first sample did the rest at once).
    pub late_turns: u32,
    /// The dip recorded (`neg`/`pos`), from the board's parameters.
    pub dip: String,
    /// The board's parameters during the recording.
    pub params: BoardParams,
    /// The dip image by the one image rule ([`crate::sim::image`]): what
    /// `sqdm potential` combines, V.
    pub image: Map2,
    /// What the image was made from (written as `{dip}_basis.json`).
    pub basis: ImageBasis,
    /// Image lines (0-based) with a pass the loop did not wholly measure
    /// (re-acquiring a lost dip, held, relocked): written as
    /// `{dip}_affected.json`.
    pub affected_lines: Vec<u32>,
    /// Samples not measured, per affected pass.
    pub interrupted: BTreeMap<u32, u32>,
    /// Files written (the second dip's too).
    pub files: Vec<PathBuf>,
    /// The second dip of an interleaved scan (`BoardParams::interleave`),
    /// recorded in the same frame: its maps, image, basis and affected
    /// lines (its passes indexed as its own, `2·line` and `2·line + 1`;
    /// the telemetry and counts are in this one).
    pub second: Option<Box<Recording>>,
}

fn invalid(e: impl std::fmt::Display) -> LinkError {
    LinkError::Invalid(e.to_string())
}

/// The first pass on another line than pass 0, over the passes fetched
/// without a gap from pass 0 (`None` while they are all on the first
/// line, or when pass 0 was not fetched or has no y). The lead-in repeats
/// the frame's first line, so this is where the scanner's lead-in and
/// first line end, whatever was given. A line change is a jump of the
/// passes' mean y: the first step between two passes larger than three
/// times every step before it (the y reading's noise) and than `floor`
/// (a fiftieth of a pixel), so neither a y pitch smaller than the x pixel
/// nor a noisy reading is taken for a change that is not one; and one the
/// next pass stays at (within half the jump), since a line's passes share
/// its y. The last pass of a line can carry a sample or two of the next
/// line's y (the pass detector ends a pass once x has turned by its
/// hysteresis), which moves its mean by a pitch over its samples: at 40
/// samples per pass more than the floor, and the next pass then jumps on.
fn first_pass_off_the_first_line(lines: &BTreeMap<u32, Line>, floor: f32) -> Option<u32> {
    let first = lines.get(&0)?;
    if !first.y.is_finite() {
        return None;
    }
    let ys: Vec<f32> = lines
        .iter()
        .enumerate()
        .map_while(|(i, (&p, line))| {
            (u32::try_from(i).ok() == Some(p) && line.y.is_finite()).then_some(line.y)
        })
        .collect();
    let mut noise = 0.0f32;
    for (p, pair) in ys.windows(2).enumerate() {
        let step = (pair[1] - pair[0]).abs();
        if step > floor.max(3.0 * noise) {
            // Confirmed by the pass after it, once fetched.
            let next = *ys.get(p + 2)?;
            if (next - pair[1]).abs() < 0.5 * step {
                return u32::try_from(p + 1).ok();
            }
        }
        noise = noise.max(step);
    }
    None
}

/// The scanner left its first line at pass `first_off`; with
/// `lead_in_lines` lead-in lines of `per_line` passes it should have at
/// `per_line·(lead_in_lines + 1)`. A wrong count would shift every image
/// line (or image the lead-in), so the recording stops here.
fn check_lead_in(
    first_off: u32,
    per_line: u32,
    lead_in_lines: u32,
    wanted: u32,
) -> Result<(), LinkError> {
    let expected = per_line * (lead_in_lines + 1);
    if first_off == expected {
        return Ok(());
    }
    let scanned = (first_off % per_line == 0)
        .then(|| (first_off / per_line).checked_sub(1))
        .flatten();
    Err(LinkError::Invalid(match scanned {
        Some(actual) => format!(
            "--lead-in-lines {lead_in_lines}: the scanner left its first line after {first_off} \
             passes, so it scanned {actual} lead-in line(s) of {per_line} passes, not \
             {lead_in_lines}: give --lead-in-lines {actual} (stopped at pass {first_off} of the \
             {wanted} wanted, before the images went wrong)"
        ),
        None => format!(
            "--lead-in-lines {lead_in_lines}: the scanner left its first line after {first_off} \
             passes, not after whole lines of {per_line} passes ({expected} expected): is it \
             repeating each line as the board expects?"
        ),
    }))
}

/// Records `opts.lines` lines over `client`; after a link failure the
/// client is closed and `reconnect` called until it succeeds or
/// `opts.limit` runs out (the board keeps the completed lines meanwhile).
pub fn record(
    client: &mut Client,
    reconnect: &mut dyn FnMut() -> Result<Client, LinkError>,
    opts: &RecordOptions,
) -> Result<Recording, LinkError> {
    let mut told = false;
    record_supervised(client, reconnect, opts, &mut |_, status| {
        if status.faults.has(sqdm_core::Faults::DIP_LOST) {
            return Err(LinkError::Invalid(format!(
                "the board lost the dip in pass {} and holds (tracker.hold_when_lost): relock \
                 with sqdm ctl lock --hold, which records and relocks",
                status.passes.saturating_sub(1)
            )));
        }
        if status.dip_lost && !told {
            told = true;
            crate::cli::note(&format!(
                "the board's search for the lost dip found nothing in pass {} (it searches on; \
                 the pass is marked affected): sqdm ctl lock --hold records and relocks",
                status.passes.saturating_sub(1)
            ));
        }
        Ok(())
    })
}

/// [`record`] with `supervise` called on every status the recorder
/// reads (e.g. to relock a board that lost its dip); its error ends the
/// recording.
pub fn record_supervised(
    client: &mut Client,
    reconnect: &mut dyn FnMut() -> Result<Client, LinkError>,
    opts: &RecordOptions,
    supervise: &mut dyn FnMut(&mut Client, &BoardStatus) -> Result<(), LinkError>,
) -> Result<Recording, LinkError> {
    let started = Instant::now();
    let mut reconnects = 0;
    // The link may drop before the first answer too: the same reconnect
    // rule as during the recording.
    let params = loop {
        match client.get_params() {
            Ok(p) => break p,
            Err(e) if e.is_link_failure() => {
                client.close();
                if started.elapsed() > opts.limit {
                    return Err(e);
                }
                std::thread::sleep(Duration::from_millis(100));
                if let Ok(c) = reconnect() {
                    *client = c;
                    reconnects += 1;
                }
            }
            Err(e) => return Err(e),
        }
    };
    let layout = params.controller.feedforward;
    let pixels = usize::from(layout.bins);
    let length_a = f64::from(layout.x_end - layout.x_start);
    if opts.decimation > 0 {
        client.subscribe(opts.decimation)?;
    }
    if opts.start {
        client.start()?;
    }
    // An interleaved board scans each line twice, V⁻ then V⁺.
    let repeats: u32 = if params.interleave.is_some() { 2 } else { 1 };
    let lead_in_passes = 2 * repeats * opts.lead_in_lines;
    let wanted = lead_in_passes + 2 * repeats * opts.lines;
    let mut lines: BTreeMap<u32, Line> = BTreeMap::new();
    // The scanner's lead-in is checked against the one given as soon as
    // the passes' y show it leave the first line.
    let mut lead_in_checked = false;
    let y_floor = 0.02 * (layout.x_end - layout.x_start).abs() / f32::from(layout.bins.max(1));
    let mut next = 0u32;
    let mut telemetry = Vec::new();
    let mut dropped = 0;
    // The board's late-turn count when the recording began, and how many
    // came since (said once, as they begin).
    let mut late_from: Option<u32> = None;
    let mut late_turns = 0u32;
    while (lines.len() as u32) < wanted {
        if next >= wanted {
            // Every wanted pass is behind the board's oldest: the missing
            // ones were overwritten before they could be fetched.
            return Err(LinkError::Invalid(format!(
                "{} of the {wanted} passes were overwritten on the board before they could be \
                 fetched: start the scan from the recorder (record --start, or lock --hold)",
                wanted - lines.len() as u32,
            )));
        }
        if started.elapsed() > opts.limit {
            return Err(LinkError::Invalid(format!(
                "recording timed out after {:.0} s with {} of {wanted} passes",
                opts.limit.as_secs_f64(),
                lines.len()
            )));
        }
        let step = (|| -> Result<(), LinkError> {
            let status = client.status()?;
            let late = status.counters.late_turns;
            let since = late.saturating_sub(*late_from.get_or_insert(late));
            if since > late_turns && late_turns == 0 {
                crate::cli::note(&format!(
                    "warning: the board's feedforward turn did not fit the scanner's pass \
                     (feedforward.turn_bins_per_sample = {}: the turn takes {} samples): the \
                     next pass's first sample did the rest at once; give more bins per sample, \
                     or 0 (at once)",
                    layout.turn_bins_per_sample,
                    layout.turn_samples()
                ));
            }
            late_turns = late_turns.max(since);
            supervise(client, &status)?;
            next = next.max(status.lines.oldest);
            while next < status.lines.completed && next < wanted {
                match client.get_line(next) {
                    Ok(line) => {
                        lines.insert(next, line);
                    }
                    // Overwritten before we came back: lost, go on.
                    Err(LinkError::Board(WireError::LineUnavailable { .. })) => {}
                    Err(e) => return Err(e),
                }
                next += 1;
            }
            if !lead_in_checked {
                if let Some(first_off) = first_pass_off_the_first_line(&lines, y_floor) {
                    check_lead_in(first_off, 2 * repeats, opts.lead_in_lines, wanted)?;
                    lead_in_checked = true;
                }
            }
            let (mut samples, d) = client.take_telemetry();
            telemetry.append(&mut samples);
            dropped = dropped.max(d);
            client.poll(Duration::from_millis(30))
        })();
        match step {
            Ok(()) => {}
            Err(e) if e.is_link_failure() => {
                // Reconnect until the limit: the board keeps scanning and
                // keeps the completed lines.
                // The old port must be closed first (serial ports are
                // opened exclusively).
                client.close();
                loop {
                    if started.elapsed() > opts.limit {
                        return Err(e);
                    }
                    std::thread::sleep(Duration::from_millis(100));
                    if let Ok(mut c) = reconnect() {
                        if opts.decimation > 0 && c.subscribe(opts.decimation).is_err() {
                            continue;
                        }
                        *client = c;
                        reconnects += 1;
                        break;
                    }
                }
            }
            Err(e) => return Err(e),
        }
    }
    // Each dip's passes, under their own indices (pass `4j + 2k + d` of
    // an interleaved frame is the k-th dip's pass `2j + d`).
    let controllers: Vec<(sqdm_core::ControllerParams, sqdm_core::SpectrumModel)> =
        core::iter::once((params.controller, params.model))
            .chain(params.interleave.map(|i| (i.controller, i.model)))
            .collect();
    let mut recordings = Vec::new();
    for (k, (controller, model)) in controllers.iter().enumerate() {
        let own: BTreeMap<u32, Line> = lines
            .iter()
            .filter_map(|(p, l)| {
                let frame = sqdm_hal::scan::frame_pass(*p, lead_in_passes)?;
                let (scan, own) = sqdm_hal::scan::split_pass(frame, repeats);
                (scan as usize == k).then(|| (own, l.clone()))
            })
            .collect();
        let maps = maps(&own, pixels, opts.lines as usize, length_a)?;
        let dip_params = BoardParams {
            controller: *controller,
            model: *model,
            interleave: None,
        };
        let basis = ImageBasis {
            dip: controller.dip,
            feedback: controller.feedback,
            operating_point: dip_params.operating_point()?,
            model: *model,
        };
        let (image, _) = dip_image(&maps, None, &basis, ImageSource::Bias)?;
        let interrupted: BTreeMap<u32, u32> = own
            .iter()
            .filter(|(_, l)| l.interrupted > 0)
            .map(|(p, l)| (*p, l.interrupted))
            .collect();
        let mut affected_lines: Vec<u32> = interrupted.keys().map(|p| p / 2).collect();
        affected_lines.dedup();
        recordings.push(Recording {
            forward: maps.forward,
            backward: maps.backward,
            image,
            basis,
            telemetry: Vec::new(),
            telemetry_dropped: dropped,
            passes: own.len(),
            reconnects,
            late_turns,
            dip: controller.dip.name().to_string(),
            params,
            affected_lines,
            interrupted,
            files: Vec::new(),
            second: None,
        });
    }
    let mut recordings = recordings.into_iter();
    let mut rec = recordings
        .next()
        .ok_or_else(|| invalid("no dip recorded"))?;
    let second = recordings.next();
    rec.telemetry = telemetry;
    rec.passes = lines.len();
    rec.files = write_recording(&opts.out, &rec)?;
    if let Some(mut s) = second {
        s.files = write_recording_maps(&opts.out, &s)?;
        rec.files.extend(s.files.iter().cloned());
        rec.second = Some(Box::new(s));
    }
    Ok(rec)
}

/// The forward and backward maps of passes `0 .. 2·rows` (pass `2k` and
/// `2k+1` are line `k`; a missing pass leaves its row NaN).
pub fn maps(
    lines: &BTreeMap<u32, Line>,
    pixels: usize,
    rows: usize,
    length_angstrom: f64,
) -> Result<PassMaps, LinkError> {
    let x_m = length_angstrom * 1e-10;
    let y_m = x_m * rows as f64 / pixels.max(1) as f64;
    let mut maps = PassMaps::new(pixels, rows, x_m, y_m)?;
    for (pass, line) in lines {
        let values: Vec<f32> = line.values.iter().take(pixels).copied().collect();
        maps.put(*pass, line.direction, &values);
    }
    Ok(maps)
}

/// Writes `{dip}_forward/backward.{npy,gsf}` (the per-pass maps),
/// `{dip}.{npy,gsf}` (the dip image), `{dip}_basis.json` (the law, its
/// operating point and model), `{dip}_affected.json` (the lines the loop
/// did not wholly measure) and `telemetry.csv`.
pub fn write_recording(dir: &Path, rec: &Recording) -> Result<Vec<PathBuf>, LinkError> {
    let mut files = write_recording_maps(dir, rec)?;
    let csv = dir.join("telemetry.csv");
    let mut f = std::io::BufWriter::new(
        std::fs::File::create(&csv).map_err(|e| invalid(format!("{}: {e}", csv.display())))?,
    );
    let w = |e: std::io::Error| invalid(format!("{}: {e}", csv.display()));
    writeln!(f, "tick,vb,vb_mod,delta_f,x,y,error,state,faults").map_err(w)?;
    for s in &rec.telemetry {
        writeln!(
            f,
            "{},{},{},{},{},{},{},{},{}",
            s.tick, s.vb, s.vb_mod, s.delta_f, s.x, s.y, s.error, s.state, s.faults
        )
        .map_err(w)?;
    }
    f.flush().map_err(w)?;
    files.push(csv);
    Ok(files)
}

/// The dip's files of [`write_recording`] (all but the telemetry).
fn write_recording_maps(dir: &Path, rec: &Recording) -> Result<Vec<PathBuf>, LinkError> {
    std::fs::create_dir_all(dir).map_err(|e| invalid(format!("{}: {e}", dir.display())))?;
    let mut files = Vec::new();
    for (name, map) in [
        ("forward", &rec.forward),
        ("backward", &rec.backward),
        ("image", &rec.image),
    ] {
        let stem = if name == "image" {
            rec.dip.clone()
        } else {
            format!("{}_{name}", rec.dip)
        };
        let npy = dir.join(format!("{stem}.npy"));
        let gsf = dir.join(format!("{stem}.gsf"));
        write_npy(&npy, map).map_err(invalid)?;
        let title = format!(
            "V{} ({name}), recorded",
            if rec.dip == "neg" { "-" } else { "+" }
        );
        write_gsf(&gsf, map, &GsfMeta::titled(title)).map_err(invalid)?;
        files.push(npy);
        files.push(gsf);
    }
    let basis = dir.join(format!("{}_basis.json", rec.dip));
    let text = serde_json::to_string_pretty(&rec.basis).map_err(invalid)?;
    std::fs::write(&basis, text).map_err(|e| invalid(format!("{}: {e}", basis.display())))?;
    files.push(basis);
    let affected = dir.join(format!("{}_affected.json", rec.dip));
    let text = serde_json::to_string_pretty(&serde_json::json!({
        "affected_lines": rec.affected_lines,
        "interrupted_samples_per_pass": rec.interrupted,
    }))
    .map_err(invalid)?;
    std::fs::write(&affected, text).map_err(|e| invalid(format!("{}: {e}", affected.display())))?;
    files.push(affected);
    Ok(files)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn passes(ys: &[f32]) -> BTreeMap<u32, Line> {
        ys.iter()
            .enumerate()
            .map(|(p, &y)| {
                let line = Line {
                    pass: p as u32,
                    direction: sqdm_core::Direction::Forward,
                    y,
                    values: vec![],
                    interrupted: 0,
                };
                (p as u32, line)
            })
            .collect()
    }

    #[test]
    fn the_first_line_ends_at_the_first_jump_of_y_above_its_noise() {
        // A pixel of 3 Å: floor 0.06 Å. Exact y, one lead-in line of two
        // passes, then line 1.
        let f = 0.06;
        assert_eq!(first_pass_off_the_first_line(&passes(&[1.5; 4]), f), None);
        let exact = passes(&[1.5, 1.5, 1.5, 1.5, 4.5, 4.5]);
        assert_eq!(first_pass_off_the_first_line(&exact, f), Some(4));
        // A noisy reading (±0.01 Å) and a y pitch a tenth of the x pixel
        // (0.3 Å): the jump, not the sum of small steps.
        let noisy = passes(&[1.50, 1.51, 1.49, 1.505, 1.80, 1.79, 2.10]);
        assert_eq!(first_pass_off_the_first_line(&noisy, f), Some(4));
        // Noise alone never ends the line, however long.
        let long: Vec<f32> = (0..50)
            .map(|k| 1.5 + 0.01 * ((k % 3) as f32 - 1.0))
            .collect();
        assert_eq!(first_pass_off_the_first_line(&passes(&long), f), None);
        // A short pass (40 samples, pitch 15 Å): the last pass of each
        // line carries a sample of the next line's y, 0.375 Å on its
        // mean, more than the floor of 0.3 Å; the change is at pass 2,
        // where the line's passes both moved (the old rule said pass 1).
        let short = passes(&[0.0, 0.375, 15.0, 15.375, 30.0]);
        assert_eq!(first_pass_off_the_first_line(&short, 0.3), Some(2));
        // A jump the next pass has not confirmed yet: not decided.
        assert_eq!(
            first_pass_off_the_first_line(&passes(&[0.0, 0.375, 15.0]), 0.3),
            None
        );
        // Pass 0 missing or without y: not decided.
        let mut gap = passes(&[1.5, 1.5, 4.5]);
        gap.remove(&0);
        assert_eq!(first_pass_off_the_first_line(&gap, f), None);
        assert_eq!(
            first_pass_off_the_first_line(&passes(&[f32::NAN, 1.5, 4.5]), f),
            None
        );
    }

    #[test]
    fn a_lead_in_count_is_right_only_where_the_scanner_left_its_first_line() {
        assert!(check_lead_in(4, 2, 1, 18).is_ok());
        assert!(check_lead_in(8, 4, 1, 20).is_ok());
        let e = check_lead_in(2, 2, 1, 18).unwrap_err().to_string();
        assert!(e.contains("give --lead-in-lines 0"), "{e}");
        let e = check_lead_in(6, 4, 0, 20).unwrap_err().to_string();
        assert!(e.contains("not after whole lines of 4 passes"), "{e}");
    }
}
