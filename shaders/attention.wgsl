// Multi-head scaled dot-product attention with an online (flash-style) softmax in f32. A
// workgroup serves QT query rows of one (head, batch): each key and value row it loads is used
// for all QT queries. Masked keys are skipped, which equals HF's additive finfo.min mask.
//
//   o[b, i, h, :] = Σ_j softmax_j(scale · q[b,i,h,:]·k[b,j,h,:] + bias[b,h,i,j]) · v[b,j,h,:]
//
// q:    (B, Lq, H, hd) f32 at q_offset, token row stride q_rs, batch stride q_bs (rows may be
//       slices of a fused QKV projection)
// k, v: (B, Lk, H, hd) f32, same addressing with their own offset/strides
// bias: (B or 1, H, Lq, Lk) f32, batch stride bias_bs (0: shared)   (read only if HAS_BIAS)
// mask: (B, Lk) u32, 1 = attend, 0 = padding                        (read only if HAS_MASK)
// o:    (B, Lq, H, hd) f32 at o_offset, row stride o_rs, batch stride o_bs
// CAUSAL: key j is visible from query i iff j <= i + causal_offset (causal_offset = Lk - Lq
// aligns the last query with the last key).

struct Params {
    lq: u32, lk: u32, heads: u32, hd: u32,
    q_offset: u32, q_rs: u32, q_bs: u32, scale: f32,
    k_offset: u32, k_rs: u32, k_bs: u32, causal_offset: i32,
    v_offset: u32, v_rs: u32, v_bs: u32, bias_bs: u32,
    o_offset: u32, o_rs: u32, o_bs: u32, _p0: u32,
}

override HAS_BIAS: bool = false;
override HAS_MASK: bool = false;
override CAUSAL: bool = false;

const WG: u32 = 64u;
const QT: u32 = 4u;         // query rows per workgroup
const MAX_HD: u32 = 256u;
const PER_THREAD: u32 = 4u; // MAX_HD / WG output dims per invocation
const MASKED: f32 = -3.0e38;

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> q: array<f32>;
@group(0) @binding(2) var<storage, read> k: array<f32>;
@group(0) @binding(3) var<storage, read> v: array<f32>;
@group(0) @binding(4) var<storage, read> bias: array<f32>;
@group(0) @binding(5) var<storage, read> mask: array<u32>;
@group(0) @binding(6) var<storage, read_write> o: array<f32>;

var<workgroup> q_s: array<f32, 1024>; // QT * MAX_HD
var<workgroup> s_s: array<f32, 256>;  // QT * WG
var<workgroup> p_s: array<f32, 256>;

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
    var acc: array<array<f32, PER_THREAD>, QT>;
    let kb = P.k_offset + b * P.k_bs + h * hd;
    let vb = P.v_offset + b * P.v_bs + h * hd;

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
        for (var r = 0u; r < QT; r = r + 1u) {
            let i = i0 + r;
            var visible = key_ok && i < P.lq;
            if (CAUSAL && visible) { visible = i32(j) <= i32(i) + P.causal_offset; }
            var s = MASKED;
            if (visible) {
                s = P.scale * dots[r];
                if (HAS_BIAS) { s = s + bias[b * P.bias_bs + (h * P.lq + i) * P.lk + j]; }
            }
            s_s[r * WG + t] = s;
        }
        workgroupBarrier();

        let count = min(WG, P.lk - j0);
        var m_new = array<f32, QT>(MASKED, MASKED, MASKED, MASKED);
        for (var r = 0u; r < QT; r = r + 1u) {
            var cmax = MASKED;
            for (var u = 0u; u < count; u = u + 1u) { cmax = max(cmax, s_s[r * WG + u]); }
            m_new[r] = max(m[r], cmax);
            let s = s_s[r * WG + t];
            p_s[r * WG + t] = select(0.0, exp(s - m_new[r]), s > MASKED);
        }
        workgroupBarrier();

        for (var r = 0u; r < QT; r = r + 1u) {
            if (m_new[r] > MASKED) {
                let corr = select(0.0, exp(m[r] - m_new[r]), m[r] > MASKED);
                l[r] = l[r] * corr;
                for (var rr = 0u; rr < PER_THREAD; rr = rr + 1u) { acc[r][rr] = acc[r][rr] * corr; }
            }
        }
        for (var u = 0u; u < count; u = u + 1u) {
            let vr = vb + (j0 + u) * P.v_rs;
            var vv = array<f32, PER_THREAD>(0.0, 0.0, 0.0, 0.0);
            for (var rr = 0u; rr < PER_THREAD; rr = rr + 1u) {
                let d = t + rr * WG;
                if (d < hd) { vv[rr] = v[vr + d]; }
            }
            for (var r = 0u; r < QT; r = r + 1u) {
                let p = p_s[r * WG + u];
                l[r] = l[r] + p;
                for (var rr = 0u; rr < PER_THREAD; rr = rr + 1u) { acc[r][rr] = fma(p, vv[rr], acc[r][rr]); }
            }
        }
        for (var r = 0u; r < QT; r = r + 1u) {
            if (m_new[r] > MASKED) { m[r] = m_new[r]; }
        }
    }

    for (var r = 0u; r < QT; r = r + 1u) {
        let i = i0 + r;
        if (i >= P.lq) { break; }
        let ob = P.o_offset + b * P.o_bs + i * P.o_rs + h * hd;
        let inv = select(0.0, 1.0 / l[r], l[r] > 0.0);
        for (var rr = 0u; rr < PER_THREAD; rr = rr + 1u) {
            let d = t + rr * WG;
            if (d < hd) { o[ob + d] = acc[r][rr] * inv; }
        }
    }
}
