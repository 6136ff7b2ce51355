//! `paravla encode-text`, `paravla tokenize`, `paravla encode-image`.

use std::path::PathBuf;

use anyhow::{bail, Context as _, Result};
use clap::Args;
use models::t5::TokenBatch;
use models::text::TextEncoder;
use models::tokenizer::TextTokenizer;
use serde_json::json;

use crate::DeviceArgs;

#[derive(Args)]
pub struct EncodeTextArgs {
    /// Hugging Face text encoder folder, T5 or BERT by its config's model_type (config.json,
    /// model.safetensors; tokenizer.json for --text).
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
                    .enumerate()
                    .map(|(j, x)| {
                        let n = x.as_u64().with_context(|| {
                            format!(
                                "{}: {k}[{i}][{j}] is {x}, not a non-negative integer",
                                path.display()
                            )
                        })?;
                        u32::try_from(n).ok().with_context(|| {
                            format!(
                                "{}: {k}[{i}][{j}] = {n} does not fit a u32 token id",
                                path.display()
                            )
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
    if let Some((i, j, m)) = mask
        .iter()
        .enumerate()
        .find_map(|(i, r)| r.iter().position(|&m| m > 1).map(|j| (i, j, r[j])))
    {
        bail!(
            "{}: attention_mask[{i}][{j}] = {m} (masks are 0 or 1)",
            path.display()
        );
    }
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
    let enc = TextEncoder::load(&ctx, &a.encoder)?;
    let batch = match &a.input_ids {
        Some(p) => ids_from_json(p)?,
        None => {
            if a.text.is_empty() {
                bail!("give --text \"...\" or --input-ids FILE.json");
            }
            let tok = TextTokenizer::from_file(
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
    let (b, l, d) = (batch.ids.len(), batch.len(), enc.width());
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
        "encoded {b} sequence(s) of length {l} with {} ({}, {:?}) -> {}",
        a.encoder.display(),
        enc.kind(),
        ctx.backend(),
        a.out.display()
    );
    Ok(())
}

pub fn tokenize(a: TokenizeArgs) -> Result<()> {
    let tok = TextTokenizer::from_file(&a.tokenizer)?;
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
    /// Side of the square input (a multiple of the patch size, 14).
    #[arg(long, default_value_t = 224, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..=4096))]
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
