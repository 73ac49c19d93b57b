//! Δf(Vb) spectra from instrument files: Nanonis bias spectroscopy
//! (`.dat`), Createc vertical spectroscopy (`.VERT`) and plain CSV.
//!
//! [`read_spectrum`] recognises the format from the content (the
//! extension is not needed): a Nanonis file has a `[DATA]` line after a
//! tab-separated header, a Createc file starts with `[ParVERT30]` or
//! `[ParVERT32]`, anything else textual is read as CSV (comma-, semicolon-,
//! tab- or whitespace-separated, with or without a header row). It returns
//! the `(Vb in V, Δf in Hz)` pairs **in measurement order** and
//! [`SpectrumMeta`] (format, columns used, every column the file has).
//!
//! Every error is one line in the user's terms, `file:line:column: what`
//! as far as a position exists, with the offending value and the allowed
//! range where one applies (see [`SpectrumError`]); the parsers never
//! panic, whatever the bytes.
//!
//! # Checks on every value
//!
//! Each point must be finite (`NaN` is refused, never skipped or filled),
//! Vb within ±[`VB_LIMIT`] V (a bias column in mV is caught here) and Δf
//! within ±[`DF_LIMIT`] Hz (a frequency column instead of the shift is
//! caught here).

pub mod createc;
pub mod csv;
pub mod nanonis;

use std::fmt;
use std::path::{Path, PathBuf};

/// Largest |Vb| accepted, V (a bias column in mV exceeds it).
pub const VB_LIMIT: f64 = 100.0;

/// Largest |Δf| accepted, Hz (a resonance frequency instead of its shift
/// exceeds it).
pub const DF_LIMIT: f64 = 1.0e4;

/// The Δf column a Nanonis file is read from unless `--column` says
/// otherwise (its `[AVG]` variant is preferred when present).
pub const NANONIS_DF_COLUMN: &str = "OC M1 Freq. Shift (Hz)";

/// A file format [`read_spectrum`] reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SpectrumFormat {
    /// Nanonis bias spectroscopy `.dat` (tab-separated text).
    Nanonis,
    /// Createc vertical spectroscopy `.VERT` (STMAFM 3 and 4).
    Createc,
    /// CSV or whitespace-separated text, with or without a header row.
    Csv,
}

impl SpectrumFormat {
    /// The names, as the command line takes them.
    pub const NAMES: [&'static str; 3] = ["nanonis", "createc", "csv"];

    /// A human-readable name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Nanonis => "Nanonis bias spectroscopy (.dat)",
            Self::Createc => "Createc vertical spectroscopy (.VERT)",
            Self::Csv => "CSV",
        }
    }
}

impl std::str::FromStr for SpectrumFormat {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "nanonis" => Ok(Self::Nanonis),
            "createc" => Ok(Self::Createc),
            "csv" => Ok(Self::Csv),
            _ => Err(format!("{s:?}: use nanonis, createc or csv")),
        }
    }
}

impl fmt::Display for SpectrumFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// What to read from a spectrum file.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct SpectrumOptions {
    /// The Δf column by name (Nanonis: e.g. `OC M1 Freq. Shift [AVG]
    /// (Hz)`; Createc: a channel name such as `DF` or `ADC1`; CSV: a header
    /// name, or a 1-based column number in a file without header). `None`:
    /// the format's Δf column.
    pub column: Option<String>,
    /// Read the backward sweep (Nanonis: the `[bwd]` column, returned in
    /// its measurement order, i.e. from the last row to the first;
    /// Createc: the second half of a `VertSpecBack` file).
    pub backward: bool,
    /// Force a format instead of recognising it from the content.
    pub format: Option<SpectrumFormat>,
}

