//! Kernel registry and pipeline cache: each WGSL family is compiled once per context, each
//! (entry point, override constants) pipeline once.
//!
//! One source for every parameter layout: a kernel is declared once on the Rust side as a
//! [`Kernel<P>`] (its family, entry point, binding slots, the `#[repr(C)]` parameter struct `P`,
//! the WGSL `const`s the Rust side relies on and the `override`s it may set), and
//! [`check_kernel`] compares that declaration with the WGSL through naga's reflection: the
//! uniform struct's size, every binding's address space and access mode, the constants' values
//! and the override names. The check runs over every registered kernel in
//! [`validate_all_shaders`] (a test) and on each family's first compile in a debug build, so a
//! mismatch fails loudly instead of reading the wrong field.

use std::collections::HashMap;
use std::marker::PhantomData;
use std::sync::{Arc, Mutex};

use crate::context::Context;
use crate::error::{Error, Result};

/// One file of `shaders/` (each is prefixed with `common.wgsl`, and the families that reduce
/// over a workgroup with `reduce.wgsl` or `reduce_subgroup.wgsl`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Family {
    Matmul,
    /// matmul.wgsl with matmul_subgroup.wgsl appended: the GEMM that shares X's rows through
    /// subgroups of 8 (compiled only where Context::subgroup_matmul holds)
    MatmulSubgroup,
    Attention,
    Norm,
    Softmax,
    Elementwise,
    Embed,
    Patch,
    Layout,
    Rng,
    Image,
    Loss,
    Optim,
    Rope,
    Sublayer,
}

const COMMON: &str = include_str!("../../shaders/common.wgsl");
const REDUCE_TREE: &str = include_str!("../../shaders/reduce.wgsl");
const REDUCE_SUBGROUP: &str = include_str!("../../shaders/reduce_subgroup.wgsl");
const MATMUL_SUBGROUP: &str = include_str!("../../shaders/matmul_subgroup.wgsl");

impl Family {
    pub const ALL: [Family; 15] = [
        Family::Matmul,
        Family::MatmulSubgroup,
        Family::Attention,
        Family::Norm,
        Family::Softmax,
        Family::Elementwise,
        Family::Embed,
        Family::Patch,
        Family::Layout,
        Family::Rng,
        Family::Image,
        Family::Loss,
        Family::Optim,
        Family::Rope,
        Family::Sublayer,
    ];

    pub fn file(self) -> &'static str {
        match self {
            Family::Matmul => "matmul.wgsl",
            Family::MatmulSubgroup => "matmul_subgroup.wgsl",
            Family::Attention => "attention.wgsl",
            Family::Norm => "norm.wgsl",
            Family::Softmax => "softmax.wgsl",
            Family::Elementwise => "elementwise.wgsl",
            Family::Embed => "embed.wgsl",
            Family::Patch => "patch.wgsl",
            Family::Layout => "layout.wgsl",
            Family::Rng => "rng.wgsl",
            Family::Image => "image.wgsl",
            Family::Loss => "loss.wgsl",
            Family::Optim => "optim.wgsl",
            Family::Rope => "rope.wgsl",
            Family::Sublayer => "sublayer.wgsl",
        }
    }

    fn body(self) -> &'static str {
        match self {
            Family::Matmul => include_str!("../../shaders/matmul.wgsl"),
            Family::MatmulSubgroup => concat!(
                include_str!("../../shaders/matmul.wgsl"),
                "\n",
                include_str!("../../shaders/matmul_subgroup.wgsl")
            ),
            Family::Attention => include_str!("../../shaders/attention.wgsl"),
            Family::Norm => include_str!("../../shaders/norm.wgsl"),
            Family::Softmax => include_str!("../../shaders/softmax.wgsl"),
            Family::Elementwise => include_str!("../../shaders/elementwise.wgsl"),
            Family::Embed => include_str!("../../shaders/embed.wgsl"),
            Family::Patch => include_str!("../../shaders/patch.wgsl"),
            Family::Layout => include_str!("../../shaders/layout.wgsl"),
            Family::Rng => include_str!("../../shaders/rng.wgsl"),
            Family::Image => include_str!("../../shaders/image.wgsl"),
            Family::Loss => include_str!("../../shaders/loss.wgsl"),
            Family::Optim => include_str!("../../shaders/optim.wgsl"),
            Family::Rope => include_str!("../../shaders/rope.wgsl"),
            Family::Sublayer => include_str!("../../shaders/sublayer.wgsl"),
        }
    }

    /// Whether the family's kernels reduce over a workgroup (`workgroup_sum`/`workgroup_max`
    /// and the `Invocation` entry-point argument of reduce.wgsl).
    pub fn reduces(self) -> bool {
        matches!(
            self,
            Family::Norm | Family::Softmax | Family::Loss | Family::Optim
        )
    }

    /// The complete WGSL module: the common prelude, the workgroup reductions where the family
    /// reduces (with subgroup operations when `subgroups`; naga 30 takes them without WGSL's
    /// `enable subgroups;`, from the device's SUBGROUP feature), then the family's file.
    /// `subgroups` changes nothing for a family that does not reduce.
    pub fn source(self, subgroups: bool) -> String {
        let reduce = match (self.reduces(), subgroups) {
            (false, _) => "",
            (true, true) => REDUCE_SUBGROUP,
            (true, false) => REDUCE_TREE,
        };
        format!("{COMMON}\n{reduce}\n{}", self.body())
    }

    /// Whether `subgroups` gives this family another module (it reduces).
    fn variant(self, subgroups: bool) -> bool {
        subgroups && self.reduces()
    }
}

