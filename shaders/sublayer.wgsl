// A whole attention sub-layer of a pre-norm transformer in one dispatch (docs/kernels.md,
// "Fused sub-layers"): on GPUs a control step's cost at batch 1 is launch latency, so the
// expert's cross-attentions (norm, query projection, attention, output projection, gated
// residual) and its self-attention after the QKV GEMM (attention, output projection, gated
// residual) each take one dispatch instead of three:
//
//   QPROJ:  q = norm(x[b, i]) · Wqᵀ + bq           (else q read from the kv binding's q view)
//           o = softmax_j(scale · q_h · k[b, j, h]) · v[b, j, h]   per head h, masked keys skipped
//           y[b, i] = x[b, i] + g[b] ⊙ (o · Woᵀ + bo)
//
// norm (NORM): 1 adaLN (DiT), LN(x)·(1 + scale[b]) + shift[b] with shift and scale read from
// the modulation row of sequence b; 2 PyTorch's affine LayerNorm, LN(x)·γ + β; the statistics
// (mean, then the biased variance around it, f32) as shaders/norm.wgsl's norm_modulated.
//
// A workgroup holds `rows` query rows of one sequence b (grid (ceil(lq / rows), B, 1)); its
// invocation t < rows·heads owns (row t / heads, head t % heads) through the query projection
// and the attention, and every invocation takes output columns of the two row passes. The
// normalised rows, then (after a barrier) the attention outputs, sit in xs: rows·max(d, inner)
// ≤ XS floats, rows·heads ≤ WG, hd ≤ MAX_HD (engine/src/ops/sublayer.rs picks `rows`).
//
// x:    (B, lq, d) f32, contiguous (the residual stream; the norm's input when QPROJ)
// modu: f32: adaLN rows (shift at n_shift + b·n_rs, scale at n_scale + b·n_rs; NORM = 1), or
//       [γ | β] (γ at n_scale, β at n_shift, n_rs = 0; NORM = 2); the gate row of sequence b at
//       g_offset + b·g_rs (read only if HAS_GATE)
// wq:   (inner, d) words of W_DTYPE, bq (inner) words of B_DTYPE   (read only if QPROJ)
// kv:   keys at k_offset + b·k_bs + j·k_rs + h·hd, values likewise (v_*); without QPROJ the
//       queries too, at q_offset + b·q_bs + i·q_rs + h·hd (a fused [Q | K | V] projection)
// mask: (B, lk) u32, 1 = attend (read only if HAS_MASK)
// wo:   (d, inner) words of W_DTYPE, bo (d) words of B_DTYPE
// y:    (B, lq, d) f32, contiguous

struct Params {
    lq: u32, lk: u32, heads: u32, hd: u32,
    d: u32, rows: u32, scale: f32, eps: f32,
    k_offset: u32, k_rs: u32, k_bs: u32, v_offset: u32,
    v_rs: u32, v_bs: u32, q_offset: u32, q_rs: u32,
    q_bs: u32, n_shift: u32, n_scale: u32, n_rs: u32,
    g_offset: u32, g_rs: u32, _pad0: u32, _pad1: u32,
}

override W_DTYPE: u32 = 0u;
override B_DTYPE: u32 = 0u;
override QPROJ: bool = false;
override NORM: u32 = 0u;
override HAS_GATE: bool = false;
override HAS_MASK: bool = false;

const WG: u32 = 64u;
const MAX_HD: u32 = 64u;
// floats of xs: with the 64 row statistics, 16 KiB of workgroup memory (WebGPU's default limit)
const XS: u32 = 3968u;

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> modu: array<f32>;
@group(0) @binding(3) var<storage, read> wq: array<u32>;
@group(0) @binding(4) var<storage, read> bq: array<u32>;
@group(0) @binding(5) var<storage, read> kv: array<f32>;
@group(0) @binding(6) var<storage, read> mask: array<u32>;
@group(0) @binding(7) var<storage, read> wo: array<u32>;
@group(0) @binding(8) var<storage, read> bo: array<u32>;
@group(0) @binding(9) var<storage, read_write> y: array<f32>;

var<workgroup> xs: array<f32, XS>;
var<workgroup> st: array<vec2<f32>, WG>;

