//! Episode sets: LIBERO-Goal (10 tasks × 50 init states, fixture episode = init index) and
//! LIBERO-Para (4,092 paraphrase episodes keyed by their BDDL stem, each from init state 0 of its
//! task, fixture episode 0), vendored in data/libero_para_episodes.csv (LIBERO-Para, MIT).
//!
//! Task-index pitfall (docs/metrics.md): LIBERO-Para's `eval_id` is the alphabetical
//! index of the LIBERO-Goal BDDL names; `task_id` here is always the upstream LIBERO-Goal id.

use std::collections::HashMap;
use std::path::Path;

use serde::Deserialize;

use crate::error::{file_err, Error, Result};

const PARA_CSV: &str = include_str!("../data/libero_para_episodes.csv");
const PARA_FILE: &str = "eval/data/libero_para_episodes.csv";

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Suite {
    LiberoGoal,
    LiberoPara,
    /// A custom instruction set (`eval --instructions FILE`, or the built-in `goal100`).
    Instructions,
}

impl Suite {
    pub fn name(self) -> &'static str {
        match self {
            Suite::LiberoGoal => "libero-goal",
            Suite::LiberoPara => "libero-para",
            Suite::Instructions => "instructions",
        }
    }
    pub fn parse(s: &str) -> Result<Suite> {
        match s.replace('_', "-").as_str() {
            "libero-goal" | "goal" => Ok(Suite::LiberoGoal),
            "libero-para" | "para" => Ok(Suite::LiberoPara),
            other => Err(Error::Invalid(format!(
                "unknown suite `{other}` (libero-goal or libero-para)"
            ))),
        }
    }
    /// Policy steps allowed after the wait steps (openpi/lerobot budget for libero_goal).
    pub fn max_steps(self) -> usize {
        300
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct Episode {
    pub key: String,
    pub suite: Suite,
    /// `act`, `obj` or `comp` for LIBERO-Para; `canonical` for LIBERO-Goal.
    pub axis: String,
    /// LIBERO-Para cell `obj_type|act_type` (`None` where an axis is absent); `canonical`.
    pub cell: String,
    /// Upstream LIBERO-Goal task id (0..9).
    pub task_id: usize,
    pub instruction: String,
    pub init_state: usize,
    pub fixture_episode: usize,
    /// Keyword and structural similarity to the original instruction (1, 1 for canonical).
    pub s_k: f64,
    pub s_t: f64,
    /// A start of its own (a sampled one, `eval --starts`) instead of the task's init state
    /// `init_state` with the fixture poses of `fixture_episode`.
    pub start: Option<std::sync::Arc<ExplicitStart>>,
}

/// An episode start given explicitly: the state and the fixture poses.
#[derive(Clone, Debug, PartialEq)]
pub struct ExplicitStart {
    pub state: [f64; sim::tasks::STATE_LEN],
    pub fixtures: sim::tasks::FixturePoses,
    /// The starts file it came from (its digest) and its index there.
    pub file: String,
    pub index: usize,
}

impl Episode {
    /// PRIDE's paraphrase distance `1 − (α·S_K + (1−α)·S_T)`.
    pub fn pd(&self, alpha: f64) -> f64 {
        1.0 - (alpha * self.s_k + (1.0 - alpha) * self.s_t)
    }
}

/// The 500 canonical episodes: task-major, init states 0..49.
pub fn libero_goal(tasks: &[sim::Task]) -> Vec<Episode> {
    let mut out = Vec::new();
    for t in tasks {
        for k in 0..t.init_states.len() {
            out.push(Episode {
                key: format!("{}_init{k}", t.name),
                suite: Suite::LiberoGoal,
                axis: "canonical".into(),
                cell: "canonical".into(),
                task_id: t.id,
                instruction: t.language.clone(),
                init_state: k,
                fixture_episode: k,
                s_k: 1.0,
                s_t: 1.0,
                start: None,
            });
        }
    }
    out
}

#[derive(Deserialize)]
struct ParaRow {
    episode_key: String,
    axis: String,
    obj_type: String,
    act_type: String,
    upstream_libero_goal_task_id: usize,
    init_state_idx: usize,
    instruction: String,
    #[serde(rename = "S_K")]
    s_k: f64,
    #[serde(rename = "S_T")]
    s_t: f64,
}

/// The 4,092 LIBERO-Para episodes in the table's order.
pub fn libero_para() -> Result<Vec<Episode>> {
    let mut rdr = csv::Reader::from_reader(PARA_CSV.as_bytes());
    let mut out = Vec::new();
    for (i, row) in rdr.deserialize::<ParaRow>().enumerate() {
        let r = row.map_err(|e| file_err(PARA_FILE, format!("row {}: {e}", i + 1)))?;
        out.push(Episode {
            key: r.episode_key,
            suite: Suite::LiberoPara,
            cell: format!("{}|{}", r.obj_type, r.act_type),
            axis: r.axis,
            task_id: r.upstream_libero_goal_task_id,
            instruction: r.instruction,
            init_state: r.init_state_idx,
            fixture_episode: 0,
            s_k: r.s_k,
            s_t: r.s_t,
            start: None,
        });
    }
    Ok(out)
}

/// One row of an instruction set: CSV with header `task,init_state,instruction` (optional
/// `fixture_episode,key`) or JSONL objects with the same fields.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct InstructionRow {
    task: usize,
    init_state: usize,
    instruction: String,
    #[serde(default)]
    fixture_episode: Option<usize>,
    #[serde(default)]
    key: Option<String>,
    /// A group for the report's per-axis breakdown (e.g. Goal-100's conditions).
    #[serde(default)]
    axis: Option<String>,
}

