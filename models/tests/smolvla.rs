//! SmolVLA parity against lerobot 0.4.4's own PyTorch code on two tiny random policies saved in
//! the smolvla_base layout (models/tests/fixtures/smolvla, written by
//! tests/reference/smolvla_fixture.py): given the same frames, state, tokens and initial
//! noise, the connector's vision tokens, the prefix embeddings, every VLM layer's cached K/V
//! (valid positions), the velocity of every Euler step and the action chunk agree within 1e-4
//! of max |ref| (f32), in one submit.

use std::path::PathBuf;

use models::smolvla::{SmolVla, SmolVlaBatch};
use safetensors::SafeTensors;
use testkit::ctx;
use testkit::st::{f32s, i64s, shape, u8s};

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/smolvla")
        .join(name)
}

/// max |got − want| / max |want| over the rows (of `d` values) that `keep` selects.
fn rel_err(got: &[f32], want: &[f32], d: usize, keep: impl Fn(usize) -> bool) -> f32 {
    assert_eq!(got.len(), want.len(), "lengths");
    let (mut scale, mut err) = (0f32, 0f32);
    for r in (0..want.len() / d).filter(|&r| keep(r)) {
        for k in 0..d {
            let (g, w) = (got[r * d + k], want[r * d + k]);
            assert!(g.is_finite(), "non-finite at row {r}");
            scale = scale.max(w.abs());
            err = err.max((g - w).abs());
        }
    }
    assert!(scale > 0.0, "an all-zero reference");
    err / scale
}

/// A fixture's policy and the bytes of its io.safetensors.
fn load(name: &str) -> (SmolVla, Vec<u8>) {
    let dir = fixture(name);
    let p = SmolVla::load(ctx(), &dir.join("policy")).unwrap();
    (p, std::fs::read(dir.join("io.safetensors")).unwrap())
}

/// A fixture's policy inputs (io.safetensors), owned.
struct Inputs {
    b: usize,
    size: (usize, usize),
    lt: usize,
    tokens: Vec<u32>,
    mask: Vec<u32>,
    text: Option<(Vec<f32>, Vec<u32>, usize)>,
    image: Vec<f32>,
    image2: Vec<f32>,
    state: Vec<f32>,
}

impl Inputs {
    fn read(io: &SafeTensors) -> Inputs {
        let img = shape(io, "image");
        let text = io.tensor("text_features").is_ok().then(|| {
            (
                f32s(io, "text_features"),
                u8s(io, "text_mask").iter().map(|&x| x as u32).collect(),
                shape(io, "text_mask")[1],
            )
        });
        Inputs {
            b: img[0],
            size: (img[2], img[3]),
            lt: shape(io, "lang_tokens")[1],
            tokens: i64s(io, "lang_tokens").iter().map(|&x| x as u32).collect(),
            mask: u8s(io, "lang_mask").iter().map(|&x| x as u32).collect(),
            text,
            image: f32s(io, "image"),
            image2: f32s(io, "image2"),
            state: f32s(io, "state"),
        }
    }

    fn batch<'a>(&'a self, noise: &'a [f32]) -> SmolVlaBatch<'a> {
        SmolVlaBatch {
            batch: self.b,
            images: vec![&self.image, &self.image2],
            image_size: self.size,
            state: &self.state,
            tokens: &self.tokens,
            token_mask: &self.mask,
            tokens_len: self.lt,
            noise,
            text: self
                .text
                .as_ref()
                .map(|(f, m, l)| models::smolvla::TextFeatures {
                    features: f,
                    mask: m,
                    len: *l,
                }),
            grounding_off: false,
            lang_slots: None,
        }
    }
}

