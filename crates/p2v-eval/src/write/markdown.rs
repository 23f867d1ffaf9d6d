//! `summary.md`: the paper's tables for this folder — metrics per preset (its table 1 shape:
//! metrics as rows, presets as columns), per mesh, p2s against the grid-SDF baseline, the
//! artifact ratios per resolution (its table 3 shape) — the plots, and what was skipped.

use std::fmt::Write;

use crate::dataset::DatasetReport;

/// Appends a Markdown table row.
fn row(out: &mut String, cells: impl IntoIterator<Item = String>) {
    out.push('|');
    for c in cells {
        let _ = write!(out, " {} |", c.replace('|', "\\|"));
    }
    out.push('\n');
}

/// A header row and its separator; `right` says which columns are numbers.
fn header(out: &mut String, names: &[String], right: &[bool]) {
    row(out, names.iter().cloned());
    row(out, right.iter().map(|&r| if r { "---:".to_string() } else { "---".to_string() }));
}

fn f4(x: f64) -> String {
    format!("{x:.4}")
}

fn secs(x: f64) -> String {
    format!("{x:.3}")
}

fn pct(x: f64) -> String {
    format!("{:.2}", 100.0 * x)
}

/// The whole summary.
pub fn summary(report: &DatasetReport) -> String {
    let mut out = String::new();
    let opts = &report.options;
    let m = &opts.metrics;
    let tau0 = m.taus.first().copied().unwrap_or_default();
    let _ = writeln!(out, "# P2Voxel report: `{}`\n", report.dir);
    let _ = writeln!(
        out,
        "{} meshes evaluated, {} files skipped, {} preset failures; {:.1} s wall clock.\n",
        report.meshes.len(),
        report.skipped.len(),
        report.failures.len(),
        report.wall_seconds
    );
    let _ = writeln!(
        out,
        "All metrics in the input's normalized frame (longest side {:.4}): CD-L1, CD-L2, EMD and \
         p2s **×10³**; {} samples per mesh (seed {:#x}), EMD on {} points per side, F-score at \
         τ = {}. *Floor*: the input against an independent resample of itself, the best that \
         CD, EMD and F can show at these sample counts; compare decoders with **p2s** (exact \
         point-to-surface distance, mean of both directions), which has no floor. *Num*: \
         primitives stored (pivot tokens of 4 numbers, or SDF values of 1 for `grid-sdf`). \
         Times are wall clock{}.\n",
        1.0 - 2.0 * p2v_core::geom::normalize::DEFAULT_MARGIN,
        m.samples,
        m.seed,
        m.emd_points,
        m.taus.iter().map(|t| t.to_string()).collect::<Vec<_>>().join(", "),
        if opts.parallel_meshes { ", with several meshes running at once" } else { "" },
    );

    out.push_str("## Presets (means over the meshes)\n\n");
    let mut names = vec!["Metric".to_string()];
    names.extend(report.summary.iter().map(|s| format!("`{}`", s.preset)));
    let right: Vec<bool> = (0..names.len()).map(|i| i > 0).collect();
    header(&mut out, &names, &right);
    type Cell = fn(&crate::aggregate::PresetSummary) -> String;
    let metric_rows: Vec<(String, Cell)> = vec![
        ("Dim".into(), |s| s.dim.to_string()),
        ("Meshes".into(), |s| s.meshes.to_string()),
        ("Num ↓".into(), |s| format!("{:.0}", s.tokens)),
        ("CD-L1 ↓".into(), |s| f4(s.cd_l1_e3)),
        ("CD-L2 ↓".into(), |s| f4(s.cd_l2_e3)),
        ("EMD ↓".into(), |s| f4(s.emd_e3)),
        (format!("F@{tau0} ↑"), |s| f4(s.fscores.first().copied().unwrap_or_default())),
        ("p2s mean ↓".into(), |s| f4(s.p2s_mean_e3)),
        ("p2s max ↓".into(), |s| f4(s.p2s_max_e3)),
        ("floor CD-L1".into(), |s| f4(s.floor_cd_l1_e3)),
        (format!("floor F@{tau0}"), |s| f4(s.floor_f)),
        ("floor EMD".into(), |s| f4(s.floor_emd_e3)),
        ("boundary edges ↓".into(), |s| s.boundary_edges.to_string()),
        ("non-manifold edges ↓".into(), |s| s.non_manifold_edges.to_string()),
        ("watertight".into(), |s| format!("{}/{}", s.watertight, s.meshes)),
        ("encode s".into(), |s| secs(s.encode_seconds)),
        ("decode s".into(), |s| secs(s.decode_seconds)),
    ];
    for (label, cell) in &metric_rows {
        let mut cells = vec![label.clone()];
        cells.extend(report.summary.iter().map(cell));
        row(&mut out, cells);
    }
    for (i, tau) in m.taus.iter().enumerate().skip(1) {
        let mut cells = vec![format!("F@{tau} ↑")];
        cells.extend(
            report.summary.iter().map(|s| f4(s.fscores.get(i).copied().unwrap_or_default())),
        );
        row(&mut out, cells);
    }
    out.push_str("\n![tokens against p2s, CD-L1 and F-score](tradeoff.svg)\n\n");

    if !report.p2s_ratios.is_empty() {
        out.push_str("## p2s against the grid-SDF baseline on the same cells\n\n");
        out.push_str(
            "Mean p2s of each token preset over that of `grid-sdf` at the same resolution \
             (1 = as good as exact signed distances on the grid).\n\n",
        );
        let mut presets: Vec<&str> = Vec::new();
        for r in &report.p2s_ratios {
            if !presets.contains(&r.preset.as_str()) {
                presets.push(&r.preset);
            }
        }
        let mut names = vec!["Mesh".to_string()];
        names.extend(presets.iter().map(|p| format!("`{p}`")));
        let right: Vec<bool> = (0..names.len()).map(|i| i > 0).collect();
        header(&mut out, &names, &right);
        for mesh in &report.meshes {
            let mut cells = vec![mesh.file.clone()];
            cells.extend(presets.iter().map(|p| {
                report
                    .p2s_ratios
                    .iter()
                    .find(|r| r.mesh == mesh.file && r.preset == *p)
                    .map_or("—".to_string(), |r| format!("{:.3}", r.ratio))
            }));
            row(&mut out, cells);
        }
        out.push('\n');
    }

    if !report.artifacts.is_empty() {
        out.push_str("## Ambiguity diagnostics per resolution (paper appendix A)\n\n");
        let d = &opts.diagnostics;
        let _ = writeln!(
            out,
            "{}³ probes per active voxel; TopoC: two probes' triangle normals with n·n < {}; \
             HighCurv: closest points farther than {} h from their least-squares plane. Shares \
             pooled over all voxels of all meshes (mean of the per-mesh shares in brackets).\n",
            d.probes_per_axis, d.normal_consistency, d.planarity
        );
        let names: Vec<String> =
            ["Resolution", "Num (mean)", "TopoC %", "HighCurv %", "All %", "shapes with any"]
                .map(String::from)
                .to_vec();
        header(&mut out, &names, &[true; 6]);
        for a in &report.artifacts {
            row(
                &mut out,
                [
                    a.res.to_string(),
                    format!("{:.0}", a.active_voxels),
                    format!("{} ({})", pct(a.pooled.topo_c), pct(a.mean.topo_c)),
                    format!("{} ({})", pct(a.pooled.high_curv), pct(a.mean.high_curv)),
                    format!("{} ({})", pct(a.pooled.any), pct(a.mean.any)),
                    format!("{}/{}", a.shapes_with.any, a.meshes),
                ],
            );
        }
        out.push_str("\n![artifact ratio against resolution](artifacts.svg)\n\n");
    }

    out.push_str("## Per mesh\n\n");
    let names: Vec<String> = [
        "Mesh",
        "Preset",
        "Num",
        "CD-L1",
        "CD-L2",
        "EMD",
        "F",
        "p2s mean",
        "p2s max",
        "floor CD-L1",
        "floor F",
        "boundary",
        "encode s",
        "decode s",
    ]
    .map(String::from)
    .to_vec();
    let right: Vec<bool> = (0..names.len()).map(|i| i > 1).collect();
    header(&mut out, &names, &right);
    for r in &report.runs {
        let floor = report.meshes.iter().find(|m| m.file == r.mesh).map(|m| &m.floor);
        let s = &r.scores;
        row(
            &mut out,
            [
                r.mesh.clone(),
                format!("`{}`", r.preset),
                r.tokens.to_string(),
                f4(s.cd_l1_e3),
                f4(s.cd_l2_e3),
                f4(s.emd_e3),
                f4(s.f_first()),
                f4(s.p2s_mean_e3),
                f4(s.p2s_max_e3),
                floor.map_or("—".into(), |f| f4(f.cd_l1_e3)),
                floor.map_or("—".into(), |f| f4(f.f_first())),
                r.topology.boundary_edges.to_string(),
                secs(r.encode_seconds),
                secs(r.decode_seconds),
            ],
        );
    }
    out.push('\n');

    if !report.failures.is_empty() {
        out.push_str("## Failures\n\n");
        for f in &report.failures {
            let _ = writeln!(out, "- {} with `{}`: {}", f.mesh, f.preset, f.reason);
        }
        out.push('\n');
    }
    out.push_str("## Skipped files\n\n");
    if report.skipped.is_empty() {
        out.push_str("None.\n");
    }
    for s in &report.skipped {
        let _ = writeln!(out, "- {}: {}", s.file, s.reason);
    }
    out
}
