//! Demonstration episodes (`paravla-demos/2`, docs/demonstrations.md): one self-contained
//! safetensors file per episode, listed in the folder's `index.jsonl`.
//!
//! ```text
//! DIR/index.jsonl                 one line per saved episode: file, key, task_id, instruction, …
//! DIR/episodes/<key>.safetensors  agentview U8 (T, S, S, 3), wrist U8 (T, S, S, 3),
//!                                 state F32 (T, 8), action F64 (T, 7); metadata: format, key,
//!                                 task_id, instruction, init_state, fixture_episode, wait_steps,
//!                                 control_hz; from a sampled start (version 2) also
//!                                 start_file (the starts file's digest), start_index,
//!                                 start_state (JSON: 79 numbers), start_fixture_poses (JSON)
//! ```
//! Version 3 files were recorded with noise on the executed actions (`demos record
//! --action-noise`, DART): `action` is still the expert's action at each step (the label),
//! `executed_action` F64 (T, 7) what the robot was sent, and metadata `action_noise` its σ.
//! Version 1 files (no sampled starts) read as before.
//! Step t holds the observation the policy saw and the action it took; frames are in the
//! policy's orientation (rotated 180°), top row first.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use safetensors::tensor::TensorView;
use safetensors::Dtype;

use crate::{file_err, Result};

pub const FORMAT: &str = "paravla-demos/2";
/// Episodes whose executed actions carry noise (`executed_action` beside the labels).
pub const FORMAT_EXECUTED: &str = "paravla-demos/3";
/// The versions [`read_demo`] reads.
pub const FORMATS_READ: [&str; 3] = ["paravla-demos/1", FORMAT, FORMAT_EXECUTED];
pub const STATE_DIM: usize = 8;
pub const ACTION_DIM: usize = 7;

/// Where an episode starts and what it was asked to do.
#[derive(Clone, Debug, PartialEq)]
pub struct DemoMeta {
    pub key: String,
    pub task_id: usize,
    pub instruction: String,
    pub init_state: usize,
    pub fixture_episode: usize,
    pub wait_steps: usize,
    /// A sampled start (`paravla sim sample-init`): which file (by digest) and which start in
    /// it; `init_state` and `fixture_episode` then do not apply.
    pub start: Option<StartRef>,
    /// σ of the Gaussian noise added to the executed actions (version 3), if any.
    pub action_noise: Option<f64>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct StartRef {
    pub file: String,
    pub index: usize,
}

/// A fixture body's pose (MuJoCo body_pos, body_quat w x y z).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Pose {
    pub pos: [f64; 3],
    pub quat_wxyz: [f64; 4],
}

/// What a sampled start is: the state `[time, qpos, qvel]` and the fixture poses, kept in the
/// episode so that its replay needs nothing else.
#[derive(Clone, Debug, PartialEq)]
pub struct StartState {
    pub state: Vec<f64>,
    pub fixture_poses: std::collections::BTreeMap<String, Pose>,
}

/// A recorded episode read back: its start, and per step the 8-d state and the 7-d action.
pub struct Demo {
    pub meta: DemoMeta,
    /// The sampled start's state and fixture poses (version 2 files from sampled starts).
    pub start: Option<StartState>,
    pub state: Vec<[f32; STATE_DIM]>,
    /// The expert's action at each step: the label a policy learns.
    pub action: Vec<[f64; ACTION_DIM]>,
    /// What the robot was sent, where it differs from `action` (version 3: noise added).
    pub executed: Option<Vec<[f64; ACTION_DIM]>>,
}

impl Demo {
    pub fn steps(&self) -> usize {
        self.action.len()
    }

    /// The action sent at step t (what a replay steps with).
    pub fn executed_action(&self, t: usize) -> &[f64; ACTION_DIM] {
        match &self.executed {
            Some(e) => &e[t],
            None => &self.action[t],
        }
    }
}

/// An episode's camera frames: (T, S, S, 3) RGB each.
pub struct DemoFrames {
    pub size: usize,
    pub agentview: Vec<u8>,
    pub wrist: Vec<u8>,
}

