//! `paravla init paravla` and `paravla act`.

use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context as _, Result};
use clap::{Args, Subcommand, ValueEnum};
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
    /// ParaVLA checkpoint folder, or a SmolVLA folder in lerobot's layout.
    #[arg(long)]
    policy: PathBuf,
    /// SmolVLA: the initial noise (safetensors `noise` F32 (B, chunk, max_action_dim)) instead
    /// of drawing it from (episode_seed, step), to compare with lerobot's
    /// `predict_action_chunk(batch, noise=...)`.
    #[arg(long)]
    noise: Option<PathBuf>,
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
    if models::registry::model_type(&a.policy).as_deref() == Some("smolvla") {
        return act_smolvla(&ctx, &a);
    }
    if a.noise.is_some() {
        bail!("--noise is read for SmolVLA policies only");
    }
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

/// `paravla act` on a SmolVLA folder (docs/act-format.md, "SmolVLA"): frames as lerobot's
/// policies take them or as the simulator gives them, the raw state, the instructions.
fn act_smolvla(ctx: &engine::Context, a: &ActArgs) -> Result<()> {
    use models::smolvla::policy::FloatFrames;
    use models::smolvla::SmolVlaPolicy;
    use safetensors::{Dtype, SafeTensors};
    let name = a.obs.display().to_string();
    let bytes = std::fs::read(&a.obs).with_context(|| name.clone())?;
    let instructions = act_file::read_instructions(&name, &bytes)?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| anyhow::anyhow!("{name}: {e}"))?;
    let b = instructions.len();
    let f32_of = |t: &safetensors::tensor::TensorView| -> Vec<f32> {
        bytemuck::pod_collect_to_vec(t.data())
    };
    let mut p = SmolVlaPolicy::load(ctx, &a.policy)?;
    let c = p.model.config.clone();
    // frames: the policy's camera keys as F32 (B, 3, H, W), or agentview/wrist U8 (B, S, S, 3)
    let mut images: Vec<Vec<f32>> = Vec::new();
    let mut size = None;
    for (i, key) in c.cameras.iter().enumerate() {
        let f = if let Ok(t) = st.tensor(key) {
            match (t.dtype(), t.shape()) {
                (Dtype::F32, [bb, 3, h, w]) if *bb == b => {
                    size = Some((*h, *w));
                    f32_of(&t)
                }
                (d, s) => bail!(
                    "{name}: tensor `{key}` is {d:?} {s:?}, expected F32 ({b}, 3, H, W) in [0, 1]"
                ),
            }
        } else {
            let alt = ["agentview", "wrist"].get(i).copied().unwrap_or("");
            let t = st.tensor(alt).map_err(|_| {
                anyhow::anyhow!(
                    "{name}: neither `{key}` (F32 (B, 3, H, W)) nor `{alt}` (U8 (B, S, S, 3))"
                )
            })?;
            match (t.dtype(), t.shape()) {
                (Dtype::U8, [bb, h, w, 3]) if *bb == b => {
                    size = Some((*h, *w));
                    let (h, w) = (*h, *w);
                    models::smolvla::policy::unit_chw(t.data(), b, h, w)
                }
                (d, s) => {
                    bail!("{name}: tensor `{alt}` is {d:?} {s:?}, expected U8 ({b}, S, S, 3)")
                }
            }
        };
        images.push(f);
    }
    let size = size.context("no cameras")?;
    let state_key = if st.tensor("observation.state").is_ok() {
        "observation.state"
    } else {
        "state"
    };
    let t = st.tensor(state_key).map_err(|_| {
        anyhow::anyhow!("{name}: no `observation.state` (or `state`) F32 (B, state_dim)")
    })?;
    let width = match (t.dtype(), t.shape()) {
        (Dtype::F32, [bb, w]) if *bb == b => *w,
        (d, s) => {
            bail!("{name}: tensor `{state_key}` is {d:?} {s:?}, expected F32 ({b}, state_dim)")
        }
    };
    let state = f32_of(&t);
    let per = c.chunk * c.max_action_dim;
    let noise: Vec<f32> = match &a.noise {
        Some(path) => {
            let nb = std::fs::read(path).with_context(|| path.display().to_string())?;
            let ns = SafeTensors::deserialize(&nb)
                .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
            let t = ns
                .tensor("noise")
                .map_err(|_| anyhow::anyhow!("{}: tensor `noise` is missing", path.display()))?;
            if t.dtype() != Dtype::F32 || t.shape() != [b, c.chunk, c.max_action_dim] {
                bail!(
                    "{}: tensor `noise` is {:?} {:?}, expected F32 ({b}, {}, {})",
                    path.display(),
                    t.dtype(),
                    t.shape(),
                    c.chunk,
                    c.max_action_dim
                );
            }
            f32_of(&t)
        }
        None => {
            let ints = |key: &str| -> Vec<u64> {
                st.tensor(key)
                    .ok()
                    .filter(|t| t.dtype() == Dtype::I64)
                    .map(|t| {
                        t.data()
                            .chunks_exact(8)
                            .map(|c| i64::from_le_bytes(c.try_into().unwrap()) as u64)
                            .collect()
                    })
                    .unwrap_or_else(|| vec![0; b])
            };
            let (seeds, steps) = (ints("episode_seed"), ints("step"));
            (0..b)
                .flat_map(|i| models::paravla::flow_noise(seeds[i], steps[i], per))
                .collect()
        }
    };
    let refs: Vec<&str> = instructions.iter().map(String::as_str).collect();
    let frames = FloatFrames {
        images: images.iter().map(Vec::as_slice).collect(),
        size,
    };
    let t0 = Instant::now();
    let flat = p.chunks_from_frames(&frames, &state, width, &refs, None, &noise)?;
    let secs = t0.elapsed().as_secs_f64();
    let ad = c.action_dim;
    if let Some(i) = flat.iter().position(|v| !v.is_finite()) {
        bail!(
            "tensor `chunk`: value {i} is {}; refusing to write {}",
            flat[i],
            a.out.display()
        );
    }
    let chunks: Vec<Vec<Vec<f64>>> = flat
        .chunks(c.chunk * ad)
        .map(|ch| {
            ch.chunks(ad)
                .map(|v| v.iter().map(|&x| x as f64).collect())
                .collect()
        })
        .collect();
    let meta: HashMap<String, String> = [
        ("policy".to_string(), a.policy.display().to_string()),
        ("adapter".to_string(), ctx.adapter_info().name.clone()),
    ]
    .into();
    act_file::write_actions(&a.out, &chunks, c.n_action_steps, meta)?;
    println!(
        "{b} observation(s) → {} ({}×{ad} chunks, {} executed); {:.1} ms, {} submit(s), {} dispatches",
        a.out.display(),
        c.chunk,
        c.n_action_steps,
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
    /// Temporal ensembling's order: `oldest` weighs the oldest prediction of a step most
    /// (ACT's), `newest` the newest (default: the source's).
    #[arg(long, value_enum)]
    ensembling: Option<EnsemblingOrder>,
}

#[derive(Clone, Copy, ValueEnum)]
pub enum EnsemblingOrder {
    Oldest,
    Newest,
}

pub fn pack(a: PackArgs) -> Result<()> {
    let cfg = paravla::pack(
        &a.policy,
        &a.out,
        &paravla::PackOptions {
            dtype: a.dtype.into(),
            link: a.link,
            flow_steps: a.flow_steps,
            oldest_first: a.ensembling.map(|e| matches!(e, EnsemblingOrder::Oldest)),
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
