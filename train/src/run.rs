//! `paravla train`: a resumable training run in a folder (docs/training.md).
//!
//! ```text
//! RUN/run.json                     what trains on what: policy, data, episodes
//! RUN/train.toml                   the training configuration
//! RUN/metrics.jsonl                one record per step: step, loss, lr, grad_norm, samples_per_s, elapsed_s
//! RUN/checkpoints/step-N/          a policy checkpoint folder, optimizer.safetensors (AdamW's
//!                                  moments) and trainer_state.json (written last: complete)
//! RUN/final/                       the trained policy checkpoint folder
//! RUN/loss.svg                     the loss curve
//! ```
//! Everything a step draws is a function of the seed and the step ([`crate::sampler`]), so a
//! run resumed from its last checkpoint (after `kill -9` or Ctrl-C) continues with exactly the
//! records an uninterrupted run writes.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

use engine::Context;
use models::paravla::ParaVla;

use crate::config::TrainConfig;
use crate::dataset::Dataset;
use crate::error::{file_err, invalid, Result};
use crate::features::Features;
use crate::smolvla::SmolVlaTrainer;
use crate::trainer::{StepStats, Trainer};

pub const FORMAT: &str = "paravla-train/1";

pub struct RunOptions {
    pub policy: PathBuf,
    pub data: PathBuf,
    pub episodes: Option<(usize, usize)>,
    pub out: PathBuf,
    pub resume: bool,
    pub config: TrainConfig,
    /// Where the frozen visual features are cached (f16); None: in memory (f32).
    pub feature_cache: Option<PathBuf>,
}

pub enum Event<'a> {
    /// Frozen features computed for `done` of `total` steps.
    Features {
        done: usize,
        total: usize,
    },
    /// Frozen features of `encoded` episodes computed, `reused` read from the cache.
    FeaturesReady {
        encoded: usize,
        reused: usize,
    },
    /// Training resumes after `step` steps.
    Resumed {
        step: u64,
    },
    Step(&'a StepStats),
    Saved {
        step: u64,
        dir: &'a Path,
    },
}

pub struct RunSummary {
    pub steps: u64,
    pub first_loss: Option<f64>,
    pub last_loss: Option<f64>,
    pub final_dir: Option<PathBuf>,
    pub interrupted: bool,
    /// Episodes whose frozen features were computed, and read from the cache.
    pub encoded: usize,
    pub reused: usize,
}

fn write(path: &Path, text: &str) -> Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, text).map_err(|e| file_err(tmp.display(), e))?;
    std::fs::rename(&tmp, path).map_err(|e| file_err(path.display(), e))
}

fn run_json(o: &RunOptions) -> serde_json::Value {
    serde_json::json!({
        "format": FORMAT,
        "policy": o.policy.display().to_string(),
        "data": o.data.display().to_string(),
        "episodes": o.episodes.map(|(a, b)| format!("{a}-{b}")),
        "vision_features": if o.feature_cache.is_some() { "f16 cache" } else { "f32 in memory" },
    })
}

/// The last complete checkpoint: (steps, folder).
pub fn last_checkpoint(out: &Path) -> Option<(u64, PathBuf)> {
    let dir = out.join("checkpoints");
    std::fs::read_dir(&dir)
        .ok()?
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().to_string();
            let n: u64 = name.strip_prefix("step-")?.parse().ok()?;
            e.path()
                .join("trainer_state.json")
                .is_file()
                .then(|| (n, e.path()))
        })
        .max_by_key(|(n, _)| *n)
}

/// One metrics record (the timing fields are the only ones that differ between runs).
pub fn metrics_record(s: &StepStats, elapsed: f64) -> serde_json::Value {
    serde_json::json!({
        "step": s.step,
        "loss": s.loss,
        "lr": s.lr,
        "grad_norm": s.grad_norm,
        "samples_per_s": s.samples as f64 / s.seconds.max(1e-9),
        "elapsed_s": elapsed,
    })
}

/// Keeps the metrics records of steps ≤ `step` (a resumed run rewrites the rest).
fn truncate_metrics(path: &Path, step: u64) -> Result<Vec<f64>> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(vec![]);
    };
    let mut kept = String::new();
    let mut losses = Vec::new();
    for line in text.lines() {
        let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else {
            break; // a torn last line
        };
        if v["step"].as_u64().is_some_and(|s| s <= step) {
            losses.push(v["loss"].as_f64().unwrap_or(f64::NAN));
            kept.push_str(line);
            kept.push('\n');
        }
    }
    write(path, &kept)?;
    Ok(losses)
}

