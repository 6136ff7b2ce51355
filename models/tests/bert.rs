//! BERT parity: a tiny random `BertModel` against transformers 4.53.3 (every hidden state,
//! valid rows, 1e-4 of max |ref|), and all-MiniLM-L6-v2's real weights against
//! sentence-transformers 3.3.1's token embeddings of 20 sentences (ids exactly, features within
//! 1e-4 of max |ref|). Fixtures: models/tests/fixtures, written by
//! tests/reference/bert_reference.py.

use std::path::PathBuf;

use models::bert::BertEncoder;
use models::t5::TokenBatch;
use models::text::TextEncoder;
use models::tokenizer::TextTokenizer;
use safetensors::SafeTensors;
use testkit::ctx;
use testkit::st::{f32s, i64s, shape};

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

/// max |got − want| over the rows whose mask is 1, relative to max |want| there.
fn rel_err(got: &[f32], want: &[f32], mask: &[i64], d: usize) -> f32 {
    let (mut scale, mut err) = (0f32, 0f32);
    for (r, _) in mask.iter().enumerate().filter(|(_, &m)| m == 1) {
        for k in 0..d {
            let (g, w) = (got[r * d + k], want[r * d + k]);
            assert!(g.is_finite(), "non-finite at row {r}");
            scale = scale.max(w.abs());
            err = err.max((g - w).abs());
        }
    }
    err / scale
}

#[test]
fn a_tiny_bert_matches_hugging_face() {
    testkit::on_each_adapter(|| {
        let dir = fixtures().join("bert_tiny");
        let enc = BertEncoder::load(ctx(), &dir).unwrap();
        let bytes = std::fs::read(dir.join("io.safetensors")).unwrap();
        let io = SafeTensors::deserialize(&bytes).unwrap();
        let s = shape(&io, "input_ids");
        let (l, d) = (s[1], enc.config.hidden_size);
        let ids = i64s(&io, "input_ids");
        let mask = i64s(&io, "attention_mask");
        let rows = |v: &[i64]| -> Vec<Vec<u32>> {
            v.chunks(l)
                .map(|r| r.iter().map(|&x| x as u32).collect())
                .collect()
        };
        let batch = TokenBatch {
            ids: rows(&ids),
            mask: rows(&mask),
        };
        let mut rec = ctx().recorder("bert parity");
        let (y, hidden) = enc.forward(&mut rec, &batch, true).unwrap();
        let reads: Vec<_> = hidden
            .iter()
            .chain(std::iter::once(&y))
            .map(|t| rec.read(t))
            .collect();
        let separate = rec.submit().dispatches;
        let got: Vec<Vec<f32>> = reads.into_iter().map(|r| r.wait().unwrap()).collect();
        let n = enc.config.num_hidden_layers;
        assert_eq!(got.len(), n + 2);
        for (k, g) in got[..=n].iter().enumerate() {
            let e = rel_err(g, &f32s(&io, &format!("hidden_states_{k}")), &mask, d);
            eprintln!("hidden_states_{k}: max rel err {e:.2e}");
            assert!(e <= 1e-4, "hidden_states_{k}: {e:e}");
        }
        let e = rel_err(&got[n + 1], &f32s(&io, "last_hidden_state"), &mask, d);
        assert!(e <= 1e-4, "last_hidden_state: {e:e}");

        // the GPU defaults: each layer's masked attention, output projection and residual in
        // one dispatch (ops::attention_sublayer)
        let fctx = testkit::gpu_defaults_ctx();
        let fused = BertEncoder::load(fctx, &dir).unwrap();
        let mut rec = fctx.recorder("bert fused");
        let (fy, _) = fused.forward(&mut rec, &batch, false).unwrap();
        assert_eq!(
            fy.shape(),
            [batch.ids.len(), l, d],
            "last_hidden_state's shape"
        );
        let r = rec.read(&fy);
        let fdispatches = rec.submit().dispatches;
        let e = rel_err(
            &r.wait().unwrap(),
            &f32s(&io, "last_hidden_state"),
            &mask,
            d,
        );
        eprintln!("fused sub-layers: last_hidden_state {e:.2e}, {fdispatches} dispatches (separate: {separate})");
        assert!(e <= 1e-4, "fused sub-layers: last_hidden_state {e:e}");
        if !ctx().fused_sublayers() {
            assert_eq!(
                separate - fdispatches,
                n as u32,
                "one dispatch saved per layer"
            );
        }

        // each sequence alone gives its rows of the padded batch
        for (s, (ids, m)) in batch.ids.iter().zip(&batch.mask).enumerate() {
            let len = m.iter().filter(|&&x| x == 1).count();
            let alone = enc
                .encode(&TokenBatch {
                    ids: vec![ids[..len].to_vec()],
                    mask: vec![vec![1; len]],
                })
                .unwrap();
            let padded = &got[n + 1][s * l * d..(s * l + len) * d];
            let e = rel_err(&alone, padded, &vec![1; len], d);
            assert!(e <= 1e-5, "sequence {s} padded vs alone {e:e}");
        }
    });
}