fn load_wq(i: u32) -> f32 { return decode(wq[word_index(i, W_DTYPE)], i, W_DTYPE); }
fn load_wo(i: u32) -> f32 { return decode(wo[word_index(i, W_DTYPE)], i, W_DTYPE); }

@compute @workgroup_size(WG, 1, 1)
fn attention_sublayer(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) t: u32) {
    let b = wid.y;
    let i0 = wid.x * P.rows;
    let nrows = min(P.rows, P.lq - i0);
    let d = P.d;
    let hd = P.hd;
    let inner = P.heads * hd;
    let xb = (b * P.lq + i0) * d;

    if (QPROJ) {
        // the rows' statistics, then the normalised rows into xs
        if (t < nrows) {
            let xr = xb + t * d;
            var s = 0.0;
            for (var c = 0u; c < d; c = c + 1u) { s = s + x[xr + c]; }
            let mean = s / f32(d);
            var s2 = 0.0;
            for (var c = 0u; c < d; c = c + 1u) {
                let e = x[xr + c] - mean;
                s2 = fma(e, e, s2);
            }
            st[t] = vec2<f32>(mean, inverseSqrt(s2 / f32(d) + P.eps));
        }
        workgroupBarrier();
        for (var e = t; e < nrows * d; e = e + WG) {
            let r = e / d;
            let c = e % d;
            let n = (x[xb + e] - st[r].x) * st[r].y;
            if (NORM == 1u) {
                let mrow = b * P.n_rs;
                xs[e] = fma(n, 1.0 + modu[P.n_scale + mrow + c], modu[P.n_shift + mrow + c]);
            } else {
                xs[e] = fma(n, modu[P.n_scale + c], modu[P.n_shift + c]);
            }
        }
        workgroupBarrier();
    }

    // invocation (row r, head h): its query, then its attention output
    let r = t / P.heads;
    let h = t % P.heads;
    let owns_pair = t < nrows * P.heads;
    let i = i0 + r;
    var qr: array<f32, MAX_HD>;
    var acc: array<f32, MAX_HD>;
    if (owns_pair) {
        for (var j = 0u; j < hd; j = j + 1u) {
            if (QPROJ) {
                let n = h * hd + j;
                var s = 0.0;
                for (var c = 0u; c < d; c = c + 1u) { s = fma(xs[r * d + c], load_wq(n * d + c), s); }
                qr[j] = s + decode(bq[word_index(n, B_DTYPE)], n, B_DTYPE);
            } else {
                qr[j] = kv[P.q_offset + b * P.q_bs + i * P.q_rs + h * hd + j];
            }
            acc[j] = 0.0;
        }
    }
    // every query is made: xs is free for the attention outputs
    workgroupBarrier();
    if (owns_pair) {
        let kb = P.k_offset + b * P.k_bs + h * hd;
        let vb = P.v_offset + b * P.v_bs + h * hd;
        var m = MASKED;
        var l = 0.0;
        for (var j = 0u; j < P.lk; j = j + 1u) {
            if (HAS_MASK && mask[b * P.lk + j] == 0u) { continue; }
            let kr = kb + j * P.k_rs;
            var dot = 0.0;
            for (var c = 0u; c < hd; c = c + 1u) { dot = fma(qr[c], kv[kr + c], dot); }
            let sc = P.scale * dot;
            let u = online_softmax(m, l, sc);
            let corr = u.z;
            let pj = u.w;
            let vr = vb + j * P.v_rs;
            for (var c = 0u; c < hd; c = c + 1u) { acc[c] = fma(pj, kv[vr + c], acc[c] * corr); }
            m = u.x;
            l = u.y;
        }
        let inv = select(0.0, 1.0 / l, l > 0.0);
        for (var c = 0u; c < hd; c = c + 1u) { xs[r * inner + h * hd + c] = acc[c] * inv; }
    }
    workgroupBarrier();

    // the output projection, its gate and the residual, one output column per step
    for (var e = t; e < nrows * d; e = e + WG) {
        let rr = e / d;
        let n = e % d;
        var s = 0.0;
        for (var c = 0u; c < inner; c = c + 1u) { s = fma(xs[rr * inner + c], load_wo(n * inner + c), s); }
        var v = s + decode(bo[word_index(n, B_DTYPE)], n, B_DTYPE);
        if (HAS_GATE) { v = v * modu[P.g_offset + b * P.g_rs + n]; }
        y[xb + e] = x[xb + e] + v;
    }
}

