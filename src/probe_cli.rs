//! `paravla probe`: the seed's diagnostics (docs/probes.md).

use std::collections::HashMap;
use std::path::PathBuf;

use anyhow::{bail, Context as _, Result};
use clap::{Args, Subcommand};
use eval::probe::{self, AuditConfig, Scores};
use serde_json::json;

/// What every probe that runs a policy on Goal-100's fixed observations takes.
#[derive(Args)]
pub struct RunArgs {
    /// The flow-noise seed of every call (the seed's 35), step 0.
    #[arg(long, default_value_t = 35)]
    seed: u64,
    #[arg(long, default_value_t = 10)]
    wait_steps: usize,
    #[command(flatten)]
    device: crate::DeviceArgs,
    /// LIBERO asset folder (default $PARAVLA_LIBERO_ASSETS or third_party/libero-assets).
    #[arg(long)]
    assets: Option<PathBuf>,
    #[arg(long)]
    quiet: bool,
}

impl RunArgs {
    /// The scene, the policy and the output folder (created).
    fn open(
        &self,
        policy: &str,
        out: &std::path::Path,
    ) -> Result<(sim::Scene, Box<dyn policy::Policy>)> {
        open(&self.assets, &self.device, policy, out)
    }

    /// `\r<what>: done/total <unit>` on stderr, unless quiet.
    fn progress(&self, what: &'static str, unit: &'static str) -> impl FnMut(usize, usize) {
        let quiet = self.quiet;
        move |done, total| {
            if !quiet {
                eprint!("\r{what}: {done}/{total} {unit}");
            }
        }
    }

    /// Ends the progress line.
    fn done(&self) {
        if !self.quiet {
            eprintln!();
        }
    }
}

#[derive(Subcommand)]
pub enum ProbeCommand {
    /// The fixed-observation audit on Goal-100: Retrieval@1, R, Δpara, Δwrong, their ratio and
    /// the action gap, from the policy's sampled chunks.
    Audit(AuditArgs),
    /// The audit metrics from saved arrays (the file `probe audit` writes, or your own).
    Score(ScoreArgs),
    /// Activation patching on Goal-100's fixed observations: at each patch point the policy
    /// declares, canonical → paraphrase (recovery), wrong → canonical (task control) and the
    /// identity patch.
    Patch(PatchArgs),
    /// The wording subspace: k directions of an instruction-only feature point estimated from
    /// paraphrase shifts on task-disjoint folds, removed on the held-out tasks, against k random
    /// directions and the task subspace (action gap, canonical shift, feature shift left).
    Subspace(SubspaceArgs),
}

#[derive(Args)]
pub struct SubspaceArgs {
    /// A policy that declares feature points (a ParaVLA checkpoint folder).
    #[arg(long)]
    policy: String,
    /// Output folder: subspace.json, subspace.md, subspace.svg, directions.safetensors.
    #[arg(long)]
    out: PathBuf,
    /// The feature point (default: the policy's first; ParaVLA: text).
    #[arg(long, default_value = "")]
    point: String,
    /// Wording and random directions.
    #[arg(long, default_value_t = 32)]
    k: usize,
    /// Task-disjoint folds (task t is held out in fold t mod folds).
    #[arg(long, default_value_t = 5)]
    folds: usize,
    /// Init states of the held-out test cases (Goal-100: 0-9), as A-B or a comma list.
    #[arg(long, default_value = "0-9")]
    inits: String,
    /// At most this many LIBERO-Para paraphrases per task (default: all distinct ones).
    #[arg(long)]
    paraphrases_per_task: Option<usize>,
    /// Seed of the random directions.
    #[arg(long, default_value_t = 1)]
    random_seed: u64,
    #[command(flatten)]
    run: RunArgs,
}

#[derive(Args)]
pub struct PatchArgs {
    /// A policy that declares patch points (a ParaVLA checkpoint folder).
    #[arg(long)]
    policy: String,
    /// Output folder: patch.json, patch.md, patch.svg.
    #[arg(long)]
    out: PathBuf,
    /// Init states of the test cases (Goal-100: 0-9), as A-B or a comma list.
    #[arg(long, default_value = "0-9")]
    inits: String,
    /// Only these patch points (comma-separated; default: every point the policy declares).
    #[arg(long, value_delimiter = ',')]
    points: Vec<String>,
    #[command(flatten)]
    run: RunArgs,
}

