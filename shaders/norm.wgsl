// Row normalisation, one workgroup per row, statistics in f32 with a workgroup reduction
// (reduce.wgsl, or reduce_subgroup.wgsl where the context uses subgroups).
//   MODE 0 LayerNorm (PyTorch):  y = (x - mean) * rsqrt(var + eps) * w + b   (biased variance)
//   MODE 1 T5 RMSNorm:           y = w * x * rsqrt(mean(x²) + eps)
//   MODE 2 Gemma RMSNorm:        y = (1 + w) * x * rsqrt(mean(x²) + eps)
//   MODE 3 LayerNorm, no affine: y = (x - mean) * rsqrt(var + eps)
//
//   norm_modulated (adaLN): y = LN_plain(x) * (1 + scale[g]) + shift[g], g = row / group
//
// x: (R, D) f32, row stride x_rs;  w, b: (D,) words of W_DTYPE;  y: (R, D) f32, row stride y_rs
// modv: (R / group, ·) f32; shift at shift_offset + g·mod_rs, scale at scale_offset + g·mod_rs
//
// Backward (norm_backward, norm_modulated_backward), with x̂ = (x − μ)·rsqrt(σ² + ε) (μ = 0 for
// the RMS modes) and dx̂ = dy ⊙ w_eff (w, 1 + w, 1, or 1 + scale[g]):
//   LayerNorm modes:  dx = rsqrt(σ² + ε)·(dx̂ − mean(dx̂) − x̂·mean(dx̂ ⊙ x̂))
//   RMS modes:        dx = rsqrt(mean(x²) + ε)·(dx̂ − x̂·mean(dx̂ ⊙ x̂))
// written to y; g = dy ⊙ x̂ (for dw and d scale) to gx.  dy, gx: (R, D) f32 contiguous

struct Params {
    rows: u32, d: u32, x_rs: u32, y_rs: u32,
    x_offset: u32, y_offset: u32, eps: f32, group: u32,
    mod_rs: u32, shift_offset: u32, scale_offset: u32, _p0: u32,
}

override MODE: u32 = 0u;
override W_DTYPE: u32 = 0u;

const WG: u32 = 64u;

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> w: array<u32>;
@group(0) @binding(3) var<storage, read> bias: array<u32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;
@group(0) @binding(5) var<storage, read> modv: array<f32>;

@group(0) @binding(6) var<storage, read> dy: array<f32>;
@group(0) @binding(7) var<storage, read_write> gx: array<f32>;

var<workgroup> red: array<f32, WG>;

@compute @workgroup_size(WG, 1, 1)
fn norm(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        id: Invocation) {
    let t = id.index;
    let row = linear_workgroup(wid, nwg);
    if (row >= P.rows) { return; } // uniform per workgroup: barriers stay in uniform control flow
    let xb = P.x_offset + row * P.x_rs;
    let yb = P.y_offset + row * P.y_rs;
    let n = f32(P.d);

    var mean = 0.0;
    if (MODE == 0u || MODE == 3u) {
        var s = 0.0;
        for (var j = t; j < P.d; j = j + WG) { s = s + x[xb + j]; }
        mean = workgroup_sum(s, id) / n;
    }
    var s2 = 0.0;
    for (var j = t; j < P.d; j = j + WG) {
        let c = x[xb + j] - mean;
        s2 = fma(c, c, s2);
    }
    let inv = inverseSqrt(workgroup_sum(s2, id) / n + P.eps);

    for (var j = t; j < P.d; j = j + WG) {
        var v = (x[xb + j] - mean) * inv;
        if (MODE != 3u) {
            let wj = decode(w[word_index(j, W_DTYPE)], j, W_DTYPE);
            if (MODE == 2u) { v = v * (1.0 + wj); } else { v = v * wj; }
        }
        if (MODE == 0u) { v = v + decode(bias[word_index(j, W_DTYPE)], j, W_DTYPE); }
        y[yb + j] = v;
    }
}

@compute @workgroup_size(WG, 1, 1)
fn norm_modulated(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                  id: Invocation) {
    let t = id.index;
    let row = linear_workgroup(wid, nwg);
    if (row >= P.rows) { return; }
    let xb = P.x_offset + row * P.x_rs;
    let yb = P.y_offset + row * P.y_rs;
    let n = f32(P.d);
    var s = 0.0;
    for (var j = t; j < P.d; j = j + WG) { s = s + x[xb + j]; }
    let mean = workgroup_sum(s, id) / n;
    var s2 = 0.0;
    for (var j = t; j < P.d; j = j + WG) {
        let c = x[xb + j] - mean;
        s2 = fma(c, c, s2);
    }
    let inv = inverseSqrt(workgroup_sum(s2, id) / n + P.eps);
    let mb = (row / P.group) * P.mod_rs;
    for (var j = t; j < P.d; j = j + WG) {
        let v = (x[xb + j] - mean) * inv;
        y[yb + j] = fma(v, 1.0 + modv[mb + P.scale_offset + j], modv[mb + P.shift_offset + j]);
    }
}

