//! The rate–distortion view as files: `rd.csv` (one row per point), `rd_gaps.csv` (one row per
//! mesh and curve against the uniform one) and `rd.svg` (one panel per mesh, tokens against p2s
//! on log axes, one line per method). Written atomically, all made before the first is written.

use std::path::{Path, PathBuf};

use plotters::prelude::*;

use p2v_core::io::{create_folder, write_atomic};
use p2v_core::{Error, ErrorKind, Result};

use crate::rd::{Method, RdCurves};

/// The files [`write_rd`] writes, in order.
pub const RD_FILES: [&str; 3] = ["rd.csv", "rd_gaps.csv", "rd.svg"];

const FONT: &str = "sans-serif";
const PANEL: (u32, u32) = (520, 420);
const COLUMNS: usize = 3;

fn color(m: Method) -> RGBColor {
    match m {
        Method::Uniform => RGBColor(0xd6, 0x27, 0x28),
        Method::Budgeted => RGBColor(0x2c, 0xa0, 0x2c),
        Method::Shares => RGBColor(0x1f, 0x77, 0xb4),
    }
}

fn csv_error(e: impl std::fmt::Display) -> Error {
    Error::options(format!("cannot write CSV: {e}"))
}

fn draw_error(e: impl std::fmt::Display) -> Error {
    Error::new(ErrorKind::Io, format!("cannot draw rd.svg: {e}"))
}

fn points_csv(curves: &[RdCurves]) -> Result<Vec<u8>> {
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record([
        "mesh",
        "method",
        "setting",
        "tokens",
        "p2s_mean_e3",
        "watertight",
        "encode_s",
    ])
    .map_err(csv_error)?;
    for c in curves {
        for p in &c.points {
            w.write_record([
                c.mesh.clone(),
                p.method.label().to_string(),
                p.setting.clone(),
                p.tokens.to_string(),
                p.p2s_e3.to_string(),
                p.watertight.to_string(),
                p.encode_seconds.to_string(),
            ])
            .map_err(csv_error)?;
        }
    }
    w.into_inner().map_err(csv_error)
}

fn gaps_csv(curves: &[RdCurves]) -> Result<Vec<u8>> {
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record(["mesh", "method", "area_log10", "width_log10", "mean_p2s_ratio"])
        .map_err(csv_error)?;
    for c in curves {
        for g in &c.gaps {
            w.write_record([
                c.mesh.clone(),
                g.method.label().to_string(),
                g.area.to_string(),
                g.width.to_string(),
                g.mean_ratio.to_string(),
            ])
            .map_err(csv_error)?;
        }
    }
    w.into_inner().map_err(csv_error)
}

/// `x` with two significant digits and a k/M suffix.
fn count_label(x: f64) -> String {
    let (v, suffix) = if x >= 1e6 {
        (x / 1e6, "M")
    } else if x >= 1e3 {
        (x / 1e3, "k")
    } else {
        (x, "")
    };
    let digits = if v >= 10.0 { 0 } else { 1 };
    format!("{v:.digits$}{suffix}")
}

fn svg(curves: &[RdCurves]) -> Result<String> {
    let mut out = String::new();
    {
        let n = curves.len().max(1);
        let (cols, rows) = (n.min(COLUMNS), n.div_ceil(COLUMNS));
        let size = (PANEL.0 * cols as u32, PANEL.1 * rows as u32);
        let root = SVGBackend::with_string(&mut out, size).into_drawing_area();
        root.fill(&WHITE).map_err(draw_error)?;
        let panels = root.split_evenly((rows, cols));
        for (c, area) in curves.iter().zip(&panels) {
            let xy: Vec<(f64, f64)> = c
                .points
                .iter()
                .filter(|p| p.tokens > 0 && p.p2s_e3 > 0.0)
                .map(|p| ((p.tokens as f64).log10(), p.p2s_e3.log10()))
                .collect();
            let span = |f: fn(&(f64, f64)) -> f64| {
                let (lo, hi) = xy
                    .iter()
                    .map(f)
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)));
                if lo.is_finite() { (lo - 0.08, hi + 0.08) } else { (0.0, 1.0) }
            };
            let ((x0, x1), (y0, y1)) = (span(|p| p.0), span(|p| p.1));
            let title = match c.gaps.iter().find(|g| g.method == Method::Budgeted) {
                Some(g) if g.width > 0.0 => {
                    format!("{}: budget/uniform p2s ×{:.2}", c.mesh, g.mean_ratio)
                }
                _ => c.mesh.clone(),
            };
            let mut chart = ChartBuilder::on(area)
                .caption(title, (FONT, 16))
                .margin(10)
                .x_label_area_size(36)
                .y_label_area_size(56)
                .build_cartesian_2d(x0..x1, y0..y1)
                .map_err(draw_error)?;
            chart
                .configure_mesh()
                .x_desc("tokens (log)")
                .y_desc("p2s mean ×10³ (log)")
                .x_labels(5)
                .y_labels(6)
                .x_label_formatter(&|x| count_label(10f64.powf(*x)))
                .y_label_formatter(&|y| format!("{:.3}", 10f64.powf(*y)))
                .max_light_lines(1)
                .label_style((FONT, 11))
                .draw()
                .map_err(draw_error)?;
            for m in [Method::Uniform, Method::Budgeted, Method::Shares] {
                let mut pts: Vec<(f64, f64)> = c
                    .points
                    .iter()
                    .filter(|p| p.method == m && p.tokens > 0 && p.p2s_e3 > 0.0)
                    .map(|p| ((p.tokens as f64).log10(), p.p2s_e3.log10()))
                    .collect();
                if pts.is_empty() {
                    continue;
                }
                pts.sort_by(|a, b| a.0.total_cmp(&b.0));
                let style = color(m);
                chart
                    .draw_series(LineSeries::new(pts.clone(), style.stroke_width(2)))
                    .map_err(draw_error)?
                    .label(m.label())
                    .legend(move |(x, y)| {
                        PathElement::new([(x, y), (x + 16, y)], style.stroke_width(2))
                    });
                chart
                    .draw_series(pts.into_iter().map(|p| Circle::new(p, 4, style.filled())))
                    .map_err(draw_error)?;
            }
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .label_font((FONT, 11))
                .position(SeriesLabelPosition::UpperRight)
                .draw()
                .map_err(draw_error)?;
        }
        root.present().map_err(draw_error)?;
    }
    Ok(out)
}

/// Writes [`RD_FILES`] into `dir` (created if missing) and returns their paths.
pub fn write_rd(curves: &[RdCurves], dir: &Path) -> Result<Vec<PathBuf>> {
    let contents = [points_csv(curves)?, gaps_csv(curves)?, svg(curves)?.into_bytes()];
    create_folder(dir)?;
    let mut written = Vec::new();
    for (name, bytes) in RD_FILES.iter().zip(&contents) {
        let path = dir.join(name);
        write_atomic(&path, |w| w.write_all(bytes).map_err(|e| Error::io(&path, e)))?;
        written.push(path);
    }
    Ok(written)
}
