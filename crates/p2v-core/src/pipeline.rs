//! The two pipelines as plain sequences of named stages, with presets and a per-stage timing
//! record.
//!
//! ```text
//! encode: (watertight) → normalize → pseudonormals → active voxels → pivots → tokens
//! decode: lift → field (+ crack closing) → marching cubes → prune → input frame
//! ```

use std::str::FromStr;
use std::time::Instant;

use serde::Serialize;

use crate::active::ActiveVoxels;
use crate::error::{Error, Result};
use crate::field::{FieldOptions, FieldStats, vertex_field};
use crate::grid::{Grid, MAX_RESOLUTION};
use crate::lift::lift;
use crate::limits::{MemoryLimit, decode_bytes, encode_bytes};
use crate::mc::{drop_unsupported, sparse_mc};
use crate::mesh::TriMesh;
use crate::normalize::{DEFAULT_MARGIN, Normalization};
use crate::pivot::{PivotOptions, PivotStats, compute_pivots};
use crate::sign::Pseudonormals;
use crate::token::{FORMAT_VERSION, SourceInfo, TokenMeta, TokenSet};
use crate::watertight::{WatertightOptions, make_watertight};

/// A named token layout.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum Preset {
    /// `pivot-R`: every active voxel of one grid of resolution `R`.
    Pivot {
        /// The grid resolution.
        res: u32,
    },
}

impl Preset {
    /// The preset's name, e.g. `pivot-512`.
    pub fn name(&self) -> String {
        match self {
            Preset::Pivot { res } => format!("pivot-{res}"),
        }
    }

    /// The token levels, ascending.
    pub fn levels(&self) -> Vec<u32> {
        match self {
            Preset::Pivot { res } => vec![*res],
        }
    }

    /// Rejects resolutions out of range.
    pub fn validate(&self) -> Result<()> {
        match self {
            Preset::Pivot { res } => Grid::new(*res).map(|_| ()),
        }
    }
}

impl Default for Preset {
    fn default() -> Self {
        Preset::Pivot { res: 512 }
    }
}

impl FromStr for Preset {
    type Err = Error;

    fn from_str(s: &str) -> Result<Preset> {
        let bad = || {
            Error::options(format!(
                "unknown preset {s:?}: use pivot-R with R in 2..={MAX_RESOLUTION} (e.g. pivot-256, pivot-512)"
            ))
        };
        let res = s.strip_prefix("pivot-").ok_or_else(bad)?.parse::<u32>().map_err(|_| bad())?;
        let preset = Preset::Pivot { res };
        preset.validate()?;
        Ok(preset)
    }
}

/// Options of [`encode`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EncodeOptions {
    /// Token layout.
    pub preset: Preset,
    /// Margin of the normalization, normalized units.
    pub margin: f64,
    /// Feasibility rules and sign mode of the pivots.
    pub pivot: PivotOptions,
    /// Convert the mesh into a watertight one first ([`make_watertight`]); recorded in the
    /// token file's metadata.
    pub watertight: Option<WatertightOptions>,
    /// Refuse the work up front when its memory estimate is over this ([`crate::limits`]).
    pub memory_limit: MemoryLimit,
}

impl Default for EncodeOptions {
    fn default() -> Self {
        EncodeOptions {
            preset: Preset::default(),
            margin: DEFAULT_MARGIN,
            pivot: PivotOptions::default(),
            watertight: None,
            memory_limit: MemoryLimit::default(),
        }
    }
}

/// Options of [`decode`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct DecodeOptions {
    /// Decode grid resolution; `None` = the tokens' own `r_max`.
    pub res: Option<u32>,
    /// Return the mesh in the normalized frame instead of the input's.
    pub normalized: bool,
    /// Field averaging and crack closing.
    pub field: FieldOptions,
    /// Refuse the work up front when its memory estimate is over this ([`crate::limits`]).
    pub memory_limit: MemoryLimit,
}

/// Wall-clock time of one stage.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StageTime {
    /// Stage name.
    pub stage: &'static str,
    /// Seconds.
    pub seconds: f64,
}

/// Runs stages, records their times and tells an optional observer (a progress display) when
/// each one starts.
#[derive(Default)]
pub struct Stages<'a> {
    /// Times of the stages run so far, in order.
    pub times: Vec<StageTime>,
    observer: Option<Box<dyn FnMut(&'static str) + 'a>>,
}

