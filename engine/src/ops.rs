//! GPU ops. Each validates its shapes (naming the op and operand), records one dispatch (or a
//! few) into a [`Recorder`] and returns its output; `*_into` variants write into a given tensor.
//! The CPU twin of every op is in [`crate::reference`].

use bytemuck::{Pod, Zeroable};

use crate::error::{shape_err, Result};
use crate::kernels;
use crate::recorder::{Arg, Recorder};
use crate::tensor::{numel, DType, Tensor};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Hash)]
pub enum Activation {
    #[default]
    Identity,
    Relu,
    /// Exact GELU, `0.5x(1 + erf(x/√2))` (PyTorch `nn.GELU()`, HF `gelu`).
    Gelu,
    /// Tanh GELU (HF `gelu_new`, `gelu_pytorch_tanh`).
    GeluTanh,
    Silu,
}

impl Activation {
    pub fn code(self) -> u32 {
        match self {
            Activation::Identity => 0,
            Activation::Relu => 1,
            Activation::Gelu => 2,
            Activation::GeluTanh => 3,
            Activation::Silu => 4,
        }
    }
}

fn b(v: bool) -> f64 {
    if v {
        1.0
    } else {
        0.0
    }
}

/// Workgroup grid for `n` workgroups laid out 2-D (kernels use `linear_workgroup`).
fn grid(n: usize) -> [u32; 3] {
    const MAX: usize = 65535;
    if n <= MAX {
        [n as u32, 1, 1]
    } else {
        [MAX as u32, n.div_ceil(MAX) as u32, 1]
    }
}

fn opt(t: Option<&Tensor>) -> Arg<'_> {
    t.map(Arg::T).unwrap_or(Arg::Unused)
}

fn need_f32(op: &'static str, name: &str, t: &Tensor) -> Result<()> {
    if t.dtype() != DType::F32 {
        return Err(shape_err(
            op,
            format!("{name} must be f32 (activations), got {:?}", t.dtype()),
        ));
    }
    Ok(())
}

fn need_float(op: &'static str, name: &str, t: &Tensor) -> Result<()> {
    if !t.dtype().is_float() {
        return Err(shape_err(
            op,
            format!("{name} must be f32, f16 or bf16, got {:?}", t.dtype()),
        ));
    }
    Ok(())
}

fn u32_of(op: &'static str, what: &str, v: usize) -> Result<u32> {
    u32::try_from(v).map_err(|_| shape_err(op, format!("{what} = {v} exceeds 32-bit indexing")))
}

/// A strided matrix (per batch) inside a tensor: element (b, r, c) is at
/// `offset + b·batch_stride + r·row_stride + c`.
#[derive(Clone, Copy, Debug)]
pub struct View<'a> {
    pub tensor: &'a Tensor,
    pub offset: usize,
    pub row_stride: usize,
    pub batch_stride: usize,
}

impl<'a> View<'a> {
    /// `t` as `[batch, rows, cols]` contiguous, `cols` its last dimension.
    pub fn contiguous(t: &'a Tensor) -> Self {
        let cols = t.cols();
        let rows = if t.shape().len() >= 2 {
            t.shape()[t.shape().len() - 2]
        } else {
            1
        };
        View {
            tensor: t,
            offset: 0,
            row_stride: cols,
            batch_stride: rows * cols,
        }
    }
    /// Columns `[col, ..)` of a `[.., rows, row_stride]` tensor (e.g. K out of a fused QKV).
    pub fn columns(t: &'a Tensor, col: usize) -> Self {
        let v = Self::contiguous(t);
        View { offset: col, ..v }
    }

    fn check(
        &self,
        op: &'static str,
        name: &str,
        batch: usize,
        rows: usize,
        cols: usize,
    ) -> Result<()> {
        if batch == 0 || rows == 0 || cols == 0 {
            return Ok(());
        }
        let last =
            self.offset + (batch - 1) * self.batch_stride + (rows - 1) * self.row_stride + cols - 1;
        if last >= self.tensor.len() {
            return Err(shape_err(
                op,
                format!(
                    "{name}: a ({batch}, {rows}, {cols}) view at offset {} with strides ({}, {}) reaches element {last}, but {:?} has {}",
                    self.offset,
                    self.batch_stride,
                    self.row_stride,
                    self.tensor.shape(),
                    self.tensor.len()
                ),
            ));
        }
        Ok(())
    }
}

/// `Y[b] = act(alpha·X[b]·op(W[b]) + bias)·scale + R[b]`, op(W) = Wᵀ (NT, `nn.Linear`) or W (NN).
#[derive(Clone, Copy, Debug)]
pub struct Matmul<'a> {
    pub batch: usize,
    pub m: usize,
    pub n: usize,
    pub k: usize,
    pub x: View<'a>,
    /// (N, K) rows when `w_transposed` is false, (K, N) rows otherwise.
    pub w: View<'a>,
    pub w_transposed: bool,
    pub bias: Option<&'a Tensor>,
    pub scale: Option<&'a Tensor>,
    pub residual: Option<View<'a>>,
    /// Per-row-group factor before the residual (adaLN-zero gate).
    pub gate: Option<Gate<'a>>,
    pub act: Activation,
    pub alpha: f32,
}

impl<'a> Matmul<'a> {
    /// `X[b]·W[b]ᵀ` with no epilogue; set the other fields with struct update syntax.
    pub fn nt(batch: usize, m: usize, n: usize, k: usize, x: View<'a>, w: View<'a>) -> Self {
        Matmul {
            batch,
            m,
            n,
            k,
            x,
            w,
            w_transposed: false,
            bias: None,
            scale: None,
            residual: None,
            gate: None,
            act: Activation::Identity,
            alpha: 1.0,
        }
    }
}

/// Gate rows inside an f32 tensor: output row r (of every batch) is multiplied by the row
/// `r / group` starting at `offset + (r / group)·row_stride` (N values).
#[derive(Clone, Copy, Debug)]
pub struct Gate<'a> {
    pub tensor: &'a Tensor,
    pub offset: usize,
    pub row_stride: usize,
    pub group: usize,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct MatmulParams {
    m: u32,
    n: u32,
    k: u32,
    alpha: f32,
    x_offset: u32,
    x_rs: u32,
    x_bs: u32,
    g_offset: u32,
    w_offset: u32,
    w_rs: u32,
    w_bs: u32,
    g_rs: u32,
    y_offset: u32,
    y_rs: u32,
    y_bs: u32,
    g_group: u32,
    r_offset: u32,
    r_rs: u32,
    r_bs: u32,
    _p3: u32,
}

const MM_WG: usize = 8; // 8x8 invocations, 4x4 outputs each: a 32x32 tile (16x64 when M <= 16)

