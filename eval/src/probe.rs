//! The seed's fixed-observation audit (docs/probes.md): does a policy's action still identify
//! the task when the instruction is paraphrased?
//!
//! Goal-100: 10 tasks × official init states 0–9, each observed as the policy first sees it
//! (after the wait steps), run with the canonical instruction of every task, the task's manual
//! paraphrase and the cyclic wrong task, the flow noise fixed. With a flattened chunk `a` and a
//! mean action `μ` from a separate canonical corpus:
//!
//! ```text
//! ā = (a − μ) / max(‖a − μ‖₂, 1e−8)         D(a, b) = ‖ā − b̄‖₂
//! Retrieval@1 = mean_n 1[argmin_j D(p_n, c_{n,j}) = y_n]            (chance 1/K)
//! Δpara = mean_n D(c_{n,y_n}, p_n)     Δwrong = mean_n D(c_{n,y_n}, w_n)
//! R = (Δwrong − Δpara) / (Δwrong + Δpara)     ratio = Δwrong / Δpara
//! gap = mean_n ‖c_{n,y_n} − p_n‖₂ / max(‖c_{n,y_n}‖₂, 1e−8)         (raw chunks)
//! recovery = 1 − d(patched, c) / d(p, c),  d(x, y) = mean_n ‖x_n − y_n‖₂   (raw chunks)
//! ```

use std::collections::HashMap;
use std::path::Path;

use policy::{Frames, Observation, Policy};
use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};
use serde::Serialize;
use sim::{Observer, Scene, World, WAIT_ACTION};

use crate::error::{Error, Result};