/// Where a spectrum came from and which columns were used.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct SpectrumMeta {
    /// The file.
    pub file: PathBuf,
    /// Its format.
    pub format: SpectrumFormat,
    /// The bias column used (converted to V).
    pub bias_column: String,
    /// The Δf column used (Hz).
    pub column: String,
    /// Whether the backward sweep was read.
    pub backward: bool,
    /// Every column of the file, in file order.
    pub columns: Vec<String>,
    /// Header entries (`key`, `value`), in file order (empty for CSV).
    pub header: Vec<(String, String)>,
}

/// A spectrum read from a file.
#[derive(Clone, Debug, PartialEq)]
pub struct SpectrumData {
    /// `(Vb in V, Δf in Hz)` in measurement order.
    pub points: Vec<(f64, f64)>,
    /// Format and columns.
    pub meta: SpectrumMeta,
}

/// Why a spectrum file could not be read: one line, `file:line:column:
/// message` (line and column as far as known, both 1-based; the column
/// counts fields, not characters).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub struct SpectrumError {
    /// The file.
    pub file: PathBuf,
    /// 1-based line, if the error is tied to one.
    pub line: Option<usize>,
    /// 1-based field (column) within the line, if tied to one.
    pub column: Option<usize>,
    /// What is wrong, in the user's terms.
    pub message: String,
}

impl fmt::Display for SpectrumError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.file.display())?;
        if let Some(l) = self.line {
            write!(f, ":{l}")?;
            if let Some(c) = self.column {
                write!(f, ":{c}")?;
            }
        }
        // One line, whatever the message quotes from the file.
        let msg: String = self
            .message
            .chars()
            .map(|c| if c == '\n' || c == '\r' { ' ' } else { c })
            .collect();
        write!(f, ": {msg}")
    }
}

impl SpectrumError {
    /// An error about the file as a whole.
    pub fn file(file: &Path, message: impl Into<String>) -> Self {
        Self {
            file: file.to_path_buf(),
            line: None,
            column: None,
            message: message.into(),
        }
    }

    /// An error at a line.
    pub fn line(file: &Path, line: usize, message: impl Into<String>) -> Self {
        Self {
            line: Some(line),
            ..Self::file(file, message)
        }
    }

    /// An error at a line and field.
    pub fn at(file: &Path, line: usize, column: usize, message: impl Into<String>) -> Self {
        Self {
            line: Some(line),
            column: Some(column),
            ..Self::file(file, message)
        }
    }
}

/// Longest excerpt of the file quoted in an error.
const MAX_QUOTE: usize = 40;

/// `text` shortened for an error message.
pub(crate) fn quote(text: &str) -> String {
    if text.chars().count() <= MAX_QUOTE {
        text.to_string()
    } else {
        let mut t: String = text.chars().take(MAX_QUOTE).collect();
        t.push('…');
        t
    }
}

/// The columns as a readable list: `"A", "B", "C"`.
pub(crate) fn list_columns(columns: &[String]) -> String {
    let shown: Vec<String> = columns.iter().map(|c| format!("{:?}", quote(c))).collect();
    shown.join(", ")
}

/// Splits text into lines without their `\r\n` / `\n` ends.
pub(crate) fn lines(text: &str) -> Vec<&str> {
    let mut out: Vec<&str> = text
        .split('\n')
        .map(|l| l.strip_suffix('\r').unwrap_or(l))
        .collect();
    // The piece after a final newline is not a line.
    if out.last().is_some_and(|l| l.is_empty()) {
        out.pop();
    }
    out
}

/// Decodes text: UTF-8 (a BOM is skipped), else Latin-1 (what Windows
/// instrument software writes), so every byte sequence decodes.
pub(crate) fn decode(bytes: &[u8]) -> String {
    let bytes = bytes.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(bytes);
    match std::str::from_utf8(bytes) {
        Ok(s) => s.to_string(),
        Err(_) => bytes.iter().map(|&b| char::from(b)).collect(),
    }
}

