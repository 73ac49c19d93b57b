//! NumPy `.npy` files holding one 2-D float array.
//!
//! Reading accepts format versions 1.0, 2.0 and 3.0, dtypes `<f8`, `>f8`,
//! `<f4`, `>f4` (f32 is widened to f64), C order and Fortran order (which is
//! transposed into the row-major [`Map2`] layout). The shape must be
//! `(rows, columns)` = `(height, width)`; 1-D, 0-D and 3-D arrays are
//! rejected. The physical size is not stored in `.npy`, so readers take it as
//! arguments.
//!
//! Writing produces version 1.0, C order, `<f8` (or `<f4` via
//! [`write_npy_with`]); the header is padded with spaces and ends with `\n`
//! so that the data start at a multiple of 64 bytes, as NumPy itself does.
//!
//! The header dict is parsed here (a ~100-line parser for the Python literal
//! subset NumPy writes) rather than with `npyz`, for two measured reasons
//! (npyz 0.9.1, issue 13):
//!
//! - npyz **panics** on a 100-byte file whose header says `'shape':
//!   (4294967296, 4294967296)`: `NpyHeader` multiplies the shape with
//!   `Iterator::product`, which overflows (`attempt to multiply with
//!   overflow`) under the project's test profile (`overflow-checks = true`)
//!   and wraps silently in release; this parser rejects such a shape with a
//!   one-line error before allocating (see the `errors_are_clear` test);
//! - npyz's header errors are multi-line (its Python-literal parser prints a
//!   pest diagnostic with a caret line), where every error here is one line
//!   that names the file.
//!
//! npyz stays a dev-dependency: `tests/npy_npyz.rs` checks that npyz reads
//! what [`write_npy`] writes and that this reader agrees with npyz on files
//! npyz writes (every version, dtype and order this module supports).

use std::path::{Path, PathBuf};

use thiserror::Error;

use super::map::{Map2, MapError};

/// The 6-byte magic string that starts every `.npy` file.
pub const NPY_MAGIC: &[u8; 6] = b"\x93NUMPY";

/// Alignment of the data start that writers use (NumPy's `ARRAY_ALIGN`).
pub const NPY_ALIGN: usize = 64;

/// Element type of an `.npy` file this module can read or write.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NpyDtype {
    /// `<f8`: little-endian IEEE 754 double.
    F8Le,
    /// `>f8`: big-endian IEEE 754 double.
    F8Be,
    /// `<f4`: little-endian IEEE 754 single.
    F4Le,
    /// `>f4`: big-endian IEEE 754 single.
    F4Be,
}

impl NpyDtype {
    /// The NumPy `descr` string, e.g. `"<f8"`.
    pub fn descr(self) -> &'static str {
        match self {
            Self::F8Le => "<f8",
            Self::F8Be => ">f8",
            Self::F4Le => "<f4",
            Self::F4Be => ">f4",
        }
    }

    /// Parses a `descr` string (`<f8`, `>f8`, `<f4`, `>f4`).
    pub fn from_descr(descr: &str) -> Option<Self> {
        match descr {
            "<f8" => Some(Self::F8Le),
            ">f8" => Some(Self::F8Be),
            "<f4" => Some(Self::F4Le),
            ">f4" => Some(Self::F4Be),
            _ => None,
        }
    }

    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            Self::F8Le | Self::F8Be => 8,
            Self::F4Le | Self::F4Be => 4,
        }
    }

    fn decode(self, b: &[u8]) -> f64 {
        let mut a8 = [0u8; 8];
        let mut a4 = [0u8; 4];
        match self {
            Self::F8Le | Self::F8Be => a8.copy_from_slice(&b[..8]),
            Self::F4Le | Self::F4Be => a4.copy_from_slice(&b[..4]),
        }
        match self {
            Self::F8Le => f64::from_le_bytes(a8),
            Self::F8Be => f64::from_be_bytes(a8),
            Self::F4Le => f64::from(f32::from_le_bytes(a4)),
            Self::F4Be => f64::from(f32::from_be_bytes(a4)),
        }
    }

    fn encode(self, v: f64, out: &mut Vec<u8>) {
        #[allow(clippy::cast_possible_truncation)]
        let f = v as f32;
        match self {
            Self::F8Le => out.extend_from_slice(&v.to_le_bytes()),
            Self::F8Be => out.extend_from_slice(&v.to_be_bytes()),
            Self::F4Le => out.extend_from_slice(&f.to_le_bytes()),
            Self::F4Be => out.extend_from_slice(&f.to_be_bytes()),
        }
    }
}