/// The seed's Goal-100 set: LIBERO-Goal tasks × official init states 0–9 under three
/// conditions (axis `canonical`, `paraphrase`: the seed's manual paraphrase, `wrong_task`: the
/// canonical instruction of task (i + 1) mod 10); `eval --instructions goal100`.
pub const GOAL100: &str = include_str!("../data/goal100.csv");

/// The episodes of an instruction set file (docs/results.md), or of the built-in `goal100`
/// when the path is that name: exactly its rows, in order; each
/// episode's key is its `key` or `<file stem>:<line>` and seeds it; `fixture_episode` defaults
/// to `init_state`. Every bad row is an error naming the file and line.
pub fn from_instructions(
    path: &std::path::Path,
    tasks: &[sim::Task],
    fixture_episodes: usize,
) -> Result<Vec<Episode>> {
    let name = path.display().to_string();
    let text = if name == "goal100" && !path.exists() {
        GOAL100.to_string()
    } else {
        std::fs::read_to_string(path).map_err(|e| file_err(&name, e))?
    };
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "instructions".into());
    let first = text.lines().find(|l| !l.trim().is_empty()).unwrap_or("");
    // (line number, row)
    let mut rows: Vec<(usize, InstructionRow)> = Vec::new();
    if first.trim_start().starts_with('{') {
        for (i, line) in text.lines().enumerate() {
            if line.trim().is_empty() {
                continue;
            }
            let r = serde_json::from_str(line)
                .map_err(|e| file_err(&name, format!("line {}: {e}", i + 1)))?;
            rows.push((i + 1, r));
        }
    } else {
        let mut rdr = csv::Reader::from_reader(text.as_bytes());
        let headers = rdr.headers().map_err(|e| file_err(&name, e))?.clone();
        for rec in rdr.records() {
            let rec = rec.map_err(|e| file_err(&name, e))?;
            let line = rec.position().map_or(0, |p| p.line() as usize);
            let r = rec
                .deserialize(Some(&headers))
                .map_err(|e| file_err(&name, format!("line {line}: {e}")))?;
            rows.push((line, r));
        }
    }
    if rows.is_empty() {
        return Err(file_err(
            &name,
            "no instructions (header task,init_state,instruction)",
        ));
    }
    let mut seen: HashMap<String, usize> = HashMap::new();
    let mut out = Vec::with_capacity(rows.len());
    for (line, r) in rows {
        let bad = |m: String| file_err(&name, format!("line {line}: {m}"));
        let task = tasks.iter().find(|t| t.id == r.task).ok_or_else(|| {
            bad(format!(
                "task {} is not a LIBERO-Goal task id (0..={})",
                r.task,
                tasks.len().saturating_sub(1)
            ))
        })?;
        if r.init_state >= task.init_states.len() {
            return Err(bad(format!(
                "init_state {} is out of range (task {} has {})",
                r.init_state,
                r.task,
                task.init_states.len()
            )));
        }
        let fixture_episode = r.fixture_episode.unwrap_or(r.init_state);
        if fixture_episode >= fixture_episodes {
            return Err(bad(format!(
                "fixture_episode {fixture_episode} is out of range (0..{fixture_episodes})"
            )));
        }
        if r.instruction.trim().is_empty() {
            return Err(bad("empty instruction".into()));
        }
        let key = r.key.unwrap_or_else(|| format!("{stem}:{line}"));
        if let Some(prev) = seen.insert(key.clone(), line) {
            return Err(bad(format!("key {key:?} repeats line {prev}")));
        }
        out.push(Episode {
            key,
            suite: Suite::Instructions,
            axis: r.axis.unwrap_or_else(|| "instructions".into()),
            cell: "instructions".into(),
            task_id: r.task,
            instruction: r.instruction,
            init_state: r.init_state,
            fixture_episode,
            s_k: 1.0,
            s_t: 1.0,
            start: None,
        });
    }
    Ok(out)
}

