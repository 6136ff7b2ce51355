//! `paravla sim ...`: replay, success checks and throughput of the LIBERO-Goal simulator.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context as _, Result};
use clap::{Args, Subcommand};
use serde_json::{json, Value};
use sim::tasks::STATE_LEN;
use sim::{Scene, World};

#[derive(Subcommand)]
pub enum SimCommand {
    /// Replays actions from an init state (LIBERO episode start) and writes states, 8-d
    /// observations and success per step.
    Replay(ReplayArgs),
    /// Evaluates the task's goal on states (fixture poses applied, forward kinematics).
    Success(SuccessArgs),
    /// Control steps per second of batched worlds, optionally rendering both cameras.
    Bench(BenchArgs),
    /// Renders a camera frame of an init state to PNG (top row first, as seen).
    Render(RenderArgs),
    /// Fresh episode starts for a task (LIBERO's placement of its BDDL :init, seeded), for
    /// training away from the 50 official init states; each accepted start satisfies :init, has
    /// no interpenetration over 1 mm and is at rest after the wait steps (docs/sim.md).
    SampleInit(SampleInitArgs),
}

#[derive(Args)]
pub struct SampleInitArgs {
    #[arg(long)]
    task: String,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 50)]
    count: usize,
    /// JSON list of {state: [79], fixture_poses: {body: {pos, quat_wxyz}}, seed, index}.
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 10)]
    wait_steps: usize,
    #[command(flatten)]
    assets: AssetArgs,
}

#[derive(Args)]
pub struct RenderArgs {
    #[arg(long)]
    task: String,
    #[arg(long, default_value_t = 0)]
    init_state: usize,
    /// Fixture poses of this episode (default: the init-state index).
    #[arg(long)]
    fixture_episode: Option<usize>,
    /// agentview or robot0_eye_in_hand.
    #[arg(long, default_value = "agentview")]
    camera: String,
    #[arg(long, default_value_t = 224)]
    size: usize,
    /// Rotate 180° as openpi/lerobot feed LIBERO policies (`raw[::-1, ::-1]`).
    #[arg(long)]
    policy_view: bool,
    /// Step this many wait actions (`[0]*6 + [-1]`) first and render the observation a policy
    /// then reads (robosuite's observation time, as the evaluator renders it): `--wait-steps 10`
    /// is the first frame an evaluated policy sees.
    #[arg(long, default_value_t = 0)]
    wait_steps: usize,
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    assets: AssetArgs,
}

#[derive(Args)]
pub struct AssetArgs {
    /// LIBERO asset folder (holds libero/ and robosuite/); default $PARAVLA_LIBERO_ASSETS or
    /// third_party/libero-assets.
    #[arg(long)]
    assets: Option<PathBuf>,
}

impl AssetArgs {
    fn scene(&self) -> Result<Scene> {
        let dir = self
            .assets
            .clone()
            .unwrap_or_else(sim::scene::default_assets_dir);
        Ok(Scene::load(&dir)?)
    }
}

#[derive(Args)]
pub struct ReplayArgs {
    /// A recorded demonstration (`paravla demos record`): its task, init state, fixture poses,
    /// wait steps and actions; checks that the replay reproduces its states and its success.
    #[arg(long, conflicts_with_all = ["task", "actions", "state", "init_state"])]
    demo: Option<PathBuf>,
    /// Task id (0..9) or name.
    #[arg(long, required_unless_present = "demo")]
    task: Option<String>,
    /// Row K of the task's init states.
    #[arg(long, conflicts_with = "state")]
    init_state: Option<usize>,
    /// A JSON file with the 79 numbers [time, qpos(41), qvel(37)].
    #[arg(long)]
    state: Option<PathBuf>,
    /// Fixture poses of this openpi episode (default: the init-state index, else 0).
    #[arg(long)]
    fixture_episode: Option<usize>,
    /// A JSON file [[7 floats], ...].
    #[arg(long, required_unless_present = "demo")]
    actions: Option<PathBuf>,
    /// States, observations and success per step (JSON).
    #[arg(long, required_unless_present = "demo")]
    out: Option<PathBuf>,
    #[command(flatten)]
    assets: AssetArgs,
}

