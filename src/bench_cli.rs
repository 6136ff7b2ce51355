//! `paravla bench kernels|t5|dinov2|policy`: the figures of `engine::bench` and
//! `models::bench`, printed as tables or JSON.

use anyhow::{bail, Context as _, Result};
use clap::{Args, Subcommand};
use engine::bench;
use engine::DType;
use models::bench::{Dinov2Bench, PolicyBench, PolicyBenchOptions, T5Bench, PADDING_TOLERANCE};
use models::t5::T5Config;
use serde_json::json;

use crate::{DeviceArgs, WeightDtype};

#[derive(Subcommand)]
pub enum BenchCommand {
    /// GFLOP/s and GB/s of the matmul and attention kernels at T5-large, DINOv2-L and expert
    /// shapes, beside a CPU gemm reference measured in the same run.
    Kernels(KernelArgs),
    /// T5-large encode time for 1..64 tokens (random weights, real configuration).
    T5(BenchT5Args),
    /// DINOv2-L time per image at 224 for several batch sizes (random weights).
    Dinov2(BenchDinoArgs),
    /// ParaVLA control steps (DINOv2-L + the expert's 20 Euler steps) at paper sizes: ms per
    /// step split into DINOv2, expert and overhead, dispatches, submits, GFLOP/s.
    Policy(BenchPolicyArgs),
    /// One training step of the expert on random frozen features (forward, backward, update).
    Train(BenchTrainArgs),
    /// openpi-protocol serving: ms per call in-process vs a websocket round trip over loopback,
    /// and requests/s of concurrent clients (batched by the server) vs one in-process batch.
    Serve(BenchServeArgs),
}

#[derive(Args)]
pub struct BenchServeArgs {
    /// noop, replay:FILE or a checkpoint folder (e.g. one `paravla init paravla --config tiny`
    /// writes).
    #[arg(long)]
    policy: String,
    /// Timed calls per measurement (after two warm-up calls).
    #[arg(long, default_value_t = 20)]
    calls: usize,
    /// Concurrent clients.
    #[arg(long, default_value_t = 8)]
    clients: usize,
    #[command(flatten)]
    device: DeviceArgs,
    #[arg(long)]
    json: bool,
}

fn serve_bench(a: BenchServeArgs) -> Result<()> {
    let mut local = crate::policies(&a.device)?.load(&a.policy)?;
    let (device, spec) = (a.device.clone(), a.policy.clone());
    let r = serve::bench::run(
        local.as_mut(),
        move || {
            crate::policies(&device)
                .map_err(|e| e.to_string())?
                .load(&spec)
                .map_err(|e| e.to_string())
        },
        a.calls,
        a.clients,
    )?;
    if a.json {
        println!(
            "{}",
            json!({
                "policy": r.policy, "frame_size": r.frame_size, "calls": r.calls,
                "clients": r.clients, "in_process_ms": r.in_process_ms,
                "round_trip_ms": r.round_trip_ms, "in_process_batch_rps": r.in_process_batch_rps,
                "concurrent_rps": r.concurrent_rps, "mean_server_batch": r.mean_server_batch,
            })
        );
    } else {
        let frames = r
            .frame_size
            .map_or("no frames".to_string(), |s| format!("two {s}² frames"));
        println!("{} ({frames}), {} calls per figure", r.policy, r.calls);
        println!(
            "one call:        in-process {:8.2} ms   websocket round trip {:8.2} ms   (+{:.2} ms)",
            r.in_process_ms,
            r.round_trip_ms,
            r.round_trip_ms - r.in_process_ms
        );
        println!(
            "{} at once:      in-process batch {:8.1} req/s   {} clients {:8.1} req/s (server batches of {:.1} on average)",
            r.clients, r.in_process_batch_rps, r.clients, r.concurrent_rps, r.mean_server_batch
        );
    }
    Ok(())
}

