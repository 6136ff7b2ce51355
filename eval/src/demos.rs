//! Demonstration recording: a policy queried every step (the scripted expert) runs LIBERO-Goal
//! episodes through the evaluator, and every successful episode is written as one
//! self-contained safetensors file (a chunk of the dataset); failures are counted, not saved.
//!
//! The format (`paravla-demos/2`) is read and written by `data::demos` (docs/demonstrations.md).
//! Step t holds the observation the policy saw and the action it took; frames are in the
//! policy's orientation (rotated 180°, as openpi and lerobot feed LIBERO policies), top row
//! first. The episode starts from the task's init state with the openpi fixture poses of
//! `fixture_episode`, after `wait_steps` steps of `[0, 0, 0, 0, 0, 0, −1]`; replaying the
//! actions from there (`paravla sim replay --demo FILE`) reproduces the episode exactly.
//! One episode per file maps directly onto LeRobot-style layouts (episode index, frame index).

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

pub use data::demos::{read_demo, Demo, DemoFrames, DemoMeta, FORMAT};
use policy::{Action, Observation, Policy, PolicyError};
use sim::{ReplayRow, Scene, World, WAIT_ACTION};

use crate::error::{file_err, Error, Result};
use crate::runner::{self, RunConfig, RunSummary};
use crate::Episode;

/// A fixture pose as the demonstration format stores it (the data crate knows no simulator).
fn demo_pose(p: &sim::tasks::BodyPose) -> data::demos::Pose {
    data::demos::Pose {
        pos: p.pos,
        quat_wxyz: p.quat_wxyz,
    }
}

fn body_pose(p: &data::demos::Pose) -> sim::tasks::BodyPose {
    sim::tasks::BodyPose {
        pos: p.pos,
        quat_wxyz: p.quat_wxyz,
    }
}

#[derive(Default)]
struct Buffer {
    key: String,
    agentview: Vec<u8>,
    wrist: Vec<u8>,
    state: Vec<f32>,
    action: Vec<f64>,
    /// What was sent, with `action_noise` (the labels stay in `action`).
    executed: Vec<f64>,
    steps: usize,
}

/// Counter stream of the executed-action noise ("DART").
const NOISE_STREAM: u64 = 0x4441_5254;

/// The expert's action `a` with N(0, σ²) added to its six end-effector dimensions (the gripper
/// left as it is), each draw keyed by (episode seed, step, dimension), clipped to the action
/// range [-1, 1]: DART's perturbed rollouts (Laskey et al., 2017), whose states the expert's
/// labels then cover.
pub fn noisy_action(a: &Action, sigma: f64, episode_seed: u64, step: u64) -> Action {
    let mut out = *a;
    for (k, v) in out.iter_mut().enumerate().take(6) {
        let z = sim::sample::keyed_normal([NOISE_STREAM, episode_seed, step, k as u64]);
        *v = (*v + sigma * z).clamp(-1.0, 1.0);
    }
    out
}

/// Wraps a policy, keeping every step's observation and action per environment slot; a slot's
/// episode is written to `partial/` when it ends, before the runner records its result.
pub struct DemoRecorder<'a> {
    inner: &'a mut dyn Policy,
    size: usize,
    dir: PathBuf,
    episodes: HashMap<String, Episode>,
    wait_steps: usize,
    slots: HashMap<usize, Buffer>,
    error: Option<String>,
    /// σ of the noise on the executed actions (0: the expert's own actions are executed).
    action_noise: f64,
}

impl DemoRecorder<'_> {
    fn flush(&mut self, env: usize) -> Result<()> {
        if let Some(b) = self.slots.remove(&env) {
            if b.steps > 0 {
                let ep = &self.episodes[&b.key];
                let path = self
                    .dir
                    .join("partial")
                    .join(format!("{}.safetensors", b.key));
                let meta = DemoMeta {
                    key: ep.key.clone(),
                    task_id: ep.task_id,
                    instruction: ep.instruction.clone(),
                    init_state: ep.init_state,
                    fixture_episode: ep.fixture_episode,
                    wait_steps: self.wait_steps,
                    start: ep.start.as_ref().map(|s| data::demos::StartRef {
                        file: s.file.clone(),
                        index: s.index,
                    }),
                    action_noise: (self.action_noise > 0.0).then_some(self.action_noise),
                };
                let start = ep.start.as_ref().map(|s| data::demos::StartState {
                    state: s.state.to_vec(),
                    fixture_poses: s
                        .fixtures
                        .iter()
                        .map(|(k, p)| (k.clone(), demo_pose(p)))
                        .collect(),
                });
                let frames = DemoFrames {
                    size: self.size,
                    agentview: b.agentview,
                    wrist: b.wrist,
                };
                data::demos::write_episode(
                    &path,
                    &meta,
                    &frames,
                    &b.state,
                    &b.action,
                    (self.action_noise > 0.0).then_some(&b.executed[..]),
                    start.as_ref(),
                )?;
            }
        }
        Ok(())
    }
}

