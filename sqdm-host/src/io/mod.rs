//! File input/output for maps and figures.
//!
//! - [`map`]: [`Map2`], the in-memory 2-D map (row = scan line, column = x
//!   pixel) with its physical size.
//! - [`csv`]: dip maps as CSV text (volts, no header), with errors that name
//!   `file:line:column`.
//! - [`npy`]: NumPy `.npy` 2-D float arrays.
//! - [`gsf`]: Gwyddion Simple Field files (for Gwyddion).
//! - [`plot`]: PNG heat maps with colour bar, line plots and sweep plots.
//! - [`spectrum`]: Δf(Vb) spectra from Nanonis `.dat`, Createc `.VERT`
//!   and CSV files, the format recognised from the content.
//! - [`grid3ds`]: Nanonis grid spectroscopy (`.3ds`), read and written.
//!
//! Every reader takes the source name for its error messages and never
//! panics on malformed input; every error type implements
//! [`std::error::Error`].

pub mod csv;
pub mod grid3ds;
pub mod gsf;
pub mod map;
pub mod npy;
pub mod plot;
pub mod spectrum;

pub use csv::{read_csv, write_csv, CsvError};
pub use grid3ds::{read_3ds, write_3ds, Grid3ds};
pub use gsf::{read_gsf, write_gsf, GsfError, GsfFile, GsfMeta};
pub use map::{Map2, MapError};
pub use npy::{read_npy, write_npy, NpyDtype, NpyError};
pub use plot::{
    plot_lines, plot_lines_with, plot_sweep, plot_sweep_with, render_map, render_map_with,
    Colormap, FigureOptions, LineKind, MapPlot, Panel, PlotError, Series, SeriesStyle,
};
pub use spectrum::{
    read_spectrum, SpectrumData, SpectrumError, SpectrumFormat, SpectrumMeta, SpectrumOptions,
};

/// Side of the square scan area simulated by the host: 600 Å, in metres.
pub const SCAN_SIZE_M: f64 = 600e-10;
