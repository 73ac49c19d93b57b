//! Gwyddion Simple Field (`.gsf`) files.
//!
//! Layout: the line `Gwyddion Simple Field 1.0\n`, then `Key = value\n`
//! lines (UTF-8), then 1 to 4 NUL bytes so that the binary data start at an
//! offset that is a multiple of 4 (there is always at least one NUL), then
//! `XRes × YRes` little-endian `f32` values, row by row. Row 0 is the first
//! scan line (Gwyddion shows it at the top).
//!
//! The writer emits `XRes`, `YRes`, `XReal`, `YReal` (metres),
//! `XYUnits = m`, `ZUnits` (default `V`) and optionally `Title`. The reader
//! requires `XRes`/`YRes`, defaults `XReal`/`YReal` to 1 m as the format
//! specifies, accepts unknown keys (kept in [`GsfFile::fields`]) and only
//! `XYUnits = m` (or none).

use std::path::{Path, PathBuf};

use thiserror::Error;

use super::map::{Map2, MapError};

/// The first line of every GSF file (without its `\n`).
pub const GSF_MAGIC: &str = "Gwyddion Simple Field 1.0";

/// Metadata written to / read from a GSF header besides the shape and size.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GsfMeta {
    /// Optional `Title`. Newlines, CR and NUL are replaced by spaces on
    /// write, and surrounding whitespace is trimmed (as the reader would).
    pub title: Option<String>,
    /// `ZUnits`, the unit of the values (default `"V"`).
    pub z_units: String,
}

impl Default for GsfMeta {
    fn default() -> Self {
        Self {
            title: None,
            z_units: "V".to_owned(),
        }
    }
}

impl GsfMeta {
    /// Metadata with a title and `ZUnits = V`.
    pub fn titled(title: impl Into<String>) -> Self {
        Self {
            title: Some(title.into()),
            ..Self::default()
        }
    }
}

/// A GSF file as read back.
#[derive(Debug, Clone, PartialEq)]
pub struct GsfFile {
    /// The data, with `XReal`/`YReal` as physical size.
    pub map: Map2,
    /// `Title` and `ZUnits` (`ZUnits` is empty if absent).
    pub meta: GsfMeta,
    /// Every `Key = value` header line, in file order.
    pub fields: Vec<(String, String)>,
}

/// An error reading or writing a GSF file. Every variant names the file.
#[derive(Debug, Error)]
pub enum GsfError {
    /// The file could not be opened, read or written.
    #[error("{}: {source}", file.display())]
    Io {
        /// The file.
        file: PathBuf,
        /// The underlying I/O error.
        #[source]
        source: std::io::Error,
    },
    /// The first line is not `Gwyddion Simple Field 1.0`.
    #[error("{}: not a Gwyddion Simple Field file (first line must be \"{GSF_MAGIC}\")", file.display())]
    BadMagic {
        /// The file.
        file: PathBuf,
    },
    /// No NUL byte ends the header.
    #[error("{}: header is not terminated by NUL padding", file.display())]
    UnterminatedHeader {
        /// The file.
        file: PathBuf,
    },
    /// A header line that is not `Key = value` or not UTF-8.
    #[error("{}:{line}: bad header line {text:?} (expected \"Key = value\")", file.display())]
    BadLine {
        /// The file.
        file: PathBuf,
        /// 1-based line number.
        line: usize,
        /// The line (lossily decoded).
        text: String,
    },
    /// A mandatory key is missing.
    #[error("{}: missing header key {key}", file.display())]
    MissingKey {
        /// The file.
        file: PathBuf,
        /// The key.
        key: &'static str,
    },
    /// A key has a value of the wrong kind.
    #[error("{}: bad value for {key}: {value:?} ({expected})", file.display())]
    BadValue {
        /// The file.
        file: PathBuf,
        /// The key.
        key: String,
        /// The value as written.
        value: String,
        /// What was expected.
        expected: &'static str,
    },
    /// `XYUnits` is something other than `m`.
    #[error("{}: XYUnits {units:?} is not supported (expected \"m\")", file.display())]
    UnsupportedUnits {
        /// The file.
        file: PathBuf,
        /// The units found.
        units: String,
    },
    /// The padding is not 1–4 NULs ending at a multiple of 4.
    #[error("{}: bad NUL padding after the header at byte {offset}", file.display())]
    BadPadding {
        /// The file.
        file: PathBuf,
        /// Offset of the first unexpected byte.
        offset: usize,
    },
    /// The data are shorter than `XRes × YRes × 4` bytes.
    #[error("{}: truncated data: need {expected} bytes, file has {got}", file.display())]
    Truncated {
        /// The file.
        file: PathBuf,
        /// Bytes needed.
        expected: usize,
        /// Bytes present.
        got: usize,
    },
    /// Bytes left over after the data.
    #[error("{}: {extra} unexpected bytes after the data", file.display())]
    TrailingData {
        /// The file.
        file: PathBuf,
        /// Number of extra bytes.
        extra: usize,
    },
    /// The header values do not make a valid [`Map2`].
    #[error("{}: {source}", file.display())]
    Map {
        /// The file.
        file: PathBuf,
        /// The map error.
        #[source]
        source: MapError,
    },
}

