//! Stanford PLY, ASCII and binary, through `ply-rs-bw`: `vertex` positions, `face` polygons and
//! `tristrips` strips.

use std::borrow::Cow;
use std::io::{BufRead, Write};

use glam::Vec3;
use ply_rs_bw::parser::{Parser, Reader};
use ply_rs_bw::ply::{
    ElementDef, Encoding, KeyMap, PropertyAccess, PropertyAccessResult, PropertyType, ScalarType,
};
use rayon::prelude::*;

use super::{
    ReadReport, finish, malformed, malformed_by, no_faces, normalize_text, push_fan, push_strip,
    unsupported,
};
use crate::error::Result;
use crate::geom::mesh::TriMesh;

/// Names PLY writers use for a face's corner list.
const FACE_LISTS: [&str; 2] = ["vertex_indices", "vertex_index"];

/// Reads PLY: `x y z` (float or double) of the `vertex` element, the `face` element's corner
/// list (polygons fan-triangulated) and the `tristrips` element's strips (`-1` restarts a
/// strip). Other elements and properties are read past and ignored.
pub(super) fn read(bytes: &[u8], label: &str, report: &mut ReadReport) -> Result<TriMesh> {
    let bytes = prepare(bytes, label, report)?;
    let mut reader = Reader::new(&bytes[..]);
    let header = Parser::<Ignored>::new()
        .read_header(&mut reader)
        .map_err(|e| malformed_by(label, "not a valid PLY header", e))?;
    let mut payload: &[u8] = reader.into_inner();
    check_sizes(&header.elements, header.encoding, payload.len(), label)?;
    if header.elements.is_empty() {
        return Err(no_faces(label, 0));
    }
    check_vertices(&header.elements, label)?;
    let has_faces = check_faces(&header.elements, label)?;

    let mut positions = Vec::new();
    let mut triangles = Vec::new();
    let mut corners = Vec::new();
    let encoding = header.encoding;
    for (name, def) in &header.elements {
        match name.as_str() {
            "vertex" => {
                // `check_sizes` bounds the count by the file's size.
                positions.reserve_exact(def.count);
                for_each(&mut payload, encoding, def, label, |v: Vertex, finite| {
                    positions.push(if finite { Vec3::from_array(v.0) } else { Vec3::NAN });
                    Ok(())
                })?
            }
            "face" => {
                for_each(&mut payload, encoding, def, label, |list: CornerList, _| {
                    corners.clear();
                    for &i in &list.0 {
                        corners.push(u32::try_from(i).map_err(|_| {
                            malformed(label, format!("PLY face has vertex index {i}"))
                        })?);
                    }
                    push_fan(&corners, &mut triangles);
                    Ok(())
                })?
            }
            "tristrips" => for_each(&mut payload, encoding, def, label, |list: CornerList, _| {
                corners.clear();
                for &i in &list.0 {
                    // -1 ends a strip; u32::MAX can never be a vertex index here.
                    corners.push(match i {
                        -1 => u32::MAX,
                        i => u32::try_from(i).ok().filter(|&i| i != u32::MAX).ok_or_else(|| {
                            malformed(label, format!("PLY triangle strip has vertex index {i}"))
                        })?,
                    });
                }
                corners
                    .split(|&i| i == u32::MAX)
                    .for_each(|strip| push_strip(strip, &mut triangles));
                Ok(())
            })?,
            _ => for_each(&mut payload, encoding, def, label, |_: Ignored, _| Ok(()))?,
        }
    }
    if !has_faces && !header.elements.contains_key("tristrips") && !positions.is_empty() {
        let what = format!(
            "no faces: PLY has {} vertices and no face or tristrips element (points only)",
            positions.len()
        );
        return Err(unsupported(label, what));
    }
    finish(positions, triangles, label, report)
}

/// The header lines `ply-rs-bw` knows; it refuses a header with any other.
const HEADER_KEYWORDS: [&str; 7] =
    ["ply", "format", "comment", "obj_info", "element", "property", "end_header"];