/// Parses one numeric field at (`line`, `column`), naming `what` in errors.
pub(crate) fn number(
    file: &Path,
    line: usize,
    column: usize,
    text: &str,
    what: &str,
) -> Result<f64, SpectrumError> {
    let t = text.trim();
    if t.is_empty() {
        return Err(SpectrumError::at(
            file,
            line,
            column,
            format!("{what} is empty"),
        ));
    }
    t.parse::<f64>().map_err(|_| {
        SpectrumError::at(
            file,
            line,
            column,
            format!("{what} {:?} is not a number", quote(t)),
        )
    })
}

/// Checks a point against the finite/range rules of the module docs.
pub(crate) fn check_point(
    file: &Path,
    line: usize,
    (vb_col, df_col): (usize, usize),
    (vb, df): (f64, f64),
    (vb_name, df_name): (&str, &str),
) -> Result<(), SpectrumError> {
    if !vb.is_finite() {
        return Err(SpectrumError::at(
            file,
            line,
            vb_col,
            format!("{vb_name} is {vb}: every bias value must be a finite number"),
        ));
    }
    if !df.is_finite() {
        return Err(SpectrumError::at(
            file,
            line,
            df_col,
            format!(
                "{df_name} is {df}: every Δf value must be a finite number \
                 (missing points are not skipped or filled)"
            ),
        ));
    }
    if vb.abs() > VB_LIMIT {
        return Err(SpectrumError::at(
            file,
            line,
            vb_col,
            format!(
                "Vb = {vb} V ({vb_name}) is outside -{VB_LIMIT} … {VB_LIMIT} V \
                 (is the bias in mV?)"
            ),
        ));
    }
    if df.abs() > DF_LIMIT {
        return Err(SpectrumError::at(
            file,
            line,
            df_col,
            format!(
                "Δf = {df} Hz ({df_name}) is outside -{DF_LIMIT} … {DF_LIMIT} Hz \
                 (the resonance frequency instead of its shift?)"
            ),
        ));
    }
    Ok(())
}

/// Recognises the format from the content (see the module docs). Binary
/// files and Nanonis grids are refused with a message that says what they
/// are.
pub fn detect_format(file: &Path, bytes: &[u8]) -> Result<SpectrumFormat, SpectrumError> {
    let head = &bytes[..bytes.len().min(64 * 1024)];
    let head = head.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(head);
    if head.iter().all(u8::is_ascii_whitespace) {
        return Err(SpectrumError::file(
            file,
            "the file is empty (no data rows)",
        ));
    }
    if head.starts_with(b"\x93NUMPY") {
        return Err(SpectrumError::file(
            file,
            "this is a NumPy .npy array, not a spectrum (give a Nanonis .dat, Createc .VERT or CSV file)",
        ));
    }
    if contains(head, b":HEADER_END:") && contains(head, b"Grid dim") {
        return Err(SpectrumError::file(
            file,
            "this is a Nanonis grid (.3ds), not a single spectrum: use `sqdm grid FILE.3ds --out DIR`",
        ));
    }
    if head.starts_with(b"[ParVERT") || head.starts_with(b"[Parameter]") {
        return Ok(SpectrumFormat::Createc);
    }
    let text = decode(head);
    if lines(&text).iter().any(|l| l.trim() == "[DATA]") {
        return Ok(SpectrumFormat::Nanonis);
    }
    if head.contains(&0) {
        return Err(SpectrumError::file(
            file,
            "binary data (NUL bytes): not a Nanonis .dat, Createc .VERT or CSV spectrum",
        ));
    }
    Ok(SpectrumFormat::Csv)
}

fn contains(hay: &[u8], needle: &[u8]) -> bool {
    hay.windows(needle.len()).any(|w| w == needle)
}

