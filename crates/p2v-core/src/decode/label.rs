//! Labels (SPEC §3, "closure by construction"): a binary inside/outside label for every grid
//! vertex, fixed before any geometry, so that marching cubes on the labels is closed for every
//! token set.
//!
//! **Construction.** The cells that hold a token's plane are *covered*; the other cells of the
//! grid split into face-connected *regions*, and the outside of the grid is one more region,
//! forced outside, that every region touching the grid's border joins.
//!
//! 1. A region's label is the vote of the averaged field at the covered-cell vertices that
//!    touch it (a vertex touches a region when one of its 8 cells is an uncovered cell of it),
//!    each vote saturated at [`VOTE_SATURATION`]` · h`; a tie is outside.
//! 2. A covered-cell vertex on the grid's border is outside; one that touches regions of one
//!    label takes it; one that touches both labels (a *conflict* vertex) or none keeps the sign
//!    of its averaged value. A vertex of uncovered cells only has its region's label (its 8
//!    cells are face-connected, so they lie in one region).
//! 3. Values follow labels: a covered-cell vertex whose averaged value has the other sign gets
//!    [`FIXED_MAGNITUDE`]` · h` on its label's side ([`Labels::fixes`]).
//! 4. An uncovered cell whose corners have both labels has a conflict vertex as a corner (every
//!    other corner of it has its region's label); those cells are added to the meshed cells
//!    ([`Labels::growth`]), their uncovered corners valued [`GROWN_MAGNITUDE`]` · h` on their
//!    region's side: geometry, never topology. At most 8 cells per conflict vertex, in one step:
//!    there is no bound to hit.
//!
//! **Invariant.** Every grid vertex has one binary label, a function of the vertex alone; the
//! border of the grid is outside; every cell whose corners have both labels is meshed, with
//! corner values whose signs are the labels. Marching cubes with the face-consistent table of
//! [`crate::decode::cube`] cuts each cell face by its 4 corner labels alone, so each triangle
//! edge on a cell face is shared by the two cells of that face (both meshed, since the face has
//! both labels), and each interior diagonal by two triangles of its own cell: every mesh edge
//! has exactly two triangles, wound oppositely, and no cell on the grid's border has a
//! crossing there. The output is closed, manifold along edges and consistently oriented, and no
//! later step deletes triangles. The averaged planes decide where the surface is, never whether
//! it is closed.
//!
//! **Holes** ([`label_fixes`]' `close_holes`, for tokens a model predicted): the regions are
//! those of the covered cells' closing ([`CoveredRuns::closing`]), so that a hole of 1–2 cells
//! in a shell does not join its inside to the outside. A hole cell's vertices that no covered
//! cell has take the label of the regions they touch, or outside; every hole cell whose corners
//! have both labels is added, its bare corners valued like a grown cell's. The invariant holds
//! as it is stated: the labels are still a function of the vertex, and every cell with both
//! labels is meshed.
//!
//! **Cost.** Regions by runs: per row `(i, j)` of the grid the uncovered cells form runs along
//! `k`, and union-find unites the overlapping runs of face-adjacent rows: `O(r² + S)` for `S`
//! runs of covered cells. Votes and labels read the field at the covered-cell vertices that
//! touch an uncovered cell (the border of the covered set), once each; columns of vertices in
//! parallel, sums in column order, so the result does not depend on the thread count.

use glam::UVec3;
use rayon::prelude::*;

use crate::decode::cube::CORNER_OFFSETS;
use crate::geom::grid::{Grid, pack, unpack};

/// A vertex's vote for the label of a region saturates at this fraction of `h`, so that a
/// region's label is the majority of its vertices' signs, values only weighing vertices that sit
/// on the surface. Votes proportional to the value up to `h` let a few far vertices outvote many
/// near ones, and far values are the least trustworthy: they come from planes extrapolated past
/// a sharp edge (measured with the sign fixes of `field::crack_sign_fixes`: a pyramid-512 of
/// fandisk kept a 33-edge hole at a seam with votes clamped at `h`, none at `0.01 h`).
pub const VOTE_SATURATION: f32 = 0.01;

/// Magnitude, as a fraction of `h`, given to a vertex whose averaged value has the other sign
/// than its label: the planes disagreed with the side the vertex must be on, so the surface is
/// pulled onto it (at the `field::ZERO_SNAP` noise level, which it survives) rather than guessed
/// farther away.
pub const FIXED_MAGNITUDE: f32 = 1e-4;

/// Magnitude, as a fraction of `h`, of the value of an uncovered corner of a grown cell: no
/// plane says where the surface is there, and half a cell keeps the vertices of the cell's
/// crossing edges near the covered side without touching the corner.
pub const GROWN_MAGNITUDE: f32 = 0.5;

/// The covered cells of a grid as runs along `k`: per row `(i, j)`, the disjoint, ascending
/// half-open intervals `[a, b)` of covered `k`, adjacent ones merged.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct CoveredRuns {
    res: u32,
    /// Per row `i · res + j`, where its runs start in `runs`; one more entry at the end.
    starts: Vec<u32>,
    runs: Vec<[u32; 2]>,
}

impl CoveredRuns {
    /// The runs of the cells `keys` (ascending packed keys on a grid of resolution `res`).
    /// Cost `O(r² + C)`.
    pub fn from_cells(res: u32, keys: &[u64]) -> Self {
        let rows = (res as usize).pow(2);
        let mut starts = Vec::with_capacity(rows + 1);
        let mut runs: Vec<[u32; 2]> = Vec::new();
        for &key in keys {
            let c = unpack(key);
            let row = (c.x * res + c.y) as usize;
            let same_row = starts.len() == row + 1;
            while starts.len() <= row {
                starts.push(runs.len() as u32);
            }
            match runs.last_mut() {
                Some(last) if same_row && last[1] == c.z => last[1] = c.z + 1,
                _ => runs.push([c.z, c.z + 1]),
            }
        }
        starts.resize(rows + 1, runs.len() as u32);
        CoveredRuns { res, starts, runs }
    }

