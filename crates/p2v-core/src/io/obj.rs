//! Wavefront OBJ through `tobj`: positions and faces of every object and group, merged.

use std::io::Write;
use std::path::Path;

use glam::Vec3;

use super::{ReadReport, finish, malformed, malformed_by, no_faces, normalize_text, unsupported};
use crate::error::Result;
use crate::geom::mesh::TriMesh;

/// Reads OBJ text: all objects and groups become one mesh, polygons are fan-triangulated,
/// points and lines are ignored and materials are not loaded (a missing `mtllib` file next to
/// the OBJ, in `base`, is a warning).
pub(super) fn read(
    bytes: &[u8],
    label: &str,
    base: Option<&Path>,
    report: &mut ReadReport,
) -> Result<TriMesh> {
    let text = normalize_text(bytes, label)?;
    let prepared = prepare(&text, base, report);
    let options = tobj::LoadOptions {
        // One index per corner into positions shared by all faces; `single_index` would split
        // vertices wherever texture coordinates or normals differ.
        single_index: false,
        triangulate: true,
        ignore_points: true,
        ignore_lines: true,
    };
    let (models, _materials) = tobj::load_obj_buf(&mut &prepared.text[..], &options, |_| {
        Err(tobj::LoadError::OpenFileFailed)
    })
    .map_err(|e| match first_bad_face(&prepared) {
        Some((line, why)) => malformed(label, format!("line {line}: {why}")),
        None => malformed_by(label, "not a valid OBJ file", e),
    })?;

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
        if prepared.lines > 0 {
            let what = format!(
                "no faces: the file holds {} line and point statements and no faces (lines only)",
                prepared.lines
            );
            return Err(unsupported(label, what));
        }
        return Err(no_faces(label, prepared.vertices));
    }
    finish(positions, triangles, label, report)
}

/// OBJ text cut down to what we read, with what was cut.
struct Prepared {
    /// `v` (positions only) and `f` statements and the names around them, one a line.
    text: Vec<u8>,
    /// The 1-based line of the input each line of `text` starts on.
    origin: Vec<usize>,
    /// `v` statements.
    vertices: usize,
    /// `l` and `p` statements.
    lines: usize,
}

/// `text` without texture-coordinate, normal, line, point and material statements, with only
/// the three coordinates of each `v`, and with `\`-continued lines joined. We need none of the
/// rest, and dropping it makes `tobj` accept what exporters write: it rejects colours given on
/// some vertices only (a per-file count it expects on every `v`), `usemtl` without a name,
/// broken material files and continued lines; its attribute index arithmetic overflows (a
/// panic in debug builds) on absurd relative indices; and it reads `l` polylines as faces.
/// Missing `mtllib` files are warned about.
fn prepare(text: &[u8], base: Option<&Path>, report: &mut ReadReport) -> Prepared {
    let mut out = Prepared {
        text: Vec::with_capacity(text.len()),
        origin: Vec::new(),
        vertices: 0,
        lines: 0,
    };
    let mut statement = Vec::new();
    let mut first_line = 0;
    for (number, line) in text.split(|&b| b == b'\n').enumerate() {
        if statement.is_empty() {
            first_line = number + 1;
        }
        match line.trim_ascii_end().strip_suffix(b"\\") {
            Some(continued) => {
                statement.extend_from_slice(continued);
                statement.push(b' ');
            }
            None => {
                statement.extend_from_slice(line);
                add_statement(&statement, first_line, base, report, &mut out);
                statement.clear();
            }
        }
    }
    if !statement.is_empty() {
        add_statement(&statement, first_line, base, report, &mut out);
    }
    out
}

/// Adds one statement (a logical line starting on input line `number`) to `out`.
fn add_statement(
    statement: &[u8],
    number: usize,
    base: Option<&Path>,
    report: &mut ReadReport,
    out: &mut Prepared,
) {
    // The same tokenization as tobj's; lines that are not UTF-8 stay, for tobj to reject.
    let Ok(s) = std::str::from_utf8(statement) else {
        out.text.extend_from_slice(statement);
        out.text.push(b'\n');
        out.origin.push(number);
        return;
    };
    let mut words = s.split_whitespace();
    match words.next() {
        Some("vt" | "vn" | "usemtl") => return,
        Some("l" | "p") => {
            out.lines += 1;
            return;
        }
        Some("mtllib") => {
            let name = words.collect::<Vec<_>>().join(" ");
            if base.is_some_and(|dir| !dir.join(&name).is_file()) {
                report.warn(format!(
                    "line {number}: mtllib {name}: file not found; materials are not used, \
                     the geometry is read"
                ));
            }
            return;
        }
        Some("v") => {
            out.vertices += 1;
            out.text.extend_from_slice(b"v ");
            out.text.extend_from_slice(words.take(3).collect::<Vec<_>>().join(" ").as_bytes());
        }
        _ => out.text.extend_from_slice(s.trim_end().as_bytes()),
    }
    out.text.push(b'\n');
    out.origin.push(number);
}