/// `bytes` as `ply-rs-bw` reads them: text decoded (BOM, UTF-16) and line ends made `\n` in the
/// header and, for ASCII files, the body (a binary body is left byte for byte), and header
/// lines of unknown keywords dropped with a warning.
fn prepare<'a>(bytes: &'a [u8], label: &str, report: &mut ReadReport) -> Result<Cow<'a, [u8]>> {
    let is_utf16 = bytes.starts_with(&[0xff, 0xfe]) || bytes.starts_with(&[0xfe, 0xff]);
    let bytes: Cow<'a, [u8]> = if is_utf16 {
        Cow::Owned(normalize_text(bytes, label)?.into_owned())
    } else {
        Cow::Borrowed(bytes)
    };
    let without_bom = bytes.strip_prefix(b"\xef\xbb\xbf").unwrap_or(&bytes);
    let Some(end) = header_end(without_bom) else {
        // No header end: let the parser say what is wrong with it.
        return Ok(Cow::Owned(without_bom.to_vec()));
    };
    let header = normalize_text(&without_bom[..end], label)?;
    let mut out = Vec::with_capacity(without_bom.len());
    let mut ascii = false;
    for (number, line) in header.split(|&b| b == b'\n').enumerate() {
        let words = std::str::from_utf8(line).map(|s| s.split_whitespace().collect::<Vec<_>>());
        match words.as_deref() {
            Ok([]) => {}
            Ok([keyword, rest @ ..]) if !HEADER_KEYWORDS.contains(keyword) => {
                report.warn(format!(
                    "line {}: unknown PLY header line '{keyword} {}' skipped",
                    number + 1,
                    rest.join(" ")
                ));
            }
            Ok(words) => {
                ascii |= words.first() == Some(&"format") && words.get(1) == Some(&"ascii");
                out.extend_from_slice(words.join(" ").as_bytes());
                out.push(b'\n');
            }
            Err(_) => {
                out.extend_from_slice(line);
                out.push(b'\n');
            }
        }
    }
    let body = &without_bom[end..];
    if ascii {
        out.extend_from_slice(&normalize_text(body, label)?);
    } else {
        out.extend_from_slice(body);
    }
    Ok(Cow::Owned(out))
}

/// Where the body of a PLY file starts: after the line end (CRLF, LF or CR) of `end_header`.
fn header_end(bytes: &[u8]) -> Option<usize> {
    const END: &[u8] = b"end_header";
    let starts_line = |i: usize| i == 0 || matches!(bytes[i - 1], b'\n' | b'\r');
    let at = (0..bytes.len().saturating_sub(END.len() - 1))
        .find(|&i| bytes[i..].starts_with(END) && starts_line(i))?
        + END.len();
    let rest = &bytes[at..];
    // Spaces some writers leave after the keyword belong to the header line.
    let spaces = rest.iter().take_while(|&&b| b == b' ' || b == b'\t').count();
    let rest = &rest[spaces..];
    let line_end = match rest {
        [b'\r', b'\n', ..] => 2,
        [b'\n' | b'\r', ..] => 1,
        _ => 0,
    };
    Some(at + spaces + line_end)
}

/// Rejects headers whose element counts the rest of the file cannot hold, before anything is
/// allocated for them: a binary element takes at least its fixed-size properties and list
/// lengths, an ASCII element a line with a character and a separator per property.
fn check_sizes(
    elements: &KeyMap<ElementDef>,
    encoding: Encoding,
    payload_len: usize,
    label: &str,
) -> Result<()> {
    let mut needed: u128 = 0;
    for def in elements.values() {
        let min_size = match encoding {
            Encoding::Ascii => (2 * def.properties.len()).max(1),
            Encoding::BinaryBigEndian | Encoding::BinaryLittleEndian => def
                .properties
                .values()
                .map(|p| match &p.data_type {
                    PropertyType::Scalar(t) | PropertyType::List(t, _) => scalar_size(t),
                })
                .sum::<usize>()
                .max(1),
        };
        needed += def.count as u128 * min_size as u128;
    }
    // An ASCII file may lack the final newline.
    let available = payload_len as u128 + u128::from(encoding == Encoding::Ascii);
    if needed > available {
        let counts: Vec<String> =
            elements.values().map(|d| format!("{} {}", d.count, d.name)).collect();
        return Err(malformed(
            label,
            format!(
                "PLY header declares {} but only {payload_len} bytes follow it (truncated file?)",
                counts.join(", ")
            ),
        ));
    }
    Ok(())
}

