//! Reports over result files: SR, Wilson intervals, PRIDE at several α (unrounded and with the
//! official 1-decimal rounding), the task bootstrap (and the within-task one), per-axis, per-cell and per-task
//! breakdowns, the exact McNemar test against a baseline, and the paraphrase drop against
//! canonical results ([`Report`]); Markdown and SVG renderings in [`render`]. The metrics are
//! defined in docs/metrics.md.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use serde::Serialize;

use crate::episodes::Episode;
use crate::error::{file_err, Error, Result};
use crate::metrics::{self, Bootstrap, Outcome};

mod render;
pub use render::{markdown, svg_plots};

/// One finished episode read from a results file.
#[derive(Clone, Debug, PartialEq)]
pub struct Record {
    pub key: String,
    /// Per-episode seed; CSV files carry none.
    pub seed: Option<u64>,
    pub success: bool,
    /// An `error` record: the episode could not be judged (excluded from SR and PRIDE).
    pub error: bool,
}

fn parse_bool(v: &str) -> Option<bool> {
    match v.trim().to_ascii_lowercase().as_str() {
        "1" | "true" | "1.0" => Some(true),
        "0" | "false" | "0.0" => Some(false),
        _ => None,
    }
}

/// Reads a results file: JSON lines (`paravla eval` output) or CSV with `episode_key,success`.
pub fn read_results(path: &Path) -> Result<Vec<Record>> {
    let text = std::fs::read_to_string(path).map_err(|e| file_err(path.display(), e))?;
    let name = path.display().to_string();
    let first = text.lines().find(|l| !l.trim().is_empty()).unwrap_or("");
    let mut out = Vec::new();
    if first.trim_start().starts_with('{') {
        out = crate::results::read(path)?
            .into_iter()
            .map(|r| Record {
                key: r.episode_key,
                seed: Some(r.seed),
                success: r.success,
                error: r.status == crate::results::Status::Error,
            })
            .collect();
    } else {
        let mut rdr = csv::Reader::from_reader(text.as_bytes());
        let headers = rdr.headers().map_err(|e| file_err(&name, e))?.clone();
        let col = |n: &str| {
            headers.iter().position(|h| h.trim() == n).ok_or_else(|| {
                file_err(
                    &name,
                    format!("no `{n}` column (expected episode_key,success)"),
                )
            })
        };
        let (ki, si) = (col("episode_key")?, col("success")?);
        let seed_i = headers.iter().position(|h| h.trim() == "seed");
        for (i, row) in rdr.records().enumerate() {
            let row = row.map_err(|e| file_err(&name, format!("row {}: {e}", i + 2)))?;
            let success = parse_bool(&row[si]).ok_or_else(|| {
                file_err(
                    &name,
                    format!("row {}: success `{}` is not 0/1", i + 2, &row[si]),
                )
            })?;
            let seed = seed_i.and_then(|s| row[s].trim().parse().ok());
            out.push(Record {
                key: row[ki].trim().to_string(),
                seed,
                success,
                error: false,
            });
        }
    }
    Ok(out)
}

/// Pools records of several files. Records of one episode pair by key and seed, a record
/// without a seed (CSV) pairing with any seed of its key: identical duplicates (shards written
/// twice, the same run as CSV and JSONL) collapse, a judged record replaces an error record,
/// and two different outcomes are an error.
pub fn pool(files: &[(String, Vec<Record>)]) -> Result<Vec<Record>> {
    // per key: indices into `out` with the file each came from
    let mut seen: HashMap<String, Vec<(usize, String)>> = HashMap::new();
    let mut out: Vec<Record> = Vec::new();
    for (file, recs) in files {
        for r in recs {
            let entries = seen.entry(r.key.clone()).or_default();
            let pair = entries.iter().find(|(i, _)| {
                let (a, b) = (out[*i].seed, r.seed);
                a.is_none() || b.is_none() || a == b
            });
            match pair {
                Some((i, other)) => {
                    let prev = &mut out[*i];
                    if prev.error && !r.error {
                        *prev = r.clone();
                    } else if r.error || (prev.success == r.success) {
                        if prev.seed.is_none() {
                            prev.seed = r.seed;
                        }
                    } else {
                        return Err(Error::Invalid(format!(
                            "episode {} (seed {:?}) has different outcomes in {other} and {file}",
                            r.key, r.seed
                        )));
                    }
                }
                None => {
                    entries.push((out.len(), file.clone()));
                    out.push(r.clone());
                }
            }
        }
    }
    Ok(out)
}

/// PRIDE(α) of a group, unrounded and with the official 1-decimal rounding.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Pride {
    pub value: f64,
    pub rounded: f64,
}

