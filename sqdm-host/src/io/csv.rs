//! Dip maps as CSV text.
//!
//! Format: one line per scan line, in scan order; one value per x pixel,
//! in volts; no header. Values are separated by commas, or, when the first
//! data line has no comma, by whitespace (`numpy.savetxt`'s default); lines
//! starting with `#` are comments (`numpy.savetxt(header=…)`) and skipped,
//! keeping the line numbers of the file. Whitespace around values is allowed,
//! line endings may be `\n` or `\r\n`, a final newline (and trailing blank
//! lines) are optional, and a UTF-8 byte-order mark is skipped. Every line
//! must have the same number of values; every value must be a finite number
//! (`NaN` and `inf` are rejected). A blank line between data lines is an
//! error (it would silently shift the scan lines).
//!
//! Errors name the file, the 1-based line and the 1-based column, where the
//! column counts *values* (the x pixel index + 1), e.g.
//! `island_vneg.csv:17:4: "abc" is not a number`.
//!
//! The parser never panics, whatever the input bytes.

use std::fmt;
use std::io::Write;
use std::path::{Path, PathBuf};

use thiserror::Error;

use super::map::{Map2, MapError};

/// Longest excerpt of an offending field quoted in an error message.
const MAX_QUOTE: usize = 40;

/// Where in a CSV source an error happened.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CsvPos {
    /// The file (or other source name) as given by the caller.
    pub file: PathBuf,
    /// 1-based line number, if the error is tied to a line.
    pub line: Option<usize>,
    /// 1-based column (value index within the line), if tied to a value.
    pub column: Option<usize>,
}

impl CsvError {
    /// An I/O error on the file `path` as a whole.
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        Self::Io {
            pos: CsvPos {
                file: path.to_path_buf(),
                line: None,
                column: None,
            },
            source,
        }
    }
}

impl fmt::Display for CsvPos {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.file.display())?;
        if let Some(line) = self.line {
            write!(f, ":{line}")?;
            if let Some(col) = self.column {
                write!(f, ":{col}")?;
            }
        }
        Ok(())
    }
}

/// An error reading or writing a CSV map. `Display` starts with
/// `FILE:LINE:COLUMN:` (as far as known).
#[derive(Debug, Error)]
pub enum CsvError {
    /// The file could not be opened, read or written.
    #[error("{pos}: {source}")]
    Io {
        /// Where.
        pos: CsvPos,
        /// The underlying I/O error.
        #[source]
        source: std::io::Error,
    },
    /// The input holds no data line.
    #[error("{pos}: file is empty (no data lines)")]
    Empty {
        /// Where.
        pos: CsvPos,
    },
    /// A blank line between data lines.
    #[error("{pos}: empty line between data lines")]
    BlankLine {
        /// Where.
        pos: CsvPos,
    },
    /// A field with nothing in it (e.g. `1,,2` or a trailing comma).
    #[error("{pos}: empty value")]
    EmptyField {
        /// Where.
        pos: CsvPos,
    },
    /// A field that does not parse as a number.
    #[error("{pos}: {text:?} is not a number")]
    NotANumber {
        /// Where.
        pos: CsvPos,
        /// The offending text (shortened if long, invalid UTF-8 replaced).
        text: String,
    },
    /// A field that parses as NaN or ±infinity.
    #[error("{pos}: {text:?} is not a finite number")]
    NotFinite {
        /// Where.
        pos: CsvPos,
        /// The offending text.
        text: String,
    },
    /// A line whose number of values differs from the first line's.
    #[error("{pos}: line has {got} values, expected {expected} (as on line {first_line})")]
    Ragged {
        /// Where (line only).
        pos: CsvPos,
        /// The first data line (1-based), which set the width.
        first_line: usize,
        /// Number of values on the first line.
        expected: usize,
        /// Number of values on this line.
        got: usize,
    },
    /// Refusing to write a NaN/±∞ value (the reader would reject it).
    #[error("{pos}: cannot write non-finite value {value}")]
    WriteNonFinite {
        /// Where (line = row + 1, column = x + 1).
        pos: CsvPos,
        /// The offending value.
        value: f64,
    },
    /// The data are fine but do not make a valid [`Map2`]
    /// (e.g. a bad physical size).
    #[error("{pos}: {source}")]
    Map {
        /// Where.
        pos: CsvPos,
        /// The map error.
        #[source]
        source: MapError,
    },
}

impl CsvError {
    /// The position (file, line, column) the error refers to.
    pub fn pos(&self) -> &CsvPos {
        match self {
            Self::Io { pos, .. }
            | Self::Empty { pos }
            | Self::BlankLine { pos }
            | Self::EmptyField { pos }
            | Self::NotANumber { pos, .. }
            | Self::NotFinite { pos, .. }
            | Self::Ragged { pos, .. }
            | Self::WriteNonFinite { pos, .. }
            | Self::Map { pos, .. } => pos,
        }
    }

