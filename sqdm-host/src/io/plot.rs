//! PNG figures with `plotters`: heat maps with a colour bar, line plots of
//! time evolutions, and stacked marker plots for parameter sweeps.
//!
//! Text is drawn with DejaVu Sans, embedded in the binary
//! (`assets/fonts/DejaVuSans.ttf`, Bitstream Vera licence, see
//! `assets/fonts/LICENSE-DejaVu.txt`) and registered with plotters'
//! `ab_glyph` backend, so no system font or font library is needed. (While
//! the workspace also enables plotters' `ttf` feature, plotters prefers that
//! backend, which looks up "sans-serif" through fontconfig instead.)
//!
//! Figures are rendered into memory and encoded as PNG whatever the file
//! extension. NaN (and ±∞) values never panic: map pixels without a finite
//! value are drawn in [`NAN_COLOR`], line-plot points without finite
//! coordinates break the line.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::coord::ranged1d::ValueFormatter;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::{FontFamily, FontStyle};
use thiserror::Error;

use super::map::Map2;

/// Default figure size in pixels `(width, height)`.
pub const DEFAULT_SIZE: (u32, u32) = (800, 700);

/// Colour of map pixels whose value is NaN or ±∞ (neutral grey).
pub const NAN_COLOR: (u8, u8, u8) = (150, 150, 150);

/// Smallest accepted figure size in pixels.
const MIN_SIZE: (u32, u32) = (320, 240);
/// Largest accepted figure size in pixels (keeps the buffer reasonable).
const MAX_SIDE: u32 = 8192;

const FONT: &str = "sans-serif";
static DEJAVU_SANS: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");

/// An error rendering or saving a figure. Every variant names the file.
#[derive(Debug, Error)]
pub enum PlotError {
    /// Drawing failed inside plotters.
    #[error("{}: drawing failed: {message}", file.display())]
    Draw {
        /// The output file.
        file: PathBuf,
        /// plotters' message.
        message: String,
    },
    /// Encoding or writing the PNG failed.
    #[error("{}: cannot write PNG: {source}", file.display())]
    Encode {
        /// The output file.
        file: PathBuf,
        /// The encoder's error.
        #[source]
        source: image::ImageError,
    },
    /// The requested figure size is out of range.
    #[error("{}: figure size {width}×{height} px is out of range (320×240 to 8192×8192)", file.display())]
    BadSize {
        /// The output file.
        file: PathBuf,
        /// Requested width.
        width: u32,
        /// Requested height.
        height: u32,
    },
    /// A fixed colour range is not finite or empty.
    #[error("{}: bad colour range {lo} .. {hi} (must be finite with lo < hi)", file.display())]
    BadRange {
        /// The output file.
        file: PathBuf,
        /// Lower bound.
        lo: f64,
        /// Upper bound.
        hi: f64,
    },
    /// The display scale for z values is not finite and non-zero.
    #[error("{}: bad z scale {scale} (must be finite and non-zero)", file.display())]
    BadScale {
        /// The output file.
        file: PathBuf,
        /// The scale.
        scale: f64,
    },
}

/// Registers the embedded font with plotters (once per process).
fn ensure_font() {
    static DONE: OnceLock<()> = OnceLock::new();
    DONE.get_or_init(|| {
        // The font is a known-good file compiled into the binary; if it were
        // rejected, text would silently be missing rather than panic.
        let _ = plotters::style::register_font(FONT, FontStyle::Normal, DEJAVU_SANS);
    });
}

/// Internal drawing error: plotters' message, given a file name later.
struct DrawErr(String);

impl<E: std::error::Error + Send + Sync> From<DrawingAreaErrorKind<E>> for DrawErr {
    fn from(e: DrawingAreaErrorKind<E>) -> Self {
        Self(e.to_string())
    }
}

fn font(size: u32) -> TextStyle<'static> {
    (FontFamily::SansSerif, size).into_font().color(&BLACK)
}

/// Colour maps for [`render_map`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Colormap {
    /// Sequential, perceptually uniform (viridis): for maps of a quantity.
    /// Auto range: `[min, max]` of the finite values.
    Viridis,
    /// Diverging blue–white–red (ColorBrewer RdBu reversed): for signed
    /// error images. Auto range: symmetric `[-m, m]` with `m = max |value|`,
    /// so that 0 is white.
    Diverging,
}

const VIRIDIS: [(u8, u8, u8); 9] = [
    (68, 1, 84),
    (72, 40, 120),
    (62, 73, 137),
    (49, 104, 142),
    (38, 130, 142),
    (31, 158, 137),
    (53, 183, 121),
    (110, 206, 88),
    (253, 231, 37),
];

const RDBU_R: [(u8, u8, u8); 11] = [
    (5, 48, 97),
    (33, 102, 172),
    (67, 147, 195),
    (146, 197, 222),
    (209, 229, 240),
    (247, 247, 247),
    (253, 219, 199),
    (244, 165, 130),
    (214, 96, 77),
    (178, 24, 43),
    (103, 0, 31),
];