/// An error reading or writing an `.npy` file. Every variant names the file.
#[derive(Debug, Error)]
pub enum NpyError {
    /// The file could not be opened, read or written.
    #[error("{}: {source}", file.display())]
    Io {
        /// The file.
        file: PathBuf,
        /// The underlying I/O error.
        #[source]
        source: std::io::Error,
    },
    /// The file does not start with `\x93NUMPY`.
    #[error("{}: not a .npy file (bad magic, expected \\x93NUMPY)", file.display())]
    BadMagic {
        /// The file.
        file: PathBuf,
    },
    /// A format version other than 1.0, 2.0 or 3.0.
    #[error("{}: unsupported .npy format version {major}.{minor} (supported: 1.0, 2.0, 3.0)", file.display())]
    UnsupportedVersion {
        /// The file.
        file: PathBuf,
        /// Major version byte.
        major: u8,
        /// Minor version byte.
        minor: u8,
    },
    /// The file ends before the preamble, header or data is complete.
    #[error("{}: truncated {what}: need {expected} bytes, file has {got}", file.display())]
    Truncated {
        /// The file.
        file: PathBuf,
        /// Which part is incomplete (`"preamble"`, `"header"`, `"data"`).
        what: &'static str,
        /// Bytes needed for that part.
        expected: usize,
        /// Bytes available for that part.
        got: usize,
    },
    /// The header dict is malformed or misses a key.
    #[error("{}: bad .npy header: {reason}", file.display())]
    BadHeader {
        /// The file.
        file: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A dtype other than `<f8`, `>f8`, `<f4`, `>f4`.
    #[error("{}: unsupported dtype {descr} (supported: '<f8', '>f8', '<f4', '>f4')", file.display())]
    UnsupportedDtype {
        /// The file.
        file: PathBuf,
        /// The `descr` value as written in the header.
        descr: String,
    },
    /// The array is not 2-D, or has a zero-sized or huge dimension.
    #[error("{}: expected a 2-D array (rows, columns), got shape {}", file.display(), fmt_shape(shape))]
    BadShape {
        /// The file.
        file: PathBuf,
        /// The shape from the header.
        shape: Vec<u64>,
    },
    /// Bytes left over after the array data.
    #[error("{}: {extra} unexpected bytes after the array data", file.display())]
    TrailingData {
        /// The file.
        file: PathBuf,
        /// Number of extra bytes.
        extra: usize,
    },
    /// The array is fine but does not make a valid [`Map2`].
    #[error("{}: {source}", file.display())]
    Map {
        /// The file.
        file: PathBuf,
        /// The map error.
        #[source]
        source: MapError,
    },
}

fn fmt_shape(shape: &[u64]) -> String {
    match shape {
        [one] => format!("({one},)"),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(u64::to_string)
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

/// A Python literal value, as far as `.npy` headers need.
#[derive(Debug, Clone, PartialEq)]
enum PyValue {
    Str(String),
    Int(u64),
    Bool(bool),
    Tuple(Vec<PyValue>),
    List(Vec<PyValue>),
    None,
}

/// Recursive-descent parser for the Python dict literal in the header.
struct Parser<'a> {
    s: &'a [u8],
    i: usize,
    depth: usize,
}

const MAX_DEPTH: usize = 16;

impl<'a> Parser<'a> {
    fn new(s: &'a str) -> Self {
        Self {
            s: s.as_bytes(),
            i: 0,
            depth: 0,
        }
    }

    fn skip_ws(&mut self) {
        while self.i < self.s.len() && self.s[self.i].is_ascii_whitespace() {
            self.i += 1;
        }
    }

    fn peek(&mut self) -> Option<u8> {
        self.skip_ws();
        self.s.get(self.i).copied()
    }

    fn expect(&mut self, c: u8) -> Result<(), String> {
        match self.peek() {
            Some(got) if got == c => {
                self.i += 1;
                Ok(())
            }
            Some(got) => Err(format!(
                "expected '{}' at byte {}, found '{}'",
                c as char,
                self.i,
                got.escape_ascii()
            )),
            None => Err(format!("expected '{}', found end of header", c as char)),
        }
    }

    fn string(&mut self) -> Result<String, String> {
        let Some(q) = self.peek() else {
            return Err("expected a string, found end of header".into());
        };
        if q != b'\'' && q != b'"' {
            return Err(format!("expected a string at byte {}", self.i));
        }
        self.i += 1;
        let start = self.i;
        while self.i < self.s.len() && self.s[self.i] != q {
            if self.s[self.i] == b'\\' {
                return Err("escape sequences in header strings are not supported".into());
            }
            self.i += 1;
        }
        if self.i >= self.s.len() {
            return Err("unterminated string".into());
        }
        let out = String::from_utf8_lossy(&self.s[start..self.i]).into_owned();
        self.i += 1;
        Ok(out)
    }

    fn sequence(&mut self, close: u8) -> Result<(Vec<PyValue>, bool), String> {
        // Returns the items and whether a trailing comma was present.
        let mut items = Vec::new();
        let mut trailing_comma = false;
        loop {
            if self.peek() == Some(close) {
                self.i += 1;
                return Ok((items, trailing_comma));
            }
            items.push(self.value()?);
            trailing_comma = false;
            match self.peek() {
                Some(b',') => {
                    self.i += 1;
                    trailing_comma = true;
                }
                Some(c) if c == close => {}
                _ => {
                    return Err(format!(
                        "expected ',' or '{}' at byte {}",
                        close as char, self.i
                    ))
                }
            }
        }
    }

    fn value(&mut self) -> Result<PyValue, String> {
        self.depth += 1;
        if self.depth > MAX_DEPTH {
            return Err("header nested too deeply".into());
        }
        let v = self.value_inner();
        self.depth -= 1;
        v
    }

    fn value_inner(&mut self) -> Result<PyValue, String> {
        match self.peek() {
            None => Err("unexpected end of header".into()),
            Some(b'\'' | b'"') => self.string().map(PyValue::Str),
            Some(b'(') => {
                self.i += 1;
                let (items, trailing) = self.sequence(b')')?;
                if items.len() == 1 && !trailing {
                    // `(x)` is just a parenthesised value in Python.
                    Ok(items.into_iter().next().unwrap_or(PyValue::None))
                } else {
                    Ok(PyValue::Tuple(items))
                }
            }
            Some(b'[') => {
                self.i += 1;
                self.sequence(b']').map(|(items, _)| PyValue::List(items))
            }
            Some(b'{') => Err("nested dicts are not supported".into()),
            Some(c) if c.is_ascii_digit() => {
                let start = self.i;
                while self.i < self.s.len()
                    && (self.s[self.i].is_ascii_digit() || self.s[self.i] == b'_')
                {
                    self.i += 1;
                }
                // A trailing 'L' (Python 2 long) is tolerated.
                let digits: String = String::from_utf8_lossy(&self.s[start..self.i])
                    .chars()
                    .filter(|&c| c != '_')
                    .collect();
                if self.s.get(self.i) == Some(&b'L') {
                    self.i += 1;
                }
                digits
                    .parse::<u64>()
                    .map(PyValue::Int)
                    .map_err(|_| format!("integer {digits} is out of range"))
            }
            Some(_) => {
                let start = self.i;
                while self.i < self.s.len()
                    && (self.s[self.i].is_ascii_alphanumeric() || self.s[self.i] == b'_')
                {
                    self.i += 1;
                }
                match &self.s[start..self.i] {
                    b"True" => Ok(PyValue::Bool(true)),
                    b"False" => Ok(PyValue::Bool(false)),
                    b"None" => Ok(PyValue::None),
                    b"" => Err(format!(
                        "unexpected character '{}' at byte {}",
                        self.s.get(start).copied().unwrap_or(b' ').escape_ascii(),
                        start
                    )),
                    word => Err(format!(
                        "unexpected word '{}' at byte {}",
                        String::from_utf8_lossy(word),
                        start
                    )),
                }
            }
        }
    }

    fn dict(&mut self) -> Result<Vec<(String, PyValue)>, String> {
        self.expect(b'{')?;
        let mut entries = Vec::new();
        loop {
            if self.peek() == Some(b'}') {
                self.i += 1;
                break;
            }
            let key = self.string()?;
            self.expect(b':')?;
            let value = self.value()?;
            if entries.iter().any(|(k, _)| *k == key) {
                return Err(format!("duplicate key '{key}'"));
            }
            entries.push((key, value));
            match self.peek() {
                Some(b',') => self.i += 1,
                Some(b'}') => {}
                _ => return Err(format!("expected ',' or '}}' at byte {}", self.i)),
            }
        }
        if self.peek().is_some() {
            return Err(format!("unexpected text after the dict at byte {}", self.i));
        }
        Ok(entries)
    }
}

/// The decoded header of an `.npy` file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NpyHeader {
    /// Format version `(major, minor)`.
    pub version: (u8, u8),
    /// Element type.
    pub dtype: NpyDtype,
    /// Whether the data are in Fortran (column-major) order.
    pub fortran_order: bool,
    /// Number of rows (first axis) — the map height.
    pub rows: usize,
    /// Number of columns (second axis) — the map width.
    pub cols: usize,
    /// Offset of the first data byte in the file.
    pub data_offset: usize,
}

fn le_u16(b: &[u8]) -> usize {
    usize::from(u16::from_le_bytes([b[0], b[1]]))
}

fn le_u32(b: &[u8]) -> usize {
    // usize is at least 32 bits on every supported host.
    u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize
}

/// Parses the preamble and header of `.npy` bytes (without reading data).
/// `file` is only used to name the input in errors.
pub fn parse_npy_header(file: &Path, bytes: &[u8]) -> Result<NpyHeader, NpyError> {
    let f = || file.to_path_buf();
    if bytes.len() < 8 {
        return Err(
            if bytes.starts_with(&NPY_MAGIC[..bytes.len().min(6)]) && !bytes.is_empty() {
                NpyError::Truncated {
                    file: f(),
                    what: "preamble",
                    expected: 10,
                    got: bytes.len(),
                }
            } else {
                NpyError::BadMagic { file: f() }
            },
        );
    }
    if &bytes[..6] != NPY_MAGIC {
        return Err(NpyError::BadMagic { file: f() });
    }
    let (major, minor) = (bytes[6], bytes[7]);
    let len_bytes = match (major, minor) {
        (1, 0) => 2,
        (2 | 3, 0) => 4,
        _ => {
            return Err(NpyError::UnsupportedVersion {
                file: f(),
                major,
                minor,
            })
        }
    };
    let pre = 8 + len_bytes;
    if bytes.len() < pre {
        return Err(NpyError::Truncated {
            file: f(),
            what: "preamble",
            expected: pre,
            got: bytes.len(),
        });
    }
    let header_len = if len_bytes == 2 {
        le_u16(&bytes[8..10])
    } else {
        le_u32(&bytes[8..12])
    };
    let data_offset = pre
        .checked_add(header_len)
        .ok_or_else(|| NpyError::BadHeader {
            file: f(),
            reason: "header length overflows".into(),
        })?;
    let Some(raw) = bytes.get(pre..data_offset) else {
        return Err(NpyError::Truncated {
            file: f(),
            what: "header",
            expected: header_len,
            got: bytes.len() - pre,
        });
    };
    let bad = |reason: String| NpyError::BadHeader { file: f(), reason };
    // v1/v2 headers are latin-1, v3 headers UTF-8; the keys and values we
    // accept are ASCII, so decode both the same way (lossily for errors).
    let text = if major == 3 {
        std::str::from_utf8(raw)
            .map_err(|_| bad("header is not valid UTF-8".into()))?
            .to_owned()
    } else {
        raw.iter().map(|&b| char::from(b)).collect()
    };
    let entries = Parser::new(&text).dict().map_err(bad)?;
    let get = |key: &str| {
        entries
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v)
            .ok_or_else(|| bad(format!("missing key '{key}'")))
    };
    let dtype = match get("descr")? {
        PyValue::Str(s) => NpyDtype::from_descr(s).ok_or_else(|| NpyError::UnsupportedDtype {
            file: f(),
            descr: format!("'{s}'"),
        })?,
        other => {
            return Err(NpyError::UnsupportedDtype {
                file: f(),
                descr: format!("{other:?} (structured dtypes are not supported)"),
            })
        }
    };
    let fortran_order = match get("fortran_order")? {
        PyValue::Bool(b) => *b,
        other => {
            return Err(bad(format!(
                "'fortran_order' must be True or False, got {other:?}"
            )))
        }
    };
    let shape: Vec<u64> = match get("shape")? {
        PyValue::Tuple(items) => items
            .iter()
            .map(|v| match v {
                PyValue::Int(n) => Ok(*n),
                other => Err(bad(format!(
                    "shape entries must be integers, got {other:?}"
                ))),
            })
            .collect::<Result<_, _>>()?,
        PyValue::Int(n) => vec![*n],
        other => return Err(bad(format!("'shape' must be a tuple, got {other:?}"))),
    };
    if let Some((k, _)) = entries
        .iter()
        .find(|(k, _)| !matches!(k.as_str(), "descr" | "fortran_order" | "shape"))
    {
        return Err(bad(format!("unexpected key '{k}'")));
    }
    let bad_shape = || NpyError::BadShape {
        file: f(),
        shape: shape.clone(),
    };
    let [rows, cols] = shape[..] else {
        return Err(bad_shape());
    };
    let rows = usize::try_from(rows).map_err(|_| bad_shape())?;
    let cols = usize::try_from(cols).map_err(|_| bad_shape())?;
    if rows == 0 || cols == 0 {
        return Err(bad_shape());
    }
    Ok(NpyHeader {
        version: (major, minor),
        dtype,
        fortran_order,
        rows,
        cols,
        data_offset,
    })
}

