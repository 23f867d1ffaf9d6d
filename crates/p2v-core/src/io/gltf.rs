//! glTF 2.0, JSON (`.gltf`) and binary (`.glb`), through the `gltf` crate: the triangles of
//! every mesh instance in the scene, in the scene's world frame.
//!
//! The crate gives us the validated document; accessor data we read ourselves, because its
//! accessor iterators index and subtract unchecked on counts, offsets and strides taken from the
//! file, and would panic (or overflow) on malformed input.

use std::borrow::Cow;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use ::gltf::accessor::{DataType, Dimensions};
use ::gltf::buffer::{Source, View};
use ::gltf::json::validation::{Checked::Valid, USize64};
use ::gltf::json::{self, accessor::ComponentType, buffer::Target};
use ::gltf::mesh::Mode;
use ::gltf::scene::Transform;
use ::gltf::{Accessor, Document, Gltf, Node, Primitive, Semantic};
use glam::{DMat4, DQuat, DVec3, DVec4, Vec3};

use super::{ReadReport, finish, malformed, malformed_by, push_fan, push_strip, unsupported};
use crate::error::{Error, ErrorKind, Result};
use crate::geom::mesh::TriMesh;

/// Extensions that compress geometry beyond what we decode.
const COMPRESSION: [&str; 3] =
    ["KHR_draco_mesh_compression", "EXT_meshopt_compression", "KHR_meshopt_compression"];

/// Extensions that, when required, place geometry where we do not look.
const INSTANCING: &str = "EXT_mesh_gpu_instancing";

/// Everything gathered from the scene so far.
#[derive(Default)]
struct Geometry {
    positions: Vec<Vec3>,
    triangles: Vec<[u32; 3]>,
    /// Point and line primitives seen (and skipped).
    other_primitives: usize,
}

/// Reads glTF JSON or GLB (told apart by content). External buffer files are resolved in
/// `base`; without one, only embedded buffers can be read. Triangle lists, strips and fans of
/// the default scene (else the first scene, else every root node) are merged, each instance
/// transformed by its node's world matrix; mirroring transforms keep triangles outward.
pub(super) fn read(
    bytes: &[u8],
    base: Option<&Path>,
    label: &str,
    report: &mut ReadReport,
) -> Result<TriMesh> {
    check_glb_length(bytes, label)?;
    let Gltf { document, blob } = Gltf::from_slice_without_validation(bytes).map_err(|e| {
        if is_gltf_1(bytes) {
            unsupported(label, "glTF 1.0 is not supported (only glTF 2.0); convert the file to 2.0")
        } else {
            malformed_by(label, "not a valid glTF file", e)
        }
    })?;
    let mut root = document.into_json();
    let required = |name: &str| root.extensions_required.iter().any(|e| e == name);
    if let Some(ext) = COMPRESSION.into_iter().chain([INSTANCING]).find(|&e| required(e)) {
        return Err(unsupported(
            label,
            format!(
                "glTF requires extension {ext}, which is not supported; save the file without it"
            ),
        ));
    }
    let compressed = root.extensions_used.iter().any(|e| COMPRESSION.contains(&e.as_str()));
    // The remaining required extensions concern materials, textures, lights and the like, not
    // geometry; the gltf crate would reject those it does not know.
    root.extensions_required.clear();
    prepare_for_validation(&mut root, compressed, label)?;
    let doc = Document::from_json(root)
        .map_err(|e| malformed_by(label, "rejected by glTF validation", e))?;
    let buffers = load_buffers(&doc, blob, base, label)?;

    let roots: Vec<Node<'_>> = match doc.default_scene().or_else(|| doc.scenes().next()) {
        Some(scene) => scene.nodes().collect(),
        None => {
            let mut is_child = vec![false; doc.nodes().len()];
            doc.nodes().flat_map(|n| n.children()).for_each(|c| is_child[c.index()] = true);
            doc.nodes().filter(|n| !is_child[n.index()]).collect()
        }
    };
    let mut geometry = Geometry::default();
    let mut visited = vec![false; doc.nodes().len()];
    let mut stack: Vec<(Node<'_>, DMat4)> =
        roots.into_iter().rev().map(|n| (n, DMat4::IDENTITY)).collect();
    while let Some((node, parent)) = stack.pop() {
        // A node reached twice is on a cycle, which would never end, or in a subtree shared by
        // two parents, which the spec forbids.
        if std::mem::replace(&mut visited[node.index()], true) {
            return Err(malformed(
                label,
                format!("glTF node {} is reached twice; nodes must form trees", node.index()),
            ));
        }
        let world = parent * local_matrix(&node, label)?;
        if let Some(mesh) = node.mesh() {
            let context = Context { buffers: &buffers, label, mesh: mesh.index() };
            for primitive in mesh.primitives() {
                add_primitive(&primitive, &world, &context, &mut geometry)?;
            }
        }
        let children: Vec<Node<'_>> = node.children().collect();
        stack.extend(children.into_iter().rev().map(|c| (c, world)));
    }
    if geometry.triangles.is_empty() && geometry.other_primitives > 0 {
        return Err(unsupported(
            label,
            "no faces: the glTF scene has only point and line primitives (points or lines only)",
        ));
    }
    finish(geometry.positions, geometry.triangles, label, report)
}

