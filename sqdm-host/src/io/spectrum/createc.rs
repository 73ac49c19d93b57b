//! Createc vertical spectroscopy files (`.VERT`, STMAFM 3 and 4).
//!
//! Layout (as the open readers SpectraFox, py_createc and NanoSpector read
//! it):
//!
//! ```text
//! [ParVERT32]                      (STMAFM 4; [ParVERT30] for STMAFM 3)
//! key=value                        header, CRLF lines, within 16 384 bytes
//! …
//! DATA
//!     4096     512    -312    128 …   points, x, y, channel code, …
//! 0 -2000.000 0.0 …               tab-separated rows: index, V (mV), Z,
//! …                                (STMAFM 4: one more DAC column), then
//!                                  one column per channel-code bit
//! ```
//!
//! The channel code is a bit set, one column per set bit in bit order:
//! 1 current, 2 dI/dV, 4 d²I/dV², 8 ADC0, 16 ADC1, 32 ADC2, 64 ADC3,
//! 128 **DF** (the frequency shift, Hz), 256 damping/EXC, 512 amplitude,
//! 1024 dI/dV Y, 2048 d²I/dV² Y, 4096 topography DAC0, 8192 bias DAC,
//! 16384 unused, 32768… ADC4–ADC7. Some files carry a line of column
//! titles after the statistics line; then the columns are found by title.
//! The number of leading DAC columns (V, Z and possibly one more) follows
//! from the row width and the number of channels.
//!
//! With `VertSpecBack` ≠ 0 the rows hold the forward sweep, then the
//! backward sweep (in measurement order); `backward` selects the second
//! half. Values are returned as stored except the bias (mV → V); the DF
//! channel is in Hz, ADC channels in converter units.

use std::path::Path;

use super::{
    check_point, decode, lines, list_columns, number, quote, SpectrumData, SpectrumError,
    SpectrumFormat, SpectrumMeta, SpectrumOptions,
};

/// Channel names of the channel-code bits, bit 0 first.
pub const CHANNELS: [&str; 19] = [
    "I",
    "dI/dV",
    "d2I/dV2",
    "ADC0",
    "ADC1",
    "ADC2",
    "ADC3",
    "DF",
    "Damping",
    "Amplitude",
    "dI/dV Y",
    "d2I/dV2 Y",
    "Top DAC0",
    "Bias DAC",
    "unused",
    "ADC4",
    "ADC5",
    "ADC6",
    "ADC7",
];

/// Index in [`CHANNELS`] of the frequency-shift channel (bit 128).
pub const DF_BIT: usize = 7;