/// Every LIBERO-Goal and LIBERO-Para episode by key (what reports look records up in).
pub fn index(tasks: &[sim::Task]) -> Result<HashMap<String, Episode>> {
    Ok(libero_goal(tasks)
        .into_iter()
        .chain(libero_para()?)
        .map(|e| (e.key.clone(), e))
        .collect())
}

/// Episode selection; all set fields must match.
#[derive(Clone, Debug, Default)]
pub struct Filter {
    /// LIBERO-Goal task ids (empty: all).
    pub tasks: Vec<usize>,
    pub axis: Option<String>,
    pub cell: Option<String>,
    /// Init states 0..n of every task only (LIBERO's `num_trials_per_task`).
    pub trials_per_task: Option<usize>,
    pub limit: Option<usize>,
    /// `(k, n)`: every n-th episode starting at k (deterministic shards).
    pub shard: Option<(usize, usize)>,
}

impl Filter {
    pub fn apply(&self, episodes: Vec<Episode>) -> Vec<Episode> {
        let mut out: Vec<Episode> = episodes
            .into_iter()
            .filter(|e| self.tasks.is_empty() || self.tasks.contains(&e.task_id))
            .filter(|e| self.axis.as_ref().is_none_or(|a| &e.axis == a))
            .filter(|e| self.cell.as_ref().is_none_or(|c| &e.cell == c))
            .filter(|e| self.trials_per_task.is_none_or(|n| e.init_state < n))
            .collect();
        if let Some(n) = self.limit {
            out.truncate(n);
        }
        if let Some((k, n)) = self.shard {
            out = out
                .into_iter()
                .enumerate()
                .filter(|(i, _)| i % n == k)
                .map(|(_, e)| e)
                .collect();
        }
        out
    }
}

/// Parses `K/N` (0 ≤ K < N).
pub fn parse_shard(s: &str) -> Result<(usize, usize)> {
    let bad = || Error::Invalid(format!("--shard `{s}`: expected K/N with 0 <= K < N"));
    let (k, n) = s.split_once('/').ok_or_else(bad)?;
    let (k, n): (usize, usize) = (
        k.trim().parse().map_err(|_| bad())?,
        n.trim().parse().map_err(|_| bad())?,
    );
    if n == 0 || k >= n {
        return Err(bad());
    }
    Ok((k, n))
}

