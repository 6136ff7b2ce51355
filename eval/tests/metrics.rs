//! Metrics against independent references: the official LIBERO-Para figures of a real model
//! (../shared/libero-para/reference), and statsmodels for Wilson and McNemar.

use std::collections::HashMap;

use eval::metrics;
use eval::report::{self, ReportOptions};
use testkit::shared;

fn para_index() -> HashMap<String, eval::Episode> {
    eval::episodes::libero_para()
        .unwrap()
        .into_iter()
        .map(|e| (e.key.clone(), e))
        .collect()
}

fn close(a: f64, b: f64, what: &str) {
    assert!(
        (a - b).abs() <= 1e-9 * b.abs().max(1.0),
        "{what}: {a} vs {b}"
    );
}

#[test]
fn reproduces_the_official_xiaomi_seed7_metrics() {
    let dir = shared().join("libero-para/reference");
    let recs = report::read_results(&dir.join("xiaomi_seed7_outcomes.csv")).unwrap();
    assert_eq!(recs.len(), 4092);
    let v = report::build(
        &recs,
        &para_index(),
        None,
        &ReportOptions {
            bootstrap_draws: 200,
            ..Default::default()
        },
    )
    .unwrap()
    .to_json();
    let want: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("xiaomi_seed7_reference_metrics.json")).unwrap(),
    )
    .unwrap();
    for (group, got) in [
        ("all", &v),
        ("act", &v["by_axis"]["act"]),
        ("obj", &v["by_axis"]["obj"]),
        ("comp", &v["by_axis"]["comp"]),
    ] {
        let w = &want[group];
        assert_eq!(got["n"], w["n"], "{group} n");
        assert_eq!(got["successes"], w["successes"], "{group} successes");
        close(
            got["sr"].as_f64().unwrap(),
            w["SR"].as_f64().unwrap(),
            &format!("{group} SR"),
        );
        close(
            got["wilson95"][0].as_f64().unwrap(),
            w["wilson95"][0].as_f64().unwrap(),
            &format!("{group} wilson lo"),
        );
        close(
            got["wilson95"][1].as_f64().unwrap(),
            w["wilson95"][1].as_f64().unwrap(),
            &format!("{group} wilson hi"),
        );
        for (a, k) in [("0.5", "PRIDE_a0_5"), ("0", "PRIDE_a0"), ("1", "PRIDE_a1")] {
            let p = got["pride"][a]["value"].as_f64().unwrap();
            close(p, w[k].as_f64().unwrap(), &format!("{group} PRIDE({a})"));
            assert_eq!(
                got["pride"][a]["rounded"].as_f64().unwrap(),
                metrics::round1(w[k].as_f64().unwrap())
            );
        }
    }
    // the paper's headline (seed 7): SR 76.1, PRIDE 69.3 after the official rounding
    assert_eq!(v["sr_rounded"].as_f64().unwrap(), 76.1);
    assert_eq!(v["pride"]["0.5"]["rounded"].as_f64().unwrap(), 69.3);
    assert_eq!(v["by_task"].as_object().unwrap().len(), 10);
    // 43 cells whose sizes add up to the whole set
    let cells = v["by_cell"].as_object().unwrap();
    assert_eq!(cells.len(), 43);
    assert_eq!(
        cells
            .values()
            .map(|c| c["n"].as_u64().unwrap())
            .sum::<u64>(),
        4092
    );
    assert_eq!(cells["None|hint"]["n"], 88);
}

#[test]
fn wilson_matches_statsmodels() {
    // statsmodels 0.15.0 proportion_confint(count, nobs, alpha=0.05, method="wilson") × 100
    let cases = [
        (0, 10, 0.0, 27.753279986288927),
        (1, 1, 20.65493143772374, 100.0),
        (7, 20, 18.119182410108202, 56.714572331476376),
        (50, 100, 40.38315303659956, 59.61684696340044),
        (3114, 4092, 74.76891910778129, 77.38153694563766),
        (499, 500, 98.87592932948533, 99.96468636054408),
    ];
    for (s, n, lo, hi) in cases {
        let (a, b) = metrics::wilson95(s, n);
        assert!(
            (a - lo).abs() < 1e-9 && (b - hi).abs() < 1e-9,
            "{s}/{n}: ({a}, {b}) vs ({lo}, {hi})"
        );
    }
}

