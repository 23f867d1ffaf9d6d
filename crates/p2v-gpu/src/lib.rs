//! # p2v-gpu: the pivot-voxel decoder on the GPU
//!
//! The decode stages of `p2v-core` as WGSL compute shaders run through wgpu on Vulkan: Mesa's
//! lavapipe (software) in tests and CI, discrete GPUs in production. Tokens go in, the same
//! watertight mesh as `p2v_core::decode::decode_with` comes out: same vertices in the same order,
//! same triangles, positions equal to `f32` rounding.
//!
//! ```text
//!  tokens ─▶ lift_tokens ─▶ lift_cells ─▶ average_field ─▶ crack_candidates ─┐
//!            (per token)    (per cell,     (per vertex,      (per cell)       │ host: growth
//!                            row-sorted)    a gather)                         ▼ rounds (CPU)
//!  mesh ◀── weld slabs ◀── mc_vertices ◀── mc_emit ◀── mc_classify ◀── lift_cells + field
//! ```
//!
//! Each stage is one file of `shaders/` (repository root) with a CPU twin of the same name in
//! `p2v-core` (`lift::lift_tokens`, `lift::lift_cells`, `field::average_field`,
//! `field::crack_candidates`, `mc::mc_classify`, `mc::mc_emit`, `mc::mc_vertices`, and
//! `mc::exclusive_scan`, the prefix sum between them). The CPU functions are the reference; the parity tests run
//! both on the real meshes.
//!
//! **Design choices**, each explained where it is made:
//! - no float atomics: the per-vertex mean is a gather (one invocation per vertex row merges
//!   the 4 sorted cell rows around it), and cells are sorted by counting them per row, then
//!   ranking each within its row ([`shaders`], `shaders/lift_cells.wgsl`);
//! - exact decisions: the few `f32` results that fall within a margin of a threshold are
//!   re-made on the host with the CPU functions ([`decode`](mod@decode));
//! - the labels (`p2v_core::decode::label`) are made on the host between the GPU passes, from
//!   the covered cells read back, with the CPU's function: the same fixes and grown cells, so
//!   the same closed mesh (the older crack rules' growth rounds run there too, from the
//!   device's candidates);
//! - inputs larger than one storage binding are cut into slabs of x-planes with a one-plane
//!   halo, welded on the host by grid-edge id.
//!
//! ```no_run
//! use p2v_core::{DecodeOptions, Stages, TokenSet};
//! use p2v_gpu::{Decoder, DeviceChoice};
//! # fn main() -> p2v_core::Result<()> {
//! let tokens = TokenSet::read("bunny.p2v".as_ref())?;
//! let (decoder, notice) = Decoder::open(DeviceChoice::Auto)?;
//! if let Some(notice) = notice {
//!     eprintln!("{notice}");
//! }
//! let decoded = decoder.decode(&tokens, &DecodeOptions::default(), &mut Stages::default())?;
//! println!("decoded on {}", decoder.device());
//! # let _ = decoded; Ok(()) }
//! ```
#![deny(missing_docs)]

pub mod decode;
pub mod device;
mod host;
pub mod shaders;

use std::str::FromStr;

use p2v_core::{DecodeOptions, Decoded, Stages};
use p2v_core::{Error, Result, TokenSet};

pub use decode::{GpuStats, TOKEN_MARGIN, VALUE_MARGIN_ULPS};
pub use device::{ADAPTER_ENV, AdapterDesc, AdapterKinds, Gpu};

/// Environment variable that turns a missing adapter in GPU tests from a skip into a failure
/// (`P2V_REQUIRE_GPU=1`; CI sets it).
pub const REQUIRE_GPU_ENV: &str = "P2V_REQUIRE_GPU";

/// The GPU that tests run on: any adapter, lavapipe included. `Ok(None)` when there is none
/// and [`REQUIRE_GPU_ENV`] is not `1` (the test then skips); an error when it is.
pub fn test_gpu() -> Result<Option<Gpu>> {
    let gpu = Gpu::open(AdapterKinds::Any)?;
    if gpu.is_none() && std::env::var(REQUIRE_GPU_ENV).is_ok_and(|v| v == "1") {
        return Err(Error::device(format!(
            "{REQUIRE_GPU_ENV}=1 but no Vulkan adapter exists (apt-get install \
             mesa-vulkan-drivers libvulkan1)"
        )));
    }
    Ok(gpu)
}

/// Where to decode: `--device auto|cpu|gpu`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DeviceChoice {
    /// A hardware GPU (or the adapter [`ADAPTER_ENV`] names) if there is one, else the CPU
    /// with a notice.
    #[default]
    Auto,
    /// The CPU decoder of `p2v-core`.
    Cpu,
    /// A GPU, software adapters included; an error when there is none.
    Gpu,
}

impl FromStr for DeviceChoice {
    type Err = Error;

    fn from_str(s: &str) -> Result<DeviceChoice> {
        match s {
            "auto" => Ok(DeviceChoice::Auto),
            "cpu" => Ok(DeviceChoice::Cpu),
            "gpu" => Ok(DeviceChoice::Gpu),
            _ => Err(Error::options(format!("unknown device {s:?}: use auto, cpu or gpu"))),
        }
    }
}

/// A decoder on the device a [`DeviceChoice`] picked.
pub enum Decoder {
    /// `p2v_core::decode::decode_with`.
    Cpu,
    /// [`decode::decode`] on this GPU.
    Gpu(Box<Gpu>),
}

impl Decoder {
    /// The decoder for `choice`, and for `Auto` without a usable GPU the one-line notice that
    /// it fell back to the CPU.
    pub fn open(choice: DeviceChoice) -> Result<(Decoder, Option<String>)> {
        match choice {
            DeviceChoice::Cpu => Ok((Decoder::Cpu, None)),
            DeviceChoice::Gpu => match Gpu::open(AdapterKinds::Any)? {
                Some(gpu) => Ok((Decoder::Gpu(Box::new(gpu)), None)),
                None => Err(Error::device(
                    "no usable Vulkan GPU adapter (install a driver, or mesa-vulkan-drivers for \
                     lavapipe)",
                )),
            },
            DeviceChoice::Auto => match Gpu::open(AdapterKinds::Hardware) {
                Ok(Some(gpu)) => Ok((Decoder::Gpu(Box::new(gpu)), None)),
                Ok(None) => Ok((
                    Decoder::Cpu,
                    Some("notice: no GPU adapter found; decoding on the CPU".into()),
                )),
                Err(e) => Ok((Decoder::Cpu, Some(format!("notice: {e}; decoding on the CPU")))),
            },
        }
    }

    /// What decodes: `cpu`, or the adapter.
    pub fn device(&self) -> String {
        match self {
            Decoder::Cpu => "cpu".into(),
            Decoder::Gpu(gpu) => gpu.adapter().to_string(),
        }
    }

    /// Decodes `tokens` as [`p2v_core::decode::decode_with`] does, on this decoder's device.
    pub fn decode(
        &self,
        tokens: &TokenSet,
        opts: &DecodeOptions,
        stages: &mut Stages<'_>,
    ) -> Result<Decoded> {
        match self {
            Decoder::Cpu => p2v_core::decode::decode_with(tokens, opts, stages),
            Decoder::Gpu(gpu) => decode::decode(gpu, tokens, opts, stages).map(|d| d.0),
        }
    }
}
