//! The frozen encoders' outputs for every sample, computed once (T5 and DINOv2 do not train):
//! the text features per instruction (in memory) and the visual features per step, either in
//! memory (f32) or in an on-disk cache (f16, one safetensors file per episode, read per sample
//! as the steps need them) that later runs reuse.
//!
//! A cache file's name is a digest of the vision encoder's weights, the preprocessing (resize
//! filter, image size) and the episode file's bytes; its metadata repeats them and is checked on
//! load, so changed weights, preprocessing or frames never return stale features.

use std::cell::RefCell;
use std::collections::HashMap;
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use models::checkpoint::digest;
use models::paravla::ParaVla;

use crate::dataset::{Dataset, Source};
use crate::error::{file_err, invalid, Result};

pub const FORMAT: &str = "paravla-vision-features/1";

enum Store {
    Memory(Vec<Vec<f32>>),
    /// Per episode: the file and the byte offset of its (T, nv, Dv) f16 data.
    Disk(Vec<(RefCell<File>, PathBuf, u64)>),
}

/// Which visual features the training reads per step.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum VisionInput {
    /// The frozen encoder's output.
    Output,
    /// The input of DINOv2 block k (the blocks from k on train).
    Block(usize),
    /// None: the patch embedding trains, so every step encodes its frames.
    Frames,
}

impl VisionInput {
    /// What `config` trains of the vision encoder of `layers` blocks reads.
    pub fn of(config: &crate::TrainConfig, layers: usize) -> VisionInput {
        if config.train_patch_embed {
            VisionInput::Frames
        } else if config.vision_blocks > 0 {
            VisionInput::Block(layers.saturating_sub(config.vision_blocks))
        } else {
            VisionInput::Output
        }
    }

    fn name(self) -> String {
        match self {
            VisionInput::Output => "output".into(),
            VisionInput::Block(k) => format!("block {k} input"),
            VisionInput::Frames => "frames".into(),
        }
    }
}

pub struct Features {
    /// (L, txt_dim) per instruction.
    pub text: HashMap<String, Vec<f32>>,
    /// Values per step: cameras·Tv·vis_dim.
    pub per_step: usize,
    /// Episodes run through the vision encoder now, and read from the cache.
    pub encoded: usize,
    pub reused: usize,
    store: Store,
}