fn parity(name: &str) {
    let (p, bytes) = load(name);
    let c = p.config.clone();
    let io = SafeTensors::deserialize(&bytes).unwrap();
    let inputs = Inputs::read(&io);
    let noise = f32s(&io, "noise");
    let batch = inputs.batch(&noise);
    let out = p.sample_actions(&batch, true).unwrap();
    assert_eq!(out.submits, 1);
    let tol = 1e-4;
    let d = c.text.hidden;
    let mut report = vec![];
    let mut check = |what: String, e: f32| {
        report.push(format!("{what} {e:.2e}"));
        assert!(e < tol, "{name}: {what}: {e:.3e} of max |ref|");
    };
    for (cam, got) in ["image", "image2"].iter().zip(&out.vision) {
        let want = f32s(&io, &format!("vision_{cam}"));
        check(format!("vision {cam}"), rel_err(got, &want, d, |_| true));
    }
    let lp = shape(&io, "prefix_embs")[1];
    assert_eq!(out.prefix_len, lp);
    let pad = u8s(&io, "prefix_pad");
    let valid = |r: usize| pad[r] == 1;
    check(
        "prefix".into(),
        rel_err(&out.prefix, &f32s(&io, "prefix_embs"), d, valid),
    );
    let kvd = c.text.kv_heads * c.text.head_dim;
    for l in 0..c.vlm_layers {
        let (k, v) = (
            f32s(&io, &format!("key_{l}")),
            f32s(&io, &format!("value_{l}")),
        );
        check(format!("key {l}"), rel_err(&out.keys[l], &k, kvd, valid));
        check(
            format!("value {l}"),
            rel_err(&out.values[l], &v, kvd, valid),
        );
    }
    for (s, got) in out.velocities.iter().enumerate() {
        let want = f32s(&io, &format!("velocity_{s}"));
        check(
            format!("velocity {s}"),
            rel_err(got, &want, c.max_action_dim, |_| true),
        );
    }
    assert_eq!(out.velocities.len(), c.num_steps);
    check(
        "actions".into(),
        rel_err(&out.actions, &f32s(&io, "actions"), c.action_dim, |_| true),
    );
    // lerobot's training loss on the fixture's training batch
    let train_noise = f32s(&io, "train_noise");
    let loss = p
        .flow_loss(
            &SmolVlaBatch {
                noise: &train_noise,
                ..batch
            },
            &f32s(&io, "train_actions"),
            &f32s(&io, "train_time"),
        )
        .unwrap();
    let want = f32s(&io, "loss")[0] as f64;
    let rel = (loss - want).abs() / want;
    assert!(rel < 1e-5, "{name}: loss {loss} vs lerobot's {want}");
    println!(
        "{name} ({} dispatches): {}, loss {rel:.1e}",
        out.dispatches,
        report.join(", ")
    );
}

/// lerobot's training step (`SmolVLAPolicy.forward(batch, noise, time)` then `backward()`,
/// train_expert_only): the loss within 1e-5 relative and the gradient of every trainable
/// tensor within 1e-3 of its max |ref|, the gradients of the state projection and the
/// grounding having come back through the frozen SmolLM2 layers.
fn gradients(name: &str) {
    let (p, bytes) = load(name);
    let io = SafeTensors::deserialize(&bytes).unwrap();
    let inputs = Inputs::read(&io);
    let noise = f32s(&io, "train_noise");
    let (loss, grads) = p
        .loss_and_gradients(
            &inputs.batch(&noise),
            &f32s(&io, "train_actions"),
            &f32s(&io, "train_time"),
        )
        .unwrap();
    let want = f32s(&io, "loss")[0] as f64;
    let rel = (loss - want).abs() / want;
    assert!(rel < 1e-5, "{name}: loss {loss} vs lerobot's {want}");
    let mut expected: Vec<String> = io
        .names()
        .iter()
        .filter_map(|n| n.strip_prefix("grad.").map(str::to_string))
        .collect();
    expected.sort();
    let mut got: Vec<String> = grads.iter().map(|g| g.name.clone()).collect();
    got.sort();
    assert_eq!(got, expected, "{name}: the trainable tensors");
    let mut worst = (0f32, String::new());
    for g in &grads {
        let r = format!("grad.{}", g.name);
        assert_eq!(g.shape, shape(&io, &r), "{name}: {}", g.name);
        let want = f32s(&io, &r);
        let e = rel_err(&g.data, &want, 1, |_| true);
        assert!(e < 1e-3, "{name}: {}: {e:.3e} of max |ref|", g.name);
        if e > worst.0 {
            worst = (e, g.name.clone());
        }
    }
    println!(
        "{name}: loss {rel:.1e}, {} gradients, worst {:.2e} ({})",
        grads.len(),
        worst.0,
        worst.1
    );
}