/// Size in bytes of a binary PLY scalar.
fn scalar_size(t: &ScalarType) -> usize {
    match t {
        ScalarType::Char | ScalarType::UChar => 1,
        ScalarType::Short | ScalarType::UShort => 2,
        ScalarType::Int | ScalarType::UInt | ScalarType::Float => 4,
        ScalarType::Double => 8,
    }
}

/// Requires a `vertex` element with float or double `x`, `y`, `z`.
fn check_vertices(elements: &KeyMap<ElementDef>, label: &str) -> Result<()> {
    let vertex =
        elements.get("vertex").ok_or_else(|| malformed(label, "PLY has no vertex element"))?;
    for axis in ["x", "y", "z"] {
        match vertex.properties.get(axis).map(|p| &p.data_type) {
            Some(PropertyType::Scalar(ScalarType::Float | ScalarType::Double)) => {}
            Some(other) => {
                return Err(unsupported(
                    label,
                    format!(
                        "PLY vertex property {axis} is {other:?}; only float and double are supported"
                    ),
                ));
            }
            None => return Err(malformed(label, format!("PLY vertex element has no {axis}"))),
        }
    }
    Ok(())
}

/// Requires the `face` element, if there is one, to have an integer corner list.
fn check_faces(elements: &KeyMap<ElementDef>, label: &str) -> Result<bool> {
    let Some(face) = elements.get("face") else { return Ok(false) };
    let list = FACE_LISTS
        .into_iter()
        .find_map(|n| face.properties.get(n))
        .ok_or_else(|| malformed(label, "PLY face element has no vertex_indices list"))?;
    match &list.data_type {
        PropertyType::List(_, ScalarType::Float | ScalarType::Double) | PropertyType::Scalar(_) => {
            Err(malformed(
                label,
                format!("PLY face property {} is not a list of integers", list.name),
            ))
        }
        PropertyType::List(..) => Ok(true),
    }
}

/// Parses the `def.count` elements of `def` from the front of `payload`, one at a time so that
/// nothing but our own arrays grows with the file.
fn for_each<E: PropertyAccess>(
    payload: &mut &[u8],
    encoding: Encoding,
    def: &ElementDef,
    label: &str,
    mut f: impl FnMut(E, bool) -> Result<()>,
) -> Result<()> {
    let parser = Parser::<E>::new();
    let mut line = String::new();
    for i in 0..def.count {
        let mut finite = true;
        let element = match encoding {
            Encoding::Ascii => {
                line.clear();
                match payload.read_line(&mut line) {
                    Ok(0) => return Err(truncated(label, def, i)),
                    Ok(_) if def.name == "vertex" && has_non_finite(&line) => {
                        // ply-rs-bw's number grammar has no `nan` or `inf`; the vertex is kept
                        // as NaN so that `finish` drops its faces rather than the file.
                        finite = false;
                        let zeroed = line
                            .split_whitespace()
                            .map(|w| if is_non_finite(w) { "0" } else { w })
                            .collect::<Vec<_>>()
                            .join(" ");
                        parser.read_ascii_element(&zeroed, def)
                    }
                    Ok(_) => parser.read_ascii_element(&line, def),
                    Err(e) => return Err(malformed_by(label, "PLY data is not text", e)),
                }
            }
            Encoding::BinaryLittleEndian => parser.read_little_endian_element(payload, def),
            Encoding::BinaryBigEndian => parser.read_big_endian_element(payload, def),
        };
        let element = element.map_err(|e| {
            if e.kind() == std::io::ErrorKind::UnexpectedEof {
                truncated(label, def, i)
            } else {
                let what = format!("bad PLY {} {i} of {}", def.name, def.count);
                malformed_by(label, what, e)
            }
        })?;
        f(element, finite)?;
    }
    Ok(())
}

/// Whether an ASCII element line holds a `nan` or `inf` number.
fn has_non_finite(line: &str) -> bool {
    line.split_whitespace().any(is_non_finite)
}

/// Whether `word` is a number that Rust reads as NaN or infinite (`nan`, `-inf`, `Infinity`).
fn is_non_finite(word: &str) -> bool {
    word.bytes().any(|b| b.is_ascii_alphabetic())
        && word.parse::<f64>().is_ok_and(|x| !x.is_finite())
}

