//! Every backward kernel against its CPU twin on odd shapes (outputs poisoned with NaN), and
//! every CPU twin against central finite differences of an f64 forward: the loss is
//! `L = Σ r ⊙ y` for a random r, so dL/dy = r and the gradient of any input is the backward of r.

use engine::ops::{
    self, Activation, Attention, AttentionGrads, Gate, LinearGrads, ModRows, NormGrads, NormKind,
    View,
};
use engine::reference as cpu;
use engine::DType;
use testkit::*;

/// f32 parity of a GPU gradient with its CPU twin.
const TOL: f32 = 1e-4;

/// Central differences of `f` at `x` (f64), each coordinate in turn.
fn numeric_grad(x: &[f64], f: impl Fn(&[f64]) -> f64) -> Vec<f64> {
    let mut x = x.to_vec();
    (0..x.len())
        .map(|i| {
            let h = 1e-6 * x[i].abs().max(1.0);
            let x0 = x[i];
            x[i] = x0 + h;
            let up = f(&x);
            x[i] = x0 - h;
            let down = f(&x);
            x[i] = x0;
            (up - down) / (2.0 * h)
        })
        .collect()
}

/// The CPU twin's gradient equals central differences of the f64 forward.
fn assert_matches_numeric(analytic: &[f64], numeric: &[f64], what: &str) {
    assert_eq!(analytic.len(), numeric.len(), "{what}: length");
    let scale = numeric.iter().fold(1e-12f64, |m, v| m.max(v.abs()));
    let err = analytic
        .iter()
        .zip(numeric)
        .fold(0f64, |m, (a, n)| m.max((a - n).abs()));
    assert!(
        err / scale < 1e-6,
        "{what}: twin vs finite differences {:.3e} (max |grad| {scale:.3e})",
        err / scale
    );
}

fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

fn f32s(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

fn dot(a: &[f64], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * *y as f64).sum()
}

fn linear64(x: &[f64], w: &[f64], b: &[f64], m: usize, n: usize, k: usize) -> Vec<f64> {
    (0..m * n)
        .map(|e| {
            let (i, j) = (e / n, e % n);
            b[j] + (0..k).map(|kk| x[i * k + kk] * w[j * k + kk]).sum::<f64>()
        })
        .collect()
}

#[test]
fn linear_backward_matches_twin_and_finite_differences() {
    on_each_adapter(|| {
        for (case, &(m, n, k)) in [(1, 1, 1), (7, 65, 33), (65, 7, 257), (17, 130, 9)]
            .iter()
            .enumerate()
        {
            let mut r = rng(100 + case as u64);
            let (x, w, b) = (
                rand_vec(&mut r, m * k, 1.0),
                rand_vec(&mut r, n * k, 0.5),
                rand_vec(&mut r, n, 0.5),
            );
            let dy = rand_vec(&mut r, m * n, 1.0);
            let (dw0, db0) = (rand_vec(&mut r, n * k, 0.3), rand_vec(&mut r, n, 0.3));
            // twin: dx = dy·W, dW = dyᵀ·x, db = Σ dy
            let dx_want: Vec<f64> = (0..m * k)
                .map(|e| {
                    (0..n)
                        .map(|j| dy[e / k * n + j] as f64 * w[j * k + e % k] as f64)
                        .sum()
                })
                .collect();
            let dw_want: Vec<f64> = (0..n * k)
                .map(|e| {
                    (0..m)
                        .map(|i| dy[i * n + e / k] as f64 * x[i * k + e % k] as f64)
                        .sum()
                })
                .collect();
            let db_want: Vec<f64> = (0..n)
                .map(|j| (0..m).map(|i| dy[i * n + j] as f64).sum())
                .collect();
            if m * n * k < 5000 {
                let (x64, w64, b64) = (f64s(&x), f64s(&w), f64s(&b));
                let loss_x = |v: &[f64]| dot(&linear64(v, &w64, &b64, m, n, k), &dy);
                assert_matches_numeric(&dx_want, &numeric_grad(&x64, loss_x), "dx");
                let loss_w = |v: &[f64]| dot(&linear64(&x64, v, &b64, m, n, k), &dy);
                assert_matches_numeric(&dw_want, &numeric_grad(&w64, loss_w), "dW");
                let loss_b = |v: &[f64]| dot(&linear64(&x64, &w64, v, m, n, k), &dy);
                assert_matches_numeric(&db_want, &numeric_grad(&b64, loss_b), "db");
            }
            let c = ctx();
            let (xt, wt, dyt) = (
                c.upload_f32(&[m, k], &x).unwrap(),
                c.upload_f32(&[n, k], &w).unwrap(),
                c.upload_f32(&[m, n], &dy).unwrap(),
            );
            let (dwt, dbt) = (
                c.upload_f32(&[n, k], &dw0).unwrap(),
                c.upload_f32(&[n], &db0).unwrap(),
            );
            let mut rec = c.recorder("linear backward");
            let grads = LinearGrads {
                dw: Some(&dwt),
                db: Some(&dbt),
            };
            let dx = ops::linear_backward(&mut rec, &xt, &wt, &dyt, grads, true)
                .unwrap()
                .unwrap();
            rec.submit();
            let what = format!("linear {m}x{n}x{k}");
            assert_close(&read(&dx), &f32s(&dx_want), TOL, &format!("{what} dx"));
            // accumulated onto what the gradients held
            let acc = |g0: &[f32], g: &[f64]| -> Vec<f32> {
                g0.iter()
                    .zip(g)
                    .map(|(a, b)| (*a as f64 + b) as f32)
                    .collect()
            };
            assert_close(
                &read(&dwt),
                &acc(&dw0, &dw_want),
                TOL,
                &format!("{what} dW"),
            );
            assert_close(
                &read(&dbt),
                &acc(&db0, &db_want),
                TOL,
                &format!("{what} db"),
            );
        }
    });
}