impl Colormap {
    /// Colour for a position `t` in `[0, 1]` (clamped; NaN gives [`NAN_COLOR`]).
    pub fn color(self, t: f64) -> (u8, u8, u8) {
        if t.is_nan() {
            return NAN_COLOR;
        }
        let stops: &[(u8, u8, u8)] = match self {
            Self::Viridis => &VIRIDIS,
            Self::Diverging => &RDBU_R,
        };
        let n = stops.len() - 1;
        let s = t.clamp(0.0, 1.0) * n as f64;
        // `s` is in [0, n], so the cast cannot truncate meaningfully.
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let i = (s.floor() as usize).min(n - 1);
        let frac = s - i as f64;
        let (a, b) = (stops[i], stops[i + 1]);
        let mix = |x: u8, y: u8| {
            let v = f64::from(x) + (f64::from(y) - f64::from(x)) * frac;
            #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
            let out = v.round().clamp(0.0, 255.0) as u8;
            out
        };
        (mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
    }
}

/// Options for [`render_map_with`].
#[derive(Debug, Clone, PartialEq)]
pub struct MapPlot {
    /// Figure title.
    pub title: String,
    /// A second, smaller title line (empty: none), e.g. the sample, scan
    /// time and PSNR.
    pub subtitle: String,
    /// Colour-bar label including the displayed unit, e.g. `"V_b (mV)"`.
    pub z_label: String,
    /// Colour map.
    pub colormap: Colormap,
    /// Factor applied to the values before display, e.g. `1e3` to show
    /// volts as mV (see [`si_scale`]).
    pub z_scale: f64,
    /// Fixed colour range in *displayed* units (after `z_scale`); `None`
    /// chooses it from the data (see [`Colormap`]). Values outside are
    /// clamped to the end colours.
    pub z_range: Option<(f64, f64)>,
    /// Figure size in pixels.
    pub size: (u32, u32),
}

impl MapPlot {
    /// Options with `z_scale = 1`, automatic range and [`DEFAULT_SIZE`].
    pub fn new(title: impl Into<String>, z_label: impl Into<String>, colormap: Colormap) -> Self {
        Self {
            title: title.into(),
            subtitle: String::new(),
            z_label: z_label.into(),
            colormap,
            z_scale: 1.0,
            z_range: None,
            size: DEFAULT_SIZE,
        }
    }

    /// Sets [`MapPlot::subtitle`].
    pub fn subtitle(mut self, subtitle: impl Into<String>) -> Self {
        self.subtitle = subtitle.into();
        self
    }

    /// Sets [`MapPlot::z_scale`].
    pub fn z_scale(mut self, scale: f64) -> Self {
        self.z_scale = scale;
        self
    }

