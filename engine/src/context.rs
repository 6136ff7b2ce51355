//! Device context: either paravla's own adapter/device, or a host application's `Device` and
//! `Queue` (how other wgpu apps embed paravla).

use std::fmt;
use std::str::FromStr;
use std::sync::Arc;

use crate::error::{Error, Result};
use crate::kernels::KernelCache;
use crate::pool::BufferPool;

/// Which wgpu backend to open. `Auto` honours `WGPU_BACKEND` and otherwise prefers Vulkan, Metal
/// and DX12 adapters over GL, and real GPUs over software ones.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum BackendChoice {
    #[default]
    Auto,
    Vulkan,
    Metal,
    Dx12,
    Gl,
}

impl BackendChoice {
    pub fn backends(self) -> wgpu::Backends {
        match self {
            BackendChoice::Auto => wgpu::Backends::from_env().unwrap_or(wgpu::Backends::all()),
            BackendChoice::Vulkan => wgpu::Backends::VULKAN,
            BackendChoice::Metal => wgpu::Backends::METAL,
            BackendChoice::Dx12 => wgpu::Backends::DX12,
            BackendChoice::Gl => wgpu::Backends::GL,
        }
    }
}

impl FromStr for BackendChoice {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "auto" => Ok(Self::Auto),
            "vulkan" | "vk" => Ok(Self::Vulkan),
            "metal" => Ok(Self::Metal),
            "dx12" | "d3d12" => Ok(Self::Dx12),
            "gl" | "gles" | "opengl" => Ok(Self::Gl),
            other => Err(Error::UnknownBackend(other.to_string())),
        }
    }
}

impl fmt::Display for BackendChoice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let s = match self {
            Self::Auto => "auto",
            Self::Vulkan => "vulkan",
            Self::Metal => "metal",
            Self::Dx12 => "dx12",
            Self::Gl => "gl",
        };
        f.write_str(s)
    }
}

#[derive(Clone, Debug, Default)]
pub struct ContextOptions {
    pub backend: BackendChoice,
    /// Pick the first adapter whose name contains this (case-insensitive).
    pub adapter_name: Option<String>,
}

/// The smallest device the kernels are written for (checked for host-provided devices too).
pub const MIN_STORAGE_BUFFERS_PER_STAGE: u32 = 8;
pub const MIN_WORKGROUP_STORAGE: u32 = 2048;
pub const MIN_INVOCATIONS: u32 = 256;

/// Optional features paravla asks for when the adapter has them (none is required).
fn wanted_features() -> wgpu::Features {
    wgpu::Features::SHADER_F16
        | wgpu::Features::SUBGROUP
        | wgpu::Features::TIMESTAMP_QUERY
        | wgpu::Features::TIMESTAMP_QUERY_INSIDE_ENCODERS
        | wgpu::Features::TIMESTAMP_QUERY_INSIDE_PASSES
}

