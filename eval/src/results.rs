//! The results file of a run: one JSON line per episode ([`EpisodeRecord`]), appended and
//! flushed as the episode ends; the runner writes it, resumes from it, and reports read it, all
//! through this module. Format: docs/results.md.
//!
//! - **Identity.** A sidecar `R.jsonl.meta.json` ([`RunIdentity`]: suite, policy identity, seed, step
//!   budgets, simulator and paravla versions) is written with the file; a resumed run must have
//!   the same identity (the error names the field that differs), so records of different runs
//!   never mix.
//! - **One writer.** The writer holds an exclusive lock (`R.jsonl.lock`, holding its pid) for the
//!   life of the run; a second writer fails at once, naming the holder.
//! - **Torn lines.** A final line without its newline is kept when it is a whole record and
//!   dropped (said on stderr) when it is not; any other line that is not a record means the file
//!   is not a paravla results file, and it is refused, never truncated.
//! - **Errors.** An episode that could not be judged (non-finite actions, a simulator failure) is
//!   a record with `"status": "error"`; resume reruns it, and every reader keeps the last record
//!   per (episode, seed).

use std::collections::{HashMap, HashSet};
use std::fs::{File, OpenOptions};
use std::io::{Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{file_err, Result};

pub const FORMAT: &str = "paravla-results/1";

/// `"ok"`: the episode ran to success or to its budget; `"error"`: it could not be judged.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Status {
    #[default]
    Ok,
    Error,
}

/// One episode. Fields are in the order they are written (alphabetical).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    pub episode_key: String,
    /// Why an `error` record could not be judged.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    #[serde(default)]
    pub instruction: String,
    #[serde(default)]
    pub policy: String,
    /// Per-episode seed (runner::episode_seed of the base seed and the key).
    pub seed: u64,
    #[serde(default)]
    pub status: Status,
    /// Policy steps taken (the wait steps not counted); for an error, the step it happened at.
    #[serde(default)]
    pub steps: usize,
    /// False for an error record.
    pub success: bool,
    #[serde(default)]
    pub suite: String,
    #[serde(default)]
    pub task_id: usize,
    #[serde(default)]
    pub wall_time_s: f64,
}

/// What a results file holds: the run whose records it collects.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunIdentity {
    pub format: String,
    /// `libero-goal`, `libero-para`, or an instruction set.
    pub suite: String,
    /// The policy's identity (a checkpoint's weight digests and options, or a built-in's name).
    pub policy: String,
    pub seed: u64,
    pub max_steps: usize,
    pub wait_steps: usize,
    pub simulator: String,
    pub paravla: String,
}

impl RunIdentity {
    /// The fields that differ from `other`: (name, this, other).
    pub fn differences(&self, other: &RunIdentity) -> Vec<(&'static str, String, String)> {
        let a = serde_json::to_value(self).expect("json");
        let b = serde_json::to_value(other).expect("json");
        [
            "format",
            "suite",
            "policy",
            "seed",
            "max_steps",
            "wait_steps",
            "simulator",
            "paravla",
        ]
        .into_iter()
        .filter(|k| a[k] != b[k])
        .map(|k| (k, a[k].to_string(), b[k].to_string()))
        .collect()
    }
}

fn beside(results: &Path, suffix: &str) -> PathBuf {
    let mut s = results.as_os_str().to_owned();
    s.push(suffix);
    PathBuf::from(s)
}

/// `R.jsonl.meta.json` beside `R.jsonl`.
pub fn identity_path(results: &Path) -> PathBuf {
    beside(results, ".meta.json")
}

/// `R.jsonl.lock`: the writer's lock, holding its pid.
fn lock_path(results: &Path) -> PathBuf {
    beside(results, ".lock")
}

/// The identity recorded beside a results file, if any.
pub fn read_identity(results: &Path) -> Result<Option<RunIdentity>> {
    let p = identity_path(results);
    if !p.exists() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&p).map_err(|e| file_err(p.display(), e))?;
    let v = serde_json::from_str(&text).map_err(|e| file_err(p.display(), e))?;
    Ok(Some(v))
}

/// The complete lines of a results file's text (a partial last line from a killed writer is
/// left out) and the byte length they span.
fn complete_lines(text: &str) -> (&str, usize) {
    let complete = text.rfind('\n').map_or(0, |i| i + 1);
    (&text[..complete], complete)
}

fn parse(name: &str, text: &str) -> Result<Vec<EpisodeRecord>> {
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, line)| {
            serde_json::from_str(line).map_err(|e| {
                file_err(
                    name,
                    format!("line {}: not a paravla results record ({e})", i + 1),
                )
            })
        })
        .collect()
}

/// The last record of each (episode, seed), in the order of first appearance.
fn last_per_episode(records: Vec<EpisodeRecord>) -> Vec<EpisodeRecord> {
    let mut at: HashMap<(String, u64), usize> = HashMap::new();
    let mut out: Vec<EpisodeRecord> = Vec::new();
    for r in records {
        match at.get(&(r.episode_key.clone(), r.seed)) {
            Some(&i) => out[i] = r,
            None => {
                at.insert((r.episode_key.clone(), r.seed), out.len());
                out.push(r);
            }
        }
    }
    out
}

