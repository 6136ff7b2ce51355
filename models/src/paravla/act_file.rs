//! The files of `paravla act` (docs/act-format.md): a batch of observations in, the sampled
//! chunks and the executed actions out, both safetensors.
//!
//! ```text
//! in:   state F32 (B, 8); agentview, wrist U8 (B, S, S, 3) in the policy's orientation;
//!       optional episode_seed, step I64 (B,); metadata `instructions`: a JSON list of B strings
//! out:  chunk F32 (B, C, A); actions F32 (B, execute, A); metadata policy, adapter
//! ```

use std::collections::HashMap;
use std::path::Path;

use policy::{Frames, Observation};
use safetensors::{Dtype, SafeTensors};

use crate::error::{file_err, Result};

/// The metadata `instructions` (a JSON list of strings) of an observation file's bytes.
pub fn read_instructions(name: &str, bytes: &[u8]) -> Result<Vec<String>> {
    let err = |m: &str| file_err(name, m);
    let (_, meta) = SafeTensors::read_metadata(bytes).map_err(|_| err("not a safetensors file"))?;
    meta.metadata()
        .as_ref()
        .and_then(|m| m.get("instructions"))
        .ok_or_else(|| err("metadata `instructions` is missing"))
        .and_then(|s| {
            serde_json::from_str(s)
                .map_err(|_| err("metadata `instructions` is not a JSON list of strings"))
        })
}

/// Reads a batch of observations (one per instruction).
pub fn read_observations(path: &Path) -> Result<Vec<Observation>> {
    let name = path.display().to_string();
    let err = |m: String| file_err(&name, m);
    let bytes = std::fs::read(path).map_err(|e| err(e.to_string()))?;
    let instr = read_instructions(&name, &bytes)?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| err(e.to_string()))?;
    let tensor = |n: &str| {
        st.tensor(n)
            .map_err(|_| err(format!("tensor `{n}` is missing")))
    };
    let b = instr.len();
    let state = tensor("state")?;
    if state.dtype() != Dtype::F32 || state.shape() != [b, 8] {
        return Err(err(format!(
            "tensor `state` is {:?} {:?}, expected F32 [{b}, 8] (one row per instruction)",
            state.dtype(),
            state.shape()
        )));
    }
    let states: Vec<f32> = bytemuck::pod_collect_to_vec(state.data());
    let camera = |cam: &str| -> Result<(usize, Vec<u8>)> {
        let t = tensor(cam)?;
        let s = t.shape();
        if t.dtype() != Dtype::U8 || s.len() != 4 || s[0] != b || s[1] != s[2] || s[3] != 3 {
            return Err(err(format!(
                "tensor `{cam}` is {:?} {s:?}, expected U8 [{b}, S, S, 3]",
                t.dtype()
            )));
        }
        Ok((s[1], t.data().to_vec()))
    };
    let (size, agentview) = camera("agentview")?;
    let (wsize, wrist) = camera("wrist")?;
    if size != wsize {
        return Err(err(format!("agentview is {size}² but wrist is {wsize}²")));
    }
    let ints = |n: &str| -> Result<Vec<i64>> {
        match st.tensor(n) {
            Err(_) => Ok(vec![0; b]),
            Ok(t) if t.dtype() == Dtype::I64 && t.shape() == [b] => {
                Ok(bytemuck::pod_collect_to_vec(t.data()))
            }
            Ok(t) => Err(err(format!(
                "tensor `{n}` is {:?} {:?}, expected I64 [{b}]",
                t.dtype(),
                t.shape()
            ))),
        }
    };
    let (seeds, steps) = (ints("episode_seed")?, ints("step")?);
    let px = size * size * 3;
    Ok((0..b)
        .map(|i| Observation {
            env: i,
            episode_seed: seeds[i] as u64,
            step: steps[i] as u64,
            task_id: 0,
            instruction: instr[i].clone(),
            state: std::array::from_fn(|k| states[i * 8 + k] as f64),
            frames: Some(Frames {
                size,
                agentview: agentview[i * px..(i + 1) * px].to_vec(),
                wrist: wrist[i * px..(i + 1) * px].to_vec(),
            }),
            privileged: None,
        })
        .collect())
}

/// Writes the raw chunks (B, C, A) and their first `execute` actions.
pub fn write_actions(
    path: &Path,
    chunks: &[Vec<Vec<f64>>],
    execute: usize,
    meta: HashMap<String, String>,
) -> Result<()> {
    let (b, c, a) = (
        chunks.len(),
        chunks.first().map_or(0, Vec::len),
        chunks.first().and_then(|ch| ch.first()).map_or(0, Vec::len),
    );
    let chunk: Vec<f32> = chunks
        .iter()
        .flatten()
        .flatten()
        .map(|v| *v as f32)
        .collect();
    let actions: Vec<f32> = chunks
        .iter()
        .flat_map(|ch| ch[..execute].iter().flatten().map(|v| *v as f32))
        .collect();
    let name = path.display().to_string();
    let views = [
        (
            "chunk",
            vec![b, c, a],
            bytemuck::cast_slice::<f32, u8>(&chunk),
        ),
        (
            "actions",
            vec![b, execute, a],
            bytemuck::cast_slice(&actions),
        ),
    ]
    .into_iter()
    .map(|(n, s, d)| {
        safetensors::tensor::TensorView::new(Dtype::F32, s, d)
            .map(|v| (n, v))
            .map_err(|e| file_err(&name, e))
    })
    .collect::<Result<Vec<_>>>()?;
    safetensors::serialize_to_file(views, Some(meta), path).map_err(|e| file_err(&name, e))
}
