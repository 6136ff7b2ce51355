//! `paravla init paravla` and `paravla act`.

use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context as _, Result};
use clap::{Args, Subcommand};
use models::paravla::{self, act_file, InitOptions, ParaVla, Preset};

use crate::{DeviceArgs, WeightDtype};

#[derive(Subcommand)]
pub enum InitCommand {
    /// A random-initialised ParaVLA checkpoint (docs/paravla-checkpoint.md).
    Paravla(InitParavlaArgs),
    /// A random-initialised SmolVLA policy in lerobot's layout, native, Native+T5 or GSR
    /// (docs/models/smolvla.md).
    Smolvla(InitSmolvlaArgs),
}

#[derive(Args)]
pub struct InitSmolvlaArgs {
    /// base (smolvla_base's sizes: SmolVLM2-500M, 16 VLM layers, a 720-wide expert) or tiny.
    #[arg(long, default_value = "base")]
    config: String,
    /// native (lerobot's), native-t5 (the instruction in the VLM and the grounding) or gsr (the
    /// neutral prompt in the VLM, the instruction through the frozen text encoder).
    #[arg(long, default_value = "native")]
    variant: String,
    #[arg(long)]
    out: PathBuf,
    /// Hugging Face text encoder folder for native-t5 / gsr (default: random T5-large for base,
    /// a small random T5 written beside the policy for tiny).
    #[arg(long)]
    text_encoder: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Storage dtype of the weights (lerobot's smolvla_base: bf16).
    #[arg(long, value_enum, default_value = "bf16")]
    dtype: WeightDtype,
    /// Side of the square camera frames (lerobot's LIBERO datasets: 256).
    #[arg(long, default_value_t = 256)]
    frame: usize,
}

fn init_smolvla(a: InitSmolvlaArgs) -> Result<()> {
    use models::smolvla::config::GsrVariant;
    use models::smolvla::init::{init, SmolVlaInit, SmolVlaPreset};
    let preset = SmolVlaPreset::parse(&a.config)
        .with_context(|| format!("--config {:?}: base or tiny", a.config))?;
    let variant = match a.variant.as_str() {
        "native" => None,
        "native-t5" => Some(GsrVariant::NativeT5),
        "gsr" => Some(GsrVariant::Gsr),
        v => bail!("--variant {v:?}: native, native-t5 or gsr"),
    };
    let t = Instant::now();
    init(
        &a.out,
        &SmolVlaInit {
            preset,
            variant,
            text_encoder: a.text_encoder,
            seed: a.seed,
            dtype: a.dtype.into(),
            frame: a.frame,
        },
    )?;
    println!(
        "wrote {} (SmolVLA {}, {}) in {:.1} s",
        a.out.display(),
        a.config,
        a.variant,
        t.elapsed().as_secs_f64()
    );
    Ok(())
}

#[derive(Args)]
pub struct InitParavlaArgs {
    /// paper-a (d = 384, adaLN on sa/mlp), paper-b (d = 1024, adaLN everywhere), tiny (small
    /// random encoders written beside it) or mini (ParaVLA-mini: a 4-block d = 128 expert over
    /// --text-encoder and a small random DINOv2 at 98 px).
    #[arg(long)]
    config: String,
    #[arg(long)]
    out: PathBuf,
    /// Hugging Face text encoder folder, T5 or BERT (e.g. third_party/all-MiniLM-L6-v2, which
    /// setup fetches); its tokenizer.json is used unless --tokenizer is given. Default: random
    /// t5-large at load (paper configs), a small random T5 written beside it (tiny).
    #[arg(long, alias = "t5")]
    text_encoder: Option<PathBuf>,
    /// Hugging Face DINOv2 folder (paper configs; default: random dinov2-large at load).
    #[arg(long)]
    dinov2: Option<PathBuf>,
    /// tokenizer.json to copy into the checkpoint.
    #[arg(long)]
    tokenizer: Option<PathBuf>,
    /// Instead of --text-encoder: a BERT text encoder to train from scratch with the expert
    /// (`train_text_encoder = true`), "LAYERS,HIDDEN,HEADS" (e.g. 2,64,4), over --tokenizer's
    /// vocabulary; written into the checkpoint's text_encoder/.
    #[arg(long, value_name = "LAYERS,HIDDEN,HEADS")]
    text_encoder_scratch: Option<String>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Storage dtype of the weights.
    #[arg(long, value_enum, default_value = "f32")]
    dtype: WeightDtype,
    /// Std of the adaLN weights (0 = adaLN-zero, the training initialisation).
    #[arg(long, default_value_t = 0.0)]
    ada_std: f32,
    /// Side of the square frames the policy reads (DINOv2 patch 14: 224 gives a 16×16 grid;
    /// default: the preset's, 224, or 98 for mini).
    #[arg(long)]
    image_size: Option<usize>,
}

pub fn preset(name: &str) -> Result<Preset> {
    Preset::parse(name)
        .with_context(|| format!("--config {name:?}: paper-a, paper-b, tiny or mini"))
}

pub fn init(c: InitCommand) -> Result<()> {
    let a = match c {
        InitCommand::Paravla(a) => a,
        InitCommand::Smolvla(a) => return init_smolvla(a),
    };
    let preset = preset(&a.config)?;
    let text_scratch = match &a.text_encoder_scratch {
        None => None,
        Some(s) => {
            let v: Vec<usize> = s
                .split(',')
                .map(|x| x.trim().parse::<usize>())
                .collect::<std::result::Result<_, _>>()
                .ok()
                .filter(|v: &Vec<usize>| v.len() == 3)
                .with_context(|| {
                    format!(
                        "--text-encoder-scratch {s:?}: expected LAYERS,HIDDEN,HEADS (e.g. 2,64,4)"
                    )
                })?;
            Some((v[0], v[1], v[2]))
        }
    };
    let cfg = paravla::init(
        &a.out,
        &InitOptions {
            preset,
            seed: a.seed,
            text_encoder: a.text_encoder,
            dinov2: a.dinov2,
            tokenizer: a.tokenizer,
            text_scratch,
            image_size: a.image_size.unwrap_or(preset.image_size()),
            dtype: a.dtype.into(),
            ada_std: a.ada_std,
        },
    )?;
    let e = preset.expert();
    println!(
        "wrote {} ({}: expert d={} blocks={} heads={} {:.2}M parameters; text {}; vision {})",
        a.out.display(),
        a.config,
        e.width,
        e.blocks,
        e.heads,
        e.params() as f64 / 1e6,
        cfg.text_encoder,
        cfg.vision_encoder
    );
    Ok(())
}

#[derive(Args)]
pub struct ActArgs {
    /// ParaVLA checkpoint folder.
    #[arg(long)]
    policy: PathBuf,
    /// Observations (docs/act-format.md): safetensors with `state` F32 (B, 8), `agentview` and
    /// `wrist` U8 (B, S, S, 3) in the policy's orientation, optional `episode_seed` and `step`
    /// I64 (B,), and metadata `instructions` (a JSON list of B strings).
    #[arg(long)]
    obs: PathBuf,
    /// Output safetensors: `chunk` F32 (B, C, A) and `actions` F32 (B, execute, A).
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    device: DeviceArgs,
}

pub fn act(a: ActArgs) -> Result<()> {
    let ctx = a.device.context()?;
    let obs = act_file::read_observations(&a.obs)?;
    let mut p = ParaVla::load(&ctx, &a.policy)?;
    let t = Instant::now();
    let chunks = p.chunks(&obs)?;
    let secs = t.elapsed().as_secs_f64();
    // a broken model must not produce a file that looks like actions
    for (i, ch) in chunks.iter().enumerate() {
        if let Some((k, j)) = ch
            .iter()
            .enumerate()
            .find_map(|(k, a)| a.iter().position(|v| !v.is_finite()).map(|j| (k, j)))
        {
            bail!(
                "tensor `chunk`: observation {i}, step {k}, dimension {j} is {}; refusing to write {}",
                ch[k][j],
                a.out.display()
            );
        }
    }
    let (c, ad) = (p.expert.config.chunk, p.expert.config.action_dim);
    let exec = p.config.execute;
    let meta: HashMap<String, String> = [
        ("policy".to_string(), a.policy.display().to_string()),
        ("adapter".to_string(), ctx.adapter_info().name.clone()),
    ]
    .into();
    act_file::write_actions(&a.out, &chunks, exec, meta)?;
    println!(
        "{} observation(s) → {} ({c}×{ad} chunks, {exec} executed); {:.1} ms, {} submit(s), {} dispatches",
        obs.len(),
        a.out.display(),
        secs * 1e3,
        p.last_submits,
        p.last_dispatches
    );
    Ok(())
}

#[derive(Args)]
pub struct PackArgs {
    /// ParaVLA checkpoint folder (e.g. a training run's final/).
    #[arg(long)]
    policy: PathBuf,
    /// The packed folder (created).
    #[arg(long)]
    out: PathBuf,
    /// Storage dtype of the weights (the normalisation statistics stay f32).
    #[arg(long, value_enum, default_value = "f32")]
    dtype: WeightDtype,
    /// Encoders inside these folders are named by a path relative to the packed folder
    /// instead of copied (e.g. third_party, which setup fills).
    #[arg(long)]
    link: Vec<PathBuf>,
    /// Euler steps of the packed policy's flow sampling (default: the source's).
    #[arg(long)]
    flow_steps: Option<usize>,
}

pub fn pack(a: PackArgs) -> Result<()> {
    let cfg = paravla::pack(
        &a.policy,
        &a.out,
        &paravla::PackOptions {
            dtype: a.dtype.into(),
            link: a.link,
            flow_steps: a.flow_steps,
        },
    )?;
    println!(
        "packed {} -> {} (text {}; vision {})",
        a.policy.display(),
        a.out.display(),
        cfg.text_encoder,
        cfg.vision_encoder
    );
    Ok(())
}
