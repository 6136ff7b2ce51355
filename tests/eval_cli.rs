//! `paravla eval` and `paravla report` end to end.

use std::collections::BTreeSet;
use std::path::Path;
use std::process::Command;

use crate::common;
use common::{in_scene, ok, paravla, quiet_in_scene as cmd, shared, tmp};
use std::time::{Duration, Instant};

/// Records without the wall time, as a set.
fn records(p: &Path) -> BTreeSet<String> {
    std::fs::read_to_string(p)
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            v.as_object_mut().unwrap().remove("wall_time_s");
            v.to_string()
        })
        .collect()
}

#[test]
fn noop_on_twenty_libero_para_episodes_end_to_end() {
    let d = tmp("noop");
    // in a folder that does not exist yet: eval makes it
    let out = d.join("new/folder/r.jsonl");
    let o = cmd(&[
        "eval",
        "--suite",
        "libero-para",
        "--policy",
        "noop",
        "--limit",
        "20",
        "--out",
        out.to_str().unwrap(),
    ])
    .output()
    .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let lines: Vec<serde_json::Value> = testkit::jsonl(&out);
    assert_eq!(lines.len(), 20);
    for l in &lines {
        assert_eq!(
            l["success"], false,
            "the wait action completes no task: {l}"
        );
        assert_eq!(l["steps"], 300);
        assert_eq!(l["policy"], "noop");
        assert!(l["seed"].as_u64().is_some() && l["instruction"].as_str().is_some());
    }
    // the report reads the file
    let r = paravla(&["report", out.to_str().unwrap(), "--bootstrap", "100"]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let v: serde_json::Value = serde_json::from_slice(&r.stdout).unwrap();
    assert_eq!(v["n"], 20);
    assert_eq!(v["sr"], 0.0);
}

#[test]
fn a_killed_run_resumes_to_the_same_results() {
    let d = tmp("resume");
    let (full, cut) = (d.join("full.jsonl"), d.join("cut.jsonl"));
    let args = |out: &Path| {
        vec![
            "eval".to_string(),
            "--suite".into(),
            "libero-goal".into(),
            "--policy".into(),
            "noop".into(),
            "--task".into(),
            "8".into(),
            "--limit".into(),
            "8".into(),
            "--envs".into(),
            "1".into(),
            "--max-steps".into(),
            "40".into(),
            "--out".into(),
            out.display().to_string(),
        ]
    };
    let run = |a: &[String]| {
        cmd(&a.iter().map(|s| s.as_str()).collect::<Vec<_>>())
            .output()
            .unwrap()
    };
    assert!(run(&args(&full)).status.success());
    // start again on another file, kill it once a few episodes are written
    let a = args(&cut);
    let mut child = cmd(&a.iter().map(|s| s.as_str()).collect::<Vec<_>>())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    loop {
        let n = std::fs::read_to_string(&cut)
            .map(|s| s.lines().count())
            .unwrap_or(0);
        if n >= 3 || t0.elapsed() > Duration::from_secs(120) {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().unwrap();
    let status = child.wait().unwrap();
    let partial = records(&cut).len();
    assert!(
        !status.success() && partial < 8,
        "the run should have been killed mid-way ({partial} episodes written)"
    );
    // a torn last line, as a kill during a write leaves it
    std::fs::OpenOptions::new()
        .append(true)
        .open(&cut)
        .map(|mut f| std::io::Write::write_all(&mut f, b"{\"episode_key\":\"put_the_bo"))
        .unwrap()
        .unwrap();
    assert!(run(&a).status.success());
    assert_eq!(records(&cut), records(&full));
    assert_eq!(records(&full).len(), 8);
}

#[test]
fn replayed_robosuite_pick_and_place_is_judged_a_success() {
    // robosuite's recorded actions for task 6, init state 0, fixture episode 0 (= LIBERO-Goal
    // episode put_the_cream_cheese_in_the_bowl_init0); its first success is row 100, i.e. after
    // the 10 wait steps and 90 policy steps.
    let acts = common::robosuite_task6_actions();
    let d = tmp("replay");
    let file = d.join("actions.json");
    std::fs::write(
        &file,
        serde_json::to_string(&serde_json::json!({"put_the_cream_cheese_in_the_bowl_init0": acts}))
            .unwrap(),
    )
    .unwrap();
    let out = d.join("r.jsonl");
    let policy = format!("replay:{}", file.display());
    let o = cmd(&[
        "eval",
        "--suite",
        "libero-goal",
        "--task",
        "6",
        "--limit",
        "2",
        "--policy",
        &policy,
        "--out",
        out.to_str().unwrap(),
    ])
    .output()
    .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let lines: Vec<serde_json::Value> = testkit::jsonl(&out);
    let ep0 = lines
        .iter()
        .find(|l| l["episode_key"] == "put_the_cream_cheese_in_the_bowl_init0")
        .unwrap();
    assert_eq!(ep0["success"], true);
    assert_eq!(ep0["steps"], 90);
    // init state 1 has no recorded actions: it waits and fails
    let ep1 = lines
        .iter()
        .find(|l| l["episode_key"] == "put_the_cream_cheese_in_the_bowl_init1")
        .unwrap();
    assert_eq!(ep1["success"], false);
}

#[test]
fn report_reproduces_the_official_figures_from_the_cli() {
    let csv = shared().join("libero-para/reference/xiaomi_seed7_outcomes.csv");
    let d = tmp("report");
    let o = paravla(&[
        "report",
        csv.to_str().unwrap(),
        "--alpha",
        "0.3",
        "--bootstrap",
        "500",
        "--plots",
        d.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let want: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(
            shared().join("libero-para/reference/xiaomi_seed7_reference_metrics.json"),
        )
        .unwrap(),
    )
    .unwrap();
    assert_eq!(v["successes"], want["all"]["successes"]);
    assert!(
        (v["pride"]["0.5"]["value"].as_f64().unwrap()
            - want["all"]["PRIDE_a0_5"].as_f64().unwrap())
        .abs()
            < 1e-9
    );
    assert!(v["pride"]["0.3"]["value"].is_number());
    for k in ["0", "0.25", "0.5", "0.75", "1"] {
        assert!(v["pride"][k]["rounded"].is_number(), "pride {k}");
    }
    // the task bootstrap (tasks resampled) brackets SR and is wider than the within-task one
    let sr = v["sr"].as_f64().unwrap();
    let width = |k: &str| {
        let (lo, hi) = (v[k][0].as_f64().unwrap(), v[k][1].as_f64().unwrap());
        assert!(lo < sr && sr < hi, "{k}: [{lo}, {hi}] vs SR {sr}");
        hi - lo
    };
    assert!(width("task_bootstrap95") > width("within_task_bootstrap95"));
    assert!(d.join("sr_per_axis.svg").exists() && d.join("pride_vs_alpha.svg").exists());
    // the same run as its own baseline: no discordant pairs
    let o = paravla(&[
        "report",
        csv.to_str().unwrap(),
        "--baseline",
        csv.to_str().unwrap(),
        "--bootstrap",
        "0",
        "--format",
        "md",
    ]);
    assert!(o.status.success());
    assert!(String::from_utf8_lossy(&o.stdout).contains("b = 0, c = 0, p = 1.0000"));
}

#[test]
fn ctrl_c_stops_cleanly_with_finished_episodes_saved_and_a_second_writer_is_refused() {
    let d = tmp("sigint");
    let out = d.join("r.jsonl");
    let child = cmd(&[
        "eval",
        "--suite",
        "libero-goal",
        "--policy",
        "noop",
        "--task",
        "2",
        "--envs",
        "1",
        "--max-steps",
        "40",
        "--out",
        out.to_str().unwrap(),
    ])
    .stderr(std::process::Stdio::piped())
    .spawn()
    .unwrap();
    let t0 = Instant::now();
    while std::fs::read_to_string(&out)
        .map(|s| s.lines().count())
        .unwrap_or(0)
        < 2
        && t0.elapsed() < Duration::from_secs(120)
    {
        std::thread::sleep(Duration::from_millis(5));
    }
    // while it runs, another eval on the same results file fails at once, naming the writer
    let second = cmd(&[
        "eval",
        "--suite",
        "libero-goal",
        "--policy",
        "noop",
        "--task",
        "2",
        "--max-steps",
        "40",
        "--out",
        out.to_str().unwrap(),
    ])
    .output()
    .unwrap();
    let second_err = String::from_utf8_lossy(&second.stderr);
    assert!(!second.status.success(), "{second_err}");
    assert!(
        second_err.contains(&format!("pid {}", child.id())),
        "{second_err}"
    );
    Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    let o = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    // interrupted by SIGINT: exit 130, the finished episodes kept
    assert_eq!(o.status.code(), Some(130), "{err}");
    assert!(err.contains("stopped by Ctrl-C"), "{err}");
    let n = records(&out).len();
    assert!((2..50).contains(&n), "{n} episodes saved");
    // every saved line is a complete record
    for l in std::fs::read_to_string(&out).unwrap().lines() {
        serde_json::from_str::<serde_json::Value>(l).unwrap();
    }
}

/// Runs the scripted expert on the first `limit` episodes of `task` in `suite`; the records.
fn scripted_run(d: &Path, suite: &str, task: &str, limit: usize) -> Vec<serde_json::Value> {
    let out = d.join(format!("{suite}-{task}.jsonl"));
    let o = cmd(&[
        "eval",
        "--suite",
        suite,
        "--task",
        task,
        "--limit",
        &limit.to_string(),
        "--policy",
        "scripted",
        "--out",
        out.to_str().unwrap(),
    ])
    .output()
    .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let lines = testkit::jsonl(&out);
    assert_eq!(lines.len(), limit);
    lines
}

#[test]
fn scripted_expert_succeeds_on_task_6_in_both_suites() {
    let d = tmp("scripted");
    for suite in ["libero-goal", "libero-para"] {
        let lines = scripted_run(&d, suite, "6", 4);
        assert!(
            lines
                .iter()
                .all(|l| l["success"] == true && l["policy"] == "scripted"),
            "{suite}: {lines:?}"
        );
    }
    // the bowl programs (rim grasp), and the drawer program (the hand pitched horizontal,
    // closed-loop orientation)
    for (task, limit) in [("8", 2), ("0", 1)] {
        let lines = scripted_run(&d, "libero-goal", task, limit);
        assert!(
            lines.iter().all(|l| l["success"] == true),
            "task {task}: {lines:?}"
        );
    }
}

#[test]
fn report_refuses_to_pool_different_policies_unless_asked() {
    let d = tmp("pool");
    let acts = d.join("acts.json");
    std::fs::write(&acts, "[[0, 0, 0.2, 0, 0, 0, -1]]").unwrap();
    let replay = format!("replay:{}", acts.display());
    let mut files = Vec::new();
    for (name, policy) in [("noop", "noop"), ("replay", replay.as_str())] {
        let out = d.join(format!("{name}.jsonl"));
        let o = cmd(&[
            "eval",
            "--suite",
            "libero-goal",
            "--policy",
            policy,
            "--task",
            "7",
            "--limit",
            "2",
            "--max-steps",
            "3",
            "--out",
            out.to_str().unwrap(),
        ])
        .output()
        .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        files.push(out.display().to_string());
    }
    let report = |extra: &[&str]| {
        let mut args = vec!["report", &files[0], &files[1]];
        args.extend(extra);
        paravla(&args)
    };
    let o = report(&[]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(
        err.contains("different policies") && err.contains("noop") && err.contains("--pool"),
        "{err}"
    );
    let o = report(&["--pool"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn eval_runs_exactly_the_rows_of_an_instruction_set() {
    let d = tmp("instructions");
    let set = d.join("mine.csv");
    std::fs::write(
        &set,
        "task,init_state,instruction,key\n7,0,turn on the stove,\n7,1,switch the stove on,stove-b\n1,2,set the bowl down onto the stovetop,\n",
    )
    .unwrap();
    let out = d.join("r.jsonl");
    let o = cmd(&[
        "eval",
        "--instructions",
        set.to_str().unwrap(),
        "--policy",
        "noop",
        "--max-steps",
        "3",
        "--out",
        out.to_str().unwrap(),
    ])
    .output()
    .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let recs: Vec<serde_json::Value> = records(&out)
        .iter()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let got: BTreeSet<(String, String, u64)> = recs
        .iter()
        .map(|r| {
            (
                r["episode_key"].as_str().unwrap().to_string(),
                r["instruction"].as_str().unwrap().to_string(),
                r["task_id"].as_u64().unwrap(),
            )
        })
        .collect();
    let want: BTreeSet<(String, String, u64)> = [
        ("mine:2", "turn on the stove", 7),
        ("stove-b", "switch the stove on", 7),
        ("mine:4", "set the bowl down onto the stovetop", 1),
    ]
    .into_iter()
    .map(|(k, i, t)| (k.to_string(), i.to_string(), t))
    .collect();
    assert_eq!(got, want);
    assert!(recs.iter().all(|r| r["suite"] == "instructions"));
    // the report knows the set's episodes when told the file
    let o = paravla(&[
        "report",
        out.to_str().unwrap(),
        "--instructions",
        set.to_str().unwrap(),
        "--bootstrap",
        "0",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // bad rows are named by line
    for (body, want) in [
        (
            "task,init_state,instruction\n7,0,turn on the stove\n12,0,fly\n",
            "line 3: task 12",
        ),
        (
            "task,init_state,instruction\n7,50,turn on the stove\n",
            "line 2: init_state 50",
        ),
        (
            "task,init_state,instruction,key\n7,0,a,x\n7,1,b,x\n",
            "line 3: key \"x\" repeats line 2",
        ),
        (
            "{\"task\": 7, \"init_state\": 0, \"instruction\": \"a\"}\n{\"task\": 7}\n",
            "line 2: missing field",
        ),
    ] {
        let bad = d.join("bad.csv");
        std::fs::write(&bad, body).unwrap();
        let o = cmd(&[
            "eval",
            "--instructions",
            bad.to_str().unwrap(),
            "--out",
            d.join("x.jsonl").to_str().unwrap(),
        ])
        .output()
        .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(want), "{want}: {err}");
    }
}

/// `eval --patch`: the point is checked against the policy's own before anything runs, and a
/// patched run is a different run (its identity names the patch), so it never resumes or
/// pools with an unpatched one.
#[test]
fn a_patched_evaluation_is_its_own_run() {
    let d = tmp("eval-patch");
    let ck = common::init_tiny(&d, 2, &["--image-size", "56"]);
    let out = d.join("patched.jsonl");
    let args = |patch: Option<&str>| {
        let mut a = vec![
            "eval".to_string(),
            "--suite".into(),
            "libero-para".into(),
            "--limit".into(),
            "1".into(),
            "--max-steps".into(),
            "16".into(),
            "--envs".into(),
            "1".into(),
            "--policy".into(),
            ck.display().to_string(),
            "--out".into(),
            out.display().to_string(),
            "--quiet".into(),
        ];
        if let Some(p) = patch {
            a.extend(["--patch".to_string(), p.to_string()]);
        }
        a
    };
    fn strs(a: &[String]) -> Vec<&str> {
        a.iter().map(String::as_str).collect()
    }
    let bad = args(Some("block9.text_kv"));
    let o = in_scene(&strs(&bad));
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(
        !o.status.success() && err.contains("text_kv, block0.text_kv"),
        "{err}"
    );
    assert!(!out.exists(), "nothing ran");
    let good = args(Some("block1.text_kv"));
    ok(&in_scene(&strs(&good)));
    assert_eq!(testkit::jsonl(&out).len(), 1);
    let meta = std::fs::read_to_string(d.join("patched.jsonl.meta.json")).unwrap();
    assert!(
        meta.contains("patched at block1.text_kv from the canonical instruction"),
        "{meta}"
    );
    let plain = args(None);
    let o = in_scene(&strs(&plain));
    assert!(
        !o.status.success(),
        "an unpatched run resumed a patched results file"
    );
    let o = in_scene(&[
        "eval",
        "--suite",
        "libero-para",
        "--limit",
        "1",
        "--policy",
        "scripted",
        "--patch",
        "text_kv",
        "--out",
        d.join("s.jsonl").to_str().unwrap(),
    ]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("no patch points"));
}
