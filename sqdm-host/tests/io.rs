//! Integration tests for `sqdm_host::io`: files on disk, checked with
//! independent minimal parsers written here.
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

use std::collections::BTreeSet;
use std::path::PathBuf;

use sqdm_host::io::gsf::{encode_gsf, gsf_padding};
use sqdm_host::io::npy::{write_npy_with, NpyDtype};
use sqdm_host::io::plot::{render_map_rgb, si_scale, NAN_COLOR};
use sqdm_host::io::*;

const L: f64 = SCAN_SIZE_M;

fn out_dir() -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("io-tests");
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A 200×200 test map: a few "islands" (Gaussian bumps) in volts.
fn island_map() -> Map2 {
    let n = 200;
    Map2::from_fn(n, n, L, L, |x, y| {
        let (xa, ya) = (x as f64 * 3.0, y as f64 * 3.0); // Å
        let bump = |cx: f64, cy: f64, r: f64, a: f64| {
            a * (-((xa - cx).powi(2) + (ya - cy).powi(2)) / (2.0 * r * r)).exp()
        };
        -0.020 + bump(180.0, 200.0, 60.0, 0.012) + bump(420.0, 380.0, 80.0, 0.018)
            - bump(450.0, 120.0, 40.0, 0.006)
    })
    .unwrap()
}

// ---------------------------------------------------------------- GSF

struct ParsedGsf {
    fields: Vec<(String, String)>,
    nuls: usize,
    data_offset: usize,
    data: Vec<f32>,
}

/// Minimal independent GSF parser: magic line, `Key = value` lines up to the
/// first NUL, then NULs up to the data, whose length follows from XRes×YRes.
fn parse_gsf_independently(bytes: &[u8]) -> ParsedGsf {
    let magic = b"Gwyddion Simple Field 1.0\n";
    assert_eq!(&bytes[..magic.len()], magic);
    let header_end = bytes.iter().position(|&b| b == 0).unwrap();
    let header = std::str::from_utf8(&bytes[magic.len()..header_end]).unwrap();
    assert!(header.ends_with('\n'), "every header line ends with \\n");
    let fields: Vec<(String, String)> = header
        .lines()
        .map(|l| {
            let (k, v) = l.split_once(" = ").expect("Key = value");
            (k.to_owned(), v.to_owned())
        })
        .collect();
    let get = |k: &str| fields.iter().find(|(key, _)| key == k).unwrap().1.clone();
    let n: usize = get("XRes").parse::<usize>().unwrap() * get("YRes").parse::<usize>().unwrap();
    let data_offset = bytes.len() - 4 * n;
    let pad = &bytes[header_end..data_offset];
    assert!(pad.iter().all(|&b| b == 0), "padding is NULs only");
    let data = bytes[data_offset..]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    ParsedGsf {
        fields,
        nuls: pad.len(),
        data_offset,
        data,
    }
}

#[test]
fn gsf_padding_rule_for_every_count() {
    let m = Map2::from_fn(3, 2, L, L, |x, y| 1.0 + x as f64 + 10.0 * y as f64).unwrap();
    let mut seen = BTreeSet::new();
    for len in 1..=8 {
        let title = "T".repeat(len);
        let path = out_dir().join(format!("pad{len}.gsf"));
        write_gsf(&path, &m, &GsfMeta::titled(title.clone())).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let g = parse_gsf_independently(&bytes);
        assert!((1..=4).contains(&g.nuls), "{} NULs", g.nuls);
        assert_eq!(g.data_offset % 4, 0);
        seen.insert(g.nuls);
        let get = |k: &str| g.fields.iter().find(|(key, _)| key == k).unwrap().1.clone();
        assert_eq!(get("XRes"), "3");
        assert_eq!(get("YRes"), "2");
        assert_eq!(get("XReal").parse::<f64>().unwrap(), L);
        assert_eq!(get("YReal").parse::<f64>().unwrap(), L);
        assert_eq!(get("XYUnits"), "m");
        assert_eq!(get("ZUnits"), "V");
        assert_eq!(get("Title"), title);
        assert_eq!(g.data, vec![1.0, 2.0, 3.0, 11.0, 12.0, 13.0]);
        // And our own reader agrees.
        let back = read_gsf(&path).unwrap();
        assert_eq!(back.map, m);
        assert_eq!(back.meta.title.as_deref(), Some(title.as_str()));
    }
    assert_eq!(seen, BTreeSet::from([1, 2, 3, 4]));
    assert_eq!(gsf_padding(8), 4);
    assert_eq!(gsf_padding(9), 3);
}

#[test]
fn gsf_without_title_and_large_map() {
    let m = island_map();
    let b = encode_gsf(&m, &GsfMeta::default());
    let g = parse_gsf_independently(&b);
    assert!(g.fields.iter().all(|(k, _)| k != "Title"));
    assert_eq!(g.data.len(), 200 * 200);
    for (a, b) in g.data.iter().zip(m.data()) {
        assert_eq!(*a, *b as f32);
    }
}

