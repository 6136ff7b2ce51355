//! `paravla eval` and `paravla report`.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::{bail, Context as _, Result};
use clap::Args;
use eval::episodes::{self, Filter, Suite};
use eval::report::{self, ReportOptions};
use eval::runner::{self, RunConfig};

#[derive(Args)]
pub struct EvalArgs {
    /// libero-goal (10 tasks × 50 init states) or libero-para (4,092 paraphrases).
    #[arg(long, default_value = "libero-para")]
    suite: String,
    /// noop, scripted, replay:FILE, a checkpoint folder, or ws://HOST:PORT (a policy served
    /// over openpi's websocket protocol: `paravla serve`, openpi's serve_policy.py, ...).
    #[arg(long, default_value = "noop")]
    policy: String,
    /// ws:// policies: actions of each returned chunk executed before asking again (openpi's
    /// LIBERO client: 5).
    #[arg(long)]
    replan_steps: Option<usize>,
    /// ws:// policies: how observations are sent (openpi-libero: the 256² renders rotated 180°
    /// and resized with padding to 224, the 8-d state, the prompt; docs/serve.md).
    #[arg(long)]
    obs_format: Option<String>,
    /// ws:// policies: seconds to keep retrying a server that refuses connections.
    #[arg(long)]
    connect_timeout: Option<f64>,
    /// ws:// policies: seconds to wait for one reply.
    #[arg(long)]
    server_timeout: Option<f64>,
    /// An instruction set instead of a suite: CSV with header `task,init_state,instruction`
    /// (optional `fixture_episode,key`) or JSONL with those fields; runs exactly its rows
    /// (docs/results.md).
    #[arg(long)]
    instructions: Option<PathBuf>,
    /// Episodes from sampled starts (`paravla sim sample-init`) of the one `--task`, with its
    /// canonical instruction, instead of a suite's official init states.
    #[arg(long, conflicts_with = "instructions")]
    starts: Option<PathBuf>,
    /// Results file (JSON lines, appended; an existing file is resumed).
    #[arg(long, default_value = "results.jsonl")]
    out: PathBuf,
    /// Only these LIBERO-Goal task ids (comma-separated).
    #[arg(long, value_delimiter = ',')]
    task: Vec<usize>,
    /// Only this axis (act, obj, comp; canonical for libero-goal).
    #[arg(long)]
    axis: Option<String>,
    /// Only this LIBERO-Para cell `obj_type|act_type`.
    #[arg(long)]
    cell: Option<String>,
    /// Init states 0..N of every task only (LIBERO's num_trials_per_task; LIBERO-Para's
    /// episodes all start from init state 0).
    #[arg(long)]
    trials_per_task: Option<usize>,
    /// The first N episodes (after the filters).
    #[arg(long)]
    limit: Option<usize>,
    /// K/N: every N-th episode from K, for running shards on many machines.
    #[arg(long)]
    shard: Option<String>,
    /// Worlds stepped in parallel.
    #[arg(long, default_value_t = 8)]
    envs: usize,
    /// Simulation and render threads (0: all cores).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Frames: `exact` (robosuite's), `fast` (no MSAA: about 2× faster on llvmpipe, 26–31 dB
    /// PSNR from robosuite's) or `fast-msaa` (robosuite's frames in a size×size buffer); docs/sim.md
    /// "Render modes".
    #[arg(long, default_value = "exact", value_parser = crate::sim_cli::parse_render_mode)]
    render_mode: sim::render::RenderMode,
    /// Base seed; each episode's seed derives from it and the episode key.
    #[arg(long, default_value_t = 7)]
    seed: u64,
    #[arg(long, default_value_t = 300)]
    max_steps: usize,
    /// Closed-loop activation patching at this point of the policy (`paravla probe patch`
    /// lists them; ParaVLA: text_kv, block<l>.text_kv): every call also runs the task's
    /// canonical instruction on the same observation and patches its state there into the
    /// episode's run.
    #[arg(long)]
    patch: Option<String>,
    /// Each finished episode's trace into DIR/<episode key>/: the executed actions (wait steps
    /// included: `sim replay --actions` replays them), the state after each step, and at each
    /// policy call the two frames the policy saw as one PNG (docs/results.md, "Episode traces").
    #[arg(long, value_name = "DIR")]
    trace: Option<PathBuf>,
    /// Closed-loop wording-subspace removal from a `paravla probe subspace` output folder:
    /// each episode's instruction runs with that folder's directions removed, those of the fold
    /// where its task is held out.
    #[arg(long, value_name = "DIR")]
    remove_subspace: Option<PathBuf>,
    /// Which directions --remove-subspace removes: wording, random or task.
    #[arg(long, default_value = "wording", requires = "remove_subspace")]
    removal: String,
    /// Route conflict (policies with two language routes: GSR, Native+T5): NATIVE/TEXT, what
    /// the VLM's language input and the text encoder read: c (the episode's instruction), w (a
    /// wrong one: another task's of the same rewrite type), neutral (native: the neutral
    /// prompt), off (text: the grounding off). The seed's: c/c, w/c, c/w, w/w, neutral/off.
    #[arg(long, value_name = "NATIVE/TEXT")]
    routes: Option<String>,
    #[arg(long, default_value_t = 10)]
    wait_steps: usize,
    /// The GPU of model policies (built-in policies need none).
    #[command(flatten)]
    device: crate::DeviceArgs,
    /// LIBERO asset folder (default $PARAVLA_LIBERO_ASSETS or third_party/libero-assets).
    #[arg(long)]
    assets: Option<PathBuf>,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

#[derive(Args)]
pub struct ReportArgs {
    /// Results files (JSON lines from `paravla eval`, or CSV with episode_key,success), pooled.
    #[arg(required = true)]
    results: Vec<PathBuf>,
    /// Results of another run to compare with (paired by episode and seed).
    #[arg(long, num_args = 1..)]
    baseline: Vec<PathBuf>,
    /// Canonical LIBERO-Goal results: adds the paraphrase drop (each LIBERO-Para episode against
    /// the canonical episode of its task and init state).
    #[arg(long, num_args = 1..)]
    canonical: Vec<PathBuf>,
    /// PRIDE α values besides 0, 0.25, 0.5, 0.75, 1.
    #[arg(long)]
    alpha: Vec<f64>,
    /// json or md.
    #[arg(long, default_value = "json")]
    format: String,
    /// Write sr_per_axis.svg and pride_vs_alpha.svg into this folder.
    #[arg(long)]
    plots: Option<PathBuf>,
    #[arg(long, default_value_t = 10_000)]
    bootstrap: usize,
    #[arg(long, default_value_t = 0)]
    bootstrap_seed: u64,
    /// Instruction sets the results ran (`eval --instructions`), so their episodes are known.
    #[arg(long, num_args = 1..)]
    instructions: Vec<PathBuf>,
    /// Pool result files of different policies (refused by default: their identity sidecars
    /// name the policy).
    #[arg(long)]
    pool: bool,
}

pub fn eval(a: EvalArgs) -> Result<()> {
    let suite = Suite::parse(&a.suite)?;
    let policies = crate::policies(&a.device)?;
    let scene = sim::Scene::load(
        &a.assets
            .clone()
            .unwrap_or_else(sim::scene::default_assets_dir),
    )?;
    let all = match (&a.instructions, suite) {
        _ if a.starts.is_some() => {
            let [t] = a.task[..] else {
                bail!("--starts needs exactly one --task (a starts file belongs to one task)");
            };
            let task = scene
                .tasks
                .get(t)
                .with_context(|| format!("--task {t}: LIBERO-Goal has tasks 0..=9"))?;
            let bodies: Vec<String> = scene.fixtures[0].keys().cloned().collect();
            episodes::from_starts(a.starts.as_ref().unwrap(), task, &bodies)?
        }
        (Some(f), _) => episodes::from_instructions(f, &scene.tasks, scene.fixtures.len())?,
        (None, Suite::LiberoGoal) => episodes::libero_goal(&scene.tasks),
        (None, Suite::LiberoPara) => episodes::libero_para()?,
        (None, Suite::Instructions) => bail!("--suite instructions needs --instructions FILE"),
    };
    let filter = Filter {
        tasks: a.task.clone(),
        axis: a.axis.clone(),
        cell: a.cell.clone(),
        trials_per_task: a.trials_per_task,
        limit: a.limit,
        shard: a.shard.as_deref().map(episodes::parse_shard).transpose()?,
    };
    if let Some(t) = a.task.iter().find(|&&t| t >= scene.tasks.len()) {
        bail!(
            "--task {t}: LIBERO-Goal has tasks 0..={} ({})",
            scene.tasks.len() - 1,
            scene
                .tasks
                .iter()
                .map(|t| format!("{} {}", t.id, t.name))
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    let eps = filter.apply(all);
    if eps.is_empty() {
        bail!("no episodes match the filters");
    }
    let mut policy = if a.policy.starts_with("ws://") {
        let mut c = serve::ClientConfig::default();
        if let Some(f) = a.obs_format.as_deref() {
            if f != "openpi-libero" {
                bail!("--obs-format {f}: the one format is openpi-libero");
            }
        }
        if let Some(k) = a.replan_steps {
            c.replan_steps = k;
        }
        if let Some(s) = a.connect_timeout {
            c.connect_timeout = std::time::Duration::from_secs_f64(s.max(0.0));
        }
        if let Some(s) = a.server_timeout {
            c.timeout = std::time::Duration::from_secs_f64(s.max(0.001));
        }
        Box::new(serve::RemotePolicy::connect(&a.policy, c)?) as Box<dyn policy::Policy>
    } else {
        if a.replan_steps.is_some()
            || a.obs_format.is_some()
            || a.connect_timeout.is_some()
            || a.server_timeout.is_some()
        {
            bail!("--replan-steps, --obs-format, --connect-timeout and --server-timeout are for ws:// policies");
        }
        policies.load(&a.policy)?
    };
    if let Some(p) = &a.patch {
        let points = policy.patch_points();
        if !points.contains(p) {
            bail!(
                "--patch {p}: {} has {}",
                policy.id(),
                if points.is_empty() {
                    "no patch points".to_string()
                } else {
                    format!("the patch points {}", points.join(", "))
                }
            );
        }
    }
    if let Some(dir) = &a.remove_subspace {
        let (point, folds) = eval::subspace::read_removal(dir, &a.removal)
            .with_context(|| format!("--remove-subspace {}", dir.display()))?;
        let map = eval::subspace::removal_map(
            &folds,
            eps.iter().map(|e| (e.task_id, e.instruction.as_str())),
        )
        .with_context(|| format!("--remove-subspace {}", dir.display()))?;
        // the policy's identity then names the removal, so the run never pools with a plain one
        policy
            .set_removal(&point, map)
            .map_err(|e| anyhow::anyhow!("--remove-subspace {}: {e}", dir.display()))?;
    }
    let (stop, bar) = stop_and_progress(eps.len(), a.quiet)?;
    let cfg = RunConfig {
        envs: a.envs,
        threads: a.threads,
        base_seed: a.seed,
        wait_steps: a.wait_steps,
        max_steps: a.max_steps,
        results: a.out.clone(),
        patch: a.patch.clone(),
        render_mode: a.render_mode,
        trace: a.trace.clone(),
    };
    let mut routed = match &a.routes {
        None => None,
        Some(r) => {
            let routes = eval::routes::Routes::parse(r).context("--routes")?;
            let wrong = eval::routes::wrong_instructions(&eps).context("--routes")?;
            Some(eval::routes::Routed::new(policy.as_mut(), routes, wrong).context("--routes")?)
        }
    };
    let run_policy: &mut dyn policy::Policy = match routed.as_mut() {
        Some(r) => r,
        None => policy.as_mut(),
    };
    let summary = runner::run(&scene, run_policy, &eps, &cfg, &stop, |p| {
        bar.set_position(p.finished as u64);
        bar.set_message(format!("{} successes this run", p.successes));
    })
    .with_context(|| {
        format!(
            "the run stopped; its finished episodes are in {} and the same command resumes it",
            a.out.display()
        )
    })?;
    bar.finish_and_clear();
    eprintln!(
        "{} episodes of {} ({}): {} run now ({} successes{}), {} already in {}{}",
        eps.len(),
        if a.starts.is_some() {
            // canonical instructions from sampled starts, whatever --suite says
            "libero-goal from sampled starts"
        } else if a.instructions.is_some() {
            "the instruction set"
        } else {
            suite.name()
        },
        policy.id(),
        summary.ran,
        summary.successes,
        if summary.errors > 0 {
            format!(", {} errors", summary.errors)
        } else {
            String::new()
        },
        summary.skipped,
        a.out.display(),
        if summary.stopped {
            "; stopped by Ctrl-C, rerun the same command to resume"
        } else {
            ""
        }
    );
    if summary.stopped {
        // the finished episodes are saved; 130 = interrupted by SIGINT
        std::process::exit(130);
    }
    let r = report::of_run(&a.out, &eps)?;
    eprintln!(
        "SR {:.1}% of {}{}{}",
        r.all.sr,
        r.all.n,
        r.all
            .pride_at(0.5)
            .map(|p| format!(", PRIDE(0.5) {:.1}", p.rounded))
            .unwrap_or_default(),
        if r.errors > 0 {
            format!(
                " ({} episodes could not be judged: error records, excluded)",
                r.errors
            )
        } else {
            String::new()
        }
    );
    if r.errors > 0 {
        bail!(
            "{} of the run's episodes ended in errors (see their `error` field in {}); rerun to retry them",
            r.errors,
            a.out.display()
        );
    }
    Ok(())
}

/// The records of `files`, pooled; files of different policies (by their identity sidecars)
/// are refused unless `pool_policies`.
fn read_all(files: &[PathBuf], pool_policies: bool) -> Result<Vec<report::Record>> {
    let mut policies: Vec<(String, &PathBuf)> = Vec::new();
    for f in files {
        if let Some(id) = eval::results::read_identity(f)? {
            if !policies.iter().any(|(p, _)| *p == id.policy) {
                policies.push((id.policy, f));
            }
        }
    }
    if policies.len() > 1 && !pool_policies {
        bail!(
            "these results are of different policies ({}); pass --pool to pool them anyway",
            policies
                .iter()
                .map(|(p, f)| format!("{}: {p}", f.display()))
                .collect::<Vec<_>>()
                .join("; ")
        );
    }
    let parts = files
        .iter()
        .map(|f| Ok((f.display().to_string(), report::read_results(f)?)))
        .collect::<Result<Vec<_>>>()?;
    Ok(report::pool(&parts)?)
}

pub fn report_cmd(a: ReportArgs) -> Result<()> {
    // LIBERO-Goal keys need the task list only (no assets): the vendored task files suffice
    let tasks = sim::tasks::tasks()?;
    let mut idx = episodes::index(&tasks)?;
    let fixture_episodes = sim::tasks::fixture_episodes()?.len();
    for f in &a.instructions {
        for e in episodes::from_instructions(f, &tasks, fixture_episodes)? {
            idx.insert(e.key.clone(), e);
        }
    }
    let recs = read_all(&a.results, a.pool)?;
    let base = if a.baseline.is_empty() {
        None
    } else {
        Some(read_all(&a.baseline, a.pool)?)
    };
    // episodes run from sampled starts (`eval --starts`) are named by their key
    for r in recs.iter().chain(base.iter().flatten()) {
        if !idx.contains_key(&r.key) {
            if let Some(e) = episodes::from_start_key(&r.key, &tasks) {
                idx.insert(r.key.clone(), e);
            }
        }
    }
    let opts = ReportOptions {
        extra_alphas: a.alpha.clone(),
        bootstrap_draws: a.bootstrap,
        bootstrap_seed: a.bootstrap_seed,
    };
    let mut v = report::build(&recs, &idx, base.as_deref(), &opts)?;
    if !a.canonical.is_empty() {
        v.paraphrase_drop = Some(report::paraphrase_drop(
            &recs,
            &idx,
            &read_all(&a.canonical, a.pool)?,
        )?);
    }
    match a.format.as_str() {
        "json" => println!("{}", serde_json::to_string_pretty(&v.to_json())?),
        "md" | "markdown" => print!("{}", report::markdown(&v)),
        f => bail!("unknown --format `{f}` (json or md)"),
    }
    if let Some(dir) = &a.plots {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let (bars, line) = report::svg_plots(&v);
        std::fs::write(dir.join("sr_per_axis.svg"), bars)?;
        std::fs::write(dir.join("pride_vs_alpha.svg"), line)?;
    }
    Ok(())
}

#[derive(clap::Subcommand)]
pub enum DemosCommand {
    /// Runs the scripted expert on LIBERO-Goal init states and writes every successful episode
    /// (both camera frames, 8-d state, 7-d action per step) as one safetensors file; failures
    /// are counted in meta.json, not saved. Resumes where it stopped.
    Record(DemosRecordArgs),
    /// A policy's open-loop action error on demonstrations (held-out ones: recorded from other
    /// sampled starts): at every --every-th step its whole chunk against the demonstrated
    /// actions, per action dimension and per task (docs/demonstrations.md).
    ActionError(DemosActionErrorArgs),
}

#[derive(Args)]
pub struct DemosActionErrorArgs {
    /// A checkpoint folder (or any policy spec that reads frames).
    #[arg(long)]
    policy: String,
    /// A demonstrations folder (`paravla demos record`).
    #[arg(long)]
    data: PathBuf,
    /// Only these episodes of the folder: A-B (inclusive, from 0) or A.
    #[arg(long)]
    episodes: Option<String>,
    /// Ask at every this many steps of each episode (from step 0).
    #[arg(long, default_value_t = 10)]
    every: usize,
    /// Observations per policy call.
    #[arg(long, default_value_t = 16)]
    batch: usize,
    /// Flow noise: episode i's calls draw theirs from (seed + i, step).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Also write the report as JSON here.
    #[arg(long)]
    out: Option<PathBuf>,
    #[command(flatten)]
    device: crate::DeviceArgs,
}

#[derive(Args)]
pub struct DemosRecordArgs {
    /// `all` or comma-separated LIBERO-Goal task ids.
    #[arg(long, default_value = "all")]
    tasks: String,
    /// Init states 0..N of each task (with --starts: the first N starts).
    #[arg(long, default_value_t = 50)]
    episodes_per_task: usize,
    /// Record from sampled starts (`paravla sim sample-init`) of the one task in --tasks
    /// instead of its official init states (which are the evaluation set).
    #[arg(long)]
    starts: Option<PathBuf>,
    #[arg(long)]
    out: PathBuf,
    /// Frame size of both cameras (224 or 256).
    #[arg(long, default_value_t = 224)]
    size: usize,
    #[arg(long, default_value_t = 8)]
    envs: usize,
    /// Simulation and render threads (0: all cores).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Frames: `exact` (robosuite's), `fast` (no MSAA: about 2× faster on llvmpipe, 26–31 dB
    /// PSNR from robosuite's) or `fast-msaa` (robosuite's frames in a size×size buffer); docs/sim.md
    /// "Render modes".
    #[arg(long, default_value = "exact", value_parser = crate::sim_cli::parse_render_mode)]
    render_mode: sim::render::RenderMode,
    #[arg(long, default_value_t = 7)]
    seed: u64,
    #[arg(long, default_value_t = 300)]
    max_steps: usize,
    /// DART: execute each action with Gaussian noise of this σ on its six end-effector
    /// dimensions (clipped to [-1, 1]; drawn from the episode's seed and step) while the
    /// expert's own action is recorded as the label, so the data covers the states a
    /// slightly-off policy reaches; 0 records the expert's own rollouts.
    #[arg(long, default_value_t = 0.0)]
    action_noise: f64,
    #[arg(long)]
    assets: Option<PathBuf>,
    #[arg(long)]
    quiet: bool,
}

pub fn demos(c: DemosCommand) -> Result<()> {
    let a = match c {
        DemosCommand::Record(a) => a,
        DemosCommand::ActionError(a) => return action_error(a),
    };
    let scene = sim::Scene::load(
        &a.assets
            .clone()
            .unwrap_or_else(sim::scene::default_assets_dir),
    )?;
    let all: Vec<usize> = (0..scene.tasks.len()).collect();
    let tasks: Vec<usize> = if a.tasks == "all" {
        let (ok, skip): (Vec<usize>, Vec<usize>) = all
            .into_iter()
            .partition(|t| eval::scripted::Scripted::supported(*t));
        if !skip.is_empty() {
            eprintln!("no scripted program yet for tasks {skip:?}: skipped");
        }
        ok
    } else {
        a.tasks
            .split(',')
            .map(|t| {
                let t: usize = t
                    .trim()
                    .parse()
                    .with_context(|| format!("--tasks: {t:?} is not a task id"))?;
                if t >= scene.tasks.len() {
                    bail!("--tasks: no task {t} (0..{})", scene.tasks.len());
                }
                if !eval::scripted::Scripted::supported(t) {
                    bail!(
                        "--tasks: no scripted program for task {t} ({}) yet",
                        scene.tasks[t].name
                    );
                }
                Ok(t)
            })
            .collect::<Result<_>>()?
    };
    let eps: Vec<episodes::Episode> = match &a.starts {
        Some(f) => {
            let [t] = tasks[..] else {
                bail!("--starts needs exactly one task in --tasks (a starts file belongs to one task)");
            };
            let bodies: Vec<String> = scene.fixtures[0].keys().cloned().collect();
            let mut eps = episodes::from_starts(f, &scene.tasks[t], &bodies)?;
            eps.truncate(a.episodes_per_task);
            eps
        }
        None => episodes::libero_goal(&scene.tasks)
            .into_iter()
            .filter(|e| tasks.contains(&e.task_id) && e.init_state < a.episodes_per_task)
            .collect(),
    };
    if eps.is_empty() {
        bail!("no episodes to record");
    }
    if !(a.action_noise.is_finite() && a.action_noise >= 0.0) {
        bail!(
            "--action-noise {}: expected a σ of 0 or more",
            a.action_noise
        );
    }
    // a folder holds one kind of rollout: resuming with another σ would mix them
    let meta = a.out.join("meta.json");
    if let Ok(text) = std::fs::read_to_string(&meta) {
        let v: serde_json::Value =
            serde_json::from_str(&text).with_context(|| format!("{}", meta.display()))?;
        let had = v["action_noise"].as_f64().unwrap_or(0.0);
        if had != a.action_noise {
            bail!(
                "{} was recorded with --action-noise {had}; this run asks for {}: use another --out",
                meta.display(),
                a.action_noise
            );
        }
    }
    let (stop, bar) = stop_and_progress(eps.len(), a.quiet)?;
    let cfg = RunConfig {
        envs: a.envs,
        threads: a.threads,
        base_seed: a.seed,
        wait_steps: 10,
        max_steps: a.max_steps,
        results: a.out.join("results.jsonl"),
        patch: None,
        render_mode: a.render_mode,
        trace: None,
    };
    let mut policy = eval::scripted::Scripted::default();
    let s = eval::demos::record(
        &scene,
        &mut policy,
        &eps,
        &a.out,
        a.size,
        a.action_noise,
        &cfg,
        &stop,
        |p| bar.set_position(p.finished as u64),
    )?;
    bar.finish_and_clear();
    for (t, c) in &s.per_task {
        println!(
            "task {t} ({}): {} attempted, {} saved, {} failed",
            scene.tasks[*t].name, c.attempted, c.saved, c.failed
        );
    }
    if s.run.stopped {
        eprintln!("stopped by Ctrl-C; rerun the same command to resume");
    }
    Ok(())
}

/// A flag Ctrl-C sets (the runner stops cleanly between steps) and an episode progress bar.
fn stop_and_progress(
    episodes: usize,
    quiet: bool,
) -> Result<(Arc<AtomicBool>, indicatif::ProgressBar)> {
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        ctrlc::set_handler(move || stop.store(true, Ordering::SeqCst))
            .context("installing the Ctrl-C handler")?;
    }
    let bar = if quiet {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(episodes as u64)
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} episodes  {per_sec}  ETA {eta}  {msg}",
        )
        .expect("a valid template"),
    );
    Ok((stop, bar))
}

