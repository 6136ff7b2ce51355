//! DINOv2 parity with Hugging Face (transformers 4.53.3) on the fixtures: Dinov2Model (plain
//! bicubic position interpolation) and Dinov2WithRegistersModel (antialiased), 224×224 inputs
//! that need interpolation; every hidden state and the outputs within 1e-4 of max |ref|.

use testkit::fixtures;
use testkit::st::f32s;

use models::dinov2::{Dinov2, PosInterpolation};
use safetensors::SafeTensors;

fn rel(got: &[f32], want: &[f32]) -> f32 {
    assert_eq!(got.len(), want.len());
    let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
    got.iter()
        .zip(want)
        .map(|(a, b)| {
            assert!(!a.is_nan());
            (a - b).abs()
        })
        .fold(0f32, f32::max)
        / scale
}

fn check(name: &str, interp: PosInterpolation, tokens: usize) {
    let ctx = testkit::ctx();
    let dir = fixtures().join(name);
    let mut m = Dinov2::load(&ctx, &dir).unwrap();
    assert_eq!(m.config.interpolation, interp);
    let bytes = std::fs::read(dir.join("io.safetensors")).unwrap();
    let io = SafeTensors::deserialize(&bytes).unwrap();
    let e = rel(
        &m.position_table(16, 16),
        &f32s(&io, "interpolated_pos_embed"),
    );
    eprintln!("{name} interpolated position table: {e:.2e}");
    assert!(e <= 1e-5, "{name} pos table {e:e}");
    let px = ctx
        .upload_f32(&[2, 3, 224, 224], &f32s(&io, "pixel_values"))
        .unwrap();
    let mut rec = ctx.recorder("dinov2 parity");
    let (y, hidden) = m.forward(&mut rec, &px, true).unwrap();
    let reads: Vec<_> = hidden
        .iter()
        .chain(std::iter::once(&y))
        .map(|t| rec.read(t))
        .collect();
    let sub = rec.submit();
    let got: Vec<Vec<f32>> = reads.into_iter().map(|r| r.wait().unwrap()).collect();
    eprintln!("{name}: {} dispatches, one submit", sub.dispatches);
    assert_eq!(y.shape(), &[2, tokens, m.config.hidden]);
    for k in 0..=m.config.layers {
        let e = rel(&got[k], &f32s(&io, &format!("hidden_states_{k}")));
        eprintln!("{name} hidden_states_{k}: {e:.2e}");
        assert!(e <= 1e-4, "{name} hidden_states_{k}: {e:e}");
    }
    let e = rel(&got[m.config.layers + 1], &f32s(&io, "last_hidden_state"));
    eprintln!("{name} last_hidden_state: {e:.2e}");
    assert!(e <= 1e-4);
    // a batch above the binding limit runs as sub-batches with identical results
    m.binding_limit = Some((tokens * 4 * m.config.hidden * 4) as u64);
    let mut rec = ctx.recorder("dinov2 sub-batches");
    let (y1, hidden1) = m.forward(&mut rec, &px, true).unwrap();
    let reads: Vec<_> = hidden1
        .iter()
        .chain(std::iter::once(&y1))
        .map(|t| rec.read(t))
        .collect();
    let split = rec.submit();
    // one image per pass: every layer recorded twice, plus the slices and concatenations
    assert!(
        split.dispatches > 2 * (sub.dispatches - 2),
        "{} vs {}",
        split.dispatches,
        sub.dispatches
    );
    for (k, r) in reads.into_iter().enumerate() {
        assert_eq!(r.wait().unwrap(), got[k], "{name}: sub-batched output {k}");
    }
    m.binding_limit = None;
    // the GPU default: both LayerNorms of every layer inside the GEMMs that read them
    let fctx = testkit::gpu_defaults_ctx();
    let f = Dinov2::load(fctx, &dir).unwrap();
    let fpx = fctx
        .upload_f32(&[2, 3, 224, 224], &f32s(&io, "pixel_values"))
        .unwrap();
    let mut rec = fctx.recorder("dinov2 fused norms");
    let (fy, _) = f.forward(&mut rec, &fpx, false).unwrap();
    let r = rec.read(&fy);
    let fsub = rec.submit();
    let e = rel(&r.wait().unwrap(), &f32s(&io, "last_hidden_state"));
    eprintln!(
        "{name} fused norms: last_hidden_state {e:.2e}, {} dispatches (separate: {})",
        fsub.dispatches, sub.dispatches
    );
    assert!(e <= 1e-4, "{name} fused norms: {e:e}");
    if !ctx.norm_prologue() {
        assert_eq!(
            sub.dispatches - fsub.dispatches,
            2 * m.config.layers as u32,
            "{name}: two norms fused per layer"
        );
    }
    let (_, pooler) = m.encode(&px).unwrap();
    assert!(rel(&pooler, &f32s(&io, "pooler_output")) <= 1e-4);
}