/// How a binding is declared: `var<uniform>`, `var<storage, read>`, `var<storage, read_write>`;
/// or `Absent`: a binding of the family this entry point does not use, left out of its layout
/// (so a kernel's layout holds only what it binds, within the device's per-stage limits).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Slot {
    Uniform,
    Read,
    ReadWrite,
    Absent,
}

/// An entry point as the Rust side sees it (binding i = `bindings[i]`, group 0; binding 0 is
/// the uniform parameter block of `params_size` bytes).
#[derive(Debug)]
pub struct KernelDef {
    pub family: Family,
    pub entry: &'static str,
    pub bindings: &'static [Slot],
    pub params_size: usize,
    /// WGSL `const`s whose values the Rust side relies on (tile sizes, limits).
    pub constants: &'static [(&'static str, u32)],
    /// WGSL `override`s the Rust side sets; an override without a default must be listed.
    pub overrides: &'static [&'static str],
}

/// A kernel whose parameter block is the `#[repr(C)]` struct `P`: [`crate::Recorder`] only
/// dispatches it with a `P`, and [`check_kernel`] holds `P`'s size against the WGSL struct.
pub struct Kernel<P> {
    pub def: KernelDef,
    _params: PhantomData<fn(P)>,
}

impl<P: bytemuck::Pod> Kernel<P> {
    pub const fn new(
        family: Family,
        entry: &'static str,
        bindings: &'static [Slot],
        constants: &'static [(&'static str, u32)],
        overrides: &'static [&'static str],
    ) -> Self {
        Kernel {
            def: KernelDef {
                family,
                entry,
                bindings,
                params_size: std::mem::size_of::<P>(),
                constants,
                overrides,
            },
            _params: PhantomData,
        }
    }
}

/// Every kernel the ops dispatch, family by family.
pub fn registry() -> Vec<&'static KernelDef> {
    use crate::ops::*;
    [
        matmul::KERNELS,
        attention::KERNELS,
        norm::KERNELS,
        softmax::KERNELS,
        elementwise::KERNELS,
        embed::KERNELS,
        patch::KERNELS,
        layout::KERNELS,
        rng::KERNELS,
        image::KERNELS,
        loss::KERNELS,
        optim::KERNELS,
        rope::KERNELS,
        sublayer::KERNELS,
    ]
    .concat()
}

fn literal_u32(module: &naga::Module, e: naga::Handle<naga::Expression>) -> Option<u32> {
    match module.global_expressions[e] {
        naga::Expression::Literal(naga::Literal::U32(v)) => Some(v),
        naga::Expression::Literal(naga::Literal::I32(v)) => u32::try_from(v).ok(),
        naga::Expression::Literal(naga::Literal::AbstractInt(v)) => u32::try_from(v).ok(),
        _ => None,
    }
}

