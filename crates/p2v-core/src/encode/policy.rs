//! The sign mode a mesh needs when the user did not choose one (SPEC §2): pseudonormal signs
//! are exact on closed, oriented meshes only, so any other mesh that is not converted first
//! gets winding-number signs. Cost: none beyond the topology that cleaning counts
//! ([`crate::geom::mesh::CleanReport::topology`]).

use crate::encode::EncodeOptions;
use crate::encode::pivot::SignMode;
use crate::geom::mesh::Topology;

/// What [`choose_sign`] decided for a mesh that needs winding-number signs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SignChoice {
    /// The mesh's edge counts that ruled out pseudonormal signs.
    pub topology: Topology,
}

impl std::fmt::Display for SignChoice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let t = &self.topology;
        write!(
            f,
            "not watertight ({} boundary, {} non-manifold, {} misoriented edges): using \
             winding-number signs (--sign winding); the decode is closed, so parts whose \
             inside a hole joins to the outside are lost, --watertight closes the mesh first",
            t.boundary_edges, t.non_manifold_edges, t.misoriented_edges
        )
    }
}

/// Sets [`crate::encode::pivot::PivotOptions::sign`] to [`SignMode::Winding`] for a clean
/// mesh of topology `topology` ([`crate::geom::mesh::CleanReport::topology`]) that is not
/// watertight or not consistently oriented, unless the options convert it into a watertight
/// one first; returns what was decided, to tell the user, or `None` when the options stay as
/// they are.
///
/// Winding signs rather than a conversion: a conversion changes the geometry (offset, filled
/// cavities, dropped parts) and stays the user's choice. Measured at 256 on the shared open
/// meshes, winding signs left fewer boundary edges in the decode than pseudonormals (woody 74
/// vs 1150, teapot 594 vs 1430, bunny 683 vs 955) or about as many, for 2–4× the encode time;
/// only a conversion makes such a decode closed.
pub fn choose_sign(topology: &Topology, opts: &mut EncodeOptions) -> Option<SignChoice> {
    if opts.watertight.is_some() {
        return None;
    }
    if topology.is_watertight() && topology.misoriented_edges == 0 {
        return None;
    }
    opts.pivot.sign = SignMode::Winding;
    Some(SignChoice { topology: *topology })
}