    /// The runs of the blocks `blocks` (lowest cell, edge in cells; disjoint, inside the grid
    /// of resolution `res`), in any order: a token of factor `m` covers an `m³` block of
    /// decode cells, `m²` rows of one interval each. Cost `O(r² + N m² log m)` for `N` blocks.
    pub fn from_blocks(res: u32, blocks: &[(UVec3, u32)]) -> Self {
        let rows = (res as usize).pow(2);
        let mut counts = vec![0u32; rows + 1];
        for &(lo, m) in blocks {
            for i in lo.x..lo.x + m {
                for j in lo.y..lo.y + m {
                    counts[(i * res + j) as usize + 1] += 1;
                }
            }
        }
        for r in 0..rows {
            counts[r + 1] += counts[r];
        }
        let mut next = counts.clone();
        let mut intervals = vec![[0u32; 2]; counts[rows] as usize];
        for &(lo, m) in blocks {
            for i in lo.x..lo.x + m {
                for j in lo.y..lo.y + m {
                    let row = (i * res + j) as usize;
                    intervals[next[row] as usize] = [lo.z, lo.z + m];
                    next[row] += 1;
                }
            }
        }
        let mut starts = Vec::with_capacity(rows + 1);
        let mut runs: Vec<[u32; 2]> = Vec::with_capacity(intervals.len());
        for r in 0..rows {
            starts.push(runs.len() as u32);
            let row = &mut intervals[counts[r] as usize..counts[r + 1] as usize];
            row.sort_unstable();
            let first = runs.len();
            for &[a, b] in row.iter() {
                let in_row = runs.len() > first;
                match runs.last_mut() {
                    Some(last) if in_row && last[1] == a => last[1] = b,
                    _ => runs.push([a, b]),
                }
            }
        }
        starts.push(runs.len() as u32);
        CoveredRuns { res, starts, runs }
    }

    /// The covered cells of slab `i` (every row `(i, j)`).
    fn cells_in_slab(&self, i: u32) -> usize {
        let rows = (i * self.res) as usize..((i + 1) * self.res) as usize;
        let runs = &self.runs[self.starts[rows.start] as usize..self.starts[rows.end] as usize];
        runs.iter().map(|&[a, b]| (b - a) as usize).sum()
    }

    /// The runs of row `(i, j)`.
    #[inline]
    fn row(&self, i: u32, j: u32) -> &[[u32; 2]] {
        let r = (i * self.res + j) as usize;
        &self.runs[self.starts[r] as usize..self.starts[r + 1] as usize]
    }

    /// The morphological closing of the covered cells by a 3×3×3 cube: the cells all of whose
    /// 27 neighbours lie within one cell (Chebyshev) of a covered cell, and the covered cells.
    /// It fills holes up to 2 cells wide in a shell of covered cells; cells on the grid's border
    /// are added only when covered. Cost `O(r² + 9 S)` over rows of runs.
    pub fn closing(&self) -> CoveredRuns {
        let res = self.res;
        let rows_around = |i: u32, j: u32| {
            (i.saturating_sub(1)..(i + 2).min(res))
                .flat_map(move |a| (j.saturating_sub(1)..(j + 2).min(res)).map(move |b| (a, b)))
        };
        let from_rows = |row: &dyn Fn(u32, u32) -> Vec<[u32; 2]>| {
            let mut starts = Vec::with_capacity((res as usize).pow(2) + 1);
            let mut runs = Vec::new();
            for i in 0..res {
                for j in 0..res {
                    starts.push(runs.len() as u32);
                    runs.extend(row(i, j));
                }
            }
            starts.push(runs.len() as u32);
            CoveredRuns { res, starts, runs }
        };
        // Dilation: the 9 rows around, each run grown by one cell along `k`.
        let dilated = from_rows(&|i, j| {
            let grown: Vec<[u32; 2]> = rows_around(i, j)
                .flat_map(|(a, b)| self.row(a, b).iter())
                .map(|&[lo, hi]| [lo.saturating_sub(1), (hi + 1).min(res)])
                .collect();
            union(grown)
        });
        // Erosion: within every one of the 9 rows around (the outside of the grid is not
        // dilated), each run shrunk by one cell; then the covered cells again.
        from_rows(&|i, j| {
            let on_border = i == 0 || j == 0 || i == res - 1 || j == res - 1;
            let mut kept: Vec<[u32; 2]> = if on_border {
                Vec::new()
            } else {
                let mut acc: Vec<[u32; 2]> = vec![[0, res]];
                for (a, b) in rows_around(i, j) {
                    let shrunk = dilated.row(a, b).iter().filter_map(|&[lo, hi]| {
                        let (lo, hi) = (lo + 1, hi.saturating_sub(1));
                        (lo < hi).then_some([lo, hi])
                    });
                    acc = intersect(&acc, &shrunk.collect::<Vec<_>>());
                    if acc.is_empty() {
                        break;
                    }
                }
                acc
            };
            kept.extend_from_slice(self.row(i, j));
            union(kept)
        })
    }

    /// The cells of `self` that `other` (a grid of the same resolution) does not cover,
    /// ascending keys.
    pub fn cells_not_in(&self, other: &CoveredRuns) -> Vec<u64> {
        let mut out = Vec::new();
        for i in 0..self.res {
            for j in 0..self.res {
                for &[lo, hi] in self.row(i, j) {
                    let c = UVec3::new(i, j, 0);
                    out.extend((lo..hi).map(|k| c + UVec3::Z * k).filter(|&c| !other.covers(c)));
                }
            }
        }
        out.into_iter().map(pack).collect()
    }

    /// Whether cell `c` (on the grid) is covered.
    pub fn covers(&self, c: UVec3) -> bool {
        let row = self.row(c.x, c.y);
        let i = row.partition_point(|run| run[1] <= c.z);
        row.get(i).is_some_and(|run| run[0] <= c.z)
    }
}

