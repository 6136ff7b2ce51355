// matmul_vec4_sg: matmul_vec4's NT product (X and W as vec4 words along K, f32 or 16-bit W, no
// prologue) with X's rows shared through the subgroup instead of loaded by every invocation.
// Appended to matmul.wgsl (the same parameters, bindings and epilogue) as the MatmulSubgroup
// family, which is compiled only where Context::subgroup_matmul holds: wgpu's SUBGROUP feature
// and subgroups of exactly 8 lanes (the adapter's subgroup_min_size = subgroup_max_size = 8:
// lavapipe on AVX2, where a subgroup is one SIMD register and a broadcast one shuffle).
//
// On llvmpipe every storage load whose address differs between lanes is a loop over the lanes,
// and such loads, not the fmas, bound the 4x4 block: with its loads hoisted out of the K loop
// the same kernel runs 6-9x faster (examples/matmul_lab.rs, docs/performance.md). Here lane l
// loads the K quad of row l of the workgroup's 8 rows and the quads of its own 2 columns, and
// takes each row's quad from lane r with subgroupBroadcast: 3 loads per quad for 64 fmas,
// against 8 loads for the 4x4 block's 64.
//
// Workgroup of 64 = eight subgroups of 8 (naga takes subgroup builtins in 1-d workgroups only):
// rows wid.y*8 .. +7, subgroup s and lane l own columns (wid.x*64 + s*8 + l)*2 .. +1, so a
// workgroup covers 8 x 128 outputs (small M wastes no subgroup). No early return (a broadcast
// wants every lane); out-of-range rows and columns read clamped and are not stored. Each output
// sums its products in the same order (k ascending, one fma each) as `matmul`: the same bits.

const SG_ROWS: u32 = 8u;
const SG_COLS: u32 = 2u;

// a += x[k] * (w0[k], w1[k]) for the four k of one quad, k ascending (fma_quad's order)
fn fma_pair(a: vec2<f32>, x: vec4<f32>, w0: vec4<f32>, w1: vec4<f32>) -> vec2<f32> {
    var r = fma(vec2<f32>(x.x), vec2<f32>(w0.x, w1.x), a);
    r = fma(vec2<f32>(x.y), vec2<f32>(w0.y, w1.y), r);
    r = fma(vec2<f32>(x.z), vec2<f32>(w0.z, w1.z), r);
    return fma(vec2<f32>(x.w), vec2<f32>(w0.w, w1.w), r);
}

@compute @workgroup_size(64, 1, 1)
fn matmul_vec4_sg(@builtin(workgroup_id) wid: vec3<u32>, @builtin(subgroup_id) sg: u32,
                  @builtin(subgroup_invocation_id) lane: u32) {
    let b = wid.z;
    let row0 = wid.y * SG_ROWS;
    let col0 = (wid.x * 64u + sg * 8u + lane) * SG_COLS;
    var per = 4u;
    if (W_DTYPE != 0u) { per = 8u; }
    // this lane's row of the eight (lane < 8: subgroups of 8)
    let xr = (P.x_offset + b * P.x_bs + min(row0 + lane, P.m - 1u) * P.x_rs) / 4u;
    let wb = P.w_offset + b * P.w_bs;
    let w0 = (wb + min(col0, P.n - 1u) * P.w_rs) / per;
    let w1 = (wb + min(col0 + 1u, P.n - 1u) * P.w_rs) / per;
    var a0 = vec2<f32>(0.0);
    var a1 = vec2<f32>(0.0);
    var a2 = vec2<f32>(0.0);
    var a3 = vec2<f32>(0.0);
    var a4 = vec2<f32>(0.0);
    var a5 = vec2<f32>(0.0);
    var a6 = vec2<f32>(0.0);
    var a7 = vec2<f32>(0.0);
    for (var q = 0u; q < P.k / per; q = q + 1u) {
        let v0 = wv[w0 + q];
        let v1 = wv[w1 + q];
        // the first (f32: only) quad of K values in this word
        var x = xv[xr + q * (per / 4u)];
        var u0 = w_quad(v0, false);
        var u1 = w_quad(v1, false);
        a0 = fma_pair(a0, subgroupBroadcast(x, 0u), u0, u1);
        a1 = fma_pair(a1, subgroupBroadcast(x, 1u), u0, u1);
        a2 = fma_pair(a2, subgroupBroadcast(x, 2u), u0, u1);
        a3 = fma_pair(a3, subgroupBroadcast(x, 3u), u0, u1);
        a4 = fma_pair(a4, subgroupBroadcast(x, 4u), u0, u1);
        a5 = fma_pair(a5, subgroupBroadcast(x, 5u), u0, u1);
        a6 = fma_pair(a6, subgroupBroadcast(x, 6u), u0, u1);
        a7 = fma_pair(a7, subgroupBroadcast(x, 7u), u0, u1);
        if (W_DTYPE != 0u) {
            x = xv[xr + q * 2u + 1u];
            u0 = w_quad(v0, true);
            u1 = w_quad(v1, true);
            a0 = fma_pair(a0, subgroupBroadcast(x, 0u), u0, u1);
            a1 = fma_pair(a1, subgroupBroadcast(x, 1u), u0, u1);
            a2 = fma_pair(a2, subgroupBroadcast(x, 2u), u0, u1);
            a3 = fma_pair(a3, subgroupBroadcast(x, 3u), u0, u1);
            a4 = fma_pair(a4, subgroupBroadcast(x, 4u), u0, u1);
            a5 = fma_pair(a5, subgroupBroadcast(x, 5u), u0, u1);
            a6 = fma_pair(a6, subgroupBroadcast(x, 6u), u0, u1);
            a7 = fma_pair(a7, subgroupBroadcast(x, 7u), u0, u1);
        }
    }
    let acc = array<vec2<f32>, 8>(a0, a1, a2, a3, a4, a5, a6, a7);
    for (var r = 0u; r < SG_ROWS; r = r + 1u) {
        let row = row0 + r;
        if (row >= P.m) { break; }
        for (var c = 0u; c < SG_COLS; c = c + 1u) {
            let col = col0 + c;
            if (col >= P.n) { break; }
            store_out(acc[r][c], row, col, b);
        }
    }
}