#[test]
fn dx_through_half_precision_weights() {
    on_each_adapter(|| {
        let (m, n, k) = (9, 33, 65);
        let mut r = rng(7);
        let w: Vec<f32> = rand_vec(&mut r, n * k, 0.5)
            .iter()
            .map(|v| half::f16::from_f32(*v).to_f32())
            .collect();
        let dy = rand_vec(&mut r, m * n, 1.0);
        let c = ctx();
        let w16: Vec<half::f16> = w.iter().map(|v| half::f16::from_f32(*v)).collect();
        let wt = c.upload_f16(&[n, k], &w16).unwrap();
        assert_eq!(wt.dtype(), DType::F16);
        let xt = c.upload_f32(&[m, k], &vec![0.0; m * k]).unwrap();
        let dyt = c.upload_f32(&[m, n], &dy).unwrap();
        let mut rec = c.recorder("f16 dx");
        let dx = ops::linear_backward(&mut rec, &xt, &wt, &dyt, LinearGrads::default(), true)
            .unwrap()
            .unwrap();
        rec.submit();
        let want: Vec<f32> = (0..m * k)
            .map(|e| {
                (0..n)
                    .map(|j| dy[e / k * n + j] as f64 * w[j * k + e % k] as f64)
                    .sum::<f64>() as f32
            })
            .collect();
        assert_close(&read(&dx), &want, TOL, "f16 dx");
    });
}

#[test]
fn activation_backward_every_activation() {
    on_each_adapter(|| {
        let acts = [
            Activation::Identity,
            Activation::Relu,
            Activation::Gelu,
            Activation::GeluTanh,
            Activation::Silu,
        ];
        for (i, act) in acts.into_iter().enumerate() {
            let mut r = rng(30 + i as u64);
            let n = 1027;
            let z = rand_vec(&mut r, n, 4.0);
            let dy = rand_vec(&mut r, n, 1.0);
            let want = cpu::activation_backward(&z, &dy, act);
            // the derivative against differences of the activation (away from relu's kink)
            for (&zi, &gi) in z.iter().zip(&want).step_by(37) {
                let h = 1e-6;
                let fd = (cpu::activate(zi as f64 + h, act) - cpu::activate(zi as f64 - h, act))
                    / (2.0 * h);
                let g = gi as f64 / dy[z.iter().position(|v| *v == zi).unwrap()] as f64;
                assert!(
                    (fd - g).abs() < 1e-4 * fd.abs().max(1.0),
                    "{act:?} at {zi}: {g} vs {fd}"
                );
            }
            let c = ctx();
            let (zt, dyt) = (
                c.upload_f32(&[n], &z).unwrap(),
                c.upload_f32(&[n], &dy).unwrap(),
            );
            let mut rec = c.recorder("act backward");
            let dz = ops::activation_backward(&mut rec, &zt, &dyt, act).unwrap();
            rec.submit();
            // tanh GELU and erf GELU use f32 approximations of tanh/erf on the GPU
            assert_close(&read(&dz), &want, 2e-4, &format!("{act:?}"));
        }
    });
}

fn norm64(x: &[f64], d: usize, kind: NormKind, w: &[f64], b: &[f64], eps: f64) -> Vec<f64> {
    x.chunks_exact(d)
        .flat_map(|r| {
            let centred = matches!(kind, NormKind::LayerNorm | NormKind::LayerNormPlain);
            let mean = if centred {
                r.iter().sum::<f64>() / d as f64
            } else {
                0.0
            };
            let var = r.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / d as f64;
            let inv = 1.0 / (var + eps).sqrt();
            (0..d)
                .map(|j| {
                    let xh = (r[j] - mean) * inv;
                    match kind {
                        NormKind::LayerNorm => xh * w[j] + b[j],
                        NormKind::T5Rms => xh * w[j],
                        NormKind::GemmaRms => xh * (1.0 + w[j]),
                        NormKind::LayerNormPlain => xh,
                    }
                })
                .collect::<Vec<_>>()
        })
        .collect()
}

#[test]
fn norm_backward_every_kind() {
    on_each_adapter(|| {
        with_each_norm_backward(|| {
            let kinds = [
                NormKind::LayerNorm,
                NormKind::T5Rms,
                NormKind::GemmaRms,
                NormKind::LayerNormPlain,
            ];
            for (i, kind) in kinds.into_iter().enumerate() {
                // 70 rows: more than one workgroup of the one-invocation-per-row kernel (ROWS_WG = 64)
                for &(rows, d) in &[(1usize, 7usize), (5, 65), (3, 257), (70, 9)] {
                    let mut r = rng(50 + i as u64 + d as u64);
                    let x = rand_vec(&mut r, rows * d, 2.0);
                    let w = rand_vec(&mut r, d, 1.0);
                    let b = rand_vec(&mut r, d, 0.5);
                    let dy = rand_vec(&mut r, rows * d, 1.0);
                    let eps = 1e-5;
                    let (dx, dw, db) = cpu::norm_backward(&x, d, kind, Some(&w), eps, &dy);
                    if rows * d < 400 {
                        let (x64, w64, b64) = (f64s(&x), f64s(&w), f64s(&b));
                        let f = |v: &[f64]| dot(&norm64(v, d, kind, &w64, &b64, eps as f64), &dy);
                        assert_matches_numeric(
                            &f64s(&dx),
                            &numeric_grad(&x64, f),
                            &format!("{kind:?} dx"),
                        );
                        if kind != NormKind::LayerNormPlain {
                            let f =
                                |v: &[f64]| dot(&norm64(&x64, d, kind, v, &b64, eps as f64), &dy);
                            assert_matches_numeric(
                                &dw,
                                &numeric_grad(&w64, f),
                                &format!("{kind:?} dw"),
                            );
                        }
                        if kind == NormKind::LayerNorm {
                            let f =
                                |v: &[f64]| dot(&norm64(&x64, d, kind, &w64, v, eps as f64), &dy);
                            assert_matches_numeric(&db, &numeric_grad(&b64, f), "db");
                        }
                    }
                    let c = ctx();
                    let xt = c.upload_f32(&[rows, d], &x).unwrap();
                    let wt = c.upload_f32(&[d], &w).unwrap();
                    let dyt = c.upload_f32(&[rows, d], &dy).unwrap();
                    let (dwt, dbt) = (
                        c.upload_f32(&[d], &vec![0.0; d]).unwrap(),
                        c.upload_f32(&[d], &vec![0.0; d]).unwrap(),
                    );
                    let mut rec = c.recorder("norm backward");
                    let grads = NormGrads {
                        dw: Some(&dwt),
                        db: Some(&dbt),
                    };
                    let dxt = ops::norm_backward(&mut rec, &xt, kind, Some(&wt), eps, &dyt, grads)
                        .unwrap();
                    rec.submit();
                    let what = format!("{kind:?} {rows}x{d}");
                    assert_close(&read(&dxt), &dx, TOL, &format!("{what} dx"));
                    assert_close(&read(&dwt), &f32s(&dw), TOL, &format!("{what} dw"));
                    assert_close(&read(&dbt), &f32s(&db), TOL, &format!("{what} db"));
                }
            }
        })
    });
}

