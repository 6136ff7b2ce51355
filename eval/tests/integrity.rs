//! Results that can be trusted: a results file knows the run it holds (resume checks it), has
//! one writer, keeps a valid last record that lost its newline, refuses files that are not
//! results, records episodes that could not be judged as errors (non-finite actions) and
//! reruns them, and reports exclude them.

use std::collections::HashMap;
use std::path::Path;
use std::sync::atomic::AtomicBool;

use eval::episodes::{self, Episode};
use eval::report;
use eval::results::{self, EpisodeRecord, ResultsFile, RunIdentity, Status};
use eval::runner::{self, RunConfig};
use policy::{Action, Observation, Policy, PolicyError};
use sim::Scene;
use testkit::tmp;

fn scene() -> Scene {
    Scene::load(&testkit::libero_assets()).unwrap()
}

/// Holds still, or returns NaN actions from its `nan_from`-th call on.
struct Still {
    calls: usize,
    nan_from: usize,
}

impl Policy for Still {
    fn id(&self) -> String {
        "still".into()
    }
    fn act(&mut self, obs: &[Observation]) -> Result<Vec<Vec<Action>>, PolicyError> {
        self.calls += 1;
        let mut a = sim::WAIT_ACTION;
        if self.calls >= self.nan_from {
            a[2] = f64::NAN;
        }
        Ok(obs.iter().map(|_| vec![a; 4]).collect())
    }
}

fn cfg(out: &Path, seed: u64) -> RunConfig {
    RunConfig {
        envs: 2,
        threads: 1,
        base_seed: seed,
        wait_steps: 2,
        max_steps: 8,
        results: out.to_path_buf(),
        patch: None,
        render_mode: Default::default(),
        trace: None,
    }
}

fn three_episodes(scene: &Scene) -> Vec<Episode> {
    episodes::libero_goal(&scene.tasks)
        .into_iter()
        .filter(|e| e.task_id == 7)
        .take(3)
        .collect()
}

fn run(scene: &Scene, p: &mut dyn Policy, eps: &[Episode], c: &RunConfig) -> runner::RunSummary {
    runner::run(scene, p, eps, c, &AtomicBool::new(false), |_| {}).unwrap()
}

#[test]
fn non_finite_actions_end_episodes_as_error_records_that_resume_reruns() {
    let scene = scene();
    let eps = three_episodes(&scene);
    let d = tmp("nan");
    let out = d.join("r.jsonl");
    let mut nan = Still {
        calls: 0,
        nan_from: 2,
    };
    let s = run(&scene, &mut nan, &eps, &cfg(&out, 1));
    assert_eq!((s.ran, s.errors, s.successes), (3, 3, 0));
    let recs = results::read(&out).unwrap();
    assert_eq!(recs.len(), 3);
    for r in &recs {
        assert_eq!(r.status, Status::Error);
        assert!(!r.success);
        let e = r.error.as_deref().unwrap();
        assert!(
            e.contains("non-finite action") && e.contains("dimension 2"),
            "{e}"
        );
    }
    // the first chunk (4 steps) ran; the second call's NaN ends the episode there
    assert!(recs.iter().any(|r| r.steps == 4), "{recs:?}");
    // reports keep them out of SR and count them
    let idx: HashMap<String, Episode> = eps.iter().map(|e| (e.key.clone(), e.clone())).collect();
    let e = report::of_run(&out, &eps).unwrap_err().to_string();
    assert!(e.contains("3 error records"), "{e}");
    // resume reruns error records; readers keep the last record per episode
    let mut still = Still {
        calls: 0,
        nan_from: usize::MAX,
    };
    let s = run(&scene, &mut still, &eps, &cfg(&out, 1));
    assert_eq!((s.skipped, s.ran, s.errors), (0, 3, 0));
    let recs = results::read(&out).unwrap();
    assert_eq!(recs.len(), 3);
    assert!(recs.iter().all(|r| r.status == Status::Ok && r.steps == 8));
    assert_eq!(std::fs::read_to_string(&out).unwrap().lines().count(), 6);
    let r = report::build(
        &report::read_results(&out).unwrap(),
        &idx,
        None,
        &Default::default(),
    )
    .unwrap();
    assert_eq!((r.all.n, r.errors), (3, 0));
    // with one error left over, SR is over the judged episodes only
    let mut recs = report::read_results(&out).unwrap();
    recs[0].error = true;
    let r = report::build(&recs, &idx, None, &Default::default()).unwrap();
    assert_eq!((r.all.n, r.errors), (2, 1));
}

