//! The open-loop action error of a policy on recorded demonstrations (`paravla demos
//! action-error`; docs/demonstrations.md). At every K-th step t of every episode the policy is
//! given that step's two frames, state and instruction, and its whole sampled chunk (before
//! temporal ensembling) is compared with the demonstrated actions a[t .. t + C]; chunk steps
//! past the episode's end are left out. On held-out demonstrations this separates how well a
//! policy fits the expert from how it does in closed loop, where its own errors compound.
//!
//! Errors are reported per action dimension in action units (mean |â − a|) and normalised by
//! the evaluated demonstrations' own action std per dimension (over every step; dimensions the
//! demonstrations hold constant left out), so that two policies scored on the same folder are
//! comparable whatever statistics they were trained with.
//! The gripper agreement is the fraction of compared steps whose gripper command has the
//! demonstrated sign (the expert's gripper is ±1).

use std::collections::BTreeMap;
use std::path::Path;

use data::demos::{self, DemoFolder, ACTION_DIM};
use policy::{Frames, Observation, Policy};

use crate::error::{file_err, Error, Result};

/// Dimensions whose demonstrated std is below this (the scripted expert never rotates on some
/// tasks) are left out of the normalised error; their |Δ| is still reported.
pub const MIN_STD: f64 = 1e-2;

pub struct Options {
    /// Query every this many steps of an episode (from step 0).
    pub every: usize,
    /// Observations per policy call.
    pub batch: usize,
    /// Flow noise: episode i's observations draw theirs from (seed + i, step).
    pub seed: u64,
    /// Only these episodes of the folder (inclusive, in index order).
    pub episodes: Option<(usize, usize)>,
}

/// Sums over compared (frame, chunk step) pairs.
#[derive(Clone, Debug, Default)]
struct Sums {
    frames: usize,
    steps: usize,
    abs: [f64; ACTION_DIM],
    executed_steps: usize,
    executed_abs: [f64; ACTION_DIM],
    gripper_agree: usize,
}

impl Sums {
    fn add(&mut self, pred: &[[f64; ACTION_DIM]], demo: &[[f64; ACTION_DIM]], execute: usize) {
        self.frames += 1;
        for (k, (p, a)) in pred.iter().zip(demo).enumerate() {
            self.steps += 1;
            for j in 0..ACTION_DIM {
                let e = (p[j] - a[j]).abs();
                self.abs[j] += e;
                if k < execute {
                    self.executed_abs[j] += e;
                }
            }
            if k < execute {
                self.executed_steps += 1;
            }
            let g = ACTION_DIM - 1;
            if (p[g] >= 0.0) == (a[g] >= 0.0) {
                self.gripper_agree += 1;
            }
        }
    }

    /// The means, normalised over `dims` by `std`.
    fn error(&self, std: &[f64; ACTION_DIM], dims: &[usize]) -> ActionError {
        let mean = |s: &[f64; ACTION_DIM], n: usize| s.map(|x| x / n.max(1) as f64);
        let abs = mean(&self.abs, self.steps);
        let executed = mean(&self.executed_abs, self.executed_steps);
        let norm = |m: &[f64; ACTION_DIM]| {
            dims.iter().map(|&j| m[j] / std[j]).sum::<f64>() / dims.len().max(1) as f64
        };
        ActionError {
            frames: self.frames,
            steps: self.steps,
            normalized: norm(&abs),
            executed_normalized: norm(&executed),
            abs,
            gripper_agreement: self.gripper_agree as f64 / self.steps.max(1) as f64,
        }
    }
}

