// Batched matmul with fused epilogue, register-blocked 4x4 outputs per invocation, no workgroup
// memory (on lavapipe barriers cost more than they save; docs/kernels.md). Two entry points:
// `matmul` (any layout, scalar loads) and `matmul_vec4` (NT with K and every X/W offset and
// stride aligned: vec4 loads along K; see its comment below).
//
//   NT (TRANS_W = 0): Y[b] = act(alpha * X[b] · W[b]ᵀ + bias) * scale * gate + R[b]   (nn.Linear, W (N, K))
//   NN (TRANS_W = 1): Y[b] = act(alpha * X[b] · W[b]  + bias) * scale * gate + R[b]   (W (K, N), e.g. P·V)
//   TRANS_X reads X[b] transposed (stored (K, M): the dW = dYᵀ·X of a linear's backward);
//   ACC adds the result to what Y holds (gradient accumulation).
//
// x:     (B, M, K) f32 at x_offset, row stride x_rs, batch stride x_bs ((B, K, M) if TRANS_X)
// w:     (B, N, K) or (B, K, N) words of W_DTYPE at w_offset, row stride w_rs, batch stride w_bs (0: shared)
// bias:  (N,) words of B_DTYPE          (read only if HAS_BIAS)
// scale: (N,) words of B_DTYPE          (read only if HAS_SCALE; LayerScale)
// gate:  (M / g_group, N) f32 at g_offset, row stride g_rs: row `row / g_group` (read only if
//        HAS_GATE; adaLN-zero gates, one row per environment)
// res:   (B, M, N) f32, row stride r_rs, batch stride r_bs (read only if HAS_RES)
// y:     (B, M, N) f32 at y_offset, row stride y_rs, batch stride y_bs
// pro:   (M / pro_group, ·) f32 modulation rows as vec4s (read only if PRO = 1, matmul_vec4,
//        B = 1): X's row r is first normalised, adaLN (DiT), X̂ = LN(X[r])·(1 + scale) + shift
//        with shift at pro_shift + g·pro_rs and scale at pro_scale + g·pro_rs, g = r / pro_group
//        (a multiple of 4, so the 4 rows of an invocation share their modulation row); the row
//        statistics (mean, then the biased variance around it, in f32) are computed once per
//        workgroup row; the same formula as shaders/norm.wgsl's norm_modulated

struct Params {
    m: u32, n: u32, k: u32, alpha: f32,
    x_offset: u32, x_rs: u32, x_bs: u32, g_offset: u32,
    w_offset: u32, w_rs: u32, w_bs: u32, g_rs: u32,
    y_offset: u32, y_rs: u32, y_bs: u32, g_group: u32,
    r_offset: u32, r_rs: u32, r_bs: u32, eps: f32,
    pro_shift: u32, pro_scale: u32, pro_rs: u32, pro_group: u32,
}

override W_DTYPE: u32 = 0u;
override B_DTYPE: u32 = 0u;
override TRANS_W: u32 = 0u;
override ACT: u32 = 0u;
override HAS_BIAS: bool = false;
override HAS_SCALE: bool = false;
override HAS_RES: bool = false;
override HAS_GATE: bool = false;
override TRANS_X: bool = false;
override ACC: bool = false;
// 1: the adaLN prologue of matmul_vec4 (above); 2: an affine LayerNorm prologue, γ at
// pro_scale and β at pro_shift (pro_rs = 0): X̂ = LN(X[r])·γ + β
override PRO: u32 = 0u;
// Workgroup shape, set by the Rust side (8x8, or 16x4 for skinny M).
override WG_X: u32;
override WG_Y: u32;
// Outputs per invocation along rows and columns (the 4x4 register block below).
const TILE: u32 = 4u;

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> w: array<u32>;
@group(0) @binding(3) var<storage, read> bias: array<u32>;
@group(0) @binding(4) var<storage, read> scale: array<u32>;
@group(0) @binding(5) var<storage, read> res: array<f32>;
@group(0) @binding(6) var<storage, read_write> y: array<f32>;
@group(0) @binding(7) var<storage, read> gate: array<f32>;
@group(0) @binding(8) var<storage, read> pro: array<vec4<f32>>;

// (mean, rsqrt(var + eps)) of each of the workgroup's rows (WG_Y * TILE of them)
var<workgroup> stats_s: array<vec2<f32>, 64>;

