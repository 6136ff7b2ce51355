//! The layer vocabulary the models are written in: each layer holds its weights on the device,
//! loads them from a checkpoint under a name prefix, records its forward into a [`Recorder`]
//! (one fused GEMM where the engine allows it) and reports its weight bytes. Equations:
//! docs/models/layers.md.
//!
//! The output projection of every residual sub-layer takes an [`Epilogue`]: the residual
//! stream, LayerScale and adaLN-zero gates are applied inside its GEMM, never as extra passes.

use engine::ops::{
    self, Activation, Attention as AttentionSpec, Epilogue, Gate, ModRows, NormKind, View,
};
use engine::{Recorder, Tensor};

use crate::checkpoint::{Result, Weights};

pub mod train;

/// `nn.Linear`: `y = x·Wᵀ + b`, W (N, K).
pub struct Linear {
    pub w: Tensor,
    pub b: Option<Tensor>,
}

impl Linear {
    /// `{prefix}.weight` (n, k) and `{prefix}.bias` (n).
    pub fn load(w: &Weights, prefix: &str, n: usize, k: usize) -> Result<Linear> {
        Ok(Linear {
            w: w.matrix(&format!("{prefix}.weight"), &[n, k])?,
            b: Some(w.tensor(&format!("{prefix}.bias"), &[n])?),
        })
    }

    /// `{prefix}.weight` (n, k), no bias.
    pub fn load_no_bias(w: &Weights, prefix: &str, n: usize, k: usize) -> Result<Linear> {
        Ok(Linear {
            w: w.matrix(&format!("{prefix}.weight"), &[n, k])?,
            b: None,
        })
    }

    /// Several layers reading the same input, stacked as output rows so they run as one GEMM
    /// (fused Q/K/V, K/V); their outputs sit side by side in each output row.
    pub fn fused(w: &Weights, prefixes: &[String], k: usize, bias: bool) -> Result<Linear> {
        let names = |kind: &str| -> Vec<String> {
            prefixes.iter().map(|p| format!("{p}.{kind}")).collect()
        };
        Ok(Linear {
            w: w.fused(&names("weight"), &[k])?,
            b: bias.then(|| w.fused(&names("bias"), &[])).transpose()?,
        })
    }

    pub fn out_features(&self) -> usize {
        self.w.shape()[0]
    }

    pub fn forward(&self, rec: &mut Recorder, x: &Tensor, epi: Epilogue<'_>) -> Result<Tensor> {
        Ok(ops::linear(rec, x, &self.w, self.b.as_ref(), epi)?)
    }

    pub fn bytes(&self) -> u64 {
        self.w.bytes() + self.b.as_ref().map_or(0, Tensor::bytes)
    }
}

/// A row normalisation: PyTorch LayerNorm (affine or not), T5 RMSNorm or Gemma RMSNorm.
pub struct LayerNorm {
    pub kind: NormKind,
    pub w: Option<Tensor>,
    pub b: Option<Tensor>,
    pub eps: f32,
    /// [γ | β] in f32 for the GEMM prologue ([`LayerNorm::linear`]), made from `w` and `b` on
    /// first use; [`LayerNorm::forget_pair`] after the weights change.
    pub pair: PairCache,
}

/// See [`LayerNorm::pair`].
#[derive(Default)]
pub struct PairCache(std::cell::RefCell<Option<Tensor>>);

impl LayerNorm {
    /// `nn.LayerNorm`: `{prefix}.weight` and `{prefix}.bias` (d).
    pub fn load(w: &Weights, prefix: &str, d: usize, eps: f32) -> Result<LayerNorm> {
        Ok(LayerNorm {
            kind: NormKind::LayerNorm,
            w: Some(w.tensor(&format!("{prefix}.weight"), &[d])?),
            b: Some(w.tensor(&format!("{prefix}.bias"), &[d])?),
            eps,
            pair: Default::default(),
        })
    }

    /// `T5LayerNorm` (RMS, no mean, no bias): the weight `name` (d).
    pub fn t5_rms(w: &Weights, name: &str, d: usize, eps: f32) -> Result<LayerNorm> {
        Ok(LayerNorm {
            kind: NormKind::T5Rms,
            w: Some(w.tensor(name, &[d])?),
            b: None,
            eps,
            pair: Default::default(),
        })
    }

    /// Gemma RMSNorm (`(1 + w)` scaling): the weight `name` (d).
    pub fn gemma_rms(w: &Weights, name: &str, d: usize, eps: f32) -> Result<LayerNorm> {
        Ok(LayerNorm {
            kind: NormKind::GemmaRms,
            w: Some(w.tensor(name, &[d])?),
            b: None,
            eps,
            pair: Default::default(),
        })
    }

