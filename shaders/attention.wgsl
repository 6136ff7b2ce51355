// Multi-head scaled dot-product attention, one workgroup per (query row, head, batch), keys in
// chunks of WG with an online (flash-style) softmax in f32. Masked keys are skipped, which equals
// HF's additive finfo.min mask (exp underflows to 0).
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

var<workgroup> q_s: array<f32, MAX_HD>;
var<workgroup> s_s: array<f32, WG>;
var<workgroup> p_s: array<f32, WG>;

@compute @workgroup_size(WG, 1, 1)
fn attention(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) t: u32) {
    let i = wid.x;
    let h = wid.y;
    let b = wid.z;
    let hd = P.hd;
    let qb = P.q_offset + b * P.q_bs + i * P.q_rs + h * hd;
    for (var d = t; d < hd; d = d + WG) { q_s[d] = q[qb + d]; }
    workgroupBarrier();

    var m = MASKED;
    var l = 0.0;
    var acc = array<f32, PER_THREAD>(0.0, 0.0, 0.0, 0.0);
    let kb = P.k_offset + b * P.k_bs + h * hd;
    let vb = P.v_offset + b * P.v_bs + h * hd;
    let bias_row = b * P.bias_bs + (h * P.lq + i) * P.lk;

    for (var j0 = 0u; j0 < P.lk; j0 = j0 + WG) {
        let j = j0 + t;
        var s = MASKED;
        var visible = j < P.lk;
        if (HAS_MASK && visible) { visible = mask[b * P.lk + j] != 0u; }
        if (CAUSAL && visible) { visible = i32(j) <= i32(i) + P.causal_offset; }
        if (visible) {
            var dot = 0.0;
            let kr = kb + j * P.k_rs;
            for (var d = 0u; d < hd; d = d + 1u) { dot = fma(q_s[d], k[kr + d], dot); }
            s = P.scale * dot;
            if (HAS_BIAS) { s = s + bias[bias_row + j]; }
        }
        s_s[t] = s;
        workgroupBarrier();

        let count = min(WG, P.lk - j0);
        var cmax = MASKED;
        for (var u = 0u; u < count; u = u + 1u) { cmax = max(cmax, s_s[u]); }
        let m_new = max(m, cmax);
        p_s[t] = select(0.0, exp(s - m_new), s > MASKED);
        workgroupBarrier();

        if (m_new > MASKED) {
            let corr = select(0.0, exp(m - m_new), m > MASKED);
            l = l * corr;
            for (var r = 0u; r < PER_THREAD; r = r + 1u) { acc[r] = acc[r] * corr; }
            for (var u = 0u; u < count; u = u + 1u) {
                let p = p_s[u];
                l = l + p;
                let vr = vb + (j0 + u) * P.v_rs;
                for (var r = 0u; r < PER_THREAD; r = r + 1u) {
                    let d = t + r * WG;
                    if (d < hd) { acc[r] = fma(p, v[vr + d], acc[r]); }
                }
            }
            m = m_new;
        }
    }

    let ob = P.o_offset + b * P.o_bs + i * P.o_rs + h * hd;
    let inv = select(0.0, 1.0 / l, l > 0.0);
    for (var r = 0u; r < PER_THREAD; r = r + 1u) {
        let d = t + r * WG;
        if (d < hd) { o[ob + d] = acc[r] * inv; }
    }
}