#[derive(Deserialize)]
struct StartRow {
    state: Vec<f64>,
    fixture_poses: sim::tasks::FixturePoses,
    index: usize,
}

/// FNV-1a (64 bits) of a file's bytes: names a starts file in episode keys.
fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf29ce484222325u64, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x100000001b3)
    })
}

/// Canonical episodes of `task` from a starts file (`paravla sim sample-init`): one per start,
/// keyed `<task name>_start<index>@<digest of the file>`, the fixture poses checked against
/// the scene's fixture bodies.
pub fn from_starts(
    path: &Path,
    task: &sim::Task,
    fixture_bodies: &[String],
) -> Result<Vec<Episode>> {
    let name = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|e| Error::Invalid(format!("reading {name}: {e}")))?;
    let rows: Vec<StartRow> = serde_json::from_slice(&bytes)
        .map_err(|e| Error::Invalid(format!("{name}: not a starts file ({e})")))?;
    let digest = format!("{:016x}", fnv1a(&bytes));
    rows.into_iter()
        .enumerate()
        .map(|(i, r)| {
            let bad = |m: String| Error::Invalid(format!("{name}: start {i}: {m}"));
            let state: [f64; sim::tasks::STATE_LEN] =
                r.state.as_slice().try_into().map_err(|_| {
                    bad(format!(
                        "`state` has {} numbers, not {}",
                        r.state.len(),
                        sim::tasks::STATE_LEN
                    ))
                })?;
            if let Some(k) = state.iter().position(|v| !v.is_finite()) {
                return Err(bad(format!("state[{k}] is not finite")));
            }
            if let Some(b) = fixture_bodies
                .iter()
                .find(|b| !r.fixture_poses.contains_key(*b))
            {
                return Err(bad(format!("`fixture_poses` has no `{b}`")));
            }
            Ok(Episode {
                key: format!("{}_start{}@{digest}", task.name, r.index),
                suite: Suite::LiberoGoal,
                axis: "canonical".into(),
                cell: "canonical".into(),
                task_id: task.id,
                instruction: task.language.clone(),
                init_state: r.index,
                fixture_episode: 0,
                s_k: 1.0,
                s_t: 1.0,
                start: Some(std::sync::Arc::new(ExplicitStart {
                    state,
                    fixtures: r.fixture_poses,
                    file: digest.clone(),
                    index: r.index,
                })),
            })
        })
        .collect()
}