    pub fn forward(&self, rec: &mut Recorder, x: &Tensor) -> Result<Tensor> {
        Ok(ops::norm(
            rec,
            x,
            self.kind,
            self.w.as_ref(),
            self.b.as_ref(),
            self.eps,
        )?)
    }

    /// `lin(LN(x))` with its epilogue: PyTorch's affine LayerNorm inside the GEMM where the
    /// engine allows ([`ops::prologue_fuses`]), else the norm then the GEMM.
    pub fn linear(
        &self,
        rec: &mut Recorder,
        x: &Tensor,
        lin: &Linear,
        epi: Epilogue<'_>,
    ) -> Result<Tensor> {
        // the [γ | β] copy only where the adapter fuses norms (its first use reads γ and β back)
        if rec.context().norm_prologue() {
            if let Some(pair) = self.prologue_pair(rec)? {
                let p = ops::Prologue::layer_norm(&pair, x.cols(), self.eps);
                if ops::prologue_fuses(rec, x, &lin.w, &p) {
                    return Ok(ops::linear_prologue(
                        rec,
                        x,
                        p,
                        &lin.w,
                        lin.b.as_ref(),
                        epi,
                    )?);
                }
            }
        }
        let n = self.forward(rec, x)?;
        lin.forward(rec, &n, epi)
    }

    /// PyTorch's affine LayerNorm as one [γ | β] f32 row, for the kernels that apply it inside
    /// another (a GEMM prologue, a fused sub-layer); made on first use (a read-back), then
    /// cached. None for the other norms.
    pub fn prologue_pair(&self, rec: &Recorder) -> Result<Option<Tensor>> {
        let (NormKind::LayerNorm, Some(w), Some(b)) = (self.kind, &self.w, &self.b) else {
            return Ok(None);
        };
        let mut cache = self.pair.0.borrow_mut();
        if cache.is_none() {
            let ctx = rec.context();
            let mut v = ctx.read_f32(w)?;
            v.extend(ctx.read_f32(b)?);
            *cache = Some(ctx.upload_f32(&[v.len()], &v)?);
        }
        Ok(cache.clone())
    }

    /// Drops the prologue's [γ | β] copy (after the weights change).
    pub fn forget_pair(&self) {
        self.pair.0.borrow_mut().take();
    }

    pub fn bytes(&self) -> u64 {
        [&self.w, &self.b]
            .iter()
            .map(|t| t.as_ref().map_or(0, Tensor::bytes))
            .sum()
    }
}

/// adaLN (DiT): `LN(x)·(1 + scale) + shift` without affine weights, and the gate of the
/// sub-layer's residual, all read from modulation rows (one per group of `group` rows of x):
/// shift at column `col`, scale at `col + width`, gate at `col + 2·width`.
#[derive(Clone, Copy, Debug)]
pub struct AdaLn {
    pub col: usize,
    pub width: usize,
    pub group: usize,
    pub eps: f32,
}

impl AdaLn {
    pub fn forward(&self, rec: &mut Recorder, x: &Tensor, m: ModRows<'_>) -> Result<Tensor> {
        let (shift, scale) = (self.col, self.col + self.width);
        Ok(ops::modulated_layer_norm(
            rec, x, m, self.group, shift, scale, self.eps,
        )?)
    }

    /// `lin(adaLN(x))` with its epilogue: the norm inside the GEMM where the engine allows
    /// ([`ops::linear_prologue`]).
    pub fn linear(
        &self,
        rec: &mut Recorder,
        x: &Tensor,
        m: ModRows<'_>,
        lin: &Linear,
        epi: Epilogue<'_>,
    ) -> Result<Tensor> {
        Ok(ops::linear_prologue(
            rec,
            x,
            self.prologue(m),
            &lin.w,
            lin.b.as_ref(),
            epi,
        )?)
    }

    /// This norm as the prologue of a GEMM reading its rows.
    pub fn prologue<'a>(&self, m: ModRows<'a>) -> ops::Prologue<'a> {
        ops::Prologue {
            rows: m,
            group: self.group,
            shift_col: self.col,
            scale_col: self.col + self.width,
            eps: self.eps,
            affine: false,
        }
    }

    /// The gate rows, for the epilogue of the sub-layer's output projection.
    pub fn gate<'a>(&self, m: ModRows<'a>) -> Gate<'a> {
        Gate {
            tensor: m.tensor,
            offset: m.offset + self.col + 2 * self.width,
            row_stride: m.row_stride,
            group: self.group,
        }
    }
}