/// Whether `bytes` are glTF 1.0: a GLB of container version 1, or JSON whose `asset.version`
/// starts with 1 or whose `meshes` are an object keyed by id (1.0's layout; 2.0 has arrays).
fn is_gltf_1(bytes: &[u8]) -> bool {
    if bytes.starts_with(b"glTF") {
        return bytes.get(4..8) == Some(&1u32.to_le_bytes()[..]);
    }
    let Ok(json) = serde_json::from_slice::<serde_json::Value>(bytes) else { return false };
    let version = json.pointer("/asset/version").and_then(|v| v.as_str());
    version.is_some_and(|v| v.starts_with('1')) || json.get("meshes").is_some_and(|m| m.is_object())
}

/// Rejects a GLB header whose declared length is below the header's own 12 bytes, which the
/// gltf crate subtracts unchecked.
fn check_glb_length(bytes: &[u8], label: &str) -> Result<()> {
    if !bytes.starts_with(b"glTF") {
        return Ok(());
    }
    match bytes.get(8..12) {
        Some(&[a, b, c, d]) if u32::from_le_bytes([a, b, c, d]) >= 12 => Ok(()),
        _ => Err(malformed(label, "GLB header is truncated or declares a length below 12 bytes")),
    }
}

/// Deals with what the gltf crate's validation gets wrong: it looks up each primitive's
/// POSITION accessor before checking the index, and panics on a bad one; it reports accessors
/// whose data a compression extension holds as merely missing; and it rejects POSITION
/// accessors without `min` and `max`, which many exporters omit and we never read.
fn prepare_for_validation(root: &mut json::Root, compressed: bool, label: &str) -> Result<()> {
    let without_data =
        root.accessors.iter().position(|a| a.buffer_view.is_none() && a.sparse.is_none());
    if let Some(a) = without_data.filter(|_| compressed) {
        return Err(unsupported(
            label,
            format!("glTF accessor {a} is compressed (Draco or meshopt), which is not supported"),
        ));
    }
    let count = root.accessors.len();
    for (m, mesh) in root.meshes.iter().enumerate() {
        for (p, primitive) in mesh.primitives.iter().enumerate() {
            let Some(a) = primitive.attributes.get(&Valid(json::mesh::Semantic::Positions)) else {
                continue;
            };
            let accessor = root.accessors.get_mut(a.value()).ok_or_else(|| {
                malformed(
                    label,
                    format!("glTF mesh {m} primitive {p} has POSITION accessor {a} of {count}"),
                )
            })?;
            let placeholder = || Some(json::Value::from(vec![0.0f32; 3]));
            accessor.min = accessor.min.take().or_else(placeholder);
            accessor.max = accessor.max.take().or_else(placeholder);
        }
    }
    Ok(())
}

