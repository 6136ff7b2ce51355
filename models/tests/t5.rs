//! T5 encoder parity with Hugging Face `T5EncoderModel` (transformers 4.53.3) on the tiny
//! fixtures in ../shared/fixtures/models (t5_relu: v1.0 ReLU FFN; t5_gated: v1.1/flan gated
//! GELU): every hidden state and `last_hidden_state` within 1e-4 of max |ref| on valid rows.

use testkit::fixtures;
use testkit::st::{f32s, i64s};

use models::t5::{relative_position_bucket, T5Encoder, TokenBatch};
use safetensors::SafeTensors;

use testkit::ctx;

/// max |got − want| over rows whose mask is 1, relative to max |want| there.
fn rel_err(got: &[f32], want: &[f32], mask: &[i64], d: usize) -> f32 {
    let mut scale = 0f32;
    let mut err = 0f32;
    for (r, &m) in mask.iter().enumerate() {
        if m == 0 {
            continue;
        }
        for k in 0..d {
            let (g, w) = (got[r * d + k], want[r * d + k]);
            assert!(!g.is_nan(), "NaN at row {r}");
            scale = scale.max(w.abs());
            err = err.max((g - w).abs());
        }
    }
    err / scale
}

fn check_fixture(name: &str) {
    let dir = fixtures().join(name);
    let enc = T5Encoder::load(ctx(), &dir).unwrap();
    let bytes = std::fs::read(dir.join("io.safetensors")).unwrap();
    let io = SafeTensors::deserialize(&bytes).unwrap();
    let shape = io.tensor("input_ids").unwrap().shape().to_vec();
    let (b, l, d) = (shape[0], shape[1], enc.config.d_model);
    let ids = i64s(&io, "input_ids");
    let mask = i64s(&io, "attention_mask");
    let batch = TokenBatch {
        ids: ids
            .chunks(l)
            .map(|r| r.iter().map(|&x| x as u32).collect())
            .collect(),
        mask: mask
            .chunks(l)
            .map(|r| r.iter().map(|&x| x as u32).collect())
            .collect(),
    };

    // relative position buckets and the shared position bias
    let buckets = i64s(&io, "relative_position_bucket");
    for i in 0..l {
        for j in 0..l {
            assert_eq!(
                relative_position_bucket(
                    j as i64 - i as i64,
                    enc.config.num_buckets,
                    enc.config.max_distance
                ) as i64,
                buckets[i * l + j],
                "bucket ({i}, {j})"
            );
        }
    }
    let pb = f32s(&io, "position_bias");
    let ours = enc.position_bias(l);
    assert!(
        ours.iter().zip(&pb).all(|(a, b)| (a - b).abs() <= 1e-7),
        "{name}: position bias"
    );

    let mut rec = ctx().recorder("t5 parity");
    let (y, hidden) = enc.forward(&mut rec, &batch, true).unwrap();
    let reads: Vec<_> = hidden
        .iter()
        .chain(std::iter::once(&y))
        .map(|t| rec.read(t))
        .collect();
    let sub = rec.submit();
    let got: Vec<Vec<f32>> = reads.into_iter().map(|r| r.wait().unwrap()).collect();
    let n_layers = enc.config.num_layers;
    assert_eq!(got.len(), n_layers + 2);
    eprintln!("{name}: {} dispatches in one submit", sub.dispatches);
    let mut refs: Vec<(&str, Vec<f32>)> = (0..n_layers)
        .map(|k| ("hidden_states", f32s(&io, &format!("hidden_states_{k}"))))
        .collect();
    refs.push(("pre_final_layer_norm", f32s(&io, "pre_final_layer_norm")));
    refs.push(("last_hidden_state", f32s(&io, "last_hidden_state")));
    for (k, ((what, want), g)) in refs.iter().zip(&got).enumerate() {
        let e = rel_err(g, want, &mask, d);
        eprintln!("{name} {what} [{k}]: max rel err {e:.2e}");
        assert!(e <= 1e-4, "{name} {what} [{k}]: {e:e}");
    }
    let hs_last = f32s(&io, &format!("hidden_states_{n_layers}"));
    assert!(rel_err(&got[n_layers + 1], &hs_last, &mask, d) <= 1e-4);

    // a padded batch gives each sequence's unpadded output
    for (s, (ids, m)) in batch.ids.iter().zip(&batch.mask).enumerate() {
        let len = m.iter().filter(|&&x| x == 1).count();
        let alone = enc
            .encode(&TokenBatch {
                ids: vec![ids[..len].to_vec()],
                mask: vec![vec![1; len]],
            })
            .unwrap();
        let padded = &got[n_layers + 1][s * l * d..(s * l + len) * d];
        let scale = alone.iter().fold(0f32, |m, v| m.max(v.abs()));
        let e = alone
            .iter()
            .zip(padded)
            .map(|(a, p)| (a - p).abs())
            .fold(0f32, f32::max)
            / scale;
        assert!(e <= 1e-5, "{name}: sequence {s} padded vs alone {e:e}");
    }
    let _ = b;
}