/// The canonical episode a sampled-start key names (`<task name>_start<index>@<16 hex
/// digits>`, as [`from_starts`] writes them), for reports: its task and canonical weights; the
/// start itself is not needed to score it.
pub fn from_start_key(key: &str, tasks: &[sim::Task]) -> Option<Episode> {
    let (head, digest) = key.rsplit_once('@')?;
    if digest.len() != 16 || !digest.bytes().all(|b| b.is_ascii_hexdigit()) {
        return None;
    }
    let (name, index) = head.rsplit_once("_start")?;
    let index: usize = index.parse().ok()?;
    let task = tasks.iter().find(|t| t.name == name)?;
    Some(Episode {
        key: key.to_string(),
        suite: Suite::LiberoGoal,
        axis: "canonical".into(),
        cell: "canonical".into(),
        task_id: task.id,
        instruction: task.language.clone(),
        init_state: index,
        fixture_episode: 0,
        s_k: 1.0,
        s_t: 1.0,
        start: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    #[test]
    fn sampled_start_files_give_keys_reports_read_back() {
        let tasks = sim::tasks::tasks().unwrap();
        let fixtures = sim::tasks::fixture_episodes().unwrap();
        let bodies: Vec<String> = fixtures[0].keys().cloned().collect();
        let task = &tasks[6];
        let mut rows = Vec::new();
        for (i, f) in fixtures.iter().take(2).enumerate() {
            rows.push(serde_json::json!({
                "state": task.init_states[i].to_vec(),
                "fixture_poses": f,
                "seed": 0,
                "index": i,
            }));
        }
        let dir = std::env::temp_dir().join(format!("paravla-starts-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("s.json");
        std::fs::write(&f, serde_json::to_string(&rows).unwrap()).unwrap();
        let eps = from_starts(&f, task, &bodies).unwrap();
        assert_eq!(eps.len(), 2);
        assert_eq!(eps[1].start.as_ref().unwrap().state, task.init_states[1]);
        let back = from_start_key(&eps[1].key, &tasks).unwrap();
        assert_eq!((back.task_id, back.init_state), (6, 1));
        assert_eq!(back.axis, "canonical");
        assert!(from_start_key("put_the_cream_cheese_in_the_bowl_start1@xyz", &tasks).is_none());
        // a start without a fixture body is refused by name
        rows[0]["fixture_poses"]
            .as_object_mut()
            .unwrap()
            .remove("wine_rack_1_main");
        std::fs::write(&f, serde_json::to_string(&rows).unwrap()).unwrap();
        let e = from_starts(&f, task, &bodies).unwrap_err().to_string();
        assert!(
            e.contains("start 0") && e.contains("wine_rack_1_main"),
            "{e}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn libero_para_accounting_matches_the_paper() {
        let eps = libero_para().unwrap();
        assert_eq!(eps.len(), 4092);
        let mut axes = BTreeMap::new();
        let mut cells = BTreeMap::new();
        for e in &eps {
            *axes.entry(e.axis.clone()).or_insert(0) += 1;
            *cells.entry(e.cell.clone()).or_insert(0) += 1;
            assert_eq!(e.init_state, 0);
        }
        assert_eq!(
            axes,
            BTreeMap::from([
                ("act".to_string(), 870),
                ("comp".to_string(), 2963),
                ("obj".to_string(), 259)
            ])
        );
        assert_eq!(cells.len(), 43);
        // eval_id 1 is upstream task 3 (the alphabetical-order pitfall)
        let e = eps.iter().find(|e| e.key.ends_with("_eval1_ver0")).unwrap();
        assert_eq!(e.task_id, 3);
        let per_task: Vec<usize> = (0..10)
            .map(|t| eps.iter().filter(|e| e.task_id == t).count())
            .collect();
        // LIBERO-Para's per-eval_id counts [416, 410, 406, 386, 403, 410, 411, 413, 423, 414], mapped to
        // upstream ids (eval 1 -> 3, 2 -> 5, 3 -> 8, 4 -> 1, 5 -> 4, 7 -> 9, 8 -> 2, 9 -> 7)
        assert_eq!(
            per_task,
            vec![416, 403, 423, 410, 410, 406, 411, 414, 386, 413]
        );
        let keys: std::collections::HashSet<_> = eps.iter().map(|e| &e.key).collect();
        assert_eq!(keys.len(), 4092);
    }

    #[test]
    fn filters_and_shards() {
        let eps = libero_para().unwrap();
        let f = Filter {
            axis: Some("obj".into()),
            ..Default::default()
        };
        assert_eq!(f.apply(eps.clone()).len(), 259);
        let goal = libero_goal(&sim::tasks::tasks().unwrap());
        let f = Filter {
            trials_per_task: Some(3),
            ..Default::default()
        };
        let some = f.apply(goal);
        assert_eq!(some.len(), 30);
        assert!(some.iter().all(|e| e.init_state < 3));
        let shards: Vec<Vec<Episode>> = (0..3)
            .map(|k| {
                Filter {
                    shard: Some((k, 3)),
                    ..Default::default()
                }
                .apply(eps.clone())
            })
            .collect();
        assert_eq!(shards.iter().map(|s| s.len()).sum::<usize>(), 4092);
        assert!(shards[0].iter().all(|e| !shards[1].contains(e)));
        assert_eq!(parse_shard("2/5").unwrap(), (2, 5));
        assert!(parse_shard("5/5").is_err() && parse_shard("x").is_err());
    }
}