/// The bytes of every buffer: the GLB binary chunk, `data:` URIs, or files next to the glTF.
fn load_buffers(
    doc: &Document,
    mut blob: Option<Vec<u8>>,
    base: Option<&Path>,
    label: &str,
) -> Result<Vec<Vec<u8>>> {
    let mut buffers = Vec::with_capacity(doc.buffers().len());
    for buffer in doc.buffers() {
        let i = buffer.index();
        let data = match buffer.source() {
            Source::Bin => blob.take().ok_or_else(|| {
                malformed(label, format!("glTF buffer {i} refers to a missing GLB binary chunk"))
            })?,
            Source::Uri(uri) if uri.starts_with("data:") => {
                ::gltf::buffer::Data::from_source(buffer.source(), None)
                    .map_err(|e| {
                        malformed_by(label, format!("glTF buffer {i} has a bad data URI"), e)
                    })?
                    .0
            }
            Source::Uri(uri) => read_external(uri, buffer.length(), base, label)?,
        };
        if data.len() < buffer.length() {
            return Err(malformed(
                label,
                format!(
                    "glTF buffer {i} holds {} bytes, not the declared {}",
                    data.len(),
                    buffer.length()
                ),
            ));
        }
        buffers.push(data);
    }
    Ok(buffers)
}

/// Reads at most `length` bytes of the buffer file `uri` (relative to `base`, or a `file:` URI).
fn read_external(uri: &str, length: usize, base: Option<&Path>, label: &str) -> Result<Vec<u8>> {
    let Some(base) = base else {
        return Err(unsupported(
            label,
            format!(
                "glTF buffer is the separate file '{uri}', which needs the glTF read from its path"
            ),
        ));
    };
    let bad_uri = || malformed(label, format!("glTF buffer URI '{uri}' is not a valid file URI"));
    let path = match uri.split_once(':') {
        None => base.join(percent_decode(uri).ok_or_else(bad_uri)?),
        Some(("file", rest)) => PathBuf::from(
            percent_decode(rest.strip_prefix("//").unwrap_or(rest)).ok_or_else(bad_uri)?,
        ),
        Some((scheme, _)) => {
            return Err(unsupported(
                label,
                format!("glTF buffer URI scheme '{scheme}:' is not supported"),
            ));
        }
    };
    let file = std::fs::File::open(&path).map_err(|e| Error::io(&path, e))?;
    let mut data = Vec::new();
    // The declared length bounds the read whatever the file turns out to be.
    file.take(length as u64).read_to_end(&mut data).map_err(|e| Error::io(&path, e))?;
    Ok(data)
}

/// Decodes the `%XX` escapes of a URI path; `None` for a bad escape or non-UTF-8 result.
fn percent_decode(uri: &str) -> Option<String> {
    let bytes = uri.as_bytes();
    let mut out = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while i < bytes.len() {
        if bytes[i] == b'%' {
            let hex = bytes.get(i + 1..i + 3).filter(|h| h.iter().all(u8::is_ascii_hexdigit))?;
            out.push(u8::from_str_radix(std::str::from_utf8(hex).ok()?, 16).ok()?);
            i += 3;
        } else {
            out.push(bytes[i]);
            i += 1;
        }
    }
    String::from_utf8(out).ok()
}

/// The node's local transform in `f64`.
fn local_matrix(node: &Node<'_>, label: &str) -> Result<DMat4> {
    Ok(match node.transform() {
        Transform::Matrix { matrix } => {
            DMat4::from_cols_array_2d(&matrix.map(|c| c.map(f64::from)))
        }
        Transform::Decomposed { translation, rotation, scale } => {
            let rotation = DQuat::from_array(rotation.map(f64::from));
            let length = rotation.length();
            // The spec asks for unit quaternions; normalize rounding drift, refuse the rest.
            if !(length.is_finite() && length > 0.0) {
                return Err(malformed(
                    label,
                    format!("glTF node {} has an invalid rotation", node.index()),
                ));
            }
            DMat4::from_scale_rotation_translation(
                DVec3::from_array(scale.map(f64::from)),
                rotation * length.recip(),
                DVec3::from_array(translation.map(f64::from)),
            )
        }
    })
}

