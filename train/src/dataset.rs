//! Training samples from demonstration folders (docs/demonstrations.md) or LeRobot v2.x
//! datasets (`data::lerobot`): every step t of every
//! episode is a sample — its frames, state and instruction, and the action chunk
//! `a[t .. t + C]` with the steps past the episode's end padded (a copy of the last action,
//! flagged as padding, as lerobot's `action_is_pad`). Normalisation statistics (mean and std per
//! dimension, over every step) come from the training data.

use std::path::{Path, PathBuf};

use std::sync::Arc;

use data::demos::{self, DemoFolder, DemoFrames, ACTION_DIM, STATE_DIM};
use data::lerobot::LeRobotDataset;
use models::paravla::{Normalization, Quantiles};

use crate::error::{invalid, Result};

/// Where an episode's frames are.
pub enum Source {
    Demo(PathBuf),
    LeRobot(Arc<LeRobotDataset>, usize),
}

pub struct Episode {
    pub source: Source,
    pub instruction: String,
    pub state: Vec<[f32; STATE_DIM]>,
    pub action: Vec<[f64; ACTION_DIM]>,
}

impl Episode {
    /// Both cameras' frames, decoded.
    pub fn frames(&self) -> Result<DemoFrames> {
        Ok(match &self.source {
            Source::Demo(f) => demos::read_frames(f)?,
            Source::LeRobot(d, i) => d.frames(*i)?,
        })
    }

    /// The file or dataset episode, for messages.
    pub fn name(&self) -> String {
        match &self.source {
            Source::Demo(f) => f.display().to_string(),
            Source::LeRobot(d, i) => format!("{} episode {i}", d.root.display()),
        }
    }
}

pub struct Dataset {
    pub source: PathBuf,
    pub episodes: Vec<Episode>,
    /// (episode, step) of every sample.
    pub samples: Vec<(usize, usize)>,
}

/// Each episode's frames decoded once, for trainings that encode frames every step.
#[derive(Default)]
pub struct FrameCache {
    episodes: std::collections::HashMap<usize, DemoFrames>,
}

impl FrameCache {
    /// Sample `s`'s two frames (agent view, wrist; RGB, `size`²·3 bytes each) and their side.
    pub fn at(&mut self, ds: &Dataset, s: usize) -> Result<(&[u8], &[u8], usize)> {
        let (e, t) = ds.samples[s];
        if let std::collections::hash_map::Entry::Vacant(slot) = self.episodes.entry(e) {
            slot.insert(ds.episodes[e].frames()?);
        }
        let f = &self.episodes[&e];
        let (av, wr) = f.at(t);
        Ok((av, wr, f.size))
    }
}

/// The q-quantile of `v` (sorted in place), interpolating linearly between the order
/// statistics around position q·(n − 1) (numpy's default `linear` method); NaN if empty.
pub fn quantile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let pos = q.clamp(0.0, 1.0) * (v.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    v[lo] + (v[hi] - v[lo]) * (pos - lo as f64)
}

/// `A-B` (inclusive) or `A`: episode indices (lines of a demonstration folder's index.jsonl
/// from 0, or a LeRobot dataset's `episode_index`).
pub fn parse_range(s: &str) -> Result<(usize, usize)> {
    let bad = || {
        invalid(format!(
            "episodes {s:?}: expected A-B or A (indices from 0)"
        ))
    };
    let (a, b) = match s.split_once('-') {
        Some((a, b)) => (a.trim(), b.trim()),
        None => (s.trim(), s.trim()),
    };
    let (a, b): (usize, usize) = (a.parse().map_err(|_| bad())?, b.parse().map_err(|_| bad())?);
    if a > b {
        return Err(bad());
    }
    Ok((a, b))
}

impl Dataset {
    /// A LeRobot v2.x dataset (a folder with meta/info.json) or a demonstration folder.
    pub fn open(dir: &Path, range: Option<(usize, usize)>) -> Result<Dataset> {
        if dir.join("meta/info.json").is_file() {
            Dataset::lerobot(dir, range)
        } else {
            Dataset::demos(dir, range)
        }
    }

    /// The episodes of a LeRobot dataset whose `episode_index` is in `range` (inclusive).
    pub fn lerobot(dir: &Path, range: Option<(usize, usize)>) -> Result<Dataset> {
        let d = Arc::new(LeRobotDataset::open(dir)?);
        let (mut episodes, mut samples) = (Vec::new(), Vec::new());
        for ep in &d.episodes {
            if range.is_some_and(|(a, b)| ep.index < a || ep.index > b) {
                continue;
            }
            let s = d.steps(ep.index)?;
            if s.action.len() != ep.length {
                return Err(invalid(format!(
                    "{} episode {}: {} rows, meta/episodes.jsonl says {}",
                    dir.display(),
                    ep.index,
                    s.action.len(),
                    ep.length
                )));
            }
            let e = episodes.len();
            samples.extend((0..s.action.len()).map(|t| (e, t)));
            episodes.push(Episode {
                source: Source::LeRobot(d.clone(), ep.index),
                instruction: s.instruction,
                state: s.state,
                action: s.action,
            });
        }
        if samples.is_empty() {
            return Err(invalid(format!(
                "{}: no episodes in {range:?} (the dataset has {})",
                dir.display(),
                d.episodes.len()
            )));
        }
        Ok(Dataset {
            source: dir.to_path_buf(),
            episodes,
            samples,
        })
    }

