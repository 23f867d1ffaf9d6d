//! Earth mover's distance between equal-size point sets: the mean matched distance of an
//! ε-optimal one-to-one assignment, found with Bertsekas' auction algorithm.
//!
//! Reference: D. P. Bertsekas, "The auction algorithm: a distributed relaxation method for the
//! assignment problem", Annals of Operations Research 14 (1988), 105–123 (the algorithm, its
//! `n·ε` optimality bound and ε-scaling).

use glam::Vec3;
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;

use crate::error::{Error, Result};

/// The auction's final ε, in the points' units (normalized frame: 10⁻³ of a reported ×10³
/// EMD). The assignment's total cost is at most `n·ε` above the optimum, so [`emd`] is at most
/// `ε` above the exact EMD (and never below it).
pub const EMD_EPSILON: f64 = 1e-6;

/// ε is divided by this between scaling phases. Bertsekas recommends 4 to 10: larger factors
/// mean fewer phases but more bids in each, because prices move further from ε-complementary
/// slackness at every reduction.
const EPSILON_FACTOR: f64 = 8.0;

/// The first phase's ε as a share of the largest possible cost (the diagonal of the sets'
/// bounding box): a first phase that only roughly assigns, whose prices later phases refine.
/// With 2,048 surface samples, 1/8 to 1/128 all took 70–110 ms; 1/32 was among the fastest.
const EPSILON_START_SHARE: f64 = 1.0 / 32.0;

/// Objects remembered per person between full scans of all `n` objects (see [`Auction`]).
/// Most bids are then decided from this list alone. With 2,048 surface samples, 8 needed 22k
/// full scans for 75k bids, 16 needed 15k and 32 needed 10k, but each bid reads the whole
/// list, and 16 was fastest.
const CANDIDATES: usize = 16;

/// Marks an object without an owner or a person without an object.
const NONE: u32 = u32::MAX;

/// The earth mover's distance between `a` and `b`: the mean Euclidean distance between matched
/// points of a one-to-one assignment within [`EMD_EPSILON`] of the optimum (in the mean).
///
/// Frame: the points' (normalized, for reports). Cost: `O(n)` memory; `O(n)` time per full
/// scan of all objects, which most bids avoid; about 0.1 s for 2,048 surface samples per side
/// in release, on one thread. Deterministic. Fails when the sets differ in size or are empty.
pub fn emd(a: &[Vec3], b: &[Vec3]) -> Result<f64> {
    emd_with_epsilon(a, b, EMD_EPSILON)
}

/// [`emd`] with the auction's final `epsilon` chosen by the caller: the result is at most
/// `epsilon` above the exact EMD. Smaller values cost more scaling phases.
pub fn emd_with_epsilon(a: &[Vec3], b: &[Vec3], epsilon: f64) -> Result<f64> {
    if a.len() != b.len() {
        return Err(Error::options(format!(
            "EMD needs equal-size point sets, got {} and {}",
            a.len(),
            b.len()
        )));
    }
    if a.is_empty() {
        return Err(Error::options("EMD of empty point sets"));
    }
    if !(epsilon > 0.0 && epsilon.is_finite()) {
        return Err(Error::options(format!("EMD epsilon {epsilon} is not positive and finite")));
    }
    let assignment = auction(a, b, epsilon);
    let total: f64 = assignment.iter().zip(a).map(|(&j, p)| cost(*p, b[j as usize])).sum();
    Ok(total / a.len() as f64)
}

/// `k` distinct points of `points`, chosen uniformly at random for `seed` (deterministic), in
/// the order drawn. Cost `O(k)` expected.
///
/// The same `seed` picks the same indices from sets of equal length, so two identical sets
/// give identical subsets. Fails when `k > points.len()`.
pub fn subsample(points: &[Vec3], k: usize, seed: u64) -> Result<Vec<Vec3>> {
    if k > points.len() {
        return Err(Error::options(format!(
            "cannot pick {k} points from a set of {}",
            points.len()
        )));
    }
    let mut rng = Pcg64Mcg::seed_from_u64(seed);
    Ok(rand::seq::index::sample(&mut rng, points.len(), k).iter().map(|i| points[i]).collect())
}

/// The cost of matching `p` with `q`: their Euclidean distance, in f64 so that the auction's
/// prices, which move in steps of ε, are not swamped by rounding.
#[inline]
fn cost(p: Vec3, q: Vec3) -> f64 {
    let (p, q) = (p.as_dvec3(), q.as_dvec3());
    length(p.x - q.x, p.y - q.y, p.z - q.z)
}

/// `√(x² + y² + z²)` in one fixed order of operations, shared by [`cost`] and the auction's
/// vectorized scans so that a pair always gets the bit-same cost.
#[inline]
fn length(x: f64, y: f64, z: f64) -> f64 {
    (x * x + y * y + z * z).sqrt()
}

