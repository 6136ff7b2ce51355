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

// ---- backward: dtable[v, :] += Σ_{r : ids[r] = v} dy[r, :] ----
// WGSL has no float atomics, so the rows are grouped by token id on the host (CSR) and one
// invocation sums one (id, column) in row order: deterministic, no two invocations write one
// element. Here P.rows counts the distinct ids U and `ids` holds them.
// ids: (U,) u32 the distinct ids;  starts: (U + 1,) u32 offsets into rows_of;
// rows_of: (R,) u32 the rows of dy grouped by id;  dy: (R, D) f32;  dtable: (V, D) f32 (accumulated)

@group(0) @binding(4) var<storage, read> starts: array<u32>;
@group(0) @binding(5) var<storage, read> rows_of: array<u32>;
@group(0) @binding(6) var<storage, read> dy: array<f32>;
@group(0) @binding(7) var<storage, read_write> dtable: array<f32>;

@compute @workgroup_size(WG, 1, 1)
fn embedding_backward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                      @builtin(local_invocation_index) t: u32) {
    let i = linear_workgroup(wid, nwg) * WG + t;
    if (i >= P.rows * P.d) { return; }
    let u = i / P.d;
    let c = i - u * P.d;
    var s = 0.0;
    for (var k = starts[u]; k < starts[u + 1u]; k = k + 1u) {
        s = s + dy[rows_of[k] * P.d + c];
    }
    let e = min(ids[u], P.vocab - 1u) * P.d + c;
    dtable[e] = dtable[e] + s;
}