    /// Sets a fixed [`MapPlot::z_range`] (displayed units).
    pub fn z_range(mut self, lo: f64, hi: f64) -> Self {
        self.z_range = Some((lo, hi));
        self
    }
}

/// Picks an SI prefix for values up to `max_abs` in `unit`: returns the
/// factor to multiply values by and the prefixed unit, e.g.
/// `si_scale(0.012, "V") == (1e3, "mV")`. Non-finite or zero `max_abs`
/// gives `(1.0, unit)`.
pub fn si_scale(max_abs: f64, unit: &str) -> (f64, String) {
    const PREFIXES: [(f64, &str); 9] = [
        (1e9, "G"),
        (1e6, "M"),
        (1e3, "k"),
        (1.0, ""),
        (1e-3, "m"),
        (1e-6, "µ"),
        (1e-9, "n"),
        (1e-12, "p"),
        (1e-15, "f"),
    ];
    let a = max_abs.abs();
    if !a.is_finite() || a == 0.0 {
        return (1.0, unit.to_owned());
    }
    let (mult, prefix) = PREFIXES
        .iter()
        .find(|(m, _)| a >= *m)
        .copied()
        .unwrap_or(PREFIXES[PREFIXES.len() - 1]);
    (1.0 / mult, format!("{prefix}{unit}"))
}

/// Widens a degenerate or inverted range so that plotting never divides by
/// zero, and keeps it finite.
fn sane_range(lo: f64, hi: f64) -> (f64, f64) {
    const BIG: f64 = 1e300;
    let (lo, hi) = (lo.clamp(-BIG, BIG), hi.clamp(-BIG, BIG));
    let (lo, hi) = if lo <= hi { (lo, hi) } else { (hi, lo) };
    let mag = lo.abs().max(hi.abs());
    if hi - lo > mag * 1e-9 && hi - lo > 1e-300 {
        return (lo, hi);
    }
    let mid = 0.5 * (lo + hi);
    let half = if mid == 0.0 { 1.0 } else { mid.abs() * 0.05 };
    (mid - half, mid + half)
}

/// The tick step plotters will (at least) use for `n` labels over `span`:
/// the smallest of 1, 2, 5 × 10^k that is `>= span / n`.
fn nice_step(span: f64, n: usize) -> f64 {
    let raw = span.abs() / n.max(1) as f64;
    if !(raw.is_finite() && raw > 0.0) {
        return 1.0;
    }
    let decade = 10f64.powf(raw.log10().floor());
    [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * decade)
        .find(|&s| s >= raw * (1.0 - 1e-9))
        .unwrap_or(10.0 * decade)
}

/// Tick label text for value `v` on an axis spanning `span` with at most
/// `n` labels: just enough decimals for the tick step, exponent notation
/// for very large or very small numbers, never "-0".
fn tick_label(v: f64, span: f64, n: usize) -> String {
    let step = nice_step(span, n);
    let mag = v.abs();
    if mag != 0.0 && (mag >= 1e6 || step < 1e-4) {
        return format!("{v:.2e}");
    }
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let base = (-step.log10().floor()).clamp(0.0, 8.0) as usize;
    // Off-step values (e.g. a fixed range's end) get the extra digits they need.
    let s = (base..=base + 3)
        .map(|d| format!("{v:.d$}"))
        .find(|t| t.parse::<f64>().is_ok_and(|p| (p - v).abs() <= step * 1e-6))
        .unwrap_or_else(|| format!("{v:.base$}"));
    // Avoid "-0" / "-0.00"; typeset a real minus sign.
    match s.strip_prefix('-') {
        Some(rest) if rest.chars().all(|c| c == '0' || c == '.') => rest.to_owned(),
        Some(rest) => format!("\u{2212}{rest}"),
        None => s,
    }
}

fn check_size(file: &Path, (width, height): (u32, u32)) -> Result<(), PlotError> {
    if width < MIN_SIZE.0 || height < MIN_SIZE.1 || width > MAX_SIDE || height > MAX_SIDE {
        return Err(PlotError::BadSize {
            file: file.to_path_buf(),
            width,
            height,
        });
    }
    Ok(())
}

/// Renders with `draw` into an RGB buffer of `size` and saves it as PNG.
fn render_png(
    path: &Path,
    size: (u32, u32),
    draw: impl FnOnce(&DrawingArea<BitMapBackend<'_>, Shift>) -> Result<(), DrawErr>,
) -> Result<(), PlotError> {
    let buf = render_rgb(path, size, draw)?;
    image::save_buffer_with_format(
        path,
        &buf,
        size.0,
        size.1,
        image::ColorType::Rgb8,
        image::ImageFormat::Png,
    )
    .map_err(|source| PlotError::Encode {
        file: path.to_path_buf(),
        source,
    })
}

fn render_rgb(
    path: &Path,
    size: (u32, u32),
    draw: impl FnOnce(&DrawingArea<BitMapBackend<'_>, Shift>) -> Result<(), DrawErr>,
) -> Result<Vec<u8>, PlotError> {
    check_size(path, size)?;
    ensure_font();
    let mut buf = vec![255u8; size.0 as usize * size.1 as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buf, size).into_drawing_area();
        let result = root
            .fill(&WHITE)
            .map_err(DrawErr::from)
            .and_then(|()| draw(&root))
            .and_then(|()| root.present().map_err(DrawErr::from));
        result.map_err(|DrawErr(message)| PlotError::Draw {
            file: path.to_path_buf(),
            message,
        })?;
    }
    Ok(buf)
}

/// Renders `map` as a heat map PNG at `path`: physical axes in Å, a colour
/// bar labelled `z_label`, the given title and colour map, values as given
/// (use [`render_map_with`] to scale them, e.g. V → mV, or fix the range).
///
/// Scan line 0 (row 0 of the map, the first line scanned) is drawn at the
/// top, y growing downwards, x = 0 Å on the left: the way Gwyddion draws
/// a `.gsf` (its row 0 at the top), so a map looks the same in both.
pub fn render_map(
    map: &Map2,
    path: impl AsRef<Path>,
    title: &str,
    z_label: &str,
    colormap: Colormap,
) -> Result<(), PlotError> {
    render_map_with(map, path, &MapPlot::new(title, z_label, colormap))
}

/// Renders `map` as a heat map PNG at `path` with full options.
pub fn render_map_with(
    map: &Map2,
    path: impl AsRef<Path>,
    opts: &MapPlot,
) -> Result<(), PlotError> {
    let path = path.as_ref();
    let range = map_range(map, path, opts)?;
    render_png(path, opts.size, |root| draw_map(root, map, opts, range))
}

/// Renders `map` like [`render_map_with`] but returns the RGB8 pixels
/// (row-major, `size.0 × size.1 × 3` bytes) instead of writing a file.
/// `name` is only used in errors.
pub fn render_map_rgb(map: &Map2, name: &Path, opts: &MapPlot) -> Result<Vec<u8>, PlotError> {
    let range = map_range(map, name, opts)?;
    render_rgb(name, opts.size, |root| draw_map(root, map, opts, range))
}

/// The colour range (displayed units) for `map` under `opts`.
fn map_range(map: &Map2, path: &Path, opts: &MapPlot) -> Result<(f64, f64), PlotError> {
    let s = opts.z_scale;
    if !s.is_finite() || s == 0.0 {
        return Err(PlotError::BadScale {
            file: path.to_path_buf(),
            scale: s,
        });
    }
    if let Some((lo, hi)) = opts.z_range {
        if !(lo.is_finite() && hi.is_finite() && lo < hi) {
            return Err(PlotError::BadRange {
                file: path.to_path_buf(),
                lo,
                hi,
            });
        }
        return Ok(sane_range(lo, hi));
    }
    let scaled = |v: f64| v * s;
    Ok(match opts.colormap {
        Colormap::Diverging => {
            let m = map.max_abs().map_or(0.0, |m| scaled(m).abs());
            let m = if m.is_finite() { m } else { 1e300 };
            if m == 0.0 {
                (-1.0, 1.0)
            } else {
                sane_range(-m, m)
            }
        }
        Colormap::Viridis => match map.finite_range() {
            Some((lo, hi)) => sane_range(scaled(lo), scaled(hi)),
            None => (0.0, 1.0),
        },
    })
}

fn rgb((r, g, b): (u8, u8, u8)) -> RGBColor {
    RGBColor(r, g, b)
}

fn draw_map(
    root: &DrawingArea<BitMapBackend<'_>, Shift>,
    map: &Map2,
    opts: &MapPlot,
    (zlo, zhi): (f64, f64),
) -> Result<(), DrawErr> {
    let (w, h) = opts.size;
    let (w, h) = (i64::from(w), i64::from(h));
    // Layout in pixels.
    let title_h = if opts.subtitle.is_empty() { 50 } else { 74 };
    let left = 75; // y tick labels + y axis label
    let bottom = 60; // x tick labels + x axis label
    let cb_gap = 25;
    let cb_w = 28;
    let cb_labels = 85; // colour-bar ticks + rotated z label
    let margin = 15;
    let avail_w = (w - margin - left - cb_gap - cb_w - cb_labels - margin).max(50);
    let avail_h = (h - title_h - bottom - margin).max(50);
    let xr_a = map.x_real_m() * 1e10;
    let yr_a = map.y_real_m() * 1e10;
    // Keep the physical aspect ratio.
    let scale = (avail_w as f64 / xr_a).min(avail_h as f64 / yr_a);
    #[allow(clippy::cast_possible_truncation)]
    let pw = ((xr_a * scale).round() as i64).clamp(10, avail_w);
    #[allow(clippy::cast_possible_truncation)]
    let ph = ((yr_a * scale).round() as i64).clamp(10, avail_h);
    let used_w = left + pw + cb_gap + cb_w + cb_labels;
    let x0 = margin + (w - 2 * margin - used_w).max(0) / 2 + left; // plot area left
    let y0 = title_h + (avail_h - ph) / 2; // plot area top

    // Title, centred over the whole figure.
    root.draw_text(
        &opts.title,
        &font(24).pos(plotters::style::text_anchor::Pos::new(
            plotters::style::text_anchor::HPos::Center,
            plotters::style::text_anchor::VPos::Center,
        )),
        (
            i32_of(w / 2),
            if opts.subtitle.is_empty() {
                i32_of(title_h / 2 + 2)
            } else {
                24
            },
        ),
    )?;
    if !opts.subtitle.is_empty() {
        root.draw_text(
            &opts.subtitle,
            &font(15).pos(plotters::style::text_anchor::Pos::new(
                plotters::style::text_anchor::HPos::Center,
                plotters::style::text_anchor::VPos::Center,
            )),
            (i32_of(w / 2), 56),
        )?;
    }

    // Heat map: row 0 at the top (the y axis grows downwards, as in
    // Gwyddion), so chart y = yr_a − y.
    let map_area = root.clone().shrink(
        (i32_of(x0 - left), i32_of(y0)),
        (u32_of(left + pw), u32_of(ph + bottom)),
    );
    let mut chart = ChartBuilder::on(&map_area)
        .x_label_area_size(u32_of(bottom))
        .y_label_area_size(u32_of(left))
        .build_cartesian_2d(0.0..xr_a, 0.0..yr_a)?;
    let fx = |v: &f64| tick_label(*v, xr_a, 7);
    // The trailing / leading spaces keep y tick labels off the tick marks
    // (plotters' ab_glyph backend places right-aligned text a few px too far).
    // The labels count y from the top edge (chart y = yr_a − y).
    let fy = |v: &f64| format!("{} ", tick_label(yr_a - *v, yr_a, 7));
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc("x (Å)")
        .y_desc("y (Å), first line at the top")
        .x_labels(7)
        .y_labels(7)
        .x_label_formatter(&fx)
        .y_label_formatter(&fy)
        .label_style(font(16))
        .axis_desc_style(font(19))
        .draw()?;
    let (dx, dy) = (xr_a / map.width() as f64, yr_a / map.height() as f64);
    let span = zhi - zlo;
    let s = opts.z_scale;
    let cmap = opts.colormap;
    chart.draw_series(map.rows().enumerate().flat_map(|(y, row)| {
        row.iter().enumerate().map(move |(x, &v)| {
            let v = v * s;
            let c = if v.is_finite() {
                cmap.color((v - zlo) / span)
            } else {
                NAN_COLOR
            };
            Rectangle::new(
                [
                    (x as f64 * dx, yr_a - y as f64 * dy),
                    ((x + 1) as f64 * dx, yr_a - (y + 1) as f64 * dy),
                ],
                rgb(c).filled(),
            )
        })
    }))?;
    frame(root, &chart.plotting_area().get_pixel_range())?;

    // Colour bar, same height as the map.
    let cb_area = root.clone().shrink(
        (i32_of(x0 + pw + cb_gap), i32_of(y0)),
        (u32_of(cb_w + cb_labels), u32_of(ph + 1)),
    );
    let mut cb = ChartBuilder::on(&cb_area)
        .right_y_label_area_size(u32_of(cb_labels))
        .build_cartesian_2d(0.0..1.0, zlo..zhi)?;
    let fz = |v: &f64| format!(" {}", tick_label(*v, span, 9));
    cb.configure_mesh()
        .disable_mesh()
        .disable_x_axis()
        .y_labels(9)
        .y_label_formatter(&fz)
        .y_desc(opts.z_label.as_str())
        .label_style(font(16))
        .axis_desc_style(font(19))
        .draw()?;
    let steps = 256;
    cb.draw_series((0..steps).map(|i| {
        let t0 = f64::from(i) / f64::from(steps);
        let t1 = f64::from(i + 1) / f64::from(steps);
        Rectangle::new(
            [(0.0, zlo + t0 * span), (1.0, zlo + t1 * span)],
            rgb(cmap.color((t0 + t1) / 2.0)).filled(),
        )
    }))?;
    frame(root, &cb.plotting_area().get_pixel_range())?;

    // Key for pixels without data.
    if map.non_finite_count() > 0 {
        let kx = i32_of(x0 + pw + cb_gap);
        let ky = i32_of(y0 + ph + 18);
        root.draw(&Rectangle::new(
            [(kx, ky), (kx + i32_of(cb_w), ky + 18)],
            rgb(NAN_COLOR).filled(),
        ))?;
        root.draw(&Rectangle::new(
            [(kx, ky), (kx + i32_of(cb_w), ky + 18)],
            BLACK.stroke_width(1),
        ))?;
        root.draw_text("no data", &font(15), (kx + i32_of(cb_w) + 6, ky + 1))?;
    }
    Ok(())
}

/// Draws a 2 px black frame around the pixel ranges `(xs, ys)`: one pixel
/// on the edge of the area, one just outside.
fn frame(
    root: &DrawingArea<BitMapBackend<'_>, Shift>,
    (xs, ys): &(std::ops::Range<i32>, std::ops::Range<i32>),
) -> Result<(), DrawErr> {
    for d in [0, 1] {
        root.draw(&Rectangle::new(
            [
                (xs.start - d, ys.start - d),
                (xs.end - 1 + d, ys.end - 1 + d),
            ],
            BLACK.stroke_width(1),
        ))?;
    }
    Ok(())
}

fn i32_of(v: i64) -> i32 {
    i32::try_from(v).unwrap_or(if v < 0 { i32::MIN } else { i32::MAX })
}

fn u32_of(v: i64) -> u32 {
    u32::try_from(v.max(0)).unwrap_or(u32::MAX)
}

/// How a [`Series`] is stroked.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LineKind {
    /// Solid line.
    Solid,
    /// Dashed line.
    Dashed,
    /// No line (markers only, if enabled).
    None,
}

/// Appearance of one [`Series`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SeriesStyle {
    /// RGB colour; `None` takes the next colour of the default palette
    /// (matplotlib's "tab10") by series index.
    pub color: Option<(u8, u8, u8)>,
    /// Line kind.
    pub line: LineKind,
    /// Draw a filled circle at every point.
    pub markers: bool,
    /// Line width in pixels.
    pub width: u32,
}