/// The first `f` statement of `prepared` (its 1-based input line) with a vertex index that
/// does not parse or is out of range, and why: `tobj`'s own errors do not say where.
fn first_bad_face(prepared: &Prepared) -> Option<(usize, String)> {
    let mut vertices: i64 = 0;
    for (line, &number) in prepared.text.split(|&b| b == b'\n').zip(&prepared.origin) {
        let s = std::str::from_utf8(line).ok()?;
        let mut words = s.split_whitespace();
        match words.next() {
            Some("v") => vertices += 1,
            Some("f") => {
                for corner in words {
                    let index = corner.split('/').next().unwrap_or_default();
                    let Ok(i) = index.parse::<i64>() else {
                        return Some((number, format!("face corner '{corner}' is not an index")));
                    };
                    let resolved = if i < 0 { vertices.checked_add(i + 1) } else { Some(i) };
                    if !resolved.is_some_and(|r| (1..=vertices).contains(&r)) {
                        let why = format!(
                            "face vertex index {i} is out of range ({vertices} vertices so far)"
                        );
                        return Some((number, why));
                    }
                }
            }
            _ => {}
        }
    }
    None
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
    use super::super::tests::{read_no_panic, read_reported};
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

    /// Two triangles over four vertices, the file every leniency test below spells its own way.
    const TWO: &str = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\n";

    fn two_triangles(bytes: &[u8]) -> Vec<[u32; 3]> {
        let (mesh, report) = read_reported(bytes, MeshFormat::Obj).expect("lenient OBJ");
        assert!(report.warnings.is_empty(), "{:?}", report.warnings);
        assert_eq!(mesh.positions.len(), 4);
        mesh.triangles
    }

    #[test]
    fn line_ends_and_text_encodings_read_the_same() {
        let want = two_triangles(TWO.as_bytes());
        assert_eq!(want, vec![[0, 1, 2], [0, 1, 3]]);
        let crlf = TWO.replace('\n', "\r\n");
        let cr = TWO.replace('\n', "\r");
        let bom = format!("\u{feff}{TWO}");
        let utf16 = |be: bool| -> Vec<u8> {
            let units = "\u{feff}".encode_utf16().chain(TWO.encode_utf16());
            units.flat_map(|u| if be { u.to_be_bytes() } else { u.to_le_bytes() }).collect()
        };
        for bytes in
            [crlf.into_bytes(), cr.into_bytes(), bom.into_bytes(), utf16(false), utf16(true)]
        {
            assert_eq!(two_triangles(&bytes), want);
        }
    }

    #[test]
    fn number_spellings_partial_colours_continuations_and_empty_usemtl_read() {
        let numbers = "v 0. +0 0E0\nv 1. 0 -0.\nv 0 1e0 0\nv .0 0 1E+0\nf 1 2 3\nf 1 2 4\n";
        let mesh = read_no_panic(numbers.as_bytes(), MeshFormat::Obj).expect("numbers");
        assert_eq!(mesh.positions[3], glam::Vec3::Z);
        let colours = "v 0 0 0 1 0 0\nv 1 0 0\nv 0 1 0 0.5 0.5 0.5\nv 0 0 1\nf 1 2 3\nf 1 2 4\n";
        assert_eq!(two_triangles(colours.as_bytes()), vec![[0, 1, 2], [0, 1, 3]]);
        let continued = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 \\\r\n 3\nusemtl \nf 1 2 4\n";
        assert_eq!(two_triangles(continued.as_bytes()), vec![[0, 1, 2], [0, 1, 3]]);
    }

    #[test]
    fn a_missing_mtllib_is_a_warning() {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("m.obj");
        std::fs::write(&path, format!("mtllib gone.mtl\nusemtl a\n{TWO}")).expect("write");
        let (mesh, report) = crate::io::read_mesh_with_report(&path).expect("geometry loads");
        assert_eq!(mesh.triangles.len(), 2);
        assert_eq!(report.warnings.len(), 1);
        assert!(report.warnings[0].starts_with("line 1: mtllib gone.mtl"), "{:?}", report.warnings);
        std::fs::write(dir.path().join("gone.mtl"), "newmtl a\n").expect("write mtl");
        let (_, report) = crate::io::read_mesh_with_report(&path).expect("loads");
        assert!(report.warnings.is_empty(), "{:?}", report.warnings);
    }

    #[test]
    fn faces_on_non_finite_vertices_are_dropped_and_counted() {
        let text = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv nan 0 1\nv 0 0 inf\nf 1 2 3\nf 1 2 4\nf 5 1 3\n";
        let (mesh, report) = read_reported(text.as_bytes(), MeshFormat::Obj).expect("loads");
        assert_eq!(mesh.triangles, vec![[0, 1, 2]]);
        assert_eq!(report.non_finite_triangles, 2);
        assert_eq!(report.warnings.len(), 1);
        let e = read_no_panic(b"v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", MeshFormat::Obj)
            .expect_err("nothing left");
        assert_eq!(e.kind(), ErrorKind::InvalidMesh);
    }

    #[test]
    fn errors_name_the_line() {
        let text = "# one\nv 0 0 0\nvt 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 2 7\n";
        let e = read_no_panic(text.as_bytes(), MeshFormat::Obj).expect_err("index 7 of 3");
        assert_eq!(e.kind(), ErrorKind::MeshFormat);
        assert!(e.to_string().contains("line 7: face vertex index 7 is out of range"), "{e}");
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
