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
const EMBEDDING_BACKWARD: Kernel<EmbedParams> = Kernel::new(
    Family::Embed,
    "embedding_backward",
    &[Uniform, Read, Absent, Absent, Read, Read, Read, ReadWrite],
    &[],
    &["WG"],
);
pub(crate) const KERNELS: &[&KernelDef] = &[&EMBEDDING.def, &EMBEDDING_BACKWARD.def];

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

/// The backward of [`embedding`]: adds `dy`'s row r (dy (len(ids), D) f32) into row `ids[r]` of
/// `dtable` (V, D) f32. Rows are grouped by id on the host, so each table element is one
/// invocation's sum in row order (no float atomics; the same bits every run).
pub fn embedding_backward(
    rec: &mut Recorder,
    ids: &[u32],
    dy: &Tensor,
    dtable: &Tensor,
) -> Result<()> {
    const OP: &str = "embedding_backward";
    super::need_f32(OP, "dy", dy)?;
    super::need_f32(OP, "dtable", dtable)?;
    let (vocab, d) = match dtable.shape() {
        [v, d] => (*v, *d),
        s => return Err(shape_err(OP, format!("dtable must be (V, D), got {s:?}"))),
    };
    if dy.len() != ids.len() * d {
        return Err(shape_err(
            OP,
            format!(
                "dy has {} values for {} ids of width {d}",
                dy.len(),
                ids.len()
            ),
        ));
    }
    if let Some((pos, id)) = ids.iter().enumerate().find(|(_, &id)| id as usize >= vocab) {
        return Err(shape_err(
            OP,
            format!("token id {id} at position {pos} is out of range for a vocabulary of {vocab}"),
        ));
    }
    if ids.is_empty() {
        return Ok(());
    }
    // CSR of the rows by id, ids ascending, rows ascending within an id
    let mut order: Vec<u32> = (0..ids.len() as u32).collect();
    order.sort_by_key(|&r| (ids[r as usize], r));
    let (mut uniq, mut starts) = (Vec::new(), Vec::new());
    for (k, &r) in order.iter().enumerate() {
        let id = ids[r as usize];
        if uniq.last() != Some(&id) {
            uniq.push(id);
            starts.push(k as u32);
        }
    }
    starts.push(order.len() as u32);
    let ctx = rec.context().clone();
    let (ut, st, rt) = (
        ctx.upload_u32(&[uniq.len()], &uniq)?,
        ctx.upload_u32(&[starts.len()], &starts)?,
        ctx.upload_u32(&[order.len()], &order)?,
    );
    let p = EmbedParams {
        rows: uniq.len() as u32,
        d: d as u32,
        vocab: vocab as u32,
        _p0: 0,
    };
    rec.dispatch(
        &EMBEDDING_BACKWARD,
        &[("WG", WG as f64)],
        &p,
        &[
            Arg::T(&ut),
            Arg::Unused,
            Arg::Unused,
            Arg::T(&st),
            Arg::T(&rt),
            Arg::T(dy),
            Arg::T(dtable),
        ],
        grid((uniq.len() * d).div_ceil(WG)),
    )
}

/// CPU twin.
pub mod cpu {
    /// Twin of `embedding_backward` (f64 sums): the table gradient (V, D) of dy.
    pub fn embedding_backward(ids: &[u32], dy: &[f32], vocab: usize, d: usize) -> Vec<f64> {
        let mut g = vec![0f64; vocab * d];
        for (r, &id) in ids.iter().enumerate() {
            for c in 0..d {
                g[id as usize * d + c] += dy[r * d + c] as f64;
            }
        }
        g
    }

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
