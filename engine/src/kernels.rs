//! Kernel registry and pipeline cache: each WGSL family is compiled once per context, each
//! (entry point, override constants) pipeline once.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use crate::context::Context;
use crate::error::{Error, Result};

/// One file of `shaders/` (each is prefixed with `common.wgsl`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Family {
    Matmul,
    Attention,
    Norm,
    Softmax,
    Elementwise,
    Embed,
    Patch,
    Layout,
    Rng,
    Image,
}

const COMMON: &str = include_str!("../../shaders/common.wgsl");

impl Family {
    pub const ALL: [Family; 10] = [
        Family::Matmul,
        Family::Attention,
        Family::Norm,
        Family::Softmax,
        Family::Elementwise,
        Family::Embed,
        Family::Patch,
        Family::Layout,
        Family::Rng,
        Family::Image,
    ];

    pub fn file(self) -> &'static str {
        match self {
            Family::Matmul => "matmul.wgsl",
            Family::Attention => "attention.wgsl",
            Family::Norm => "norm.wgsl",
            Family::Softmax => "softmax.wgsl",
            Family::Elementwise => "elementwise.wgsl",
            Family::Embed => "embed.wgsl",
            Family::Patch => "patch.wgsl",
            Family::Layout => "layout.wgsl",
            Family::Rng => "rng.wgsl",
            Family::Image => "image.wgsl",
        }
    }

    fn body(self) -> &'static str {
        match self {
            Family::Matmul => include_str!("../../shaders/matmul.wgsl"),
            Family::Attention => include_str!("../../shaders/attention.wgsl"),
            Family::Norm => include_str!("../../shaders/norm.wgsl"),
            Family::Softmax => include_str!("../../shaders/softmax.wgsl"),
            Family::Elementwise => include_str!("../../shaders/elementwise.wgsl"),
            Family::Embed => include_str!("../../shaders/embed.wgsl"),
            Family::Patch => include_str!("../../shaders/patch.wgsl"),
            Family::Layout => include_str!("../../shaders/layout.wgsl"),
            Family::Rng => include_str!("../../shaders/rng.wgsl"),
            Family::Image => include_str!("../../shaders/image.wgsl"),
        }
    }

    /// The complete WGSL module: the common prelude then the family's file.
    pub fn source(self) -> String {
        format!("{COMMON}\n{}", self.body())
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Slot {
    Uniform,
    Read,
    ReadWrite,
}

/// An entry point and its binding layout (binding i = `bindings[i]`, group 0).
pub(crate) struct KernelDef {
    pub family: Family,
    pub entry: &'static str,
    pub bindings: &'static [Slot],
}

use Slot::{Read as R, ReadWrite as W, Uniform as U};
pub(crate) const MATMUL: KernelDef = KernelDef {
    family: Family::Matmul,
    entry: "matmul",
    bindings: &[U, R, R, R, R, R, W, R],
};
pub(crate) const ATTENTION: KernelDef = KernelDef {
    family: Family::Attention,
    entry: "attention",
    bindings: &[U, R, R, R, R, R, W],
};
pub(crate) const NORM: KernelDef = KernelDef {
    family: Family::Norm,
    entry: "norm",
    bindings: &[U, R, R, R, W, R],
};
pub(crate) const NORM_MODULATED: KernelDef = KernelDef {
    family: Family::Norm,
    entry: "norm_modulated",
    bindings: &[U, R, R, R, W, R],
};
pub(crate) const SOFTMAX: KernelDef = KernelDef {
    family: Family::Softmax,
    entry: "softmax",
    bindings: &[U, R, W],
};
pub(crate) const UNARY: KernelDef = KernelDef {
    family: Family::Elementwise,
    entry: "unary",
    bindings: &[U, R, R, W],
};
pub(crate) const BINARY: KernelDef = KernelDef {
    family: Family::Elementwise,
    entry: "binary",
    bindings: &[U, R, R, W],
};
pub(crate) const GATED: KernelDef = KernelDef {
    family: Family::Elementwise,
    entry: "gated",
    bindings: &[U, R, R, W],
};
pub(crate) const EMBEDDING: KernelDef = KernelDef {
    family: Family::Embed,
    entry: "embedding",
    bindings: &[U, R, R, W],
};
pub(crate) const IM2COL: KernelDef = KernelDef {
    family: Family::Patch,
    entry: "im2col",
    bindings: &[U, R, W],
};
pub(crate) const COPY_STRIDED: KernelDef = KernelDef {
    family: Family::Layout,
    entry: "copy_strided",
    bindings: &[U, R, W],
};
pub(crate) const RESAMPLE_NORMALIZE: KernelDef = KernelDef {
    family: Family::Image,
    entry: "resample_normalize",
    bindings: &[U, R, R, R, W],
};
pub(crate) const NORMAL: KernelDef = KernelDef {
    family: Family::Rng,
    entry: "normal",
    bindings: &[U, W],
};

pub(crate) struct Pipeline {
    pub pipeline: wgpu::ComputePipeline,
    pub layout: wgpu::BindGroupLayout,
}

type Key = (Family, &'static str, Vec<(&'static str, u64)>);