impl Default for SeriesStyle {
    fn default() -> Self {
        Self::line()
    }
}

impl SeriesStyle {
    /// Solid 2 px line, palette colour, no markers.
    pub fn line() -> Self {
        Self {
            color: None,
            line: LineKind::Solid,
            markers: false,
            width: 2,
        }
    }

    /// Dashed 2 px line (e.g. for a reference signal).
    pub fn dashed() -> Self {
        Self {
            line: LineKind::Dashed,
            ..Self::line()
        }
    }

    /// Markers only.
    pub fn markers() -> Self {
        Self {
            line: LineKind::None,
            markers: true,
            ..Self::line()
        }
    }

    /// Solid line with markers (the default for sweeps).
    pub fn line_markers() -> Self {
        Self {
            markers: true,
            ..Self::line()
        }
    }

    /// Same style with a fixed colour.
    pub fn with_color(mut self, r: u8, g: u8, b: u8) -> Self {
        self.color = Some((r, g, b));
        self
    }
}

/// One named data series of a line or sweep plot.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// Legend entry (empty: not listed in the legend).
    pub name: String,
    /// `(x, y)` points in drawing order; points with a non-finite
    /// coordinate are skipped and break the line.
    pub points: Vec<(f64, f64)>,
    /// Appearance.
    pub style: SeriesStyle,
}

