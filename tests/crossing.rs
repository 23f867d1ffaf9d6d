//! The crossing decode (`p2v_core::decode::crossing`) against lifting every covered cell: the same
//! field where marching cubes reads it, the same statistics and the same mesh, to the bit, on
//! pyramids (factors 4, 2 and 1 in one decode, CAD seams included; factors 6 and 3), and on
//! uniform tokens lifted to a finer grid, under every crack rule (labels included) and averaging.

use p2v_core::decode::crossing::{TokenGrid, crossing_cells};
use p2v_core::decode::cube::cell_case;
use p2v_core::decode::field::{
    Averaging, CrackRule, FieldOptions, LiftedPlanes, Planes, average_field, crack_candidates,
    crossing_field, vertex_field,
};
use p2v_core::decode::label::CoveredRuns;
use p2v_core::decode::lift::{LiftedCells, TokenPlane, lift_cells, lift_tokens};
use p2v_core::decode::mc::sparse_mc;
use p2v_core::format::TokenSet;
use p2v_core::geom::grid::{Grid, unpack};
use p2v_core::{EncodeOptions, Preset, Stages, encode::encode_with};
use p2v_tests::load;

/// Every case: mesh, preset and decode resolution. The last one has factors 6 and 3 in
/// macro-blocks of 96 decode cells: the lookups' divisions instead of shifts.
fn cases() -> Vec<(&'static str, Preset, u32)> {
    let preset = |name: &str| name.parse::<Preset>().expect("preset");
    vec![
        ("spot.obj", preset("pyramid-512"), 512),
        ("fandisk.obj", preset("pyramid-512"), 512),
        ("ADIS16480.STL", preset("pyramid-512"), 512),
        ("rocker-arm.obj", preset("pivot-64"), 256),
        ("spot.obj", Preset::Pyramid { levels: vec![48, 96], ratios: vec![0.8, 0.2] }, 288),
    ]
}

/// A case's tokens, decode grid, token planes and every lifted cell.
struct Case {
    what: String,
    tokens: TokenSet,
    grid: Grid,
    planes: Vec<Option<TokenPlane>>,
    lifted: LiftedCells,
}

impl Case {
    fn new((name, preset, res): (&str, Preset, u32)) -> Case {
        let what = format!("{name} {} at {res}", preset.name());
        let opts = EncodeOptions { preset, ..EncodeOptions::default() };
        let tokens =
            encode_with(&load(name), &opts, None, &mut Stages::default()).expect("encode").tokens;
        let grid = Grid::new(res).expect("grid");
        let planes = lift_tokens(&tokens, grid).expect("planes");
        let lifted = lift_cells(&planes, grid).expect("lift");
        Case { what, tokens, grid, planes, lifted }
    }

    fn token_grid(&self) -> TokenGrid<'_> {
        TokenGrid::new(&self.tokens, &self.planes, self.grid)
            .expect("token grid")
            .expect("one level or a block map")
    }
}

#[test]
fn the_token_grid_finds_the_plane_lifting_gives_every_cell() {
    let case = Case::new(cases().swap_remove(1));
    let (cells, lifted, grid) = (case.token_grid(), &case.lifted, case.grid);
    let index = LiftedPlanes::new(lifted, grid);
    assert_eq!(cells.covered_cells(), lifted.len());
    for (i, &key) in lifted.keys.iter().enumerate() {
        assert_eq!(cells.plane(unpack(key)), Some(lifted.plane(i)), "{}: cell {i}", case.what);
    }
    // Cells around the covered ones: covered exactly where lifting covers them.
    let field = average_field(lifted, grid, &FieldOptions::default());
    for &v in field.vertices.iter().step_by(7) {
        let c = unpack(v);
        if c.max_element() < grid.res() {
            assert_eq!(cells.plane(c), index.plane(c), "{}: cell {c}", case.what);
        }
    }
}

#[test]
fn crossing_cells_are_the_sign_changing_cells_of_the_averaged_field() {
    for case in cases().into_iter().map(Case::new) {
        let (cells, grid, what) = (case.token_grid(), case.grid, &case.what);
        let index = LiftedPlanes::new(&case.lifted, grid);
        for averaging in [Averaging::PreferUnmoved, Averaging::Plain] {
            let opts = FieldOptions { averaging, ..Default::default() };
            let full = average_field(&case.lifted, grid, &opts);
            let expected: Vec<(u64, [f32; 8])> = full
                .cells
                .iter()
                .zip(&full.cell_vertices)
                .map(|(&c, cv)| (c, cv.map(|v| full.values[v as usize])))
                .filter(|(_, values)| !matches!(cell_case(*values), 0 | 255))
                .collect();
            let crossing = crossing_cells(&cells, averaging);
            // A surface crosses about m² of a voxel's m³ cells.
            assert!(
                crossing.cells.len() * 2 < full.cells.len(),
                "{what}: {} of {} cells cross",
                crossing.cells.len(),
                full.cells.len()
            );
            assert!(crossing.cells == expected, "{what} {averaging:?}: crossing cells differ");
            let cracked = crack_candidates(&expected, grid, |c| index.plane(c).is_some());
            assert!(!cracked.is_empty(), "{what}: no cracks to close");
            assert_eq!(crossing.cracked, cracked, "{what} {averaging:?}: cracked cells");
            let runs = CoveredRuns::from_cells(grid.res(), &case.lifted.keys);
            assert!(crossing.covered == runs, "{what}: covered runs differ");
        }
    }
}

#[test]
fn the_crossing_decode_is_the_decode_of_every_lifted_cell() {
    for case in cases().into_iter().map(Case::new) {
        let (cells, grid) = (case.token_grid(), case.grid);
        for cracks in [CrackRule::Label, CrackRule::FixSigns, CrackRule::Grow, CrackRule::Off] {
            for averaging in [Averaging::PreferUnmoved, Averaging::Plain] {
                let opts = FieldOptions { averaging, cracks, ..FieldOptions::default() };
                let full = vertex_field(case.lifted.clone(), grid, &opts);
                let crossing = crossing_cells(&cells, averaging);
                let sparse = crossing_field(crossing, &cells, cells.covered_cells(), grid, &opts);
                let what = format!("{}, {cracks:?}, {averaging:?}", case.what);
                assert_eq!(sparse.stats, full.stats, "{what}: statistics");
                let (a, b) = (sparse_mc(&sparse).mesh, sparse_mc(&full).mesh);
                assert!(a.triangles.len() > 10_000, "{what}: {} triangles", a.triangles.len());
                assert!(a.triangles == b.triangles, "{what}: triangles differ");
                assert!(a.positions == b.positions, "{what}: positions differ");
            }
        }
    }
}
