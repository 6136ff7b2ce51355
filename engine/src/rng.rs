//! Counter-based noise, the CPU twin of shaders/rng.wgsl: Philox4x32-10 (Salmon, Moraes, Dror,
//! Shaw, "Parallel random numbers: as easy as 1, 2, 3", SC'11) and a Box-Muller transform built
//! from correctly rounded + and * only, so CPU and GPU give the same bits. Rust never contracts
//! a*b+c into an FMA, which is what the shader's `sealed` products prevent on the GPU.

pub const PHILOX_M0: u32 = 0xD251_1F53;
pub const PHILOX_M1: u32 = 0xCD9E_8D57;
pub const PHILOX_W0: u32 = 0x9E37_79B9;
pub const PHILOX_W1: u32 = 0xBB67_AE85;

pub fn philox4x32_10(ctr: [u32; 4], key: [u32; 2]) -> [u32; 4] {
    let mut c = ctr;
    let mut k = key;
    for r in 0..10 {
        if r > 0 {
            k = [k[0].wrapping_add(PHILOX_W0), k[1].wrapping_add(PHILOX_W1)];
        }
        let p0 = PHILOX_M0 as u64 * c[0] as u64;
        let p1 = PHILOX_M1 as u64 * c[2] as u64;
        c = [
            (p1 >> 32) as u32 ^ c[1] ^ k[0],
            p1 as u32,
            (p0 >> 32) as u32 ^ c[3] ^ k[1],
            p0 as u32,
        ];
    }
    c
}

fn k(bits: u32) -> f32 {
    f32::from_bits(bits)
}

fn ln_det(u: f32) -> f32 {
    let bits = u.to_bits();
    let mut e = (bits >> 23) as i32 - 127;
    let mut mb = (bits & 0x007f_ffff) | 0x3f80_0000;
    if mb > 0x3fb5_04f3 {
        mb -= 0x0080_0000;
        e += 1;
    }
    let f = f32::from_bits(mb) - 1.0;
    let d = 2.0 + f;
    let mut r = 0.5f32;
    for _ in 0..5 {
        r *= 2.0 - d * r;
    }
    let s = f * r;
    let s2 = s * s;
    let mut p = k(0x3dba_2e8c);
    p = k(0x3de3_8e39) + s2 * p;
    p = k(0x3e12_4925) + s2 * p;
    p = k(0x3e4c_cccd) + s2 * p;
    p = k(0x3eaa_aaab) + s2 * p;
    p = 1.0 + s2 * p;
    e as f32 * k(0x3f31_7218) + (2.0 * s) * p
}

fn sqrt_det(x: f32) -> f32 {
    if x <= 0.0 {
        return 0.0;
    }
    let mut r = f32::from_bits(0x5f37_59df - (x.to_bits() >> 1));
    let hx = 0.5 * x;
    for _ in 0..4 {
        r *= 1.5 - hx * (r * r);
    }
    x * r
}

fn cos_sin_turn(v: u32) -> (f32, f32) {
    let q = v >> 22;
    let a = (v & 0x3f_ffff) as f32 * k(0x34c9_0fdb);
    let a2 = a * a;
    let mut s = k(0x2f30_9231);
    for c in [
        0xb2d7_322b,
        0x3638_ef1d,
        0xb950_0d01,
        0x3c08_8889,
        0xbe2a_aaab,
    ] {
        s = k(c) + a2 * s;
    }
    s = a * (1.0 + a2 * s);
    let mut c = k(0xad49_cba5);
    for b in [
        0x310f_76c7,
        0xb493_f27e,
        0x37d0_0d01,
        0xbab6_0b61,
        0x3d2a_aaab,
        0xbf00_0000,
    ] {
        c = k(b) + a2 * c;
    }
    c = 1.0 + a2 * c;
    match q {
        1 => (-s, c),
        2 => (-c, -s),
        3 => (s, -c),
        _ => (c, s),
    }
}

fn box_muller(x0: u32, x1: u32) -> (f32, f32) {
    let u = ((x0 >> 8) + 1) as f32 * k(0x3380_0000);
    let radius = sqrt_det(-2.0 * ln_det(u));
    let (c, s) = cos_sin_turn(x1 >> 8);
    (radius * c, radius * s)
}

/// The four normals of Philox block `block` of stream `(seed, stream)`.
pub fn normal_block(seed: u64, stream: u64, block: u64) -> [f32; 4] {
    let x = philox4x32_10(
        [
            block as u32,
            (block >> 32) as u32,
            stream as u32,
            (stream >> 32) as u32,
        ],
        [seed as u32, (seed >> 32) as u32],
    );
    let (a, b) = box_muller(x[0], x[1]);
    let (c, d) = box_muller(x[2], x[3]);
    [a, b, c, d]
}

/// Elements `[offset, offset + n)` of the standard normal stream `(seed, stream)`.
pub fn normal(seed: u64, stream: u64, offset: u64, n: usize) -> Vec<f32> {
    (offset..offset + n as u64)
        .map(|e| normal_block(seed, stream, e / 4)[(e % 4) as usize])
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    // Known-answer vectors of Random123's kat_vectors for philox4x32_10.
    #[test]
    fn philox_known_answers() {
        assert_eq!(
            philox4x32_10([0; 4], [0; 2]),
            [0x6627e8d5, 0xe169c58d, 0xbc57ac4c, 0x9b00dbd8]
        );
        assert_eq!(
            philox4x32_10([u32::MAX; 4], [u32::MAX; 2]),
            [0x408f276d, 0x41c83b0e, 0xa20bc7c6, 0x6d5451fd]
        );
        assert_eq!(
            philox4x32_10(
                [0x243f6a88, 0x85a308d3, 0x13198a2e, 0x03707344],
                [0xa4093822, 0x299f31d0]
            ),
            [0xd16cfe09, 0x94fdcceb, 0x5001e420, 0x24126ea1]
        );
    }

    #[test]
    fn deterministic_transcendentals_are_accurate() {
        for i in 1..=4096u32 {
            let u = i as f32 / 4096.0;
            assert!((ln_det(u) as f64 - (u as f64).ln()).abs() < 2e-6, "ln {u}");
            let x = i as f32 * 0.01;
            assert!(
                (sqrt_det(x) as f64 - (x as f64).sqrt()).abs() < 1e-6 * (x as f64).sqrt().max(1.0),
                "sqrt {x}"
            );
            let v = i * 4096;
            let (c, s) = cos_sin_turn(v);
            let a = std::f64::consts::TAU * v as f64 / 16777216.0;
            assert!(
                (c as f64 - a.cos()).abs() < 1e-6 && (s as f64 - a.sin()).abs() < 1e-6,
                "cos/sin {a}"
            );
        }
    }

    #[test]
    fn normal_moments() {
        let z = normal(7, 3, 0, 200_000);
        let n = z.len() as f64;
        let mean = z.iter().map(|&v| v as f64).sum::<f64>() / n;
        let var = z.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
        let kurt = z.iter().map(|&v| (v as f64 - mean).powi(4)).sum::<f64>() / n / var.powi(2);
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.01, "var {var}");
        assert!((kurt - 3.0).abs() < 0.05, "kurtosis {kurt}");
        // offset windows are slices of the same stream; streams and seeds differ
        assert_eq!(normal(7, 3, 5, 10), z[5..15].to_vec());
        assert_ne!(normal(7, 4, 0, 8), z[..8].to_vec());
        assert_ne!(normal(8, 3, 0, 8), z[..8].to_vec());
    }
}
