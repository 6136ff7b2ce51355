#![allow(dead_code)]
//! Helpers shared by the model tests.

use std::path::PathBuf;

use safetensors::SafeTensors;

/// ../shared/fixtures/models (or under `PARAVLA_SHARED`).
pub fn fixtures() -> PathBuf {
    std::env::var_os("PARAVLA_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared"))
        .join("fixtures/models")
}

pub fn f32s(st: &SafeTensors, n: &str) -> Vec<f32> {
    st.tensor(n)
        .unwrap()
        .data()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

pub fn i64s(st: &SafeTensors, n: &str) -> Vec<i64> {
    st.tensor(n)
        .unwrap()
        .data()
        .chunks_exact(8)
        .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
        .collect()
}
