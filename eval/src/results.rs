//! The results file of a run: one JSON line per finished episode ([`EpisodeRecord`]), appended
//! and flushed as the episode ends; the runner writes it, resumes from it, and reports read it,
//! all through this module. A restart skips the (episode, seed) pairs already in the file and
//! drops a partial last line left by a kill, so an interrupted run completes to the same set of
//! records. Format: docs/results.md.

use std::collections::HashSet;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{file_err, Result};

/// One finished episode. Fields are in the order they are written (alphabetical).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    pub episode_key: String,
    #[serde(default)]
    pub instruction: String,
    #[serde(default)]
    pub policy: String,
    /// Per-episode seed (runner::episode_seed of the base seed and the key).
    pub seed: u64,
    /// Policy steps taken (the wait steps not counted).
    #[serde(default)]
    pub steps: usize,
    pub success: bool,
    #[serde(default)]
    pub suite: String,
    #[serde(default)]
    pub task_id: usize,
    #[serde(default)]
    pub wall_time_s: f64,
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
            serde_json::from_str(line).map_err(|e| file_err(name, format!("line {}: {e}", i + 1)))
        })
        .collect()
}

/// Every record of a results file; a last line without its newline counts if it is a whole
/// record (a writer killed mid-line leaves one that is not, which is skipped).
pub fn read(path: &Path) -> Result<Vec<EpisodeRecord>> {
    let name = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|e| file_err(&name, e))?;
    let (lines, complete) = complete_lines(&text);
    let mut out = parse(&name, lines)?;
    if let Ok(r) = serde_json::from_str(&text[complete..]) {
        out.push(r);
    }
    Ok(out)
}

/// A results file open for appending, with the (episode, seed) pairs it already holds.
pub struct ResultsFile {
    file: File,
    path: PathBuf,
    done: HashSet<(String, u64)>,
}

impl ResultsFile {
    pub fn open(path: &Path) -> Result<ResultsFile> {
        let name = path.display().to_string();
        let mut done = HashSet::new();
        if path.exists() {
            let text = std::fs::read_to_string(path).map_err(|e| file_err(&name, e))?;
            let (lines, complete) = complete_lines(&text);
            if complete < text.len() {
                // a partial record from a killed run: drop it
                let f = OpenOptions::new()
                    .write(true)
                    .open(path)
                    .map_err(|e| file_err(&name, e))?;
                f.set_len(complete as u64).map_err(|e| file_err(&name, e))?;
            }
            done = parse(&name, lines)?
                .into_iter()
                .map(|r| (r.episode_key, r.seed))
                .collect();
        }
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(|e| file_err(&name, e))?;
        Ok(ResultsFile {
            file,
            path: path.to_path_buf(),
            done,
        })
    }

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
        self.done.insert((record.episode_key.clone(), record.seed));
        Ok(())
    }
}