/// Parses `.npy` bytes into a [`Map2`] of the given physical size (metres).
/// `file` is only used to name the input in errors.
pub fn parse_npy(
    file: &Path,
    bytes: &[u8],
    x_real_m: f64,
    y_real_m: f64,
) -> Result<Map2, NpyError> {
    let f = || file.to_path_buf();
    let h = parse_npy_header(file, bytes)?;
    let size = h.dtype.size();
    let body = &bytes[h.data_offset..];
    let expected = h
        .rows
        .checked_mul(h.cols)
        .and_then(|n| n.checked_mul(size))
        .ok_or_else(|| NpyError::BadShape {
            file: f(),
            shape: vec![h.rows as u64, h.cols as u64],
        })?;
    if body.len() < expected {
        return Err(NpyError::Truncated {
            file: f(),
            what: "data",
            expected,
            got: body.len(),
        });
    }
    if body.len() > expected {
        return Err(NpyError::TrailingData {
            file: f(),
            extra: body.len() - expected,
        });
    }
    let values: Vec<f64> = body.chunks_exact(size).map(|c| h.dtype.decode(c)).collect();
    let map_err = |source| NpyError::Map { file: f(), source };
    if h.fortran_order {
        // Column-major (rows, cols) is row-major (cols, rows): build that
        // and transpose back.
        let t = Map2::new(h.rows, h.cols, values, y_real_m, x_real_m).map_err(map_err)?;
        Ok(t.transposed())
    } else {
        Map2::new(h.cols, h.rows, values, x_real_m, y_real_m).map_err(map_err)
    }
}