impl<'a> Stages<'a> {
    /// Stages reported to `observer` as they start.
    pub fn with_observer(observer: impl FnMut(&'static str) + 'a) -> Self {
        Stages { times: Vec::new(), observer: Some(Box::new(observer)) }
    }

    /// Runs `f` as stage `stage`.
    pub fn run<T>(&mut self, stage: &'static str, f: impl FnOnce() -> T) -> T {
        if let Some(o) = self.observer.as_mut() {
            o(stage);
        }
        let t = Instant::now();
        let out = f();
        self.times.push(StageTime { stage, seconds: t.elapsed().as_secs_f64() });
        out
    }

    /// Sum of all stage times.
    pub fn total_seconds(&self) -> f64 {
        self.times.iter().map(|s| s.seconds).sum()
    }
}

/// Tokens and what it took to make them.
#[derive(Debug, Clone)]
pub struct Encoded {
    /// The tokens.
    pub tokens: TokenSet,
    /// Active voxels per level.
    pub active_voxels: Vec<usize>,
    /// What the feasibility rules did, summed over levels.
    pub pivot_stats: PivotStats,
}

/// Encodes a clean mesh (input frame; see [`TriMesh::clean`]) into tokens, after converting
/// it into a watertight one when [`EncodeOptions::watertight`] says so.
///
/// Fails with [`crate::ErrorKind::ResourceLimit`] before the work when its memory estimate
/// ([`crate::limits`]) is over [`EncodeOptions::memory_limit`].
pub fn encode(
    mesh: &TriMesh,
    opts: &EncodeOptions,
    source: Option<SourceInfo>,
    stages: &mut Stages<'_>,
) -> Result<Encoded> {
    mesh.validate()?;
    opts.preset.validate()?;
    opts.pivot.validate()?;
    if let Some(w) = &opts.watertight {
        w.validate()?;
    }
    let converted;
    let mesh = match &opts.watertight {
        Some(w) => {
            converted =
                stages.run("watertight", || make_watertight(mesh, w, opts.memory_limit))?.mesh;
            &converted
        }
        None => mesh,
    };
    let levels = opts.preset.levels();
    let normalization = Normalization::fit(mesh, opts.margin)?;
    let unit_area = mesh.area() * normalization.scale * normalization.scale;
    opts.memory_limit.check(
        encode_bytes(unit_area, mesh.triangles.len(), &levels),
        &format!("encoding {} triangles at {}", mesh.triangles.len(), opts.preset.name()),
    )?;
    let unit = stages.run("normalize", || normalization.apply(mesh));
    let normals = stages.run("pseudonormals", || Pseudonormals::new(&unit));
    let mut pivots = Vec::new();
    let mut active_voxels = Vec::new();
    let mut pivot_stats = PivotStats::default();
    for &r in &levels {
        let grid = Grid::new(r)?;
        let active = stages.run("active voxels", || ActiveVoxels::find(&unit, grid));
        let p = stages.run("pivots", || compute_pivots(&unit, &active, &normals, &opts.pivot));
        active_voxels.push(active.len());
        pivot_stats.moved_outside += p.stats.moved_outside;
        pivot_stats.moved_off_center += p.stats.moved_off_center;
        pivot_stats.signs_checked += p.stats.signs_checked;
        pivot_stats.signs_flipped += p.stats.signs_flipped;
        pivots.push(p);
    }
    let tokens = stages.run("tokens", || TokenSet {
        meta: TokenMeta {
            format: "p2v".into(),
            version: FORMAT_VERSION,
            preset: opts.preset.name(),
            levels: levels.clone(),
            ratios: Vec::new(),
            r_max: levels.last().copied().unwrap_or_default(),
            margin: opts.margin,
            normalization,
            pivot: opts.pivot,
            watertight: opts.watertight,
            source,
            tool_version: env!("CARGO_PKG_VERSION").into(),
        },
        pivots: pivots.iter().flat_map(|p| p.points.iter().copied()).collect(),
        signs: pivots.iter().flat_map(|p| p.signs.iter().copied()).collect(),
        levels: pivots
            .iter()
            .enumerate()
            .flat_map(|(l, p)| std::iter::repeat_n(l as u8, p.points.len()))
            .collect(),
    });
    tokens.validate()?;
    Ok(Encoded { tokens, active_voxels, pivot_stats })
}

/// A decoded mesh and what it took to make it.
#[derive(Debug, Clone)]
pub struct Decoded {
    /// The mesh, in the input's frame unless [`DecodeOptions::normalized`].
    pub mesh: TriMesh,
    /// The decode grid resolution.
    pub res: u32,
    /// Field and crack-closing statistics.
    pub field: FieldStats,
    /// Surface pieces dropped for lying wholly in cells added by crack closing.
    pub dropped_components: usize,
    /// Tokens dropped for having no normal (pivot on its voxel centre).
    pub degenerate_tokens: usize,
}

/// Decodes tokens into a mesh.
pub fn decode(tokens: &TokenSet, opts: &DecodeOptions, stages: &mut Stages<'_>) -> Result<Decoded> {
    tokens.validate()?;
    let res = opts.res.unwrap_or(tokens.meta.r_max);
    let grid = Grid::new(res)?;
    opts.memory_limit.check(
        decode_bytes(&tokens.tokens_per_level(), &tokens.meta.levels, res),
        &format!("decoding {} tokens at resolution {res}", tokens.len()),
    )?;
    let lifted = stages.run("lift", || lift(tokens, grid))?;
    if lifted.is_empty() {
        return Err(Error::token("the token file has no usable tokens"));
    }
    let field = stages.run("field", || vertex_field(&lifted, grid, &opts.field));
    let mc = stages.run("marching cubes", || sparse_mc(&field));
    let (unit, dropped_components) = stages.run("prune", || drop_unsupported(&mc, &field));
    if unit.triangles.is_empty() {
        return Err(Error::token("the tokens decode to an empty surface"));
    }
    let mesh = if opts.normalized {
        unit
    } else {
        stages.run("input frame", || tokens.meta.normalization.unapply(&unit))
    };
    Ok(Decoded {
        mesh,
        res,
        field: field.stats,
        dropped_components,
        degenerate_tokens: lifted.degenerate_tokens,
    })
}
