//! Random-initialised models and checkpoints, kept out of the model files: benchmarks run the
//! encoders at their real sizes with weights drawn on the device (no download), and
//! `paravla init` and the tests write small checkpoints in Hugging Face's and ParaVLA's formats.
//! Every draw is the engine's counter-based Philox, so a seed gives the same weights anywhere.

use std::cell::RefCell;
use std::collections::HashMap;

use engine::ops::{self, Activation, NormKind};
use engine::{Context, Recorder, Tensor};

use crate::bert::BertConfig;
use crate::checkpoint::{NamedTensor, Result};
use crate::dinov2::{self, Dinov2, Dinov2Config};
use crate::expert::ExpertConfig;
use crate::nn::{Attention, LayerNorm, Linear, Mlp};
use crate::t5::{self, T5Config, T5Encoder};

/// Random tensors drawn one Philox stream each (stream 1, 2, … in push order), for writing
/// random-initialised checkpoints under a model's own names.
pub struct RandomTensors {
    seed: u64,
    pub tensors: Vec<NamedTensor>,
}

impl RandomTensors {
    pub fn new(seed: u64) -> Self {
        RandomTensors {
            seed,
            tensors: Vec::new(),
        }
    }

    /// Appends `name` with entries `mean + std·N(0, 1)`.
    pub fn push(&mut self, name: String, shape: Vec<usize>, std: f32, mean: f32) {
        let stream = self.tensors.len() as u64 + 1;
        let n = shape.iter().product();
        let data = engine::rng::normal(self.seed, stream, 0, n)
            .into_iter()
            .map(|v| mean + std * v)
            .collect();
        self.tensors.push(NamedTensor { name, shape, data });
    }

    /// A linear layer's weight N(0, 1/fan_in) and, with `bias_std`, its bias N(0, bias_std²).
    fn linear(&mut self, prefix: &str, n: usize, k: usize, bias_std: Option<f32>) {
        self.push(format!("{prefix}.weight"), vec![n, k], fan_in(k), 0.0);
        if let Some(std) = bias_std {
            self.push(format!("{prefix}.bias"), vec![n], std, 0.0);
        }
    }
}

fn fan_in(k: usize) -> f32 {
    (k as f32).powf(-0.5)
}

/// `n` copies of `v` on the device.
fn filled(ctx: &Context, n: usize, v: f32) -> Result<Tensor> {
    Ok(ctx.upload_f32(&[n], &vec![v; n])?)
}

/// A Hugging Face `config.json` for a T5 encoder.
pub fn t5_hf_config(c: &T5Config) -> serde_json::Value {
    serde_json::json!({
        "architectures": ["T5EncoderModel"],
        "model_type": "t5",
        "d_model": c.d_model,
        "d_kv": c.d_kv,
        "num_heads": c.num_heads,
        "d_ff": c.d_ff,
        "num_layers": c.num_layers,
        "vocab_size": c.vocab_size,
        "relative_attention_num_buckets": c.num_buckets,
        "relative_attention_max_distance": c.max_distance,
        "layer_norm_epsilon": c.eps,
        "feed_forward_proj": if c.gated { "gated-gelu" } else { "relu" },
        "is_gated_act": c.gated,
    })
}

/// Random T5 encoder weights under Hugging Face's names (weights N(0, 1/fan_in), norm weights
/// 1 + N(0, 0.1²), embeddings N(0, 1), position bias N(0, 0.5²)).
pub fn t5_tensors(c: &T5Config, seed: u64) -> Vec<NamedTensor> {
    let (d, inner, ff) = (c.d_model, c.inner(), c.d_ff);
    let mut r = RandomTensors::new(seed);
    r.push("shared.weight".into(), vec![c.vocab_size, d], 1.0, 0.0);
    r.push(
        "encoder.block.0.layer.0.SelfAttention.relative_attention_bias.weight".into(),
        vec![c.num_buckets, c.num_heads],
        0.5,
        0.0,
    );
    for l in 0..c.num_layers {
        let p = |s: &str| format!("encoder.block.{l}.{s}");
        for w in ["q", "k", "v"] {
            r.linear(&p(&format!("layer.0.SelfAttention.{w}")), inner, d, None);
        }
        r.linear(&p("layer.0.SelfAttention.o"), d, inner, None);
        r.push(p("layer.0.layer_norm.weight"), vec![d], 0.1, 1.0);
        let wi: &[&str] = if c.gated { &["wi_0", "wi_1"] } else { &["wi"] };
        for w in wi {
            r.linear(&p(&format!("layer.1.DenseReluDense.{w}")), ff, d, None);
        }
        r.linear(&p("layer.1.DenseReluDense.wo"), d, ff, None);
        r.push(p("layer.1.layer_norm.weight"), vec![d], 0.1, 1.0);
    }
    r.push("encoder.final_layer_norm.weight".into(), vec![d], 0.1, 1.0);
    r.tensors
}

