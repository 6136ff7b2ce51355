//! Model benchmarks at real sizes with random weights (no download), beside `engine::bench`:
//! T5 encode times per instruction length, DINOv2 per batch, and ParaVLA control steps split
//! into DINOv2, expert and overhead. Each returns its figures; `paravla bench` prints them.
//! Timings are wall clock from submit to read-back of one recording.

use std::time::Instant;

use engine::{Context, DType, Recorder, Tensor};
use serde::Serialize;

use crate::checkpoint::{Checkpoint, Result};
use crate::dinov2::{Dinov2, Dinov2Config};
use crate::expert::{Caching, Expert, ExpertConfig, KeyValues, TextInput};
use crate::paravla::{flow_noise, Preset};
use crate::preprocess::{Preprocess, Resize};
use crate::random;
use crate::t5::{T5Config, T5Encoder, TokenBatch};

/// Seconds from submit to the read-back of `out`, and the recording's dispatches.
fn run(mut rec: Recorder, out: &Tensor) -> Result<(f64, u32)> {
    let r = rec.read(out);
    let n = rec.dispatches();
    let t = Instant::now();
    rec.submit();
    r.wait()?;
    Ok((t.elapsed().as_secs_f64(), n))
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

#[derive(Clone, Debug, Serialize)]
pub struct T5Row {
    pub tokens: usize,
    pub ms: f64,
    pub gflop: f64,
    pub gflops: f64,
    pub dispatches: u32,
    pub submits: u32,
}

/// T5 with random weights at a real configuration.
pub struct T5Bench {
    pub config: T5Config,
    enc: T5Encoder,
    pub init_seconds: f64,
    warmed: bool,
}

/// A padded batch must give each sequence's features to this relative error.
pub const PADDING_TOLERANCE: f32 = 1e-5;

impl T5Bench {
    pub fn new(ctx: &Context, config: &T5Config) -> Result<T5Bench> {
        let t0 = Instant::now();
        let enc = random::t5_encoder(ctx, config.clone(), 7)?;
        Ok(T5Bench {
            config: config.clone(),
            enc,
            init_seconds: t0.elapsed().as_secs_f64(),
            warmed: false,
        })
    }

    pub fn weight_bytes(&self) -> u64 {
        self.enc.weight_bytes()
    }

    /// The embedding table, gathered on the host.
    pub fn embedding_bytes_host(&self) -> usize {
        self.config.vocab_size * self.config.d_model * 4
    }

    fn ids(&self, l: usize, mul: usize, add: usize) -> Vec<u32> {
        (0..l)
            .map(|i| (i * mul % self.config.vocab_size + add) as u32)
            .collect()
    }

    /// One encode of `l` ≥ 1 tokens (the first call also compiles the pipelines, untimed).
    pub fn encode(&mut self, l: usize) -> Result<T5Row> {
        if l == 0 {
            return Err(crate::error::input_err("lengths", "must be at least 1"));
        }
        let batch = alone(self.ids(l, 37, 0));
        if !self.warmed {
            self.enc.encode(&batch)?;
            self.warmed = true;
        }
        let mut rec = self.enc.ctx.recorder("t5 bench");
        let (y, _) = self.enc.forward(&mut rec, &batch, false)?;
        let (s, dispatches) = run(rec, &y)?;
        let flop = self.config.flops(l);
        Ok(T5Row {
            tokens: l,
            ms: s * 1e3,
            gflop: flop * 1e-9,
            gflops: flop / s * 1e-9,
            dispatches,
            submits: 1,
        })
    }

    /// A padded batch of (12, 5) tokens against each sequence encoded alone: the max relative
    /// error over the valid rows (padding must not change the features).
    pub fn padding_error(&self) -> Result<f32> {
        let (a12, a5) = (self.ids(12, 101, 0), self.ids(5, 53, 7));
        let padded = self
            .enc
            .encode(&TokenBatch::pad(&[a12.clone(), a5.clone()]))?;
        let d = self.config.d_model;
        let mut worst = 0f32;
        for (s, seq) in [a12, a5].into_iter().enumerate() {
            let n = seq.len();
            let want = self.enc.encode(&alone(seq))?;
            let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
            let got = &padded[s * 12 * d..(s * 12 + n) * d];
            let err = want
                .iter()
                .zip(got)
                .map(|(x, y)| (x - y).abs())
                .fold(0f32, f32::max);
            worst = worst.max(err / scale);
        }
        Ok(worst)
    }
}

fn alone(ids: Vec<u32>) -> TokenBatch {
    TokenBatch {
        mask: vec![vec![1; ids.len()]],
        ids: vec![ids],
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct Dinov2Row {
    pub batch: usize,
    pub ms: f64,
    pub ms_per_image: f64,
    pub gflop: f64,
    pub gflops: f64,
    pub dispatches: u32,
}

/// DINOv2-L with random weights.
pub struct Dinov2Bench {
    pub config: Dinov2Config,
    model: Dinov2,
    warmed: bool,
}

impl Dinov2Bench {
    pub fn new(ctx: &Context) -> Result<Dinov2Bench> {
        let config = Dinov2Config::large();
        let model = random::dinov2(ctx, config.clone(), 7)?;
        Ok(Dinov2Bench {
            config,
            model,
            warmed: false,
        })
    }

    /// One forward of `b` random images at `size`² (the first call also warms up, untimed).
    pub fn forward(&mut self, b: usize, size: usize) -> Result<Dinov2Row> {
        let ctx = self.model.ctx.clone();
        let n = b * 3 * size * size;
        let px = ctx.upload_f32(&[b, 3, size, size], &engine::rng::normal(1, b as u64, 0, n))?;
        if !self.warmed {
            self.model.encode(&px)?;
            self.warmed = true;
        }
        let mut rec = ctx.recorder("dinov2 bench");
        let (y, _) = self.model.forward(&mut rec, &px, false)?;
        let (s, dispatches) = run(rec, &y)?;
        let flop = self.config.flops(size, size) * b as f64;
        Ok(Dinov2Row {
            batch: b,
            ms: s * 1e3,
            ms_per_image: s * 1e3 / b as f64,
            gflop: flop * 1e-9,
            gflops: flop / s * 1e-9,
            dispatches,
        })
    }
}

/// What `paravla bench policy` measures.
#[derive(Clone, Debug)]
pub struct PolicyBenchOptions {
    pub preset: Preset,
    pub steps: usize,
    pub text_tokens: usize,
    pub repeat: usize,
    pub warmup: bool,
    /// Storage dtype of the expert's weights (the random DINOv2 is f32).
    pub dtype: DType,
    /// Side of the square camera frames (a multiple of 14; 224 at the paper's sizes).
    pub image_size: usize,
    /// Time every dispatch of the control step's recording (GPU timestamps).
    pub profile: bool,
}

/// One kernel's share of a profiled recording.
#[derive(Clone, Debug, Serialize)]
pub struct KernelTime {
    pub kernel: String,
    pub dispatches: u32,
    pub ms: f64,
}

/// The kernels of a profiled recording, most time first.
pub fn kernel_times(p: &engine::Profile) -> Vec<KernelTime> {
    p.kernels
        .iter()
        .map(|(k, n, s)| KernelTime {
            kernel: k.clone(),
            dispatches: *n,
            ms: s * 1e3,
        })
        .collect()
}

#[derive(Clone, Debug, Serialize)]
pub struct PolicyRow {
    pub batch: usize,
    pub ms_per_step: f64,
    pub dinov2_ms: f64,
    pub expert_ms: f64,
    pub overhead_ms: f64,
    pub record_ms: f64,
    pub ms_per_env: f64,
    pub gflop: f64,
    pub gflops: f64,
    pub submits: u32,
    pub dispatches: u32,
    /// Per kernel GPU time of the last control step (with `profile`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub profile: Option<Vec<KernelTime>>,
}

#[derive(Clone, Debug, Serialize)]
pub struct FlopPerEnv {
    pub dinov2: f64,
    pub expert_once: f64,
    pub expert_per_step: f64,
}

/// ParaVLA control steps at a preset's sizes with random weights.
pub struct PolicyBench {
    pub options: PolicyBenchOptions,
    pub config: ExpertConfig,
    dino: Dinov2,
    expert: Expert,
    pre: Preprocess,
    /// The instruction's K/V per block, computed once (per task, not per control step).
    text: Vec<Tensor>,
    pub setup_seconds: f64,
    pub flop_per_env: FlopPerEnv,
}

/// Visual tokens of one environment: DINOv2's CLS and patches on both cameras.
fn visual_tokens(image_size: usize) -> usize {
    2 * (1 + (image_size / 14) * (image_size / 14))
}

impl PolicyBench {
    pub fn new(ctx: &Context, o: &PolicyBenchOptions) -> Result<PolicyBench> {
        let ec = o.preset.expert();
        let dino_cfg = o.preset.dinov2();
        let t0 = Instant::now();
        let dino = random::dinov2(ctx, dino_cfg.clone(), 7)?;
        let tensors = random::expert_tensors(&ec, 3, 0.02, 0.02);
        let ck = Checkpoint::from_tensors_as("random expert", &tensors, o.dtype)?;
        let expert = Expert::load(ctx, &ck, ec.heads, ec.eps)?;
        drop(ck);
        let t5 = ctx.upload_f32(
            &[o.text_tokens, ec.txt_dim],
            &engine::rng::normal(11, 0, 0, o.text_tokens * ec.txt_dim),
        )?;
        let mut rec = ctx.recorder("text kv");
        let text = expert.text_kv(&mut rec, &t5)?;
        rec.submit();
        let (once, per_step) = ec.flops(visual_tokens(o.image_size), o.text_tokens, o.steps);
        Ok(PolicyBench {
            flop_per_env: FlopPerEnv {
                dinov2: 2.0 * dino_cfg.flops(o.image_size, o.image_size),
                expert_once: once,
                expert_per_step: per_step,
            },
            setup_seconds: t0.elapsed().as_secs_f64(),
            options: o.clone(),
            config: ec,
            dino,
            expert,
            pre: Preprocess::new(ctx, Resize::Bilinear, o.image_size),
            text,
        })
    }

    pub fn dinov2_weight_bytes(&self) -> u64 {
        self.dino.weight_bytes()
    }

    pub fn expert_weight_bytes(&self) -> u64 {
        self.expert.weight_bytes()
    }

    /// Preprocessing and DINOv2 on both cameras of `b` environments: (2B, 257, vis_dim).
    fn record_dino(&self, rec: &mut Recorder, frames: &Tensor, b: usize) -> Result<Tensor> {
        let size = self.options.image_size;
        let px = self.pre.record(rec, frames, 2 * b, size, size)?;
        Ok(self.dino.forward(rec, &px, false)?.0)
    }

    fn record_expert(
        &self,
        rec: &mut Recorder,
        vis: &Tensor,
        text: &KeyValues,
        noise: &Tensor,
        state: &Tensor,
    ) -> Result<Tensor> {
        let b = noise.shape()[0];
        let vis = vis.reshape(&[
            b,
            visual_tokens(self.options.image_size),
            self.config.vis_dim,
        ])?;
        let text = TextInput::Cached(text);
        let steps = self.options.steps;
        self.expert
            .sample(rec, noise, &vis, text, state, steps, Caching::default())
    }

    /// The control step of `b` environments as the policy records it (frame upload,
    /// preprocessing, DINOv2 on both cameras, the expert's Euler steps, read-back; one submit),
    /// then DINOv2 alone and the expert alone on its output; medians over the repeats.
    pub fn control_step(&self, b: usize) -> Result<PolicyRow> {
        let (o, ec, ctx) = (&self.options, &self.config, self.dino.ctx.clone());
        let size = o.image_size;
        let frames: Vec<u8> = engine::rng::normal(5, b as u64, 0, 2 * b * size * size * 3)
            .iter()
            .map(|v| (128.0 + 50.0 * v).clamp(0.0, 255.0) as u8)
            .collect();
        let state = ctx.upload_f32(
            &[b, ec.state_dim],
            &engine::rng::normal(6, 0, 0, b * ec.state_dim),
        )?;
        let noise_host: Vec<f32> = (0..b)
            .flat_map(|e| flow_noise(e as u64, 0, ec.chunk * ec.action_dim))
            .collect();
        let kvs = vec![self.text.as_slice(); b];
        let (mut full, mut dino_t, mut expert_t, mut record_t) = (vec![], vec![], vec![], vec![]);
        let mut dispatches = 0;
        let mut profile = None;
        let skip = usize::from(o.warmup);
        for rep in 0..o.repeat.max(1) + skip {
            let t = Instant::now();
            let mut rec = ctx.recorder("control step");
            let profiled = o.profile && rec.enable_profile();
            let text = self.expert.batch_text(&mut rec, &kvs, true)?;
            // the frame and noise uploads are part of a control step
            let f = ctx.upload_rgb8(2 * b, size, size, &frames)?;
            let vis = self.record_dino(&mut rec, &f, b)?;
            let noise = ctx.upload_f32(&[b, ec.chunk, ec.action_dim], &noise_host)?;
            let x = self.record_expert(&mut rec, &vis, &text, &noise, &state)?;
            let recorded = t.elapsed().as_secs_f64();
            let n = if profiled {
                let r = rec.read(&x);
                let (sub, p) = rec.submit_profiled();
                r.wait()?;
                profile = p.as_ref().map(kernel_times);
                sub.dispatches
            } else {
                run(rec, &x)?.1
            };
            let total = t.elapsed().as_secs_f64();
            dispatches = n;
            let mut rec = ctx.recorder("dinov2 only");
            let vis = self.record_dino(&mut rec, &f, b)?;
            let (dt, _) = run(rec, &vis)?;
            let te = Instant::now();
            let mut rec = ctx.recorder("expert only");
            let x = self.record_expert(&mut rec, &vis, &text, &noise, &state)?;
            run(rec, &x)?;
            let et = te.elapsed().as_secs_f64();
            if rep >= skip {
                full.push(total);
                dino_t.push(dt);
                expert_t.push(et);
                record_t.push(recorded);
            }
        }
        let (tot, d, e, r) = (
            median(full),
            median(dino_t),
            median(expert_t),
            median(record_t),
        );
        let f = &self.flop_per_env;
        let flop = b as f64 * (f.dinov2 + f.expert_once + o.steps as f64 * f.expert_per_step);
        Ok(PolicyRow {
            batch: b,
            ms_per_step: tot * 1e3,
            dinov2_ms: d * 1e3,
            expert_ms: e * 1e3,
            overhead_ms: (tot - d - e).max(0.0) * 1e3,
            record_ms: r * 1e3,
            ms_per_env: tot * 1e3 / b as f64,
            gflop: flop * 1e-9,
            gflops: flop / tot * 1e-9,
            submits: 1,
            dispatches,
            profile,
        })
    }
}