fn clean_value(s: &str) -> String {
    s.chars()
        .map(|c| {
            if matches!(c, '\n' | '\r' | '\0') {
                ' '
            } else {
                c
            }
        })
        .collect::<String>()
        .trim()
        .to_owned()
}

/// Number of NUL bytes that follow a header of `header_len` bytes:
/// 1 to 4, so that `header_len + padding` is a multiple of 4.
pub fn gsf_padding(header_len: usize) -> usize {
    4 - header_len % 4
}

/// Encodes `map` as GSF bytes (values rounded to `f32`).
pub fn encode_gsf(map: &Map2, meta: &GsfMeta) -> Vec<u8> {
    let mut header = format!(
        "{GSF_MAGIC}\nXRes = {}\nYRes = {}\nXReal = {:e}\nYReal = {:e}\nXYUnits = m\nZUnits = {}\n",
        map.width(),
        map.height(),
        map.x_real_m(),
        map.y_real_m(),
        clean_value(&meta.z_units),
    );
    if let Some(title) = &meta.title {
        let t = clean_value(title);
        if !t.is_empty() {
            header.push_str("Title = ");
            header.push_str(&t);
            header.push('\n');
        }
    }
    let mut out = header.into_bytes();
    let pad = gsf_padding(out.len());
    out.resize(out.len() + pad, 0);
    out.reserve(map.data().len() * 4);
    for &v in map.data() {
        #[allow(clippy::cast_possible_truncation)]
        let f = v as f32;
        out.extend_from_slice(&f.to_le_bytes());
    }
    out
}

/// Writes `map` to `path` as GSF (see [`encode_gsf`]).
pub fn write_gsf(path: impl AsRef<Path>, map: &Map2, meta: &GsfMeta) -> Result<(), GsfError> {
    let path = path.as_ref();
    std::fs::write(path, encode_gsf(map, meta)).map_err(|source| GsfError::Io {
        file: path.to_path_buf(),
        source,
    })
}