#[test]
fn adaln_backward_reaches_strided_shift_and_scale_rows() {
    on_each_adapter(|| {
        with_each_norm_backward(|| {
            // 3 groups of 5 rows, modulation rows of 200 columns with shift at 17, scale at 80
            let (groups, group, d, cols, shift_col, scale_col) = (3, 5, 61, 200, 17, 80);
            let rows = groups * group;
            let mut r = rng(77);
            let x = rand_vec(&mut r, rows * d, 2.0);
            let modv = rand_vec(&mut r, groups * cols, 0.7);
            let dy = rand_vec(&mut r, rows * d, 1.0);
            let eps = 1e-6;
            let (dx, dshift, dscale) =
                cpu::modulated_layer_norm_backward(&x, d, &modv, cols, group, scale_col, eps, &dy);
            // finite differences through the forward twin's f64 formula
            let fwd = |xv: &[f64], mv: &[f64]| -> f64 {
                let n = norm64(xv, d, NormKind::LayerNormPlain, &[], &[], eps as f64);
                n.iter()
                    .enumerate()
                    .map(|(i, v)| {
                        let (rr, j) = (i / d, i % d);
                        let g = rr / group;
                        let y =
                            v * (1.0 + mv[g * cols + scale_col + j]) + mv[g * cols + shift_col + j];
                        y * dy[i] as f64
                    })
                    .sum()
            };
            let (x64, m64) = (f64s(&x), f64s(&modv));
            assert_matches_numeric(
                &f64s(&dx),
                &numeric_grad(&x64, |v| fwd(v, &m64)),
                "adaLN dx",
            );
            let dm = numeric_grad(&m64, |v| fwd(&x64, v));
            let pick = |col: usize| -> Vec<f64> {
                (0..groups * d)
                    .map(|e| dm[(e / d) * cols + col + e % d])
                    .collect()
            };
            assert_matches_numeric(&dshift, &pick(shift_col), "adaLN d shift");
            assert_matches_numeric(&dscale, &pick(scale_col), "adaLN d scale");
            let c = ctx();
            let xt = c.upload_f32(&[rows, d], &x).unwrap();
            let mt = c.upload_f32(&[groups, cols], &modv).unwrap();
            let dyt = c.upload_f32(&[rows, d], &dy).unwrap();
            let dmt = c
                .upload_f32(&[groups, cols], &vec![0.0; groups * cols])
                .unwrap();
            let mut rec = c.recorder("adaln backward");
            let dxt = ops::modulated_layer_norm_backward(
                &mut rec,
                &xt,
                ModRows::contiguous(&mt),
                group,
                shift_col,
                scale_col,
                eps,
                &dyt,
                ModRows::contiguous(&dmt),
            )
            .unwrap();
            rec.submit();
            assert_close(&read(&dxt), &dx, TOL, "adaLN dx");
            let got = read(&dmt);
            let cols_of = |col: usize| -> Vec<f32> {
                (0..groups * d)
                    .map(|e| got[(e / d) * cols + col + e % d])
                    .collect()
            };
            assert_close(&cols_of(shift_col), &f32s(&dshift), TOL, "adaLN d shift");
            assert_close(&cols_of(scale_col), &f32s(&dscale), TOL, "adaLN d scale");
            // nothing else of the modulation gradient is touched
            assert!(got.iter().enumerate().all(|(i, v)| {
                let c = i % cols;
                (shift_col..shift_col + d).contains(&c)
                    || (scale_col..scale_col + d).contains(&c)
                    || *v == 0.0
            }));
        })
    });
}