impl DemoFrames {
    /// Step t's two frames.
    pub fn at(&self, t: usize) -> (&[u8], &[u8]) {
        let n = self.size * self.size * 3;
        (
            &self.agentview[t * n..(t + 1) * n],
            &self.wrist[t * n..(t + 1) * n],
        )
    }
}

/// Writes one episode of `steps` steps (beside, then renamed: never a torn file); `executed`:
/// the actions sent where they differ from the labels `action` (version 3, with
/// `meta.action_noise`).
#[allow(clippy::too_many_arguments)]
pub fn write_episode(
    path: &Path,
    meta: &DemoMeta,
    frames: &DemoFrames,
    state: &[f32],
    action: &[f64],
    executed: Option<&[f64]>,
    start: Option<&StartState>,
) -> Result<()> {
    let t = action.len() / ACTION_DIM;
    let size = frames.size;
    let state_b: Vec<u8> = bytemuck::cast_slice(state).to_vec();
    let action_b: Vec<u8> = bytemuck::cast_slice(action).to_vec();
    let executed_b: Option<Vec<u8>> = executed.map(|e| bytemuck::cast_slice(e).to_vec());
    match (executed, meta.action_noise) {
        (Some(e), Some(_)) if e.len() == action.len() => {}
        (None, None) => {}
        _ => {
            return Err(file_err(
                path.display(),
                "executed actions need the noise's σ and one action per step (and the reverse)",
            ))
        }
    }
    fn view<'b>(
        path: &Path,
        d: Dtype,
        shape: Vec<usize>,
        data: &'b [u8],
    ) -> Result<TensorView<'b>> {
        TensorView::new(d, shape, data).map_err(|e| file_err(path.display(), e))
    }
    let mut tensors = vec![
        (
            "agentview",
            view(path, Dtype::U8, vec![t, size, size, 3], &frames.agentview)?,
        ),
        (
            "wrist",
            view(path, Dtype::U8, vec![t, size, size, 3], &frames.wrist)?,
        ),
        (
            "state",
            view(path, Dtype::F32, vec![t, STATE_DIM], &state_b)?,
        ),
        (
            "action",
            view(path, Dtype::F64, vec![t, ACTION_DIM], &action_b)?,
        ),
    ];
    if let Some(e) = &executed_b {
        tensors.push((
            "executed_action",
            view(path, Dtype::F64, vec![t, ACTION_DIM], e)?,
        ));
    }
    let format = if executed.is_some() {
        FORMAT_EXECUTED
    } else {
        FORMAT
    };
    let mut header: HashMap<String, String> = [
        ("format", format.to_string()),
        ("key", meta.key.clone()),
        ("task_id", meta.task_id.to_string()),
        ("instruction", meta.instruction.clone()),
        ("init_state", meta.init_state.to_string()),
        ("fixture_episode", meta.fixture_episode.to_string()),
        ("wait_steps", meta.wait_steps.to_string()),
        ("control_hz", "20".to_string()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    if let Some(sigma) = meta.action_noise {
        header.insert("action_noise".into(), sigma.to_string());
    }
    match (&meta.start, start) {
        (Some(r), Some(s)) => {
            header.insert("start_file".into(), r.file.clone());
            header.insert("start_index".into(), r.index.to_string());
            header.insert(
                "start_state".into(),
                serde_json::to_string(&s.state).expect("json"),
            );
            header.insert(
                "start_fixture_poses".into(),
                serde_json::to_string(&s.fixture_poses).expect("json"),
            );
        }
        (None, None) => {}
        _ => {
            return Err(file_err(
                path.display(),
                "a sampled start needs both its reference and its state",
            ))
        }
    }
    let tmp = path.with_extension("safetensors.tmp");
    safetensors::serialize_to_file(tensors, Some(header), &tmp)
        .map_err(|e| file_err(tmp.display(), e))?;
    std::fs::rename(&tmp, path).map_err(|e| file_err(path.display(), e))
}

fn read_bytes(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| file_err(path.display(), e))
}

