//! Tensors: a shape, a storage dtype and a pooled GPU buffer.
//!
//! Activations are f32. Weights may stay in their checkpoint dtype: f16 and bf16 are stored two
//! per u32 word, element 2i in the low half, which is exactly the little-endian byte layout of a
//! safetensors array, so checkpoint bytes are uploaded unchanged. Index tensors are u32.

use std::sync::Arc;

use crate::context::Context;
use crate::error::{Error, Result};
use crate::pool::PooledBuffer;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DType {
    F32,
    F16,
    BF16,
    U32,
}

impl DType {
    /// The code the kernels' `decode` takes (shaders/common.wgsl).
    pub fn code(self) -> u32 {
        match self {
            DType::F32 | DType::U32 => 0,
            DType::F16 => 1,
            DType::BF16 => 2,
        }
    }
    pub fn size(self) -> usize {
        match self {
            DType::F16 | DType::BF16 => 2,
            _ => 4,
        }
    }
    pub fn is_float(self) -> bool {
        !matches!(self, DType::U32)
    }
    /// Elements in one vec4<u32> word as the vec4 kernels read weights: 4 of 4 bytes, 8 halves.
    pub fn per_vec4_word(self) -> usize {
        16 / self.size()
    }
}

pub(crate) const STORAGE_USAGE: wgpu::BufferUsages = wgpu::BufferUsages::STORAGE
    .union(wgpu::BufferUsages::COPY_SRC)
    .union(wgpu::BufferUsages::COPY_DST);

#[derive(Clone)]
pub struct Tensor {
    pub(crate) buf: Arc<PooledBuffer>,
    shape: Vec<usize>,
    dtype: DType,
}

impl std::fmt::Debug for Tensor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Tensor({:?}, {:?})", self.shape, self.dtype)
    }
}

pub fn numel(shape: &[usize]) -> usize {
    shape.iter().product()
}

impl Tensor {
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }
    pub fn dtype(&self) -> DType {
        self.dtype
    }
    pub fn len(&self) -> usize {
        numel(&self.shape)
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Storage bytes (a multiple of 4).
    pub fn bytes(&self) -> u64 {
        ((self.len() * self.dtype.size()) as u64).div_ceil(4) * 4
    }
    pub fn buffer(&self) -> &wgpu::Buffer {
        self.buf.buffer()
    }
    /// Size of the last dimension (1 for a scalar).
    pub fn cols(&self) -> usize {
        *self.shape.last().unwrap_or(&1)
    }
    /// Product of all dimensions but the last.
    pub fn rows(&self) -> usize {
        numel(&self.shape[..self.shape.len().saturating_sub(1)])
    }
    /// The same storage under another shape with as many elements.
    pub fn reshape(&self, shape: &[usize]) -> Result<Tensor> {
        if numel(shape) != self.len() {
            return Err(Error::Tensor {
                name: format!("{:?}", self.shape),
                message: format!("cannot reshape {} elements to {:?}", self.len(), shape),
            });
        }
        Ok(Tensor {
            buf: self.buf.clone(),
            shape: shape.to_vec(),
            dtype: self.dtype,
        })
    }
    pub(crate) fn same_buffer(&self, other: &Tensor) -> bool {
        Arc::ptr_eq(&self.buf, &other.buf)
    }
}

impl Context {
    /// A tensor with unspecified contents (a pooled buffer may hold old data).
    pub fn empty(&self, shape: &[usize], dtype: DType) -> Result<Tensor> {
        let bytes = (((numel(shape) * dtype.size()) as u64).div_ceil(4) * 4).max(4);
        let limit = self.limits().max_buffer_size;
        if bytes > limit {
            return Err(Error::Limit(format!("a {shape:?} {dtype:?} tensor needs {bytes} B, the device's max_buffer_size is {limit} B")));
        }
        let buf = self.inner.pool.get(bytes, STORAGE_USAGE, "paravla tensor");
        Ok(Tensor {
            buf,
            shape: shape.to_vec(),
            dtype,
        })
    }