/// What [`add_primitive`] needs besides the primitive.
struct Context<'a> {
    buffers: &'a [Vec<u8>],
    label: &'a str,
    /// Index of the primitive's mesh, for messages.
    mesh: usize,
}

/// Appends the triangles of `primitive`, transformed by `world`, to `geometry`.
fn add_primitive(
    primitive: &Primitive<'_>,
    world: &DMat4,
    cx: &Context<'_>,
    geometry: &mut Geometry,
) -> Result<()> {
    let label = cx.label;
    let mode = primitive.mode();
    if !matches!(mode, Mode::Triangles | Mode::TriangleStrip | Mode::TriangleFan) {
        geometry.other_primitives += 1;
        return Ok(());
    }
    let Some(accessor) = primitive.get(&Semantic::Positions) else { return Ok(()) };
    if (accessor.data_type(), accessor.dimensions()) != (DataType::F32, Dimensions::Vec3) {
        return Err(unsupported(
            label,
            format!(
                "glTF POSITION accessor {} holds {:?} {:?}; only float VEC3 positions are supported",
                accessor.index(),
                accessor.data_type(),
                accessor.dimensions()
            ),
        ));
    }
    let positions =
        read_accessor(&accessor, 12, cx, |b| Vec3::new(f32_at(b, 0), f32_at(b, 4), f32_at(b, 8)))?;
    let (base, n) = (geometry.positions.len(), positions.len());
    if u32::try_from(base + n).is_err() {
        return Err(Error::new(
            ErrorKind::ResourceLimit,
            format!("{label}: glTF scene has more than 2^32 vertices"),
        ));
    }
    let corners: Vec<u32> = match primitive.indices() {
        None => (0..n).map(|i| i as u32).collect(),
        Some(indices) => {
            let size = match (indices.data_type(), indices.dimensions()) {
                (DataType::U8, Dimensions::Scalar) => 1,
                (DataType::U16, Dimensions::Scalar) => 2,
                (DataType::U32, Dimensions::Scalar) => 4,
                (t, d) => {
                    return Err(malformed(
                        label,
                        format!("glTF index accessor {} holds {t:?} {d:?}", indices.index()),
                    ));
                }
            };
            read_accessor(&indices, size, cx, uint_le)?
        }
    };
    if let Some(bad) = corners.iter().find(|&&i| i as usize >= n) {
        return Err(malformed(
            label,
            format!(
                "glTF mesh {} primitive {} uses vertex {bad} of {n}",
                cx.mesh,
                primitive.index()
            ),
        ));
    }
    if *world == DMat4::IDENTITY {
        // Exactly the stored values (a product with the identity would turn -0.0 into 0.0).
        geometry.positions.extend_from_slice(&positions);
    } else {
        geometry.positions.extend(
            positions
                .iter()
                .map(|p| (*world * DVec4::from((p.as_dvec3(), 1.0))).truncate().as_vec3()),
        );
    }

    let first = geometry.triangles.len();
    match mode {
        Mode::TriangleStrip => push_strip(&corners, &mut geometry.triangles),
        Mode::TriangleFan => push_fan(&corners, &mut geometry.triangles),
        _ => geometry.triangles.extend(corners.chunks_exact(3).map(|t| [t[0], t[1], t[2]])),
    }
    // A mirroring transform turns counter-clockwise triangles clockwise.
    let mirrored = world.determinant() < 0.0;
    for t in &mut geometry.triangles[first..] {
        *t = t.map(|i| i + base as u32);
        if mirrored {
            t.swap(1, 2);
        }
    }
    Ok(())
}

