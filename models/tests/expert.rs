//! The flow-matching expert against its f64 CPU reference (docs/models/expert.md) on small odd
//! configurations, the exactness of its caches, and batch independence.

use engine::Tensor;
use models::checkpoint::{Checkpoint, NamedTensor};
use models::expert::{reference::HostExpert, Caching, Expert, ExpertConfig, TextInput};

use testkit::ctx;

fn small(adaptive: [bool; 4]) -> ExpertConfig {
    ExpertConfig {
        width: 32,
        heads: 4,
        blocks: 2,
        mlp_hidden: 72,
        chunk: 5,
        action_dim: 7,
        state_dim: 8,
        vis_dim: 24,
        txt_dim: 20,
        cameras: 2,
        adaptive,
        eps: 1e-6,
    }
}

fn randn(seed: u64, n: usize, std: f32) -> Vec<f32> {
    engine::rng::normal(seed, 77, 0, n)
        .into_iter()
        .map(|v| v * std)
        .collect()
}

struct Inputs {
    vis: Vec<f32>,
    texts: Vec<Vec<f32>>,
    state: Vec<f32>,
    noise: Vec<f32>,
}

fn inputs(c: &ExpertConfig, b: usize, tv: usize, text_lens: &[usize], seed: u64) -> Inputs {
    Inputs {
        vis: randn(seed, b * c.cameras * tv * c.vis_dim, 1.0),
        texts: text_lens
            .iter()
            .enumerate()
            .map(|(i, l)| randn(seed + 10 + i as u64, l * c.txt_dim, 1.0))
            .collect(),
        state: randn(seed + 1, b * c.state_dim, 1.0),
        noise: randn(seed + 2, b * c.chunk * c.action_dim, 1.0),
    }
}

/// GPU chunk (B, C, A) with the text K/V cached per environment.
fn gpu_sample(e: &Expert, x: &Inputs, tv: usize, steps: usize, caching: Caching) -> Vec<f32> {
    gpu_sample_on(ctx(), e, x, tv, steps, caching).0
}

/// [`gpu_sample`] on the context `e` was loaded on, with the recording's dispatch count.
fn gpu_sample_on(
    ctx: &engine::Context,
    e: &Expert,
    x: &Inputs,
    tv: usize,
    steps: usize,
    caching: Caching,
) -> (Vec<f32>, u32) {
    let c = &e.config;
    let b = x.texts.len();
    let vis = ctx
        .upload_f32(&[b, c.cameras * tv, c.vis_dim], &x.vis)
        .unwrap();
    let state = ctx.upload_f32(&[b, c.state_dim], &x.state).unwrap();
    let noise = ctx
        .upload_f32(&[b, c.chunk, c.action_dim], &x.noise)
        .unwrap();
    let mut rec = ctx.recorder("expert test");
    let out = if caching.text {
        let kvs: Vec<Vec<Tensor>> = x
            .texts
            .iter()
            .map(|t| {
                let tt = ctx
                    .upload_f32(&[t.len() / c.txt_dim, c.txt_dim], t)
                    .unwrap();
                e.text_kv(&mut rec, &tt).unwrap()
            })
            .collect();
        let refs: Vec<&[Tensor]> = kvs.iter().map(Vec::as_slice).collect();
        let kv = e.batch_text(&mut rec, &refs, false).unwrap();
        e.sample(
            &mut rec,
            &noise,
            &vis,
            TextInput::Cached(&kv),
            &state,
            steps,
            caching,
        )
        .unwrap()
    } else {
        let lmax = x.texts.iter().map(|t| t.len() / c.txt_dim).max().unwrap();
        let mut padded = vec![0f32; b * lmax * c.txt_dim];
        let mut mask = vec![0u32; b * lmax];
        for (i, t) in x.texts.iter().enumerate() {
            padded[i * lmax * c.txt_dim..][..t.len()].copy_from_slice(t);
            mask[i * lmax..][..t.len() / c.txt_dim].fill(1);
        }
        let t5 = ctx.upload_f32(&[b, lmax, c.txt_dim], &padded).unwrap();
        let m = ctx.upload_u32(&[b, lmax], &mask).unwrap();
        let text = TextInput::Features {
            t5: &t5,
            len: lmax,
            mask: Some(&m),
        };
        e.sample(&mut rec, &noise, &vis, text, &state, steps, caching)
            .unwrap()
    };
    let r = rec.read(&out);
    let n = rec.submit().dispatches;
    (r.wait().unwrap(), n)
}

