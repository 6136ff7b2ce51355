//! Element-wise ops (shaders/elementwise.wgsl): `y = act(alpha·x + beta)`, broadcast add and
//! multiply, and the gated unit of T5 gated-GELU and SwiGLU.

use bytemuck::{Pod, Zeroable};

use super::{grid, need_f32, same_len, u32_of};
use crate::error::{shape_err, Result};
use crate::kernels::{Family, Kernel, KernelDef, Slot::*};
use crate::recorder::{Arg, Recorder};
use crate::tensor::{DType, Tensor};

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
    /// The `act` code of `activate` in shaders/common.wgsl.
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

/// Invocations per workgroup, one element each (`override WG`).
const WG: usize = 256;

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct EltParams {
    n: u32,
    b_len: u32,
    alpha: f32,
    beta: f32,
    group: u32,
    g_offset: u32,
    g_rs: u32,
    _p0: u32,
}

impl EltParams {
    fn new(n: u32, b_len: u32, alpha: f32, beta: f32) -> Self {
        EltParams {
            n,
            b_len,
            alpha,
            beta,
            ..Zeroable::zeroed()
        }
    }
}

const SLOTS: &[crate::kernels::Slot] = &[Uniform, Read, Read, ReadWrite];
const UNARY: Kernel<EltParams> =
    Kernel::new(Family::Elementwise, "unary", SLOTS, &[], &["WG", "ACT"]);
const BINARY: Kernel<EltParams> =
    Kernel::new(Family::Elementwise, "binary", SLOTS, &[], &["WG", "OP"]);
const GATED: Kernel<EltParams> =
    Kernel::new(Family::Elementwise, "gated", SLOTS, &[], &["WG", "ACT"]);
const UNARY_GRAD: Kernel<EltParams> = Kernel::new(
    Family::Elementwise,
    "unary_grad",
    SLOTS,
    &[],
    &["WG", "ACT"],
);
const GATE_ROWS: Kernel<EltParams> =
    Kernel::new(Family::Elementwise, "gate_rows", SLOTS, &[], &["WG"]);
const FILL: Kernel<EltParams> = Kernel::new(Family::Elementwise, "fill", SLOTS, &[], &["WG"]);
pub(crate) const KERNELS: &[&KernelDef] = &[
    &UNARY.def,
    &BINARY.def,
    &GATED.def,
    &UNARY_GRAD.def,
    &GATE_ROWS.def,
    &FILL.def,
];