/// What [`label_fixes`] decides: the values that make the field follow the labels, the cells to
/// add, and counts for the reports.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Labels {
    /// The new value of every covered-cell vertex whose averaged value disagrees with its label,
    /// by packed vertex key, ascending.
    pub fixes: Vec<(u64, f32)>,
    /// The uncovered cells whose corners have both labels (ascending keys) and the values of
    /// their corners that no covered cell has (ascending keys); never capped.
    pub growth: Grown,
    /// Regions of uncovered cells, the outside of the grid included.
    pub regions: usize,
    /// Covered-cell vertices that touch regions of both labels.
    pub conflict_vertices: usize,
}

/// The cells that labelling adds, and the values of the vertices they bring.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Grown {
    /// Packed keys of the added cells, ascending.
    pub cells: Vec<u64>,
    /// The value of every corner of an added cell that no covered cell has, by packed vertex
    /// key, ascending.
    pub new_values: Vec<(u64, f32)>,
}

/// Union-find over runs, node 0 the outside of the grid; the smaller root wins, so the outside
/// stays root 0 and the result does not depend on the order of unions.
struct Forest(Vec<u32>);

impl Forest {
    fn root(&mut self, mut x: u32) -> u32 {
        while self.0[x as usize] != x {
            let up = self.0[self.0[x as usize] as usize];
            self.0[x as usize] = up;
            x = up;
        }
        x
    }

    fn unite(&mut self, a: u32, b: u32) {
        let (a, b) = (self.root(a), self.root(b));
        if a != b {
            self.0[a.max(b) as usize] = a.min(b);
        }
    }
}

/// The regions of uncovered cells: per row, its uncovered runs, and each run's region.
struct Regions {
    res: u32,
    /// Per row, where its uncovered runs start in `runs`; one more entry at the end.
    starts: Vec<u32>,
    runs: Vec<[u32; 2]>,
    /// Per uncovered run, its region: the root run's node (0 the outside).
    region: Vec<u32>,
    count: usize,
}

impl Regions {
    fn new(covered: &CoveredRuns) -> Self {
        let res = covered.res;
        let rows = (res as usize).pow(2);
        let mut starts = Vec::with_capacity(rows + 1);
        let mut runs = Vec::with_capacity(rows + covered.runs.len());
        for i in 0..res {
            for j in 0..res {
                starts.push(runs.len() as u32);
                let mut k = 0;
                for &[a, b] in covered.row(i, j) {
                    if a > k {
                        runs.push([k, a]);
                    }
                    k = b;
                }
                if k < res {
                    runs.push([k, res]);
                }
            }
        }
        starts.push(runs.len() as u32);
        // Node `n + 1` is run `n`.
        let mut forest = Forest((0..=runs.len() as u32).collect());
        let row_runs = |i: u32, j: u32| {
            let r = (i * res + j) as usize;
            starts[r] as usize..starts[r + 1] as usize
        };
        for i in 0..res {
            for j in 0..res {
                let own = row_runs(i, j);
                let on_border = i == 0 || j == 0 || i == res - 1 || j == res - 1;
                for n in own.clone() {
                    if on_border || runs[n][0] == 0 || runs[n][1] == res {
                        forest.unite(0, n as u32 + 1);
                    }
                }
                for (ni, nj) in [(i + 1, j), (i, j + 1)] {
                    if ni >= res || nj >= res {
                        continue;
                    }
                    let other = row_runs(ni, nj);
                    let (mut a, mut b) = (own.start, other.start);
                    while a < own.end && b < other.end {
                        let (ra, rb) = (runs[a], runs[b]);
                        if ra[0].max(rb[0]) < ra[1].min(rb[1]) {
                            forest.unite(a as u32 + 1, b as u32 + 1);
                        }
                        if ra[1] <= rb[1] {
                            a += 1;
                        } else {
                            b += 1;
                        }
                    }
                }
            }
        }
        let region: Vec<u32> = (1..=runs.len() as u32).map(|n| forest.root(n)).collect();
        let mut roots: Vec<u32> = region.iter().copied().chain([0]).collect();
        roots.sort_unstable();
        roots.dedup();
        Regions { res, starts, runs, region, count: roots.len() }
    }

    /// The uncovered runs of row `(i, j)` and the index of its first one.
    #[inline]
    fn row(&self, i: u32, j: u32) -> (usize, &[[u32; 2]]) {
        let r = (i * self.res + j) as usize;
        let first = self.starts[r] as usize;
        (first, &self.runs[first..self.starts[r + 1] as usize])
    }

    /// The region of cell `c` (signed coordinates: outside the grid is region 0), or `None`
    /// when it is covered.
    #[inline]
    fn of(&self, c: glam::IVec3) -> Option<u32> {
        let res = self.res as i32;
        if c.min_element() < 0 || c.max_element() >= res {
            return Some(0);
        }
        let c = c.as_uvec3();
        let (first, row) = self.row(c.x, c.y);
        let i = row.partition_point(|run| run[1] <= c.z);
        row.get(i).filter(|run| run[0] <= c.z).map(|_| self.region[first + i])
    }
}

/// A covered-cell vertex that touches a region (or the outside of the grid).
struct Touching {
    key: u64,
    value: f32,
    /// Its region set: an index into the sets [`touching_vertices`] returns.
    set: u32,
}

/// Up to 8 distinct regions, ascending, padded with `u32::MAX`.
type RegionSet = [u32; 8];

/// What a cell is to the sweep of [`touching_vertices`]: covered, or the region it lies in
/// (0 outside the grid).
const COVERED: u32 = u32::MAX;

/// The 8 cells around a grid vertex as a bit set, bit `c` for the cell `v - CORNER_OFFSETS[c]`
/// that has the vertex as its corner `c`: every one of them, for a value read where nothing
/// is known of which are covered.
pub const ALL_CELLS: u8 = u8::MAX;

