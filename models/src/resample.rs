//! Separable 1-D resampling filters with PyTorch's exact semantics, as taps per output index.
//! Used for DINOv2's position-embedding interpolation and image preprocessing
//! (docs/models/dinov2.md).

/// `(input index, weight)` pairs for each output index.
pub type Taps = Vec<Vec<(usize, f64)>>;

fn cubic(x: f64, a: f64) -> f64 {
    let x = x.abs();
    if x <= 1.0 {
        ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        ((a * x - 5.0 * a) * x + 8.0 * a) * x - 4.0 * a
    } else {
        0.0
    }
}

/// `F.interpolate(mode="bicubic", align_corners=False)` without antialias (A = −0.75): four
/// taps at floor(src) − 1 .. + 2, indices clamped (border taps accumulate).
pub fn bicubic(input: usize, output: usize) -> Taps {
    let scale = input as f64 / output as f64;
    (0..output)
        .map(|o| {
            let src = scale * (o as f64 + 0.5) - 0.5;
            let i0 = src.floor();
            let t = src - i0;
            let mut taps: Vec<(usize, f64)> = Vec::new();
            for (k, w) in [
                cubic(t + 1.0, -0.75),
                cubic(t, -0.75),
                cubic(1.0 - t, -0.75),
                cubic(2.0 - t, -0.75),
            ]
            .into_iter()
            .enumerate()
            {
                let idx = (i0 as i64 - 1 + k as i64).clamp(0, input as i64 - 1) as usize;
                match taps.iter_mut().find(|(i, _)| *i == idx) {
                    Some(e) => e.1 += w,
                    None => taps.push((idx, w)),
                }
            }
            taps
        })
        .collect()
}

/// Antialiased resampling as PyTorch's `_upsample_*_aa` (PIL-style): support = radius·max(scale,
/// 1), weights `filter((j − centre + 0.5)/max(scale, 1))` over [xmin, xmax), normalised.
fn antialiased(input: usize, output: usize, radius: f64, filter: impl Fn(f64) -> f64) -> Taps {
    let scale = input as f64 / output as f64;
    let stretch = scale.max(1.0);
    let support = radius * stretch;
    (0..output)
        .map(|o| {
            let centre = scale * (o as f64 + 0.5);
            let xmin = ((centre - support + 0.5) as i64).max(0) as usize; // int() truncates
            let xmax = ((centre + support + 0.5) as i64).min(input as i64) as usize;
            let w: Vec<f64> = (xmin..xmax)
                .map(|j| filter((j as f64 - centre + 0.5) / stretch))
                .collect();
            let total: f64 = w.iter().sum();
            (xmin..xmax)
                .zip(w)
                .map(|(j, w)| (j, if total != 0.0 { w / total } else { 0.0 }))
                .collect()
        })
        .collect()
}

/// `F.interpolate(mode="bicubic", align_corners=False, antialias=True)` (A = −0.5).
pub fn bicubic_antialias(input: usize, output: usize) -> Taps {
    antialiased(input, output, 2.0, |x| cubic(x, -0.5))
}

/// `F.interpolate(mode="bilinear", align_corners=False)` without antialias.
pub fn bilinear(input: usize, output: usize) -> Taps {
    let scale = input as f64 / output as f64;
    (0..output)
        .map(|o| {
            let src = (scale * (o as f64 + 0.5) - 0.5).max(0.0);
            let i0 = (src.floor() as usize).min(input - 1);
            let l = src - i0 as f64;
            let i1 = if i0 < input - 1 { i0 + 1 } else { i0 };
            if i1 == i0 {
                vec![(i0, 1.0)]
            } else {
                vec![(i0, 1.0 - l), (i1, l)]
            }
        })
        .collect()
}

/// `F.interpolate(mode="bilinear", antialias=True)` / torchvision `Resize` on tensors (triangle).
pub fn bilinear_antialias(input: usize, output: usize) -> Taps {
    antialiased(input, output, 1.0, |x| (1.0 - x.abs()).max(0.0))
}

/// Applies `rows` then `cols` taps to a (H, W) plane.
pub fn resample_plane(plane: &[f64], w: usize, rows: &Taps, cols: &Taps) -> Vec<f64> {
    let mut tmp = vec![0.0; rows.len() * w];
    for (o, taps) in rows.iter().enumerate() {
        for &(i, wt) in taps {
            for x in 0..w {
                tmp[o * w + x] += wt * plane[i * w + x];
            }
        }
    }
    let mut out = vec![0.0; rows.len() * cols.len()];
    for y in 0..rows.len() {
        for (o, taps) in cols.iter().enumerate() {
            out[y * cols.len() + o] = taps.iter().map(|&(i, wt)| wt * tmp[y * w + i]).sum();
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bicubic_37_to_16_matches_the_spec_table() {
        // the bicubic table (37 → 16): out0 = {0: 0.326126, 1: 0.784904, 2: −0.111031};
        // out7 = {15: −0.015450, 16: 0.149040, 17: 0.949837, 18: −0.083427}
        let t = bicubic(37, 16);
        let get = |o: usize, i: usize| {
            t[o].iter()
                .find(|(j, _)| *j == i)
                .map(|x| x.1)
                .unwrap_or(0.0)
        };
        for (o, i, w) in [
            (0, 0, 0.326126),
            (0, 1, 0.784904),
            (0, 2, -0.111031),
            (7, 15, -0.015450),
            (7, 16, 0.149040),
            (7, 17, 0.949837),
            (7, 18, -0.083427),
        ] {
            assert!(
                (get(o, i) - w).abs() < 1e-6,
                "out {o} tap {i}: {}",
                get(o, i)
            );
        }
        for row in t
            .iter()
            .chain(bicubic_antialias(37, 16).iter())
            .chain(bilinear(256, 224).iter())
        {
            assert!((row.iter().map(|x| x.1).sum::<f64>() - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn bilinear_256_to_224_matches_the_spec() {
        // bilinear 256 → 224: row 0 = {0: 0.928571, 1: 0.071429}, row 1 = {1: 0.785714, 2: 0.214286}
        let t = bilinear(256, 224);
        assert!(
            (t[0][0].1 - 0.928571).abs() < 1e-6
                && t[0][1].0 == 1
                && (t[0][1].1 - 0.071429).abs() < 1e-6
        );
        assert!(
            t[1][0].0 == 1
                && (t[1][0].1 - 0.785714).abs() < 1e-6
                && (t[1][1].1 - 0.214286).abs() < 1e-6
        );
    }
}
