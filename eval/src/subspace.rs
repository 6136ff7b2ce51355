//! The wording subspace (docs/probes.md, "Wording subspace"): do a few directions of an
//! instruction-only feature point carry what a paraphrase changes in the action?
//!
//! At a feature point the policy declares ([`Policy::feature_points`]; ParaVLA: `text`, the
//! text encoder's token features), with f(s) an instruction's features mean-pooled over its
//! tokens, and tasks split into `folds` task-disjoint folds (task t is held out in fold t mod
//! folds; 5 folds: 8 tasks estimate, 2 are held out):
//!
//! ```text
//! δ = f(p) − f(canonical of p's task)          for every LIBERO-Para paraphrase p of the fold's
//!                                              estimation tasks
//! wording = the k leading eigenvectors of Σ δ δᵀ  (uncentred: the directions paraphrases move
//!                                              features along, largest mean square first)
//! random  = k Gaussian directions, orthonormalised (Gram-Schmidt), seeded per fold
//! task    = the span of the estimation tasks' canonical features around their mean
//!           (eigenvectors of their scatter above 1e−9 of the largest eigenvalue: rank ≤ 7)
//! removal: h ← h − Σ_j (u_j·h) u_j on every token of the held-out tasks' instructions
//! gap   = mean_n ‖c_n − p_n‖₂ / max(‖c_n‖₂, 1e−8)      raw chunks, both under the removal
//! shift = mean_n ‖c_n − c⁰_n‖₂ / max(‖c⁰_n‖₂, 1e−8)    c⁰: the canonical chunk without removal
//! left  = Σ‖δ − UUᵀδ‖² / Σ‖δ‖² over the held-out tasks' paraphrases (LIBERO-Para and the
//!         manual one): the share of the paraphrase feature shift the removal leaves
//! ```
//!
//! Cases: the held-out tasks' Goal-100 fixed observations (init states `inits`, noise seed 35),
//! each run with the canonical instruction (c) and the manual paraphrase (p).

use std::collections::HashMap;
use std::sync::Arc;

use nalgebra::{DMatrix, SymmetricEigen};
use policy::{Directions, Observation, Policy};
use serde::Serialize;
use sim::{Observer, Scene, World};

use crate::error::{Error, Result};
use crate::probe::{first_observation, goal100_instructions};

#[derive(Clone, Debug)]
pub struct SubspaceConfig {
    /// The feature point (empty: the policy's first).
    pub point: String,
    /// Wording (and random) directions.
    pub k: usize,
    pub folds: usize,
    pub inits: Vec<usize>,
    pub wait_steps: usize,
    /// The episode seed of every call (flow noise), step 0.
    pub seed: u64,
    /// Seed of the random directions.
    pub random_seed: u64,
    /// At most this many LIBERO-Para paraphrases per task enter (the first in the set's
    /// order); `None`: all.
    pub paraphrases_per_task: Option<usize>,
}

impl Default for SubspaceConfig {
    fn default() -> Self {
        SubspaceConfig {
            point: String::new(),
            k: 32,
            folds: 5,
            inits: (0..10).collect(),
            wait_steps: 10,
            seed: 35,
            random_seed: 1,
            paraphrases_per_task: None,
        }
    }
}

/// An instruction whose features were read: its task, and what it is to the probe.
#[derive(Clone, Debug, Serialize)]
pub struct FeatureRow {
    pub instruction: String,
    pub task: usize,
    /// `canonical`, `libero-para` or `manual` (the Goal-100 paraphrase).
    pub kind: &'static str,
}

