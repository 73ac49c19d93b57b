//! Nanonis bias-spectroscopy files (`.dat`).
//!
//! Layout (as Nanonis writes it, and as nanonispy and Gwyddion read it):
//! header lines `key<TAB>value<TAB>` (values may hold further tabs), a
//! blank line, the line `[DATA]`, one line of tab-separated column names,
//! then one tab-separated row per bias point, in the order of the bias
//! column. Line ends may be CRLF or LF; `NaN` marks values that were not
//! measured (e.g. the start of filtered columns).
//!
//! The bias column is `Bias calc (V)`, else `Bias (V)`. The Δf column is
//! [`super::NANONIS_DF_COLUMN`] or the `--column` name,
//! picked by [`pick_column`]: `[AVG]` preferred, `[bwd]` on request. A
//! backward column shares its rows with the forward bias; it was measured
//! from the last row to the first, so it is returned in that order.

use std::path::Path;

use super::{
    check_point, decode, lines, list_columns, number, pick_column, quote, SpectrumData,
    SpectrumError, SpectrumFormat, SpectrumMeta, SpectrumOptions, NANONIS_DF_COLUMN,
};

/// Bias column names, in order of preference.
pub const BIAS_COLUMNS: [&str; 2] = ["Bias calc (V)", "Bias (V)"];

/// The parts of a Nanonis `.dat` file before the numbers are interpreted.
#[derive(Clone, Debug, PartialEq)]
pub struct DatTable {
    /// Header entries (`key`, `value`), in file order.
    pub header: Vec<(String, String)>,
    /// The column names.
    pub columns: Vec<String>,
    /// 1-based line of the column names.
    pub names_line: usize,
    /// Data rows: (1-based line, fields).
    pub rows: Vec<(usize, Vec<String>)>,
}

/// Splits a `.dat` file into header, column names and rows (no numbers
/// parsed yet). Every data row must have as many fields as there are
/// columns (a trailing tab is allowed).
pub fn parse_table(file: &Path, bytes: &[u8]) -> Result<DatTable, SpectrumError> {
    let text = decode(bytes);
    let all = lines(&text);
    let Some(data_at) = all.iter().position(|l| l.trim() == "[DATA]") else {
        return Err(SpectrumError::file(
            file,
            "no [DATA] line: not a Nanonis bias-spectroscopy file",
        ));
    };
    let mut header = Vec::new();
    for l in &all[..data_at] {
        let t = l.trim_end_matches(['\t', ' ']);
        if t.trim().is_empty() {
            continue;
        }
        let (k, v) = t.split_once('\t').unwrap_or((t, ""));
        header.push((k.trim().to_string(), v.trim().to_string()));
    }
    let names_line = data_at + 2;
    let Some(names) = all.get(data_at + 1) else {
        return Err(SpectrumError::line(
            file,
            names_line,
            "the file ends after [DATA]: the line of column names is missing",
        ));
    };
    let columns = split_fields(names);
    if columns.iter().all(|c| c.is_empty()) {
        return Err(SpectrumError::line(
            file,
            names_line,
            "the line after [DATA] must hold the column names, it is empty",
        ));
    }
    let body = &all[data_at + 2..];
    let last = body.iter().rposition(|l| !l.trim().is_empty());
    let mut rows = Vec::new();
    for (i, l) in body.iter().take(last.map_or(0, |k| k + 1)).enumerate() {
        let line = names_line + 1 + i;
        if l.trim().is_empty() {
            return Err(SpectrumError::line(
                file,
                line,
                "empty line between data rows",
            ));
        }
        let fields = split_fields(l);
        if fields.len() != columns.len() {
            return Err(SpectrumError::line(
                file,
                line,
                format!(
                    "row has {} values, the header line {names_line} names {} columns",
                    fields.len(),
                    columns.len()
                ),
            ));
        }
        rows.push((line, fields));
    }
    Ok(DatTable {
        header,
        columns,
        names_line,
        rows,
    })
}

/// Tab-separated fields, trimmed, without the empty field after a trailing
/// tab.
fn split_fields(line: &str) -> Vec<String> {
    let t = line.strip_suffix('\t').unwrap_or(line);
    t.split('\t').map(|f| f.trim().to_string()).collect()
}

