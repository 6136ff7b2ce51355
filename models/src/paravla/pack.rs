//! `paravla pack`: a ParaVLA checkpoint folder made self-contained for sharing or committing
//! (docs/paravla-checkpoint.md, "Packed folders"). A training run's folders name their encoders
//! by absolute paths (the folders they were initialised from); a packed folder holds them as
//! subfolders (`text_encoder/`, `vision_encoder/`), except encoders under a `--link` folder
//! (e.g. `third_party/`, which setup fills by sha256), which it names by a path relative to
//! itself. The weights are stored as the asked dtype; the normalisation statistics stay f32.

use std::path::{Component, Path, PathBuf};

use engine::DType;

use super::config::{EncoderSource, ParaVlaConfig};
use super::resolve;
use crate::checkpoint::{self, Checkpoint, NamedTensor};
use crate::error::{file_err, Result};

pub struct PackOptions {
    /// Storage dtype of the weights (the expert's and the copied encoders').
    pub dtype: DType,
    /// Folders whose encoders are referenced relative to the packed folder instead of copied.
    pub link: Vec<PathBuf>,
    /// Euler steps of the packed policy's sampling (None: the source's).
    pub flow_steps: Option<usize>,
    /// Temporal ensembling: whether the oldest prediction of a step weighs most (ACT's order)
    /// or the newest (None: the source's).
    pub oldest_first: Option<bool>,
}

/// `to` relative to the directory `from` (both absolute, canonical).
fn relative(from: &Path, to: &Path) -> PathBuf {
    let (f, t): (Vec<Component>, Vec<Component>) =
        (from.components().collect(), to.components().collect());
    let common = f.iter().zip(&t).take_while(|(a, b)| a == b).count();
    let mut out = PathBuf::new();
    for _ in common..f.len() {
        out.push("..");
    }
    for c in &t[common..] {
        out.push(c.as_os_str());
    }
    out
}

fn canonical(p: &Path) -> Result<PathBuf> {
    std::fs::canonicalize(p).map_err(|e| file_err(p.display(), e))
}

/// Every tensor of a checkpoint folder, decoded to f32, in name order.
fn all_tensors(folder: &Path) -> Result<Vec<NamedTensor>> {
    let ck = Checkpoint::open(folder)?;
    let mut names: Vec<String> = ck.names().cloned().collect();
    names.sort();
    names
        .into_iter()
        .map(|name| {
            let (data, shape) = ck.f32s_shape(&name)?;
            Ok(NamedTensor { name, shape, data })
        })
        .collect()
}

fn write_weights(
    file: &Path,
    tensors: &[NamedTensor],
    dtype_of: impl Fn(&str) -> DType,
) -> Result<()> {
    let bytes = checkpoint::serialize_with(tensors, dtype_of, &file.display().to_string())?;
    let tmp = file.with_extension("safetensors.partial");
    std::fs::write(&tmp, bytes).map_err(|e| file_err(tmp.display(), e))?;
    std::fs::rename(&tmp, file).map_err(|e| file_err(file.display(), e))
}

fn copy(src: &Path, dst: &Path) -> Result<()> {
    std::fs::copy(src, dst)
        .map(|_| ())
        .map_err(|e| file_err(src.display(), e))
}

/// Packs the checkpoint folder `src` into `dst` (created; refused when it holds a config.json).
pub fn pack(src: &Path, dst: &Path, o: &PackOptions) -> Result<ParaVlaConfig> {
    let cfg_path = src.join("config.json");
    let text = std::fs::read_to_string(&cfg_path).map_err(|e| file_err(cfg_path.display(), e))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| file_err(cfg_path.display(), e))?;
    let mut config = ParaVlaConfig::from_json(&v, &cfg_path)?;
    if let Some(n) = o.flow_steps {
        if n == 0 {
            return Err(file_err(cfg_path.display(), "flow steps must be ≥ 1"));
        }
        config.flow_steps = n;
    }
    if let Some(o) = o.oldest_first {
        config.ensembling.oldest_first = o;
    }
    let out_cfg = dst.join("config.json");
    if out_cfg.exists() {
        return Err(file_err(
            out_cfg.display(),
            "exists; refusing to overwrite a checkpoint",
        ));
    }
    std::fs::create_dir_all(dst).map_err(|e| file_err(dst.display(), e))?;
    let dst_abs = canonical(dst)?;
    let links = o
        .link
        .iter()
        .map(|l| canonical(l))
        .collect::<Result<Vec<_>>>()?;
    let place = |source: &EncoderSource, name: &str| -> Result<EncoderSource> {
        let EncoderSource::Folder { path } = source else {
            return Ok(source.clone());
        };
        let folder = canonical(&resolve(src, path))?;
        if links.iter().any(|l| folder.starts_with(l)) {
            return Ok(EncoderSource::Folder {
                path: relative(&dst_abs, &folder),
            });
        }
        let out = dst.join(name);
        std::fs::create_dir_all(&out).map_err(|e| file_err(out.display(), e))?;
        copy(&folder.join("config.json"), &out.join("config.json"))?;
        for extra in ["tokenizer.json", "tokenizer_config.json", "vocab.txt"] {
            if folder.join(extra).is_file() {
                copy(&folder.join(extra), &out.join(extra))?;
            }
        }
        let tensors = all_tensors(&folder)?;
        write_weights(&out.join("model.safetensors"), &tensors, |_| o.dtype)?;
        Ok(EncoderSource::Folder { path: name.into() })
    };
    config.text_encoder = place(&config.text_encoder, "text_encoder")?;
    config.vision_encoder = place(&config.vision_encoder, "vision_encoder")?;
    if let Some(t) = &config.tokenizer {
        copy(&resolve(src, t), &dst.join("tokenizer.json"))?;
        config.tokenizer = Some(PathBuf::from("tokenizer.json"));
    }
    let tensors = all_tensors(src)?;
    write_weights(&dst.join("model.safetensors"), &tensors, |name| {
        if name.starts_with("normalization.") {
            DType::F32
        } else {
            o.dtype
        }
    })?;
    // config.json last: it marks a complete checkpoint
    std::fs::write(
        &out_cfg,
        serde_json::to_string_pretty(&config.to_json()).expect("json") + "\n",
    )
    .map_err(|e| file_err(out_cfg.display(), e))?;
    Ok(config)
}

#[cfg(test)]
mod tests {
    use super::relative;
    use std::path::Path;

    #[test]
    fn relative_paths() {
        let r = |a: &str, b: &str| relative(Path::new(a), Path::new(b)).display().to_string();
        assert_eq!(
            r("/r/checkpoints/m", "/r/third_party/enc"),
            "../../third_party/enc"
        );
        assert_eq!(r("/r/a", "/r/a/b"), "b");
        assert_eq!(r("/x/y", "/z"), "../../z");
    }
}
