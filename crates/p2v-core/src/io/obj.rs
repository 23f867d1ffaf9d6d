//! Wavefront OBJ through `tobj`: positions and faces of every object and group, merged.

use std::io::Write;

use glam::Vec3;

use super::{finish, malformed, malformed_by, unsupported};
use crate::error::Result;
use crate::geom::mesh::TriMesh;

/// Reads OBJ text: all objects and groups become one mesh, polygons are fan-triangulated,
/// points and lines are ignored and materials are not loaded.
pub(super) fn read(bytes: &[u8], label: &str) -> Result<TriMesh> {
    let (text, has_points_or_lines) = faces_and_positions_only(bytes);
    let options = tobj::LoadOptions {
        // One index per corner into positions shared by all faces; `single_index` would split
        // vertices wherever texture coordinates or normals differ.
        single_index: false,
        triangulate: true,
        ignore_points: true,
        ignore_lines: true,
    };
    let (models, _materials) =
        tobj::load_obj_buf(&mut &text[..], &options, |_| Err(tobj::LoadError::OpenFileFailed))
            .map_err(|e| malformed_by(label, "not a valid OBJ file", e))?;

    let mut positions = Vec::new();
    let mut triangles = Vec::new();
    for model in &models {
        u32::try_from(positions.len() + model.mesh.positions.len() / 3)
            .map_err(|_| malformed(label, "OBJ has more than 2^32 vertices"))?;
        let base = positions.len() as u32;
        positions.extend(model.mesh.positions.chunks_exact(3).map(Vec3::from_slice));
        triangles.extend(
            model.mesh.indices.chunks_exact(3).map(|t| [t[0] + base, t[1] + base, t[2] + base]),
        );
    }
    if triangles.is_empty() {
        return Err(if has_points_or_lines || !positions.is_empty() {
            unsupported(label, "OBJ has no faces (only points or lines)")
        } else {
            malformed(label, "no OBJ vertices or faces found")
        });
    }
    finish(positions, triangles, label)
}

/// `bytes` without texture-coordinate, normal, line and point statements, and whether there
/// were lines or points. We need none of them; dropping them also keeps `tobj` off its
/// attribute index arithmetic, which overflows (a panic in debug builds) on absurd relative
/// indices, and stops it reading `l` polylines as faces.
fn faces_and_positions_only(bytes: &[u8]) -> (Vec<u8>, bool) {
    let mut out = Vec::with_capacity(bytes.len());
    let mut has_points_or_lines = false;
    for line in bytes.split_inclusive(|&b| b == b'\n') {
        // The same tokenization as tobj's; lines that are not UTF-8 stay, for tobj to reject.
        let keyword = std::str::from_utf8(line).ok().and_then(|s| s.split_whitespace().next());
        match keyword {
            Some("vt" | "vn") => {}
            Some("l" | "p") => has_points_or_lines = true,
            _ => out.extend_from_slice(line),
        }
    }
    (out, has_points_or_lines)
}

/// Writes `v x y z` and 1-based `f a b c` lines. `{}` prints an `f32` with the fewest digits
/// that read back to the same value.
pub(super) fn write(mesh: &TriMesh, w: &mut dyn Write) -> std::io::Result<()> {
    for p in &mesh.positions {
        writeln!(w, "v {} {} {}", p.x, p.y, p.z)?;
    }
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|i| u64::from(i) + 1);
        writeln!(w, "f {a} {b} {c}")?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::super::MeshFormat;
    use super::super::tests::read_no_panic;
    use crate::error::ErrorKind;

    #[test]
    fn groups_merge_and_polygons_triangulate() {
        let text = b"v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\no a\nf 1/1 2/1 3/1 4/1\ng b\nf -4 -2 -1\n";
        let mesh = read_no_panic(text, MeshFormat::Obj).expect("obj");
        assert_eq!(mesh.triangles.len(), 3);
        let (clean, _) = mesh.clean().expect("clean");
        assert_eq!(clean.positions.len(), 4);
    }

    #[test]
    fn points_and_lines_alone_are_unsupported() {
        let text = b"v 0 0 0\nv 1 0 0\nv 1 1 0\nl 1 2 3\np 1\n";
        let e = read_no_panic(text, MeshFormat::Obj).expect_err("no faces");
        assert_eq!(e.kind(), ErrorKind::Unsupported);
    }

    #[test]
    fn absurd_indices_are_errors() {
        for text in [
            &b"v 0 0 0\nvt 0 0\nf 1/-99999999999 1/1 1/1\n"[..],
            b"v 0 0 0\nf 1 2 3\n",
            b"v 0 0 0\nf 1 1 -9223372036854775808\n",
            b"v 0 0 0\nf 0 1 1\n",
        ] {
            let _ = read_no_panic(text, MeshFormat::Obj);
        }
        let e = read_no_panic(b"v 0 0 0\nf 1 2 3\n", MeshFormat::Obj).expect_err("out of range");
        assert_eq!(e.kind(), ErrorKind::MeshFormat);
    }
}