/// Parses spectrum bytes (see the module docs). `file` names the input in
/// errors.
pub fn parse_spectrum(
    file: &Path,
    bytes: &[u8],
    opts: &SpectrumOptions,
) -> Result<SpectrumData, SpectrumError> {
    let format = match opts.format {
        Some(f) => f,
        None => detect_format(file, bytes)?,
    };
    let data = match format {
        SpectrumFormat::Nanonis => nanonis::parse_dat(file, bytes, opts)?,
        SpectrumFormat::Createc => createc::parse_vert(file, bytes, opts)?,
        SpectrumFormat::Csv => csv::parse_csv(file, bytes, opts)?,
    };
    if data.points.is_empty() {
        return Err(SpectrumError::file(file, "the file has no data rows"));
    }
    Ok(data)
}

/// Reads a spectrum file (see [`parse_spectrum`]).
pub fn read_spectrum(path: &Path, opts: &SpectrumOptions) -> Result<SpectrumData, SpectrumError> {
    let bytes = std::fs::read(path).map_err(|e| SpectrumError::file(path, e.to_string()))?;
    parse_spectrum(path, &bytes, opts)
}

/// A column name split into its parts, as Nanonis writes them: a base name,
/// bracketed modifiers (`[bwd]`, `[AVG]`, `[00001]`, `[filt]`) and a unit in
/// parentheses, e.g. `OC M1 Freq. Shift [AVG] (Hz)`. Comparison ignores
/// case and the order of the modifiers.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ColumnName {
    /// The base name, lower case, single spaces.
    pub base: String,
    /// The modifiers, lower case, without brackets.
    pub modifiers: Vec<String>,
    /// The unit, lower case, without parentheses.
    pub unit: Option<String>,
}

impl ColumnName {
    /// Splits `name`.
    pub fn parse(name: &str) -> Self {
        let mut base = String::new();
        let mut modifiers = Vec::new();
        let mut unit = None;
        let mut rest = name.trim();
        while let Some(c) = rest.chars().next() {
            let close = match c {
                '[' => Some(']'),
                '(' => Some(')'),
                _ => None,
            };
            if let Some(close) = close {
                if let Some(end) = rest.find(close) {
                    let inner = rest[1..end].trim().to_lowercase();
                    if c == '[' {
                        modifiers.push(inner);
                    } else {
                        unit = Some(inner);
                    }
                    rest = &rest[end + 1..];
                    continue;
                }
            }
            base.push(c);
            rest = &rest[c.len_utf8()..];
        }
        let base = base
            .split_whitespace()
            .collect::<Vec<_>>()
            .join(" ")
            .to_lowercase();
        Self {
            base,
            modifiers,
            unit,
        }
    }

    /// Whether the `[bwd]` modifier is present.
    pub fn is_backward(&self) -> bool {
        self.has("bwd")
    }

    /// Whether modifier `m` (lower case) is present.
    pub fn has(&self, m: &str) -> bool {
        self.modifiers.iter().any(|x| x == m)
    }
}

