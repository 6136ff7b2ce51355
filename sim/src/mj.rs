//! Thin helpers over MuJoCo's C structs (mujoco-rs `mujoco_c`): name lookups and array views.

use std::ffi::CString;

use mujoco_rs::mujoco_c::{mjData, mjModel, mj_name2id, mjtObj};

use crate::error::{Error, Result};

pub(crate) fn id(m: &mjModel, ty: mjtObj, name: &str) -> Result<usize> {
    let c = CString::new(name).map_err(|_| Error::MuJoCo(format!("bad name {name:?}")))?;
    // SAFETY: m is a valid model; c is NUL-terminated.
    let i = unsafe { mj_name2id(m, ty as i32, c.as_ptr()) };
    if i < 0 {
        return Err(Error::MuJoCo(format!(
            "{ty:?} `{name}` is not in the model"
        )));
    }
    Ok(i as usize)
}

/// `n` values starting at `p[offset]`.
///
/// SAFETY: callers pass model/data arrays with at least `offset + n` elements.
pub(crate) unsafe fn view<'a, T>(p: *const T, offset: usize, n: usize) -> &'a [T] {
    std::slice::from_raw_parts(p.add(offset), n)
}

pub(crate) fn vec3(p: *const f64, i: usize) -> [f64; 3] {
    // SAFETY: callers index arrays of 3-vectors within their element count.
    unsafe { [*p.add(3 * i), *p.add(3 * i + 1), *p.add(3 * i + 2)] }
}

pub(crate) fn mat3(p: *const f64, i: usize) -> [f64; 9] {
    let mut out = [0.0; 9];
    // SAFETY: as for vec3, arrays of row-major 3x3 matrices.
    unsafe { out.copy_from_slice(view(p, 9 * i, 9)) };
    out
}

pub(crate) fn qpos(m: &mjModel, d: &mjData) -> &'static [f64] {
    // SAFETY: d belongs to m; the slice is used before d changes.
    unsafe { view(d.qpos, 0, m.nq as usize) }
}