/// The error for a file that ends inside element `i` of `def`.
fn truncated(label: &str, def: &ElementDef, i: usize) -> crate::error::Error {
    malformed(label, format!("PLY file ends in {} {i} of {} (truncated?)", def.name, def.count))
}

/// A vertex's position; other vertex properties are ignored.
struct Vertex([f32; 3]);

impl Vertex {
    fn set(&mut self, name: &str, value: f32) -> PropertyAccessResult {
        let axis = match name {
            "x" => 0,
            "y" => 1,
            "z" => 2,
            _ => return PropertyAccessResult::Ignored,
        };
        self.0[axis] = value;
        PropertyAccessResult::Set
    }
}

impl PropertyAccess for Vertex {
    fn new() -> Self {
        Vertex([0.0; 3])
    }

    fn set_float(&mut self, name: &str, value: f32) -> PropertyAccessResult {
        self.set(name, value)
    }

    fn set_double(&mut self, name: &str, value: f64) -> PropertyAccessResult {
        self.set(name, value as f32)
    }
}

/// The corner list of a face or the strips of a tristrips element, of any integer type.
struct CornerList(Vec<i64>);

impl CornerList {
    fn set<T: Into<i64>>(&mut self, name: &str, values: Vec<T>) -> PropertyAccessResult {
        if !FACE_LISTS.contains(&name) {
            return PropertyAccessResult::Ignored;
        }
        self.0 = values.into_iter().map(Into::into).collect();
        PropertyAccessResult::Set
    }
}

impl PropertyAccess for CornerList {
    fn new() -> Self {
        CornerList(Vec::new())
    }

    fn set_list_char(&mut self, name: &str, values: Vec<i8>) -> PropertyAccessResult {
        self.set(name, values)
    }

    fn set_list_uchar(&mut self, name: &str, values: Vec<u8>) -> PropertyAccessResult {
        self.set(name, values)
    }

    fn set_list_short(&mut self, name: &str, values: Vec<i16>) -> PropertyAccessResult {
        self.set(name, values)
    }

    fn set_list_ushort(&mut self, name: &str, values: Vec<u16>) -> PropertyAccessResult {
        self.set(name, values)
    }

    fn set_list_int(&mut self, name: &str, values: Vec<i32>) -> PropertyAccessResult {
        self.set(name, values)
    }

    fn set_list_uint(&mut self, name: &str, values: Vec<u32>) -> PropertyAccessResult {
        self.set(name, values)
    }
}

/// An element we only read past.
struct Ignored;

impl PropertyAccess for Ignored {
    fn new() -> Self {
        Ignored
    }
}