/// A minimum-cost perfect assignment from `a` (persons) to `b` (objects), within `n·epsilon`
/// of the optimal total: person `i` gets object `result[i]`.
fn auction(a: &[Vec3], b: &[Vec3], epsilon: f64) -> Vec<u32> {
    if a.len() == 1 {
        return vec![0];
    }
    let (lo, hi) = a
        .iter()
        .chain(b)
        .fold((Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY)), |(lo, hi), p| {
            (lo.min(*p), hi.max(*p))
        });
    // The bounding box's diagonal bounds every cost.
    let diameter = f64::from((hi - lo).length());
    Auction::new(a, b).run(diameter * EPSILON_START_SHARE, epsilon)
}

/// State of a forward Gauss–Seidel auction (Bertsekas 1988) in the minimizing form.
///
/// An unassigned person `i` bids for the object `j` minimizing its value `cost(i, j) + price[j]`
/// and raises that price by the gap to the second-best value plus ε, taking the object from its
/// previous owner. Each bid leaves its bidder ε-complementary-slack (its object's value is
/// within ε of its best), and since prices only rise the condition survives until the person is
/// outbid; summed over a complete assignment it bounds the total by the optimum plus `n·ε`.
/// ε-scaling: ε starts large and shrinks by [`EPSILON_FACTOR`] per phase, each phase
/// restarting the assignment from the last prices, which keeps the bids per phase to a few per
/// person instead of `O(C/ε)`.
///
/// Candidate lists (an exact shortcut, not an approximation): a full scan of person `i` keeps
/// its [`CANDIDATES`] best objects and the value `threshold[i]` of the next best. Because prices
/// only rise, every object off the list still has value at least `threshold[i]`, so while the
/// best listed value is at most the threshold it is the true best, and `min(second listed,
/// threshold)` is a lower bound of the true second best. Bidding with that bound raises the
/// price by at least ε and still leaves the bidder ε-complementary-slack (Bertsekas allows any
/// bid between `p + ε` and the full increment), so the guarantee is unchanged.
struct Auction<'a> {
    a: &'a [Vec3],
    /// The objects' coordinates, one array per axis, in f64: the layout the full scan's
    /// vectorized loop needs.
    bx: Vec<f64>,
    by: Vec<f64>,
    bz: Vec<f64>,
    /// Current price of each object; only ever rises.
    price: Vec<f64>,
    /// Listed objects per person (`len` each, row-major) and their costs.
    listed: Vec<u32>,
    listed_cost: Vec<f64>,
    /// Per person, the lowest value of an unlisted object at the last full scan.
    threshold: Vec<f64>,
    /// Objects kept per list: [`CANDIDATES`], or all but one for tiny sets.
    len: usize,
    /// One row of costs, reused by the full scans.
    row: Vec<f64>,
}

impl<'a> Auction<'a> {
    fn new(a: &'a [Vec3], b: &'a [Vec3]) -> Self {
        let n = a.len();
        let len = CANDIDATES.min(n - 1);
        let axis = |k: usize| b.iter().map(|q| f64::from(q[k])).collect();
        Auction {
            a,
            bx: axis(0),
            by: axis(1),
            bz: axis(2),
            price: vec![0.0; n],
            listed: vec![0; n * len],
            listed_cost: vec![0.0; n * len],
            // Below every value: each person's first bid starts with a full scan.
            threshold: vec![f64::NEG_INFINITY; n],
            len,
            row: vec![0.0; n],
        }
    }

    /// Runs ε-scaling phases from `start_eps` down to `epsilon`.
    fn run(mut self, start_eps: f64, epsilon: f64) -> Vec<u32> {
        let n = self.a.len();
        let mut eps = start_eps.max(epsilon);
        let mut owner = vec![NONE; n];
        let mut assigned = vec![NONE; n];
        loop {
            owner.fill(NONE);
            assigned.fill(NONE);
            let mut unassigned: Vec<u32> = (0..n as u32).rev().collect();
            while let Some(i) = unassigned.pop() {
                let (j, best, second) = self.best_two(i as usize);
                self.price[j] += second - best + eps;
                let previous = owner[j];
                owner[j] = i;
                assigned[i as usize] = j as u32;
                if previous != NONE {
                    assigned[previous as usize] = NONE;
                    unassigned.push(previous);
                }
            }
            if eps <= epsilon {
                return assigned;
            }
            eps = (eps / EPSILON_FACTOR).max(epsilon);
        }
    }