/// What identifies an episode's features.
fn identity(
    policy: &ParaVla,
    source: &Source,
    input: VisionInput,
) -> Result<(u64, HashMap<String, String>)> {
    let (name, bytes_digest) = match source {
        Source::Demo(f) => {
            let b = std::fs::read(f).map_err(|e| file_err(f.display(), e))?;
            (f.display().to_string(), digest(0, &b))
        }
        Source::LeRobot(d, i) => {
            let f = d.episode_file(*i)?;
            let b = std::fs::read(&f).map_err(|e| file_err(f.display(), e))?;
            (f.display().to_string(), digest(*i as u64, &b))
        }
    };
    let meta: HashMap<String, String> = [
        ("format", FORMAT.to_string()),
        (
            "vision_fingerprint",
            format!("{:016x}", policy.dinov2.fingerprint),
        ),
        ("resize", policy.config.resize.name().to_string()),
        ("vision_features", input.name()),
        ("image_size", policy.config.image_size.to_string()),
        ("source", name),
        ("source_digest", format!("{bytes_digest:016x}")),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    let mut key = 0x5eed_f00d_u64;
    for k in [
        "vision_fingerprint",
        "vision_features",
        "resize",
        "image_size",
        "source_digest",
    ] {
        key = digest(key, meta[k].as_bytes());
    }
    Ok((key, meta))
}

/// Opens a cache file whose metadata matches `meta`: (file, data offset, steps, per step).
fn open_cached(path: &Path, meta: &HashMap<String, String>) -> Option<(File, u64, usize, usize)> {
    let mut f = File::open(path).ok()?;
    let mut len = [0u8; 8];
    f.read_exact(&mut len).ok()?;
    let n = u64::from_le_bytes(len);
    let mut header = vec![0u8; n as usize];
    f.read_exact(&mut header).ok()?;
    let v: serde_json::Value = serde_json::from_slice(&header).ok()?;
    let m = v.get("__metadata__")?;
    for (k, want) in meta {
        if k != "source" && m.get(k)?.as_str()? != want {
            return None;
        }
    }
    let t = v.get("vis")?;
    if t["dtype"].as_str()? != "F16" {
        return None;
    }
    let shape: Vec<usize> = t["shape"]
        .as_array()?
        .iter()
        .filter_map(|x| x.as_u64())
        .map(|x| x as usize)
        .collect();
    let start = t["data_offsets"][0].as_u64()?;
    let [steps, nv, dv] = shape[..] else {
        return None;
    };
    Some((f, 8 + n + start, steps, nv * dv))
}

impl Features {
    /// Runs the policy's T5 over the instructions and its DINOv2 over the dataset's frames
    /// (`frames_per_submit` steps per recording) up to `input`, or reads the cached episodes
    /// under `cache`; `progress(done, total)` in steps. With [`VisionInput::Frames`] only the
    /// text features are computed.
    pub fn compute(
        policy: &ParaVla,
        ds: &Dataset,
        frames_per_submit: usize,
        cache: Option<&Path>,
        input: VisionInput,
        mut progress: impl FnMut(usize, usize),
    ) -> Result<Features> {
        let mut text = HashMap::new();
        for e in &ds.episodes {
            if !text.contains_key(&e.instruction) {
                text.insert(e.instruction.clone(), policy.text_features(&e.instruction)?);
            }
        }
        if input == VisionInput::Frames {
            return Ok(Features {
                text,
                per_step: 0,
                encoded: 0,
                reused: 0,
                store: Store::Memory(vec![]),
            });
        }
        if let Some(dir) = cache {
            std::fs::create_dir_all(dir).map_err(|e| file_err(dir.display(), e))?;
        }
        let (total, mut done) = (ds.samples.len(), 0);
        let (mut memory, mut disk) = (Vec::new(), Vec::new());
        let (mut per_step, mut encoded, mut reused) = (0, 0, 0);
        for e in &ds.episodes {
            let steps = e.action.len();
            let cached = match cache {
                Some(dir) => {
                    let (key, meta) = identity(policy, &e.source, input)?;
                    let path = dir.join(format!("{key:016x}.safetensors"));
                    Some((path, meta))
                }
                None => None,
            };
            if let Some((path, meta)) = &cached {
                if let Some((f, offset, t, per)) = open_cached(path, meta) {
                    if t == steps {
                        per_step = per;
                        disk.push((RefCell::new(f), path.clone(), offset));
                        reused += 1;
                        done += steps;
                        progress(done, total);
                        continue;
                    }
                }
            }
            let frames = e.frames()?;
            if frames.agentview.len() != steps * frames.size * frames.size * 3 {
                return Err(invalid(format!(
                    "{}: frames for {} steps, {} actions",
                    e.name(),
                    frames.agentview.len() / (frames.size * frames.size * 3).max(1),
                    steps
                )));
            }
            let mut out = Vec::new();
            let mut nv = 0;
            let fps = frames_per_submit.max(1);
            for start in (0..steps).step_by(fps) {
                let end = (start + fps).min(steps);
                let mut pixels =
                    Vec::with_capacity((end - start) * 2 * frames.size * frames.size * 3);
                for t in start..end {
                    let (av, wr) = frames.at(t);
                    pixels.extend_from_slice(av);
                    pixels.extend_from_slice(wr);
                }
                let mut rec = policy.context().recorder("frozen vision features");
                let v = match input {
                    VisionInput::Block(k) => policy.record_vision_until(
                        &mut rec,
                        &pixels,
                        end - start,
                        frames.size,
                        k,
                    )?,
                    _ => policy.record_vision(&mut rec, &pixels, end - start, frames.size)?,
                };
                per_step = v.len() / (end - start);
                nv = v.shape()[1];
                let r = rec.read(&v);
                rec.submit();
                out.extend(r.wait()?);
                done += end - start;
                progress(done, total);
            }
            encoded += 1;
            match cached {
                Some((path, meta)) => {
                    let halves: Vec<u8> = out
                        .iter()
                        .flat_map(|v| half::f16::from_f32(*v).to_le_bytes())
                        .collect();
                    let view = safetensors::tensor::TensorView::new(
                        safetensors::Dtype::F16,
                        vec![steps, nv, per_step / nv.max(1)],
                        &halves,
                    )
                    .map_err(|e| file_err(path.display(), e))?;
                    // a temporary name of this process's own: two trainings encoding into one
                    // cache (the recipe's models side by side) each write whole files, and the
                    // last rename wins with the same bytes
                    let tmp = path.with_extension(format!("partial-{}", std::process::id()));
                    safetensors::serialize_to_file(vec![("vis", view)], Some(meta.clone()), &tmp)
                        .map_err(|e| file_err(tmp.display(), e))?;
                    std::fs::rename(&tmp, &path).map_err(|e| file_err(path.display(), e))?;
                    let (f, offset, _, _) = open_cached(&path, &meta)
                        .ok_or_else(|| file_err(path.display(), "written but unreadable"))?;
                    disk.push((RefCell::new(f), path, offset));
                }
                None => memory.push(out),
            }
        }
        Ok(Features {
            text,
            per_step,
            encoded,
            reused,
            store: if cache.is_some() {
                Store::Disk(disk)
            } else {
                Store::Memory(memory)
            },
        })
    }

    /// Sample `s`'s visual features (cameras·Tv, vis_dim), f32.
    pub fn vis(&self, ds: &Dataset, s: usize) -> Result<Vec<f32>> {
        let (e, t) = ds.samples[s];
        let n = self.per_step;
        match &self.store {
            Store::Memory(v) => Ok(v[e][t * n..(t + 1) * n].to_vec()),
            Store::Disk(files) => {
                let (f, path, offset) = &files[e];
                let mut f = f.borrow_mut();
                let mut b = vec![0u8; 2 * n];
                f.seek(SeekFrom::Start(offset + (t * 2 * n) as u64))
                    .and_then(|_| f.read_exact(&mut b))
                    .map_err(|err| file_err(path.display(), err))?;
                Ok(b.chunks_exact(2)
                    .map(|h| half::f16::from_le_bytes([h[0], h[1]]).to_f32())
                    .collect())
            }
        }
    }
}
