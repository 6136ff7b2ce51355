// Row softmax over the last dimension with max subtraction, y = softmax(scale * x), f32.
// One workgroup per row; the row max and sum by workgroup reductions (reduce.wgsl or
// reduce_subgroup.wgsl).
// x: (R, D) f32;  y: (R, D) f32
// softmax_backward: x holds the forward's y, dy the output gradient;
//   dx = scale · y ⊙ (dy − Σ_j dy_j·y_j)   dy, dx: (R, D) f32

struct Params { rows: u32, d: u32, scale: f32, _p0: u32, }

const WG: u32 = 64u;

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;
@group(0) @binding(3) var<storage, read> dy: array<f32>;
@group(0) @binding(4) var<storage, read_write> dx: array<f32>;

var<workgroup> red: array<f32, WG>;

@compute @workgroup_size(WG, 1, 1)
fn softmax(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           id: Invocation) {
    let t = id.index;
    let row = linear_workgroup(wid, nwg);
    if (row >= P.rows) { return; }
    let base = row * P.d;

    var m = -3.0e38;
    for (var j = t; j < P.d; j = j + WG) { m = max(m, P.scale * x[base + j]); }
    let row_max = workgroup_max(m, id);

    var sum = 0.0;
    for (var j = t; j < P.d; j = j + WG) { sum = sum + exp(P.scale * x[base + j] - row_max); }
    let inv = 1.0 / workgroup_sum(sum, id);

    for (var j = t; j < P.d; j = j + WG) { y[base + j] = exp(P.scale * x[base + j] - row_max) * inv; }
}

@compute @workgroup_size(WG, 1, 1)
fn softmax_backward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                    id: Invocation) {
    let t = id.index;
    let row = linear_workgroup(wid, nwg);
    if (row >= P.rows) { return; }
    let base = row * P.d;
    var s = 0.0;
    for (var j = t; j < P.d; j = j + WG) { s = fma(dy[base + j], x[base + j], s); }
    let dot = workgroup_sum(s, id);
    for (var j = t; j < P.d; j = j + WG) { dx[base + j] = P.scale * x[base + j] * (dy[base + j] - dot); }
}
