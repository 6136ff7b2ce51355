// Rotary position embedding (RoPE), in place, the half-split layout of lerobot's SmolVLA and
// of Llama/HF `rotate_half`: per row r and head h of a token-row tensor, with i < hd/2,
//
//   x1 = x[r, h, i],  x2 = x[r, h, i + hd/2],  c = table[r, i],  s = table[r, hd/2 + i]
//   x[r, h, i]        = x1·c − x2·s
//   x[r, h, i + hd/2] = x2·c + x1·s
//
// x:     (rows, ≥ offset + heads·hd) f32, row stride rs: the `heads` rotated heads start at
//        `offset` (e.g. the Q and K columns of a fused QKV projection, side by side)
// table: (rows, hd) f32: cos(θ) then sin(θ) of each row's position for each of the hd/2
//        frequencies (computed on the host from the positions: ops::rope_table)
// INVERSE rotates by −θ (x1·c + x2·s, x2·c − x1·s): the backward, since the rotation's
// transpose is its inverse.
// One invocation per (row, head, i), 2-D workgroup grid.

struct Params { rows: u32, heads: u32, hd: u32, offset: u32, rs: u32, _p0: u32, _p1: u32, _p2: u32, }

override WG: u32;
override INVERSE: bool = false;

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> table: array<f32>;
@group(0) @binding(2) var<storage, read_write> x: array<f32>;

@compute @workgroup_size(WG, 1, 1)
fn rope(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) t: u32) {
    let half = P.hd / 2u;
    let e = linear_workgroup(wid, nwg) * WG + t;
    if (e >= P.rows * P.heads * half) { return; }
    let i = e % half;
    let h = (e / half) % P.heads;
    let r = e / (half * P.heads);
    let base = r * P.rs + P.offset + h * P.hd;
    let c = table[r * P.hd + i];
    let s = select(table[r * P.hd + half + i], -table[r * P.hd + half + i], INVERSE);
    let x1 = x[base + i];
    let x2 = x[base + half + i];
    x[base + i] = x1 * c - x2 * s;
    x[base + half + i] = x2 * c + x1 * s;
}
