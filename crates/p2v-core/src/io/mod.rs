//! Mesh file formats: the only module that touches files of meshes.