/// The f64 reference's chunks of every environment of `x`, in batch order.
fn host_chunks(
    host: &HostExpert,
    c: &ExpertConfig,
    x: &Inputs,
    tv: usize,
    steps: usize,
) -> Vec<f64> {
    let per_vis = c.cameras * tv * c.vis_dim;
    let per_act = c.chunk * c.action_dim;
    (0..x.texts.len())
        .flat_map(|b| {
            host.sample(
                &x.vis[b * per_vis..(b + 1) * per_vis],
                &x.texts[b],
                &x.state[b * c.state_dim..(b + 1) * c.state_dim],
                &x.noise[b * per_act..(b + 1) * per_act],
                steps,
            )
        })
        .collect()
}

fn checkpoint(c: &ExpertConfig, seed: u64) -> Checkpoint {
    Checkpoint::from_tensors(
        "random expert",
        &models::random::expert_tensors(c, seed, 0.1, 0.3),
    )
    .unwrap()
}

#[test]
fn expert_matches_the_cpu_reference() {
    testkit::on_each_adapter(|| {
        for (i, adaptive) in [[true, false, false, true], [true; 4]].iter().enumerate() {
            let c = small(*adaptive);
            let ck = checkpoint(&c, 30 + i as u64);
            let e = Expert::load(ctx(), &ck, c.heads, c.eps).unwrap();
            assert_eq!(e.config, c);
            let host = HostExpert::new(&ck, c.heads, c.eps).unwrap();
            let (tv, steps) = (7, 4);
            let x = inputs(&c, 3, tv, &[3, 5, 1], 40 + i as u64);
            let got = gpu_sample(&e, &x, tv, steps, Caching::default());
            let want = host_chunks(&host, &c, &x, tv, steps);
            let scale = want.iter().fold(0f64, |m, v| m.max(v.abs()));
            let err = got
                .iter()
                .zip(&want)
                .fold(0f64, |m, (g, w)| m.max((*g as f64 - w).abs()));
            println!("adaptive {adaptive:?}: max |err| {err:.3e}, max |ref| {scale:.3}");
            assert!(scale > 0.1, "a degenerate reference ({scale})");
            assert!(
                err <= 1e-4 * scale,
                "GPU vs CPU reference: {err} > 1e-4 × {scale}"
            );
            // the noise must have moved: a chunk equal to the noise means the blocks did nothing
            let moved = got
                .iter()
                .zip(&x.noise)
                .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
            assert!(moved > 0.1);
        }
    });
}

#[test]
fn norms_fused_into_the_gemms_match_the_cpu_reference() {
    // the GPU defaults: adaLN and affine LayerNorm inside the GEMMs that read them
    // (ops::Prologue; chunk 8 lets the adaLN fuse, groups of 4 rows, chunk 5 falls back to its
    // own norm) and each attention sub-layer in one dispatch (ops::attention_sublayer)
    testkit::on_each_adapter(|| {
        for (i, (adaptive, chunk)) in [
            ([true, false, false, true], 8),
            ([true; 4], 8),
            ([true, false, false, true], 5),
        ]
        .iter()
        .enumerate()
        {
            let c = ExpertConfig {
                chunk: *chunk,
                ..small(*adaptive)
            };
            let ck = checkpoint(&c, 60 + i as u64);
            let host = HostExpert::new(&ck, c.heads, c.eps).unwrap();
            let (tv, steps) = (7, 3);
            let x = inputs(&c, 3, tv, &[3, 5, 1], 70 + i as u64);
            let sep = Expert::load(ctx(), &ck, c.heads, c.eps).unwrap();
            let fused = Expert::load(testkit::gpu_defaults_ctx(), &ck, c.heads, c.eps).unwrap();
            let (a, na) = gpu_sample_on(ctx(), &sep, &x, tv, steps, Caching::default());
            let (f, nf) = gpu_sample_on(
                testkit::gpu_defaults_ctx(),
                &fused,
                &x,
                tv,
                steps,
                Caching::default(),
            );
            let want = host_chunks(&host, &c, &x, tv, steps);
            let scale = want.iter().fold(0f64, |m, v| m.max(v.abs()));
            let err = f
                .iter()
                .zip(&want)
                .fold(0f64, |m, (g, w)| m.max((*g as f64 - w).abs()));
            println!("fused {adaptive:?} chunk {chunk}: max |err| {err:.3e} of {scale:.3}; dispatches {nf} vs {na}");
            assert!(
                err <= 1e-4 * scale,
                "fused vs CPU reference: {err} > 1e-4 × {scale}"
            );
            assert!(
                a != f || ctx().norm_prologue(),
                "the fused run took the separate path"
            );
            // per Euler step and block, against norm + GEMM + attention + GEMM for each attention
            // sub-layer: the self-attention's attention and output GEMM in one dispatch (one
            // saved) and its norm in the QKV GEMM where it fuses; each cross-attention in one
            // dispatch (three saved); the MLP's norm in fc1 where it fuses; plus the final norm
            let norm_fuses = |s: usize| usize::from(!adaptive[s] || *chunk % 4 == 0);
            let per_block = (1 + norm_fuses(0)) + 3 + 3 + norm_fuses(3);
            let saved = steps * (c.blocks * per_block + usize::from(*chunk % 4 == 0));
            assert_eq!(na - nf, saved as u32, "dispatches saved");
        }
    });
}