/// The loss per step as an SVG line on a log scale.
pub fn loss_svg(losses: &[f64]) -> String {
    let (w, h, pad) = (560.0, 320.0, 48.0);
    let finite: Vec<(usize, f64)> = losses
        .iter()
        .enumerate()
        .filter(|(_, l)| l.is_finite() && **l > 0.0)
        .map(|(i, l)| (i, l.log10()))
        .collect();
    let lo = finite.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
    let hi = finite.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max);
    let span = (hi - lo).max(1e-9);
    let n = losses.len().max(2) as f64 - 1.0;
    let mut s = format!("<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" font-family=\"sans-serif\" font-size=\"12\">\n<text x=\"{pad}\" y=\"20\">training loss (log scale) over {} steps</text>\n<polyline fill=\"none\" stroke=\"#4a78b5\" stroke-width=\"1.5\" points=\"", losses.len());
    for (i, l) in &finite {
        s.push_str(&format!(
            "{:.1},{:.1} ",
            pad + *i as f64 / n * (w - 2.0 * pad),
            h - pad - (l - lo) / span * (h - 2.0 * pad)
        ));
    }
    s.push_str(&format!(
        "\"/>\n<text x=\"4\" y=\"{pad}\">{:.3e}</text><text x=\"4\" y=\"{}\">{:.3e}</text>\n</svg>\n",
        10f64.powf(hi),
        h - pad,
        10f64.powf(lo)
    ));
    s
}

/// What trains: a ParaVLA expert over its frozen features, or a SmolVLA checkpoint.
enum Learner {
    ParaVla(Box<Trainer>, Features),
    SmolVla(Box<SmolVlaTrainer>),
}

impl Learner {
    fn step(&mut self, ds: &Dataset) -> Result<StepStats> {
        match self {
            Learner::ParaVla(t, f) => t.step(ds, f),
            Learner::SmolVla(t) => t.step(ds),
        }
    }

    fn steps(&self) -> u64 {
        match self {
            Learner::ParaVla(t, _) => t.step,
            Learner::SmolVla(t) => t.step,
        }
    }

    fn save_policy(&self, dir: &Path) -> Result<()> {
        match self {
            Learner::ParaVla(t, _) => t.save_policy(dir),
            Learner::SmolVla(t) => t.save_policy(dir),
        }
    }

    fn optimizer_tensors(&self) -> Result<Vec<models::checkpoint::NamedTensor>> {
        match self {
            Learner::ParaVla(t, _) => t.optimizer_tensors(),
            Learner::SmolVla(t) => t.optimizer_tensors(),
        }
    }

    fn restore(&mut self, optimizer: &Path, step: u64) -> Result<()> {
        match self {
            Learner::ParaVla(t, _) => t.restore(optimizer, step),
            Learner::SmolVla(t) => t.restore(optimizer, step),
        }
    }
}

fn save(t: &Learner, seed: u64, dir: &Path) -> Result<()> {
    t.save_policy(dir)?;
    models::checkpoint::write_tensors(&dir.join("optimizer.safetensors"), &t.optimizer_tensors()?)?;
    let state = serde_json::json!({ "format": FORMAT, "step": t.steps(), "seed": seed });
    write(
        &dir.join("trainer_state.json"),
        &(serde_json::to_string_pretty(&state).expect("json") + "\n"),
    )
}