    /// For person `i`: the object of least value, that value, and a lower bound of the second
    /// least value that is at least the least (exact after a full scan).
    fn best_two(&mut self, i: usize) -> (usize, f64, f64) {
        let (mut j, mut best, mut second) = self.best_two_listed(i);
        if best > self.threshold[i] {
            self.rescan(i);
            (j, best, second) = self.best_two_listed(i);
        }
        (j, best, second.min(self.threshold[i]))
    }

    /// The least and second least current values among person `i`'s listed objects.
    fn best_two_listed(&self, i: usize) -> (usize, f64, f64) {
        let range = i * self.len..(i + 1) * self.len;
        let (mut at, mut best, mut second) = (0, f64::INFINITY, f64::INFINITY);
        for (&j, &c) in self.listed[range.clone()].iter().zip(&self.listed_cost[range]) {
            let v = c + self.price[j as usize];
            if v < best {
                (second, best, at) = (best, v, j as usize);
            } else if v < second {
                second = v;
            }
        }
        (at, best, second)
    }

    /// A full scan: lists person `i`'s `len` best objects and sets its threshold to the value
    /// of the next one.
    fn rescan(&mut self, i: usize) {
        let p = self.a[i].as_dvec3();
        let objects = self.bx.iter().zip(&self.by).zip(&self.bz);
        for ((v, ((x, y), z)), price) in self.row.iter_mut().zip(objects).zip(&self.price) {
            *v = length(p.x - x, p.y - y, p.z - z) + price;
        }
        // The `len + 1` least values by insertion into a sorted array: after the first few
        // objects almost every value fails the first comparison.
        let mut top = [(f64::INFINITY, 0u32); CANDIDATES + 1];
        let top = &mut top[..=self.len];
        let last = self.len;
        for (j, &v) in self.row.iter().enumerate() {
            if v < top[last].0 {
                let mut k = last;
                while k > 0 && v < top[k - 1].0 {
                    top[k] = top[k - 1];
                    k -= 1;
                }
                top[k] = (v, j as u32);
            }
        }
        for (k, &(_, j)) in top[..last].iter().enumerate() {
            self.listed[i * self.len + k] = j;
            let j = j as usize;
            self.listed_cost[i * self.len + k] =
                length(p.x - self.bx[j], p.y - self.by[j], p.z - self.bz[j]);
        }
        self.threshold[i] = top[last].0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    /// Slack on top of the auction's `n·ε` guarantee for the f64 rounding of sums of `n ≤ 64`
    /// costs of size ≤ 2.
    const SUM_ROUNDING: f64 = 1e-12;

    fn cost_matrix(a: &[Vec3], b: &[Vec3]) -> Vec<f64> {
        a.iter().flat_map(|p| b.iter().map(|q| cost(*p, *q))).collect()
    }

    fn random_points(n: usize, seed: u64) -> Vec<Vec3> {
        let mut rng = Pcg64Mcg::seed_from_u64(seed);
        (0..n).map(|_| Vec3::from_array(rng.random::<[f32; 3]>()) - 0.5).collect()
    }

    /// The optimal total by trying every permutation (Heap's algorithm); `n ≤ 8`.
    fn brute_force_total(cost: &[f64], n: usize) -> f64 {
        let mut perm: Vec<usize> = (0..n).collect();
        let total = |p: &[usize]| p.iter().enumerate().map(|(i, &j)| cost[i * n + j]).sum::<f64>();
        let mut best = total(&perm);
        let mut c = vec![0; n];
        let mut i = 1;
        while i < n {
            if c[i] < i {
                perm.swap(if i % 2 == 0 { 0 } else { c[i] }, i);
                best = best.min(total(&perm));
                c[i] += 1;
                i = 1;
            } else {
                c[i] = 0;
                i += 1;
            }
        }
        best
    }

    /// The optimal total by the Hungarian algorithm with potentials (Kuhn–Munkres, `O(n³)`).
    fn hungarian_total(cost: &[f64], n: usize) -> f64 {
        let c = |i: usize, j: usize| cost[(i - 1) * n + (j - 1)];
        let (mut u, mut v) = (vec![0.0; n + 1], vec![0.0; n + 1]);
        let (mut p, mut way) = (vec![0usize; n + 1], vec![0usize; n + 1]);
        for i in 1..=n {
            p[0] = i;
            let mut j0 = 0;
            let mut minv = vec![f64::INFINITY; n + 1];
            let mut used = vec![false; n + 1];
            loop {
                used[j0] = true;
                let (i0, mut delta, mut j1) = (p[j0], f64::INFINITY, 0);
                for j in 1..=n {
                    if !used[j] {
                        let cur = c(i0, j) - u[i0] - v[j];
                        if cur < minv[j] {
                            minv[j] = cur;
                            way[j] = j0;
                        }
                        if minv[j] < delta {
                            delta = minv[j];
                            j1 = j;
                        }
                    }
                }
                for j in 0..=n {
                    if used[j] {
                        u[p[j]] += delta;
                        v[j] -= delta;
                    } else {
                        minv[j] -= delta;
                    }
                }
                j0 = j1;
                if p[j0] == 0 {
                    break;
                }
            }
            while j0 != 0 {
                let j1 = way[j0];
                p[j0] = p[j1];
                j0 = j1;
            }
        }
        (1..=n).map(|j| c(p[j], j)).sum()
    }

    fn assert_within_bound(a: &[Vec3], b: &[Vec3], optimal_total: f64, epsilon: f64) {
        let n = a.len() as f64;
        let got = emd_with_epsilon(a, b, epsilon).expect("equal sizes") * n;
        assert!(got >= optimal_total - SUM_ROUNDING, "{got} below the optimum {optimal_total}");
        assert!(
            got <= optimal_total + n * epsilon + SUM_ROUNDING,
            "{got} more than n·ε above the optimum {optimal_total}"
        );
    }

    #[test]
    fn hungarian_agrees_with_brute_force() {
        for seed in 0..5 {
            let (a, b) = (random_points(7, seed), random_points(7, seed + 100));
            let cost = cost_matrix(&a, &b);
            let (h, bf) = (hungarian_total(&cost, 7), brute_force_total(&cost, 7));
            assert!((h - bf).abs() < SUM_ROUNDING, "{h} vs {bf}");
        }
    }

    #[test]
    fn auction_is_epsilon_optimal() {
        // Sizes 2 to 8 keep lists of 1 to 7 objects, below CANDIDATES.
        for seed in 0..21 {
            let n = 2 + seed as usize % 7;
            let (a, b) = (random_points(n, seed), random_points(n, seed + 100));
            let cost = cost_matrix(&a, &b);
            assert_within_bound(&a, &b, brute_force_total(&cost, n), EMD_EPSILON);
        }
        for (n, seed) in [(50, 1), (61, 2), (64, 3)] {
            let (a, b) = (random_points(n, seed), random_points(n, seed + 100));
            let cost = cost_matrix(&a, &b);
            let optimal = hungarian_total(&cost, n);
            // A coarse ε must still honour its own bound, and a fine one come closer.
            assert_within_bound(&a, &b, optimal, 1e-2);
            assert_within_bound(&a, &b, optimal, EMD_EPSILON);
        }
    }

    #[test]
    fn assignment_is_a_permutation() {
        let (a, b) = (random_points(100, 7), random_points(100, 8));
        let mut got = auction(&a, &b, EMD_EPSILON);
        got.sort_unstable();
        assert_eq!(got, (0..100).collect::<Vec<u32>>());
    }

    #[test]
    fn identical_and_shifted_sets() {
        let a = random_points(200, 9);
        assert!(emd(&a, &a).expect("equal sizes") <= EMD_EPSILON);
        // Every pair differs by d along z, so no assignment beats matching each point with its
        // own shifted copy, at exactly d each.
        let grid: Vec<Vec3> = (0..400)
            .map(|i| Vec3::new((i % 20) as f32 * 0.05, (i / 20) as f32 * 0.05, 0.0))
            .collect();
        let d = 0.004f32;
        let shifted: Vec<Vec3> = grid.iter().map(|p| *p + Vec3::Z * d).collect();
        let got = emd(&grid, &shifted).expect("equal sizes");
        assert!(got >= f64::from(d) - SUM_ROUNDING && got <= f64::from(d) + EMD_EPSILON, "{got}");
        // One point needs no auction.
        assert_eq!(
            emd(&a[..1], &shifted[..1]).expect("equal sizes"),
            a[0].as_dvec3().distance(shifted[0].as_dvec3())
        );
    }

    #[test]
    fn subsample_is_deterministic_and_bad_input_fails() {
        let a = random_points(1000, 12);
        let s = subsample(&a, 64, 5).expect("64 of 1000");
        assert_eq!(s, subsample(&a, 64, 5).expect("64 of 1000"));
        assert_ne!(s, subsample(&a, 64, 6).expect("64 of 1000"));
        let mut idx: Vec<usize> =
            s.iter().map(|p| a.iter().position(|q| q == p).expect("from a")).collect();
        idx.sort_unstable();
        idx.dedup();
        assert_eq!(idx.len(), 64, "subsample repeats points");
        assert!(subsample(&a, 1001, 5).is_err());
        assert!(emd(&a[..3], &a[..4]).is_err());
        assert!(emd(&[], &[]).is_err());
        assert!(emd_with_epsilon(&a[..3], &a[..3], 0.0).is_err());
    }
}
