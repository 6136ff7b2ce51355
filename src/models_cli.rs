//! `paravla encode-text`, `paravla tokenize`, `paravla bench t5`.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context as _, Result};
use clap::Args;
use models::t5::{T5Config, T5Encoder, TokenBatch};
use models::tokenizer::T5Tokenizer;
use serde_json::json;

use crate::DeviceArgs;

#[derive(Args)]
pub struct EncodeTextArgs {
    /// Hugging Face T5 folder (config.json, model.safetensors; tokenizer.json for --text).
    #[arg(long)]
    encoder: PathBuf,
    /// Instructions to encode (a padded batch).
    #[arg(long, num_args = 1.., conflicts_with = "input_ids")]
    text: Vec<String>,
    /// JSON {"input_ids": [[...]], "attention_mask": [[...]]} (mask optional).
    #[arg(long)]
    input_ids: Option<PathBuf>,
    /// tokenizer.json (default: the encoder folder's).
    #[arg(long)]
    tokenizer: Option<PathBuf>,
    /// Output safetensors: last_hidden_state (B, L, D) f32, input_ids and attention_mask (B, L) i64.
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    device: DeviceArgs,
}

#[derive(Args)]
pub struct TokenizeArgs {
    #[arg(long)]
    tokenizer: PathBuf,
    #[arg(long)]
    text: String,
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
pub struct BenchT5Args {
    /// t5-large (ReLU) or flan-t5-large (gated GELU); random weights, real configuration.
    #[arg(long, default_value = "t5-large")]
    config: String,
    /// Instruction lengths in tokens.
    #[arg(long, default_value = "1,8,16,32,64", value_delimiter = ',')]
    lengths: Vec<usize>,
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    device: DeviceArgs,
}

fn ids_from_json(path: &PathBuf) -> Result<TokenBatch> {
    let v: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?,
    )
    .with_context(|| format!("{} is not JSON", path.display()))?;
    let rows = |k: &str| -> Result<Option<Vec<Vec<u32>>>> {
        let Some(a) = v.get(k) else { return Ok(None) };
        let a = a
            .as_array()
            .with_context(|| format!("{}: `{k}` must be [[...], ...]", path.display()))?;
        a.iter()
            .enumerate()
            .map(|(i, r)| {
                r.as_array()
                    .with_context(|| format!("{}: {k}[{i}] must be a list", path.display()))?
                    .iter()
                    .map(|x| {
                        x.as_u64().map(|x| x as u32).with_context(|| {
                            format!("{}: {k}[{i}] holds a non-integer", path.display())
                        })
                    })
                    .collect()
            })
            .collect::<Result<Vec<_>>>()
            .map(Some)
    };
    let ids = rows("input_ids")?.with_context(|| format!("{}: no `input_ids`", path.display()))?;
    let mask =
        rows("attention_mask")?.unwrap_or_else(|| ids.iter().map(|r| vec![1; r.len()]).collect());
    if ids.iter().chain(&mask).any(|r| r.len() != ids[0].len()) {
        bail!(
            "{}: every input_ids and attention_mask row must have the same length",
            path.display()
        );
    }
    Ok(TokenBatch { ids, mask })
}

pub fn encode_text(a: EncodeTextArgs) -> Result<()> {
    let ctx = a.device.context()?;
    let enc = T5Encoder::load(&ctx, &a.encoder)?;
    let batch = match &a.input_ids {
        Some(p) => ids_from_json(p)?,
        None => {
            if a.text.is_empty() {
                bail!("give --text \"...\" or --input-ids FILE.json");
            }
            let tok = T5Tokenizer::from_file(
                &a.tokenizer
                    .clone()
                    .unwrap_or_else(|| a.encoder.join("tokenizer.json")),
            )?;
            let seqs = a
                .text
                .iter()
                .map(|t| Ok(tok.encode_instruction(t)?.ids))
                .collect::<Result<Vec<_>>>()?;
            TokenBatch::pad(&seqs)
        }
    };
    let y = enc.encode(&batch)?;
    let (b, l, d) = (batch.ids.len(), batch.len(), enc.config.d_model);
    let yb: Vec<u8> = y.iter().flat_map(|v| v.to_le_bytes()).collect();
    let ib: Vec<u8> = batch
        .ids
        .iter()
        .flatten()
        .flat_map(|&v| (v as i64).to_le_bytes())
        .collect();
    let mb: Vec<u8> = batch
        .mask
        .iter()
        .flatten()
        .flat_map(|&v| (v as i64).to_le_bytes())
        .collect();
    use safetensors::{tensor::TensorView, Dtype};
    let tensors = [
        (
            "last_hidden_state",
            TensorView::new(Dtype::F32, vec![b, l, d], &yb)?,
        ),
        ("input_ids", TensorView::new(Dtype::I64, vec![b, l], &ib)?),
        (
            "attention_mask",
            TensorView::new(Dtype::I64, vec![b, l], &mb)?,
        ),
    ];
    safetensors::serialize_to_file(tensors, None, &a.out)
        .with_context(|| format!("writing {}", a.out.display()))?;
    eprintln!(
        "encoded {b} sequence(s) of length {l} with {} ({:?}) -> {}",
        a.encoder.display(),
        ctx.backend(),
        a.out.display()
    );
    Ok(())
}

