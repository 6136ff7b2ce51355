//! `paravla init paravla`, `paravla act` and `paravla bench policy`.

use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context as _, Result};
use clap::{Args, Subcommand};
use engine::{DType, Recorder, Tensor};
use models::checkpoint::Checkpoint;
use models::dinov2::{Dinov2, Dinov2Config};
use models::expert::{Caching, Expert, ExpertConfig, KeyValues, TextInput};
use models::paravla::{self, InitOptions, ParaVla, Preset};
use models::preprocess::{Preprocess, Resize};
use models::{Frames, Observation};
use safetensors::SafeTensors;
use serde_json::json;

use crate::{DeviceArgs, WeightDtype};

#[derive(Subcommand)]
pub enum InitCommand {
    /// A random-initialised ParaVLA checkpoint (docs/paravla-checkpoint.md).
    Paravla(InitParavlaArgs),
}

#[derive(Args)]
pub struct InitParavlaArgs {
    /// paper-a (d = 384, adaLN on sa/mlp), paper-b (d = 1024, adaLN everywhere) or tiny (small
    /// random encoders written beside it).
    #[arg(long)]
    config: String,
    #[arg(long)]
    out: PathBuf,
    /// Hugging Face T5 folder (paper configs; default: random t5-large at load).
    #[arg(long)]
    t5: Option<PathBuf>,
    /// Hugging Face DINOv2 folder (paper configs; default: random dinov2-large at load).
    #[arg(long)]
    dinov2: Option<PathBuf>,
    /// tokenizer.json to copy into the checkpoint.
    #[arg(long)]
    tokenizer: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Storage dtype of the weights.
    #[arg(long, value_enum, default_value = "f32")]
    dtype: WeightDtype,
    /// Std of the adaLN weights (0 = adaLN-zero, the training initialisation).
    #[arg(long, default_value_t = 0.0)]
    ada_std: f32,
}

fn dtype_of(d: WeightDtype) -> DType {
    match d {
        WeightDtype::F32 => DType::F32,
        WeightDtype::F16 => DType::F16,
        WeightDtype::Bf16 => DType::BF16,
    }
}

pub fn init(c: InitCommand) -> Result<()> {
    let InitCommand::Paravla(a) = c;
    let preset = Preset::parse(&a.config)
        .with_context(|| format!("--config {:?}: paper-a, paper-b or tiny", a.config))?;
    let cfg = paravla::init(
        &a.out,
        &InitOptions {
            preset,
            seed: a.seed,
            t5: a.t5,
            dinov2: a.dinov2,
            tokenizer: a.tokenizer,
            dtype: dtype_of(a.dtype),
            ada_std: a.ada_std,
        },
    )?;
    let e = preset.expert();
    println!(
        "wrote {} ({}: expert d={} blocks={} heads={} {:.2}M parameters; text {:?}; vision {:?})",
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
    /// Observations: safetensors with `state` F32 (B, 8), `agentview` and `wrist` U8
    /// (B, S, S, 3) in the policy's orientation, optional `episode_seed` and `step` I64 (B,),
    /// and metadata `instructions` (a JSON list of B strings).
    #[arg(long)]
    obs: PathBuf,
    /// Output safetensors: `chunk` F32 (B, C, A) and `actions` F32 (B, execute, A).
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    device: DeviceArgs,
}

fn read_obs(path: &PathBuf) -> Result<Vec<Observation>> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let (_, meta) = SafeTensors::read_metadata(&bytes)
        .with_context(|| format!("{}: not a safetensors file", path.display()))?;
    let st = SafeTensors::deserialize(&bytes)?;
    let instr: Vec<String> = meta
        .metadata()
        .as_ref()
        .and_then(|m| m.get("instructions"))
        .map(|s| serde_json::from_str(s))
        .transpose()
        .with_context(|| {
            format!(
                "{}: metadata `instructions` is not a JSON list of strings",
                path.display()
            )
        })?
        .with_context(|| format!("{}: metadata `instructions` is missing", path.display()))?;
    let tensor = |name: &str| {
        st.tensor(name)
            .with_context(|| format!("{}: tensor `{name}` is missing", path.display()))
    };
    let state = tensor("state")?;
    let b = instr.len();
    if state.dtype() != safetensors::Dtype::F32 || state.shape() != [b, 8] {
        bail!(
            "{}: tensor `state` is {:?} {:?}, expected F32 [{b}, 8] (one row per instruction)",
            path.display(),
            state.dtype(),
            state.shape()
        );
    }
    let states: Vec<f32> = bytemuck::pod_collect_to_vec(state.data());
    let mut images = HashMap::new();
    for cam in ["agentview", "wrist"] {
        let t = tensor(cam)?;
        let s = t.shape();
        if t.dtype() != safetensors::Dtype::U8
            || s.len() != 4
            || s[0] != b
            || s[1] != s[2]
            || s[3] != 3
        {
            bail!(
                "{}: tensor `{cam}` is {:?} {s:?}, expected U8 [{b}, S, S, 3]",
                path.display(),
                t.dtype()
            );
        }
        images.insert(cam, (s[1], t.data().to_vec()));
    }
    let ints = |name: &str| -> Result<Vec<i64>> {
        match st.tensor(name) {
            Err(_) => Ok(vec![0; b]),
            Ok(t) if t.dtype() == safetensors::Dtype::I64 && t.shape() == [b] => {
                Ok(bytemuck::pod_collect_to_vec(t.data()))
            }
            Ok(t) => bail!(
                "{}: tensor `{name}` is {:?} {:?}, expected I64 [{b}]",
                path.display(),
                t.dtype(),
                t.shape()
            ),
        }
    };
    let (seeds, steps) = (ints("episode_seed")?, ints("step")?);
    let (size, av) = &images["agentview"];
    let (wsize, wr) = &images["wrist"];
    if size != wsize {
        bail!(
            "{}: agentview is {size}² but wrist is {wsize}²",
            path.display()
        );
    }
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
                size: *size,
                agentview: av[i * px..(i + 1) * px].to_vec(),
                wrist: wr[i * px..(i + 1) * px].to_vec(),
            }),
            privileged: None,
        })
        .collect())
}

