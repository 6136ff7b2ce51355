// Image preprocessing: separable resampling of RGB8 frames with precomputed taps, then
// normalisation, written channel-first.
//   y[b, c, oy, ox] = (Σ_i Σ_j rw[oy,i]·cw[ox,j]·frame[b, ri[oy,i], ci[ox,j], c] / 255 − mean[c]) / std[c]
// frames: (B, H, W, 3) u8, four bytes per u32 word (little-endian)
// rows:   (OH, K) pairs (index as f32, weight) f32;  cols: (OW, K) pairs
// y:      (B, 3, OH, OW) f32

struct Params {
    b: u32, h: u32, w: u32, k: u32,
    oh: u32, ow: u32, _p0: u32, _p1: u32,
    mean: vec4<f32>,
    inv_std: vec4<f32>,
}

// Invocations per workgroup, set by the Rust side (one element each).
override WG: u32;

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> frames: array<u32>;
@group(0) @binding(2) var<storage, read> rows: array<f32>;
@group(0) @binding(3) var<storage, read> cols: array<f32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;

fn byte_at(i: u32) -> f32 {
    return f32((frames[i >> 2u] >> ((i & 3u) * 8u)) & 0xffu);
}

@compute @workgroup_size(WG, 1, 1)
fn resample_normalize(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                      @builtin(local_invocation_index) t: u32) {
    let i = linear_workgroup(wid, nwg) * WG + t;
    let plane = P.oh * P.ow;
    if (i >= P.b * 3u * plane) { return; }
    let ox = i % P.ow;
    let oy = (i / P.ow) % P.oh;
    let c = (i / plane) % 3u;
    let b = i / (3u * plane);
    var acc = 0.0;
    for (var ki = 0u; ki < P.k; ki = ki + 1u) {
        let rw = rows[(oy * P.k + ki) * 2u + 1u];
        if (rw == 0.0) { continue; }
        let ri = u32(rows[(oy * P.k + ki) * 2u]);
        var racc = 0.0;
        for (var kj = 0u; kj < P.k; kj = kj + 1u) {
            let cw = cols[(ox * P.k + kj) * 2u + 1u];
            let ci = u32(cols[(ox * P.k + kj) * 2u]);
            racc = fma(cw, byte_at(((b * P.h + ri) * P.w + ci) * 3u + c), racc);
        }
        acc = fma(rw, racc, acc);
    }
    y[i] = (acc / 255.0 - P.mean[c]) * P.inv_std[c];
}