/// The audit's arrays, flattened row-major (the `probe score` file, docs/probes.md).
#[derive(Clone, Debug, PartialEq)]
pub struct AuditArrays {
    /// Cases (observations), candidate tasks, chunk length, action dim.
    pub m: usize,
    pub k: usize,
    pub c: usize,
    pub a: usize,
    /// (M, K, C, A): case n run with the canonical instruction of task j.
    pub canonical: Vec<f64>,
    /// (M, C, A): with the manual paraphrase of its own task.
    pub paraphrase: Vec<f64>,
    /// (M, C, A): with the canonical instruction of the cyclic wrong task.
    pub wrong: Vec<f64>,
    /// (M,): the case's own task, an index into K.
    pub label: Vec<usize>,
    /// (C, A): the canonical corpus' mean chunk.
    pub mean: Vec<f64>,
    /// (M, C, A): the paraphrase run with a patch applied, when probed.
    pub patched: Option<Vec<f64>>,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Scores {
    pub n: usize,
    pub retrieval_at_1: f64,
    #[serde(rename = "R")]
    pub r: f64,
    pub delta_para: f64,
    pub delta_wrong: f64,
    pub ratio: f64,
    pub gap: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub recovery: Option<f64>,
}

fn norm(v: impl Iterator<Item = f64>) -> f64 {
    v.map(|x| x * x).sum::<f64>().sqrt()
}

/// ā: centred by μ and scaled to unit length (a zero vector stays zero).
fn centred_unit(a: &[f64], mean: &[f64]) -> Vec<f64> {
    let d: Vec<f64> = a.iter().zip(mean).map(|(x, m)| x - m).collect();
    let n = norm(d.iter().copied()).max(1e-8);
    d.into_iter().map(|x| x / n).collect()
}

fn dist(a: &[f64], b: &[f64]) -> f64 {
    norm(a.iter().zip(b).map(|(x, y)| x - y))
}

/// The audit metrics of `x` (docs/probes.md).
pub fn score(x: &AuditArrays) -> Result<Scores> {
    let per = x.c * x.a;
    let bad = |m: String| Error::Invalid(format!("probe arrays: {m}"));
    if x.m == 0 || x.k == 0 || per == 0 {
        return Err(bad("no cases".into()));
    }
    let want = [
        ("canonical", x.canonical.len(), x.m * x.k * per),
        ("paraphrase", x.paraphrase.len(), x.m * per),
        ("wrong", x.wrong.len(), x.m * per),
        ("label", x.label.len(), x.m),
        ("mean", x.mean.len(), per),
        (
            "patched",
            x.patched.as_ref().map_or(x.m * per, Vec::len),
            x.m * per,
        ),
    ];
    for (name, got, n) in want {
        if got != n {
            return Err(bad(format!("`{name}` has {got} values, expected {n}")));
        }
    }
    if let Some(l) = x.label.iter().find(|&&l| l >= x.k) {
        return Err(bad(format!("label {l} is not below K = {}", x.k)));
    }
    let row = |v: &'_ [f64], n: usize| -> Vec<f64> { v[n * per..(n + 1) * per].to_vec() };
    let (mut hits, mut dp, mut dw, mut gap) = (0usize, 0.0, 0.0, 0.0);
    let (mut d_patch, mut d_para) = (0.0, 0.0);
    for n in 0..x.m {
        let y = x.label[n];
        let cands: Vec<Vec<f64>> = (0..x.k).map(|j| row(&x.canonical, n * x.k + j)).collect();
        let p = row(&x.paraphrase, n);
        let w = row(&x.wrong, n);
        let pu = centred_unit(&p, &x.mean);
        let cu: Vec<Vec<f64>> = cands.iter().map(|c| centred_unit(c, &x.mean)).collect();
        // argmin, the first of equals
        let best = (0..x.k)
            .min_by(|&i, &j| dist(&pu, &cu[i]).total_cmp(&dist(&pu, &cu[j])))
            .unwrap();
        hits += (best == y) as usize;
        dp += dist(&cu[y], &pu);
        dw += dist(&cu[y], &centred_unit(&w, &x.mean));
        let c = &cands[y];
        gap += dist(c, &p) / norm(c.iter().copied()).max(1e-8);
        if let Some(pt) = &x.patched {
            d_patch += dist(&row(pt, n), c);
            d_para += dist(&p, c);
        }
    }
    let m = x.m as f64;
    let (dp, dw) = (dp / m, dw / m);
    Ok(Scores {
        n: x.m,
        retrieval_at_1: hits as f64 / m,
        r: (dw - dp) / (dw + dp),
        delta_para: dp,
        delta_wrong: dw,
        ratio: dw / dp,
        gap: gap / m,
        recovery: x.patched.as_ref().map(|_| 1.0 - d_patch / d_para),
    })
}

fn f64_tensor(st: &SafeTensors, file: &str, name: &str, shape: &[usize]) -> Result<Vec<f64>> {
    let err = |m: String| Error::Invalid(format!("{file}: tensor `{name}` {m}"));
    let t = st.tensor(name).map_err(|_| err("is missing".into()))?;
    if t.shape() != shape {
        return Err(err(format!("is {:?}, expected {shape:?}", t.shape())));
    }
    Ok(match t.dtype() {
        Dtype::F64 => bytemuck::pod_collect_to_vec::<u8, f64>(t.data()),
        Dtype::F32 => bytemuck::pod_collect_to_vec::<u8, f32>(t.data())
            .into_iter()
            .map(f64::from)
            .collect(),
        d => return Err(err(format!("is {d:?}, expected F32 or F64"))),
    })
}

/// Reads the `probe score` file: `canonical` (M, K, C, A), `paraphrase` and `wrong` (M, C, A),
/// `label` (M) I64, `mean` (C, A), optional `patched` (M, C, A); F32 or F64.
pub fn read_arrays(path: &Path) -> Result<AuditArrays> {
    let file = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|e| Error::Invalid(format!("reading {file}: {e}")))?;
    let st = SafeTensors::deserialize(&bytes)
        .map_err(|e| Error::Invalid(format!("{file}: not a safetensors file ({e})")))?;
    let shape = |name: &str, rank: usize| -> Result<Vec<usize>> {
        let t = st
            .tensor(name)
            .map_err(|_| Error::Invalid(format!("{file}: tensor `{name}` is missing")))?;
        if t.shape().len() != rank {
            return Err(Error::Invalid(format!(
                "{file}: tensor `{name}` is {:?}, expected rank {rank}",
                t.shape()
            )));
        }
        Ok(t.shape().to_vec())
    };
    let cs = shape("canonical", 4)?;
    let (m, k, c, a) = (cs[0], cs[1], cs[2], cs[3]);
    let lt = st
        .tensor("label")
        .map_err(|_| Error::Invalid(format!("{file}: tensor `label` is missing")))?;
    if lt.dtype() != Dtype::I64 || lt.shape() != [m] {
        return Err(Error::Invalid(format!(
            "{file}: tensor `label` is {:?} {:?}, expected I64 [{m}]",
            lt.dtype(),
            lt.shape()
        )));
    }
    let label = bytemuck::pod_collect_to_vec::<u8, i64>(lt.data())
        .into_iter()
        .map(|l| {
            usize::try_from(l)
                .map_err(|_| Error::Invalid(format!("{file}: tensor `label` holds {l}")))
        })
        .collect::<Result<Vec<usize>>>()?;
    let patched = match st.tensor("patched") {
        Ok(_) => Some(f64_tensor(&st, &file, "patched", &[m, c, a])?),
        Err(_) => None,
    };
    Ok(AuditArrays {
        m,
        k,
        c,
        a,
        canonical: f64_tensor(&st, &file, "canonical", &[m, k, c, a])?,
        paraphrase: f64_tensor(&st, &file, "paraphrase", &[m, c, a])?,
        wrong: f64_tensor(&st, &file, "wrong", &[m, c, a])?,
        label,
        mean: f64_tensor(&st, &file, "mean", &[c, a])?,
        patched,
    })
}