pub fn matmul_into(rec: &mut Recorder, s: &Matmul<'_>, y: View<'_>) -> Result<()> {
    const OP: &str = "matmul";
    need_f32(OP, "x", s.x.tensor)?;
    need_float(OP, "w", s.w.tensor)?;
    need_f32(OP, "y", y.tensor)?;
    s.x.check(OP, "x", s.batch, s.m, s.k)?;
    if s.w_transposed {
        s.w.check(OP, "w (K, N)", s.batch, s.k, s.n)?;
    } else {
        s.w.check(OP, "w (N, K)", s.batch, s.n, s.k)?;
    }
    y.check(OP, "y", s.batch, s.m, s.n)?;
    let aux_dtype = s.bias.or(s.scale).map(|t| t.dtype()).unwrap_or(DType::F32);
    for (name, t) in [("bias", s.bias), ("scale", s.scale)] {
        if let Some(t) = t {
            need_float(OP, name, t)?;
            if t.len() != s.n {
                return Err(shape_err(
                    OP,
                    format!("{name} has {} elements, N = {}", t.len(), s.n),
                ));
            }
            if t.dtype() != aux_dtype {
                return Err(shape_err(OP, "bias and scale must share a dtype"));
            }
        }
    }
    if let Some(r) = &s.residual {
        need_f32(OP, "residual", r.tensor)?;
        r.check(OP, "residual", s.batch, s.m, s.n)?;
    }
    if let Some(g) = &s.gate {
        need_f32(OP, "gate", g.tensor)?;
        if g.group == 0 {
            return Err(shape_err(OP, "gate group must be at least 1"));
        }
        let last = g.offset + (s.m - 1) / g.group * g.row_stride + s.n - 1;
        if s.m > 0 && s.n > 0 && last >= g.tensor.len() {
            return Err(shape_err(
                OP,
                format!(
                    "gate rows (offset {}, stride {}, group {}) reach element {last} of {:?}",
                    g.offset,
                    g.row_stride,
                    g.group,
                    g.tensor.shape()
                ),
            ));
        }
    }
    let w_bs = if s.batch == 1 { 0 } else { s.w.batch_stride };
    let res = s.residual.unwrap_or(View {
        tensor: y.tensor,
        offset: 0,
        row_stride: 0,
        batch_stride: 0,
    });
    let p = MatmulParams {
        m: u32_of(OP, "m", s.m)?,
        n: u32_of(OP, "n", s.n)?,
        k: u32_of(OP, "k", s.k)?,
        alpha: s.alpha,
        x_offset: u32_of(OP, "x offset", s.x.offset)?,
        x_rs: u32_of(OP, "x row stride", s.x.row_stride)?,
        x_bs: u32_of(OP, "x batch stride", s.x.batch_stride)?,
        w_offset: u32_of(OP, "w offset", s.w.offset)?,
        w_rs: u32_of(OP, "w row stride", s.w.row_stride)?,
        w_bs: u32_of(OP, "w batch stride", w_bs)?,
        y_offset: u32_of(OP, "y offset", y.offset)?,
        y_rs: u32_of(OP, "y row stride", y.row_stride)?,
        y_bs: u32_of(OP, "y batch stride", y.batch_stride)?,
        r_offset: u32_of(OP, "residual offset", res.offset)?,
        r_rs: u32_of(OP, "residual row stride", res.row_stride)?,
        r_bs: u32_of(OP, "residual batch stride", res.batch_stride)?,
        g_offset: u32_of(OP, "gate offset", s.gate.map_or(0, |g| g.offset))?,
        g_rs: u32_of(OP, "gate row stride", s.gate.map_or(0, |g| g.row_stride))?,
        g_group: u32_of(OP, "gate group", s.gate.map_or(1, |g| g.group))?,
        ..Zeroable::zeroed()
    };
    // skinny products (the expert's 16 action tokens): a 16 x 64 tile keeps every invocation busy
    let (wg_x, wg_y) = if s.m <= 16 {
        (2 * MM_WG, MM_WG / 2)
    } else {
        (MM_WG, MM_WG)
    };
    let overrides = [
        ("W_DTYPE", s.w.tensor.dtype().code() as f64),
        ("B_DTYPE", aux_dtype.code() as f64),
        ("TRANS_W", b(s.w_transposed)),
        ("ACT", s.act.code() as f64),
        ("HAS_BIAS", b(s.bias.is_some())),
        ("HAS_SCALE", b(s.scale.is_some())),
        ("HAS_RES", b(s.residual.is_some())),
        ("HAS_GATE", b(s.gate.is_some())),
        ("WG_X", wg_x as f64),
        ("WG_Y", wg_y as f64),
    ];
    let groups = [
        s.n.div_ceil(4 * wg_x) as u32,
        s.m.div_ceil(4 * wg_y) as u32,
        s.batch as u32,
    ];
    rec.dispatch(
        &kernels::MATMUL,
        &overrides,
        bytemuck::bytes_of(&p),
        &[
            Arg::T(s.x.tensor),
            Arg::T(s.w.tensor),
            opt(s.bias),
            opt(s.scale),
            opt(s.residual.map(|r| r.tensor)),
            Arg::T(y.tensor),
            opt(s.gate.map(|g| g.tensor)),
        ],
        groups,
    )
}

/// Options fused into a linear layer's epilogue.
#[derive(Clone, Copy, Debug)]
pub struct Epilogue<'a> {
    pub act: Activation,
    /// Per-output-column factor after the activation (LayerScale).
    pub scale: Option<&'a Tensor>,
    /// Added last, same shape as the output (residual stream).
    pub residual: Option<&'a Tensor>,
    pub alpha: f32,
}

impl Default for Epilogue<'_> {
    fn default() -> Self {
        Epilogue {
            act: Activation::Identity,
            scale: None,
            residual: None,
            alpha: 1.0,
        }
    }
}

impl<'a> Epilogue<'a> {
    pub fn act(act: Activation) -> Self {
        Epilogue {
            act,
            ..Default::default()
        }
    }
    pub fn residual(r: &'a Tensor) -> Self {
        Epilogue {
            residual: Some(r),
            ..Default::default()
        }
    }
}

/// `nn.Linear`: x (.., K) · w (N, K)ᵀ + bias (N) → (.., N), with a fused epilogue.
pub fn linear(
    rec: &mut Recorder,
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    epi: Epilogue<'_>,
) -> Result<Tensor> {
    if w.shape().len() != 2 {
        return Err(shape_err(
            "linear",
            format!("weight must be (N, K), got {:?}", w.shape()),
        ));
    }
    let mut shape = x.shape().to_vec();
    *shape
        .last_mut()
        .ok_or_else(|| shape_err("linear", "x is a scalar"))? = w.shape()[0];
    let y = rec.context().empty(&shape, DType::F32)?;
    linear_into(rec, x, w, bias, epi, &y)?;
    Ok(y)
}

