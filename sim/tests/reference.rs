//! The simulator against robosuite/LIBERO ground truth on MuJoCo 3.17
//! (../shared/libero/reference, see its README): trajectories replayed from their init state and
//! fixture poses must match robosuite's states and 8-d observations to 1e-5 on every row, and
//! its success flags exactly; every predicate case must give LIBERO's answer.

use std::sync::OnceLock;

use crate::common;
use common::{f64s, fixtures, shared};

use safetensors::SafeTensors;
use sim::tasks::STATE_LEN;
use sim::{Scene, World};

fn scene() -> &'static Scene {
    static S: OnceLock<Scene> = OnceLock::new();
    S.get_or_init(common::load_scene)
}

fn u8s(st: &SafeTensors, name: &str) -> Vec<u8> {
    st.tensor(name).unwrap().data().to_vec()
}

fn i64s(st: &SafeTensors, name: &str) -> Vec<i64> {
    st.tensor(name)
        .unwrap()
        .data()
        .chunks_exact(8)
        .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

struct Replay {
    state_err: f64,
    qpos_err: f64,
    obs_err: f64,
    worst_row: usize,
    success_mismatch: Vec<usize>,
    rows: usize,
}

fn replay(file: &str) -> Replay {
    replay_rows(file, usize::MAX)
}

/// Replays the first `max_rows` actions (all of them for usize::MAX).
fn replay_rows(file: &str, max_rows: usize) -> Replay {
    let bytes = std::fs::read(shared().join("libero/reference").join(file)).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let side: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(
            shared()
                .join("libero/reference")
                .join(file.replace(".safetensors", ".json")),
        )
        .unwrap(),
    )
    .unwrap();
    let task = &scene().tasks[side["task_id"].as_u64().unwrap() as usize];
    let states = f64s(&st, "states");
    let obs8 = f64s(&st, "obs8");
    let actions = f64s(&st, "actions");
    let ashape = [actions.len() / 7];
    let init = f64s(&st, "init_state");
    let success = u8s(&st, "success");
    let fx = fixtures(
        &f64s(&st, "fixture_body_pos"),
        &f64s(&st, "fixture_body_quat_wxyz"),
    );
    let mut w = World::new(scene(), task).unwrap();
    let init: [f64; STATE_LEN] = init.try_into().unwrap();
    let first = w.reset(scene(), task, &init, &fx).unwrap();
    let mut r = Replay {
        state_err: 0.0,
        qpos_err: 0.0,
        obs_err: 0.0,
        worst_row: 0,
        success_mismatch: vec![],
        rows: ashape[0] + 1,
    };
    let mut check = |row: usize, state: &[f64; STATE_LEN], obs: &[f64; 8], ok: bool| {
        let se = state
            .iter()
            .zip(&states[row * STATE_LEN..(row + 1) * STATE_LEN])
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        let oe = obs
            .iter()
            .zip(&obs8[row * 8..(row + 1) * 8])
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        let qe = state[1..42]
            .iter()
            .zip(&states[row * STATE_LEN + 1..row * STATE_LEN + 42])
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        r.qpos_err = r.qpos_err.max(qe);
        if se.max(oe) > r.state_err.max(r.obs_err) {
            r.worst_row = row;
        }
        r.state_err = r.state_err.max(se);
        r.obs_err = r.obs_err.max(oe);
        if ok != (success[row] == 1) {
            r.success_mismatch.push(row);
        }
    };
    check(0, &w.state(), &first.obs, first.success);
    for j in 0..ashape[0].min(max_rows) {
        let a: [f64; 7] = actions[j * 7..j * 7 + 7].try_into().unwrap();
        let out = w.step(&a);
        check(j + 1, &w.state(), &out.obs, out.success);
    }
    r
}

fn assert_replay(file: &str, state_tol: f64, obs_tol: f64) {
    let r = replay(file);
    eprintln!("{file}: {} rows, max |state err| {:.2e} (qpos {:.2e}), max |obs8 err| {:.2e} (worst row {}), success mismatches {:?}", r.rows, r.state_err, r.qpos_err, r.obs_err, r.worst_row, r.success_mismatch);
    assert!(
        r.success_mismatch.is_empty(),
        "{file}: success differs at rows {:?}",
        r.success_mismatch
    );
    assert!(
        r.state_err <= state_tol,
        "{file}: state err {:.3e} > {state_tol:.0e} (worst row {})",
        r.state_err,
        r.worst_row
    );
    assert!(
        r.obs_err <= obs_tol,
        "{file}: obs8 err {:.3e} > {obs_tol:.0e}",
        r.obs_err
    );
}

