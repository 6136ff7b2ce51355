//! Matmul formulations on the default adapter, side by side, each checked against the first
//! (issue #18's lavapipe kernels; docs/performance.md):
//! `cargo run --release --example matmul_lab [-- M,N,K ...]` (`MATMUL_LAB_FILTER=named,PROBE`
//! picks variants by name). Y = X·Wᵀ, f32, no epilogue. The
//! engine's kernels are shaders/matmul.wgsl; this is where register blocks, workgroup shapes and
//! load widths are tried before one goes there.

use std::time::Instant;

use wgpu::util::DeviceExt;

struct Variant {
    name: String,
    src: String,
    wg: (u32, u32),
    tile: (u32, u32), // rows, cols per invocation
    /// naga's runtime checks (bounds, loop bounding, division guards) in the shader; false:
    /// `create_shader_module_trusted` with them all off (a probe of what they cost)
    checks: bool,
}

/// Scalar loads, a 4x4 register block per invocation (shaders/matmul.wgsl's core).
fn scalar4x4(wgx: u32, wgy: u32) -> Variant {
    let src = format!(
        r#"
struct P {{ m: u32, n: u32, k: u32, _p: u32 }}
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> w: array<u32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;
@compute @workgroup_size({wgx}, {wgy}, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {{
    let row0 = (wid.y * {wgy}u + lid.y) * 4u;
    let col0 = (wid.x * {wgx}u + lid.x) * 4u;
    if (row0 >= p.m || col0 >= p.n) {{ return; }}
    let x0 = min(row0, p.m - 1u) * p.k; let x1 = min(row0 + 1u, p.m - 1u) * p.k;
    let x2 = min(row0 + 2u, p.m - 1u) * p.k; let x3 = min(row0 + 3u, p.m - 1u) * p.k;
    let c0 = min(col0, p.n - 1u) * p.k; let c1 = min(col0 + 1u, p.n - 1u) * p.k;
    let c2 = min(col0 + 2u, p.n - 1u) * p.k; let c3 = min(col0 + 3u, p.n - 1u) * p.k;
    var a0 = vec4<f32>(0.0); var a1 = vec4<f32>(0.0); var a2 = vec4<f32>(0.0); var a3 = vec4<f32>(0.0);
    for (var kk = 0u; kk < p.k; kk = kk + 1u) {{
        let wv = vec4<f32>(bitcast<f32>(w[c0 + kk]), bitcast<f32>(w[c1 + kk]), bitcast<f32>(w[c2 + kk]), bitcast<f32>(w[c3 + kk]));
        a0 = fma(vec4<f32>(x[x0 + kk]), wv, a0);
        a1 = fma(vec4<f32>(x[x1 + kk]), wv, a1);
        a2 = fma(vec4<f32>(x[x2 + kk]), wv, a2);
        a3 = fma(vec4<f32>(x[x3 + kk]), wv, a3);
    }}
    var acc = array<vec4<f32>, 4>(a0, a1, a2, a3);
    for (var r = 0u; r < 4u; r = r + 1u) {{
        let row = row0 + r;
        if (row >= p.m) {{ break; }}
        for (var c = 0u; c < 4u; c = c + 1u) {{
            let col = col0 + c;
            if (col >= p.n) {{ break; }}
            y[row * p.n + col] = acc[r][c];
        }}
    }}
}}
"#
    );
    Variant {
        name: format!("scalar 4x4 wg {wgx}x{wgy}"),
        src,
        wg: (wgx, wgy),
        tile: (4, 4),
        checks: true,
    }
}

/// vec4 loads along K (K % 4 == 0), a TM x TN register block (TN % 4 == 0); the same fma order
/// per output as the scalar kernel (k ascending), so the same bits.
fn vec4k(tm: u32, tn: u32, wgx: u32, wgy: u32) -> Variant {
    vec4k_with(tm, tn, wgx, wgy, true)
}

/// `arrays`: vec4 arrays; else f32 arrays read 4 scalars at a time (does the driver merge them?)
fn vec4k_with(tm: u32, tn: u32, wgx: u32, wgy: u32, arrays: bool) -> Variant {
    vec4k_probe(tm, tn, wgx, wgy, arrays, false, false)
}

/// The vec4-K kernel with its accumulators as named variables and its stores unrolled: `acc`,
/// an array indexed by a loop variable at the store, may keep LLVM from holding it in
/// registers (SROA splits an array only when every index is constant); shaders/matmul.wgsl
/// names its accumulators. The same fmas in the same order: the same bits.
fn vec4k_named(tm: u32, tn: u32, wgx: u32, wgy: u32) -> Variant {
    vec4k_probe(tm, tn, wgx, wgy, true, false, true)
}

/// The vec4-K kernel with naga's runtime checks off (`create_shader_module_trusted`): the same
/// source, so the same bits; what the bounds checks around each load cost.
fn vec4k_unchecked(tm: u32, tn: u32, wgx: u32, wgy: u32) -> Variant {
    Variant {
        name: format!("vec4-K {tm}x{tn} wg {wgx}x{wgy} unchecked"),
        checks: false,
        ..vec4k(tm, tn, wgx, wgy)
    }
}

/// `registers`: the loads of the K loop's first quad hoisted out of it, so the loop runs the same
/// fmas and shuffles from registers alone: the arithmetic ceiling of the formulation with no
/// load at all (a timing probe: its output is not the product).
fn vec4k_probe(
    tm: u32,
    tn: u32,
    wgx: u32,
    wgy: u32,
    arrays: bool,
    registers: bool,
    named: bool,
) -> Variant {
    let nb = tn / 4;
    let mut body = String::new();
    let mut loads = String::new();
    let ld = |buf: &str, base: String| {
        if arrays {
            format!("{buf}v[{base}]")
        } else {
            format!("vec4<f32>({buf}s[4u * ({base})], {buf}s[4u * ({base}) + 1u], {buf}s[4u * ({base}) + 2u], {buf}s[4u * ({base}) + 3u])")
        }
    };
    // the probe loads the first quad (q = 0) once, before the loop
    let q = if registers { "0u" } else { "q" };
    for i in 0..tm {
        loads += &format!(
            "    let xr{i} = {};\n",
            ld("x", format!("min(row0 + {i}u, p.m - 1u) * kq + {q}"))
        );
    }
    for j in 0..tn {
        loads += &format!(
            "    let wc{j} = {};\n",
            ld("w", format!("min(col0 + {j}u, p.n - 1u) * kq + {q}"))
        );
    }
    let (hoisted, body_loads) = if registers {
        (loads, String::new())
    } else {
        (String::new(), loads)
    };
    body = body_loads + &body;
    for t in ["x", "y", "z", "w"] {
        for b in 0..nb {
            let (j0, j1, j2, j3) = (4 * b, 4 * b + 1, 4 * b + 2, 4 * b + 3);
            body += &format!(
                "    let wt{b}{t} = vec4<f32>(wc{j0}.{t}, wc{j1}.{t}, wc{j2}.{t}, wc{j3}.{t});\n"
            );
        }
        for i in 0..tm {
            for b in 0..nb {
                body += &format!(
                    "    acc[{}] = fma(vec4<f32>(xr{i}.{t}), wt{b}{t}, acc[{}]);\n",
                    i * nb + b,
                    i * nb + b
                );
            }
        }
    }
    let src = format!(
        r#"
struct P {{ m: u32, n: u32, k: u32, _p: u32 }}
@group(0) @binding(0) var<uniform> p: P;
{decl}
@group(0) @binding(3) var<storage, read_write> y: array<f32>;
@compute @workgroup_size({wgx}, {wgy}, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {{
    let row0 = (wid.y * {wgy}u + lid.y) * {tm}u;
    let col0 = (wid.x * {wgx}u + lid.x) * {tn}u;
    if (row0 >= p.m || col0 >= p.n) {{ return; }}
    let kq = p.k / 4u;
    var acc: array<vec4<f32>, {na}>;
{hoisted}    for (var q = 0u; q < kq; q = q + 1u) {{
{body}    }}
    for (var r = 0u; r < {tm}u; r = r + 1u) {{
        let row = row0 + r;
        if (row >= p.m) {{ break; }}
        for (var c = 0u; c < {tn}u; c = c + 1u) {{
            let col = col0 + c;
            if (col >= p.n) {{ break; }}
            y[row * p.n + col] = acc[r * {nb}u + c / 4u][c % 4u];
        }}
    }}
}}
"#,
        na = tm * nb,
        decl = if arrays {
            "@group(0) @binding(1) var<storage, read> xv: array<vec4<f32>>;\n@group(0) @binding(2) var<storage, read> wv: array<vec4<f32>>;"
        } else {
            "@group(0) @binding(1) var<storage, read> xs: array<f32>;\n@group(0) @binding(2) var<storage, read> ws: array<f32>;"
        }
    );
    let src = if named {
        let na = (tm * nb) as usize;
        let mut s = src.replace(
            &format!("    var acc: array<vec4<f32>, {na}>;\n"),
            &(0..na)
                .map(|a| format!("    var acc{a} = vec4<f32>(0.0);\n"))
                .collect::<String>(),
        );
        for a in 0..na {
            s = s.replace(&format!("acc[{a}]"), &format!("acc{a}"));
        }
        let store_loop = s.find("    for (var r = 0u;").expect("store loop");
        let end = s.rfind("}").unwrap();
        let mut stores = String::new();
        for i in 0..tm {
            for j in 0..tn {
                let c = ["x", "y", "z", "w"][(j % 4) as usize];
                stores += &format!(
                    "    if (row0 + {i}u < p.m && col0 + {j}u < p.n) {{ y[(row0 + {i}u) * p.n + col0 + {j}u] = acc{}.{c}; }}\n",
                    i * nb + j / 4
                );
            }
        }
        format!("{}{stores}{}", &s[..store_loop], &s[end..])
    } else {
        src
    };
    Variant {
        name: format!(
            "{} {tm}x{tn} wg {wgx}x{wgy}{}{}",
            if arrays { "vec4-K" } else { "4scalar-K" },
            if named { " named" } else { "" },
            if registers { " registers PROBE" } else { "" }
        ),
        src,
        wg: (wgx, wgy),
        tile: (tm, tn),
        checks: true,
    }
}

/// Scalar accumulators a{i}_{j} of a TM x TN block: their declarations and their guarded stores
/// (rows row0.., columns col0..).
fn scalar_block(tm: u32, tn: u32) -> (String, String) {
    let mut decl = String::new();
    let mut store = String::new();
    for i in 0..tm {
        for j in 0..tn {
            decl += &format!("    var a{i}_{j} = 0.0;\n");
            store += &format!(
                "    if (row0 + {i}u < p.m && col0 + {j}u < p.n) {{ y[(row0 + {i}u) * p.n + col0 + {j}u] = a{i}_{j}; }}\n"
            );
        }
    }
    (decl, store)
}

/// Rows shared by the workgroup (from workgroup_id only, so every X load is uniform: llvmpipe
/// can load it once and broadcast it) and the lanes along N, each with its own TN rows of W as
/// vec4 words along K (a per-lane gather); no early return before the loop (clamped indices,
/// guarded stores), so the loads stay uniform. Scalar accumulators, k ascending: the same bits.
fn uniform_rows(tm: u32, tn: u32, wgx: u32) -> Variant {
    uniform_rows_with(tm, tn, wgx, false)
}

/// `probe`: every lane takes column block 0 of its workgroup, so W's loads are uniform too (a
/// timing probe of how much the per-lane loads cost; its output is not a product).
fn uniform_rows_with(tm: u32, tn: u32, wgx: u32, probe: bool) -> Variant {
    let mut body = String::new();
    for i in 0..tm {
        body += &format!("    let xr{i} = xv[min(row0 + {i}u, p.m - 1u) * kq + q];\n");
    }
    for j in 0..tn {
        body += &format!("    let wc{j} = wv[min(col0 + {j}u, p.n - 1u) * kq + q];\n");
    }
    for t in ["x", "y", "z", "w"] {
        for i in 0..tm {
            for j in 0..tn {
                body += &format!("    a{i}_{j} = fma(xr{i}.{t}, wc{j}.{t}, a{i}_{j});\n");
            }
        }
    }
    let (decl, store) = scalar_block(tm, tn);
    let src = format!(
        r#"
struct P {{ m: u32, n: u32, k: u32, _p: u32 }}
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> xv: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> wv: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;
@compute @workgroup_size({wgx}, 1, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {{
    let row0 = wid.y * {tm}u;
    let col0 = (wid.x * {wgx}u + {lane}) * {tn}u;
    let kq = p.k / 4u;
{decl}    for (var q = 0u; q < kq; q = q + 1u) {{
{body}    }}
{store}}}
"#,
        lane = if probe { "0u" } else { "lid.x" }
    );
    Variant {
        name: format!(
            "uniform-rows {tm}x{tn} wg {wgx}{}",
            if probe { " PROBE" } else { "" }
        ),
        src,
        wg: (wgx, 1),
        tile: (tm, tn),
        checks: true,
    }
}

/// Rows through the subgroup (lavapipe: 8 lanes, one SIMD register): lane l of a subgroup loads
/// the K quad of row l (l < R) and of its own TN columns of W, and every lane takes each row's
/// quad from its lane with `subgroupBroadcast` (a register shuffle on llvmpipe) instead of
/// loading it: 1 + TN per-lane loads per quad for R x TN x 4 fmas, against TM + TN for a TM x TN
/// block. Workgroup of 64: eight subgroups of 8 lanes, the lanes along N and the subgroups along
/// M (naga takes the subgroup builtins in 1-d workgroups only), tile 8R x 8TN; no
/// early return (the subgroup operation wants every lane), clamped loads, guarded stores; k
/// ascending with one fma each: the same bits. Needs subgroups of exactly 8 (checked).
fn subgroup_rows(r: u32, tn: u32) -> Variant {
    subgroup_rows_along(r, tn, false)
}

/// `along_n`: the eight subgroups of a workgroup side by side along N (tile R x 64TN: small M
/// wastes no subgroup), else stacked along M (tile 8R x 8TN).
fn subgroup_rows_along(r: u32, tn: u32, along_n: bool) -> Variant {
    let mut body = String::new();
    body += "    let xq = xv[min(row0 + min(lane, RM1), p.m - 1u) * kq + q];\n";
    for j in 0..tn {
        body += &format!("    let wc{j} = wv[min(col0 + {j}u, p.n - 1u) * kq + q];\n");
    }
    for i in 0..r {
        body += &format!("    let xr{i} = subgroupBroadcast(xq, {i}u);\n");
    }
    for t in ["x", "y", "z", "w"] {
        for i in 0..r {
            for j in 0..tn {
                body += &format!("    a{i}_{j} = fma(xr{i}.{t}, wc{j}.{t}, a{i}_{j});\n");
            }
        }
    }
    let (decl, store) = scalar_block(r, tn);
    let src = format!(
        r#"

struct P {{ m: u32, n: u32, k: u32, _p: u32 }}
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read> xv: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> wv: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;
const RM1: u32 = {rm1}u;
@compute @workgroup_size(64, 1, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(subgroup_id) sg: u32,
        @builtin(subgroup_invocation_id) lane: u32) {{
    let row0 = {row0};
    let col0 = {col0};
    let kq = p.k / 4u;
{decl}    for (var q = 0u; q < kq; q = q + 1u) {{
{body}    }}
{store}}}
"#,
        rm1 = r - 1,
        row0 = if along_n {
            format!("wid.y * {r}u")
        } else {
            format!("(wid.y * 8u + sg) * {r}u")
        },
        col0 = if along_n {
            format!("(wid.x * 64u + sg * 8u + lane) * {tn}u")
        } else {
            format!("(wid.x * 8u + lane) * {tn}u")
        },
    );
    Variant {
        name: format!(
            "subgroup-rows {r}x{tn}{}",
            if along_n { " along N" } else { "" }
        ),
        src,
        // the grid's arithmetic: 8 lanes along N, 8 subgroups along M (or N)
        wg: if along_n { (64, 1) } else { (8, 8) },
        tile: (r, tn),
        checks: true,
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let ctx = engine::Context::new(&engine::ContextOptions::default())?;
    let dev = ctx.device();
    let queue = ctx.queue();
    println!(
        "adapter: {} ({} {})",
        ctx.adapter_info().name,
        ctx.adapter_info().driver,
        ctx.adapter_info().driver_info
    );
    let mut shapes: Vec<(u32, u32, u32)> = std::env::args()
        .skip(1)
        .map(|s| {
            let v: Vec<u32> = s.split(',').map(|t| t.parse().unwrap()).collect();
            (v[0], v[1], v[2])
        })
        .collect();
    if shapes.is_empty() {
        shapes = vec![(514, 1024, 1024), (128, 1536, 384), (16, 1536, 384)];
    }
    let variants = vec![
        scalar4x4(8, 8),
        scalar4x4(16, 4),
        vec4k(4, 4, 8, 8),
        vec4k(4, 4, 16, 4),
        vec4k(4, 8, 8, 8),
        vec4k(8, 4, 8, 8),
        vec4k(2, 8, 16, 4),
        vec4k(4, 4, 64, 1),
        vec4k(1, 8, 64, 1),
        vec4k_with(4, 4, 8, 8, false),
        vec4k_with(8, 4, 8, 8, false),
        uniform_rows(4, 4, 64),
        uniform_rows(8, 2, 64),
        uniform_rows(16, 1, 64),
        uniform_rows(8, 1, 64),
        uniform_rows(8, 2, 8),
        uniform_rows(8, 2, 32),
        uniform_rows_with(4, 4, 64, true),
        uniform_rows_with(16, 1, 64, true),
        // what bounds vec4-K: its loads' checks, its loads at all
        vec4k_unchecked(4, 4, 8, 8),
        vec4k_named(4, 4, 8, 8),
        vec4k_named(2, 4, 8, 8),
        vec4k_named(4, 8, 8, 8),
        vec4k_probe(4, 4, 8, 8, true, true, false),
        vec4k_probe(4, 4, 8, 8, true, true, true),
        vec4k_probe(2, 4, 8, 8, true, true, true),
    ];
    let mut variants = variants;
    // the subgroup kernels where the adapter's subgroups are 8 lanes wide (llvmpipe on AVX2)
    let info = ctx.adapter_info();
    if dev.features().contains(wgpu::Features::SUBGROUP)
        && info.subgroup_min_size == 8
        && info.subgroup_max_size == 8
    {
        for (r, tn) in [(4, 4), (8, 2), (8, 4), (4, 8), (8, 1)] {
            variants.push(subgroup_rows(r, tn));
        }
        for (r, tn) in [(8, 2), (8, 4), (4, 4)] {
            variants.push(subgroup_rows_along(r, tn, true));
        }
    } else {
        println!(
            "no subgroup kernels: subgroups {}..{}",
            info.subgroup_min_size, info.subgroup_max_size
        );
    }
    // MATMUL_LAB_FILTER=a,b: only the variants whose name contains one of them (and the first,
    // the reference every other is checked against)
    let variants: Vec<Variant> = match std::env::var("MATMUL_LAB_FILTER") {
        Ok(f) => variants
            .into_iter()
            .enumerate()
            .filter(|(i, v)| *i == 0 || f.split(',').any(|p| v.name.contains(p)))
            .map(|(_, v)| v)
            .collect(),
        Err(_) => variants,
    };
    for &(m, n, k) in &shapes {
        let xs: Vec<f32> = (0..m * k)
            .map(|i| ((i * 7919 % 1000) as f32) / 1000.0 - 0.5)
            .collect();
        let ws: Vec<f32> = (0..n * k)
            .map(|i| ((i * 104729 % 997) as f32) / 997.0 - 0.5)
            .collect();
        let mk = |d: &[f32]| {
            dev.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: None,
                contents: bytemuck::cast_slice(d),
                usage: wgpu::BufferUsages::STORAGE,
            })
        };
        let (xb, wb) = (mk(&xs), mk(&ws));
        let yb = dev.create_buffer(&wgpu::BufferDescriptor {
            label: None,
            size: (m * n * 4) as u64,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        let rb = dev.create_buffer(&wgpu::BufferDescriptor {
            label: None,
            size: (m * n * 4) as u64,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let pb = dev.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: None,
            contents: bytemuck::cast_slice(&[m, n, k, 0u32]),
            usage: wgpu::BufferUsages::UNIFORM,
        });
        let flops = 2.0 * m as f64 * n as f64 * k as f64;
        let mut reference: Option<Vec<f32>> = None;
        println!("M={m} N={n} K={k}");
        for v in &variants {
            let desc = wgpu::ShaderModuleDescriptor {
                label: None,
                source: wgpu::ShaderSource::Wgsl(v.src.as_str().into()),
            };
            let module = if v.checks {
                dev.create_shader_module(desc)
            } else {
                // SAFETY: the lab's kernels clamp every index into its buffer (min(.., m - 1)
                // and min(.., n - 1) on every row and column, K a multiple of 4) and their loops
                // are bounded by K, so no check that naga would add can fire
                unsafe {
                    dev.create_shader_module_trusted(desc, wgpu::ShaderRuntimeChecks::unchecked())
                }
            };
            let pipe = dev.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: None,
                layout: None,
                module: &module,
                entry_point: Some("main"),
                compilation_options: Default::default(),
                cache: None,
            });
            let bg = dev.create_bind_group(&wgpu::BindGroupDescriptor {
                label: None,
                layout: &pipe.get_bind_group_layout(0),
                entries: &[
                    wgpu::BindGroupEntry {
                        binding: 0,
                        resource: pb.as_entire_binding(),
                    },
                    wgpu::BindGroupEntry {
                        binding: 1,
                        resource: xb.as_entire_binding(),
                    },
                    wgpu::BindGroupEntry {
                        binding: 2,
                        resource: wb.as_entire_binding(),
                    },
                    wgpu::BindGroupEntry {
                        binding: 3,
                        resource: yb.as_entire_binding(),
                    },
                ],
            });
            let groups = (n.div_ceil(v.wg.0 * v.tile.1), m.div_ceil(v.wg.1 * v.tile.0));
            let run = |reps: u32| {
                let mut enc = dev.create_command_encoder(&Default::default());
                {
                    let mut pass = enc.begin_compute_pass(&Default::default());
                    pass.set_pipeline(&pipe);
                    pass.set_bind_group(0, &bg, &[]);
                    for _ in 0..reps {
                        pass.dispatch_workgroups(groups.0, groups.1, 1);
                    }
                }
                enc.copy_buffer_to_buffer(&yb, 0, &rb, 0, (m * n * 4) as u64);
                queue.submit([enc.finish()]);
                dev.poll(wgpu::PollType::wait_indefinitely()).unwrap();
            };
            run(1); // compile, warm
            let mut reps = 1;
            let secs = loop {
                let t = Instant::now();
                run(reps);
                let s = t.elapsed().as_secs_f64();
                if s > 0.5 || reps > 1000 {
                    break s / reps as f64;
                }
                reps *= 2;
            };
            let slice = rb.slice(..);
            slice.map_async(wgpu::MapMode::Read, |_| {});
            dev.poll(wgpu::PollType::wait_indefinitely()).unwrap();
            let out: Vec<f32> = bytemuck::cast_slice(&slice.get_mapped_range().unwrap()).to_vec();
            rb.unmap();
            let same = match &reference {
                // every lane of a probe computes the same column: only its time means anything
                _ if v.name.ends_with("PROBE") => "timing only".to_string(),
                None => {
                    reference = Some(out);
                    "reference".to_string()
                }
                Some(r) => {
                    let diff = r
                        .iter()
                        .zip(&out)
                        .map(|(a, b)| (a - b).abs())
                        .fold(0.0f32, f32::max);
                    format!("max |diff| {diff:e}")
                }
            };
            println!(
                "  {:<24} {:8.2} ms {:7.2} GFLOP/s  {same}",
                v.name,
                secs * 1e3,
                flops / secs / 1e9
            );
        }
    }
    Ok(())
}
