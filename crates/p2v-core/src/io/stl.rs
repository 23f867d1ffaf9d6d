//! STL, binary and ASCII, through `stl_io`.

use std::borrow::Cow;
use std::io::Cursor;

use glam::Vec3;

use super::{ReadReport, finish, malformed, malformed_by};
use crate::error::Result;
use crate::geom::mesh::TriMesh;

/// Size of a binary STL's header: 80 free bytes and a little-endian `u32` triangle count.
const BINARY_HEADER: usize = 84;

/// Size of one binary STL triangle: normal, three corners, attribute byte count.
const BINARY_TRIANGLE: u64 = 50;

/// Reads binary or ASCII STL; every solid of an ASCII file (CAD tools write one per body) is
/// read. Corners with bitwise-equal coordinates within a solid become one vertex.
pub(super) fn read(bytes: &[u8], label: &str, report: &mut ReadReport) -> Result<TriMesh> {
    let bytes = as_stl_io_expects(bytes);
    let mut positions = Vec::new();
    let mut triangles = Vec::new();
    // stl_io stops at the first `endsolid`, so each solid is handed to it on its own.
    for (number, solid) in solids(&bytes) {
        // A later solid may open with blank lines or a bare `solid` line, as the first may.
        let solid = if number.is_some() {
            as_stl_io_expects(solid.trim_ascii_start())
        } else {
            Cow::Borrowed(solid)
        };
        let mut input = Cursor::new(solid);
        let stl = stl_io::read_stl(&mut input).map_err(|e| {
            let what = match number {
                Some(line) => format!("not a valid STL file (the solid from line {line})"),
                None => "not a valid STL file".to_string(),
            };
            malformed_by(label, what, e)
        })?;
        let base = positions.len();
        positions.extend(stl.vertices.iter().map(|v| Vec3::from_array(v.0)));
        for f in &stl.faces {
            let corner = |i: usize| {
                u32::try_from(base + i)
                    .map_err(|_| malformed(label, "STL has more than 2^32 vertices"))
            };
            let [a, b, c] = f.vertices;
            triangles.push([corner(a)?, corner(b)?, corner(c)?]);
        }
    }
    finish(positions, triangles, label, report)
}

/// The solids of `bytes` with the 1-based line each starts on: a binary file, or an ASCII file
/// of one solid, is one piece (without a line); an ASCII file is cut after each `endsolid`
/// line. Text after the last `endsolid` that holds no `solid` is ignored, as stl_io does.
fn solids(bytes: &[u8]) -> Vec<(Option<usize>, &[u8])> {
    if !bytes.starts_with(b"solid ") {
        return vec![(None, bytes)];
    }
    let mut pieces = Vec::new();
    let (mut start, mut start_line, mut offset) = (0, 1, 0);
    for (number, line) in bytes.split_inclusive(|&b| b == b'\n').enumerate() {
        offset += line.len();
        if line.trim_ascii_start().starts_with(b"endsolid") {
            pieces.push((Some(start_line), &bytes[start..offset]));
            (start, start_line) = (offset, number + 2);
        }
    }
    let rest = &bytes[start..];
    if pieces.is_empty() || rest.trim_ascii().starts_with(b"solid") {
        pieces.push((Some(start_line), rest));
    }
    if pieces.len() == 1 {
        pieces[0].0 = None;
    }
    pieces
}

/// `bytes`, patched where `stl_io`'s format guess (ASCII exactly when the file starts with
/// `"solid "`) goes wrong: binary headers often start with "solid" too, and ASCII files may
/// start with a bare `solid` line. A file whose size matches its binary triangle count is
/// binary whatever its header says.
fn as_stl_io_expects(bytes: &[u8]) -> Cow<'_, [u8]> {
    let binary = bytes.get(80..BINARY_HEADER).is_some_and(|count| {
        let count = u32::from_le_bytes([count[0], count[1], count[2], count[3]]);
        BINARY_HEADER as u64 + BINARY_TRIANGLE * u64::from(count) == bytes.len() as u64
    });
    let says_ascii = bytes.starts_with(b"solid ");
    if binary && says_ascii {
        let mut patched = bytes.to_vec();
        patched[..5].fill(b' ');
        return Cow::Owned(patched);
    }
    if !binary && !says_ascii && bytes.trim_ascii_start().starts_with(b"solid") {
        let first_line_end = bytes.iter().position(|&b| b == b'\n').unwrap_or(bytes.len());
        let mut patched = b"solid ".to_vec();
        patched.extend_from_slice(&bytes[first_line_end..]);
        return Cow::Owned(patched);
    }
    Cow::Borrowed(bytes)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::super::MeshFormat;
    use super::super::tests::{cube, mesh_bytes, read_no_panic};
    use super::*;

    /// `mesh` as binary STL with a header that starts like an ASCII file.
    pub(crate) fn binary_stl(mesh: &TriMesh) -> Vec<u8> {
        let mut out = b"solid but binary".to_vec();
        out.resize(80, b' ');
        out.extend_from_slice(&(mesh.triangles.len() as u32).to_le_bytes());
        for t in 0..mesh.triangles.len() {
            out.extend_from_slice(&[0; 12]);
            for p in mesh.corners(t) {
                p.to_array().iter().for_each(|x| out.extend_from_slice(&x.to_le_bytes()));
            }
            out.extend_from_slice(&[0; 2]);
        }
        out
    }

    #[test]
    fn binary_with_solid_header_reads() {
        let mesh = read_no_panic(&binary_stl(&cube()), MeshFormat::Stl).expect("binary stl");
        assert_eq!(mesh.triangles.len(), 12);
        assert_eq!(mesh.positions.len(), 8);
        let (clean, _) = mesh.clean().expect("clean");
        assert!(clean.topology().is_watertight());
    }

    #[test]
    fn ascii_with_bare_solid_line_reads() {
        let text = b"solid\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\nvertex 0 1 0\nendloop\nendfacet\nendsolid\n";
        let mesh = read_no_panic(text, MeshFormat::Stl).expect("ascii stl");
        assert_eq!(mesh.triangles, vec![[0, 1, 2]]);
    }

    #[test]
    fn every_solid_of_an_ascii_file_reads() {
        let facet = |z: u8| {
            format!(
                "facet normal 0 0 1\nouter loop\nvertex 0 0 {z}\nvertex 1 0 {z}\nvertex 0 1 {z}\nendloop\nendfacet\n"
            )
        };
        let text =
            format!("solid a\n{}endsolid a\n\nsolid\n{}{}endsolid\n", facet(0), facet(1), facet(2));
        let mesh = read_no_panic(text.as_bytes(), MeshFormat::Stl).expect("three solids");
        assert_eq!(mesh.triangles, vec![[0, 1, 2], [3, 4, 5], [6, 7, 8]]);
        assert_eq!(mesh.positions[8].z, 2.0);
        let broken = format!("solid a\n{}endsolid a\nsolid b\nfacet oops\nendsolid b\n", facet(0));
        let e = read_no_panic(broken.as_bytes(), MeshFormat::Stl).expect_err("second solid");
        assert!(e.to_string().contains("the solid from line 10"), "{e}");
    }

    #[test]
    fn truncated_binary_is_an_error() {
        let bytes = binary_stl(&cube());
        for len in [10, 84, 100, bytes.len() - 1] {
            read_no_panic(&bytes[..len], MeshFormat::Stl).expect_err("truncated");
        }
        let ascii = mesh_bytes("ADIS16480.STL");
        read_no_panic(&ascii[..ascii.len() - 30], MeshFormat::Stl).expect_err("no endsolid");
    }
}
