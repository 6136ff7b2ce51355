// Multi-head scaled dot-product attention with an online (flash-style) softmax in f32. A
// workgroup serves QT query rows of one (head, batch): each key and value row it loads is used
// for all QT queries. Masked keys are skipped, which equals HF's additive finfo.min mask.
//
//   o[b, i, h, :] = Σ_j softmax_j(scale · q[b,i,h,:]·k[b,j,h,:] + bias[b,h,i,j]) · v[b,j,h,:]
//
// q:    (B, Lq, H, hd) f32 at q_offset, token row stride q_rs, batch stride q_bs (rows may be
//       slices of a fused QKV projection)
// k, v: (B, Lk, H / kv_group, hd) f32, same addressing with their own offset/strides; query
//       head h reads key/value head h / kv_group (grouped-query attention; 1: multi-head)
// bias: (B or 1, H, Lq, Lk) f32, batch stride bias_bs (0: shared)   (read only if HAS_BIAS)
// mask: (B, Lk) u32, 1 = attend, 0 = padding                        (read only if HAS_MASK)
// o:    (B, Lq, H, hd) f32 at o_offset, row stride o_rs, batch stride o_bs
// CAUSAL: key j is visible from query i iff j <= i + causal_offset (causal_offset = Lk - Lq
// aligns the last query with the last key).
// stats: (B, H, Lq, 2) f32: [lse, delta] per query row. With HAS_LSE the forward writes
//       lse = max + ln Σ exp(s − max) (the softmax statistics the backward reuses).
//
// Backward, with p = exp(s − lse) (0 for hidden keys), dO laid out as o, and the gradients
// written into `grad` at the addressing of the input they belong to:
//   attention_delta:  delta_i = Σ_d dO_i·o_i                              (stats[.., 1])
//   attention_dq:     dq_i = scale · Σ_j p_ij (dO_i·v_j − delta_i) k_j
//   attention_dk:     dk_j = scale · Σ_i p_ij (dO_i·v_j − delta_i) q_i
//   attention_dv:     dv_j = Σ_i p_ij dO_i
// With shared keys/values (k_bs = v_bs = 0) dk and dv sum over the `batch` sequences.

struct Params {
    lq: u32, lk: u32, heads: u32, hd: u32,
    q_offset: u32, q_rs: u32, q_bs: u32, scale: f32,
    k_offset: u32, k_rs: u32, k_bs: u32, causal_offset: i32,
    v_offset: u32, v_rs: u32, v_bs: u32, bias_bs: u32,
    o_offset: u32, o_rs: u32, o_bs: u32, batch: u32,
    kv_group: u32, _pad0: u32, _pad1: u32, _pad2: u32,
}

override HAS_BIAS: bool = false;
override HAS_MASK: bool = false;
override CAUSAL: bool = false;
override HAS_LSE: bool = false;

const WG: u32 = 64u;
const QT: u32 = 4u;         // query rows per workgroup
const MAX_HD: u32 = 256u;
const NOUT: u32 = 16u;      // QT * MAX_HD / WG outputs per invocation at most

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> q: array<f32>;
@group(0) @binding(2) var<storage, read> k: array<f32>;
@group(0) @binding(3) var<storage, read> v: array<f32>;
@group(0) @binding(4) var<storage, read> bias: array<f32>;
@group(0) @binding(5) var<storage, read> mask: array<u32>;
@group(0) @binding(6) var<storage, read_write> o: array<f32>;
@group(0) @binding(7) var<storage, read_write> stats: array<f32>;
@group(0) @binding(8) var<storage, read> dout: array<f32>;
@group(0) @binding(9) var<storage, read_write> grad: array<f32>;

var<workgroup> q_s: array<f32, 1024>; // QT * MAX_HD
var<workgroup> p_s: array<f32, 256>;  // QT * WG: scores, then probabilities
var<workgroup> m_s: array<f32, 256>;  // QT * WG: tree reduction of the tile's row maxima