#[test]
fn f16_weight_storage_halves_the_matrices_and_holds_f16_bounds() {
    // the GPUs' default (Context::half_weights): every f32 GEMM matrix of the checkpoint
    // uploaded as f16, biases, norms and embeddings as stored; the chunks within f16's bound of
    // the f64 reference (1e-2 of max |ref|, as half_checkpoints.rs), and not the f32 run's
    testkit::on_each_adapter(|| {
        let c = small([true, false, false, true]);
        let ck = checkpoint(&c, 91);
        let host = HostExpert::new(&ck, c.heads, c.eps).unwrap();
        let (tv, steps) = (7, 3);
        let x = inputs(&c, 2, tv, &[3, 5], 92);
        let half = testkit::fresh_ctx();
        half.set_half_weights(true);
        // what a model computes there is another model's (text caches keyed by it)
        assert_ne!(ck.model_fingerprint(&half), ck.model_fingerprint(ctx()));
        let e32 = Expert::load(ctx(), &ck, c.heads, c.eps).unwrap();
        let e16 = Expert::load(&half, &ck, c.heads, c.eps).unwrap();
        let (b32, b16) = (e32.weight_bytes(), e16.weight_bytes());
        assert!(
            b16 * 10 < b32 * 6,
            "f16 matrices: {b16} bytes against {b32} in f32"
        );
        let (a, _) = gpu_sample_on(ctx(), &e32, &x, tv, steps, Caching::default());
        let (h, _) = gpu_sample_on(&half, &e16, &x, tv, steps, Caching::default());
        let want = host_chunks(&host, &c, &x, tv, steps);
        let scale = want.iter().fold(0f64, |m, v| m.max(v.abs()));
        let err = |g: &[f32]| {
            g.iter()
                .zip(&want)
                .fold(0f64, |m, (g, w)| m.max((*g as f64 - w).abs()))
        };
        println!(
            "f16 weights: max |err| {:.3e} (f32: {:.3e}) of {scale:.3}; {b16} / {b32} bytes",
            err(&h),
            err(&a)
        );
        assert!(
            err(&h) <= 1e-2 * scale,
            "f16 weights: {} > 1e-2 × {scale}",
            err(&h)
        );
        assert!(err(&a) <= 1e-4 * scale);
        assert!(err(&h) > err(&a), "the f16 context ran f32 weights");
    });
}

