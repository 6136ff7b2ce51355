// Optimiser steps on the device: the global gradient norm, its clipping factor, and AdamW.
// The sums are workgroup reductions (reduce.wgsl or reduce_subgroup.wgsl).
//
// sumsq:      partial[slot + wg] = Σ over the wg-th chunk of CHUNK elements of g²
// clip:       norm = sqrt(Σ partial[0..count]);  out = (norm, min(1, max_norm / (norm + 1e-6)))
// adamw:      torch.optim.AdamW with the gradient scaled by the clip factor (coef[1]):
//               g = coef·grad;  m = β1·m + (1 − β1)·g;  v = β2·v + (1 − β2)·g²
//               p = p·(1 − lr·wd) − (lr / bc1) · m / (sqrt(v) / sqrt(bc2) + eps)
//             bc1 = 1 − β1^t, bc2 = 1 − β2^t for step t (from the host)
// g, grad: (n,) f32;  p, m, v: (n,) f32;  partial: (count,) f32;  coef: (2,) f32

struct Params {
    n: u32, slot: u32, count: u32, max_norm: f32,
    lr: f32, beta1: f32, beta2: f32, eps: f32,
    wd: f32, bc1: f32, bc2: f32, _p0: u32,
}

const WG: u32 = 256u;
const CHUNK: u32 = 8192u;  // elements per sumsq workgroup

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> grad: array<f32>;
@group(0) @binding(2) var<storage, read_write> partial: array<f32>;
@group(0) @binding(3) var<storage, read_write> coef: array<f32>;
@group(0) @binding(4) var<storage, read_write> param: array<f32>;
@group(0) @binding(5) var<storage, read_write> m1: array<f32>;
@group(0) @binding(6) var<storage, read_write> m2: array<f32>;
@group(0) @binding(7) var<storage, read> scale: array<f32>;

var<workgroup> red: array<f32, WG>;

@compute @workgroup_size(WG, 1, 1)
fn sumsq(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
         id: Invocation) {
    let t = id.index;
    let wg = linear_workgroup(wid, nwg);
    var s = 0.0;
    for (var i = wg * CHUNK + t; i < min(P.n, (wg + 1u) * CHUNK); i = i + WG) {
        s = fma(grad[i], grad[i], s);
    }
    let total = workgroup_sum(s, id);
    if (t == 0u) { partial[P.slot + wg] = total; }
}

@compute @workgroup_size(WG, 1, 1)
fn clip(id: Invocation) {
    let t = id.index;
    var s = 0.0;
    for (var i = t; i < P.count; i = i + WG) { s = s + partial[i]; }
    let total = workgroup_sum(s, id);
    if (t == 0u) {
        let norm = sqrt(total);
        coef[0] = norm;
        coef[1] = min(1.0, P.max_norm / (norm + 1e-6));
    }
}

@compute @workgroup_size(WG, 1, 1)
fn adamw(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
         @builtin(local_invocation_index) t: u32) {
    let i = linear_workgroup(wid, nwg) * WG + t;
    if (i >= P.n) { return; }
    let g = grad[i] * scale[1];
    let m = P.beta1 * m1[i] + (1.0 - P.beta1) * g;
    let v = P.beta2 * m2[i] + (1.0 - P.beta2) * g * g;
    m1[i] = m;
    m2[i] = v;
    let p = param[i] * (1.0 - P.lr * P.wd);
    param[i] = p - (P.lr / P.bc1) * m / (sqrt(v) / sqrt(P.bc2) + P.eps);
}