pub fn run(c: BenchCommand) -> Result<()> {
    match c {
        BenchCommand::Kernels(a) => kernels(a),
        BenchCommand::T5(a) => t5(a),
        BenchCommand::Dinov2(a) => dinov2(a),
        BenchCommand::Policy(a) => policy(a),
        BenchCommand::Train(a) => train_bench(a),
        BenchCommand::Serve(a) => serve_bench(a),
    }
}

#[derive(Args)]
pub struct KernelArgs {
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

fn kernels(a: KernelArgs) -> Result<()> {
    let ctx = a.device.context()?;
    let wdtype: DType = a.dtype.into();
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
            "adapter: {} ({:?}, {}); weights {:?}; CPU reference: gemm crate on {threads} thread(s); \
             linear layers also timed with the scalar-load matmul (`other`) and, where the subgroup \
             matmul is the one chosen, with the vec4-load matmul (`vec4`), and attention with the \
             other attention kernel (`other`: tiles on CPU adapters, rows on GPUs), in the same run",
            info.name, info.backend, info.driver_info, wdtype
        );
        println!(
            "{:<9} {:<18} {:<22} {:>9} {:>9} {:>8} {:>6} {:>9} {:>9} {:>8} {:>9} {:>7} {:>7}",
            "model",
            "kernel",
            "shape",
            "GPU ms",
            "GFLOP/s",
            "GB/s",
            "disp",
            "CPU ms",
            "GFLOP/s",
            "GPU/CPU",
            "other",
            "speedup",
            "vec4"
        );
    }
    let mut rows = Vec::new();
    let mut total_dispatches = 0;
    for case in &cases {
        let r = bench::measure(&ctx, case, wdtype, threads, a.min_time)
            .with_context(|| format!("{} {}", case.model, case.name))?;
        total_dispatches += r.gpu.dispatches_per_op;
        // the previous kernel beside the one chosen (the same bits; only the loads differ)
        let scalar_gflops = if matches!(case.op, bench::BenchOp::Linear { .. }) {
            ctx.set_vec4_matmul(false);
            let t = bench::time_gpu(&ctx, case, wdtype, a.min_time);
            ctx.set_vec4_matmul(true);
            let t = t.with_context(|| format!("{} {} (scalar matmul)", case.model, case.name))?;
            Some(r.flop / t.gpu_seconds.unwrap_or(t.seconds) * 1e-9)
        } else if matches!(case.op, bench::BenchOp::Attention { .. }) {
            let rows = ctx.row_attention();
            ctx.set_row_attention(!rows);
            let t = bench::time_gpu(&ctx, case, wdtype, a.min_time);
            ctx.set_row_attention(rows);
            let t = t.with_context(|| format!("{} {} (other attention)", case.model, case.name))?;
            Some(r.flop / t.gpu_seconds.unwrap_or(t.seconds) * 1e-9)
        } else {
            None
        };
        // the vec4-load matmul beside the subgroup one where that is the one chosen
        let vec4_gflops =
            if matches!(case.op, bench::BenchOp::Linear { .. }) && ctx.subgroup_matmul() {
                ctx.set_subgroup_matmul(false);
                let t = bench::time_gpu(&ctx, case, wdtype, a.min_time);
                ctx.set_subgroup_matmul(true);
                let t = t.with_context(|| format!("{} {} (vec4 matmul)", case.model, case.name))?;
                Some(r.flop / t.gpu_seconds.unwrap_or(t.seconds) * 1e-9)
            } else {
                None
            };
        let cell = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.2}"));
        if !a.json {
            println!(
                "{:<9} {:<18} {:<22} {:>9.3} {:>9.2} {:>8.2} {:>6} {:>9.3} {:>9.2} {:>8.3} {:>9} {:>7} {:>7}",
                case.model,
                case.name,
                case.shape(),
                r.gpu_seconds() * 1e3,
                r.gpu_gflops(),
                r.gpu_gbps(),
                r.gpu.dispatches_per_op,
                r.cpu_seconds * 1e3,
                r.cpu_gflops(),
                r.gpu_over_cpu(),
                cell(scalar_gflops),
                cell(scalar_gflops.map(|g| r.gpu_gflops() / g)),
                cell(vec4_gflops)
            );
        }
        rows.push(json!({
            "model": case.model, "kernel": case.name, "shape": case.shape(),
            "flop": r.flop, "bytes": r.bytes,
            "gpu_wall_ms": r.gpu.seconds * 1e3, "gpu_timestamp_ms": r.gpu.gpu_seconds.map(|s| s * 1e3),
            "gpu_gflops": r.gpu_gflops(), "gpu_gbps": r.gpu_gbps(),
            "reps": r.gpu.reps, "dispatches_per_op": r.gpu.dispatches_per_op,
            "cpu_ms": r.cpu_seconds * 1e3, "cpu_gflops": r.cpu_gflops(), "gpu_over_cpu": r.gpu_over_cpu(),
            "scalar_matmul_gflops": scalar_gflops.filter(|_| matches!(case.op, bench::BenchOp::Linear { .. })),
            "other_attention_gflops": scalar_gflops.filter(|_| matches!(case.op, bench::BenchOp::Attention { .. })),
            "vec4_matmul_gflops": vec4_gflops,
        }));
    }
    if a.json {
        let out = json!({
            "adapter": info.name, "backend": format!("{:?}", info.backend), "driver": info.driver_info, "weights": format!("{wdtype:?}"),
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

#[derive(Args)]
pub struct BenchT5Args {
    /// t5-large (ReLU) or flan-t5-large (gated GELU); random weights, real configuration.
    #[arg(long, default_value = "t5-large")]
    config: String,
    /// Instruction lengths in tokens.
    #[arg(long, default_value = "1,8,16,32,64", value_delimiter = ',')]
    lengths: Vec<usize>,
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    device: DeviceArgs,
}

/// The device for the model benches: their random weights stay in the dtype they are made in
/// (what `--dtype` names), not the f16 storage GPUs give checkpoints by default (timed with
/// `bench policy --dtype f16`).
fn model_context(device: &DeviceArgs) -> Result<engine::Context> {
    let ctx = device.context()?;
    ctx.set_half_weights(false);
    Ok(ctx)
}

fn t5(a: BenchT5Args) -> Result<()> {
    let ctx = model_context(&a.device)?;
    let cfg = T5Config::preset(&a.config)
        .with_context(|| format!("unknown --config `{}` ({})", a.config, T5Config::PRESETS))?;
    let mut b = T5Bench::new(&ctx, &cfg)?;
    let info = ctx.adapter_info().clone();
    if !a.json {
        println!("{} on {} ({:?}): {:.2} GB of f32 weights on the device (+ {:.0} MB embedding table on the host), random init {:.1} s", a.config, info.name, info.backend, b.weight_bytes() as f64 * 1e-9, b.embedding_bytes_host() as f64 * 1e-6, b.init_seconds);
        println!(
            "{:>7} {:>10} {:>10} {:>9} {:>8}",
            "tokens", "ms", "GFLOP", "GFLOP/s", "disp"
        );
    }
    let mut rows = Vec::new();
    for &l in &a.lengths {
        let r = b.encode(l)?;
        if !a.json {
            println!(
                "{:>7} {:>10.2} {:>10.2} {:>9.2} {:>8}",
                r.tokens, r.ms, r.gflop, r.gflops, r.dispatches
            );
        }
        rows.push(r);
    }
    let worst = b.padding_error()?;
    if a.json {
        let v = json!({"config": a.config, "adapter": info.name, "backend": format!("{:?}", info.backend), "weight_bytes": b.weight_bytes(), "embedding_bytes_host": b.embedding_bytes_host(), "results": rows, "padded_vs_unpadded_max_rel_err": worst});
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!("padded batch (12, 5 tokens) vs each sequence alone: max rel err {worst:.2e}");
    }
    if worst > PADDING_TOLERANCE {
        bail!("padded and unpadded outputs differ by {worst:e} (> {PADDING_TOLERANCE:e})");
    }
    Ok(())
}

#[derive(Args)]
pub struct BenchDinoArgs {
    /// Images per forward (both cameras of N environments = 2N).
    #[arg(long, default_value = "1,2,8", value_delimiter = ',')]
    batch: Vec<usize>,
    #[arg(long, default_value_t = 224)]
    size: usize,
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    device: DeviceArgs,
}

fn dinov2(a: BenchDinoArgs) -> Result<()> {
    let ctx = model_context(&a.device)?;
    let mut b = Dinov2Bench::new(&ctx)?;
    let info = ctx.adapter_info().clone();
    if !a.json {
        println!(
            "dinov2-large (random weights) at {0}x{0} on {1} ({2:?})",
            a.size, info.name, info.backend
        );
        println!(
            "{:>6} {:>12} {:>12} {:>9} {:>6}",
            "batch", "ms/forward", "ms/image", "GFLOP/s", "disp"
        );
    }
    let mut rows = Vec::new();
    for &n in &a.batch {
        let r = b.forward(n, a.size)?;
        if !a.json {
            println!(
                "{:>6} {:>12.1} {:>12.1} {:>9.2} {:>6}",
                r.batch, r.ms, r.ms_per_image, r.gflops, r.dispatches
            );
        }
        rows.push(r);
    }
    if a.json {
        let v =
            json!({"model": "dinov2-large", "size": a.size, "adapter": info.name, "results": rows});
        println!("{}", serde_json::to_string_pretty(&v)?);
    }
    Ok(())
}

#[derive(Args)]
pub struct BenchPolicyArgs {
    /// paper-a or paper-b (random weights, real sizes: DINOv2-L + the expert), tiny or mini;
    /// smolvla (smolvla_base's sizes, random bf16 weights) or smolvla-tiny; or a SmolVLA policy
    /// folder (lerobot's layout) to time as it is.
    #[arg(long, default_value = "paper-a")]
    config: String,
    /// SmolVLA only: native, native-t5 or gsr.
    #[arg(long, default_value = "native")]
    variant: String,
    /// Side of the camera frames (a multiple of 14; default: the preset's, 224 or mini's 98).
    #[arg(long)]
    image_size: Option<usize>,
    /// Environments per control step.
    #[arg(long, default_value = "1,4,16", value_delimiter = ',')]
    batch: Vec<usize>,
    /// Euler steps.
    #[arg(long, default_value_t = 20)]
    steps: usize,
    /// Text tokens (the worst case of docs/models/paravla.md is 64).
    #[arg(long, default_value_t = 64)]
    text_tokens: usize,
    /// Timed repetitions per batch size (the median is reported).
    #[arg(long, default_value_t = 3)]
    repeat: usize,
    /// Skip the untimed warm-up run (software adapters, where one step takes minutes).
    #[arg(long)]
    no_warmup: bool,
    /// Storage dtype of the expert's weights (the random DINOv2-L is f32).
    #[arg(long, value_enum, default_value = "f32")]
    dtype: WeightDtype,
    /// Norms inside the GEMMs that read them (`fused`: the GPUs' default), in their own
    /// dispatches (`separate`: the CPU adapters'), or `fused,separate`: both in one run.
    #[arg(long, value_delimiter = ',')]
    norms: Vec<String>,
    /// Attention forwards: `rows` (one invocation per query, no barriers: the CPU adapters'
    /// default), `tiles` (key-parallel workgroups: the GPUs'), or both side by side.
    #[arg(long, value_delimiter = ',')]
    attention: Vec<String>,
    /// Attention sub-layers in one dispatch each (`fused`: the GPUs' default), as separate
    /// ops (`separate`: the CPU adapters'), or `fused,separate`: both in one run.
    #[arg(long, value_delimiter = ',')]
    sublayers: Vec<String>,
    /// Workgroup reductions (norms, softmax) by subgroup operations (`subgroups`: the GPUs'
    /// default where the adapter has them), by the barrier tree (`tree`: the CPU adapters'),
    /// or `subgroups,tree`: both in one run.
    #[arg(long, value_delimiter = ',')]
    reductions: Vec<String>,
    /// Time every kernel of the control step with GPU timestamps and print the top kernels
    /// (the step's total then includes the timestamps' cost).
    #[arg(long)]
    profile: bool,
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    device: DeviceArgs,
}

fn policy(a: BenchPolicyArgs) -> Result<()> {
    if a.config.starts_with("smolvla") || std::path::Path::new(&a.config).is_dir() {
        return smolvla_policy(a);
    }
    let preset = crate::policy_cli::preset(&a.config)?;
    let ctx = model_context(&a.device)?;
    // the kernel choices to run, checked before the (slow) setup
    let attentions = choices(
        "attention",
        &a.attention,
        ctx.row_attention(),
        "rows",
        "tiles",
    )?;
    let norms_list = choices("norms", &a.norms, ctx.norm_prologue(), "fused", "separate")?;
    let sublayers_list = choices(
        "sublayers",
        &a.sublayers,
        ctx.fused_sublayers(),
        "fused",
        "separate",
    )?;
    let reductions_list = reduction_choices(&ctx, &a.reductions)?;
    let modes: Vec<_> = attentions
        .iter()
        .flat_map(|at| norms_list.iter().map(move |n| (at, n)))
        .flat_map(|(at, n)| sublayers_list.iter().map(move |s| (at, n, s)))
        .flat_map(|(at, n, s)| reductions_list.iter().map(move |r| (at, n, s, r)))
        .collect();
    let several = modes.len() > 1;
    let info = ctx.adapter_info().clone();
    let dtype: DType = a.dtype.into();
    let b = PolicyBench::new(
        &ctx,
        &PolicyBenchOptions {
            preset,
            steps: a.steps,
            text_tokens: a.text_tokens,
            repeat: a.repeat,
            warmup: !a.no_warmup,
            dtype,
            image_size: a.image_size.unwrap_or(preset.image_size()),
            profile: a.profile,
        },
    )?;
    let ec = &b.config;
    if !a.json {
        println!(
            "ParaVLA {} (random weights, {:?}) on {} ({:?}); {} Euler steps, {} text tokens; setup {:.1} s",
            a.config, dtype, info.name, info.backend, a.steps, a.text_tokens, b.setup_seconds
        );
        println!(
            "weights: DINOv2 {:.1} MB + expert {:.1} MB ({:.2}M parameters)",
            b.dinov2_weight_bytes() as f64 / 1e6,
            b.expert_weight_bytes() as f64 / 1e6,
            ec.params() as f64 / 1e6
        );
        println!(
            "{:>5} {:>11} {:>10} {:>10} {:>10} {:>10} {:>8} {:>7} {:>8}",
            "batch",
            "ms/step",
            "dinov2",
            "expert",
            "overhead",
            "ms/env",
            "GFLOP/s",
            "submits",
            "disp"
        );
    }
    let mut rows = Vec::new();
    for (
        (attention, row_attention),
        (norms, fused_norms),
        (sublayers, fused_sublayers),
        (reductions, subgroups),
    ) in modes
    {
        ctx.set_row_attention(*row_attention);
        ctx.set_norm_prologue(*fused_norms);
        ctx.set_fused_sublayers(*fused_sublayers);
        ctx.set_subgroup_reductions(*subgroups);
        if !a.json && several {
            println!(
                "norms {norms}, attention {attention}, sub-layers {sublayers}, reductions {reductions}:"
            );
        }
        for &n in &a.batch {
            let r = b.control_step(n)?;
            if !a.json {
                println!(
                    "{:>5} {:>11.1} {:>10.1} {:>10.1} {:>10.1} {:>10.1} {:>8.2} {:>7} {:>8}",
                    r.batch,
                    r.ms_per_step,
                    r.dinov2_ms,
                    r.expert_ms,
                    r.overhead_ms,
                    r.ms_per_env,
                    r.gflops,
                    r.submits,
                    r.dispatches
                );
                if let Some(p) = &r.profile {
                    print_profile(p, r.ms_per_step);
                }
            }
            let mut v = serde_json::to_value(&r)?;
            v["norms"] = norms.clone().into();
            v["attention"] = attention.clone().into();
            v["sublayers"] = sublayers.clone().into();
            v["reductions"] = reductions.clone().into();
            rows.push(v);
        }
    }
    if a.json {
        let v = json!({
            "config": a.config, "adapter": info.name, "backend": format!("{:?}", info.backend),
            "dtype": format!("{dtype:?}"), "steps": a.steps, "text_tokens": a.text_tokens,
            "weight_bytes": b.dinov2_weight_bytes() + b.expert_weight_bytes(),
            "expert_params": ec.params(), "flop_per_env": b.flop_per_env, "results": rows,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
    }
    Ok(())
}

/// A kernel choice's values as `--flag` names them (`yes` on, `no` off), or the context's
/// current one when none is given.
fn choices(
    flag: &str,
    given: &[String],
    on: bool,
    yes: &str,
    no: &str,
) -> Result<Vec<(String, bool)>> {
    if given.is_empty() {
        return Ok(vec![(if on { yes } else { no }.to_string(), on)]);
    }
    given
        .iter()
        .map(|g| match g.as_str() {
            v if v == yes => Ok((g.clone(), true)),
            v if v == no => Ok((g.clone(), false)),
            o => bail!("--{flag}: `{o}` is neither {yes} nor {no}"),
        })
        .collect()
}

/// `--reductions` as [`choices`] parses it, refusing `subgroups` on an adapter without them.
fn reduction_choices(ctx: &engine::Context, given: &[String]) -> Result<Vec<(String, bool)>> {
    let list = choices(
        "reductions",
        given,
        ctx.subgroup_reductions(),
        "subgroups",
        "tree",
    )?;
    if list.iter().any(|(_, on)| *on) && !ctx.features().contains(wgpu::Features::SUBGROUP) {
        bail!(
            "--reductions subgroups: adapter {} lacks wgpu's SUBGROUP feature",
            ctx.adapter_info().name
        );
    }
    Ok(list)
}

/// The top kernels of a profiled step: GPU ms, share of the timed total, calls, mean µs.
fn print_profile(p: &[models::bench::KernelTime], step_ms: f64) {
    let total: f64 = p.iter().map(|k| k.ms).sum();
    println!(
        "      kernel (GPU timestamps; {total:.1} ms timed of {step_ms:.1} ms)   {:>10} {:>6} {:>7} {:>9}",
        "ms", "%", "calls", "µs/call"
    );
    for k in p.iter().take(12) {
        println!(
            "      {:<52} {:>10.2} {:>6.1} {:>7} {:>9.1}",
            k.kernel,
            k.ms,
            100.0 * k.ms / total.max(1e-12),
            k.dispatches,
            1e3 * k.ms / k.dispatches.max(1) as f64
        );
    }
}

/// `bench policy --config smolvla`: a control step of a SmolVLA policy (the prefix once, then
/// its Euler steps) on LIBERO-shaped observations, timed per batch size.
fn smolvla_policy(a: BenchPolicyArgs) -> Result<()> {
    use models::smolvla::config::GsrVariant;
    use models::smolvla::init::{init, SmolVlaInit, SmolVlaPreset};
    use models::smolvla::SmolVlaPolicy;
    use policy::{Frames, Observation, Policy};
    let ctx = model_context(&a.device)?;
    let info = ctx.adapter_info().clone();
    let t0 = std::time::Instant::now();
    let (dir, temp) = if std::path::Path::new(&a.config).is_dir() {
        (std::path::PathBuf::from(&a.config), false)
    } else {
        let preset = match a.config.as_str() {
            "smolvla" => SmolVlaPreset::Base,
            "smolvla-tiny" => SmolVlaPreset::Tiny,
            c => anyhow::bail!("--config {c:?}: smolvla, smolvla-tiny or a SmolVLA folder"),
        };
        let variant = match a.variant.as_str() {
            "native" => None,
            "native-t5" => Some(GsrVariant::NativeT5),
            "gsr" => Some(GsrVariant::Gsr),
            v => anyhow::bail!("--variant {v:?}: native, native-t5 or gsr"),
        };
        let dir =
            std::env::temp_dir().join(format!("paravla-bench-smolvla-{}", std::process::id()));
        init(
            &dir,
            &SmolVlaInit {
                preset,
                variant,
                text_encoder: None,
                seed: 0,
                dtype: a.dtype.into(),
                frame: a.image_size.unwrap_or(256),
            },
        )?;
        (dir, true)
    };
    let mut p = SmolVlaPolicy::load(&ctx, &dir)?;
    let setup = t0.elapsed().as_secs_f64();
    let c = p.model.config.clone();
    let side = c.frame_size.0;
    if !a.json {
        println!(
            "SmolVLA {} ({}) on {} ({:?}); {} cameras {side}px -> {}px, {} VLM layers, expert {} wide, chunk {}, {} Euler steps; setup {setup:.1} s",
            a.config, a.variant, info.name, info.backend, c.cameras.len(), c.resize.0,
            c.vlm_layers, c.expert_hidden, c.chunk, c.num_steps
        );
        println!(
            "{:>5} {:>11} {:>10} {:>8} {:>8}",
            "batch", "ms/step", "ms/env", "submits", "disp"
        );
    }
    let mut rows = Vec::new();
    for &n in &a.batch {
        let obs: Vec<Observation> = (0..n)
            .map(|i| Observation {
                env: i,
                episode_seed: i as u64,
                step: 0,
                task_id: i % 10,
                instruction: "put the bowl on the plate".into(),
                state: [0.1; 8],
                frames: Some(Frames {
                    size: side,
                    agentview: (0..side * side * 3).map(|k| (k * 7 + i) as u8).collect(),
                    wrist: (0..side * side * 3).map(|k| (k * 3 + i) as u8).collect(),
                }),
                privileged: None,
            })
            .collect();
        if !a.no_warmup {
            p.act(&obs).map_err(|e| anyhow::anyhow!("{e}"))?;
        }
        let mut times = Vec::new();
        for _ in 0..a.repeat.max(1) {
            let t = std::time::Instant::now();
            p.act(&obs).map_err(|e| anyhow::anyhow!("{e}"))?;
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
        times.sort_by(f64::total_cmp);
        let ms = times[times.len() / 2];
        if !a.json {
            println!(
                "{n:>5} {ms:>11.1} {:>10.1} {:>8} {:>8}",
                ms / n as f64,
                p.last_submits,
                p.last_dispatches
            );
        }
        rows.push(
            json!({"batch": n, "ms_per_step": ms, "ms_per_env": ms / n as f64,
                         "submits": p.last_submits, "dispatches": p.last_dispatches}),
        );
    }
    if a.json {
        let v = json!({"config": a.config, "variant": a.variant, "adapter": info.name,
                       "backend": format!("{:?}", info.backend), "setup_seconds": setup,
                       "results": rows});
        println!("{}", serde_json::to_string_pretty(&v)?);
    }
    if temp {
        std::fs::remove_dir_all(&dir).ok();
    }
    Ok(())
}

#[derive(Args)]
pub struct BenchTrainArgs {
    /// paper-a, paper-b, tiny or mini.
    #[arg(long, default_value = "tiny")]
    config: String,
    /// Side of the camera frames whose visual tokens the expert reads (default: the preset's).
    #[arg(long)]
    image_size: Option<usize>,
    /// Samples per step.
    #[arg(long, default_value = "8,32", value_delimiter = ',')]
    batch: Vec<usize>,
    /// Tokens of every instruction.
    #[arg(long, default_value_t = 24)]
    text_tokens: usize,
    /// Timed repetitions (the median is reported), after one untimed step.
    #[arg(long, default_value_t = 3)]
    repeat: usize,
    /// Workgroup reductions: `subgroups`, `tree`, or `subgroups,tree` side by side (the
    /// adapter's default when absent; see `bench policy --reductions`).
    #[arg(long, value_delimiter = ',')]
    reductions: Vec<String>,
    /// Train the last N blocks of the preset's (random) DINOv2 with the expert, as
    /// `vision_blocks = N` in a train.toml does; 0: the vision frozen (cached features).
    #[arg(long, default_value_t = 0)]
    vision_blocks: usize,
    /// Time every kernel of one more optimiser step with GPU timestamps; print the top ones.
    #[arg(long)]
    profile: bool,
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    device: DeviceArgs,
}

fn train_bench(a: BenchTrainArgs) -> Result<()> {
    let preset = crate::policy_cli::preset(&a.config)?;
    let ctx = a.device.context()?;
    let reductions = reduction_choices(&ctx, &a.reductions)?;
    let info = ctx.adapter_info().clone();
    let size = a.image_size.unwrap_or(preset.image_size());
    let vt = train::bench::visual_tokens(size);
    let mut b = train::bench::TrainBench::new(&ctx, preset.expert(), a.text_tokens, vt, a.repeat)?;
    if a.vision_blocks > 0 {
        let dinov2 = models::dinov2::Dinov2Config {
            grid: size / 14,
            ..preset.dinov2()
        };
        b = b
            .with_vision(&ctx, dinov2, a.vision_blocks)
            .with_context(|| format!("--vision-blocks {}", a.vision_blocks))?;
    }
    if !a.json {
        println!(
            "train {} expert ({:.2}M parameters) on {} ({:?}); {} visual tokens ({size}² frames), {} text tokens{}",
            a.config,
            b.config.params() as f64 / 1e6,
            info.name,
            info.backend,
            vt,
            a.text_tokens,
            if a.vision_blocks > 0 {
                format!("; DINOv2's last {} blocks train with it", a.vision_blocks)
            } else {
                String::new()
            }
        );
        println!(
            "{:>5} {:>10} {:>10} {:>10} {:>10} {:>10} {:>7} {:>6}",
            "batch", "ms/step", "forward", "backward", "update", "samples/s", "submits", "disp"
        );
    }
    let mut rows = Vec::new();
    for (reduction, subgroups) in &reductions {
        ctx.set_subgroup_reductions(*subgroups);
        if !a.json && reductions.len() > 1 {
            println!("reductions {reduction}:");
        }
        for &n in &a.batch {
            let r = b.step_profiled(&ctx, n, a.profile)?;
            if !a.json {
                println!(
                    "{:>5} {:>10.1} {:>10.1} {:>10.1} {:>10.1} {:>10.2} {:>7} {:>6}",
                    r.batch,
                    r.ms_per_step,
                    r.forward_ms,
                    r.backward_ms,
                    r.update_ms,
                    r.samples_per_s,
                    r.submits,
                    r.dispatches
                );
                if let Some(p) = &r.profile {
                    print_profile(p, r.ms_per_step);
                }
            }
            let mut v = serde_json::to_value(&r)?;
            v["reductions"] = reduction.clone().into();
            rows.push(v);
        }
    }
    if a.json {
        let v = json!({"config": a.config, "adapter": info.name, "backend": format!("{:?}", info.backend),
            "params": b.config.params(), "visual_tokens": vt, "vision_blocks": a.vision_blocks,
            "rows": rows});
        println!("{}", serde_json::to_string_pretty(&v)?);
    }
    Ok(())
}