pub fn linear_into(
    rec: &mut Recorder,
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    epi: Epilogue<'_>,
    y: &Tensor,
) -> Result<()> {
    let (n, k) = match w.shape() {
        [n, k] => (*n, *k),
        s => {
            return Err(shape_err(
                "linear",
                format!("weight must be (N, K), got {s:?}"),
            ))
        }
    };
    if x.cols() != k {
        return Err(shape_err(
            "linear",
            format!(
                "x {:?} has K = {}, weight {:?} expects {k}",
                x.shape(),
                x.cols(),
                w.shape()
            ),
        ));
    }
    let m = x.rows();
    if y.len() != m * n {
        return Err(shape_err(
            "linear",
            format!("output {:?} does not hold ({m}, {n})", y.shape()),
        ));
    }
    if let Some(r) = epi.residual {
        if r.len() != m * n {
            return Err(shape_err(
                "linear",
                format!("residual {:?} does not match output ({m}, {n})", r.shape()),
            ));
        }
    }
    let mat = |t| View {
        tensor: t,
        offset: 0,
        row_stride: 0,
        batch_stride: 0,
    };
    let spec = Matmul {
        batch: 1,
        m,
        n,
        k,
        x: View {
            row_stride: k,
            ..mat(x)
        },
        w: View {
            row_stride: k,
            ..mat(w)
        },
        w_transposed: false,
        bias,
        scale: epi.scale,
        residual: epi.residual.map(|r| View {
            row_stride: n,
            ..mat(r)
        }),
        gate: None,
        act: epi.act,
        alpha: epi.alpha,
    };
    matmul_into(
        rec,
        &spec,
        View {
            row_stride: n,
            ..mat(y)
        },
    )
}

fn bmm(rec: &mut Recorder, a: &Tensor, w: &Tensor, transposed: bool) -> Result<Tensor> {
    let op = "bmm";
    let (bt, m, k) = match a.shape() {
        [bt, m, k] => (*bt, *m, *k),
        s => return Err(shape_err(op, format!("a must be (B, M, K), got {s:?}"))),
    };
    let (wb, n) = match (w.shape(), transposed) {
        ([wb, kk, n], true) if *kk == k => (*wb, *n),
        ([wb, n, kk], false) if *kk == k => (*wb, *n),
        (s, _) => {
            return Err(shape_err(
                op,
                format!("b {s:?} does not match a {:?}", a.shape()),
            ))
        }
    };
    if wb != bt && wb != 1 {
        return Err(shape_err(op, format!("batch {bt} vs {wb}")));
    }
    let y = rec.context().empty(&[bt, m, n], DType::F32)?;
    let mut wv = View::contiguous(w);
    if wb == 1 {
        wv.batch_stride = 0;
    }
    let spec = Matmul {
        w_transposed: transposed,
        ..Matmul::nt(bt, m, n, k, View::contiguous(a), wv)
    };
    matmul_into(rec, &spec, View::contiguous(&y))?;
    Ok(y)
}

/// Batched `a (B, M, K) · b (B, N, K)ᵀ → (B, M, N)` (b may have batch 1, shared).
pub fn bmm_nt(rec: &mut Recorder, a: &Tensor, b: &Tensor) -> Result<Tensor> {
    bmm(rec, a, b, false)
}

/// Batched `a (B, M, K) · b (B, K, N) → (B, M, N)` (b may have batch 1, shared).
pub fn bmm_nn(rec: &mut Recorder, a: &Tensor, b: &Tensor) -> Result<Tensor> {
    bmm(rec, a, b, true)
}

/// Multi-head attention over token rows; q/k/v/out rows hold `heads · head_dim` values at the
/// view's offset, so they may be column slices of a fused QKV projection.
#[derive(Clone, Copy, Debug)]
pub struct Attention<'a> {
    pub batch: usize,
    pub lq: usize,
    pub lk: usize,
    pub heads: usize,
    pub head_dim: usize,
    pub q: View<'a>,
    pub k: View<'a>,
    pub v: View<'a>,
    pub scale: f32,
    /// Additive bias (B or 1, H, Lq, Lk) f32 (T5 position bias).
    pub bias: Option<&'a Tensor>,
    /// (B, Lk) u32, 1 = attend.
    pub key_mask: Option<&'a Tensor>,
    pub causal: bool,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct AttentionParams {
    lq: u32,
    lk: u32,
    heads: u32,
    hd: u32,
    q_offset: u32,
    q_rs: u32,
    q_bs: u32,
    scale: f32,
    k_offset: u32,
    k_rs: u32,
    k_bs: u32,
    causal_offset: i32,
    v_offset: u32,
    v_rs: u32,
    v_bs: u32,
    bias_bs: u32,
    o_offset: u32,
    o_rs: u32,
    o_bs: u32,
    _p0: u32,
}

pub const MAX_HEAD_DIM: usize = 256;
/// Query rows per attention workgroup (`QT` in shaders/attention.wgsl).
const ATTENTION_QUERY_TILE: usize = 4;