#[test]
fn gate_rows_and_row_group_sums() {
    on_each_adapter(|| {
        let (groups, group, n, stride, off) = (4, 3, 37, 50, 9);
        let rows = groups * group;
        let mut r = rng(9);
        let x = rand_vec(&mut r, rows * n, 1.0);
        let g = rand_vec(&mut r, groups * stride, 1.0);
        let c = ctx();
        let (xt, gt) = (
            c.upload_f32(&[rows, n], &x).unwrap(),
            c.upload_f32(&[groups, stride], &g).unwrap(),
        );
        let sums = c
            .upload_f32(&[groups, 2 * n], &vec![1.0; groups * 2 * n])
            .unwrap();
        let mut rec = c.recorder("gates");
        let gate = Gate {
            tensor: &gt,
            offset: off,
            row_stride: stride,
            group,
        };
        let y = ops::gate_rows(&mut rec, &xt, gate).unwrap();
        let out = View {
            tensor: &sums,
            offset: n,
            row_stride: 2 * n,
            batch_stride: 0,
        };
        ops::row_group_sums_into(&mut rec, View::shared(&xt, n), rows, n, groups, out, true)
            .unwrap();
        rec.submit();
        assert_close(
            &read(&y),
            &cpu::gate_rows(&x, n, &g, off, stride, group),
            TOL,
            "gate rows",
        );
        let got = read(&sums);
        for gi in 0..groups {
            for j in 0..n {
                let want: f64 = (0..group)
                    .map(|k| x[(gi * group + k) * n + j] as f64)
                    .sum::<f64>()
                    + 1.0;
                assert!(
                    (got[gi * 2 * n + n + j] as f64 - want).abs() < 1e-4,
                    "sum {gi} {j}"
                );
                assert_eq!(got[gi * 2 * n + j], 1.0, "untouched columns");
            }
        }
    });
}

fn attention64(
    q: &[f64],
    k: &[f64],
    v: &[f64],
    (batch, lq, lk, heads, hd): (usize, usize, usize, usize, usize),
    scale: f64,
    bias: Option<&[f32]>,
    mask: Option<&[u32]>,
    causal: bool,
    shared_kv: bool,
) -> Vec<f64> {
    let w = heads * hd;
    let mut out = vec![0.0; batch * lq * w];
    for b in 0..batch {
        let kb = if shared_kv { 0 } else { b };
        for h in 0..heads {
            for i in 0..lq {
                let s: Vec<f64> = (0..lk)
                    .map(|j| {
                        if mask.is_some_and(|m| m[b * lk + j] == 0)
                            || causal && (j as i64) > i as i64 + lk as i64 - lq as i64
                        {
                            return f64::NEG_INFINITY;
                        }
                        let dotp: f64 = (0..hd)
                            .map(|d| {
                                q[(b * lq + i) * w + h * hd + d] * k[(kb * lk + j) * w + h * hd + d]
                            })
                            .sum();
                        scale * dotp + bias.map_or(0.0, |bb| bb[(h * lq + i) * lk + j] as f64)
                    })
                    .collect();
                let mx = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let e: Vec<f64> = s
                    .iter()
                    .map(|&x| if x.is_finite() { (x - mx).exp() } else { 0.0 })
                    .collect();
                let z: f64 = e.iter().sum();
                for d in 0..hd {
                    out[(b * lq + i) * w + h * hd + d] = (0..lk)
                        .map(|j| e[j] / z * v[(kb * lk + j) * w + h * hd + d])
                        .sum();
                }
            }
        }
    }
    out
}

struct AttnCase {
    batch: usize,
    lq: usize,
    lk: usize,
    heads: usize,
    hd: usize,
    bias: bool,
    mask: bool,
    causal: bool,
}

#[test]
fn attention_backward_self_cross_bias_mask_causal() {
    on_each_adapter(|| {
        let cases = [
            AttnCase {
                batch: 2,
                lq: 5,
                lk: 5,
                heads: 3,
                hd: 4,
                bias: true,
                mask: true,
                causal: false,
            },
            AttnCase {
                batch: 1,
                lq: 7,
                lk: 7,
                heads: 2,
                hd: 5,
                bias: false,
                mask: false,
                causal: true,
            },
            AttnCase {
                batch: 3,
                lq: 4,
                lk: 9,
                heads: 2,
                hd: 3,
                bias: false,
                mask: true,
                causal: false,
            },
            AttnCase {
                batch: 2,
                lq: 16,
                lk: 65,
                heads: 4,
                hd: 24,
                bias: false,
                mask: false,
                causal: false,
            },
            // wider than the kernels' register block (ROW_HD = 64): two passes over the keys
            AttnCase {
                batch: 2,
                lq: 3,
                lk: 6,
                heads: 2,
                hd: 70,
                bias: true,
                mask: true,
                causal: true,
            },
        ];
        for (ci, cs) in cases.iter().enumerate() {
            let w = cs.heads * cs.hd;
            let mut r = rng(200 + ci as u64);
            let q = rand_vec(&mut r, cs.batch * cs.lq * w, 1.0);
            let k = rand_vec(&mut r, cs.batch * cs.lk * w, 1.0);
            let v = rand_vec(&mut r, cs.batch * cs.lk * w, 1.0);
            let bias = cs
                .bias
                .then(|| rand_vec(&mut r, cs.heads * cs.lq * cs.lk, 1.0));
            let mask: Option<Vec<u32>> = cs.mask.then(|| {
                (0..cs.batch * cs.lk)
                    .map(|i| u32::from(i % cs.lk == 0 || (i * 7) % 3 != 0))
                    .collect()
            });
            let dout = rand_vec(&mut r, cs.batch * cs.lq * w, 1.0);
            let scale = 1.0 / (cs.hd as f32).sqrt();
            let (dq, dk, dv) = cpu::attention_backward(
                &q,
                &k,
                &v,
                cs.batch,
                cs.lq,
                cs.lk,
                cs.heads,
                cs.hd,
                scale,
                bias.as_deref(),
                mask.as_deref(),
                cs.causal,
                &dout,
            );
            let dims = (cs.batch, cs.lq, cs.lk, cs.heads, cs.hd);
            if w * cs.lk < 400 {
                let (q64, k64, v64) = (f64s(&q), f64s(&k), f64s(&v));
                let f = |qq: &[f64], kk: &[f64], vv: &[f64]| {
                    dot(
                        &attention64(
                            qq,
                            kk,
                            vv,
                            dims,
                            scale as f64,
                            bias.as_deref(),
                            mask.as_deref(),
                            cs.causal,
                            false,
                        ),
                        &dout,
                    )
                };
                assert_matches_numeric(&dq, &numeric_grad(&q64, |x| f(x, &k64, &v64)), "dq");
                assert_matches_numeric(&dk, &numeric_grad(&k64, |x| f(&q64, x, &v64)), "dk");
                assert_matches_numeric(&dv, &numeric_grad(&v64, |x| f(&q64, &k64, x)), "dv");
            }
            let c = ctx();
            let up = |d: &[f32], l: usize| c.upload_f32(&[cs.batch, l, w], d).unwrap();
            let (qt, kt, vt, dot_) = (
                up(&q, cs.lq),
                up(&k, cs.lk),
                up(&v, cs.lk),
                up(&dout, cs.lq),
            );
            let bt = bias
                .as_ref()
                .map(|b| c.upload_f32(&[1, cs.heads, cs.lq, cs.lk], b).unwrap());
            let mt = mask
                .as_ref()
                .map(|m| c.upload_u32(&[cs.batch, cs.lk], m).unwrap());
            let spec = Attention {
                batch: cs.batch,
                lq: cs.lq,
                lk: cs.lk,
                heads: cs.heads,
                kv_heads: cs.heads,
                head_dim: cs.hd,
                q: View::contiguous(&qt),
                k: View::contiguous(&kt),
                v: View::contiguous(&vt),
                scale,
                bias: bt.as_ref(),
                key_mask: mt.as_ref(),
                causal: cs.causal,
            };
            let out = poisoned(&[cs.batch, cs.lq, w]);
            let stats = poisoned(&[cs.batch, cs.heads, cs.lq, 2]);
            let (dqt, dkt, dvt) = (
                poisoned(&[cs.batch, cs.lq, w]),
                poisoned(&[cs.batch, cs.lk, w]),
                poisoned(&[cs.batch, cs.lk, w]),
            );
            let mut rec = c.recorder("attention backward");
            ops::attention_with_stats_into(&mut rec, &spec, View::contiguous(&out), &stats)
                .unwrap();
            let grads = AttentionGrads {
                dq: Some(&dqt),
                dk: Some(&dkt),
                dv: Some(&dvt),
            };
            ops::attention_backward(
                &mut rec,
                &spec,
                View::contiguous(&out),
                &stats,
                &dot_,
                grads,
            )
            .unwrap();
            rec.submit();
            let what = format!("attention case {ci}");
            assert_close(&read(&dqt), &f32s(&dq), TOL, &format!("{what} dq"));
            assert_close(&read(&dkt), &f32s(&dk), TOL, &format!("{what} dk"));
            assert_close(&read(&dvt), &f32s(&dv), TOL, &format!("{what} dv"));
        }
    });
}

