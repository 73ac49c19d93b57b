//! A map looks the same in Gwyddion as in sqdm's PNG: the first scan line
//! at the top. Rendered by Gwyddion's own reader (`gwyddion-thumbnailer`,
//! Debian's `gwyddion`, which the test command installs), an asymmetric
//! map — its first third of lines high, the rest low — must show the high
//! rows at the top in both pictures, in the same proportion.

use std::path::PathBuf;
use std::process::Command;

use sqdm_host::io::Map2;

/// Rows of `png` (top first) whose middle pixel is "high" by `is_high`.
fn high_rows(png: &image::RgbImage, is_high: impl Fn(&image::Rgb<u8>) -> bool) -> Vec<bool> {
    let x = png.width() / 2;
    (0..png.height())
        .map(|y| is_high(png.get_pixel(x, y)))
        .collect()
}

/// The rows from the top while they are high, as a fraction of all rows,
/// and whether every row below is low.
fn top_fraction(rows: &[bool]) -> (f64, bool) {
    let top = rows.iter().take_while(|&&h| h).count();
    (
        top as f64 / rows.len() as f64,
        rows[top..].iter().all(|&h| !h),
    )
}

#[test]
fn gwyddion_draws_the_first_scan_line_at_the_top_as_the_png_does() {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("gwyddion-orientation");
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    let n = 24;
    let values = (0..n * n)
        .map(|i| if i / n < n / 3 { 1.0 } else { 0.0 })
        .collect();
    let m = Map2::new(n, n, values, 600e-10, 600e-10).unwrap();
    sqdm_host::sim::output::write_map_files(
        &d,
        "m",
        &m,
        "orientation",
        "",
        sqdm_host::io::Colormap::Viridis,
    )
    .unwrap();
    let thumbnail = d.join("gwyddion.png");
    let status = Command::new("gwyddion-thumbnailer")
        .args(["gnome2", "96"])
        .arg(d.join("m.gsf"))
        .arg(&thumbnail)
        .status()
        .expect("gwyddion-thumbnailer (Debian: apt-get install gwyddion) renders the .gsf");
    assert!(status.success(), "gwyddion-thumbnailer: {status}");

    // Gwyddion's default palette is grey: the high rows are the light ones.
    let gwy = image::open(&thumbnail).unwrap().to_rgb8();
    let light = |p: &image::Rgb<u8>| p.0.iter().map(|&c| u32::from(c)).sum::<u32>() > 3 * 128;
    let (gwy_top, gwy_rest_low) = top_fraction(&high_rows(&gwy, light));
    // sqdm's PNG: viridis' top colour is high. Its plot area is framed by
    // title and axes, so only the rows of the map itself are compared:
    // from the first high or low pixel to the last.
    let ours = image::open(d.join("m.png")).unwrap().to_rgb8();
    let near = |p: &image::Rgb<u8>, c: [i32; 3]| {
        p.0.iter()
            .zip(c)
            .all(|(&a, b)| (i32::from(a) - b).abs() < 30)
    };
    let x = ours.width() / 2;
    let rows: Vec<u32> = (0..ours.height())
        .filter(|&y| {
            near(ours.get_pixel(x, y), [253, 231, 37]) || near(ours.get_pixel(x, y), [68, 1, 84])
        })
        .collect();
    let ours_rows: Vec<bool> = (rows[0]..=*rows.last().unwrap())
        .map(|y| near(ours.get_pixel(x, y), [253, 231, 37]))
        .collect();
    let (ours_top, ours_rest_low) = top_fraction(&ours_rows);

    assert!(
        gwy_rest_low && ours_rest_low,
        "one band of high rows at the top in both"
    );
    assert!(
        (gwy_top - 1.0 / 3.0).abs() < 0.05,
        "Gwyddion: high rows {gwy_top:.3} of the height from the top"
    );
    assert!(
        (ours_top - 1.0 / 3.0).abs() < 0.05,
        "PNG: high rows {ours_top:.3} of the height from the top"
    );
}
