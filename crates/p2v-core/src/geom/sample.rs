//! Area-uniform random samples on a mesh's surface.

use glam::{DVec3, Vec3};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::geom::mesh::TriMesh;

/// Samples drawn from one random stream. Fixed, so that which sample comes from which stream,
/// and hence every sample, depends only on the seed and not on how rayon splits the work.
const SAMPLE_CHUNK: usize = 4096;

/// Points sampled on a surface, with the triangle each one lies on.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SurfaceSamples {
    /// The sample positions, in the mesh's frame.
    pub points: Vec<Vec3>,
    /// For each sample, the index of its triangle in [`TriMesh::triangles`].
    pub triangles: Vec<u32>,
}

/// `n` points drawn independently and area-uniformly on `mesh`'s surface.
///
/// Deterministic: the same mesh, `n` and `seed` give bit-identical points on any number of
/// threads. Frame: the mesh's own (callers normalize first, SPEC §6). Cost `O(T + n log T)`
/// for `T` triangles, parallel over chunks of samples.
///
/// Fails when the mesh has no positive, finite area.
pub fn sample_surface(mesh: &TriMesh, n: usize, seed: u64) -> Result<Vec<Vec3>> {
    Ok(sample_surface_with_triangles(mesh, n, seed)?.points)
}

/// [`sample_surface`], also returning the triangle of each sample (e.g. to look up normals).
///
/// The points are the same as those of [`sample_surface`] for the same arguments.
pub fn sample_surface_with_triangles(
    mesh: &TriMesh,
    n: usize,
    seed: u64,
) -> Result<SurfaceSamples> {
    // Cumulative area table in f64: a triangle is picked with probability area / total by
    // finding where a uniform number in [0, total) falls.
    let mut cumulative = Vec::with_capacity(mesh.triangles.len());
    let mut total = 0.0f64;
    let mut last_positive = 0;
    for t in 0..mesh.triangles.len() {
        let [a, b, c] = mesh.corners(t).map(Vec3::as_dvec3);
        let area = 0.5 * (b - a).cross(c - a).length();
        if area > 0.0 {
            last_positive = t;
        }
        total += area;
        cumulative.push(total);
    }
    if !(total > 0.0 && total.is_finite()) {
        return Err(Error::mesh(format!("cannot sample a surface of area {total}")));
    }

    let mut samples = SurfaceSamples { points: vec![Vec3::ZERO; n], triangles: vec![0; n] };
    samples
        .points
        .par_chunks_mut(SAMPLE_CHUNK)
        .zip(samples.triangles.par_chunks_mut(SAMPLE_CHUNK))
        .enumerate()
        .for_each(|(chunk, (points, triangles))| {
            let mut rng = chunk_rng(seed, chunk as u64);
            for (p, tri) in points.iter_mut().zip(triangles.iter_mut()) {
                let r = rng.random::<f64>() * total;
                // `r * total` can round up to `total`; the clamp keeps such a draw on a real
                // triangle rather than past the end or on a trailing zero-area one.
                let t = cumulative.partition_point(|&c| c <= r).min(last_positive);
                let [a, b, c] = mesh.corners(t).map(Vec3::as_dvec3);
                *p = uniform_in_triangle(a, b, c, rng.random(), rng.random()).as_vec3();
                *tri = t as u32;
            }
        });
    Ok(samples)
}

/// The point of triangle `abc` for two uniform numbers in `[0, 1)`, uniformly distributed over
/// its area: `s = √u1` makes the distance from `a` grow like the triangle's width, so area
/// (not the barycentric square) is sampled evenly (Osada et al. 2002, "Shape distributions").
fn uniform_in_triangle(a: DVec3, b: DVec3, c: DVec3, u1: f64, u2: f64) -> DVec3 {
    let s = u1.sqrt();
    a * (1.0 - s) + b * (s * (1.0 - u2)) + c * (s * u2)
}

/// The random stream of one chunk of samples: seeded from the user's seed and the chunk index
/// through SplitMix64, so that streams of nearby seeds and chunks are unrelated.
fn chunk_rng(seed: u64, chunk: u64) -> Pcg64Mcg {
    Pcg64Mcg::seed_from_u64(splitmix64(splitmix64(seed) ^ chunk))
}