// Each invocation scores one key of the tile for all QT rows; the row maxima come from a tree
// reduction; then the QT·hd outputs are spread over the invocations (output e = t + c·WG is
// row e / hd, dim e % hd), so every invocation accumulates P·V whatever hd is.
@compute @workgroup_size(WG, 1, 1)
fn attention(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) t: u32) {
    let i0 = wid.x * QT;
    let h = wid.y;
    let b = wid.z;
    let hd = P.hd;
    for (var r = 0u; r < QT; r = r + 1u) {
        let i = min(i0 + r, P.lq - 1u);
        let qb = P.q_offset + b * P.q_bs + i * P.q_rs + h * hd;
        for (var d = t; d < hd; d = d + WG) { q_s[r * MAX_HD + d] = q[qb + d]; }
    }
    workgroupBarrier();

    var m = array<f32, QT>(MASKED, MASKED, MASKED, MASKED);
    var l = array<f32, QT>(0.0, 0.0, 0.0, 0.0);
    var acc: array<f32, NOUT>;
    let nout = (QT * hd + WG - 1u) / WG;
    let kb = P.k_offset + b * P.k_bs + (h / P.kv_group) * hd;
    let vb = P.v_offset + b * P.v_bs + (h / P.kv_group) * hd;

    for (var j0 = 0u; j0 < P.lk; j0 = j0 + WG) {
        let j = j0 + t;
        var key_ok = j < P.lk;
        if (HAS_MASK && key_ok) { key_ok = mask[b * P.lk + j] != 0u; }
        var dots = array<f32, QT>(0.0, 0.0, 0.0, 0.0);
        if (key_ok) {
            let kr = kb + j * P.k_rs;
            for (var d = 0u; d < hd; d = d + 1u) {
                let kv = k[kr + d];
                for (var r = 0u; r < QT; r = r + 1u) { dots[r] = fma(q_s[r * MAX_HD + d], kv, dots[r]); }
            }
        }
        var sc = array<f32, QT>(MASKED, MASKED, MASKED, MASKED);
        for (var r = 0u; r < QT; r = r + 1u) {
            let i = i0 + r;
            var visible = key_ok && i < P.lq;
            if (CAUSAL && visible) { visible = i32(j) <= i32(i) + P.causal_offset; }
            if (visible) {
                sc[r] = P.scale * dots[r];
                if (HAS_BIAS) { sc[r] = sc[r] + bias[b * P.bias_bs + (h * P.lq + i) * P.lk + j]; }
            }
            m_s[r * WG + t] = sc[r];
        }
        workgroupBarrier();
        for (var stride = WG / 2u; stride > 0u; stride = stride >> 1u) {
            if (t < stride) {
                for (var r = 0u; r < QT; r = r + 1u) {
                    m_s[r * WG + t] = max(m_s[r * WG + t], m_s[r * WG + t + stride]);
                }
            }
            workgroupBarrier();
        }
        var m_new = array<f32, QT>(MASKED, MASKED, MASKED, MASKED);
        for (var r = 0u; r < QT; r = r + 1u) {
            m_new[r] = max(m[r], m_s[r * WG]);
            p_s[r * WG + t] = select(0.0, exp(sc[r] - m_new[r]), sc[r] > MASKED);
        }
        workgroupBarrier();

        // rescale the running sums, then accumulate this tile: l holds this invocation's share
        // of the softmax denominators (its own keys; summed over invocations at the end), acc
        // its own outputs
        let count = min(WG, P.lk - j0);
        var corr = array<f32, QT>(1.0, 1.0, 1.0, 1.0);
        for (var r = 0u; r < QT; r = r + 1u) {
            if (m_new[r] > MASKED) {
                corr[r] = select(0.0, exp(m[r] - m_new[r]), m[r] > MASKED);
                m[r] = m_new[r];
            }
            l[r] = fma(l[r], corr[r], p_s[r * WG + t]);
        }
        for (var c = 0u; c < nout; c = c + 1u) {
            let e = t + c * WG;
            if (e < QT * hd) {
                let r = e / hd;
                let d = e % hd;
                var a = acc[c] * corr[r];
                for (var u = 0u; u < count; u = u + 1u) {
                    a = fma(p_s[r * WG + u], v[vb + (j0 + u) * P.v_rs + d], a);
                }
                acc[c] = a;
            }
        }
        workgroupBarrier(); // p_s and m_s are rewritten by the next tile
    }

    // softmax denominators: tree sum of the invocations' shares
    for (var r = 0u; r < QT; r = r + 1u) { m_s[r * WG + t] = l[r]; }
    workgroupBarrier();
    for (var stride = WG / 2u; stride > 0u; stride = stride >> 1u) {
        if (t < stride) {
            for (var r = 0u; r < QT; r = r + 1u) {
                m_s[r * WG + t] = m_s[r * WG + t] + m_s[r * WG + t + stride];
            }
        }
        workgroupBarrier();
    }
    for (var r = 0u; r < QT; r = r + 1u) { l[r] = m_s[r * WG]; }
    if (HAS_LSE && t == 0u) {
        for (var r = 0u; r < QT; r = r + 1u) {
            let i = i0 + r;
            if (i < P.lq) {
                stats[((b * P.heads + h) * P.lq + i) * 2u] = select(MASKED, m[r] + log(l[r]), l[r] > 0.0);
            }
        }
    }

    for (var c = 0u; c < nout; c = c + 1u) {
        let e = t + c * WG;
        if (e < QT * hd) {
            let r = e / hd;
            let d = e % hd;
            let i = i0 + r;
            if (i < P.lq) {
                let ob = P.o_offset + b * P.o_bs + i * P.o_rs + h * hd;
                o[ob + d] = acc[c] * select(0.0, 1.0 / l[r], l[r] > 0.0);
            }
        }
    }
}