#[derive(Default)]
pub(crate) struct KernelCache {
    modules: Mutex<HashMap<Family, wgpu::ShaderModule>>,
    pipelines: Mutex<HashMap<Key, Arc<Pipeline>>>,
}

fn gpu_error(what: String, scope: wgpu::ErrorScopeGuard) -> Result<()> {
    match pollster::block_on(scope.pop()) {
        Some(e) => Err(Error::Gpu {
            what,
            message: e.to_string(),
        }),
        None => Ok(()),
    }
}

impl Context {
    pub(crate) fn pipeline(
        &self,
        k: &KernelDef,
        overrides: &[(&'static str, f64)],
    ) -> Result<Arc<Pipeline>> {
        let key: Key = (
            k.family,
            k.entry,
            overrides.iter().map(|(n, v)| (*n, v.to_bits())).collect(),
        );
        let cache = &self.inner.kernels;
        if let Some(p) = cache.pipelines.lock().unwrap().get(&key) {
            return Ok(p.clone());
        }
        let device = self.device();
        let module = {
            let mut modules = cache.modules.lock().unwrap();
            match modules.get(&k.family) {
                Some(m) => m.clone(),
                None => {
                    let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
                    let m = device.create_shader_module(wgpu::ShaderModuleDescriptor {
                        label: Some(k.family.file()),
                        source: wgpu::ShaderSource::Wgsl(k.family.source().into()),
                    });
                    gpu_error(format!("shaders/{}", k.family.file()), scope)?;
                    modules.insert(k.family, m.clone());
                    m
                }
            }
        };
        let entries: Vec<wgpu::BindGroupLayoutEntry> = k
            .bindings
            .iter()
            .enumerate()
            .map(|(i, s)| wgpu::BindGroupLayoutEntry {
                binding: i as u32,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: match s {
                    Slot::Uniform => wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Uniform,
                        has_dynamic_offset: false,
                        min_binding_size: None,
                    },
                    Slot::Read | Slot::ReadWrite => wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Storage {
                            read_only: *s == Slot::Read,
                        },
                        has_dynamic_offset: false,
                        min_binding_size: None,
                    },
                },
                count: None,
            })
            .collect();
        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some(k.entry),
            entries: &entries,
        });
        let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some(k.entry),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(k.entry),
            layout: Some(&pl),
            module: &module,
            entry_point: Some(k.entry),
            compilation_options: wgpu::PipelineCompilationOptions {
                constants: overrides,
                // Every kernel writes its workgroup memory before reading it.
                zero_initialize_workgroup_memory: false,
            },
            cache: None,
        });
        gpu_error(
            format!("pipeline {}::{} {:?}", k.family.file(), k.entry, overrides),
            scope,
        )?;
        let p = Arc::new(Pipeline { pipeline, layout });
        cache.pipelines.lock().unwrap().insert(key, p.clone());
        Ok(p)
    }

    /// Number of compiled pipelines (for tests of the cache).
    pub fn pipeline_count(&self) -> usize {
        self.inner.kernels.pipelines.lock().unwrap().len()
    }
}

/// The only naga capability the kernels need: `unpack2x16float` (f16 weights), which every
/// Vulkan, Metal and DX12 device has.
pub const REQUIRED_CAPABILITIES: naga::valid::Capabilities =
    naga::valid::Capabilities::SHADER_FLOAT16_IN_FLOAT32;

/// Validates every shader family with naga alone (no adapter needed).
pub fn validate_all_shaders() -> std::result::Result<(), String> {
    for f in Family::ALL {
        let src = f.source();
        let module = naga::front::wgsl::parse_str(&src)
            .map_err(|e| format!("{}: {}", f.file(), e.emit_to_string(&src)))?;
        naga::valid::Validator::new(naga::valid::ValidationFlags::all(), REQUIRED_CAPABILITIES)
            .validate(&module)
            .map_err(|e| format!("{}: {}", f.file(), e.emit_to_string(&src)))?;
    }
    Ok(())
}
