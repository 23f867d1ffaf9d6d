//! What a report row runs: a token preset of `p2v-core` (`pivot-R`, …) or the `grid-sdf-R`
//! baseline on the same cells.

use std::fmt;
use std::str::FromStr;

use p2v_core::Preset;
use p2v_core::geom::grid::Grid;
use p2v_core::{Error, Result};

/// The prefix of the baseline's name: `grid-sdf-R`.
const GRID_SDF_PREFIX: &str = "grid-sdf-";

/// A way of turning a mesh into a decoded mesh, named like a preset.
#[derive(Debug, Clone, PartialEq)]
pub enum EvalPreset {
    /// Tokens of a `p2v-core` preset, encoded and decoded by the pipeline.
    Tokens(Preset),
    /// `grid-sdf-R`: exact signed distances at the corners of the active cells of `pivot-R`
    /// and the same sparse marching cubes (SPEC §6) — what the grid allows, the reference the
    /// tokens are measured against.
    GridSdf {
        /// The grid resolution.
        res: u32,
    },
}

/// Which family a preset belongs to: the plots give each its own marker.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum PresetKind {
    /// Single-level pivot tokens (`pivot-R`).
    Pivot,
    /// Multi-level token presets (pyramids).
    Pyramid,
    /// The exact-SDF baseline.
    GridSdf,
}

impl PresetKind {
    /// The name used in files and legends: `pivot`, `pyramid`, `grid-sdf`.
    pub fn label(&self) -> &'static str {
        match self {
            PresetKind::Pivot => "pivot",
            PresetKind::Pyramid => "pyramid",
            PresetKind::GridSdf => "grid-sdf",
        }
    }
}

impl EvalPreset {
    /// The name, e.g. `pivot-256` or `grid-sdf-256`.
    pub fn name(&self) -> String {
        match self {
            EvalPreset::Tokens(p) => p.name(),
            EvalPreset::GridSdf { res } => format!("{GRID_SDF_PREFIX}{res}"),
        }
    }

    /// The family, for plot markers.
    pub fn kind(&self) -> PresetKind {
        match self {
            EvalPreset::Tokens(p) if p.levels().len() > 1 => PresetKind::Pyramid,
            EvalPreset::Tokens(_) => PresetKind::Pivot,
            EvalPreset::GridSdf { .. } => PresetKind::GridSdf,
        }
    }

    /// The resolution of the decoded grid: the tokens' finest level, or the baseline's grid.
    /// Rows with the same resolution are compared in the p2s ratio tables.
    pub fn decode_res(&self) -> u32 {
        match self {
            EvalPreset::Tokens(p) => p.levels().last().copied().unwrap_or_default(),
            EvalPreset::GridSdf { res } => *res,
        }
    }

    /// Numbers stored per primitive: 4 per pivot token (point + sign), 1 per SDF value.
    pub fn dim(&self) -> u32 {
        match self {
            EvalPreset::Tokens(_) => 4,
            EvalPreset::GridSdf { .. } => 1,
        }
    }
}

impl fmt::Display for EvalPreset {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.name())
    }
}

/// Serialized as its name (`"grid-sdf-256"`), which [`FromStr`] reads back.
impl serde::Serialize for EvalPreset {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.serialize_str(&self.name())
    }
}

impl FromStr for EvalPreset {
    type Err = Error;

    /// `grid-sdf-R`, or any name [`Preset`] parses (`pivot-R`, …).
    fn from_str(s: &str) -> Result<EvalPreset> {
        match s.strip_prefix(GRID_SDF_PREFIX) {
            Some(r) => {
                let res = r.parse::<u32>().map_err(|_| {
                    Error::options(format!(
                        "unknown preset {s:?}: use grid-sdf-R, e.g. grid-sdf-256"
                    ))
                })?;
                Grid::new(res)?;
                Ok(EvalPreset::GridSdf { res })
            }
            None => Ok(EvalPreset::Tokens(s.parse()?)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip() {
        for name in ["pivot-128", "pivot-512", "grid-sdf-256"] {
            let p: EvalPreset = name.parse().expect(name);
            assert_eq!(p.name(), name);
        }
        let sdf: EvalPreset = "grid-sdf-64".parse().expect("grid-sdf");
        assert_eq!((sdf.kind(), sdf.decode_res(), sdf.dim()), (PresetKind::GridSdf, 64, 1));
        let pivot: EvalPreset = "pivot-64".parse().expect("pivot");
        assert_eq!((pivot.kind(), pivot.decode_res(), pivot.dim()), (PresetKind::Pivot, 64, 4));
    }

    #[test]
    fn bad_names_fail() {
        for bad in
            ["grid-sdf-", "grid-sdf-x", "grid-sdf-1", "grid-sdf-4096", "pivot-0", "voxel-3", ""]
        {
            assert!(bad.parse::<EvalPreset>().is_err(), "{bad}");
        }
    }
}