// attention_rows: the same forward, one invocation per (query row, head), an online softmax over
// the keys in registers: no workgroup memory and no barriers. llvmpipe runs a workgroup's
// invocations as SIMD lanes and splits a shader at every barrier, so on CPU adapters this beats
// the key-parallel tiles above (docs/kernels.md, "Attention"); on GPUs the tiles keep more
// threads busy. Consecutive invocations are consecutive queries of one head. hd <= ROW_HD.
const ROW_HD: u32 = 64u;
const ROW_WG: u32 = 64u;

@compute @workgroup_size(ROW_WG, 1, 1)
fn attention_rows(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                  @builtin(local_invocation_index) t: u32) {
    let e = linear_workgroup(vec3<u32>(wid.x, wid.y, 0u), nwg) * ROW_WG + t;
    let h = e / P.lq;
    let i = e % P.lq;
    let b = wid.z;
    if (h >= P.heads) { return; }
    let hd = P.hd;
    let qb = P.q_offset + b * P.q_bs + i * P.q_rs + h * hd;
    let kb = P.k_offset + b * P.k_bs + (h / P.kv_group) * hd;
    let vb = P.v_offset + b * P.v_bs + (h / P.kv_group) * hd;
    var qr: array<f32, ROW_HD>;
    var acc: array<f32, ROW_HD>;
    for (var d = 0u; d < hd; d = d + 1u) {
        qr[d] = q[qb + d];
        acc[d] = 0.0;
    }
    var m = MASKED;
    var l = 0.0;
    for (var j = 0u; j < P.lk; j = j + 1u) {
        if (HAS_MASK && mask[b * P.lk + j] == 0u) { continue; }
        if (CAUSAL && i32(j) > i32(i) + P.causal_offset) { continue; }
        let kr = kb + j * P.k_rs;
        var dot = 0.0;
        for (var d = 0u; d < hd; d = d + 1u) { dot = fma(qr[d], k[kr + d], dot); }
        var sc = P.scale * dot;
        if (HAS_BIAS) { sc = sc + bias[b * P.bias_bs + (h * P.lq + i) * P.lk + j]; }
        let u = online_softmax(m, l, sc);
        let corr = u.z;
        let pj = u.w;
        let vr = vb + j * P.v_rs;
        for (var d = 0u; d < hd; d = d + 1u) { acc[d] = fma(pj, v[vr + d], acc[d] * corr); }
        m = u.x;
        l = u.y;
    }
    if (HAS_LSE) {
        stats[((b * P.heads + h) * P.lq + i) * 2u] = select(MASKED, m + log(l), l > 0.0);
    }
    let inv = select(0.0, 1.0 / l, l > 0.0);
    let ob = P.o_offset + b * P.o_bs + i * P.o_rs + h * hd;
    for (var d = 0u; d < hd; d = d + 1u) { o[ob + d] = acc[d] * inv; }
}

