//! The decoder: tokens → a mesh, as a plain sequence of named stages.
//!
//! ```text
//! lift → field (+ labels / crack closing) → marching cubes → input frame
//! (tokens spanning several decode cells: the field of the crossing cells only)
//! ```
//!
//! One module per step, each importing only those before it: [`cube`] (the cube's corners,
//! edges and the face-consistent case table), [`lift`] (tokens → planes → decode cells),
//! [`label`] (a binary label for every grid vertex), [`field`] (the vertex-consistent field,
//! made to follow the labels, and the older crack rules), [`crossing`] (only the cells the
//! surface crosses, with the same field), [`mc`] (sparse marching cubes). This layer may use
//! `geom`, `io` and `format`, never the encoder.
//!
//! With the default [`field::CrackRule::Label`] the mesh is closed, manifold and consistently
//! oriented for every token set the reader accepts ([`label`] states the argument), and no
//! stage deletes triangles after marching cubes.
//!
//! Cost: about linear in the decode cells; [`crate::limits`] estimates the memory before the
//! work starts.

pub mod crossing;
pub mod cube;
pub mod field;
pub mod label;
pub mod lift;
pub mod mc;

use crate::error::{Error, Result};
use crate::format::TokenSet;
use crate::geom::grid::Grid;
use crate::geom::mesh::TriMesh;
use crate::limits::{MemoryLimit, decode_bytes};
use crate::stages::Stages;
use crossing::{TokenGrid, crossing_cells, serves};
use field::{FieldOptions, FieldStats, crossing_field, vertex_field};
use lift::{lift_cells, lift_tokens};
use mc::sparse_mc;

/// Options of [`decode_with`] and [`crate::decode()`].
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

/// A decoded mesh and what it took to make it.
#[derive(Debug, Clone)]
pub struct Decoded {
    /// The mesh, in the input's frame unless [`DecodeOptions::normalized`].
    pub mesh: TriMesh,
    /// The decode grid resolution.
    pub res: u32,
    /// Field and crack-closing statistics.
    pub field: FieldStats,
    /// Tokens dropped for having no normal (pivot on its voxel centre).
    pub degenerate_tokens: usize,
}

/// Decodes tokens into a mesh.
pub fn decode_with(
    tokens: &TokenSet,
    opts: &DecodeOptions,
    stages: &mut Stages<'_>,
) -> Result<Decoded> {
    tokens.validate()?;
    let res = opts.res.unwrap_or(tokens.meta.r_max);
    let grid = Grid::new(res)?;
    // Tokens that span several decode cells: only the cells the surface crosses are made.
    let crossing = serves(tokens, res);
    opts.memory_limit.check(
        decode_bytes(&tokens.tokens_per_level(), &tokens.meta.levels, res, crossing),
        &format!("decoding {} tokens at resolution {res}", tokens.len()),
    )?;
    let planes = stages.run("lift", || lift_tokens(tokens, grid))?;
    if planes.iter().all(Option::is_none) {
        return Err(Error::token("the token file has no usable tokens"));
    }
    let degenerate_tokens = planes.iter().filter(|p| p.is_none()).count();
    let token_grid =
        if crossing { stages.run("lift", || TokenGrid::new(tokens, &planes, grid))? } else { None };
    let field = match token_grid {
        Some(cells) => stages.run("field", || {
            let crossing = crossing_cells(&cells, opts.field.averaging);
            crossing_field(crossing, &cells, cells.covered_cells(), grid, &opts.field)
        }),
        None => {
            let lifted = stages.run("lift", || lift_cells(&planes, grid))?;
            // The cells carry the planes from here on: a pivot-512's planes are 30 MB.
            drop(planes);
            stages.run("field", || vertex_field(lifted, grid, &opts.field))
        }
    };
    let mut mesh = stages.run("marching cubes", || sparse_mc(&field).mesh);
    let stats = field.stats;
    // The field is a third of the decode's memory at this point: it goes before the mesh is
    // mapped and written.
    drop(field);
    if mesh.triangles.is_empty() {
        return Err(Error::token("the tokens decode to an empty surface"));
    }
    if !opts.normalized {
        stages.run("input frame", || tokens.meta.normalization.unapply_in_place(&mut mesh));
    }
    Ok(Decoded { mesh, res, field: stats, degenerate_tokens })
}
