//! Kernel benchmarks at the shapes T5-large, DINOv2-L and the ParaVLA expert use
//! (docs/models/paravla.md, "Cost"), each beside a CPU BLAS-class reference (the `gemm`
//! crate, all cores) measured in the same run, so every figure is a ratio on one machine.

use std::time::Instant;

use crate::ops::{self, Activation, Attention, Epilogue, View};
use crate::tensor::DType;
use crate::{Context, Result};

#[derive(Clone, Copy, Debug)]
pub enum BenchOp {
    /// Y (M, N) = X (M, K) · W (N, K)ᵀ + bias.
    Linear { m: usize, n: usize, k: usize },
    /// Softmax attention, q (B, Lq, H·hd), k/v (B, Lk, H·hd).
    Attention {
        batch: usize,
        heads: usize,
        lq: usize,
        lk: usize,
        hd: usize,
        bias: bool,
    },
}

#[derive(Clone, Debug)]
pub struct BenchCase {
    pub model: &'static str,
    pub name: &'static str,
    pub op: BenchOp,
}

const fn lin(model: &'static str, name: &'static str, m: usize, n: usize, k: usize) -> BenchCase {
    BenchCase {
        model,
        name,
        op: BenchOp::Linear { m, n, k },
    }
}

const fn attn(
    model: &'static str,
    name: &'static str,
    batch: usize,
    heads: usize,
    lq: usize,
    lk: usize,
    hd: usize,
    bias: bool,
) -> BenchCase {
    BenchCase {
        model,
        name,
        op: BenchOp::Attention {
            batch,
            heads,
            lq,
            lk,
            hd,
            bias,
        },
    }
}

/// The transformer shapes of one ParaVLA control step: T5-large at L = 64, DINOv2-L on two 224²
/// cameras (M = 514), the expert in config A (d = 384) and B (d = 1024) with 16 action tokens,
/// 514 visual and 64 text keys.
pub fn transformer_cases() -> Vec<BenchCase> {
    vec![
        lin("t5-large", "qkv", 64, 3072, 1024),
        lin("t5-large", "attn out", 64, 1024, 1024),
        lin("t5-large", "ff wi", 64, 4096, 1024),
        lin("t5-large", "ff wo", 64, 1024, 4096),
        attn("t5-large", "self-attn + bias", 1, 16, 64, 64, 64, true),
        lin("dinov2-l", "qkv", 514, 3072, 1024),
        lin("dinov2-l", "attn out", 514, 1024, 1024),
        lin("dinov2-l", "mlp fc1", 514, 4096, 1024),
        lin("dinov2-l", "mlp fc2", 514, 1024, 4096),
        attn("dinov2-l", "self-attn", 2, 16, 257, 257, 64, false),
        lin("expert-a", "vis.proj", 514, 384, 1024),
        lin("expert-a", "sa qkv", 16, 1152, 384),
        lin("expert-a", "mlp fc1", 16, 1536, 384),
        lin("expert-a", "mlp fc2", 16, 384, 1536),
        attn("expert-a", "self-attn", 1, 16, 16, 16, 24, false),
        attn("expert-a", "visual cross-attn", 1, 16, 16, 514, 24, false),
        lin("expert-b", "visual K/V", 514, 2048, 1024),
        lin("expert-b", "sa qkv", 16, 3072, 1024),
        lin("expert-b", "mlp fc1", 16, 4096, 1024),
        lin("expert-b", "mlp fc2", 16, 1024, 4096),
        attn("expert-b", "visual cross-attn", 1, 16, 16, 514, 64, false),
        attn("expert-b", "text cross-attn", 1, 16, 16, 64, 64, false),
    ]
}

impl BenchCase {
    pub fn shape(&self) -> String {
        match self.op {
            BenchOp::Linear { m, n, k } => format!("{m}x{n}x{k}"),
            BenchOp::Attention {
                batch,
                heads,
                lq,
                lk,
                hd,
                ..
            } => format!("B{batch} H{heads} {lq}x{lk} hd{hd}"),
        }
    }

    pub fn flops(&self) -> f64 {
        match self.op {
            BenchOp::Linear { m, n, k } => 2.0 * (m * n * k) as f64,
            BenchOp::Attention {
                batch,
                heads,
                lq,
                lk,
                hd,
                ..
            } => 4.0 * (batch * heads * lq * lk * hd) as f64,
        }
    }

    /// Bytes the kernel must move at least once (inputs, weights in `wdtype`, output).
    pub fn bytes(&self, wdtype: DType) -> f64 {
        match self.op {
            BenchOp::Linear { m, n, k } => {
                (4 * (m * k + m * n) + wdtype.size() * n * (k + 1)) as f64
            }
            BenchOp::Attention {
                batch,
                heads,
                lq,
                lk,
                hd,
                bias,
            } => {
                let w = heads * hd;
                (4 * batch * (2 * lq * w + 2 * lk * w) + if bias { 4 * heads * lq * lk } else { 0 })
                    as f64
            }
        }
    }
}