    /// The 1-based line, if the error is tied to one.
    pub fn line(&self) -> Option<usize> {
        self.pos().line
    }

    /// The 1-based column (value index), if the error is tied to one.
    pub fn column(&self) -> Option<usize> {
        self.pos().column
    }
}

fn quote(bytes: &[u8]) -> String {
    let s = String::from_utf8_lossy(bytes);
    if s.chars().count() <= MAX_QUOTE {
        s.into_owned()
    } else {
        let mut t: String = s.chars().take(MAX_QUOTE).collect();
        t.push('…');
        t
    }
}

fn trim(mut b: &[u8]) -> &[u8] {
    while let [first, rest @ ..] = b {
        if first.is_ascii_whitespace() {
            b = rest;
        } else {
            break;
        }
    }
    while let [rest @ .., last] = b {
        if last.is_ascii_whitespace() {
            b = rest;
        } else {
            break;
        }
    }
    b
}

/// The fields of one line: split at commas, or at runs of whitespace.
fn split_fields(raw: &[u8], commas: bool) -> Vec<&[u8]> {
    if commas {
        raw.split(|&b| b == b',').collect()
    } else {
        raw.split(|b| b.is_ascii_whitespace())
            .filter(|f| !f.is_empty())
            .collect()
    }
}

/// Parses CSV bytes into rows of finite values.
///
/// `source` is only used to name the input in errors.
pub fn parse_csv_rows(source: &Path, bytes: &[u8]) -> Result<Vec<Vec<f64>>, CsvError> {
    let pos = |line: Option<usize>, column: Option<usize>| CsvPos {
        file: source.to_path_buf(),
        line,
        column,
    };
    let bytes = bytes.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(bytes);
    let lines: Vec<&[u8]> = bytes.split(|&b| b == b'\n').collect();
    // Trailing blank lines (including the empty piece after a final '\n')
    // are allowed; find the last line with content.
    let comment = |l: &[u8]| trim(l).first() == Some(&b'#');
    let n_lines = lines
        .iter()
        .rposition(|l| !trim(l).is_empty() && !comment(l))
        .map_or(0, |i| i + 1);
    if n_lines == 0 {
        return Err(CsvError::Empty {
            pos: pos(None, None),
        });
    }
    // Comma separated unless the first data line has no comma.
    let commas = lines
        .iter()
        .find(|l| !trim(l).is_empty() && !comment(l))
        .is_some_and(|l| l.contains(&b','));
    let mut rows: Vec<Vec<f64>> = Vec::with_capacity(n_lines);
    let mut width: Option<usize> = None;
    let mut first_line = 1;
    let mut seen_data = false;
    for (i, raw) in lines.iter().take(n_lines).enumerate() {
        let line_no = i + 1;
        if comment(raw) || (!seen_data && trim(raw).is_empty()) {
            continue;
        }
        seen_data = true;
        if trim(raw).is_empty() {
            return Err(CsvError::BlankLine {
                pos: pos(Some(line_no), None),
            });
        }
        let mut row = Vec::with_capacity(width.unwrap_or(0));
        for (j, field) in split_fields(raw, commas).into_iter().enumerate() {
            let col = j + 1;
            let f = trim(field);
            if f.is_empty() {
                return Err(CsvError::EmptyField {
                    pos: pos(Some(line_no), Some(col)),
                });
            }
            let value = std::str::from_utf8(f)
                .ok()
                .and_then(|s| s.parse::<f64>().ok())
                .ok_or_else(|| CsvError::NotANumber {
                    pos: pos(Some(line_no), Some(col)),
                    text: quote(f),
                })?;
            if !value.is_finite() {
                return Err(CsvError::NotFinite {
                    pos: pos(Some(line_no), Some(col)),
                    text: quote(f),
                });
            }
            row.push(value);
        }
        match width {
            None => {
                width = Some(row.len());
                first_line = line_no;
            }
            Some(w) if w != row.len() => {
                return Err(CsvError::Ragged {
                    pos: pos(Some(line_no), None),
                    first_line,
                    expected: w,
                    got: row.len(),
                })
            }
            Some(_) => {}
        }
        rows.push(row);
    }
    Ok(rows)
}

/// Parses CSV bytes into a [`Map2`] of the given physical size (metres).
///
/// `source` is only used to name the input in errors.
pub fn parse_csv(
    source: &Path,
    bytes: &[u8],
    x_real_m: f64,
    y_real_m: f64,
) -> Result<Map2, CsvError> {
    let rows = parse_csv_rows(source, bytes)?;
    Map2::from_rows(&rows, x_real_m, y_real_m).map_err(|source_err| CsvError::Map {
        pos: CsvPos {
            file: source.to_path_buf(),
            line: None,
            column: None,
        },
        source: source_err,
    })
}

