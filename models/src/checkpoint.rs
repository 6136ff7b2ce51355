//! Hugging Face checkpoint folders: `config.json` plus `model.safetensors`, or shards listed in
//! `model.safetensors.index.json` (`weight_map`). Tensors keep their stored dtype.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use engine::{Context, DType, Tensor};
use safetensors::SafeTensors;

use crate::error::file_err as file_error;
pub use crate::error::{Error, Result};

fn file_err(path: &Path, m: impl std::fmt::Display) -> Error {
    file_error(path.display(), m)
}

/// The safetensors files of a folder, read into memory, with a name → file index.
pub struct Checkpoint {
    pub folder: PathBuf,
    files: Vec<(PathBuf, Vec<u8>)>,
    index: BTreeMap<String, usize>,
    /// 64-bit digest of every weight byte and name (identifies the checkpoint's contents).
    pub fingerprint: u64,
    /// Upload every tensor as f32 whatever its stored dtype (weights that train).
    pub upload_f32: bool,
}

/// A fast 64-bit digest over bytes (FNV-style mixing on 8-byte words, SplitMix64 finaliser).
pub fn digest(mut h: u64, bytes: &[u8]) -> u64 {
    let mut chunks = bytes.chunks_exact(8);
    for c in &mut chunks {
        h = (h ^ u64::from_le_bytes(c.try_into().unwrap()))
            .wrapping_mul(0x0000_0100_0000_01b3)
            .rotate_left(23);
    }
    for &b in chunks.remainder() {
        h = (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3);
    }
    h ^= bytes.len() as u64;
    h = (h ^ (h >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    h = (h ^ (h >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    h ^ (h >> 31)
}

impl Checkpoint {
    pub fn open(folder: &Path) -> Result<Checkpoint> {
        let single = folder.join("model.safetensors");
        let index_path = folder.join("model.safetensors.index.json");
        let names: Vec<PathBuf> = if single.is_file() {
            vec![single]
        } else if index_path.is_file() {
            let v: serde_json::Value = serde_json::from_str(
                &std::fs::read_to_string(&index_path).map_err(|e| file_err(&index_path, e))?,
            )
            .map_err(|e| file_err(&index_path, e))?;
            let map = v["weight_map"]
                .as_object()
                .ok_or_else(|| file_err(&index_path, "no weight_map"))?;
            let mut files: Vec<String> = map
                .values()
                .filter_map(|f| f.as_str().map(String::from))
                .collect();
            files.sort();
            files.dedup();
            files.into_iter().map(|f| folder.join(f)).collect()
        } else {
            return Err(file_err(
                folder,
                "no model.safetensors or model.safetensors.index.json",
            ));
        };
        let files = names
            .into_iter()
            .map(|p| {
                let bytes = std::fs::read(&p).map_err(|e| file_err(&p, e))?;
                Ok((p, bytes))
            })
            .collect::<Result<Vec<_>>>()?;
        Checkpoint::from_files(folder, files)
    }

    /// A checkpoint of safetensors files held in memory, indexed by tensor name, with the
    /// fingerprint of every (name, bytes) in name order per file.
    fn from_files(folder: &Path, files: Vec<(PathBuf, Vec<u8>)>) -> Result<Checkpoint> {
        let mut index = BTreeMap::new();
        let mut fingerprint = 0x6a09_e667_f3bc_c908u64;
        for (i, (p, bytes)) in files.iter().enumerate() {
            let st = SafeTensors::deserialize(bytes).map_err(|e| file_err(p, e))?;
            let mut tnames: Vec<String> = st.names().into_iter().map(String::from).collect();
            tnames.sort();
            for n in tnames {
                let t = st.tensor(&n).map_err(|e| file_err(p, e))?;
                if let Some(i) = first_non_finite(t.dtype(), t.data()) {
                    return Err(file_err(
                        p,
                        format!(
                            "tensor `{n}` holds a non-finite value (NaN or ±Inf) at flat index {i}"
                        ),
                    ));
                }
                fingerprint = digest(digest(fingerprint, n.as_bytes()), t.data());
                index.insert(n, i);
            }
        }
        Ok(Checkpoint {
            folder: folder.to_path_buf(),
            files,
            index,
            fingerprint,
            upload_f32: false,
        })
    }

    /// A checkpoint held in memory (random-initialised models, tests): `tensors` as f32.
    pub fn from_tensors(label: &str, tensors: &[NamedTensor]) -> Result<Checkpoint> {
        Checkpoint::from_tensors_as(label, tensors, DType::F32)
    }

    /// A checkpoint held in memory with `tensors` stored as `dtype` (f32, f16 or bf16).
    pub fn from_tensors_as(
        label: &str,
        tensors: &[NamedTensor],
        dtype: DType,
    ) -> Result<Checkpoint> {
        let bytes = serialize(tensors, dtype, label)?;
        let path = PathBuf::from(label);
        Checkpoint::from_files(&path, vec![(path.clone(), bytes)])
    }

    /// Stored shape of a tensor, if present.
    pub fn shape(&self, name: &str) -> Option<Vec<usize>> {
        self.view(name).ok().map(|(v, _)| v.shape().to_vec())
    }

    pub fn config(&self) -> Result<serde_json::Value> {
        let p = self.folder.join("config.json");
        serde_json::from_str(&std::fs::read_to_string(&p).map_err(|e| file_err(&p, e))?)
            .map_err(|e| file_err(&p, e))
    }

    /// The stored dtype of `name` (None: no such tensor, or a dtype this crate does not read).
    pub fn dtype_of(&self, name: &str) -> Option<DType> {
        let (v, _) = self.view(name).ok()?;
        to_dtype(name, v.dtype(), &self.folder).ok()
    }

    pub fn has(&self, name: &str) -> bool {
        self.index.contains_key(name)
    }

    pub fn names(&self) -> impl Iterator<Item = &String> {
        self.index.keys()
    }

    fn view(&self, name: &str) -> Result<(safetensors::tensor::TensorView<'_>, &Path)> {
        let i = *self.index.get(name).ok_or_else(|| Error::Missing {
            folder: self.folder.display().to_string(),
            name: name.into(),
        })?;
        let (p, bytes) = &self.files[i];
        let st = SafeTensors::deserialize(bytes).map_err(|e| file_err(p, e))?;
        let v = st.tensor(name).map_err(|e| file_err(p, e))?;
        Ok((v, p))
    }

    fn check_shape(&self, name: &str, got: &[usize], want: &[usize]) -> Result<()> {
        if got != want {
            return Err(Error::Shape {
                folder: self.folder.display().to_string(),
                name: name.into(),
                got: got.to_vec(),
                want: want.to_vec(),
            });
        }
        Ok(())
    }

    /// The same checkpoint with every tensor uploaded as f32 (an f32 master copy to train).
    pub fn as_f32(mut self) -> Checkpoint {
        self.upload_f32 = true;
        self
    }

    /// A tensor uploaded in its stored dtype (f32 with `upload_f32`), shape checked.
    pub fn tensor(&self, ctx: &Context, name: &str, shape: &[usize]) -> Result<Tensor> {
        let (v, _) = self.view(name)?;
        self.check_shape(name, v.shape(), shape)?;
        if self.upload_f32 {
            return Ok(ctx.upload_f32(shape, &self.f32s(name, shape)?)?);
        }
        Ok(ctx.upload_view(name, &v)?)
    }

    /// A weight matrix (the W of a GEMM), shape checked: a stored f32 matrix is uploaded as
    /// f16 where the context stores weights in half precision ([`Context::half_weights`]; not
    /// with `upload_f32`), else as [`Checkpoint::tensor`].
    pub fn matrix(&self, ctx: &Context, name: &str, shape: &[usize]) -> Result<Tensor> {
        let (v, _) = self.view(name)?;
        self.check_shape(name, v.shape(), shape)?;
        if self.halves(ctx, to_dtype(name, v.dtype(), &self.folder)?) {
            return upload_halves(ctx, shape, &self.f32s(name, shape)?);
        }
        self.tensor(ctx, name, shape)
    }

    /// The fingerprint of what a model loaded from here on `ctx` computes: the contents', or
    /// another where its f32 matrices are stored as f16 (caches of its outputs then differ).
    pub fn model_fingerprint(&self, ctx: &Context) -> u64 {
        if self.halves(ctx, DType::F32) {
            digest(self.fingerprint, b"f32 matrices stored as f16")
        } else {
            self.fingerprint
        }
    }

    /// Whether a tensor stored as `stored` is uploaded as f16 (a matrix, on a half-weight
    /// context, not an f32 master copy).
    fn halves(&self, ctx: &Context, stored: DType) -> bool {
        !self.upload_f32 && stored == DType::F32 && ctx.half_weights()
    }

    /// Several same-dtype tensors concatenated along dim 0 into one (e.g. fused Q/K/V); rows
    /// of a matrix (a non-empty `row_shape`) as [`Checkpoint::matrix`] stores them.
    pub fn concat_rows(
        &self,
        ctx: &Context,
        names: &[String],
        row_shape: &[usize],
    ) -> Result<Tensor> {
        let mut bytes = Vec::new();
        let mut rows = 0;
        let mut dtype = None;
        for n in names {
            let (v, _) = self.view(n)?;
            let d = to_dtype(n, v.dtype(), &self.folder)?;
            if dtype.is_some_and(|x| x != d) {
                return Err(file_err(
                    &self.folder,
                    format!("`{n}` has dtype {d:?}, unlike the tensors it is fused with"),
                ));
            }
            dtype = Some(d);
            if v.shape().len() != 1 + row_shape.len() || v.shape()[1..] != *row_shape {
                return Err(Error::Shape {
                    folder: self.folder.display().to_string(),
                    name: n.clone(),
                    got: v.shape().to_vec(),
                    want: [&[0usize][..], row_shape].concat(),
                });
            }
            rows += v.shape()[0];
            if self.upload_f32 {
                let n = v.shape().iter().product();
                let f = engine::tensor::decode_to_f32(d, v.data(), n);
                bytes.extend_from_slice(bytemuck::cast_slice(&f));
            } else {
                bytes.extend_from_slice(v.data());
            }
        }
        if self.upload_f32 {
            dtype = Some(DType::F32);
        }
        let shape: Vec<usize> = [&[rows][..], row_shape].concat();
        let dtype = dtype.unwrap_or(DType::F32);
        if !row_shape.is_empty() && self.halves(ctx, dtype) {
            return upload_halves(ctx, &shape, &bytemuck::pod_collect_to_vec(&bytes));
        }
        Ok(ctx.upload_bytes(&shape, dtype, &bytes)?)
    }

    /// A tensor decoded to f32 with its stored shape.
    pub fn f32s_shape(&self, name: &str) -> Result<(Vec<f32>, Vec<usize>)> {
        let (v, _) = self.view(name)?;
        let shape = v.shape().to_vec();
        Ok((self.f32s(name, &shape)?, shape))
    }

    /// A tensor decoded to f32 on the CPU (embedding tables gathered on the host).
    pub fn f32s(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>> {
        let (v, _) = self.view(name)?;
        self.check_shape(name, v.shape(), shape)?;
        let d = to_dtype(name, v.dtype(), &self.folder)?;
        let n: usize = shape.iter().product();
        Ok(engine::tensor::decode_to_f32(d, v.data(), n))
    }
}

/// The index of the first NaN or ±Inf of a float tensor's little-endian data (exponent bits
/// all set), None for finite data or non-float dtypes.
fn first_non_finite(d: safetensors::Dtype, data: &[u8]) -> Option<usize> {
    match d {
        safetensors::Dtype::F32 => data.chunks_exact(4).position(|c| {
            u32::from_le_bytes([c[0], c[1], c[2], c[3]]) & 0x7f80_0000 == 0x7f80_0000
        }),
        safetensors::Dtype::F16 => data
            .chunks_exact(2)
            .position(|c| u16::from_le_bytes([c[0], c[1]]) & 0x7c00 == 0x7c00),
        safetensors::Dtype::BF16 => data
            .chunks_exact(2)
            .position(|c| u16::from_le_bytes([c[0], c[1]]) & 0x7f80 == 0x7f80),
        _ => None,
    }
}

fn to_dtype(name: &str, d: safetensors::Dtype, folder: &Path) -> Result<DType> {
    match d {
        safetensors::Dtype::F32 => Ok(DType::F32),
        safetensors::Dtype::F16 => Ok(DType::F16),
        safetensors::Dtype::BF16 => Ok(DType::BF16),
        other => Err(file_err(
            folder,
            format!("tensor `{name}` has dtype {other:?} (F32, F16 or BF16 expected)"),
        )),
    }
}

/// A named f32 tensor to write or hold in memory.
#[derive(Clone, Debug)]
pub struct NamedTensor {
    pub name: String,
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// safetensors bytes of `tensors`, stored as `dtype` (f32, f16 or bf16, round to nearest even).
/// Writes `tensors` as one f32 safetensors file (beside, then renamed: never torn).
pub fn write_tensors(path: &Path, tensors: &[NamedTensor]) -> Result<()> {
    let bytes = serialize(tensors, DType::F32, &path.display().to_string())?;
    let tmp = path.with_extension("safetensors.partial");
    std::fs::write(&tmp, bytes).map_err(|e| file_err(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| file_err(path, e))
}

pub fn serialize(tensors: &[NamedTensor], dtype: DType, label: &str) -> Result<Vec<u8>> {
    serialize_with(tensors, |_| dtype, label)
}

/// [`serialize`] with each tensor's storage dtype chosen by its name.
pub fn serialize_with(
    tensors: &[NamedTensor],
    dtype_of: impl Fn(&str) -> DType,
    label: &str,
) -> Result<Vec<u8>> {
    let encoded: Vec<(String, Vec<usize>, Vec<u8>, DType)> = tensors
        .iter()
        .map(|t| {
            let dtype = dtype_of(&t.name);
            let bytes: Vec<u8> = match dtype {
                DType::F16 => t
                    .data
                    .iter()
                    .flat_map(|v| half::f16::from_f32(*v).to_le_bytes())
                    .collect(),
                DType::BF16 => t
                    .data
                    .iter()
                    .flat_map(|v| half::bf16::from_f32(*v).to_le_bytes())
                    .collect(),
                _ => bytemuck::cast_slice(&t.data).to_vec(),
            };
            (t.name.clone(), t.shape.clone(), bytes, dtype)
        })
        .collect();
    let st_dtype = |dtype: &DType| match dtype {
        DType::F16 => safetensors::Dtype::F16,
        DType::BF16 => safetensors::Dtype::BF16,
        _ => safetensors::Dtype::F32,
    };
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = encoded
        .iter()
        .map(|(n, s, b, d)| {
            safetensors::tensor::TensorView::new(st_dtype(d), s.clone(), b)
                .map(|v| (n.clone(), v))
                .map_err(|e| file_err(Path::new(label), format!("tensor `{n}`: {e}")))
        })
        .collect::<Result<_>>()?;
    safetensors::serialize(views, None).map_err(|e| file_err(Path::new(label), e))
}

/// Writes a Hugging Face style folder: `config.json` and `model.safetensors` (as `dtype`).
pub fn write_folder(
    dir: &Path,
    config: &serde_json::Value,
    tensors: &[NamedTensor],
    dtype: DType,
) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| file_err(dir, e))?;
    let cfg = dir.join("config.json");
    std::fs::write(
        &cfg,
        serde_json::to_string_pretty(config).expect("json") + "\n",
    )
    .map_err(|e| file_err(&cfg, e))?;
    let st = dir.join("model.safetensors");
    let bytes = serialize(tensors, dtype, &st.display().to_string())?;
    // written beside and renamed, so an interrupted init never leaves a torn checkpoint
    let tmp = dir.join("model.safetensors.partial");
    std::fs::write(&tmp, bytes).map_err(|e| file_err(&tmp, e))?;
    std::fs::rename(&tmp, &st).map_err(|e| file_err(&st, e))
}

/// `v` rounded to f16 (to nearest even) on the device.
fn upload_halves(ctx: &Context, shape: &[usize], v: &[f32]) -> Result<Tensor> {
    let h: Vec<half::f16> = v.iter().map(|&x| half::f16::from_f32(x)).collect();
    Ok(ctx.upload_f16(shape, &h)?)
}

/// Where layers read their weights: a checkpoint, and the device its tensors are uploaded to
/// (in their stored dtype).
#[derive(Clone, Copy)]
pub struct Weights<'a> {
    pub ck: &'a Checkpoint,
    pub ctx: &'a Context,
}

impl<'a> Weights<'a> {
    pub fn new(ctx: &'a Context, ck: &'a Checkpoint) -> Self {
        Weights { ck, ctx }
    }

    /// A tensor on the device, shape checked.
    pub fn tensor(&self, name: &str, shape: &[usize]) -> Result<Tensor> {
        self.ck.tensor(self.ctx, name, shape)
    }

    /// A GEMM's weight matrix on the device ([`Checkpoint::matrix`]: f16 on half-weight
    /// contexts).
    pub fn matrix(&self, name: &str, shape: &[usize]) -> Result<Tensor> {
        self.ck.matrix(self.ctx, name, shape)
    }

    /// Tensors stacked along dim 0 into one on the device (fused projections).
    pub fn fused(&self, names: &[String], row_shape: &[usize]) -> Result<Tensor> {
        self.ck.concat_rows(self.ctx, names, row_shape)
    }

    /// A tensor decoded to f32 on the host, shape checked (tables gathered on the host).
    pub fn host(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>> {
        self.ck.f32s(name, shape)
    }
}
