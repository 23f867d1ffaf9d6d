//! The map between a mesh's own frame and the normalized cube `[-0.5, 0.5]^3` (SPEC §1).
//!
//! `normalized = (input - center) * scale`: the bounding box is centred at the origin and its
//! longest side becomes `1 - 2 * margin`. The default margin `1/64` leaves two voxels of the
//! coarsest level (128) free on every side, room for the decoder's crack closing.

use glam::{DVec3, Vec3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::geom::mesh::TriMesh;

/// Default margin around the mesh in the unit cube, in normalized units.
pub const DEFAULT_MARGIN: f64 = 1.0 / 64.0;

/// A uniform scale and translation from the input frame into the unit cube.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Normalization {
    /// Centre of the input's bounding box, in input units.
    pub center: [f64; 3],
    /// Normalized units per input unit.
    pub scale: f64,
}

impl Normalization {
    /// The normalization of `mesh` with `margin` (normalized units, `0 <= margin < 0.5`).
    ///
    /// Fails for a mesh whose bounding box is a single point.
    pub fn fit(mesh: &TriMesh, margin: f64) -> Result<Self> {
        if !(0.0..0.5).contains(&margin) {
            return Err(Error::options(format!("margin {margin} is not in [0, 0.5)")));
        }
        let (lo, hi) = mesh.bounds();
        let (lo, hi) = (lo.as_dvec3(), hi.as_dvec3());
        let extent = (hi - lo).max_element();
        if !(extent > 0.0 && extent.is_finite()) {
            return Err(Error::mesh("the mesh's bounding box has zero size"));
        }
        Ok(Normalization {
            center: (0.5 * (lo + hi)).to_array(),
            scale: (1.0 - 2.0 * margin) / extent,
        })
    }

    /// The identity map (for meshes already in the normalized frame).
    pub fn identity() -> Self {
        Normalization { center: [0.0; 3], scale: 1.0 }
    }

    /// Input frame → normalized frame.
    #[inline]
    pub fn forward(&self, p: Vec3) -> Vec3 {
        ((p.as_dvec3() - DVec3::from(self.center)) * self.scale).as_vec3()
    }

    /// Normalized frame → input frame.
    #[inline]
    pub fn inverse(&self, p: Vec3) -> Vec3 {
        (p.as_dvec3() / self.scale + DVec3::from(self.center)).as_vec3()
    }

    /// `mesh` mapped into the normalized frame.
    pub fn apply(&self, mesh: &TriMesh) -> TriMesh {
        mesh.map_positions(|p| self.forward(p))
    }

    /// `mesh` mapped from the normalized frame back into the input frame.
    pub fn unapply(&self, mesh: &TriMesh) -> TriMesh {
        let mut out = mesh.clone();
        self.unapply_in_place(&mut out);
        out
    }

    /// [`Normalization::unapply`] in place, for a mesh not needed in the normalized frame:
    /// no copy of its triangles (a decoded pivot-512's are 20 MB), positions in parallel.
    pub fn unapply_in_place(&self, mesh: &mut TriMesh) {
        mesh.positions.par_iter_mut().for_each(|p| *p = self.inverse(*p));
    }
}