/// Writes binary little-endian PLY: float `x y z` and `list uchar int vertex_indices`.
pub(super) fn write(mesh: &TriMesh, w: &mut dyn Write) -> std::io::Result<()> {
    if i32::try_from(mesh.positions.len()).is_err() {
        return Err(std::io::Error::other("more than 2^31 vertices do not fit PLY int indices"));
    }
    write!(
        w,
        "ply\nformat binary_little_endian 1.0\ncomment written by p2voxel\n\
         element vertex {}\nproperty float x\nproperty float y\nproperty float z\n\
         element face {}\nproperty list uchar int vertex_indices\nend_header\n",
        mesh.positions.len(),
        mesh.triangles.len()
    )?;
    // Encoded in memory in blocks, each written at once: millions of small writes through
    // `dyn Write` cost more than the encoding itself, and a buffer of the whole body (32 MB for
    // a decoded pivot-512) would be the decode's peak of memory.
    const BLOCK: usize = 1 << 18;
    let mut block = Vec::with_capacity(13 * BLOCK.min(mesh.triangles.len().max(1)));
    for part in mesh.positions.chunks(BLOCK) {
        block.resize(12 * part.len(), 0);
        block.par_chunks_mut(12).zip(part).for_each(|(out, p)| {
            for (o, x) in out.chunks_exact_mut(4).zip(p.to_array()) {
                o.copy_from_slice(&x.to_le_bytes());
            }
        });
        w.write_all(&block)?;
    }
    for part in mesh.triangles.chunks(BLOCK) {
        block.resize(13 * part.len(), 0);
        block.par_chunks_mut(13).zip(part).for_each(|(out, t)| {
            out[0] = 3;
            for (o, i) in out[1..].chunks_exact_mut(4).zip(t) {
                o.copy_from_slice(&i.to_le_bytes());
            }
        });
        w.write_all(&block)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::super::MeshFormat;
    use super::super::tests::{read_no_panic, read_reported};
    use crate::error::ErrorKind;

    const HEAD: &str = "ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nproperty float y\nproperty double z\n";
    const VERTICES: &str = "0 0 0\n1 0 0\n0 1 0\n1 1 0\n2 2 0\n";

    fn ply(tail_header: &str, body: &str) -> Vec<u8> {
        format!("{HEAD}{tail_header}end_header\n{VERTICES}{body}").into_bytes()
    }

    const FACES: &str = "element face 2\nproperty list uchar int vertex_indices\n";
    const BODY: &str = "3 0 1 2\n3 1 3 4\n";

    #[test]
    fn header_oddities_line_ends_and_encodings_read_the_same() {
        let plain = ply(FACES, BODY);
        let want = read_no_panic(&plain, MeshFormat::Ply).expect("plain");
        let text = String::from_utf8(plain).expect("text");
        let commented = text
            .replace("property float y\n", "comment between\nproperty float y\nobj_info x\n")
            .replace("end_header", "comment last\nend_header");
        let utf16 = |be: bool| -> Vec<u8> {
            let units = "\u{feff}".encode_utf16().chain(text.encode_utf16());
            units.flat_map(|u| if be { u.to_be_bytes() } else { u.to_le_bytes() }).collect()
        };
        let extra = ply(
            "element face 2\nproperty list uchar int vertex_indices\nproperty uchar red\nproperty float quality\n",
            "3 0 1 2 255 0.5\n3 1 3 4 0 -1\n",
        );
        for bytes in [
            commented.into_bytes(),
            text.replace('\n', "\r\n").into_bytes(),
            text.replace('\n', "\r").into_bytes(),
            format!("\u{feff}{text}").into_bytes(),
            utf16(false),
            utf16(true),
            extra,
        ] {
            let (mesh, report) = read_reported(&bytes, MeshFormat::Ply).expect("lenient PLY");
            assert_eq!(mesh, want);
            assert!(report.warnings.is_empty(), "{:?}", report.warnings);
        }
    }

    #[test]
    fn unknown_header_lines_are_skipped_with_a_warning() {
        let bytes = ply(&format!("made_by some tool 1.0\n{FACES}"), BODY);
        let (mesh, report) = read_reported(&bytes, MeshFormat::Ply).expect("loads");
        assert_eq!(mesh.triangles.len(), 2);
        assert_eq!(
            report.warnings,
            vec!["line 7: unknown PLY header line 'made_by some tool 1.0' skipped"]
        );
    }

    #[test]
    fn binary_body_after_a_crlf_header_is_left_byte_for_byte() {
        let mut bytes = b"ply\r\nformat binary_little_endian 1.0\r\nelement vertex 3\r\nproperty float x\r\n\
            property float y\r\nproperty float z\r\nelement face 1\r\nproperty list uchar int vertex_indices\r\nend_header\r\n"
            .to_vec();
        // A float whose bytes are LF CR LF CR: normalizing the body's line ends would change it.
        for x in [0.0f32, 0.0, 0.0, f32::from_bits(0x0d0a_0d0a), 0.0, 0.0, 0.0, 13.0, 10.0] {
            bytes.extend_from_slice(&x.to_le_bytes());
        }
        bytes.push(3);
        for i in [0i32, 1, 2] {
            bytes.extend_from_slice(&i.to_le_bytes());
        }
        let mesh = read_no_panic(&bytes, MeshFormat::Ply).expect("binary");
        assert_eq!(mesh.positions[1].x.to_bits(), 0x0d0a_0d0a);
        assert_eq!(mesh.positions[2], glam::Vec3::new(0.0, 13.0, 10.0));
    }

    #[test]
    fn faces_on_non_finite_vertices_are_dropped_and_counted() {
        let head = "ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nproperty float y\nproperty double z\n";
        let bytes = format!(
            "{head}{FACES}end_header\n0 0 0\n1 0 0\n0 1 0\n1 -inf 0\nnan 2 0\n3 0 1 2\n3 1 3 4\n"
        );
        let (mesh, report) = read_reported(bytes.as_bytes(), MeshFormat::Ply).expect("loads");
        assert_eq!(mesh.triangles, vec![[0, 1, 2]]);
        assert_eq!(report.non_finite_triangles, 1);
        assert_eq!(report.warnings.len(), 1);
    }

    #[test]
    fn tristrips_restart_and_alternate() {
        let bytes = ply(
            "element tristrips 1\nproperty list int int vertex_indices\n",
            "9 0 1 2 3 -1 2 3 4 -1\n",
        );
        let mesh = read_no_panic(&bytes, MeshFormat::Ply).expect("strips");
        assert_eq!(mesh.triangles, vec![[0, 1, 2], [2, 1, 3], [2, 3, 4]]);
    }

    #[test]
    fn faces_of_any_integer_type_and_other_elements() {
        let bytes = ply(
            "element edge 1\nproperty int vertex1\nproperty int vertex2\n\
             element face 2\nproperty uchar flags\nproperty list uchar ushort vertex_index\n",
            "0 1\n7 4 0 1 3 2\n0 3 1 4 3\n",
        );
        let mesh = read_no_panic(&bytes, MeshFormat::Ply).expect("faces");
        assert_eq!(mesh.triangles, vec![[0, 1, 3], [0, 3, 2], [1, 4, 3]]);
    }

    #[test]
    fn big_endian_binary_reads() {
        let mut bytes = b"ply\nformat binary_big_endian 1.0\nelement vertex 3\nproperty double x\n\
            property double y\nproperty double z\nelement face 1\nproperty list uchar uint vertex_indices\nend_header\n"
            .to_vec();
        for x in [0.0f64, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0] {
            bytes.extend_from_slice(&x.to_be_bytes());
        }
        bytes.push(3);
        for i in [0u32, 1, 2] {
            bytes.extend_from_slice(&i.to_be_bytes());
        }
        let mesh = read_no_panic(&bytes, MeshFormat::Ply).expect("big endian");
        assert_eq!(mesh.positions[1], glam::Vec3::X);
        assert_eq!(mesh.triangles, vec![[0, 1, 2]]);
    }

    #[test]
    fn huge_counts_and_bad_indices_are_errors() {
        let huge = b"ply\nformat binary_little_endian 1.0\nelement vertex 1099511627776\nproperty float x\n\
            property float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n";
        let e = read_no_panic(huge, MeshFormat::Ply).expect_err("2^40 vertices");
        assert_eq!(e.kind(), ErrorKind::MeshFormat);
        let empty_elements =
            b"ply\nformat binary_little_endian 1.0\nelement nothing 1099511627776\nend_header\n";
        read_no_panic(empty_elements, MeshFormat::Ply).expect_err("2^40 empty elements");
        let huge_list = b"ply\nformat binary_little_endian 1.0\nelement vertex 0\nproperty float x\n\
            property float y\nproperty float z\nelement face 1\nproperty list uint int vertex_indices\nend_header\n\xff\xff\xff\xff";
        read_no_panic(huge_list, MeshFormat::Ply).expect_err("2^32 corners");

        let negative =
            ply("element face 1\nproperty list uchar int vertex_indices\n", "3 0 -2 1\n");
        let e = read_no_panic(&negative, MeshFormat::Ply).expect_err("negative index");
        assert_eq!(e.kind(), ErrorKind::MeshFormat);
        let out_of_range =
            ply("element face 1\nproperty list uchar int vertex_indices\n", "3 0 1 5\n");
        let e = read_no_panic(&out_of_range, MeshFormat::Ply).expect_err("index 5 of 5");
        assert_eq!(e.kind(), ErrorKind::InvalidMesh);
    }

    #[test]
    fn point_clouds_and_integer_coordinates_are_unsupported() {
        let e = read_no_panic(&ply("", ""), MeshFormat::Ply).expect_err("points only");
        assert_eq!(e.kind(), ErrorKind::Unsupported);
        let ints = b"ply\nformat ascii 1.0\nelement vertex 1\nproperty int x\nproperty int y\nproperty int z\nend_header\n0 0 0\n";
        let e = read_no_panic(ints, MeshFormat::Ply).expect_err("int coordinates");
        assert_eq!(e.kind(), ErrorKind::Unsupported);
    }
}