#[test]
fn dinov2_matches_hugging_face() {
    testkit::on_each_adapter(|| {
        check("dinov2", PosInterpolation::Bicubic, 257);
    });
}

#[test]
fn dinov2_with_registers_matches_hugging_face() {
    testkit::on_each_adapter(|| {
        check("dinov2_reg", PosInterpolation::BicubicAntialias, 261);
    });
}

#[test]
fn bad_pixel_shapes_are_refused() {
    testkit::on_each_adapter(|| {
        let ctx = testkit::ctx();
        let m = Dinov2::load(&ctx, &fixtures().join("dinov2")).unwrap();
        let bad = ctx
            .upload_f32(&[1, 3, 220, 224], &vec![0.5; 3 * 220 * 224])
            .unwrap();
        let mut rec = ctx.recorder("bad");
        assert!(m
            .forward(&mut rec, &bad, false)
            .err()
            .unwrap()
            .to_string()
            .contains("not divisible by the patch size 14"));
        let bad = ctx
            .upload_f32(&[1, 4, 224, 224], &vec![0.5; 4 * 224 * 224])
            .unwrap();
        assert!(m
            .forward(&mut rec, &bad, false)
            .err()
            .unwrap()
            .to_string()
            .contains("(B, 3, H, W)"));
    });
}

/// The trained part of DINOv2 (the last blocks, the patch embedding) against central
/// differences of an f64 DINOv2 written here from Hugging Face's equations (patch conv, CLS and
/// positions, pre-LN blocks with LayerScale, GELU (erf) MLP, final LayerNorm), on a random
/// tiny encoder: the loss Σ r ⊙ last_hidden_state and the gradient of every trained tensor,
/// within 1e-3 of each tensor's max |reference|. Two set-ups: the last block and the patch
/// embedding (the gradient runs through the frozen first block), and both blocks from the
/// embeddings (cached features).
mod training {
    use std::collections::HashMap;

    use models::checkpoint::write_folder;
    use models::dinov2::{Dinov2, Dinov2Config, PosInterpolation};
    use models::dinov2_train::Dinov2Trainable;
    use testkit::{rand_vec, rng};

    type Params = HashMap<String, Vec<f64>>;

    fn config() -> Dinov2Config {
        Dinov2Config {
            hidden: 8,
            layers: 2,
            heads: 2,
            mlp_hidden: 16,
            patch: 4,
            channels: 3,
            grid: 2,
            registers: 0,
            eps: 1e-6,
            swiglu: false,
            interpolation: PosInterpolation::Bicubic,
        }
    }

    fn ln(x: &[f64], w: &[f64], b: &[f64]) -> Vec<f64> {
        let n = x.len() as f64;
        let mean = x.iter().sum::<f64>() / n;
        let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n;
        let r = 1.0 / (var + 1e-6).sqrt();
        x.iter()
            .enumerate()
            .map(|(i, v)| (v - mean) * r * w[i] + b[i])
            .collect()
    }

    fn linear(x: &[f64], w: &[f64], b: &[f64], n: usize) -> Vec<f64> {
        let k = x.len();
        (0..n)
            .map(|o| b[o] + (0..k).map(|j| w[o * k + j] * x[j]).sum::<f64>())
            .collect()
    }

    fn erf(x: f64) -> f64 {
        // Abramowitz–Stegun 7.1.26 is too coarse for differences; integrate the series
        let mut sum = x;
        let mut term = x;
        for n in 1..60 {
            term *= -x * x / n as f64;
            sum += term / (2 * n + 1) as f64;
        }
        sum * 2.0 / std::f64::consts::PI.sqrt()
    }