fn read_meta(name: &str, bytes: &[u8]) -> Result<DemoMeta> {
    let (_, header) =
        safetensors::SafeTensors::read_metadata(bytes).map_err(|e| file_err(name, e))?;
    let meta = header.metadata().clone().unwrap_or_default();
    let field = |k: &str| -> Result<String> {
        meta.get(k)
            .cloned()
            .ok_or_else(|| file_err(name, format!("metadata `{k}` is missing")))
    };
    let num = |k: &str| -> Result<usize> {
        field(k)?
            .parse()
            .map_err(|_| file_err(name, format!("metadata `{k}` is not an integer")))
    };
    let format = field("format")?;
    if !FORMATS_READ.contains(&format.as_str()) {
        return Err(file_err(
            name,
            format!("format `{format}` is none of {FORMATS_READ:?}"),
        ));
    }
    let start = match meta.get("start_file") {
        Some(f) => Some(StartRef {
            file: f.clone(),
            index: num("start_index")?,
        }),
        None => None,
    };
    let action_noise = if format == FORMAT_EXECUTED {
        Some(
            field("action_noise")?
                .parse()
                .map_err(|_| file_err(name, "metadata `action_noise` is not a number"))?,
        )
    } else {
        None
    };
    Ok(DemoMeta {
        key: meta.get("key").cloned().unwrap_or_default(),
        task_id: num("task_id")?,
        instruction: field("instruction")?,
        init_state: num("init_state")?,
        fixture_episode: num("fixture_episode")?,
        wait_steps: num("wait_steps")?,
        start,
        action_noise,
    })
}

/// The sampled start kept in an episode's metadata, if any.
fn read_start(name: &str, bytes: &[u8]) -> Result<Option<StartState>> {
    let (_, header) =
        safetensors::SafeTensors::read_metadata(bytes).map_err(|e| file_err(name, e))?;
    let meta = header.metadata().clone().unwrap_or_default();
    let Some(state) = meta.get("start_state") else {
        return Ok(None);
    };
    let state: Vec<f64> = serde_json::from_str(state)
        .map_err(|e| file_err(name, format!("metadata `start_state`: {e}")))?;
    let poses = meta
        .get("start_fixture_poses")
        .ok_or_else(|| file_err(name, "metadata `start_fixture_poses` is missing"))?;
    let fixture_poses = serde_json::from_str(poses)
        .map_err(|e| file_err(name, format!("metadata `start_fixture_poses`: {e}")))?;
    Ok(Some(StartState {
        state,
        fixture_poses,
    }))
}

/// A tensor of `dtype` with shape `[T, tail…]`: its bytes and T.
fn tensor<'a>(
    name: &str,
    st: &'a safetensors::SafeTensors<'a>,
    n: &str,
    d: Dtype,
    tail: &[usize],
) -> Result<(&'a [u8], usize)> {
    let t = st
        .tensor(n)
        .map_err(|_| file_err(name, format!("tensor `{n}` is missing")))?;
    if t.dtype() != d || t.shape().len() != 1 + tail.len() || t.shape()[1..] != *tail {
        return Err(file_err(
            name,
            format!(
                "tensor `{n}` is {:?} {:?}, expected {d:?} [T, {tail:?}]",
                t.dtype(),
                t.shape()
            ),
        ));
    }
    Ok((t.data(), t.shape()[0]))
}

/// An episode's metadata, states and actions (the frames are left on disk).
pub fn read_demo(path: &Path) -> Result<Demo> {
    let name = path.display().to_string();
    demo_from(&name, &read_bytes(path)?)
}

/// An episode's metadata, states, actions and frames, from one read of the file.
pub fn read_episode(path: &Path) -> Result<(Demo, DemoFrames)> {
    let name = path.display().to_string();
    let bytes = read_bytes(path)?;
    Ok((demo_from(&name, &bytes)?, frames_from(&name, &bytes)?))
}

