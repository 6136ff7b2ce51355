// Row normalisation, one workgroup per row, statistics in f32 with a workgroup tree reduction.
//   MODE 0 LayerNorm (PyTorch):  y = (x - mean) * rsqrt(var + eps) * w + b   (biased variance)
//   MODE 1 T5 RMSNorm:           y = w * x * rsqrt(mean(x²) + eps)
//   MODE 2 Gemma RMSNorm:        y = (1 + w) * x * rsqrt(mean(x²) + eps)
//   MODE 3 LayerNorm, no affine: y = (x - mean) * rsqrt(var + eps)
//
//   norm_modulated (adaLN): y = LN_plain(x) * (1 + scale[g]) + shift[g], g = row / group
//
// x: (R, D) f32, row stride x_rs;  w, b: (D,) words of W_DTYPE;  y: (R, D) f32, row stride y_rs
// modv: (R / group, ·) f32; shift at shift_offset + g·mod_rs, scale at scale_offset + g·mod_rs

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

var<workgroup> red: array<f32, WG>;

fn workgroup_sum(v: f32, t: u32) -> f32 {
    red[t] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s = s >> 1u) {
        if (t < s) { red[t] = red[t] + red[t + s]; }
        workgroupBarrier();
    }
    let total = red[0];
    workgroupBarrier();
    return total;
}

@compute @workgroup_size(WG, 1, 1)
fn norm(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) t: u32) {
    let row = linear_workgroup(wid, nwg);
    if (row >= P.rows) { return; } // uniform per workgroup: barriers stay in uniform control flow
    let xb = P.x_offset + row * P.x_rs;
    let yb = P.y_offset + row * P.y_rs;
    let n = f32(P.d);

    var mean = 0.0;
    if (MODE == 0u || MODE == 3u) {
        var s = 0.0;
        for (var j = t; j < P.d; j = j + WG) { s = s + x[xb + j]; }
        mean = workgroup_sum(s, t) / n;
    }
    var s2 = 0.0;
    for (var j = t; j < P.d; j = j + WG) {
        let c = x[xb + j] - mean;
        s2 = fma(c, c, s2);
    }
    let inv = inverseSqrt(workgroup_sum(s2, t) / n + P.eps);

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
                  @builtin(local_invocation_index) t: u32) {
    let row = linear_workgroup(wid, nwg);
    if (row >= P.rows) { return; }
    let xb = P.x_offset + row * P.x_rs;
    let yb = P.y_offset + row * P.y_rs;
    let n = f32(P.d);
    var s = 0.0;
    for (var j = t; j < P.d; j = j + WG) { s = s + x[xb + j]; }
    let mean = workgroup_sum(s, t) / n;
    var s2 = 0.0;
    for (var j = t; j < P.d; j = j + WG) {
        let c = x[xb + j] - mean;
        s2 = fma(c, c, s2);
    }
    let inv = inverseSqrt(workgroup_sum(s2, t) / n + P.eps);
    let mb = (row / P.group) * P.mod_rs;
    for (var j = t; j < P.d; j = j + WG) {
        let v = (x[xb + j] - mean) * inv;
        y[yb + j] = fma(v, 1.0 + modv[mb + P.scale_offset + j], modv[mb + P.shift_offset + j]);
    }
}