impl Policy for DemoRecorder<'_> {
    fn id(&self) -> String {
        self.inner.id()
    }
    fn identity(&self) -> String {
        let noise = if self.action_noise > 0.0 {
            format!(", executed actions with noise σ = {}", self.action_noise)
        } else {
            String::new()
        };
        format!(
            "{} recording demonstrations at {}px{noise}",
            self.inner.identity(),
            self.size
        )
    }
    fn frame_size(&self) -> Option<usize> {
        Some(self.size)
    }
    fn privileged(&self) -> bool {
        self.inner.privileged()
    }
    fn episode_end(&mut self, env: usize) -> std::result::Result<(), PolicyError> {
        self.flush(env).map_err(|e| PolicyError(e.to_string()))
    }
    fn reset(&mut self, env: usize, key: &str) {
        if let Err(e) = self.flush(env) {
            self.error.get_or_insert(e.to_string());
        }
        self.slots.insert(
            env,
            Buffer {
                key: key.to_string(),
                ..Default::default()
            },
        );
        self.inner.reset(env, key);
    }
    fn act(&mut self, obs: &[Observation]) -> std::result::Result<Vec<Vec<Action>>, PolicyError> {
        if let Some(e) = &self.error {
            return Err(PolicyError(e.clone()));
        }
        let mut chunks = self.inner.act(obs)?;
        for (o, c) in obs.iter().zip(chunks.iter_mut()) {
            if c.len() != 1 {
                return Err(PolicyError(format!(
                    "demonstrations need a policy queried every step; {} returned {} actions",
                    self.inner.id(),
                    c.len()
                )));
            }
            let f = o
                .frames
                .as_ref()
                .ok_or_else(|| PolicyError("no frames in the observation".into()))?;
            let b = self.slots.entry(o.env).or_default();
            b.agentview.extend_from_slice(&f.agentview);
            b.wrist.extend_from_slice(&f.wrist);
            b.state.extend(o.state.iter().map(|v| *v as f32));
            b.action.extend_from_slice(&c[0]);
            if self.action_noise > 0.0 {
                c[0] = noisy_action(&c[0], self.action_noise, o.episode_seed, o.step);
                b.executed.extend_from_slice(&c[0]);
            }
            b.steps += 1;
        }
        Ok(chunks)
    }
}

#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct TaskCount {
    pub attempted: usize,
    pub saved: usize,
    pub failed: usize,
}

pub struct DemoSummary {
    pub run: RunSummary,
    pub per_task: BTreeMap<usize, TaskCount>,
}