/// The figures of one group of episodes (percentages 0–100).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Group {
    pub n: usize,
    pub successes: usize,
    pub sr: f64,
    pub sr_rounded: f64,
    pub wilson95: [f64; 2],
    /// By α (`"0.5"`); None when the group has no paraphrase weights (canonical episodes).
    pub pride: Option<BTreeMap<String, Pride>>,
}

impl Group {
    fn of(o: &[Outcome], alphas: &[f64]) -> Group {
        let successes = o.iter().filter(|x| x.success).count();
        let (lo, hi) = metrics::wilson95(successes, o.len());
        let pride: BTreeMap<String, Pride> = alphas
            .iter()
            .filter_map(|&a| {
                metrics::pride(o, a).map(|v| {
                    let p = Pride {
                        value: v,
                        rounded: metrics::round1(v),
                    };
                    (alpha_key(a), p)
                })
            })
            .collect();
        let sr = metrics::success_rate(o);
        Group {
            n: o.len(),
            successes,
            sr,
            sr_rounded: metrics::round1(sr),
            wilson95: [lo, hi],
            pride: (!pride.is_empty()).then_some(pride),
        }
    }

    /// PRIDE at α, if the group has it.
    pub fn pride_at(&self, alpha: f64) -> Option<&Pride> {
        self.pride.as_ref()?.get(&alpha_key(alpha))
    }
}

/// Exact McNemar test of paired outcomes against a baseline: b = this run succeeds where the
/// baseline fails, c = the reverse.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct McNemar {
    pub b: usize,
    pub c: usize,
    pub p: f64,
    pub pairs: usize,
}

/// The paraphrase drop (see [`paraphrase_drop`]), overall and per task.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ParaphraseDrop {
    pub n: usize,
    pub canonical_sr: f64,
    pub paraphrased_sr: f64,
    /// Canonical − paraphrased, in points.
    pub drop: f64,
    pub agreeing: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub by_task: Option<BTreeMap<String, ParaphraseDrop>>,
}

/// A report over results; [`Report::to_json`] gives the field names of the evaluation issue.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Report {
    #[serde(flatten)]
    pub all: Group,
    /// The paper's task bootstrap 95% interval of SR, of PRIDE(0.5) (tasks drawn with
    /// replacement, each with all its episodes).
    pub task_bootstrap95: Option<[f64; 2]>,
    pub pride_task_bootstrap95: Option<[f64; 2]>,
    /// The narrower within-task bootstrap (episodes resampled inside each task).
    pub within_task_bootstrap95: Option<[f64; 2]>,
    pub pride_within_task_bootstrap95: Option<[f64; 2]>,
    pub by_axis: BTreeMap<String, Group>,
    pub by_cell: BTreeMap<String, Group>,
    pub by_task: BTreeMap<String, Group>,
    /// (α, PRIDE(α)) over [0, 1].
    pub alpha_sweep: Vec<(f64, Option<f64>)>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mcnemar: Option<McNemar>,
    /// SR of this run − SR of the baseline over the paired episodes, in points.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sr_diff: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub paraphrase_drop: Option<ParaphraseDrop>,
    /// Episodes with error records (not judged; not in `n`, SR or PRIDE).
    pub errors: usize,
}

impl Report {
    /// As JSON with every object's keys in sorted order.
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::to_value(self).expect("a report serialises")
    }
}

fn alpha_key(a: f64) -> String {
    format!("{a}")
}

/// Options of a report.
#[derive(Clone, Debug)]
pub struct ReportOptions {
    /// PRIDE α values beyond 0, 0.25, 0.5, 0.75, 1.
    pub extra_alphas: Vec<f64>,
    pub bootstrap_draws: usize,
    pub bootstrap_seed: u64,
}

impl Default for ReportOptions {
    fn default() -> Self {
        ReportOptions {
            extra_alphas: vec![],
            bootstrap_draws: 10_000,
            bootstrap_seed: 0,
        }
    }
}

fn outcomes(
    records: &[Record],
    episodes: &HashMap<String, Episode>,
) -> Result<Vec<(Outcome, String, String)>> {
    records
        .iter()
        .map(|r| {
            let e = episodes.get(&r.key).ok_or_else(|| {
                Error::Invalid(format!(
                    "unknown episode key `{}` (not a LIBERO-Goal or LIBERO-Para episode)",
                    r.key
                ))
            })?;
            Ok((
                Outcome {
                    success: r.success,
                    s_k: e.s_k,
                    s_t: e.s_t,
                    task_id: e.task_id,
                },
                e.axis.clone(),
                e.cell.clone(),
            ))
        })
        .collect()
}