/// Every record of a results file, the last per (episode, seed); a last line without its
/// newline counts if it is a whole record (a writer killed mid-line leaves one that is not,
/// which is skipped).
pub fn read(path: &Path) -> Result<Vec<EpisodeRecord>> {
    let name = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|e| file_err(&name, e))?;
    let (lines, complete) = complete_lines(&text);
    let mut out = parse(&name, lines)?;
    if let Ok(r) = serde_json::from_str(&text[complete..]) {
        out.push(r);
    }
    Ok(last_per_episode(out))
}

/// A results file open for appending, locked for this writer, with the (episode, seed) pairs
/// it already holds finished.
pub struct ResultsFile {
    file: File,
    path: PathBuf,
    done: HashSet<(String, u64)>,
    /// Held for the life of the writer (the OS releases it if the process dies).
    _lock: File,
}

impl ResultsFile {
    /// Opens (or creates) the results file of the run `identity`: an existing file must hold
    /// records of the same identity.
    pub fn open(path: &Path, identity: &RunIdentity) -> Result<ResultsFile> {
        let name = path.display().to_string();
        // the file's folder, as `train --out` and `demos record --out` make theirs (the lock
        // beside the file needs it)
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)
                .map_err(|e| file_err(&name, format!("cannot create its folder ({e})")))?;
        }
        let lock = data::lock::exclusive(&lock_path(path), path)?;
        let mut records = Vec::new();
        let text = if path.exists() {
            std::fs::read_to_string(path).map_err(|e| file_err(&name, e))?
        } else {
            String::new()
        };
        let (lines, complete) = complete_lines(&text);
        // every complete line must be a record before anything is written
        records.extend(parse(&name, lines)?);
        let tail = &text[complete..];
        let tail_record = if tail.trim().is_empty() {
            None
        } else {
            match serde_json::from_str::<EpisodeRecord>(tail) {
                Ok(r) => Some(r),
                Err(_) if records.is_empty() && complete == 0 => {
                    return Err(file_err(
                        &name,
                        "is not a paravla results file (its only line is not a record); refusing to change it",
                    ))
                }
                Err(_) => None,
            }
        };
        let has_records = !records.is_empty() || tail_record.is_some();
        match read_identity(path)? {
            Some(old) if has_records => {
                let diff = old.differences(identity);
                if !diff.is_empty() {
                    let what: Vec<String> = diff
                        .iter()
                        .map(|(k, a, b)| format!("{k}: {a} in the file, {b} now"))
                        .collect();
                    return Err(file_err(
                        &name,
                        format!(
                            "holds another run's records ({}); use another --out",
                            what.join("; ")
                        ),
                    ));
                }
            }
            None if has_records => {
                return Err(file_err(
                    &name,
                    format!(
                        "has records but no {} naming their run; use another --out",
                        identity_path(path).display()
                    ),
                ))
            }
            _ => {
                let p = identity_path(path);
                let text = serde_json::to_string_pretty(identity).expect("json") + "\n";
                std::fs::write(&p, text).map_err(|e| file_err(p.display(), e))?;
            }
        }
        if !tail.is_empty() {
            let f = OpenOptions::new()
                .write(true)
                .open(path)
                .map_err(|e| file_err(&name, e))?;
            match &tail_record {
                // a whole record that lost only its newline: keep it
                Some(_) => {
                    let mut f = f;
                    f.seek(SeekFrom::End(0))
                        .and_then(|_| f.write_all(b"\n"))
                        .map_err(|e| file_err(&name, e))?;
                }
                None => {
                    eprintln!(
                        "{name}: dropping a partial last line ({} bytes) left by an interrupted run",
                        tail.len()
                    );
                    f.set_len(complete as u64).map_err(|e| file_err(&name, e))?;
                }
            }
        }
        records.extend(tail_record);
        let done = last_per_episode(records)
            .into_iter()
            .filter(|r| r.status == Status::Ok)
            .map(|r| (r.episode_key, r.seed))
            .collect();
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(|e| file_err(&name, e))?;
        Ok(ResultsFile {
            file,
            path: path.to_path_buf(),
            done,
            _lock: lock,
        })
    }

    /// Whether the episode has a finished (`ok`) record; error records are rerun.
    pub fn is_done(&self, key: &str, seed: u64) -> bool {
        self.done.contains(&(key.to_string(), seed))
    }

    pub fn len(&self) -> usize {
        self.done.len()
    }

    pub fn is_empty(&self) -> bool {
        self.done.is_empty()
    }

    /// Appends one record and flushes it.
    pub fn append(&mut self, record: &EpisodeRecord) -> Result<()> {
        let mut line = serde_json::to_string(record).expect("a record serialises");
        line.push('\n');
        self.file
            .write_all(line.as_bytes())
            .and_then(|_| self.file.flush())
            .map_err(|e| file_err(self.path.display(), e))?;
        if record.status == Status::Ok {
            self.done.insert((record.episode_key.clone(), record.seed));
        }
        Ok(())
    }
}