#[test]
fn bert_refuses_what_it_cannot_encode() {
    let enc = BertEncoder::load(ctx(), &fixtures().join("bert_tiny")).unwrap();
    let max = enc.config.max_position_embeddings;
    let long = TokenBatch::pad(&[vec![1; max + 1]]);
    let e = enc.encode(&long).unwrap_err().to_string();
    assert!(
        e.contains(&format!("{} tokens", max + 1)) && e.contains(&max.to_string()),
        "{e}"
    );
    let e = enc
        .encode(&TokenBatch::pad(&[vec![97]]))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("token id 97") && e.contains("vocabulary of 97"),
        "{e}"
    );
    let bad_mask = TokenBatch {
        ids: vec![vec![1, 2]],
        mask: vec![vec![1, 2]],
    };
    let e = enc.encode(&bad_mask).unwrap_err().to_string();
    assert!(e.contains("mask value 2"), "{e}");
}

#[test]
fn a_text_encoder_folder_is_t5_or_bert_by_its_model_type() {
    let bert = TextEncoder::load(ctx(), &fixtures().join("bert_tiny")).unwrap();
    assert_eq!((bert.kind(), bert.width()), ("bert", 32));
    let t5 = TextEncoder::load(ctx(), &testkit::fixtures().join("t5_relu")).unwrap();
    assert_eq!((t5.kind(), t5.width()), ("t5", 64));
    let e = match TextEncoder::load(ctx(), &testkit::fixtures().join("dinov2")) {
        Err(e) => e.to_string(),
        Ok(_) => panic!("DINOv2 loaded as a text encoder"),
    };
    assert!(
        e.contains("model_type \"dinov2\"") && e.contains("config.json"),
        "{e}"
    );
}

#[test]
fn minilm_matches_sentence_transformers_token_embeddings() {
    let dir = testkit::minilm();
    let enc = BertEncoder::load(ctx(), &dir).unwrap();
    let tok = TextTokenizer::from_folder(&dir).unwrap();
    let bytes = std::fs::read(fixtures().join("minilm_tokens.safetensors")).unwrap();
    let (_, meta) = SafeTensors::read_metadata(&bytes).unwrap();
    let sentences: Vec<String> =
        serde_json::from_str(meta.metadata().as_ref().unwrap().get("sentences").unwrap()).unwrap();
    assert_eq!(sentences.len(), 20);
    let io = SafeTensors::deserialize(&bytes).unwrap();
    let d = enc.config.hidden_size;
    let mut seqs = Vec::new();
    for (i, s) in sentences.iter().enumerate() {
        let want: Vec<u32> = i64s(&io, &format!("ids_{i}"))
            .iter()
            .map(|&x| x as u32)
            .collect();
        let got = tok.encode_instruction(s).unwrap().ids;
        assert_eq!(got, want, "ids of {s:?}");
        seqs.push(got);
    }
    // one padded batch, as sentence-transformers encodes them
    let batch = TokenBatch::pad(&seqs);
    let l = batch.len();
    let y = enc.encode(&batch).unwrap();
    let mut worst = 0f32;
    for (i, ids) in seqs.iter().enumerate() {
        let want = f32s(&io, &format!("tokens_{i}"));
        let got = &y[i * l * d..(i * l + ids.len()) * d];
        let e = rel_err(got, &want, &vec![1; ids.len()], d);
        worst = worst.max(e);
        assert!(e <= 1e-4, "{:?}: {e:e}", sentences[i]);
    }
    eprintln!("all-MiniLM-L6-v2, 20 sentences: worst max rel err {worst:.2e}");
}
