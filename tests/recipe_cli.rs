//! `scripts/reproduce_mini.sh --quick` end to end with this build's binary: sampled starts,
//! demonstrations from them, ParaVLA-mini over the pretrained all-MiniLM-L6-v2 and the control
//! (a text tower from scratch) trained, packed, evaluated on official init states and reported
//! against each other; the trained policy's open-loop action error on its own training frames
//! is below the untrained policy's. The recipe runs with NOISE, so the noisy rollouts (DART)
//! join the training folder, and with PROBES and PUBLISH, so each model's probes run and the
//! published folders carry the evaluated weights, their outcomes and their probe results.

use crate::common;
use std::collections::HashMap;
use std::path::Path;

use common::{cli, ok, paravla, tmp};
use safetensors::SafeTensors;
use testkit::json;
use testkit::st::{self, Data};

/// Mean |chunk − demonstrated actions| / action std of `policy` on frames `ts` of a
/// demonstration (one batched `paravla act`, the same flow noise for every policy: episode seed
/// `seed`, step t), and the mean |chunk − demonstrated| per action dimension.
fn open_loop_error(
    policy: &Path,
    episode: &Path,
    ts: &[usize],
    size: usize,
    dir: &Path,
    seed: i64,
) -> (f64, [f64; 7]) {
    let bytes = st::read(episode);
    let ep = SafeTensors::deserialize(&bytes).unwrap();
    let (_, header) = SafeTensors::read_metadata(&bytes).unwrap();
    let instruction = header.metadata().as_ref().unwrap()["instruction"].clone();
    let frame = size * size * 3;
    let (state, action) = (st::f32s(&ep, "state"), st::f64s(&ep, "action"));
    let (av, wr) = (
        ep.tensor("agentview").unwrap().data(),
        ep.tensor("wrist").unwrap().data(),
    );
    let pick = |v: &[u8]| -> Vec<u8> {
        ts.iter()
            .flat_map(|&t| v[t * frame..(t + 1) * frame].to_vec())
            .collect()
    };
    let b = ts.len();
    let obs = dir.join("obs.safetensors");
    let meta: HashMap<String, String> = [(
        "instructions".to_string(),
        serde_json::to_string(&vec![&instruction; b]).unwrap(),
    )]
    .into();
    st::write(
        &obs,
        vec![
            (
                "state",
                vec![b, 8],
                Data::F32(
                    ts.iter()
                        .flat_map(|&t| state[t * 8..(t + 1) * 8].to_vec())
                        .collect(),
                ),
            ),
            ("agentview", vec![b, size, size, 3], Data::U8(pick(av))),
            ("wrist", vec![b, size, size, 3], Data::U8(pick(wr))),
            ("episode_seed", vec![b], Data::I64(vec![seed; b])),
            (
                "step",
                vec![b],
                Data::I64(ts.iter().map(|&t| t as i64).collect()),
            ),
        ],
        Some(meta),
    );
    let out = dir.join("act.safetensors");
    ok(&cli().output(&[
        "act",
        "--policy",
        policy.to_str().unwrap(),
        "--obs",
        obs.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]));
    let ab = st::read(&out);
    let chunk = st::f32s(&SafeTensors::deserialize(&ab).unwrap(), "chunk");
    let wb = st::read(&policy.join("model.safetensors"));
    let std = st::f32s(
        &SafeTensors::deserialize(&wb).unwrap(),
        "normalization.action.std",
    );
    let steps = action.len() / 7;
    let (mut err, mut count, mut abs) = (0.0, 0, [0.0; 7]);
    for (i, &t) in ts.iter().enumerate() {
        for k in 0..16.min(steps - t) {
            for j in 0..7 {
                let got = chunk[(i * 16 + k) * 7 + j] as f64;
                let e = (got - action[(t + k) * 7 + j]).abs();
                err += e / std[j] as f64;
                abs[j] += e;
            }
            count += 1;
        }
    }
    (err / (7 * count) as f64, abs.map(|a| a / count as f64))
}