/// Parses GSF bytes. `file` is only used to name the input in errors.
pub fn parse_gsf(file: &Path, bytes: &[u8]) -> Result<GsfFile, GsfError> {
    let f = || file.to_path_buf();
    let magic_line = bytes
        .split(|&b| b == b'\n')
        .next()
        .map(|l| l.strip_suffix(b"\r").unwrap_or(l));
    if magic_line != Some(GSF_MAGIC.as_bytes()) || !bytes.contains(&b'\n') {
        return Err(GsfError::BadMagic { file: f() });
    }
    let header_len = bytes
        .iter()
        .position(|&b| b == 0)
        .ok_or_else(|| GsfError::UnterminatedHeader { file: f() })?;
    let data_offset = header_len + gsf_padding(header_len);
    match bytes.get(header_len..data_offset) {
        Some(pad) => {
            if let Some(i) = pad.iter().position(|&b| b != 0) {
                return Err(GsfError::BadPadding {
                    file: f(),
                    offset: header_len + i,
                });
            }
        }
        None => {
            return Err(GsfError::BadPadding {
                file: f(),
                offset: bytes.len(),
            })
        }
    }
    let mut fields = Vec::new();
    for (i, raw) in bytes[..header_len]
        .split(|&b| b == b'\n')
        .enumerate()
        .skip(1)
    {
        let raw = raw.strip_suffix(b"\r").unwrap_or(raw);
        if raw.iter().all(u8::is_ascii_whitespace) {
            continue;
        }
        let bad_line = || GsfError::BadLine {
            file: f(),
            line: i + 1,
            text: String::from_utf8_lossy(raw).into_owned(),
        };
        let text = std::str::from_utf8(raw).map_err(|_| bad_line())?;
        let (k, v) = text.split_once('=').ok_or_else(bad_line)?;
        let k = k.trim();
        if k.is_empty() {
            return Err(bad_line());
        }
        fields.push((k.to_owned(), v.trim().to_owned()));
    }
    let get = |key: &str| {
        fields
            .iter()
            .rev()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v.as_str())
    };
    let res = |key: &'static str| -> Result<usize, GsfError> {
        let v = get(key).ok_or(GsfError::MissingKey { file: f(), key })?;
        v.parse::<usize>()
            .ok()
            .filter(|&n| n > 0)
            .ok_or_else(|| GsfError::BadValue {
                file: f(),
                key: key.to_owned(),
                value: v.to_owned(),
                expected: "a positive integer",
            })
    };
    let real = |key: &'static str| -> Result<f64, GsfError> {
        match get(key) {
            None => Ok(1.0),
            Some(v) => v
                .parse::<f64>()
                .ok()
                .filter(|r| r.is_finite() && *r > 0.0)
                .ok_or_else(|| GsfError::BadValue {
                    file: f(),
                    key: key.to_owned(),
                    value: v.to_owned(),
                    expected: "a finite number > 0",
                }),
        }
    };
    let (xres, yres) = (res("XRes")?, res("YRes")?);
    let (xreal, yreal) = (real("XReal")?, real("YReal")?);
    if let Some(u) = get("XYUnits") {
        if u != "m" {
            return Err(GsfError::UnsupportedUnits {
                file: f(),
                units: u.to_owned(),
            });
        }
    }
    let expected = xres
        .checked_mul(yres)
        .and_then(|n| n.checked_mul(4))
        .ok_or_else(|| GsfError::BadValue {
            file: f(),
            key: "XRes".into(),
            value: format!("{xres} (with YRes = {yres})"),
            expected: "a size that fits in memory",
        })?;
    let body = &bytes[data_offset..];
    if body.len() < expected {
        return Err(GsfError::Truncated {
            file: f(),
            expected,
            got: body.len(),
        });
    }
    if body.len() > expected {
        return Err(GsfError::TrailingData {
            file: f(),
            extra: body.len() - expected,
        });
    }
    let data = body
        .chunks_exact(4)
        .map(|c| f64::from(f32::from_le_bytes([c[0], c[1], c[2], c[3]])))
        .collect();
    let map = Map2::new(xres, yres, data, xreal, yreal)
        .map_err(|source| GsfError::Map { file: f(), source })?;
    let meta = GsfMeta {
        title: get("Title").map(str::to_owned),
        z_units: get("ZUnits").unwrap_or("").to_owned(),
    };
    Ok(GsfFile { map, meta, fields })
}

