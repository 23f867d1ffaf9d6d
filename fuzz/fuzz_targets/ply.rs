//! `read_mesh_bytes` as Ply on arbitrary bytes: an error or a valid mesh, never a panic;
//! cleaning and topology of an accepted mesh never panic either.
#![no_main]

use libfuzzer_sys::fuzz_target;
use p2v_core::io::{MeshFormat, read_mesh_bytes};

fuzz_target!(|data: &[u8]| {
    let Ok(mesh) = read_mesh_bytes(data, MeshFormat::Ply) else { return };
    mesh.validate().expect("readers return valid meshes");
    if let Ok((clean, _)) = mesh.clean() {
        let _ = clean.topology();
    }
});
