// Strided 4-D copy: y[o_off + Σ i_d·o_st_d] = x[x_off + Σ i_d·x_st_d] for i in shape.
// Transpose (permuted strides), slice (offset + smaller shape) and concat (one copy per input
// into an offset of the output) are all this kernel.
// x: f32, any 4-D strided view;  y: f32, any 4-D strided view of the same shape

struct Params {
    s0: u32, s1: u32, s2: u32, s3: u32,
    x_st0: u32, x_st1: u32, x_st2: u32, x_st3: u32,
    y_st0: u32, y_st1: u32, y_st2: u32, y_st3: u32,
    x_offset: u32, y_offset: u32, n: u32, _p0: u32,
}

// Invocations per workgroup, set by the Rust side (one element each).
override WG: u32;

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;

@compute @workgroup_size(WG, 1, 1)
fn copy_strided(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_index) t: u32) {
    let i = linear_workgroup(wid, nwg) * WG + t;
    if (i >= P.n) { return; }
    let i3 = i % P.s3;
    let i2 = (i / P.s3) % P.s2;
    let i1 = (i / (P.s3 * P.s2)) % P.s1;
    let i0 = i / (P.s3 * P.s2 * P.s1);
    let src = P.x_offset + i0 * P.x_st0 + i1 * P.x_st1 + i2 * P.x_st2 + i3 * P.x_st3;
    let dst = P.y_offset + i0 * P.y_st0 + i1 * P.y_st1 + i2 * P.y_st2 + i3 * P.y_st3;
    y[dst] = x[src];
}
