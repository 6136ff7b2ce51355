// Counter-based standard normal noise: Philox4x32-10 (Salmon et al., SC'11; Random123) feeding a
// Box-Muller transform, bit-identical to engine::rng on the CPU.
//
// Bit identity: only correctly rounded IEEE ops (+, -, *, exact conversions and bit tricks) are
// used; log, sqrt, sin and cos are polynomials/Newton steps; every product passes through
// `sealed` (xor with a uniform zero) so no driver can contract it into an FMA; constants are
// given as bit patterns. The CPU twin evaluates the same expression tree.
//
// Element e of a draw (seed, stream) comes from Philox block c = (offset + e) / 4 with counter
// (c_lo, c_hi, stream_lo, stream_hi), key (seed_lo, seed_hi); lane (offset + e) % 4 picks
// [z0(x0,x1), z1(x0,x1), z0(x2,x3), z1(x2,x3)].
// y: (n,) f32

struct Params {
    n: u32, offset_lo: u32, offset_hi: u32, zero: u32,
    seed_lo: u32, seed_hi: u32, stream_lo: u32, stream_hi: u32,
}

// Philox blocks per workgroup (one per invocation), set by the Rust side.
override WG: u32;

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read_write> y: array<f32>;

fn mulhi(a: u32, b: u32) -> u32 {
    let a0 = a & 0xffffu;
    let a1 = a >> 16u;
    let b0 = b & 0xffffu;
    let b1 = b >> 16u;
    let cross = ((a0 * b0) >> 16u) + ((a1 * b0) & 0xffffu) + a0 * b1;
    return a1 * b1 + ((a1 * b0) >> 16u) + (cross >> 16u);
}

fn philox4x32_10(ctr_in: vec4<u32>, key_in: vec2<u32>) -> vec4<u32> {
    var c = ctr_in;
    var k = key_in;
    for (var r = 0u; r < 10u; r = r + 1u) {
        if (r > 0u) { k = k + vec2<u32>(0x9E3779B9u, 0xBB67AE85u); }
        let hi0 = mulhi(0xD2511F53u, c.x);
        let lo0 = 0xD2511F53u * c.x;
        let hi1 = mulhi(0xCD9E8D57u, c.z);
        let lo1 = 0xCD9E8D57u * c.z;
        c = vec4<u32>(hi1 ^ c.y ^ k.x, lo1, hi0 ^ c.w ^ k.y, lo0);
    }
    return c;
}

fn sealed(a: f32, b: f32) -> f32 { return bitcast<f32>(bitcast<u32>(a * b) ^ P.zero); }
fn k(bits: u32) -> f32 { return bitcast<f32>(bits); }

// ln(u) for u in (0, 1]: u = 2^e·m, m in [√½, √2), ln m = 2·atanh(f / (2 + f)), f = m - 1.
fn ln_det(u: f32) -> f32 {
    let bits = bitcast<u32>(u);
    var e = i32(bits >> 23u) - 127;
    var mb = (bits & 0x007fffffu) | 0x3f800000u;
    if (mb > 0x3fb504f3u) { mb = mb - 0x00800000u; e = e + 1; }
    let f = bitcast<f32>(mb) - 1.0;
    let d = 2.0 + f;
    var r = 0.5;
    for (var i = 0u; i < 5u; i = i + 1u) { r = sealed(r, 2.0 - sealed(d, r)); }
    let s = sealed(f, r);
    let s2 = sealed(s, s);
    var p = k(0x3dba2e8cu);                       // 1/11
    p = k(0x3de38e39u) + sealed(s2, p);           // 1/9
    p = k(0x3e124925u) + sealed(s2, p);           // 1/7
    p = k(0x3e4ccccdu) + sealed(s2, p);           // 1/5
    p = k(0x3eaaaaabu) + sealed(s2, p);           // 1/3
    p = 1.0 + sealed(s2, p);
    return sealed(f32(e), k(0x3f317218u)) + sealed(2.0 * s, p);
}

fn sqrt_det(x: f32) -> f32 {
    if (x <= 0.0) { return 0.0; }
    var r = bitcast<f32>(0x5f3759dfu - (bitcast<u32>(x) >> 1u));
    let hx = 0.5 * x;
    for (var i = 0u; i < 4u; i = i + 1u) { r = sealed(r, 1.5 - sealed(hx, sealed(r, r))); }
    return sealed(x, r);
}

// (cos, sin) of 2π·v/2^24 for a 24-bit v: exact quadrant split, Taylor polynomials on [0, π/2).
fn cos_sin_turn(v: u32) -> vec2<f32> {
    let q = v >> 22u;
    let a = sealed(f32(v & 0x3fffffu), k(0x34c90fdbu));
    let a2 = sealed(a, a);
    var s = k(0x2f309231u);
    s = k(0xb2d7322bu) + sealed(a2, s);
    s = k(0x3638ef1du) + sealed(a2, s);
    s = k(0xb9500d01u) + sealed(a2, s);
    s = k(0x3c088889u) + sealed(a2, s);
    s = k(0xbe2aaaabu) + sealed(a2, s);
    s = sealed(a, 1.0 + sealed(a2, s));
    var c = k(0xad49cba5u);
    c = k(0x310f76c7u) + sealed(a2, c);
    c = k(0xb493f27eu) + sealed(a2, c);
    c = k(0x37d00d01u) + sealed(a2, c);
    c = k(0xbab60b61u) + sealed(a2, c);
    c = k(0x3d2aaaabu) + sealed(a2, c);
    c = k(0xbf000000u) + sealed(a2, c);
    c = 1.0 + sealed(a2, c);
    switch q {
        case 1u: { return vec2<f32>(-s, c); }
        case 2u: { return vec2<f32>(-c, -s); }
        case 3u: { return vec2<f32>(s, -c); }
        default: { return vec2<f32>(c, s); }
    }
}

fn box_muller(x0: u32, x1: u32) -> vec2<f32> {
    let u = sealed(f32((x0 >> 8u) + 1u), k(0x33800000u)); // (0, 1], 2^-24
    let radius = sqrt_det(-2.0 * ln_det(u));
    let cs = cos_sin_turn(x1 >> 8u);
    return vec2<f32>(sealed(radius, cs.x), sealed(radius, cs.y));
}

@compute @workgroup_size(WG, 1, 1)
fn normal(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) t: u32) {
    // One invocation per Philox block touched by [offset, offset + n).
    let first_lane = P.offset_lo & 3u;
    let blocks = (first_lane + P.n + 3u) / 4u;
    let bi = linear_workgroup(wid, nwg) * WG + t;
    if (bi >= blocks) { return; }
    // block = offset / 4 + bi as a 64-bit counter
    let base_lo = (P.offset_lo >> 2u) | (P.offset_hi << 30u);
    let base_hi = P.offset_hi >> 2u;
    let lo = base_lo + bi;
    let hi = base_hi + select(0u, 1u, lo < base_lo);
    let x = philox4x32_10(vec4<u32>(lo, hi, P.stream_lo, P.stream_hi), vec2<u32>(P.seed_lo, P.seed_hi));
    let z01 = box_muller(x.x, x.y);
    let z23 = box_muller(x.z, x.w);
    let z = array<f32, 4>(z01.x, z01.y, z23.x, z23.y);
    for (var lane = 0u; lane < 4u; lane = lane + 1u) {
        let gi = bi * 4u + lane; // index relative to the first block's lane 0
        if (gi >= first_lane && gi - first_lane < P.n) { y[gi - first_lane] = z[lane]; }
    }
}