fn demo_from(name: &str, bytes: &[u8]) -> Result<Demo> {
    let meta = read_meta(name, bytes)?;
    let start = read_start(name, bytes)?;
    let st = safetensors::SafeTensors::deserialize(bytes).map_err(|e| file_err(name, e))?;
    let (s, ts) = tensor(name, &st, "state", Dtype::F32, &[STATE_DIM])?;
    let (a, ta) = tensor(name, &st, "action", Dtype::F64, &[ACTION_DIM])?;
    if ts != ta {
        return Err(file_err(
            name,
            format!("{ts} states but {ta} actions; every step has both"),
        ));
    }
    let state: Vec<f32> = bytemuck::pod_collect_to_vec(s);
    let action: Vec<f64> = bytemuck::pod_collect_to_vec(a);
    let executed = match meta.action_noise {
        None => None,
        Some(_) => {
            let (e, te) = tensor(name, &st, "executed_action", Dtype::F64, &[ACTION_DIM])?;
            if te != ta {
                return Err(file_err(
                    name,
                    format!("{te} executed actions but {ta} actions"),
                ));
            }
            let e: Vec<f64> = bytemuck::pod_collect_to_vec(e);
            Some(
                e.chunks_exact(ACTION_DIM)
                    .map(|c| c.try_into().unwrap())
                    .collect(),
            )
        }
    };
    Ok(Demo {
        meta,
        start,
        executed,
        state: state
            .chunks_exact(STATE_DIM)
            .map(|c| c.try_into().unwrap())
            .collect(),
        action: action
            .chunks_exact(ACTION_DIM)
            .map(|c| c.try_into().unwrap())
            .collect(),
    })
}

/// An episode's frames.
pub fn read_frames(path: &Path) -> Result<DemoFrames> {
    let name = path.display().to_string();
    frames_from(&name, &read_bytes(path)?)
}

fn frames_from(name: &str, bytes: &[u8]) -> Result<DemoFrames> {
    let st = safetensors::SafeTensors::deserialize(bytes).map_err(|e| file_err(name, e))?;
    let av = st
        .tensor("agentview")
        .map_err(|_| file_err(name, "tensor `agentview` is missing"))?;
    let size = av.shape().get(1).copied().unwrap_or(0);
    let (a, ta) = tensor(name, &st, "agentview", Dtype::U8, &[size, size, 3])?;
    let (w, tw) = tensor(name, &st, "wrist", Dtype::U8, &[size, size, 3])?;
    if ta != tw {
        return Err(file_err(
            name,
            format!("{ta} agentview frames but {tw} wrist frames"),
        ));
    }
    Ok(DemoFrames {
        size,
        agentview: a.to_vec(),
        wrist: w.to_vec(),
    })
}

/// A folder of demonstrations: its `index.jsonl`, in order.
pub struct DemoFolder {
    pub dir: PathBuf,
    /// Each saved episode's file (absolute) and metadata as indexed.
    pub episodes: Vec<(PathBuf, DemoMeta)>,
}

impl DemoFolder {
    pub fn open(dir: &Path) -> Result<DemoFolder> {
        let ip = dir.join("index.jsonl");
        let text = std::fs::read_to_string(&ip).map_err(|e| file_err(ip.display(), e))?;
        let mut episodes = Vec::new();
        for (i, line) in text.lines().enumerate() {
            if line.trim().is_empty() {
                continue;
            }
            let at = format!("{}:{}", ip.display(), i + 1);
            let v: serde_json::Value = serde_json::from_str(line).map_err(|e| file_err(&at, e))?;
            let s = |k: &str| -> Result<String> {
                v[k].as_str()
                    .map(str::to_string)
                    .ok_or_else(|| file_err(&at, format!("field `{k}` is missing or not a string")))
            };
            let n = |k: &str| -> Result<usize> {
                v[k].as_u64().map(|x| x as usize).ok_or_else(|| {
                    file_err(&at, format!("field `{k}` is missing or not an integer"))
                })
            };
            let meta = DemoMeta {
                key: s("key")?,
                task_id: n("task_id")?,
                instruction: s("instruction")?,
                init_state: n("init_state")?,
                fixture_episode: n("fixture_episode")?,
                wait_steps: v["wait_steps"].as_u64().unwrap_or(10) as usize,
                start: match v["start_file"].as_str() {
                    Some(f) => Some(StartRef {
                        file: f.to_string(),
                        index: n("start_index")?,
                    }),
                    None => None,
                },
                action_noise: v["action_noise"].as_f64(),
            };
            episodes.push((dir.join(s("file")?), meta));
        }
        if episodes.is_empty() {
            return Err(file_err(ip.display(), "no episodes"));
        }
        Ok(DemoFolder {
            dir: dir.to_path_buf(),
            episodes,
        })
    }
}
