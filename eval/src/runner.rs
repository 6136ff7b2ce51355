//! The evaluation loop, LIBERO's protocol as openpi runs it: per episode, the fixture poses and
//! init state, 10 wait steps with `[0,0,0,0,0,0,-1]` (success during them is ignored), then at
//! most `max_steps` policy steps with success checked after each. Many episodes run at once in
//! a `sim::Batch`; environments that need actions are served by one batched policy call, and
//! each policy chunk is executed whole (its length is the replanning horizon).
//!
//! Results: one JSON line per finished episode, appended and flushed as it ends. A restart
//! skips the (episode, seed) pairs already in the file, and drops a partial last line left by
//! a kill, so an interrupted run completes to the same set of records.

use std::collections::{HashSet, VecDeque};
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use models::{Action, Frames, Observation, Policy};
use serde_json::json;
use sim::render::{rotate_180, Camera, Renderer};
use sim::{Batch, Scene, StepOutput, WAIT_ACTION};

use crate::episodes::Episode;
use crate::error::{file_err, Error, Result};

#[derive(Clone, Debug)]
pub struct RunConfig {
    /// Worlds stepped in parallel.
    pub envs: usize,
    /// Simulation threads (0: all cores).
    pub threads: usize,
    pub base_seed: u64,
    pub wait_steps: usize,
    pub max_steps: usize,
    pub results: PathBuf,
}