/// The `f32` at byte `at` of `b`, little-endian.
fn f32_at(b: &[u8], at: usize) -> f32 {
    f32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

/// An unsigned little-endian integer of 1, 2 or 4 bytes. Other sizes never reach here; they
/// map to an index no mesh has, so they would surface as an out-of-range error.
fn uint_le(b: &[u8]) -> u32 {
    match *b {
        [x] => u32::from(x),
        [x, y] => u32::from(u16::from_le_bytes([x, y])),
        [x, y, z, w] => u32::from_le_bytes([x, y, z, w]),
        _ => u32::MAX,
    }
}

/// The elements of `accessor`, `size` bytes each, decoded by `decode`, with its sparse
/// substitutions applied.
fn read_accessor<T: Copy + Default>(
    accessor: &Accessor<'_>,
    size: usize,
    cx: &Context<'_>,
    decode: impl Fn(&[u8]) -> T,
) -> Result<Vec<T>> {
    let (label, i, count) = (cx.label, accessor.index(), accessor.count());
    let sparse = accessor.sparse();
    let mut values: Vec<T> = match accessor.view() {
        Some(view) => elements(&view, accessor.offset(), count, size, cx)?.map(&decode).collect(),
        None if sparse.is_some() => {
            // Zeros as the base: no data bounds the count, so the file's size does.
            let total: usize = cx.buffers.iter().map(Vec::len).sum();
            if count > total {
                return Err(malformed(
                    label,
                    format!(
                        "glTF accessor {i} claims {count} elements in a file of {total} data bytes"
                    ),
                ));
            }
            vec![T::default(); count]
        }
        None => return Err(malformed(label, format!("glTF accessor {i} has no data"))),
    };
    if let Some(sparse) = sparse {
        let (indices, substitutes) = (sparse.indices(), sparse.values());
        let at = elements(
            &indices.view(),
            indices.offset(),
            sparse.count(),
            indices.index_type().size(),
            cx,
        )?;
        let new = elements(&substitutes.view(), substitutes.offset(), sparse.count(), size, cx)?;
        for (at, new) in at.zip(new) {
            let at = uint_le(at);
            let slot = values.get_mut(at as usize).ok_or_else(|| {
                malformed(
                    label,
                    format!("glTF sparse accessor {i} replaces element {at} of {count}"),
                )
            })?;
            *slot = decode(new);
        }
    }
    Ok(values)
}

/// The `count` elements of `size` bytes that start `offset` bytes into `view`, checked to lie
/// inside the view and the view inside its buffer.
fn elements<'b>(
    view: &View<'_>,
    offset: usize,
    count: usize,
    size: usize,
    cx: &Context<'b>,
) -> Result<impl Iterator<Item = &'b [u8]> + use<'b>> {
    let stride = view.stride().unwrap_or(size);
    let bad = |what: &str| malformed(cx.label, format!("glTF buffer view {} {what}", view.index()));
    if stride < size {
        return Err(bad("has a stride smaller than its elements"));
    }
    let data = cx
        .buffers
        .get(view.buffer().index())
        .and_then(|b| b.get(view.offset()..view.offset().checked_add(view.length())?))
        .ok_or_else(|| bad("lies outside its buffer"))?;
    let end = match count.checked_sub(1) {
        None => Some(offset),
        Some(last) => last
            .checked_mul(stride)
            .and_then(|x| x.checked_add(size))
            .and_then(|x| x.checked_add(offset)),
    };
    let bytes = end
        .and_then(|end| data.get(offset..end))
        .ok_or_else(|| bad("is too short for its accessor"))?;
    Ok(bytes.chunks(stride).map(move |c| &c[..size]))
}