/// The normalisation in front of a residual sub-layer: an affine LayerNorm (the residual is
/// ungated) or adaLN (gated by its modulation).
pub enum PreNorm {
    Affine(LayerNorm),
    Adaptive(AdaLn),
}

impl PreNorm {
    /// `m` is required for an adaptive norm.
    pub fn forward(
        &self,
        rec: &mut Recorder,
        x: &Tensor,
        m: Option<ModRows<'_>>,
    ) -> Result<Tensor> {
        match (self, m) {
            (PreNorm::Affine(n), _) => n.forward(rec, x),
            (PreNorm::Adaptive(a), Some(m)) => a.forward(rec, x, m),
            (PreNorm::Adaptive(_), None) => unreachable!("an adaptive norm needs modulation rows"),
        }
    }

    /// `lin(norm(x))` with its epilogue, an adaptive norm fused into the GEMM where it can be.
    pub fn linear(
        &self,
        rec: &mut Recorder,
        x: &Tensor,
        m: Option<ModRows<'_>>,
        lin: &Linear,
        epi: Epilogue<'_>,
    ) -> Result<Tensor> {
        match (self, m) {
            (PreNorm::Adaptive(a), Some(m)) => a.linear(rec, x, m, lin, epi),
            (PreNorm::Affine(n), _) => n.linear(rec, x, lin, epi),
            (PreNorm::Adaptive(_), None) => unreachable!("an adaptive norm needs modulation rows"),
        }
    }

    pub fn gate<'a>(&self, m: Option<ModRows<'a>>) -> Option<Gate<'a>> {
        match self {
            PreNorm::Affine(_) => None,
            PreNorm::Adaptive(a) => m.map(|m| a.gate(m)),
        }
    }

    pub fn bytes(&self) -> u64 {
        match self {
            PreNorm::Affine(n) => n.bytes(),
            PreNorm::Adaptive(_) => 0,
        }
    }
}

/// Keys and values a cross-attention reads: (B or 1, L, 2·H·hd) laid out `[K | V]` per token,
/// batch stride 0 when one set serves the whole batch, and a (B, L) key mask when padded.
#[derive(Clone, Copy, Debug)]
pub struct Memory<'a> {
    pub kv: &'a Tensor,
    pub len: usize,
    pub batch_stride: usize,
    pub mask: Option<&'a Tensor>,
}

impl<'a> Memory<'a> {
    /// The keys, (B or 1, L, inner) at the front of each `[K | V]` row.
    pub fn keys(&self, inner: usize) -> View<'a> {
        View {
            tensor: self.kv,
            offset: 0,
            row_stride: 2 * inner,
            batch_stride: self.batch_stride,
        }
    }

    /// The values: the same rows, `inner` columns on.
    pub fn values(&self, inner: usize) -> View<'a> {
        View {
            offset: inner,
            ..self.keys(inner)
        }
    }
}

/// Multi-head attention with its projections. Self-attention: `q` projects Q, K and V at once
/// (stacked rows) and `kv` is None. Cross-attention: `q` projects Q, and `kv` (K and V stacked)
/// turns the attended tokens into a [`Memory`] once, for every query that reads them.
pub struct Attention {
    pub q: Linear,
    pub kv: Option<Linear>,
    pub o: Linear,
    pub heads: usize,
    pub head_dim: usize,
    pub scale: f32,
}

impl Attention {
    pub fn inner(&self) -> usize {
        self.heads * self.head_dim
    }

    /// `o(softmax(scale·QKᵀ + bias)·V)` over the `len` tokens of each of `batch` sequences in
    /// `x` (B·len rows); `bias` (B or 1, H, L, L), `mask` (B, L). The output projection ends in
    /// `out` (residual, LayerScale, gate).
    #[allow(clippy::too_many_arguments)]
    pub fn self_attention(
        &self,
        rec: &mut Recorder,
        x: &Tensor,
        batch: usize,
        len: usize,
        bias: Option<&Tensor>,
        mask: Option<&Tensor>,
        out: Epilogue<'_>,
    ) -> Result<Tensor> {
        let qkv = self.q.forward(rec, x, Epilogue::default())?;
        self.self_attention_of(rec, &qkv, batch, len, bias, mask, out)
    }