// ---- backward: one invocation per (row, head); dk and dv per (key row, key/value head),
// summed over the kv_group query heads that read it ----

fn kv_head(h: u32) -> u32 { return h / P.kv_group; }

fn visible(b: u32, i: u32, j: u32) -> bool {
    if (HAS_MASK && mask[b * P.lk + j] == 0u) { return false; }
    if (CAUSAL && i32(j) > i32(i) + P.causal_offset) { return false; }
    return true;
}

// p_ij and its score gradient factor (dO_i·v_j − delta_i), for query i and key j of head h.
fn prob(b: u32, h: u32, i: u32, j: u32) -> f32 {
    let hd = P.hd;
    let qb = P.q_offset + b * P.q_bs + i * P.q_rs + h * hd;
    let kb = P.k_offset + b * P.k_bs + j * P.k_rs + kv_head(h) * hd;
    var s = 0.0;
    for (var d = 0u; d < hd; d = d + 1u) { s = fma(q[qb + d], k[kb + d], s); }
    s = P.scale * s;
    if (HAS_BIAS) { s = s + bias[b * P.bias_bs + (h * P.lq + i) * P.lk + j]; }
    return exp(s - stats[((b * P.heads + h) * P.lq + i) * 2u]);
}

fn dscore(b: u32, h: u32, i: u32, j: u32) -> f32 {
    let hd = P.hd;
    let ob = P.o_offset + b * P.o_bs + i * P.o_rs + h * hd;
    let vb = P.v_offset + b * P.v_bs + j * P.v_rs + kv_head(h) * hd;
    var dp = 0.0;
    for (var d = 0u; d < hd; d = d + 1u) { dp = fma(dout[ob + d], v[vb + d], dp); }
    return dp - stats[((b * P.heads + h) * P.lq + i) * 2u + 1u];
}

// invocation (row, head) of `rows` rows per sequence over `heads` heads, grid
// (rows·heads / WG, 1, B)
fn row_head(wid: vec3<u32>, nwg: vec3<u32>, t: u32, heads: u32) -> vec2<u32> {
    let e = linear_workgroup(vec3<u32>(wid.x, wid.y, 0u), nwg) * WG + t;
    return vec2<u32>(e / heads, e % heads);
}

@compute @workgroup_size(WG, 1, 1)
fn attention_delta(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                   @builtin(local_invocation_index) t: u32) {
    let rh = row_head(wid, nwg, t, P.heads);
    let i = rh.x;
    let h = rh.y;
    let b = wid.z;
    if (i >= P.lq) { return; }
    let ob = P.o_offset + b * P.o_bs + i * P.o_rs + h * P.hd;
    var s = 0.0;
    for (var d = 0u; d < P.hd; d = d + 1u) { s = fma(dout[ob + d], o[ob + d], s); }
    stats[((b * P.heads + h) * P.lq + i) * 2u + 1u] = s;
}

