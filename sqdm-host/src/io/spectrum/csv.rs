//! Sweeps as CSV or whitespace-separated text.
//!
//! - Separator: comma if the first data line has one, else semicolon, else
//!   tab, else runs of whitespace (numpy.savetxt's default).
//! - Lines starting with `#` are comments; blank lines are skipped.
//! - A header row is recognised when a field of the first row is not a
//!   number (e.g. `vb,delta_f`, what `sqdm ctl sweep --csv` writes), or
//!   when the last comment before the data holds as many names as the rows
//!   have values (numpy.savetxt's `header=`, written as `# vb delta_f`).
//! - With a header the bias column is found by name (`vb`, `v_b`, `bias`,
//!   `Bias (V)`, `Bias calc (V)`, `V`, …) and Δf by `--column NAME` or by
//!   name (`delta_f`, `df`, `Δf`, `frequency shift`, …), so the columns
//!   may come in any order. Without a header there must be exactly two
//!   columns, Vb (V) then Δf (Hz), or `--column N` names the Δf column by
//!   its 1-based number (Vb is then column 1).
//! - Columns taken by position are checked for a swap: a first column that
//!   is not monotonic next to a strictly monotonic second one is refused.

use std::path::Path;

use super::{
    check_point, decode, lines, list_columns, number, quote, SpectrumData, SpectrumError,
    SpectrumFormat, SpectrumMeta, SpectrumOptions,
};

/// Header names taken as the bias column (compared without case, spaces
/// and `_`).
pub const BIAS_NAMES: [&str; 8] = [
    "vb",
    "vbv",
    "vbias",
    "bias",
    "biasv",
    "biascalcv",
    "v",
    "voltage",
];

/// Header names taken as the Δf column (compared like [`BIAS_NAMES`]).
pub const DF_NAMES: [&str; 10] = [
    "deltaf",
    "deltafhz",
    "df",
    "dfhz",
    "δf",
    "δfhz",
    "frequencyshift",
    "frequencyshifthz",
    "freqshift",
    "freqshifthz",
];