/// One fold's directions (each of the point's width, orthonormal).
#[derive(Clone, Debug)]
pub struct Fold {
    pub held_out: Vec<usize>,
    /// Paraphrase pairs the wording directions were estimated from.
    pub pairs: usize,
    /// Share of Σ‖δ‖² along the wording directions (on the estimation pairs).
    pub explained: f64,
    pub wording: Vec<Vec<f64>>,
    pub random: Vec<Vec<f64>>,
    pub task: Vec<Vec<f64>>,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ConditionScores {
    /// `none`, `wording`, `random` or `task`.
    pub condition: String,
    /// Directions removed (per fold; the task subspace's rank can differ between folds).
    pub directions: Vec<usize>,
    pub n: usize,
    pub gap: f64,
    pub shift: f64,
    pub left: f64,
}

#[derive(Clone, Debug)]
pub struct Subspace {
    pub point: String,
    pub features: Vec<FeatureRow>,
    /// Row i: the features of `features[i]`.
    pub values: Vec<Vec<f64>>,
    pub folds: Vec<Fold>,
    pub scores: Vec<ConditionScores>,
}

pub const CONDITIONS: [&str; 4] = ["none", "wording", "random", "task"];

/// `probe subspace`'s figure: per removal condition, the action gap, the canonical shift and
/// the feature shift left.
pub fn subspace_svg(s: &Subspace) -> String {
    use crate::probe::{bars_svg, BarSeries, BLUE, GREY, RED};
    let conditions: Vec<String> = s.scores.iter().map(|c| c.condition.clone()).collect();
    let series = |name, colour, get: fn(&ConditionScores) -> f64| BarSeries {
        name,
        colour,
        values: s.scores.iter().map(get).collect(),
    };
    bars_svg(
        &format!("Wording subspace at {}", s.point),
        &conditions,
        &[
            series("action gap", RED, |c| c.gap),
            series("canonical shift", GREY, |c| c.shift),
            series("feature shift left", BLUE, |c| c.left),
        ],
    )
}

/// The k leading eigenvectors (largest eigenvalue first) of the symmetric `s` (d × d), and the
/// share of the trace they hold.
pub fn leading_eigenvectors(s: &DMatrix<f64>, k: usize) -> (Vec<Vec<f64>>, f64) {
    let e = SymmetricEigen::new(s.clone());
    let mut order: Vec<usize> = (0..e.eigenvalues.len()).collect();
    order.sort_by(|a, b| e.eigenvalues[*b].total_cmp(&e.eigenvalues[*a]));
    let trace: f64 = e.eigenvalues.iter().map(|v| v.max(0.0)).sum();
    let top: f64 = order
        .iter()
        .take(k)
        .map(|&i| e.eigenvalues[i].max(0.0))
        .sum();
    let vecs = order
        .iter()
        .take(k)
        .map(|&i| e.eigenvectors.column(i).iter().copied().collect())
        .collect();
    (vecs, if trace > 0.0 { top / trace } else { 0.0 })
}

/// Σ v vᵀ over rows.
fn second_moment(rows: &[Vec<f64>], d: usize) -> DMatrix<f64> {
    let mut s = DMatrix::<f64>::zeros(d, d);
    for v in rows {
        let x = nalgebra::DVector::from_column_slice(v);
        s += &x * x.transpose();
    }
    s
}

/// Gram-Schmidt (twice, for f64 orthogonality) over the rows; rows that vanish are dropped.
pub fn orthonormalise(rows: Vec<Vec<f64>>) -> Vec<Vec<f64>> {
    let mut out: Vec<Vec<f64>> = Vec::new();
    for mut v in rows {
        for _ in 0..2 {
            for u in &out {
                let dot: f64 = u.iter().zip(&v).map(|(a, b)| a * b).sum();
                for (x, a) in v.iter_mut().zip(u) {
                    *x -= dot * a;
                }
            }
        }
        let n = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        if n > 1e-12 {
            out.push(v.into_iter().map(|x| x / n).collect());
        }
    }
    out
}

/// `k` random unit directions of width `d`, orthonormal: SplitMix64 by (seed, fold, index)
/// through Box-Muller, so every machine draws the same ones.
pub fn random_directions(d: usize, k: usize, seed: u64, fold: usize) -> Vec<Vec<f64>> {
    let mix = |mut z: u64| {
        z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    };
    let unit = |c: u64| ((mix(c) >> 11) as f64 + 0.5) / (1u64 << 53) as f64;
    let base = mix(seed ^ mix(fold as u64 + 1));
    let rows = (0..k)
        .map(|j| {
            (0..d)
                .map(|i| {
                    let c = base.wrapping_add(((j * d + i) as u64) << 1);
                    let (u1, u2) = (unit(c), unit(c + 1));
                    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
                })
                .collect()
        })
        .collect();
    orthonormalise(rows)
}

/// v − Σ_j (u_j·v) u_j
fn sq(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum()
}

fn sub(a: &[f64], b: &[f64]) -> Vec<f64> {
    a.iter().zip(b).map(|(x, y)| x - y).collect()
}

/// Runs the probe; `progress(done, total)` after each case of each condition.
pub fn subspace(
    scene: &Scene,
    policy: &mut dyn Policy,
    cfg: &SubspaceConfig,
    mut progress: impl FnMut(usize, usize),
) -> Result<Subspace> {
    let declared = policy.feature_points();
    let point = if cfg.point.is_empty() {
        declared.first().cloned().ok_or_else(|| {
            Error::Invalid(format!(
                "{} declares no feature points (ParaVLA checkpoints do: text)",
                policy.id()
            ))
        })?
    } else if declared.contains(&cfg.point) {
        cfg.point.clone()
    } else {
        return Err(Error::Invalid(format!(
            "{}: no feature point `{}` (it has {})",
            policy.id(),
            cfg.point,
            if declared.is_empty() {
                "none".to_string()
            } else {
                declared.join(", ")
            }
        )));
    };
    if !(2..=10).contains(&cfg.folds) {
        return Err(Error::Invalid(format!(
            "{} folds: the 10 tasks split into 2 to 10 task-disjoint folds",
            cfg.folds
        )));
    }
    if cfg.k == 0 {
        return Err(Error::Invalid("k = 0 directions".into()));
    }
    let pid = policy.id();
    let pol_err = |e: policy::PolicyError| Error::Policy {
        policy: pid.clone(),
        message: e.to_string(),
    };

    // the instructions and their features
    let goal = goal100_instructions()?;
    let mut rows: Vec<FeatureRow> = Vec::new();
    for (t, g) in goal.iter().enumerate() {
        rows.push(FeatureRow {
            instruction: g.canonical.clone(),
            task: t,
            kind: "canonical",
        });
        rows.push(FeatureRow {
            instruction: g.paraphrase.clone(),
            task: t,
            kind: "manual",
        });
    }
    let mut per_task = [0usize; 10];
    let mut seen = std::collections::HashSet::new();
    for e in crate::episodes::libero_para()? {
        let t = e.task_id;
        if t >= 10
            || e.instruction == goal[t].canonical
            || cfg.paraphrases_per_task.is_some_and(|m| per_task[t] >= m)
            || !seen.insert((t, e.instruction.clone()))
        {
            continue;
        }
        per_task[t] += 1;
        rows.push(FeatureRow {
            instruction: e.instruction,
            task: t,
            kind: "libero-para",
        });
    }
    let texts: Vec<String> = rows.iter().map(|r| r.instruction.clone()).collect();
    let values = policy
        .instruction_features(&point, &texts)
        .map_err(pol_err)?;
    if values.len() != rows.len() {
        return Err(Error::Invalid(format!(
            "{} feature rows for {} instructions",
            values.len(),
            rows.len()
        )));
    }
    let d = values[0].len();
    if d == 0 || values.iter().any(|v| v.len() != d) {
        return Err(Error::Invalid(format!(
            "feature point `{point}`: rows of different or zero width"
        )));
    }
    let canonical_of = |t: usize| &values[2 * t];
    let deltas = |held: bool, fold: usize, kinds: &[&str]| -> Vec<Vec<f64>> {
        rows.iter()
            .zip(&values)
            .filter(|(r, _)| kinds.contains(&r.kind) && ((r.task % cfg.folds == fold) == held))
            .map(|(r, v)| sub(v, canonical_of(r.task)))
            .collect()
    };

    // the directions per fold
    let mut folds = Vec::with_capacity(cfg.folds);
    for f in 0..cfg.folds {
        let held_out: Vec<usize> = (0..10).filter(|t| t % cfg.folds == f).collect();
        let est = deltas(false, f, &["libero-para"]);
        if est.is_empty() {
            return Err(Error::Invalid(format!(
                "fold {f}: no LIBERO-Para paraphrase of an estimation task"
            )));
        }
        let (wording, explained) = leading_eigenvectors(&second_moment(&est, d), cfg.k.min(d));
        let train: Vec<&Vec<f64>> = (0..10)
            .filter(|t| t % cfg.folds != f)
            .map(canonical_of)
            .collect();
        let mean: Vec<f64> = (0..d)
            .map(|i| train.iter().map(|v| v[i]).sum::<f64>() / train.len() as f64)
            .collect();
        let centred: Vec<Vec<f64>> = train.iter().map(|v| sub(v, &mean)).collect();
        let e = SymmetricEigen::new(second_moment(&centred, d));
        let top = e.eigenvalues.iter().cloned().fold(0.0f64, f64::max);
        let mut task_idx: Vec<usize> = (0..d)
            .filter(|&i| e.eigenvalues[i] > 1e-9 * top && top > 0.0)
            .collect();
        task_idx.sort_by(|a, b| e.eigenvalues[*b].total_cmp(&e.eigenvalues[*a]));
        let task = orthonormalise(
            task_idx
                .iter()
                .map(|&i| e.eigenvectors.column(i).iter().copied().collect())
                .collect(),
        );
        folds.push(Fold {
            held_out,
            pairs: est.len(),
            explained,
            wording,
            random: random_directions(d, cfg.k.min(d), cfg.random_seed, f),
            task,
        });
    }

    // the held-out cases under each removal
    let mut world = World::new(scene, &scene.tasks[0])?;
    let mut observer = Observer::new(scene, policy.frame_size(), false)?;
    let total = CONDITIONS.len() * 10 * cfg.inits.len();
    let mut done = 0;
    // per condition: Σ gap, Σ shift, n, Σ‖left‖², Σ‖δ‖²
    let mut acc = vec![[0.0f64; 5]; CONDITIONS.len()];
    let mut sizes = vec![Vec::new(); CONDITIONS.len()];
    for (f, fold) in folds.iter().enumerate() {
        let mut observations = Vec::new();
        for &t in &fold.held_out {
            for &i in &cfg.inits {
                let (frames, state) =
                    first_observation(scene, &mut world, &mut observer, t, i, cfg.wait_steps)?;
                observations.push((t, frames, state));
            }
        }
        let held = deltas(true, f, &["libero-para", "manual"]);
        let mut plain: Vec<Vec<f64>> = Vec::new();
        for (ci, cond) in CONDITIONS.iter().enumerate() {
            let dirs: Vec<Vec<f64>> = match *cond {
                "none" => Vec::new(),
                "wording" => fold.wording.clone(),
                "random" => fold.random.clone(),
                _ => fold.task.clone(),
            };
            sizes[ci].push(dirs.len());
            let shared: Directions = Arc::new(dirs.clone());
            let mut map: HashMap<String, Directions> = HashMap::new();
            if !dirs.is_empty() {
                for &t in &fold.held_out {
                    map.insert(goal[t].canonical.clone(), shared.clone());
                    map.insert(goal[t].paraphrase.clone(), shared.clone());
                }
            }
            policy.set_removal(&point, map).map_err(pol_err)?;
            for (n, (t, frames, state)) in observations.iter().enumerate() {
                let obs = |text: &str, env| Observation {
                    env,
                    episode_seed: cfg.seed,
                    step: 0,
                    task_id: *t,
                    instruction: text.to_string(),
                    state: *state,
                    frames: frames.clone(),
                    privileged: None,
                };
                let out = policy
                    .raw_chunks(&[obs(&goal[*t].canonical, 0), obs(&goal[*t].paraphrase, 1)])
                    .map_err(pol_err)?;
                if out.len() != 2 {
                    return Err(Error::Invalid(format!(
                        "{} chunks for 2 observations",
                        out.len()
                    )));
                }
                let mut o = out
                    .into_iter()
                    .map(|c| c.into_iter().flatten().collect::<Vec<f64>>());
                let (c, p) = (o.next().unwrap(), o.next().unwrap());
                let gap = sq(&sub(&c, &p)).sqrt() / sq(&c).sqrt().max(1e-8);
                if ci == 0 {
                    plain.push(c.clone());
                }
                let c0 = &plain[n];
                let shift = sq(&sub(&c, c0)).sqrt() / sq(c0).sqrt().max(1e-8);
                acc[ci][0] += gap;
                acc[ci][1] += shift;
                acc[ci][2] += 1.0;
                done += 1;
                progress(done, total);
            }
            for dlt in &held {
                let mut left = dlt.clone();
                policy::remove_directions(&mut left, &dirs);
                acc[ci][3] += sq(&left);
                acc[ci][4] += sq(dlt);
            }
        }
    }
    policy
        .set_removal(&point, HashMap::new())
        .map_err(pol_err)?;
    let scores = CONDITIONS
        .iter()
        .zip(acc)
        .zip(sizes)
        .map(|((c, a), directions)| ConditionScores {
            condition: c.to_string(),
            directions,
            n: a[2] as usize,
            gap: a[0] / a[2].max(1.0),
            shift: a[1] / a[2].max(1.0),
            left: if a[4] > 0.0 { a[3] / a[4] } else { f64::NAN },
        })
        .collect();
    Ok(Subspace {
        point,
        features: rows,
        values,
        folds,
        scores,
    })
}

/// The features and every fold's directions as F64 safetensors (docs/probes.md): `features`
/// (n, d), `feature_task` (n) and `feature_kind` (n: 0 canonical, 1 manual paraphrase, 2
/// LIBERO-Para) I64, and per fold f `fold<f>.wording`, `fold<f>.random`, `fold<f>.task`
/// (rows: directions) and `fold<f>.held_out` I64, so the estimation can be recomputed.
pub fn write_directions(
    path: &std::path::Path,
    s: &Subspace,
    meta: HashMap<String, String>,
) -> Result<()> {
    use safetensors::tensor::TensorView;
    use safetensors::Dtype;
    let d = s.values.first().map_or(0, |v| v.len());
    let f64s = |rows: &[Vec<f64>]| -> Vec<u8> {
        rows.iter()
            .flat_map(|r| r.iter().flat_map(|x| x.to_le_bytes()))
            .collect()
    };
    let i64s = |v: &[i64]| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
    let kind = |k: &str| match k {
        "canonical" => 0i64,
        "manual" => 1,
        _ => 2,
    };
    let mut data: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = vec![
        (
            "features".into(),
            Dtype::F64,
            vec![s.values.len(), d],
            f64s(&s.values),
        ),
        (
            "feature_task".into(),
            Dtype::I64,
            vec![s.features.len()],
            i64s(&s.features.iter().map(|r| r.task as i64).collect::<Vec<_>>()),
        ),
        (
            "feature_kind".into(),
            Dtype::I64,
            vec![s.features.len()],
            i64s(&s.features.iter().map(|r| kind(r.kind)).collect::<Vec<_>>()),
        ),
    ];
    for (f, fold) in s.folds.iter().enumerate() {
        for (name, rows) in [
            ("wording", &fold.wording),
            ("random", &fold.random),
            ("task", &fold.task),
        ] {
            data.push((
                format!("fold{f}.{name}"),
                Dtype::F64,
                vec![rows.len(), d],
                f64s(rows),
            ));
        }
        data.push((
            format!("fold{f}.held_out"),
            Dtype::I64,
            vec![fold.held_out.len()],
            i64s(&fold.held_out.iter().map(|&t| t as i64).collect::<Vec<_>>()),
        ));
    }
    let views = data
        .iter()
        .map(|(n, dt, shape, bytes)| {
            TensorView::new(*dt, shape.clone(), bytes)
                .map(|v| (n.as_str(), v))
                .map_err(|e| Error::Invalid(format!("{n}: {e}")))
        })
        .collect::<Result<Vec<_>>>()?;
    safetensors::serialize_to_file(views, Some(meta), path)
        .map_err(|e| Error::Invalid(format!("writing {}: {e}", path.display())))
}

/// One fold of a written subspace run, as closed-loop evaluation reads it back.
#[derive(Clone, Debug)]
pub struct RemovalFold {
    pub held_out: Vec<usize>,
    pub directions: Directions,
}

/// The feature point and, per fold, the held-out tasks and the `kind` directions (`wording`,
/// `random` or `task`) of a `probe subspace` output folder.
pub fn read_removal(dir: &std::path::Path, kind: &str) -> Result<(String, Vec<RemovalFold>)> {
    if !["wording", "random", "task"].contains(&kind) {
        return Err(Error::Invalid(format!(
            "removal `{kind}`: wording, random or task"
        )));
    }
    let json_path = dir.join("subspace.json");
    let report: serde_json::Value = serde_json::from_slice(
        &std::fs::read(&json_path)
            .map_err(|e| Error::Invalid(format!("{}: {e}", json_path.display())))?,
    )
    .map_err(|e| Error::Invalid(format!("{}: {e}", json_path.display())))?;
    let point = report["point"]
        .as_str()
        .ok_or_else(|| Error::Invalid(format!("{}: no `point`", json_path.display())))?
        .to_string();
    let st_path = dir.join("directions.safetensors");
    let bytes = std::fs::read(&st_path)
        .map_err(|e| Error::Invalid(format!("{}: {e}", st_path.display())))?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| Error::Invalid(format!("{}: {e}", st_path.display())))?;
    let tensor = |name: &str| {
        st.tensor(name)
            .map_err(|e| Error::Invalid(format!("{}: tensor {name}: {e}", st_path.display())))
    };
    let mut folds = Vec::new();
    for f in 0.. {
        let held = format!("fold{f}.held_out");
        if st.tensor(&held).is_err() {
            break;
        }
        let h = tensor(&held)?;
        let held_out = h
            .data()
            .chunks_exact(8)
            .map(|c| i64::from_le_bytes(c.try_into().unwrap()) as usize)
            .collect();
        let name = format!("fold{f}.{kind}");
        let t = tensor(&name)?;
        let shape = t.shape().to_vec();
        if t.dtype() != safetensors::Dtype::F64 || shape.len() != 2 {
            return Err(Error::Invalid(format!(
                "{}: {name} is {:?} {shape:?}, expected F64 (directions, width)",
                st_path.display(),
                t.dtype()
            )));
        }
        let vals: Vec<f64> = t
            .data()
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
            .collect();
        let rows = if shape[1] == 0 {
            Vec::new()
        } else {
            vals.chunks_exact(shape[1]).map(|r| r.to_vec()).collect()
        };
        folds.push(RemovalFold {
            held_out,
            directions: Arc::new(rows),
        });
    }
    if folds.is_empty() {
        return Err(Error::Invalid(format!(
            "{}: no folds (fold0.held_out)",
            st_path.display()
        )));
    }
    Ok((point, folds))
}

/// Each episode's instruction → the directions of the fold where its task is held out (so no
/// episode is under directions estimated from its own task). An instruction shared by tasks of
/// different folds is refused.
pub fn removal_map<'a>(
    folds: &[RemovalFold],
    episodes: impl IntoIterator<Item = (usize, &'a str)>,
) -> Result<HashMap<String, Directions>> {
    let mut map: HashMap<String, (usize, Directions)> = HashMap::new();
    for (task, text) in episodes {
        let f = folds
            .iter()
            .position(|f| f.held_out.contains(&task))
            .ok_or_else(|| Error::Invalid(format!("task {task} is held out in no fold")))?;
        if let Some((g, _)) = map.get(text) {
            if *g != f {
                return Err(Error::Invalid(format!(
                    "`{text}` is an instruction of tasks held out in folds {g} and {f}"
                )));
            }
            continue;
        }
        map.insert(text.to_string(), (f, folds[f].directions.clone()));
    }
    Ok(map.into_iter().map(|(k, (_, d))| (k, d)).collect())
}