pub(crate) struct Inner {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    pub host_provided: bool,
    pub kernels: KernelCache,
    pub pool: BufferPool,
    /// Bound to kernel slots an op does not use.
    pub dummy: wgpu::Buffer,
    /// A vector of ones, grown on demand (column sums as a product with ones).
    pub ones: std::sync::Mutex<Option<crate::Tensor>>,
    /// Aligned NT products take `matmul_vec4` (on by default; off: always the scalar-load
    /// `matmul`, for benchmarks and the tests that hold the two to the same bits).
    pub vec4_matmul: std::sync::atomic::AtomicBool,
    /// Norms run inside the GEMM that reads them (ops::Prologue; on by default except on CPU
    /// adapters; off: the norm's own dispatch).
    pub norm_prologue: std::sync::atomic::AtomicBool,
    /// Attention forwards take `attention_rows` (one invocation per query, no barriers; on by
    /// default on CPU adapters) instead of the key-parallel tiles.
    pub row_attention: std::sync::atomic::AtomicBool,
    /// Norm backwards take one invocation per row (no barriers; on by default on CPU adapters)
    /// instead of a workgroup per row.
    pub row_norm_backward: std::sync::atomic::AtomicBool,
    /// Attention sub-layers (norm, projections, attention, gated residual) run as one dispatch
    /// where they fit (ops::sublayer; on by default except on CPU adapters).
    pub fused_sublayers: std::sync::atomic::AtomicBool,
    /// Checkpoints' f32 weight matrices are stored on the device as f16 (f32 accumulation; on
    /// by default on GPUs with shader-f16, off on CPU adapters).
    pub half_weights: std::sync::atomic::AtomicBool,
    /// Workgroup reductions (norms, softmax, losses, the gradient norm) with subgroup
    /// operations (shaders/reduce_subgroup.wgsl) instead of the barrier tree (reduce.wgsl); on
    /// by default on GPUs with wgpu's SUBGROUP feature, never without it.
    pub subgroup_reductions: std::sync::atomic::AtomicBool,
    /// Aligned NT products without a prologue take `matmul_vec4_sg` (X's rows shared through
    /// the subgroup; the same bits as `matmul_vec4`): on by default where the adapter's
    /// subgroups are exactly 8 lanes (lavapipe), never elsewhere.
    pub subgroup_matmul: std::sync::atomic::AtomicBool,
    /// Whether `matmul_vec4_sg` can run here at all: wgpu's SUBGROUP feature and the adapter's
    /// subgroup_min_size = subgroup_max_size = 8.
    pub subgroup_matmul_fits: bool,
}

/// A device and queue plus paravla's caches. Cheap to clone.
#[derive(Clone)]
pub struct Context {
    pub(crate) inner: Arc<Inner>,
}

/// All adapters wgpu can see for a backend choice, best first.
pub fn list_adapters(backend: BackendChoice) -> Vec<wgpu::Adapter> {
    let instance = new_instance(backend);
    let mut adapters = pollster::block_on(instance.enumerate_adapters(backend.backends()));
    adapters.sort_by_key(|a| adapter_rank(&a.get_info()));
    adapters
}

fn new_instance(backend: BackendChoice) -> wgpu::Instance {
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
    desc.backends = backend.backends();
    wgpu::Instance::new(desc)
}

/// Lower is better: primary backends before GL, then real GPUs before software rasterisers.
fn adapter_rank(info: &wgpu::AdapterInfo) -> (u8, u8) {
    let backend = match info.backend {
        wgpu::Backend::Vulkan | wgpu::Backend::Metal | wgpu::Backend::Dx12 => 0,
        _ => 1,
    };
    let kind = match info.device_type {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Cpu => 3,
        wgpu::DeviceType::Other => 4,
    };
    (backend, kind)
}

impl Context {
    /// Opens paravla's own adapter and device, with the adapter's limits (not wgpu's defaults).
    pub fn new(opts: &ContextOptions) -> Result<Self> {
        let adapters = list_adapters(opts.backend);
        let seen = adapters
            .iter()
            .map(|a| {
                let i = a.get_info();
                format!("{} ({:?})", i.name, i.backend)
            })
            .collect::<Vec<_>>()
            .join(", ");
        let adapter = adapters
            .into_iter()
            .find(|a| match &opts.adapter_name {
                Some(n) => a.get_info().name.to_lowercase().contains(&n.to_lowercase()),
                None => true,
            })
            .ok_or_else(|| Error::NoAdapter {
                backend: opts.backend.to_string(),
                seen: if seen.is_empty() { "none".into() } else { seen },
            })?;
        let info = adapter.get_info();
        let desc = wgpu::DeviceDescriptor {
            label: Some("paravla"),
            required_features: adapter.features() & wanted_features(),
            required_limits: adapter.limits(),
            ..Default::default()
        };
        let (device, queue) = pollster::block_on(adapter.request_device(&desc)).map_err(|e| {
            Error::RequestDevice {
                adapter: info.name.clone(),
                message: e.to_string(),
            }
        })?;
        Self::build(device, queue, info, false)
    }