#[test]
fn the_quick_mini_recipe_trains_packs_evaluates_and_reports_both_models() {
    let d = tmp("recipe");
    let out = d.join("mini");
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let r = std::process::Command::new("bash")
        .arg(root.join("scripts/reproduce_mini.sh"))
        .arg("--quick")
        .env("OUT", &out)
        // with the expert's noisy rollouts (DART) trained on too, their frames rendered fast
        .env("NOISE", "0.1")
        .env("RENDER", "fast")
        // the probes at the quick sizes, everything published into a folder of the test's
        .env("PROBES", "1")
        .env("PUBLISH", "1")
        .env("PUBLISH_DIR", d.join("pub"))
        .env("BIN", env!("CARGO_BIN_EXE_paravla"))
        .current_dir(root)
        .output()
        .unwrap();
    let log = format!(
        "{}{}",
        String::from_utf8_lossy(&r.stdout),
        String::from_utf8_lossy(&r.stderr)
    );
    println!("{log}");
    assert!(r.status.success(), "the quick recipe failed:\n{log}");
    // every stage's wall time, summed over the sittings (one here)
    assert!(
        log.contains("wall time over every sitting (1)")
            && log.contains("min  train paravla-mini "),
        "{log}"
    );
    // the clean and the noisy recordings ran side by side (PARALLEL, the default): each on its
    // own track of the sitting, the noisy one started before the clean one ended
    let stages = std::fs::read_to_string(out.join("stages.tsv")).unwrap();
    let at = |track: &str, what: &str| -> u64 {
        stages
            .lines()
            .map(|l| l.split('\t').collect::<Vec<_>>())
            .find(|f| f.len() == 3 && f[1].ends_with(track) && f[2].starts_with(what))
            .unwrap_or_else(|| panic!("no {what:?} on a {track:?} track:\n{stages}"))[0]
            .parse()
            .unwrap()
    };
    assert!(
        at("/noisy", "2c. noisy rollouts") <= at("/clean", "end"),
        "{stages}"
    );
    assert!(at("/clean", "2. demonstrations") <= at("/noisy", "end"));
    for d in ["demos/task1", "noisy/task8"] {
        assert_eq!(
            json(&out.join(d).join("meta.json"))["render_mode"],
            "fast",
            "{d}"
        );
    }

    // the training folder: every clean demonstration and every saved noisy rollout (its link
    // prefixed, its labels the expert's), nothing else
    let (clean, noisy, train) = (
        testkit::jsonl(&out.join("demos/all/index.jsonl")),
        testkit::jsonl(&out.join("noisy/all/index.jsonl")),
        testkit::jsonl(&out.join("train/index.jsonl")),
    );
    assert!(!noisy.is_empty(), "no noisy rollout was saved");
    assert_eq!(train.len(), clean.len() + noisy.len());
    for e in &train {
        let file = e["file"].as_str().unwrap();
        assert!(out.join("train").join(file).is_file(), "{file}");
        assert_eq!(
            file.starts_with("episodes/noisy-"),
            e.get("action_noise").is_some(),
            "{e}"
        );
    }
    // both models were trained on the two tasks' canonical instructions only
    for name in ["paravla-mini", "paravla-mini-control"] {
        let packed = out.join("packed").join(name);
        let t = json(&packed.join("training.json"));
        let mut got: Vec<&str> = t["trained_on_instructions"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap())
            .collect();
        got.sort();
        assert_eq!(
            got,
            ["put the bowl on the plate", "put the bowl on the stove"],
            "{name}"
        );
        assert_eq!(t["demonstrations"], train.len(), "{name}");
        assert!(
            t["data"].as_str().unwrap().contains("--action-noise 0.1")
                && t["data"].as_str().unwrap().contains("--render-mode fast"),
            "{name}: {}",
            t["data"]
        );
        assert!(packed.join("train.toml").is_file());
        let cfg = json(&packed.join("config.json"));
        assert_eq!(cfg["flow"]["steps"], 10, "{name}");
        // the recipe's ensembling order (chosen on the validation starts), not init's ACT order
        assert_eq!(cfg["temporal_ensembling"]["oldest_first"], false, "{name}");
        let text = cfg["text_encoder"]["path"].as_str().unwrap().to_string();
        if name == "paravla-mini" {
            // linked, not copied: setup fetches it
            let linked = packed.join(&text).canonicalize().unwrap();
            assert_eq!(
                linked,
                root.join("third_party/all-MiniLM-L6-v2")
                    .canonicalize()
                    .unwrap()
            );
        } else {
            // the tower trained from scratch travels with the checkpoint
            assert_eq!(text, "text_encoder");
            assert!(packed.join("text_encoder/model.safetensors").is_file());
        }
    }
    // evaluated on the same episodes, reported against each other
    for dir in [out.clone(), out.join("control")] {
        let lines = std::fs::read_to_string(dir.join("canonical.jsonl")).unwrap();
        assert_eq!(lines.lines().count(), 2, "{}", dir.display());
        let report = std::fs::read_to_string(dir.join("report.md")).unwrap();
        assert!(report.contains("Paraphrase drop"), "{report}");
    }
    let cmp = std::fs::read_to_string(out.join("comparison.md")).unwrap();
    assert_eq!(cmp.matches("McNemar").count(), 2, "{cmp}");

    // published: the evaluated weights, the outcomes behind results.md, and the probe results
    // of the same policy (its identity in the audit is the outcomes'), less the hidden states;
    // the published arrays rescore to the audit's own numbers
    let publish = d.join("pub");
    assert_eq!(
        std::fs::read_to_string(publish.join("comparison.md")).unwrap(),
        cmp
    );
    for (name, dir) in [
        ("paravla-mini", out.clone()),
        ("paravla-mini-control", out.join("control")),
    ] {
        let (dest, packed) = (publish.join(name), out.join("packed").join(name));
        for f in ["model.safetensors", "training.json"] {
            assert!(
                std::fs::read(dest.join(f)).unwrap() == std::fs::read(packed.join(f)).unwrap(),
                "{name}: published {f} is not the evaluated one"
            );
        }
        // the same configuration, where the link to the fetched MiniLM is relative to each
        // folder (the control's text tower is inside it)
        let config = |d: &Path| {
            let mut c = json(&d.join("config.json"));
            let text = d.join(c["text_encoder"]["path"].as_str().unwrap());
            let text = text.canonicalize().unwrap();
            let inside = text.strip_prefix(d.canonicalize().unwrap()).ok();
            c["text_encoder"]["path"] = inside.unwrap_or(&text).to_str().unwrap().into();
            c
        };
        assert_eq!(config(&dest), config(&packed), "{name}");
        let meta = json(&dest.join("outcomes/canonical.jsonl.meta.json"));
        let audit = json(&dest.join("audit/audit.json"));
        assert_eq!(audit["identity"], meta["policy"], "{name}");
        assert!(dest.join("audit/patch.json").is_file(), "{name}");
        assert!(dest.join("subspace.md").is_file(), "{name}");
        let hidden = |d: &Path| {
            std::fs::read_dir(d)
                .unwrap()
                .filter(|e| {
                    let e = e.as_ref().unwrap().file_name();
                    e.to_string_lossy().starts_with("hidden-")
                })
                .count()
        };
        assert!(hidden(&dir.join("probes/audit")) > 0, "{name}");
        assert_eq!(
            hidden(&dest.join("audit")),
            0,
            "{name}: hidden states published"
        );
        let readme = std::fs::read_to_string(dest.join("audit/README.md")).unwrap();
        let made_by = std::fs::read_to_string(dir.join("probes/commit")).unwrap();
        assert!(readme.contains(made_by.trim()), "{readme}");
        let chunk = &audit["points"][0];
        assert_eq!(chunk["point"], "action chunk");
        let actions = dest.join("audit").join(chunk["file"].as_str().unwrap());
        let scored: serde_json::Value = serde_json::from_str(&ok(&paravla(&[
            "probe",
            "score",
            "--actions",
            actions.to_str().unwrap(),
            "--json",
        ])))
        .unwrap();
        for k in ["retrieval_at_1", "R", "gap", "n"] {
            assert_eq!(scored[k], chunk["scores"][k], "{name}: {k}");
        }
    }

    // the trained policy follows its own demonstrations better than the untrained one
    let episode = std::fs::read_dir(out.join("demos/task1/episodes"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .min()
        .unwrap();
    let ts = [0, 10, 20, 30];
    let packed = out.join("packed/paravla-mini");
    let (trained, _) = open_loop_error(&packed, &episode, &ts, 98, &d, 0);
    let (untrained, _) = open_loop_error(&out.join("init"), &episode, &ts, 98, &d, 0);
    println!(
        "open-loop |chunk − demonstration| / std: trained {trained:.3}, untrained {untrained:.3}"
    );
    assert!(
        trained < 0.8 * untrained,
        "trained {trained}, untrained {untrained}"
    );

    // `paravla demos action-error` agrees with the same error computed here through `paravla
    // act`: the first episode of task 8's folder, every 7th step, its flow noise from
    // (seed 5 + episode 0, step)
    let folder = out.join("demos/task8");
    let first = std::fs::read_to_string(folder.join("index.jsonl")).unwrap();
    let first: serde_json::Value = serde_json::from_str(first.lines().next().unwrap()).unwrap();
    let episode = folder.join(first["file"].as_str().unwrap());
    let steps = st::f64s(
        &SafeTensors::deserialize(&st::read(&episode)).unwrap(),
        "action",
    )
    .len()
        / 7;
    let ts: Vec<usize> = (0..steps).step_by(7).collect();
    let (_, want) = open_loop_error(&packed, &episode, &ts, 98, &d, 5);
    let report = d.join("action-error.json");
    let printed = ok(&cli().output(&[
        "demos",
        "action-error",
        "--policy",
        packed.to_str().unwrap(),
        "--data",
        folder.to_str().unwrap(),
        "--episodes",
        "0",
        "--every",
        "7",
        "--batch",
        "5",
        "--seed",
        "5",
        "--out",
        report.to_str().unwrap(),
    ]));
    println!("{printed}");
    let r = json(&report);
    assert_eq!(r["episodes"], 1);
    assert_eq!(r["overall"]["frames"], ts.len());
    assert_eq!(r["tasks"][0]["instruction"], "put the bowl on the plate");
    for (j, w) in want.iter().enumerate() {
        let got = r["overall"]["abs"][j].as_f64().unwrap();
        assert!(
            (got - w).abs() <= 1e-5 * w.max(1e-3),
            "dim {j}: {got} vs {w}"
        );
    }
    assert!(printed.contains("| all |"), "{printed}");
}