// attention_sublayer_vec4: the same sub-layer with x, the weights, the keys/values (and given
// queries) and the rows in workgroup memory read as vec4 words, for d, H·hd and hd multiples
// of 4 (of 8 for f16/bf16 weights) and every key/value/query offset and stride a multiple of 4
// (engine/src/ops/sublayer.rs checks). On lavapipe a storage load is a loop over the SIMD lanes
// whatever its width (docs/kernels.md, "Matmul"), so one vec4 load does the work of four. Sums
// run four products at a time (`dot`), so the bits differ from attention_sublayer's, not the
// function (both are held to the CPU twin).
//
// xv:  x as vec4s;  wqv, wov: (·, ·) words of W_DTYPE as vec4<u32> (4 f32 or 8 halves);
// kvv: the kv binding as vec4s
@group(0) @binding(1) var<storage, read> xv: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> wqv: array<vec4<u32>>;
@group(0) @binding(5) var<storage, read> kvv: array<vec4<f32>>;
@group(0) @binding(7) var<storage, read> wov: array<vec4<u32>>;

var<workgroup> xs4: array<vec4<f32>, XS4>;
// quads of xs4 (XS / 4)
const XS4: u32 = 992u;

// Four consecutive weights of a row from its vec4 word: f32: the word; 16-bit: its low (x, y)
// or high (z, w) pair.
fn w_quad4(v: vec4<u32>, high: bool) -> vec4<f32> {
    if (W_DTYPE == 0u) { return bitcast<vec4<f32>>(v); }
    let h = select(v.xy, v.zw, high);
    if (W_DTYPE == 1u) { return vec4<f32>(unpack2x16float(h.x), unpack2x16float(h.y)); }
    return vec4<f32>(bitcast<f32>(h.x << 16u), bitcast<f32>(h.x & 0xffff0000u),
                     bitcast<f32>(h.y << 16u), bitcast<f32>(h.y & 0xffff0000u));
}

// Word i of the query (o false) or output (o true) projection.
fn w_word(o: bool, i: u32) -> vec4<u32> {
    if (o) { return wov[i]; }
    return wqv[i];
}

// Σ_c xs4 row at quad a, element c · W[row n][c] over c < len, W (the query projection, or the
// output projection when o) with row n starting at word (n·len) / (elements per word)
fn row_dot(a: u32, n: u32, len: u32, o: bool) -> f32 {
    var s = 0.0;
    if (W_DTYPE == 0u) {
        let wb = n * len / 4u;
        for (var q = 0u; q < len / 4u; q = q + 1u) { s = s + dot(xs4[a + q], w_quad4(w_word(o, wb + q), false)); }
    } else {
        let wb = n * len / 8u;
        for (var q = 0u; q < len / 8u; q = q + 1u) {
            let w = w_word(o, wb + q);
            s = s + dot(xs4[a + 2u * q], w_quad4(w, false)) + dot(xs4[a + 2u * q + 1u], w_quad4(w, true));
        }
    }
    return s;
}

