// Losses, one workgroup for the whole batch (the flow-matching losses are small); the sum by a
// workgroup reduction (reduce.wgsl or reduce_subgroup.wgsl).
//
// mse_weighted: with per-element weights w (0 = padding):
//   loss = inv_denom · Σ_i w_i (v_i − u_i)²          written to out[0]
//   dv_i = 2 · inv_denom · w_i (v_i − u_i)           (the gradient of the loss)
// inv_denom is 1 / Σ w (the model's choice of what the mean is over).
// v, u, w: (n,) f32;  dv: (n,) f32;  out: (1,) f32

struct Params { n: u32, inv_denom: f32, _p0: u32, _p1: u32, }

const WG: u32 = 256u;

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> v: array<f32>;
@group(0) @binding(2) var<storage, read> u: array<f32>;
@group(0) @binding(3) var<storage, read> w: array<f32>;
@group(0) @binding(4) var<storage, read_write> dv: array<f32>;
@group(0) @binding(5) var<storage, read_write> out: array<f32>;

var<workgroup> red: array<f32, WG>;

@compute @workgroup_size(WG, 1, 1)
fn mse_weighted(id: Invocation) {
    let t = id.index;
    var s = 0.0;
    for (var i = t; i < P.n; i = i + WG) {
        let e = v[i] - u[i];
        let we = w[i] * e;
        dv[i] = 2.0 * P.inv_denom * we;
        s = fma(we, e, s);
    }
    let total = workgroup_sum(s, id);
    if (t == 0u) { out[0] = total * P.inv_denom; }
}