pub fn act(a: ActArgs) -> Result<()> {
    let ctx = a.device.context()?;
    let obs = read_obs(&a.obs)?;
    let mut p = ParaVla::load(&ctx, &a.policy)?;
    let t = Instant::now();
    let chunks = p.chunks(&obs)?;
    let secs = t.elapsed().as_secs_f64();
    let (c, ad) = (p.expert.config.chunk, p.expert.config.action_dim);
    let exec = p.config.execute;
    let chunk: Vec<f32> = chunks
        .iter()
        .flatten()
        .flatten()
        .map(|v| *v as f32)
        .collect();
    let actions: Vec<f32> = chunks
        .iter()
        .flat_map(|ch| ch[..exec].iter().flatten().map(|v| *v as f32))
        .collect();
    let b = obs.len();
    let meta: HashMap<String, String> = [
        ("policy".to_string(), a.policy.display().to_string()),
        ("adapter".to_string(), ctx.adapter_info().name.clone()),
    ]
    .into();
    let views = [
        ("chunk", vec![b, c, ad], chunk),
        ("actions", vec![b, exec, ad], actions),
    ];
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = views
        .into_iter()
        .map(|(n, s, v)| (n.to_string(), s, bytemuck::cast_slice(&v).to_vec()))
        .collect();
    let tv: Vec<(String, safetensors::tensor::TensorView<'_>)> = bytes
        .iter()
        .map(|(n, s, d)| {
            Ok((
                n.clone(),
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), d)?,
            ))
        })
        .collect::<Result<_>>()?;
    safetensors::serialize_to_file(tv, Some(meta), &a.out)
        .with_context(|| format!("writing {}", a.out.display()))?;
    println!(
        "{b} observation(s) → {} ({c}×{ad} chunks, {exec} executed); {:.1} ms, {} submit(s), {} dispatches",
        a.out.display(),
        secs * 1e3,
        p.last_submits,
        p.last_dispatches
    );
    Ok(())
}