#[test]
fn t5_relu_matches_hugging_face() {
    testkit::on_each_adapter(|| {
        check_fixture("t5_relu");
    });
}

#[test]
fn t5_gated_matches_hugging_face() {
    testkit::on_each_adapter(|| {
        check_fixture("t5_gated");
    });
}

#[test]
fn bucket_table_matches_the_spec() {
    testkit::on_each_adapter(|| {
        // docs/models/t5.md: rel = j − i; 0 → 0; −1..−7 → 1..7; [−11,−8] → 8; ≤ −91 → 15;
        // +1..+7 → 17..23; [8,11] → 24; [64,90] → 30; ≥ 91 → 31
        let b = |r| relative_position_bucket(r, 32, 128);
        assert_eq!(
            (b(0), b(-1), b(-7), b(-8), b(-11), b(-12)),
            (0, 1, 7, 8, 8, 9)
        );
        assert_eq!((b(-90), b(-91), b(-500)), (14, 15, 15));
        assert_eq!((b(1), b(7), b(8), b(11), b(12)), (17, 23, 24, 24, 25));
        assert_eq!((b(63), b(64), b(90), b(91), b(1000)), (29, 30, 30, 31, 31));
    });
}

#[test]
fn bad_inputs_are_named() {
    testkit::on_each_adapter(|| {
        let enc = T5Encoder::load(ctx(), &fixtures().join("t5_relu")).unwrap();
        let e = enc
            .encode(&TokenBatch {
                ids: vec![vec![5, 320, 1]],
                mask: vec![vec![1, 1, 1]],
            })
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("token id 320 at position 1") && e.contains("vocabulary of 320"),
            "{e}"
        );
        let e = enc
            .encode(&TokenBatch {
                ids: vec![vec![]],
                mask: vec![vec![]],
            })
            .unwrap_err()
            .to_string();
        assert!(e.contains("empty"), "{e}");
        let missing = T5Encoder::load(ctx(), &fixtures().join("dinov2"))
            .err()
            .unwrap()
            .to_string();
        assert!(missing.contains("DenseReluDense"), "{missing}");
    });
}

#[test]
fn sharded_checkpoints_load_like_single_files() {
    testkit::on_each_adapter(|| {
        // split the fixture into two shards + model.safetensors.index.json
        let src = fixtures().join("t5_gated");
        let tmp = std::env::temp_dir().join(format!("paravla-shards-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(&tmp).unwrap();
        std::fs::copy(src.join("config.json"), tmp.join("config.json")).unwrap();
        let bytes = std::fs::read(src.join("model.safetensors")).unwrap();
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let mut names: Vec<String> = st.names().into_iter().map(String::from).collect();
        names.sort();
        let mut map = serde_json::Map::new();
        for (part, chunk) in names.chunks(names.len().div_ceil(2)).enumerate() {
            let file = format!("model-0000{}-of-00002.safetensors", part + 1);
            let views: Vec<(String, safetensors::tensor::TensorView)> = chunk
                .iter()
                .map(|n| (n.clone(), st.tensor(n).unwrap()))
                .collect();
            safetensors::serialize_to_file(views, None, &tmp.join(&file)).unwrap();
            for n in chunk {
                map.insert(n.clone(), serde_json::Value::String(file.clone()));
            }
        }
        std::fs::write(
            tmp.join("model.safetensors.index.json"),
            serde_json::to_string(&serde_json::json!({"weight_map": map})).unwrap(),
        )
        .unwrap();
        let single = T5Encoder::load(ctx(), &src).unwrap();
        let sharded = T5Encoder::load(ctx(), &tmp).unwrap();
        assert_eq!(
            sharded.fingerprint, single.fingerprint,
            "same weights, same fingerprint"
        );
        let batch = TokenBatch {
            ids: vec![vec![5, 17, 300, 1]],
            mask: vec![vec![1; 4]],
        };
        assert_eq!(
            sharded.encode(&batch).unwrap(),
            single.encode(&batch).unwrap()
        );
        let _ = std::fs::remove_dir_all(&tmp);
    });
}

#[test]
fn an_instruction_too_long_for_the_device_is_refused_up_front() {
    let enc = T5Encoder::load(ctx(), &fixtures().join("t5_relu")).unwrap();
    let lim = ctx().limits();
    let limit = lim.max_storage_buffer_binding_size.min(lim.max_buffer_size);
    // one sequence whose (H, L, L) attention is just over the binding limit
    let h = enc.config.num_heads as u64;
    let l = ((limit / (4 * h)) as f64).sqrt() as usize + 2;
    let e = enc
        .encode(&TokenBatch::pad(&[vec![5; l]]))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains(&format!("{l} tokens")) && e.contains("at most"),
        "{e}"
    );
    let bad_mask = TokenBatch {
        ids: vec![vec![5, 6]],
        mask: vec![vec![1, 2]],
    };
    let e = enc.encode(&bad_mask).unwrap_err().to_string();
    assert!(e.contains("mask value 2"), "{e}");
}
