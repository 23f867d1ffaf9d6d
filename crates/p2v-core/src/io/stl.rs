//! STL, binary and ASCII, through `stl_io`.

use std::borrow::Cow;
use std::io::Cursor;

use glam::Vec3;

use super::{finish, malformed, malformed_by};
use crate::error::Result;
use crate::geom::mesh::TriMesh;

/// Size of a binary STL's header: 80 free bytes and a little-endian `u32` triangle count.
const BINARY_HEADER: usize = 84;

/// Size of one binary STL triangle: normal, three corners, attribute byte count.
const BINARY_TRIANGLE: u64 = 50;

/// Reads binary or ASCII STL. Corners with bitwise-equal coordinates become one vertex.
pub(super) fn read(bytes: &[u8], label: &str) -> Result<TriMesh> {
    let mut input = Cursor::new(as_stl_io_expects(bytes));
    let stl =
        stl_io::read_stl(&mut input).map_err(|e| malformed_by(label, "not a valid STL file", e))?;
    let positions = stl.vertices.iter().map(|v| Vec3::from_array(v.0)).collect();
    let triangles = stl
        .faces
        .iter()
        .map(|f| {
            let [a, b, c] = f.vertices;
            match (u32::try_from(a), u32::try_from(b), u32::try_from(c)) {
                (Ok(a), Ok(b), Ok(c)) => Ok([a, b, c]),
                _ => Err(malformed(label, "STL has more than 2^32 vertices")),
            }
        })
        .collect::<Result<_>>()?;
    finish(positions, triangles, label)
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
    fn truncated_binary_is_an_error() {
        let bytes = binary_stl(&cube());
        for len in [10, 84, 100, bytes.len() - 1] {
            read_no_panic(&bytes[..len], MeshFormat::Stl).expect_err("truncated");
        }
        let ascii = mesh_bytes("ADIS16480.STL");
        read_no_panic(&ascii[..ascii.len() - 30], MeshFormat::Stl).expect_err("no endsolid");
    }
}