#[test]
fn random_action_trajectories_match_robosuite() {
    for t in [0, 3, 6] {
        for i in [0, 7] {
            assert_replay(&format!("traj_task{t}_init{i}.safetensors"), 1e-5, 1e-5);
        }
    }
}

#[test]
fn drop_episodes_match_robosuite() {
    assert_replay(
        "scripted_task6_cheese_drop_into_bowl.safetensors",
        1e-5,
        1e-5,
    );
    assert_replay(
        "scripted_task3_bowl_drop_into_open_top_drawer.safetensors",
        1e-5,
        1e-5,
    );
}

/// Contact-rich: identical to 1e-14 until the fingers close on the cheese (row 48); from then on
/// round-off differences in the controller's matrix inverses (LAPACK vs nalgebra, ~1e-13 Nm) are
/// amplified by the grasp contacts. The README's independent NumPy replica deviates by 3.6e-3
/// there too; the qpos bound here is of that order (velocities spike during the grasp and are
/// not bounded), observations stay within 1e-5 and every success flag must agree.
#[test]
fn arm_pick_place_episode_matches_robosuite() {
    let file = "scripted_task6_arm_pick_place_cheese_into_bowl.safetensors";
    let r = replay(file);
    eprintln!(
        "{file}: qpos err {:.2e}, state err {:.2e}, obs8 err {:.2e}",
        r.qpos_err, r.state_err, r.obs_err
    );
    assert!(
        r.success_mismatch.is_empty(),
        "success differs at rows {:?}",
        r.success_mismatch
    );
    assert!(r.qpos_err <= 5e-3, "qpos err {:.3e}", r.qpos_err);
    assert!(r.obs_err <= 1e-5, "obs8 err {:.3e}", r.obs_err);
    // before the grasp the replay is exact
    let pre = replay_rows(file, 48);
    assert!(
        pre.state_err <= 1e-10,
        "pre-grasp state err {:.3e}",
        pre.state_err
    );
}

#[test]
fn every_predicate_case_gives_liberos_answer() {
    let bytes = std::fs::read(shared().join("libero/reference/predicates.safetensors")).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let states = f64s(&st, "states");
    let want = u8s(&st, "check_success");
    let tasks = i64s(&st, "task_id");
    let fpos = f64s(&st, "fixture_body_pos");
    let fquat = f64s(&st, "fixture_body_quat_wxyz");
    let mut wrong = vec![];
    for i in 0..want.len() {
        let task = &scene().tasks[tasks[i] as usize];
        let mut w = World::new(scene(), task).unwrap();
        let s: [f64; STATE_LEN] = states[i * STATE_LEN..(i + 1) * STATE_LEN]
            .try_into()
            .unwrap();
        let got = w
            .success_of(
                &s,
                &fixtures(&fpos[9 * i..9 * i + 9], &fquat[12 * i..12 * i + 12]),
            )
            .unwrap();
        if got != (want[i] == 1) {
            wrong.push((i, tasks[i], want[i]));
        }
    }
    assert!(
        wrong.is_empty(),
        "cases (index, task, LIBERO's answer) that differ: {wrong:?}"
    );
    assert_eq!(want.len(), 80);
    assert_eq!(want.iter().filter(|&&v| v == 1).count(), 40);
}

#[test]
fn captured_frame_configuration_is_robosutes_observation_time() {
    // robosuite renders observations after substep 24 with the kinematics of the qpos after
    // substep 23; the reference records that qpos for every step.
    let file = "traj_task3_init7.safetensors";
    let bytes = std::fs::read(shared().join("libero/reference").join(file)).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let task = &scene().tasks[3];
    let q23 = f64s(&st, "qpos_after_substep23");
    let actions = f64s(&st, "actions");
    let ashape = [actions.len() / 7];
    let init = f64s(&st, "init_state");
    let fx = fixtures(
        &f64s(&st, "fixture_body_pos"),
        &f64s(&st, "fixture_body_quat_wxyz"),
    );
    let mut w = World::new(scene(), task).unwrap();
    w.reset(scene(), task, &init.try_into().unwrap(), &fx)
        .unwrap();
    let mut worst: f64 = 0.0;
    for j in 0..ashape[0] {
        w.capture_frame_state();
        w.step(&actions[j * 7..j * 7 + 7].try_into().unwrap());
        let snap = w.frame_qpos().expect("captured");
        worst = snap
            .iter()
            .zip(&q23[j * 41..(j + 1) * 41])
            .map(|(a, b)| (a - b).abs())
            .fold(worst, f64::max);
    }
    assert!(
        worst < 1e-6,
        "captured qpos differs from qpos_after_substep23 by {worst:e}"
    );
    // without a request nothing is kept
    w.step(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]);
    assert!(w.frame_qpos().is_none());
}
