//! Nanonis grid spectroscopy files (`.3ds`).
//!
//! Layout (as Nanonis writes it, and as nanonispy's `Grid` and Gwyddion's
//! `nanonis.c` read it): a text header of `key=value` lines (CRLF; list
//! values quoted and `;`-separated) ending with the line `:HEADER_END:`,
//! then big-endian `f32` data, pixel after pixel, the first grid line
//! first. Each pixel holds `# Parameters (4 byte)` values (the `Fixed
//! parameters`, normally `Sweep Start;Sweep End`, then the `Experiment
//! parameters`, e.g. X, Y, Z), then each channel of `Channels` with
//! `Points` values. The sweep signal (`Sweep Signal`, the bias) runs
//! linearly from Sweep Start to Sweep End of each pixel.
//!
//! Header keys used: `Grid dim` (`"16 x 16"`), `Grid settings` (centre x,
//! centre y, width, height in m, angle in °), `Filetype` (`Linear` only),
//! `Sweep Signal`, `Fixed parameters`, `Experiment parameters`,
//! `# Parameters (4 byte)`, `Experiment size (bytes)`, `Points`,
//! `Channels`. Every other entry is kept in [`Grid3ds::header`].
//!
//! [`parse_3ds`] checks the sizes against the file before allocating and
//! never panics; a truncated file is refused with the first incomplete
//! pixel named.

use std::path::Path;

use super::spectrum::{list_columns, pick_column, quote, SpectrumError, NANONIS_DF_COLUMN};

/// The line that ends the header.
pub const HEADER_END: &str = ":HEADER_END:";

/// Most pixels accepted (per side).
pub const MAX_SIDE: usize = 4096;

/// Most sweep points accepted.
pub const MAX_POINTS: usize = 1_000_000;

/// A Nanonis grid: header and data.
#[derive(Clone, Debug, PartialEq)]
pub struct Grid3ds {
    /// Pixels per grid line.
    pub nx: usize,
    /// Grid lines.
    pub ny: usize,
    /// `Grid settings`: centre x, centre y (m).
    pub center_m: (f64, f64),
    /// `Grid settings`: width, height (m).
    pub size_m: (f64, f64),
    /// `Grid settings`: rotation angle, degrees.
    pub angle_deg: f64,
    /// The swept signal, e.g. `Bias (V)`.
    pub sweep_signal: String,
    /// Names of the fixed parameters (`Sweep Start`, `Sweep End`).
    pub fixed_parameters: Vec<String>,
    /// Names of the experiment parameters.
    pub experiment_parameters: Vec<String>,
    /// Sweep points per channel.
    pub points: usize,
    /// Channel names.
    pub channels: Vec<String>,
    /// Every header entry (`key`, `value` without quotes), in file order.
    pub header: Vec<(String, String)>,
    /// Parameters of every pixel, `nx·ny·n_params` values.
    pub params: Vec<f32>,
    /// Channel data of every pixel, `nx·ny·channels·points` values.
    pub data: Vec<f32>,
}

impl Grid3ds {
    /// Number of parameters per pixel.
    pub fn n_params(&self) -> usize {
        self.fixed_parameters.len() + self.experiment_parameters.len()
    }

    /// The parameters of pixel (x, y) (`y` = grid line).
    pub fn pixel_params(&self, x: usize, y: usize) -> Option<&[f32]> {
        let n = self.n_params();
        let p = self.pixel_index(x, y)?;
        self.params.get(p * n..(p + 1) * n)
    }

    /// Channel `ch` of pixel (x, y).
    pub fn channel(&self, x: usize, y: usize, ch: usize) -> Option<&[f32]> {
        if ch >= self.channels.len() {
            return None;
        }
        let p = self.pixel_index(x, y)?;
        let start = (p * self.channels.len() + ch) * self.points;
        self.data.get(start..start + self.points)
    }

    fn pixel_index(&self, x: usize, y: usize) -> Option<usize> {
        (x < self.nx && y < self.ny).then_some(y * self.nx + x)
    }

    /// The sweep (bias) values of pixel (x, y), from its Sweep Start and
    /// Sweep End (f64, linear).
    pub fn sweep(&self, x: usize, y: usize) -> Option<Vec<f64>> {
        let p = self.pixel_params(x, y)?;
        let find = |name: &str| {
            self.fixed_parameters
                .iter()
                .position(|n| n.eq_ignore_ascii_case(name))
                .and_then(|i| p.get(i))
                .map(|&v| f64::from(v))
        };
        let (a, b) = (find("Sweep Start")?, find("Sweep End")?);
        let n = self.points;
        Some(
            (0..n)
                .map(|i| {
                    if n == 1 {
                        a
                    } else {
                        a + (b - a) * i as f64 / (n - 1) as f64
                    }
                })
                .collect(),
        )
    }