/// Picks the Δf column among `columns` for the request `wanted` (a full
/// name or one without modifiers): an exact match first (when its
/// direction agrees with `backward`), else the columns with the same base
/// name and unit in the requested direction, without `[filt]` unless asked
/// for, preferring `[AVG]`, then the one without further modifiers.
/// Returns the index, or a message listing what is there.
pub fn pick_column(columns: &[String], wanted: &str, backward: bool) -> Result<usize, String> {
    let req = ColumnName::parse(wanted);
    let want_bwd = backward || req.is_backward();
    if let Some(i) = columns.iter().position(|c| c.trim() == wanted.trim()) {
        if ColumnName::parse(&columns[i]).is_backward() == want_bwd {
            return Ok(i);
        }
    }
    let extra: Vec<&String> = req
        .modifiers
        .iter()
        .filter(|m| m.as_str() != "bwd")
        .collect();
    let candidates: Vec<(usize, ColumnName)> = columns
        .iter()
        .enumerate()
        .map(|(i, c)| (i, ColumnName::parse(c)))
        .filter(|(_, c)| {
            c.base == req.base
                && (req.unit.is_none() || c.unit == req.unit)
                && c.is_backward() == want_bwd
                && (req.has("filt") || !c.has("filt"))
                && extra.iter().all(|m| c.has(m))
        })
        .collect();
    let direction = if want_bwd { "backward " } else { "" };
    let none = || {
        format!(
            "no {direction}column {:?}; the file's columns are {} (choose one with --column NAME)",
            quote(wanted),
            list_columns(columns)
        )
    };
    if candidates.is_empty() {
        return Err(none());
    }
    if let Some((i, _)) = candidates.iter().find(|(_, c)| c.has("avg")) {
        return Ok(*i);
    }
    let own = |c: &ColumnName| {
        c.modifiers
            .iter()
            .all(|m| m == "bwd" || m == "filt" || extra.contains(&m))
    };
    if let Some((i, _)) = candidates.iter().find(|(_, c)| own(c)) {
        return Ok(*i);
    }
    if let [(i, _)] = candidates.as_slice() {
        return Ok(*i);
    }
    let names: Vec<String> = candidates
        .iter()
        .map(|(i, _)| columns[*i].clone())
        .collect();
    Err(format!(
        "{} columns match {:?} and none is [AVG]: {} (choose one with --column NAME)",
        names.len(),
        quote(wanted),
        list_columns(&names)
    ))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn cols(names: &[&str]) -> Vec<String> {
        names.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn column_names_split() {
        let c = ColumnName::parse("OC M1 Freq. Shift [AVG] [bwd] (Hz)");
        assert_eq!(c.base, "oc m1 freq. shift");
        assert_eq!(c.modifiers, vec!["avg", "bwd"]);
        assert_eq!(c.unit.as_deref(), Some("hz"));
        let f = ColumnName::parse("Input 3 (A) [bwd] [filt]");
        assert_eq!(f.base, "input 3");
        assert!(f.is_backward() && f.has("filt"));
        // Unbalanced brackets stay in the name, never panic.
        let u = ColumnName::parse("x [y (z");
        assert_eq!(u.base, "x [y (z");
    }

    #[test]
    fn picks_avg_then_plain_and_direction() {
        let c = cols(&[
            "Bias calc (V)",
            "OC M1 Freq. Shift [00001] (Hz)",
            "OC M1 Freq. Shift [00002] (Hz)",
            "OC M1 Freq. Shift [AVG] (Hz)",
            "OC M1 Freq. Shift [AVG] [bwd] (Hz)",
        ]);
        assert_eq!(pick_column(&c, NANONIS_DF_COLUMN, false), Ok(3));
        assert_eq!(pick_column(&c, NANONIS_DF_COLUMN, true), Ok(4));
        assert_eq!(
            pick_column(&c, "OC M1 Freq. Shift [00002] (Hz)", false),
            Ok(2)
        );
        let plain = cols(&[
            "Bias calc (V)",
            "OC M1 Freq. Shift (Hz)",
            "OC M1 Freq. Shift [bwd] (Hz)",
        ]);
        assert_eq!(pick_column(&plain, NANONIS_DF_COLUMN, false), Ok(1));
        assert_eq!(pick_column(&plain, NANONIS_DF_COLUMN, true), Ok(2));
        assert_eq!(
            pick_column(&plain, "OC M1 Freq. Shift [bwd] (Hz)", false),
            Ok(2)
        );
        let e = pick_column(&plain, "Current (A)", false).unwrap_err();
        assert!(
            e.contains("\"Bias calc (V)\", \"OC M1 Freq. Shift (Hz)\""),
            "{e}"
        );
        let two = cols(&[
            "OC M1 Freq. Shift [00001] (Hz)",
            "OC M1 Freq. Shift [00002] (Hz)",
        ]);
        assert!(pick_column(&two, NANONIS_DF_COLUMN, false)
            .unwrap_err()
            .contains("none is [AVG]"));
    }

    #[test]
    fn error_is_one_line() {
        let e = SpectrumError::at(Path::new("a.dat"), 3, 2, "bad\nvalue");
        assert_eq!(e.to_string(), "a.dat:3:2: bad value");
    }
}
