// Embedding gather: y[r, :] = table[ids[r], :]. Ids are range-checked on the host.
// ids: (R,) u32;  table: (V, D) words of W_DTYPE;  y: (R, D) f32

struct Params { rows: u32, d: u32, vocab: u32, _p0: u32, }

override W_DTYPE: u32 = 0u;

// Invocations per workgroup, set by the Rust side (one element each).
override WG: u32;

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> ids: array<u32>;
@group(0) @binding(2) var<storage, read> table: array<u32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;

@compute @workgroup_size(WG, 1, 1)
fn embedding(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_index) t: u32) {
    let i = linear_workgroup(wid, nwg) * WG + t;
    if (i >= P.rows * P.d) { return; }
    let r = i / P.d;
    let c = i - r * P.d;
    let e = min(ids[r], P.vocab - 1u) * P.d + c;
    y[i] = decode(table[word_index(e, W_DTYPE)], e, W_DTYPE);
}