/// For each corner `c`, the slot of its cell in the sweep's 8 cells of a vertex: rows
/// `(x - 1, y - 1)`, `(x - 1, y)`, `(x, y - 1)`, `(x, y)`, each below (`z - 1`) then above.
const SWEEP_SLOT: [usize; 8] = {
    let mut slots = [0; 8];
    let mut c = 0;
    while c < 8 {
        let [ox, oy, oz] = CORNER_OFFSETS[c];
        slots[c] = 2 * (2 * (1 - ox as usize) + (1 - oy as usize)) + (1 - oz as usize);
        c += 1;
    }
    slots
};

/// The labels of the grid of `covered` (module docs): the fixes that make the field follow
/// them and the cells to add. `value(v, cells)` gives the averaged field at a covered-cell
/// vertex (as marching cubes would read it, snapped); `cells` has the bits of the vertex's
/// cells that may be covered ([`ALL_CELLS`] where the sweep did not look), so that a lookup
/// can skip the others, about half of them. It is called once per covered-cell vertex that
/// touches an uncovered cell or the grid's border, from several threads.
pub fn label_fixes(
    covered: &CoveredRuns,
    grid: Grid,
    close_holes: bool,
    value: impl Fn(UVec3, u8) -> Option<f32> + Sync,
) -> Labels {
    let res = grid.res();
    let h = grid.h() as f32;
    let closed = if close_holes {
        std::borrow::Cow::Owned(covered.closing())
    } else {
        std::borrow::Cow::Borrowed(covered)
    };
    let regions = Regions::new(&closed);
    let (touching, sets) = touching_vertices(&closed, &regions, &value);
    // Whether grid vertex `w` is a corner of a covered cell (not only of hole cells).
    let on_covered = |w: UVec3| {
        CORNER_OFFSETS.iter().any(|o| {
            let o = UVec3::from(o.map(u32::from));
            w.cmpge(o).all() && (w - o).max_element() < res && covered.covers(w - o)
        })
    };
    // Votes in key order: deterministic sums.
    let mut votes = vec![0.0f64; regions.runs.len() + 1];
    let clamp = VOTE_SATURATION * h;
    for t in &touching {
        let v = unpack(t.key);
        if v.min_element() == 0 || v.max_element() == res {
            continue;
        }
        for &r in sets[t.set as usize].iter().take_while(|&&r| r != u32::MAX) {
            votes[r as usize] += f64::from(t.value.clamp(-clamp, clamp));
        }
    }
    let inside = |r: u32| r != 0 && votes[r as usize] < 0.0;
    // Each touching vertex's label, and whether it is a conflict vertex.
    let labelled: Vec<(bool, bool)> = touching
        .par_iter()
        .map(|t| {
            let v = unpack(t.key);
            if v.min_element() == 0 || v.max_element() == res {
                return (false, false);
            }
            let mut labels =
                sets[t.set as usize].iter().take_while(|&&r| r != u32::MAX).map(|&r| inside(r));
            let first = labels.next().unwrap_or(t.value < 0.0);
            if labels.all(|l| l == first) { (first, false) } else { (t.value < 0.0, true) }
        })
        .collect();
    // Hole cells' own vertices have no value to fix: the growth values them.
    let fixes: Vec<(u64, f32)> = touching
        .iter()
        .zip(&labelled)
        .filter(|(t, (label, _))| {
            (t.value < 0.0) != *label && (!close_holes || on_covered(unpack(t.key)))
        })
        .map(|(t, &(label, _))| {
            (t.key, if label { -FIXED_MAGNITUDE * h } else { FIXED_MAGNITUDE * h })
        })
        .collect();
    let label_of =
        |key: u64| touching.binary_search_by_key(&key, |t| t.key).ok().map(|i| labelled[i].0);
    // A vertex's label: a touching vertex's, else that of `side` (a region's vertex), else its
    // value's sign (a vertex of covered and hole cells only), else outside (of hole cells only).
    let vertex_label = |w: u64, side: Option<bool>| {
        label_of(w).or(side).unwrap_or_else(|| value(unpack(w), ALL_CELLS).is_some_and(|x| x < 0.0))
    };
    let mixed = |c: UVec3, side: Option<bool>| {
        let mut corners = CORNER_OFFSETS
            .iter()
            .map(|d| vertex_label(pack(c + UVec3::from(d.map(u32::from))), side));
        let first = corners.next().unwrap_or(false);
        corners.any(|l| l != first)
    };
    // The uncovered cells at conflict vertices whose corners have both labels.
    let mut cells: Vec<(u64, Option<bool>)> = touching
        .par_iter()
        .zip(&labelled)
        .filter(|(_, (_, conflict))| *conflict)
        .flat_map_iter(|(t, _)| {
            let v = unpack(t.key).as_ivec3();
            let regions = &regions;
            CORNER_OFFSETS.iter().filter_map(move |o| {
                let c = v - glam::IVec3::from(o.map(i32::from));
                if c.min_element() < 0 || c.max_element() >= res as i32 {
                    return None;
                }
                let side = Some(inside(regions.of(c)?));
                let c = c.as_uvec3();
                mixed(c, side).then_some((pack(c), side))
            })
        })
        .collect();
    // The hole cells whose corners have both labels: they close the holes.
    if close_holes {
        let holes = closed.cells_not_in(covered);
        cells.par_extend(
            holes.into_par_iter().filter(|&c| mixed(unpack(c), None)).map(|c| (c, None)),
        );
    }
    cells.par_sort_unstable();
    cells.dedup();
    // The corners of the added cells that no covered cell has, on their label's side.
    let mut new_values: Vec<(u64, f32)> = cells
        .iter()
        .flat_map(|&(c, side)| {
            let c = unpack(c);
            CORNER_OFFSETS.iter().filter_map(move |d| {
                let w = c + UVec3::from(d.map(u32::from));
                let bare = if close_holes { !on_covered(w) } else { label_of(pack(w)).is_none() };
                let x =
                    if vertex_label(pack(w), side) { -GROWN_MAGNITUDE } else { GROWN_MAGNITUDE };
                bare.then_some((pack(w), x * h))
            })
        })
        .collect();
    new_values.sort_unstable_by_key(|e| e.0);
    new_values.dedup_by_key(|e| e.0);
    Labels {
        fixes,
        growth: Grown { cells: cells.into_iter().map(|c| c.0).collect(), new_values },
        regions: regions.count,
        conflict_vertices: labelled.iter().filter(|l| l.1).count(),
    }
}