#[derive(Args)]
pub struct SuccessArgs {
    #[arg(long)]
    task: String,
    /// A JSON file [{"state": [79 numbers], "fixture_episode": E}, ...] (E defaults to 0).
    #[arg(long)]
    states: PathBuf,
    #[command(flatten)]
    assets: AssetArgs,
}

#[derive(Args)]
pub struct BenchArgs {
    /// Comma-separated world counts.
    #[arg(long, default_value = "1,2,8", value_delimiter = ',')]
    envs: Vec<usize>,
    /// Control steps per world.
    #[arg(long, default_value_t = 100)]
    steps: usize,
    /// Worker threads (0: all cores).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Render both cameras of every world at this size.
    #[arg(long)]
    render: Option<usize>,
    /// Render every k-th control step (8 = at each replanning step of an 8-step chunk).
    #[arg(long, default_value_t = 1)]
    render_every: usize,
    /// Render modes to time, comma-separated: exact, fast, fast-msaa (docs/sim.md).
    #[arg(long, default_value = "exact", value_delimiter = ',', value_parser = parse_render_mode)]
    render_mode: Vec<sim::render::RenderMode>,
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    assets: AssetArgs,
}

/// clap's parser of `--render-mode`.
pub fn parse_render_mode(s: &str) -> std::result::Result<sim::render::RenderMode, String> {
    sim::render::RenderMode::parse(s).map_err(|e| e.to_string())
}

fn read_json(path: &Path) -> Result<Value> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{} is not valid JSON", path.display()))
}

fn numbers<const N: usize>(v: &Value, what: &str) -> Result<[f64; N]> {
    let arr = v
        .as_array()
        .with_context(|| format!("{what}: expected an array of {N} numbers"))?;
    if arr.len() != N {
        bail!("{what}: {} numbers, expected {N}", arr.len());
    }
    let mut out = [0.0; N];
    for (i, x) in arr.iter().enumerate() {
        out[i] = x
            .as_f64()
            .with_context(|| format!("{what}[{i}] is not a number"))?;
        if !out[i].is_finite() {
            bail!("{what}[{i}] is not finite");
        }
    }
    Ok(out)
}

fn fixture(scene: &Scene, e: usize) -> Result<&sim::FixturePoses> {
    scene.fixtures.get(e).with_context(|| {
        format!(
            "fixture episode {e} is out of range (0..{})",
            scene.fixtures.len()
        )
    })
}