    /// The episodes of a demonstration folder, optionally only indices `range` (inclusive).
    pub fn demos(dir: &Path, range: Option<(usize, usize)>) -> Result<Dataset> {
        let folder = DemoFolder::open(dir)?;
        let n = folder.episodes.len();
        let (a, b) = range.unwrap_or((0, n - 1));
        if b >= n {
            return Err(invalid(format!(
                "{}: episodes {a}-{b} asked for, the folder has {n} (0-{})",
                dir.display(),
                n - 1
            )));
        }
        let mut episodes = Vec::new();
        let mut samples = Vec::new();
        for (file, meta) in &folder.episodes[a..=b] {
            let d = demos::read_demo(file)?;
            if d.meta.instruction != meta.instruction {
                return Err(invalid(format!(
                    "{}: instruction {:?} differs from index.jsonl's {:?}",
                    file.display(),
                    d.meta.instruction,
                    meta.instruction
                )));
            }
            let e = episodes.len();
            samples.extend((0..d.steps()).map(|t| (e, t)));
            episodes.push(Episode {
                source: Source::Demo(file.clone()),
                instruction: d.meta.instruction,
                state: d.state,
                action: d.action,
            });
        }
        if samples.is_empty() {
            return Err(invalid(format!("{}: no steps to train on", dir.display())));
        }
        Ok(Dataset {
            source: dir.to_path_buf(),
            episodes,
            samples,
        })
    }

    /// Mean and std of every state and action dimension over all steps (std as lerobot
    /// normalises: the population std plus 1e-8, so constant dimensions stay finite), and the
    /// 1st and 99th percentiles ([`quantile`]).
    pub fn normalization(&self) -> Normalization {
        fn stats<const N: usize>(rows: impl Iterator<Item = [f64; N]>) -> (Vec<f32>, Vec<f32>) {
            let (mut s, mut s2, mut n) = ([0f64; N], [0f64; N], 0f64);
            for r in rows {
                for i in 0..N {
                    s[i] += r[i];
                    s2[i] += r[i] * r[i];
                }
                n += 1.0;
            }
            let mean: Vec<f64> = s.iter().map(|v| v / n).collect();
            let std = (0..N)
                .map(|i| ((s2[i] / n - mean[i] * mean[i]).max(0.0).sqrt() + 1e-8) as f32)
                .collect();
            (mean.iter().map(|m| *m as f32).collect(), std)
        }
        let states = self
            .episodes
            .iter()
            .flat_map(|e| e.state.iter().map(|s| s.map(|v| v as f64)));
        let actions = self.episodes.iter().flat_map(|e| e.action.iter().copied());
        let (state_mean, state_std) = stats(states.clone());
        let (action_mean, action_std) = stats(actions.clone());
        let columns = |rows: Vec<Vec<f64>>, q: f64| -> Vec<f32> {
            let dims = rows.first().map_or(0, Vec::len);
            (0..dims)
                .map(|i| {
                    let mut col: Vec<f64> = rows.iter().map(|r| r[i]).collect();
                    quantile(&mut col, q) as f32
                })
                .collect()
        };
        let s_rows: Vec<Vec<f64>> = states.map(|r| r.to_vec()).collect();
        let a_rows: Vec<Vec<f64>> = actions.map(|r| r.to_vec()).collect();
        Normalization {
            state_mean,
            state_std,
            action_mean,
            action_std,
            quantiles: Some(Quantiles {
                state_q01: columns(s_rows.clone(), 0.01),
                state_q99: columns(s_rows, 0.99),
                action_q01: columns(a_rows.clone(), 0.01),
                action_q99: columns(a_rows, 0.99),
            }),
        }
    }

    /// The action chunk of sample `s`: C actions from its step and which are padding.
    pub fn chunk(&self, s: usize, c: usize) -> (Vec<[f64; ACTION_DIM]>, Vec<bool>) {
        let (e, t) = self.samples[s];
        let a = &self.episodes[e].action;
        (0..c)
            .map(|k| {
                let i = t + k;
                (a[i.min(a.len() - 1)], i >= a.len())
            })
            .unzip()
    }

    pub fn state(&self, s: usize) -> &[f32; STATE_DIM] {
        let (e, t) = self.samples[s];
        &self.episodes[e].state[t]
    }

    pub fn instruction(&self, s: usize) -> &str {
        &self.episodes[self.samples[s].0].instruction
    }
}

#[cfg(test)]
mod tests {
    use super::quantile;

    /// numpy.quantile's linear interpolation on constructed cases.
    #[test]
    fn quantiles_interpolate_between_order_statistics() {
        let mut v = vec![5.0, 1.0, 4.0, 2.0, 3.0];
        assert_eq!(quantile(&mut v, 0.25), 2.0);
        // np.quantile([1, 2, 3, 4, 5], 0.01) = 1.04, 0.99 → 4.96
        assert!((quantile(&mut v, 0.01) - 1.04).abs() < 1e-12);
        assert!((quantile(&mut v, 0.99) - 4.96).abs() < 1e-12);
        assert_eq!(quantile(&mut [7.0], 0.99), 7.0);
        assert!(quantile(&mut [], 0.5).is_nan());
    }
}