/// Writes the arrays as F64 (the layout [`read_arrays`] reads), with `meta` as metadata.
pub fn write_arrays(path: &Path, x: &AuditArrays, meta: HashMap<String, String>) -> Result<()> {
    let b = |v: &[f64]| bytemuck::cast_slice::<f64, u8>(v).to_vec();
    let label: Vec<i64> = x.label.iter().map(|&l| l as i64).collect();
    let mut data: Vec<(&str, Dtype, Vec<usize>, Vec<u8>)> = vec![
        (
            "canonical",
            Dtype::F64,
            vec![x.m, x.k, x.c, x.a],
            b(&x.canonical),
        ),
        (
            "paraphrase",
            Dtype::F64,
            vec![x.m, x.c, x.a],
            b(&x.paraphrase),
        ),
        ("wrong", Dtype::F64, vec![x.m, x.c, x.a], b(&x.wrong)),
        (
            "label",
            Dtype::I64,
            vec![x.m],
            bytemuck::cast_slice(&label).to_vec(),
        ),
        ("mean", Dtype::F64, vec![x.c, x.a], b(&x.mean)),
    ];
    if let Some(p) = &x.patched {
        data.push(("patched", Dtype::F64, vec![x.m, x.c, x.a], b(p)));
    }
    let views: Vec<(&str, TensorView)> = data
        .iter()
        .map(|(n, d, s, bytes)| (*n, TensorView::new(*d, s.clone(), bytes).unwrap()))
        .collect();
    safetensors::serialize_to_file(views, Some(meta), path)
        .map_err(|e| Error::Invalid(format!("writing {}: {e}", path.display())))
}

/// One audit case's instructions: the task's canonical instruction, its manual paraphrase and
/// the cyclic wrong task's canonical instruction (Goal-100, `eval/data/goal100.csv`).
#[derive(Clone, Debug)]
pub struct TaskInstructions {
    pub canonical: String,
    pub paraphrase: String,
    pub wrong: String,
}

/// The Goal-100 instructions per LIBERO-Goal task id (from the built-in set).
pub fn goal100_instructions() -> Result<Vec<TaskInstructions>> {
    let mut by_task: Vec<[Option<String>; 3]> = vec![Default::default(); 10];
    for (i, line) in crate::episodes::GOAL100.lines().enumerate().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        let (task, axis, text) = (f[0].parse::<usize>(), f[3], f[2]);
        let task = task.map_err(|_| Error::Invalid(format!("goal100 line {}", i + 1)))?;
        let slot = match axis {
            "canonical" => 0,
            "paraphrase" => 1,
            "wrong_task" => 2,
            _ => continue,
        };
        by_task[task][slot].get_or_insert_with(|| text.to_string());
    }
    by_task
        .into_iter()
        .enumerate()
        .map(|(t, [c, p, w])| match (c, p, w) {
            (Some(canonical), Some(paraphrase), Some(wrong)) => Ok(TaskInstructions {
                canonical,
                paraphrase,
                wrong,
            }),
            _ => Err(Error::Invalid(format!(
                "goal100 lacks a condition of task {t}"
            ))),
        })
        .collect()
}

#[derive(Clone, Debug)]
pub struct AuditConfig {
    /// Init states whose observations are the test cases (Goal-100: 0–9).
    pub inits: Vec<usize>,
    /// Init states of the canonical corpus the mean chunk comes from (disjoint from `inits`).
    pub mean_inits: Vec<usize>,
    pub wait_steps: usize,
    /// The episode seed of every call (the flow noise; the seed uses 35), step 0.
    pub seed: u64,
}

impl Default for AuditConfig {
    fn default() -> Self {
        AuditConfig {
            inits: (0..10).collect(),
            mean_inits: (10..20).collect(),
            wait_steps: 10,
            seed: 35,
        }
    }
}

/// The first observation of episode (task, init state; fixture episode = init state, as in
/// LIBERO-Goal) as the evaluator shows it: after the wait steps, frames at observation time.
pub(crate) fn first_observation(
    scene: &Scene,
    world: &mut World,
    observer: &mut Observer,
    task_id: usize,
    init: usize,
    wait_steps: usize,
) -> Result<(Option<Frames>, [f64; 8])> {
    let st = scene
        .episode_start(task_id, init, init)
        .map_err(|e| Error::Invalid(format!("task {task_id} init {init}: {e}")))?;
    let mut last = world.reset(scene, st.task, st.state, st.fixtures)?;
    for k in 0..wait_steps {
        if k + 1 == wait_steps {
            observer.before_step(world);
        }
        last = world.step(&WAIT_ACTION);
    }
    let seen = observer.observe(world, st.task, last.obs)?;
    Ok((
        seen.frames.map(|f| Frames {
            size: f.size,
            agentview: f.agentview,
            wrist: f.wrist,
        }),
        seen.state,
    ))
}

/// Records the first chunk length and refuses another.
fn same_len(chunk_len: &mut Option<usize>, c: &[f64]) -> Result<()> {
    match *chunk_len {
        None => {
            *chunk_len = Some(c.len());
            Ok(())
        }
        Some(n) if n == c.len() => Ok(()),
        Some(n) => Err(Error::Invalid(format!(
            "the policy returned chunks of {} and {} actions (the audit needs one chunk length)",
            n / 7,
            c.len() / 7
        ))),
    }
}

