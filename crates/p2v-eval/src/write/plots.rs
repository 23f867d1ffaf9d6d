//! SVG plots with `plotters` (SVG backend only; text is left to the viewer's fonts):
//! - `tradeoff.svg` (the paper's figure 5): mean primitives per mesh (log) against mean p2s,
//!   CD-L1 and F-score, one marker per preset — pivot presets red diamonds joined in resolution
//!   order (plain resolution scaling), grid-SDF blue circles, pyramids green squares — with the
//!   sampling floor as a grey line on the CD and F panels;
//! - `artifacts.svg` (its figure 10): TopoC, HighCurv and either, in percent of the active
//!   voxels pooled over the meshes, against the resolution (log).
//!
//! Log axes are drawn as linear axes over the logarithm with labels in the original units:
//! plotters' own log axis labels every minor tick, which crowds them.

use plotters::coord::Shift;
use plotters::prelude::*;

use p2v_core::{Error, ErrorKind, Result};

use crate::aggregate::PresetSummary;
use crate::dataset::DatasetReport;
use crate::preset::PresetKind;

const FONT: &str = "sans-serif";
const MARKER: i32 = 6;
const PIVOT: RGBColor = RGBColor(0xd6, 0x27, 0x28);
const GRID_SDF: RGBColor = RGBColor(0x1f, 0x77, 0xb4);
const PYRAMID: RGBColor = RGBColor(0x2c, 0xa0, 0x2c);
const FLOOR: RGBColor = RGBColor(0x99, 0x99, 0x99);

fn draw_error(what: &str, e: impl std::fmt::Display) -> Error {
    Error::new(ErrorKind::Io, format!("cannot draw {what}: {e}"))
}

/// `lo..hi` widened by `pad` of its span on both sides, and made non-empty.
fn padded(lo: f64, hi: f64, pad: f64) -> std::ops::Range<f64> {
    let span = if hi > lo { hi - lo } else { lo.abs().max(1e-6) };
    (lo - pad * span)..(hi + pad * span)
}

fn color(kind: PresetKind) -> RGBColor {
    match kind {
        PresetKind::Pivot => PIVOT,
        PresetKind::GridSdf => GRID_SDF,
        PresetKind::Pyramid => PYRAMID,
    }
}

/// `x` with two significant digits and a k/M suffix: the labels of a log axis.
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

/// The x coordinate of a preset: log10 of its primitives. The axis is drawn linear in this
/// coordinate with labels in counts, which keeps the labels readable where plotters' log axis
/// crowds them.
fn log_tokens(s: &PresetSummary) -> f64 {
    s.tokens.max(1.0).log10()
}

/// One panel of the trade-off figure; the legend goes where the better values are not.
fn tradeoff_panel(
    area: &DrawingArea<SVGBackend<'_>, Shift>,
    summary: &[PresetSummary],
    title: &str,
    metric: fn(&PresetSummary) -> f64,
    floor: Option<f64>,
    higher_is_better: bool,
) -> Result<()> {
    let err = |e| draw_error(title, e);
    let (x_lo, x_hi) = summary
        .iter()
        .map(log_tokens)
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| (lo.min(x), hi.max(x)));
    let x_range = padded(x_lo, x_hi, 0.2);
    let ys: Vec<f64> = summary.iter().map(metric).chain(floor).collect();
    let (y_lo, y_hi) =
        ys.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &y| (lo.min(y), hi.max(y)));
    let mut chart = ChartBuilder::on(area)
        .caption(title, (FONT, 18))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(64)
        .build_cartesian_2d(x_range.clone(), padded(y_lo, y_hi, 0.15))
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("primitives per mesh (log scale)")
        .y_desc(title)
        .x_labels(6)
        .x_label_formatter(&|x| count_label(10f64.powf(*x)))
        .max_light_lines(2)
        .label_style((FONT, 12))
        .draw()
        .map_err(err)?;
    if let Some(f) = floor {
        chart
            .draw_series(LineSeries::new(
                [(x_range.start, f), (x_range.end, f)],
                FLOOR.stroke_width(2),
            ))
            .map_err(err)?
            .label("sampling floor")
            .legend(|(x, y)| PathElement::new([(x, y), (x + 16, y)], FLOOR.stroke_width(2)));
    }
    let mut pivots: Vec<&PresetSummary> =
        summary.iter().filter(|s| s.kind == PresetKind::Pivot).collect();
    pivots.sort_by_key(|s| s.res);
    chart
        .draw_series(LineSeries::new(pivots.iter().map(|s| (log_tokens(s), metric(s))), PIVOT))
        .map_err(err)?;
    for kind in [PresetKind::Pivot, PresetKind::GridSdf, PresetKind::Pyramid] {
        let of_kind: Vec<((f64, f64), String)> = summary
            .iter()
            .filter(|s| s.kind == kind)
            .map(|s| ((log_tokens(s), metric(s)), s.preset.clone()))
            .collect();
        if of_kind.is_empty() {
            continue;
        }
        let style = color(kind).filled();
        let label = |name: &String| Text::new(name.clone(), (MARKER + 2, -MARKER - 10), (FONT, 12));
        // One series per marker shape: plotters draws a series of one element type.
        let drawn = match kind {
            PresetKind::Pivot => chart.draw_series(of_kind.iter().map(|(at, name)| {
                EmptyElement::at(*at)
                    + Polygon::new(
                        vec![(0, -MARKER), (MARKER, 0), (0, MARKER), (-MARKER, 0)],
                        style,
                    )
                    + label(name)
            })),
            PresetKind::GridSdf => chart.draw_series(of_kind.iter().map(|(at, name)| {
                EmptyElement::at(*at) + Circle::new((0, 0), MARKER - 1, style) + label(name)
            })),
            PresetKind::Pyramid => chart.draw_series(of_kind.iter().map(|(at, name)| {
                EmptyElement::at(*at)
                    + Rectangle::new([(1 - MARKER, 1 - MARKER), (MARKER - 1, MARKER - 1)], style)
                    + label(name)
            })),
        };
        drawn
            .map_err(err)?
            .label(kind.label())
            .legend(move |(x, y)| Circle::new((x + 8, y), MARKER - 1, color(kind).filled()));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font((FONT, 12))
        .position(if higher_is_better {
            SeriesLabelPosition::LowerRight
        } else {
            SeriesLabelPosition::UpperRight
        })
        .draw()
        .map_err(err)?;
    Ok(())
}