#[test]
fn one_velocity_evaluation_matches_the_cpu_reference() {
    // the probe trace: v(x = ε, t = 0.5), text given as features (projected in the call)
    testkit::on_each_adapter(|| {
        let c = small([true, false, false, true]);
        let ck = checkpoint(&c, 70);
        let e = Expert::load(ctx(), &ck, c.heads, c.eps).unwrap();
        let host = HostExpert::new(&ck, c.heads, c.eps).unwrap();
        let tv = 7;
        let x = inputs(&c, 1, tv, &[4], 71);
        let ctx = ctx();
        let vis = ctx
            .upload_f32(&[1, c.cameras * tv, c.vis_dim], &x.vis)
            .unwrap();
        let state = ctx.upload_f32(&[1, c.state_dim], &x.state).unwrap();
        let noise = ctx
            .upload_f32(&[1, c.chunk, c.action_dim], &x.noise)
            .unwrap();
        let t5 = ctx.upload_f32(&[1, 4, c.txt_dim], &x.texts[0]).unwrap();
        let mut rec = ctx.recorder("velocity test");
        let text = TextInput::Features {
            t5: &t5,
            len: 4,
            mask: None,
        };
        let v = e
            .velocity(&mut rec, &noise, &vis, text, &state, 0.5)
            .unwrap();
        let r = rec.read(&v);
        rec.submit();
        let got = r.wait().unwrap();
        // with the capture points copied out: the same bits, and one capture per point
        let mut rec = ctx.recorder("velocity test, captured");
        let mut caps = Vec::new();
        let text = TextInput::Features {
            t5: &t5,
            len: 4,
            mask: None,
        };
        let v2 = e
            .velocity_captured(&mut rec, &noise, &vis, text, &state, 0.5, Some(&mut caps))
            .unwrap();
        let r2 = rec.read(&v2);
        rec.submit();
        assert_eq!(r2.wait().unwrap(), got);
        let names: Vec<&str> = caps.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names.len(), c.blocks + 1, "{names:?}");
        assert_eq!((names[0], names[names.len() - 1]), ("block0", "final_norm"));
        for (n, t) in &caps {
            assert_eq!(
                t.shape().iter().product::<usize>(),
                c.chunk * c.width,
                "{n} {:?}",
                t.shape()
            );
        }
        let want = host.velocity_of(&x.vis, &x.texts[0], &x.state, &x.noise, 0.5);
        let scale = want.iter().fold(0f64, |m, v| m.max(v.abs()));
        let err = got
            .iter()
            .zip(&want)
            .fold(0f64, |m, (g, w)| m.max((*g as f64 - w).abs()));
        assert!(scale > 0.1, "a degenerate reference ({scale})");
        assert!(err <= 1e-4 * scale, "velocity: {err} > 1e-4 × {scale}");
    });
}

#[test]
fn caches_are_exact() {
    testkit::on_each_adapter(|| {
        let c = small([true; 4]);
        let ck = checkpoint(&c, 50);
        let e = Expert::load(ctx(), &ck, c.heads, c.eps).unwrap();
        let (tv, steps) = (7, 3);
        let x = inputs(&c, 2, tv, &[4, 2], 51);
        let cached = gpu_sample(&e, &x, tv, steps, Caching::default());
        let none = Caching {
            text: false,
            visual: false,
            time: false,
        };
        for caching in [
            none,
            Caching {
                text: false,
                ..Caching::default()
            },
            Caching {
                visual: false,
                ..Caching::default()
            },
            Caching {
                time: false,
                ..Caching::default()
            },
        ] {
            let got = gpu_sample(&e, &x, tv, steps, caching);
            let scale = cached.iter().fold(0f32, |m, v| m.max(v.abs()));
            let err = got
                .iter()
                .zip(&cached)
                .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
            assert!(err <= 1e-5 * scale, "{caching:?}: {err}");
        }
    });
}

#[test]
fn an_environment_gets_the_same_chunk_alone_or_in_a_batch() {
    testkit::on_each_adapter(|| {
        let c = small([true, false, false, true]);
        let ck = checkpoint(&c, 60);
        let e = Expert::load(ctx(), &ck, c.heads, c.eps).unwrap();
        let (tv, steps) = (7, 3);
        let lens = [3, 6, 2, 3, 1, 5, 4, 3];
        let batch = inputs(&c, 8, tv, &lens, 61);
        let all = gpu_sample(&e, &batch, tv, steps, Caching::default());
        let (pv, pa) = (c.cameras * tv * c.vis_dim, c.chunk * c.action_dim);
        for b in [0usize, 5, 7] {
            let one = Inputs {
                vis: batch.vis[b * pv..(b + 1) * pv].to_vec(),
                texts: vec![batch.texts[b].clone()],
                state: batch.state[b * c.state_dim..(b + 1) * c.state_dim].to_vec(),
                noise: batch.noise[b * pa..(b + 1) * pa].to_vec(),
            };
            let alone = gpu_sample(&e, &one, tv, steps, Caching::default());
            assert_eq!(alone, all[b * pa..(b + 1) * pa], "environment {b}");
        }
    });
}

