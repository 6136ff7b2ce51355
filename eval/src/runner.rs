//! The evaluation loop, LIBERO's protocol as openpi runs it: per episode, the fixture poses and
//! init state, 10 wait steps with `[0,0,0,0,0,0,-1]` (success during them is ignored), then at
//! most `max_steps` policy steps with success checked after each. Many episodes run at once in
//! a `sim::Batch`; environments that need actions are served by one batched policy call, and
//! each policy chunk is executed whole (its length is the replanning horizon).
//!
//! What the policy sees is assembled on the simulator side ([`sim::Observer`]); results go to
//! a [`ResultsFile`], one record per finished episode, so a restart resumes. An episode whose
//! policy returns a non-finite action, or whose simulated state becomes non-finite, ends as an
//! `error` record (not a failure) and the run goes on.

use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use policy::{Action, Frames, Observation, Policy};
use sim::observe::RenderConfig;
use sim::render::RenderMode;
use sim::{Batch, Observer, Scene, StepOutput, WAIT_ACTION};

use crate::episodes::Episode;
use crate::error::{Error, Result};
use crate::results::{EpisodeRecord, ResultsFile, RunIdentity, Status, FORMAT};
use crate::trace::EpisodeTrace;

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
    /// Closed-loop activation patching (docs/probes.md): every policy call also runs the
    /// episode's task's canonical instruction on the same observation and patches that run's
    /// state at this point into the episode's run ([`Policy::act_patched`]).
    pub patch: Option<String>,
    /// How frames are rendered ([`sim::render::RenderMode`]); render threads follow `threads`.
    pub render_mode: RenderMode,
    /// Each finished episode's trace (actions, states, the frames of each policy call) into
    /// `DIR/<episode key>/` ([`crate::trace`]).
    pub trace: Option<PathBuf>,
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
    /// Episodes finished now, errors included.
    pub ran: usize,
    pub successes: usize,
    /// Episodes of this run that ended as error records.
    pub errors: usize,
    pub stopped: bool,
}

/// The identity of a run of `policy` over `episodes` (what its results file records).
pub fn identity(policy: &dyn Policy, episodes: &[Episode], cfg: &RunConfig) -> RunIdentity {
    let mut suites: Vec<&str> = episodes.iter().map(|e| e.suite.name()).collect();
    suites.sort();
    suites.dedup();
    RunIdentity {
        format: FORMAT.into(),
        suite: suites.join("+"),
        policy: match &cfg.patch {
            None => policy.identity(),
            Some(p) => format!(
                "{} patched at {p} from the canonical instruction",
                policy.identity()
            ),
        },
        seed: cfg.base_seed,
        max_steps: cfg.max_steps,
        wait_steps: cfg.wait_steps,
        // the fast mode with MSAA makes robosuite's frames (docs/sim.md, "Render modes"); frames
        // without MSAA are another simulator's
        simulator: match cfg.render_mode {
            RenderMode::Fast { msaa: false } => format!("{}; frames without MSAA", sim::SIMULATOR),
            _ => sim::SIMULATOR.into(),
        },
        paravla: env!("CARGO_PKG_VERSION").into(),
    }
}

/// Why an action cannot be executed, if it cannot.
fn non_finite(chunk: &[Action]) -> Option<String> {
    chunk.iter().enumerate().find_map(|(k, a)| {
        a.iter().position(|v| !v.is_finite()).map(|j| {
            format!(
                "non-finite action: chunk step {k}, dimension {j} is {}",
                a[j]
            )
        })
    })
}

struct Slot {
    ep: usize,
    seed: u64,
    wait_left: usize,
    steps: usize,
    queue: VecDeque<Action>,
    last: StepOutput,
    t0: Instant,
    trace: Option<EpisodeTrace>,
}

