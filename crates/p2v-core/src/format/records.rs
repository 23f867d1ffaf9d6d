//! The plain, versioned metadata records of a token file: what the encoder, the pyramid's
//! allocation and the watertight conversion did, in the words of the format.
//!
//! The encoder converts its options into these records, so that renaming or adding an encoder
//! option never changes the `.p2v` format; a new field here needs `#[serde(default)]` so that
//! files written before it still read. Cost: none (plain data).

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// How the inside/outside sign of a voxel centre is found (SPEC §2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SignMode {
    /// The angle-weighted pseudonormal of the closest feature (`Pseudonormals`), exact and
    /// cheap on closed, oriented, non-self-intersecting meshes, with the winding number where
    /// neighbouring planes contradict it (`repair_signs`).
    #[default]
    Pseudonormal,
    /// The winding number of every voxel centre (inside where `w ≥ 1/2`): generalized
    /// (`WindingTree`) on open and badly oriented meshes, where it stays consistent, and
    /// counted along a ray (`RayWinding`, exact) on closed ones, self-intersecting ones
    /// included; one winding-number query per active voxel.
    Winding,
}

/// Which plane of the surface a token is made to stand for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PlaneRule {
    /// The paper's: the tangent plane at the closest surface point of the voxel centre.
    #[default]
    Closest,
    /// The plane that fits the surface patch inside the voxel (`patch_plane`): through the
    /// patch's area centroid, normal to its area-weighted mean normal, the voxel's core
    /// weighing most. The token is the foot of
    /// the voxel centre on it. Where the patch is not nearly flat (normals spread more than
    /// `PATCH_COHERENCE` allows), or the foot would not be a feasible pivot of the right
    /// side, the token falls back to [`PlaneRule::Closest`]. Meant for tokens decoded on a
    /// finer grid (the coarse levels of a pyramid), where one plane spans many decode cells and
    /// a tangent plane drifts from a curved surface towards the voxel's sides.
    PatchFit,
}

/// How a pyramid's active blocks are ranked (`encode::pyramid`'s docs).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Score {
    /// The paper's curvature and normal score.
    Paper,
    /// The error the coarse tokens leave on the surface (module docs).
    #[default]
    Error,
}

impl Score {
    /// The name used on the command line and in token files.
    pub fn name(&self) -> &'static str {
        match self {
            Score::Paper => "paper",
            Score::Error => "error",
        }
    }
}

/// Which connected components of the converted surface to keep.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Components {
    /// The component with the most triangles (ties: the first in grid order), as the paper.
    Largest,
    /// Every component: each is the outer surface of a part (the conversion never meshes the
    /// inside of a part), so separate parts stay, inner ones do not.
    #[default]
    All,
}

/// The feasibility rules and sign mode the pivots of a token file were made with: what a
/// decoder needs to tell a pivot the feasibility step moved from one it did not.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PivotRecord {
    /// Distance kept from the voxel walls, as a fraction of `h`.
    pub wall_eps: f64,
    /// Smallest distance of a pivot from its voxel centre, as a fraction of `h`.
    pub center_eps: f64,
    /// POCS iterations before the final clamp.
    pub pocs_iterations: u32,
    /// How signs were found. Files written before this field existed used
    /// [`SignMode::Pseudonormal`], which is what a missing field reads as.
    #[serde(default)]
    pub sign: SignMode,
    /// Which plane a token stands for. Files written before this field existed used
    /// [`PlaneRule::Closest`], which is what a missing field reads as.
    #[serde(default)]
    pub plane: PlaneRule,
}

impl PivotRecord {
    /// Whether the rules keep every pivot inside its voxel and off its centre: both margins in
    /// `(0, 1/4)` of `h`, at most 1000 POCS iterations.
    pub fn is_valid(&self) -> bool {
        self.wall_eps > 0.0
            && self.wall_eps < 0.25
            && self.center_eps > 0.0
            && self.center_eps < 0.25
            && self.pocs_iterations <= 1000
    }
}

/// How a pyramid's blocks were allocated to levels (`allocation` in the metadata).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AllocationRecord {
    /// Which score ranked the blocks.
    pub score: Score,
    /// `λ_var` of the paper's score.
    pub lambda_var: f64,
    /// `λ_grad` of the paper's score.
    pub lambda_grad: f64,
    /// `λ_n` of the paper's score.
    pub lambda_n: f64,
    /// Surface samples of the score.
    pub samples: usize,
    /// Seed of the samples.
    pub seed: u64,
    /// The plane rule of the tokens of every level below `r_max`.
    pub coarse_planes: PlaneRule,
    /// Budgeted allocations: the budget and what the rate–distortion optimization chose
    /// (`encode::rd`). Absent for allocations by score and shares, and in files written before
    /// budgets existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub budget: Option<BudgetRecord>,
}