#[test]
fn a_results_file_resumes_only_the_run_it_holds() {
    let scene = scene();
    let eps = three_episodes(&scene);
    let d = tmp("identity");
    let out = d.join("r.jsonl");
    let mut still = Still {
        calls: 0,
        nan_from: usize::MAX,
    };
    run(&scene, &mut still, &eps[..2], &cfg(&out, 1));
    let meta = testkit::json(&results::identity_path(&out));
    assert_eq!(meta["policy"], "still");
    assert_eq!(meta["format"], results::FORMAT);
    let before = std::fs::read(&out).unwrap();
    // another seed, another budget, another policy: refused, naming the field, file untouched
    let err = |c: &RunConfig, p: &mut dyn Policy| {
        runner::run(&scene, p, &eps, c, &AtomicBool::new(false), |_| {})
            .unwrap_err()
            .to_string()
    };
    let e = err(&cfg(&out, 2), &mut still);
    assert!(e.contains("seed: 1 in the file, 2 now"), "{e}");
    let mut c = cfg(&out, 1);
    c.max_steps = 9;
    let e = err(&c, &mut still);
    assert!(e.contains("max_steps: 8 in the file, 9 now"), "{e}");
    // frames without MSAA are another simulator's; robosuite's frames in a small buffer are not
    let mut c = cfg(&out, 1);
    c.render_mode = sim::render::RenderMode::Fast { msaa: false };
    let e = err(&c, &mut still);
    assert!(
        e.contains("simulator:") && e.contains("frames without MSAA"),
        "{e}"
    );
    c.render_mode = sim::render::RenderMode::Fast { msaa: true };
    assert_eq!(
        runner::identity(&still, &eps, &c),
        runner::identity(&still, &eps, &cfg(&out, 1))
    );
    let mut noop = eval::policies::Noop;
    let e = err(&cfg(&out, 1), &mut noop);
    assert!(
        e.contains("policy: \"still\" in the file, \"noop\" now"),
        "{e}"
    );
    assert_eq!(std::fs::read(&out).unwrap(), before);
    // the same run resumes: only the third episode runs, and the summary counts this run
    let s = run(&scene, &mut still, &eps, &cfg(&out, 1));
    assert_eq!((s.skipped, s.ran), (2, 1));
    assert_eq!(report::of_run(&out, &eps).unwrap().all.n, 3);
    // records without a sidecar are another run's: refused
    let orphan = d.join("orphan.jsonl");
    std::fs::copy(&out, &orphan).unwrap();
    let e = err(&cfg(&orphan, 1), &mut still);
    assert!(
        e.contains("no ") && e.contains("orphan.jsonl.meta.json"),
        "{e}"
    );
}

fn identity() -> RunIdentity {
    RunIdentity {
        format: results::FORMAT.into(),
        suite: "libero-goal".into(),
        policy: "still".into(),
        seed: 1,
        max_steps: 8,
        wait_steps: 2,
        simulator: sim::SIMULATOR.into(),
        paravla: "test".into(),
    }
}

fn record(key: &str) -> EpisodeRecord {
    EpisodeRecord {
        episode_key: key.into(),
        error: None,
        instruction: "turn on the stove".into(),
        policy: "still".into(),
        seed: 5,
        status: Status::Ok,
        steps: 8,
        success: false,
        suite: "libero-goal".into(),
        task_id: 7,
        wall_time_s: 0.1,
    }
}

#[test]
fn one_writer_per_results_file_naming_the_holder() {
    let d = tmp("lock");
    let out = d.join("r.jsonl");
    let first = ResultsFile::open(&out, &identity()).unwrap();
    let e = match ResultsFile::open(&out, &identity()) {
        Err(e) => e.to_string(),
        Ok(_) => panic!("a second writer opened the file"),
    };
    assert!(
        e.contains(&format!("pid {}", std::process::id())) && e.contains("one writer at a time"),
        "{e}"
    );
    drop(first);
    ResultsFile::open(&out, &identity()).unwrap();
}

