//! Parsers a user feeds, under damaged input (property tests, bounded for CI): results JSONL
//! (read and resumed), the report's CSV, replay action files and instruction sets never panic;
//! every rejection is an error naming the file.

use eval::policies::Replay;
use eval::report;
use eval::results::{self, ResultsFile, RunIdentity};
use proptest::prelude::*;

fn damage() -> impl Strategy<Value = (Vec<(usize, u8)>, Vec<u8>, usize, Option<usize>)> {
    (
        prop::collection::vec((any::<usize>(), any::<u8>()), 0..6),
        prop::collection::vec(any::<u8>(), 0..4),
        any::<usize>(),
        prop::option::weighted(0.3, any::<usize>()),
    )
}

const RESULTS: &str = concat!(
    r#"{"episode_key":"turn_on_the_stove_init0","instruction":"turn on the stove","policy":"noop","seed":5,"status":"ok","steps":8,"success":false,"suite":"libero-goal","task_id":7,"wall_time_s":0.5}"#,
    "\n",
    r#"{"episode_key":"turn_on_the_stove_init1","error":"non-finite action","instruction":"turn on the stove","policy":"noop","seed":6,"status":"error","steps":3,"success":false,"suite":"libero-goal","task_id":7,"wall_time_s":0.2}"#,
    "\n"
);

fn identity() -> RunIdentity {
    RunIdentity {
        format: results::FORMAT.into(),
        suite: "libero-goal".into(),
        policy: "noop".into(),
        seed: 7,
        max_steps: 8,
        wait_steps: 2,
        simulator: "s".into(),
        paravla: "p".into(),
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn damaged_results_are_read_or_refused_never_panicking((edits, insert, at, cut) in damage()) {
        let d = testkit::tmp("fuzz-results");
        let p = d.join("r.jsonl");
        let bytes = testkit::mutate(RESULTS.as_bytes(), &edits, &insert, at, cut);
        std::fs::write(&p, &bytes).unwrap();
        std::fs::write(
            results::identity_path(&p),
            serde_json::to_string(&identity()).unwrap(),
        )
        .unwrap();
        let named = |e: &dyn std::fmt::Display| e.to_string().contains("r.jsonl");
        match results::read(&p) {
            Ok(_) => {}
            Err(e) => prop_assert!(named(&e), "{e}"),
        }
        match report::read_results(&p) {
            Ok(_) => {}
            Err(e) => prop_assert!(named(&e), "{e}"),
        }
        match ResultsFile::open(&p, &identity()) {
            Ok(f) => prop_assert!(f.len() <= 2),
            Err(e) => {
                prop_assert!(named(&e), "{e}");
                // a refused file is left as it was
                prop_assert_eq!(std::fs::read(&p).unwrap(), bytes);
            }
        }
    }

    #[test]
    fn a_damaged_csv_is_read_or_refused((edits, insert, at, cut) in damage()) {
        let valid = b"episode_key,success,seed\nturn_on_the_stove_init0,1,5\nturn_on_the_stove_init1,0,6\n";
        let d = testkit::tmp("fuzz-csv");
        let p = d.join("r.csv");
        std::fs::write(&p, testkit::mutate(valid, &edits, &insert, at, cut)).unwrap();
        if let Err(e) = report::read_results(&p) {
            prop_assert!(e.to_string().contains("r.csv"), "{e}");
        }
    }

    #[test]
    fn a_damaged_replay_file_is_read_or_refused((edits, insert, at, cut) in damage(), per_episode in any::<bool>()) {
        let valid: &[u8] = if per_episode {
            br#"{"turn_on_the_stove_init0": [[0, 0, 0.1, 0, 0, 0, -1], [0.5, 0, 0, 0, 0, 0, 1]]}"#
        } else {
            br#"[[0, 0, 0.1, 0, 0, 0, -1], [0.5, 0, 0, 0, 0, 0, 1]]"#
        };
        let d = testkit::tmp("fuzz-replay");
        let p = d.join("actions.json");
        std::fs::write(&p, testkit::mutate(valid, &edits, &insert, at, cut)).unwrap();
        if let Err(e) = Replay::from_file(&p) {
            prop_assert!(e.to_string().contains("actions.json"), "{e}");
        }
    }

    #[test]
    fn a_damaged_instruction_set_is_read_or_refused((edits, insert, at, cut) in damage(), jsonl in any::<bool>()) {
        let valid: &[u8] = if jsonl {
            b"{\"task\": 7, \"init_state\": 0, \"instruction\": \"turn on the stove\"}\n{\"task\": 1, \"init_state\": 3, \"instruction\": \"put the bowl on the stove\", \"key\": \"b\", \"fixture_episode\": 4}\n"
        } else {
            b"task,init_state,instruction,fixture_episode,key\n7,0,turn on the stove,,\n1,3,put the bowl on the stove,4,b\n"
        };
        let tasks = sim::tasks::tasks().unwrap();
        let d = testkit::tmp("fuzz-instructions");
        let p = d.join("set.csv");
        std::fs::write(&p, testkit::mutate(valid, &edits, &insert, at, cut)).unwrap();
        match eval::episodes::from_instructions(&p, &tasks, 50) {
            Ok(eps) => prop_assert!(eps.iter().all(|e| e.task_id < 10 && e.init_state < 50)),
            Err(e) => prop_assert!(e.to_string().contains("set.csv"), "{e}"),
        }
    }

    #[test]
    fn a_damaged_starts_file_is_read_or_refused((edits, insert, at, cut) in damage()) {
        let tasks = sim::tasks::tasks().unwrap();
        let fixtures = sim::tasks::fixture_episodes().unwrap();
        let bodies: Vec<String> = fixtures[0].keys().cloned().collect();
        let valid = serde_json::to_vec(&serde_json::json!([{
            "state": tasks[7].init_states[0].to_vec(),
            "fixture_poses": fixtures[0],
            "seed": 1,
            "index": 0,
        }]))
        .unwrap();
        let d = testkit::tmp("fuzz-starts");
        let p = d.join("starts.json");
        std::fs::write(&p, testkit::mutate(&valid, &edits, &insert, at, cut)).unwrap();
        match eval::episodes::from_starts(&p, &tasks[7], &bodies) {
            Ok(eps) => prop_assert!(eps.iter().all(|e| e.start.as_ref().unwrap().state.iter().all(|v| v.is_finite()))),
            Err(e) => prop_assert!(e.to_string().contains("starts.json"), "{e}"),
        }
    }
}