    /// Uploads raw storage bytes (`dtype`'s little-endian element layout).
    pub fn upload_bytes(&self, shape: &[usize], dtype: DType, bytes: &[u8]) -> Result<Tensor> {
        let want = numel(shape) * dtype.size();
        if bytes.len() != want {
            return Err(Error::Tensor {
                name: format!("{shape:?}"),
                message: format!(
                    "{} bytes given, {dtype:?} {shape:?} needs {want}",
                    bytes.len()
                ),
            });
        }
        let t = self.empty(shape, dtype)?;
        self.write_bytes(&t, bytes);
        Ok(t)
    }

    fn write_bytes(&self, t: &Tensor, bytes: &[u8]) {
        if bytes.is_empty() {
            return;
        }
        if bytes.len() % 4 == 0 {
            self.queue().write_buffer(t.buffer(), 0, bytes);
        } else {
            let mut padded = bytes.to_vec();
            padded.resize(bytes.len().div_ceil(4) * 4, 0);
            self.queue().write_buffer(t.buffer(), 0, &padded);
        }
    }

    pub fn upload_f32(&self, shape: &[usize], data: &[f32]) -> Result<Tensor> {
        self.upload_bytes(shape, DType::F32, bytemuck::cast_slice(data))
    }

    pub fn upload_u32(&self, shape: &[usize], data: &[u32]) -> Result<Tensor> {
        self.upload_bytes(shape, DType::U32, bytemuck::cast_slice(data))
    }

    pub fn upload_f16(&self, shape: &[usize], data: &[half::f16]) -> Result<Tensor> {
        self.upload_bytes(shape, DType::F16, bytemuck::cast_slice(data))
    }

    pub fn upload_bf16(&self, shape: &[usize], data: &[half::bf16]) -> Result<Tensor> {
        self.upload_bytes(shape, DType::BF16, bytemuck::cast_slice(data))
    }

    /// Overwrites an f32 tensor's contents (ordered before the next submit).
    pub fn write_f32(&self, t: &Tensor, data: &[f32]) -> Result<()> {
        if t.dtype() != DType::F32 || data.len() != t.len() {
            return Err(Error::Tensor {
                name: format!("{:?}", t.shape()),
                message: format!(
                    "write of {} f32 into a {:?} {:?} tensor",
                    data.len(),
                    t.dtype(),
                    t.shape()
                ),
            });
        }
        self.write_bytes(t, bytemuck::cast_slice(data));
        Ok(())
    }

    /// Uploads a safetensors view in its own dtype (F32, F16 or BF16); `name` is used in errors.
    pub fn upload_view(
        &self,
        name: &str,
        view: &safetensors::tensor::TensorView<'_>,
    ) -> Result<Tensor> {
        let dtype = match view.dtype() {
            safetensors::Dtype::F32 => DType::F32,
            safetensors::Dtype::F16 => DType::F16,
            safetensors::Dtype::BF16 => DType::BF16,
            other => {
                return Err(Error::Tensor {
                    name: name.to_string(),
                    message: format!("dtype {other:?} is not supported (F32, F16 or BF16)"),
                })
            }
        };
        let limit = self.limits().max_storage_buffer_binding_size;
        let bytes = view.data().len() as u64;
        if bytes > limit {
            return Err(Error::Tensor {
                name: name.to_string(),
                message: format!("{bytes} B exceed the device's {limit} B storage binding; gather it on the CPU or split it"),
            });
        }
        self.upload_bytes(view.shape(), dtype, view.data())
            .map_err(|e| match e {
                Error::Tensor { message, .. } => Error::Tensor {
                    name: name.to_string(),
                    message,
                },
                other => other,
            })
    }
}

/// Decodes storage bytes of `dtype` to f32 (u32 tensors convert their values).
pub fn decode_to_f32(dtype: DType, bytes: &[u8], len: usize) -> Vec<f32> {
    match dtype {
        DType::F32 => bytemuck::cast_slice::<u8, f32>(&bytes[..len * 4]).to_vec(),
        DType::U32 => bytemuck::cast_slice::<u8, u32>(&bytes[..len * 4])
            .iter()
            .map(|&v| v as f32)
            .collect(),
        DType::F16 => bytes[..len * 2]
            .chunks_exact(2)
            .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect(),
        DType::BF16 => bytes[..len * 2]
            .chunks_exact(2)
            .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect(),
    }
}
