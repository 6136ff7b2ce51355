//! One expert block (docs/models/expert.md, "Blocks"): four residual sub-layers, each
//! `X += g ⊙ sublayer(mod(LN(X)))`, over the chunk's action tokens:
//!
//! ```text
//! sa:  self-attention among the C action tokens (bidirectional)
//! cv:  cross-attention to the visual tokens   (keys/values once per control step)
//! ct:  cross-attention to the text tokens     (keys/values once per task)
//! mlp: fc2(gelu_tanh(fc1(·)))
//! ```
//! An adaptive sub-layer's `mod` and gate g come from the block's modulation rows (adaLN-zero);
//! any other has an affine LayerNorm and g = 1. The gate and the residual are applied in the
//! epilogue of the sub-layer's output GEMM.

use engine::ops::{Activation, Epilogue, Gate, ModRows};
use engine::{Recorder, Tensor};

use super::config::{ExpertConfig, SUBLAYERS};
use crate::checkpoint::{Result, Weights};
use crate::nn::{AdaLn, Attention, LayerNorm, Linear, Memory, Mlp, PreNorm};

pub struct Block {
    /// The norms in front of sa, cv, ct and mlp.
    pub(crate) norms: [PreNorm; 4],
    pub(crate) sa: Attention,
    pub(crate) cv: Attention,
    pub(crate) ct: Attention,
    pub(crate) mlp: Mlp,
    /// The block's modulation, (3·n·d, d) for its n adaptive sub-layers: per row
    /// `(shift, scale, gate)` for each adaptive sub-layer in the order sa, cv, ct, mlp.
    pub(crate) ada: Option<Linear>,
}

/// The residual epilogue of a sub-layer's output GEMM: `x + g ⊙ (·)`.
fn residual<'a>(x: &'a Tensor, gate: Option<Gate<'a>>) -> Epilogue<'a> {
    Epilogue {
        residual: Some(x),
        gate,
        ..Default::default()
    }
}

impl Block {
    pub(crate) fn load(w: &Weights, c: &ExpertConfig, l: usize) -> Result<Block> {
        let d = c.width;
        let p = |s: &str| format!("blocks.{l}.{s}");
        let norm = |s: usize| -> Result<PreNorm> {
            Ok(match c.mod_col(s) {
                Some(col) => PreNorm::Adaptive(AdaLn {
                    col,
                    width: d,
                    group: c.chunk,
                    eps: c.eps,
                }),
                None => PreNorm::Affine(LayerNorm::load(
                    w,
                    &p(&format!("norm_{}", SUBLAYERS[s])),
                    d,
                    c.eps,
                )?),
            })
        };
        let scale = 1.0 / (c.head_dim() as f32).sqrt();
        let attention = |q: Linear, kv: Option<Linear>, att: &str| -> Result<Attention> {
            Ok(Attention {
                q,
                kv,
                o: Linear::load(w, &p(&format!("{att}.o")), d, d)?,
                heads: c.heads,
                head_dim: c.head_dim(),
                scale,
            })
        };
        // projections that read the same tokens run as one GEMM: Q, K, V of the
        // self-attention, K and V of each cross-attention
        let proj = |att: &str, names: &[&str]| -> Result<Linear> {
            let prefixes: Vec<String> = names.iter().map(|n| p(&format!("{att}.{n}"))).collect();
            Linear::fused(w, &prefixes, d, true)
        };
        let cross = |att: &str| -> Result<Attention> {
            let q = Linear::load(w, &p(&format!("{att}.q")), d, d)?;
            attention(q, Some(proj(att, &["k", "v"])?), att)
        };
        Ok(Block {
            norms: [norm(0)?, norm(1)?, norm(2)?, norm(3)?],
            sa: attention(proj("sa", &["q", "k", "v"])?, None, "sa")?,
            cv: cross("cv")?,
            ct: cross("ct")?,
            mlp: Mlp::Plain {
                fc1: Linear::load(w, &p("mlp.fc1"), c.mlp_hidden, d)?,
                fc2: Linear::load(w, &p("mlp.fc2"), d, c.mlp_hidden)?,
                act: Activation::GeluTanh,
            },
            ada: (c.n_adaptive() > 0)
                .then(|| Linear::load(w, &p("ada"), c.block_mod_width(), d))
                .transpose()?,
        })
    }

    /// The block on the action tokens `x` (B·C rows) of `batch` environments, with modulation
    /// rows `m` (one per environment, None when no sub-layer is adaptive) and the visual and
    /// text memories of this block.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        rec: &mut Recorder,
        x: Tensor,
        m: Option<ModRows<'_>>,
        vis: Memory<'_>,
        txt: Memory<'_>,
        batch: usize,
        chunk: usize,
    ) -> Result<Tensor> {
        let [sa, cv, ct, mlp] = &self.norms;
        // each norm runs inside the GEMM that reads it (ops::linear_prologue), each attention
        // sub-layer in one dispatch where the context fuses them (ops::attention_sublayer)
        let qkv = sa.linear(rec, &x, m, &self.sa.q, Epilogue::default())?;
        let x = self.sa.self_attention_of(
            rec,
            &qkv,
            batch,
            chunk,
            None,
            None,
            residual(&x, sa.gate(m)),
        )?;
        let x = self.cv.cross_sublayer(rec, &x, cv, m, batch, chunk, vis)?;
        let x = self.ct.cross_sublayer(rec, &x, ct, m, batch, chunk, txt)?;
        self.mlp
            .forward_normed(rec, &x, mlp, m, residual(&x, mlp.gate(m)))
    }

    pub fn bytes(&self) -> u64 {
        self.norms.iter().map(PreNorm::bytes).sum::<u64>()
            + self.sa.bytes()
            + self.cv.bytes()
            + self.ct.bytes()
            + self.mlp.bytes()
            + self.ada.as_ref().map_or(0, Linear::bytes)
    }
}