/// `tradeoff.svg`.
pub fn tradeoff(report: &DatasetReport) -> Result<String> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (1500, 480)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| draw_error("tradeoff.svg", e))?;
        let panels = root.split_evenly((1, 3));
        let s = &report.summary;
        if s.is_empty() {
            root.draw(&Text::new("no preset ran on any mesh", (40, 40), (FONT, 18)))
                .map_err(|e| draw_error("tradeoff.svg", e))?;
        } else {
            let floor_cd = s.iter().map(|p| p.floor_cd_l1_e3).sum::<f64>() / s.len() as f64;
            let floor_f = s.iter().map(|p| p.floor_f).sum::<f64>() / s.len() as f64;
            let tau = report.options.metrics.taus.first().copied().unwrap_or_default();
            tradeoff_panel(&panels[0], s, "p2s mean ×10³ ↓", |p| p.p2s_mean_e3, None, false)?;
            tradeoff_panel(&panels[1], s, "CD-L1 ×10³ ↓", |p| p.cd_l1_e3, Some(floor_cd), false)?;
            let f_title = format!("F-score@{tau} ↑");
            tradeoff_panel(
                &panels[2],
                s,
                &f_title,
                |p| p.fscores.first().copied().unwrap_or_default(),
                Some(floor_f),
                true,
            )?;
        }
        root.present().map_err(|e| draw_error("tradeoff.svg", e))?;
    }
    Ok(svg)
}

/// `artifacts.svg`.
pub fn artifacts(report: &DatasetReport) -> Result<String> {
    let err = |e| draw_error("artifacts.svg", e);
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (720, 480)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let a = &report.artifacts;
        if a.is_empty() || a.iter().all(|s| s.meshes == 0) {
            root.draw(&Text::new("no diagnostics", (40, 40), (FONT, 18))).map_err(err)?;
        } else {
            // x = log2(resolution), drawn linear with the resolutions as labels.
            let log_res = |s: &crate::aggregate::ArtifactSummary| f64::from(s.res).log2();
            let r_lo = a.iter().map(log_res).fold(f64::INFINITY, f64::min);
            let r_hi = a.iter().map(log_res).fold(f64::NEG_INFINITY, f64::max);
            let y_hi = a.iter().map(|s| 100.0 * s.pooled.any).fold(0.0, f64::max).max(1.0);
            let mut chart = ChartBuilder::on(&root)
                .caption("Ambiguous voxels against resolution", (FONT, 18))
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(56)
                .build_cartesian_2d((r_lo - 0.4)..(r_hi + 0.4), 0.0..y_hi * 1.1)
                .map_err(err)?;
            chart
                .configure_mesh()
                .x_desc("resolution (log scale)")
                .y_desc("% of active voxels")
                .x_labels(((r_hi - r_lo).round() as usize + 2).max(2))
                .x_label_formatter(&|x| format!("{:.0}", 2f64.powf(*x)))
                .max_light_lines(1)
                .label_style((FONT, 12))
                .draw()
                .map_err(err)?;
            type Pick = fn(&crate::aggregate::ArtifactSummary) -> f64;
            let series: [(&str, RGBColor, Pick); 3] = [
                ("TopoC", GRID_SDF, |s| s.pooled.topo_c),
                ("HighCurv", RGBColor(0xff, 0x7f, 0x0e), |s| s.pooled.high_curv),
                ("All", BLACK, |s| s.pooled.any),
            ];
            for (name, c, pick) in series {
                let pts: Vec<(f64, f64)> =
                    a.iter().map(|s| (log_res(s), 100.0 * pick(s))).collect();
                chart
                    .draw_series(LineSeries::new(pts.clone(), c.stroke_width(2)))
                    .map_err(err)?
                    .label(name)
                    .legend(move |(x, y)| {
                        PathElement::new([(x, y), (x + 16, y)], c.stroke_width(2))
                    });
                chart
                    .draw_series(pts.into_iter().map(|p| Circle::new(p, 4, c.filled())))
                    .map_err(err)?;
            }
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .label_font((FONT, 12))
                .draw()
                .map_err(err)?;
        }
        root.present().map_err(err)?;
    }
    Ok(svg)
}
