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

pub fn u8s(st: &SafeTensors, name: &str) -> Vec<u8> {
    data(st, name, Dtype::U8).to_vec()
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

/// Values of one tensor to write.
pub enum Data {
    F32(Vec<f32>),
    U8(Vec<u8>),
    I64(Vec<i64>),
}

/// Writes `tensors` (name, shape, values) with optional string metadata.
pub fn write(
    path: &std::path::Path,
    tensors: Vec<(&str, Vec<usize>, Data)>,
    metadata: Option<std::collections::HashMap<String, String>>,
) {
    let bytes: Vec<(Dtype, Vec<u8>)> = tensors
        .iter()
        .map(|(_, _, d)| match d {
            Data::F32(v) => (Dtype::F32, v.iter().flat_map(|x| x.to_le_bytes()).collect()),
            Data::U8(v) => (Dtype::U8, v.clone()),
            Data::I64(v) => (Dtype::I64, v.iter().flat_map(|x| x.to_le_bytes()).collect()),
        })
        .collect();
    let views: Vec<(&str, safetensors::tensor::TensorView<'_>)> = tensors
        .iter()
        .zip(&bytes)
        .map(|((name, shape, _), (dt, b))| {
            (
                *name,
                safetensors::tensor::TensorView::new(*dt, shape.clone(), b).unwrap(),
            )
        })
        .collect();
    safetensors::serialize_to_file(views, metadata, path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
}
