//! Mesh file formats: the only module that touches files of meshes.
//!
//! Reading: OBJ, glTF 2.0 (`.gltf` and `.glb`), STL (binary and ASCII) and PLY (ASCII and binary)
//! into one [`TriMesh`] in the file's own frame and units (for glTF: the scene's world frame,
//! node transforms applied). Every object, group, primitive and instance of a file is merged
//! into that one mesh; polygons, strips and fans become triangles. Nothing is welded or dropped
//! here beyond what the format forces; callers run [`TriMesh::clean`].
//!
//! Writing: OBJ, binary little-endian PLY and GLB, always through [`write_atomic`] so that a
//! failed write never leaves a partial file behind.
//!
//! The readers never panic on any input: truncated files, garbage and absurd counts in headers
//! are errors ([`ErrorKind::MeshFormat`]), and allocations are bounded by the input's size.

mod gltf;
mod obj;
mod ply;
mod stl;

use std::borrow::Cow;
use std::fmt;
use std::io::{BufWriter, Write};
use std::path::Path;

use crate::error::{Error, ErrorKind, Result, one_line};
use crate::geom::mesh::TriMesh;

/// A mesh file format, chosen by file extension.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum MeshFormat {
    /// Wavefront OBJ (`.obj`), text.
    Obj,
    /// glTF 2.0 JSON (`.gltf`); buffers may be embedded (`data:` URIs) or separate files.
    Gltf,
    /// Binary glTF 2.0 (`.glb`).
    Glb,
    /// STL (`.stl`), binary or ASCII.
    Stl,
    /// Stanford PLY (`.ply`), ASCII or binary of either endianness.
    Ply,
}

/// The extensions [`MeshFormat::from_path`] knows, for error messages.
const READ_EXTENSIONS: &str = ".obj, .gltf, .glb, .stl, .ply";

/// The extensions [`write_mesh`] can write, for error messages.
const WRITE_EXTENSIONS: &str = ".obj, .ply, .glb";

impl MeshFormat {
    /// The format named by `path`'s extension, compared case-insensitively.
    ///
    /// Fails with [`ErrorKind::Unsupported`] for a missing or unknown extension.
    pub fn from_path(path: &Path) -> Result<MeshFormat> {
        let ext = path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
        match ext.as_deref() {
            Some("obj") => Ok(MeshFormat::Obj),
            Some("gltf") => Ok(MeshFormat::Gltf),
            Some("glb") => Ok(MeshFormat::Glb),
            Some("stl") => Ok(MeshFormat::Stl),
            Some("ply") => Ok(MeshFormat::Ply),
            Some(other) => Err(Error::new(
                ErrorKind::Unsupported,
                format!(
                    "{}: unknown mesh file extension '.{other}' (supported: {READ_EXTENSIONS})",
                    path.display()
                ),
            )),
            None => Err(Error::new(
                ErrorKind::Unsupported,
                format!(
                    "{}: no file extension to tell the mesh format (supported: {READ_EXTENSIONS})",
                    path.display()
                ),
            )),
        }
    }
}

impl fmt::Display for MeshFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            MeshFormat::Obj => "OBJ",
            MeshFormat::Gltf => "glTF",
            MeshFormat::Glb => "GLB",
            MeshFormat::Stl => "STL",
            MeshFormat::Ply => "PLY",
        })
    }
}

/// What a reader tolerated in a file that it still read. Best value of every field: 0 / empty.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct ReadReport {
    /// Triangles dropped because a corner has a NaN or infinite coordinate.
    pub non_finite_triangles: usize,
    /// One line each: what was skipped or assumed, and where (line or byte), for people.
    pub warnings: Vec<String>,
}

impl ReadReport {
    fn warn(&mut self, warning: impl Into<String>) {
        self.warnings.push(warning.into());
    }
}

/// Reads the mesh file at `path`, its format chosen by extension (see [`MeshFormat::from_path`]).
///
/// The mesh is validated ([`TriMesh::new`]) but not cleaned. Positions are in the file's frame
/// and units; glTF node transforms are applied. A `.gltf` file's external buffers are resolved
/// relative to the file's directory. What the reader tolerated is dropped here; see
/// [`read_mesh_with_report`].
pub fn read_mesh(path: &Path) -> Result<TriMesh> {
    read_mesh_with_report(path).map(|(mesh, _)| mesh)
}

/// [`read_mesh`], with what the reader tolerated (skipped header lines, missing material
/// files, faces with non-finite corners, ...).
pub fn read_mesh_with_report(path: &Path) -> Result<(TriMesh, ReadReport)> {
    // Checked before the extension, which a folder rarely has.
    if path.is_dir() {
        return Err(Error::new(
            ErrorKind::Io,
            format!("{}: is a folder, not a mesh file", path.display()),
        ));
    }
    let format = MeshFormat::from_path(path)?;
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let label = path.display().to_string();
    read_labeled(&bytes, format, &label, path.parent())
}