/// One group's error (a task, or every episode).
#[derive(Clone, Debug, serde::Serialize)]
pub struct ActionError {
    /// Frames the policy was asked about, and the (frame, chunk step) pairs compared.
    pub frames: usize,
    pub steps: usize,
    /// Mean |â − a| per action dimension, action units.
    pub abs: [f64; ACTION_DIM],
    /// Mean over the normalised dimensions of abs / std, over every compared chunk step.
    pub normalized: f64,
    /// The same over the chunk steps a policy executes (the policy's execute length).
    pub executed_normalized: f64,
    pub gripper_agreement: f64,
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct TaskError {
    pub task_id: usize,
    pub instruction: String,
    pub episodes: usize,
    #[serde(flatten)]
    pub error: ActionError,
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct Report {
    pub policy: String,
    pub data: String,
    pub episodes: usize,
    pub every: usize,
    pub seed: u64,
    pub chunk: usize,
    pub execute: usize,
    /// The evaluated demonstrations' action std per dimension (the normaliser), and the
    /// dimensions it normalises (std ≥ [`MIN_STD`]).
    pub action_std: [f64; ACTION_DIM],
    pub normalized_dims: Vec<usize>,
    pub overall: ActionError,
    pub tasks: Vec<TaskError>,
}

/// Scores `policy` on the demonstrations in `dir`.
pub fn action_error(policy: &mut dyn Policy, dir: &Path, o: &Options) -> Result<Report> {
    if o.every == 0 || o.batch == 0 {
        return Err(Error::Invalid(
            "--every and --batch must be at least 1".into(),
        ));
    }
    let folder = DemoFolder::open(dir)?;
    let n = folder.episodes.len();
    let (first, last) = o.episodes.unwrap_or((0, n - 1));
    if first > last || last >= n {
        return Err(file_err(
            dir.join("index.jsonl").display(),
            format!("episodes {first}-{last} asked, the folder has 0-{}", n - 1),
        ));
    }
    let size = policy
        .frame_size()
        .ok_or_else(|| policy_err(&*policy, "reads no frames"))?;
    let execute = policy.execute_len().unwrap_or(usize::MAX);
    let pid = policy.id();

    // one read per episode; the normaliser's moments gather on the way (the errors are summed
    // in action units and divided by the std only at the end)
    let (mut sum, mut sumsq, mut count) = ([0.0; ACTION_DIM], [0.0; ACTION_DIM], 0usize);
    let mut overall = Sums::default();
    let mut tasks: BTreeMap<usize, (String, usize, Sums)> = BTreeMap::new();
    let mut chunk_len = 0;
    for (i, (file, meta)) in folder
        .episodes
        .iter()
        .enumerate()
        .take(last + 1)
        .skip(first)
    {
        let (demo, frames) = demos::read_episode(file)?;
        if demo.steps() == 0 {
            return Err(file_err(file.display(), "an episode without steps"));
        }
        if frames.size != size {
            return Err(file_err(
                file.display(),
                format!(
                    "frames are {0}×{0}, the policy reads {size}×{size}",
                    frames.size
                ),
            ));
        }
        for a in &demo.action {
            for j in 0..ACTION_DIM {
                sum[j] += a[j];
                sumsq[j] += a[j] * a[j];
            }
        }
        count += demo.steps();
        let ts: Vec<usize> = (0..demo.steps()).step_by(o.every).collect();
        let entry = tasks
            .entry(meta.task_id)
            .or_insert_with(|| (meta.instruction.clone(), 0, Sums::default()));
        entry.1 += 1;
        for batch in ts.chunks(o.batch) {
            let obs: Vec<Observation> = batch
                .iter()
                .enumerate()
                .map(|(slot, &t)| {
                    let (av, wr) = frames.at(t);
                    Observation {
                        env: slot,
                        episode_seed: o.seed + i as u64,
                        step: t as u64,
                        task_id: meta.task_id,
                        instruction: meta.instruction.clone(),
                        state: demo.state[t].map(f64::from),
                        frames: Some(Frames {
                            size,
                            agentview: av.to_vec(),
                            wrist: wr.to_vec(),
                        }),
                        privileged: None,
                    }
                })
                .collect();
            let chunks = policy
                .raw_chunks(&obs)
                .map_err(|e| policy_err(&*policy, e))?;
            if chunks.len() != obs.len() {
                return Err(policy_err(
                    &*policy,
                    format!("{} chunks for {} observations", chunks.len(), obs.len()),
                ));
            }
            for (&t, chunk) in batch.iter().zip(&chunks) {
                chunk_len = chunk_len.max(chunk.len());
                let k = chunk.len().min(demo.steps() - t);
                let demo_chunk = &demo.action[t..t + k];
                overall.add(&chunk[..k], demo_chunk, execute);
                entry.2.add(&chunk[..k], demo_chunk, execute);
            }
        }
    }
    // population std over every step of the evaluated episodes
    let n = count as f64;
    let std: [f64; ACTION_DIM] =
        std::array::from_fn(|j| (sumsq[j] / n - (sum[j] / n).powi(2)).max(0.0).sqrt());
    let dims: Vec<usize> = (0..ACTION_DIM).filter(|&j| std[j] >= MIN_STD).collect();
    Ok(Report {
        policy: pid,
        data: dir.display().to_string(),
        episodes: last + 1 - first,
        every: o.every,
        seed: o.seed,
        chunk: chunk_len,
        execute: execute.min(chunk_len),
        action_std: std,
        overall: overall.error(&std, &dims),
        tasks: tasks
            .into_iter()
            .map(|(task_id, (instruction, episodes, s))| TaskError {
                task_id,
                instruction,
                episodes,
                error: s.error(&std, &dims),
            })
            .collect(),
        normalized_dims: dims,
    })
}

fn policy_err(p: &dyn Policy, m: impl std::fmt::Display) -> Error {
    Error::Policy {
        policy: p.id(),
        message: m.to_string(),
    }
}