@compute @workgroup_size(WG, 1, 1)
fn attention_dq(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_index) t: u32) {
    let rh = row_head(wid, nwg, t, P.heads);
    let i = rh.x;
    let h = rh.y;
    let b = wid.z;
    if (i >= P.lq) { return; }
    let hd = P.hd;
    let gb = P.q_offset + b * P.q_bs + i * P.q_rs + h * hd;
    var acc: array<f32, ROW_HD>;
    if (hd <= ROW_HD) {
        // q_i, dO_i and the sum in registers: per key only k_j and v_j are read
        var qr: array<f32, ROW_HD>;
        var dr: array<f32, ROW_HD>;
        let ob = P.o_offset + b * P.o_bs + i * P.o_rs + h * hd;
        for (var d = 0u; d < hd; d = d + 1u) {
            qr[d] = q[gb + d];
            dr[d] = dout[ob + d];
            acc[d] = 0.0;
        }
        let st = ((b * P.heads + h) * P.lq + i) * 2u;
        let lse = stats[st];
        let delta = stats[st + 1u];
        for (var j = 0u; j < P.lk; j = j + 1u) {
            if (!visible(b, i, j)) { continue; }
            let kb = P.k_offset + b * P.k_bs + j * P.k_rs + kv_head(h) * hd;
            let vb = P.v_offset + b * P.v_bs + j * P.v_rs + kv_head(h) * hd;
            var sc = 0.0;
            var dp = 0.0;
            for (var d = 0u; d < hd; d = d + 1u) {
                sc = fma(qr[d], k[kb + d], sc);
                dp = fma(dr[d], v[vb + d], dp);
            }
            sc = P.scale * sc;
            if (HAS_BIAS) { sc = sc + bias[b * P.bias_bs + (h * P.lq + i) * P.lk + j]; }
            let ds = exp(sc - lse) * (dp - delta) * P.scale;
            for (var d = 0u; d < hd; d = d + 1u) { acc[d] = fma(ds, k[kb + d], acc[d]); }
        }
        for (var d = 0u; d < hd; d = d + 1u) { grad[gb + d] = acc[d]; }
        return;
    }
    // wider heads: the sum in registers ROW_HD dimensions at a time, q_i and dO_i re-read (a
    // store to `grad` per key and dimension is a scattered read-modify-write on llvmpipe)
    for (var d0 = 0u; d0 < hd; d0 = d0 + ROW_HD) {
        let n = min(ROW_HD, hd - d0);
        for (var d = 0u; d < n; d = d + 1u) { acc[d] = 0.0; }
        for (var j = 0u; j < P.lk; j = j + 1u) {
            if (!visible(b, i, j)) { continue; }
            let ds = prob(b, h, i, j) * dscore(b, h, i, j) * P.scale;
            let kb = P.k_offset + b * P.k_bs + j * P.k_rs + kv_head(h) * hd + d0;
            for (var d = 0u; d < n; d = d + 1u) { acc[d] = fma(ds, k[kb + d], acc[d]); }
        }
        for (var d = 0u; d < n; d = d + 1u) { grad[gb + d0 + d] = acc[d]; }
    }
}