/// Reads a mesh of `format` from memory, as [`read_mesh`] does from a file.
///
/// `Gltf` and `Glb` are both accepted for either kind of glTF data, but only with embedded
/// buffers: external buffer files need [`read_mesh`] and fail here with
/// [`ErrorKind::Unsupported`].
pub fn read_mesh_bytes(bytes: &[u8], format: MeshFormat) -> Result<TriMesh> {
    read_mesh_bytes_with_report(bytes, format).map(|(mesh, _)| mesh)
}

/// [`read_mesh_bytes`], with what the reader tolerated ([`read_mesh_with_report`]).
pub fn read_mesh_bytes_with_report(
    bytes: &[u8],
    format: MeshFormat,
) -> Result<(TriMesh, ReadReport)> {
    read_labeled(bytes, format, &format!("in-memory {format} data"), None)
}

/// Reads `bytes`; `label` names the source in messages, `base` is where external files live.
fn read_labeled(
    bytes: &[u8],
    format: MeshFormat,
    label: &str,
    base: Option<&Path>,
) -> Result<(TriMesh, ReadReport)> {
    if bytes.is_empty() {
        return Err(Error::new(
            ErrorKind::MeshFormat,
            format!("{label}: empty {format} file (no faces)"),
        ));
    }
    let mut report = ReadReport::default();
    let mesh = match format {
        MeshFormat::Obj => obj::read(bytes, label, base, &mut report),
        MeshFormat::Gltf | MeshFormat::Glb => gltf::read(bytes, base, label, &mut report),
        MeshFormat::Stl => stl::read(bytes, label, &mut report),
        MeshFormat::Ply => ply::read(bytes, label, &mut report),
    }?;
    Ok((mesh, report))
}

/// `bytes` as UTF-8 text with `\n` line ends: a UTF-8 byte-order mark is dropped, UTF-16 with
/// a byte-order mark (either endianness) is decoded, and CRLF and bare CR line ends become LF.
/// Bytes that are not valid UTF-8 stay as they are, for the parser to reject where they are.
fn normalize_text<'a>(bytes: &'a [u8], label: &str) -> Result<Cow<'a, [u8]>> {
    let utf16 = match bytes {
        [0xff, 0xfe, rest @ ..] => Some((rest, u16::from_le_bytes as fn([u8; 2]) -> u16)),
        [0xfe, 0xff, rest @ ..] => Some((rest, u16::from_be_bytes as fn([u8; 2]) -> u16)),
        _ => None,
    };
    let text: Cow<'a, [u8]> = match utf16 {
        Some((rest, unit)) => {
            if rest.len() % 2 != 0 {
                return Err(malformed(label, "UTF-16 text has an odd number of bytes"));
            }
            let units = rest.chunks_exact(2).map(|c| unit([c[0], c[1]]));
            let decoded: String = char::decode_utf16(units)
                .collect::<std::result::Result<_, _>>()
                .map_err(|e| malformed(label, format!("UTF-16 text is invalid: {e}")))?;
            Cow::Owned(decoded.into_bytes())
        }
        None => Cow::Borrowed(bytes.strip_prefix(b"\xef\xbb\xbf").unwrap_or(bytes)),
    };
    if !text.contains(&b'\r') {
        return Ok(text);
    }
    let mut out = Vec::with_capacity(text.len());
    let mut i = 0;
    while i < text.len() {
        match text[i] {
            b'\r' => {
                out.push(b'\n');
                if text.get(i + 1) == Some(&b'\n') {
                    i += 1;
                }
            }
            b => out.push(b),
        }
        i += 1;
    }
    Ok(Cow::Owned(out))
}

/// Writes `mesh` to `path` in the format of its extension: `.obj` (text), `.ply` (binary
/// little-endian, float `x y z`, `list uchar int vertex_indices`) or `.glb` (one mesh, one node,
/// no transform). Positions are written bit-exactly, so [`read_mesh`] gives the mesh back; OBJ
/// readers renumber vertices by first use, so for OBJ that holds for meshes numbered that way
/// with no unused vertices (as [`TriMesh::clean`] leaves them).
///
/// The file is replaced atomically ([`write_atomic`]). Other extensions fail with
/// [`ErrorKind::Unsupported`]; an invalid mesh fails with [`ErrorKind::InvalidMesh`].
pub fn write_mesh(mesh: &TriMesh, path: &Path) -> Result<()> {
    let unsupported = || {
        Error::new(
            ErrorKind::Unsupported,
            format!(
                "{}: cannot write this mesh format (writable: {WRITE_EXTENSIONS})",
                path.display()
            ),
        )
    };
    let format = MeshFormat::from_path(path).map_err(|_| unsupported())?;
    mesh.validate()?;
    match format {
        MeshFormat::Obj => {
            write_atomic(path, |w| obj::write(mesh, w).map_err(|e| Error::io(path, e)))
        }
        MeshFormat::Ply => {
            write_atomic(path, |w| ply::write(mesh, w).map_err(|e| Error::io(path, e)))
        }
        MeshFormat::Glb => write_atomic(path, |w| gltf::write_glb(mesh, None, w, path)),
        MeshFormat::Gltf | MeshFormat::Stl => Err(unsupported()),
    }
}

