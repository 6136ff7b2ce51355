//! Embedding gather (shaders/embed.wgsl): rows of a (V, D) table by token id.

use bytemuck::{Pod, Zeroable};

use super::{grid, need_float};
use crate::error::{shape_err, Result};
use crate::kernels::{Family, Kernel, KernelDef, Slot::*};
use crate::recorder::{Arg, Recorder};
use crate::tensor::{DType, Tensor};

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct EmbedParams {
    rows: u32,
    d: u32,
    vocab: u32,
    _p0: u32,
}

/// Invocations per workgroup, one output element each (`override WG`).
const WG: usize = 256;
const EMBEDDING: Kernel<EmbedParams> = Kernel::new(
    Family::Embed,
    "embedding",
    &[Uniform, Read, Read, ReadWrite],
    &[],
    &["WG", "W_DTYPE"],
);
pub(crate) const KERNELS: &[&KernelDef] = &[&EMBEDDING.def];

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
        &EMBEDDING,
        &[("WG", WG as f64), ("W_DTYPE", table.dtype().code() as f64)],
        &p,
        &[Arg::T(&idt), Arg::T(table), Arg::T(&y)],
        grid((ids.len() * d).div_ceil(WG)),
    )?;
    Ok(y)
}

/// CPU twin.
pub mod cpu {
    pub fn embedding(ids: &[u32], table: &[f32], d: usize) -> Vec<f32> {
        ids.iter()
            .flat_map(|&id| {
                table[id as usize * d..(id as usize + 1) * d]
                    .iter()
                    .copied()
            })
            .collect()
    }
}
