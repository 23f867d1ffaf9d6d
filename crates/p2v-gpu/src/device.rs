//! The GPU: adapter choice, the device with the limits checked up front, the compiled stages,
//! and the buffer, dispatch, scan and read-back helpers the decoder is written with.
//!
//! Adapters come from Vulkan only (lavapipe in tests, discrete and integrated GPUs on Linux).
//! [`ADAPTER_ENV`] names an adapter by a case-insensitive substring of its name; without it,
//! discrete GPUs are preferred, then integrated, virtual and, last, software ones (lavapipe).

use std::collections::HashMap;
use std::num::NonZeroU64;
use std::sync::{Arc, Mutex};

use p2v_core::{Error, Result};
use wgpu::util::DeviceExt;

use crate::shaders::{Params, SCAN_BLOCK, Stage, WORKGROUP};

/// Environment variable naming the adapter to use: a case-insensitive substring of its name
/// (e.g. `P2V_ADAPTER=llvmpipe`, `P2V_ADAPTER=4090`).
pub const ADAPTER_ENV: &str = "P2V_ADAPTER";

/// Storage buffers one stage binds at most (`average_field.wgsl`); adapters with fewer are
/// skipped.
const STORAGE_BUFFERS_NEEDED: u32 = 12;
/// Invocations of the scan's workgroups (`SCAN_WG` in `shaders/exclusive_scan.wgsl`).
const INVOCATIONS_NEEDED: u32 = 256;
/// Most workgroups per dispatch dimension that WebGPU guarantees.
const MAX_GROUPS_PER_DIMENSION: u32 = 65_535;

/// Whether a hardware GPU may be there: on Linux, whether `/dev` has a node that a hardware
/// Vulkan driver opens ([`gpu_device_nodes`]); elsewhere always.
///
/// Why: enumerating Vulkan adapters loads every installed driver, and on a machine with
/// Mesa's drivers but no GPU (servers, CI) that finds lavapipe alone, which
/// [`AdapterKinds::Hardware`] refuses, after loading LLVM for it: measured on igea's pivot-512
/// decode, 20–30 ms and 52 MB of the peak memory (248 against 196 MB), and two
/// `XDG_RUNTIME_DIR` complaints of the drivers on stderr where that variable is not set.
fn may_have_hardware_gpu() -> bool {
    cfg!(not(target_os = "linux")) || gpu_device_nodes(std::path::Path::new("/dev"))
}

/// Whether the device directory `dev` holds a DRM render node (`dri/renderD*`: every Mesa
/// hardware driver, AMD's and Intel's, and NVIDIA's with `nvidia-drm`), NVIDIA's own nodes
/// (`nvidia*`) or WSL's GPU (`dxg`).
fn gpu_device_nodes(dev: &std::path::Path) -> bool {
    let any_named = |dir: std::path::PathBuf, prefix: &str| {
        std::fs::read_dir(dir).is_ok_and(|entries| {
            entries.flatten().any(|e| e.file_name().to_string_lossy().starts_with(prefix))
        })
    };
    any_named(dev.join("dri"), "renderD")
        || any_named(dev.to_path_buf(), "nvidia")
        || dev.join("dxg").exists()
}

/// Which kinds of adapter a caller accepts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AdapterKinds {
    /// Hardware GPUs only (discrete, integrated, virtual): what `--device auto` uses, since a
    /// software rasterizer is slower than the CPU decoder.
    Hardware,
    /// Any adapter, software ones (lavapipe) included.
    Any,
}

/// What ran a decode: the adapter's name, driver and kind.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct AdapterDesc {
    /// Adapter name, e.g. `llvmpipe (LLVM 15.0.6, 256 bits)`.
    pub name: String,
    /// Driver name and version.
    pub driver: String,
    /// Graphics backend, e.g. `vulkan`.
    pub backend: String,
    /// `discrete`, `integrated`, `virtual`, `software` or `other`.
    pub kind: String,
}

impl std::fmt::Display for AdapterDesc {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} ({}, {}", self.name, self.kind, self.backend)?;
        if !self.driver.is_empty() {
            write!(f, ", {}", self.driver)?;
        }
        write!(f, ")")
    }
}

/// One compiled stage file: its bind group layout (every binding of the file) and a pipeline
/// per entry point.
struct Compiled {
    layout: wgpu::BindGroupLayout,
    bindings: Vec<u32>,
    pipelines: HashMap<String, wgpu::ComputePipeline>,
}