// ---------------------------------------------------------------- CSV / NPY files

#[test]
fn csv_file_round_trip_and_error_names_file() {
    let m = island_map();
    let path = out_dir().join("island.csv");
    write_csv(&path, &m).unwrap();
    assert_eq!(read_csv(&path, L, L).unwrap(), m);

    let bad = out_dir().join("island_vneg.csv");
    let mut text = "0.1,0.2,0.3,0.4\n".repeat(16);
    text.push_str("0.1,0.2,0.3,abc\n");
    std::fs::write(&bad, text).unwrap();
    let e = read_csv(&bad, L, L).unwrap_err();
    assert_eq!(
        e.to_string(),
        format!("{}:17:4: \"abc\" is not a number", bad.display())
    );
}

#[test]
fn npy_file_round_trip() {
    let m = island_map();
    let path = out_dir().join("island.npy");
    write_npy(&path, &m).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    assert_eq!(&bytes[..8], b"\x93NUMPY\x01\x00");
    assert_eq!(bytes.len(), 128 + 200 * 200 * 8);
    assert_eq!(read_npy(&path, L, L).unwrap(), m);

    let p4 = out_dir().join("island_f4.npy");
    write_npy_with(&p4, &m, NpyDtype::F4Be).unwrap();
    let back = read_npy(&p4, L, L).unwrap();
    for (a, b) in back.data().iter().zip(m.data()) {
        assert_eq!(*a, f64::from(*b as f32));
    }
    let e = read_npy(out_dir().join("island.csv"), L, L);
    if let Err(e) = e {
        assert!(e.to_string().contains("island.csv"), "{e}");
    }
}

// ---------------------------------------------------------------- PNG

/// Checks the PNG signature and IHDR, returns (width, height).
fn png_size(path: &std::path::Path) -> (u32, u32) {
    let b = std::fs::read(path).unwrap();
    assert_eq!(&b[..8], b"\x89PNG\r\n\x1a\n", "PNG signature");
    assert_eq!(&b[8..12], &13u32.to_be_bytes(), "IHDR length");
    assert_eq!(&b[12..16], b"IHDR");
    let w = u32::from_be_bytes(b[16..20].try_into().unwrap());
    let h = u32::from_be_bytes(b[20..24].try_into().unwrap());
    // And it decodes.
    let img = image::open(path).unwrap();
    assert_eq!((img.width(), img.height()), (w, h));
    (w, h)
}

#[test]
fn heat_maps_are_written() {
    let m = island_map();
    let (scale, unit) = si_scale(m.max_abs().unwrap(), "V");
    assert_eq!((scale, unit.as_str()), (1e3, "mV"));
    let p = out_dir().join("island_vb.png");
    let opts = MapPlot::new(
        "Island map: V_b",
        format!("V_b ({unit})"),
        Colormap::Viridis,
    )
    .z_scale(scale);
    render_map_with(&m, &p, &opts).unwrap();
    assert_eq!(png_size(&p), (800, 700));

    // Error image with NaNs, diverging colour map.
    let mut err = m.map_values(|v| (v + 0.015) * 0.3);
    for x in 50..80 {
        err.set(x, 150, f64::NAN);
    }
    let p = out_dir().join("island_err.png");
    render_map_with(
        &err,
        &p,
        &MapPlot::new("Error: V_b − V_ref", "ΔV_b (mV)", Colormap::Diverging).z_scale(1e3),
    )
    .unwrap();
    assert_eq!(png_size(&p), (800, 700));
}

#[test]
fn constant_and_nan_maps_do_not_divide_by_zero() {
    for (name, v) in [
        ("zero", 0.0),
        ("const", 0.0123),
        ("nan", f64::NAN),
        ("neg", -5.0),
    ] {
        let m = Map2::filled(20, 20, v, L, L).unwrap();
        for cmap in [Colormap::Viridis, Colormap::Diverging] {
            let p = out_dir().join(format!("const_{name}_{cmap:?}.png"));
            render_map(&m, &p, "constant", "V", cmap).unwrap();
            assert_eq!(png_size(&p), (800, 700));
        }
    }
}

#[test]
fn nan_pixels_use_the_neutral_colour() {
    let m = Map2::filled(4, 4, f64::NAN, L, L).unwrap();
    let opts = MapPlot::new("all NaN", "V", Colormap::Viridis);
    let rgb = render_map_rgb(&m, std::path::Path::new("mem.png"), &opts).unwrap();
    let (w, h) = opts.size;
    assert_eq!(rgb.len(), (w * h * 3) as usize);
    let count = rgb
        .chunks_exact(3)
        .filter(|p| (p[0], p[1], p[2]) == NAN_COLOR)
        .count();
    // Most of the square plot area (about 500×500 px) is NaN grey.
    assert!(count > 200_000, "{count} grey pixels");

    // A map with one finite value is drawn in the colour-map's colours.
    let m = Map2::from_fn(2, 1, L, L, |x, _| x as f64).unwrap();
    let rgb = render_map_rgb(&m, std::path::Path::new("mem.png"), &opts).unwrap();
    let yellow = rgb
        .chunks_exact(3)
        .filter(|p| (p[0], p[1], p[2]) == (253, 231, 37))
        .count();
    assert!(yellow > 50_000, "{yellow} yellow pixels");
}