impl Series {
    /// A series with the default style (solid line, palette colour).
    pub fn new(name: impl Into<String>, points: Vec<(f64, f64)>) -> Self {
        Self {
            name: name.into(),
            points,
            style: SeriesStyle::default(),
        }
    }

    /// Same series with another style.
    pub fn with_style(mut self, style: SeriesStyle) -> Self {
        self.style = style;
        self
    }
}

/// One panel of a [`plot_sweep`] figure: its y axis and series.
#[derive(Debug, Clone, PartialEq)]
pub struct Panel {
    /// y-axis label, with unit, e.g. `"PSNR (dB)"`.
    pub y_label: String,
    /// The series drawn in this panel.
    pub series: Vec<Series>,
    /// Logarithmic y axis (points with y ≤ 0 are then skipped).
    pub y_log: bool,
}

impl Panel {
    /// A panel with a y label and series, linear y axis.
    pub fn new(y_label: impl Into<String>, series: Vec<Series>) -> Self {
        Self {
            y_label: y_label.into(),
            series,
            y_log: false,
        }
    }

    /// Same panel with a logarithmic y axis.
    pub fn log_y(mut self) -> Self {
        self.y_log = true;
        self
    }
}

/// Options for [`plot_lines_with`] and [`plot_sweep_with`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FigureOptions {
    /// Figure size in pixels.
    pub size: (u32, u32),
    /// Logarithmic x axis (points with x ≤ 0 are then skipped).
    pub x_log: bool,
    /// Logarithmic y axis (for sweeps: on every panel, in addition to
    /// [`Panel::y_log`]); points with y ≤ 0 are then skipped.
    pub y_log: bool,
}

impl Default for FigureOptions {
    fn default() -> Self {
        Self {
            size: DEFAULT_SIZE,
            x_log: false,
            y_log: false,
        }
    }
}

impl FigureOptions {
    /// Default options with a logarithmic x axis (e.g. scan-time sweeps).
    pub fn log_x() -> Self {
        Self {
            x_log: true,
            ..Self::default()
        }
    }
}

const TAB10: [(u8, u8, u8); 10] = [
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
];

/// One plotted axis: its range and whether it is logarithmic.
#[derive(Debug, Clone, Copy)]
struct Axis {
    lo: f64,
    hi: f64,
    log: bool,
}

impl Axis {
    /// Whether `v` can be placed on this axis.
    fn usable(&self, v: f64) -> bool {
        v.is_finite() && (!self.log || v > 0.0)
    }

    /// Position of `v` in `[0, 1]` along the axis (may fall outside).
    fn norm(&self, v: f64) -> f64 {
        if self.log {
            (v.ln() - self.lo.ln()) / (self.hi.ln() - self.lo.ln())
        } else {
            (v - self.lo) / (self.hi - self.lo)
        }
    }

    /// Tick label for `v` on this axis with at most `n` labels.
    fn label(&self, v: f64, n: usize) -> String {
        if self.log {
            log_tick_label(v)
        } else {
            tick_label(v, self.hi - self.lo, n)
        }
    }

