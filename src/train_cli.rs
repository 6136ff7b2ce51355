//! `paravla train` and `paravla train grad` (docs/training.md).

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::{Context as _, Result};
use clap::{Args, Subcommand};
use train::run::{self, Event, RunOptions};
use train::TrainConfig;

use crate::DeviceArgs;

#[derive(Args)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct TrainArgs {
    #[command(subcommand)]
    command: Option<TrainCommand>,
    #[command(flatten)]
    run: RunArgs,
}

#[derive(Subcommand)]
enum TrainCommand {
    /// The loss and every trainable tensor's gradient for one batch (explicit noise and times).
    Grad(GradArgs),
}

#[derive(Args)]
struct RunArgs {
    /// The initial checkpoint folder (`paravla init paravla`, or a SmolVLA one in lerobot's
    /// layout: `paravla init smolvla`).
    #[arg(long, required = true)]
    policy: Option<PathBuf>,
    /// A demonstrations folder (`paravla demos record`).
    #[arg(long, required = true)]
    data: Option<PathBuf>,
    /// Only these episodes of the folder: A-B (inclusive, from 0) or A.
    #[arg(long)]
    episodes: Option<String>,
    /// Optimiser steps (overrides the config).
    #[arg(long)]
    steps: Option<u64>,
    /// Samples per step (overrides the config).
    #[arg(long)]
    batch: Option<usize>,
    /// A checkpoint every this many steps (overrides the config).
    #[arg(long)]
    save_every: Option<u64>,
    /// The run folder.
    #[arg(long, required = true)]
    out: Option<PathBuf>,
    /// A train.toml (defaults: lerobot's SmolVLA/pi0 recipe).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Continue the run in --out from its last checkpoint.
    #[arg(long)]
    resume: bool,
    /// Cache the frozen visual features here (f16, one file per episode; reused by later runs).
    /// Without it they are held in memory (f32).
    #[arg(long)]
    feature_cache: Option<PathBuf>,
    #[arg(long)]
    quiet: bool,
    #[command(flatten)]
    device: DeviceArgs,
}

#[derive(Args)]
struct GradArgs {
    #[arg(long)]
    policy: PathBuf,
    /// The batch (safetensors). ParaVLA: vis, text, text_mask, state, actions, noise, t
    /// [, action_is_pad]; SmolVLA: lerobot's keys (observation.images.*, observation.state,
    /// observation.language.tokens/attention_mask, action, noise, time[, text_features,
    /// text_mask]) (docs/training.md).
    #[arg(long)]
    batch: PathBuf,
    /// Where `loss` and `grad.<name>` are written (safetensors).
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    device: DeviceArgs,
}

pub fn run(a: TrainArgs) -> Result<()> {
    match a.command {
        Some(TrainCommand::Grad(g)) => grad(g),
        None => train(a.run),
    }
}

fn grad(a: GradArgs) -> Result<()> {
    let ctx = a.device.context()?;
    let (loss, grads) = train::grad::loss_and_gradients(&ctx, &a.policy, &a.batch)?;
    train::grad::write(&a.out, loss, &grads)?;
    println!(
        "loss {loss:.7}; {} gradients written to {}",
        grads.len(),
        a.out.display()
    );
    Ok(())
}

fn train(a: RunArgs) -> Result<()> {
    let (policy, data, out) = (a.policy.unwrap(), a.data.unwrap(), a.out.unwrap());
    let mut config = match &a.config {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            TrainConfig::from_toml(&text, &p.display().to_string())?
        }
        None if a.resume && out.join("train.toml").is_file() => {
            let p = out.join("train.toml");
            TrainConfig::from_toml(&std::fs::read_to_string(&p)?, &p.display().to_string())?
        }
        None => TrainConfig::default(),
    };
    if let Some(s) = a.steps {
        config.steps = s;
    }
    if let Some(b) = a.batch {
        config.batch = b;
    }
    if let Some(s) = a.save_every {
        config.save_every = s;
    }
    let episodes = a
        .episodes
        .as_deref()
        .map(train::dataset::parse_range)
        .transpose()?;
    let ctx = a.device.context()?;
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        ctrlc::set_handler(move || stop.store(true, Ordering::SeqCst))
            .context("installing the Ctrl-C handler")?;
    }
    let bar = if a.quiet {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(config.steps)
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} {msg}  ETA {eta}")
            .expect("a valid template"),
    );
    let opts = RunOptions {
        policy,
        data,
        episodes,
        out: out.clone(),
        resume: a.resume,
        config,
        feature_cache: a.feature_cache,
    };
    let s = run::run(&ctx, &opts, &stop, |e| match e {
        Event::Features { done, total } => {
            bar.set_message(format!("frozen features {done}/{total}"))
        }
        Event::FeaturesReady { encoded, reused } => bar.println(format!(
            "frozen features: {encoded} episodes encoded, {reused} read from the cache"
        )),
        Event::Resumed { step } => {
            bar.set_position(step);
            bar.println(format!("resumed after step {step}"));
        }
        Event::Step(s) => {
            bar.set_position(s.step);
            bar.set_message(format!(
                "loss {:.4}  lr {:.2e}  |g| {:.3}  {:.1} samples/s",
                s.loss,
                s.lr,
                s.grad_norm,
                s.samples as f64 / s.seconds.max(1e-9)
            ));
        }
        Event::Saved { step, dir } => {
            bar.println(format!("step {step}: checkpoint {}", dir.display()))
        }
    })?;
    bar.finish_and_clear();
    let fmt = |l: Option<f64>| l.map_or("-".into(), |l| format!("{l:.5}"));
    // a SmolVLA run caches no features
    let features = if s.encoded + s.reused > 0 {
        format!(
            "; frozen features of {} episodes encoded, {} from the cache",
            s.encoded, s.reused
        )
    } else {
        String::new()
    };
    println!(
        "{} steps; loss {} → {}{features}; {}",
        s.steps,
        fmt(s.first_loss),
        fmt(s.last_loss),
        match (&s.final_dir, s.interrupted) {
            (Some(d), _) => format!("policy in {}", d.display()),
            (None, true) => format!("stopped; resume with --resume --out {}", out.display()),
            (None, false) => String::new(),
        }
    );
    Ok(())
}