#[derive(Args)]
pub struct AuditArgs {
    /// A policy that reads no simulator ground truth (a checkpoint folder, ws://HOST:PORT, ...).
    #[arg(long)]
    policy: String,
    /// Output folder: actions.safetensors, audit.json, audit.md.
    #[arg(long)]
    out: PathBuf,
    /// Init states of the test cases (Goal-100: 0-9), as A-B or a comma list.
    #[arg(long, default_value = "0-9")]
    inits: String,
    /// Init states of the canonical corpus the mean chunk μ comes from (disjoint from --inits).
    #[arg(long, default_value = "10-19")]
    mean_inits: String,
    #[command(flatten)]
    run: RunArgs,
}

#[derive(Args)]
pub struct ScoreArgs {
    /// safetensors with canonical (M, K, C, A), paraphrase and wrong (M, C, A), label (M) I64,
    /// mean (C, A), optional patched (M, C, A); F32 or F64.
    #[arg(long)]
    actions: PathBuf,
    #[arg(long)]
    json: bool,
}

pub fn run(c: ProbeCommand) -> Result<()> {
    match c {
        ProbeCommand::Audit(a) => audit(a),
        ProbeCommand::Score(a) => score(a),
        ProbeCommand::Patch(a) => patch(a),
        ProbeCommand::Subspace(a) => subspace(a),
    }
}

/// `A-B` or `a,b,c`.
fn index_list(s: &str, flag: &str) -> Result<Vec<usize>> {
    let bad = || format!("{flag} {s}: expected A-B or a comma list of init states");
    if let Some((a, b)) = s.split_once('-') {
        let (a, b): (usize, usize) = (
            a.trim().parse().with_context(bad)?,
            b.trim().parse().with_context(bad)?,
        );
        if a > b {
            bail!(bad());
        }
        return Ok((a..=b).collect());
    }
    s.split(',')
        .map(|v| v.trim().parse::<usize>().with_context(bad))
        .collect()
}

/// The scene, the policy and the output folder (created) of a probe.
fn open(
    assets: &Option<PathBuf>,
    device: &crate::DeviceArgs,
    policy: &str,
    out: &std::path::Path,
) -> Result<(sim::Scene, Box<dyn policy::Policy>)> {
    let scene = sim::Scene::load(
        &assets
            .clone()
            .unwrap_or_else(sim::scene::default_assets_dir),
    )?;
    let policy = crate::policies(device)?.load(policy)?;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    Ok((scene, policy))
}

fn table(s: &Scores, k: usize) -> String {
    let mut t = String::from("| metric | value |\n|---|---|\n");
    t += &format!("| cases | {} |\n", s.n);
    t += &format!(
        "| Retrieval@1 | {:.3} (chance {:.3}) |\n",
        s.retrieval_at_1,
        1.0 / k as f64
    );
    t += &format!("| R | {:.4} |\n", s.r);
    t += &format!("| Δpara | {:.4} |\n", s.delta_para);
    t += &format!("| Δwrong | {:.4} |\n", s.delta_wrong);
    t += &format!("| Δwrong/Δpara | {:.3} |\n", s.ratio);
    t += &format!(
        "| action gap (canonical vs paraphrase, raw) | {:.4} |\n",
        s.gap
    );
    if let Some(r) = s.recovery {
        t += &format!("| recovery | {r:.4} |\n");
    }
    t
}