/// SplitMix64's output function (Steele, Lea & Flood 2014): a bijective 64-bit mixer.
pub(crate) fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// How many standard deviations a binomial count may stray from its mean: with the fixed
    /// seeds below the tests are deterministic, and a correct sampler fails a 5σ band with
    /// probability below 1e-6 for any other seed.
    const BINOMIAL_SIGMAS: f64 = 5.0;

    /// Distance of a sample from its triangle's plane, and how far its barycentric coordinates
    /// may go below 0: a few f32 ulps of the unit-sized coordinates, since samples are rounded
    /// from f64 to f32.
    const ON_SURFACE_TOL: f64 = 1e-6;

    /// Two triangles in different planes with areas 1 and 3.
    fn two_triangles() -> TriMesh {
        let positions = vec![
            Vec3::new(0.0, 0.0, 0.0),
            Vec3::new(2.0, 0.0, 0.0),
            Vec3::new(0.0, 1.0, 0.0),
            Vec3::new(0.0, 0.0, 1.0),
            Vec3::new(3.0, 0.0, 1.0),
            Vec3::new(0.0, 0.0, 3.0),
        ];
        TriMesh::new(positions, vec![[0, 1, 2], [3, 4, 5]]).expect("valid mesh")
    }

    /// Barycentric coordinates of `p` in `abc` and its distance from the triangle's plane.
    fn barycentric(p: DVec3, [a, b, c]: [DVec3; 3]) -> ([f64; 3], f64) {
        let n = (b - a).cross(c - a);
        let area2 = n.length_squared();
        let wb = (p - a).cross(c - a).dot(n) / area2;
        let wc = (b - a).cross(p - a).dot(n) / area2;
        ([1.0 - wb - wc, wb, wc], (p - a).dot(n).abs() / area2.sqrt())
    }

    fn within_binomial(count: usize, n: usize, p: f64) -> bool {
        let sigma = (n as f64 * p * (1.0 - p)).sqrt();
        (count as f64 - n as f64 * p).abs() <= BINOMIAL_SIGMAS * sigma
    }

    #[test]
    fn samples_are_deterministic_and_thread_independent() {
        let mesh = two_triangles();
        let n = 3 * SAMPLE_CHUNK + 17;
        let a = sample_surface_with_triangles(&mesh, n, 7).expect("sample");
        let one_thread = rayon::ThreadPoolBuilder::new().num_threads(1).build().expect("pool");
        let b = one_thread.install(|| sample_surface_with_triangles(&mesh, n, 7)).expect("sample");
        assert_eq!(a, b);
        assert_eq!(sample_surface(&mesh, n, 7).expect("sample"), a.points);
        let c = sample_surface(&mesh, n, 8).expect("sample");
        assert!(a.points.iter().zip(&c).all(|(p, q)| p != q), "seeds 7 and 8 share samples");
    }

    #[test]
    fn samples_lie_on_their_triangles() {
        let mesh = two_triangles();
        let s = sample_surface_with_triangles(&mesh, 10_000, 1).expect("sample");
        for (p, &t) in s.points.iter().zip(&s.triangles) {
            let (w, off_plane) =
                barycentric(p.as_dvec3(), mesh.corners(t as usize).map(Vec3::as_dvec3));
            assert!(off_plane <= ON_SURFACE_TOL, "{p} is {off_plane} off triangle {t}");
            assert!(w.iter().all(|&w| w >= -ON_SURFACE_TOL), "{p} is outside triangle {t}: {w:?}");
        }
    }

    #[test]
    fn triangles_are_picked_by_area() {
        let n = 40_000;
        let s = sample_surface_with_triangles(&two_triangles(), n, 2).expect("sample");
        let on_small = s.triangles.iter().filter(|&&t| t == 0).count();
        assert!(within_binomial(on_small, n, 0.25), "{on_small} of {n} on the area-1 triangle");
    }

    #[test]
    fn samples_are_uniform_inside_a_triangle() {
        // The corner triangle at `a` with half-length edges has a quarter of the area. Without
        // the square root it would get half of the samples.
        let n = 40_000;
        let mesh = two_triangles();
        let s = sample_surface_with_triangles(&mesh, n, 3).expect("sample");
        let mut inside = [0usize; 2];
        let mut total = [0usize; 2];
        for (p, &t) in s.points.iter().zip(&s.triangles) {
            let (w, _) = barycentric(p.as_dvec3(), mesh.corners(t as usize).map(Vec3::as_dvec3));
            total[t as usize] += 1;
            inside[t as usize] += usize::from(w[0] >= 0.5);
        }
        for t in 0..2 {
            assert!(within_binomial(inside[t], total[t], 0.25), "{inside:?} of {total:?}");
        }
    }

    #[test]
    fn zero_area_triangles_are_never_picked_and_empty_surfaces_fail() {
        let mut mesh = two_triangles();
        mesh.positions.push(Vec3::splat(5.0));
        mesh.triangles.insert(1, [6, 6, 6]);
        mesh.triangles.push([6, 6, 6]);
        let s = sample_surface_with_triangles(&mesh, 20_000, 4).expect("sample");
        assert!(s.triangles.iter().all(|&t| t == 0 || t == 2));
        let flat = TriMesh::new(vec![Vec3::ZERO, Vec3::X, Vec3::X * 2.0], vec![[0, 1, 2]])
            .expect("valid mesh");
        assert!(sample_surface(&flat, 10, 0).is_err());
        assert!(sample_surface(&mesh, 0, 0).expect("no samples").is_empty());
    }
}
