//! paravla's compute engine on wgpu: a device context (own or host-provided), tensors with f32
//! activations and f32/f16/bf16 weights, a buffer pool, a pipeline cache, a recorder that puts a
//! whole forward into one command encoder, readback, GPU ops with CPU reference twins, and
//! counter-based noise identical on CPU and GPU.
//!
//! ```no_run
//! use engine::{ops, Context, ContextOptions};
//! let ctx = Context::new(&ContextOptions::default())?;
//! let x = ctx.upload_f32(&[2, 3], &[1., 2., 3., 4., 5., 6.])?;
//! let w = ctx.upload_f32(&[4, 3], &[0.5; 12])?;
//! let mut rec = ctx.recorder("example");
//! let y = ops::linear(&mut rec, &x, &w, None, ops::Epilogue::act(ops::Activation::Relu))?;
//! let out = rec.read(&y);
//! rec.submit();
//! let values = out.wait()?; // (2, 4)
//! # Ok::<(), engine::Error>(())
//! ```

pub mod context;
pub mod error;
pub mod kernels;
pub mod ops;
pub mod pool;
pub mod recorder;
pub mod reference;
pub mod rng;
pub mod tensor;

pub use context::{list_adapters, BackendChoice, Context, ContextOptions};
pub use error::{Error, Result};
pub use kernels::{check_kernel, validate_all_shaders, Family};
pub use recorder::{Profile, Readback, Recorder, Submitted, PROFILE_QUERIES};
pub use tensor::{DType, Tensor};
pub mod bench;