/// Writes `mesh` as GLB: one buffer (positions, then `u32` triangle corners, then the optional
/// per-vertex RGBA `colors` as normalized bytes, `COLOR_0`), one mesh with one triangle
/// primitive, one node without a transform, one scene.
pub(super) fn write_glb(
    mesh: &TriMesh,
    colors: Option<&[[u8; 4]]>,
    w: &mut dyn Write,
    path: &Path,
) -> Result<()> {
    let label = path.display().to_string();
    let mut bin = Vec::with_capacity(12 * (mesh.positions.len() + mesh.triangles.len()));
    bin.extend(mesh.positions.iter().flat_map(|p| p.to_array()).flat_map(f32::to_le_bytes));
    let positions_len = bin.len();
    bin.extend(mesh.triangles.iter().flatten().flat_map(|i| i.to_le_bytes()));
    let indices_end = bin.len();
    if let Some(c) = colors {
        bin.extend(c.iter().flatten());
    }
    let (lo, hi) = mesh
        .positions
        .iter()
        .fold((Vec3::INFINITY, Vec3::NEG_INFINITY), |(lo, hi), &p| (lo.min(p), hi.max(p)));

    let mut root = json::Root::default();
    root.asset.generator = Some("p2voxel".into());
    let buffer = root.push(json::Buffer {
        byte_length: USize64::from(bin.len()),
        name: None,
        uri: None,
        extensions: Default::default(),
        extras: Default::default(),
    });
    let mut view = |offset: usize, length: usize, target| {
        root.push(json::buffer::View {
            buffer,
            byte_length: USize64::from(length),
            byte_offset: Some(USize64::from(offset)),
            byte_stride: None,
            name: None,
            target: Some(Valid(target)),
            extensions: Default::default(),
            extras: Default::default(),
        })
    };
    let positions_view = view(0, positions_len, Target::ArrayBuffer);
    let indices_view = view(positions_len, indices_end - positions_len, Target::ElementArrayBuffer);
    let colors_view =
        colors.map(|_| view(indices_end, bin.len() - indices_end, Target::ArrayBuffer));
    let accessor =
        |view, count: usize, component, type_, bounds: Option<[Vec3; 2]>| json::Accessor {
            buffer_view: Some(view),
            byte_offset: None,
            count: USize64::from(count),
            component_type: Valid(json::accessor::GenericComponentType(component)),
            type_: Valid(type_),
            min: bounds.map(|[lo, _]| json::Value::from(lo.to_array().to_vec())),
            max: bounds.map(|[_, hi]| json::Value::from(hi.to_array().to_vec())),
            name: None,
            normalized: component == ComponentType::U8,
            sparse: None,
            extensions: Default::default(),
            extras: Default::default(),
        };
    let positions = root.push(accessor(
        positions_view,
        mesh.positions.len(),
        ComponentType::F32,
        json::accessor::Type::Vec3,
        Some([lo, hi]),
    ));
    let indices = root.push(accessor(
        indices_view,
        3 * mesh.triangles.len(),
        ComponentType::U32,
        json::accessor::Type::Scalar,
        None,
    ));
    let mut attributes =
        std::collections::BTreeMap::from([(Valid(json::mesh::Semantic::Positions), positions)]);
    if let Some(view) = colors_view {
        let colors = root.push(accessor(
            view,
            mesh.positions.len(),
            ComponentType::U8,
            json::accessor::Type::Vec4,
            None,
        ));
        attributes.insert(Valid(json::mesh::Semantic::Colors(0)), colors);
    }
    let primitive = json::mesh::Primitive {
        attributes,
        indices: Some(indices),
        material: None,
        mode: Valid(Mode::Triangles),
        targets: None,
        extensions: Default::default(),
        extras: Default::default(),
    };
    let mesh_index = root.push(json::Mesh {
        primitives: vec![primitive],
        name: None,
        weights: None,
        extensions: Default::default(),
        extras: Default::default(),
    });
    let node = root.push(json::Node { mesh: Some(mesh_index), ..Default::default() });
    let scene = root.push(json::Scene {
        nodes: vec![node],
        name: None,
        extensions: Default::default(),
        extras: Default::default(),
    });
    root.scene = Some(scene);

    let json = json::serialize::to_vec(&root).map_err(|e| {
        Error::with_source(ErrorKind::Io, format!("{label}: cannot encode glTF JSON: {e}"), e)
    })?;
    let length = 12 + 8 + json.len().next_multiple_of(4) + 8 + bin.len().next_multiple_of(4);
    let length = u32::try_from(length)
        .map_err(|_| unsupported(&label, "mesh too large for GLB (over 4 GiB)"))?;
    let glb = ::gltf::binary::Glb {
        header: ::gltf::binary::Header { magic: *b"glTF", version: 2, length },
        json: Cow::Owned(json),
        bin: Some(Cow::Owned(bin)),
    };
    glb.to_writer(w).map_err(|e| match e {
        ::gltf::Error::Io(e) => Error::io(path, e),
        e => Error::new(ErrorKind::Io, format!("{label}: cannot write GLB: {e}")),
    })
}

