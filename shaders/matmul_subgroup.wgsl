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
    store_rows(array<vec2<f32>, 8>(a0, a1, a2, a3, a4, a5, a6, a7), row0, col0, b);
}

// The epilogue and store of a lane's 8 x 2 outputs (rows row0.., columns col0, col0 + 1).
fn store_rows(acc: array<vec2<f32>, 8>, row0: u32, col0: u32, b: u32) {
    var a = acc;
    for (var r = 0u; r < SG_ROWS; r = r + 1u) {
        let row = row0 + r;
        if (row >= P.m) { break; }
        for (var c = 0u; c < SG_COLS; c = c + 1u) {
            let col = col0 + c;
            if (col >= P.n) { break; }
            store_out(a[r][c], row, col, b);
        }
    }
}

// matmul_vec4_kn_sg: matmul_vec4_kn's NN product (W stored (K, N), f32; N and every W offset
// and stride a multiple of 4) with X (M, K) aligned as matmul_vec4 reads it (K and every X
// offset and stride a multiple of 4) and its rows shared through the subgroup as above: a
// linear's dX = dY·W. The same workgroup and tile as matmul_vec4_sg; lane l loads the K quad
// of row l, and per k the pair of W values of its own two columns as one vec2 word: 5 loads per
// quad for 64 fmas, against matmul_vec4_kn's 20. k ascending, one fma each: the same bits.
//
// wv2: (B, K, N) f32 as vec2s: element (b, k, n) at (w_offset + b*w_bs + k*w_rs + n) / 2
@group(0) @binding(2) var<storage, read> wv2: array<vec2<f32>>;

// a += x[k] * w_k for the four k of one quad (w_k: the row k pair), k ascending
fn fma_rows(a: vec2<f32>, x: vec4<f32>, w0: vec2<f32>, w1: vec2<f32>, w2: vec2<f32>, w3: vec2<f32>) -> vec2<f32> {
    var r = fma(vec2<f32>(x.x), w0, a);
    r = fma(vec2<f32>(x.y), w1, r);
    r = fma(vec2<f32>(x.z), w2, r);
    return fma(vec2<f32>(x.w), w3, r);
}

@compute @workgroup_size(64, 1, 1)
fn matmul_vec4_kn_sg(@builtin(workgroup_id) wid: vec3<u32>, @builtin(subgroup_id) sg: u32,
                     @builtin(subgroup_invocation_id) lane: u32) {
    let b = wid.z;
    let row0 = wid.y * SG_ROWS;
    let col0 = (wid.x * 64u + sg * 8u + lane) * SG_COLS;
    let xr = (P.x_offset + b * P.x_bs + min(row0 + lane, P.m - 1u) * P.x_rs) / 4u;
    // past the edge: the last pair (N is a multiple of 4, so n - 2 starts one), not stored
    let wc = (P.w_offset + b * P.w_bs + min(col0, P.n - 2u)) / 2u;
    let wrs = P.w_rs / 2u;
    var a0 = vec2<f32>(0.0);
    var a1 = vec2<f32>(0.0);
    var a2 = vec2<f32>(0.0);
    var a3 = vec2<f32>(0.0);
    var a4 = vec2<f32>(0.0);
    var a5 = vec2<f32>(0.0);
    var a6 = vec2<f32>(0.0);
    var a7 = vec2<f32>(0.0);
    for (var q = 0u; q < P.k / 4u; q = q + 1u) {
        let x = xv[xr + q];
        let wk = wc + 4u * q * wrs;
        let u0 = wv2[wk];
        let u1 = wv2[wk + wrs];
        let u2 = wv2[wk + 2u * wrs];
        let u3 = wv2[wk + 3u * wrs];
        a0 = fma_rows(a0, subgroupBroadcast(x, 0u), u0, u1, u2, u3);
        a1 = fma_rows(a1, subgroupBroadcast(x, 1u), u0, u1, u2, u3);
        a2 = fma_rows(a2, subgroupBroadcast(x, 2u), u0, u1, u2, u3);
        a3 = fma_rows(a3, subgroupBroadcast(x, 3u), u0, u1, u2, u3);
        a4 = fma_rows(a4, subgroupBroadcast(x, 4u), u0, u1, u2, u3);
        a5 = fma_rows(a5, subgroupBroadcast(x, 5u), u0, u1, u2, u3);
        a6 = fma_rows(a6, subgroupBroadcast(x, 6u), u0, u1, u2, u3);
        a7 = fma_rows(a7, subgroupBroadcast(x, 7u), u0, u1, u2, u3);
    }
    store_rows(array<vec2<f32>, 8>(a0, a1, a2, a3, a4, a5, a6, a7), row0, col0, b);
}