/// Records `episodes` with `policy` into `dir` (resumes: finished episodes are kept); with
/// `action_noise` σ > 0 the robot executes each action with [`noisy_action`]'s noise while the
/// policy's own action is kept as the label (version 3 files).
#[allow(clippy::too_many_arguments)]
pub fn record(
    scene: &Scene,
    policy: &mut dyn Policy,
    episodes: &[Episode],
    dir: &Path,
    size: usize,
    action_noise: f64,
    cfg: &RunConfig,
    stop: &AtomicBool,
    progress: impl FnMut(runner::Progress),
) -> Result<DemoSummary> {
    for sub in ["partial", "episodes"] {
        std::fs::create_dir_all(dir.join(sub)).map_err(|e| file_err(dir.join(sub).display(), e))?;
    }
    let policy_id = policy.id();
    let mut rec = DemoRecorder {
        inner: policy,
        size,
        dir: dir.to_path_buf(),
        episodes: episodes
            .iter()
            .map(|e| (e.key.clone(), e.clone()))
            .collect(),
        wait_steps: cfg.wait_steps,
        slots: HashMap::new(),
        error: None,
        action_noise,
    };
    let cfg = RunConfig {
        results: dir.join("results.jsonl"),
        patch: None,
        ..cfg.clone()
    };
    forget_unsaved(&cfg.results, dir)?;
    let run = runner::run(scene, &mut rec, episodes, &cfg, stop, progress)?;
    let slots: Vec<usize> = rec.slots.keys().copied().collect();
    for env in slots {
        rec.flush(env)?;
    }
    if let Some(e) = rec.error {
        return Err(Error::Invalid(e));
    }
    // keep successes, drop failures; the results file is the record of what was attempted
    let results = crate::results::read(&cfg.results)?;
    let by_key: HashMap<&str, &Episode> = episodes.iter().map(|e| (e.key.as_str(), e)).collect();
    let mut per_task: BTreeMap<usize, TaskCount> = BTreeMap::new();
    let mut index = Vec::new();
    for r in &results {
        let Some(ep) = by_key.get(r.episode_key.as_str()) else {
            continue;
        };
        let c = per_task.entry(ep.task_id).or_default();
        c.attempted += 1;
        let name = format!("{}.safetensors", r.episode_key);
        let (partial, saved) = (
            dir.join("partial").join(&name),
            dir.join("episodes").join(&name),
        );
        if r.success {
            if partial.exists() {
                std::fs::rename(&partial, &saved).map_err(|e| file_err(saved.display(), e))?;
            }
            if saved.exists() {
                c.saved += 1;
                let mut line = serde_json::json!({
                    "file": format!("episodes/{name}"), "key": r.episode_key, "task_id": ep.task_id,
                    "instruction": ep.instruction, "init_state": ep.init_state,
                    "fixture_episode": ep.fixture_episode,
                });
                if let Some(s) = &ep.start {
                    line["start_file"] = s.file.clone().into();
                    line["start_index"] = s.index.into();
                }
                if action_noise > 0.0 {
                    line["action_noise"] = action_noise.into();
                }
                index.push(line);
            }
        } else {
            c.failed += 1;
            let _ = std::fs::remove_file(&partial);
        }
    }
    // nothing left in partial/ once every attempted episode is sorted
    let _ = std::fs::remove_dir(dir.join("partial"));
    let mut lines = String::new();
    for l in &index {
        lines.push_str(&l.to_string());
        lines.push('\n');
    }
    let ip = dir.join("index.jsonl");
    std::fs::write(&ip, lines).map_err(|e| file_err(ip.display(), e))?;
    let meta = serde_json::json!({
        "format": if action_noise > 0.0 { data::demos::FORMAT_EXECUTED } else { FORMAT },
        "action_noise": action_noise,
        "policy": policy_id,
        "image_size": size,
        // how the frames were made (docs/sim.md, "Render modes"): `fast` frames are not
        // robosuite's (26.5–27.4 dB PSNR from them at 98²)
        "render_mode": cfg.render_mode.name(),
        "cameras": ["agentview", "wrist"],
        "orientation": "policy view: rendered frames rotated 180° (openpi/lerobot), top row first",
        "state": "eef_pos(3), axis_angle(3), gripper_qpos(2)",
        "action": "delta eef [dx, dy, dz, rx, ry, rz] in [-1, 1], gripper (< 0 opens)",
        "control_hz": 20,
        "wait_steps": cfg.wait_steps,
        "per_task": per_task,
    });
    let mp = dir.join("meta.json");
    std::fs::write(
        &mp,
        serde_json::to_string_pretty(&meta).expect("json") + "\n",
    )
    .map_err(|e| file_err(mp.display(), e))?;
    Ok(DemoSummary { run, per_task })
}