#[cfg(test)]
mod tests {
    use super::super::tests::{cube, read_no_panic};
    use super::super::{MeshFormat, read_mesh, write_mesh};
    use super::*;

    /// The GLB of the unit cube, with its JSON edited by `edit`.
    fn edited_cube(edit: impl FnOnce(&mut json::Root)) -> Vec<u8> {
        let mut bytes = Vec::new();
        write_glb(&cube(), None, &mut bytes, Path::new("cube.glb")).expect("write cube");
        let glb = ::gltf::binary::Glb::from_slice(&bytes).expect("own GLB");
        let mut root: json::Root = json::deserialize::from_slice(&glb.json).expect("own JSON");
        edit(&mut root);
        let json = json::serialize::to_vec(&root).expect("JSON");
        let bin = glb.bin.expect("binary chunk").into_owned();
        let length = (20 + json.len().next_multiple_of(4) + 8 + bin.len()) as u32;
        ::gltf::binary::Glb {
            header: ::gltf::binary::Header { magic: *b"glTF", version: 2, length },
            json: Cow::Owned(json),
            bin: Some(Cow::Owned(bin)),
        }
        .to_vec()
        .expect("GLB")
    }

    #[test]
    fn node_transforms_compose_and_mirrors_keep_winding() {
        let bytes = edited_cube(|root| {
            root.nodes[0].translation = Some([10.0, 0.0, 0.0]);
            root.nodes.push(json::Node {
                scale: Some([-2.0, 2.0, 2.0]),
                children: Some(vec![json::Index::new(0)]),
                ..Default::default()
            });
            root.scenes[0].nodes = vec![json::Index::new(1)];
        });
        let mesh = read_no_panic(&bytes, MeshFormat::Glb).expect("transformed cube");
        let (lo, hi) = mesh.bounds();
        assert_eq!((lo, hi), (Vec3::new(-22.0, 0.0, 0.0), Vec3::new(-20.0, 2.0, 2.0)));
        assert!(mesh.signed_volume() > 7.99, "volume {}", mesh.signed_volume());
    }

    #[test]
    fn strips_fans_points_and_cycles() {
        let strip = edited_cube(|root| {
            root.meshes[0].primitives[0].mode = Valid(Mode::TriangleStrip);
        });
        assert!(read_no_panic(&strip, MeshFormat::Glb).is_ok());
        let fan = edited_cube(|root| root.meshes[0].primitives[0].mode = Valid(Mode::TriangleFan));
        assert!(read_no_panic(&fan, MeshFormat::Glb).is_ok());

        let points = edited_cube(|root| root.meshes[0].primitives[0].mode = Valid(Mode::Points));
        let e = read_no_panic(&points, MeshFormat::Glb).expect_err("points");
        assert_eq!(e.kind(), ErrorKind::Unsupported);

        let cycle = edited_cube(|root| root.nodes[0].children = Some(vec![json::Index::new(0)]));
        let e = read_no_panic(&cycle, MeshFormat::Glb).expect_err("cycle");
        assert_eq!(e.kind(), ErrorKind::MeshFormat);
    }

    #[test]
    fn gltf_1_is_refused_with_its_version() {
        let json = br#"{"asset":{"version":"1.0"},"meshes":{"m":{"primitives":[]}}}"#;
        let mut glb = b"glTF".to_vec();
        glb.extend_from_slice(&1u32.to_le_bytes());
        glb.extend_from_slice(&40u32.to_le_bytes());
        glb.extend_from_slice(&20u32.to_le_bytes());
        glb.extend_from_slice(&0u32.to_le_bytes());
        glb.extend_from_slice(b"{\"asset\":{}}        ");
        for (bytes, format) in [(&json[..], MeshFormat::Gltf), (&glb[..], MeshFormat::Glb)] {
            let e = read_no_panic(bytes, format).expect_err("glTF 1.0");
            assert_eq!(e.kind(), ErrorKind::Unsupported, "{e}");
            assert!(e.to_string().contains("glTF 1.0 is not supported"), "{e}");
            assert!(!e.to_string().contains('\n'), "{e}");
        }
    }