/// lerobot 0.6.1's loss convention (docs/models/smolvla.md): the steps past the episode's end
/// and the padded action dims leave the mean; checked against the velocity read at the same
/// x_t and t and the masked mean formed here.
#[test]
fn the_lerobot_061_loss_leaves_out_padded_steps_and_dims() {
    use models::smolvla::train::LossConvention;
    testkit::on_each_adapter(|| {
        let (p, bytes) = load("tiny_a");
        let c = p.config.clone();
        let io = SafeTensors::deserialize(&bytes).unwrap();
        let inputs = Inputs::read(&io);
        let (b, ch, ad, pd) = (inputs.b, c.chunk, c.action_dim, c.max_action_dim);
        let (actions, noise) = (f32s(&io, "train_actions"), f32s(&io, "train_noise"));
        let t = 0.37f32;
        // sample 0's last two steps are past its episode's end
        let pad: Vec<bool> = (0..b * ch)
            .map(|i| i / ch == 0 && i % ch >= ch - 2)
            .collect();
        let (mut xt, mut u) = (vec![0f32; b * ch * pd], vec![0f32; b * ch * pd]);
        for r in 0..b * ch {
            for d in 0..pd {
                let a = if d < ad { actions[r * ad + d] } else { 0.0 };
                let e = noise[r * pd + d];
                xt[r * pd + d] = t * e + (1.0 - t) * a;
                u[r * pd + d] = e - a;
            }
        }
        let (v, _) = p.probe_velocity(&inputs.batch(&xt), t).unwrap();
        let (mut sum, mut count) = (0f64, 0usize);
        for r in (0..b * ch).filter(|&r| !pad[r]) {
            for d in 0..ad {
                let e = (u[r * pd + d] - v[r * pd + d]) as f64;
                sum += e * e;
                count += 1;
            }
        }
        let want = sum / count as f64;
        let (w, denom) = p.loss_weights(&pad, LossConvention::Lerobot061);
        assert_eq!(denom, count as f64);
        let grads = p.zero_grads().unwrap();
        let mut rec = p.context().recorder("loss 0.6.1");
        let loss = p
            .record_loss_and_grads(
                &mut rec,
                &inputs.batch(&noise),
                &actions,
                &vec![t; b],
                &w,
                denom,
                &grads,
            )
            .unwrap();
        let r = rec.read(&loss);
        rec.submit();
        let got = r.wait().unwrap()[0] as f64;
        assert!((got - want).abs() / want < 1e-5, "{got} vs {want}");
        // the masked entries move no parameter: the action_out bias gradient is 2/denom times
        // the masked sum of (v − u) per real dim and 0 for the padded dims
        let named = p.named_gradients(&grads).unwrap();
        let db = &named
            .iter()
            .find(|g| g.name.ends_with("action_out_proj.bias"))
            .unwrap()
            .data;
        for d in 0..pd {
            let mut want = 0f64;
            if d < ad {
                for r in (0..b * ch).filter(|&r| !pad[r]) {
                    want += 2.0 * (v[r * pd + d] - u[r * pd + d]) as f64 / denom;
                }
            }
            assert!(
                (db[d] as f64 - want).abs() < 1e-5,
                "dim {d}: {} vs {want}",
                db[d]
            );
        }
    });
}

#[test]
fn gradients_match_lerobot() {
    testkit::on_each_adapter(|| {
        for name in [
            "tiny_a",
            "tiny_b",
            "tiny_a_gsr",
            "tiny_b_gsr",
            "tiny_a_t5",
            "tiny_b_t5",
        ] {
            gradients(name);
        }
    });
}