// matmul_vec4_kn_xt_sg: matmul_vec4_kn_xt's product (X stored (K, M) with M and every X offset
// and stride a multiple of 4; W (K, N) as above): a linear's dW = dYᵀ·X. The same workgroup and
// tile; for four k at a time lane l loads the vec4 of rows row0 + 4(l % 2) .. +3 at k0 + l / 2,
// so the subgroup's eight loads hold the 4 x 8 values its rows need, and row r at k0 + j comes
// from lane 2j + r / 4 by subgroupBroadcast; per k the lane's two W columns as one vec2 word.
// 5 loads per four k for 64 fmas, against matmul_vec4_kn_xt's 8 for 64. A K left over past the
// last four: one k at a time, lane l loading row l. k ascending, one fma each: the same bits.
fn fma_k(a: vec2<f32>, x: f32, w: vec2<f32>) -> vec2<f32> {
    return fma(vec2<f32>(x), w, a);
}

// one k for the lane's eight rows (lo: rows 0-3, hi: rows 4-7) and its W pair w
fn fma_k8(a: array<vec2<f32>, 8>, lo: vec4<f32>, hi: vec4<f32>, w: vec2<f32>) -> array<vec2<f32>, 8> {
    return array<vec2<f32>, 8>(fma_k(a[0], lo.x, w), fma_k(a[1], lo.y, w), fma_k(a[2], lo.z, w),
        fma_k(a[3], lo.w, w), fma_k(a[4], hi.x, w), fma_k(a[5], hi.y, w), fma_k(a[6], hi.z, w),
        fma_k(a[7], hi.w, w));
}

@compute @workgroup_size(64, 1, 1)
fn matmul_vec4_kn_xt_sg(@builtin(workgroup_id) wid: vec3<u32>, @builtin(subgroup_id) sg: u32,
                        @builtin(subgroup_invocation_id) lane: u32) {
    let b = wid.z;
    let row0 = wid.y * SG_ROWS;
    let col0 = (wid.x * 64u + sg * 8u + lane) * SG_COLS;
    let xb = P.x_offset + b * P.x_bs;
    // this lane's quad of rows (past M: the last quad; those rows are not stored)
    let xq = (xb + min(row0 + 4u * (lane % 2u), P.m - 4u)) / 4u;
    let xrs = P.x_rs / 4u;
    let wc = (P.w_offset + b * P.w_bs + min(col0, P.n - 2u)) / 2u;
    let wrs = P.w_rs / 2u;
    // the lane's 8 x 2 sums, row r at acc[r] (constant indices only: registers)
    var acc = array<vec2<f32>, 8>();
    let kq = P.k / 4u;
    for (var q = 0u; q < kq; q = q + 1u) {
        let k0 = 4u * q;
        let xs = xv[xq + (k0 + lane / 2u) * xrs];
        // k0 + j: rows 0-3 from lane 2j, rows 4-7 from lane 2j + 1
        acc = fma_k8(acc, subgroupBroadcast(xs, 0u), subgroupBroadcast(xs, 1u), wv2[wc + k0 * wrs]);
        acc = fma_k8(acc, subgroupBroadcast(xs, 2u), subgroupBroadcast(xs, 3u), wv2[wc + (k0 + 1u) * wrs]);
        acc = fma_k8(acc, subgroupBroadcast(xs, 4u), subgroupBroadcast(xs, 5u), wv2[wc + (k0 + 2u) * wrs]);
        acc = fma_k8(acc, subgroupBroadcast(xs, 6u), subgroupBroadcast(xs, 7u), wv2[wc + (k0 + 3u) * wrs]);
    }
    // the K left over: row l's value at k from lane l (component e % 4 of X's vec4 word)
    let xe = xb + min(row0 + lane, P.m - 1u);
    for (var k = 4u * kq; k < P.k; k = k + 1u) {
        let e = xe + k * P.x_rs;
        let v = xv[e / 4u][e % 4u];
        let lo = vec4<f32>(subgroupBroadcast(v, 0u), subgroupBroadcast(v, 1u),
                           subgroupBroadcast(v, 2u), subgroupBroadcast(v, 3u));
        let hi = vec4<f32>(subgroupBroadcast(v, 4u), subgroupBroadcast(v, 5u),
                           subgroupBroadcast(v, 6u), subgroupBroadcast(v, 7u));
        acc = fma_k8(acc, lo, hi, wv2[wc + k * wrs]);
    }
    store_rows(acc, row0, col0, b);
}