fn normalise(name: &str) -> String {
    name.chars()
        .filter(|c| !(c.is_whitespace() || matches!(c, '_' | '(' | ')' | '[' | ']' | '.' | '-')))
        .flat_map(char::to_lowercase)
        .collect()
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Sep {
    Char(char),
    Whitespace,
}

fn split(line: &str, sep: Sep) -> Vec<&str> {
    match sep {
        Sep::Char(c) => line.split(c).map(str::trim).collect(),
        Sep::Whitespace => line.split_whitespace().collect(),
    }
}

fn is_number(s: &str) -> bool {
    s.trim().parse::<f64>().is_ok()
}

/// Parses a CSV sweep (see the module docs).
pub fn parse_csv(
    file: &Path,
    bytes: &[u8],
    opts: &SpectrumOptions,
) -> Result<SpectrumData, SpectrumError> {
    let text = decode(bytes);
    let all = lines(&text);
    let mut last_comment: Option<&str> = None;
    let mut content: Vec<(usize, &str)> = Vec::new();
    for (i, l) in all.iter().enumerate() {
        let t = l.trim();
        if t.is_empty() {
            continue;
        }
        if let Some(c) = t.strip_prefix('#') {
            if content.is_empty() {
                last_comment = Some(c);
            }
            continue;
        }
        content.push((i + 1, l));
    }
    let Some(&(first_line, first)) = content.first() else {
        return Err(SpectrumError::file(
            file,
            "the file is empty (no data rows)",
        ));
    };
    let sep = if first.contains(',') {
        Sep::Char(',')
    } else if first.contains(';') {
        Sep::Char(';')
    } else if first.contains('\t') {
        Sep::Char('\t')
    } else {
        Sep::Whitespace
    };
    let first_fields = split(first, sep);
    let (names, data): (Option<Vec<String>>, &[(usize, &str)]) =
        if first_fields.iter().any(|f| !is_number(f)) {
            let n: Vec<String> = first_fields.iter().map(|s| s.to_string()).collect();
            (Some(n), &content[1..])
        } else {
            let from_comment = last_comment.and_then(|c| {
                let n: Vec<&str> = match sep {
                    Sep::Whitespace => c.split_whitespace().collect(),
                    Sep::Char(ch) => c.split(ch).map(str::trim).collect(),
                };
                (n.len() == first_fields.len() && n.iter().all(|f| !is_number(f)))
                    .then(|| n.iter().map(|s| s.to_string()).collect())
            });
            (from_comment, &content[..])
        };
    let Some(&(data_line, data_first)) = data.first() else {
        return Err(SpectrumError::line(
            file,
            first_line,
            "the file has a header row but no data rows",
        ));
    };
    let width = split(data_first, sep).len();
    let header_line = if data.len() < content.len() {
        first_line
    } else {
        data_line
    };
    // Which columns.
    let (vb, df, positional) = match &names {
        Some(n) => {
            if n.len() != width {
                return Err(SpectrumError::line(
                    file,
                    data_line,
                    format!(
                        "row has {width} values, the header names {} columns",
                        n.len()
                    ),
                ));
            }
            let find = |set: &[&str]| {
                n.iter()
                    .position(|c| set.iter().any(|s| normalise(c) == *s))
            };
            let vb = find(&BIAS_NAMES);
            let df = match opts.column.as_deref() {
                Some(c) => Some(
                    n.iter()
                        .position(|x| x.trim().eq_ignore_ascii_case(c.trim()))
                        .or_else(|| {
                            c.trim()
                                .parse::<usize>()
                                .ok()
                                .filter(|k| (1..=n.len()).contains(k))
                                .map(|k| k - 1)
                        })
                        .ok_or_else(|| {
                            SpectrumError::line(
                                file,
                                header_line,
                                format!(
                                    "no column {:?}; the file's columns are {}",
                                    quote(c),
                                    list_columns(n)
                                ),
                            )
                        })?,
                ),
                None => find(&DF_NAMES),
            };
            match (vb, df) {
                (Some(v), Some(f)) => (v, f, false),
                (None, None) if n.len() == 2 && opts.column.is_none() => (0, 1, true),
                (None, _) => {
                    return Err(SpectrumError::line(
                        file,
                        header_line,
                        format!(
                            "no bias column (a header named vb, bias or \"Bias (V)\"); \
                             the file's columns are {}",
                            list_columns(n)
                        ),
                    ))
                }
                (Some(_), None) => {
                    return Err(SpectrumError::line(
                        file,
                        header_line,
                        format!(
                            "no Δf column (a header named delta_f, df or \"Δf\"); the file's \
                             columns are {} (choose one with --column NAME)",
                            list_columns(n)
                        ),
                    ))
                }
            }
        }
        None => match opts.column.as_deref() {
            Some(c) => {
                let k = c
                    .trim()
                    .parse::<usize>()
                    .ok()
                    .filter(|k| (2..=width).contains(k));
                let Some(k) = k else {
                    return Err(SpectrumError::line(
                        file,
                        data_line,
                        format!(
                            "--column {:?}: this file has no header row, so give the Δf column's \
                             number, 2 … {width}",
                            quote(c)
                        ),
                    ));
                };
                (0, k - 1, true)
            }
            None if width == 2 => (0, 1, true),
            None => {
                return Err(SpectrumError::at(
                    file,
                    data_line,
                    width.min(2) + 1,
                    format!("expected 2 columns (Vb in V, Δf in Hz), found {width}"),
                ))
            }
        },
    };
    if vb == df {
        return Err(SpectrumError::line(
            file,
            header_line,
            "the Δf column is the bias column",
        ));
    }
    let label = |i: usize| match &names {
        Some(n) => n[i].clone(),
        None => format!("column {}", i + 1),
    };
    let (vb_name, df_name) = (label(vb), label(df));
    let mut points = Vec::with_capacity(data.len());
    for &(line, l) in data {
        let f = split(l, sep);
        if f.len() != width {
            return Err(SpectrumError::line(
                file,
                line,
                format!("row has {} values, line {data_line} has {width}", f.len()),
            ));
        }
        let v = number(file, line, vb + 1, f[vb], "the bias")?;
        let d = number(file, line, df + 1, f[df], "Δf")?;
        check_point(file, line, (vb + 1, df + 1), (v, d), (&vb_name, &df_name))?;
        points.push((v, d));
    }
    if positional && points.len() >= 3 {
        let monotonic = |k: usize, strict: bool| {
            let s: Vec<f64> = points
                .iter()
                .map(|p| if k == 0 { p.0 } else { p.1 })
                .collect();
            let up = s
                .windows(2)
                .all(|w| if strict { w[1] > w[0] } else { w[1] >= w[0] });
            let down = s
                .windows(2)
                .all(|w| if strict { w[1] < w[0] } else { w[1] <= w[0] });
            up || down
        };
        if !monotonic(0, false) && monotonic(1, true) {
            return Err(SpectrumError::file(
                file,
                format!(
                    "{vb_name} (taken as Vb) is not a monotonic sweep but {df_name} (taken as Δf) \
                     is: are the columns swapped? Expected Vb (V) first, Δf (Hz) second"
                ),
            ));
        }
    }
    let columns = names.unwrap_or_else(|| (1..=width).map(|i| format!("column {i}")).collect());
    Ok(SpectrumData {
        points,
        meta: SpectrumMeta {
            file: file.to_path_buf(),
            format: SpectrumFormat::Csv,
            bias_column: vb_name,
            column: df_name,
            backward: false,
            columns,
            header: Vec::new(),
        },
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn p() -> &'static Path {
        Path::new("s.csv")
    }

    fn read(s: &str) -> Result<SpectrumData, SpectrumError> {
        parse_csv(p(), s.as_bytes(), &SpectrumOptions::default())
    }

    #[test]
    fn header_or_not_any_separator() {
        let want = vec![(-1.0, -2.0), (0.0, -1.0), (1.0, -3.0)];
        for s in [
            "-1,-2\n0,-1\n1,-3\n",
            "vb,delta_f\n-1,-2\n0,-1\n1,-3\n",
            "delta_f,vb\n-2,-1\n-1,0\n-3,1\n",
            "# vb delta_f\n-1 -2\n0   -1\n1\t-3\n",
            "-1.0e+00 -2.0e+00\n0.0e+00 -1.0e+00\n1.0e+00 -3.0e+00\n",
            "Bias (V);Δf (Hz)\r\n-1;-2\r\n0;-1\r\n1;-3\r\n",
        ] {
            assert_eq!(read(s).unwrap().points, want, "{s:?}");
        }
    }

    #[test]
    fn newcomer_errors() {
        let e = |s: &str| read(s).unwrap_err().to_string();
        assert_eq!(e(""), "s.csv: the file is empty (no data rows)");
        assert_eq!(
            e("1,2,3\n4,5,6\n"),
            "s.csv:1:3: expected 2 columns (Vb in V, Δf in Hz), found 3"
        );
        assert!(e("-2,-1\n-1,0\n-3,1\n-2.5,2\n").contains("are the columns swapped?"));
        assert!(e("-1300,-2\n0,-1\n").starts_with("s.csv:1:1: Vb = -1300 V"));
        assert!(e("-1,31000\n0,-1\n").starts_with("s.csv:1:2: Δf = 31000 Hz"));
        assert!(e("-1,nan\n0,-1\n").starts_with("s.csv:1:2: column 2 is NaN"));
        assert!(e("x,y,z\n1,2,3\n").contains("no bias column"));
        assert!(e("vb,delta_f\n").contains("header row but no data rows"));
    }

    proptest! {
        #[test]
        fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
            let _ = parse_csv(p(), &bytes, &SpectrumOptions::default());
        }

        #[test]
        fn arbitrary_text_never_panics(s in "[0-9e,;#\\t \\n.a-z-]{0,120}", col in proptest::option::of("[0-9a-z]{1,3}")) {
            let o = SpectrumOptions { column: col, ..SpectrumOptions::default() };
            let _ = parse_csv(p(), s.as_bytes(), &o);
        }
    }
}