/// Compares a kernel declaration with the WGSL `source` it runs: entry point, the uniform
/// struct's size, each binding's address space and access (every binding the Rust side declares,
/// and every one the entry point uses), constants and overrides.
pub fn check_kernel(source: &str, k: &KernelDef) -> std::result::Result<(), String> {
    let what = format!("{}::{}", k.family.file(), k.entry);
    let module = naga::front::wgsl::parse_str(source)
        .map_err(|e| format!("{what}: {}", e.emit_to_string(source)))?;
    let capabilities = capabilities_for(source);
    let Some(ep) = module.entry_points.iter().position(|e| e.name == k.entry) else {
        return Err(format!("{what}: no entry point `{}` in the WGSL", k.entry));
    };
    let info = naga::valid::Validator::new(naga::valid::ValidationFlags::all(), capabilities)
        .validate(&module)
        .map_err(|e| format!("{what}: {}", e.emit_to_string(source)))?;
    let uses = info.get_entry_point(ep);
    let mut layouter = naga::proc::Layouter::default();
    layouter
        .update(module.to_ctx())
        .map_err(|e| format!("{what}: layout: {e}"))?;
    let mut seen = vec![false; k.bindings.len()];
    for (h, g) in module.global_variables.iter() {
        let Some(rb) = &g.binding else { continue };
        let name = g.name.as_deref().unwrap_or("?");
        let i = rb.binding as usize;
        let slot = (rb.group == 0).then(|| k.bindings.get(i)).flatten();
        // a binding of the family this entry point never touches need not be in its layout
        if slot.is_none_or(|s| *s == Slot::Absent) && uses[h].is_empty() {
            if slot.is_some() {
                seen[i] = true;
            }
            continue;
        }
        let Some(&slot) = slot else {
            return Err(format!(
                "{what}: WGSL binding @group({}) @binding({i}) `{name}` is not declared on the Rust side ({} slots)",
                rb.group,
                k.bindings.len()
            ));
        };
        seen[i] = true;
        let wgsl = match g.space {
            naga::AddressSpace::Uniform => Slot::Uniform,
            naga::AddressSpace::Storage { access }
                if access.contains(naga::StorageAccess::STORE) =>
            {
                Slot::ReadWrite
            }
            naga::AddressSpace::Storage { .. } => Slot::Read,
            other => return Err(format!("{what}: binding {i} `{name}` is in {other:?}")),
        };
        if wgsl != slot {
            return Err(format!(
                "{what}: binding {i} `{name}` is {wgsl:?} in the WGSL, {slot:?} on the Rust side"
            ));
        }
        if slot == Slot::Uniform {
            let size = layouter[g.ty].size as usize;
            if size != k.params_size {
                return Err(format!(
                    "{what}: the uniform struct `{name}` is {size} bytes in the WGSL, the Rust parameter struct {} bytes",
                    k.params_size
                ));
            }
        }
    }
    if let Some(i) = seen
        .iter()
        .zip(k.bindings)
        .position(|(s, b)| !s && *b != Slot::Absent)
    {
        return Err(format!(
            "{what}: the Rust side declares binding {i} ({:?}), the WGSL has none",
            k.bindings[i]
        ));
    }
    for &(name, want) in k.constants {
        let c = module
            .constants
            .iter()
            .find(|(_, c)| c.name.as_deref() == Some(name))
            .map(|(_, c)| c)
            .ok_or_else(|| {
                format!("{what}: the Rust side relies on `const {name}`, the WGSL has none")
            })?;
        let got = literal_u32(&module, c.init);
        if got != Some(want) {
            return Err(format!(
                "{what}: `const {name}` is {got:?} in the WGSL, {want} on the Rust side"
            ));
        }
    }
    for &name in k.overrides {
        if !module
            .overrides
            .iter()
            .any(|(_, o)| o.name.as_deref() == Some(name))
        {
            return Err(format!(
                "{what}: the Rust side sets `override {name}`, the WGSL has none"
            ));
        }
    }
    for (_, o) in module.overrides.iter() {
        let name = o.name.as_deref().unwrap_or("?");
        if o.init.is_none() && !k.overrides.contains(&name) {
            return Err(format!(
                "{what}: `override {name}` has no default and the Rust side does not set it"
            ));
        }
    }
    Ok(())
}

pub(crate) struct Pipeline {
    pub pipeline: wgpu::ComputePipeline,
    pub layout: wgpu::BindGroupLayout,
}

/// (family, entry, override constants, the subgroup variant of a reducing family)
type Key = (Family, &'static str, Vec<(&'static str, u64)>, bool);