/// GPU timing of one case.
#[derive(Clone, Debug)]
pub struct GpuTiming {
    /// Wall-clock seconds per op (submit to completion, divided over `reps` ops in one submit).
    pub seconds: f64,
    /// GPU timestamp seconds per op, when the device has timestamps inside passes.
    pub gpu_seconds: Option<f64>,
    pub reps: u32,
    /// Dispatches one op records.
    pub dispatches_per_op: u32,
}

fn pseudo_random(n: usize, seed: u32) -> Vec<f32> {
    // cheap, non-zero, deterministic fill: values in [-1, 1)
    (0..n as u32)
        .map(|i| {
            ((i.wrapping_mul(2654435761)
                .wrapping_add(seed.wrapping_mul(40503)))
                >> 8) as f32
                / 8388608.0
                - 1.0
        })
        .collect()
}

/// Runs the case `reps` times inside one recorder after a warm-up (which compiles the
/// pipeline); `reps` is chosen so a measurement lasts about `min_seconds`.
pub fn time_gpu(
    ctx: &Context,
    case: &BenchCase,
    wdtype: DType,
    min_seconds: f64,
) -> Result<GpuTiming> {
    let record = |rec: &mut crate::Recorder, inputs: &[crate::Tensor]| -> Result<()> {
        match case.op {
            BenchOp::Linear { .. } => {
                ops::linear(
                    rec,
                    &inputs[0],
                    &inputs[1],
                    Some(&inputs[2]),
                    Epilogue::act(Activation::Identity),
                )?;
            }
            BenchOp::Attention {
                batch,
                heads,
                lq,
                lk,
                hd,
                bias,
            } => {
                let s = Attention {
                    batch,
                    lq,
                    lk,
                    heads,
                    kv_heads: heads,
                    head_dim: hd,
                    q: View::contiguous(&inputs[0]),
                    k: View::contiguous(&inputs[1]),
                    v: View::contiguous(&inputs[2]),
                    scale: if bias { 1.0 } else { 1.0 / (hd as f32).sqrt() },
                    bias: if bias { Some(&inputs[3]) } else { None },
                    key_mask: None,
                    causal: false,
                };
                ops::attention(rec, &s)?;
            }
        }
        Ok(())
    };
    let upload_w = |shape: &[usize], seed: u32| -> Result<crate::Tensor> {
        let v = pseudo_random(shape.iter().product(), seed);
        match wdtype {
            DType::F16 => ctx.upload_f16(
                shape,
                &v.iter()
                    .map(|&x| half::f16::from_f32(x * 0.05))
                    .collect::<Vec<_>>(),
            ),
            DType::BF16 => ctx.upload_bf16(
                shape,
                &v.iter()
                    .map(|&x| half::bf16::from_f32(x * 0.05))
                    .collect::<Vec<_>>(),
            ),
            _ => ctx.upload_f32(shape, &v.iter().map(|&x| x * 0.05).collect::<Vec<_>>()),
        }
    };
    let inputs = match case.op {
        BenchOp::Linear { m, n, k } => vec![
            ctx.upload_f32(&[m, k], &pseudo_random(m * k, 1))?,
            upload_w(&[n, k], 2)?,
            upload_w(&[n], 3)?,
        ],
        BenchOp::Attention {
            batch,
            heads,
            lq,
            lk,
            hd,
            ..
        } => {
            let w = heads * hd;
            vec![
                ctx.upload_f32(&[batch, lq, w], &pseudo_random(batch * lq * w, 4))?,
                ctx.upload_f32(&[batch, lk, w], &pseudo_random(batch * lk * w, 5))?,
                ctx.upload_f32(&[batch, lk, w], &pseudo_random(batch * lk * w, 6))?,
                ctx.upload_f32(&[heads, lq, lk], &pseudo_random(heads * lq * lk, 7))?,
            ]
        }
    };
    let run = |reps: u32| -> Result<(f64, Option<f64>, u32)> {
        let mut rec = ctx.recorder(case.name);
        rec.enable_timestamps();
        for _ in 0..reps {
            record(&mut rec, &inputs)?;
        }
        let dispatches = rec.dispatches();
        let t0 = Instant::now();
        let (_, gpu) = rec.submit_timed();
        Ok((t0.elapsed().as_secs_f64(), gpu, dispatches))
    };
    let (warm, _, _) = run(1)?;
    let reps = ((min_seconds / warm.max(1e-6)).ceil() as u32).clamp(1, 200);
    let (wall, gpu, dispatches) = run(reps)?;
    Ok(GpuTiming {
        seconds: wall / reps as f64,
        gpu_seconds: gpu.map(|g| g / reps as f64),
        reps,
        dispatches_per_op: dispatches / reps,
    })
}