/// Drops from a recording's results file the successes whose episode file is in neither
/// `partial/` nor `episodes/`, so that the run records them again: results that a build before
/// [`Policy::episode_end`] wrote for episodes whose frames were still in memory when the process
/// died (a render-thread crash, a kill). Says how many on stderr.
fn forget_unsaved(results: &Path, dir: &Path) -> Result<()> {
    if !results.exists() {
        return Ok(());
    }
    let text = std::fs::read_to_string(results).map_err(|e| file_err(results.display(), e))?;
    let mut kept = String::new();
    let mut lost = Vec::new();
    for line in text.lines() {
        let r: crate::results::EpisodeRecord = match serde_json::from_str(line) {
            Ok(r) => r,
            // anything else (a torn last line) is the results file's own business
            Err(_) => {
                kept.push_str(line);
                kept.push('\n');
                continue;
            }
        };
        let name = format!("{}.safetensors", r.episode_key);
        if r.success
            && !dir.join("partial").join(&name).exists()
            && !dir.join("episodes").join(&name).exists()
        {
            lost.push(r.episode_key);
        } else {
            kept.push_str(line);
            kept.push('\n');
        }
    }
    if !lost.is_empty() {
        eprintln!(
            "{}: {} successful episodes have no saved file ({}); recording them again",
            results.display(),
            lost.len(),
            lost.join(", ")
        );
        let tmp = results.with_extension("jsonl.tmp");
        std::fs::write(&tmp, kept).map_err(|e| file_err(tmp.display(), e))?;
        std::fs::rename(&tmp, results).map_err(|e| file_err(results.display(), e))?;
    }
    Ok(())
}

/// A demonstration replayed from its start: every row, the largest difference between a
/// replayed 8-d state and the recorded one, and the success.
pub struct DemoReplay {
    pub demo: Demo,
    pub task_name: String,
    /// The reset, the wait steps, then one row per recorded action.
    pub rows: Vec<ReplayRow>,
    pub max_state_err: f64,
    pub success: bool,
    /// Policy step (1-based) of the first success.
    pub first_success: Option<usize>,
}

impl DemoReplay {
    /// A replay is exact when it reproduces every recorded state and the success.
    pub fn is_exact(&self) -> bool {
        self.success && self.max_state_err == 0.0
    }
}

/// Replays a recorded demonstration from its init state, fixture poses and wait steps,
/// comparing each step's 8-d state (as f32, as recorded) with the recording.
pub fn replay(scene: &Scene, path: &Path) -> Result<DemoReplay> {
    let demo = read_demo(path)?;
    let (task, state, fixtures) = match &demo.start {
        // a sampled start: the state and fixture poses the file keeps
        Some(s) => {
            let task = scene.tasks.get(demo.meta.task_id).ok_or_else(|| {
                file_err(path.display(), format!("no task {}", demo.meta.task_id))
            })?;
            let state: [f64; sim::tasks::STATE_LEN] =
                s.state.as_slice().try_into().map_err(|_| {
                    file_err(
                        path.display(),
                        format!("start_state has {} numbers, not 79", s.state.len()),
                    )
                })?;
            let fixtures: sim::tasks::FixturePoses = s
                .fixture_poses
                .iter()
                .map(|(k, p)| (k.clone(), body_pose(p)))
                .collect();
            (task, state, fixtures)
        }
        None => {
            let st = scene
                .episode_start(
                    demo.meta.task_id,
                    demo.meta.init_state,
                    demo.meta.fixture_episode,
                )
                .map_err(|e| file_err(path.display(), e))?;
            (st.task, *st.state, st.fixtures.clone())
        }
    };
    let mut w = World::new(scene, task)?;
    let mut out = w.reset(scene, task, &state, &fixtures)?;
    let mut rows = vec![w.row(&out)];
    for _ in 0..demo.meta.wait_steps {
        out = w.step(&WAIT_ACTION);
        rows.push(w.row(&out));
    }
    let mut max_state_err = 0f64;
    let mut first_success = None;
    for t in 0..demo.steps() {
        let act = demo.executed_action(t);
        for k in 0..8 {
            max_state_err =
                max_state_err.max((out.obs[k] as f32 as f64 - demo.state[t][k] as f64).abs());
        }
        out = w.step(act);
        rows.push(w.row(&out));
        if let Some(warning) = out.warning {
            return Err(file_err(
                path.display(),
                format!("replaying policy step {t}: {warning}"),
            ));
        }
        if out.success && first_success.is_none() {
            first_success = Some(t + 1);
        }
    }
    Ok(DemoReplay {
        task_name: task.name.clone(),
        demo,
        rows,
        max_state_err,
        success: out.success,
        first_success,
    })
}