/// A Hugging Face `config.json` for a `BertModel`.
pub fn bert_hf_config(c: &BertConfig) -> serde_json::Value {
    serde_json::json!({
        "architectures": ["BertModel"],
        "model_type": "bert",
        "hidden_size": c.hidden_size,
        "num_hidden_layers": c.num_hidden_layers,
        "num_attention_heads": c.num_attention_heads,
        "intermediate_size": c.intermediate_size,
        "vocab_size": c.vocab_size,
        "max_position_embeddings": c.max_position_embeddings,
        "type_vocab_size": c.type_vocab_size,
        // the f32's shortest decimal, not its f64 widening (1e-12, not 9.99999996e-13)
        "layer_norm_eps": c.layer_norm_eps.to_string().parse::<f64>().unwrap_or(1e-12),
        "hidden_act": c.hidden_act,
        "position_embedding_type": c.position_embedding_type,
        "pad_token_id": 0,
        "initializer_range": 0.02,
    })
}

/// `BertModel` weights as transformers initialises them to train from scratch
/// (`BertPreTrainedModel._init_weights`: linear weights and embeddings N(0, 0.02²), biases 0,
/// LayerNorm 1 and 0, the padding token's row 0), under Hugging Face's names.
pub fn bert_tensors(c: &BertConfig, seed: u64) -> Vec<NamedTensor> {
    let (d, f) = (c.hidden_size, c.intermediate_size);
    let mut r = RandomTensors::new(seed);
    r.push(
        "embeddings.word_embeddings.weight".into(),
        vec![c.vocab_size, d],
        0.02,
        0.0,
    );
    r.tensors[0].data[..d].fill(0.0); // pad_token_id 0
    r.push(
        "embeddings.position_embeddings.weight".into(),
        vec![c.max_position_embeddings, d],
        0.02,
        0.0,
    );
    r.push(
        "embeddings.token_type_embeddings.weight".into(),
        vec![c.type_vocab_size, d],
        0.02,
        0.0,
    );
    let norm = |r: &mut RandomTensors, p: String| {
        r.push(format!("{p}.weight"), vec![d], 0.0, 1.0);
        r.push(format!("{p}.bias"), vec![d], 0.0, 0.0);
    };
    let linear = |r: &mut RandomTensors, p: String, n: usize, k: usize| {
        r.push(format!("{p}.weight"), vec![n, k], 0.02, 0.0);
        r.push(format!("{p}.bias"), vec![n], 0.0, 0.0);
    };
    norm(&mut r, "embeddings.LayerNorm".into());
    for l in 0..c.num_hidden_layers {
        let p = |s: &str| format!("encoder.layer.{l}.{s}");
        for x in ["query", "key", "value"] {
            linear(&mut r, p(&format!("attention.self.{x}")), d, d);
        }
        linear(&mut r, p("attention.output.dense"), d, d);
        norm(&mut r, p("attention.output.LayerNorm"));
        linear(&mut r, p("intermediate.dense"), f, d);
        linear(&mut r, p("output.dense"), d, f);
        norm(&mut r, p("output.LayerNorm"));
    }
    r.tensors
}

/// A Hugging Face `config.json` for a `Dinov2Model` (GELU MLP).
pub fn dinov2_hf_config(c: &Dinov2Config) -> serde_json::Value {
    serde_json::json!({
        "architectures": ["Dinov2Model"],
        "model_type": "dinov2",
        "hidden_size": c.hidden,
        "num_hidden_layers": c.layers,
        "num_attention_heads": c.heads,
        "mlp_ratio": c.mlp_hidden / c.hidden,
        "patch_size": c.patch,
        "image_size": c.grid * c.patch,
        "num_channels": c.channels,
        "layer_norm_eps": c.eps,
        "hidden_act": "gelu",
        "use_swiglu_ffn": false,
        "layerscale_value": 1.0,
        "qkv_bias": true,
    })
}