/// The report of `records` (with their episodes' axes, cells and weights), compared with a
/// baseline's records when given.
pub fn build(
    records: &[Record],
    episodes: &HashMap<String, Episode>,
    baseline: Option<&[Record]>,
    opts: &ReportOptions,
) -> Result<Report> {
    let errors = records.iter().filter(|r| r.error).count();
    let judged: Vec<Record> = records.iter().filter(|r| !r.error).cloned().collect();
    let records = &judged[..];
    if records.is_empty() {
        return Err(Error::Invalid(if errors > 0 {
            format!("no judged episodes in the results ({errors} error records)")
        } else {
            "no episodes in the results".into()
        }));
    }
    let mut alphas = vec![0.0, 0.25, 0.5, 0.75, 1.0];
    for &a in &opts.extra_alphas {
        if !(0.0..=1.0).contains(&a) {
            return Err(Error::Invalid(format!("--alpha {a} is outside [0, 1]")));
        }
        if !alphas.contains(&a) {
            alphas.push(a);
        }
    }
    let oa = outcomes(records, episodes)?;
    let all: Vec<Outcome> = oa.iter().map(|(o, _, _)| o.clone()).collect();
    let by = |key: &dyn Fn(&(Outcome, String, String)) -> String| {
        let mut groups: BTreeMap<String, Vec<Outcome>> = BTreeMap::new();
        for x in &oa {
            groups.entry(key(x)).or_default().push(x.0.clone());
        }
        groups
            .into_iter()
            .map(|(k, g)| (k, Group::of(&g, &alphas)))
            .collect::<BTreeMap<_, _>>()
    };
    let boot = |kind, stat: &dyn Fn(&[Outcome]) -> Option<f64>| {
        metrics::bootstrap95(&all, kind, opts.bootstrap_draws, opts.bootstrap_seed, stat)
            .map(|(a, b)| [a, b])
    };
    let sr = |s: &[Outcome]| Some(metrics::success_rate(s));
    let pride = |s: &[Outcome]| metrics::pride(s, 0.5);
    let mut report = Report {
        all: Group::of(&all, &alphas),
        task_bootstrap95: boot(Bootstrap::Tasks, &sr),
        pride_task_bootstrap95: boot(Bootstrap::Tasks, &pride),
        within_task_bootstrap95: boot(Bootstrap::WithinTask, &sr),
        pride_within_task_bootstrap95: boot(Bootstrap::WithinTask, &pride),
        by_axis: by(&|x| x.1.clone()),
        by_cell: by(&|x| x.2.clone()),
        by_task: by(&|x| x.0.task_id.to_string()),
        alpha_sweep: metrics::alpha_sweep(&all),
        mcnemar: None,
        sr_diff: None,
        paraphrase_drop: None,
        errors,
    };
    if let Some(base) = baseline {
        let idx: HashMap<(&str, Option<u64>), bool> = base
            .iter()
            .filter(|r| !r.error)
            .map(|r| ((r.key.as_str(), r.seed), r.success))
            .collect();
        let (mut b, mut c, mut n, mut s_this, mut s_base) = (0, 0, 0, 0, 0);
        for r in records {
            if let Some(&bs) = idx
                .get(&(r.key.as_str(), r.seed))
                .or_else(|| idx.get(&(r.key.as_str(), None)))
            {
                n += 1;
                s_this += r.success as usize;
                s_base += bs as usize;
                match (r.success, bs) {
                    (true, false) => b += 1,
                    (false, true) => c += 1,
                    _ => {}
                }
            }
        }
        if n == 0 {
            return Err(Error::Invalid(
                "the baseline shares no (episode, seed) with the results".into(),
            ));
        }
        report.mcnemar = Some(McNemar {
            b,
            c,
            p: metrics::mcnemar_exact(b, c),
            pairs: n,
        });
        report.sr_diff = Some(100.0 * (s_this as f64 - s_base as f64) / n as f64);
    }
    Ok(report)
}

/// The report of a run: the records of `results` that belong to the run's `episodes`, without
/// the bootstrap (the summary `paravla eval` prints when a run completes).
pub fn of_run(results: &Path, episodes: &[Episode]) -> Result<Report> {
    let idx: HashMap<String, Episode> = episodes
        .iter()
        .map(|e| (e.key.clone(), e.clone()))
        .collect();
    let mine: Vec<Record> = read_results(results)?
        .into_iter()
        .filter(|r| idx.contains_key(&r.key))
        .collect();
    let opts = ReportOptions {
        bootstrap_draws: 0,
        ..Default::default()
    };
    build(&mine, &idx, None, &opts)
}