fn load_w(i: u32) -> f32 {
    return decode(w[word_index(i, W_DTYPE)], i, W_DTYPE);
}

@compute @workgroup_size(WG_X, WG_Y, 1)
fn matmul(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let row0 = (wid.y * WG_Y + lid.y) * TILE;
    let col0 = (wid.x * WG_X + lid.x) * TILE;
    if (row0 >= P.m || col0 >= P.n) { return; }
    let b = wid.z;

    // Out-of-range rows/columns read the last valid one (clamped) and are not stored.
    // Element (m, k) of X sits at xb + m*xms + k*xks.
    var xms = P.x_rs;
    var xks = 1u;
    if (TRANS_X) { xms = 1u; xks = P.x_rs; }
    let xb = P.x_offset + b * P.x_bs;
    let x0 = xb + min(row0, P.m - 1u) * xms;
    let x1 = xb + min(row0 + 1u, P.m - 1u) * xms;
    let x2 = xb + min(row0 + 2u, P.m - 1u) * xms;
    let x3 = xb + min(row0 + 3u, P.m - 1u) * xms;

    let wb = P.w_offset + b * P.w_bs;
    let c0 = min(col0, P.n - 1u);
    let c1 = min(col0 + 1u, P.n - 1u);
    let c2 = min(col0 + 2u, P.n - 1u);
    let c3 = min(col0 + 3u, P.n - 1u);
    // Element (n, k) of W sits at wb + n*cs + k*ks.
    var cs = P.w_rs;
    var ks = 1u;
    if (TRANS_W == 1u) { cs = 1u; ks = P.w_rs; }

    var a0 = vec4<f32>(0.0);
    var a1 = vec4<f32>(0.0);
    var a2 = vec4<f32>(0.0);
    var a3 = vec4<f32>(0.0);
    for (var kk = 0u; kk < P.k; kk = kk + 1u) {
        let kw = wb + kk * ks;
        let wv = vec4<f32>(load_w(kw + c0 * cs), load_w(kw + c1 * cs), load_w(kw + c2 * cs), load_w(kw + c3 * cs));
        let xk = kk * xks;
        a0 = fma(vec4<f32>(x[x0 + xk]), wv, a0);
        a1 = fma(vec4<f32>(x[x1 + xk]), wv, a1);
        a2 = fma(vec4<f32>(x[x2 + xk]), wv, a2);
        a3 = fma(vec4<f32>(x[x3 + xk]), wv, a3);
    }

    store_tile(array<vec4<f32>, 4>(a0, a1, a2, a3), row0, col0, b);
}

// The epilogue and the single store of one invocation's 4x4 block (rows row0.., columns col0..).
fn store_tile(tile: array<vec4<f32>, 4>, row0: u32, col0: u32, b: u32) {
    var acc = tile;
    for (var r = 0u; r < 4u; r = r + 1u) {
        let row = row0 + r;
        if (row >= P.m) { break; }
        for (var c = 0u; c < 4u; c = c + 1u) {
            let col = col0 + c;
            if (col >= P.n) { break; }
            store_out(acc[r][c], row, col, b);
        }
    }
}

// The epilogue of one output (row, col) of batch b from its sum of products, and its store.
fn store_out(sum: f32, row: u32, col: u32, b: u32) {
    var v = P.alpha * sum;
    if (HAS_BIAS) { v = v + decode(bias[word_index(col, B_DTYPE)], col, B_DTYPE); }
    v = activate(v, ACT);
    if (HAS_SCALE) { v = v * decode(scale[word_index(col, B_DTYPE)], col, B_DTYPE); }
    if (HAS_GATE) { v = v * gate[P.g_offset + (row / P.g_group) * P.g_rs + col]; }
    if (HAS_RES) { v = v + res[P.r_offset + b * P.r_bs + row * P.r_rs + col]; }
    let yi = P.y_offset + b * P.y_bs + row * P.y_rs + col;
    if (ACC) { v = v + y[yi]; }
    y[yi] = v;
}