/// A pyramid's token budget.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Budget {
    /// At most this many tokens.
    Tokens(u64),
    /// At most this share, in `(0, 1]`, of the tokens of `pivot-r_max` (the finest level on
    /// every block), counted before the finest level is computed: its active voxels per block,
    /// less the share of them that the level below drops there (inner walls). Exact where
    /// nothing is dropped; where overlapping parts' inner walls are, the finest level's drops
    /// are estimated so (rabbit.obj: 0.1991 of pivot-512's tokens for a share of 0.2).
    Share(f64),
}

impl Budget {
    /// Rejects a budget of 0 tokens and shares out of `(0, 1]`.
    pub fn validate(&self) -> Result<()> {
        match *self {
            Budget::Tokens(0) => Err(Error::options("a token budget must be at least 1 token")),
            Budget::Share(s) if !(s > 0.0 && s <= 1.0) => Err(Error::options(format!(
                "a budget share of the finest level's tokens must be in (0, 1], not {s}"
            ))),
            _ => Ok(()),
        }
    }

    /// The budget in tokens, given the tokens of the finest level on every block.
    pub fn tokens(&self, finest: u64) -> u64 {
        match *self {
            Budget::Tokens(n) => n,
            Budget::Share(s) => (s * finest as f64).floor() as u64,
        }
    }
}

impl fmt::Display for Budget {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Budget::Tokens(n) => write!(f, "{n}"),
            Budget::Share(s) => write!(f, "{s}"),
        }
    }
}

impl FromStr for Budget {
    type Err = Error;

    /// An integer is a count of tokens (`120000`); a number with a decimal point a share of the
    /// finest level's tokens (`0.15`).
    fn from_str(s: &str) -> Result<Budget> {
        let t = s.trim();
        let bad = || {
            Error::options(format!(
                "budget {s:?} is neither a token count (e.g. 120000) nor a share of the finest level's tokens in (0, 1] (e.g. 0.15)"
            ))
        };
        let budget = if t.contains('.') {
            Budget::Share(t.parse::<f64>().map_err(|_| bad())?)
        } else {
            Budget::Tokens(t.parse::<u64>().map_err(|_| bad())?)
        };
        budget.validate()?;
        Ok(budget)
    }
}

/// How a budgeted allocation was chosen (`budget` in the allocation record).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BudgetRecord {
    /// The budget as given.
    pub budget: Budget,
    /// The budget in tokens.
    pub tokens: u64,
    /// The Lagrange multiplier found, error (normalized units × area) per token.
    pub lambda: f64,
    /// The tokens of the chosen allocation, by the counts the allocation saw (the finest
    /// level's are its active voxels per block, scaled by the share of them that the level
    /// below kept, before its pivots are computed).
    pub estimated_tokens: u64,
    /// The estimated error of the chosen allocation, normalized units × area.
    pub estimated_error: f64,
    /// Blocks of the finest level moved one level down after its tokens were computed, where
    /// they came out over the budget.
    #[serde(default)]
    pub demoted_blocks: usize,
}

/// The watertight conversion a mesh went through before it was encoded (`watertight` in the
/// metadata).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WatertightRecord {
    /// Grid resolution of the conversion.
    pub res: u32,
    /// Distance of the converted surface from the input, in voxels of that grid.
    pub offset: f64,
    /// Which components were kept.
    pub components: Components,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn allocation_records_of_files_before_budgets_read_and_budgets_round_trip() {
        let old = r#"{"score":"error","lambda_var":0.5,"lambda_grad":0.3,"lambda_n":3.0,
            "samples":100000,"seed":0,"coarse_planes":"patch-fit"}"#;
        let record: AllocationRecord = serde_json::from_str(old).expect("old record");
        assert_eq!(record.budget, None);
        let budget = BudgetRecord {
            budget: Budget::Share(0.2),
            tokens: 135_000,
            lambda: 1.5e-10,
            estimated_tokens: 134_990,
            estimated_error: 2.5e-5,
            demoted_blocks: 3,
        };
        let new = AllocationRecord { budget: Some(budget), ..record };
        let json = serde_json::to_string(&new).expect("json");
        assert!(json.contains(r#""budget":{"budget":{"share":0.2}"#), "{json}");
        assert_eq!(serde_json::from_str::<AllocationRecord>(&json).expect("read back"), new);
    }
}