#[test]
fn bad_options_are_errors() {
    let m = Map2::filled(2, 2, 1.0, L, L).unwrap();
    let p = out_dir().join("bad.png");
    let e = render_map_with(
        &m,
        &p,
        &MapPlot::new("t", "V", Colormap::Viridis).z_range(1.0, 1.0),
    );
    assert!(matches!(e, Err(PlotError::BadRange { .. })));
    let e = render_map_with(
        &m,
        &p,
        &MapPlot::new("t", "V", Colormap::Viridis).z_scale(0.0),
    );
    assert!(matches!(e, Err(PlotError::BadScale { .. })));
    let mut o = MapPlot::new("t", "V", Colormap::Viridis);
    o.size = (10, 10);
    assert!(matches!(
        render_map_with(&m, &p, &o),
        Err(PlotError::BadSize { .. })
    ));
    let e = render_map(&m, "/nonexistent/dir/x.png", "t", "V", Colormap::Viridis).unwrap_err();
    assert!(e.to_string().starts_with("/nonexistent/dir/x.png: "), "{e}");
}

#[test]
fn line_plots_are_written() {
    let t: Vec<f64> = (0..400).map(|i| i as f64 * 0.5).collect();
    let reference: Vec<(f64, f64)> = t
        .iter()
        .map(|&t| (t, -20.0 + 8.0 * (t / 30.0).sin()))
        .collect();
    let mut vb: Vec<(f64, f64)> = t
        .iter()
        .map(|&t| {
            (
                t,
                -20.0 + 8.0 * ((t - 3.0) / 30.0).sin() + 0.6 * (t * 1.7).sin(),
            )
        })
        .collect();
    vb[100].1 = f64::NAN; // a gap, not a panic
    let p = out_dir().join("vb_time.png");
    plot_lines(
        &p,
        "Tracking: V_b vs reference",
        "time (ms)",
        "voltage (mV)",
        &[
            Series::new("V_b", vb),
            Series::new("reference", reference).with_style(SeriesStyle::dashed()),
        ],
    )
    .unwrap();
    assert_eq!(png_size(&p), (800, 700));

    // Degenerate inputs: no series, empty series, constant series.
    let p = out_dir().join("lines_empty.png");
    plot_lines(&p, "empty", "x", "y", &[]).unwrap();
    plot_lines(&p, "empty", "x", "y", &[Series::new("none", vec![])]).unwrap();
    plot_lines(
        &p,
        "const",
        "x",
        "y",
        &[Series::new(
            "c",
            vec![(1.0, 2.0), (1.0, 2.0), (f64::NAN, f64::INFINITY)],
        )],
    )
    .unwrap();
    assert_eq!(png_size(&p), (800, 700));
}

#[test]
fn sweep_plots_are_written() {
    let times = [0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0];
    let mse: Vec<(f64, f64)> = times.iter().map(|&t| (t, 4.0 / (1.0 + t) + 0.05)).collect();
    let psnr: Vec<(f64, f64)> = mse
        .iter()
        .map(|&(t, m)| (t, 10.0 * (400.0 / m).log10()))
        .collect();
    let panels = [
        Panel::new(
            "MSE (mV²)",
            vec![Series::new("MSE", mse).with_style(SeriesStyle::line_markers())],
        ),
        Panel::new(
            "PSNR (dB)",
            vec![Series::new("PSNR", psnr)
                .with_style(SeriesStyle::markers().with_color(214, 39, 40))],
        ),
    ];
    let p = out_dir().join("sweep.png");
    plot_sweep(&p, "Scan-time sweep", "scan time per map (s)", &panels).unwrap();
    assert_eq!(png_size(&p), (800, 700));
    // Log x, log y on the MSE panel; a non-positive x is skipped, not a panic.
    let mut log_panels = panels.clone();
    log_panels[0].y_log = true;
    log_panels[1].series[0].points.push((0.0, 30.0));
    let p = out_dir().join("sweep_log.png");
    plot_sweep_with(
        &p,
        "Scan-time sweep (log)",
        "scan time per map (s)",
        &log_panels,
        &FigureOptions::log_x(),
    )
    .unwrap();
    assert_eq!(png_size(&p), (800, 700));
    let p = out_dir().join("sweep_empty.png");
    plot_sweep(&p, "nothing", "x", &[]).unwrap();
    assert_eq!(png_size(&p), (800, 700));
}