@compute @workgroup_size(WG, 1, 1)
fn attention_sublayer_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) t: u32) {
    let b = wid.y;
    let i0 = wid.x * P.rows;
    let nrows = min(P.rows, P.lq - i0);
    let d = P.d;
    let d4 = d / 4u;
    let hd4 = P.hd / 4u;
    let inner = P.heads * P.hd;
    let xb = (b * P.lq + i0) * d;

    if (QPROJ) {
        if (t < nrows) {
            let xr = (xb + t * d) / 4u;
            var s = vec4<f32>(0.0);
            for (var q = 0u; q < d4; q = q + 1u) { s = s + xv[xr + q]; }
            let mean = (s.x + s.y + s.z + s.w) / f32(d);
            var s2 = vec4<f32>(0.0);
            for (var q = 0u; q < d4; q = q + 1u) {
                let e = xv[xr + q] - vec4<f32>(mean);
                s2 = fma(e, e, s2);
            }
            st[t] = vec2<f32>(mean, inverseSqrt((s2.x + s2.y + s2.z + s2.w) / f32(d) + P.eps));
        }
        workgroupBarrier();
        for (var e = t; e < nrows * d4; e = e + WG) {
            let r = e / d4;
            let c = (e % d4) * 4u;
            let n = (xv[xb / 4u + e] - vec4<f32>(st[r].x)) * vec4<f32>(st[r].y);
            var sc: vec4<f32>;
            var sh: vec4<f32>;
            if (NORM == 1u) {
                let m = P.n_scale + b * P.n_rs + c;
                let k = P.n_shift + b * P.n_rs + c;
                sc = vec4<f32>(1.0) + vec4<f32>(modu[m], modu[m + 1u], modu[m + 2u], modu[m + 3u]);
                sh = vec4<f32>(modu[k], modu[k + 1u], modu[k + 2u], modu[k + 3u]);
            } else {
                let m = P.n_scale + c;
                let k = P.n_shift + c;
                sc = vec4<f32>(modu[m], modu[m + 1u], modu[m + 2u], modu[m + 3u]);
                sh = vec4<f32>(modu[k], modu[k + 1u], modu[k + 2u], modu[k + 3u]);
            }
            xs4[e] = fma(n, sc, sh);
        }
        workgroupBarrier();
    }

    let r = t / P.heads;
    let h = t % P.heads;
    let owns_pair = t < nrows * P.heads;
    let i = i0 + r;
    var qr: array<vec4<f32>, 16>;
    var acc: array<vec4<f32>, 16>;
    if (owns_pair) {
        for (var j = 0u; j < hd4; j = j + 1u) {
            if (QPROJ) {
                var q4: vec4<f32>;
                for (var l = 0u; l < 4u; l = l + 1u) {
                    let n = h * P.hd + 4u * j + l;
                    q4[l] = row_dot(r * d4, n, d, false) + decode(bq[word_index(n, B_DTYPE)], n, B_DTYPE);
                }
                qr[j] = q4;
            } else {
                qr[j] = kvv[(P.q_offset + b * P.q_bs + i * P.q_rs + h * P.hd) / 4u + j];
            }
            acc[j] = vec4<f32>(0.0);
        }
    }
    workgroupBarrier();
    if (owns_pair) {
        let kb = (P.k_offset + b * P.k_bs + h * P.hd) / 4u;
        let vb = (P.v_offset + b * P.v_bs + h * P.hd) / 4u;
        var m = MASKED;
        var l = 0.0;
        for (var j = 0u; j < P.lk; j = j + 1u) {
            if (HAS_MASK && mask[b * P.lk + j] == 0u) { continue; }
            let kr = kb + j * P.k_rs / 4u;
            var dk = 0.0;
            for (var c = 0u; c < hd4; c = c + 1u) { dk = dk + dot(qr[c], kvv[kr + c]); }
            let sc = P.scale * dk;
            let u = online_softmax(m, l, sc);
            let corr = u.z;
            let pj = u.w;
            let vr = vb + j * P.v_rs / 4u;
            for (var c = 0u; c < hd4; c = c + 1u) { acc[c] = fma(vec4<f32>(pj), kvv[vr + c], acc[c] * corr); }
            m = u.x;
            l = u.y;
        }
        let inv = select(0.0, 1.0 / l, l > 0.0);
        for (var c = 0u; c < hd4; c = c + 1u) { xs4[(r * inner + h * P.hd) / 4u + c] = acc[c] * inv; }
    }
    workgroupBarrier();

    for (var e = t; e < nrows * d; e = e + WG) {
        let rr = e / d;
        let n = e % d;
        var v = row_dot(rr * inner / 4u, n, inner, true) + decode(bo[word_index(n, B_DTYPE)], n, B_DTYPE);
        if (HAS_GATE) { v = v * modu[P.g_offset + b * P.g_rs + n]; }
        y[xb + e] = x_at(xb + e) + v;
    }
}

fn x_at(i: u32) -> f32 { return xv[i / 4u][i % 4u]; }