#[test]
fn attention_backward_into_fused_qkv_and_shared_memory() {
    on_each_adapter(|| {
        // self-attention reading Q, K, V as columns of one (B, L, 3w) tensor: the gradients land
        // in the same columns of one dQKV tensor
        let (b, l, heads, hd) = (2, 6, 2, 4);
        let w = heads * hd;
        let mut r = rng(300);
        let qkv = rand_vec(&mut r, b * l * 3 * w, 1.0);
        let dout = rand_vec(&mut r, b * l * w, 1.0);
        let split = |part: usize| -> Vec<f32> {
            (0..b * l * w)
                .map(|e| qkv[(e / w) * 3 * w + part * w + e % w])
                .collect()
        };
        let (q, k, v) = (split(0), split(1), split(2));
        let (dq, dk, dv) = cpu::attention_backward(
            &q, &k, &v, b, l, l, heads, hd, 0.5, None, None, false, &dout,
        );
        let c = ctx();
        let qkvt = c.upload_f32(&[b, l, 3 * w], &qkv).unwrap();
        let dqkv = poisoned(&[b, l, 3 * w]);
        let q_view = View {
            tensor: &qkvt,
            offset: 0,
            row_stride: 3 * w,
            batch_stride: l * 3 * w,
        };
        let spec = Attention {
            batch: b,
            lq: l,
            lk: l,
            heads,
            kv_heads: heads,
            head_dim: hd,
            q: q_view,
            k: View {
                offset: w,
                ..q_view
            },
            v: View {
                offset: 2 * w,
                ..q_view
            },
            scale: 0.5,
            bias: None,
            key_mask: None,
            causal: false,
        };
        let out = poisoned(&[b, l, w]);
        let stats = poisoned(&[b, heads, l, 2]);
        let doutt = c.upload_f32(&[b, l, w], &dout).unwrap();
        let mut rec = c.recorder("fused");
        ops::attention_with_stats_into(&mut rec, &spec, View::contiguous(&out), &stats).unwrap();
        let g = Some(&dqkv);
        ops::attention_backward(
            &mut rec,
            &spec,
            View::contiguous(&out),
            &stats,
            &doutt,
            AttentionGrads {
                dq: g,
                dk: g,
                dv: g,
            },
        )
        .unwrap();
        rec.submit();
        let got = read(&dqkv);
        let part = |p: usize| -> Vec<f32> {
            (0..b * l * w)
                .map(|e| got[(e / w) * 3 * w + p * w + e % w])
                .collect()
        };
        assert_close(&part(0), &f32s(&dq), TOL, "fused dq");
        assert_close(&part(1), &f32s(&dk), TOL, "fused dk");
        assert_close(&part(2), &f32s(&dv), TOL, "fused dv");

        // cross-attention to keys/values shared by the batch (batch stride 0): their gradients
        // sum over the batch
        let (b, lq, lk) = (3, 4, 7);
        let q = rand_vec(&mut r, b * lq * w, 1.0);
        let kv1 = rand_vec(&mut r, lk * w, 1.0);
        let vv1 = rand_vec(&mut r, lk * w, 1.0);
        let dout = rand_vec(&mut r, b * lq * w, 1.0);
        let rep = |x: &[f32]| -> Vec<f32> { (0..b).flat_map(|_| x.iter().copied()).collect() };
        let (dq, dk, dv) = cpu::attention_backward(
            &q,
            &rep(&kv1),
            &rep(&vv1),
            b,
            lq,
            lk,
            heads,
            hd,
            0.5,
            None,
            None,
            false,
            &dout,
        );
        let fold = |g: &[f64]| -> Vec<f32> {
            (0..lk * w)
                .map(|e| (0..b).map(|bb| g[bb * lk * w + e]).sum::<f64>() as f32)
                .collect()
        };
        let (qt, kt, vt) = (
            c.upload_f32(&[b, lq, w], &q).unwrap(),
            c.upload_f32(&[1, lk, w], &kv1).unwrap(),
            c.upload_f32(&[1, lk, w], &vv1).unwrap(),
        );
        let shared = |t| View {
            batch_stride: 0,
            ..View::contiguous(t)
        };
        let spec = Attention {
            batch: b,
            lq,
            lk,
            heads,
            kv_heads: heads,
            head_dim: hd,
            q: View::contiguous(&qt),
            k: shared(&kt),
            v: shared(&vt),
            scale: 0.5,
            bias: None,
            key_mask: None,
            causal: false,
        };
        let out = poisoned(&[b, lq, w]);
        let stats = poisoned(&[b, heads, lq, 2]);
        let (dqt, dkt, dvt) = (
            poisoned(&[b, lq, w]),
            poisoned(&[1, lk, w]),
            poisoned(&[1, lk, w]),
        );
        let doutt = c.upload_f32(&[b, lq, w], &dout).unwrap();
        let mut rec = c.recorder("shared");
        ops::attention_with_stats_into(&mut rec, &spec, View::contiguous(&out), &stats).unwrap();
        ops::attention_backward(
            &mut rec,
            &spec,
            View::contiguous(&out),
            &stats,
            &doutt,
            AttentionGrads {
                dq: Some(&dqt),
                dk: Some(&dkt),
                dv: Some(&dvt),
            },
        )
        .unwrap();
        rec.submit();
        assert_close(&read(&dqt), &f32s(&dq), TOL, "shared dq");
        assert_close(&read(&dkt), &fold(&dk), TOL, "shared dk");
        assert_close(&read(&dvt), &fold(&dv), TOL, "shared dv");
    });
}