/// Where `ep` starts: its explicit start, else its task's init state with the fixture poses
/// of its fixture episode.
pub fn episode_start<'a>(
    scene: &'a Scene,
    ep: &'a Episode,
) -> Result<sim::scene::EpisodeStart<'a>> {
    match &ep.start {
        Some(s) => Ok(sim::scene::EpisodeStart {
            task: scene.tasks.get(ep.task_id).ok_or_else(|| {
                Error::Invalid(format!("episode {}: no task {}", ep.key, ep.task_id))
            })?,
            state: &s.state,
            fixtures: &s.fixtures,
        }),
        None => scene
            .episode_start(ep.task_id, ep.init_state, ep.fixture_episode)
            .map_err(|e| Error::Invalid(format!("episode {}: {e}", ep.key))),
    }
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
    let mut results = ResultsFile::open(&cfg.results, &identity(policy, episodes, cfg))?;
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
    let start = |ep| episode_start(scene, ep);
    let mut batch = Batch::new(scene, start(pending[0].0)?.task, n, cfg.threads)?;
    let mut observer = Observer::with_render(
        scene,
        policy.frame_size(),
        policy.privileged(),
        RenderConfig {
            mode: cfg.render_mode,
            threads: cfg.threads,
        },
    )?;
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
                let st = start(ep)?;
                let last = batch.reset(i, scene, st.task, st.state, st.fixtures)?;
                policy.reset(i, &ep.key);
                *slot = Some(Slot {
                    ep: next,
                    seed,
                    wait_left: cfg.wait_steps,
                    steps: 0,
                    queue: VecDeque::new(),
                    last,
                    t0: Instant::now(),
                    trace: cfg.trace.as_ref().map(|_| EpisodeTrace::default()),
                });
                next += 1;
            }
        }
        if slots.iter().all(Option::is_none) {
            break;
        }
        // episodes that cannot go on: (slot, why), recorded as errors below
        let mut errored: Vec<Option<String>> = vec![None; n];
        // one batched policy call for every environment that has run out of actions
        let need: Vec<usize> = (0..n)
            .filter(|&i| {
                slots[i]
                    .as_ref()
                    .is_some_and(|s| s.wait_left == 0 && s.queue.is_empty())
            })
            .collect();
        if !need.is_empty() {
            let tasks: Vec<&sim::Task> = need
                .iter()
                .map(|&i| &scene.tasks[pending[slots[i].as_ref().unwrap().ep].0.task_id])
                .collect();
            let states: Vec<_> = need
                .iter()
                .map(|&i| slots[i].as_ref().unwrap().last.obs)
                .collect();
            let seen = observer.observe_many(&mut batch.worlds_mut(&need), &tasks, &states)?;
            let mut obs = Vec::with_capacity(need.len());
            for (&i, seen) in need.iter().zip(seen) {
                let s = slots[i].as_mut().unwrap();
                let ep = pending[s.ep].0;
                obs.push(Observation {
                    env: i,
                    episode_seed: s.seed,
                    step: s.steps as u64,
                    task_id: ep.task_id,
                    instruction: ep.instruction.clone(),
                    state: seen.state,
                    frames: seen.frames.map(|f| Frames {
                        size: f.size,
                        agentview: f.agentview,
                        wrist: f.wrist,
                    }),
                    privileged: seen.privileged,
                });
                if let Some(t) = s.trace.as_mut() {
                    let o = obs.last().unwrap();
                    t.call(s.steps, o.frames.as_ref());
                }
            }
            let chunks = match &cfg.patch {
                None => policy.act_each(&obs),
                Some(point) => {
                    let sources: Vec<String> = obs
                        .iter()
                        .map(|o| scene.tasks[o.task_id].language.clone())
                        .collect();
                    policy
                        .act_patched(&obs, &sources, point)
                        .map(|c| c.into_iter().map(Ok).collect())
                }
            }
            .map_err(|e| Error::Policy {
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
                let c = match c {
                    Ok(c) => c,
                    Err(e) => {
                        errored[i] = Some(format!("policy: {e}"));
                        continue;
                    }
                };
                if c.is_empty() {
                    return Err(Error::Policy {
                        policy: policy_id.clone(),
                        message: "an empty action chunk".into(),
                    });
                }
                if let Some(why) = non_finite(&c) {
                    errored[i] = Some(why);
                    continue;
                }
                slots[i].as_mut().unwrap().queue.extend(c);
            }
        }
        let mut actions = vec![WAIT_ACTION; n];
        let mut policy_step = vec![false; n];
        for i in 0..n {
            if errored[i].is_some() {
                continue;
            }
            if let Some(s) = slots[i].as_mut() {
                if s.wait_left > 0 {
                    s.wait_left -= 1;
                } else {
                    actions[i] = s.queue.pop_front().unwrap();
                    policy_step[i] = true;
                }
                if let Some(t) = s.trace.as_mut() {
                    t.action(&actions[i]);
                }
                // the next policy call reads this step's observation
                if s.wait_left == 0 && s.queue.is_empty() {
                    observer.before_step(batch.world_mut(i));
                }
            }
        }
        let outs = batch.step(&actions);
        for i in 0..n {
            let Some(s) = slots[i].as_mut() else { continue };
            if errored[i].is_none() {
                s.last = outs[i];
                if let Some(w) = s.last.warning {
                    errored[i] = Some(w.to_string());
                } else if s.last.obs.iter().any(|v| !v.is_finite()) {
                    errored[i] = Some(format!(
                        "the simulated state became non-finite (observation {:?})",
                        s.last.obs
                    ));
                }
            }
            let error = errored[i].take();
            if error.is_none() && !policy_step[i] {
                continue;
            }
            if error.is_none() {
                s.steps += 1;
                if let Some(t) = s.trace.as_mut() {
                    t.state(&s.last.obs);
                }
            }
            let success = error.is_none() && outs[i].success;
            if error.is_some() || success || s.steps >= cfg.max_steps {
                let ep = pending[s.ep].0;
                let record = EpisodeRecord {
                    episode_key: ep.key.clone(),
                    status: if error.is_some() {
                        Status::Error
                    } else {
                        Status::Ok
                    },
                    error: error.clone(),
                    instruction: ep.instruction.clone(),
                    policy: policy_id.clone(),
                    seed: s.seed,
                    steps: s.steps,
                    success,
                    suite: ep.suite.name().to_string(),
                    task_id: ep.task_id,
                    wall_time_s: s.t0.elapsed().as_secs_f64(),
                };
                // the episode's data first (the recorder's file, the trace), then its result:
                // a run stopped in between reruns the episode rather than losing its data
                policy.episode_end(i).map_err(|e| Error::Policy {
                    policy: policy_id.clone(),
                    message: e.to_string(),
                })?;
                if let (Some(t), Some(dir)) = (&s.trace, &cfg.trace) {
                    t.write(dir, ep, &record, cfg.wait_steps)?;
                }
                results.append(&record)?;
                if let Some(why) = &error {
                    eprintln!(
                        "episode {} (seed {}): error at step {}: {why}",
                        ep.key, s.seed, s.steps
                    );
                    summary.errors += 1;
                }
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
