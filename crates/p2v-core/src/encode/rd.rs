//! Budgeted pyramid allocation by Lagrangian rate–distortion optimization: the level of every
//! macro-block that minimizes the total estimated error for a token budget (the multiple-choice
//! knapsack of video coders' mode decision; Shoham & Gersho 1988, Sullivan & Wiegand 1998).
//!
//! Each active block `b` has, per level `l`, an estimated decoded error `e_l(b)` (area-weighted,
//! normalized units: the sum of `|F|` of the lifted field at evenly spread surface points times
//! the area each point stands for) and a token count `t_l(b)`. For a multiplier `λ ≥ 0` every
//! block independently takes `argmin_l e_l(b) + λ t_l(b)` (ties to the coarser level); the total
//! tokens fall as `λ` grows, and [`allocate_budget`] finds by bisection the smallest `λ` whose
//! total fits the budget. The result is optimal for its own token count among all allocations
//! (a point of the lower convex hull of the error–tokens trade-off), though it may leave part
//! of the budget unspent where the hull has a long edge.
//!
//! **Guarantees.** The map is a pure function of the costs: per-block choices and integer token
//! sums, no reduction whose order depends on the thread count. Budgets below the coarsest
//! level's tokens or above the finest level's are refused with an error.
//!
//! Cost: `O(B_a L)` per bisection step for `B_a` active blocks and `L` levels, [`BISECTIONS`]
//! steps: microseconds beside the pivots.

use crate::error::{Error, Result};
pub use crate::format::Budget;
use crate::format::{BlockMap, BudgetRecord};

/// Bisection steps on `λ`: after the bracket is found, 2⁻¹⁰⁰ of it, far below the smallest
/// cost difference between two levels of a block.
pub const BISECTIONS: usize = 100;

/// Per active block and level: the estimated decoded error (normalized units × area) and the
/// tokens. Row `b` belongs to the `b`-th active block; levels coarsest first.
#[derive(Debug, Clone, PartialEq)]
pub struct LevelCosts {
    /// `errors[b][l]`, finite and `>= 0`.
    pub errors: Vec<Vec<f64>>,
    /// `tokens[b][l]`.
    pub tokens: Vec<Vec<u64>>,
}

impl LevelCosts {
    /// The tokens of every block at level `l`.
    pub fn total_tokens(&self, l: usize) -> u64 {
        self.tokens.iter().map(|t| t[l]).sum()
    }

    /// Per block, the level of least `e + λ t` (ties to the coarser level), then raised where
    /// a neighbour is two levels finer or more ([`balance`]).
    fn choose(&self, lambda: f64, neighbours: &Neighbours) -> Vec<usize> {
        let mut choice: Vec<usize> = self
            .errors
            .iter()
            .zip(&self.tokens)
            .map(|(e, t)| {
                let cost = |l: usize| e[l] + lambda * t[l] as f64;
                (1..e.len()).fold(0, |best, l| if cost(l) < cost(best) { l } else { best })
            })
            .collect();
        balance(&mut choice, neighbours);
        choice
    }

    fn tokens_of(&self, choice: &[usize]) -> u64 {
        choice.iter().zip(&self.tokens).map(|(&l, t)| t[l]).sum()
    }

    fn error_of(&self, choice: &[usize]) -> f64 {
        choice.iter().zip(&self.errors).map(|(&l, e)| e[l]).sum()
    }
}

/// The active blocks that share a face, edge or corner with each active block, as positions in
/// the active list: `list[start[b]..start[b + 1]]`.
struct Neighbours {
    start: Vec<usize>,
    list: Vec<u32>,
}

impl Neighbours {
    fn new(blocks: u32, active: &[u32]) -> Neighbours {
        let n = i64::from(blocks);
        // Each block's position in `active`: one lookup per neighbour instead of a search.
        let mut position = vec![u32::MAX; (blocks as usize).pow(3)];
        for (p, &flat) in active.iter().enumerate() {
            position[flat as usize] = p as u32;
        }
        let mut start = vec![0];
        let mut list = Vec::new();
        for &flat in active {
            let f = i64::from(flat);
            let (x, y, z) = (f / (n * n), (f / n) % n, f % n);
            for (dx, dy, dz) in
                (-1..=1).flat_map(|a| (-1..=1).flat_map(move |b| (-1..=1).map(move |c| (a, b, c))))
            {
                let (i, j, k) = (x + dx, y + dy, z + dz);
                if (dx, dy, dz) == (0, 0, 0) || [i, j, k].iter().any(|&c| c < 0 || c >= n) {
                    continue;
                }
                let p = position[((i * n + j) * n + k) as usize];
                if p != u32::MAX {
                    list.push(p);
                }
            }
            start.push(list.len());
        }
        Neighbours { start, list }
    }
}