    /// The range of one coordinate over several series, padded by `pad`
    /// of the span (of the log span on a log axis) on both sides.
    fn fit<'a>(
        series: impl Iterator<Item = &'a Series>,
        coord: impl Fn(&(f64, f64)) -> f64,
        log: bool,
        pad: f64,
    ) -> Self {
        let probe = Axis {
            lo: 1.0,
            hi: 10.0,
            log,
        };
        let r = series
            .flat_map(|s| s.points.iter().map(&coord))
            .filter(|&v| probe.usable(v))
            .fold(None, |acc: Option<(f64, f64)>, v| match acc {
                None => Some((v, v)),
                Some((lo, hi)) => Some((lo.min(v), hi.max(v))),
            });
        let (lo, hi) = match (r, log) {
            (None, false) => (0.0, 1.0),
            (None, true) => (1.0, 10.0),
            (Some((lo, hi)), false) => {
                let (lo, hi) = sane_range(lo, hi);
                let p = (hi - lo) * pad;
                sane_range(lo - p, hi + p)
            }
            (Some((lo, hi)), true) => {
                let (l, h) = (lo.log10(), hi.log10());
                let (l, h) = if h - l < 1e-9 {
                    (l - 0.5, h + 0.5)
                } else {
                    (l, h)
                };
                let p = (h - l) * pad;
                (
                    10f64.powf(l - p).max(f64::MIN_POSITIVE),
                    10f64.powf(h + p).min(f64::MAX),
                )
            }
        };
        Axis { lo, hi, log }
    }
}

/// Tick label on a log axis: up to 3 significant digits.
fn log_tick_label(v: f64) -> String {
    let a = v.abs();
    if a == 0.0 || !a.is_finite() {
        return format!("{v}");
    }
    if !(1e-3..1e5).contains(&a) {
        return format!("{v:.0e}");
    }
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let decimals = (2.0 - a.log10().floor()).clamp(0.0, 5.0) as usize;
    let s = format!("{v:.decimals$}");
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_owned()
    } else {
        s
    }
}

/// Splits points into runs of points that can be drawn on both axes.
fn segments(points: &[(f64, f64)], x: &Axis, y: &Axis) -> Vec<Vec<(f64, f64)>> {
    let mut out = vec![];
    let mut cur = vec![];
    for &(px, py) in points {
        if x.usable(px) && y.usable(py) {
            cur.push((px, py));
        } else if !cur.is_empty() {
            out.push(std::mem::take(&mut cur));
        }
    }
    if !cur.is_empty() {
        out.push(cur);
    }
    out
}

/// The legend corner that covers the fewest data points.
fn legend_corner(series: &[Series], x: &Axis, y: &Axis) -> SeriesLabelPosition {
    // Corner boxes in normalised coordinates: (x0, x1, y0, y1), y up.
    let corners = [
        (SeriesLabelPosition::UpperRight, (0.6, 1.0, 0.7, 1.0)),
        (SeriesLabelPosition::UpperLeft, (0.0, 0.4, 0.7, 1.0)),
        (SeriesLabelPosition::LowerRight, (0.6, 1.0, 0.0, 0.3)),
        (SeriesLabelPosition::LowerLeft, (0.0, 0.4, 0.0, 0.3)),
    ];
    let count = |(x0, x1, y0, y1): (f64, f64, f64, f64)| {
        series
            .iter()
            .flat_map(|s| s.points.iter())
            .filter(|&&(px, py)| x.usable(px) && y.usable(py))
            .filter(|&&(px, py)| {
                let (u, v) = (x.norm(px), y.norm(py));
                (x0..=x1).contains(&u) && (y0..=y1).contains(&v)
            })
            .count()
    };
    corners
        .iter()
        .min_by_key(|(_, b)| count(*b))
        .map_or(SeriesLabelPosition::UpperRight, |(p, _)| p.clone())
}

/// Draws one x–y panel into `area` (an empty `x_label` draws no x label).
#[allow(clippy::too_many_arguments)]
fn draw_panel(
    area: &DrawingArea<BitMapBackend<'_>, Shift>,
    x_label: &str,
    y_label: &str,
    series: &[Series],
    x: Axis,
    y_log: bool,
    default_markers: bool,
) -> Result<(), DrawErr> {
    let y = Axis::fit(series.iter(), |p| p.1, y_log, 0.06);
    let mut builder = ChartBuilder::on(area);
    builder
        .margin_top(12)
        .margin_bottom(8)
        .margin_right(25)
        .margin_left(10)
        .x_label_area_size(55)
        .y_label_area_size(90);
    let p = PanelSpec {
        x_label,
        y_label,
        series,
        x,
        y,
        default_markers,
    };
    let log_x = || {
        (x.lo..x.hi)
            .log_scale()
            .with_key_points(log_ticks(x.lo, x.hi))
            .with_light_points(log_minor_ticks(x.lo, x.hi))
    };
    let log_y = || {
        (y.lo..y.hi)
            .log_scale()
            .with_key_points(log_ticks(y.lo, y.hi))
            .with_light_points(log_minor_ticks(y.lo, y.hi))
    };
    match (x.log, y.log) {
        (false, false) => p.fill(&mut builder.build_cartesian_2d(x.lo..x.hi, y.lo..y.hi)?),
        (true, false) => p.fill(&mut builder.build_cartesian_2d(log_x(), y.lo..y.hi)?),
        (false, true) => p.fill(&mut builder.build_cartesian_2d(x.lo..x.hi, log_y())?),
        (true, true) => p.fill(&mut builder.build_cartesian_2d(log_x(), log_y())?),
    }
}

/// Decades `10^k` whose span `[10^k, 10^(k+1))` meets `[lo, hi]`, bounded.
fn decades(lo: f64, hi: f64) -> std::ops::RangeInclusive<i32> {
    #[allow(clippy::cast_possible_truncation)]
    let k = |v: f64| v.log10().floor().clamp(-320.0, 320.0) as i32;
    k(lo)..=k(hi)
}

/// `m × 10^k`, rounded as a decimal literal would be (`0.7`, not
/// `0.7000000000000001`).
fn scaled_pow10(m: f64, k: i32) -> f64 {
    if k >= 0 {
        m * 10f64.powi(k)
    } else {
        m / 10f64.powi(-k)
    }
}