/// The covered-cell vertices that touch an uncovered cell or the outside of the grid, in key
/// order, with their values and region sets (indices into the second list).
///
/// Columns of vertices in parallel by `x` slab. Along a column `(x, y)` the 8 cells of vertex
/// `z` are those of the 4 cell rows around it at `z - 1` and `z`; a sweep over the rows'
/// segments (covered runs and uncovered runs with their regions) finds each vertex's cells
/// without a search, and between two segment ends every vertex has the same cells, so the
/// touching test and the region set are made once per stretch. Cost `O(r² + S + T)` for `S`
/// segments and `T` touching vertices, plus `T` calls of `value`.
fn touching_vertices(
    covered: &CoveredRuns,
    regions: &Regions,
    value: &(impl Fn(UVec3, u8) -> Option<f32> + Sync),
) -> (Vec<Touching>, Vec<RegionSet>) {
    let res = covered.res;
    // A slab's touching vertices are corners of the covered cells of the cell slabs on its two
    // sides, 4 per cell: room for them all up front saves regrowing each slab's list (a tenth
    // of the sweep), and the pages never written are never touched.
    let cells_in_slab: Vec<usize> =
        (0..res).into_par_iter().map(|i| covered.cells_in_slab(i)).collect();
    let slabs: Vec<(Vec<Touching>, Vec<RegionSet>)> = (0..=res)
        .into_par_iter()
        .map(|x| {
            let around = [x.checked_sub(1), Some(x)];
            let bound: usize =
                around.iter().flatten().filter_map(|&i| cells_in_slab.get(i as usize)).sum();
            let mut out = (Vec::with_capacity(4 * bound), Vec::new());
            let mut scratch = Scratch::default();
            for y in 0..=res {
                column_touching(covered, regions, x, y, &mut scratch, value, &mut out);
            }
            out
        })
        .collect();
    let mut touching = Vec::with_capacity(slabs.iter().map(|s| s.0.len()).sum());
    let mut sets = Vec::new();
    for (slab, slab_sets) in slabs {
        let offset = sets.len() as u32;
        touching.extend(slab.into_iter().map(|t| Touching { set: t.set + offset, ..t }));
        sets.extend(slab_sets);
    }
    (touching, sets)
}

/// What [`column_touching`] reuses from column to column: the segments of the 4 rows around
/// it and the vertices where they begin.
#[derive(Default)]
struct Scratch {
    rows: [Vec<[u32; 3]>; 4],
    ends: Vec<u32>,
}

/// [`touching_vertices`] of column `(x, y)`, appended to `out`.
fn column_touching(
    covered: &CoveredRuns,
    regions: &Regions,
    x: u32,
    y: u32,
    scratch: &mut Scratch,
    value: &impl Fn(UVec3, u8) -> Option<f32>,
    out: &mut (Vec<Touching>, Vec<RegionSet>),
) {
    let Scratch { rows, ends } = scratch;
    let res = covered.res;
    let around = [
        (x.wrapping_sub(1), y.wrapping_sub(1)),
        (x.wrapping_sub(1), y),
        (x, y.wrapping_sub(1)),
        (x, y),
    ];
    let inside = |&(i, j): &(u32, u32)| i < res && j < res;
    if !around.iter().filter(|r| inside(r)).any(|&(i, j)| !covered.row(i, j).is_empty()) {
        return;
    }
    // Each row's segments `[a, b, what]`, ascending and tiling `0..res`.
    for (segments, &(i, j)) in rows.iter_mut().zip(&around) {
        segments.clear();
        if !inside(&(i, j)) {
            segments.push([0, res, 0]);
            continue;
        }
        let (first, uncovered) = regions.row(i, j);
        let mut covered = covered.row(i, j).iter().peekable();
        for (n, &[a, b]) in uncovered.iter().enumerate() {
            while let Some(&[c, d]) = covered.next_if(|run| run[0] < a) {
                segments.push([c, d, COVERED]);
            }
            segments.push([a, b, regions.region[first + n]]);
        }
        segments.extend(covered.map(|&[c, d]| [c, d, COVERED]));
    }
    // The vertices where some row's segment begins, and the grid's last one.
    ends.clear();
    ends.extend(rows.iter().flatten().map(|s| s[0]).chain([res]));
    ends.sort_unstable();
    ends.dedup();
    let mut cursor = [0usize; 4];
    let (touching, sets) = out;
    let mut emit = |cells: [u32; 8], zs: std::ops::Range<u32>| {
        if !cells.contains(&COVERED) || cells.iter().all(|&c| c == COVERED) {
            return;
        }
        let mut set = cells.map(|c| if c == COVERED { u32::MAX } else { c });
        // Most vertices of a shell of cells touch one region only: its set needs no sort.
        let lowest = set.iter().copied().min().unwrap_or(u32::MAX);
        if set.iter().all(|&r| r == lowest || r == u32::MAX) {
            set = [u32::MAX; 8];
            set[0] = lowest;
        } else {
            set.sort_unstable();
            let mut n = 0;
            for k in 0..8 {
                if set[k] != u32::MAX && (n == 0 || set[n - 1] != set[k]) {
                    set[n] = set[k];
                    n += 1;
                }
            }
            set[n..].fill(u32::MAX);
        }
        if sets.last() != Some(&set) {
            sets.push(set);
        }
        let index = sets.len() as u32 - 1;
        let covered_cells =
            (0..8).filter(|&c| cells[SWEEP_SLOT[c]] == COVERED).fold(0u8, |m, c| m | 1 << c);
        for z in zs {
            let v = UVec3::new(x, y, z);
            let value = value(v, covered_cells).unwrap_or(0.0);
            touching.push(Touching { key: pack(v), value, set: index });
        }
    };
    for (e, &z) in ends.iter().enumerate() {
        // Vertex `z`: cells `z - 1` (the outside for 0) and `z` (the outside for `res`).
        let mut cells = [0u32; 8];
        for (r, segments) in rows.iter().enumerate() {
            let below = if z == 0 { 0 } else { segments[cursor[r]][2] };
            while cursor[r] < segments.len() && segments[cursor[r]][1] <= z {
                cursor[r] += 1;
            }
            let above = segments.get(cursor[r]).map_or(0, |s| s[2]);
            cells[2 * r] = below;
            cells[2 * r + 1] = above;
        }
        emit(cells, z..z + 1);
        // The vertices up to the next end: both cells of each row in the row's segment at `z`.
        if let Some(&next) = ends.get(e + 1)
            && next > z + 1
        {
            let mut cells = [0u32; 8];
            for (r, segments) in rows.iter().enumerate() {
                cells[2 * r] = segments[cursor[r]][2];
                cells[2 * r + 1] = segments[cursor[r]][2];
            }
            emit(cells, z + 1..next);
        }
    }
}