pub fn tokenize(a: TokenizeArgs) -> Result<()> {
    let tok = T5Tokenizer::from_file(&a.tokenizer)?;
    let e = tok.encode(&a.text)?;
    if a.json {
        println!(
            "{}",
            serde_json::to_string(&json!({"ids": e.ids, "tokens": e.tokens}))?
        );
    } else {
        for (id, t) in e.ids.iter().zip(&e.tokens) {
            println!("{id:>6}  {t}");
        }
    }
    Ok(())
}

pub fn bench_t5(a: BenchT5Args) -> Result<()> {
    let ctx = a.device.context()?;
    let cfg = match a.config.as_str() {
        "t5-large" => T5Config::t5_large(),
        "flan-t5-large" => T5Config::flan_t5_large(),
        c => bail!("unknown --config `{c}` (t5-large or flan-t5-large)"),
    };
    let t0 = Instant::now();
    let enc = T5Encoder::random(&ctx, cfg.clone(), 7)?;
    let init_s = t0.elapsed().as_secs_f64();
    let info = ctx.adapter_info().clone();
    if !a.json {
        println!("{} on {} ({:?}): {:.2} GB of f32 weights on the device (+ {:.0} MB embedding table on the host), random init {init_s:.1} s", a.config, info.name, info.backend, enc.weight_bytes() as f64 * 1e-9, (cfg.vocab_size * cfg.d_model * 4) as f64 * 1e-6);
        println!(
            "{:>7} {:>10} {:>10} {:>9} {:>8}",
            "tokens", "ms", "GFLOP", "GFLOP/s", "disp"
        );
    }
    let mut rows = Vec::new();
    let mut warmed = false;
    for &l in &a.lengths {
        if l == 0 {
            bail!("lengths must be at least 1");
        }
        let batch = TokenBatch {
            ids: vec![(0..l).map(|i| (i * 37 % cfg.vocab_size) as u32).collect()],
            mask: vec![vec![1; l]],
        };
        if !warmed {
            enc.encode(&batch)?; // compiles the pipelines
            warmed = true;
        }
        let mut rec = ctx.recorder("t5 bench");
        let (y, _) = enc.forward(&mut rec, &batch, false)?;
        let r = rec.read(&y);
        let t = Instant::now();
        let sub = rec.submit();
        r.wait()?;
        let s = t.elapsed().as_secs_f64();
        let flop = cfg.flops(l);
        if !a.json {
            println!(
                "{l:>7} {:>10.2} {:>10.2} {:>9.2} {:>8}",
                s * 1e3,
                flop * 1e-9,
                flop / s * 1e-9,
                sub.dispatches
            );
        }
        rows.push(json!({"tokens": l, "ms": s * 1e3, "gflop": flop * 1e-9, "gflops": flop / s * 1e-9, "dispatches": sub.dispatches, "submits": 1}));
    }
    // padding check at this size: a padded batch of (12, 5) tokens equals each sequence alone
    let a12: Vec<u32> = (0..12).map(|i| (i * 101 % cfg.vocab_size) as u32).collect();
    let a5: Vec<u32> = (0..5)
        .map(|i| (i * 53 % cfg.vocab_size + 7) as u32)
        .collect();
    let padded = enc.encode(&TokenBatch::pad(&[a12.clone(), a5.clone()]))?;
    let d = cfg.d_model;
    let mut worst = 0f32;
    for (s, seq) in [a12, a5].iter().enumerate() {
        let alone = enc.encode(&TokenBatch {
            ids: vec![seq.clone()],
            mask: vec![vec![1; seq.len()]],
        })?;
        let scale = alone.iter().fold(0f32, |m, v| m.max(v.abs()));
        let got = &padded[s * 12 * d..(s * 12 + seq.len()) * d];
        worst = worst.max(
            alone
                .iter()
                .zip(got)
                .map(|(x, y)| (x - y).abs())
                .fold(0f32, f32::max)
                / scale,
        );
    }
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(
                &json!({"config": a.config, "adapter": info.name, "backend": format!("{:?}", info.backend), "weight_bytes": enc.weight_bytes(), "embedding_bytes_host": cfg.vocab_size * cfg.d_model * 4, "results": rows, "padded_vs_unpadded_max_rel_err": worst})
            )?
        );
    } else {
        println!("padded batch (12, 5 tokens) vs each sequence alone: max rel err {worst:.2e}");
    }
    if worst > 1e-5 {
        bail!("padded and unpadded outputs differ by {worst:e} (> 1e-5)");
    }
    Ok(())
}