    /// [`Attention::self_attention`] from its fused projection `qkv` (B·len, 3·inner).
    #[allow(clippy::too_many_arguments)]
    pub fn self_attention_of(
        &self,
        rec: &mut Recorder,
        qkv: &Tensor,
        batch: usize,
        len: usize,
        bias: Option<&Tensor>,
        mask: Option<&Tensor>,
        out: Epilogue<'_>,
    ) -> Result<Tensor> {
        // attention, output projection and a plain (gated) residual as one dispatch where the
        // context fuses sub-layers (ops::attention_sublayer)
        let plain_residual =
            out.act == Activation::Identity && out.scale.is_none() && out.alpha == 1.0;
        if let (Some(x), Some(bo), None, true) =
            (out.residual, self.o.b.as_ref(), bias, plain_residual)
        {
            let spec = self.self_spec(qkv, batch, len, None, mask);
            let s = ops::AttentionSublayer {
                batch,
                lq: len,
                lk: len,
                heads: self.heads,
                head_dim: self.head_dim,
                scale: self.scale,
                x,
                queries: ops::Queries::Given(spec.q),
                k: spec.k,
                v: spec.v,
                key_mask: mask,
                wo: &self.o.w,
                bo,
                gate: out.gate,
            };
            if ops::sublayer_fuses(rec, &s) {
                return Ok(ops::attention_sublayer(rec, &s)?);
            }
        }
        let a = ops::attention(rec, &self.self_spec(qkv, batch, len, bias, mask))?;
        self.o.forward(rec, &a, out)
    }

    /// The attention over a fused (B, L, 3·inner) projection laid out `[Q | K | V]` per row.
    pub(crate) fn self_spec<'a>(
        &self,
        qkv: &'a Tensor,
        batch: usize,
        len: usize,
        bias: Option<&'a Tensor>,
        mask: Option<&'a Tensor>,
    ) -> AttentionSpec<'a> {
        AttentionSpec::fused_self(
            qkv,
            batch,
            len,
            self.heads,
            self.head_dim,
            self.scale,
            bias,
            mask,
        )
    }

    /// The attention of a (B, Lq, inner) query tensor against `memory`.
    pub(crate) fn cross_spec<'a>(
        &self,
        q: &'a Tensor,
        batch: usize,
        lq: usize,
        memory: Memory<'a>,
    ) -> AttentionSpec<'a> {
        let inner = self.inner();
        AttentionSpec {
            batch,
            lq,
            lk: memory.len,
            heads: self.heads,
            kv_heads: self.heads,
            head_dim: self.head_dim,
            q: View::contiguous(q),
            k: memory.keys(inner),
            v: memory.values(inner),
            scale: self.scale,
            bias: None,
            key_mask: memory.mask,
            causal: false,
        }
    }

    /// The keys and values of `source` (.., L, D_source) for [`Attention::cross_attention_of`].
    pub fn keys_values(&self, rec: &mut Recorder, source: &Tensor) -> Result<Tensor> {
        let kv = self
            .kv
            .as_ref()
            .expect("a cross-attention has K/V projections");
        kv.forward(rec, source, Epilogue::default())
    }

    /// `o(softmax(scale·Q·Kᵀ)·V)` of the projected queries `q` (B·lq, inner) of `batch`
    /// sequences against `memory`, the output projection ending in `out` (the queries come
    /// from `q`'s GEMM, with its norm fused where it can be: [`PreNorm::linear`]).
    pub fn cross_attention_of(
        &self,
        rec: &mut Recorder,
        q: &Tensor,
        batch: usize,
        lq: usize,
        memory: Memory<'_>,
        out: Epilogue<'_>,
    ) -> Result<Tensor> {
        let q = q.reshape(&[batch, lq, self.inner()])?;
        let a = ops::attention(rec, &self.cross_spec(&q, batch, lq, memory))?;
        self.o.forward(rec, &a, out)
    }

    /// The whole pre-norm cross-attention sub-layer, `x + g ⊙ o(attn(q(norm(x)), memory))`
    /// (g from the norm's modulation, 1 for an affine norm): one dispatch where the context
    /// fuses sub-layers and the shapes fit (ops::attention_sublayer), else the query GEMM (its
    /// norm fused where it can be) and [`Attention::cross_attention_of`].
    #[allow(clippy::too_many_arguments)]
    pub fn cross_sublayer(
        &self,
        rec: &mut Recorder,
        x: &Tensor,
        norm: &PreNorm,
        m: Option<ModRows<'_>>,
        batch: usize,
        lq: usize,
        memory: Memory<'_>,
    ) -> Result<Tensor> {
        let gate = norm.gate(m);
        if rec.context().fused_sublayers() {
            let pair = match norm {
                PreNorm::Affine(n) => n.prologue_pair(rec)?,
                PreNorm::Adaptive(_) => None,
            };
            let prologue = match (norm, m, &pair) {
                (PreNorm::Adaptive(a), Some(m), _) => Some(a.prologue(m)),
                (PreNorm::Affine(n), _, Some(p)) => {
                    Some(ops::Prologue::layer_norm(p, x.cols(), n.eps))
                }
                _ => None,
            };
            if let (Some(p), Some(bq), Some(bo)) = (prologue, self.q.b.as_ref(), self.o.b.as_ref())
            {
                let inner = self.inner();
                let s = ops::AttentionSublayer {
                    batch,
                    lq,
                    lk: memory.len,
                    heads: self.heads,
                    head_dim: self.head_dim,
                    scale: self.scale,
                    x,
                    queries: ops::Queries::Projected {
                        norm: p,
                        w: &self.q.w,
                        b: bq,
                    },
                    k: memory.keys(inner),
                    v: memory.values(inner),
                    key_mask: memory.mask,
                    wo: &self.o.w,
                    bo,
                    gate,
                };
                if ops::sublayer_fuses(rec, &s) {
                    return Ok(ops::attention_sublayer(rec, &s)?);
                }
            }
        }
        let q = norm.linear(rec, x, m, &self.q, Epilogue::default())?;
        let out = Epilogue {
            residual: Some(x),
            gate,
            ..Default::default()
        };
        self.cross_attention_of(rec, &q, batch, lq, memory, out)
    }

    pub fn bytes(&self) -> u64 {
        self.q.bytes() + self.kv.as_ref().map_or(0, Linear::bytes) + self.o.bytes()
    }
}

