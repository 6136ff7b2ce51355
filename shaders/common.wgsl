// Prelude prepended to every shader family (engine/src/kernels.rs).
//
// Weight words: f32 weights are one element per u32 (bitcast); f16 and bf16 weights are two
// elements per u32, element 2i in the low half (the little-endian byte layout of a safetensors
// f16/bf16 array, so checkpoint bytes upload unchanged). dtype codes: 0 f32, 1 f16, 2 bf16.

fn word_index(i: u32, dtype: u32) -> u32 {
    if (dtype == 0u) { return i; }
    return i >> 1u;
}

fn decode(word: u32, i: u32, dtype: u32) -> f32 {
    if (dtype == 0u) { return bitcast<f32>(word); }
    if (dtype == 1u) { return unpack2x16float(word)[i & 1u]; }
    // bf16 is the upper half of an f32
    if ((i & 1u) == 0u) { return bitcast<f32>(word << 16u); }
    return bitcast<f32>(word & 0xffff0000u);
}

// A masked attention score: a finite stand-in for -inf (exp of differences stays finite).
const MASKED: f32 = -3.0e38;

// One score `sc` into a one-pass (online) softmax with running max m and denominator l:
// returns (m', l', corr, p): the values accumulated so far are rescaled by corr, the new one
// weighed by p (attention_rows and the fused sub-layers).
fn online_softmax(m: f32, l: f32, sc: f32) -> vec4<f32> {
    let m_new = max(m, sc);
    let corr = select(0.0, exp(m - m_new), m > MASKED);
    let p = exp(sc - m_new);
    return vec4<f32>(m_new, fma(l, corr, p), corr, p);
}

// Abramowitz-Stegun 7.1.26 (|error| <= 1.5e-7); WGSL has no erf.
fn erf_f32(x: f32) -> f32 {
    let a = abs(x);
    let t = 1.0 / (1.0 + 0.3275911 * a);
    let y = 1.0 - t * (0.254829592 + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027 + 1.061405429 * t)))) * exp(-a * a);
    return select(y, -y, x < 0.0);
}

// tanh that stays finite for large |x|: sign(x) * (1 - 2 / (exp(2|x|) + 1)), |x| clamped to 15.
fn tanh_f32(x: f32) -> f32 {
    let a = min(abs(x), 15.0);
    let y = 1.0 - 2.0 / (exp(2.0 * a) + 1.0);
    return select(y, -y, x < 0.0);
}

// Activation codes: 0 identity, 1 relu, 2 gelu (exact, erf), 3 gelu (tanh form, HF gelu_new), 4 silu.
fn activate(x: f32, act: u32) -> f32 {
    switch act {
        case 1u: { return max(x, 0.0); }
        case 2u: { return 0.5 * x * (1.0 + erf_f32(x * 0.70710678118654752)); }
        case 3u: { return 0.5 * x * (1.0 + tanh_f32(0.79788456080286536 * (x + 0.044715 * x * x * x))); }
        case 4u: { return x / (1.0 + exp(-x)); }
        default: { return x; }
    }
}

// d act(x) / dx for the same codes (the backward of an activation).
fn activate_grad(x: f32, act: u32) -> f32 {
    switch act {
        case 1u: { return select(0.0, 1.0, x > 0.0); }
        case 2u: {
            // Φ(x) + x·φ(x)
            return 0.5 * (1.0 + erf_f32(x * 0.70710678118654752)) + x * 0.39894228040143268 * exp(-0.5 * x * x);
        }
        case 3u: {
            let u = 0.79788456080286536 * (x + 0.044715 * x * x * x);
            let th = tanh_f32(u);
            return 0.5 * (1.0 + th) + 0.5 * x * (1.0 - th * th) * 0.79788456080286536 * (1.0 + 0.134145 * x * x);
        }
        case 4u: {
            let sg = 1.0 / (1.0 + exp(-x));
            return sg * (1.0 + x * (1.0 - sg));
        }
        default: { return 1.0; }
    }
}

// Workgroups of a dispatch laid out 2-D (x fastest) so more than 65535 can be launched.
fn linear_workgroup(wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wid.x + wid.y * nwg.x;
}