/// Labelled ticks on a log axis over `[lo, hi]`: 1-2-5 per decade for up
/// to three decades, then whole decades (thinned to about eight).
fn log_ticks(lo: f64, hi: f64) -> Vec<f64> {
    let ds = decades(lo, hi);
    let n = usize::try_from(ds.end() - ds.start() + 1).unwrap_or(1);
    let inside = |v: &f64| *v >= lo * (1.0 - 1e-9) && *v <= hi * (1.0 + 1e-9);
    let pick = |mantissas: &[f64], every: usize| -> Vec<f64> {
        ds.clone()
            .step_by(every.max(1))
            .flat_map(|k| mantissas.iter().map(move |&m| scaled_pow10(m, k)))
            .filter(inside)
            .collect()
    };
    let ticks = if n <= 3 {
        pick(&[1.0, 2.0, 5.0], 1)
    } else {
        pick(&[1.0], n.div_ceil(8))
    };
    if ticks.len() >= 2 {
        return ticks;
    }
    let all = pick(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0], 1);
    if all.len() >= 2 {
        all
    } else {
        vec![lo, hi]
    }
}

/// Unlabelled grid lines on a log axis: 1…9 × 10^k (only for up to ten decades).
fn log_minor_ticks(lo: f64, hi: f64) -> Vec<f64> {
    let ds = decades(lo, hi);
    if ds.end() - ds.start() > 10 {
        return vec![];
    }
    ds.flat_map(|k| (1..10).map(move |m| scaled_pow10(f64::from(m), k)))
        .filter(|v| *v >= lo && *v <= hi)
        .collect()
}

/// Everything [`draw_panel`] needs once the coordinate system is built.
struct PanelSpec<'s> {
    x_label: &'s str,
    y_label: &'s str,
    series: &'s [Series],
    x: Axis,
    y: Axis,
    default_markers: bool,
}

impl PanelSpec<'_> {
    fn fill<'a, X, Y>(
        &self,
        chart: &mut ChartContext<'a, BitMapBackend<'a>, Cartesian2d<X, Y>>,
    ) -> Result<(), DrawErr>
    where
        X: Ranged<ValueType = f64> + ValueFormatter<f64>,
        Y: Ranged<ValueType = f64> + ValueFormatter<f64>,
    {
        let (x, y) = (self.x, self.y);
        let fx = |v: &f64| x.label(*v, 10);
        let fy = |v: &f64| format!("{} ", y.label(*v, 10));
        chart
            .configure_mesh()
            .x_desc(self.x_label)
            .y_desc(self.y_label)
            .x_labels(10)
            .y_labels(10)
            .max_light_lines(4)
            .x_label_formatter(&fx)
            .y_label_formatter(&fy)
            .label_style(font(16))
            .axis_desc_style(font(19))
            .bold_line_style(RGBColor(215, 215, 215))
            .light_line_style(RGBColor(240, 240, 240))
            .draw()?;
        for (i, s) in self.series.iter().enumerate() {
            let color = rgb(s.style.color.unwrap_or(TAB10[i % TAB10.len()]));
            let width = s.style.width.clamp(1, 20);
            let stroke = color.stroke_width(width);
            let line = s.style.line;
            let markers = s.style.markers || (self.default_markers && line == LineKind::None);
            // An empty, labelled element carries the legend entry.
            let anchor = chart.draw_series(std::iter::empty::<Circle<(f64, f64), i32>>())?;
            if !s.name.is_empty() {
                let line_style = if line == LineKind::None {
                    TRANSPARENT.stroke_width(1)
                } else {
                    stroke
                };
                let marker_style = if markers {
                    color.filled()
                } else {
                    TRANSPARENT.filled()
                };
                anchor.label(s.name.as_str()).legend(move |(lx, ly)| {
                    EmptyElement::at((lx, ly))
                        + PathElement::new(vec![(0, 0), (24, 0)], line_style)
                        + Circle::new((12, 0), 4, marker_style)
                });
            }
            for seg in segments(&s.points, &x, &y) {
                match line {
                    LineKind::Solid => {
                        chart.draw_series(LineSeries::new(seg.iter().copied(), stroke))?;
                    }
                    LineKind::Dashed => {
                        chart.draw_series(DashedLineSeries::new(
                            seg.iter().copied(),
                            10,
                            6,
                            stroke,
                        ))?;
                    }
                    LineKind::None => {}
                }
                if markers {
                    chart.draw_series(
                        seg.iter()
                            .map(|&p| Circle::new(p, 4 + width / 2, color.filled())),
                    )?;
                }
            }
        }
        if self.series.iter().any(|s| !s.name.is_empty()) {
            chart
                .configure_series_labels()
                .position(legend_corner(self.series, &x, &y))
                .margin(12)
                .background_style(WHITE.mix(0.85))
                .border_style(RGBColor(120, 120, 120))
                .label_font(font(16))
                .draw()?;
        }
        Ok(())
    }
}

fn draw_title(area: &DrawingArea<BitMapBackend<'_>, Shift>, title: &str) -> Result<(), DrawErr> {
    let (w, h) = area.dim_in_pixel();
    area.draw_text(
        title,
        &font(24).pos(plotters::style::text_anchor::Pos::new(
            plotters::style::text_anchor::HPos::Center,
            plotters::style::text_anchor::VPos::Center,
        )),
        (i32_of(i64::from(w) / 2), i32_of(i64::from(h) / 2 + 2)),
    )?;
    Ok(())
}

/// Draws a line plot (e.g. V_b and reference vs time) with a legend to
/// `path` (PNG, [`DEFAULT_SIZE`], linear axes spanning the finite data).
pub fn plot_lines(
    path: impl AsRef<Path>,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
) -> Result<(), PlotError> {
    plot_lines_with(
        path,
        title,
        x_label,
        y_label,
        series,
        &FigureOptions::default(),
    )
}