#[derive(Args)]
pub struct EncodeImageArgs {
    /// Hugging Face DINOv2 folder (Dinov2Model or Dinov2WithRegistersModel).
    #[arg(long)]
    encoder: PathBuf,
    /// safetensors with `pixel_values` (B, 3, H, W) f32, already normalised.
    #[arg(long, conflicts_with = "image")]
    pixels: Option<PathBuf>,
    /// RGB PNG images of one size (a batch), preprocessed on the GPU.
    #[arg(long, num_args = 1..)]
    image: Vec<PathBuf>,
    /// Resize filter for --image: bilinear, bilinear-aa, bicubic, bicubic-aa, resize256-crop224.
    #[arg(long, default_value = "bilinear")]
    resize: String,
    #[arg(long, default_value_t = 224)]
    size: usize,
    /// Output safetensors: last_hidden_state (B, T, D), pooler_output (B, D).
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    device: DeviceArgs,
}

fn read_png(path: &PathBuf) -> Result<(usize, usize, Vec<u8>)> {
    let f = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut reader = png::Decoder::new(std::io::BufReader::new(f))
        .read_info()
        .with_context(|| format!("{} is not a readable PNG", path.display()))?;
    let mut buf = vec![0; reader.output_buffer_size().context("image too large")?];
    let info = reader
        .next_frame(&mut buf)
        .with_context(|| format!("decoding {}", path.display()))?;
    if info.bit_depth != png::BitDepth::Eight || info.color_type != png::ColorType::Rgb {
        bail!(
            "{}: {:?} {:?}, expected 8-bit RGB (3 channels)",
            path.display(),
            info.color_type,
            info.bit_depth
        );
    }
    buf.truncate(info.buffer_size());
    Ok((info.height as usize, info.width as usize, buf))
}