/// `Y (M, N) = X (M, K) · W (N, K)ᵀ` with the gemm crate on `threads` cores (f32).
pub fn cpu_gemm_nt(
    x: &[f32],
    w: &[f32],
    y: &mut [f32],
    m: usize,
    n: usize,
    k: usize,
    threads: usize,
) {
    assert!(x.len() >= m * k && w.len() >= n * k && y.len() >= m * n);
    let par = if threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: the asserts above bound every index the strides below can reach.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            y.as_mut_ptr(),
            1,
            n as isize,
            false,
            x.as_ptr(),
            1,
            k as isize,
            w.as_ptr(),
            k as isize,
            1,
            0.0f32,
            1.0f32,
            false,
            false,
            false,
            par,
        );
    }
}

/// Seconds per op of the CPU reference: gemm for linears; for attention, per (batch, head),
/// Q·Kᵀ with gemm, a row softmax, then P·V with gemm.
pub fn time_cpu(case: &BenchCase, threads: usize, min_seconds: f64) -> f64 {
    let mut once: Box<dyn FnMut()> = match case.op {
        BenchOp::Linear { m, n, k } => {
            let x = pseudo_random(m * k, 1);
            let w = pseudo_random(n * k, 2);
            let b = pseudo_random(n, 3);
            let mut y = vec![0f32; m * n];
            Box::new(move || {
                cpu_gemm_nt(&x, &w, &mut y, m, n, k, threads);
                for row in y.chunks_exact_mut(n) {
                    for (v, bb) in row.iter_mut().zip(&b) {
                        *v += bb;
                    }
                }
            })
        }
        BenchOp::Attention {
            batch,
            heads,
            lq,
            lk,
            hd,
            ..
        } => {
            let q = pseudo_random(batch * heads * lq * hd, 4);
            let k = pseudo_random(batch * heads * lk * hd, 5);
            let vt = pseudo_random(batch * heads * hd * lk, 6); // Vᵀ per head: (hd, Lk)
            let mut s = vec![0f32; lq * lk];
            let mut o = vec![0f32; batch * heads * lq * hd];
            Box::new(move || {
                for bh in 0..batch * heads {
                    cpu_gemm_nt(
                        &q[bh * lq * hd..],
                        &k[bh * lk * hd..],
                        &mut s,
                        lq,
                        lk,
                        hd,
                        threads,
                    );
                    for row in s.chunks_exact_mut(lk) {
                        let mx = row.iter().cloned().fold(f32::MIN, f32::max);
                        let mut z = 0.0;
                        for v in row.iter_mut() {
                            *v = (*v * 0.125 - mx * 0.125).exp();
                            z += *v;
                        }
                        row.iter_mut().for_each(|v| *v /= z);
                    }
                    cpu_gemm_nt(
                        &s,
                        &vt[bh * hd * lk..],
                        &mut o[bh * lq * hd..],
                        lq,
                        hd,
                        lk,
                        threads,
                    );
                }
            })
        }
    };
    once();
    let t0 = Instant::now();
    let mut reps = 0;
    while reps < 3 || (t0.elapsed().as_secs_f64() < min_seconds && reps < 1000) {
        once();
        reps += 1;
    }
    t0.elapsed().as_secs_f64() / reps as f64
}

/// One case measured on the GPU and on the CPU reference, side by side.
#[derive(Clone, Debug)]
pub struct KernelRow {
    pub case: BenchCase,
    pub flop: f64,
    pub bytes: f64,
    pub gpu: GpuTiming,
    pub cpu_seconds: f64,
}

impl KernelRow {
    /// GPU seconds per op: timestamps where the device has them, else wall clock.
    pub fn gpu_seconds(&self) -> f64 {
        self.gpu.gpu_seconds.unwrap_or(self.gpu.seconds)
    }
    pub fn gpu_gflops(&self) -> f64 {
        self.flop / self.gpu_seconds() * 1e-9
    }
    pub fn gpu_gbps(&self) -> f64 {
        self.bytes / self.gpu_seconds() * 1e-9
    }
    pub fn cpu_gflops(&self) -> f64 {
        self.flop / self.cpu_seconds * 1e-9
    }
    /// > 1 when the GPU is faster.
    pub fn gpu_over_cpu(&self) -> f64 {
        self.cpu_seconds / self.gpu_seconds()
    }
}

/// Measures `case` on the GPU (linear weights stored as `wdtype`) and on the CPU reference
/// with `threads` threads, each for about `min_seconds`.
pub fn measure(
    ctx: &Context,
    case: &BenchCase,
    wdtype: DType,
    threads: usize,
    min_seconds: f64,
) -> Result<KernelRow> {
    let gpu = time_gpu(ctx, case, wdtype, min_seconds)?;
    let cpu_seconds = time_cpu(case, threads, min_seconds);
    let wbytes = match case.op {
        BenchOp::Linear { .. } => wdtype,
        BenchOp::Attention { .. } => DType::F32,
    };
    Ok(KernelRow {
        case: case.clone(),
        flop: case.flops(),
        bytes: case.bytes(wbytes),
        gpu,
        cpu_seconds,
    })
}