/// Reads a 2-D `.npy` array from `path` as a [`Map2`] with the given
/// physical size (metres). Rows of the array are scan lines.
pub fn read_npy(path: impl AsRef<Path>, x_real_m: f64, y_real_m: f64) -> Result<Map2, NpyError> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|source| NpyError::Io {
        file: path.to_path_buf(),
        source,
    })?;
    parse_npy(path, &bytes, x_real_m, y_real_m)
}

/// Encodes `map` as `.npy` v1.0 bytes, C order, with the given dtype
/// (`F4*` rounds to f32).
pub fn encode_npy(map: &Map2, dtype: NpyDtype) -> Vec<u8> {
    let dict = format!(
        "{{'descr': '{}', 'fortran_order': False, 'shape': ({}, {}), }}",
        dtype.descr(),
        map.height(),
        map.width()
    );
    // magic(6) + version(2) + header_len(2) + dict + padding + '\n'
    let unpadded = NPY_MAGIC.len() + 2 + 2 + dict.len() + 1;
    let total = unpadded.div_ceil(NPY_ALIGN) * NPY_ALIGN;
    let header_len = total - 10;
    let mut out = Vec::with_capacity(total + map.data().len() * dtype.size());
    out.extend_from_slice(NPY_MAGIC);
    out.extend_from_slice(&[1, 0]);
    // The dict is a few dozen bytes for any 2-D shape, far below u16::MAX.
    out.extend_from_slice(&u16::try_from(header_len).unwrap_or(u16::MAX).to_le_bytes());
    out.extend_from_slice(dict.as_bytes());
    out.resize(total - 1, b' ');
    out.push(b'\n');
    for &v in map.data() {
        dtype.encode(v, &mut out);
    }
    out
}