/// A GPU device ready to run the decoder's stages.
pub struct Gpu {
    pub(crate) device: wgpu::Device,
    pub(crate) queue: wgpu::Queue,
    desc: AdapterDesc,
    limits: wgpu::Limits,
    binding_limit: u64,
    stages: HashMap<Stage, Compiled>,
    dummies: Vec<wgpu::Buffer>,
    errors: Arc<Mutex<Vec<String>>>,
}

impl Gpu {
    /// Opens the adapter named by [`ADAPTER_ENV`] if set, else the best one of `kinds`.
    /// `Ok(None)` when there is no such adapter; an error when one exists but cannot be used.
    pub fn open(kinds: AdapterKinds) -> Result<Option<Gpu>> {
        let named = std::env::var(ADAPTER_ENV).ok().filter(|s| !s.trim().is_empty());
        if kinds == AdapterKinds::Hardware && named.is_none() && !may_have_hardware_gpu() {
            return Ok(None);
        }
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor {
            backends: wgpu::Backends::VULKAN,
            ..wgpu::InstanceDescriptor::new_without_display_handle()
        });
        let adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::VULKAN));
        let mut candidates: Vec<(u32, wgpu::Adapter)> = adapters
            .into_iter()
            .filter_map(|a| {
                let info = a.get_info();
                let rank = match info.device_type {
                    wgpu::DeviceType::DiscreteGpu => 0,
                    wgpu::DeviceType::IntegratedGpu => 1,
                    wgpu::DeviceType::VirtualGpu => 2,
                    wgpu::DeviceType::Cpu => 3,
                    wgpu::DeviceType::Other => 4,
                };
                let wanted = match &named {
                    Some(n) => info.name.to_lowercase().contains(&n.trim().to_lowercase()),
                    None => kinds == AdapterKinds::Any || rank < 3,
                };
                let limits = a.limits();
                let able = limits.max_storage_buffers_per_shader_stage >= STORAGE_BUFFERS_NEEDED
                    && limits.max_compute_invocations_per_workgroup >= INVOCATIONS_NEEDED
                    && limits.max_compute_workgroup_size_x >= INVOCATIONS_NEEDED
                    && a.get_downlevel_capabilities()
                        .flags
                        .contains(wgpu::DownlevelFlags::COMPUTE_SHADERS);
                (wanted && able).then_some((rank, a))
            })
            .collect();
        candidates.sort_by_key(|c| c.0);
        let Some((_, adapter)) = candidates.into_iter().next() else {
            return match named {
                Some(n) => Err(Error::device(format!(
                    "no usable Vulkan adapter matches {ADAPTER_ENV}={n:?}"
                ))),
                None => Ok(None),
            };
        };
        Gpu::from_adapter(adapter).map(Some)
    }

    fn from_adapter(adapter: wgpu::Adapter) -> Result<Gpu> {
        let info = adapter.get_info();
        let desc = AdapterDesc {
            name: info.name.clone(),
            driver: [info.driver.as_str(), info.driver_info.as_str()]
                .iter()
                .filter(|s| !s.is_empty())
                .copied()
                .collect::<Vec<_>>()
                .join(" "),
            backend: info.backend.to_string(),
            kind: match info.device_type {
                wgpu::DeviceType::DiscreteGpu => "discrete",
                wgpu::DeviceType::IntegratedGpu => "integrated",
                wgpu::DeviceType::VirtualGpu => "virtual",
                wgpu::DeviceType::Cpu => "software",
                wgpu::DeviceType::Other => "other",
            }
            .into(),
        };
        // Everything the adapter offers: the binding and buffer sizes set how big a slab can be.
        let limits = adapter.limits();
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("p2v"),
            required_features: wgpu::Features::empty(),
            required_limits: limits.clone(),
            ..Default::default()
        }))
        .map_err(|e| Error::device(format!("cannot open {}: {e}", desc.name)))?;
        let errors: Arc<Mutex<Vec<String>>> = Arc::default();
        let sink = errors.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            if let Ok(mut v) = sink.lock() {
                v.push(e.to_string());
            }
        }));
        let mut stages = HashMap::new();
        for stage in Stage::ALL {
            stages.insert(stage, compile(&device, stage)?);
        }
        let dummies = (0..16)
            .map(|i| {
                device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some(&format!("unused binding {i}")),
                    size: 256,
                    usage: wgpu::BufferUsages::STORAGE,
                    mapped_at_creation: false,
                })
            })
            .collect();
        let binding_limit = limits.max_storage_buffer_binding_size.min(limits.max_buffer_size);
        let gpu = Gpu { device, queue, desc, limits, binding_limit, stages, dummies, errors };
        gpu.check()?;
        Ok(gpu)
    }

    /// The adapter this device runs on.
    pub fn adapter(&self) -> &AdapterDesc {
        &self.desc
    }

    /// Bytes one storage binding may hold: the slab planner's budget per buffer.
    pub fn binding_limit(&self) -> u64 {
        self.binding_limit
    }

    /// Plans slabs for at most `bytes` per storage binding (at most the adapter's own limit):
    /// smaller budgets force more slabs, which the tests use to exercise the seams.
    pub fn set_binding_limit(&mut self, bytes: u64) {
        let own = self.limits.max_storage_buffer_binding_size.min(self.limits.max_buffer_size);
        self.binding_limit = bytes.clamp(1 << 16, own);
    }

    /// Most bytes of one buffer.
    pub(crate) fn max_buffer_size(&self) -> u64 {
        self.limits.max_buffer_size
    }

    /// Fails with the first device error reported since the last check.
    pub(crate) fn check(&self) -> Result<()> {
        let mut errors = self.errors.lock().map_err(|_| Error::device("error log poisoned"))?;
        match errors.drain(..).next() {
            Some(e) => Err(Error::device(format!("{}: {e}", self.desc.name))),
            None => Ok(()),
        }
    }

    /// A zeroed storage buffer of at least `bytes` bytes (at least 16, a multiple of 4).
    pub(crate) fn buffer(&self, label: &str, bytes: u64) -> Result<wgpu::Buffer> {
        let size = bytes.max(16).next_multiple_of(4);
        if size > self.max_buffer_size() {
            return Err(Error::new(
                p2v_core::ErrorKind::ResourceLimit,
                format!(
                    "{label}: {size} bytes exceed the largest buffer of {} ({} bytes)",
                    self.desc.name,
                    self.max_buffer_size()
                ),
            ));
        }
        Ok(self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size,
            usage: wgpu::BufferUsages::STORAGE
                | wgpu::BufferUsages::COPY_SRC
                | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        }))
    }

    /// A storage buffer holding `data` (16 zero bytes when `data` is empty).
    pub(crate) fn upload(&self, label: &str, data: &[u8]) -> Result<wgpu::Buffer> {
        if data.len() as u64 > self.max_buffer_size() {
            return self.buffer(label, data.len() as u64);
        }
        let zeros = [0u8; 16];
        let contents = if data.is_empty() { &zeros[..] } else { data };
        Ok(self.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some(label),
            contents,
            usage: wgpu::BufferUsages::STORAGE
                | wgpu::BufferUsages::COPY_SRC
                | wgpu::BufferUsages::COPY_DST,
        }))
    }

    /// A command encoder.
    pub(crate) fn encoder(&self) -> wgpu::CommandEncoder {
        self.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None })
    }

    /// Submits `encoder` and waits until the device is idle.
    pub(crate) fn finish(&self, encoder: wgpu::CommandEncoder) -> Result<()> {
        self.queue.submit([encoder.finish()]);
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| Error::device(format!("{}: {e}", self.desc.name)))?;
        self.check()
    }

    /// Runs entry point `entry` of stage file `stage` over `items` items with `params` (its
    /// `count` set to `items`); `bindings` gives (binding, buffer, byte range) for the
    /// file's storage bindings, unused ones get a placeholder.
    pub(crate) fn dispatch(
        &self,
        encoder: &mut wgpu::CommandEncoder,
        stage: Stage,
        entry: &str,
        params: Params,
        items: u32,
        bindings: &[Bind<'_>],
    ) -> Result<()> {
        if items == 0 {
            return Ok(());
        }
        let groups = items.div_ceil(WORKGROUP);
        self.dispatch_groups(encoder, stage, entry, params, items, groups, bindings)
    }

    #[expect(clippy::too_many_arguments, reason = "one call per dispatch, all named")]
    fn dispatch_groups(
        &self,
        encoder: &mut wgpu::CommandEncoder,
        stage: Stage,
        entry: &str,
        params: Params,
        items: u32,
        groups: u32,
        bindings: &[Bind<'_>],
    ) -> Result<()> {
        let compiled = self
            .stages
            .get(&stage)
            .ok_or_else(|| Error::device(format!("no stage {}", stage.file())))?;
        let pipeline = compiled
            .pipelines
            .get(entry)
            .ok_or_else(|| Error::device(format!("no entry point {entry} in {}", stage.file())))?;
        let params = Params { count: items, ..params };
        let uniform = self.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("params"),
            contents: bytemuck::bytes_of(&params),
            usage: wgpu::BufferUsages::UNIFORM,
        });
        let mut entries =
            vec![wgpu::BindGroupEntry { binding: 0, resource: uniform.as_entire_binding() }];
        for &slot in compiled.bindings.iter().filter(|&&b| b != 0) {
            let resource = match bindings.iter().find(|b| b.slot == slot) {
                Some(b) => wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: b.buffer,
                    offset: b.offset,
                    size: b.size.and_then(NonZeroU64::new),
                }),
                None => self.dummies[slot as usize % self.dummies.len()].as_entire_binding(),
            };
            entries.push(wgpu::BindGroupEntry { binding: slot, resource });
        }
        let group = self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(entry),
            layout: &compiled.layout,
            entries: &entries,
        });
        let x = groups.min(MAX_GROUPS_PER_DIMENSION);
        let y = groups.div_ceil(x);
        if y > MAX_GROUPS_PER_DIMENSION {
            return Err(Error::new(
                p2v_core::ErrorKind::ResourceLimit,
                format!("{entry}: {items} items are too many for one dispatch"),
            ));
        }
        let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some(entry),
            timestamp_writes: None,
        });
        pass.set_pipeline(pipeline);
        pass.set_bind_group(0, &group, &[]);
        pass.dispatch_workgroups(x, y, 1);
        Ok(())
    }

    /// Scans the first `items` words of `buffer` in place into their exclusive prefix sums
    /// (`shaders/exclusive_scan.wgsl`, CPU twin `p2v_core::decode::mc::exclusive_scan`); with a zero
    /// after the counts, that word becomes their total.
    pub(crate) fn exclusive_scan(
        &self,
        encoder: &mut wgpu::CommandEncoder,
        buffer: &wgpu::Buffer,
        items: u32,
    ) -> Result<()> {
        let blocks = items.div_ceil(SCAN_BLOCK);
        let sums = self.buffer("scan sums", u64::from(blocks + 1) * 4)?;
        let params = Params::default();
        let bind = [Bind::whole(1, buffer), Bind::whole(2, &sums)];
        self.dispatch_groups(
            encoder,
            Stage::ExclusiveScan,
            "scan_blocks",
            params,
            items,
            blocks,
            &bind,
        )?;
        if blocks > 1 {
            self.exclusive_scan(encoder, &sums, blocks)?;
            self.dispatch_groups(
                encoder,
                Stage::ExclusiveScan,
                "add_sums",
                params,
                items,
                blocks,
                &bind,
            )?;
        }
        Ok(())
    }

    /// Reads `bytes` bytes of `buffer` from byte `offset` (both multiples of 4).
    pub(crate) fn read(&self, buffer: &wgpu::Buffer, offset: u64, bytes: u64) -> Result<Vec<u8>> {
        if bytes == 0 {
            return Ok(Vec::new());
        }
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("read back"),
            size: bytes,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut encoder = self.encoder();
        encoder.copy_buffer_to_buffer(buffer, offset, &staging, 0, bytes);
        self.finish(encoder)?;
        self.map(&staging)
    }

    /// Reads single words: word `index` of each buffer.
    pub(crate) fn read_words(&self, words: &[(&wgpu::Buffer, u64)]) -> Result<Vec<u32>> {
        if words.is_empty() {
            return Ok(Vec::new());
        }
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("read words"),
            size: 4 * words.len() as u64,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut encoder = self.encoder();
        for (i, (buffer, index)) in words.iter().enumerate() {
            encoder.copy_buffer_to_buffer(buffer, 4 * index, &staging, 4 * i as u64, 4);
        }
        self.finish(encoder)?;
        Ok(bytemuck::pod_collect_to_vec(&self.map(&staging)?))
    }

    fn map(&self, staging: &wgpu::Buffer) -> Result<Vec<u8>> {
        let (tx, rx) = std::sync::mpsc::channel();
        staging.slice(..).map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| Error::device(format!("{}: {e}", self.desc.name)))?;
        rx.recv()
            .map_err(|_| Error::device("read back never finished"))?
            .map_err(|e| Error::device(format!("cannot read back: {e}")))?;
        let data = staging
            .slice(..)
            .get_mapped_range()
            .map_err(|e| Error::device(format!("cannot read back: {e}")))?
            .to_vec();
        staging.unmap();
        self.check()?;
        Ok(data)
    }
}

