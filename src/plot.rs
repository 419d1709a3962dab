//! PNG figures in the layout of the paper: master/slave positions, master/slave forces, the
//! slave control signal (Figs 11–18), and the hysteresis loop without and with compensation
//! (Figs 4–5). Text is drawn with a TrueType font found on the system (DejaVu Sans by default,
//! `TELEOP_FONT` to choose another).

use std::path::Path;
use std::sync::OnceLock;

use plotters::prelude::*;

use teleop_common::exit::{CliError, CliResult};

/// One line of a panel: legend, colour, points.
pub struct Series<'a> {
    pub label: &'a str,
    pub color: RGBColor,
    pub points: Vec<(f64, f64)>,
}

/// One panel: title, axis labels, lines.
pub struct Panel<'a> {
    pub title: &'a str,
    pub x_label: &'a str,
    pub y_label: &'a str,
    pub series: Vec<Series<'a>>,
}

const FONT_PATHS: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/Library/Fonts/Arial.ttf",
];

/// Registers a font with plotters once per process.
fn ensure_font() -> CliResult {
    static FONT: OnceLock<Result<(), String>> = OnceLock::new();
    FONT.get_or_init(|| {
        let candidates: Vec<String> = std::env::var("TELEOP_FONT")
            .into_iter()
            .chain(FONT_PATHS.iter().map(|s| s.to_string()))
            .collect();
        for path in &candidates {
            if let Ok(bytes) = std::fs::read(path) {
                // plotters keeps a 'static reference to the font for the life of the process.
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return Ok(());
                }
            }
        }
        Err("no TrueType font found for plot text (install fonts-dejavu-core, or set TELEOP_FONT to a .ttf file)".into())
    })
    .clone()
    .map_err(CliError::failure)
}

fn bounds(series: &[Series]) -> ((f64, f64), (f64, f64)) {
    let mut xr = (f64::INFINITY, f64::NEG_INFINITY);
    let mut yr = (f64::INFINITY, f64::NEG_INFINITY);
    for s in series {
        for &(x, y) in &s.points {
            if x.is_finite() && y.is_finite() {
                xr = (xr.0.min(x), xr.1.max(x));
                yr = (yr.0.min(y), yr.1.max(y));
            }
        }
    }
    let widen = |(lo, hi): (f64, f64)| {
        if !lo.is_finite() {
            (0.0, 1.0)
        } else if hi - lo < 1e-12 {
            (lo - 0.5, hi + 0.5)
        } else {
            let pad = 0.05 * (hi - lo);
            (lo - pad, hi + pad)
        }
    };
    (widen(xr), widen(yr))
}

/// Refuses a figure path `write_png` cannot write, before any work: the figure is a PNG, so
/// the name must end in `.png`, and it is staged and renamed into place, so the target must be
/// a regular file or not exist yet (not a device or a FIFO).
pub fn check_png_path(flag: &str, path: &Path) -> CliResult {
    let bad = |why: &str| CliError::bad_input(format!("{flag} {}: {why}", path.display()));
    let png = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("png"));
    if !png {
        return Err(bad("figures are PNG only: give a name ending in .png"));
    }
    match std::fs::metadata(path) {
        Ok(m) if !m.is_file() => Err(bad(
            "not a regular file (a PNG is written to a temporary file and renamed into place)",
        )),
        _ => Ok(()),
    }
}

/// Draws the panels in a grid of `cols` columns into a PNG of `width × height` pixels,
/// written atomically (a temporary file renamed over the target).
pub fn write_png(path: &Path, panels: &[Panel], cols: usize, width: u32, height: u32) -> CliResult {
    ensure_font()?;
    let tmp = crate::cli::io::Staged::new(path, ".png")?;
    let draw_err =
        |e: String| CliError::failure(format!("{}: drawing failed: {e}", path.display()));
    {
        let root = BitMapBackend::new(tmp.path(), (width, height)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| draw_err(e.to_string()))?;
        let rows = panels.len().div_ceil(cols.max(1));
        let areas = root.split_evenly((rows, cols.max(1)));
        for (panel, area) in panels.iter().zip(areas.iter()) {
            let ((x0, x1), (y0, y1)) = bounds(&panel.series);
            let mut chart = ChartBuilder::on(area)
                .caption(panel.title, ("sans-serif", 18))
                .margin(10)
                .x_label_area_size(36)
                .y_label_area_size(60)
                .build_cartesian_2d(x0..x1, y0..y1)
                .map_err(|e| draw_err(e.to_string()))?;
            chart
                .configure_mesh()
                .x_desc(panel.x_label)
                .y_desc(panel.y_label)
                .label_style(("sans-serif", 13))
                .draw()
                .map_err(|e| draw_err(e.to_string()))?;
            for s in &panel.series {
                let color = s.color;
                chart
                    .draw_series(LineSeries::new(
                        s.points.iter().copied(),
                        color.stroke_width(2),
                    ))
                    .map_err(|e| draw_err(e.to_string()))?
                    .label(s.label)
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                    });
            }
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .label_font(("sans-serif", 13))
                .draw()
                .map_err(|e| draw_err(e.to_string()))?;
        }
        root.present().map_err(|e| draw_err(e.to_string()))?;
    }
    tmp.commit()
}

/// Keeps at most `n` points of a long series (every k-th), for readable, small PNGs.
pub fn thin(points: Vec<(f64, f64)>, n: usize) -> Vec<(f64, f64)> {
    let step = points.len().div_ceil(n.max(1)).max(1);
    points.into_iter().step_by(step).collect()
}

pub const BLUE_: RGBColor = RGBColor(31, 119, 180);
pub const ORANGE_: RGBColor = RGBColor(255, 127, 14);
pub const GREEN_: RGBColor = RGBColor(44, 160, 44);
pub const RED_: RGBColor = RGBColor(214, 39, 40);