// matmul_vec4: the NT product (TRANS_W = 0, TRANS_X off) with X and W read as vec4 words along
// K, for K a multiple of 4 (f32 weights) or 8 (f16/bf16) and every offset and stride of X and W
// a multiple of that. On lavapipe a storage load costs a loop over the SIMD lanes whatever its
// width, so one vec4 load does the work of four (docs/kernels.md, "Matmul"). Each output sums
// its products in the same order (k ascending, one fma each) as `matmul`: the same bits.
//
// xv: (B, M, K) f32 as vec4s: element (b, m, k) at (x_offset + b*x_bs + m*x_rs + k) / 4
// wv: (B, N, K) words of W_DTYPE as vec4<u32>: 4 f32 or 8 halves (even index in the low half)
@group(0) @binding(1) var<storage, read> xv: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> wv: array<vec4<u32>>;

// Four consecutive K values of a W row from its vec4 word: f32: the word; 16-bit: its low
// (x, y) or high (z, w) pair.
fn w_quad(v: vec4<u32>, high: bool) -> vec4<f32> {
    if (W_DTYPE == 0u) { return bitcast<vec4<f32>>(v); }
    let h = select(v.xy, v.zw, high);
    if (W_DTYPE == 1u) { return vec4<f32>(unpack2x16float(h.x), unpack2x16float(h.y)); }
    return vec4<f32>(bitcast<f32>(h.x << 16u), bitcast<f32>(h.x & 0xffff0000u),
                     bitcast<f32>(h.y << 16u), bitcast<f32>(h.y & 0xffff0000u));
}

// a[r] += x_r[k] * (w_c0[k], w_c1[k], w_c2[k], w_c3[k]) for the four k of one quad, k ascending
fn fma_quad(a: vec4<f32>, x: vec4<f32>, w0: vec4<f32>, w1: vec4<f32>, w2: vec4<f32>, w3: vec4<f32>) -> vec4<f32> {
    var r = fma(vec4<f32>(x.x), vec4<f32>(w0.x, w1.x, w2.x, w3.x), a);
    r = fma(vec4<f32>(x.y), vec4<f32>(w0.y, w1.y, w2.y, w3.y), r);
    r = fma(vec4<f32>(x.z), vec4<f32>(w0.z, w1.z, w2.z, w3.z), r);
    return fma(vec4<f32>(x.w), vec4<f32>(w0.w, w1.w, w2.w, w3.w), r);
}

// The prologue's normalisation of one quad of K values of a row: ((x − mean)·rstd)·(1 + scale)
// + shift, as norm_modulated computes it.
fn pro_quad(x: vec4<f32>, st: vec2<f32>, scale: vec4<f32>, shift: vec4<f32>) -> vec4<f32> {
    let n = (x - vec4<f32>(st.x)) * vec4<f32>(st.y);
    if (PRO == 2u) { return fma(n, scale, shift); }
    return fma(n, vec4<f32>(1.0) + scale, shift);
}

// Quad xq of the invocation's four X rows (vec4 indices x[r]), normalised by the prologue when
// there is one (statistics st, modulation quads at mb_scale / mb_shift).
fn x_quads(x: array<u32, 4>, xq: u32, st: array<vec2<f32>, 4>, mb_scale: u32, mb_shift: u32) -> array<vec4<f32>, 4> {
    var out = array<vec4<f32>, 4>(xv[x[0] + xq], xv[x[1] + xq], xv[x[2] + xq], xv[x[3] + xq]);
    if (PRO != 0u) {
        let sc = pro[mb_scale + xq];
        let sh = pro[mb_shift + xq];
        for (var r = 0u; r < 4u; r = r + 1u) { out[r] = pro_quad(out[r], st[r], sc, sh); }
    }
    return out;
}