/// Trains (or resumes) a run; `stop` ends it early with a checkpoint.
pub fn run(
    ctx: &Context,
    o: &RunOptions,
    stop: &AtomicBool,
    mut on: impl FnMut(Event<'_>),
) -> Result<RunSummary> {
    let c = &o.config;
    c.validate("training configuration")?;
    // training reads and saves the checkpoint's weights as stored: no f16 copies of f32
    // matrices (a GPU's inference default), neither in the frozen encoders it saves nor in the
    // master copies of the blocks it trains
    ctx.set_half_weights(false);
    let (toml_path, run_path) = (o.out.join("train.toml"), o.out.join("run.json"));
    // one process per run folder, for the whole run
    std::fs::create_dir_all(&o.out).map_err(|e| file_err(o.out.display(), e))?;
    let _writer = data::lock::exclusive(&o.out.join(".lock"), &o.out)?;
    if run_path.exists() {
        if !o.resume {
            return Err(file_err(
                run_path.display(),
                "exists: pass --resume to continue this run, or choose another --out",
            ));
        }
        let text =
            std::fs::read_to_string(&run_path).map_err(|e| file_err(run_path.display(), e))?;
        let saved: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| file_err(run_path.display(), e))?;
        if saved != run_json(o) {
            return Err(file_err(
                run_path.display(),
                format!(
                    "the run trained {saved}; this command asks for {}",
                    run_json(o)
                ),
            ));
        }
        let text =
            std::fs::read_to_string(&toml_path).map_err(|e| file_err(toml_path.display(), e))?;
        let saved = TrainConfig::from_toml(&text, &toml_path.display().to_string())?;
        if &saved != c {
            return Err(file_err(
                toml_path.display(),
                "differs from this command's configuration; a resumed run keeps its configuration",
            ));
        }
    } else {
        std::fs::create_dir_all(o.out.join("checkpoints"))
            .map_err(|e| file_err(o.out.display(), e))?;
        write(&toml_path, &c.to_toml())?;
        write(
            &run_path,
            &(serde_json::to_string_pretty(&run_json(o)).expect("json") + "\n"),
        )?;
    }
    let ds = Dataset::open(&o.data, o.episodes)?;
    let resume_from = if o.resume {
        last_checkpoint(&o.out)
    } else {
        None
    };
    let policy_dir = resume_from
        .as_ref()
        .map_or(o.policy.clone(), |(_, d)| d.clone());
    let smolvla = models::registry::model_type(&policy_dir).as_deref() == Some("smolvla");
    let (mut t, encoded, reused) = if smolvla {
        if c.train_text_encoder || o.feature_cache.is_some() {
            return Err(invalid(
                "a SmolVLA checkpoint trains without train_text_encoder or a feature cache (its frames go through the frozen VLM every step)",
            ));
        }
        let t = SmolVlaTrainer::new(ctx, &policy_dir, c.clone(), &ds, resume_from.is_none())?;
        (Learner::SmolVla(Box::new(t)), 0, 0)
    } else {
        let policy = ParaVla::load_as(ctx, &policy_dir, true)?;
        let normalization = match &resume_from {
            Some(_) => policy.normalization.clone(),
            None => ds.normalization(),
        };
        let input = crate::features::VisionInput::of(c, policy.dinov2.layers());
        let feats = Features::compute(
            &policy,
            &ds,
            16,
            o.feature_cache.as_deref(),
            input,
            |done, total| on(Event::Features { done, total }),
        )?;
        on(Event::FeaturesReady {
            encoded: feats.encoded,
            reused: feats.reused,
        });
        let (encoded, reused) = (feats.encoded, feats.reused);
        let t = Trainer::new(policy, c.clone(), normalization, ds.samples.len())?;
        (Learner::ParaVla(Box::new(t), feats), encoded, reused)
    };
    let metrics = o.out.join("metrics.jsonl");
    let mut losses = match &resume_from {
        Some((step, dir)) => {
            t.restore(&dir.join("optimizer.safetensors"), *step)?;
            on(Event::Resumed { step: *step });
            truncate_metrics(&metrics, *step)?
        }
        None => {
            let _ = std::fs::remove_file(&metrics);
            vec![]
        }
    };
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&metrics)
        .map_err(|e| file_err(metrics.display(), e))?;
    let start = std::time::Instant::now();
    let mut first = losses.first().copied();
    let mut interrupted = false;
    while t.steps() < c.steps {
        let s = t.step(&ds)?;
        let line = metrics_record(&s, start.elapsed().as_secs_f64()).to_string() + "\n";
        log.write_all(line.as_bytes())
            .and_then(|_| log.flush())
            .map_err(|e| file_err(metrics.display(), e))?;
        losses.push(s.loss);
        first.get_or_insert(s.loss);
        on(Event::Step(&s));
        let stopping = stop.load(Ordering::Relaxed);
        if s.step % c.save_every == 0 || s.step == c.steps || stopping {
            let dir = o.out.join("checkpoints").join(format!("step-{}", s.step));
            save(&t, c.seed, &dir)?;
            write(&o.out.join("loss.svg"), &loss_svg(&losses))?;
            on(Event::Saved {
                step: s.step,
                dir: &dir,
            });
        }
        if stopping && t.steps() < c.steps {
            interrupted = true;
            break;
        }
    }
    let final_dir = if interrupted {
        None
    } else {
        let d = o.out.join("final");
        t.save_policy(&d)?;
        write(&o.out.join("loss.svg"), &loss_svg(&losses))?;
        Some(d)
    };
    if losses.is_empty() {
        return Err(invalid("no steps were run"));
    }
    Ok(RunSummary {
        steps: t.steps(),
        first_loss: first,
        last_loss: losses.last().copied(),
        final_dir,
        interrupted,
        encoded,
        reused,
    })
}