/// [`plot_lines`] with a figure size and log axes.
pub fn plot_lines_with(
    path: impl AsRef<Path>,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
    opts: &FigureOptions,
) -> Result<(), PlotError> {
    let path = path.as_ref();
    let x = Axis::fit(series.iter(), |p| p.0, opts.x_log, 0.0);
    render_png(path, opts.size, |root| {
        let (title_area, body) = root.split_vertically(50);
        draw_title(&title_area, title)?;
        draw_panel(&body, x_label, y_label, series, x, opts.y_log, false)
    })
}

/// Draws a sweep figure to `path` (PNG, [`DEFAULT_SIZE`], linear axes):
/// one panel per entry of `panels` (e.g. MSE and PSNR vs scan time),
/// stacked vertically, sharing the x range and label. Series drawn with
/// [`LineKind::None`] get markers even if not asked for, so no point is
/// invisible.
pub fn plot_sweep(
    path: impl AsRef<Path>,
    title: &str,
    x_label: &str,
    panels: &[Panel],
) -> Result<(), PlotError> {
    plot_sweep_with(path, title, x_label, panels, &FigureOptions::default())
}

/// [`plot_sweep`] with a figure size and log axes (e.g.
/// [`FigureOptions::log_x`] for log-spaced scan times).
pub fn plot_sweep_with(
    path: impl AsRef<Path>,
    title: &str,
    x_label: &str,
    panels: &[Panel],
    opts: &FigureOptions,
) -> Result<(), PlotError> {
    let path = path.as_ref();
    let x = Axis::fit(
        panels.iter().flat_map(|p| p.series.iter()),
        |p| p.0,
        opts.x_log,
        0.04,
    );
    render_png(path, opts.size, |root| {
        let (title_area, body) = root.split_vertically(50);
        draw_title(&title_area, title)?;
        if panels.is_empty() {
            return draw_panel(&body, x_label, "", &[], x, opts.y_log, true);
        }
        let areas = body.split_evenly((panels.len(), 1));
        let last = panels.len() - 1;
        for (i, (panel, area)) in panels.iter().zip(&areas).enumerate() {
            // Only the bottom panel repeats the shared x label.
            let xl = if i == last { x_label } else { "" };
            let y_log = panel.y_log || opts.y_log;
            draw_panel(area, xl, &panel.y_label, &panel.series, x, y_log, true)?;
        }
        Ok(())
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn tick_labels() {
        assert_eq!(tick_label(3.0, 7.8, 9), "3");
        assert_eq!(tick_label(2.5, 5.0, 9), "2.5");
        assert_eq!(tick_label(-1e-17, 1.0, 10), "0.0");
        assert_eq!(tick_label(0.3000000000000001, 1.0, 10), "0.3");
        assert_eq!(tick_label(300.0, 600.0, 7), "300");
        assert_eq!(tick_label(-2.5, 10.0, 10), "\u{2212}2.5");
        assert_eq!(tick_label(0.00012, 1e-5, 10), "1.20e-4");
        assert_eq!(tick_label(2e7, 1e7, 10), "2.00e7");
        assert_eq!(nice_step(600.0, 7), 100.0);
        assert_eq!(nice_step(1.0, 10), 0.1);
        assert_eq!(nice_step(0.0, 10), 1.0);
        assert_eq!(nice_step(f64::NAN, 10), 1.0);
    }

    #[test]
    fn log_axis_ticks() {
        assert_eq!(log_ticks(0.107, 3.25), vec![0.2, 0.5, 1.0, 2.0]);
        assert_eq!(log_ticks(1e-3, 1e6), vec![1e-3, 1e-1, 10.0, 1e3, 1e5]);
        assert_eq!(log_ticks(20.0, 35.0), vec![20.0, 30.0]);
        assert_eq!(log_ticks(21.0, 22.0), vec![21.0, 22.0]);
        assert_eq!(
            log_minor_ticks(0.5, 3.0),
            vec![0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 2.0, 3.0]
        );
        assert_eq!(log_tick_label(0.5), "0.5");
        assert_eq!(log_tick_label(20.0), "20");
        assert_eq!(log_tick_label(1e-5), "1e-5");
    }

    #[test]
    fn ranges_never_degenerate() {
        assert_eq!(sane_range(0.0, 0.0), (-1.0, 1.0));
        let (lo, hi) = sane_range(2.0, 2.0);
        assert!(lo < 2.0 && hi > 2.0);
        assert_eq!(sane_range(3.0, 1.0), (1.0, 3.0));
        let (lo, hi) = sane_range(f64::MIN, f64::MAX);
        assert!(lo.is_finite() && hi.is_finite() && (hi - lo).is_finite());
    }

    #[test]
    fn colormaps() {
        assert_eq!(Colormap::Viridis.color(0.0), VIRIDIS[0]);
        assert_eq!(Colormap::Viridis.color(1.0), VIRIDIS[8]);
        assert_eq!(Colormap::Viridis.color(7.0), VIRIDIS[8]);
        assert_eq!(Colormap::Diverging.color(0.5), (247, 247, 247));
        assert_eq!(Colormap::Diverging.color(f64::NAN), NAN_COLOR);
        assert_eq!(Colormap::Diverging.color(-1.0), RDBU_R[0]);
    }

    #[test]
    fn si_scales() {
        assert_eq!(si_scale(0.012, "V"), (1e3, "mV".to_owned()));
        assert_eq!(si_scale(1.5, "V"), (1.0, "V".to_owned()));
        assert_eq!(si_scale(3e-7, "V").1, "nV");
        assert_eq!(si_scale(3e-6, "V").1, "µV");
        assert_eq!(si_scale(0.0, "V"), (1.0, "V".to_owned()));
        assert_eq!(si_scale(1e-30, "V").1, "fV");
    }
}