pub fn attention_into(rec: &mut Recorder, s: &Attention<'_>, out: View<'_>) -> Result<()> {
    const OP: &str = "attention";
    if s.head_dim == 0 || s.head_dim > MAX_HEAD_DIM {
        return Err(shape_err(
            OP,
            format!("head_dim {} outside 1..={MAX_HEAD_DIM}", s.head_dim),
        ));
    }
    if s.lq == 0 || s.lk == 0 || s.heads == 0 || s.batch == 0 {
        return Err(shape_err(
            OP,
            format!(
                "empty attention (B {}, Lq {}, Lk {}, H {})",
                s.batch, s.lq, s.lk, s.heads
            ),
        ));
    }
    let width = s.heads * s.head_dim;
    for (name, v, rows) in [
        ("q", &s.q, s.lq),
        ("k", &s.k, s.lk),
        ("v", &s.v, s.lk),
        ("out", &out, s.lq),
    ] {
        need_f32(OP, name, v.tensor)?;
        v.check(OP, name, s.batch, rows, width)?;
    }
    let mut bias_bs = 0;
    if let Some(bias) = s.bias {
        need_f32(OP, "bias", bias)?;
        let per = s.heads * s.lq * s.lk;
        bias_bs = match bias.len() {
            n if n == per => 0,
            n if n == per * s.batch => per,
            _ => {
                return Err(shape_err(
                    OP,
                    format!(
                        "bias {:?} is neither (1 or {}, {}, {}, {})",
                        bias.shape(),
                        s.batch,
                        s.heads,
                        s.lq,
                        s.lk
                    ),
                ))
            }
        };
    }
    if let Some(m) = s.key_mask {
        if m.dtype() != DType::U32 || m.len() != s.batch * s.lk {
            return Err(shape_err(
                OP,
                format!(
                    "key mask must be ({}, {}) u32, got {:?} {:?}",
                    s.batch,
                    s.lk,
                    m.shape(),
                    m.dtype()
                ),
            ));
        }
    }
    let p = AttentionParams {
        lq: s.lq as u32,
        lk: s.lk as u32,
        heads: s.heads as u32,
        hd: s.head_dim as u32,
        q_offset: u32_of(OP, "q offset", s.q.offset)?,
        q_rs: u32_of(OP, "q row stride", s.q.row_stride)?,
        q_bs: u32_of(OP, "q batch stride", s.q.batch_stride)?,
        scale: s.scale,
        k_offset: u32_of(OP, "k offset", s.k.offset)?,
        k_rs: u32_of(OP, "k row stride", s.k.row_stride)?,
        k_bs: u32_of(OP, "k batch stride", s.k.batch_stride)?,
        causal_offset: s.lk as i32 - s.lq as i32,
        v_offset: u32_of(OP, "v offset", s.v.offset)?,
        v_rs: u32_of(OP, "v row stride", s.v.row_stride)?,
        v_bs: u32_of(OP, "v batch stride", s.v.batch_stride)?,
        bias_bs: bias_bs as u32,
        o_offset: u32_of(OP, "out offset", out.offset)?,
        o_rs: u32_of(OP, "out row stride", out.row_stride)?,
        o_bs: u32_of(OP, "out batch stride", out.batch_stride)?,
        _p0: 0,
    };
    let overrides = [
        ("HAS_BIAS", b(s.bias.is_some())),
        ("HAS_MASK", b(s.key_mask.is_some())),
        ("CAUSAL", b(s.causal)),
    ];
    rec.dispatch(
        &kernels::ATTENTION,
        &overrides,
        bytemuck::bytes_of(&p),
        &[
            Arg::T(s.q.tensor),
            Arg::T(s.k.tensor),
            Arg::T(s.v.tensor),
            opt(s.bias),
            opt(s.key_mask),
            Arg::T(out.tensor),
        ],
        [
            u32_of(OP, "lq", s.lq.div_ceil(ATTENTION_QUERY_TILE))?,
            s.heads as u32,
            s.batch as u32,
        ],
    )
}

/// Self-attention over a fused projection `qkv` (B, L, 3·H·hd) laid out [Q | K | V] per row
/// (one GEMM against concatenated weights): returns (B, L, H·hd).
#[allow(clippy::too_many_arguments)]
pub fn fused_self_attention(
    rec: &mut Recorder,
    qkv: &Tensor,
    batch: usize,
    l: usize,
    heads: usize,
    head_dim: usize,
    scale: f32,
    bias: Option<&Tensor>,
    key_mask: Option<&Tensor>,
) -> Result<Tensor> {
    let inner = heads * head_dim;
    let q = View {
        tensor: qkv,
        offset: 0,
        row_stride: 3 * inner,
        batch_stride: l * 3 * inner,
    };
    let spec = Attention {
        batch,
        lq: l,
        lk: l,
        heads,
        head_dim,
        q,
        k: View { offset: inner, ..q },
        v: View {
            offset: 2 * inner,
            ..q
        },
        scale,
        bias,
        key_mask,
        causal: false,
    };
    attention(rec, &spec)
}

/// Attention with a freshly allocated output (B, Lq, H·hd).
pub fn attention(rec: &mut Recorder, s: &Attention<'_>) -> Result<Tensor> {
    let out = rec
        .context()
        .empty(&[s.batch, s.lq, s.heads * s.head_dim], DType::F32)?;
    attention_into(rec, s, View::contiguous(&out))?;
    Ok(out)
}

/// Row normalisations of shaders/norm.wgsl.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NormKind {
    /// PyTorch LayerNorm with weight and bias.
    LayerNorm,
    /// T5LayerNorm: `w ⊙ x·rsqrt(mean(x²)+eps)`.
    T5Rms,
    /// Gemma RMSNorm: `(1 + w) ⊙ x·rsqrt(mean(x²)+eps)`.
    GemmaRms,
    /// LayerNorm without affine parameters (in front of adaLN modulation).
    LayerNormPlain,
}

impl NormKind {
    fn mode(self) -> u32 {
        match self {
            NormKind::LayerNorm => 0,
            NormKind::T5Rms => 1,
            NormKind::GemmaRms => 2,
            NormKind::LayerNormPlain => 3,
        }
    }
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct NormParams {
    rows: u32,
    d: u32,
    x_rs: u32,
    y_rs: u32,
    x_offset: u32,
    y_offset: u32,
    eps: f32,
    group: u32,
    mod_rs: u32,
    shift_offset: u32,
    scale_offset: u32,
    _p0: u32,
}

impl NormParams {
    /// Contiguous (rows, d), no modulation.
    fn rows(rows: usize, d: usize, eps: f32) -> Self {
        NormParams {
            rows: rows as u32,
            d: d as u32,
            x_rs: d as u32,
            y_rs: d as u32,
            eps,
            group: 1,
            ..Zeroable::zeroed()
        }
    }
}

pub fn norm_into(
    rec: &mut Recorder,
    x: &Tensor,
    kind: NormKind,
    w: Option<&Tensor>,
    bias: Option<&Tensor>,
    eps: f32,
    y: &Tensor,
) -> Result<()> {
    const OP: &str = "norm";
    need_f32(OP, "x", x)?;
    need_f32(OP, "y", y)?;
    let d = x.cols();
    if y.len() != x.len() {
        return Err(shape_err(
            OP,
            format!("output {:?} vs input {:?}", y.shape(), x.shape()),
        ));
    }
    let needs_w = kind != NormKind::LayerNormPlain;
    let needs_b = kind == NormKind::LayerNorm;
    for (name, t, needed) in [("weight", w, needs_w), ("bias", bias, needs_b)] {
        match (t, needed) {
            (Some(t), true) => {
                need_float(OP, name, t)?;
                if t.len() != d {
                    return Err(shape_err(
                        OP,
                        format!("{name} has {} elements, rows have {d}", t.len()),
                    ));
                }
            }
            (None, true) => return Err(shape_err(OP, format!("{kind:?} needs a {name}"))),
            _ => {}
        }
    }
    if let (Some(w), Some(bb)) = (w, bias) {
        if needs_b && w.dtype() != bb.dtype() {
            return Err(shape_err(OP, "weight and bias must share a dtype"));
        }
    }
    let rows = x.rows();
    let p = NormParams::rows(rows, d, eps);
    let wdt = w.map(|t| t.dtype()).unwrap_or(DType::F32);
    rec.dispatch(
        &kernels::NORM,
        &[("MODE", kind.mode() as f64), ("W_DTYPE", wdt.code() as f64)],
        bytemuck::bytes_of(&p),
        &[
            Arg::T(x),
            opt(w.filter(|_| needs_w)),
            opt(bias.filter(|_| needs_b)),
            Arg::T(y),
            Arg::Unused,
        ],
        grid(rows),
    )
}

/// Rows of adaLN modulation inside an f32 tensor: row g starts at `offset + g·row_stride`
/// (e.g. the rows of one integration step in a (B, steps, width) conditioning output).
#[derive(Clone, Copy, Debug)]
pub struct ModRows<'a> {
    pub tensor: &'a Tensor,
    pub offset: usize,
    pub row_stride: usize,
}