/// The audit's arrays at each point it reads, in order: the sampled chunk (`action chunk`),
/// then, where the policy offers them ([`Policy::probe`]), its trace (`velocity trace`) and its
/// hidden states at each capture point (`hidden <name>`, in depth order).
#[derive(Clone, Debug)]
pub struct Audit {
    pub points: Vec<(String, AuditArrays)>,
}

/// One point's accumulators.
#[derive(Default)]
struct Point {
    dims: (usize, usize),
    sum: Vec<f64>,
    count: usize,
    len: Option<usize>,
    canonical: Vec<f64>,
    paraphrase: Vec<f64>,
    wrong: Vec<f64>,
}

impl Point {
    fn add_mean(&mut self, c: &[f64]) -> Result<()> {
        same_len(&mut self.len, c)?;
        if self.sum.is_empty() {
            self.sum = vec![0.0; c.len()];
        }
        self.sum.iter_mut().zip(c).for_each(|(s, v)| *s += v);
        self.count += 1;
        Ok(())
    }

    /// One case's K canonical runs, then its paraphrase and wrong-task runs.
    fn add_case(&mut self, runs: &[Vec<f64>], k: usize) -> Result<()> {
        for c in runs {
            same_len(&mut self.len, c)?;
        }
        for c in &runs[..k] {
            self.canonical.extend_from_slice(c);
        }
        self.paraphrase.extend_from_slice(&runs[k]);
        self.wrong.extend_from_slice(&runs[k + 1]);
        Ok(())
    }

    fn arrays(self, label: &[usize], k: usize) -> AuditArrays {
        AuditArrays {
            m: label.len(),
            k,
            c: self.dims.0,
            a: self.dims.1,
            mean: self
                .sum
                .iter()
                .map(|s| s / self.count.max(1) as f64)
                .collect(),
            canonical: self.canonical,
            paraphrase: self.paraphrase,
            wrong: self.wrong,
            label: label.to_vec(),
            patched: None,
        }
    }
}

/// Every point's readings of one batch: (name, (rows, width), per observation the values).
type Readings = Vec<(String, (usize, usize), Vec<Vec<f64>>)>;

/// Runs the audit: every case's observation with the K = 10 canonical instructions, its
/// paraphrase and its wrong task, in one batched policy call per case (raw chunks, noise
/// fixed), and the same batch through the policy's probe where it has one.
/// `progress(done, total)` after each case.
pub fn audit(
    scene: &Scene,
    policy: &mut dyn Policy,
    cfg: &AuditConfig,
    mut progress: impl FnMut(usize, usize),
) -> Result<Audit> {
    let tasks = goal100_instructions()?;
    let k = tasks.len();
    if let Some(i) = cfg.inits.iter().find(|i| cfg.mean_inits.contains(i)) {
        return Err(Error::Invalid(format!(
            "init state {i} is both a test case and in the mean's corpus (they must be disjoint)"
        )));
    }
    if policy.privileged() {
        return Err(Error::Invalid(format!(
            "{} reads simulator ground truth: its actions do not depend on the instruction alone",
            policy.id()
        )));
    }
    let mut world = World::new(scene, &scene.tasks[0])?;
    let mut observer = Observer::new(scene, policy.frame_size(), false)?;
    let obs =
        |frames: &Option<Frames>, state: [f64; 8], task_id: usize, text: &str, env| Observation {
            env,
            episode_seed: cfg.seed,
            step: 0,
            task_id,
            instruction: text.to_string(),
            state,
            frames: frames.clone(),
            privileged: None,
        };
    let pid = policy.id();
    let pol_err = |e: policy::PolicyError| Error::Policy {
        policy: pid.clone(),
        message: e.to_string(),
    };
    let count = |n: usize, want: usize, what: &str| -> Result<()> {
        if n != want {
            return Err(Error::Invalid(format!(
                "the policy returned {n} {what} for {want} observations"
            )));
        }
        Ok(())
    };
    let mut run = |batch: &[Observation]| -> Result<Readings> {
        let chunks = policy.raw_chunks(batch).map_err(pol_err)?;
        count(chunks.len(), batch.len(), "chunks")?;
        let c = chunks.first().map_or(0, Vec::len);
        let mut out: Readings = vec![(
            "action chunk".into(),
            (c, 7),
            chunks
                .into_iter()
                .map(|c| c.into_iter().flatten().collect())
                .collect(),
        )];
        if let Some(p) = policy.probe(batch) {
            let p = p.map_err(pol_err)?;
            count(p.trace.len(), batch.len(), "traces")?;
            out.push(("velocity trace".into(), p.trace_dims, p.trace));
            for q in p.points {
                count(q.values.len(), batch.len(), "hidden states")?;
                out.push((format!("hidden {}", q.name), q.dims, q.values));
            }
        }
        Ok(out)
    };
    let total = k * (cfg.inits.len() + cfg.mean_inits.len());
    let mut done = 0;
    let mut points: Vec<(String, Point)> = Vec::new();
    let point = |points: &mut Vec<(String, Point)>, name: &str, dims| -> usize {
        match points.iter().position(|(n, _)| n == name) {
            Some(i) => i,
            None => {
                points.push((
                    name.to_string(),
                    Point {
                        dims,
                        ..Default::default()
                    },
                ));
                points.len() - 1
            }
        }
    };
    // the means over the canonical corpus
    for (t, ti) in tasks.iter().enumerate() {
        let batch: Vec<Observation> = cfg
            .mean_inits
            .iter()
            .enumerate()
            .map(|(e, &i)| -> Result<Observation> {
                let (f, s) =
                    first_observation(scene, &mut world, &mut observer, t, i, cfg.wait_steps)?;
                Ok(obs(&f, s, t, &ti.canonical, e))
            })
            .collect::<Result<_>>()?;
        for (name, dims, values) in run(&batch)? {
            let i = point(&mut points, &name, dims);
            for v in &values {
                points[i].1.add_mean(v)?;
            }
        }
        done += cfg.mean_inits.len();
        progress(done, total);
    }
    let mut label = Vec::new();
    for (t, ti) in tasks.iter().enumerate() {
        for &i in &cfg.inits {
            let (f, s) = first_observation(scene, &mut world, &mut observer, t, i, cfg.wait_steps)?;
            let mut batch: Vec<Observation> = tasks
                .iter()
                .enumerate()
                .map(|(j, tj)| obs(&f, s, t, &tj.canonical, j))
                .collect();
            batch.push(obs(&f, s, t, &ti.paraphrase, k));
            batch.push(obs(&f, s, t, &ti.wrong, k + 1));
            for (name, dims, values) in run(&batch)? {
                let i = point(&mut points, &name, dims);
                points[i].1.add_case(&values, k)?;
            }
            label.push(t);
            done += 1;
            progress(done, total);
        }
    }
    Ok(Audit {
        points: points
            .into_iter()
            .map(|(n, p)| (n, p.arrays(&label, k)))
            .collect(),
    })
}