    /// last_hidden_state of every image (B, T, D), from the pixels (B, 3, 8, 8).
    fn forward(p: &Params, px: &[f64], b: usize) -> Vec<f64> {
        let c = config();
        let (d, hd, heads) = (c.hidden, c.hidden / c.heads, c.heads);
        let g = |k: &str| &p[k];
        let mut out = Vec::new();
        for i in 0..b {
            let img = &px[i * 3 * 64..(i + 1) * 3 * 64];
            let mut x: Vec<Vec<f64>> = Vec::new();
            let cls = g("embeddings.cls_token");
            let pos = g("embeddings.position_embeddings");
            x.push((0..d).map(|j| cls[j] + pos[j]).collect());
            for gy in 0..2 {
                for gx in 0..2 {
                    let mut col = Vec::new();
                    for ch in 0..3 {
                        for py in 0..4 {
                            for pxx in 0..4 {
                                col.push(img[ch * 64 + (gy * 4 + py) * 8 + gx * 4 + pxx]);
                            }
                        }
                    }
                    let e = linear(
                        &col,
                        g("embeddings.patch_embeddings.projection.weight"),
                        g("embeddings.patch_embeddings.projection.bias"),
                        d,
                    );
                    let t = 1 + gy * 2 + gx;
                    x.push((0..d).map(|j| e[j] + pos[t * d + j]).collect());
                }
            }
            let t = x.len();
            for l in 0..c.layers {
                let k = |s: &str| format!("encoder.layer.{l}.{s}");
                let n1: Vec<Vec<f64>> = x
                    .iter()
                    .map(|r| ln(r, g(&k("norm1.weight")), g(&k("norm1.bias"))))
                    .collect();
                let proj = |w: &str| -> Vec<Vec<f64>> {
                    let a = format!("attention.attention.{w}");
                    n1.iter()
                        .map(|r| {
                            linear(
                                r,
                                g(&k(&format!("{a}.weight"))),
                                g(&k(&format!("{a}.bias"))),
                                d,
                            )
                        })
                        .collect()
                };
                let (q, kk, v) = (proj("query"), proj("key"), proj("value"));
                let mut att = vec![vec![0f64; d]; t];
                for h in 0..heads {
                    for a in 0..t {
                        let s: Vec<f64> = (0..t)
                            .map(|bb| {
                                (0..hd)
                                    .map(|j| q[a][h * hd + j] * kk[bb][h * hd + j])
                                    .sum::<f64>()
                                    / (hd as f64).sqrt()
                            })
                            .collect();
                        let m = s.iter().cloned().fold(f64::MIN, f64::max);
                        let e: Vec<f64> = s.iter().map(|v| (v - m).exp()).collect();
                        let z: f64 = e.iter().sum();
                        for j in 0..hd {
                            att[a][h * hd + j] =
                                (0..t).map(|bb| e[bb] / z * v[bb][h * hd + j]).sum();
                        }
                    }
                }
                for a in 0..t {
                    let o = linear(
                        &att[a],
                        g(&k("attention.output.dense.weight")),
                        g(&k("attention.output.dense.bias")),
                        d,
                    );
                    for j in 0..d {
                        x[a][j] += g(&k("layer_scale1.lambda1"))[j] * o[j];
                    }
                    let n2 = ln(&x[a], g(&k("norm2.weight")), g(&k("norm2.bias")));
                    let h1: Vec<f64> = linear(
                        &n2,
                        g(&k("mlp.fc1.weight")),
                        g(&k("mlp.fc1.bias")),
                        c.mlp_hidden,
                    )
                    .into_iter()
                    .map(|z| 0.5 * z * (1.0 + erf(z / 2f64.sqrt())))
                    .collect();
                    let u = linear(&h1, g(&k("mlp.fc2.weight")), g(&k("mlp.fc2.bias")), d);
                    for j in 0..d {
                        x[a][j] += g(&k("layer_scale2.lambda1"))[j] * u[j];
                    }
                }
            }
            for r in &x {
                out.extend(ln(r, g("layernorm.weight"), g("layernorm.bias")));
            }
        }
        out
    }