/// The paraphrase drop: each LIBERO-Para episode against the canonical LIBERO-Goal episode of
/// the same task and init state (from `canonical` results). Returns, over the paraphrase
/// episodes that have a canonical counterpart, the canonical SR, the paraphrased SR, their
/// difference in points (canonical − paraphrased), and how many outcomes agree; also per task.
pub fn paraphrase_drop(
    records: &[Record],
    episodes: &HashMap<String, Episode>,
    canonical: &[Record],
) -> Result<ParaphraseDrop> {
    let mut canon: HashMap<(usize, usize), (usize, usize)> = HashMap::new();
    for r in canonical.iter().filter(|r| !r.error) {
        if let Some(e) = episodes
            .get(&r.key)
            .filter(|e| e.suite == crate::Suite::LiberoGoal)
        {
            let c = canon.entry((e.task_id, e.init_state)).or_default();
            c.0 += r.success as usize;
            c.1 += 1;
        }
    }
    // per task: (n, paraphrased successes, canonical successes, agreeing outcomes)
    let mut by_task: BTreeMap<usize, [f64; 4]> = BTreeMap::new();
    for r in records.iter().filter(|r| !r.error) {
        let Some(e) = episodes
            .get(&r.key)
            .filter(|e| e.suite == crate::Suite::LiberoPara)
        else {
            continue;
        };
        let Some(&(cs, cn)) = canon.get(&(e.task_id, e.init_state)) else {
            continue;
        };
        let c = cs as f64 / cn as f64; // canonical success rate at this init state
        let t = by_task.entry(e.task_id).or_default();
        t[0] += 1.0;
        t[1] += r.success as u8 as f64;
        t[2] += c;
        t[3] += if (c >= 0.5) == r.success { 1.0 } else { 0.0 };
    }
    if by_task.is_empty() {
        return Err(Error::Invalid(
            "no LIBERO-Para episode has a canonical LIBERO-Goal result at its task and init state"
                .into(),
        ));
    }
    let summary = |v: [f64; 4]| ParaphraseDrop {
        n: v[0] as usize,
        canonical_sr: 100.0 * v[2] / v[0],
        paraphrased_sr: 100.0 * v[1] / v[0],
        drop: 100.0 * (v[2] - v[1]) / v[0],
        agreeing: v[3] as usize,
        by_task: None,
    };
    let mut total = [0.0; 4];
    for v in by_task.values() {
        for k in 0..4 {
            total[k] += v[k];
        }
    }
    Ok(ParaphraseDrop {
        by_task: Some(
            by_task
                .iter()
                .map(|(t, v)| (t.to_string(), summary(*v)))
                .collect(),
        ),
        ..summary(total)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Suite;

    fn ep(key: &str, suite: Suite, task_id: usize, init_state: usize) -> (String, Episode) {
        let e = Episode {
            key: key.into(),
            suite,
            axis: "act".into(),
            cell: "x".into(),
            task_id,
            instruction: "i".into(),
            init_state,
            fixture_episode: init_state,
            s_k: 1.0,
            s_t: 1.0,
            start: None,
        };
        (key.into(), e)
    }

    fn rec(key: &str, success: bool) -> Record {
        Record {
            key: key.into(),
            seed: Some(1),
            success,
            error: false,
        }
    }

    #[test]
    fn paraphrase_drop_compares_with_the_canonical_episode_of_the_same_init_state() {
        let idx: HashMap<String, Episode> = [
            ep("t0_init0", Suite::LiberoGoal, 0, 0),
            ep("t0_init1", Suite::LiberoGoal, 0, 1),
            ep("t1_init0", Suite::LiberoGoal, 1, 0),
            ep("p0a", Suite::LiberoPara, 0, 0),
            ep("p0b", Suite::LiberoPara, 0, 0),
            ep("p0c", Suite::LiberoPara, 0, 0),
            ep("p1a", Suite::LiberoPara, 1, 0),
            ep("p1b", Suite::LiberoPara, 1, 0),
            ep("p2a", Suite::LiberoPara, 2, 0),
        ]
        .into_iter()
        .collect();
        // canonical: task 0 succeeds at init 0 (fails at init 1, which no paraphrase uses),
        // task 1 fails at init 0; task 2 has no canonical result
        let canonical = [
            rec("t0_init0", true),
            rec("t0_init1", false),
            rec("t1_init0", false),
        ];
        let para = [
            rec("p0a", true),
            rec("p0b", false),
            rec("p0c", false),
            rec("p1a", false),
            rec("p1b", false),
            rec("p2a", true),
        ];
        let d = paraphrase_drop(&para, &idx, &canonical).unwrap();
        // 5 matched episodes: canonical 3/5, paraphrased 1/5, outcomes agree in p0a, p1a, p1b
        assert_eq!(d.n, 5);
        assert!((d.canonical_sr - 60.0).abs() < 1e-9);
        assert!((d.paraphrased_sr - 20.0).abs() < 1e-9);
        assert!((d.drop - 40.0).abs() < 1e-9);
        assert_eq!(d.agreeing, 3);
        let by_task = d.by_task.as_ref().unwrap();
        assert_eq!(by_task["1"].drop, 0.0);
        assert!(!by_task.contains_key("2"));
        assert!(paraphrase_drop(&para, &idx, &[]).is_err());
    }
}
