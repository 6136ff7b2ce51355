//! Episode traces (`paravla eval --trace DIR`): what one closed-loop episode did, to look at
//! why it failed. Per episode a folder `DIR/<episode key>/` with
//!
//! - `actions.json`: every action executed from the reset, the wait steps' included, as
//!   `[[7 floats], ...]`: `paravla sim replay --task T --init-state K --actions` (or `--state`
//!   for a sampled start) replays the episode;
//! - `episode.json`: the episode (key, seed, task, init state or start, instruction), its
//!   outcome, and per policy step the 8-d state the step ended in; `calls` lists the policy
//!   steps at which the policy was asked (a chunk starts there);
//! - `call<NNN>.png` (when the policy sees frames): at policy step NNN, the agent-view and the
//!   wrist frame side by side, exactly as the policy received them (openpi's LIBERO
//!   convention: both rotated 180 degrees from the rendered image).
//!
//! Layout of the files: docs/results.md, "Episode traces".

use std::path::{Path, PathBuf};

use policy::{Action, Frames};
use serde::Serialize;

use crate::episodes::Episode;
use crate::error::{file_err, Result};
use crate::results::EpisodeRecord;

/// One episode's trace, filled as it runs and written when it ends.
#[derive(Default)]
pub struct EpisodeTrace {
    actions: Vec<Action>,
    states: Vec<[f64; 8]>,
    calls: Vec<usize>,
    frames: Vec<(usize, Frames)>,
}

#[derive(Serialize)]
struct EpisodeFile<'a> {
    episode_key: &'a str,
    seed: u64,
    task_id: usize,
    instruction: &'a str,
    /// The task's init state and fixture episode, or the sampled start (its file digest and
    /// index, its 79 numbers).
    init_state: Option<usize>,
    fixture_episode: Option<usize>,
    start_file: Option<&'a str>,
    start_index: Option<usize>,
    start_state: Option<&'a [f64]>,
    wait_steps: usize,
    success: bool,
    steps: usize,
    error: Option<&'a str>,
    /// Policy steps at which a chunk was asked for.
    calls: &'a [usize],
    /// `[eef_pos(3), axis_angle(3), gripper_qpos(2)]` after each policy step.
    states: &'a [[f64; 8]],
}

impl EpisodeTrace {
    /// The policy was asked at policy step `step`; `frames` are what it saw.
    pub fn call(&mut self, step: usize, frames: Option<&Frames>) {
        self.calls.push(step);
        if let Some(f) = frames {
            self.frames.push((step, f.clone()));
        }
    }

    /// An action was executed (wait steps included).
    pub fn action(&mut self, a: &Action) {
        self.actions.push(*a);
    }

    /// A policy step ended in `state`.
    pub fn state(&mut self, state: &[f64; 8]) {
        self.states.push(*state);
    }

    /// Writes the folder of `ep`, which ended as `record`, under `dir` (replacing one of an
    /// earlier, unfinished run).
    pub fn write(
        &self,
        dir: &Path,
        ep: &Episode,
        record: &EpisodeRecord,
        wait_steps: usize,
    ) -> Result<PathBuf> {
        let d = dir.join(&ep.key);
        if d.exists() {
            std::fs::remove_dir_all(&d).map_err(|e| file_err(d.display(), e))?;
        }
        std::fs::create_dir_all(&d).map_err(|e| file_err(d.display(), e))?;
        write_json(&d.join("actions.json"), &self.actions)?;
        let file = EpisodeFile {
            episode_key: &ep.key,
            seed: record.seed,
            task_id: ep.task_id,
            instruction: &ep.instruction,
            init_state: ep.start.is_none().then_some(ep.init_state),
            fixture_episode: ep.start.is_none().then_some(ep.fixture_episode),
            start_file: ep.start.as_ref().map(|s| s.file.as_str()),
            start_index: ep.start.as_ref().map(|s| s.index),
            start_state: ep.start.as_ref().map(|s| &s.state[..]),
            wait_steps,
            success: record.success,
            steps: record.steps,
            error: record.error.as_deref(),
            calls: &self.calls,
            states: &self.states,
        };
        write_json(&d.join("episode.json"), &file)?;
        for (step, f) in &self.frames {
            let p = d.join(format!("call{step:03}.png"));
            write_side_by_side(&p, f).map_err(|e| file_err(p.display(), e))?;
        }
        Ok(d)
    }
}

/// The two frames (each `size` × `size` RGB, top row first) as one `2·size` × `size` PNG.
fn write_side_by_side(p: &Path, f: &Frames) -> std::result::Result<(), String> {
    let s = f.size;
    if f.agentview.len() != s * s * 3 || f.wrist.len() != s * s * 3 {
        return Err(format!(
            "frames of {} and {} bytes for size {s}",
            f.agentview.len(),
            f.wrist.len()
        ));
    }
    let mut rgb = Vec::with_capacity(2 * s * s * 3);
    for row in 0..s {
        rgb.extend_from_slice(&f.agentview[row * s * 3..(row + 1) * s * 3]);
        rgb.extend_from_slice(&f.wrist[row * s * 3..(row + 1) * s * 3]);
    }
    let file = std::fs::File::create(p).map_err(|e| e.to_string())?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), 2 * s as u32, s as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header()
        .and_then(|mut w| w.write_image_data(&rgb))
        .map_err(|e| e.to_string())
}

fn write_json(p: &Path, v: &impl Serialize) -> Result<()> {
    let text = serde_json::to_string(v).map_err(|e| file_err(p.display(), e))?;
    std::fs::write(p, text).map_err(|e| file_err(p.display(), e))
}
