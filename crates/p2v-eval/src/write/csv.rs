//! `results.csv` (one row per mesh and preset) and `artifacts.csv` (one row per mesh and
//! diagnostic resolution). Floats are written in shortest round-trip form.

use p2v_core::{Error, Result};

use crate::dataset::DatasetReport;

fn csv_error(e: impl std::fmt::Display) -> Error {
    Error::options(format!("cannot write CSV: {e}"))
}

fn finish(w: csv::Writer<Vec<u8>>) -> Result<Vec<u8>> {
    w.into_inner().map_err(csv_error)
}

/// `results.csv`: the columns of the paper's tables and more, distances ×10³.
pub fn results(report: &DatasetReport) -> Result<Vec<u8>> {
    let taus = &report.options.metrics.taus;
    let mut header: Vec<String> =
        ["mesh", "preset", "kind", "res", "tokens", "dim", "cells", "grown_cells"]
            .map(String::from)
            .to_vec();
    header.extend(["cd_l1_e3", "cd_l2_e3", "emd_e3"].map(String::from));
    header.extend(taus.iter().map(|t| format!("f@{t}")));
    header.extend(
        [
            "p2s_mean_e3",
            "p2s_max_e3",
            "p2s_ref_to_cand_e3",
            "p2s_cand_to_ref_e3",
            "floor_cd_l1_e3",
            "floor_f",
            "floor_emd_e3",
            "boundary_edges",
            "non_manifold_edges",
            "components",
            "euler",
            "encode_s",
            "decode_s",
            "metrics_s",
        ]
        .map(String::from),
    );
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record(&header).map_err(csv_error)?;
    for r in &report.runs {
        let floor = report.meshes.iter().find(|m| m.file == r.mesh).map(|m| &m.floor);
        let s = &r.scores;
        let mut row: Vec<String> = vec![
            r.mesh.clone(),
            r.preset.clone(),
            r.kind.label().to_string(),
            r.res.to_string(),
            r.tokens.to_string(),
            r.dim.to_string(),
            r.cells.to_string(),
            r.grown_cells.to_string(),
            s.cd_l1_e3.to_string(),
            s.cd_l2_e3.to_string(),
            s.emd_e3.to_string(),
        ];
        row.extend(s.fscores.iter().map(|f| f.f.to_string()));
        row.extend([
            s.p2s_mean_e3.to_string(),
            s.p2s_max_e3.to_string(),
            s.p2s_ref_to_cand_e3.to_string(),
            s.p2s_cand_to_ref_e3.to_string(),
            floor.map_or(String::new(), |f| f.cd_l1_e3.to_string()),
            floor.map_or(String::new(), |f| f.f_first().to_string()),
            floor.map_or(String::new(), |f| f.emd_e3.to_string()),
            r.topology.boundary_edges.to_string(),
            r.topology.non_manifold_edges.to_string(),
            r.topology.components.to_string(),
            r.topology.euler.to_string(),
            r.encode_seconds.to_string(),
            r.decode_seconds.to_string(),
            r.metrics_seconds.to_string(),
        ]);
        w.write_record(&row).map_err(csv_error)?;
    }
    finish(w)
}

/// `artifacts.csv`: the ambiguity diagnostics of every mesh at every resolution.
pub fn artifacts(report: &DatasetReport) -> Result<Vec<u8>> {
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record([
        "mesh",
        "res",
        "active_voxels",
        "topo_c",
        "high_curv",
        "any",
        "topo_c_share",
        "high_curv_share",
        "any_share",
    ])
    .map_err(csv_error)?;
    for m in &report.meshes {
        for a in &m.artifacts {
            w.write_record([
                m.file.clone(),
                a.res.to_string(),
                a.active_voxels.to_string(),
                a.topo_c.to_string(),
                a.high_curv.to_string(),
                a.any.to_string(),
                a.topo_c_share.to_string(),
                a.high_curv_share.to_string(),
                a.any_share.to_string(),
            ])
            .map_err(csv_error)?;
        }
    }
    finish(w)
}