/// `probe patch` (docs/probes.md): Goal-100's fixed observations, the canonical (c),
/// paraphrase (p) and wrong-task (w) runs, and at every patch point three patched runs:
/// p with c's state there (recoverability), c with w's (task control) and c with its own
/// (identity, which must change nothing). With d(x, y) = mean_n ‖x_n − y_n‖₂ on raw chunks:
///
/// ```text
/// recovery     = 1 − d(p←c, c) / d(p, c)
/// task control = 1 − d(c←w, w) / d(c, w)
/// identity     = d(c←c, c)
/// ```
#[derive(Clone, Debug)]
pub struct PatchConfig {
    pub inits: Vec<usize>,
    pub wait_steps: usize,
    pub seed: u64,
    /// The points to patch (empty: every point the policy declares).
    pub points: Vec<String>,
}

impl Default for PatchConfig {
    fn default() -> Self {
        PatchConfig {
            inits: (0..10).collect(),
            wait_steps: 10,
            seed: 35,
            points: Vec::new(),
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PatchScores {
    pub point: String,
    pub n: usize,
    pub recovery: f64,
    pub task_control: f64,
    pub identity: f64,
    /// d(p, c), d(p←c, c), d(c, w), d(c←w, w).
    pub d_para: f64,
    pub d_patched: f64,
    pub d_wrong: f64,
    pub d_controlled: f64,
}

/// Runs the patching probe; `progress(done, total)` after each case.
pub fn patch(
    scene: &Scene,
    policy: &mut dyn Policy,
    cfg: &PatchConfig,
    mut progress: impl FnMut(usize, usize),
) -> Result<Vec<PatchScores>> {
    let tasks = goal100_instructions()?;
    let declared = policy.patch_points();
    if declared.is_empty() {
        return Err(Error::Invalid(format!(
            "{} declares no patch points (ParaVLA checkpoints do: text_kv, block<l>.text_kv)",
            policy.id()
        )));
    }
    let points = if cfg.points.is_empty() {
        declared.clone()
    } else {
        if let Some(p) = cfg.points.iter().find(|p| !declared.contains(p)) {
            return Err(Error::Invalid(format!(
                "{}: no patch point `{p}` (it has {})",
                policy.id(),
                declared.join(", ")
            )));
        }
        cfg.points.clone()
    };
    let mut world = World::new(scene, &scene.tasks[0])?;
    let mut observer = Observer::new(scene, policy.frame_size(), false)?;
    let pid = policy.id();
    let pol_err = |e: policy::PolicyError| Error::Policy {
        policy: pid.clone(),
        message: e.to_string(),
    };
    let flat = |c: Vec<policy::Action>| -> Vec<f64> { c.into_iter().flatten().collect() };
    let d = |x: &[f64], y: &[f64]| dist(x, y);
    // per point: Σ d(p, c), Σ d(p←c, c), Σ d(c, w), Σ d(c←w, w), Σ d(c←c, c)
    let mut sums = vec![[0.0f64; 5]; points.len()];
    let total = tasks.len() * cfg.inits.len();
    let mut n = 0;
    for (t, ti) in tasks.iter().enumerate() {
        for &i in &cfg.inits {
            let (f, s) = first_observation(scene, &mut world, &mut observer, t, i, cfg.wait_steps)?;
            let obs = |text: &str, env| Observation {
                env,
                episode_seed: cfg.seed,
                step: 0,
                task_id: t,
                instruction: text.to_string(),
                state: s,
                frames: f.clone(),
                privileged: None,
            };
            let base = [
                obs(&ti.canonical, 0),
                obs(&ti.paraphrase, 1),
                obs(&ti.wrong, 2),
            ];
            let mut r = policy
                .raw_chunks(&base)
                .map_err(pol_err)?
                .into_iter()
                .map(flat);
            let (c, p, w) = (r.next().unwrap(), r.next().unwrap(), r.next().unwrap());
            let batch = [
                obs(&ti.paraphrase, 0),
                obs(&ti.canonical, 1),
                obs(&ti.canonical, 2),
            ];
            let sources = [ti.canonical.clone(), ti.wrong.clone(), ti.canonical.clone()];
            for (k, point) in points.iter().enumerate() {
                let out = policy
                    .raw_chunks_patched(&batch, &sources, point)
                    .map_err(pol_err)?;
                if out.len() != 3 {
                    return Err(Error::Invalid(format!(
                        "{} patched chunks for 3 observations",
                        out.len()
                    )));
                }
                let mut o = out.into_iter().map(flat);
                let (pc, cw, cc) = (o.next().unwrap(), o.next().unwrap(), o.next().unwrap());
                for (v, x) in sums[k].iter_mut().zip([
                    d(&p, &c),
                    d(&pc, &c),
                    d(&c, &w),
                    d(&cw, &w),
                    d(&cc, &c),
                ]) {
                    *v += x;
                }
            }
            n += 1;
            progress(n, total);
        }
    }
    let m = n.max(1) as f64;
    Ok(points
        .into_iter()
        .zip(sums)
        .map(|(point, s)| PatchScores {
            point,
            n,
            recovery: 1.0 - s[1] / s[0].max(1e-12),
            task_control: 1.0 - s[3] / s[2].max(1e-12),
            identity: s[4] / m,
            d_para: s[0] / m,
            d_patched: s[1] / m,
            d_wrong: s[2] / m,
            d_controlled: s[3] / m,
        })
        .collect())
}

/// The stage-aligned figure: R and Retrieval@1 at each hidden capture point in depth order,
/// the trace and the final action chunk as isolated points at the right (SVG).
pub fn depth_svg(points: &[(String, Scores)]) -> String {
    let (w, h, pad) = (640.0, 320.0, 50.0);
    let hidden: Vec<&(String, Scores)> = points
        .iter()
        .filter(|(n, _)| n.starts_with("hidden "))
        .collect();
    let others: Vec<&(String, Scores)> = points
        .iter()
        .filter(|(n, _)| !n.starts_with("hidden "))
        .collect();
    let slots = (hidden.len() + others.len()).max(1) as f64;
    let x = |i: usize| pad + (i as f64 + 0.5) * (w - 2.0 * pad) / slots;
    // R in [-1, 1] and Retrieval@1 in [0, 1] on one axis from -1 to 1
    let y = |v: f64| h - pad - (h - 2.0 * pad) * (v.clamp(-1.0, 1.0) + 1.0) / 2.0;
    let mut s = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" font-family=\"sans-serif\" font-size=\"11\">\n"
    );
    s += &format!("<text x=\"{pad}\" y=\"20\">Goal-100 audit by depth: R (red), Retrieval@1 (blue; chance 0.1 dashed)</text>\n");
    s += &format!(
        "<line x1=\"{pad}\" y1=\"{:.1}\" x2=\"{:.1}\" y2=\"{:.1}\" stroke=\"#888\"/>\n",
        y(0.0),
        w - pad,
        y(0.0)
    );
    s += &format!(
        "<line x1=\"{pad}\" y1=\"{:.1}\" x2=\"{:.1}\" y2=\"{:.1}\" stroke=\"#4a78b5\" stroke-dasharray=\"4 3\"/>\n",
        y(0.1),
        w - pad,
        y(0.1)
    );
    for v in [1.0, 0.0, -1.0] {
        s += &format!("<text x=\"20\" y=\"{:.1}\">{v}</text>\n", y(v) + 4.0);
    }
    type Series = (&'static str, &'static str, fn(&Scores) -> f64);
    let series: [Series; 2] = [
        ("R", RED, |s| s.r),
        ("Retrieval@1", BLUE, |s| s.retrieval_at_1),
    ];
    for (metric, colour, get) in series {
        let line: Vec<String> = hidden
            .iter()
            .enumerate()
            .filter(|(_, (_, sc))| get(sc).is_finite())
            .map(|(i, (_, sc))| format!("{:.1},{:.1}", x(i), y(get(sc))))
            .collect();
        s += &format!(
            "<polyline fill=\"none\" stroke=\"{colour}\" stroke-width=\"2\" points=\"{}\"><title>{metric}</title></polyline>\n",
            line.join(" ")
        );
        for (j, (_, sc)) in others.iter().enumerate() {
            let v = get(sc);
            if v.is_finite() {
                s += &format!(
                    "<circle cx=\"{:.1}\" cy=\"{:.1}\" r=\"4\" fill=\"{colour}\"><title>{metric}</title></circle>\n",
                    x(hidden.len() + j),
                    y(v)
                );
            }
        }
    }
    for (i, (name, _)) in hidden.iter().chain(others.iter()).enumerate() {
        let label = name.trim_start_matches("hidden ");
        let (lx, ly) = (x(i) - 10.0, h - pad + 14.0);
        s += &format!(
            "<text x=\"{lx:.1}\" y=\"{ly:.1}\" transform=\"rotate(30 {lx:.1} {ly:.1})\">{label}</text>\n"
        );
    }
    s + "</svg>\n"
}

/// One series of a [`bars_svg`] chart: its name, colour and one value per category.
pub struct BarSeries<'a> {
    pub name: &'a str,
    pub colour: &'a str,
    pub values: Vec<f64>,
}

/// A grouped bar chart (SVG): one group of bars per category, one bar per series, the value
/// axis spanning 0 and every finite value; non-finite values draw no bar.
pub fn bars_svg(title: &str, categories: &[String], series: &[BarSeries<'_>]) -> String {
    let (w, h, pad, bottom) = (640.0, 340.0, 50.0, 80.0);
    let finite = || {
        series
            .iter()
            .flat_map(|s| s.values.iter().copied().filter(|v| v.is_finite()))
    };
    let lo = finite().fold(0.0f64, f64::min);
    let hi = finite().fold(0.0f64, f64::max);
    let (lo, hi) = if hi - lo < 1e-12 {
        (lo, lo + 1.0)
    } else {
        (lo, hi)
    };
    let y = |v: f64| pad + (h - pad - bottom) * (hi - v) / (hi - lo);
    let slot = (w - 2.0 * pad) / categories.len().max(1) as f64;
    let bar = slot * 0.8 / series.len().max(1) as f64;
    let mut s = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" font-family=\"sans-serif\" font-size=\"11\">\n"
    );
    let legend: Vec<String> = series
        .iter()
        .map(|b| format!("{} ({})", b.name, b.colour_name()))
        .collect();
    s += &format!(
        "<text x=\"{pad}\" y=\"20\">{title}: {}</text>\n",
        legend.join(", ")
    );
    s += &format!(
        "<line x1=\"{pad}\" y1=\"{:.1}\" x2=\"{:.1}\" y2=\"{:.1}\" stroke=\"#888\"/>\n",
        y(0.0),
        w - pad,
        y(0.0)
    );
    for v in [lo, hi] {
        s += &format!("<text x=\"4\" y=\"{:.1}\">{v:.3}</text>\n", y(v) + 4.0);
    }
    for (i, cat) in categories.iter().enumerate() {
        let x0 = pad + i as f64 * slot + slot * 0.1;
        for (j, b) in series.iter().enumerate() {
            let v = b.values.get(i).copied().unwrap_or(f64::NAN);
            if !v.is_finite() {
                continue;
            }
            let (top, bot) = (y(v.max(0.0)), y(v.min(0.0)));
            s += &format!(
                "<rect x=\"{:.1}\" y=\"{top:.1}\" width=\"{:.1}\" height=\"{:.1}\" fill=\"{}\"><title>{cat} {}: {v:.4}</title></rect>\n",
                x0 + j as f64 * bar,
                bar * 0.95,
                (bot - top).max(0.5),
                b.colour,
                b.name
            );
        }
        let (lx, ly) = (x0, h - bottom + 14.0);
        s += &format!(
            "<text x=\"{lx:.1}\" y=\"{ly:.1}\" transform=\"rotate(30 {lx:.1} {ly:.1})\">{cat}</text>\n"
        );
    }
    s + "</svg>\n"
}

impl BarSeries<'_> {
    fn colour_name(&self) -> &'static str {
        match self.colour {
            RED => "red",
            BLUE => "blue",
            GREY => "grey",
            GREEN => "green",
            _ => "see bars",
        }
    }
}

