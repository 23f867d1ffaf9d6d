//! Repair: any mesh → a closed, oriented surface ([`watertight`]), for inputs that are open,
//! non-manifold or self-intersecting. It comes before the encoder in the data flow and reuses the
//! decoder's marching cubes, so it stands between the two layers.

pub mod watertight;

pub use watertight::{Components, Watertight, WatertightOptions, WatertightStats, make_watertight};