pub fn run(cmd: SimCommand) -> Result<()> {
    match cmd {
        SimCommand::Replay(a) if a.demo.is_some() => replay_demo(&a)?,
        SimCommand::Replay(a) => {
            let scene = a.assets.scene()?;
            let task = scene.task(a.task.as_deref().unwrap())?;
            let actions_path = a.actions.clone().unwrap();
            let state: [f64; STATE_LEN] = match (&a.state, a.init_state) {
                (Some(p), _) => numbers(&read_json(p)?, &p.display().to_string())?,
                (None, Some(k)) => *task.init_states.get(k).with_context(|| {
                    format!(
                        "init state {k} is out of range (0..{})",
                        task.init_states.len()
                    )
                })?,
                (None, None) => bail!("give --init-state K or --state FILE.json"),
            };
            let e = a.fixture_episode.or(a.init_state).unwrap_or(0);
            let actions_v = read_json(&actions_path)?;
            let list = actions_v.as_array().with_context(|| {
                format!("{}: expected [[7 floats], ...]", actions_path.display())
            })?;
            let actions = list
                .iter()
                .enumerate()
                .map(|(i, v)| numbers::<7>(v, &format!("{} row {i}", actions_path.display())))
                .collect::<Result<Vec<_>>>()?;
            let mut w = World::new(&scene, task)?;
            let first = w.reset(&scene, task, &state, fixture(&scene, e)?)?;
            let mut rows = vec![w.row(&first)];
            let mut failed = None;
            for (k, act) in actions.iter().enumerate() {
                let out = w.step(act);
                rows.push(w.row(&out));
                if let Some(warning) = out.warning {
                    failed = Some((k, warning));
                    break;
                }
            }
            let out = a.out.as_ref().unwrap();
            std::fs::write(out, serde_json::to_string(&rows)?)
                .with_context(|| format!("writing {}", out.display()))?;
            if let Some((k, warning)) = failed {
                bail!(
                    "step {k} (action row {k} of {}): {warning}; {} rows up to it written to {}",
                    actions_path.display(),
                    rows.len(),
                    out.display()
                );
            }
            eprintln!(
                "{} steps of task {} ({}); success at the end: {}",
                actions.len(),
                task.id,
                task.name,
                rows.last().unwrap().success
            );
        }
        SimCommand::Success(a) => {
            let scene = a.assets.scene()?;
            let task = scene.task(&a.task)?;
            let v = read_json(&a.states)?;
            let list = v.as_array().with_context(|| {
                format!(
                    "{}: expected [{{\"state\": [...], \"fixture_episode\": E}}, ...]",
                    a.states.display()
                )
            })?;
            let mut w = World::new(&scene, task)?;
            let mut out = Vec::new();
            for (i, item) in list.iter().enumerate() {
                let what = format!("{} item {i}", a.states.display());
                let s: [f64; STATE_LEN] = numbers(
                    item.get("state")
                        .with_context(|| format!("{what}: no `state`"))?,
                    &format!("{what} state"),
                )?;
                let e = match item.get("fixture_episode") {
                    None => 0,
                    Some(x) => x.as_u64().with_context(|| {
                        format!("{what}: fixture_episode must be a non-negative integer")
                    })? as usize,
                };
                out.push(w.success_of(&s, fixture(&scene, e)?)?);
            }
            println!("{}", serde_json::to_string(&out)?);
        }
        SimCommand::Bench(a) => {
            let scene = a.assets.scene()?;
            let mut rows = Vec::new();
            let modes = if a.render.is_some() {
                a.render_mode.clone()
            } else {
                vec![sim::render::RenderMode::Exact]
            };
            for &mode in &modes {
                for &n in &a.envs {
                    let b = sim::bench::run(
                        &scene,
                        n,
                        a.steps,
                        a.threads,
                        a.render.map(|s| (s, a.render_every)),
                        mode,
                    )?;
                    if !a.json {
                        let r = a
                            .render
                            .map(|s| {
                                format!(
                                    "  render 2x{s}² every {} step(s), {}",
                                    a.render_every,
                                    mode.name()
                                )
                            })
                            .unwrap_or_default();
                        println!(
                            "envs {:>3}  threads {:>2}{r}  {:>8.1} control steps/s  ({:.1} per thread, {} steps in {:.2} s)",
                            b.envs,
                            b.threads,
                            b.steps_per_second,
                            b.steps_per_second / b.threads.min(b.envs) as f64,
                            b.envs * b.steps,
                            b.seconds
                        );
                    }
                    rows.push(json!({"envs": b.envs, "threads": b.threads, "steps": b.steps, "seconds": b.seconds, "steps_per_second": b.steps_per_second, "render_mode": a.render.map(|_| mode.name())}));
                }
            }
            if a.json {
                println!(
                    "{}",
                    serde_json::to_string_pretty(
                        &json!({"render": a.render, "render_every": a.render_every, "results": rows})
                    )?
                );
            } else {
                println!("one control step = 25 MuJoCo substeps + OSC; robosuite/LIBERO on a 2-core VM: ~58 steps/s, 4.2 with two 224² cameras (docs/sim.md)");
            }
        }
        SimCommand::SampleInit(a) => sample_init(a)?,
        SimCommand::Render(a) => {
            let scene = a.assets.scene()?;
            let task = scene.task(&a.task)?;
            let state = *task.init_states.get(a.init_state).with_context(|| {
                format!(
                    "init state {} is out of range (0..{})",
                    a.init_state,
                    task.init_states.len()
                )
            })?;
            let mut w = World::new(&scene, task)?;
            w.reset(
                &scene,
                task,
                &state,
                fixture(&scene, a.fixture_episode.unwrap_or(a.init_state))?,
            )?;
            for k in 0..a.wait_steps {
                if k + 1 == a.wait_steps {
                    w.capture_frame_state();
                }
                w.step(&sim::WAIT_ACTION);
            }
            let mut r = sim::render::Renderer::new(&scene, a.size)?;
            let mut rgb = r.render(&mut w, sim::render::Camera::parse(&a.camera)?)?;
            if a.policy_view {
                rgb = sim::render::rotate_180(&rgb, a.size);
            }
            let file = std::fs::File::create(&a.out)
                .with_context(|| format!("creating {}", a.out.display()))?;
            let mut enc =
                png::Encoder::new(std::io::BufWriter::new(file), a.size as u32, a.size as u32);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            enc.write_header()?.write_image_data(&rgb)?;
            eprintln!(
                "{} {}x{} of task {} init state {} -> {}",
                a.camera,
                a.size,
                a.size,
                task.id,
                a.init_state,
                a.out.display()
            );
        }
    }
    Ok(())
}