@compute @workgroup_size(WG_X, WG_Y, 1)
fn matmul_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let row0 = (wid.y * WG_Y + lid.y) * TILE;
    let col0 = (wid.x * WG_X + lid.x) * TILE;
    let b = wid.z;
    // out-of-range rows/columns read the last valid one (clamped) and are not stored
    let xb = P.x_offset + b * P.x_bs;
    let x0 = (xb + min(row0, P.m - 1u) * P.x_rs) / 4u;
    let x1 = (xb + min(row0 + 1u, P.m - 1u) * P.x_rs) / 4u;
    let x2 = (xb + min(row0 + 2u, P.m - 1u) * P.x_rs) / 4u;
    let x3 = (xb + min(row0 + 3u, P.m - 1u) * P.x_rs) / 4u;
    var st = array<vec2<f32>, 4>(vec2<f32>(0.0), vec2<f32>(0.0), vec2<f32>(0.0), vec2<f32>(0.0));
    var mb_shift = 0u;
    var mb_scale = 0u;
    if (PRO != 0u) {
        // the first TILE invocations of each workgroup row compute its TILE rows' statistics
        if (lid.x < TILE) {
            let xr = (xb + min(row0 + lid.x, P.m - 1u) * P.x_rs) / 4u;
            let kq = P.k / 4u;
            var s = vec4<f32>(0.0);
            for (var q = 0u; q < kq; q = q + 1u) { s = s + xv[xr + q]; }
            let mean = (s.x + s.y + s.z + s.w) / f32(P.k);
            var s2 = vec4<f32>(0.0);
            for (var q = 0u; q < kq; q = q + 1u) {
                let c = xv[xr + q] - vec4<f32>(mean);
                s2 = fma(c, c, s2);
            }
            let var_ = (s2.x + s2.y + s2.z + s2.w) / f32(P.k);
            stats_s[lid.y * TILE + lid.x] = vec2<f32>(mean, inverseSqrt(var_ + P.eps));
        }
        workgroupBarrier();
        for (var r = 0u; r < TILE; r = r + 1u) { st[r] = stats_s[lid.y * TILE + r]; }
        let g = min(row0, P.m - 1u) / P.pro_group;
        mb_shift = (P.pro_shift + g * P.pro_rs) / 4u;
        mb_scale = (P.pro_scale + g * P.pro_rs) / 4u;
    }
    if (row0 >= P.m || col0 >= P.n) { return; }
    // elements per vec4 word of W
    var per = 4u;
    if (W_DTYPE != 0u) { per = 8u; }
    let wb = P.w_offset + b * P.w_bs;
    let w0 = (wb + min(col0, P.n - 1u) * P.w_rs) / per;
    let w1 = (wb + min(col0 + 1u, P.n - 1u) * P.w_rs) / per;
    let w2 = (wb + min(col0 + 2u, P.n - 1u) * P.w_rs) / per;
    let w3 = (wb + min(col0 + 3u, P.n - 1u) * P.w_rs) / per;

    var a0 = vec4<f32>(0.0);
    var a1 = vec4<f32>(0.0);
    var a2 = vec4<f32>(0.0);
    var a3 = vec4<f32>(0.0);
    for (var q = 0u; q < P.k / per; q = q + 1u) {
        let v0 = wv[w0 + q];
        let v1 = wv[w1 + q];
        let v2 = wv[w2 + q];
        let v3 = wv[w3 + q];
        // the first (f32: only) quad of K values in this word
        var xq = q * (per / 4u);
        var xs = x_quads(array<u32, 4>(x0, x1, x2, x3), xq, st, mb_scale, mb_shift);
        a0 = fma_quad(a0, xs[0], w_quad(v0, false), w_quad(v1, false), w_quad(v2, false), w_quad(v3, false));
        a1 = fma_quad(a1, xs[1], w_quad(v0, false), w_quad(v1, false), w_quad(v2, false), w_quad(v3, false));
        a2 = fma_quad(a2, xs[2], w_quad(v0, false), w_quad(v1, false), w_quad(v2, false), w_quad(v3, false));
        a3 = fma_quad(a3, xs[3], w_quad(v0, false), w_quad(v1, false), w_quad(v2, false), w_quad(v3, false));
        if (W_DTYPE != 0u) {
            xq = xq + 1u;
            xs = x_quads(array<u32, 4>(x0, x1, x2, x3), xq, st, mb_scale, mb_shift);
            a0 = fma_quad(a0, xs[0], w_quad(v0, true), w_quad(v1, true), w_quad(v2, true), w_quad(v3, true));
            a1 = fma_quad(a1, xs[1], w_quad(v0, true), w_quad(v1, true), w_quad(v2, true), w_quad(v3, true));
            a2 = fma_quad(a2, xs[2], w_quad(v0, true), w_quad(v1, true), w_quad(v2, true), w_quad(v3, true));
            a3 = fma_quad(a3, xs[3], w_quad(v0, true), w_quad(v1, true), w_quad(v2, true), w_quad(v3, true));
        }
    }
    store_tile(array<vec4<f32>, 4>(a0, a1, a2, a3), row0, col0, b);
}