#[test]
fn tiny_a_matches_lerobot() {
    testkit::on_each_adapter(|| parity("tiny_a"));
}

#[test]
fn tiny_b_matches_lerobot() {
    testkit::on_each_adapter(|| parity("tiny_b"));
}

/// GSR (the neutral prompt in the VLM, the instruction through T5 and the grounding) and
/// Native+T5 (the instruction in both) against the reference module around lerobot's SmolVLA
/// (tests/reference/smolvla_gsr.py), on both tiny configurations.
#[test]
fn gsr_and_native_t5_match_the_reference() {
    testkit::on_each_adapter(|| {
        for name in ["tiny_a_gsr", "tiny_b_gsr", "tiny_a_t5", "tiny_b_t5"] {
            parity(name);
        }
    });
}

#[test]
fn position_buckets_are_transformers_own() {
    let raw = std::fs::read_to_string(fixture("position_buckets.json")).unwrap();
    let want: std::collections::BTreeMap<String, Vec<usize>> = serde_json::from_str(&raw).unwrap();
    assert_eq!(want.len(), 64);
    for (n, ids) in want {
        let n: usize = n.parse().unwrap();
        assert_eq!(models::smolvla::vision::position_buckets(n), ids, "n = {n}");
    }
}

#[test]
fn expert_sizes_and_config_errors_follow_lerobot() {
    use models::smolvla::config::expert_intermediate;
    // SmolVLA base: expert 0.75 × 960 = 720 wide, get_intermediate_size(720) = 2048
    assert_eq!(expert_intermediate(720), 2048);
    assert_eq!(expert_intermediate(36), 256);
    let c = models::smolvla::load_config(&fixture("tiny_b").join("policy")).unwrap();
    assert_eq!((c.vlm_layers, c.expert_layers, c.expert_hidden), (4, 2, 32));
    assert_eq!(
        (0..4).map(|i| c.expert_index(i)).collect::<Vec<_>>(),
        [Some(0), None, Some(1), None]
    );
    assert_eq!(
        (0..4).map(|i| c.self_attends(i)).collect::<Vec<_>>(),
        [true, false, true, false]
    );
    assert_eq!(
        c.cameras,
        ["observation.images.image", "observation.images.image2"]
    );
    // a config that is not SmolVLA's, and a backbone that cannot be found, are named
    let dir = std::env::temp_dir().join(format!("paravla-smolvla-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let raw = std::fs::read_to_string(fixture("tiny_a").join("policy/config.json")).unwrap();
    std::fs::write(
        dir.join("config.json"),
        raw.replace("\"smolvla\"", "\"pi0\""),
    )
    .unwrap();
    let e = models::smolvla::load_config(&dir).unwrap_err().to_string();
    assert!(
        e.contains("config.json") && e.contains("not \"smolvla\""),
        "{e}"
    );
    std::fs::write(dir.join("config.json"), &raw).unwrap();
    let e = models::smolvla::load_config(&dir).unwrap_err().to_string();
    assert!(e.contains("`vlm_model_name` \"../vlm\""), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn instructions_tokenise_as_lerobots_processor() {
    for name in ["tiny_a", "tiny_b"] {
        let dir = fixture(name);
        let tok = models::smolvla::tokens::SmolVlaTokenizer::find(
            &[&dir.join("policy"), &dir.join("vlm")],
            48,
        )
        .unwrap();
        let meta: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("io.json")).unwrap()).unwrap();
        let tasks: Vec<&str> = meta["instructions"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap())
            .collect();
        let bytes = std::fs::read(dir.join("io.safetensors")).unwrap();
        let io = SafeTensors::deserialize(&bytes).unwrap();
        let got = tok.encode(&tasks).unwrap();
        let ids: Vec<u32> = i64s(&io, "lang_tokens").iter().map(|&x| x as u32).collect();
        let mask: Vec<u32> = u8s(&io, "lang_mask").iter().map(|&x| x as u32).collect();
        assert_eq!(
            (got.ids, got.mask, got.len),
            (ids, mask, shape(&io, "lang_tokens")[1]),
            "{name}"
        );
        // truncation keeps the first max_length tokens
        let short =
            models::smolvla::tokens::SmolVlaTokenizer::find(&[&dir.join("vlm")], 3).unwrap();
        let t = short.encode(&tasks).unwrap();
        assert_eq!(t.len, 3);
        assert!(t.mask.iter().all(|&m| m == 1));
    }
}

/// lerobot's whole pipeline (preprocessor with its saved statistics and tokenizer step, the
/// policy, the postprocessor) against the policy as the evaluator drives it: uint8 frames, the
/// raw state and the instructions in, unnormalised actions out.
#[test]
fn the_policy_runs_lerobots_pipeline() {
    testkit::on_each_adapter(|| {
        for name in ["tiny_b", "tiny_b_gsr", "tiny_b_t5"] {
            pipeline(name);
        }
    });
}

fn pipeline(name: &str) {
    use policy::{Frames, Observation};
    {
        let dir = fixture(name);
        let mut p = models::smolvla::SmolVlaPolicy::load(ctx(), &dir.join("policy")).unwrap();
        let bytes = std::fs::read(dir.join("io.safetensors")).unwrap();
        let io = SafeTensors::deserialize(&bytes).unwrap();
        let meta: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("io.json")).unwrap()).unwrap();
        let f = shape(&io, "pipeline_frames_image");
        let (b, side) = (f[0], f[1]);
        let (agent, wrist) = (
            u8s(&io, "pipeline_frames_image"),
            u8s(&io, "pipeline_frames_image2"),
        );
        let state = f32s(&io, "pipeline_state");
        let obs: Vec<Observation> = (0..b)
            .map(|i| Observation {
                env: i,
                episode_seed: 0,
                step: 0,
                task_id: 0,
                instruction: meta["instructions"][i].as_str().unwrap().into(),
                state: std::array::from_fn(|j| state[i * 8 + j] as f64),
                frames: Some(Frames {
                    size: side,
                    agentview: agent[i * side * side * 3..][..side * side * 3].to_vec(),
                    wrist: wrist[i * side * side * 3..][..side * side * 3].to_vec(),
                }),
                privileged: None,
            })
            .collect();
        let got = p
            .chunks_with_noise(&obs, &f32s(&io, "pipeline_noise"))
            .unwrap();
        let want = f32s(&io, "pipeline_actions");
        let e = rel_err(&got, &want, 7, |_| true);
        assert!(e < 1e-4, "pipeline actions: {e:.3e} of max |ref|");
        assert_eq!(p.last_submits, 1);
        // as a Policy: n_action_steps actions per observation, finite, from seeded noise
        use policy::Policy;
        let acts = p.act(&obs).unwrap();
        assert_eq!(acts.len(), b);
        assert!(acts
            .iter()
            .all(|a| a.len() == 7 && a.iter().flatten().all(|v| v.is_finite())));
        assert_eq!(
            p.act(&obs).unwrap(),
            acts,
            "the same seed and step give the same actions"
        );
    }
}