    /// The index of the Δf channel for the request `wanted` (default
    /// [`NANONIS_DF_COLUMN`], `[AVG]` preferred, `[bwd]` if `backward`).
    pub fn df_channel(&self, wanted: Option<&str>, backward: bool) -> Result<usize, String> {
        pick_column(
            &self.channels,
            wanted.unwrap_or(NANONIS_DF_COLUMN),
            backward,
        )
    }
}

fn header_err(file: &Path, line: usize, m: impl Into<String>) -> SpectrumError {
    SpectrumError::line(file, line, m)
}

fn list(value: &str) -> Vec<String> {
    value
        .split(';')
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .collect()
}

/// Parses `.3ds` bytes (see the module docs). `file` names the input in
/// errors.
pub fn parse_3ds(file: &Path, bytes: &[u8]) -> Result<Grid3ds, SpectrumError> {
    let end_tag = HEADER_END.as_bytes();
    let Some(tag_at) = bytes.windows(end_tag.len()).position(|w| w == end_tag) else {
        return Err(SpectrumError::file(
            file,
            "no :HEADER_END: line: not a Nanonis grid (.3ds) file, or its header is cut off",
        ));
    };
    let mut data_at = tag_at + end_tag.len();
    if bytes.get(data_at) == Some(&b'\r') {
        data_at += 1;
    }
    if bytes.get(data_at) == Some(&b'\n') {
        data_at += 1;
    }
    let text: String = bytes[..tag_at].iter().map(|&b| char::from(b)).collect();
    let mut header: Vec<(String, String, usize)> = Vec::new();
    for (i, l) in text.split('\n').enumerate() {
        let l = l.trim_end_matches('\r');
        if l.trim().is_empty() {
            continue;
        }
        let Some((k, v)) = l.split_once('=') else {
            return Err(header_err(
                file,
                i + 1,
                format!("header line {:?} is not key=value", quote(l)),
            ));
        };
        let v = v.trim();
        let v = v
            .strip_prefix('"')
            .and_then(|s| s.strip_suffix('"'))
            .unwrap_or(v);
        header.push((k.trim().to_string(), v.to_string(), i + 1));
    }
    let get = |key: &str| -> Result<(&str, usize), SpectrumError> {
        header
            .iter()
            .find(|(k, _, _)| k == key)
            .map(|(_, v, l)| (v.as_str(), *l))
            .ok_or_else(|| {
                SpectrumError::file(
                    file,
                    format!("the header has no {key:?} entry (a Nanonis .3ds grid needs it)"),
                )
            })
    };
    let int = |key: &str, lo: usize, hi: usize| -> Result<usize, SpectrumError> {
        let (v, l) = get(key)?;
        let n: usize = v.trim().parse().map_err(|_| {
            header_err(
                file,
                l,
                format!("{key} = {:?} is not a whole number", quote(v)),
            )
        })?;
        if !(lo..=hi).contains(&n) {
            return Err(header_err(
                file,
                l,
                format!("{key} = {n} is outside {lo} … {hi}"),
            ));
        }
        Ok(n)
    };
    let (dim, dim_line) = get("Grid dim")?;
    let side = |s: &str| {
        s.trim()
            .parse::<usize>()
            .ok()
            .filter(|n| (1..=MAX_SIDE).contains(n))
    };
    let (nx, ny) = match dim.split_once('x') {
        Some((a, b)) => match (side(a), side(b)) {
            (Some(a), Some(b)) => (a, b),
            _ => {
                return Err(header_err(
                    file,
                    dim_line,
                    format!(
                        "Grid dim = {:?}: expected \"NX x NY\" with 1 … {MAX_SIDE} pixels each",
                        quote(dim)
                    ),
                ))
            }
        },
        None => {
            return Err(header_err(
                file,
                dim_line,
                format!("Grid dim = {:?}: expected \"NX x NY\"", quote(dim)),
            ))
        }
    };
    if let Ok((ft, l)) = get("Filetype") {
        if !ft.trim().eq_ignore_ascii_case("linear") {
            return Err(header_err(
                file,
                l,
                format!(
                    "Filetype = {:?}: only linear sweeps (Filetype=Linear) are read",
                    quote(ft)
                ),
            ));
        }
    }
    let (settings, settings_line) = get("Grid settings")?;
    let s: Vec<f64> = list(settings)
        .iter()
        .map(|v| v.parse::<f64>().unwrap_or(f64::NAN))
        .collect();
    let [cx, cy, w, h, angle] = match s.as_slice() {
        [a, b, c, d, e, ..] => [*a, *b, *c, *d, *e],
        _ => {
            return Err(header_err(
                file,
                settings_line,
                "Grid settings: expected centre x;centre y;width;height;angle",
            ))
        }
    };
    if !(s.iter().take(5).all(|v| v.is_finite()) && w > 0.0 && h > 0.0 && w < 1.0 && h < 1.0) {
        return Err(header_err(
            file,
            settings_line,
            format!("Grid settings: width {w} m and height {h} m must be positive and below 1 m"),
        ));
    }
    let (sweep_signal, _) = get("Sweep Signal")?;
    let (fixed, fixed_line) = get("Fixed parameters")?;
    let fixed = list(fixed);
    for need in ["Sweep Start", "Sweep End"] {
        if !fixed.iter().any(|f| f.eq_ignore_ascii_case(need)) {
            return Err(header_err(
                file,
                fixed_line,
                format!(
                    "Fixed parameters lack {need:?} (the sweep range of each pixel); they are {}",
                    list_columns(&fixed)
                ),
            ));
        }
    }
    let experiment = list(get("Experiment parameters").map(|(v, _)| v).unwrap_or(""));
    let n_params = int("# Parameters (4 byte)", 2, 10_000)?;
    if n_params != fixed.len() + experiment.len() {
        let (_, l) = get("# Parameters (4 byte)")?;
        return Err(header_err(
            file,
            l,
            format!(
                "# Parameters (4 byte) = {n_params}, but {} fixed and {} experiment parameters are named",
                fixed.len(),
                experiment.len()
            ),
        ));
    }
    let points = int("Points", 1, MAX_POINTS)?;
    let (ch, ch_line) = get("Channels")?;
    let channels = list(ch);
    if channels.is_empty() {
        return Err(header_err(file, ch_line, "Channels is empty"));
    }
    if let Ok((v, l)) = get("Experiment size (bytes)") {
        let want = points * channels.len() * 4;
        if v.trim().parse::<usize>().ok() != Some(want) {
            return Err(header_err(
                file,
                l,
                format!(
                    "Experiment size (bytes) = {:?}, but {points} points × {} channels × 4 bytes = {want}",
                    quote(v),
                    channels.len()
                ),
            ));
        }
    }
    let per_pixel = n_params + points * channels.len();
    let pixels = nx * ny;
    let want = pixels
        .checked_mul(per_pixel)
        .and_then(|n| n.checked_mul(4))
        .ok_or_else(|| SpectrumError::file(file, "the grid is too large"))?;
    let body = &bytes[data_at..];
    if body.len() < want {
        let done = body.len() / (per_pixel * 4);
        return Err(SpectrumError::file(
            file,
            format!(
                "truncated grid: {nx}×{ny} pixels × {per_pixel} values need {want} data bytes, \
                 the file has {}; pixel (x {}, y {}) is incomplete",
                body.len(),
                done % nx,
                done / nx
            ),
        ));
    }
    if body.len() > want {
        return Err(SpectrumError::file(
            file,
            format!(
                "{} bytes after the {nx}×{ny} pixels the header describes",
                body.len() - want
            ),
        ));
    }
    let mut params = Vec::with_capacity(pixels * n_params);
    let mut data = Vec::with_capacity(pixels * points * channels.len());
    for px in body.chunks_exact(per_pixel * 4) {
        let mut vals = px
            .chunks_exact(4)
            .map(|c| f32::from_be_bytes([c[0], c[1], c[2], c[3]]));
        params.extend(vals.by_ref().take(n_params));
        data.extend(vals);
    }
    Ok(Grid3ds {
        nx,
        ny,
        center_m: (cx, cy),
        size_m: (w, h),
        angle_deg: angle,
        sweep_signal: sweep_signal.to_string(),
        fixed_parameters: fixed,
        experiment_parameters: experiment,
        points,
        channels,
        header: header.into_iter().map(|(k, v, _)| (k, v)).collect(),
        params,
        data,
    })
}