// The row's mean (0 for the RMS modes) and rsqrt(variance + eps), as the forward computes them.
fn row_stats(xb: u32, id: Invocation, centred: bool) -> vec2<f32> {
    let t = id.index;
    let n = f32(P.d);
    var mean = 0.0;
    if (centred) {
        var s = 0.0;
        for (var j = t; j < P.d; j = j + WG) { s = s + x[xb + j]; }
        mean = workgroup_sum(s, id) / n;
    }
    var s2 = 0.0;
    for (var j = t; j < P.d; j = j + WG) {
        let c = x[xb + j] - mean;
        s2 = fma(c, c, s2);
    }
    return vec2<f32>(mean, inverseSqrt(workgroup_sum(s2, id) / n + P.eps));
}

// The effective weight w_eff of column j (the modulation's scale at mb in adaLN).
fn weight_eff(j: u32, mb: u32, modulated: bool) -> f32 {
    if (modulated) { return 1.0 + modv[mb + j]; }
    if (MODE == 0u || MODE == 1u) { return decode(w[word_index(j, W_DTYPE)], j, W_DTYPE); }
    if (MODE == 2u) { return 1.0 + decode(w[word_index(j, W_DTYPE)], j, W_DTYPE); }
    return 1.0;
}

// dx (to y) and dy ⊙ x̂ (to gx) of one row, given the effective weight of each column.
fn row_backward(row: u32, id: Invocation, centred: bool, modulated: bool) {
    let t = id.index;
    let xb = P.x_offset + row * P.x_rs;
    let yb = P.y_offset + row * P.y_rs;
    let db = row * P.d;
    let n = f32(P.d);
    let st = row_stats(xb, id, centred);
    let mb = (row / P.group) * P.mod_rs + P.scale_offset;
    var s1 = 0.0;
    var s2 = 0.0;
    for (var j = t; j < P.d; j = j + WG) {
        let xh = (x[xb + j] - st.x) * st.y;
        let we = weight_eff(j, mb, modulated);
        let dxh = dy[db + j] * we;
        s1 = s1 + dxh;
        s2 = fma(dxh, xh, s2);
    }
    let m1 = select(0.0, workgroup_sum(s1, id) / n, centred);
    let m2 = workgroup_sum(s2, id) / n;
    for (var j = t; j < P.d; j = j + WG) {
        let xh = (x[xb + j] - st.x) * st.y;
        let we = weight_eff(j, mb, modulated);
        let g = dy[db + j];
        y[yb + j] = st.y * (g * we - m1 - xh * m2);
        gx[db + j] = g * xh;
    }
}

@compute @workgroup_size(WG, 1, 1)
fn norm_backward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                 id: Invocation) {
    let row = linear_workgroup(wid, nwg);
    if (row >= P.rows) { return; }
    row_backward(row, id, MODE == 0u || MODE == 3u, false);
}

@compute @workgroup_size(WG, 1, 1)
fn norm_modulated_backward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                           id: Invocation) {
    let row = linear_workgroup(wid, nwg);
    if (row >= P.rows) { return; }
    row_backward(row, id, true, true);
}

// norm_backward_rows, norm_modulated_backward_rows: the same backward with one invocation per
// row (consecutive invocations, consecutive rows) and its sums serial in registers: no
// workgroup memory, no barriers. llvmpipe runs a workgroup's invocations as SIMD lanes and
// splits a shader at every barrier, so on CPU adapters this beats the workgroup per row above
// (docs/performance.md); GPUs keep the workgroups (a row's columns spread over the threads).
const ROWS_WG: u32 = 64u;

fn row_backward_serial(row: u32, centred: bool, modulated: bool) {
    let xb = P.x_offset + row * P.x_rs;
    let yb = P.y_offset + row * P.y_rs;
    let db = row * P.d;
    let n = f32(P.d);
    let mb = (row / P.group) * P.mod_rs + P.scale_offset;
    var mean = 0.0;
    if (centred) {
        var s = 0.0;
        for (var j = 0u; j < P.d; j = j + 1u) { s = s + x[xb + j]; }
        mean = s / n;
    }
    var sq = 0.0;
    for (var j = 0u; j < P.d; j = j + 1u) {
        let c = x[xb + j] - mean;
        sq = fma(c, c, sq);
    }
    let inv = inverseSqrt(sq / n + P.eps);
    var s1 = 0.0;
    var s2 = 0.0;
    for (var j = 0u; j < P.d; j = j + 1u) {
        let xh = (x[xb + j] - mean) * inv;
        let dxh = dy[db + j] * weight_eff(j, mb, modulated);
        s1 = s1 + dxh;
        s2 = fma(dxh, xh, s2);
    }
    let m1 = select(0.0, s1 / n, centred);
    let m2 = s2 / n;
    for (var j = 0u; j < P.d; j = j + 1u) {
        let xh = (x[xb + j] - mean) * inv;
        let g = dy[db + j];
        y[yb + j] = inv * (g * weight_eff(j, mb, modulated) - m1 - xh * m2);
        gx[db + j] = g * xh;
    }
}

@compute @workgroup_size(ROWS_WG, 1, 1)
fn norm_backward_rows(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                      @builtin(local_invocation_index) t: u32) {
    let row = linear_workgroup(wid, nwg) * ROWS_WG + t;
    if (row >= P.rows) { return; }
    row_backward_serial(row, MODE == 0u || MODE == 3u, false);
}

@compute @workgroup_size(ROWS_WG, 1, 1)
fn norm_modulated_backward_rows(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                                @builtin(local_invocation_index) t: u32) {
    let row = linear_workgroup(wid, nwg) * ROWS_WG + t;
    if (row >= P.rows) { return; }
    row_backward_serial(row, true, true);
}
