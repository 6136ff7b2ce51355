//! CPU twins of the GPU ops, accumulating in f64; each lives beside its op in
//! `ops::<family>::cpu` and is collected here for tests. Weights are passed as the f32 values
//! the GPU decodes (f16/bf16 widened exactly). The noise kernel's twin is [`crate::rng`].

pub use crate::ops::attention::cpu::attention;
pub use crate::ops::elementwise::cpu::{activate, binary, gated, unary};
pub use crate::ops::embed::cpu::embedding;
pub use crate::ops::image::cpu::resample_normalize;
pub use crate::ops::layout::cpu::{concat, slice, transpose};
pub use crate::ops::matmul::cpu::{linear, matmul, Mat};
pub use crate::ops::norm::cpu::{modulated_layer_norm, norm};
pub use crate::ops::patch::cpu::im2col;
pub use crate::ops::softmax::cpu::softmax;
