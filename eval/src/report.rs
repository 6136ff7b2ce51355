//! Reports over result files: SR, Wilson intervals, PRIDE at several α (unrounded and with the
//! official 1-decimal rounding), a task-stratified bootstrap, per-axis and per-task breakdowns,
//! the exact McNemar test against a baseline, Markdown and SVG plots.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use serde_json::{json, Map, Value};

use crate::episodes::Episode;
use crate::error::{file_err, Error, Result};
use crate::metrics::{self, Outcome};

/// One finished episode read from a results file.
#[derive(Clone, Debug, PartialEq)]
pub struct Record {
    pub key: String,
    /// Per-episode seed; CSV files carry none.
    pub seed: Option<u64>,
    pub success: bool,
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
            });
        }
    }
    Ok(out)
}

/// Pools records of several files; identical duplicates (shards written twice) collapse, a
/// (key, seed) with two different outcomes is an error.
pub fn pool(files: &[(String, Vec<Record>)]) -> Result<Vec<Record>> {
    let mut seen: HashMap<(String, Option<u64>), (bool, String)> = HashMap::new();
    let mut out = Vec::new();
    for (file, recs) in files {
        for r in recs {
            match seen.get(&(r.key.clone(), r.seed)) {
                Some((s, _)) if *s == r.success => {}
                Some((_, other)) => {
                    return Err(Error::Invalid(format!(
                        "episode {} (seed {:?}) has different outcomes in {other} and {file}",
                        r.key, r.seed
                    )))
                }
                None => {
                    seen.insert((r.key.clone(), r.seed), (r.success, file.clone()));
                    out.push(r.clone());
                }
            }
        }
    }
    Ok(out)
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

/// Each record's outcome with its episode's axis and cell.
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

fn group(o: &[Outcome], alphas: &[f64]) -> Value {
    let s = o.iter().filter(|x| x.success).count();
    let (lo, hi) = metrics::wilson95(s, o.len());
    let mut pride = Map::new();
    for &a in alphas {
        if let Some(v) = metrics::pride(o, a) {
            pride.insert(
                alpha_key(a),
                json!({"value": v, "rounded": metrics::round1(v)}),
            );
        }
    }
    json!({
        "n": o.len(), "successes": s, "sr": metrics::success_rate(o), "sr_rounded": metrics::round1(metrics::success_rate(o)),
        "wilson95": [lo, hi], "pride": if pride.is_empty() { Value::Null } else { Value::Object(pride) },
    })
}

/// The report as JSON (field names of the evaluation issue; percentages 0-100).
pub fn build(
    records: &[Record],
    episodes: &HashMap<String, Episode>,
    baseline: Option<&[Record]>,
    opts: &ReportOptions,
) -> Result<Value> {
    if records.is_empty() {
        return Err(Error::Invalid("no episodes in the results".into()));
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
    let mut v = group(&all, &alphas);
    let boot = metrics::bootstrap95(&all, opts.bootstrap_draws, opts.bootstrap_seed, |s| {
        Some(metrics::success_rate(s))
    });
    v["bootstrap95"] = boot.map(|(a, b)| json!([a, b])).unwrap_or(Value::Null);
    let pboot = metrics::bootstrap95(&all, opts.bootstrap_draws, opts.bootstrap_seed, |s| {
        metrics::pride(s, 0.5)
    });
    v["pride_bootstrap95"] = pboot.map(|(a, b)| json!([a, b])).unwrap_or(Value::Null);
    let mut by_axis = Map::new();
    let mut axes: Vec<String> = oa.iter().map(|(_, a, _)| a.clone()).collect();
    axes.sort();
    axes.dedup();
    for ax in axes {
        let g: Vec<Outcome> = oa
            .iter()
            .filter(|(_, a, _)| *a == ax)
            .map(|(o, _, _)| o.clone())
            .collect();
        by_axis.insert(ax, group(&g, &alphas));
    }
    v["by_axis"] = Value::Object(by_axis);
    let mut by_cell = BTreeMap::new();
    for (o, _, cell) in oa.iter().cloned() {
        by_cell.entry(cell).or_insert_with(Vec::new).push(o);
    }
    v["by_cell"] = json!(by_cell
        .iter()
        .map(|(k, g)| (k.clone(), group(g, &alphas)))
        .collect::<BTreeMap<_, _>>());
    let mut by_task = BTreeMap::new();
    for t in 0..10 {
        let g: Vec<Outcome> = all.iter().filter(|o| o.task_id == t).cloned().collect();
        if !g.is_empty() {
            by_task.insert(t.to_string(), group(&g, &alphas));
        }
    }
    v["by_task"] = json!(by_task);
    v["alpha_sweep"] = json!(metrics::alpha_sweep(&all)
        .into_iter()
        .map(|(a, p)| json!([a, p]))
        .collect::<Vec<_>>());
    if let Some(base) = baseline {
        let idx: HashMap<(&str, Option<u64>), bool> = base
            .iter()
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
        v["mcnemar"] = json!({"b": b, "c": c, "p": metrics::mcnemar_exact(b, c), "pairs": n});
        v["sr_diff"] = json!(100.0 * (s_this as f64 - s_base as f64) / n as f64);
    }
    Ok(v)
}

fn pct(v: &Value) -> String {
    v.as_f64()
        .map(|x| format!("{x:.1}"))
        .unwrap_or_else(|| "–".into())
}

/// A Markdown summary of [`build`]'s JSON.
pub fn markdown(v: &Value) -> String {
    let mut s = String::new();
    let p = |g: &Value| pct(&g["pride"]["0.5"]["value"]);
    s.push_str(
        "| group | n | successes | SR | Wilson 95% | PRIDE(0.5) |\n|---|---|---|---|---|---|\n",
    );
    let row = |name: &str, g: &Value| {
        format!(
            "| {name} | {} | {} | {} | [{}, {}] | {} |\n",
            g["n"],
            g["successes"],
            pct(&g["sr"]),
            pct(&g["wilson95"][0]),
            pct(&g["wilson95"][1]),
            p(g)
        )
    };
    s.push_str(&row("all", v));
    if let Some(m) = v["by_axis"].as_object() {
        for (k, g) in m {
            s.push_str(&row(k, g));
        }
    }
    if let Some(m) = v["by_task"].as_object() {
        for (k, g) in m {
            s.push_str(&row(&format!("task {k}"), g));
        }
    }
    if let Some(b) = v["bootstrap95"].as_array() {
        s.push_str(&format!(
            "\nTask-stratified bootstrap 95% of SR: [{}, {}]\n",
            pct(&b[0]),
            pct(&b[1])
        ));
    }
    if v["paraphrase_drop"].is_object() {
        let d = &v["paraphrase_drop"];
        s.push_str(&format!(
            "\nParaphrase drop vs the canonical episode of the same task and init state ({} episodes): canonical {}, paraphrased {}, drop {} points; outcomes agree in {}\n",
            d["n"],
            pct(&d["canonical_sr"]),
            pct(&d["paraphrased_sr"]),
            pct(&d["drop"]),
            d["agreeing"]
        ));
    }
    if v["mcnemar"].is_object() {
        let m = &v["mcnemar"];
        s.push_str(&format!(
            "\nvs baseline: SR diff {} points over {} pairs; McNemar b = {}, c = {}, p = {:.4}\n",
            pct(&v["sr_diff"]),
            m["pairs"],
            m["b"],
            m["c"],
            m["p"].as_f64().unwrap_or(f64::NAN)
        ));
    }
    s
}

/// The paraphrase drop: each LIBERO-Para episode against the canonical LIBERO-Goal episode of
/// the same task and init state (from `canonical` results). Returns, over the paraphrase
/// episodes that have a canonical counterpart, the canonical SR, the paraphrased SR, their
/// difference in points (canonical − paraphrased), and how many outcomes agree; also per task.
pub fn paraphrase_drop(
    records: &[Record],
    episodes: &HashMap<String, Episode>,
    canonical: &[Record],
) -> Result<Value> {
    let mut canon: HashMap<(usize, usize), (usize, usize)> = HashMap::new();
    for r in canonical {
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
    for r in records {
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
    let summary = |v: [f64; 4]| {
        json!({
            "n": v[0] as usize,
            "canonical_sr": 100.0 * v[2] / v[0],
            "paraphrased_sr": 100.0 * v[1] / v[0],
            "drop": 100.0 * (v[2] - v[1]) / v[0],
            "agreeing": v[3] as usize,
        })
    };
    let mut total = [0.0; 4];
    let mut per = serde_json::Map::new();
    for (t, v) in &by_task {
        for k in 0..4 {
            total[k] += v[k];
        }
        per.insert(t.to_string(), summary(*v));
    }
    let mut out = summary(total);
    out["by_task"] = Value::Object(per);
    Ok(out)
}

/// SVG plots: success rate per axis, and PRIDE against α.
pub fn svg_plots(v: &Value) -> (String, String) {
    let (w, h, pad) = (480.0, 300.0, 40.0);
    let mut bars = format!("<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" font-family=\"sans-serif\" font-size=\"12\">\n<text x=\"{pad}\" y=\"20\">Success rate per axis (%)</text>\n");
    let groups: Vec<(String, f64)> = v["by_axis"]
        .as_object()
        .map(|m| {
            m.iter()
                .map(|(k, g)| (k.clone(), g["sr"].as_f64().unwrap_or(0.0)))
                .collect()
        })
        .unwrap_or_default();
    let bw = (w - 2.0 * pad) / groups.len().max(1) as f64;
    for (i, (k, sr)) in groups.iter().enumerate() {
        let bh = (h - 2.0 * pad) * sr / 100.0;
        let x = pad + i as f64 * bw + bw * 0.15;
        bars.push_str(&format!("<rect x=\"{x:.1}\" y=\"{:.1}\" width=\"{:.1}\" height=\"{bh:.1}\" fill=\"#4a78b5\"/>\n<text x=\"{x:.1}\" y=\"{:.1}\">{k} {sr:.1}</text>\n", h - pad - bh, bw * 0.7, h - pad + 15.0));
    }
    bars.push_str("</svg>\n");
    let mut line = format!("<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" font-family=\"sans-serif\" font-size=\"12\">\n<text x=\"{pad}\" y=\"20\">PRIDE against α (%)</text>\n<polyline fill=\"none\" stroke=\"#b54a4a\" stroke-width=\"2\" points=\"");
    if let Some(sweep) = v["alpha_sweep"].as_array() {
        for p in sweep {
            if let (Some(a), Some(val)) = (p[0].as_f64(), p[1].as_f64()) {
                line.push_str(&format!(
                    "{:.1},{:.1} ",
                    pad + a * (w - 2.0 * pad),
                    h - pad - (h - 2.0 * pad) * val / 100.0
                ));
            }
        }
    }
    line.push_str(&format!("\"/>\n<text x=\"{pad}\" y=\"{}\">α = 0</text><text x=\"{}\" y=\"{}\">α = 1</text>\n</svg>\n", h - pad + 15.0, w - pad - 30.0, h - pad + 15.0));
    (bars, line)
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
        };
        (key.into(), e)
    }

    fn rec(key: &str, success: bool) -> Record {
        Record {
            key: key.into(),
            seed: Some(1),
            success,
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
        assert_eq!(d["n"], 5);
        assert!((d["canonical_sr"].as_f64().unwrap() - 60.0).abs() < 1e-9);
        assert!((d["paraphrased_sr"].as_f64().unwrap() - 20.0).abs() < 1e-9);
        assert!((d["drop"].as_f64().unwrap() - 40.0).abs() < 1e-9);
        assert_eq!(d["agreeing"], 3);
        assert_eq!(d["by_task"]["1"]["drop"].as_f64().unwrap(), 0.0);
        assert!(d["by_task"].get("2").is_none());
        assert!(paraphrase_drop(&para, &idx, &[]).is_err());
    }
}