fn audit(a: AuditArgs) -> Result<()> {
    let cfg = AuditConfig {
        inits: index_list(&a.inits, "--inits")?,
        mean_inits: index_list(&a.mean_inits, "--mean-inits")?,
        wait_steps: a.run.wait_steps,
        seed: a.run.seed,
    };
    let (scene, mut policy) = a.run.open(&a.policy, &a.out)?;
    let x = probe::audit(
        &scene,
        policy.as_mut(),
        &cfg,
        a.run.progress("audit", "observations"),
    )?;
    a.run.done();
    let meta: HashMap<String, String> = [
        ("policy".to_string(), policy.id()),
        ("identity".to_string(), policy.identity()),
        ("inits".to_string(), format!("{:?}", cfg.inits)),
        ("mean_inits".to_string(), format!("{:?}", cfg.mean_inits)),
        ("seed".to_string(), cfg.seed.to_string()),
        (
            "tasks".to_string(),
            "goal100: LIBERO-Goal task ids 0-9".to_string(),
        ),
    ]
    .into();
    // each point: its name, its file and its scores
    let file_of = |name: &str| match name {
        "action chunk" => "actions.safetensors".to_string(),
        "velocity trace" => "trace.safetensors".to_string(),
        n => format!("{}.safetensors", n.replace(' ', "-")),
    };
    let mut scores = Vec::new();
    let mut named = Vec::new();
    let mut md = format!(
        "# Goal-100 audit of {}\n\nFixed observations (init states {:?}, noise seed {}), each point's mean from init states {:?}.\n\n| point | file | Retrieval@1 | R | Δpara | Δwrong | Δwrong/Δpara | gap |\n|---|---|---|---|---|---|---|---|\n",
        policy.id(),
        cfg.inits,
        cfg.seed,
        cfg.mean_inits,
    );
    for (name, arrays) in &x.points {
        let s = probe::score(arrays)?;
        let file = file_of(name);
        let mut m = meta.clone();
        m.insert("point".to_string(), name.to_string());
        probe::write_arrays(&a.out.join(&file), arrays, m)?;
        md += &format!(
            "| {name} | `{file}` | {:.3} | {:.4} | {:.4} | {:.4} | {:.3} | {:.4} |\n",
            s.retrieval_at_1, s.r, s.delta_para, s.delta_wrong, s.ratio, s.gap
        );
        scores
            .push(json!({"point": name, "file": file, "scores": s, "dims": [arrays.c, arrays.a]}));
        named.push((name.clone(), s));
    }
    print!("{md}");
    std::fs::write(a.out.join("audit.svg"), probe::depth_svg(&named))?;
    let report = json!({
        "policy": policy.id(),
        "identity": policy.identity(),
        "points": scores,
        "inits": cfg.inits,
        "mean_inits": cfg.mean_inits,
        "seed": cfg.seed,
        "wait_steps": cfg.wait_steps,
    });
    std::fs::write(
        a.out.join("audit.json"),
        serde_json::to_string_pretty(&report)? + "\n",
    )?;
    std::fs::write(a.out.join("audit.md"), &md)?;
    eprintln!("audit of {} -> {}", policy.id(), a.out.display());
    Ok(())
}

fn score(a: ScoreArgs) -> Result<()> {
    let x = probe::read_arrays(&a.actions)?;
    let s = probe::score(&x)?;
    if a.json {
        println!("{}", serde_json::to_string(&s)?);
    } else {
        print!("{}", table(&s, x.k));
    }
    Ok(())
}

fn patch(a: PatchArgs) -> Result<()> {
    let cfg = probe::PatchConfig {
        inits: index_list(&a.inits, "--inits")?,
        wait_steps: a.run.wait_steps,
        seed: a.run.seed,
        points: a.points.clone(),
    };
    let (scene, mut policy) = a.run.open(&a.policy, &a.out)?;
    let scores = probe::patch(
        &scene,
        policy.as_mut(),
        &cfg,
        a.run.progress("patch", "observations"),
    )?;
    a.run.done();
    let mut md = format!(
        "# Activation patching of {} on Goal-100\n\nFixed observations (init states {:?}, noise seed {}); d(x, y) = mean ‖x − y‖₂ over raw action chunks.\n\n| point | recovery (canonical → paraphrase) | task control (wrong → canonical) | identity d | d(p, c) | d(p←c, c) | d(c, w) | d(c←w, w) |\n|---|---|---|---|---|---|---|---|\n",
        policy.id(),
        cfg.inits,
        cfg.seed
    );
    for s in &scores {
        md += &format!(
            "| {} | {:.4} | {:.4} | {:.2e} | {:.4} | {:.4} | {:.4} | {:.4} |\n",
            s.point,
            s.recovery,
            s.task_control,
            s.identity,
            s.d_para,
            s.d_patched,
            s.d_wrong,
            s.d_controlled
        );
    }
    print!("{md}");
    let report = json!({
        "policy": policy.id(),
        "identity": policy.identity(),
        "inits": cfg.inits,
        "seed": cfg.seed,
        "wait_steps": cfg.wait_steps,
        "points": scores,
    });
    std::fs::write(
        a.out.join("patch.json"),
        serde_json::to_string_pretty(&report)? + "\n",
    )?;
    std::fs::write(a.out.join("patch.md"), &md)?;
    std::fs::write(a.out.join("patch.svg"), probe::patch_svg(&scores))?;
    eprintln!("patching of {} -> {}", policy.id(), a.out.display());
    Ok(())
}