#[derive(Args)]
pub struct BenchPolicyArgs {
    /// paper-a or paper-b (random weights, real sizes: DINOv2-L + the expert), or tiny.
    #[arg(long, default_value = "paper-a")]
    config: String,
    /// Environments per control step.
    #[arg(long, default_value = "1,4,16", value_delimiter = ',')]
    batch: Vec<usize>,
    /// Euler steps.
    #[arg(long, default_value_t = 20)]
    steps: usize,
    /// Text tokens (the worst case of models.md §8 is 64).
    #[arg(long, default_value_t = 64)]
    text_tokens: usize,
    /// Timed repetitions per batch size (the median is reported).
    #[arg(long, default_value_t = 3)]
    repeat: usize,
    /// Skip the untimed warm-up run (software adapters, where one step takes minutes).
    #[arg(long)]
    no_warmup: bool,
    /// Storage dtype of the expert's weights (the random DINOv2-L is f32).
    #[arg(long, value_enum, default_value = "f32")]
    dtype: WeightDtype,
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    device: DeviceArgs,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

/// Seconds from submit to the read-back of `out` (GPU work of one recording).
fn run(rec: Recorder, out: &Tensor) -> Result<(f64, u32)> {
    let mut rec = rec;
    let r = rec.read(out);
    let n = rec.dispatches();
    let t = Instant::now();
    rec.submit();
    r.wait()?;
    Ok((t.elapsed().as_secs_f64(), n))
}

pub fn bench_policy(a: BenchPolicyArgs) -> Result<()> {
    let (ec, dino_cfg) = match a.config.as_str() {
        "paper-a" => (ExpertConfig::paper_a(), Dinov2Config::large()),
        "paper-b" => (ExpertConfig::paper_b(), Dinov2Config::large()),
        // the tiny checkpoint's sizes (`paravla init paravla --config tiny`): a quick check
        "tiny" => {
            let e = Preset::Tiny.expert();
            let d = Dinov2Config {
                hidden: e.vis_dim,
                layers: 2,
                heads: 4,
                mlp_hidden: 4 * e.vis_dim,
                grid: 16,
                ..Dinov2Config::large()
            };
            (e, d)
        }
        o => bail!("--config {o:?}: paper-a, paper-b or tiny"),
    };
    let ctx = a.device.context()?;
    let info = ctx.adapter_info().clone();
    let dtype = dtype_of(a.dtype);
    let t0 = Instant::now();
    let dino = Dinov2::random(&ctx, dino_cfg.clone(), 7)?;
    let ck = Checkpoint::from_tensors("random expert", &ec.random_tensors(3, 0.02, 0.02))?;
    let ck = if dtype == DType::F32 {
        ck
    } else {
        // re-encode the expert in the requested storage dtype
        let tensors: Vec<models::checkpoint::NamedTensor> = ec
            .tensor_shapes()
            .into_iter()
            .map(|(name, shape)| {
                let data = ck.f32s(&name, &shape)?;
                Ok(models::checkpoint::NamedTensor { name, shape, data })
            })
            .collect::<Result<_>>()?;
        let bytes = models::checkpoint::serialize(&tensors, dtype, "random expert")?;
        let dir = std::env::temp_dir().join(format!("paravla-bench-{}", std::process::id()));
        std::fs::create_dir_all(&dir)?;
        std::fs::write(dir.join("model.safetensors"), bytes)?;
        let c = Checkpoint::open(&dir)?;
        let _ = std::fs::remove_dir_all(&dir);
        c
    };
    let expert = Expert::load(&ctx, &ck, ec.heads, ec.eps)?;
    drop(ck);
    let pre = Preprocess::new(&ctx, Resize::Bilinear, 224);
    // the instruction's K/V, once per task (not part of a control step)
    let t5 = ctx.upload_f32(
        &[a.text_tokens, ec.txt_dim],
        &engine::rng::normal(11, 0, 0, a.text_tokens * ec.txt_dim),
    )?;
    let mut rec = ctx.recorder("text kv");
    let kv = expert.text_kv(&mut rec, &t5)?;
    rec.submit();
    let setup = t0.elapsed().as_secs_f64();
    let tokens = 2 * 257;
    let (once, per_step) = ec.flops(tokens, a.text_tokens, a.steps);
    let dino_flop = 2.0 * dino_cfg.flops(224, 224);
    let weight_bytes = dino.weight_bytes() + expert.weight_bytes();
    if !a.json {
        println!(
            "ParaVLA {} (random weights, {:?}) on {} ({:?}); {} Euler steps, {} text tokens; setup {:.1} s",
            a.config, dtype, info.name, info.backend, a.steps, a.text_tokens, setup
        );
        println!(
            "weights: DINOv2 {:.1} MB + expert {:.1} MB ({:.2}M parameters)",
            dino.weight_bytes() as f64 / 1e6,
            expert.weight_bytes() as f64 / 1e6,
            ec.params() as f64 / 1e6
        );
        println!(
            "{:>5} {:>11} {:>10} {:>10} {:>10} {:>10} {:>8} {:>7} {:>8}",
            "batch",
            "ms/step",
            "dinov2",
            "expert",
            "overhead",
            "ms/env",
            "GFLOP/s",
            "submits",
            "disp"
        );
    }
    let mut rows = Vec::new();
    for &b in &a.batch {
        let frames: Vec<u8> = engine::rng::normal(5, b as u64, 0, 2 * b * 224 * 224 * 3)
            .iter()
            .map(|v| (128.0 + 50.0 * v).clamp(0.0, 255.0) as u8)
            .collect();
        let state = ctx.upload_f32(
            &[b, ec.state_dim],
            &engine::rng::normal(6, 0, 0, b * ec.state_dim),
        )?;
        let noise_host: Vec<f32> = (0..b)
            .flat_map(|e| paravla::flow_noise(e as u64, 0, ec.chunk * ec.action_dim))
            .collect();
        let kvs = vec![kv.as_slice(); b];
        let mut full = Vec::new();
        let mut dino_t = Vec::new();
        let mut expert_t = Vec::new();
        let mut record_t = Vec::new();
        let mut disp = 0;
        let skip = usize::from(!a.no_warmup);
        // preprocessing and DINOv2 on both cameras: (B, 2·257, vis_dim)
        let record_dino = |rec: &mut Recorder, f: &Tensor| -> Result<Tensor> {
            let px = pre.record(rec, f, 2 * b, 224, 224)?;
            let (vis, _) = dino.forward(rec, &px, false)?;
            Ok(vis)
        };
        let record_expert = |rec: &mut Recorder,
                             vis: &Tensor,
                             text: &KeyValues,
                             noise: &Tensor|
         -> Result<Tensor> {
            let vis = vis.reshape(&[b, tokens, ec.vis_dim])?;
            Ok(expert.sample(
                rec,
                noise,
                &vis,
                TextInput::Cached(text),
                &state,
                a.steps,
                Caching::default(),
            )?)
        };
        for rep in 0..a.repeat.max(1) + skip {
            // the whole control step as the policy records it: upload, preprocess, DINOv2,
            // expert (20 steps), read-back; one submit
            let t = Instant::now();
            let mut rec = ctx.recorder("control step");
            let text = expert.batch_text(&mut rec, &kvs, true)?;
            // the frame upload is part of a control step
            let f = ctx.upload_rgb8(2 * b, 224, 224, &frames)?;
            let vis = record_dino(&mut rec, &f)?;
            let noise = ctx.upload_f32(&[b, ec.chunk, ec.action_dim], &noise_host)?;
            let x = record_expert(&mut rec, &vis, &text, &noise)?;
            let recorded = t.elapsed().as_secs_f64();
            let (_, n) = run(rec, &x)?;
            let total = t.elapsed().as_secs_f64();
            disp = n;
            // DINOv2 alone (preprocess included), then the expert alone on its output
            let mut rec = ctx.recorder("dinov2 only");
            let vis = record_dino(&mut rec, &f)?;
            let td = Instant::now();
            run(rec, &vis)?;
            let dt = td.elapsed().as_secs_f64();
            let te = Instant::now();
            let mut rec = ctx.recorder("expert only");
            let x = record_expert(&mut rec, &vis, &text, &noise)?;
            run(rec, &x)?;
            let et = te.elapsed().as_secs_f64();
            if rep >= skip {
                full.push(total);
                dino_t.push(dt);
                expert_t.push(et);
                record_t.push(recorded);
            }
        }
        let (tot, d, e, r) = (
            median(full),
            median(dino_t),
            median(expert_t),
            median(record_t),
        );
        let flop = b as f64 * (dino_flop + once + a.steps as f64 * per_step);
        let overhead = (tot - d - e).max(0.0);
        if !a.json {
            println!(
                "{b:>5} {:>11.1} {:>10.1} {:>10.1} {:>10.1} {:>10.1} {:>8.2} {:>7} {:>8}",
                tot * 1e3,
                d * 1e3,
                e * 1e3,
                overhead * 1e3,
                tot * 1e3 / b as f64,
                flop / tot * 1e-9,
                1,
                disp
            );
        }
        rows.push(json!({
            "batch": b, "ms_per_step": tot * 1e3, "dinov2_ms": d * 1e3, "expert_ms": e * 1e3,
            "overhead_ms": overhead * 1e3, "record_ms": r * 1e3, "ms_per_env": tot * 1e3 / b as f64,
            "gflop": flop * 1e-9, "gflops": flop / tot * 1e-9, "submits": 1, "dispatches": disp,
        }));
    }
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&json!({
                "config": a.config, "adapter": info.name, "backend": format!("{:?}", info.backend),
                "dtype": format!("{dtype:?}"), "steps": a.steps, "text_tokens": a.text_tokens,
                "weight_bytes": weight_bytes, "expert_params": ec.params(),
                "flop_per_env": { "dinov2": dino_flop, "expert_once": once, "expert_per_step": per_step },
                "results": rows,
            }))?
        );
    }
    Ok(())
}