/// Raises blocks until no two neighbouring blocks are more than one level apart (the 2:1
/// balance of adaptive grids), finest first, so that one pass per level settles it.
///
/// Why: at a seam the decoder averages a coarse plane, lifted over `(r_max/r)³` cells, with
/// fine planes, a blend that the error estimates of whole levels do not see. Measured at a
/// budget of 0.2 with 8-voxel blocks: ADIS16480 (flat faces at level 128 beside sharp edges at
/// 512) had p2s 0.0167 ×10⁻³ against 0.0147 for pivot-256; with levels 256 and 512 alone
/// 0.0113 at a budget of 0.3, with 128 and 512 alone 0.0171.
fn balance(choice: &mut [usize], neighbours: &Neighbours) {
    let top = choice.iter().copied().max().unwrap_or(0);
    for level in (2..=top).rev() {
        for b in 0..choice.len() {
            if choice[b] != level {
                continue;
            }
            for &nb in &neighbours.list[neighbours.start[b]..neighbours.start[b + 1]] {
                let c = &mut choice[nb as usize];
                *c = (*c).max(level - 1);
            }
        }
    }
}

/// The allocation map of the active blocks `active` (ascending flat indices of a `blocks³`
/// grid) that spends at most `budget` tokens by the costs' estimates with the least estimated
/// error reachable by a Lagrange multiplier (module docs), and the record of how it was chosen.
///
/// Fails when the budget is below the coarsest level's tokens (no allocation fits) or above
/// the finest level's (the budget asks for more tokens than `pivot-r_max` has).
pub fn allocate_budget(
    blocks: u32,
    active: &[u32],
    costs: &LevelCosts,
    budget: Budget,
) -> Result<(BlockMap, BudgetRecord)> {
    budget.validate()?;
    let levels = costs.errors.first().map_or(0, Vec::len);
    if levels == 0 || costs.errors.len() != active.len() || costs.tokens.len() != active.len() {
        return Err(Error::options("a budgeted allocation needs costs for every active block"));
    }
    let finest = costs.total_tokens(levels - 1);
    let coarsest = costs.total_tokens(0);
    let target = budget.tokens(finest);
    if target < coarsest {
        return Err(Error::options(format!(
            "budget {budget} ({target} tokens) is below the {coarsest} tokens of the coarsest level alone"
        )));
    }
    if target > finest {
        return Err(Error::options(format!(
            "budget {budget} ({target} tokens) is above the {finest} tokens of the finest level on every block (pivot-r_max)"
        )));
    }
    // Costs in units of the all-coarsest totals, so that λ is of order 1 whatever the mesh.
    let (e_scale, t_scale) = {
        let e: f64 = costs.errors.iter().map(|e| e[0]).sum();
        (if e > 0.0 { e } else { 1.0 }, coarsest.max(1) as f64)
    };
    let scaled = LevelCosts {
        errors: costs.errors.iter().map(|e| e.iter().map(|x| x / e_scale).collect()).collect(),
        tokens: costs.tokens.clone(),
    };
    let neighbours = Neighbours::new(blocks, active);
    let fits =
        |lambda: f64| scaled.tokens_of(&scaled.choose(lambda / t_scale, &neighbours)) <= target;
    let (mut lo, mut hi) = (0.0f64, 1.0f64);
    if fits(lo) {
        hi = 0.0;
    } else {
        // λ = ∞ gives the coarsest level everywhere, which fits; a finite λ past every
        // block's largest error gain per token does too.
        while !fits(hi) {
            lo = hi;
            hi *= 2.0;
        }
        for _ in 0..BISECTIONS {
            let mid = 0.5 * (lo + hi);
            // Past the last midpoint that `f64` holds, every step would leave the bracket as
            // it is (`fits(hi)` holds, `fits(lo)` does not).
            if mid <= lo || mid >= hi {
                break;
            }
            if fits(mid) { hi = mid } else { lo = mid }
        }
    }
    let choice = scaled.choose(hi / t_scale, &neighbours);
    let mut map = vec![BlockMap::INACTIVE; (blocks as usize).pow(3)];
    for (&b, &l) in active.iter().zip(&choice) {
        map[b as usize] = l as u8;
    }
    let record = BudgetRecord {
        budget,
        tokens: target,
        lambda: hi * e_scale / t_scale,
        estimated_tokens: costs.tokens_of(&choice),
        estimated_error: costs.error_of(&choice),
        demoted_blocks: 0,
    };
    Ok((BlockMap::new(blocks, map)?, record))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Three blocks, levels (coarse, fine): block 0 gains 9 error for 3 tokens, block 1 gains 1
    /// for 3, block 2 gains 4 for 3.
    fn costs() -> LevelCosts {
        LevelCosts {
            errors: vec![vec![10.0, 1.0], vec![2.0, 1.0], vec![5.0, 1.0]],
            tokens: vec![vec![1, 4], vec![1, 4], vec![1, 4]],
        }
    }

    #[test]
    fn the_budget_goes_to_the_largest_gains_per_token() {
        let active = [0u32, 1, 2];
        let level = |budget| {
            let (map, record) = allocate_budget(2, &active, &costs(), budget).expect("map");
            assert!(record.estimated_tokens <= record.tokens, "{record:?}");
            map.as_slice()[..3].to_vec()
        };
        assert_eq!(level(Budget::Tokens(3)), vec![0, 0, 0]);
        assert_eq!(level(Budget::Tokens(5)), vec![0, 0, 0]);
        assert_eq!(level(Budget::Tokens(6)), vec![1, 0, 0]);
        assert_eq!(level(Budget::Tokens(9)), vec![1, 0, 1]);
        assert_eq!(level(Budget::Tokens(12)), vec![1, 1, 1]);
        // A share of the finest level's 12 tokens.
        assert_eq!(level(Budget::Share(0.75)), vec![1, 0, 1]);
    }

    #[test]
    fn neighbours_of_the_finest_blocks_are_at_most_one_level_coarser() {
        // A row of 4 blocks along z with 3 levels: only block 3 gains from a finer level.
        let costs = LevelCosts {
            errors: vec![vec![1.0, 1.0, 1.0]; 3]
                .into_iter()
                .chain([vec![100.0, 50.0, 0.0]])
                .collect(),
            tokens: vec![vec![1, 4, 16]; 4],
        };
        let active = [0u32, 1, 2, 3];
        let (map, _) = allocate_budget(4, &active, &costs, Budget::Tokens(64)).expect("map");
        // Block 3 at the finest level, block 2 (its neighbour) raised to the middle one.
        assert_eq!(&map.as_slice()[..4], &[0, 0, 1, 2]);
        // A budget too small for both: block 3 stays one level down.
        let (map, _) = allocate_budget(4, &active, &costs, Budget::Tokens(20)).expect("map");
        assert_eq!(&map.as_slice()[..4], &[0, 0, 0, 1]);
    }

    #[test]
    fn absurd_budgets_are_refused() {
        let active = [0u32, 1, 2];
        for (budget, says) in [
            (Budget::Tokens(0), "at least 1"),
            (Budget::Tokens(2), "below the 3 tokens"),
            (Budget::Tokens(13), "above the 12 tokens"),
            (Budget::Share(0.0), "(0, 1]"),
            (Budget::Share(-0.5), "(0, 1]"),
            (Budget::Share(1.5), "(0, 1]"),
            (Budget::Share(f64::NAN), "(0, 1]"),
        ] {
            let err = allocate_budget(2, &active, &costs(), budget).expect_err("refused");
            assert!(err.to_string().contains(says), "{budget:?}: {err}");
        }
    }

    #[test]
    fn budgets_parse_as_counts_or_shares() {
        assert_eq!("120000".parse::<Budget>().expect("count"), Budget::Tokens(120_000));
        assert_eq!("0.15".parse::<Budget>().expect("share"), Budget::Share(0.15));
        for bad in ["0", "-3", "0.0", "1.5", "-0.2", "abc", "", "1e5"] {
            assert!(bad.parse::<Budget>().is_err(), "{bad}");
        }
    }
}