/// Per-episode seed: SplitMix64 of the base seed xor the FNV-1a hash of the episode key, so it
/// depends on nothing but (base seed, episode).
pub fn episode_seed(base: u64, key: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in key.bytes() {
        h = (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3);
    }
    let mut z = (base ^ h).wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The results file: the keys already done, then appends.
pub struct ResultsFile {
    file: File,
    path: PathBuf,
    done: HashSet<(String, u64)>,
}

impl ResultsFile {
    pub fn open(path: &Path) -> Result<ResultsFile> {
        let name = path.display().to_string();
        let mut done = HashSet::new();
        if path.exists() {
            let text = std::fs::read_to_string(path).map_err(|e| file_err(&name, e))?;
            let complete = match text.rfind('\n') {
                Some(i) => i + 1,
                None => 0,
            };
            if complete < text.len() {
                // a partial record from a killed run: drop it
                let f = OpenOptions::new()
                    .write(true)
                    .open(path)
                    .map_err(|e| file_err(&name, e))?;
                f.set_len(complete as u64).map_err(|e| file_err(&name, e))?;
            }
            for (i, line) in text[..complete].lines().enumerate() {
                if line.trim().is_empty() {
                    continue;
                }
                let v: serde_json::Value = serde_json::from_str(line)
                    .map_err(|e| file_err(&name, format!("line {}: {e}", i + 1)))?;
                let (Some(k), Some(s)) = (v["episode_key"].as_str(), v["seed"].as_u64()) else {
                    return Err(file_err(
                        &name,
                        format!("line {}: no episode_key/seed", i + 1),
                    ));
                };
                done.insert((k.to_string(), s));
            }
        }
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(|e| file_err(&name, e))?;
        Ok(ResultsFile {
            file,
            path: path.to_path_buf(),
            done,
        })
    }

    pub fn is_done(&self, key: &str, seed: u64) -> bool {
        self.done.contains(&(key.to_string(), seed))
    }

    pub fn len(&self) -> usize {
        self.done.len()
    }

    pub fn is_empty(&self) -> bool {
        self.done.is_empty()
    }

    fn append(&mut self, record: &serde_json::Value) -> Result<()> {
        let mut line = serde_json::to_string(record).expect("a JSON value serialises");
        line.push('\n');
        self.file
            .write_all(line.as_bytes())
            .and_then(|_| self.file.flush())
            .map_err(|e| file_err(self.path.display(), e))
    }
}

/// What the caller's progress display receives after each finished episode.
#[derive(Clone, Copy, Debug)]
pub struct Progress {
    pub finished: usize,
    pub total: usize,
    pub successes: usize,
}

#[derive(Clone, Debug, Default)]
pub struct RunSummary {
    pub skipped: usize,
    pub ran: usize,
    pub successes: usize,
    pub stopped: bool,
}

struct Slot {
    ep: usize,
    seed: u64,
    wait_left: usize,
    steps: usize,
    queue: VecDeque<Action>,
    last: StepOutput,
    t0: Instant,
}

/// Runs `episodes` (those not already in the results file) with `policy`.
pub fn run(
    scene: &Scene,
    policy: &mut dyn Policy,
    episodes: &[Episode],
    cfg: &RunConfig,
    stop: &AtomicBool,
    mut progress: impl FnMut(Progress),
) -> Result<RunSummary> {
    let mut results = ResultsFile::open(&cfg.results)?;
    let pending: Vec<(&Episode, u64)> = episodes
        .iter()
        .map(|e| (e, episode_seed(cfg.base_seed, &e.key)))
        .filter(|(e, s)| !results.is_done(&e.key, *s))
        .collect();
    let mut summary = RunSummary {
        skipped: episodes.len() - pending.len(),
        ..Default::default()
    };
    if pending.is_empty() {
        return Ok(summary);
    }
    let n = cfg.envs.clamp(1, pending.len());
    let first_task = scene.tasks.get(pending[0].0.task_id).ok_or_else(|| {
        Error::Invalid(format!(
            "task {} of {}",
            pending[0].0.task_id, pending[0].0.key
        ))
    })?;
    let mut batch = Batch::new(scene, first_task, n, cfg.threads)?;
    let frame_size = policy.frame_size();
    let wants_privileged = policy.privileged();
    let mut renderer = match frame_size {
        Some(s) => Some(Renderer::new(scene, s)?),
        None => None,
    };
    let policy_id = policy.id();
    let mut slots: Vec<Option<Slot>> = (0..n).map(|_| None).collect();
    let mut next = 0;
    loop {
        if stop.load(Ordering::SeqCst) {
            summary.stopped = true;
            break;
        }
        for (i, slot) in slots.iter_mut().enumerate() {
            if slot.is_none() && next < pending.len() {
                let (ep, seed) = pending[next];
                let task = scene.tasks.get(ep.task_id).ok_or_else(|| {
                    Error::Invalid(format!("episode {}: no task {}", ep.key, ep.task_id))
                })?;
                let state = task.init_states.get(ep.init_state).ok_or_else(|| {
                    Error::Invalid(format!(
                        "episode {}: no init state {}",
                        ep.key, ep.init_state
                    ))
                })?;
                let fx = scene.fixtures.get(ep.fixture_episode).ok_or_else(|| {
                    Error::Invalid(format!(
                        "episode {}: no fixture episode {}",
                        ep.key, ep.fixture_episode
                    ))
                })?;
                let last = batch.reset(i, scene, task, state, fx)?;
                policy.reset(i, &ep.key);
                *slot = Some(Slot {
                    ep: next,
                    seed,
                    wait_left: cfg.wait_steps,
                    steps: 0,
                    queue: VecDeque::new(),
                    last,
                    t0: Instant::now(),
                });
                next += 1;
            }
        }
        if slots.iter().all(Option::is_none) {
            break;
        }
        // one batched policy call for every environment that has run out of actions
        let need: Vec<usize> = (0..n)
            .filter(|&i| {
                slots[i]
                    .as_ref()
                    .is_some_and(|s| s.wait_left == 0 && s.queue.is_empty())
            })
            .collect();
        if !need.is_empty() {
            let mut obs = Vec::with_capacity(need.len());
            for &i in &need {
                let s = slots[i].as_ref().unwrap();
                let ep = pending[s.ep].0;
                let frames = match (&mut renderer, frame_size) {
                    (Some(r), Some(size)) => {
                        let w = batch.world_mut(i);
                        Some(Frames {
                            size,
                            agentview: rotate_180(&r.render(w, Camera::AgentView)?, size),
                            wrist: rotate_180(&r.render(w, Camera::EyeInHand)?, size),
                        })
                    }
                    _ => None,
                };
                obs.push(Observation {
                    env: i,
                    episode_seed: s.seed,
                    step: s.steps as u64,
                    task_id: ep.task_id,
                    instruction: ep.instruction.clone(),
                    state: s.last.obs,
                    frames,
                    privileged: wants_privileged.then(|| {
                        let w = &batch.worlds()[i];
                        let task = &scene.tasks[ep.task_id];
                        let objects = task
                            .objects
                            .iter()
                            .filter_map(|(n, o)| w.position(&o.root_body).map(|p| (n.clone(), p)));
                        let sites = task
                            .sites
                            .keys()
                            .filter_map(|n| w.position(n).map(|p| (n.clone(), p)));
                        objects.chain(sites).collect()
                    }),
                });
            }
            let chunks = policy.act(&obs).map_err(|e| Error::Policy {
                policy: policy_id.clone(),
                message: e.to_string(),
            })?;
            if chunks.len() != need.len() {
                return Err(Error::Policy {
                    policy: policy_id.clone(),
                    message: format!("{} chunks for {} observations", chunks.len(), need.len()),
                });
            }
            for (&i, c) in need.iter().zip(chunks) {
                if c.is_empty() {
                    return Err(Error::Policy {
                        policy: policy_id.clone(),
                        message: "an empty action chunk".into(),
                    });
                }
                slots[i].as_mut().unwrap().queue.extend(c);
            }
        }
        let mut actions = vec![WAIT_ACTION; n];
        let mut policy_step = vec![false; n];
        for i in 0..n {
            if let Some(s) = slots[i].as_mut() {
                if s.wait_left > 0 {
                    s.wait_left -= 1;
                } else {
                    actions[i] = s.queue.pop_front().unwrap();
                    policy_step[i] = true;
                }
                // frames for the next policy call come from this step's observation time
                if frame_size.is_some() && s.wait_left == 0 && s.queue.is_empty() {
                    batch.world_mut(i).capture_frame_state();
                }
            }
        }
        let outs = batch.step(&actions);
        for i in 0..n {
            let Some(s) = slots[i].as_mut() else { continue };
            s.last = outs[i];
            if !policy_step[i] {
                continue;
            }
            s.steps += 1;
            if outs[i].success || s.steps >= cfg.max_steps {
                let ep = pending[s.ep].0;
                let success = outs[i].success;
                results.append(&json!({
                    "episode_key": ep.key, "suite": ep.suite.name(), "task_id": ep.task_id, "seed": s.seed,
                    "success": success, "steps": s.steps, "instruction": ep.instruction, "policy": policy_id,
                    "wall_time_s": s.t0.elapsed().as_secs_f64(),
                }))?;
                summary.ran += 1;
                summary.successes += success as usize;
                slots[i] = None;
                progress(Progress {
                    finished: summary.skipped + summary.ran,
                    total: episodes.len(),
                    successes: summary.successes,
                });
            }
        }
    }
    Ok(summary)
}