/// Reads a GSF file.
pub fn read_gsf(path: impl AsRef<Path>) -> Result<GsfFile, GsfError> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|source| GsfError::Io {
        file: path.to_path_buf(),
        source,
    })?;
    parse_gsf(path, &bytes)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const L: f64 = 600e-10;

    fn p() -> &'static Path {
        Path::new("m.gsf")
    }

    #[test]
    fn round_trip_with_meta() {
        let m = Map2::from_fn(5, 3, L, L / 3.0, |x, y| x as f64 * 0.25 - y as f64).unwrap();
        let b = encode_gsf(&m, &GsfMeta::titled("Vb map"));
        let g = parse_gsf(p(), &b).unwrap();
        assert_eq!(g.map, m);
        assert_eq!(g.meta.title.as_deref(), Some("Vb map"));
        assert_eq!(g.meta.z_units, "V");
        assert!(g.fields.contains(&("XYUnits".into(), "m".into())));
        assert!(g.fields.contains(&("XReal".into(), "6e-8".into())));
    }

    #[test]
    fn title_is_sanitised() {
        let m = Map2::filled(1, 1, 0.0, L, L).unwrap();
        let b = encode_gsf(&m, &GsfMeta::titled(" a\nb\0c = d "));
        let g = parse_gsf(p(), &b).unwrap();
        assert_eq!(g.meta.title.as_deref(), Some("a b c = d"));
    }

    #[test]
    fn errors() {
        let m = Map2::filled(2, 2, 1.0, L, L).unwrap();
        let good = encode_gsf(&m, &GsfMeta::default());
        let e = |b: &[u8]| parse_gsf(p(), b).unwrap_err().to_string();
        assert!(e(b"Gwyddion Simple Field 2.0\n\0").contains("not a Gwyddion"));
        assert!(e(b"").contains("not a Gwyddion"));
        assert!(e(b"Gwyddion Simple Field 1.0\nXRes = 1\n").contains("not terminated"));
        assert_eq!(
            e(b"Gwyddion Simple Field 1.0\nXRes 1\n\0\0\0\0"),
            "m.gsf:2: bad header line \"XRes 1\" (expected \"Key = value\")"
        );
        assert_eq!(
            e(b"Gwyddion Simple Field 1.0\nXRes = 1\n\0\0\0\0\0\0\0\0"),
            "m.gsf: missing header key YRes"
        );
        assert_eq!(
            e(b"Gwyddion Simple Field 1.0\nXRes = -1\n\0\0\0\0\0\0\0\0"),
            "m.gsf: bad value for XRes: \"-1\" (a positive integer)"
        );
        assert!(e(&good[..good.len() - 1]).contains("truncated data: need 16 bytes, file has 15"));
        let mut extra = good.clone();
        extra.push(0);
        assert!(e(&extra).contains("1 unexpected bytes"));
        let nm = String::from_utf8_lossy(&good).replace("XYUnits = m", "XYUnits = n");
        assert!(e(nm.as_bytes()).contains("XYUnits \"n\" is not supported"));
        // Padding must be all NULs up to the next multiple of 4.
        let hdr = b"Gwyddion Simple Field 1.0\nXRes = 1\nYRes = 1\nA = b\n";
        assert_eq!(hdr.len() % 4, 2); // so 2 NULs are required
        let mut bad = hdr.to_vec();
        bad.extend_from_slice(b"\0x\0\0\0\0");
        assert!(e(&bad).contains("bad NUL padding after the header at byte 51"));
    }

    #[test]
    fn io_error_names_file() {
        let e = read_gsf("/nonexistent/x.gsf").unwrap_err();
        assert!(e.to_string().starts_with("/nonexistent/x.gsf: "), "{e}");
    }

    proptest! {
        #[test]
        fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..200)) {
            let _ = parse_gsf(p(), &bytes);
            let mut with_magic = b"Gwyddion Simple Field 1.0\n".to_vec();
            with_magic.extend_from_slice(&bytes);
            let _ = parse_gsf(p(), &with_magic);
        }
    }
}