fn action_error(a: DemosActionErrorArgs) -> Result<()> {
    let episodes = a
        .episodes
        .as_deref()
        .map(train::dataset::parse_range)
        .transpose()?;
    let mut policy = crate::policies(&a.device)?.load(&a.policy)?;
    let o = eval::offline::Options {
        every: a.every,
        batch: a.batch,
        seed: a.seed,
        episodes,
    };
    let r = eval::offline::action_error(policy.as_mut(), &a.data, &o)?;
    println!(
        "{}: {} episodes of {}, every {} steps; chunk {}, executed {}",
        r.policy, r.episodes, r.data, r.every, r.chunk, r.execute
    );
    println!(
        "action std of the data: {} (|Δ|/std over dims {:?})",
        fmt_dims(&r.action_std),
        r.normalized_dims
    );
    println!("| task | instruction | episodes | frames | |Δ|/std (chunk) | |Δ|/std (executed) | gripper sign | mean |Δ| per dim (x y z rx ry rz g) |");
    println!("|---|---|---|---|---|---|---|---|");
    let row = |task: &str, instr: &str, eps: usize, e: &eval::offline::ActionError| {
        println!(
            "| {task} | {instr} | {eps} | {} | {:.4} | {:.4} | {:.3} | {} |",
            e.frames,
            e.normalized,
            e.executed_normalized,
            e.gripper_agreement,
            fmt_dims(&e.abs)
        )
    };
    for t in &r.tasks {
        row(&t.task_id.to_string(), &t.instruction, t.episodes, &t.error);
    }
    row("all", "", r.episodes, &r.overall);
    if let Some(p) = &a.out {
        std::fs::write(p, serde_json::to_string_pretty(&r)? + "\n")
            .with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}

fn fmt_dims(v: &[f64]) -> String {
    v.iter()
        .map(|x| format!("{x:.4}"))
        .collect::<Vec<_>>()
        .join(" ")
}