#[test]
fn softmax_backward_matches() {
    on_each_adapter(|| {
        with_each_reduction(|| {
            let (rows, d) = (9, 131);
            let mut r = rng(12);
            let x = rand_vec(&mut r, rows * d, 3.0);
            let dy = rand_vec(&mut r, rows * d, 1.0);
            let y = cpu::softmax(&x, d, 0.7);
            let want = cpu::softmax_backward(&y, &dy, d, 0.7);
            let softmax64 = |v: &[f64]| -> Vec<f64> {
                v.chunks_exact(d)
                    .flat_map(|row| {
                        let mx = row.iter().cloned().fold(f64::MIN, f64::max);
                        let e: Vec<f64> = row.iter().map(|a| (0.7 * (a - mx)).exp()).collect();
                        let z: f64 = e.iter().sum();
                        e.into_iter().map(move |a| a / z)
                    })
                    .collect()
            };
            let fd = numeric_grad(&f64s(&x[..d]), |v| dot(&softmax64(v), &dy[..d]));
            assert_matches_numeric(&f64s(&want[..d]), &fd, "softmax row 0");
            let c = ctx();
            let (yt, dyt) = (
                c.upload_f32(&[rows, d], &y).unwrap(),
                c.upload_f32(&[rows, d], &dy).unwrap(),
            );
            let mut rec = c.recorder("softmax backward");
            let dx = ops::softmax_backward(&mut rec, &yt, &dyt, 0.7).unwrap();
            rec.submit();
            assert_close(&read(&dx), &want, TOL, "softmax backward");
        })
    });
}

#[test]
fn weighted_mse_loss_and_gradient() {
    on_each_adapter(|| {
        with_each_reduction(|| {
            let n = 3 * 16 * 7 + 5;
            let mut r = rng(13);
            let v = rand_vec(&mut r, n, 2.0);
            let u = rand_vec(&mut r, n, 2.0);
            let w: Vec<f32> = (0..n)
                .map(|i| if i % 11 == 3 { 0.0 } else { 1.0 })
                .collect();
            let denom: f64 = w.iter().map(|x| *x as f64).sum();
            let (loss, dv) = cpu::mse_weighted(&v, &u, &w, denom);
            let f = |x: &[f64]| -> f64 {
                x.iter()
                    .zip(&u)
                    .zip(&w)
                    .map(|((a, b), c)| *c as f64 * (a - *b as f64).powi(2))
                    .sum::<f64>()
                    / denom
            };
            assert_matches_numeric(&f64s(&dv), &numeric_grad(&f64s(&v), f), "mse");
            let c = ctx();
            let up = |x: &[f32]| c.upload_f32(&[n], x).unwrap();
            let mut rec = c.recorder("mse");
            let (lt, dvt) = ops::mse_weighted(&mut rec, &up(&v), &up(&u), &up(&w), denom).unwrap();
            rec.submit();
            assert_close(&read(&lt), &[loss as f32], 1e-5, "loss");
            assert_close(&read(&dvt), &dv, 1e-5, "dv");
        })
    });
}