    #[test]
    fn compression_is_unsupported() {
        let draco = br#"{"asset":{"version":"2.0"},"extensionsUsed":["KHR_draco_mesh_compression"],
            "extensionsRequired":["KHR_draco_mesh_compression"]}"#;
        let e = read_no_panic(draco, MeshFormat::Gltf).expect_err("draco");
        assert_eq!(e.kind(), ErrorKind::Unsupported);
        assert!(e.to_string().contains("KHR_draco_mesh_compression"), "{e}");

        let meshopt = edited_cube(|root| {
            root.extensions_used.push("EXT_meshopt_compression".into());
            root.accessors[0].buffer_view = None;
        });
        let e = read_no_panic(&meshopt, MeshFormat::Glb).expect_err("meshopt");
        assert_eq!(e.kind(), ErrorKind::Unsupported, "{e}");
    }

    #[test]
    fn missing_position_bounds_are_tolerated() {
        let bytes =
            edited_cube(|root| (root.accessors[0].min, root.accessors[0].max) = (None, None));
        assert_eq!(read_no_panic(&bytes, MeshFormat::Glb).expect("no min/max"), cube());
    }

    #[test]
    fn bad_accessors_are_errors() {
        let cases: [fn(&mut json::Root); 6] = [
            |root| {
                let positions = Valid(json::mesh::Semantic::Positions);
                root.meshes[0].primitives[0].attributes.insert(positions, json::Index::new(99));
            },
            |root| root.accessors[0].count = USize64(u64::MAX),
            |root| root.accessors[1].count = USize64(0),
            |root| root.buffer_views[0].byte_offset = Some(USize64(u64::MAX)),
            |root| root.buffer_views[1].byte_stride = Some(json::buffer::Stride(1)),
            |root| root.buffers[0].byte_length = USize64(1 << 40),
        ];
        for edit in cases {
            let bytes = edited_cube(edit);
            read_no_panic(&bytes, MeshFormat::Glb).expect_err("bad accessor");
        }
        let short_header = b"glTF\x02\0\0\0\x04\0\0\0";
        read_no_panic(short_header, MeshFormat::Glb).expect_err("short GLB");
    }

    #[test]
    fn external_buffers_resolve_next_to_the_file() {
        let dir = tempfile::tempdir().expect("temp dir");
        let glb_path = dir.path().join("cube.glb");
        write_mesh(&cube(), &glb_path).expect("write");
        let glb_bytes = std::fs::read(&glb_path).expect("read");
        let glb = ::gltf::binary::Glb::from_slice(&glb_bytes).expect("own GLB");
        let mut root: json::Root = json::deserialize::from_slice(&glb.json).expect("JSON");
        root.buffers[0].uri = Some("cube%20data.bin".into());
        let gltf_path = dir.path().join("cube.gltf");
        std::fs::write(&gltf_path, json::serialize::to_vec(&root).expect("JSON")).expect("write");
        std::fs::write(dir.path().join("cube data.bin"), glb.bin.expect("bin")).expect("write");

        assert_eq!(read_mesh(&gltf_path).expect("external buffer"), cube());
        let json_bytes = std::fs::read(&gltf_path).expect("read");
        let e = read_no_panic(&json_bytes, MeshFormat::Gltf).expect_err("from memory");
        assert_eq!(e.kind(), ErrorKind::Unsupported);

        root.buffers[0].uri = Some("%FF%FE.bin".into());
        std::fs::write(&gltf_path, json::serialize::to_vec(&root).expect("JSON")).expect("write");
        assert_eq!(read_mesh(&gltf_path).expect_err("bad URI").kind(), ErrorKind::MeshFormat);
    }
}
