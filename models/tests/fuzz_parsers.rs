//! Parsers a user feeds, under damaged input (property tests, bounded for CI): the checkpoint
//! loader (safetensors header and data, config.json), the ParaVLA config and the `act`
//! observation file never panic; every rejection is an error naming the file.

use std::path::Path;

use models::checkpoint::Checkpoint;
use models::paravla::{act_file, ParaVlaConfig};
use proptest::prelude::*;

fn fixture(rel: &str) -> Vec<u8> {
    std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join(rel)).unwrap()
}

fn damage() -> impl Strategy<Value = (Vec<(usize, u8)>, Vec<u8>, usize, Option<usize>)> {
    (
        prop::collection::vec((any::<usize>(), any::<u8>()), 0..6),
        prop::collection::vec(any::<u8>(), 0..4),
        any::<usize>(),
        prop::option::weighted(0.3, any::<usize>()),
    )
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 192, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn a_damaged_checkpoint_folder_is_an_error_not_a_panic(
        (edits, insert, at, cut) in damage(),
        header_only in any::<bool>(),
        damage_config in any::<bool>(),
    ) {
        let st = fixture("tests/fixtures/bert_tiny/model.safetensors");
        let cfg = fixture("tests/fixtures/bert_tiny/config.json");
        // edits land in the header (length and JSON) half the time, where parsers are hit
        let head = 8 + u64::from_le_bytes(st[..8].try_into().unwrap()) as usize;
        let edits: Vec<(usize, u8)> = if header_only {
            edits.into_iter().map(|(p, v)| (p % head, v)).collect()
        } else {
            edits
        };
        let d = testkit::tmp("fuzz-ck");
        let (st, cfg) = if damage_config {
            (st, testkit::mutate(&cfg, &edits, &insert, at, cut))
        } else {
            (testkit::mutate(&st, &edits, &insert, at, cut), cfg)
        };
        std::fs::write(d.join("model.safetensors"), &st).unwrap();
        std::fs::write(d.join("config.json"), &cfg).unwrap();
        match Checkpoint::open(&d) {
            Ok(ck) => {
                let _ = ck.config();
                let names: Vec<String> = ck.names().cloned().collect();
                for n in names {
                    if let Some(shape) = ck.shape(&n) {
                        let _ = ck.f32s(&n, &shape);
                    }
                }
            }
            Err(e) => prop_assert!(e.to_string().contains(&d.display().to_string()), "{e}"),
        }
    }

    #[test]
    fn a_damaged_paravla_config_is_an_error_not_a_panic((edits, insert, at, cut) in damage()) {
        let valid = serde_json::to_vec_pretty(&serde_json::json!({
            "model_type": "paravla", "format_version": 1,
            "expert": {"heads": 4, "eps": 1e-6}, "flow": {"steps": 10, "execute": 8},
            "temporal_ensembling": {"m": 0.9, "oldest_first": true, "ensemble_gripper": true},
            "image": {"size": 112, "resize": "bilinear", "cameras": ["agentview", "wrist"]},
            "normalization": "mean_std",
            "text_encoder": {"path": "text_encoder"}, "vision_encoder": {"random": "dinov2-large", "seed": 7}
        })).unwrap();
        let text = testkit::mutate(&valid, &edits, &insert, at, cut);
        let path = Path::new("fuzz/config.json");
        if let Ok(v) = serde_json::from_slice::<serde_json::Value>(&text) {
            if let Err(e) = ParaVlaConfig::from_json(&v, path) {
                prop_assert!(e.to_string().contains("fuzz/config.json"), "{e}");
            }
        }
    }

    #[test]
    fn a_damaged_act_observation_file_is_an_error_not_a_panic((edits, insert, at, cut) in damage()) {
        let valid = observation_file();
        let bytes = testkit::mutate(&valid, &edits, &insert, at, cut);
        let d = testkit::tmp("fuzz-act");
        let p = d.join("obs.safetensors");
        std::fs::write(&p, &bytes).unwrap();
        if let Err(e) = act_file::read_observations(&p) {
            prop_assert!(e.to_string().contains("obs.safetensors"), "{e}");
        }
    }
}

/// A valid observation file: 2 environments at 14², state, frames and metadata.
fn observation_file() -> Vec<u8> {
    use safetensors::tensor::TensorView;
    use safetensors::Dtype;
    let state: Vec<u8> = (0..16)
        .flat_map(|i| (i as f32 * 0.1).to_le_bytes())
        .collect();
    let px: Vec<u8> = (0..2 * 14 * 14 * 3).map(|i| (i % 251) as u8).collect();
    let views = vec![
        (
            "state",
            TensorView::new(Dtype::F32, vec![2, 8], &state).unwrap(),
        ),
        (
            "agentview",
            TensorView::new(Dtype::U8, vec![2, 14, 14, 3], &px).unwrap(),
        ),
        (
            "wrist",
            TensorView::new(Dtype::U8, vec![2, 14, 14, 3], &px).unwrap(),
        ),
    ];
    let meta = std::collections::HashMap::from([(
        "instructions".to_string(),
        r#"["put the bowl on the plate", "turn on the stove"]"#.to_string(),
    )]);
    safetensors::serialize(views, Some(meta)).unwrap()
}
