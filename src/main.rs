//! `paravla`: the command-line front of the engine, models, simulator and evaluator.

use anyhow::{Context as _, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};
use engine::bench::{self, BenchOp};
use engine::{BackendChoice, Context, ContextOptions, DType};
use serde_json::json;

mod eval_cli;
mod models_cli;
mod policy_cli;
mod sim_cli;

#[derive(Parser)]
#[command(
    name = "paravla",
    version,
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
    Bench(BenchCommand),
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
    /// Demonstrations from the scripted expert.
    #[command(subcommand)]
    Demos(eval_cli::DemosCommand),
}

#[derive(Args)]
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
    Ok(f)
}

#[derive(Args)]
struct InfoArgs {
    #[command(flatten)]
    device: DeviceArgs,
    #[arg(long)]
    json: bool,
}

#[derive(Subcommand)]
enum BenchCommand {
    /// GFLOP/s and GB/s of the matmul and attention kernels at T5-large, DINOv2-L and expert
    /// shapes, beside a CPU gemm reference measured in the same run.
    Kernels(KernelArgs),
    /// T5-large encode time for 1..64 tokens (random weights, real configuration).
    T5(models_cli::BenchT5Args),
    /// DINOv2-L time per image at 224 for several batch sizes (random weights).
    Dinov2(models_cli::BenchDinoArgs),
    /// ParaVLA control steps (DINOv2-L + the expert's 20 Euler steps) at paper sizes: ms per
    /// step split into DINOv2, expert and overhead, dispatches, submits, GFLOP/s.
    Policy(policy_cli::BenchPolicyArgs),
}

#[derive(Clone, Copy, ValueEnum)]
pub enum WeightDtype {
    F32,
    F16,
    Bf16,
}

#[derive(Args)]
struct KernelArgs {
    #[command(flatten)]
    device: DeviceArgs,
    /// Storage dtype of the linear layers' weights.
    #[arg(long, value_enum, default_value = "f32")]
    dtype: WeightDtype,
    /// Seconds to spend measuring each case (GPU and CPU each).
    #[arg(long, default_value_t = 0.5)]
    min_time: f64,
    /// Only cases whose model or name contains this.
    #[arg(long)]
    filter: Option<String>,
    /// CPU reference threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    #[arg(long)]
    json: bool,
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
        Command::Bench(BenchCommand::Kernels(a)) => bench_kernels(a),
        Command::Sim(c) => sim_cli::run(c),
        Command::Eval(a) => eval_cli::eval(a),
        Command::Report(a) => eval_cli::report_cmd(a),
        Command::EncodeText(a) => models_cli::encode_text(a),
        Command::Tokenize(a) => models_cli::tokenize(a),
        Command::Bench(BenchCommand::T5(a)) => models_cli::bench_t5(a),
        Command::Bench(BenchCommand::Dinov2(a)) => models_cli::bench_dinov2(a),
        Command::Bench(BenchCommand::Policy(a)) => policy_cli::bench_policy(a),
        Command::Init(c) => policy_cli::init(c),
        Command::Act(a) => policy_cli::act(a),
        Command::Demos(c) => eval_cli::demos(c),
        Command::EncodeImage(a) => models_cli::encode_image(a),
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

fn bench_kernels(a: KernelArgs) -> Result<()> {
    let ctx = a.device.context()?;
    let wdtype = match a.dtype {
        WeightDtype::F32 => DType::F32,
        WeightDtype::F16 => DType::F16,
        WeightDtype::Bf16 => DType::BF16,
    };
    let threads = a.threads.unwrap_or_else(|| {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    });
    let cases: Vec<_> = bench::transformer_cases()
        .into_iter()
        .filter(|c| {
            a.filter
                .as_ref()
                .is_none_or(|f| c.model.contains(f.as_str()) || c.name.contains(f.as_str()))
        })
        .collect();
    let info = ctx.adapter_info().clone();
    if !a.json {
        println!(
            "adapter: {} ({:?}); weights {:?}; CPU reference: gemm crate on {threads} thread(s)",
            info.name, info.backend, wdtype
        );
        println!(
            "{:<9} {:<18} {:<22} {:>9} {:>9} {:>8} {:>6} {:>9} {:>9} {:>8}",
            "model",
            "kernel",
            "shape",
            "GPU ms",
            "GFLOP/s",
            "GB/s",
            "disp",
            "CPU ms",
            "GFLOP/s",
            "GPU/CPU"
        );
    }
    let mut rows = Vec::new();
    let mut total_dispatches = 0;
    for case in &cases {
        let g = bench::time_gpu(&ctx, case, wdtype, a.min_time)
            .with_context(|| format!("{} {}", case.model, case.name))?;
        let cpu = bench::time_cpu(case, threads, a.min_time);
        let gpu_s = g.gpu_seconds.unwrap_or(g.seconds);
        let flops = case.flops();
        let wbytes = match case.op {
            BenchOp::Linear { .. } => wdtype,
            BenchOp::Attention { .. } => DType::F32,
        };
        let bytes = case.bytes(wbytes);
        total_dispatches += g.dispatches_per_op;
        if !a.json {
            println!(
                "{:<9} {:<18} {:<22} {:>9.3} {:>9.2} {:>8.2} {:>6} {:>9.3} {:>9.2} {:>8.3}",
                case.model,
                case.name,
                case.shape(),
                gpu_s * 1e3,
                flops / gpu_s * 1e-9,
                bytes / gpu_s * 1e-9,
                g.dispatches_per_op,
                cpu * 1e3,
                flops / cpu * 1e-9,
                cpu / gpu_s
            );
        }
        rows.push(json!({
            "model": case.model, "kernel": case.name, "shape": case.shape(),
            "flop": flops, "bytes": bytes,
            "gpu_wall_ms": g.seconds * 1e3, "gpu_timestamp_ms": g.gpu_seconds.map(|s| s * 1e3),
            "gpu_gflops": flops / gpu_s * 1e-9, "gpu_gbps": bytes / gpu_s * 1e-9,
            "reps": g.reps, "dispatches_per_op": g.dispatches_per_op,
            "cpu_ms": cpu * 1e3, "cpu_gflops": flops / cpu * 1e-9, "gpu_over_cpu": cpu / gpu_s,
        }));
    }
    if a.json {
        let out = json!({
            "adapter": info.name, "backend": format!("{:?}", info.backend), "weights": format!("{wdtype:?}"),
            "cpu_reference": {"library": "gemm 0.19", "threads": threads},
            "timing": "GPU: timestamp queries when available, else wall clock of one submit of `reps` ops; CPU: wall clock",
            "cases": rows, "dispatches": total_dispatches,
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!("GPU ms: GPU timestamps per op when the device has them, else wall clock; GPU/CPU > 1 means the GPU is faster.");
        println!(
            "dispatches: {total_dispatches} over {} cases (one per op)",
            cases.len()
        );
    }
    Ok(())
}
