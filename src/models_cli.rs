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
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(
                &json!({"config": a.config, "adapter": info.name, "backend": format!("{:?}", info.backend), "weight_bytes": enc.weight_bytes(), "embedding_bytes_host": cfg.vocab_size * cfg.d_model * 4, "results": rows})
            )?
        );
    }
    Ok(())
}