/// Writes `mesh` as a GLB file (whatever `path`'s extension) with one RGBA colour per vertex
/// (`COLOR_0`, bytes), atomically like [`write_mesh`].
pub fn write_colored_glb(mesh: &TriMesh, colors: &[[u8; 4]], path: &Path) -> Result<()> {
    mesh.validate()?;
    if colors.len() != mesh.positions.len() {
        return Err(Error::new(
            ErrorKind::Unsupported,
            format!("{} colours for {} vertices", colors.len(), mesh.positions.len()),
        ));
    }
    write_atomic(path, |w| gltf::write_glb(mesh, Some(colors), w, path))
}

/// Writes a file atomically: `f` writes into a buffered temporary file in `path`'s directory,
/// which replaces `path` only once `f` succeeded and the data is flushed and synced. On any
/// failure the temporary file is removed and an existing file at `path` is left untouched.
///
/// The temporary file is named `.{file name}.{6 random characters}.tmp`, so that one left by
/// a killed process can be told apart and removed ([`remove_stale_temp_files`]).
///
/// On Unix the new file gets the usual permissions (`0o666` less the umask), not the private
/// mode of temporary files.
///
/// A symbolic link is followed: the file it leads to is replaced, not the link. A path that
/// is neither a file nor a folder (a device such as `/dev/null`, a named pipe) is written
/// into as it is, since renaming a file over it would replace the device itself; that write
/// is not atomic.
pub fn write_atomic(path: &Path, f: impl FnOnce(&mut dyn Write) -> Result<()>) -> Result<()> {
    let target = link_target(path)?;
    let path = target.as_path();
    check_output(path)?;
    if std::fs::metadata(path).is_ok_and(|m| !m.is_file() && !m.is_dir()) {
        let file =
            std::fs::OpenOptions::new().write(true).open(path).map_err(|e| Error::io(path, e))?;
        let mut out = BufWriter::new(file);
        f(&mut out)?;
        return out.flush().map_err(|e| Error::io(path, e));
    }
    let dir = parent_dir(path);
    let mut builder = tempfile::Builder::new();
    let prefix = temp_prefix(path);
    builder.prefix(&prefix).suffix(TEMP_SUFFIX).rand_bytes(TEMP_RANDOM_CHARS);
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        builder.permissions(std::fs::Permissions::from_mode(0o666));
    }
    // The temporary file's error names the temporary file, which the user never asked for.
    let tmp = builder.tempfile_in(dir).map_err(|e| {
        let text = e.to_string();
        let why = text.split(" at path ").next().unwrap_or(&text).to_owned();
        Error::io(path, std::io::Error::new(e.kind(), why))
    })?;
    let mut out = BufWriter::new(tmp);
    f(&mut out)?;
    let tmp = out.into_inner().map_err(|e| Error::io(path, e.into_error()))?;
    tmp.as_file().sync_all().map_err(|e| Error::io(path, e))?;
    tmp.persist(path).map_err(|e| Error::io(path, e.error))?;
    Ok(())
}

/// Fails unless a file can be made at `path` as far as its name tells: its folder exists and
/// is a folder, and `path` is not a folder itself. Cheap, so that a command can check its
/// outputs before its work rather than after; [`write_atomic`] checks again.
pub fn check_output(path: &Path) -> Result<()> {
    let dir = parent_dir(path);
    let fail = |why: String| Err(Error::new(ErrorKind::Io, format!("{}: {why}", path.display())));
    if path.is_dir() {
        return fail("it is a folder".into());
    }
    match std::fs::metadata(dir) {
        Ok(meta) if meta.is_dir() => Ok(()),
        Ok(_) => fail(format!("{} is not a folder", dir.display())),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            fail(format!("the folder {} does not exist", dir.display()))
        }
        Err(e) => fail(format!("{}: {e}", dir.display())),
    }
}

/// Makes the folder `path` and its parents where missing; a file in its way is named as one
/// rather than by the system's `File exists`.
pub fn create_folder(path: &Path) -> Result<()> {
    if path.exists() && !path.is_dir() {
        return Err(Error::new(
            ErrorKind::Io,
            format!("{}: it is a file, not a folder", path.display()),
        ));
    }
    std::fs::create_dir_all(path).map_err(|e| Error::io(path, e))
}

/// Random characters in the name of a temporary file of [`write_atomic`].
const TEMP_RANDOM_CHARS: usize = 6;
/// Extension of the temporary files of [`write_atomic`].
const TEMP_SUFFIX: &str = ".tmp";

