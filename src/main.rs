//! `paravla`: the command-line front of the engine, models, simulator and evaluator.

use anyhow::Result;
use clap::{Args, Parser, Subcommand, ValueEnum};
use engine::{BackendChoice, Context, ContextOptions, DType};
use serde_json::json;

mod bench_cli;
mod eval_cli;
mod models_cli;
mod policy_cli;
mod probe_cli;
mod serve_cli;
mod sim_cli;
mod train_cli;

#[derive(Parser)]
#[command(
    name = "paravla",
    version = concat!(env!("CARGO_PKG_VERSION"), " (", env!("PARAVLA_BUILD_COMMIT"), ")"),
    about = "GPU-first engine for language-robust robot policies (ParaVLA, GSR) and LIBERO-Para evaluation"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Adapters, the chosen backend, its features and limits.
    Info(InfoArgs),
    /// Benchmarks.
    #[command(subcommand)]
    Bench(bench_cli::BenchCommand),
    /// The LIBERO-Goal simulator.
    #[command(subcommand)]
    Sim(sim_cli::SimCommand),
    /// Runs a policy on LIBERO-Goal or LIBERO-Para episodes; results appended as they finish.
    Eval(eval_cli::EvalArgs),
    /// SR, Wilson, PRIDE, bootstrap, per-axis/task tables and McNemar from results files.
    Report(eval_cli::ReportArgs),
    /// T5 token features of instructions (or token ids) to safetensors.
    EncodeText(models_cli::EncodeTextArgs),
    /// T5 token ids (EOS included) and pieces of a text.
    Tokenize(models_cli::TokenizeArgs),
    /// DINOv2 features of images (PNG, preprocessed on the GPU) or pixel tensors.
    EncodeImage(models_cli::EncodeImageArgs),
    /// Writes a random-initialised checkpoint.
    #[command(subcommand)]
    Init(policy_cli::InitCommand),
    /// One batched policy call: observations (safetensors) → action chunks (safetensors).
    Act(policy_cli::ActArgs),
    /// A ParaVLA checkpoint made self-contained: encoders copied in (or named relative to it
    /// under --link folders), weights stored as --dtype.
    Pack(policy_cli::PackArgs),
    /// Demonstrations from the scripted expert.
    #[command(subcommand)]
    Demos(eval_cli::DemosCommand),
    /// Trains a policy's expert on demonstrations (resumable run folder), or `train grad`.
    Train(train_cli::TrainArgs),
    /// Serves a policy over openpi's websocket protocol (openpi clients, robots, `eval
    /// --policy ws://...`).
    Serve(serve_cli::ServeArgs),
    /// Diagnostics: the Goal-100 audit, and its metrics from saved arrays.
    #[command(subcommand)]
    Probe(probe_cli::ProbeCommand),
}

#[derive(Args, Clone)]
pub struct DeviceArgs {
    /// wgpu backend: auto, vulkan, metal, dx12 or gl.
    #[arg(long, default_value = "auto")]
    backend: String,
    /// Use the first adapter whose name contains this.
    #[arg(long)]
    adapter: Option<String>,
}

impl DeviceArgs {
    pub fn options(&self) -> Result<ContextOptions> {
        Ok(ContextOptions {
            backend: self.backend.parse()?,
            adapter_name: self.adapter.clone(),
        })
    }

    pub fn context(&self) -> Result<Context> {
        Ok(Context::new(&self.options()?)?)
    }
}

/// The one policy factory of every command: the built-in policies and checkpoint folders (on
/// `device`, opened only when a folder is loaded).
pub fn policies(device: &DeviceArgs) -> Result<policy::Factory> {
    let mut f = policy::Factory::default();
    eval::policies::register(&mut f);
    models::register(&mut f, device.options()?);
    serve::register(&mut f);
    Ok(f)
}

#[derive(Args)]
struct InfoArgs {
    #[command(flatten)]
    device: DeviceArgs,
    #[arg(long)]
    json: bool,
}

#[derive(Clone, Copy, ValueEnum)]
pub enum WeightDtype {
    F32,
    F16,
    Bf16,
}

impl From<WeightDtype> for DType {
    fn from(d: WeightDtype) -> DType {
        match d {
            WeightDtype::F32 => DType::F32,
            WeightDtype::F16 => DType::F16,
            WeightDtype::Bf16 => DType::BF16,
        }
    }
}

/// The Vulkan loader and Mesa print warnings without a runtime directory (headless machines,
/// CI): give the process a private one when none is set.
fn ensure_runtime_dir() {
    let ok = std::env::var_os("XDG_RUNTIME_DIR").is_some_and(|d| std::path::Path::new(&d).is_dir());
    if !ok {
        let dir = std::env::temp_dir().join(format!("paravla-xdg-{}", std::process::id()));
        if std::fs::create_dir_all(&dir).is_ok() {
            #[cfg(unix)]
            {
                use std::os::unix::fs::PermissionsExt;
                let _ = std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o700));
            }
            std::env::set_var("XDG_RUNTIME_DIR", &dir);
        }
    }
}

fn main() -> Result<()> {
    ensure_runtime_dir();
    match Cli::parse().command {
        Command::Info(a) => info(a),
        Command::Bench(c) => bench_cli::run(c),
        Command::Sim(c) => sim_cli::run(c),
        Command::Eval(a) => eval_cli::eval(a),
        Command::Report(a) => eval_cli::report_cmd(a),
        Command::EncodeText(a) => models_cli::encode_text(a),
        Command::Tokenize(a) => models_cli::tokenize(a),
        Command::Init(c) => policy_cli::init(c),
        Command::Act(a) => policy_cli::act(a),
        Command::Pack(a) => policy_cli::pack(a),
        Command::Demos(c) => eval_cli::demos(c),
        Command::EncodeImage(a) => models_cli::encode_image(a),
        Command::Train(a) => train_cli::run(a),
        Command::Serve(a) => serve_cli::serve(a),
        Command::Probe(c) => probe_cli::run(c),
    }
}

fn info(a: InfoArgs) -> Result<()> {
    let choice: BackendChoice = a.device.backend.parse()?;
    let adapters = engine::list_adapters(choice);
    let ctx = a.device.context()?;
    if a.json {
        let list: Vec<_> = adapters
            .iter()
            .map(|ad| {
                let i = ad.get_info();
                json!({"name": i.name, "backend": format!("{:?}", i.backend), "device_type": format!("{:?}", i.device_type)})
            })
            .collect();
        let chosen: serde_json::Map<String, serde_json::Value> = ctx
            .report()
            .into_iter()
            .map(|(k, v)| (k, json!(v)))
            .collect();
        println!(
            "{}",
            serde_json::to_string_pretty(&json!({"adapters": list, "chosen": chosen}))?
        );
        return Ok(());
    }
    println!("adapters ({}):", choice);
    for ad in &adapters {
        let i = ad.get_info();
        println!("  {} [{:?}, {:?}]", i.name, i.backend, i.device_type);
    }
    println!("chosen:");
    for (k, v) in ctx.report() {
        println!("  {k:<28}{v}");
    }
    if ctx.backend() == wgpu::Backend::Gl {
        println!("note: the GL backend lacks f16 and subgroups; install a Vulkan driver (mesa-vulkan-drivers) for lavapipe");
    }
    Ok(())
}
