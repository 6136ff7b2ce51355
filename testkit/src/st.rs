//! safetensors helpers: a file's tensors decoded to host vectors.

use safetensors::{Dtype, SafeTensors};

fn data<'a>(st: &'a SafeTensors, name: &str, dtype: Dtype) -> &'a [u8] {
    let t = st
        .tensor(name)
        .unwrap_or_else(|_| panic!("tensor `{name}` is missing"));
    assert_eq!(t.dtype(), dtype, "tensor `{name}`");
    t.data()
}

pub fn f32s(st: &SafeTensors, name: &str) -> Vec<f32> {
    bytemuck_free(data(st, name, Dtype::F32), f32::from_le_bytes)
}

pub fn f64s(st: &SafeTensors, name: &str) -> Vec<f64> {
    bytemuck_free(data(st, name, Dtype::F64), f64::from_le_bytes)
}

pub fn i64s(st: &SafeTensors, name: &str) -> Vec<i64> {
    bytemuck_free(data(st, name, Dtype::I64), i64::from_le_bytes)
}

/// A tensor's shape.
pub fn shape(st: &SafeTensors, name: &str) -> Vec<usize> {
    st.tensor(name)
        .unwrap_or_else(|_| panic!("tensor `{name}` is missing"))
        .shape()
        .to_vec()
}

fn bytemuck_free<const N: usize, T>(bytes: &[u8], f: fn([u8; N]) -> T) -> Vec<T> {
    bytes
        .chunks_exact(N)
        .map(|c| f(c.try_into().unwrap()))
        .collect()
}

/// A safetensors file read into memory (parse it with `SafeTensors::deserialize`).
pub fn read(path: &std::path::Path) -> Vec<u8> {
    std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}