impl<'a> ModRows<'a> {
    /// Row g = row g of a contiguous (G, width) tensor.
    pub fn contiguous(t: &'a Tensor) -> Self {
        ModRows {
            tensor: t,
            offset: 0,
            row_stride: t.cols(),
        }
    }
}

/// adaLN: `y = LN(x)·(1 + scale) + shift` without affine weights, one modulation row per
/// `group` rows of x (e.g. the 16 action tokens of one environment). In modulation row g, shift
/// is at columns `shift_col..shift_col + D` and scale at `scale_col..scale_col + D`.
pub fn modulated_layer_norm(
    rec: &mut Recorder,
    x: &Tensor,
    modulation: ModRows<'_>,
    group: usize,
    shift_col: usize,
    scale_col: usize,
    eps: f32,
) -> Result<Tensor> {
    const OP: &str = "modulated_layer_norm";
    need_f32(OP, "x", x)?;
    need_f32(OP, "modulation", modulation.tensor)?;
    let (rows, d) = (x.rows(), x.cols());
    if group == 0 || rows % group != 0 {
        return Err(shape_err(
            OP,
            format!("{rows} rows are not whole groups of {group}"),
        ));
    }
    let groups = rows / group;
    let last =
        modulation.offset + (groups - 1) * modulation.row_stride + shift_col.max(scale_col) + d - 1;
    if last >= modulation.tensor.len() {
        return Err(shape_err(OP, format!("modulation {:?} does not hold {groups} rows of shift/scale at columns {shift_col}/{scale_col} (+{d}) from offset {} with stride {}", modulation.tensor.shape(), modulation.offset, modulation.row_stride)));
    }
    let y = rec.context().empty(x.shape(), DType::F32)?;
    let p = NormParams {
        group: group as u32,
        mod_rs: u32_of(OP, "modulation row stride", modulation.row_stride)?,
        shift_offset: u32_of(OP, "shift offset", modulation.offset + shift_col)?,
        scale_offset: u32_of(OP, "scale offset", modulation.offset + scale_col)?,
        ..NormParams::rows(rows, d, eps)
    };
    rec.dispatch(
        &kernels::NORM_MODULATED,
        &[],
        bytemuck::bytes_of(&p),
        &[
            Arg::T(x),
            Arg::Unused,
            Arg::Unused,
            Arg::T(&y),
            Arg::T(modulation.tensor),
        ],
        grid(rows),
    )?;
    Ok(y)
}

pub fn norm(
    rec: &mut Recorder,
    x: &Tensor,
    kind: NormKind,
    w: Option<&Tensor>,
    bias: Option<&Tensor>,
    eps: f32,
) -> Result<Tensor> {
    let y = rec.context().empty(x.shape(), DType::F32)?;
    norm_into(rec, x, kind, w, bias, eps, &y)?;
    Ok(y)
}

pub fn layer_norm(
    rec: &mut Recorder,
    x: &Tensor,
    w: &Tensor,
    bias: &Tensor,
    eps: f32,
) -> Result<Tensor> {
    norm(rec, x, NormKind::LayerNorm, Some(w), Some(bias), eps)
}

pub fn rms_norm(rec: &mut Recorder, x: &Tensor, w: &Tensor, eps: f32) -> Result<Tensor> {
    norm(rec, x, NormKind::T5Rms, Some(w), None, eps)
}