#[test]
fn torn_lines_keep_whole_records_and_foreign_files_are_refused() {
    let d = tmp("torn");
    let out = d.join("r.jsonl");
    {
        let mut f = ResultsFile::open(&out, &identity()).unwrap();
        f.append(&record("a")).unwrap();
        f.append(&record("b")).unwrap();
    }
    // a whole last record that lost its newline is kept (not rerun), the newline restored
    let text = std::fs::read_to_string(&out).unwrap();
    std::fs::write(&out, text.trim_end()).unwrap();
    let f = ResultsFile::open(&out, &identity()).unwrap();
    assert!(f.is_done("a", 5) && f.is_done("b", 5));
    drop(f);
    assert_eq!(std::fs::read_to_string(&out).unwrap(), text);
    // a partial last line is dropped
    std::fs::write(&out, format!("{text}{{\"episode_key\": \"c\", \"se")).unwrap();
    let f = ResultsFile::open(&out, &identity()).unwrap();
    assert!(!f.is_done("c", 5) && f.len() == 2);
    drop(f);
    assert_eq!(std::fs::read_to_string(&out).unwrap(), text);
    // files that are not results files: refused, never changed
    for (name, body) in [
        ("notes.txt", "my notes about the run"),
        ("log.jsonl", "{\"episode_key\": \"a\"}\nnot json\n"),
    ] {
        let p = d.join(name);
        std::fs::write(&p, body).unwrap();
        let e = match ResultsFile::open(&p, &identity()) {
            Err(e) => e.to_string(),
            Ok(_) => panic!("{name} opened as results"),
        };
        assert!(e.contains("not a paravla results"), "{name}: {e}");
        assert_eq!(std::fs::read_to_string(&p).unwrap(), body, "{name} changed");
    }
}

#[test]
fn csv_and_jsonl_of_the_same_episodes_pool_by_key() {
    let d = tmp("pool");
    let out = d.join("r.jsonl");
    {
        let mut f = ResultsFile::open(&out, &identity()).unwrap();
        for (k, s) in [("a", true), ("b", false), ("c", true)] {
            f.append(&EpisodeRecord {
                success: s,
                ..record(k)
            })
            .unwrap();
        }
    }
    let csv = d.join("r.csv");
    std::fs::write(&csv, "episode_key,success\na,1\nb,0\nc,1\n").unwrap();
    let parts = vec![
        ("csv".to_string(), report::read_results(&csv).unwrap()),
        ("jsonl".to_string(), report::read_results(&out).unwrap()),
    ];
    let pooled = report::pool(&parts).unwrap();
    assert_eq!(pooled.len(), 3);
    assert!(pooled.iter().all(|r| r.seed == Some(5)));
    // a different outcome for the same episode is an error
    std::fs::write(&csv, "episode_key,success\na,0\n").unwrap();
    let parts = vec![
        ("csv".to_string(), report::read_results(&csv).unwrap()),
        ("jsonl".to_string(), report::read_results(&out).unwrap()),
    ];
    let e = report::pool(&parts).unwrap_err().to_string();
    assert!(
        e.contains("episode a") && e.contains("different outcomes"),
        "{e}"
    );
}

#[test]
fn goal100_is_ten_tasks_by_ten_init_states_under_three_conditions() {
    let tasks = sim::tasks::tasks().unwrap();
    let eps = episodes::from_instructions(Path::new("goal100"), &tasks, 50).unwrap();
    assert_eq!(eps.len(), 300);
    for cond in ["canonical", "paraphrase", "wrong_task"] {
        let part: Vec<&Episode> = eps.iter().filter(|e| e.axis == cond).collect();
        assert_eq!(part.len(), 100, "{cond}");
        for e in &part {
            let own = &tasks[e.task_id].language;
            let next = &tasks[(e.task_id + 1) % 10].language;
            match cond {
                "canonical" => assert_eq!(&e.instruction, own),
                "wrong_task" => assert_eq!(&e.instruction, next),
                _ => assert!(&e.instruction != own && !e.instruction.is_empty()),
            }
            assert!(e.init_state < 10 && e.fixture_episode == e.init_state);
        }
    }
}