// matmul_vec4_kn, matmul_vec4_kn_xt: the NN product (TRANS_W = 1: W stored (K, N), f32) with
// the invocation's four W columns read as one vec4 per k (N and every W offset and stride a
// multiple of 4); X element by element as `matmul` reads it (_kn), or, stored (K, M) (TRANS_X)
// with M and every X offset and stride a multiple of 4, its four rows as one vec4 per k (_kn_xt;
// a separate entry point: `x` and `xv` share a binding). These are a linear's backward
// products, dX = dY·W and dW = dYᵀ·X: `matmul` loads 8 words per k for them, these 5 and 2.
// Each output sums its products in the same order (k ascending, one fma each) as `matmul`: the
// same bits.
//
// xv: (B, K, M) f32 as vec4s (_kn_xt): element (b, k, m) at (x_offset + b*x_bs + k*x_rs + m) / 4
// wv: (B, K, N) f32 as vec4s: element (b, k, n) at (w_offset + b*w_bs + k*w_rs + n) / 4
@compute @workgroup_size(WG_X, WG_Y, 1)
fn matmul_vec4_kn(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let row0 = (wid.y * WG_Y + lid.y) * TILE;
    let col0 = (wid.x * WG_X + lid.x) * TILE;
    if (row0 >= P.m || col0 >= P.n) { return; }
    let b = wid.z;
    let wq = (P.w_offset + b * P.w_bs + col0) / 4u;
    let wrs = P.w_rs / 4u;
    // out-of-range rows read the last valid one (clamped) and are not stored
    var xms = P.x_rs;
    var xks = 1u;
    if (TRANS_X) { xms = 1u; xks = P.x_rs; }
    let xb = P.x_offset + b * P.x_bs;
    let x0 = xb + min(row0, P.m - 1u) * xms;
    let x1 = xb + min(row0 + 1u, P.m - 1u) * xms;
    let x2 = xb + min(row0 + 2u, P.m - 1u) * xms;
    let x3 = xb + min(row0 + 3u, P.m - 1u) * xms;
    var a0 = vec4<f32>(0.0);
    var a1 = vec4<f32>(0.0);
    var a2 = vec4<f32>(0.0);
    var a3 = vec4<f32>(0.0);
    for (var kk = 0u; kk < P.k; kk = kk + 1u) {
        let wk = bitcast<vec4<f32>>(wv[wq + kk * wrs]);
        let xk = kk * xks;
        a0 = fma(vec4<f32>(x[x0 + xk]), wk, a0);
        a1 = fma(vec4<f32>(x[x1 + xk]), wk, a1);
        a2 = fma(vec4<f32>(x[x2 + xk]), wk, a2);
        a3 = fma(vec4<f32>(x[x3 + xk]), wk, a3);
    }
    store_tile(array<vec4<f32>, 4>(a0, a1, a2, a3), row0, col0, b);
}

@compute @workgroup_size(WG_X, WG_Y, 1)
fn matmul_vec4_kn_xt(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let row0 = (wid.y * WG_Y + lid.y) * TILE;
    let col0 = (wid.x * WG_X + lid.x) * TILE;
    if (row0 >= P.m || col0 >= P.n) { return; }
    let b = wid.z;
    let wq = (P.w_offset + b * P.w_bs + col0) / 4u;
    let wrs = P.w_rs / 4u;
    let xq = (P.x_offset + b * P.x_bs + row0) / 4u;
    let xrs = P.x_rs / 4u;
    var a0 = vec4<f32>(0.0);
    var a1 = vec4<f32>(0.0);
    var a2 = vec4<f32>(0.0);
    var a3 = vec4<f32>(0.0);
    for (var kk = 0u; kk < P.k; kk = kk + 1u) {
        let wk = bitcast<vec4<f32>>(wv[wq + kk * wrs]);
        let xk = xv[xq + kk * xrs];
        a0 = fma(vec4<f32>(xk.x), wk, a0);
        a1 = fma(vec4<f32>(xk.y), wk, a1);
        a2 = fma(vec4<f32>(xk.z), wk, a2);
        a3 = fma(vec4<f32>(xk.w), wk, a3);
    }
    store_tile(array<vec4<f32>, 4>(a0, a1, a2, a3), row0, col0, b);
}