fn launch(n: usize) -> [u32; 3] {
    grid(n.div_ceil(WG))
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
    same_len("unary", x, y)?;
    let n = u32_of("unary", "elements", x.len())?;
    let p = EltParams::new(n, 1, alpha, beta);
    rec.dispatch(
        &UNARY,
        &[("WG", WG as f64), ("ACT", act.code() as f64)],
        &p,
        &[Arg::T(x), Arg::Unused, Arg::T(y)],
        launch(x.len()),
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
    let p = EltParams::new(
        u32_of("binary", "elements", a.len())?,
        bt.len() as u32,
        1.0,
        0.0,
    );
    let code = match op {
        BinaryOp::Add => 0.0,
        BinaryOp::Mul => 1.0,
    };
    rec.dispatch(
        &BINARY,
        &[("WG", WG as f64), ("OP", code)],
        &p,
        &[Arg::T(a), Arg::T(bt), Arg::T(y)],
        launch(a.len()),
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
    let p = EltParams::new(u32_of("gated", "elements", n)?, f as u32, 1.0, 0.0);
    rec.dispatch(
        &GATED,
        &[("WG", WG as f64), ("ACT", act.code() as f64)],
        &p,
        &[Arg::T(x), Arg::Unused, Arg::T(&y)],
        launch(n),
    )?;
    Ok(y)
}

/// The backward of `y = act(z)`: `dz = dy ⊙ act'(z)`.
pub fn activation_backward(
    rec: &mut Recorder,
    z: &Tensor,
    dy: &Tensor,
    act: Activation,
) -> Result<Tensor> {
    const OP: &str = "activation_backward";
    need_f32(OP, "z", z)?;
    need_f32(OP, "dy", dy)?;
    same_len(OP, z, dy)?;
    let dz = rec.context().empty(z.shape(), DType::F32)?;
    let p = EltParams::new(u32_of(OP, "elements", z.len())?, 1, 1.0, 0.0);
    rec.dispatch(
        &UNARY_GRAD,
        &[("WG", WG as f64), ("ACT", act.code() as f64)],
        &p,
        &[Arg::T(z), Arg::T(dy), Arg::T(&dz)],
        launch(z.len()),
    )?;
    Ok(dz)
}

/// `y[r, :] = x[r, :] ⊙ gate row (r / group)` over the rows of x (the backward of an adaLN-zero
/// gate through its output: `d(pre-gate) = dy ⊙ g`).
pub fn gate_rows(rec: &mut Recorder, x: &Tensor, gate: super::Gate<'_>) -> Result<Tensor> {
    const OP: &str = "gate_rows";
    need_f32(OP, "x", x)?;
    need_f32(OP, "gate", gate.tensor)?;
    let (rows, cols) = (x.rows(), x.cols());
    if gate.group == 0 || rows == 0 {
        return Err(shape_err(OP, "empty rows or a zero group"));
    }
    let last = gate.offset + (rows - 1) / gate.group * gate.row_stride + cols - 1;
    if last >= gate.tensor.len() {
        return Err(shape_err(
            OP,
            format!(
                "gate rows reach element {last} of {:?}",
                gate.tensor.shape()
            ),
        ));
    }
    let y = rec.context().empty(x.shape(), DType::F32)?;
    let p = EltParams {
        group: u32_of(OP, "group", gate.group)?,
        g_offset: u32_of(OP, "gate offset", gate.offset)?,
        g_rs: u32_of(OP, "gate row stride", gate.row_stride)?,
        ..EltParams::new(u32_of(OP, "elements", x.len())?, cols as u32, 1.0, 0.0)
    };
    rec.dispatch(
        &GATE_ROWS,
        &[("WG", WG as f64)],
        &p,
        &[Arg::T(x), Arg::T(gate.tensor), Arg::T(&y)],
        launch(x.len()),
    )?;
    Ok(y)
}

/// Sets every element of `y` to `value`.
pub fn fill(rec: &mut Recorder, y: &Tensor, value: f32) -> Result<()> {
    need_f32("fill", "y", y)?;
    let p = EltParams::new(u32_of("fill", "elements", y.len())?, 1, 1.0, value);
    rec.dispatch(
        &FILL,
        &[("WG", WG as f64)],
        &p,
        &[Arg::Unused, Arg::Unused, Arg::T(y)],
        launch(y.len()),
    )
}

/// CPU twins in f64.
pub mod cpu {
    use super::Activation;

    pub fn activate(x: f64, act: Activation) -> f64 {
        match act {
            Activation::Identity => x,
            Activation::Relu => x.max(0.0),
            Activation::Gelu => 0.5 * x * (1.0 + libm::erf(x / std::f64::consts::SQRT_2)),
            Activation::GeluTanh => {
                0.5 * x
                    * (1.0
                        + ((2.0 / std::f64::consts::PI).sqrt() * (x + 0.044715 * x * x * x)).tanh())
            }
            Activation::Silu => x / (1.0 + (-x).exp()),
        }
    }

    /// d act(x) / dx.
    pub fn activate_grad(x: f64, act: Activation) -> f64 {
        match act {
            Activation::Identity => 1.0,
            Activation::Relu => {
                if x > 0.0 {
                    1.0
                } else {
                    0.0
                }
            }
            Activation::Gelu => {
                let pdf = (-0.5 * x * x).exp() / (2.0 * std::f64::consts::PI).sqrt();
                0.5 * (1.0 + libm::erf(x / std::f64::consts::SQRT_2)) + x * pdf
            }
            Activation::GeluTanh => {
                let c = (2.0 / std::f64::consts::PI).sqrt();
                let th = (c * (x + 0.044715 * x * x * x)).tanh();
                0.5 * (1.0 + th) + 0.5 * x * (1.0 - th * th) * c * (1.0 + 3.0 * 0.044715 * x * x)
            }
            Activation::Silu => {
                let sg = 1.0 / (1.0 + (-x).exp());
                sg * (1.0 + x * (1.0 - sg))
            }
        }
    }

    /// Twin of `activation_backward`.
    pub fn activation_backward(z: &[f32], dy: &[f32], act: Activation) -> Vec<f32> {
        z.iter()
            .zip(dy)
            .map(|(&z, &g)| (g as f64 * activate_grad(z as f64, act)) as f32)
            .collect()
    }

    /// Twin of `gate_rows`: rows of `cols`, gate row `r / group` at `offset + g·row_stride`.
    pub fn gate_rows(
        x: &[f32],
        cols: usize,
        gate: &[f32],
        offset: usize,
        row_stride: usize,
        group: usize,
    ) -> Vec<f32> {
        x.iter()
            .enumerate()
            .map(|(i, &v)| {
                let (r, j) = (i / cols, i % cols);
                v * gate[offset + (r / group) * row_stride + j]
            })
            .collect()
    }

    pub fn unary(x: &[f32], act: Activation, alpha: f32, beta: f32) -> Vec<f32> {
        x.iter()
            .map(|&v| activate(alpha as f64 * v as f64 + beta as f64, act) as f32)
            .collect()
    }

    pub fn binary(a: &[f32], b: &[f32], mul: bool) -> Vec<f32> {
        a.iter()
            .enumerate()
            .map(|(i, &x)| {
                let y = b[i % b.len()];
                if mul {
                    x * y
                } else {
                    x + y
                }
            })
            .collect()
    }

    pub fn gated(x: &[f32], f: usize, act: Activation) -> Vec<f32> {
        x.chunks_exact(2 * f)
            .flat_map(|r| {
                (0..f).map(move |j| (activate(r[j] as f64, act) * r[f + j] as f64) as f32)
            })
            .collect()
    }
}
