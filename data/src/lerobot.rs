//! LeRobot datasets in the v2.x layout (docs/training.md, "LeRobot datasets"), as
//! `physical-intelligence/libero` stores them:
//!
//! ```text
//! ROOT/meta/info.json        codebase_version v2.*, fps, chunks_size, data_path, features
//! ROOT/meta/tasks.jsonl      {"task_index": i, "task": "..."}
//! ROOT/meta/episodes.jsonl   {"episode_index": e, "tasks": [...], "length": T}
//! ROOT/data/chunk-000/episode_000000.parquet
//!     image, wrist_image     struct<bytes: binary, path: string>, PNG, H × W × 3
//!     state                  list<float32> (8)
//!     actions                list<float32> (7)
//!     timestamp, frame_index, episode_index, index, task_index
//! ```
//! Column names are read from `features` (the libero names above, or lerobot's canonical
//! `observation.images.image`, `observation.images.wrist_image`, `observation.state`,
//! `action`). The images of lerobot's LIBERO datasets are already in the policy's orientation
//! (rotated 180° from the raw render, as openpi and lerobot feed them) and 256² (resized by the
//! policy's preprocessing); the PNG bytes are decoded here.

use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};

use arrow_array::cast::AsArray;
use arrow_array::{
    Array, ArrayRef, BinaryArray, Float32Array, Float64Array, Int64Array, LargeBinaryArray,
    StructArray,
};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ProjectionMask;

use crate::demos::{DemoFrames, ACTION_DIM, STATE_DIM};
use crate::{file_err, Result};

/// One episode as `meta/episodes.jsonl` lists it.
#[derive(Clone, Debug)]
pub struct LeRobotEpisode {
    pub index: usize,
    pub length: usize,
}

/// Which columns hold what.
#[derive(Clone, Debug, PartialEq)]
pub struct Columns {
    pub agentview: String,
    pub wrist: String,
    pub state: String,
    pub action: String,
}

pub struct LeRobotDataset {
    pub root: PathBuf,
    pub version: String,
    pub fps: f64,
    pub columns: Columns,
    pub episodes: Vec<LeRobotEpisode>,
    tasks: HashMap<i64, String>,
    chunks_size: usize,
    data_path: String,
}

/// One episode's steps: its instruction, per step the state and action, and both cameras.
pub struct LeRobotSteps {
    pub instruction: String,
    pub state: Vec<[f32; STATE_DIM]>,
    pub action: Vec<[f64; ACTION_DIM]>,
}

fn read_json(path: &Path) -> Result<serde_json::Value> {
    let text = std::fs::read_to_string(path).map_err(|e| file_err(path.display(), e))?;
    serde_json::from_str(&text).map_err(|e| file_err(path.display(), e))
}

fn read_jsonl(path: &Path) -> Result<Vec<(String, serde_json::Value)>> {
    let text = std::fs::read_to_string(path).map_err(|e| file_err(path.display(), e))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            let at = format!("{}:{}", path.display(), i + 1);
            let v = serde_json::from_str(l).map_err(|e| file_err(&at, e))?;
            Ok((at, v))
        })
        .collect()
}