#[test]
fn mcnemar_matches_statsmodels() {
    // statsmodels 0.15.0 (scipy 1.17.1) mcnemar([[0, b], [c, 0]], exact=True).pvalue
    let cases = [
        (0, 0, 1.0),
        (0, 5, 0.0625),
        (3, 7, 0.34375),
        (10, 10, 1.0),
        (25, 40, 0.08168153394154003),
        (120, 95, 0.10145232764870649),
        (400, 350, 0.07350777405843484),
        (1, 60, 5.377642775528102e-17),
    ];
    for (b, c, p) in cases {
        let got = metrics::mcnemar_exact(b, c);
        assert!(
            (got - p).abs() <= 1e-9 * p.max(1e-300) + 1e-15,
            "b {b} c {c}: {got} vs {p}"
        );
    }
}

#[test]
fn baseline_comparison_pairs_by_episode_and_seed() {
    let idx = para_index();
    let keys: Vec<&String> = idx.keys().take(40).collect();
    let rec = |i: usize, s: bool| report::Record {
        key: keys[i].clone(),
        seed: Some(7),
        success: s,
        error: false,
    };
    let this: Vec<_> = (0..40).map(|i| rec(i, i % 2 == 0)).collect();
    let base: Vec<_> = (0..40).map(|i| rec(i, i % 4 == 0)).collect();
    let v = report::build(
        &this,
        &idx,
        Some(&base),
        &ReportOptions {
            bootstrap_draws: 50,
            ..Default::default()
        },
    )
    .unwrap()
    .to_json();
    // this succeeds on evens, the baseline on multiples of 4: b = 10, c = 0
    assert_eq!(v["mcnemar"]["b"], 10);
    assert_eq!(v["mcnemar"]["c"], 0);
    close(
        v["mcnemar"]["p"].as_f64().unwrap(),
        metrics::mcnemar_exact(10, 0),
        "p",
    );
    close(v["sr_diff"].as_f64().unwrap(), 25.0, "sr diff");
    // conflicting duplicates are refused, identical ones collapse
    let a = ("a.jsonl".to_string(), vec![rec(0, true)]);
    assert_eq!(report::pool(&[a.clone(), a.clone()]).unwrap().len(), 1);
    let err = report::pool(&[a, ("b.jsonl".to_string(), vec![rec(0, false)])])
        .unwrap_err()
        .to_string();
    assert!(err.contains("a.jsonl") && err.contains("b.jsonl"), "{err}");
    // unknown keys are named
    let bad = vec![report::Record {
        key: "nope_eval0_ver0".into(),
        seed: None,
        success: true,
        error: false,
    }];
    assert!(report::build(&bad, &idx, None, &ReportOptions::default())
        .unwrap_err()
        .to_string()
        .contains("nope_eval0_ver0"));
}

/// Ten equal tasks, five always succeeding and five always failing: resampling inside a task
/// never changes it (the within-task interval is a point), while drawing ten tasks with
/// replacement gives SR = 10·K with K ~ Binomial(10, ½), whose 2.5th and 97.5th percentiles
/// are K = 2 and K = 8 (P(K ≤ 1) = 1.07%, P(K ≤ 2) = 5.47%): the interval [20, 80].
#[test]
fn the_task_bootstrap_resamples_tasks_the_within_task_one_does_not() {
    use eval::metrics::{bootstrap95, Bootstrap, Outcome};
    let o: Vec<Outcome> = (0..10)
        .flat_map(|t| {
            (0..7).map(move |_| Outcome {
                success: t % 2 == 0,
                s_k: 0.5,
                s_t: 0.5,
                task_id: t,
            })
        })
        .collect();
    let sr = |s: &[Outcome]| Some(metrics::success_rate(s));
    let within = bootstrap95(&o, Bootstrap::WithinTask, 4000, 1, sr).unwrap();
    assert_eq!(within, (50.0, 50.0));
    let (lo, hi) = bootstrap95(&o, Bootstrap::Tasks, 20000, 1, sr).unwrap();
    assert_eq!((lo, hi), (20.0, 80.0));
}