/// `init smolvla --config tiny` in each variant gives a policy that loads unmodified, acts on
/// LIBERO observations (finite actions, n_action_steps per call, one submit once the
/// instruction's text features are cached) and is deterministic by seed and step.
#[test]
fn random_policies_of_every_variant_run() {
    use models::smolvla::config::GsrVariant;
    use models::smolvla::init::{init, SmolVlaInit, SmolVlaPreset};
    use policy::{Frames, Observation, Policy};
    testkit::on_each_adapter(|| {
        for variant in [None, Some(GsrVariant::NativeT5), Some(GsrVariant::Gsr)] {
            let dir = std::env::temp_dir().join(format!(
                "paravla-smolvla-init-{}-{variant:?}",
                std::process::id()
            ));
            init(
                &dir,
                &SmolVlaInit {
                    preset: SmolVlaPreset::Tiny,
                    variant,
                    text_encoder: None,
                    seed: 3,
                    dtype: engine::DType::BF16,
                    frame: 32,
                },
            )
            .unwrap();
            let mut p = models::smolvla::SmolVlaPolicy::load(ctx(), &dir).unwrap();
            assert_eq!(p.model.config.gsr.as_ref().map(|g| g.variant), variant);
            let obs: Vec<Observation> = (0..3)
                .map(|i| Observation {
                    env: i,
                    episode_seed: 11 + i as u64,
                    step: 0,
                    task_id: i,
                    instruction: [
                        "put the bowl on the plate",
                        "turn on the stove",
                        "open the top drawer",
                    ][i]
                        .into(),
                    state: [0.1 * i as f64; 8],
                    frames: Some(Frames {
                        size: 32,
                        agentview: (0..32 * 32 * 3).map(|k| (k * 7 + i) as u8).collect(),
                        wrist: (0..32 * 32 * 3).map(|k| (k * 3 + i) as u8).collect(),
                    }),
                    privileged: None,
                })
                .collect();
            let a = p.act(&obs).unwrap();
            assert_eq!(a.len(), 3);
            assert!(a
                .iter()
                .all(|c| c.len() == 10 && c.iter().flatten().all(|v| v.is_finite())));
            assert_ne!(a[0], a[1], "{variant:?}: different observations act alike");
            let again = p.act(&obs).unwrap();
            assert_eq!(a, again, "{variant:?}");
            assert_eq!(p.last_submits, 1);
            // the probes' reading: the trace and every expert capture point, reproducible
            let probe = p.probe(&obs).unwrap().unwrap();
            assert_eq!(probe.trace_dims, (10, 7));
            assert_eq!(probe.trace.len(), 3);
            let names: Vec<&str> = probe.points.iter().map(|q| q.name.as_str()).collect();
            assert_eq!(
                names,
                [
                    "expert.0",
                    "expert.1",
                    "expert.2",
                    "expert.3",
                    "expert.norm"
                ]
            );
            for q in &probe.points {
                assert_eq!(q.dims, (10, p.model.config.expert_hidden));
                assert!(q
                    .values
                    .iter()
                    .all(|v| v.len() == 10 * q.dims.1 && v.iter().all(|x| x.is_finite())));
            }
            assert_ne!(probe.trace[0], probe.trace[1]);
            let again = p.probe(&obs).unwrap().unwrap();
            assert_eq!(again.trace, probe.trace);
            assert_eq!(again.points[4].values, probe.points[4].values);
            // the routes: the policy's own reading is one condition of route conflict
            let own: Vec<String> = obs.iter().map(|o| o.instruction.clone()).collect();
            let wrong: Vec<String> = own.iter().rev().cloned().collect();
            match variant {
                None => {
                    assert!(p.language_routes().is_none());
                    let e = p.act_routed(&obs, &own, Some(&own)).unwrap_err().0;
                    assert!(e.contains("one language route"), "{e}");
                }
                Some(v) => {
                    let neutral = p.language_routes().unwrap();
                    let native = if v == GsrVariant::Gsr {
                        vec![neutral.clone(); 3]
                    } else {
                        own.clone()
                    };
                    assert_eq!(
                        p.act_routed(&obs, &native, Some(&own)).unwrap(),
                        a,
                        "{v:?} own routes"
                    );
                    let w = p.act_routed(&obs, &native, Some(&wrong)).unwrap();
                    assert_ne!(w[0], a[0], "{v:?}: the text route changes nothing");
                    assert_eq!(
                        w[1], a[1],
                        "{v:?}: the middle instruction is its own wrong one"
                    );
                    let off = p.act_routed(&obs, &native, None).unwrap();
                    assert_ne!(off[0], a[0], "{v:?}: the grounding off changes nothing");
                    let n = p.act_routed(&obs, &wrong, Some(&own)).unwrap();
                    assert_ne!(n[0], a[0], "{v:?}: the native route changes nothing");
                }
            }
            std::fs::remove_dir_all(&dir).ok();
        }
    });
}