// dk (DK = true) or dv of key row j of key/value head hk: over the queries of sequence b (or of
// every sequence when the keys are shared) of each query head that reads hk.
fn key_grad(j: u32, hk: u32, b: u32, dk: bool) {
    let hd = P.hd;
    var gb = P.v_offset + b * P.v_bs + j * P.v_rs + hk * hd;
    if (dk) { gb = P.k_offset + b * P.k_bs + j * P.k_rs + hk * hd; }
    let shared_kv = P.k_bs == 0u && P.v_bs == 0u;
    var b0 = b;
    var b1 = b + 1u;
    if (shared_kv) { b0 = 0u; b1 = P.batch; }
    var acc: array<f32, ROW_HD>;
    if (hd <= ROW_HD) {
        // k_j, v_j and the sum in registers: per query only q_i and dO_i are read
        var kr: array<f32, ROW_HD>;
        var vr: array<f32, ROW_HD>;
        let kb = P.k_offset + b * P.k_bs + j * P.k_rs + hk * hd;
        let vb = P.v_offset + b * P.v_bs + j * P.v_rs + hk * hd;
        for (var d = 0u; d < hd; d = d + 1u) {
            kr[d] = k[kb + d];
            vr[d] = v[vb + d];
            acc[d] = 0.0;
        }
        for (var h = hk * P.kv_group; h < (hk + 1u) * P.kv_group; h = h + 1u) {
        for (var bb = b0; bb < b1; bb = bb + 1u) {
            for (var i = 0u; i < P.lq; i = i + 1u) {
                if (!visible(bb, i, j)) { continue; }
                let qb = P.q_offset + bb * P.q_bs + i * P.q_rs + h * hd;
                let ob = P.o_offset + bb * P.o_bs + i * P.o_rs + h * hd;
                let st = ((bb * P.heads + h) * P.lq + i) * 2u;
                var sc = 0.0;
                for (var d = 0u; d < hd; d = d + 1u) { sc = fma(q[qb + d], kr[d], sc); }
                sc = P.scale * sc;
                if (HAS_BIAS) { sc = sc + bias[bb * P.bias_bs + (h * P.lq + i) * P.lk + j]; }
                let p = exp(sc - stats[st]);
                if (dk) {
                    var dp = 0.0;
                    for (var d = 0u; d < hd; d = d + 1u) { dp = fma(dout[ob + d], vr[d], dp); }
                    let ds = p * (dp - stats[st + 1u]) * P.scale;
                    for (var d = 0u; d < hd; d = d + 1u) { acc[d] = fma(ds, q[qb + d], acc[d]); }
                } else {
                    for (var d = 0u; d < hd; d = d + 1u) { acc[d] = fma(p, dout[ob + d], acc[d]); }
                }
            }
        }
        }
        for (var d = 0u; d < hd; d = d + 1u) { grad[gb + d] = acc[d]; }
        return;
    }
    // wider heads: ROW_HD dimensions at a time, as attention_dq
    for (var d0 = 0u; d0 < hd; d0 = d0 + ROW_HD) {
    let n = min(ROW_HD, hd - d0);
    for (var d = 0u; d < n; d = d + 1u) { acc[d] = 0.0; }
    for (var h = hk * P.kv_group; h < (hk + 1u) * P.kv_group; h = h + 1u) {
    for (var bb = b0; bb < b1; bb = bb + 1u) {
        for (var i = 0u; i < P.lq; i = i + 1u) {
            if (!visible(bb, i, j)) { continue; }
            let p = prob(bb, h, i, j);
            if (dk) {
                let ds = p * dscore(bb, h, i, j) * P.scale;
                let qb = P.q_offset + bb * P.q_bs + i * P.q_rs + h * hd + d0;
                for (var d = 0u; d < n; d = d + 1u) { acc[d] = fma(ds, q[qb + d], acc[d]); }
            } else {
                let ob = P.o_offset + bb * P.o_bs + i * P.o_rs + h * hd + d0;
                for (var d = 0u; d < n; d = d + 1u) { acc[d] = fma(p, dout[ob + d], acc[d]); }
            }
        }
    }
    }
    for (var d = 0u; d < n; d = d + 1u) { grad[gb + d0 + d] = acc[d]; }
    }
}

@compute @workgroup_size(WG, 1, 1)
fn attention_dk(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_index) t: u32) {
    let rh = row_head(wid, nwg, t, P.heads / P.kv_group);
    if (rh.x >= P.lk) { return; }
    key_grad(rh.x, rh.y, wid.z, true);
}

@compute @workgroup_size(WG, 1, 1)
fn attention_dv(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_index) t: u32) {
    let rh = row_head(wid, nwg, t, P.heads / P.kv_group);
    if (rh.x >= P.lk) { return; }
    key_grad(rh.x, rh.y, wid.z, false);
}