fn subspace(a: SubspaceArgs) -> Result<()> {
    use eval::subspace::{self, SubspaceConfig};
    let cfg = SubspaceConfig {
        point: a.point.clone(),
        k: a.k,
        folds: a.folds,
        inits: index_list(&a.inits, "--inits")?,
        wait_steps: a.run.wait_steps,
        seed: a.run.seed,
        random_seed: a.random_seed,
        paraphrases_per_task: a.paraphrases_per_task,
    };
    let (scene, mut policy) = a.run.open(&a.policy, &a.out)?;
    let s = subspace::subspace(
        &scene,
        policy.as_mut(),
        &cfg,
        a.run.progress("subspace", "cases"),
    )?;
    a.run.done();
    let sizes = |v: &[usize]| {
        let (lo, hi) = (v.iter().min().unwrap_or(&0), v.iter().max().unwrap_or(&0));
        if lo == hi {
            lo.to_string()
        } else {
            format!("{lo}-{hi}")
        }
    };
    let pairs: Vec<usize> = s.folds.iter().map(|f| f.pairs).collect();
    let explained: Vec<f64> = s.folds.iter().map(|f| f.explained).collect();
    let mut md = format!(
        "# Wording subspace of {} at `{}`\n\n{} task-disjoint folds; wording directions: the {} leading eigenvectors of Σδδᵀ over {} LIBERO-Para paraphrase shifts per fold (explained {:.3}–{:.3} of Σ‖δ‖²); removed on every token of the held-out tasks' canonical and manual-paraphrase instructions. Cases: held-out tasks × init states {:?}, noise seed {}.\n\n| removal | directions | cases | action gap | canonical shift | feature shift left |\n|---|---|---|---|---|---|\n",
        policy.id(),
        s.point,
        cfg.folds,
        cfg.k,
        sizes(&pairs),
        explained.iter().cloned().fold(f64::INFINITY, f64::min),
        explained.iter().cloned().fold(0.0, f64::max),
        cfg.inits,
        cfg.seed
    );
    for c in &s.scores {
        md += &format!(
            "| {} | {} | {} | {:.4} | {:.4} | {:.4} |\n",
            c.condition,
            sizes(&c.directions),
            c.n,
            c.gap,
            c.shift,
            c.left
        );
    }
    print!("{md}");
    let folds: Vec<_> = s
        .folds
        .iter()
        .map(|f| {
            json!({"held_out": f.held_out, "pairs": f.pairs, "explained": f.explained,
                   "wording": f.wording.len(), "random": f.random.len(), "task": f.task.len()})
        })
        .collect();
    let report = json!({
        "policy": policy.id(),
        "identity": policy.identity(),
        "point": s.point,
        "k": cfg.k,
        "folds": folds,
        "inits": cfg.inits,
        "seed": cfg.seed,
        "random_seed": cfg.random_seed,
        "paraphrases_per_task": cfg.paraphrases_per_task,
        "wait_steps": cfg.wait_steps,
        "instructions": s.features,
        "scores": s.scores,
    });
    std::fs::write(
        a.out.join("subspace.json"),
        serde_json::to_string_pretty(&report)? + "\n",
    )?;
    std::fs::write(a.out.join("subspace.md"), &md)?;
    std::fs::write(a.out.join("subspace.svg"), subspace::subspace_svg(&s))?;
    let meta = HashMap::from([
        ("policy".to_string(), policy.id()),
        ("point".to_string(), s.point.clone()),
        ("folds".to_string(), cfg.folds.to_string()),
    ]);
    subspace::write_directions(&a.out.join("directions.safetensors"), &s, meta)?;
    eprintln!("wording subspace of {} -> {}", policy.id(), a.out.display());
    Ok(())
}