#[derive(Default)]
pub(crate) struct KernelCache {
    /// one module per family and reduction variant
    modules: Mutex<HashMap<(Family, bool), wgpu::ShaderModule>>,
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

fn layout_entry(i: usize, s: Slot) -> Option<wgpu::BindGroupLayoutEntry> {
    let ty = match s {
        Slot::Uniform => wgpu::BufferBindingType::Uniform,
        Slot::Read | Slot::ReadWrite => wgpu::BufferBindingType::Storage {
            read_only: s == Slot::Read,
        },
        Slot::Absent => return None,
    };
    Some(wgpu::BindGroupLayoutEntry {
        binding: i as u32,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty: wgpu::BindingType::Buffer {
            ty,
            has_dynamic_offset: false,
            min_binding_size: None,
        },
        count: None,
    })
}

impl Context {
    fn module(&self, family: Family, subgroups: bool) -> Result<wgpu::ShaderModule> {
        let mut modules = self.inner.kernels.modules.lock().unwrap();
        if let Some(m) = modules.get(&(family, subgroups)) {
            return Ok(m.clone());
        }
        let source = family.source(subgroups);
        if cfg!(debug_assertions) {
            for k in registry().into_iter().filter(|k| k.family == family) {
                check_kernel(&source, k).map_err(|message| Error::Gpu {
                    what: format!("shaders/{}", family.file()),
                    message,
                })?;
            }
        }
        let device = self.device();
        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let m = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some(family.file()),
            source: wgpu::ShaderSource::Wgsl(source.into()),
        });
        gpu_error(format!("shaders/{}", family.file()), scope)?;
        modules.insert((family, subgroups), m.clone());
        Ok(m)
    }

    pub(crate) fn pipeline(
        &self,
        k: &KernelDef,
        overrides: &[(&'static str, f64)],
    ) -> Result<Arc<Pipeline>> {
        debug_assert!(
            overrides.iter().all(|(n, _)| k.overrides.contains(n)),
            "{}: override outside {:?}",
            k.entry,
            k.overrides
        );
        let subgroups = k.family.variant(self.subgroup_reductions());
        let key: Key = (
            k.family,
            k.entry,
            overrides.iter().map(|(n, v)| (*n, v.to_bits())).collect(),
            subgroups,
        );
        let cache = &self.inner.kernels;
        if let Some(p) = cache.pipelines.lock().unwrap().get(&key) {
            return Ok(p.clone());
        }
        let module = self.module(k.family, subgroups)?;
        let device = self.device();
        let entries: Vec<wgpu::BindGroupLayoutEntry> = k
            .bindings
            .iter()
            .enumerate()
            .filter_map(|(i, s)| layout_entry(i, *s))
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

/// The only naga capability the portable kernels need: `unpack2x16float` (f16 weights), which
/// every Vulkan, Metal and DX12 device has.
pub const REQUIRED_CAPABILITIES: naga::valid::Capabilities =
    naga::valid::Capabilities::SHADER_FLOAT16_IN_FLOAT32;

/// What a module needs: [`REQUIRED_CAPABILITIES`], and subgroup operations where it holds
/// reduce_subgroup.wgsl or matmul_subgroup.wgsl (used on adapters with wgpu's SUBGROUP feature only).
fn capabilities_for(source: &str) -> naga::valid::Capabilities {
    if source.contains(REDUCE_SUBGROUP) || source.contains(MATMUL_SUBGROUP) {
        REQUIRED_CAPABILITIES | naga::valid::Capabilities::SUBGROUP
    } else {
        REQUIRED_CAPABILITIES
    }
}

/// Validates every shader family with naga alone (no adapter needed), both reduction variants
/// of the families that reduce, and every registered kernel's Rust declaration against its
/// WGSL ([`check_kernel`]).
pub fn validate_all_shaders() -> std::result::Result<(), String> {
    for f in Family::ALL {
        for subgroups in [false, true].into_iter().filter(|&s| f.variant(s) == s) {
            let src = f.source(subgroups);
            let what = format!(
                "{}{}",
                f.file(),
                if subgroups { " (subgroups)" } else { "" }
            );
            let module = naga::front::wgsl::parse_str(&src)
                .map_err(|e| format!("{what}: {}", e.emit_to_string(&src)))?;
            naga::valid::Validator::new(
                naga::valid::ValidationFlags::all(),
                capabilities_for(&src),
            )
            .validate(&module)
            .map_err(|e| format!("{what}: {}", e.emit_to_string(&src)))?;
        }
    }
    for k in registry() {
        for subgroups in [false, true]
            .into_iter()
            .filter(|&s| k.family.variant(s) == s)
        {
            check_kernel(&k.family.source(subgroups), k)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use bytemuck::{Pod, Zeroable};
    use Slot::{Read as R, ReadWrite as W, Uniform as U};

    /// A test-only kernel: its WGSL and the Rust declaration that matches it.
    const SRC: &str = "
        struct Params { n: u32, scale: f32, _p0: u32, _p1: u32, }
        const TILE: u32 = 4u;
        override WG: u32;
        override ACT: u32 = 0u;
        @group(0) @binding(0) var<uniform> P: Params;
        @group(0) @binding(1) var<storage, read> x: array<f32>;
        @group(0) @binding(2) var<storage, read_write> y: array<f32>;
        @compute @workgroup_size(WG, 1, 1)
        fn probe(@builtin(global_invocation_id) g: vec3<u32>) {
            if (g.x < P.n) { y[g.x] = P.scale * x[g.x] * f32(TILE + ACT); }
        }";

    #[repr(C)]
    #[derive(Clone, Copy, Pod, Zeroable)]
    struct Params {
        n: u32,
        scale: f32,
        _p0: u32,
        _p1: u32,
    }

    /// The same struct with its padding forgotten: 8 bytes instead of 16.
    #[repr(C)]
    #[derive(Clone, Copy, Pod, Zeroable)]
    struct ShortParams {
        n: u32,
        scale: f32,
    }

    fn def<P: Pod>(
        bindings: &'static [Slot],
        constants: &'static [(&'static str, u32)],
        overrides: &'static [&'static str],
    ) -> KernelDef {
        Kernel::<P>::new(Family::Elementwise, "probe", bindings, constants, overrides).def
    }

    #[test]
    fn a_matching_declaration_passes() {
        check_kernel(
            SRC,
            &def::<Params>(&[U, R, W], &[("TILE", 4)], &["WG", "ACT"]),
        )
        .unwrap();
    }

    #[test]
    fn planted_mismatches_are_reported() {
        let cases: Vec<(KernelDef, &str)> = vec![
            (
                def::<ShortParams>(&[U, R, W], &[], &["WG"]),
                "is 16 bytes in the WGSL, the Rust parameter struct 8 bytes",
            ),
            (
                def::<Params>(&[U, R, R], &[], &["WG"]),
                "binding 2 `y` is ReadWrite in the WGSL, Read on the Rust side",
            ),
            (
                def::<Params>(&[U, W, W], &[], &["WG"]),
                "binding 1 `x` is Read in the WGSL, ReadWrite on the Rust side",
            ),
            (
                def::<Params>(&[U, R], &[], &["WG"]),
                "`y` is not declared on the Rust side",
            ),
            (
                def::<Params>(&[U, R, W, R], &[], &["WG"]),
                "declares binding 3 (Read), the WGSL has none",
            ),
            (
                def::<Params>(&[U, R, W], &[("TILE", 8)], &["WG"]),
                "`const TILE` is Some(4) in the WGSL, 8 on the Rust side",
            ),
            (
                def::<Params>(&[U, R, W], &[("QT", 4)], &["WG"]),
                "relies on `const QT`, the WGSL has none",
            ),
            (
                def::<Params>(&[U, R, W], &[], &[]),
                "`override WG` has no default and the Rust side does not set it",
            ),
            (
                def::<Params>(&[U, R, W], &[], &["WG", "HAS_BIAS"]),
                "sets `override HAS_BIAS`, the WGSL has none",
            ),
            (
                def::<Params>(&[U, Slot::Absent, W], &[], &["WG"]),
                "binding 1 `x` is Read in the WGSL, Absent on the Rust side",
            ),
        ];
        for (k, want) in cases {
            let err = check_kernel(SRC, &k).expect_err(want);
            assert!(err.contains(want), "{err}\nwanted: {want}");
        }
        let k = Kernel::<Params>::new(Family::Elementwise, "absent", &[U, R, W], &[], &["WG"]).def;
        assert!(check_kernel(SRC, &k)
            .unwrap_err()
            .contains("no entry point `absent`"));
    }
}
