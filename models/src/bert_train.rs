//! Training a BERT text encoder with the expert (docs/models/bert.md, "Training"): the control
//! of the ParaVLA-mini reproduction, whose instruction features come from a token embedding and
//! a small post-LN transformer trained from scratch on the canonical instructions instead of a
//! frozen pretrained encoder.
//!
//! The same equations as [`crate::bert`], with the three embedding tables on the device (the
//! frozen encoder gathers them on the host) so their gradients stay there:
//!
//! ```text
//! e  = (W[ids] + T[0]) + P[0..L]                 gathers; backward: scatter-adds of de
//! x0 = LN_emb(e)
//! r1 = x + Wo·SelfAttn(x);  x1 = LN1(r1)          dr1 = LN1ᵀ(dx1);  dx = dr1 + SelfAttnᵀ(dr1)
//! r2 = x1 + W2·gelu(W1·x1); x2 = LN2(r2)          dr2 = LN2ᵀ(dx2);  dx1 = dr2 + Mlpᵀ(dr2)
//! ```
//! Tensors carry Hugging Face's `BertModel` names, so a trained encoder is saved as a BERT
//! folder any BERT loader (this one, transformers) reads.

use std::path::Path;

use engine::ops;
use engine::{Context, DType, Recorder, Tensor};

use crate::bert::{BertConfig, BertEncoder, Layer};
use crate::checkpoint::{NamedTensor, Result};
use crate::error::input_err;
use crate::expert::Param;
use crate::nn::train::{zeros_like, AttentionTape, MlpTape};
use crate::nn::{LayerNorm, Linear, Mlp};
use crate::t5::TokenBatch;

/// A BERT encoder whose every tensor (embedding tables included) is an f32 device tensor: the
/// model that trains, its gradient and AdamW's moments all have this shape.
pub struct BertTrainable {
    pub config: BertConfig,
    ctx: Context,
    pub word: Tensor,
    pub position: Tensor,
    pub token_type: Tensor,
    embed_norm: LayerNorm,
    layers: Vec<Layer>,
}

/// What the backward needs from a training forward.
pub struct BertTape {
    ids: Vec<u32>,
    positions: Vec<u32>,
    mask: Tensor,
    batch: usize,
    len: usize,
    e: Tensor,
    layers: Vec<LayerTape>,
}

struct LayerTape {
    attn: AttentionTape,
    r1: Tensor,
    mlp: MlpTape,
    r2: Tensor,
}

fn linear_names<'a>(out: &mut Vec<Param<'a>>, names: Vec<String>, l: &'a Linear) {
    let w = |k: &str| names.iter().map(|n| format!("{n}.{k}")).collect();
    out.push(Param {
        names: w("weight"),
        tensor: &l.w,
    });
    if let Some(b) = &l.b {
        out.push(Param {
            names: w("bias"),
            tensor: b,
        });
    }
}

fn norm_names<'a>(out: &mut Vec<Param<'a>>, name: &str, n: &'a LayerNorm) {
    for (k, t) in [("weight", &n.w), ("bias", &n.b)] {
        if let Some(t) = t {
            out.push(Param {
                names: vec![format!("{name}.{k}")],
                tensor: t,
            });
        }
    }
}

impl BertTrainable {
    /// Loads a BERT folder as f32 device tensors to train.
    pub fn load(ctx: &Context, folder: &Path) -> Result<BertTrainable> {
        let BertEncoder {
            config,
            word,
            position,
            token_type,
            embed_norm,
            layers,
            ..
        } = BertEncoder::load_as(ctx, folder, true)?;
        let d = config.hidden_size;
        Ok(BertTrainable {
            word: ctx.upload_f32(&[config.vocab_size, d], &word)?,
            position: ctx.upload_f32(&[config.max_position_embeddings, d], &position)?,
            token_type: ctx.upload_f32(&[config.type_vocab_size, d], &token_type)?,
            embed_norm,
            layers,
            config,
            ctx: ctx.clone(),
        })
    }