/// Reads a CSV dip map from `path`; the physical size (metres) is not stored
/// in CSV, so the caller supplies it.
pub fn read_csv(path: impl AsRef<Path>, x_real_m: f64, y_real_m: f64) -> Result<Map2, CsvError> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|source| CsvError::io(path, source))?;
    parse_csv(path, &bytes, x_real_m, y_real_m)
}

/// Formats one value so that it parses back to exactly the same `f64`:
/// plain decimal for ordinary magnitudes, exponent notation otherwise.
fn format_value(v: f64) -> String {
    let a = v.abs();
    if v == 0.0 || (1e-5..1e15).contains(&a) {
        format!("{v}")
    } else {
        format!("{v:e}")
    }
}

/// Writes `map` as CSV to `out` (one line per scan line, `\n` endings,
/// values separated by `,`, shortest representation that reads back
/// exactly). `source` names the destination in errors.
///
/// Fails with [`CsvError::WriteNonFinite`] (before writing anything) if the
/// map holds NaN or ±∞, since such a file could not be read back.
pub fn write_csv_to<W: Write>(source: &Path, map: &Map2, mut out: W) -> Result<(), CsvError> {
    let pos = |line: Option<usize>, column: Option<usize>| CsvPos {
        file: source.to_path_buf(),
        line,
        column,
    };
    if let Some(i) = map.data().iter().position(|v| !v.is_finite()) {
        let (y, x) = (i / map.width(), i % map.width());
        return Err(CsvError::WriteNonFinite {
            pos: pos(Some(y + 1), Some(x + 1)),
            value: map.data()[i],
        });
    }
    let mut text = String::with_capacity(map.data().len() * 12);
    for row in map.rows() {
        for (j, &v) in row.iter().enumerate() {
            if j > 0 {
                text.push(',');
            }
            text.push_str(&format_value(v));
        }
        text.push('\n');
    }
    out.write_all(text.as_bytes())
        .and_then(|()| out.flush())
        .map_err(|source| CsvError::Io {
            pos: pos(None, None),
            source,
        })
}

