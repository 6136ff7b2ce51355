// Element-wise ops over flat f32 arrays, 256 invocations per workgroup, 2-D workgroup grid.
//
// unary:  y[i] = act(alpha * a[i] + beta)                       ACT: see common.wgsl
// binary: y[i] = a[i] OP b[i % b_len]  (OP 0 add, 1 mul; b_len < n broadcasts b over rows)
// gated:  y[r, j] = act(a[r, j]) * a[r, j + F]  for a (R, 2F), y (R, F)  (T5 gated-GELU, SwiGLU)
// unary_grad: y[i] = b[i] * act'(a[i])        the backward of an activation: a the input, b dy
// gate_rows:  y[r, j] = a[r, j] * b[g_offset + (r / group)·g_rs + j]   for a (R, b_len)
//             (a row-group gate: the backward of an adaLN-zero gate)
// fill:   y[i] = beta
//
// a: (n,) f32;  b: (b_len,) f32 (gate_rows: any length);  y: (n,) f32

struct Params { n: u32, b_len: u32, alpha: f32, beta: f32, group: u32, g_offset: u32, g_rs: u32, _p0: u32, }

override ACT: u32 = 0u;
override OP: u32 = 0u;

// Invocations per workgroup, set by the Rust side (one element each).
override WG: u32;

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;

fn index(wid: vec3<u32>, nwg: vec3<u32>, t: u32) -> u32 {
    return linear_workgroup(wid, nwg) * WG + t;
}

@compute @workgroup_size(WG, 1, 1)
fn unary(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
         @builtin(local_invocation_index) t: u32) {
    let i = index(wid, nwg, t);
    if (i >= P.n) { return; }
    y[i] = activate(fma(P.alpha, a[i], P.beta), ACT);
}

@compute @workgroup_size(WG, 1, 1)
fn binary(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) t: u32) {
    let i = index(wid, nwg, t);
    if (i >= P.n) { return; }
    let bv = b[i % P.b_len];
    if (OP == 1u) { y[i] = a[i] * bv; } else { y[i] = a[i] + bv; }
}

// Here n = R * F and b_len = F.
@compute @workgroup_size(WG, 1, 1)
fn gated(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
         @builtin(local_invocation_index) t: u32) {
    let i = index(wid, nwg, t);
    if (i >= P.n) { return; }
    let f = P.b_len;
    let r = i / f;
    let j = i - r * f;
    y[i] = activate(a[r * 2u * f + j], ACT) * a[r * 2u * f + f + j];
}

@compute @workgroup_size(WG, 1, 1)
fn unary_grad(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_index) t: u32) {
    let i = index(wid, nwg, t);
    if (i >= P.n) { return; }
    y[i] = b[i] * activate_grad(a[i], ACT);
}

// Here b_len is the row length.
@compute @workgroup_size(WG, 1, 1)
fn gate_rows(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_index) t: u32) {
    let i = index(wid, nwg, t);
    if (i >= P.n) { return; }
    let r = i / P.b_len;
    let j = i - r * P.b_len;
    y[i] = a[i] * b[P.g_offset + (r / P.group) * P.g_rs + j];
}

@compute @workgroup_size(WG, 1, 1)
fn fill(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) t: u32) {
    let i = index(wid, nwg, t);
    if (i >= P.n) { return; }
    y[i] = P.beta;
}