#[test]
fn clipped_adamw_steps_match_torch_semantics() {
    on_each_adapter(|| {
        with_each_reduction(|| {
            let opt = ops::optim::AdamW {
                beta1: 0.9,
                beta2: 0.95,
                eps: 1e-8,
                weight_decay: 0.01,
            };
            // 17,000: three sum-of-squares chunks (CHUNK = 8,192), the others one each
            let sizes = [5usize, 2049, 1, 17_000];
            let mut r = rng(14);
            let params: Vec<Vec<f32>> = sizes.iter().map(|&n| rand_vec(&mut r, n, 1.0)).collect();
            let c = ctx();
            let pt: Vec<_> = params
                .iter()
                .map(|p| c.upload_f32(&[p.len()], p).unwrap())
                .collect();
            let zeros = |n: usize| c.upload_f32(&[n], &vec![0.0; n]).unwrap();
            let (mt, vt): (Vec<_>, Vec<_>) = sizes.iter().map(|&n| (zeros(n), zeros(n))).unzip();
            let mut p64: Vec<Vec<f64>> = params.iter().map(|p| f64s(p)).collect();
            let mut m64: Vec<Vec<f64>> = sizes.iter().map(|&n| vec![0.0; n]).collect();
            let mut v64 = m64.clone();
            for step in 1..=4u64 {
                let grads: Vec<Vec<f32>> =
                    sizes.iter().map(|&n| rand_vec(&mut r, n, 3.0)).collect();
                let gt: Vec<_> = grads
                    .iter()
                    .map(|g| c.upload_f32(&[g.len()], g).unwrap())
                    .collect();
                let lr = 1e-2 / step as f32;
                let mut rec = c.recorder("adamw");
                let refs: Vec<&engine::Tensor> = gt.iter().collect();
                let coef = ops::optim::clip_factor(&mut rec, &refs, 10.0).unwrap();
                for i in 0..sizes.len() {
                    ops::optim::adamw_step(
                        &mut rec, &pt[i], &gt[i], &mt[i], &vt[i], &coef, &opt, lr, step,
                    )
                    .unwrap();
                }
                rec.submit();
                let gs: Vec<&[f32]> = grads.iter().map(|g| g.as_slice()).collect();
                let (norm, factor) = cpu::clip_factor(&gs, 10.0);
                assert!(factor < 1.0, "the clip is exercised (norm {norm})");
                let got = read(&coef);
                assert!(
                    (got[0] as f64 - norm).abs() < 1e-4 * norm
                        && (got[1] as f64 - factor).abs() < 1e-5
                );
                for i in 0..sizes.len() {
                    cpu::adamw_step(
                        &mut p64[i],
                        &grads[i],
                        &mut m64[i],
                        &mut v64[i],
                        factor,
                        &opt,
                        lr as f64,
                        step,
                    );
                    assert_close(
                        &read(&pt[i]),
                        &f32s(&p64[i]),
                        1e-5,
                        &format!("param {i} after step {step}"),
                    );
                }
            }
        })
    });
}

#[test]
fn embedding_backward_sums_rows_per_token_id() {
    on_each_adapter(|| {
        // repeated ids, an unused vocabulary row, odd width; the table gradient accumulates
        let (vocab, d) = (11, 67);
        let ids: Vec<u32> = vec![3, 7, 3, 0, 10, 3, 7, 9, 2, 2, 5, 3, 8];
        let mut r = rng(21);
        let table = rand_vec(&mut r, vocab * d, 1.0);
        let dy = rand_vec(&mut r, ids.len() * d, 1.0);
        let before = rand_vec(&mut r, vocab * d, 1.0);
        let g = cpu::embedding_backward(&ids, &dy, vocab, d);
        // the twin against finite differences of L = Σ dy ⊙ gather(ids, table)
        let gather64 = |t: &[f64]| -> Vec<f64> {
            ids.iter()
                .flat_map(|&id| t[id as usize * d..(id as usize + 1) * d].to_vec())
                .collect()
        };
        let fd = numeric_grad(&f64s(&table), |t| dot(&gather64(t), &dy));
        assert_matches_numeric(&g, &fd, "embedding table");
        let want: Vec<f32> = before
            .iter()
            .zip(&g)
            .map(|(b, g)| (*b as f64 + g) as f32)
            .collect();
        let c = ctx();
        let dyt = c.upload_f32(&[ids.len(), d], &dy).unwrap();
        let dtable = c.upload_f32(&[vocab, d], &before).unwrap();
        let mut rec = c.recorder("embedding backward");
        ops::embedding_backward(&mut rec, &ids, &dyt, &dtable).unwrap();
        rec.submit();
        assert_close(&read(&dtable), &want, TOL, "embedding backward");
        // an id out of range is named
        let two = c.upload_f32(&[2, d], &dy[..2 * d]).unwrap();
        let mut rec = c.recorder("embedding backward");
        let err = ops::embedding_backward(&mut rec, &[1, 11], &two, &dtable)
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("token id 11 at position 1"), "{err}");
    });
}

