//! GPU ops, one module per kernel family, mirroring `shaders/<family>.wgsl`. Each module holds
//! the family's parameter structs, its kernel declarations (checked against the WGSL by
//! [`crate::kernels::check_kernel`]), the ops that validate shapes (naming the op and operand)
//! and record one dispatch (or a few) into a [`Recorder`], and the op's CPU twin in
//! `<family>::cpu` (f64 accumulation; collected in [`crate::reference`] for tests). `*_into`
//! variants write into a given tensor.

use crate::error::{shape_err, Result};
use crate::recorder::Arg;
use crate::tensor::{DType, Tensor};

pub mod attention;
pub mod elementwise;
pub mod embed;
pub mod image;
pub mod layout;
pub mod loss;
pub mod matmul;
pub mod norm;
pub mod optim;
pub mod patch;
pub mod rng;
pub mod rope;
pub mod softmax;
pub mod sublayer;

pub use attention::{
    attention, attention_backward, attention_into, attention_with_stats_into, Attention,
    AttentionGrads, MAX_HEAD_DIM, ROW_HEAD_DIM,
};
pub use elementwise::{
    activation, activation_backward, add, binary_into, fill, gate_rows, gated, mul, scale,
    unary_into, Activation, BinaryOp,
};
pub use embed::{embedding, embedding_backward};
pub use image::{pack_taps, resample_normalize, Taps};
pub use layout::{concat, copy_strided_into, slice, transpose, Strided};
pub use loss::mse_weighted;
pub use matmul::{
    bmm_nn, bmm_nt, linear, linear_backward, linear_into, linear_modulated_into, linear_prologue,
    matmul_into, matmul_modulated_into, prologue_fuses, row_group_sums_into, Epilogue, Gate,
    LinearGrads, Matmul, Prologue,
};
pub use norm::{
    gemma_rms_norm, layer_norm, modulated_layer_norm, modulated_layer_norm_backward, norm,
    norm_backward, norm_into, rms_norm, ModRows, NormGrads, NormKind,
};
pub use optim::{adamw_step, clip_factor, AdamW};
pub use patch::{im2col, patch_embed};
pub use rng::{normal, normal_into, randn};
pub use rope::{rope, rope_backward, rope_table};
pub use softmax::{softmax, softmax_backward, softmax_into};
pub use sublayer::{
    attention_sublayer, attention_sublayer_into, sublayer_fuses, AttentionSublayer, Queries,
    SUBLAYER_HEAD_DIM,
};

/// A boolean pipeline constant.
pub(crate) fn flag(v: bool) -> f64 {
    if v {
        1.0
    } else {
        0.0
    }
}

/// Workgroup grid for `n` workgroups laid out 2-D (kernels use `linear_workgroup`).
pub(crate) fn grid(n: usize) -> [u32; 3] {
    const MAX: usize = 65535;
    if n <= MAX {
        [n as u32, 1, 1]
    } else {
        [MAX as u32, n.div_ceil(MAX) as u32, 1]
    }
}

pub(crate) fn opt(t: Option<&Tensor>) -> Arg<'_> {
    t.map(Arg::T).unwrap_or(Arg::Unused)
}

pub(crate) fn need_f32(op: &'static str, name: &str, t: &Tensor) -> Result<()> {
    if t.dtype() != DType::F32 {
        return Err(shape_err(
            op,
            format!("{name} must be f32 (activations), got {:?}", t.dtype()),
        ));
    }
    Ok(())
}

pub(crate) fn need_float(op: &'static str, name: &str, t: &Tensor) -> Result<()> {
    if !t.dtype().is_float() {
        return Err(shape_err(
            op,
            format!("{name} must be f32, f16 or bf16, got {:?}", t.dtype()),
        ));
    }
    Ok(())
}

/// An output tensor of `x`'s length (the element-wise and row ops).
pub(crate) fn same_len(op: &'static str, x: &Tensor, y: &Tensor) -> Result<()> {
    if y.len() != x.len() {
        return Err(shape_err(
            op,
            format!("output {:?} vs input {:?}", y.shape(), x.shape()),
        ));
    }
    Ok(())
}

pub(crate) fn u32_of(op: &'static str, what: &str, v: usize) -> Result<u32> {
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

    /// `t` as one (rows, row_stride) matrix shared by every batch (batch stride 0).
    pub fn shared(t: &'a Tensor, row_stride: usize) -> Self {
        View {
            tensor: t,
            offset: 0,
            row_stride,
            batch_stride: 0,
        }
    }

    pub(crate) fn check(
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