/// A feed-forward block.
pub enum Mlp {
    /// `fc2(act(fc1(x)))`.
    Plain {
        fc1: Linear,
        fc2: Linear,
        act: Activation,
    },
    /// `down(act(x·W_gateᵀ) ⊙ x·W_upᵀ)`, gate and up stacked as one GEMM `up` of 2F outputs
    /// (T5 gated-GELU, SwiGLU).
    Gated {
        up: Linear,
        down: Linear,
        act: Activation,
    },
}

impl Mlp {
    /// `forward(norm(x))`, the norm fused into the first GEMM where it can be.
    pub fn forward_normed(
        &self,
        rec: &mut Recorder,
        x: &Tensor,
        norm: &PreNorm,
        m: Option<ModRows<'_>>,
        out: Epilogue<'_>,
    ) -> Result<Tensor> {
        self.forward_from(rec, |rec, lin, epi| norm.linear(rec, x, m, lin, epi), out)
    }

    /// `forward(LN(x))` for a plain LayerNorm, fused as [`Mlp::forward_normed`].
    pub fn forward_layer_normed(
        &self,
        rec: &mut Recorder,
        x: &Tensor,
        norm: &LayerNorm,
        out: Epilogue<'_>,
    ) -> Result<Tensor> {
        self.forward_from(rec, |rec, lin, epi| norm.linear(rec, x, lin, epi), out)
    }

    /// The block with its first projection made by `first(rec, layer, epilogue)`.
    fn forward_from(
        &self,
        rec: &mut Recorder,
        first: impl FnOnce(&mut Recorder, &Linear, Epilogue<'_>) -> Result<Tensor>,
        out: Epilogue<'_>,
    ) -> Result<Tensor> {
        match self {
            Mlp::Plain { fc1, fc2, act } => {
                let h = first(rec, fc1, Epilogue::act(*act))?;
                fc2.forward(rec, &h, out)
            }
            Mlp::Gated { up, down, act } => {
                let g = first(rec, up, Epilogue::default())?;
                let h = ops::gated(rec, &g, *act)?;
                down.forward(rec, &h, out)
            }
        }
    }

    /// The output projection ends in `out`.
    pub fn forward(&self, rec: &mut Recorder, x: &Tensor, out: Epilogue<'_>) -> Result<Tensor> {
        match self {
            Mlp::Plain { fc1, fc2, act } => {
                let h = fc1.forward(rec, x, Epilogue::act(*act))?;
                fc2.forward(rec, &h, out)
            }
            Mlp::Gated { up, down, act } => {
                let g = up.forward(rec, x, Epilogue::default())?;
                let h = ops::gated(rec, &g, *act)?;
                down.forward(rec, &h, out)
            }
        }
    }

    pub fn bytes(&self) -> u64 {
        match self {
            Mlp::Plain { fc1, fc2, .. } => fc1.bytes() + fc2.bytes(),
            Mlp::Gated { up, down, .. } => up.bytes() + down.bytes(),
        }
    }
}