/// Grouped-query attention's backward (SmolLM2: 15 query heads over 5 key/value heads): dk and
/// dv sum over the query heads that read each key/value head. The twin against central
/// differences of the f64 forward (keys and values expanded to every head), the kernels
/// against the twin, with the key mask and the causal offset.
#[test]
fn grouped_query_attention_backward_matches_finite_differences() {
    on_each_adapter(|| {
        // (batch, lq, lk, heads, kv_heads, hd, mask, causal)
        let cases = [
            (2, 4, 6, 4, 2, 3, true, false),
            (1, 5, 9, 6, 2, 4, false, true),
            (2, 7, 11, 15, 5, 8, true, true),
        ];
        for (ci, &(batch, lq, lk, heads, kv, hd, masked, causal)) in cases.iter().enumerate() {
            let (w, kw, group) = (heads * hd, kv * hd, heads / kv);
            let mut r = rng(900 + ci as u64);
            let q = rand_vec(&mut r, batch * lq * w, 1.0);
            let k = rand_vec(&mut r, batch * lk * kw, 1.0);
            let v = rand_vec(&mut r, batch * lk * kw, 1.0);
            let dout = rand_vec(&mut r, batch * lq * w, 1.0);
            let mask: Option<Vec<u32>> = masked.then(|| {
                (0..batch * lk)
                    .map(|i| u32::from(i % lk == 0 || (i * 5) % 4 != 0))
                    .collect()
            });
            let scale = 1.0 / (hd as f32).sqrt();
            let (dq, dk, dv) = cpu::attention_backward_grouped(
                &q,
                &k,
                &v,
                batch,
                lq,
                lk,
                heads,
                kv,
                hd,
                scale,
                None,
                mask.as_deref(),
                causal,
                &dout,
            );
            // every query head's copy of its key/value head
            let expand = |x: &[f64]| -> Vec<f64> {
                let mut y = vec![0f64; batch * lk * w];
                for row in 0..batch * lk {
                    for h in 0..heads {
                        for d in 0..hd {
                            y[row * w + h * hd + d] = x[row * kw + (h / group) * hd + d];
                        }
                    }
                }
                y
            };
            let dims = (batch, lq, lk, heads, hd);
            let f = |qq: &[f64], kk: &[f64], vv: &[f64]| {
                dot(
                    &attention64(
                        qq,
                        &expand(kk),
                        &expand(vv),
                        dims,
                        scale as f64,
                        None,
                        mask.as_deref(),
                        causal,
                        false,
                    ),
                    &dout,
                )
            };
            let (q64, k64, v64) = (f64s(&q), f64s(&k), f64s(&v));
            assert_matches_numeric(&dq, &numeric_grad(&q64, |x| f(x, &k64, &v64)), "gqa dq");
            assert_matches_numeric(&dk, &numeric_grad(&k64, |x| f(&q64, x, &v64)), "gqa dk");
            assert_matches_numeric(&dv, &numeric_grad(&v64, |x| f(&q64, &k64, x)), "gqa dv");

            let c = ctx();
            let qt = c.upload_f32(&[batch, lq, w], &q).unwrap();
            let kt = c.upload_f32(&[batch, lk, kw], &k).unwrap();
            let vt = c.upload_f32(&[batch, lk, kw], &v).unwrap();
            let dot_ = c.upload_f32(&[batch, lq, w], &dout).unwrap();
            let mt = mask
                .as_ref()
                .map(|m| c.upload_u32(&[batch, lk], m).unwrap());
            let spec = Attention {
                batch,
                lq,
                lk,
                heads,
                kv_heads: kv,
                head_dim: hd,
                q: View::contiguous(&qt),
                k: View::contiguous(&kt),
                v: View::contiguous(&vt),
                scale,
                bias: None,
                key_mask: mt.as_ref(),
                causal,
            };
            let out = poisoned(&[batch, lq, w]);
            let stats = poisoned(&[batch, heads, lq, 2]);
            let (dqt, dkt, dvt) = (
                poisoned(&[batch, lq, w]),
                poisoned(&[batch, lk, kw]),
                poisoned(&[batch, lk, kw]),
            );
            let mut rec = c.recorder("gqa backward");
            ops::attention_with_stats_into(&mut rec, &spec, View::contiguous(&out), &stats)
                .unwrap();
            ops::attention_backward(
                &mut rec,
                &spec,
                View::contiguous(&out),
                &stats,
                &dot_,
                AttentionGrads {
                    dq: Some(&dqt),
                    dk: Some(&dkt),
                    dv: Some(&dvt),
                },
            )
            .unwrap();
            rec.submit();
            let what = format!("gqa case {ci}");
            assert_close(&read(&dqt), &f32s(&dq), TOL, &format!("{what} dq"));
            assert_close(&read(&dkt), &f32s(&dk), TOL, &format!("{what} dk"));
            assert_close(&read(&dvt), &f32s(&dv), TOL, &format!("{what} dv"));
        }
    });
}

/// RoPE's backward is the rotation's transpose: ⟨R x, y⟩ = ⟨x, Rᵀ y⟩ (f64 twin) and Rᵀ R x = x,
/// on the device against the twin, other columns untouched.
#[test]
fn rope_backward_is_the_transpose() {
    on_each_adapter(|| {
        for (n, &(rows, heads, hd, offset, rs)) in
            [(3, 2, 4, 1, 12), (17, 20, 64, 0, 1600), (5, 3, 6, 2, 23)]
                .iter()
                .enumerate()
        {
            let mut r = rng(950 + n as u64);
            let x = rand_vec(&mut r, rows * rs, 1.0);
            let y = rand_vec(&mut r, rows * rs, 1.0);
            let pos: Vec<i64> = (0..rows as i64).map(|p| 3 * p + 1).collect();
            let table = ops::rope_table(&pos, hd, 10_000.0);
            let rx = cpu::rope(&x, &table, heads, hd, offset, rs, false);
            let rty = cpu::rope(&y, &table, heads, hd, offset, rs, true);
            let a: f64 = rx.iter().zip(&y).map(|(p, q)| *p as f64 * *q as f64).sum();
            let b: f64 = x.iter().zip(&rty).map(|(p, q)| *p as f64 * *q as f64).sum();
            assert!((a - b).abs() < 1e-4 * a.abs().max(1.0), "{a} vs {b}");
            let c = ctx();
            let gt = c.upload_f32(&[rows, rs], &y).unwrap();
            let tt = c.upload_f32(&[rows, hd], &table).unwrap();
            let mut rec = c.recorder("rope backward");
            ops::rope_backward(&mut rec, &gt, &tt, heads, hd, offset, rs).unwrap();
            rec.submit();
            assert_close(&read(&gt), &rty, TOL, "rope backward");
            let xt = c.upload_f32(&[rows, rs], &x).unwrap();
            let mut rec = c.recorder("rope round trip");
            ops::rope(&mut rec, &xt, &tt, heads, hd, offset, rs).unwrap();
            ops::rope_backward(&mut rec, &xt, &tt, heads, hd, offset, rs).unwrap();
            rec.submit();
            assert_close(&read(&xt), &x, TOL, "rope then its transpose");
        }
    });
}
