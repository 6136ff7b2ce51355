//! `cargo bench --bench kernels`: the same table as `paravla bench kernels` (GPU kernels beside
//! the CPU gemm reference), printed, never asserted.

fn main() {
    // `cargo bench` passes --bench; `cargo test --all-targets` runs this too, without it: then
    // each case runs once (that the bench works), not for its timing budget
    let budget = if std::env::args().any(|a| a == "--bench") {
        0.3
    } else {
        0.0
    };
    let ctx = engine::Context::new(&Default::default()).expect("a wgpu adapter");
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    println!("adapter: {} ({:?})", ctx.adapter_info().name, ctx.backend());
    for case in engine::bench::transformer_cases() {
        let g = engine::bench::time_gpu(&ctx, &case, engine::DType::F32, budget).expect("gpu run");
        let gpu = g.gpu_seconds.unwrap_or(g.seconds);
        let cpu = engine::bench::time_cpu(&case, threads, budget);
        println!(
            "{:<9} {:<18} {:<22} GPU {:>9.3} ms {:>8.2} GFLOP/s | CPU {:>9.3} ms {:>8.2} GFLOP/s",
            case.model,
            case.name,
            case.shape(),
            gpu * 1e3,
            case.flops() / gpu * 1e-9,
            cpu * 1e3,
            case.flops() / cpu * 1e-9
        );
    }
}