/// Random `Dinov2Model` weights under Hugging Face's names (weights N(0, 1/fan_in), biases
/// N(0, 0.02²), norm weights and LayerScale 1 + N(0, 0.1²), CLS and positions N(0, 1)).
pub fn dinov2_tensors(c: &Dinov2Config, seed: u64) -> Vec<NamedTensor> {
    assert!(!c.swiglu && c.registers == 0, "plain Dinov2Model only");
    let (d, f) = (c.hidden, c.mlp_hidden);
    let mut r = RandomTensors::new(seed);
    let kdim = c.channels * c.patch * c.patch;
    let conv = "embeddings.patch_embeddings.projection";
    r.push(
        format!("{conv}.weight"),
        vec![d, c.channels, c.patch, c.patch],
        fan_in(kdim),
        0.0,
    );
    r.push(format!("{conv}.bias"), vec![d], 0.02, 0.0);
    r.push("embeddings.cls_token".into(), vec![1, 1, d], 1.0, 0.0);
    r.push("embeddings.mask_token".into(), vec![1, d], 0.02, 0.0);
    r.push(
        "embeddings.position_embeddings".into(),
        vec![1, 1 + c.grid * c.grid, d],
        1.0,
        0.0,
    );
    for l in 0..c.layers {
        let p = |s: &str| format!("encoder.layer.{l}.{s}");
        for w in ["query", "key", "value"] {
            r.linear(&p(&format!("attention.attention.{w}")), d, d, Some(0.02));
        }
        r.linear(&p("attention.output.dense"), d, d, Some(0.02));
        for n in ["norm1", "norm2"] {
            r.push(p(&format!("{n}.weight")), vec![d], 0.1, 1.0);
            r.push(p(&format!("{n}.bias")), vec![d], 0.02, 0.0);
        }
        r.push(p("layer_scale1.lambda1"), vec![d], 0.1, 1.0);
        r.push(p("layer_scale2.lambda1"), vec![d], 0.1, 1.0);
        r.linear(&p("mlp.fc1"), f, d, Some(0.02));
        r.linear(&p("mlp.fc2"), d, f, Some(0.02));
    }
    r.push("layernorm.weight".into(), vec![d], 0.1, 1.0);
    r.push("layernorm.bias".into(), vec![d], 0.02, 0.0);
    r.tensors
}

/// Random expert weights under the checkpoint's names: linear weights N(0, 1/fan_in), biases
/// N(0, bias_std²), norm weights 1 + N(0, 0.1²), embeddings N(0, 0.02²); `ada_std` = 0 gives
/// adaLN-zero (the training initialisation, every block an identity), tests use a non-zero
/// value.
pub fn expert_tensors(
    c: &ExpertConfig,
    seed: u64,
    bias_std: f32,
    ada_std: f32,
) -> Vec<NamedTensor> {
    c.tensor_shapes()
        .into_iter()
        .enumerate()
        .map(|(i, (name, shape))| {
            let n: usize = shape.iter().product();
            let z = engine::rng::normal(seed, 1000 + i as u64, 0, n);
            let std = if name.ends_with(".ada.weight") || name.contains(".ada.") {
                ada_std
            } else if name.ends_with("norm.weight") || name.contains(".norm_") {
                0.1
            } else if name.ends_with(".bias") {
                bias_std
            } else if name.ends_with("cam_embed") || name.ends_with("pos_embed") {
                0.02
            } else {
                fan_in(shape[1])
            };
            let is_norm_w = name.ends_with("norm.weight")
                || (name.contains(".norm_") && name.ends_with(".weight"));
            let data = z
                .iter()
                .map(|v| if is_norm_w { 1.0 + std * v } else { std * v })
                .collect();
            NamedTensor { name, shape, data }
        })
        .collect()
}

/// Weights `std·N(0, 1)` drawn on the device, one Philox stream each (1, 2, … in draw order),
/// submitted every couple of hundred dispatches so the recording stays bounded.
struct DeviceDraws {
    ctx: Context,
    rec: Recorder,
    seed: u64,
    stream: u64,
    label: &'static str,
}

impl DeviceDraws {
    fn new(ctx: &Context, seed: u64, label: &'static str) -> Self {
        DeviceDraws {
            ctx: ctx.clone(),
            rec: ctx.recorder(label),
            seed,
            stream: 0,
            label,
        }
    }

    fn weight(&mut self, shape: &[usize], std: f32) -> Result<Tensor> {
        self.stream += 1;
        Ok(ops::randn(
            &mut self.rec,
            shape,
            self.seed,
            self.stream,
            std,
        )?)
    }

    /// Submits the recording so far if it has grown past 200 dispatches.
    fn bound(&mut self) {
        if self.rec.dispatches() > 200 {
            let next = self.ctx.recorder(self.label);
            std::mem::replace(&mut self.rec, next).submit();
        }
    }

    fn finish(self) {
        self.rec.submit();
    }
}