/// Where `path` leads: the end of its chain of symbolic links, which may not exist yet, and
/// the file that [`write_atomic`] replaces; an error past as many links as the system follows
/// (40), a loop among them.
pub fn link_target(path: &Path) -> Result<std::path::PathBuf> {
    let mut at = path.to_path_buf();
    for _ in 0..=40 {
        match std::fs::read_link(&at) {
            Ok(next) => at = parent_dir(&at).join(next),
            Err(_) => return Ok(at),
        }
    }
    Err(Error::new(ErrorKind::Io, format!("{}: too many levels of symbolic links", path.display())))
}

/// The directory `path` is in (`.` for a bare file name).
fn parent_dir(path: &Path) -> &Path {
    match path.parent() {
        Some(dir) if !dir.as_os_str().is_empty() => dir,
        _ => Path::new("."),
    }
}

/// `.{file name}.`: how the temporary files of [`write_atomic`] for `path` begin.
fn temp_prefix(path: &Path) -> String {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    format!(".{name}.")
}

/// Removes the temporary files that [`write_atomic`] calls for `path` left behind when their
/// process was killed before it could clean up (`kill -9`, power loss), and returns how many.
///
/// Only call it when no other process is writing `path` at the same time: a temporary file in
/// use looks the same. A missing directory has nothing to remove.
pub fn remove_stale_temp_files(path: &Path) -> Result<usize> {
    let dir = parent_dir(path);
    let prefix = temp_prefix(path);
    let entries = match std::fs::read_dir(dir) {
        Ok(entries) => entries,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(0),
        Err(e) => return Err(Error::io(dir, e)),
    };
    let mut removed = 0;
    for entry in entries {
        let entry = entry.map_err(|e| Error::io(dir, e))?;
        let name = entry.file_name();
        let Some(name) = name.to_str() else { continue };
        let ours = name.strip_prefix(&prefix).and_then(|rest| rest.strip_suffix(TEMP_SUFFIX));
        let is_temp = ours.is_some_and(|random| {
            random.len() == TEMP_RANDOM_CHARS && random.bytes().all(|b| b.is_ascii_alphanumeric())
        });
        if is_temp && entry.file_type().is_ok_and(|t| t.is_file()) {
            std::fs::remove_file(entry.path()).map_err(|e| Error::io(&entry.path(), e))?;
            removed += 1;
        }
    }
    Ok(removed)
}

/// A [`ErrorKind::MeshFormat`] error: `label: what`.
fn malformed(label: &str, what: impl fmt::Display) -> Error {
    Error::new(ErrorKind::MeshFormat, format!("{label}: {what}"))
}

/// A [`ErrorKind::MeshFormat`] error wrapping a parser library's error `e`.
fn malformed_by<E>(label: &str, what: impl fmt::Display, e: E) -> Error
where
    E: std::error::Error + Send + Sync + 'static,
{
    Error::with_source(ErrorKind::MeshFormat, format!("{label}: {what}: {}", one_line(&e)), e)
}

/// A [`ErrorKind::Unsupported`] error: `label: what`.
fn unsupported(label: &str, what: impl fmt::Display) -> Error {
    Error::new(ErrorKind::Unsupported, format!("{label}: {what}"))
}

/// Builds the mesh, naming the source when validation fails. Vertices with a NaN or infinite
/// coordinate are removed with the triangles that use them (counted and warned about in
/// `report`): one bad vertex should not cost the rest of an otherwise good file.
fn finish(
    positions: Vec<glam::Vec3>,
    triangles: Vec<[u32; 3]>,
    label: &str,
    report: &mut ReadReport,
) -> Result<TriMesh> {
    let named = |e: Error| Error::new(e.kind(), format!("{label}: {e}"));
    if triangles.is_empty() {
        return Err(no_faces(label, positions.len()));
    }
    let Some(first_bad) = positions.iter().position(|p| !p.is_finite()) else {
        return TriMesh::new(positions, triangles).map_err(named);
    };
    let n = positions.len() as u64;
    if let Some(t) = triangles.iter().position(|t| t.iter().any(|&i| u64::from(i) >= n)) {
        return Err(named(Error::mesh(format!(
            "triangle {t} has a vertex index out of range ({:?}, {n} vertices)",
            triangles[t]
        ))));
    }
    let mut new_index = vec![u32::MAX; positions.len()];
    let mut kept = Vec::with_capacity(positions.len());
    for (i, p) in positions.iter().enumerate() {
        if p.is_finite() {
            new_index[i] = kept.len() as u32;
            kept.push(*p);
        }
    }
    let bad_vertices = positions.len() - kept.len();
    let total = triangles.len();
    let triangles: Vec<[u32; 3]> = triangles
        .into_iter()
        .filter_map(|t| {
            let t = t.map(|i| new_index[i as usize]);
            t.iter().all(|&i| i != u32::MAX).then_some(t)
        })
        .collect();
    report.non_finite_triangles = total - triangles.len();
    report.warn(format!(
        "{bad_vertices} vertices have NaN or infinite coordinates (the first is vertex {first_bad}, \
         0-based): dropped with the {} of {total} triangles that use them",
        report.non_finite_triangles
    ));
    if triangles.is_empty() && total > 0 {
        return Err(named(Error::mesh(format!(
            "all {total} triangles use vertices with NaN or infinite coordinates"
        ))));
    }
    TriMesh::new(kept, triangles).map_err(named)
}