/// Parses a Createc `.VERT` file (see the module docs).
pub fn parse_vert(
    file: &Path,
    bytes: &[u8],
    opts: &SpectrumOptions,
) -> Result<SpectrumData, SpectrumError> {
    let text = decode(bytes);
    let all = lines(&text);
    let first = all.first().map_or("", |l| l.trim());
    if first.starts_with("[Parameter]") {
        return Err(SpectrumError::line(
            file,
            1,
            "a .VERT file of STMAFM 2 or older ([Parameter]) has no Δf channel; \
             only [ParVERT30] and [ParVERT32] files are read",
        ));
    }
    if !first.starts_with("[ParVERT") {
        return Err(SpectrumError::line(
            file,
            1,
            format!(
                "not a Createc .VERT file: the first line is {:?}, expected [ParVERT30] or [ParVERT32]",
                quote(first)
            ),
        ));
    }
    let stmafm4 = first.starts_with("[ParVERT32]");
    let Some(data_at) = all.iter().position(|l| l.trim() == "DATA") else {
        return Err(SpectrumError::file(
            file,
            "no DATA line after the header: the file is truncated or not a .VERT spectrum",
        ));
    };
    let mut header = Vec::new();
    for l in &all[1..data_at] {
        if let Some((k, v)) = l.split_once('=') {
            header.push((k.trim().to_string(), v.trim().to_string()));
        }
    }
    let get = |key: &str| {
        header
            .iter()
            .find(|(k, _)| k == key || k.split(" / ").next() == Some(key))
            .map(|(_, v)| v.as_str())
    };
    // The statistics line: points, x, y, channel code, …
    let stats_line = data_at + 2;
    let stats = all.get(data_at + 1).copied().unwrap_or("");
    let ints: Vec<&str> = stats.split_whitespace().collect();
    let stat = |i: usize, what: &str| -> Result<u64, SpectrumError> {
        let t = ints.get(i).copied().unwrap_or("");
        t.parse::<u64>().map_err(|_| {
            SpectrumError::at(
                file,
                stats_line,
                i + 1,
                format!(
                    "the line after DATA must start with the number of points, x, y and the \
                     channel code; {what} is {:?}",
                    quote(t)
                ),
            )
        })
    };
    let announced = stat(0, "the number of points")?;
    let code = stat(3, "the channel code")?;
    if code >= 1 << CHANNELS.len() {
        return Err(SpectrumError::at(
            file,
            stats_line,
            4,
            format!(
                "channel code {code} has bits beyond the {} known channels (largest {})",
                CHANNELS.len(),
                (1u64 << CHANNELS.len()) - 1
            ),
        ));
    }
    let present: Vec<usize> = (0..CHANNELS.len())
        .filter(|b| code & (1 << b) != 0)
        .collect();
    // Optional line of column titles.
    let mut body_start = data_at + 2;
    let mut titles: Option<Vec<String>> = None;
    if let Some(l) = all.get(body_start) {
        let f = split_fields(l);
        if f.first().is_some_and(|t| t.parse::<f64>().is_err()) {
            titles = Some(f);
            body_start += 1;
        }
    }
    let last = all[body_start.min(all.len())..]
        .iter()
        .rposition(|l| !l.trim().is_empty());
    let mut rows: Vec<(usize, Vec<String>)> = Vec::new();
    for (i, l) in all[body_start.min(all.len())..]
        .iter()
        .take(last.map_or(0, |k| k + 1))
        .enumerate()
    {
        let line = body_start + 1 + i;
        if l.trim().is_empty() {
            return Err(SpectrumError::line(
                file,
                line,
                "empty line between data rows",
            ));
        }
        rows.push((line, split_fields(l)));
    }
    let Some((first_line, first_row)) = rows.first() else {
        return Err(SpectrumError::line(
            file,
            stats_line,
            "no data rows after the DATA line",
        ));
    };
    let width = first_row.len();
    if let Some((line, r)) = rows.iter().find(|(_, r)| r.len() != width) {
        return Err(SpectrumError::line(
            file,
            *line,
            format!("row has {} values, line {first_line} has {width}", r.len()),
        ));
    }
    // Column names: from the titles, else from the channel code.
    let columns: Vec<String> = match &titles {
        Some(t) => t.clone(),
        None => {
            let lead = width.checked_sub(1 + present.len()).filter(|l| {
                if stmafm4 {
                    (2..=3).contains(l)
                } else {
                    *l == 2
                }
            });
            let Some(lead) = lead else {
                return Err(SpectrumError::line(
                    file,
                    *first_line,
                    format!(
                        "rows have {width} values, but the channel code {code} ({} channels) \
                         with the index, V and Z columns needs {} ({})",
                        present.len(),
                        present.len() + 3,
                        if stmafm4 {
                            "or one more for STMAFM 4"
                        } else {
                            "STMAFM 3"
                        }
                    ),
                ));
            };
            let mut c = vec!["idx".to_string(), "V".to_string(), "Z".to_string()];
            if lead == 3 {
                c.push("DAC2".into());
            }
            c.extend(present.iter().map(|&b| CHANNELS[b].to_string()));
            c
        }
    };
    if columns.len() != width {
        return Err(SpectrumError::line(
            file,
            body_start,
            format!(
                "{} column titles but rows have {width} values",
                columns.len()
            ),
        ));
    }
    let find = |name: &str| {
        columns
            .iter()
            .position(|c| c.eq_ignore_ascii_case(name.trim()))
    };
    let bias = ["V", "Bias", "V (mV)", "Bias (mV)"]
        .iter()
        .find_map(|n| find(n))
        .ok_or_else(|| {
            SpectrumError::line(
                file,
                body_start,
                format!(
                    "no bias column \"V\"; the columns are {}",
                    list_columns(&columns)
                ),
            )
        })?;
    let df = match opts.column.as_deref() {
        Some(name) => find(name).ok_or_else(|| {
            SpectrumError::line(
                file,
                stats_line,
                format!(
                    "no column {:?}; the file's columns are {} (channel code {code})",
                    quote(name),
                    list_columns(&columns)
                ),
            )
        })?,
        None => ["DF", "df", "Freq. Shift", "Frequency shift", "Δf"]
            .iter()
            .find_map(|n| find(n))
            .ok_or_else(|| {
                SpectrumError::at(
                    file,
                    stats_line,
                    4,
                    format!(
                        "no Δf channel: the channel code {code} lacks bit 128 (DF); \
                         the file's columns are {} (choose one with --column NAME)",
                        list_columns(&columns)
                    ),
                )
            })?,
    };
    if df == bias {
        return Err(SpectrumError::file(
            file,
            "--column names the bias column; choose the Δf channel",
        ));
    }
    // Forward / backward halves.
    let back = get("VertSpecBack")
        .map(|v| v.trim().parse::<i64>().map(|n| n != 0))
        .transpose()
        .map_err(|_| SpectrumError::file(file, "VertSpecBack is not an integer"))?
        .unwrap_or(false);
    let total = rows.len();
    if (total as u64) < announced {
        return Err(SpectrumError::line(
            file,
            stats_line,
            format!(
                "the file announces {announced} points but holds {total} rows: it is truncated"
            ),
        ));
    }
    if (total as u64) > announced && announced > 0 {
        return Err(SpectrumError::line(
            file,
            stats_line,
            format!("the file announces {announced} points but holds {total} rows"),
        ));
    }
    let range = if back {
        if total % 2 != 0 {
            return Err(SpectrumError::file(
                file,
                format!("VertSpecBack is set but the {total} rows do not split into two sweeps"),
            ));
        }
        if opts.backward {
            total / 2..total
        } else {
            0..total / 2
        }
    } else {
        if opts.backward {
            return Err(SpectrumError::file(
                file,
                "no backward sweep in this file (VertSpecBack = 0); drop --bwd",
            ));
        }
        0..total
    };
    let (bias_name, df_name) = (columns[bias].clone(), columns[df].clone());
    let mut points = Vec::with_capacity(range.len());
    for (line, fields) in &rows[range] {
        let mv = number(file, *line, bias + 1, &fields[bias], "the bias (mV)")?;
        let f = number(file, *line, df + 1, &fields[df], &format!("{df_name:?}"))?;
        let v = mv * 1e-3;
        check_point(
            file,
            *line,
            (bias + 1, df + 1),
            (v, f),
            ("the bias", &df_name),
        )?;
        points.push((v, f));
    }
    Ok(SpectrumData {
        points,
        meta: SpectrumMeta {
            file: file.to_path_buf(),
            format: SpectrumFormat::Createc,
            bias_column: format!("{bias_name} (mV)"),
            column: df_name,
            backward: opts.backward,
            columns,
            header,
        },
    })
}