/// Reads a `.3ds` file (see [`parse_3ds`]).
pub fn read_3ds(path: &Path) -> Result<Grid3ds, SpectrumError> {
    let bytes = std::fs::read(path).map_err(|e| SpectrumError::file(path, e.to_string()))?;
    parse_3ds(path, &bytes)
}

/// Encodes a grid as `.3ds` bytes in the layout of the module docs. The
/// header entries are written from the fields (`header` adds further
/// `key=value` lines, e.g. `Experiment`).
pub fn encode_3ds(g: &Grid3ds) -> Vec<u8> {
    let mut s = String::new();
    let mut line = |k: &str, v: String| {
        s.push_str(k);
        s.push('=');
        s.push_str(&v);
        s.push_str("\r\n");
    };
    line("Grid dim", format!("\"{} x {}\"", g.nx, g.ny));
    line(
        "Grid settings",
        format!(
            "{:E};{:E};{:E};{:E};{:E}",
            g.center_m.0, g.center_m.1, g.size_m.0, g.size_m.1, g.angle_deg
        ),
    );
    line("Filetype", "Linear".into());
    line("Sweep Signal", format!("\"{}\"", g.sweep_signal));
    line(
        "Fixed parameters",
        format!("\"{}\"", g.fixed_parameters.join(";")),
    );
    line(
        "Experiment parameters",
        format!("\"{}\"", g.experiment_parameters.join(";")),
    );
    line("# Parameters (4 byte)", g.n_params().to_string());
    line(
        "Experiment size (bytes)",
        (g.points * g.channels.len() * 4).to_string(),
    );
    line("Points", g.points.to_string());
    line("Channels", format!("\"{}\"", g.channels.join(";")));
    for (k, v) in &g.header {
        line(k, format!("\"{v}\""));
    }
    s.push_str(HEADER_END);
    s.push_str("\r\n");
    let mut out = s.into_bytes();
    let np = g.n_params();
    let per = g.points * g.channels.len();
    for p in 0..g.nx * g.ny {
        for v in g.params.get(p * np..(p + 1) * np).unwrap_or(&[]) {
            out.extend_from_slice(&v.to_be_bytes());
        }
        for v in g.data.get(p * per..(p + 1) * per).unwrap_or(&[]) {
            out.extend_from_slice(&v.to_be_bytes());
        }
    }
    out
}