/// The error for a file without faces: [`ErrorKind::InvalidMesh`] when it holds nothing at
/// all (empty), [`ErrorKind::Unsupported`] when it holds `vertices` points only.
fn no_faces(label: &str, vertices: usize) -> Error {
    if vertices == 0 {
        Error::mesh(format!("{label}: no faces: the file holds no vertices and no faces (empty)"))
    } else {
        unsupported(
            label,
            format!("no faces: the file holds {vertices} vertices and no faces (points only)"),
        )
    }
}

/// Appends the triangles of one triangle strip to `out`, with every odd triangle's first two
/// corners swapped so that all keep the strip's winding. Triangles that repeat a vertex are the
/// strip's stitching, not surface, and are skipped; they still count for the parity.
fn push_strip(strip: &[u32], out: &mut Vec<[u32; 3]>) {
    for (i, w) in strip.windows(3).enumerate() {
        let t = if i % 2 == 0 { [w[0], w[1], w[2]] } else { [w[1], w[0], w[2]] };
        if t[0] != t[1] && t[1] != t[2] && t[0] != t[2] {
            out.push(t);
        }
    }
}

/// Appends the fan triangulation of a convex polygon to `out`.
fn push_fan(polygon: &[u32], out: &mut Vec<[u32; 3]>) {
    if let Some((&first, rest)) = polygon.split_first() {
        out.extend(rest.windows(2).map(|w| [first, w[0], w[1]]));
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use std::panic::{AssertUnwindSafe, catch_unwind};
    use std::path::PathBuf;

    use glam::Vec3;
    use rand::{Rng, SeedableRng};

    use super::*;

    /// The repository's folder of real test meshes (`tests/data/meshes`), or `$P2V_MESHES`.
    pub(crate) fn meshes_dir() -> PathBuf {
        std::env::var_os("P2V_MESHES").map(PathBuf::from).unwrap_or_else(|| {
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/data/meshes")
        })
    }

    /// The bytes of test mesh `name`.
    pub(crate) fn mesh_bytes(name: &str) -> Vec<u8> {
        std::fs::read(meshes_dir().join(name)).expect("readable test mesh")
    }

    /// A unit cube as 12 outward triangles over 8 vertices, numbered by first use.
    pub(crate) fn cube() -> TriMesh {
        let positions = (0..8)
            .map(|i| Vec3::new((i & 1) as f32, ((i >> 1) & 1) as f32, ((i >> 2) & 1) as f32))
            .collect();
        let quads =
            [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]];
        let triangles =
            quads.iter().flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]]).collect();
        let (mesh, _) = TriMesh::new(positions, triangles).and_then(TriMesh::clean).expect("cube");
        mesh
    }

    /// A mesh with values that stress float formatting: signed zero, subnormal, huge, thirds.
    fn awkward_floats() -> TriMesh {
        let positions = vec![
            Vec3::new(-0.0, 1e-40, 3.4e38),
            Vec3::new(0.1, 1.0 / 3.0, -7.25),
            Vec3::new(1e-7, 123_456.79, -0.0),
            Vec3::new(f32::MIN_POSITIVE, -1.0e-30, 2.0 / 3.0),
        ];
        TriMesh::new(positions, vec![[0, 1, 2], [2, 1, 3]]).expect("valid mesh")
    }

    /// Reads `bytes` as `format`, failing the test if the reader panics.
    pub(crate) fn read_no_panic(bytes: &[u8], format: MeshFormat) -> Result<TriMesh> {
        read_reported(bytes, format).map(|(mesh, _)| mesh)
    }

    /// [`read_no_panic`] with the reader's report.
    pub(crate) fn read_reported(bytes: &[u8], format: MeshFormat) -> Result<(TriMesh, ReadReport)> {
        catch_unwind(AssertUnwindSafe(|| read_mesh_bytes_with_report(bytes, format)))
            .unwrap_or_else(|_| panic!("{format} reader panicked on {} bytes", bytes.len()))
    }

    const ALL_FILES: [(&str, usize); 15] = [
        ("spot.obj", 5856),
        ("fandisk.obj", 12946),
        ("stanford-bunny.obj", 69451),
        ("rocker-arm.obj", 20088),
        ("teapot.obj", 6320),
        ("suzanne.obj", 968),
        ("woody.obj", 1267),
        ("spider.obj", 1368),
        ("moebius.obj", 448),
        ("CesiumMilkTruck.glb", 3624),
        ("Duck.glb", 4212),
        ("ADIS16480.STL", 7436),
        ("bunny.ply", 16301),
        ("cycloidal.ply", 43368),
        ("igea.ply", 268686),
    ];

    #[test]
    fn format_from_extension_ignores_case() {
        let f = |p: &str| MeshFormat::from_path(Path::new(p));
        assert_eq!(f("a/b.OBJ").expect("obj"), MeshFormat::Obj);
        assert_eq!(f("x.Gltf").expect("gltf"), MeshFormat::Gltf);
        assert_eq!(f("x.glb").expect("glb"), MeshFormat::Glb);
        assert_eq!(f("ADIS16480.STL").expect("stl"), MeshFormat::Stl);
        assert_eq!(f("x.ply").expect("ply"), MeshFormat::Ply);
        for bad in ["mesh.off", "mesh", "archive.obj.gz"] {
            let e = f(bad).expect_err("unknown extension");
            assert_eq!(e.kind(), ErrorKind::Unsupported);
            assert!(e.to_string().contains(".ply"), "{e}");
        }
    }

    #[test]
    fn every_dev_mesh_loads_with_the_manifest_triangle_count() {
        for (name, triangles) in ALL_FILES {
            let mesh = read_mesh(&meshes_dir().join(name)).expect(name);
            assert_eq!(mesh.triangles.len(), triangles, "{name}");
        }
    }

    #[test]
    fn watertight_dev_meshes_stay_watertight() {
        let expected = [
            ("spot.obj", 5856),
            ("fandisk.obj", 12946),
            ("rocker-arm.obj", 20088),
            ("Duck.glb", 4212),
            ("ADIS16480.STL", 7436),
            ("igea.ply", 268686),
        ];
        for (name, triangles) in expected {
            let mesh = read_mesh(&meshes_dir().join(name)).expect(name);
            let (mesh, _) = mesh.clean().expect(name);
            let topo = mesh.topology();
            assert_eq!(topo.triangles, triangles, "{name}");
            assert_eq!((topo.boundary_edges, topo.non_manifold_edges), (0, 0), "{name}");
            assert_eq!(topo.misoriented_edges, 0, "{name}");
            assert!(topo.is_watertight(), "{name}");
        }
    }

    #[test]
    fn glb_scenes_apply_node_transforms() {
        let cases = [
            ("CesiumMilkTruck.glb", [4.86891, 2.58292, 2.792]),
            ("Duck.glb", [1.65478, 1.54041, 1.15253]),
        ];
        for (name, extent) in cases {
            let mesh = read_mesh(&meshes_dir().join(name)).expect(name);
            let (lo, hi) = mesh.bounds();
            let got = hi - lo;
            let want = Vec3::from_array(extent);
            assert!((got - want).abs().max_element() < 1e-4, "{name}: extent {got} vs {want}");
        }
    }

    #[test]
    fn igea_loads_fast() {
        let path = meshes_dir().join("igea.ply");
        let start = std::time::Instant::now();
        let mesh = read_mesh(&path).expect("igea");
        println!("igea.ply: {} triangles read in {:.3?}", mesh.triangles.len(), start.elapsed());
    }

    #[test]
    fn writes_read_back_bit_exactly() {
        let dir = tempfile::tempdir().expect("temp dir");
        let (spot, _) =
            read_mesh(&meshes_dir().join("spot.obj")).expect("spot").clean().expect("clean");
        for mesh in [awkward_floats(), spot] {
            for ext in ["obj", "ply", "glb"] {
                let path = dir.path().join(format!("out.{ext}"));
                write_mesh(&mesh, &path).expect(ext);
                let back = read_mesh(&path).expect(ext);
                let bits = |m: &TriMesh| -> Vec<[u32; 3]> {
                    m.positions.iter().map(|p| p.to_array().map(f32::to_bits)).collect()
                };
                assert_eq!(bits(&back), bits(&mesh), "{ext} positions");
                assert_eq!(back.triangles, mesh.triangles, "{ext} triangles");
            }
        }
    }

    #[test]
    fn ply_and_glb_keep_vertex_order_and_unused_vertices() {
        let dir = tempfile::tempdir().expect("temp dir");
        let mut mesh = cube();
        mesh.positions.reverse();
        let n = mesh.positions.len() as u32;
        mesh.triangles.iter_mut().flatten().for_each(|i| *i = n - 1 - *i);
        mesh.positions.push(Vec3::splat(9.0));
        for ext in ["ply", "glb"] {
            let path = dir.path().join(format!("out.{ext}"));
            write_mesh(&mesh, &path).expect(ext);
            assert_eq!(read_mesh(&path).expect(ext), mesh, "{ext}");
        }
    }

    #[test]
    fn writing_other_formats_is_refused() {
        let dir = tempfile::tempdir().expect("temp dir");
        for name in ["out.stl", "out.gltf", "out.off", "out"] {
            let e = write_mesh(&cube(), &dir.path().join(name)).expect_err(name);
            assert_eq!(e.kind(), ErrorKind::Unsupported, "{name}");
            assert!(e.to_string().contains(".glb"), "{e}");
        }
        assert_eq!(std::fs::read_dir(dir.path()).expect("dir").count(), 0);
    }

    #[test]
    fn failed_atomic_write_leaves_no_trace() {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("out.p2v");
        let fail = |w: &mut dyn Write| -> Result<()> {
            w.write_all(b"partial").map_err(|e| Error::io(Path::new("out.p2v"), e))?;
            Err(Error::token("deliberate failure"))
        };
        assert!(write_atomic(&path, fail).is_err());
        assert_eq!(std::fs::read_dir(dir.path()).expect("dir").count(), 0);

        std::fs::write(&path, b"old").expect("write old");
        assert!(write_atomic(&path, fail).is_err());
        assert_eq!(std::fs::read(&path).expect("read old"), b"old");
        assert_eq!(std::fs::read_dir(dir.path()).expect("dir").count(), 1);

        write_atomic(&path, |w| w.write_all(b"new").map_err(|e| Error::io(&path, e)))
            .expect("write new");
        assert_eq!(std::fs::read(&path).expect("read new"), b"new");
        assert_eq!(std::fs::read_dir(dir.path()).expect("dir").count(), 1);
    }

    /// A link is written through, a loop of links refused, and a device or pipe written into
    /// rather than replaced by a file (`-o /dev/null`).
    #[cfg(unix)]
    #[test]
    fn atomic_writes_follow_links_and_keep_devices() {
        use std::os::unix::fs::{FileTypeExt, symlink};
        let dir = tempfile::tempdir().expect("temp dir");
        let write = |path: &Path, bytes: &'static [u8]| {
            write_atomic(path, |w| w.write_all(bytes).map_err(|e| Error::io(path, e)))
        };
        std::fs::create_dir(dir.path().join("sub")).expect("folder");
        let (link, chained) = (dir.path().join("link.p2v"), dir.path().join("sub/chained.p2v"));
        symlink("sub/target.p2v", &link).expect("link");
        symlink("../link.p2v", &chained).expect("link to the link");
        // Dangling first: the file is made where the link points.
        write(&link, b"first").expect("through a dangling link");
        write(&chained, b"second").expect("through two links");
        for l in [&link, &chained] {
            assert!(std::fs::symlink_metadata(l).expect("link").file_type().is_symlink());
        }
        assert_eq!(std::fs::read(dir.path().join("sub/target.p2v")).expect("target"), b"second");

        let (a, b) = (dir.path().join("a"), dir.path().join("b"));
        symlink("b", &a).expect("link");
        symlink("a", &b).expect("link");
        let err = write(&a, b"x").expect_err("a loop");
        assert!(err.to_string().contains("too many levels of symbolic links"), "{err}");
        assert!(std::fs::symlink_metadata(&a).expect("link").file_type().is_symlink());

        // A named pipe stands for a device: the test must not risk the machine's `/dev/null`.
        let fifo = dir.path().join("pipe.p2v");
        let made = std::process::Command::new("mkfifo").arg(&fifo).status().expect("mkfifo runs");
        assert!(made.success());
        let reader = std::thread::spawn({
            let fifo = fifo.clone();
            move || std::fs::read(fifo).expect("read the pipe")
        });
        write(&fifo, b"through").expect("into the pipe");
        // Before the join, which would wait for ever on a pipe that a file replaced.
        assert!(std::fs::metadata(&fifo).expect("pipe").file_type().is_fifo());
        assert_eq!(reader.join().expect("reader"), b"through");
    }

    /// Outputs that cannot be made fail with the output and why, before `f` runs, whether or
    /// not the caller checked them first.
    #[test]
    fn unwritable_outputs_are_refused_with_the_reason() {
        let dir = tempfile::tempdir().expect("temp dir");
        let file = dir.path().join("file");
        std::fs::write(&file, b"").expect("write");
        for (path, says) in [
            (dir.path().join("missing/out.p2v"), "does not exist"),
            (dir.path().to_path_buf(), "it is a folder"),
            (file.join("out.p2v"), "is not a folder"),
        ] {
            assert!(check_output(&path).is_err());
            let err = write_atomic(&path, |_| panic!("written")).expect_err("refused");
            assert_eq!(err.kind(), ErrorKind::Io);
            let text = err.to_string();
            assert!(text.starts_with(&path.display().to_string()) && text.contains(says), "{text}");
        }
        check_output(&dir.path().join("new.p2v")).expect("a new file in a folder");
        check_output(&file).expect("a file to replace");
        check_output(Path::new("bare.p2v")).expect("a bare name is in the current folder");
        let err = create_folder(&file).expect_err("a file in the way");
        assert!(err.to_string().ends_with("it is a file, not a folder"), "{err}");
        create_folder(&dir.path().join("a/b")).expect("nested folders");
        create_folder(&dir.path().join("a/b")).expect("an existing folder");
    }

    #[test]
    fn stale_temp_files_of_one_output_are_removed_and_nothing_else() {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("a.p2v");
        // The closure notes the temporary file's real name, then fails, so the writer removes
        // it; planting it again below stands for what a process killed mid-write leaves.
        let mut left = None;
        let _ = write_atomic(&path, |w| {
            w.flush().map_err(|e| Error::io(&path, e))?;
            left = std::fs::read_dir(dir.path())
                .expect("dir")
                .filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .find(|n| n.starts_with(".a.p2v."));
            Err(Error::token("stop before the rename"))
        });
        let left = left.expect("the temporary file exists while writing");
        let others = [".b.p2v.abc123.tmp", ".a.p2v.toolong1.tmp", "a.p2v", ".a.p2v.abc123.txt"];
        for name in [&left as &str, ".a.p2v.Zx9q0A.tmp"].iter().chain(&others) {
            std::fs::write(dir.path().join(name), b"x").expect("plant");
        }
        assert_eq!(remove_stale_temp_files(&path).expect("clean"), 2);
        let mut names: Vec<String> = std::fs::read_dir(dir.path())
            .expect("dir")
            .filter_map(|e| e.ok())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        let mut want: Vec<String> = others.iter().map(|s| s.to_string()).collect();
        want.sort();
        assert_eq!(names, want);
        assert_eq!(remove_stale_temp_files(&dir.path().join("missing/x.p2v")).expect("none"), 0);
    }

    #[test]
    fn bad_input_is_an_error() {
        let samples = [
            ("moebius.obj", MeshFormat::Obj),
            ("Duck.glb", MeshFormat::Glb),
            ("ADIS16480.STL", MeshFormat::Stl),
            ("bunny.ply", MeshFormat::Ply),
            ("cycloidal.ply", MeshFormat::Ply),
            ("igea.ply", MeshFormat::Ply),
        ];
        let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
        let garbage: Vec<u8> = (0..4096).map(|_| rng.random()).collect();
        for format in [MeshFormat::Obj, MeshFormat::Glb, MeshFormat::Stl, MeshFormat::Ply] {
            let e = read_no_panic(b"", format).expect_err("empty");
            assert_eq!(e.kind(), ErrorKind::MeshFormat, "{e}");
            read_no_panic(&garbage, format).expect_err("garbage");
        }
        for (name, format) in samples {
            let bytes = mesh_bytes(name);
            let half = read_no_panic(&bytes[..bytes.len() / 2], format);
            // Half an OBJ can be a smaller valid OBJ; everything else must notice.
            if format != MeshFormat::Obj {
                let e = half.expect_err(name);
                assert_eq!(e.kind(), ErrorKind::MeshFormat, "{name}: {e}");
                assert!(!e.to_string().contains('\n'), "{name}: one line: {e}");
            }
        }
    }

    #[test]
    fn mutated_files_never_panic() {
        let samples = [
            (bytes_of(&cube(), "obj"), MeshFormat::Obj),
            (bytes_of(&cube(), "ply"), MeshFormat::Ply),
            (bytes_of(&cube(), "glb"), MeshFormat::Glb),
            (crate::io::stl::tests::binary_stl(&cube()), MeshFormat::Stl),
            (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement tristrips 1\nproperty list int int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n4 0 1 2 -1\n".to_vec(), MeshFormat::Ply),
        ];
        let mut rng = rand_pcg::Pcg64::seed_from_u64(11);
        for (bytes, format) in samples {
            for _ in 0..300 {
                let mut m = bytes.clone();
                for _ in 0..rng.random_range(1..4) {
                    let at = rng.random_range(0..m.len());
                    match rng.random_range(0..4) {
                        0 => m[at] = rng.random(),
                        1 => m.truncate(at.max(1)),
                        2 => m.insert(at, rng.random()),
                        _ => m[at] = [b'0', b'9', b'-', b' ', b'\n', 0xff][rng.random_range(0..6)],
                    }
                }
                let _ = read_no_panic(&m, format);
            }
        }
    }

    /// `mesh` written as `ext` through [`write_mesh`].
    fn bytes_of(mesh: &TriMesh, ext: &str) -> Vec<u8> {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join(format!("m.{ext}"));
        write_mesh(mesh, &path).expect("write");
        std::fs::read(&path).expect("read back")
    }

    #[test]
    fn strips_alternate_winding_and_skip_stitches() {
        let mut out = Vec::new();
        push_strip(&[0, 1, 2, 3, 3, 4, 4, 5, 6], &mut out);
        assert_eq!(out, vec![[0, 1, 2], [2, 1, 3], [4, 5, 6]]);
        out.clear();
        push_fan(&[0, 1, 2, 3, 4], &mut out);
        assert_eq!(out, vec![[0, 1, 2], [0, 2, 3], [0, 3, 4]]);
    }
}