#[test]
fn paper_configurations_have_the_spec_parameter_counts() {
    testkit::on_each_adapter(|| {
        // the spec (../shared/spec/models.md §6.2): Config A expert 32.31M, Config B 276.1M; per-step weights (§8) 19.1M / 135.5M
        let a = ExpertConfig::paper_a();
        let b = ExpertConfig::paper_b();
        println!(
            "A {} ({} per step), B {} ({} per step)",
            a.params(),
            a.per_step_params(),
            b.params(),
            b.per_step_params()
        );
        assert!(
            (a.params() as f64 / 1e6 - 32.31).abs() < 0.01,
            "{}",
            a.params()
        );
        assert!(
            (b.params() as f64 / 1e6 - 276.1).abs() < 0.1,
            "{}",
            b.params()
        );
        // §8 rounds the per-step weights generously (19.1M / 135.5M); ours are within 2%
        assert!((a.per_step_params() as f64 / 19.1e6 - 1.0).abs() < 0.02);
        assert!((b.per_step_params() as f64 / 135.5e6 - 1.0).abs() < 0.02);
        // FLOP per control step (§8): A once 3.2 G + 20 × 0.74 G, B 20.6 G + 20 × 4.81 G
        let (once, step) = a.flops(514, 64, 20);
        assert!((once / 1e9 - 3.2).abs() < 0.1 && (step / 1e9 - 0.74).abs() < 0.02);
        let (once, step) = b.flops(514, 64, 20);
        println!("B once {:.2} G, per step {:.3} G", once / 1e9, step / 1e9);
        // §8 splits B differently (its 20.6 G + 20 × 4.81 G counts the modulation GEMM per step);
        // the totals agree within 2% (116.9 G)
        assert!(((once + 20.0 * step) / 116.9e9 - 1.0).abs() < 0.02);
    });
}

#[test]
fn a_wrong_tensor_is_named() {
    testkit::on_each_adapter(|| {
        let c = small([true; 4]);
        let mut t = models::random::expert_tensors(&c, 1, 0.1, 0.1);
        let i = t
            .iter()
            .position(|x| x.name == "blocks.1.cv.v.weight")
            .unwrap();
        t[i] = NamedTensor {
            name: t[i].name.clone(),
            shape: vec![c.width, c.width + 1],
            data: vec![0.5; c.width * (c.width + 1)],
        };
        let ck = Checkpoint::from_tensors("bad", &t).unwrap();
        let err = Expert::load(ctx(), &ck, c.heads, c.eps)
            .err()
            .unwrap()
            .to_string();
        assert!(
            err.contains("blocks.1.cv.v.weight") && err.contains("[32, 33]"),
            "{err}"
        );
        t[i] = NamedTensor {
            name: t[i].name.clone(),
            shape: vec![c.width, c.width],
            data: vec![0.5; c.width * c.width],
        };
        t.retain(|x| x.name != "head.bias");
        let ck = Checkpoint::from_tensors("bad", &t).unwrap();
        let err = Expert::load(ctx(), &ck, c.heads, c.eps)
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("head.bias"), "{err}");
    });
}

#[test]
fn a_mis_shaped_state_projection_is_reported_against_the_statistics_shape() {
    let c = ExpertConfig {
        width: 64,
        heads: 4,
        blocks: 1,
        mlp_hidden: 128,
        vis_dim: 16,
        txt_dim: 16,
        ..ExpertConfig::paper_a()
    };
    let mut tensors = models::random::expert_tensors(&c, 1, 0.02, 0.0);
    tensors.extend(models::paravla::Normalization::identity(8, 7).tensors());
    let t = tensors
        .iter_mut()
        .find(|t| t.name == "state.fc1.weight")
        .unwrap();
    *t = NamedTensor {
        name: t.name.clone(),
        shape: vec![32, 16],
        data: vec![0.1; 512],
    };
    let ck = Checkpoint::from_tensors("bad", &tensors).unwrap();
    let e = match ExpertConfig::from_checkpoint(&ck, 4, 1e-6) {
        Err(e) => e.to_string(),
        Ok(_) => panic!("a mis-shaped checkpoint loaded"),
    };
    assert!(
        e.contains("`state.fc1.weight` has shape [32, 16], expected [64, 8]"),
        "{e}"
    );
}