/// The probes' figure colours.
pub const RED: &str = "#b54a4a";
pub const BLUE: &str = "#4a78b5";
pub const GREY: &str = "#8a8a8a";
pub const GREEN: &str = "#4a9a5a";

/// `probe patch`'s figure: recovery (canonical → paraphrase) and task control (wrong →
/// canonical) per patch point.
pub fn patch_svg(scores: &[PatchScores]) -> String {
    let points: Vec<String> = scores.iter().map(|s| s.point.clone()).collect();
    bars_svg(
        "Activation patching on Goal-100",
        &points,
        &[
            BarSeries {
                name: "recovery",
                colour: RED,
                values: scores.iter().map(|s| s.recovery).collect(),
            },
            BarSeries {
                name: "task control",
                colour: BLUE,
                values: scores.iter().map(|s| s.task_control).collect(),
            },
        ],
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One bar per finite value, zero inside the axis, labels for every category.
    #[test]
    fn bar_charts_draw_every_finite_value() {
        let cats = vec!["a".to_string(), "b".to_string(), "c".to_string()];
        let svg = bars_svg(
            "t",
            &cats,
            &[
                BarSeries {
                    name: "x",
                    colour: RED,
                    values: vec![0.5, -0.25, f64::NAN],
                },
                BarSeries {
                    name: "y",
                    colour: BLUE,
                    values: vec![1.0, 0.0, 2.0],
                },
            ],
        );
        assert_eq!(svg.matches("<rect").count(), 5);
        assert!(svg.contains("x (red), y (blue)") && svg.contains(">c</text>"));
        assert!(svg.contains("a x: 0.5000") && svg.contains("b x: -0.2500"));
        assert!(svg.trim_end().ends_with("</svg>"));
    }

    /// M cases, K = 3, C = 1, A = 2 from explicit chunks.
    fn arrays(
        canonical: Vec<[f64; 2]>,
        p: Vec<[f64; 2]>,
        w: Vec<[f64; 2]>,
        label: Vec<usize>,
    ) -> AuditArrays {
        let m = label.len();
        AuditArrays {
            m,
            k: canonical.len() / m,
            c: 1,
            a: 2,
            canonical: canonical.into_iter().flatten().collect(),
            paraphrase: p.into_iter().flatten().collect(),
            wrong: w.into_iter().flatten().collect(),
            label,
            mean: vec![0.0, 0.0],
            patched: None,
        }
    }

    #[test]
    fn known_cases() {
        // three tasks pointing along three directions; paraphrases point like their own task
        let dirs = [[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]];
        let canon: Vec<[f64; 2]> = (0..3).flat_map(|_| dirs).collect();
        let para: Vec<[f64; 2]> = dirs.iter().map(|d| [2.0 * d[0], 2.0 * d[1]]).collect();
        let wrong: Vec<[f64; 2]> = (0..3).map(|n| dirs[(n + 1) % 3]).collect();
        let mut x = arrays(canon.clone(), para, wrong.clone(), vec![0, 1, 2]);
        let s = score(&x).unwrap();
        // perfect retrieval; the paraphrase has the same direction: Δpara 0, R 1
        assert_eq!(s.retrieval_at_1, 1.0);
        assert!(s.delta_para.abs() < 1e-12);
        assert!((s.r - 1.0).abs() < 1e-12);
        // raw gap: ‖2d − d‖ / ‖d‖ = 1
        assert!((s.gap - 1.0).abs() < 1e-12);
        // paraphrase and wrong task equidistant from the canonical chunk: R = 0
        x.paraphrase = (0..3)
            .flat_map(|n| {
                let d = dirs[n];
                let w = dirs[(n + 1) % 3];
                // the mirror image of the wrong direction about the canonical one
                let dot = d[0] * w[0] + d[1] * w[1];
                [2.0 * dot * d[0] - w[0], 2.0 * dot * d[1] - w[1]]
            })
            .collect();
        let s = score(&x).unwrap();
        assert!(s.r.abs() < 1e-12, "{s:?}");
        assert!((s.ratio - 1.0).abs() < 1e-12);
        // a perfect patch recovers everything, the paraphrase itself nothing
        x.patched = Some(
            x.label
                .iter()
                .flat_map(|&y| x.canonical[(y * 3 + y) * 2..(y * 3 + y) * 2 + 2].to_vec())
                .collect(),
        );
        assert!((score(&x).unwrap().recovery.unwrap() - 1.0).abs() < 1e-12);
        x.patched = Some(x.paraphrase.clone());
        assert!(score(&x).unwrap().recovery.unwrap().abs() < 1e-12);
        // chance: a paraphrase that matches another task's chunk is not retrieved
        x.paraphrase = wrong.into_iter().flatten().collect();
        assert_eq!(score(&x).unwrap().retrieval_at_1, 0.0);
        x.label[0] = 3;
        assert!(score(&x).unwrap_err().to_string().contains("label 3"));
    }

    #[test]
    fn goal100_has_every_condition() {
        let t = goal100_instructions().unwrap();
        assert_eq!(t.len(), 10);
        assert_eq!(t[7].canonical, "turn on the stove");
        assert_eq!(t[7].paraphrase, "switch the stove on");
        assert_eq!(t[9].wrong, t[0].canonical);
    }
}