/// The union of half-open intervals in any order, as disjoint ascending intervals (touching
/// ones merged).
fn union(mut runs: Vec<[u32; 2]>) -> Vec<[u32; 2]> {
    runs.sort_unstable();
    let mut merged: Vec<[u32; 2]> = Vec::with_capacity(runs.len());
    for r in runs {
        match merged.last_mut() {
            Some(last) if r[0] <= last[1] => last[1] = last[1].max(r[1]),
            _ => merged.push(r),
        }
    }
    merged
}

/// The intersection of two lists of disjoint ascending half-open intervals.
fn intersect(a: &[[u32; 2]], b: &[[u32; 2]]) -> Vec<[u32; 2]> {
    let mut out = Vec::new();
    let (mut i, mut j) = (0, 0);
    while i < a.len() && j < b.len() {
        let (lo, hi) = (a[i][0].max(b[j][0]), a[i][1].min(b[j][1]));
        if lo < hi {
            out.push([lo, hi]);
        }
        if a[i][1] <= b[j][1] {
            i += 1;
        } else {
            j += 1;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use glam::DVec3;
    use rand::{Rng, SeedableRng};
    use rand_pcg::Pcg64;

    use super::*;
    use crate::decode::{DecodeOptions, decode_with};
    use crate::format::{BlockMap, FORMAT_VERSION, PivotRecord, TokenMeta, TokenSet};
    use crate::geom::normalize::Normalization;
    use crate::stages::Stages;

    #[test]
    fn runs_from_cells_and_from_blocks_agree_and_answer_covers() {
        let res = 12;
        let blocks = [(UVec3::new(0, 0, 0), 2), (UVec3::new(0, 0, 2), 2), (UVec3::new(6, 3, 9), 3)];
        let mut keys: Vec<u64> = blocks
            .iter()
            .flat_map(|&(lo, m)| {
                (0..m * m * m).map(move |i| pack(lo + UVec3::new(i / (m * m), i / m % m, i % m)))
            })
            .collect();
        keys.sort_unstable();
        let a = CoveredRuns::from_cells(res, &keys);
        assert_eq!(a, CoveredRuns::from_blocks(res, &blocks));
        // The two blocks of the first rows merge into one run.
        assert_eq!(a.row(0, 0), &[[0, 4]]);
        for i in 0..res * res * res {
            let c = UVec3::new(i / (res * res), i / res % res, i % res);
            assert_eq!(a.covers(c), keys.binary_search(&pack(c)).is_ok(), "{c}");
        }
    }

    /// A random set of cells as runs: a resolution in `res`, each cell covered with a
    /// probability drawn from `density`.
    fn random_runs(
        rng: &mut Pcg64,
        res: std::ops::Range<u32>,
        density: std::ops::Range<f64>,
    ) -> (u32, CoveredRuns) {
        let res = rng.random_range(res);
        let density = rng.random_range(density);
        let keys: Vec<u64> = (0..res.pow(3))
            .map(|i| UVec3::new(i / (res * res), i / res % res, i % res))
            .filter(|_| rng.random_bool(density))
            .map(pack)
            .collect();
        (res, CoveredRuns::from_cells(res, &keys))
    }

    #[test]
    fn the_sweep_finds_the_touching_vertices_and_regions_a_per_vertex_search_finds() {
        let mut rng = Pcg64::seed_from_u64(11);
        for case in 0..60 {
            let (res, runs) = random_runs(&mut rng, 1..10u32, 0.05..0.95);
            let regions = Regions::new(&runs);
            let plain = |v: UVec3| Some((v.x * 100 + v.y * 10 + v.z) as f32);
            // The sweep's covered cells of each vertex are its covered cells.
            let value = |v: UVec3, cells: u8| {
                let covered = (0..8).filter(|&c| {
                    let o = UVec3::from(CORNER_OFFSETS[c].map(u32::from));
                    v.cmpge(o).all() && (v - o).max_element() < res && runs.covers(v - o)
                });
                assert_eq!(cells, covered.fold(0, |m, c| m | 1 << c), "case {case}, vertex {v}");
                plain(v)
            };
            let (touching, sets) = touching_vertices(&runs, &regions, &value);
            let mut expected = Vec::new();
            for i in 0..(res + 1).pow(3) {
                let v = UVec3::new(i / (res + 1).pow(2), i / (res + 1) % (res + 1), i % (res + 1));
                let cells = CORNER_OFFSETS
                    .map(|o| regions.of(v.as_ivec3() - glam::IVec3::from(o.map(i32::from))));
                if cells.iter().all(Option::is_some) || cells.iter().all(Option::is_none) {
                    continue;
                }
                let mut set: Vec<u32> = cells.iter().flatten().copied().collect();
                set.sort_unstable();
                set.dedup();
                expected.push((pack(v), plain(v).expect("a value everywhere"), set));
            }
            let found: Vec<(u64, f32, Vec<u32>)> = touching
                .iter()
                .map(|t| {
                    let set = sets[t.set as usize].iter().copied().filter(|&r| r != u32::MAX);
                    (t.key, t.value, set.collect())
                })
                .collect();
            assert_eq!(found, expected, "case {case}, res {res}");
        }
    }

    #[test]
    fn the_closing_of_runs_is_the_closing_of_a_brute_force_search() {
        let mut rng = Pcg64::seed_from_u64(5);
        for case in 0..40 {
            let (res, runs) = random_runs(&mut rng, 1..12u32, 0.05..0.9);
            let closed = runs.closing();
            let near = |c: glam::IVec3, d: i32| {
                (0..27).map(|n| glam::IVec3::new(n / 9 - 1, n / 3 % 3 - 1, n % 3 - 1) * d).any(
                    |o| {
                        let y = c + o;
                        y.min_element() >= 0
                            && y.max_element() < res as i32
                            && runs.covers(y.as_uvec3())
                    },
                )
            };
            for i in 0..res.pow(3) {
                let c = UVec3::new(i / (res * res), i / res % res, i % res);
                let ci = c.as_ivec3();
                let dilated = |y: glam::IVec3| {
                    (0..27)
                        .any(|n| near(y + glam::IVec3::new(n / 9 - 1, n / 3 % 3 - 1, n % 3 - 1), 0))
                };
                let eroded = (0..27).all(|n| {
                    let y = ci + glam::IVec3::new(n / 9 - 1, n / 3 % 3 - 1, n % 3 - 1);
                    y.min_element() >= 0 && y.max_element() < res as i32 && dilated(y)
                });
                let expected = runs.covers(c) || eroded;
                assert_eq!(closed.covers(c), expected, "case {case}, res {res}, cell {c}");
            }
        }
    }

    #[test]
    fn closing_holes_keeps_the_inside_of_a_shell_with_a_hole() {
        let res = 10;
        let shell = |c: UVec3| c.min_element() >= 2 && c.max_element() <= 7;
        let wall = |c: UVec3| shell(c) && (c.min_element() == 2 || c.max_element() == 7);
        let hole = |c: UVec3| c == UVec3::new(4, 4, 2) || c == UVec3::new(5, 4, 2);
        let keys: Vec<u64> = (0..res * res * res)
            .map(|i| UVec3::new(i / (res * res), i / res % res, i % res))
            .filter(|&c| wall(c) && !hole(c))
            .map(pack)
            .collect();
        let runs = CoveredRuns::from_cells(res, &keys);
        let grid = Grid::new(res).expect("grid");
        // Planes that say inside within the shell's middle (x, y, z in 3..=7), outside beyond.
        let value = |v: UVec3, _| {
            let inner = v.min_element() >= 3 && v.max_element() <= 7;
            Some(if inner { -0.5 } else { 0.5 })
        };
        // The hole joins the inside to the outside: one region, every inside vertex fixed out.
        let leaky = label_fixes(&runs, grid, false, value);
        assert_eq!(leaky.regions, 1);
        // Closed, the inside is a region of its own, inside, and the hole cells are meshed.
        let closed = label_fixes(&runs, grid, true, value);
        assert_eq!(closed.regions, 2);
        assert!(closed.fixes.len() < leaky.fixes.len() / 4, "{} fixes", closed.fixes.len());
        let holes: Vec<u64> = [UVec3::new(4, 4, 2), UVec3::new(5, 4, 2)].map(pack).to_vec();
        assert!(holes.iter().all(|c| closed.growth.cells.contains(c)), "{:?}", closed.growth);
    }

    #[test]
    fn a_covered_shell_splits_the_grid_into_its_inside_and_the_outside() {
        let res = 10;
        let shell = |c: UVec3| c.min_element() >= 2 && c.max_element() <= 7;
        let wall = |c: UVec3| shell(c) && (c.min_element() == 2 || c.max_element() == 7);
        let keys: Vec<u64> = (0..res * res * res)
            .map(|i| UVec3::new(i / (res * res), i / res % res, i % res))
            .filter(|&c| wall(c))
            .map(pack)
            .collect();
        let runs = CoveredRuns::from_cells(res, &keys);
        let regions = Regions::new(&runs);
        assert_eq!(regions.count, 2);
        let grid = Grid::new(res).expect("grid");
        // The planes say inside everywhere but at one wall vertex: the inside votes inside, the
        // outside is outside whatever the votes, and nothing conflicts.
        let labels = label_fixes(&runs, grid, false, |v, _| {
            Some(if v == UVec3::new(4, 4, 3) { 0.5 } else { -0.5 })
        });
        assert_eq!(labels.conflict_vertices, 0);
        assert!(labels.growth.cells.is_empty());
        // Every vertex of the outer face of the wall is fixed to outside, the one inner vertex
        // to inside.
        let outer = 7usize.pow(3) - 5usize.pow(3);
        assert_eq!(labels.fixes.len(), outer + 1);
        assert!(labels.fixes.contains(&(pack(UVec3::new(4, 4, 3)), -FIXED_MAGNITUDE * 0.1)));
    }

    /// A random token set: single level or a two-level pyramid with a random block map; voxels
    /// on the surfaces of random spheres and thin plates (overlapping) or scattered; pivots
    /// near the surface or anywhere in the voxel; signs from the surface with noise, or random;
    /// some tokens dropped.
    fn random_tokens(rng: &mut Pcg64) -> TokenSet {
        let fine = [8u32, 12, 16, 20, 24][rng.random_range(0..5)];
        let pyramid = rng.random_bool(0.3);
        let (levels, blocks) = if pyramid {
            let b = if fine.is_multiple_of(8) { 4 } else { 2 };
            (vec![fine / 2, fine], Some(b))
        } else {
            (vec![fine], None)
        };
        let map = blocks.map(|b| {
            let cells: Vec<u8> = (0..b * b * b)
                .map(|_| match rng.random_range(0..5) {
                    0 => BlockMap::INACTIVE,
                    1 | 2 => 0,
                    _ => 1,
                })
                .collect();
            BlockMap::new(b, cells).expect("map")
        });
        // Union of spheres and plates, as a signed distance.
        let mut shapes: Vec<(bool, DVec3, DVec3, f64)> = Vec::new();
        for _ in 0..rng.random_range(1..4) {
            let c = DVec3::new(rng.random(), rng.random(), rng.random()) * 0.6 - 0.3;
            if rng.random_bool(0.5) {
                shapes.push((true, c, DVec3::ZERO, rng.random_range(0.08..0.35)));
            } else {
                let n = (DVec3::new(rng.random(), rng.random(), rng.random()) - 0.5)
                    .try_normalize()
                    .unwrap_or(DVec3::X);
                shapes.push((false, c, n, rng.random_range(0.005..0.12)));
            }
        }
        let sdf = |p: DVec3| -> (f64, DVec3) {
            shapes
                .iter()
                .map(|&(sphere, c, n, r)| {
                    if sphere {
                        let d = p - c;
                        (d.length() - r, d.try_normalize().unwrap_or(DVec3::X))
                    } else {
                        // A plate of half-thickness r, bounded by a sphere of radius 0.3.
                        let t = (p - c).dot(n);
                        let plate = (t.abs() - r, n * t.signum());
                        let rim = ((p - c).length() - 0.3, (p - c).try_normalize().unwrap_or(n));
                        if plate.0 > rim.0 { plate } else { rim }
                    }
                })
                .fold((f64::MAX, DVec3::X), |a, b| if b.0 < a.0 { b } else { a })
        };
        let scattered = rng.random_bool(0.2);
        let random_signs = rng.random_bool(0.15);
        let flip = [0.0, 0.0, 0.05, 0.2][rng.random_range(0..4)];
        let drop = [0.0, 0.0, 0.1, 0.3][rng.random_range(0..4)];
        let near = rng.random_bool(0.7);
        let mut pivots = Vec::new();
        let mut signs = Vec::new();
        let mut token_levels = Vec::new();
        for (l, &r) in levels.iter().enumerate() {
            let grid = Grid::new(r).expect("grid");
            let h = grid.h();
            for i in 0..r * r * r {
                let idx = UVec3::new(i / (r * r), i / r % r, i % r);
                if let Some(map) = &map
                    && map.level_of_voxel(idx, r) != Some(l as u8)
                {
                    continue;
                }
                let center = grid.cell_center(idx);
                let (d, n) = sdf(center);
                let active = if scattered { rng.random_bool(0.08) } else { d.abs() < 0.87 * h };
                if !active || rng.random_bool(drop) {
                    continue;
                }
                let lo = center - 0.5 * h;
                let inside = |p: DVec3| p.clamp(lo + 0.02 * h, lo + 0.98 * h);
                let random = lo + DVec3::new(rng.random(), rng.random(), rng.random()) * h;
                let p = if near && !scattered { inside(center - n * d) } else { inside(random) };
                let along = (center - p).dot(n);
                let mut s: i8 = if along >= 0.0 { 1 } else { -1 };
                if random_signs || rng.random_bool(flip) {
                    s = if rng.random_bool(0.5) { 1 } else { -1 };
                }
                pivots.push(p.as_vec3());
                signs.push(s);
                token_levels.push(l as u8);
            }
        }
        if pivots.is_empty() {
            return random_tokens(rng);
        }
        TokenSet {
            meta: TokenMeta {
                format: "p2v".into(),
                version: FORMAT_VERSION,
                preset: "random".into(),
                r_max: fine,
                block_voxels: blocks.map(|b| fine / b),
                levels,
                ratios: vec![],
                margin: 1.0 / 64.0,
                normalization: Normalization::identity(),
                pivot: PivotRecord {
                    wall_eps: 1e-3,
                    center_eps: 1e-2,
                    pocs_iterations: 8,
                    sign: crate::format::SignMode::Pseudonormal,
                    plane: crate::format::PlaneRule::Closest,
                },
                watertight: None,
                allocation: None,
                source: None,
                tool_version: "test".into(),
            },
            pivots,
            signs,
            levels: token_levels,
            block_map: map,
        }
    }

    /// Decodes random token sets on their own grid and on finer ones (the crossing decode)
    /// with the default rule, holes closed or not: every mesh is closed, manifold along edges
    /// and oriented.
    #[test]
    fn every_random_token_set_decodes_closed_manifold_and_oriented() {
        let mut rng = Pcg64::seed_from_u64(0x6c61_6265_6c73);
        let mut decoded = 0;
        let mut failures = Vec::new();
        for case in 0..400 {
            let tokens = random_tokens(&mut rng);
            tokens.validate().unwrap_or_else(|e| panic!("case {case}: {e}"));
            for factor in [1, 2, 3] {
                let res = tokens.meta.r_max * factor;
                let mut opts =
                    DecodeOptions { res: Some(res), normalized: true, ..Default::default() };
                opts.field.close_holes = case % 2 == 1;
                let Ok(d) = decode_with(&tokens, &opts, &mut Stages::default()) else { continue };
                decoded += 1;
                let t = d.mesh.topology();
                if (t.boundary_edges, t.non_manifold_edges, t.misoriented_edges) != (0, 0, 0) {
                    failures.push(format!(
                        "case {case} ({} tokens, levels {:?}, block map {}, holes closed {}) at {res}: {} boundary, {} non-manifold, {} misoriented edges",
                        tokens.len(),
                        tokens.meta.levels,
                        tokens.block_map.is_some(),
                        opts.field.close_holes,
                        t.boundary_edges,
                        t.non_manifold_edges,
                        t.misoriented_edges
                    ));
                }
            }
        }
        assert!(decoded > 1000, "only {decoded} decodes");
        assert!(failures.is_empty(), "{} failures: {failures:#?}", failures.len());
    }
}