/// Replays a recorded demonstration from its start (init state, fixture poses, wait steps) and
/// checks every step's 8-d state and the final success against the recording.
fn replay_demo(a: &ReplayArgs) -> Result<()> {
    let path = a.demo.as_ref().unwrap();
    let r = eval::demos::replay(&a.assets.scene()?, path)?;
    if let Some(o) = &a.out {
        std::fs::write(o, serde_json::to_string(&r.rows)?)
            .with_context(|| format!("writing {}", o.display()))?;
    }
    println!(
        "{}: task {} ({}), {} steps; max |state − recorded| {:.2e}; success at the end: {} (first at policy step {:?})",
        path.display(),
        r.demo.meta.task_id,
        r.task_name,
        r.demo.action.len(),
        r.max_state_err,
        r.success,
        r.first_success
    );
    if !r.success {
        bail!(
            "{}: the replay does not reproduce the recorded success",
            path.display()
        );
    }
    if !r.is_exact() {
        bail!(
            "{}: the replayed states differ from the recording by {:e}",
            path.display(),
            r.max_state_err
        );
    }
    Ok(())
}

/// `paravla sim sample-init`: the starts, and the same checks on the official init states for
/// comparison.
fn sample_init(a: SampleInitArgs) -> Result<()> {
    use sim::sample::{self, SampleConfig};
    let scene = a.assets.scene()?;
    let task = scene.task(&a.task)?;
    let cfg = SampleConfig {
        seed: a.seed,
        count: a.count,
        wait_steps: a.wait_steps,
        ..Default::default()
    };
    let (starts, rejected) = sample::sample_starts(&scene, task, &cfg)?;
    let rows: Vec<Value> = starts
        .iter()
        .map(|s| {
            json!({
                "state": s.state.to_vec(),
                "fixture_poses": s.fixture_poses,
                "seed": s.seed,
                "index": s.index,
            })
        })
        .collect();
    std::fs::write(&a.out, serde_json::to_string(&rows)? + "\n")
        .with_context(|| format!("writing {}", a.out.display()))?;
    // the official states under the same checks (fixture episode = init state, as evaluated)
    let mut w = World::new(&scene, task)?;
    let init = sample::init_conditions(&w, task)?;
    let (mut holds, mut pen, mut speed) = (0, 0.0f64, 0.0f64);
    for (i, s) in task.init_states.iter().enumerate() {
        let c = sample::check(
            &scene,
            task,
            &mut w,
            &init,
            s,
            &scene.fixtures[i],
            a.wait_steps,
        )?;
        holds += c.init_holds as usize;
        pen = pen.max(c.penetration);
        speed = speed.max(c.speed);
    }
    let spen = starts
        .iter()
        .map(|s| s.check.penetration)
        .fold(0.0, f64::max);
    let sspeed = starts.iter().map(|s| s.check.speed).fold(0.0, f64::max);
    eprintln!(
        "task {} ({}): {} starts (seed {}) -> {}; {} draws rejected {:?}; deepest interpenetration {:.3} mm, fastest object after {} wait steps {:.1e} m/s",
        task.id,
        task.name,
        starts.len(),
        a.seed,
        a.out.display(),
        rejected.values().sum::<usize>(),
        rejected,
        spen * 1e3,
        a.wait_steps,
        sspeed
    );
    eprintln!(
        "the {} official init states: :init holds in {holds}; deepest interpenetration {:.3} mm, fastest object {:.1e} m/s",
        task.init_states.len(),
        pen * 1e3,
        speed
    );
    Ok(())
}