pub fn encode_image(a: EncodeImageArgs) -> Result<()> {
    let ctx = a.device.context()?;
    let m = models::dinov2::Dinov2::load(&ctx, &a.encoder)?;
    let pixels = match (&a.pixels, a.image.is_empty()) {
        (Some(p), _) => {
            let bytes = std::fs::read(p).with_context(|| format!("reading {}", p.display()))?;
            let st = safetensors::SafeTensors::deserialize(&bytes)
                .with_context(|| format!("{} is not safetensors", p.display()))?;
            let t = st
                .tensor("pixel_values")
                .with_context(|| format!("{}: no `pixel_values`", p.display()))?;
            if t.dtype() != safetensors::Dtype::F32 {
                bail!(
                    "{}: pixel_values must be F32, got {:?}",
                    p.display(),
                    t.dtype()
                );
            }
            ctx.upload_view("pixel_values", &t)?
        }
        (None, false) => {
            let imgs = a.image.iter().map(read_png).collect::<Result<Vec<_>>>()?;
            let (h, w) = (imgs[0].0, imgs[0].1);
            if let Some((i, _)) = imgs
                .iter()
                .enumerate()
                .find(|(_, im)| (im.0, im.1) != (h, w))
            {
                bail!(
                    "{} is {}x{}, the first image is {h}x{w}: a batch needs one size",
                    a.image[i].display(),
                    imgs[i].0,
                    imgs[i].1
                );
            }
            let bytes: Vec<u8> = imgs.iter().flat_map(|im| im.2.iter().copied()).collect();
            let resize = models::preprocess::Resize::parse(&a.resize)
                .with_context(|| format!("unknown --resize `{}`", a.resize))?;
            let pre = models::preprocess::Preprocess::new(&ctx, resize, a.size);
            let frames = ctx.upload_rgb8(imgs.len(), h, w, &bytes)?;
            let mut rec = ctx.recorder("preprocess");
            let px = pre.record(&mut rec, &frames, imgs.len(), h, w)?;
            rec.submit();
            px
        }
        (None, true) => bail!("give --pixels FILE.safetensors or --image A.png ..."),
    };
    let (y, pooler) = m.encode(&pixels)?;
    let (b, d) = (pixels.shape()[0], m.config.hidden);
    let t = y.len() / (b * d);
    let yb: Vec<u8> = y.iter().flat_map(|v| v.to_le_bytes()).collect();
    let pb: Vec<u8> = pooler.iter().flat_map(|v| v.to_le_bytes()).collect();
    use safetensors::{tensor::TensorView, Dtype};
    let tensors = [
        (
            "last_hidden_state",
            TensorView::new(Dtype::F32, vec![b, t, d], &yb)?,
        ),
        (
            "pooler_output",
            TensorView::new(Dtype::F32, vec![b, d], &pb)?,
        ),
    ];
    safetensors::serialize_to_file(tensors, None, &a.out)
        .with_context(|| format!("writing {}", a.out.display()))?;
    eprintln!(
        "encoded {b} image(s) -> {} ({b}, {t}, {d})",
        a.out.display()
    );
    Ok(())
}

#[derive(Args)]
pub struct BenchDinoArgs {
    /// Images per forward (both cameras of N environments = 2N).
    #[arg(long, default_value = "1,2,8", value_delimiter = ',')]
    batch: Vec<usize>,
    #[arg(long, default_value_t = 224)]
    size: usize,
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    device: DeviceArgs,
}

pub fn bench_dinov2(a: BenchDinoArgs) -> Result<()> {
    let ctx = a.device.context()?;
    let cfg = models::dinov2::Dinov2Config::large();
    let m = models::dinov2::Dinov2::random(&ctx, cfg.clone(), 7)?;
    let info = ctx.adapter_info().clone();
    if !a.json {
        println!(
            "dinov2-large (random weights) at {0}x{0} on {1} ({2:?})",
            a.size, info.name, info.backend
        );
        println!(
            "{:>6} {:>12} {:>12} {:>9} {:>6}",
            "batch", "ms/forward", "ms/image", "GFLOP/s", "disp"
        );
    }
    let mut rows = Vec::new();
    let mut warmed = false;
    for &b in &a.batch {
        let n = b * 3 * a.size * a.size;
        let px = ctx.upload_f32(
            &[b, 3, a.size, a.size],
            &engine::rng::normal(1, b as u64, 0, n),
        )?;
        if !warmed {
            m.encode(&px)?;
            warmed = true;
        }
        let mut rec = ctx.recorder("dinov2 bench");
        let (y, _) = m.forward(&mut rec, &px, false)?;
        let r = rec.read(&y);
        let t = Instant::now();
        let sub = rec.submit();
        r.wait()?;
        let s = t.elapsed().as_secs_f64();
        let flop = cfg.flops(a.size, a.size) * b as f64;
        if !a.json {
            println!(
                "{b:>6} {:>12.1} {:>12.1} {:>9.2} {:>6}",
                s * 1e3,
                s * 1e3 / b as f64,
                flop / s * 1e-9,
                sub.dispatches
            );
        }
        rows.push(json!({"batch": b, "ms": s * 1e3, "ms_per_image": s * 1e3 / b as f64, "gflop": flop * 1e-9, "gflops": flop / s * 1e-9, "dispatches": sub.dispatches}));
    }
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(
                &json!({"model": "dinov2-large", "size": a.size, "adapter": info.name, "results": rows})
            )?
        );
    }
    Ok(())
}