/// Writes `map` as CSV to the file `path` (see [`write_csv_to`]).
pub fn write_csv(path: impl AsRef<Path>, map: &Map2) -> Result<(), CsvError> {
    let path = path.as_ref();
    let mut buf = Vec::new();
    write_csv_to(path, map, &mut buf)?;
    std::fs::write(path, buf).map_err(|source| CsvError::io(path, source))
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const L: f64 = 600e-10;

    fn parse(s: &str) -> Result<Map2, CsvError> {
        parse_csv(Path::new("island_vneg.csv"), s.as_bytes(), L, L)
    }

    fn err(s: &str) -> String {
        parse(s).unwrap_err().to_string()
    }

    #[test]
    fn parses_basic() {
        let m = parse("1,2,3\n4,5,6\n").unwrap();
        assert_eq!(m.shape(), (3, 2));
        assert_eq!(m.data(), &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        assert_eq!(m.x_real_m(), L);
    }

    #[test]
    fn accepts_whitespace_crlf_no_final_newline_bom() {
        let m = parse("\u{feff} 1.5 ,\t-2e-3\r\n+3 , .25\r\n\r\n  \n").unwrap();
        assert_eq!(m.data(), &[1.5, -2e-3, 3.0, 0.25]);
        let m = parse("7").unwrap();
        assert_eq!(m.shape(), (1, 1));
    }

    #[test]
    fn reads_numpy_savetxt_default_and_comments() {
        // numpy.savetxt(f, a) writes "%.18e" values separated by spaces;
        // header= lines start with "# ".
        let m = parse("# V, scan order\n1.000000000000000000e+00 -2.5e-01\n\t3 4  \n").unwrap();
        assert_eq!(m.shape(), (2, 2));
        assert_eq!(m.data(), &[1.0, -0.25, 3.0, 4.0]);
        assert_eq!(
            err("# header\n1 2\n1 2 3\n"),
            "island_vneg.csv:3: line has 3 values, expected 2 (as on line 2)"
        );
        assert_eq!(
            err("1 2\n1 x\n"),
            r#"island_vneg.csv:2:2: "x" is not a number"#
        );
    }

    #[test]
    fn error_messages_name_file_line_column() {
        let mut s = String::new();
        for _ in 0..16 {
            s.push_str("0,0,0,0,0\n");
        }
        s.push_str("0,0,0,abc,0\n");
        assert_eq!(err(&s), r#"island_vneg.csv:17:4: "abc" is not a number"#);
        let e = parse(&s).unwrap_err();
        assert_eq!((e.line(), e.column()), (Some(17), Some(4)));
    }

    #[test]
    fn rejects_bad_inputs() {
        assert_eq!(err(""), "island_vneg.csv: file is empty (no data lines)");
        assert_eq!(
            err("\n \r\n"),
            "island_vneg.csv: file is empty (no data lines)"
        );
        assert_eq!(
            err("1,2\n1,2,3\n"),
            "island_vneg.csv:2: line has 3 values, expected 2 (as on line 1)"
        );
        assert_eq!(
            err("1,2\n\n1,2\n"),
            "island_vneg.csv:2: empty line between data lines"
        );
        assert_eq!(err("1,2,\n"), "island_vneg.csv:1:3: empty value");
        assert_eq!(err("1,,2\n"), "island_vneg.csv:1:2: empty value");
        assert_eq!(
            err("1,NaN\n"),
            r#"island_vneg.csv:1:2: "NaN" is not a finite number"#
        );
        assert_eq!(
            err("inf\n"),
            r#"island_vneg.csv:1:1: "inf" is not a finite number"#
        );
        assert_eq!(
            err("-infinity\n"),
            r#"island_vneg.csv:1:1: "-infinity" is not a finite number"#
        );
        assert_eq!(
            err("1e999\n"),
            r#"island_vneg.csv:1:1: "1e999" is not a finite number"#
        );
        assert_eq!(
            err("1;2\n"),
            r#"island_vneg.csv:1:1: "1;2" is not a number"#
        );
        assert_eq!(
            err("1 2\n1,2\n"),
            r#"island_vneg.csv:2:1: "1,2" is not a number"#
        );
        assert_eq!(
            err("x0,x1\n1,2\n"),
            r#"island_vneg.csv:1:1: "x0" is not a number"#
        );
        assert_eq!(
            err("1,\u{ff}\n"),
            "island_vneg.csv:1:2: \"\u{ff}\" is not a number"
        );
        // Invalid UTF-8 is quoted lossily.
        let e = parse_csv(Path::new("a.csv"), b"1,\xff\xfe\n", L, L).unwrap_err();
        assert!(matches!(e, CsvError::NotANumber { .. }), "{e}");
        // Long junk is shortened in the message.
        let long = "z".repeat(1000);
        assert!(err(&long).len() < 120);
    }

    #[test]
    fn bad_real_size_is_reported() {
        let e = parse_csv(Path::new("a.csv"), b"1\n", 0.0, L).unwrap_err();
        assert!(matches!(e, CsvError::Map { .. }), "{e}");
    }

    #[test]
    fn io_error_names_file() {
        let e = read_csv("/nonexistent/dir/map.csv", L, L).unwrap_err();
        assert!(
            e.to_string().starts_with("/nonexistent/dir/map.csv: "),
            "{e}"
        );
    }

    #[test]
    fn writer_refuses_nan() {
        let m = Map2::new(2, 2, vec![0.0, 1.0, 2.0, f64::NAN], L, L).unwrap();
        let mut out = Vec::new();
        let e = write_csv_to(Path::new("o.csv"), &m, &mut out).unwrap_err();
        assert_eq!(
            e.to_string(),
            "o.csv:2:2: cannot write non-finite value NaN"
        );
        assert!(out.is_empty());
    }

    #[test]
    fn writer_format() {
        let m = Map2::new(3, 1, vec![0.0, -0.0125, 1e-300], L, L).unwrap();
        let mut out = Vec::new();
        write_csv_to(Path::new("o.csv"), &m, &mut out).unwrap();
        assert_eq!(String::from_utf8(out).unwrap(), "0,-0.0125,1e-300\n");
    }

    proptest! {
        #[test]
        fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..256)) {
            let _ = parse_csv(Path::new("fuzz.csv"), &bytes, L, L);
        }

        #[test]
        fn csv_like_text_never_panics(s in "[0-9eE+\\-., \t\r\nainfNA\u{feff}]{0,80}") {
            if let Err(e) = parse_csv(Path::new("fuzz.csv"), s.as_bytes(), L, L) {
                // Every error renders and starts with the file name.
                prop_assert!(e.to_string().starts_with("fuzz.csv"));
            }
        }

        #[test]
        fn round_trip(w in 1usize..6, h in 1usize..6,
                      vals in proptest::collection::vec(
                          any::<f64>().prop_filter("finite", |v| v.is_finite()), 36)) {
            let m = Map2::new(w, h, vals[..w * h].to_vec(), L, L).unwrap();
            let mut out = Vec::new();
            write_csv_to(Path::new("rt.csv"), &m, &mut out).unwrap();
            let back = parse_csv(Path::new("rt.csv"), &out, L, L).unwrap();
            prop_assert_eq!(back, m);
        }
    }
}