/// Writes a grid to `path` (see [`encode_3ds`]).
pub fn write_3ds(path: &Path, g: &Grid3ds) -> Result<(), SpectrumError> {
    std::fs::write(path, encode_3ds(g)).map_err(|e| SpectrumError::file(path, e.to_string()))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn small() -> Grid3ds {
        let (nx, ny, points) = (3, 2, 4);
        let mut params = Vec::new();
        let mut data = Vec::new();
        for p in 0..nx * ny {
            params.extend([-1.0f32, 2.0, p as f32]);
            for c in 0..2 {
                data.extend((0..points).map(|i| (100 * p + 10 * c + i) as f32));
            }
        }
        Grid3ds {
            nx,
            ny,
            center_m: (0.0, 0.0),
            size_m: (6e-8, 4e-8),
            angle_deg: 0.0,
            sweep_signal: "Bias (V)".into(),
            fixed_parameters: vec!["Sweep Start".into(), "Sweep End".into()],
            experiment_parameters: vec!["X (m)".into()],
            points,
            channels: vec!["Current (A)".into(), "OC M1 Freq. Shift (Hz)".into()],
            header: vec![("Experiment".into(), "Grid Spectroscopy".into())],
            params,
            data,
        }
    }

    fn p() -> &'static Path {
        Path::new("g.3ds")
    }

    #[test]
    fn round_trip_and_access() {
        let g = small();
        let back = parse_3ds(p(), &encode_3ds(&g)).unwrap();
        assert_eq!(back.params, g.params);
        assert_eq!(back.data, g.data);
        assert_eq!(back.channels, g.channels);
        assert_eq!(back.df_channel(None, false), Ok(1));
        // Pixel (x 2, y 1) = index 5.
        assert_eq!(
            back.channel(2, 1, 1).unwrap(),
            &[510.0, 511.0, 512.0, 513.0]
        );
        assert_eq!(back.sweep(0, 0).unwrap(), vec![-1.0, 0.0, 1.0, 2.0]);
        assert_eq!(back.pixel_params(2, 1).unwrap()[2], 5.0);
        assert!(back.channel(3, 0, 0).is_none());
    }

    #[test]
    fn truncated_and_bad_headers() {
        let b = encode_3ds(&small());
        let e = parse_3ds(p(), &b[..b.len() - 10]).unwrap_err().to_string();
        assert!(e.starts_with("g.3ds: truncated grid:"), "{e}");
        assert!(e.contains("pixel (x 2, y 1) is incomplete"), "{e}");
        let text = String::from_utf8_lossy(&b).to_string();
        let bad = text.replace("Grid dim=\"3 x 2\"", "Grid dim=\"3 by 2\"");
        let e = parse_3ds(p(), bad.as_bytes()).unwrap_err().to_string();
        assert!(e.starts_with("g.3ds:1: Grid dim"), "{e}");
        assert!(parse_3ds(p(), b"Grid dim=1 x 1\r\n")
            .unwrap_err()
            .to_string()
            .contains("no :HEADER_END:"));
    }

    proptest! {
        #[test]
        fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..600)) {
            let _ = parse_3ds(p(), &bytes);
            let mut h = b"Grid dim=\"2 x 2\"\r\n".to_vec();
            h.extend(&bytes);
            let _ = parse_3ds(p(), &h);
        }

        #[test]
        fn cut_files_never_panic(cut in 0usize..2000, flip in 0usize..2000) {
            let mut b = encode_3ds(&small());
            let n = b.len();
            if let Some(x) = b.get_mut(flip % n) { *x ^= 0x5a; }
            b.truncate(cut.min(n));
            let _ = parse_3ds(p(), &b);
        }
    }
}