/// One storage binding of a dispatch: binding number, buffer and byte range (`size: None`:
/// to the end).
#[derive(Clone, Copy)]
pub(crate) struct Bind<'a> {
    pub slot: u32,
    pub buffer: &'a wgpu::Buffer,
    pub offset: u64,
    pub size: Option<u64>,
}

impl<'a> Bind<'a> {
    /// The whole of `buffer` at `slot`.
    pub fn whole(slot: u32, buffer: &'a wgpu::Buffer) -> Self {
        Bind { slot, buffer, offset: 0, size: None }
    }

    /// Bytes `offset..offset + size` of `buffer` at `slot`.
    pub fn range(slot: u32, buffer: &'a wgpu::Buffer, offset: u64, size: u64) -> Self {
        Bind { slot, buffer, offset, size: Some(size) }
    }
}

/// Compiles stage file `name`: its layout from the bindings naga finds in it, one pipeline per
/// entry point.
fn compile(device: &wgpu::Device, stage: Stage) -> Result<Compiled> {
    let (name, source) = (stage.file(), stage.source());
    let module = naga::front::wgsl::parse_str(&source)
        .map_err(|e| Error::device(format!("{name}: {}", e.emit_to_string(&source))))?;
    let mut entries = Vec::new();
    for (_, var) in module.global_variables.iter() {
        let Some(binding) = &var.binding else { continue };
        let ty = match var.space {
            naga::AddressSpace::Uniform => wgpu::BufferBindingType::Uniform,
            naga::AddressSpace::Storage { access } => wgpu::BufferBindingType::Storage {
                read_only: !access.contains(naga::StorageAccess::STORE),
            },
            _ => continue,
        };
        entries.push(wgpu::BindGroupLayoutEntry {
            binding: binding.binding,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer { ty, has_dynamic_offset: false, min_binding_size: None },
            count: None,
        });
    }
    entries.sort_by_key(|e| e.binding);
    let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
        label: Some(name),
        entries: &entries,
    });
    let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
        label: Some(name),
        bind_group_layouts: &[Some(&layout)],
        immediate_size: 0,
    });
    let shader = device.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some(name),
        source: wgpu::ShaderSource::Wgsl(source.as_str().into()),
    });
    let pipelines = module
        .entry_points
        .iter()
        .map(|ep| {
            let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(&ep.name),
                layout: Some(&pipeline_layout),
                module: &shader,
                entry_point: Some(&ep.name),
                compilation_options: Default::default(),
                cache: None,
            });
            (ep.name.clone(), pipeline)
        })
        .collect();
    Ok(Compiled { layout, bindings: entries.iter().map(|e| e.binding).collect(), pipelines })
}