/// `{name}` or `{name:0Nd}` of a Python format template, for the integer fields given.
pub fn format_template(
    template: &str,
    fields: &[(&str, usize)],
) -> std::result::Result<String, String> {
    let mut out = String::new();
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let close = rest[open..]
            .find('}')
            .ok_or_else(|| format!("unclosed brace in {template:?}"))?
            + open;
        let spec = &rest[open + 1..close];
        let (name, fmt) = spec.split_once(':').unwrap_or((spec, ""));
        let v = fields
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, v)| *v)
            .ok_or_else(|| format!("unknown field `{name}` in {template:?}"))?;
        let width: usize = if fmt.is_empty() {
            0
        } else {
            fmt.strip_prefix('0')
                .and_then(|f| f.strip_suffix('d'))
                .and_then(|w| w.parse().ok())
                .ok_or_else(|| format!("format `{fmt}` of `{name}` is not 0Nd"))?
        };
        out.push_str(&format!("{v:0width$}"));
        rest = &rest[close + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

fn pick(
    features: &serde_json::Value,
    candidates: &[&str],
    info: &Path,
    what: &str,
) -> Result<String> {
    candidates
        .iter()
        .find(|c| features.get(**c).is_some())
        .map(|c| c.to_string())
        .ok_or_else(|| {
            file_err(
                info.display(),
                format!("no {what} feature (looked for {})", candidates.join(", ")),
            )
        })
}

impl LeRobotDataset {
    pub fn open(root: &Path) -> Result<LeRobotDataset> {
        let info_path = root.join("meta/info.json");
        let info = read_json(&info_path)?;
        let field = |k: &str| -> Result<&serde_json::Value> {
            info.get(k)
                .ok_or_else(|| file_err(info_path.display(), format!("field `{k}` is missing")))
        };
        let version = field("codebase_version")?
            .as_str()
            .unwrap_or("")
            .to_string();
        if !version.starts_with("v2.") {
            return Err(file_err(
                info_path.display(),
                format!(
                    "codebase_version {version:?}: the v2.x layout (parquet per episode) is read"
                ),
            ));
        }
        let features = field("features")?;
        let columns = Columns {
            agentview: pick(
                features,
                &[
                    "image",
                    "observation.images.image",
                    "observation.images.agentview",
                ],
                &info_path,
                "agentview image",
            )?,
            wrist: pick(
                features,
                &[
                    "wrist_image",
                    "observation.images.wrist_image",
                    "observation.images.wrist",
                ],
                &info_path,
                "wrist image",
            )?,
            state: pick(
                features,
                &["state", "observation.state"],
                &info_path,
                "state",
            )?,
            action: pick(features, &["actions", "action"], &info_path, "action")?,
        };
        for (col, dim) in [(&columns.state, STATE_DIM), (&columns.action, ACTION_DIM)] {
            let shape = features[col.as_str()]["shape"]
                .as_array()
                .map(|s| s.iter().filter_map(|v| v.as_u64()).collect::<Vec<_>>());
            if shape.as_deref() != Some(&[dim as u64][..]) {
                return Err(file_err(
                    info_path.display(),
                    format!("feature `{col}` has shape {shape:?}; LIBERO policies use [{dim}]"),
                ));
            }
        }
        let mut tasks = HashMap::new();
        for (at, v) in read_jsonl(&root.join("meta/tasks.jsonl"))? {
            let (Some(i), Some(t)) = (v["task_index"].as_i64(), v["task"].as_str()) else {
                return Err(file_err(
                    &at,
                    "expected {\"task_index\": int, \"task\": str}",
                ));
            };
            tasks.insert(i, t.to_string());
        }
        let mut episodes = Vec::new();
        for (at, v) in read_jsonl(&root.join("meta/episodes.jsonl"))? {
            let (Some(i), Some(n)) = (v["episode_index"].as_u64(), v["length"].as_u64()) else {
                return Err(file_err(
                    &at,
                    "expected {\"episode_index\": int, \"length\": int}",
                ));
            };
            episodes.push(LeRobotEpisode {
                index: i as usize,
                length: n as usize,
            });
        }
        episodes.sort_by_key(|e| e.index);
        Ok(LeRobotDataset {
            root: root.to_path_buf(),
            fps: field("fps")?.as_f64().unwrap_or(0.0),
            chunks_size: field("chunks_size")?.as_u64().unwrap_or(1000).max(1) as usize,
            data_path: field("data_path")?.as_str().unwrap_or("").to_string(),
            version,
            columns,
            episodes,
            tasks,
        })
    }

    /// The parquet file of episode `index`.
    pub fn episode_file(&self, index: usize) -> Result<PathBuf> {
        let rel = format_template(
            &self.data_path,
            &[
                ("episode_chunk", index / self.chunks_size),
                ("episode_index", index),
            ],
        )
        .map_err(|e| {
            file_err(
                self.root.join("meta/info.json").display(),
                format!("data_path: {e}"),
            )
        })?;
        Ok(self.root.join(rel))
    }

    fn read_columns(&self, index: usize, names: &[&str]) -> Result<(PathBuf, Vec<ArrayRef>)> {
        let path = self.episode_file(index)?;
        let f = File::open(&path).map_err(|e| file_err(path.display(), e))?;
        let b =
            ParquetRecordBatchReaderBuilder::try_new(f).map_err(|e| file_err(path.display(), e))?;
        let schema = b.parquet_schema();
        let roots: Vec<usize> = names
            .iter()
            .map(|n| {
                b.schema()
                    .index_of(n)
                    .map_err(|_| file_err(path.display(), format!("column `{n}` is missing")))
            })
            .collect::<Result<_>>()?;
        let mask = ProjectionMask::roots(schema, roots.clone());
        let reader = b
            .with_projection(mask)
            .build()
            .map_err(|e| file_err(path.display(), e))?;
        let mut parts: Vec<Vec<ArrayRef>> = vec![vec![]; names.len()];
        for batch in reader {
            let batch = batch.map_err(|e| file_err(path.display(), e))?;
            for (k, n) in names.iter().enumerate() {
                let col = batch
                    .column_by_name(n)
                    .ok_or_else(|| file_err(path.display(), format!("column `{n}` is missing")))?;
                parts[k].push(col.clone());
            }
        }
        let cols = parts
            .into_iter()
            .map(|p| {
                let refs: Vec<&dyn Array> = p.iter().map(|a| a.as_ref()).collect();
                arrow_select::concat::concat(&refs).map_err(|e| file_err(path.display(), e))
            })
            .collect::<Result<_>>()?;
        Ok((path, cols))
    }

    /// Episode `index`'s instruction, states and actions (images left undecoded).
    pub fn steps(&self, index: usize) -> Result<LeRobotSteps> {
        let c = &self.columns;
        let (path, cols) =
            self.read_columns(index, &[&c.state, &c.action, "task_index", "frame_index"])?;
        let name = path.display().to_string();
        let state = rows::<STATE_DIM>(&name, &c.state, &cols[0])?;
        let action: Vec<[f64; ACTION_DIM]> = rows::<ACTION_DIM>(&name, &c.action, &cols[1])?
            .into_iter()
            .map(|r| r.map(|v| v as f64))
            .collect();
        let task = ints(&name, "task_index", &cols[2])?;
        let frame = ints(&name, "frame_index", &cols[3])?;
        if let Some((i, f)) = frame.iter().enumerate().find(|(i, f)| **f != *i as i64) {
            return Err(file_err(
                &name,
                format!("row {i} has frame_index {f}; rows must be the episode's frames in order"),
            ));
        }
        let t0 = *task.first().ok_or_else(|| file_err(&name, "no rows"))?;
        if task.iter().any(|t| *t != t0) {
            return Err(file_err(
                &name,
                "the episode changes task_index; one instruction per episode is read",
            ));
        }
        let instruction = self.tasks.get(&t0).cloned().ok_or_else(|| {
            file_err(&name, format!("task_index {t0} is not in meta/tasks.jsonl"))
        })?;
        Ok(LeRobotSteps {
            instruction,
            state: state.into_iter().map(|r| r.map(|v| v as f32)).collect(),
            action,
        })
    }

    /// Episode `index`'s frames, decoded (both cameras, RGB, the stored size).
    pub fn frames(&self, index: usize) -> Result<DemoFrames> {
        let c = &self.columns;
        let (path, cols) = self.read_columns(index, &[&c.agentview, &c.wrist])?;
        let name = path.display().to_string();
        let (sa, agentview) = images(&name, &c.agentview, &cols[0])?;
        let (sw, wrist) = images(&name, &c.wrist, &cols[1])?;
        if sa != sw {
            return Err(file_err(
                &name,
                format!("`{}` is {sa}² but `{}` is {sw}²", c.agentview, c.wrist),
            ));
        }
        Ok(DemoFrames {
            size: sa,
            agentview,
            wrist,
        })
    }
}

/// A list<float> column as fixed rows of N.
fn rows<const N: usize>(file: &str, name: &str, col: &ArrayRef) -> Result<Vec<[f64; N]>> {
    let values: ArrayRef = if let Some(l) = col.as_list_opt::<i32>() {
        if (0..l.len()).any(|i| l.value_length(i) as usize != N) {
            return Err(file_err(
                file,
                format!("column `{name}` has rows that are not {N} long"),
            ));
        }
        l.values().clone()
    } else if let Some(l) = col.as_fixed_size_list_opt() {
        if l.value_length() as usize != N {
            return Err(file_err(
                file,
                format!("column `{name}` has rows of {}, not {N}", l.value_length()),
            ));
        }
        l.values().clone()
    } else {
        return Err(file_err(
            file,
            format!(
                "column `{name}` is {:?}, not a list of floats",
                col.data_type()
            ),
        ));
    };
    let flat: Vec<f64> = if let Some(v) = values.as_any().downcast_ref::<Float32Array>() {
        v.values().iter().map(|x| *x as f64).collect()
    } else if let Some(v) = values.as_any().downcast_ref::<Float64Array>() {
        v.values().to_vec()
    } else {
        return Err(file_err(
            file,
            format!("column `{name}` holds {:?}, not floats", values.data_type()),
        ));
    };
    Ok(flat
        .chunks_exact(N)
        .map(|c| c.try_into().unwrap())
        .collect())
}

fn ints(file: &str, name: &str, col: &ArrayRef) -> Result<Vec<i64>> {
    col.as_any()
        .downcast_ref::<Int64Array>()
        .map(|a| a.values().to_vec())
        .ok_or_else(|| {
            file_err(
                file,
                format!("column `{name}` is {:?}, not int64", col.data_type()),
            )
        })
}

/// An image column (struct<bytes, path> of PNG) decoded to RGB8 frames: (size, pixels).
fn images(file: &str, name: &str, col: &ArrayRef) -> Result<(usize, Vec<u8>)> {
    let s = col.as_any().downcast_ref::<StructArray>().ok_or_else(|| {
        file_err(
            file,
            format!(
                "column `{name}` is {:?}, not an image struct",
                col.data_type()
            ),
        )
    })?;
    let bytes = s
        .column_by_name("bytes")
        .ok_or_else(|| file_err(file, format!("column `{name}` has no `bytes` field")))?;
    let get = |i: usize| -> Option<&[u8]> {
        if let Some(b) = bytes.as_any().downcast_ref::<BinaryArray>() {
            Some(b.value(i))
        } else {
            bytes
                .as_any()
                .downcast_ref::<LargeBinaryArray>()
                .map(|b| b.value(i))
        }
    };
    let mut out = Vec::new();
    let mut size = None;
    for i in 0..s.len() {
        let png_bytes =
            get(i).ok_or_else(|| file_err(file, format!("`{name}.bytes` is not binary")))?;
        let at = || format!("{file}: `{name}` row {i}");
        let mut dec = png::Decoder::new(std::io::Cursor::new(png_bytes));
        dec.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
        let mut reader = dec.read_info().map_err(|e| file_err(at(), e))?;
        let mut buf = vec![0; reader.output_buffer_size().unwrap_or(0)];
        let frame = reader.next_frame(&mut buf).map_err(|e| file_err(at(), e))?;
        let (w, h) = (frame.width as usize, frame.height as usize);
        if w != h || size.is_some_and(|s| s != w) {
            return Err(file_err(
                at(),
                format!("{w}×{h}: frames must be square and all one size"),
            ));
        }
        size = Some(w);
        let px = &buf[..frame.buffer_size()];
        match frame.color_type {
            png::ColorType::Rgb => out.extend_from_slice(px),
            png::ColorType::Rgba => out.extend(px.chunks_exact(4).flat_map(|p| [p[0], p[1], p[2]])),
            png::ColorType::Grayscale => out.extend(px.iter().flat_map(|g| [*g, *g, *g])),
            other => return Err(file_err(at(), format!("PNG colour type {other:?}"))),
        }
    }
    Ok((size.unwrap_or(0), out))
}