/// Writes `map` to `path` as `.npy` v1.0, C order, `<f8`.
pub fn write_npy(path: impl AsRef<Path>, map: &Map2) -> Result<(), NpyError> {
    write_npy_with(path, map, NpyDtype::F8Le)
}

/// Writes `map` to `path` as `.npy` v1.0, C order, with the given dtype.
pub fn write_npy_with(path: impl AsRef<Path>, map: &Map2, dtype: NpyDtype) -> Result<(), NpyError> {
    let path = path.as_ref();
    std::fs::write(path, encode_npy(map, dtype)).map_err(|source| NpyError::Io {
        file: path.to_path_buf(),
        source,
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const L: f64 = 600e-10;

    fn p() -> &'static Path {
        Path::new("m.npy")
    }

    /// Builds a file by hand from a header dict and raw data.
    fn build(version: (u8, u8), dict: &str, data: &[u8]) -> Vec<u8> {
        let mut out = NPY_MAGIC.to_vec();
        out.extend_from_slice(&[version.0, version.1]);
        let mut header = dict.as_bytes().to_vec();
        header.push(b'\n');
        if version.0 == 1 {
            out.extend_from_slice(&(header.len() as u16).to_le_bytes());
        } else {
            out.extend_from_slice(&(header.len() as u32).to_le_bytes());
        }
        out.extend_from_slice(&header);
        out.extend_from_slice(data);
        out
    }

    fn sample() -> Map2 {
        Map2::from_fn(3, 2, L, L / 2.0, |x, y| x as f64 + 10.0 * y as f64 - 0.5).unwrap()
    }

    #[test]
    fn byte_exact_layout() {
        let m = Map2::new(3, 2, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0], L, L).unwrap();
        let b = encode_npy(&m, NpyDtype::F8Le);
        assert_eq!(&b[..6], b"\x93NUMPY");
        assert_eq!(&b[6..8], &[1, 0]);
        let hl = u16::from_le_bytes([b[8], b[9]]) as usize;
        assert_eq!((10 + hl) % 64, 0);
        assert_eq!(hl, 118);
        let header = std::str::from_utf8(&b[10..10 + hl]).unwrap();
        let dict = "{'descr': '<f8', 'fortran_order': False, 'shape': (2, 3), }";
        assert!(header.starts_with(dict));
        assert!(header.ends_with('\n'));
        assert!(header[dict.len()..hl - 1].bytes().all(|c| c == b' '));
        assert_eq!(b.len(), 128 + 6 * 8);
        assert_eq!(&b[128..136], &1.0f64.to_le_bytes());
        assert_eq!(&b[b.len() - 8..], &6.0f64.to_le_bytes());
    }

    #[test]
    fn round_trip_all_write_dtypes() {
        let m = sample();
        for dt in [
            NpyDtype::F8Le,
            NpyDtype::F8Be,
            NpyDtype::F4Le,
            NpyDtype::F4Be,
        ] {
            let b = encode_npy(&m, dt);
            let h = parse_npy_header(p(), &b).unwrap();
            assert_eq!(h.data_offset % 64, 0);
            assert_eq!(h.dtype, dt);
            let back = parse_npy(p(), &b, L, L / 2.0).unwrap();
            assert_eq!(back, m, "{dt:?}");
        }
    }

    #[test]
    fn reads_v2_v3_big_endian_f4() {
        let data: Vec<u8> = [1.5f32, -2.0, 3.25, 4.0]
            .iter()
            .flat_map(|v| v.to_be_bytes())
            .collect();
        for v in [(2, 0), (3, 0)] {
            let b = build(
                v,
                "{\"descr\":\">f4\",\"shape\":(2,2),\"fortran_order\":False}",
                &data,
            );
            let m = parse_npy(p(), &b, L, L).unwrap();
            assert_eq!(m.data(), &[1.5, -2.0, 3.25, 4.0]);
        }
    }

    #[test]
    fn fortran_order_is_transposed() {
        // Array [[1,2,3],[4,5,6]] in column-major order: 1,4,2,5,3,6.
        let data: Vec<u8> = [1.0f64, 4.0, 2.0, 5.0, 3.0, 6.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let b = build(
            (1, 0),
            "{'descr': '<f8', 'fortran_order': True, 'shape': (2, 3), }",
            &data,
        );
        let m = parse_npy(p(), &b, 2.0, 1.0).unwrap();
        assert_eq!(m.shape(), (3, 2));
        assert_eq!(m.data(), &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        assert_eq!((m.x_real_m(), m.y_real_m()), (2.0, 1.0));
    }

    fn err(bytes: &[u8]) -> String {
        parse_npy(p(), bytes, L, L).unwrap_err().to_string()
    }

    #[test]
    fn errors_are_clear() {
        let d8 = [0u8; 8 * 4];
        assert_eq!(
            err(b"PK\x03\x04abcdefgh"),
            "m.npy: not a .npy file (bad magic, expected \\x93NUMPY)"
        );
        assert_eq!(
            err(b""),
            "m.npy: not a .npy file (bad magic, expected \\x93NUMPY)"
        );
        assert_eq!(
            err(b"\x93NUM"),
            "m.npy: truncated preamble: need 10 bytes, file has 4"
        );
        assert_eq!(
            err(b"\x93NUMPY\x04\x00\x10\x00"),
            "m.npy: unsupported .npy format version 4.0 (supported: 1.0, 2.0, 3.0)"
        );
        assert_eq!(
            err(b"\x93NUMPY\x01\x00\x40\x00{'descr'"),
            "m.npy: truncated header: need 64 bytes, file has 8"
        );
        let dict = |descr: &str, shape: &str| {
            format!("{{'descr': {descr}, 'fortran_order': False, 'shape': {shape}, }}")
        };
        assert_eq!(
            err(&build((1, 0), &dict("'<i8'", "(2, 2)"), &d8)),
            "m.npy: unsupported dtype '<i8' (supported: '<f8', '>f8', '<f4', '>f4')"
        );
        assert!(err(&build((1, 0), &dict("[('a', '<f8')]", "(2, 2)"), &d8))
            .contains("structured dtypes are not supported"));
        assert_eq!(
            err(&build((1, 0), &dict("'<f8'", "(4,)"), &d8)),
            "m.npy: expected a 2-D array (rows, columns), got shape (4,)"
        );
        assert_eq!(
            err(&build((1, 0), &dict("'<f8'", "(1, 2, 2)"), &d8)),
            "m.npy: expected a 2-D array (rows, columns), got shape (1, 2, 2)"
        );
        assert_eq!(
            err(&build((1, 0), &dict("'<f8'", "()"), &d8)),
            "m.npy: expected a 2-D array (rows, columns), got shape ()"
        );
        assert_eq!(
            err(&build((1, 0), &dict("'<f8'", "(0, 2)"), &[])),
            "m.npy: expected a 2-D array (rows, columns), got shape (0, 2)"
        );
        assert_eq!(
            err(&build((1, 0), &dict("'<f8'", "(2, 3)"), &d8)),
            "m.npy: truncated data: need 48 bytes, file has 32"
        );
        assert_eq!(
            err(&build((1, 0), &dict("'<f8'", "(1, 3)"), &d8)),
            "m.npy: 8 unexpected bytes after the array data"
        );
        assert_eq!(
            err(&build((1, 0), "{'descr': '<f8', 'shape': (2, 2)}", &d8)),
            "m.npy: bad .npy header: missing key 'fortran_order'"
        );
        assert!(err(&build((1, 0), "{'descr': '<f8', 'shape': (2, 2)", &d8))
            .starts_with("m.npy: bad .npy header: "));
        // Huge shapes do not allocate: they are caught by the length check.
        assert_eq!(
            err(&build(
                (1, 0),
                &dict("'<f8'", "(4294967296, 4294967296)"),
                &d8
            )),
            "m.npy: expected a 2-D array (rows, columns), got shape (4294967296, 4294967296)"
        );
        assert!(err(&build(
            (1, 0),
            &dict("'<f8'", "(99999999999999999999999, 2)"),
            &d8
        ))
        .contains("out of range"));
    }

    #[test]
    fn io_error_names_file() {
        let e = read_npy("/nonexistent/x.npy", L, L).unwrap_err();
        assert!(e.to_string().starts_with("/nonexistent/x.npy: "), "{e}");
    }

    proptest! {
        #[test]
        fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..300)) {
            let _ = parse_npy(p(), &bytes, L, L);
        }

        #[test]
        fn arbitrary_headers_never_panic(dict in "[{}()\\[\\]',: a-z0-9<>TrueFalse_\"]{0,80}",
                                         data in proptest::collection::vec(any::<u8>(), 0..64)) {
            let _ = parse_npy(p(), &build((1, 0), &dict, &data), L, L);
        }

        #[test]
        fn round_trip_f8(w in 1usize..8, h in 1usize..8, vals in proptest::collection::vec(any::<f64>(), 64)) {
            let m = Map2::new(w, h, vals[..w * h].to_vec(), L, L).unwrap();
            let back = parse_npy(p(), &encode_npy(&m, NpyDtype::F8Le), L, L).unwrap();
            // Compare bit patterns so that NaN payloads round-trip too.
            let a: Vec<u64> = m.data().iter().map(|v| v.to_bits()).collect();
            let b: Vec<u64> = back.data().iter().map(|v| v.to_bits()).collect();
            prop_assert_eq!(a, b);
            prop_assert_eq!(back.shape(), (w, h));
        }
    }
}
