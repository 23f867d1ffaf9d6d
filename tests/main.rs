//! Integration tests of the library on the real meshes of `tests/data` (one test binary).

mod active_closest;
mod closure;
mod crossing;
mod decode_quality;
mod gpu_parity;
mod loading;
mod planes;
mod pyramid;
mod sign;
