//! CPU twins of the GPU ops, accumulating in f64; each lives beside its op in
//! `ops::<family>::cpu` and is collected here for tests. Weights are passed as the f32 values
//! the GPU decodes (f16/bf16 widened exactly). The noise kernel's twin is [`crate::rng`].

pub use crate::ops::attention::cpu::{
    attention, attention_backward, attention_backward_grouped, attention_grouped,
};
pub use crate::ops::elementwise::cpu::{
    activate, activate_grad, activation_backward, binary, gate_rows, gated, unary,
};
pub use crate::ops::embed::cpu::{embedding, embedding_backward};
pub use crate::ops::image::cpu::resample_normalize;
pub use crate::ops::layout::cpu::{concat, slice, transpose};
pub use crate::ops::loss::cpu::mse_weighted;
pub use crate::ops::matmul::cpu::{linear, matmul, Mat};
pub use crate::ops::norm::cpu::{
    modulated_layer_norm, modulated_layer_norm_backward, norm, norm_backward,
};
pub use crate::ops::optim::cpu::{adamw_step, clip_factor};
pub use crate::ops::patch::cpu::im2col;
pub use crate::ops::rope::cpu::rope;
pub use crate::ops::softmax::cpu::{softmax, softmax_backward};
pub use crate::ops::sublayer::cpu::{attention_sublayer, Norm as SublayerNorm};