    #[test]
    fn trained_blocks_and_patch_embedding_match_finite_differences() {
        testkit::on_each_adapter(|| {
            let ctx = testkit::ctx();
            let c = config();
            let dir =
                std::env::temp_dir().join(format!("paravla-dinov2-train-{}", std::process::id()));
            let tensors = models::random::dinov2_tensors(&c, 5);
            write_folder(
                &dir,
                &models::random::dinov2_hf_config(&c),
                &tensors,
                engine::DType::F32,
            )
            .unwrap();
            let enc = Dinov2::load(&ctx, &dir).unwrap();
            let mut params: Params = tensors
                .iter()
                .map(|t| (t.name.clone(), t.data.iter().map(|&v| v as f64).collect()))
                .collect();
            let b = 2;
            let mut g = rng(11);
            let px = rand_vec(&mut g, b * 3 * 64, 1.0);
            let pxd: Vec<f64> = px.iter().map(|&v| v as f64).collect();
            let t = 5;
            let r = rand_vec(&mut g, b * t * c.hidden, 1.0);
            let loss = |p: &Params| -> f64 {
                forward(p, &pxd, b)
                    .iter()
                    .zip(&r)
                    .map(|(y, r)| y * *r as f64)
                    .sum()
            };
            for (blocks, patch) in [(1, true), (2, false)] {
                let tr = Dinov2Trainable::new(&enc, blocks, patch).unwrap();
                let grad = tr.zeros_like().unwrap();
                let mut rec = ctx.recorder("dinov2 train");
                let pixels = ctx.upload_f32(&[b, 3, 8, 8], &px).unwrap();
                let input = if patch {
                    pixels
                } else {
                    let (_, hidden) = enc.forward(&mut rec, &pixels, true).unwrap();
                    hidden[0].clone()
                };
                let (y, tape) = tr.forward_train(&mut rec, &enc, &input).unwrap();
                let dy = ctx.upload_f32(y.shape(), &r).unwrap();
                let ry = rec.read(&y);
                tr.backward(&mut rec, &enc, tape, &dy, &grad).unwrap();
                rec.submit();
                let y = ry.wait().unwrap();
                let want = forward(&params, &pxd, b);
                let scale = want.iter().fold(0f64, |m, v| m.max(v.abs()));
                let err = y
                    .iter()
                    .zip(&want)
                    .fold(0f64, |m, (a, w)| m.max((*a as f64 - w).abs()));
                assert!(err < 1e-4 * scale, "forward {err:e}");
                let mut checked = 0;
                for gp in grad.params() {
                    let got = ctx.read_f32(gp.tensor).unwrap();
                    // the fused tensors' rows, name by name
                    let mut off = 0;
                    for name in &gp.names {
                        let n = params[name].len();
                        let mut numeric = vec![0f64; n];
                        for i in 0..n {
                            let v = params[name][i];
                            let h = 1e-5 * v.abs().max(1.0);
                            params.get_mut(name).unwrap()[i] = v + h;
                            let lp = loss(&params);
                            params.get_mut(name).unwrap()[i] = v - h;
                            let lm = loss(&params);
                            params.get_mut(name).unwrap()[i] = v;
                            numeric[i] = (lp - lm) / (2.0 * h);
                        }
                        let scale = numeric.iter().fold(0f64, |m, v| m.max(v.abs()));
                        let err = got[off..off + n]
                            .iter()
                            .zip(&numeric)
                            .fold(0f64, |m, (a, w)| m.max((*a as f64 - w).abs()));
                        // the key bias shifts every score of a query alike: its gradient is 0
                        let zero = name.ends_with("key.bias") && scale < 1e-8 && err < 1e-5;
                        assert!(
                            zero || (scale > 0.0 && err <= 1e-3 * scale),
                            "blocks {blocks} patch {patch}: {name}: {err:.3e} of max {scale:.3e}"
                        );
                        off += n;
                        checked += 1;
                    }
                }
                let expect = 18 * blocks + if patch { 2 } else { 0 };
                assert_eq!(checked, expect, "tensors checked");
            }
        });
    }
}