    /// The same shape with every tensor zero: a gradient, or an AdamW moment.
    pub fn zeros_like(&self) -> Result<BertTrainable> {
        let ctx = &self.ctx;
        let layers = self
            .layers
            .iter()
            .map(|l| {
                Ok(Layer {
                    attn: l.attn.zeros_like(ctx)?,
                    ln1: l.ln1.zeros_like(ctx)?,
                    mlp: l.mlp.zeros_like(ctx)?,
                    ln2: l.ln2.zeros_like(ctx)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(BertTrainable {
            config: self.config.clone(),
            ctx: ctx.clone(),
            word: zeros_like(ctx, &self.word)?,
            position: zeros_like(ctx, &self.position)?,
            token_type: zeros_like(ctx, &self.token_type)?,
            embed_norm: self.embed_norm.zeros_like(ctx)?,
            layers,
        })
    }

    /// Every tensor under its Hugging Face names (Q|K|V stacked as one, owning a third of the
    /// rows each).
    pub fn params(&self) -> Vec<Param<'_>> {
        let mut out = Vec::new();
        for (name, t) in [
            ("embeddings.word_embeddings.weight", &self.word),
            ("embeddings.position_embeddings.weight", &self.position),
            ("embeddings.token_type_embeddings.weight", &self.token_type),
        ] {
            out.push(Param {
                names: vec![name.into()],
                tensor: t,
            });
        }
        norm_names(&mut out, "embeddings.LayerNorm", &self.embed_norm);
        for (l, layer) in self.layers.iter().enumerate() {
            let p = |s: &str| format!("encoder.layer.{l}.{s}");
            let qkv = ["query", "key", "value"]
                .iter()
                .map(|x| p(&format!("attention.self.{x}")))
                .collect();
            linear_names(&mut out, qkv, &layer.attn.q);
            linear_names(&mut out, vec![p("attention.output.dense")], &layer.attn.o);
            norm_names(&mut out, &p("attention.output.LayerNorm"), &layer.ln1);
            let Mlp::Plain { fc1, fc2, .. } = &layer.mlp else {
                unreachable!("BERT's MLP is plain")
            };
            linear_names(&mut out, vec![p("intermediate.dense")], fc1);
            linear_names(&mut out, vec![p("output.dense")], fc2);
            norm_names(&mut out, &p("output.LayerNorm"), &layer.ln2);
        }
        out
    }

    /// Every tensor read back under its Hugging Face name and shape (stacked rows split).
    pub fn tensors(&self) -> Result<Vec<NamedTensor>> {
        let d = self.config.hidden_size;
        let mut out = Vec::new();
        for p in self.params() {
            let data = self.ctx.read_f32(p.tensor)?;
            let shape = p.tensor.shape().to_vec();
            let k = p.names.len();
            let share = data.len() / k;
            for (i, name) in p.names.iter().enumerate() {
                let shape = if k == 1 {
                    shape.clone()
                } else if shape.len() == 2 {
                    vec![d, shape[1]]
                } else {
                    vec![d]
                };
                out.push(NamedTensor {
                    name: name.clone(),
                    shape,
                    data: data[i * share..(i + 1) * share].to_vec(),
                });
            }
        }
        Ok(out)
    }

    /// Sets every tensor to zero.
    pub fn zero(&self, rec: &mut Recorder) -> Result<()> {
        for p in self.params() {
            ops::fill(rec, p.tensor, 0.0)?;
        }
        Ok(())
    }

    /// Writes the encoder as a Hugging Face BERT folder (config.json, model.safetensors f32).
    pub fn save(&self, dir: &Path) -> Result<()> {
        crate::checkpoint::write_folder(
            dir,
            &crate::random::bert_hf_config(&self.config),
            &self.tensors()?,
            DType::F32,
        )
    }

    /// The training forward of a padded token batch: `last_hidden_state` (B, L, D) and the
    /// tape of its backward.
    pub fn forward_train(
        &self,
        rec: &mut Recorder,
        batch: &TokenBatch,
    ) -> Result<(Tensor, BertTape)> {
        let c = &self.config;
        batch.validate(c.vocab_size)?;
        let (b, l, d) = (batch.ids.len(), batch.len(), c.hidden_size);
        if l > c.max_position_embeddings {
            return Err(input_err(
                "token ids",
                format!(
                    "{l} tokens; this encoder takes at most {} (max_position_embeddings)",
                    c.max_position_embeddings
                ),
            ));
        }
        let ids: Vec<u32> = batch.ids.iter().flatten().copied().collect();
        let positions: Vec<u32> = (0..b).flat_map(|_| 0..l as u32).collect();
        let word = ops::embedding(rec, &ids, &self.word)?;
        let typ = ops::embedding(rec, &vec![0; ids.len()], &self.token_type)?;
        let pos = ops::embedding(rec, &positions, &self.position)?;
        let wt = ops::add(rec, &word, &typ)?;
        let e = ops::add(rec, &wt, &pos)?.reshape(&[b, l, d])?;
        let mask_host: Vec<u32> = batch.mask.iter().flatten().copied().collect();
        let mask = self.ctx.upload_u32(&[b, l], &mask_host)?;
        let mut x = self.embed_norm.forward(rec, &e)?;
        let mut tapes = Vec::with_capacity(self.layers.len());
        for layer in &self.layers {
            let (u, attn) = layer
                .attn
                .self_attention_train(rec, &x, b, l, Some(&mask))?;
            let r1 = ops::add(rec, &x, &u.reshape(&[b, l, d])?)?;
            let x1 = layer.ln1.forward(rec, &r1)?;
            let (m, mlp) = layer.mlp.forward_train(rec, &x1)?;
            let r2 = ops::add(rec, &x1, &m.reshape(&[b, l, d])?)?;
            x = layer.ln2.forward(rec, &r2)?;
            tapes.push(LayerTape { attn, r1, mlp, r2 });
        }
        let tape = BertTape {
            ids,
            positions,
            mask,
            batch: b,
            len: l,
            e,
            layers: tapes,
        };
        Ok((x, tape))
    }

    /// The backward of [`BertTrainable::forward_train`] given d(last_hidden_state): adds every
    /// tensor's gradient into `grad`.
    pub fn backward(
        &self,
        rec: &mut Recorder,
        tape: BertTape,
        dy: &Tensor,
        grad: &BertTrainable,
    ) -> Result<()> {
        let d = self.config.hidden_size;
        let shape = [tape.batch, tape.len, d];
        let mut dx = dy.reshape(&shape)?;
        for ((layer, g), t) in self.layers.iter().zip(&grad.layers).zip(&tape.layers).rev() {
            let dr2 = layer.ln2.backward(rec, &t.r2, &dx, &g.ln2)?;
            let dm = layer.mlp.backward(rec, &t.mlp, &dr2, &g.mlp)?;
            let dx1 = ops::add(rec, &dr2, &dm.reshape(&shape)?)?;
            let dr1 = layer.ln1.backward(rec, &t.r1, &dx1, &g.ln1)?;
            let da = layer.attn.self_attention_backward(
                rec,
                &t.attn,
                Some(&tape.mask),
                &dr1,
                &g.attn,
            )?;
            dx = ops::add(rec, &dr1, &da.reshape(&shape)?)?;
        }
        let de = self
            .embed_norm
            .backward(rec, &tape.e, &dx, &grad.embed_norm)?;
        let rows = de.reshape(&[tape.batch * tape.len, d])?;
        ops::embedding_backward(rec, &tape.ids, &rows, &grad.word)?;
        ops::embedding_backward(rec, &tape.positions, &rows, &grad.position)?;
        ops::embedding_backward(rec, &vec![0; tape.ids.len()], &rows, &grad.token_type)?;
        Ok(())
    }
}