#[cfg(test)]
mod tests {
    /// Render nodes, NVIDIA's nodes and WSL's GPU count; a card node without a render node,
    /// other devices and a missing directory do not.
    #[test]
    fn gpu_device_nodes_are_told_by_name() {
        let dev = tempfile::tempdir().expect("temp dir");
        let touch = |path: &str| {
            let path = dev.path().join(path);
            std::fs::create_dir_all(path.parent().expect("parent")).expect("dir");
            std::fs::write(path, b"").expect("node");
        };
        assert!(!super::gpu_device_nodes(&dev.path().join("missing")));
        touch("null");
        touch("dri/card0");
        touch("nvme0");
        assert!(!super::gpu_device_nodes(dev.path()));
        // Each in a device directory of its own.
        for (node, tree) in [("dri/renderD128", "a"), ("nvidia0", "b"), ("dxg", "c")] {
            touch(&format!("{tree}/{node}"));
            assert!(super::gpu_device_nodes(&dev.path().join(tree)), "{node}");
        }
    }

    #[test]
    fn exclusive_scan_matches_its_cpu_twin() {
        let Some(gpu) = crate::test_gpu().expect("GPU required") else {
            eprintln!("skipped: no Vulkan adapter (set P2V_REQUIRE_GPU=1 to fail instead)");
            return;
        };
        // One block, a partial second block, and sizes that need two and three levels.
        for n in [1u32, 1000, 1025, 300_000, 1_100_000] {
            let counts: Vec<u32> =
                (0..n).map(|i| (i.wrapping_mul(2_654_435_761) >> 29) + 1).collect();
            let mut data = counts.clone();
            data.push(0);
            let buffer = gpu.upload("scan test", bytemuck::cast_slice(&data)).expect("upload");
            let mut encoder = gpu.encoder();
            gpu.exclusive_scan(&mut encoder, &buffer, n + 1).expect("scan");
            gpu.finish(encoder).expect("finish");
            let got: Vec<u32> = bytemuck::pod_collect_to_vec(
                &gpu.read(&buffer, 0, u64::from(n + 1) * 4).expect("read"),
            );
            let mut want = data;
            p2v_core::decode::mc::exclusive_scan(&mut want);
            assert_eq!(got, want, "n = {n}");
        }
    }
}
