//! One module per subcommand, and the option groups and helpers they share.

pub mod decode;
pub mod encode;
pub mod info;
pub mod roundtrip;
pub mod vae;

use std::path::Path;

use anyhow::Context;
use p2v_core::field::{Averaging, FieldOptions};
use p2v_core::pipeline::{DecodeOptions, EncodeOptions, Preset, Stages};
use p2v_core::{CleanReport, TriMesh, io};

use crate::report::Report;

/// How to tokenize.
#[derive(Debug, clap::Args)]
pub struct EncodeArgs {
    /// Token layout: pivot-R (one grid of resolution R, e.g. pivot-256, pivot-512).
    #[arg(long, default_value = "pivot-512", value_name = "NAME")]
    preset: String,
    /// Shorthand for --preset pivot-R.
    #[arg(long, value_name = "R", conflicts_with = "preset")]
    res: Option<u32>,
    /// Free space around the mesh in the unit cube, in normalized units (default 1/64).
    #[arg(long, value_name = "M")]
    margin: Option<f64>,
}

impl EncodeArgs {
    /// The library options these arguments describe.
    pub fn options(&self) -> anyhow::Result<EncodeOptions> {
        let preset = match self.res {
            Some(res) => {
                let p = Preset::Pivot { res };
                p.validate()?;
                p
            }
            None => self.preset.parse::<Preset>()?,
        };
        let mut opts = EncodeOptions { preset, ..EncodeOptions::default() };
        if let Some(m) = self.margin {
            opts.margin = m;
        }
        Ok(opts)
    }
}

/// How to decode.
#[derive(Debug, clap::Args)]
pub struct DecodeArgs {
    /// Decode grid resolution, a multiple of the tokens' levels (default: the tokens' finest).
    #[arg(long = "decode-res", value_name = "R")]
    decode_res: Option<u32>,
    /// Write the mesh in the normalized unit cube instead of the input's frame.
    #[arg(long)]
    normalized: bool,
    /// Average every plane at a vertex, as the paper does (default: prefer unmoved pivots).
    #[arg(long)]
    plain_average: bool,
    /// Skip crack closing: the paper's literal decoder, which leaves holes.
    #[arg(long)]
    no_crack_closing: bool,
}

impl DecodeArgs {
    /// The library options these arguments describe.
    pub fn options(&self) -> DecodeOptions {
        DecodeOptions {
            res: self.decode_res,
            normalized: self.normalized,
            field: FieldOptions {
                averaging: if self.plain_average {
                    Averaging::Plain
                } else {
                    Averaging::PreferUnmoved
                },
                close_cracks: !self.no_crack_closing,
                ..FieldOptions::default()
            },
        }
    }
}

/// Reads and cleans the mesh at `path`.
pub fn load_mesh(path: &Path, stages: &mut Stages<'_>) -> anyhow::Result<(TriMesh, CleanReport)> {
    let raw = stages
        .run("read", || io::read_mesh(path))
        .with_context(|| format!("cannot read {}", path.display()))?;
    let cleaned = stages
        .run("clean", || raw.clean())
        .with_context(|| format!("cannot use {}", path.display()))?;
    Ok(cleaned)
}

/// Fails unless `path` has an extension the mesh writer supports, before any work is done.
pub fn check_mesh_output(path: &Path) -> anyhow::Result<()> {
    let ext = path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
    match ext.as_deref() {
        Some("obj" | "ply" | "glb") => Ok(()),
        _ => anyhow::bail!(
            "cannot write {}: the output extension must be .obj, .ply or .glb",
            path.display()
        ),
    }
}

/// Adds a mesh's size and topology to `report` under `key`.
pub fn report_mesh(report: &mut Report, key: &str, mesh: &TriMesh) {
    let topo = mesh.topology();
    let (lo, hi) = mesh.bounds();
    report.set(
        key,
        serde_json::json!({
            "vertices": mesh.positions.len(),
            "triangles": mesh.triangles.len(),
            "watertight": topo.is_watertight(),
            "boundary_edges": topo.boundary_edges,
            "non_manifold_edges": topo.non_manifold_edges,
            "misoriented_edges": topo.misoriented_edges,
            "components": topo.components,
            "euler": topo.euler,
            "bounds_min": lo.to_array(),
            "bounds_max": hi.to_array(),
        }),
    );
}