pub fn gemma_rms_norm(rec: &mut Recorder, x: &Tensor, w: &Tensor, eps: f32) -> Result<Tensor> {
    norm(rec, x, NormKind::GemmaRms, Some(w), None, eps)
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct SoftmaxParams {
    rows: u32,
    d: u32,
    scale: f32,
    _p0: u32,
}

/// Softmax over the last dimension of `scale · x`.
pub fn softmax_into(rec: &mut Recorder, x: &Tensor, scale: f32, y: &Tensor) -> Result<()> {
    need_f32("softmax", "x", x)?;
    need_f32("softmax", "y", y)?;
    if y.len() != x.len() {
        return Err(shape_err(
            "softmax",
            format!("output {:?} vs input {:?}", y.shape(), x.shape()),
        ));
    }
    let p = SoftmaxParams {
        rows: x.rows() as u32,
        d: x.cols() as u32,
        scale,
        _p0: 0,
    };
    rec.dispatch(
        &kernels::SOFTMAX,
        &[],
        bytemuck::bytes_of(&p),
        &[Arg::T(x), Arg::T(y)],
        grid(x.rows()),
    )
}

pub fn softmax(rec: &mut Recorder, x: &Tensor, scale: f32) -> Result<Tensor> {
    let y = rec.context().empty(x.shape(), DType::F32)?;
    softmax_into(rec, x, scale, &y)?;
    Ok(y)
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct EltParams {
    n: u32,
    b_len: u32,
    alpha: f32,
    beta: f32,
}

/// `y = act(alpha·x + beta)` element-wise.
pub fn unary_into(
    rec: &mut Recorder,
    x: &Tensor,
    act: Activation,
    alpha: f32,
    beta: f32,
    y: &Tensor,
) -> Result<()> {
    need_f32("unary", "x", x)?;
    need_f32("unary", "y", y)?;
    if y.len() != x.len() {
        return Err(shape_err(
            "unary",
            format!("output {:?} vs input {:?}", y.shape(), x.shape()),
        ));
    }
    let n = u32_of("unary", "elements", x.len())?;
    let p = EltParams {
        n,
        b_len: 1,
        alpha,
        beta,
    };
    rec.dispatch(
        &kernels::UNARY,
        &[("ACT", act.code() as f64)],
        bytemuck::bytes_of(&p),
        &[Arg::T(x), Arg::Unused, Arg::T(y)],
        grid(x.len().div_ceil(256)),
    )
}

pub fn activation(rec: &mut Recorder, x: &Tensor, act: Activation) -> Result<Tensor> {
    let y = rec.context().empty(x.shape(), DType::F32)?;
    unary_into(rec, x, act, 1.0, 0.0, &y)?;
    Ok(y)
}

/// `y = alpha·x + beta`.
pub fn scale(rec: &mut Recorder, x: &Tensor, alpha: f32, beta: f32) -> Result<Tensor> {
    let y = rec.context().empty(x.shape(), DType::F32)?;
    unary_into(rec, x, Activation::Identity, alpha, beta, &y)?;
    Ok(y)
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BinaryOp {
    Add,
    Mul,
}

/// `y[i] = a[i] op b[i mod len(b)]`: b of a's size, or of a trailing block of it (broadcast).
pub fn binary_into(
    rec: &mut Recorder,
    a: &Tensor,
    bt: &Tensor,
    op: BinaryOp,
    y: &Tensor,
) -> Result<()> {
    for (n, t) in [("a", a), ("b", bt), ("y", y)] {
        need_f32("binary", n, t)?;
    }
    if bt.is_empty() || a.len() % bt.len() != 0 || y.len() != a.len() {
        return Err(shape_err(
            "binary",
            format!(
                "cannot broadcast b {:?} over a {:?} into {:?}",
                bt.shape(),
                a.shape(),
                y.shape()
            ),
        ));
    }
    let p = EltParams {
        n: u32_of("binary", "elements", a.len())?,
        b_len: bt.len() as u32,
        alpha: 1.0,
        beta: 0.0,
    };
    let code = match op {
        BinaryOp::Add => 0.0,
        BinaryOp::Mul => 1.0,
    };
    rec.dispatch(
        &kernels::BINARY,
        &[("OP", code)],
        bytemuck::bytes_of(&p),
        &[Arg::T(a), Arg::T(bt), Arg::T(y)],
        grid(a.len().div_ceil(256)),
    )
}

pub fn add(rec: &mut Recorder, a: &Tensor, bt: &Tensor) -> Result<Tensor> {
    let y = rec.context().empty(a.shape(), DType::F32)?;
    binary_into(rec, a, bt, BinaryOp::Add, &y)?;
    Ok(y)
}

pub fn mul(rec: &mut Recorder, a: &Tensor, bt: &Tensor) -> Result<Tensor> {
    let y = rec.context().empty(a.shape(), DType::F32)?;
    binary_into(rec, a, bt, BinaryOp::Mul, &y)?;
    Ok(y)
}

/// Gated unit: x (.., 2F) → act(x[.., :F]) ⊙ x[.., F:] (T5 gated-GELU with fused wi_0/wi_1, SwiGLU).
pub fn gated(rec: &mut Recorder, x: &Tensor, act: Activation) -> Result<Tensor> {
    need_f32("gated", "x", x)?;
    if x.cols() % 2 != 0 {
        return Err(shape_err(
            "gated",
            format!("last dimension of {:?} must be even", x.shape()),
        ));
    }
    let f = x.cols() / 2;
    let mut shape = x.shape().to_vec();
    *shape.last_mut().unwrap() = f;
    let y = rec.context().empty(&shape, DType::F32)?;
    let n = y.len();
    let p = EltParams {
        n: u32_of("gated", "elements", n)?,
        b_len: f as u32,
        alpha: 1.0,
        beta: 0.0,
    };
    rec.dispatch(
        &kernels::GATED,
        &[("ACT", act.code() as f64)],
        bytemuck::bytes_of(&p),
        &[Arg::T(x), Arg::Unused, Arg::T(&y)],
        grid(n.div_ceil(256)),
    )?;
    Ok(y)
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct EmbedParams {
    rows: u32,
    d: u32,
    vocab: u32,
    _p0: u32,
}

/// Embedding gather: ids (checked against the vocabulary here) → (len(ids), D).
pub fn embedding(rec: &mut Recorder, ids: &[u32], table: &Tensor) -> Result<Tensor> {
    need_float("embedding", "table", table)?;
    let (vocab, d) = match table.shape() {
        [v, d] => (*v, *d),
        s => {
            return Err(shape_err(
                "embedding",
                format!("table must be (V, D), got {s:?}"),
            ))
        }
    };
    if let Some((pos, id)) = ids.iter().enumerate().find(|(_, &id)| id as usize >= vocab) {
        return Err(shape_err(
            "embedding",
            format!("token id {id} at position {pos} is out of range for a vocabulary of {vocab}"),
        ));
    }
    let ctx = rec.context().clone();
    let idt = ctx.upload_u32(&[ids.len()], ids)?;
    let y = ctx.empty(&[ids.len(), d], DType::F32)?;
    let p = EmbedParams {
        rows: ids.len() as u32,
        d: d as u32,
        vocab: vocab as u32,
        _p0: 0,
    };
    rec.dispatch(
        &kernels::EMBEDDING,
        &[("W_DTYPE", table.dtype().code() as f64)],
        bytemuck::bytes_of(&p),
        &[Arg::T(&idt), Arg::T(table), Arg::T(&y)],
        grid((ids.len() * d).div_ceil(256)),
    )?;
    Ok(y)
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct PatchParams {
    batch: u32,
    c: u32,
    h: u32,
    w: u32,
    p: u32,
    gh: u32,
    gw: u32,
    _p0: u32,
}

/// img (B, C, H, W) → patches (B, (H/p)·(W/p), C·p·p), row-major over the patch grid.
pub fn im2col(rec: &mut Recorder, img: &Tensor, patch: usize) -> Result<Tensor> {
    need_f32("im2col", "image", img)?;
    let (bt, c, h, w) = match img.shape() {
        [b, c, h, w] => (*b, *c, *h, *w),
        s => {
            return Err(shape_err(
                "im2col",
                format!("image must be (B, C, H, W), got {s:?}"),
            ))
        }
    };
    if patch == 0 || h % patch != 0 || w % patch != 0 {
        return Err(shape_err(
            "im2col",
            format!("image size {h}x{w} is not divisible by the patch size {patch}"),
        ));
    }
    let (gh, gw) = (h / patch, w / patch);
    let y = rec
        .context()
        .empty(&[bt, gh * gw, c * patch * patch], DType::F32)?;
    let p = PatchParams {
        batch: bt as u32,
        c: c as u32,
        h: h as u32,
        w: w as u32,
        p: patch as u32,
        gh: gh as u32,
        gw: gw as u32,
        _p0: 0,
    };
    rec.dispatch(
        &kernels::IM2COL,
        &[],
        bytemuck::bytes_of(&p),
        &[Arg::T(img), Arg::T(&y)],
        grid(y.len().div_ceil(256)),
    )?;
    Ok(y)
}

/// Conv2d patch embedding (kernel = stride = p): img (B, C, H, W), weight (D, C, p, p), bias (D)
/// → (B, N, D) = im2col(img) · weight.view(D, C·p·p)ᵀ + bias.
pub fn patch_embed(
    rec: &mut Recorder,
    img: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
) -> Result<Tensor> {
    let (d, c, p) = match weight.shape() {
        [d, c, p, q] if p == q => (*d, *c, *p),
        s => {
            return Err(shape_err(
                "patch_embed",
                format!("weight must be (D, C, p, p), got {s:?}"),
            ))
        }
    };
    if img.shape().get(1) != Some(&c) {
        return Err(shape_err(
            "patch_embed",
            format!(
                "image {:?} has the wrong channel count for weight {:?}",
                img.shape(),
                weight.shape()
            ),
        ));
    }
    let cols = im2col(rec, img, p)?;
    let w2 = weight.reshape(&[d, c * p * p])?;
    linear(rec, &cols, &w2, bias, Epilogue::default())
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct CopyParams {
    s: [u32; 4],
    x_st: [u32; 4],
    y_st: [u32; 4],
    x_offset: u32,
    y_offset: u32,
    n: u32,
    _p0: u32,
}

/// A 4-D strided view: `offset + Σ i_d·strides_d`.
#[derive(Clone, Copy, Debug)]
pub struct Strided {
    pub offset: usize,
    pub strides: [usize; 4],
}

fn contiguous_strides(shape: &[usize; 4]) -> [usize; 4] {
    [
        shape[1] * shape[2] * shape[3],
        shape[2] * shape[3],
        shape[3],
        1,
    ]
}

fn as4(shape: &[usize]) -> Result<[usize; 4]> {
    if shape.len() > 4 {
        return Err(shape_err(
            "layout",
            format!("rank {} > 4 ({shape:?})", shape.len()),
        ));
    }
    let mut s = [1usize; 4];
    s[4 - shape.len()..].copy_from_slice(shape);
    Ok(s)
}

fn strided_last(v: &Strided, shape: &[usize; 4]) -> usize {
    v.offset + (0..4).map(|d| (shape[d] - 1) * v.strides[d]).sum::<usize>()
}

/// Copies a strided 4-D view of x into a strided 4-D view of y.
pub fn copy_strided_into(
    rec: &mut Recorder,
    x: &Tensor,
    xv: Strided,
    y: &Tensor,
    yv: Strided,
    shape: [usize; 4],
) -> Result<()> {
    need_f32("copy", "x", x)?;
    need_f32("copy", "y", y)?;
    let n = numel(&shape);
    if n == 0 {
        return Ok(());
    }
    if strided_last(&xv, &shape) >= x.len() || strided_last(&yv, &shape) >= y.len() {
        return Err(shape_err(
            "copy",
            format!(
                "view {shape:?} out of range of {:?} or {:?}",
                x.shape(),
                y.shape()
            ),
        ));
    }
    let c = |v: [usize; 4]| v.map(|e| e as u32);
    let p = CopyParams {
        s: c(shape),
        x_st: c(xv.strides),
        y_st: c(yv.strides),
        x_offset: xv.offset as u32,
        y_offset: yv.offset as u32,
        n: u32_of("copy", "elements", n)?,
        _p0: 0,
    };
    rec.dispatch(
        &kernels::COPY_STRIDED,
        &[],
        bytemuck::bytes_of(&p),
        &[Arg::T(x), Arg::T(y)],
        grid(n.div_ceil(256)),
    )
}

/// Permutes the dimensions (rank ≤ 4): `y.shape[i] = x.shape[perm[i]]`.
pub fn transpose(rec: &mut Recorder, x: &Tensor, perm: &[usize]) -> Result<Tensor> {
    let r = x.shape().len();
    let mut seen = vec![false; r];
    if perm.len() != r
        || perm
            .iter()
            .any(|&p| p >= r || std::mem::replace(&mut seen[p], true))
    {
        return Err(shape_err(
            "transpose",
            format!("{perm:?} is not a permutation of {r} dimensions"),
        ));
    }
    let out_shape: Vec<usize> = perm.iter().map(|&p| x.shape()[p]).collect();
    let y = rec.context().empty(&out_shape, DType::F32)?;
    // strides of x in its own rank, then picked in output order and padded to 4-D
    let xs = as4(x.shape())?;
    let xst4 = contiguous_strides(&xs);
    let xst = &xst4[4 - r..];
    let mut in_st = [0usize; 4];
    for (i, &p) in perm.iter().enumerate() {
        in_st[4 - r + i] = xst[p];
    }
    let shape4 = as4(&out_shape)?;
    copy_strided_into(
        rec,
        x,
        Strided {
            offset: 0,
            strides: in_st,
        },
        &y,
        Strided {
            offset: 0,
            strides: contiguous_strides(&shape4),
        },
        shape4,
    )?;
    Ok(y)
}

/// `x[.., start..start+len, ..]` along `dim`.
pub fn slice(
    rec: &mut Recorder,
    x: &Tensor,
    dim: usize,
    start: usize,
    len: usize,
) -> Result<Tensor> {
    let shape = x.shape();
    if dim >= shape.len() || start + len > shape[dim] {
        return Err(shape_err(
            "slice",
            format!("[{start}, {}) along dim {dim} of {shape:?}", start + len),
        ));
    }
    let mut out = shape.to_vec();
    out[dim] = len;
    let y = rec.context().empty(&out, DType::F32)?;
    let pad = 4 - shape.len();
    let xst = contiguous_strides(&as4(shape)?);
    let o4 = as4(&out)?;
    copy_strided_into(
        rec,
        x,
        Strided {
            offset: start * xst[dim + pad],
            strides: xst,
        },
        &y,
        Strided {
            offset: 0,
            strides: contiguous_strides(&o4),
        },
        o4,
    )?;
    Ok(y)
}

/// Concatenation along `dim` (same rank, equal other dimensions).
pub fn concat(rec: &mut Recorder, xs: &[&Tensor], dim: usize) -> Result<Tensor> {
    let first = xs.first().ok_or_else(|| shape_err("concat", "no inputs"))?;
    let rank = first.shape().len();
    if dim >= rank {
        return Err(shape_err("concat", format!("dim {dim} of rank {rank}")));
    }
    let mut out = first.shape().to_vec();
    out[dim] = 0;
    for (i, x) in xs.iter().enumerate() {
        let s = x.shape();
        if s.len() != rank || (0..rank).any(|d| d != dim && s[d] != first.shape()[d]) {
            return Err(shape_err(
                "concat",
                format!(
                    "input {i} {s:?} does not match {:?} outside dim {dim}",
                    first.shape()
                ),
            ));
        }
        out[dim] += s[dim];
    }
    let y = rec.context().empty(&out, DType::F32)?;
    let pad = 4 - rank;
    let yst = contiguous_strides(&as4(&out)?);
    let mut at = 0;
    for x in xs {
        let s4 = as4(x.shape())?;
        copy_strided_into(
            rec,
            x,
            Strided {
                offset: 0,
                strides: contiguous_strides(&s4),
            },
            &y,
            Strided {
                offset: at * yst[dim + pad],
                strides: yst,
            },
            s4,
        )?;
        at += x.shape()[dim];
    }
    Ok(y)
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct RngParams {
    n: u32,
    offset_lo: u32,
    offset_hi: u32,
    zero: u32,
    seed_lo: u32,
    seed_hi: u32,
    stream_lo: u32,
    stream_hi: u32,
}

/// Standard normal noise, elements `[offset, offset + n)` of the stream `(seed, stream)`;
/// bit-identical to [`crate::rng::normal`].
pub fn normal_into(
    rec: &mut Recorder,
    seed: u64,
    stream: u64,
    offset: u64,
    y: &Tensor,
) -> Result<()> {
    need_f32("normal", "y", y)?;
    let n = y.len();
    let p = RngParams {
        n: u32_of("normal", "elements", n)?,
        offset_lo: offset as u32,
        offset_hi: (offset >> 32) as u32,
        zero: 0,
        seed_lo: seed as u32,
        seed_hi: (seed >> 32) as u32,
        stream_lo: stream as u32,
        stream_hi: (stream >> 32) as u32,
    };
    let blocks = ((offset & 3) as usize + n).div_ceil(4);
    rec.dispatch(
        &kernels::NORMAL,
        &[],
        bytemuck::bytes_of(&p),
        &[Arg::T(y)],
        grid(blocks.div_ceil(64)),
    )
}

/// Random weights `std · N(0, 1)` of stream `(seed, stream)` (initialisations for benchmarks).
pub fn randn(
    rec: &mut Recorder,
    shape: &[usize],
    seed: u64,
    stream: u64,
    std: f32,
) -> Result<Tensor> {
    let n = normal(rec, shape, seed, stream, 0)?;
    scale(rec, &n, std, 0.0)
}

pub fn normal(
    rec: &mut Recorder,
    shape: &[usize],
    seed: u64,
    stream: u64,
    offset: u64,
) -> Result<Tensor> {
    let y = rec.context().empty(shape, DType::F32)?;
    normal_into(rec, seed, stream, offset, &y)?;
    Ok(y)
}

/// A resampling taps table on the device: for each of `out` output indices, `k` pairs
/// (input index, weight); unused pairs have weight 0.
#[derive(Clone, Debug)]
pub struct Taps {
    pub out: usize,
    pub k: usize,
    pub table: Tensor,
}

/// Packs taps `[(index, weight)]` per output into `k`-wide pairs (k = the widest row, at least
/// `min_k`).
pub fn pack_taps(taps: &[Vec<(usize, f64)>], min_k: usize) -> (usize, Vec<f32>) {
    let k = taps
        .iter()
        .map(Vec::len)
        .max()
        .unwrap_or(1)
        .max(min_k)
        .max(1);
    let mut data = vec![0f32; taps.len() * k * 2];
    for (o, row) in taps.iter().enumerate() {
        for (j, &(i, w)) in row.iter().enumerate() {
            data[(o * k + j) * 2] = i as f32;
            data[(o * k + j) * 2 + 1] = w as f32;
        }
    }
    (k, data)
}

impl crate::Context {
    /// Uploads a taps table for [`resample_normalize`], at least `min_k` pairs wide (row and
    /// column tables of one call must share k).
    pub fn upload_taps(&self, taps: &[Vec<(usize, f64)>], min_k: usize) -> Result<Taps> {
        let (k, data) = pack_taps(taps, min_k);
        Ok(Taps {
            out: taps.len(),
            k,
            table: self.upload_f32(&[taps.len(), k, 2], &data)?,
        })
    }

    /// RGB8 frames (B, H, W, 3) as bytes, stored four per u32 word.
    pub fn upload_rgb8(&self, b: usize, h: usize, w: usize, bytes: &[u8]) -> Result<Tensor> {
        if bytes.len() != b * h * w * 3 {
            return Err(shape_err(
                "upload_rgb8",
                format!("{} bytes for ({b}, {h}, {w}, 3) frames", bytes.len()),
            ));
        }
        let mut padded = bytes.to_vec();
        padded.resize(bytes.len().div_ceil(4) * 4, 0);
        self.upload_bytes(&[padded.len() / 4], DType::U32, &padded)
    }
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct ImageParams {
    b: u32,
    h: u32,
    w: u32,
    k: u32,
    oh: u32,
    ow: u32,
    _p0: u32,
    _p1: u32,
    mean: [f32; 4],
    inv_std: [f32; 4],
}

/// Resamples RGB8 frames (B, H, W, 3) with `rows`/`cols` taps and normalises:
/// `(x/255 − mean[c]) / std[c]`, written (B, 3, OH, OW) f32.
#[allow(clippy::too_many_arguments)]
pub fn resample_normalize(
    rec: &mut Recorder,
    frames: &Tensor,
    b: usize,
    h: usize,
    w: usize,
    rows: &Taps,
    cols: &Taps,
    mean: [f32; 3],
    std: [f32; 3],
) -> Result<Tensor> {
    const OP: &str = "resample_normalize";
    if frames.dtype() != DType::U32 || frames.len() * 4 < b * h * w * 3 {
        return Err(shape_err(
            OP,
            format!("frames must hold ({b}, {h}, {w}, 3) bytes (Context::upload_rgb8)"),
        ));
    }
    if rows.k != cols.k {
        return Err(shape_err(
            OP,
            format!(
                "row taps k = {} differ from column taps k = {}",
                rows.k, cols.k
            ),
        ));
    }
    let y = rec
        .context()
        .empty(&[b, 3, rows.out, cols.out], DType::F32)?;
    let p = ImageParams {
        b: b as u32,
        h: h as u32,
        w: w as u32,
        k: rows.k as u32,
        oh: rows.out as u32,
        ow: cols.out as u32,
        _p0: 0,
        _p1: 0,
        mean: [mean[0], mean[1], mean[2], 0.0],
        inv_std: [1.0 / std[0], 1.0 / std[1], 1.0 / std[2], 0.0],
    };
    rec.dispatch(
        &kernels::RESAMPLE_NORMALIZE,
        &[],
        bytemuck::bytes_of(&p),
        &[
            Arg::T(frames),
            Arg::T(&rows.table),
            Arg::T(&cols.table),
            Arg::T(&y),
        ],
        grid(y.len().div_ceil(256)),
    )?;
    Ok(y)
}