/// A T5 encoder of `config` with random weights drawn on the device (normal, std 1/√fan_in),
/// for benchmarks at real sizes without a download.
pub fn t5_encoder(ctx: &Context, config: T5Config, seed: u64) -> Result<T5Encoder> {
    let c = &config;
    let (d, inner, ff) = (c.d_model, c.inner(), c.d_ff);
    let mut g = DeviceDraws::new(ctx, seed, "t5 random init");
    let rms = || -> Result<LayerNorm> {
        Ok(LayerNorm {
            kind: NormKind::T5Rms,
            w: Some(filled(ctx, d, 1.0)?),
            b: None,
            eps: c.eps,
            pair: Default::default(),
        })
    };
    let no_bias = |w: Tensor| Linear { w, b: None };
    let mut layers = Vec::with_capacity(c.num_layers);
    for _ in 0..c.num_layers {
        // draw order (the streams): feed-forward, then attention
        let ff_net = if c.gated {
            let up = no_bias(g.weight(&[2 * ff, d], fan_in(d))?);
            let down = no_bias(g.weight(&[d, ff], fan_in(ff))?);
            Mlp::Gated {
                up,
                down,
                act: Activation::GeluTanh,
            }
        } else {
            let fc1 = no_bias(g.weight(&[ff, d], fan_in(d))?);
            let fc2 = no_bias(g.weight(&[d, ff], fan_in(ff))?);
            Mlp::Plain {
                fc1,
                fc2,
                act: Activation::Relu,
            }
        };
        let ln0 = rms()?;
        let q = no_bias(g.weight(&[3 * inner, d], fan_in(d))?);
        let o = no_bias(g.weight(&[d, inner], fan_in(inner))?);
        layers.push(t5::Layer {
            ln0,
            attn: Attention {
                q,
                kv: None,
                o,
                heads: c.num_heads,
                head_dim: c.d_kv,
                scale: 1.0,
            },
            ln1: rms()?,
            ff: ff_net,
        });
        g.bound();
    }
    let final_norm = rms()?;
    g.finish();
    Ok(T5Encoder {
        embed: engine::rng::normal(seed, 0, 0, c.vocab_size * d),
        rel_bias: engine::rng::normal(seed, 1 << 32, 0, c.num_buckets * c.num_heads),
        layers,
        final_norm,
        config,
        ctx: ctx.clone(),
        fingerprint: seed,
    })
}

/// A DINOv2 of `config` with random weights drawn on the device (benchmarks at real size).
pub fn dinov2(ctx: &Context, config: Dinov2Config, seed: u64) -> Result<Dinov2> {
    let c = config.clone();
    let (d, f) = (c.hidden, c.mlp_hidden);
    let mut g = DeviceDraws::new(ctx, seed, "dinov2 random init");
    let ln = || -> Result<LayerNorm> {
        Ok(LayerNorm {
            kind: NormKind::LayerNorm,
            w: Some(filled(ctx, d, 1.0)?),
            b: Some(filled(ctx, d, 0.0)?),
            eps: c.eps,
            pair: Default::default(),
        })
    };
    let mut layers = Vec::with_capacity(c.layers);
    for _ in 0..c.layers {
        let norm1 = ln()?;
        let q = Linear {
            w: g.weight(&[3 * d, d], fan_in(d))?,
            b: Some(filled(ctx, 3 * d, 0.01)?),
        };
        let o = Linear {
            w: g.weight(&[d, d], fan_in(d))?,
            b: Some(filled(ctx, d, 0.0)?),
        };
        let ls1 = filled(ctx, d, 1.0)?;
        let norm2 = ln()?;
        let fc1 = Linear {
            w: g.weight(&[f, d], fan_in(d))?,
            b: Some(filled(ctx, f, 0.0)?),
        };
        let fc2 = Linear {
            w: g.weight(&[d, f], fan_in(f))?,
            b: Some(filled(ctx, d, 0.0)?),
        };
        layers.push(dinov2::Layer {
            norm1,
            attn: Attention {
                q,
                kv: None,
                o,
                heads: c.heads,
                head_dim: d / c.heads,
                scale: 1.0 / ((d / c.heads) as f32).sqrt(),
            },
            ls1,
            norm2,
            mlp: Mlp::Plain {
                fc1,
                fc2,
                act: Activation::Gelu,
            },
            ls2: filled(ctx, d, 1.0)?,
        });
        g.bound();
    }
    let kdim = c.channels * c.patch * c.patch;
    let patch_w = g.weight(&[d, c.channels, c.patch, c.patch], fan_in(kdim))?;
    g.finish();
    let fingerprint = crate::checkpoint::digest(seed, format!("random dinov2 {c:?}").as_bytes());
    Ok(Dinov2 {
        patch: Linear {
            w: patch_w.reshape(&[d, kdim])?,
            b: Some(filled(ctx, d, 0.0)?),
        },
        cls: engine::rng::normal(seed, 1 << 40, 0, d),
        registers: engine::rng::normal(seed, 1 << 41, 0, c.registers * d),
        pos: engine::rng::normal(seed, 1 << 42, 0, (1 + c.grid * c.grid) * d),
        layers,
        norm: ln()?,
        config: c,
        ctx: ctx.clone(),
        pos_cache: RefCell::new(HashMap::new()),
        binding_limit: None,
        fingerprint,
    })
}