/// Fields of a data row: tab-separated (whitespace if the row has no tab),
/// trimmed, without empty fields at the end.
fn split_fields(line: &str) -> Vec<String> {
    let mut f: Vec<String> = if line.contains('\t') {
        line.split('\t').map(|s| s.trim().to_string()).collect()
    } else {
        line.split_whitespace().map(str::to_string).collect()
    };
    while f.last().is_some_and(|s| s.is_empty()) {
        f.pop();
    }
    f
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn p() -> &'static Path {
        Path::new("s.VERT")
    }

    fn vert(version: &str, code: u32, back: u8, rows: &[&str]) -> String {
        let mut s = format!("{version}\r\nDAC-Type=20bit\r\nVertSpecBack={back}\r\nDATA\r\n");
        s.push_str(&format!("  {}  0  0  {code}\r\n", rows.len()));
        for r in rows {
            s.push_str(r);
            s.push_str("\t\r\n");
        }
        s
    }

    #[test]
    fn decodes_the_channel_code() {
        // STMAFM 4: idx, V, Z, DAC2, then I (1) and DF (128).
        let s = vert(
            "[ParVERT32]",
            129,
            0,
            &["0\t-1000.0\t0\t0\t1e3\t-2.5", "1\t1000.0\t0\t0\t1e3\t-3.5"],
        );
        let d = parse_vert(p(), s.as_bytes(), &SpectrumOptions::default()).unwrap();
        assert_eq!(d.points, vec![(-1.0, -2.5), (1.0, -3.5)]);
        assert_eq!(d.meta.columns, ["idx", "V", "Z", "DAC2", "I", "DF"]);
        // STMAFM 3: idx, V, Z, then ADC1 (16) and DF (128).
        let s = vert(
            "[ParVERT30]",
            144,
            0,
            &["0\t500\t0\t7\t-1", "1\t600\t0\t7\t-2"],
        );
        let d = parse_vert(p(), s.as_bytes(), &SpectrumOptions::default()).unwrap();
        assert_eq!(d.points, vec![(0.5, -1.0), (0.6, -2.0)]);
    }

    #[test]
    fn backward_half_and_errors() {
        let rows = ["0\t0\t0\t-1", "1\t10\t0\t-2", "2\t10\t0\t-3", "3\t0\t0\t-4"];
        let s = vert("[ParVERT30]", 128, 1, &rows);
        let o = SpectrumOptions {
            backward: true,
            ..SpectrumOptions::default()
        };
        let d = parse_vert(p(), s.as_bytes(), &o).unwrap();
        assert_eq!(d.points, vec![(0.01, -3.0), (0.0, -4.0)]);
        let e = |s: &str| {
            parse_vert(p(), s.as_bytes(), &SpectrumOptions::default())
                .unwrap_err()
                .to_string()
        };
        let no_df = vert("[ParVERT30]", 1, 0, &["0\t0\t0\t1", "1\t1\t0\t1"]);
        assert!(
            e(&no_df).starts_with("s.VERT:5:4: no Δf channel: the channel code 1 lacks bit 128")
        );
        let wrong_width = vert("[ParVERT30]", 129, 0, &["0\t0\t0\t1", "1\t1\t0\t1"]);
        assert!(e(&wrong_width).contains("rows have 4 values, but the channel code 129"));
        assert!(e("[Parameter]\r\n").contains("STMAFM 2"));
        let mut trunc = vert("[ParVERT30]", 128, 0, &["0\t0\t0\t1", "1\t1\t0\t1"]);
        trunc = trunc.replacen("  2  0", "  9  0", 1);
        assert!(e(&trunc).contains("announces 9 points but holds 2 rows"));
    }

    proptest! {
        #[test]
        fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
            let mut b = b"[ParVERT32]\r\n".to_vec();
            b.extend(bytes);
            let _ = parse_vert(p(), &b, &SpectrumOptions::default());
        }

        #[test]
        fn arbitrary_tables_never_panic(stats in "[0-9 ]{0,20}", body in "[0-9\\t\\r\\n.-]{0,80}") {
            let s = format!("[ParVERT30]\r\nDATA\r\n{stats}\r\n{body}");
            let _ = parse_vert(p(), s.as_bytes(), &SpectrumOptions::default());
        }
    }
}
