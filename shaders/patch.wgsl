// im2col for a non-overlapping patch embedding (Conv2d with kernel = stride = patch); the
// projection is then an NT matmul against the conv weight viewed as (D, C·p·p).
//   y[b, gy·gw + gx, c·p·p + ky·p + kx] = img[b, c, gy·p + ky, gx·p + kx]
// img: (B, C, H, W) f32;  y: (B, gh·gw, C·p·p) f32

struct Params { batch: u32, c: u32, h: u32, w: u32, p: u32, gh: u32, gw: u32, _p0: u32, }

// Invocations per workgroup, set by the Rust side (one element each).
override WG: u32;

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> img: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;

@compute @workgroup_size(WG, 1, 1)
fn im2col(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) t: u32) {
    let i = linear_workgroup(wid, nwg) * WG + t;
    let pp = P.p * P.p;
    let kdim = P.c * pp;
    let tokens = P.gh * P.gw;
    if (i >= P.batch * tokens * kdim) { return; }
    let e = i % kdim;
    let n = (i / kdim) % tokens;
    let b = i / (kdim * tokens);
    let c = e / pp;
    let ky = (e % pp) / P.p;
    let kx = e % P.p;
    let gy = n / P.gw;
    let gx = n % P.gw;
    y[i] = img[((b * P.c + c) * P.h + gy * P.p + ky) * P.w + gx * P.p + kx];
}