    /// Wraps a device and queue the host application created; paravla creates no device of its
    /// own and records into the host's queue.
    pub fn from_device(device: wgpu::Device, queue: wgpu::Queue) -> Result<Self> {
        let info = device.adapter_info();
        Self::build(device, queue, info, true)
    }

    fn build(
        device: wgpu::Device,
        queue: wgpu::Queue,
        info: wgpu::AdapterInfo,
        host: bool,
    ) -> Result<Self> {
        let l = device.limits();
        if l.max_storage_buffers_per_shader_stage < MIN_STORAGE_BUFFERS_PER_STAGE {
            return Err(Error::Limit(format!(
                "max_storage_buffers_per_shader_stage is {}, paravla's kernels bind up to {} (request the adapter's limits)",
                l.max_storage_buffers_per_shader_stage, MIN_STORAGE_BUFFERS_PER_STAGE
            )));
        }
        if l.max_compute_workgroup_storage_size < MIN_WORKGROUP_STORAGE
            || l.max_compute_invocations_per_workgroup < MIN_INVOCATIONS
        {
            return Err(Error::Limit(format!(
                "workgroup storage {} B / {} invocations; paravla needs {} B / {}",
                l.max_compute_workgroup_storage_size,
                l.max_compute_invocations_per_workgroup,
                MIN_WORKGROUP_STORAGE,
                MIN_INVOCATIONS
            )));
        }
        let dummy = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("paravla unused binding"),
            size: 16,
            usage: wgpu::BufferUsages::STORAGE,
            mapped_at_creation: false,
        });
        let gpu = info.device_type != wgpu::DeviceType::Cpu;
        // the kernel choices follow the adapter type unless the environment names them (to rerun
        // a result made with the other choice: closed-loop outcomes follow the rounding)
        let choice = |var: &str, on: &str, off: &str, default: bool| -> Result<bool> {
            match std::env::var(var) {
                Err(_) => Ok(default),
                Ok(v) if v == on => Ok(true),
                Ok(v) if v == off => Ok(false),
                Ok(v) => Err(Error::Limit(format!("{var}={v}: expected {on} or {off}"))),
            }
        };
        let norm_prologue = choice("PARAVLA_NORMS", "fused", "separate", gpu)?;
        let row_attention = choice("PARAVLA_ATTENTION", "rows", "tiles", !gpu)?;
        let row_norm_backward = choice("PARAVLA_NORM_BACKWARD", "rows", "workgroups", !gpu)?;
        let fused_sublayers = choice("PARAVLA_SUBLAYERS", "fused", "separate", gpu)?;
        let f16 = device.features().contains(wgpu::Features::SHADER_F16);
        let half_weights = choice("PARAVLA_WEIGHTS", "f16", "stored", gpu && f16)?;
        let subgroups = device.features().contains(wgpu::Features::SUBGROUP);
        let subgroup_reductions =
            choice("PARAVLA_REDUCTIONS", "subgroups", "tree", gpu && subgroups)?;
        if subgroup_reductions && !subgroups {
            return Err(Error::Limit(format!(
                "PARAVLA_REDUCTIONS=subgroups: adapter {} lacks wgpu's SUBGROUP feature",
                info.name
            )));
        }
        // the subgroup GEMM's tile is 8 rows wide: only where every subgroup has 8 lanes
        let sg_fits = subgroups && info.subgroup_min_size == 8 && info.subgroup_max_size == 8;
        let subgroup_matmul = choice("PARAVLA_MATMUL", "subgroups", "vec4", sg_fits)?;
        if subgroup_matmul && !sg_fits {
            return Err(Error::Limit(format!(
                "PARAVLA_MATMUL=subgroups: adapter {} has no subgroups of exactly 8 lanes (SUBGROUP {}, sizes {}..{})",
                info.name, subgroups, info.subgroup_min_size, info.subgroup_max_size
            )));
        }
        Ok(Self {
            inner: Arc::new(Inner {
                kernels: KernelCache::default(),
                pool: BufferPool::new(device.clone()),
                device,
                queue,
                info,
                host_provided: host,
                dummy,
                ones: std::sync::Mutex::new(None),
                vec4_matmul: std::sync::atomic::AtomicBool::new(true),
                // on GPUs, where dispatches cost launch latency; on CPU adapters (lavapipe) the
                // fused GEMM is 4–10% slower (docs/performance.md), so the norms stay apart
                norm_prologue: std::sync::atomic::AtomicBool::new(norm_prologue),
                row_attention: std::sync::atomic::AtomicBool::new(row_attention),
                // on lavapipe ~6x faster than a workgroup per row with its four barrier trees
                // (docs/performance.md); GPUs spread a row's columns over the threads
                row_norm_backward: std::sync::atomic::AtomicBool::new(row_norm_backward),
                // on GPUs, up to three dispatches fewer per attention sub-layer; on CPU
                // adapters 1.2-1.7x slower than the separate ops (docs/performance.md)
                fused_sublayers: std::sync::atomic::AtomicBool::new(fused_sublayers),
                // half the weight bytes a GPU streams per GEMM; not on CPU adapters (lavapipe
                // reports shader-f16 too), whose numerics CI's references hold
                half_weights: std::sync::atomic::AtomicBool::new(half_weights),
                // fewer barriers per row reduction on GPUs; CPU adapters keep the tree, whose
                // summation order the committed outcomes were made with
                subgroup_reductions: std::sync::atomic::AtomicBool::new(subgroup_reductions),
                // 2.0-4.8x the GFLOP/s of matmul_vec4 on lavapipe (docs/performance.md), the
                // same bits, so the committed outcomes stand
                subgroup_matmul: std::sync::atomic::AtomicBool::new(subgroup_matmul),
                subgroup_matmul_fits: sg_fits,
            }),
        })
    }

    /// A tensor of at least `n` ones, shared (never written by the ops that read it).
    pub fn ones(&self, n: usize) -> Result<crate::Tensor> {
        let mut ones = self.inner.ones.lock().unwrap();
        if let Some(t) = ones.as_ref().filter(|t| t.len() >= n) {
            return Ok(t.clone());
        }
        let len = n.next_power_of_two().max(256);
        let t = self.upload_f32(&[len], &vec![1.0; len])?;
        *ones = Some(t.clone());
        Ok(t)
    }

    /// Whether aligned NT matmuls use the vec4-load kernel (shaders/matmul.wgsl `matmul_vec4`);
    /// both kernels give the same bits, so this only moves speed.
    pub fn vec4_matmul(&self) -> bool {
        self.inner
            .vec4_matmul
            .load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Turns the vec4-load matmul on or off for what this context records from now on.
    pub fn set_vec4_matmul(&self, on: bool) {
        self.inner
            .vec4_matmul
            .store(on, std::sync::atomic::Ordering::Relaxed);
    }

    /// Whether aligned NT matmuls without a prologue use `matmul_vec4_sg` (X's rows through
    /// subgroups of 8; shaders/matmul_subgroup.wgsl); the same bits as `matmul_vec4`.
    pub fn subgroup_matmul(&self) -> bool {
        self.inner
            .subgroup_matmul
            .load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Turns the subgroup matmul on or off for what this context records from now on; it stays
    /// off where the adapter's subgroups are not exactly 8 lanes. Returns whether it is on.
    pub fn set_subgroup_matmul(&self, on: bool) -> bool {
        let on = on && self.inner.subgroup_matmul_fits;
        self.inner
            .subgroup_matmul
            .store(on, std::sync::atomic::Ordering::Relaxed);
        on
    }

    /// Whether norms are fused into the GEMMs that read them (ops::Prologue).
    pub fn norm_prologue(&self) -> bool {
        self.inner
            .norm_prologue
            .load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Turns the norm prologue on or off for what this context records from now on (the same
    /// function either way, to f32 rounding).
    pub fn set_norm_prologue(&self, on: bool) {
        self.inner
            .norm_prologue
            .store(on, std::sync::atomic::Ordering::Relaxed);
    }

    /// Whether attention forwards use `attention_rows` (heads up to 64 wide).
    pub fn row_attention(&self) -> bool {
        self.inner
            .row_attention
            .load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Chooses the attention forward for what this context records from now on.
    pub fn set_row_attention(&self, on: bool) {
        self.inner
            .row_attention
            .store(on, std::sync::atomic::Ordering::Relaxed);
    }

    /// Whether norm backwards run one invocation per row (`norm_backward_rows`).
    pub fn row_norm_backward(&self) -> bool {
        self.inner
            .row_norm_backward
            .load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Chooses the norm backward for what this context records from now on (the same function
    /// either way, to f32 rounding).
    pub fn set_row_norm_backward(&self, on: bool) {
        self.inner
            .row_norm_backward
            .store(on, std::sync::atomic::Ordering::Relaxed);
    }

    /// Whether attention sub-layers run as one dispatch where they fit (ops::sublayer).
    pub fn fused_sublayers(&self) -> bool {
        self.inner
            .fused_sublayers
            .load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Turns the fused sub-layers on or off for what this context records from now on (the
    /// same function either way, to f32 rounding).
    pub fn set_fused_sublayers(&self, on: bool) {
        self.inner
            .fused_sublayers
            .store(on, std::sync::atomic::Ordering::Relaxed);
    }

    /// Whether checkpoints' f32 weight matrices (the W of each GEMM) are uploaded as f16 for
    /// inference (`PARAVLA_WEIGHTS=f16|stored`; models' `Checkpoint::matrix`). Training copies
    /// stay f32.
    pub fn half_weights(&self) -> bool {
        self.inner
            .half_weights
            .load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Turns f16 storage of f32 weight matrices on or off for what is loaded from now on.
    pub fn set_half_weights(&self, on: bool) {
        self.inner
            .half_weights
            .store(on, std::sync::atomic::Ordering::Relaxed);
    }

    /// Whether workgroup reductions use subgroup operations (shaders/reduce_subgroup.wgsl;
    /// `PARAVLA_REDUCTIONS=subgroups|tree`).
    pub fn subgroup_reductions(&self) -> bool {
        self.inner
            .subgroup_reductions
            .load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Chooses the workgroup reductions for what this context records from now on (the same
    /// function either way, to f32 rounding). Subgroups need wgpu's SUBGROUP feature: without
    /// it the tree stays. Returns the choice in effect.
    pub fn set_subgroup_reductions(&self, on: bool) -> bool {
        let on = on && self.features().contains(wgpu::Features::SUBGROUP);
        self.inner
            .subgroup_reductions
            .store(on, std::sync::atomic::Ordering::Relaxed);
        on
    }

    pub fn device(&self) -> &wgpu::Device {
        &self.inner.device
    }
    pub fn queue(&self) -> &wgpu::Queue {
        &self.inner.queue
    }
    pub fn adapter_info(&self) -> &wgpu::AdapterInfo {
        &self.inner.info
    }
    pub fn backend(&self) -> wgpu::Backend {
        self.inner.info.backend
    }
    pub fn features(&self) -> wgpu::Features {
        self.inner.device.features()
    }
    pub fn limits(&self) -> wgpu::Limits {
        self.inner.device.limits()
    }
    /// True when the device came from [`Context::from_device`].
    pub fn is_host_provided(&self) -> bool {
        self.inner.host_provided
    }
    /// Bytes held by the buffer pool's free lists.
    pub fn pooled_bytes(&self) -> u64 {
        self.inner.pool.free_bytes()
    }
    /// Releases every idle pooled buffer.
    pub fn trim_pool(&self) {
        self.inner.pool.trim()
    }

    /// Adapter, backend, features and limits as `(key, value)` lines for `paravla info`.
    pub fn report(&self) -> Vec<(String, String)> {
        let i = &self.inner.info;
        let f = self.features();
        let l = self.limits();
        let yes = |b: bool| if b { "yes" } else { "no" }.to_string();
        vec![
            ("adapter".into(), i.name.clone()),
            ("backend".into(), format!("{:?}", i.backend)),
            ("device type".into(), format!("{:?}", i.device_type)),
            ("driver".into(), format!("{} {}", i.driver, i.driver_info)),
            ("host-provided device".into(), yes(self.inner.host_provided)),
            (
                "shader-f16".into(),
                yes(f.contains(wgpu::Features::SHADER_F16)),
            ),
            (
                "subgroups".into(),
                yes(f.contains(wgpu::Features::SUBGROUP)),
            ),
            (
                "subgroup size".into(),
                format!("{}..{}", i.subgroup_min_size, i.subgroup_max_size),
            ),
            (
                "timestamps".into(),
                yes(f.contains(wgpu::Features::TIMESTAMP_QUERY)),
            ),
            (
                "norms".into(),
                if self.norm_prologue() {
                    "fused into GEMMs (PARAVLA_NORMS)"
                } else {
                    "separate (PARAVLA_NORMS)"
                }
                .into(),
            ),
            (
                "attention".into(),
                if self.row_attention() {
                    "rows (PARAVLA_ATTENTION)"
                } else {
                    "tiles (PARAVLA_ATTENTION)"
                }
                .into(),
            ),
            (
                "norm backward".into(),
                if self.row_norm_backward() {
                    "one invocation per row (PARAVLA_NORM_BACKWARD)"
                } else {
                    "a workgroup per row (PARAVLA_NORM_BACKWARD)"
                }
                .into(),
            ),
            (
                "attention sub-layers".into(),
                if self.fused_sublayers() {
                    "one dispatch each where they fit (PARAVLA_SUBLAYERS)"
                } else {
                    "separate ops (PARAVLA_SUBLAYERS)"
                }
                .into(),
            ),
            (
                "matmul".into(),
                if self.subgroup_matmul() {
                    "rows through subgroups of 8 where aligned (PARAVLA_MATMUL)"
                } else {
                    "vec4 loads where aligned (PARAVLA_MATMUL)"
                }
                .into(),
            ),
            (
                "reductions".into(),
                if self.subgroup_reductions() {
                    "subgroup operations (PARAVLA_REDUCTIONS)"
                } else {
                    "workgroup tree (PARAVLA_REDUCTIONS)"
                }
                .into(),
            ),
            (
                "weights".into(),
                if self.half_weights() {
                    "f32 matrices stored as f16 (PARAVLA_WEIGHTS)"
                } else {
                    "as stored (PARAVLA_WEIGHTS)"
                }
                .into(),
            ),
            (
                "max storage binding".into(),
                format!("{} B", l.max_storage_buffer_binding_size),
            ),
            ("max buffer".into(), format!("{} B", l.max_buffer_size)),
            (
                "workgroup storage".into(),
                format!("{} B", l.max_compute_workgroup_storage_size),
            ),
            (
                "invocations per workgroup".into(),
                l.max_compute_invocations_per_workgroup.to_string(),
            ),
            (
                "workgroups per dimension".into(),
                l.max_compute_workgroups_per_dimension.to_string(),
            ),
            (
                "storage buffers per stage".into(),
                l.max_storage_buffers_per_shader_stage.to_string(),
            ),
        ]
    }
}