/// Parses a Nanonis bias-spectroscopy file (see the module docs).
pub fn parse_dat(
    file: &Path,
    bytes: &[u8],
    opts: &SpectrumOptions,
) -> Result<SpectrumData, SpectrumError> {
    let t = parse_table(file, bytes)?;
    let at_names = |m: String| SpectrumError::line(file, t.names_line, m);
    let Some(bias) = BIAS_COLUMNS
        .iter()
        .find_map(|b| t.columns.iter().position(|c| c.eq_ignore_ascii_case(b)))
    else {
        return Err(at_names(format!(
            "no bias column (\"Bias calc (V)\" or \"Bias (V)\"); the file's columns are {}",
            list_columns(&t.columns)
        )));
    };
    let wanted = opts.column.as_deref().unwrap_or(NANONIS_DF_COLUMN);
    let df = pick_column(&t.columns, wanted, opts.backward).map_err(|m| {
        let what = if opts.column.is_none() {
            " (the Δf column; is this a Δf spectrum?)"
        } else {
            ""
        };
        at_names(format!("{m}{what}"))
    })?;
    if df == bias {
        return Err(at_names(format!(
            "--column {:?} is the bias column; choose the Δf column",
            quote(wanted)
        )));
    }
    let (bias_name, df_name) = (t.columns[bias].clone(), t.columns[df].clone());
    let mut points = Vec::with_capacity(t.rows.len());
    for (line, fields) in &t.rows {
        let v = number(
            file,
            *line,
            bias + 1,
            &fields[bias],
            &format!("{bias_name:?}"),
        )?;
        let f = number(file, *line, df + 1, &fields[df], &format!("{df_name:?}"))?;
        check_point(
            file,
            *line,
            (bias + 1, df + 1),
            (v, f),
            (&bias_name, &df_name),
        )?;
        points.push((v, f));
    }
    let backward = super::ColumnName::parse(&df_name).is_backward();
    if backward {
        points.reverse();
    }
    Ok(SpectrumData {
        points,
        meta: SpectrumMeta {
            file: file.to_path_buf(),
            format: SpectrumFormat::Nanonis,
            bias_column: bias_name,
            column: df_name,
            backward,
            columns: t.columns,
            header: t.header,
        },
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const DAT: &str = "Experiment\tbias spectroscopy\t\r\nDate\t04.08.2015\t\r\n\r\n[DATA]\r\n\
        Bias calc (V)\tOC M1 Freq. Shift (Hz)\tOC M1 Freq. Shift [bwd] (Hz)\r\n\
        -1.0\t-2.0\t-2.5\r\n0.0\t-1.0\t-1.5\r\n1.0\t-3.0\t-3.5\r\n";

    fn p() -> &'static Path {
        Path::new("s.dat")
    }

    #[test]
    fn reads_forward_and_backward() {
        let d = parse_dat(p(), DAT.as_bytes(), &SpectrumOptions::default()).unwrap();
        assert_eq!(d.points, vec![(-1.0, -2.0), (0.0, -1.0), (1.0, -3.0)]);
        assert_eq!(d.meta.column, "OC M1 Freq. Shift (Hz)");
        assert_eq!(
            d.meta.header[0],
            ("Experiment".into(), "bias spectroscopy".into())
        );
        let o = SpectrumOptions {
            backward: true,
            ..SpectrumOptions::default()
        };
        let b = parse_dat(p(), DAT.as_bytes(), &o).unwrap();
        assert_eq!(b.points, vec![(1.0, -3.5), (0.0, -1.5), (-1.0, -2.5)]);
        assert!(b.meta.backward);
    }

    #[test]
    fn errors_name_line_and_column() {
        let e = |s: &str| parse_dat(p(), s.as_bytes(), &SpectrumOptions::default()).unwrap_err();
        let bad = DAT.replace("0.0\t-1.0", "0.0\tabc");
        assert_eq!(
            e(&bad).to_string(),
            "s.dat:7:2: \"OC M1 Freq. Shift (Hz)\" \"abc\" is not a number"
        );
        let nan = DAT.replace("0.0\t-1.0", "0.0\tNaN");
        assert!(e(&nan)
            .to_string()
            .starts_with("s.dat:7:2: OC M1 Freq. Shift (Hz) is NaN"));
        let short = DAT.replace("0.0\t-1.0\t-1.5", "0.0\t-1.0");
        assert_eq!(
            e(&short).to_string(),
            "s.dat:7: row has 2 values, the header line 5 names 3 columns"
        );
        assert!(e("Experiment\tx\t\r\n")
            .to_string()
            .contains("no [DATA] line"));
        assert!(e("[DATA]\r\n")
            .to_string()
            .contains("column names is missing"));
    }

    proptest! {
        #[test]
        fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
            let _ = parse_dat(p(), &bytes, &SpectrumOptions::default());
        }

        #[test]
        fn mangled_files_never_panic(cut in 0usize..200, junk in "[\\t\\r\\n0-9a-zA-Z.\\[\\]() -]{0,40}") {
            let mut s = DAT[..cut.min(DAT.len())].to_string();
            s.push_str(&junk);
            let _ = parse_dat(p(), s.as_bytes(), &SpectrumOptions::default());
        }
    }
}
