//! The ParaVLA flow-matching action expert (../shared/spec/models.md §6.2–6.3). Every dimension
//! is read from the checkpoint's tensor shapes, so Config A (d = 384, adaLN on {sa, mlp}) and
//! Config B (d = 1024, adaLN on all four sub-layers) run through the same code:
//!
//! ```text
//! per control step:  V' = vis.proj(LN(DINO + cam_embed));  Kv[l], Vv[l] = V'·W{k,v}_cv[l]ᵀ + b
//!                    c_k = SiLU(time(sincos(t_k)) + state(s)),  MOD = c·ada_allᵀ + b  (all k, l)
//! per task:          T' = txt.proj(LN(T5));  Kt[l], Vt[l] = T'·W{k,v}_ct[l]ᵀ + b
//! per Euler step k:  X = x·in_projᵀ + b + pos_embed
//!                    per block: X += g ⊙ sublayer(mod(LN(X)))  for sa, cv, ct, mlp
//!                    x ← x − (1/steps)·head(mod_f(LN(X)))
//! ```
//! `mod(n) = n·(1 + scale) + shift` with gate g for adaptive sub-layers, the affine LN and g = 1
//! otherwise. Noise is at t = 1 and Euler runs from 1 to 0 (pi0/SmolVLA convention, §4.1).
//!
//! Each block's K and V are one GEMM against its K/V weights stacked as rows (layout per token
//! `[K | V]`), and each block's modulation for all integration steps is one GEMM over the
//! (env, step) rows (layout per row: `(shift, scale, gate)` per adaptive sub-layer in the order
//! sa, cv, ct, mlp). Per block rather than one GEMM for all blocks: Config B's stacked `ada`
//! weights (411 MB in f32) exceed a 128 MiB storage binding.

use std::cell::RefCell;
use std::collections::HashMap;

use engine::ops::{self, Activation, Attention, Epilogue, Gate, Matmul, ModRows, View};
use engine::{Context, DType, Recorder, Tensor};

use crate::checkpoint::{Checkpoint, CheckpointError, NamedTensor, Result};
use crate::flow;

/// The four sub-layers of a block, in the order their modulation is stored.
pub const SUBLAYERS: [&str; 4] = ["sa", "cv", "ct", "mlp"];

#[derive(Clone, Debug, PartialEq)]
pub struct ExpertConfig {
    /// Policy width d.
    pub width: usize,
    pub heads: usize,
    pub blocks: usize,
    pub mlp_hidden: usize,
    /// Action chunk length C.
    pub chunk: usize,
    pub action_dim: usize,
    pub state_dim: usize,
    /// Width of the visual (DINOv2) and text (T5) features.
    pub vis_dim: usize,
    pub txt_dim: usize,
    pub cameras: usize,
    /// Which of sa, cv, ct, mlp are adaLN-modulated and gated.
    pub adaptive: [bool; 4],
    pub eps: f32,
}

impl ExpertConfig {
    /// Config A of models.md §6.1: d = 384, adaLN on {sa, mlp}, 32.3M parameters.
    pub fn paper_a() -> ExpertConfig {
        ExpertConfig {
            width: 384,
            heads: 16,
            blocks: 8,
            mlp_hidden: 1536,
            chunk: 16,
            action_dim: 7,
            state_dim: 8,
            vis_dim: 1024,
            txt_dim: 1024,
            cameras: 2,
            adaptive: [true, false, false, true],
            eps: 1e-6,
        }
    }

    /// Config B: d = 1024, adaLN on all four sub-layers, 276.1M parameters.
    pub fn paper_b() -> ExpertConfig {
        ExpertConfig {
            width: 1024,
            mlp_hidden: 4096,
            adaptive: [true; 4],
            ..ExpertConfig::paper_a()
        }
    }

    pub fn head_dim(&self) -> usize {
        self.width / self.heads
    }

    pub fn n_adaptive(&self) -> usize {
        self.adaptive.iter().filter(|a| **a).count()
    }

    /// Modulation columns of one block.
    pub fn block_mod_width(&self) -> usize {
        3 * self.n_adaptive() * self.width
    }

    /// Modulation columns per (env, step): every block, then the final norm's (shift, scale).
    pub fn mod_width(&self) -> usize {
        self.blocks * self.block_mod_width() + 2 * self.width
    }

    /// Column of sub-layer `s`'s shift inside a block's modulation row, if `s` is adaptive.
    pub fn mod_col(&self, s: usize) -> Option<usize> {
        if !self.adaptive[s] {
            return None;
        }
        let j = self.adaptive[..s].iter().filter(|a| **a).count();
        Some(j * 3 * self.width)
    }

    /// Every tensor of the expert with its shape, in the names of models.md §6.2.
    pub fn tensor_shapes(&self) -> Vec<(String, Vec<usize>)> {
        let (d, a) = (self.width, self.action_dim);
        let mut v: Vec<(String, Vec<usize>)> = vec![
            ("vis.cam_embed".into(), vec![self.cameras, self.vis_dim]),
            ("vis.norm.weight".into(), vec![self.vis_dim]),
            ("vis.norm.bias".into(), vec![self.vis_dim]),
            ("vis.proj.weight".into(), vec![d, self.vis_dim]),
            ("vis.proj.bias".into(), vec![d]),
            ("txt.norm.weight".into(), vec![self.txt_dim]),
            ("txt.norm.bias".into(), vec![self.txt_dim]),
            ("txt.proj.weight".into(), vec![d, self.txt_dim]),
            ("txt.proj.bias".into(), vec![d]),
            ("state.fc1.weight".into(), vec![d, self.state_dim]),
            ("state.fc1.bias".into(), vec![d]),
            ("state.fc2.weight".into(), vec![d, d]),
            ("state.fc2.bias".into(), vec![d]),
            ("time.fc1.weight".into(), vec![d, d]),
            ("time.fc1.bias".into(), vec![d]),
            ("time.fc2.weight".into(), vec![d, d]),
            ("time.fc2.bias".into(), vec![d]),
            ("act.in_proj.weight".into(), vec![d, a]),
            ("act.in_proj.bias".into(), vec![d]),
            ("act.pos_embed".into(), vec![self.chunk, d]),
        ];
        for l in 0..self.blocks {
            let p = |s: &str| format!("blocks.{l}.{s}");
            if self.n_adaptive() > 0 {
                v.push((p("ada.weight"), vec![self.block_mod_width(), d]));
                v.push((p("ada.bias"), vec![self.block_mod_width()]));
            }
            for (s, name) in SUBLAYERS.iter().enumerate() {
                if !self.adaptive[s] {
                    v.push((p(&format!("norm_{name}.weight")), vec![d]));
                    v.push((p(&format!("norm_{name}.bias")), vec![d]));
                }
            }
            for att in ["sa", "cv", "ct"] {
                for w in ["q", "k", "v", "o"] {
                    v.push((p(&format!("{att}.{w}.weight")), vec![d, d]));
                    v.push((p(&format!("{att}.{w}.bias")), vec![d]));
                }
            }
            v.push((p("mlp.fc1.weight"), vec![self.mlp_hidden, d]));
            v.push((p("mlp.fc1.bias"), vec![self.mlp_hidden]));
            v.push((p("mlp.fc2.weight"), vec![d, self.mlp_hidden]));
            v.push((p("mlp.fc2.bias"), vec![d]));
        }
        v.push(("final.ada.weight".into(), vec![2 * d, d]));
        v.push(("final.ada.bias".into(), vec![2 * d]));
        v.push(("head.weight".into(), vec![a, d]));
        v.push(("head.bias".into(), vec![a]));
        v
    }

    pub fn params(&self) -> usize {
        self.tensor_shapes()
            .iter()
            .map(|(_, s)| s.iter().product::<usize>())
            .sum()
    }

    /// Parameters read by every integration step (the rest is read once per control step).
    pub fn per_step_params(&self) -> usize {
        let (d, r) = (self.width, self.mlp_hidden);
        let norms = 2 * d * (4 - self.n_adaptive());
        // sa q/k/v/o, cv q/o, ct q/o, mlp
        let block = 8 * (d * d + d) + 2 * r * d + r + d + norms;
        self.blocks * block + (self.action_dim + 1) * d + self.action_dim * (d + 1) + self.chunk * d
    }

    /// FLOP (2 per multiply-add) of one control step for one environment: `nv` visual tokens,
    /// `lt` text tokens (their projection is per task and not counted), `steps` Euler steps.
    /// Returns (once per control step, per integration step).
    pub fn flops(&self, nv: usize, lt: usize, steps: usize) -> (f64, f64) {
        let (d, c) = (self.width as f64, self.chunk as f64);
        let (nv, lt, s) = (nv as f64, lt as f64, steps as f64);
        let once = 2.0 * nv * self.vis_dim as f64 * d
            + self.blocks as f64 * 2.0 * nv * d * 2.0 * d
            + 2.0 * self.state_dim as f64 * d
            + 2.0 * d * d
            + s * 2.0 * d * self.mod_width() as f64;
        let attn = |lk: f64| 4.0 * c * lk * d;
        let block = 2.0 * c * d * 3.0 * d
            + attn(c)
            + 3.0 * 2.0 * c * d * d // sa o, cv q/o
            + attn(nv)
            + 2.0 * 2.0 * c * d * d
            + attn(lt)
            + 2.0 * 2.0 * c * d * self.mlp_hidden as f64;
        let step = self.blocks as f64 * block + 2.0 * c * self.action_dim as f64 * d * 2.0;
        (once, step)
    }

    /// Reads the dimensions from a checkpoint's shapes; `heads` and `eps` are not visible in
    /// shapes and come from config.json.
    pub fn from_checkpoint(ck: &Checkpoint, heads: usize, eps: f32) -> Result<ExpertConfig> {
        let shape = |n: &str| -> Result<Vec<usize>> {
            ck.shape(n).ok_or_else(|| CheckpointError::Missing {
                folder: ck.folder.display().to_string(),
                name: n.into(),
            })
        };
        let in_proj = shape("act.in_proj.weight")?;
        let (width, action_dim) = (in_proj[0], in_proj[1]);
        let mut blocks = 0;
        while ck.has(&format!("blocks.{blocks}.sa.q.weight")) {
            blocks += 1;
        }
        let mut adaptive = [false; 4];
        for (s, name) in SUBLAYERS.iter().enumerate() {
            adaptive[s] = !ck.has(&format!("blocks.0.norm_{name}.weight"));
        }
        let cam = shape("vis.cam_embed")?;
        let c = ExpertConfig {
            width,
            heads,
            blocks,
            mlp_hidden: shape("blocks.0.mlp.fc1.weight")?[0],
            chunk: shape("act.pos_embed")?[0],
            action_dim,
            state_dim: shape("state.fc1.weight")?[1],
            vis_dim: cam[1],
            txt_dim: shape("txt.proj.weight")?[1],
            cameras: cam[0],
            adaptive,
            eps,
        };
        if blocks == 0 || heads == 0 || width % heads != 0 {
            return Err(CheckpointError::File {
                path: ck.folder.display().to_string(),
                message: format!(
                    "expert with {blocks} blocks, width {width} and {heads} heads is not valid"
                ),
            });
        }
        // every tensor the definition needs, with its exact shape
        for (name, want) in c.tensor_shapes() {
            let got = shape(&name)?;
            if got != want {
                return Err(CheckpointError::Shape {
                    folder: ck.folder.display().to_string(),
                    name,
                    got,
                    want,
                });
            }
        }
        Ok(c)
    }

    /// Random weights: linear weights N(0, 1/fan_in), biases N(0, bias_std²), norm weights
    /// 1 + N(0, 0.1²), embeddings N(0, 0.02²); `ada_std` = 0 gives adaLN-zero (the training
    /// initialisation, every block an identity), tests use a non-zero value.
    pub fn random_tensors(&self, seed: u64, bias_std: f32, ada_std: f32) -> Vec<NamedTensor> {
        self.tensor_shapes()
            .into_iter()
            .enumerate()
            .map(|(i, (name, shape))| {
                let n: usize = shape.iter().product();
                let z = engine::rng::normal(seed, 1000 + i as u64, 0, n);
                let std = if name.ends_with(".ada.weight") || name.contains(".ada.") {
                    ada_std
                } else if name.ends_with("norm.weight") || name.contains(".norm_") {
                    0.1
                } else if name.ends_with(".bias") {
                    bias_std
                } else if name.ends_with("cam_embed") || name.ends_with("pos_embed") {
                    0.02
                } else {
                    (shape[1] as f32).powf(-0.5)
                };
                let is_norm_w = name.ends_with("norm.weight")
                    || (name.contains(".norm_") && name.ends_with(".weight"));
                let data = z
                    .iter()
                    .map(|v| if is_norm_w { 1.0 + std * v } else { std * v })
                    .collect();
                NamedTensor { name, shape, data }
            })
            .collect()
    }
}

struct Linear {
    w: Tensor,
    b: Tensor,
}

struct Block {
    /// Affine norms of non-adaptive sub-layers (weight, bias), by sub-layer index.
    norms: [Option<(Tensor, Tensor)>; 4],
    sa_qkv: Linear,
    sa_o: Linear,
    cv_q: Linear,
    cv_o: Linear,
    ct_q: Linear,
    ct_o: Linear,
    fc1: Linear,
    fc2: Linear,
    /// K and V weights stacked as rows: (2d, d).
    cv_kv: Linear,
    ct_kv: Linear,
    /// (3·n·d, d) for the n adaptive sub-layers.
    ada: Option<Linear>,
}

/// Keys and values of the text or visual tokens, per block `(B, L, 2d)` laid out `[K | V]` per
/// token, with the batch stride 0 when one set is shared by the whole batch, and a key mask
/// when padded.
pub struct KeyValues {
    pub kv: Vec<Tensor>,
    pub len: usize,
    pub batch_stride: usize,
    pub mask: Option<Tensor>,
}

/// Which exact savings of §6.3 are used (all on by default; off only to prove them exact).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Caching {
    /// Text K/V computed once (per task) instead of in every integration step.
    pub text: bool,
    /// Visual K/V computed once per control step instead of in every integration step.
    pub visual: bool,
    /// Conditioning and modulation of all integration steps in one batched GEMM.
    pub time: bool,
}

impl Default for Caching {
    fn default() -> Self {
        Caching {
            text: true,
            visual: true,
            time: true,
        }
    }
}

/// Per-task text input: projected K/V (cached) or the raw T5 features (uncached runs).
pub enum TextInput<'a> {
    Cached(&'a KeyValues),
    /// T5 features `(B, L, txt_dim)` with an optional key mask, projected in every step.
    Features {
        t5: &'a Tensor,
        len: usize,
        mask: Option<&'a Tensor>,
    },
}

/// Modulation rows for every (env, step): per block (B, n_t, 3·n·d), final norm (B, n_t, 2d).
struct Modulation {
    blocks: Vec<Option<Tensor>>,
    fin: Tensor,
    nt: usize,
}

impl Modulation {
    /// The rows of integration step k (one per environment).
    fn rows(t: &Tensor, k: usize, nt: usize) -> ModRows<'_> {
        let w = t.cols();
        ModRows {
            tensor: t,
            offset: k * w,
            row_stride: nt * w,
        }
    }
}

pub struct Expert {
    pub config: ExpertConfig,
    ctx: Context,
    cam_embed: Vec<f32>,
    vis_norm: (Tensor, Tensor),
    vis_proj: Linear,
    txt_norm: (Tensor, Tensor),
    txt_proj: Linear,
    state_fc1: Linear,
    state_fc2: Linear,
    time_fc1: Linear,
    time_fc2: Linear,
    in_proj: Linear,
    pos_embed: Tensor,
    blocks: Vec<Block>,
    final_ada: Linear,
    head: Linear,
    /// cam_embed repeated per token, per visual token count.
    cam_tables: RefCell<HashMap<usize, Tensor>>,
    /// time.fc2(SiLU(time.fc1(sincos(t_k)))) for every k, per step count.
    time_tables: RefCell<HashMap<usize, Tensor>>,
    weight_bytes: u64,
}

impl Expert {
    pub fn load(ctx: &Context, ck: &Checkpoint, heads: usize, eps: f32) -> Result<Expert> {
        let config = ExpertConfig::from_checkpoint(ck, heads, eps)?;
        let c = &config;
        let d = c.width;
        let t = |name: &str, shape: &[usize]| ck.tensor(ctx, name, shape);
        let lin = |p: &str, n: usize, k: usize| -> Result<Linear> {
            Ok(Linear {
                w: t(&format!("{p}.weight"), &[n, k])?,
                b: t(&format!("{p}.bias"), &[n])?,
            })
        };
        let vis_proj = lin("vis.proj", d, c.vis_dim)?;
        let txt_proj = lin("txt.proj", d, c.txt_dim)?;
        let state_fc1 = lin("state.fc1", d, c.state_dim)?;
        let state_fc2 = lin("state.fc2", d, d)?;
        let time_fc1 = lin("time.fc1", d, d)?;
        let time_fc2 = lin("time.fc2", d, d)?;
        let in_proj = lin("act.in_proj", d, c.action_dim)?;
        let head = lin("head", c.action_dim, d)?;
        let mut blocks = Vec::with_capacity(c.blocks);
        for l in 0..c.blocks {
            let p = |s: &str| format!("blocks.{l}.{s}");
            let mut norms: [Option<(Tensor, Tensor)>; 4] = Default::default();
            for (s, name) in SUBLAYERS.iter().enumerate() {
                if !c.adaptive[s] {
                    norms[s] = Some((
                        t(&p(&format!("norm_{name}.weight")), &[d])?,
                        t(&p(&format!("norm_{name}.bias")), &[d])?,
                    ));
                }
            }
            let names = |w: &str| {
                ["q", "k", "v"]
                    .iter()
                    .map(|x| p(&format!("sa.{x}.{w}")))
                    .collect::<Vec<_>>()
            };
            let sa_qkv = Linear {
                w: ck.concat_rows(ctx, &names("weight"), &[d])?,
                b: ck.concat_rows(ctx, &names("bias"), &[])?,
            };
            let lin = |s: &str, n: usize, k: usize| -> Result<Linear> {
                let w = ck.tensor(ctx, &p(&format!("{s}.weight")), &[n, k])?;
                let b = ck.tensor(ctx, &p(&format!("{s}.bias")), &[n])?;
                Ok(Linear { w, b })
            };
            let kv = |att: &str| -> Result<Linear> {
                let names = |w: &str| vec![p(&format!("{att}.k.{w}")), p(&format!("{att}.v.{w}"))];
                Ok(Linear {
                    w: ck.concat_rows(ctx, &names("weight"), &[d])?,
                    b: ck.concat_rows(ctx, &names("bias"), &[])?,
                })
            };
            let ada = if c.n_adaptive() > 0 {
                Some(lin("ada", c.block_mod_width(), d)?)
            } else {
                None
            };
            blocks.push(Block {
                norms,
                cv_kv: kv("cv")?,
                ct_kv: kv("ct")?,
                ada,
                sa_qkv,
                sa_o: lin("sa.o", d, d)?,
                cv_q: lin("cv.q", d, d)?,
                cv_o: lin("cv.o", d, d)?,
                ct_q: lin("ct.q", d, d)?,
                ct_o: lin("ct.o", d, d)?,
                fc1: lin("mlp.fc1", c.mlp_hidden, d)?,
                fc2: lin("mlp.fc2", d, c.mlp_hidden)?,
            });
        }
        let final_ada = lin("final.ada", 2 * d, d)?;
        let (pos, _) = ck.f32s_shape("act.pos_embed")?;
        let pos_embed = ctx.upload_f32(&[c.chunk, d], &pos)?;
        let vis_norm = (
            t("vis.norm.weight", &[c.vis_dim])?,
            t("vis.norm.bias", &[c.vis_dim])?,
        );
        let txt_norm = (
            t("txt.norm.weight", &[c.txt_dim])?,
            t("txt.norm.bias", &[c.txt_dim])?,
        );
        let cam_embed = ck.f32s("vis.cam_embed", &[c.cameras, c.vis_dim])?;
        let mut e = Expert {
            ctx: ctx.clone(),
            cam_embed,
            vis_norm,
            vis_proj,
            txt_norm,
            txt_proj,
            state_fc1,
            state_fc2,
            time_fc1,
            time_fc2,
            in_proj,
            pos_embed,
            blocks,
            final_ada,
            head,
            cam_tables: RefCell::new(HashMap::new()),
            time_tables: RefCell::new(HashMap::new()),
            weight_bytes: 0,
            config,
        };
        let lins = |l: &Linear| l.w.bytes() + l.b.bytes();
        let mut bytes = 4 * e.cam_embed.len() as u64 + e.pos_embed.bytes();
        for (w, b) in [&e.vis_norm, &e.txt_norm] {
            bytes += w.bytes() + b.bytes();
        }
        for l in [
            &e.vis_proj,
            &e.txt_proj,
            &e.state_fc1,
            &e.state_fc2,
            &e.time_fc1,
            &e.time_fc2,
            &e.in_proj,
            &e.final_ada,
            &e.head,
        ] {
            bytes += lins(l);
        }
        for blk in &e.blocks {
            for l in [
                &blk.sa_qkv,
                &blk.sa_o,
                &blk.cv_q,
                &blk.cv_o,
                &blk.ct_q,
                &blk.ct_o,
                &blk.fc1,
                &blk.fc2,
                &blk.cv_kv,
                &blk.ct_kv,
            ] {
                bytes += lins(l);
            }
            bytes += blk.ada.as_ref().map_or(0, lins);
            for (w, b) in blk.norms.iter().flatten() {
                bytes += w.bytes() + b.bytes();
            }
        }
        e.weight_bytes = bytes;
        Ok(e)
    }

    /// Bytes of every weight on the device.
    pub fn weight_bytes(&self) -> u64 {
        self.weight_bytes
    }

    pub fn weight_dtype(&self) -> DType {
        self.head.w.dtype()
    }

    fn cam_table(&self, nv: usize) -> Result<Tensor> {
        let c = &self.config;
        if let Some(t) = self.cam_tables.borrow().get(&nv) {
            return Ok(t.clone());
        }
        let per = nv / c.cameras;
        let mut table = Vec::with_capacity(nv * c.vis_dim);
        for cam in 0..c.cameras {
            for _ in 0..per {
                table.extend_from_slice(&self.cam_embed[cam * c.vis_dim..(cam + 1) * c.vis_dim]);
            }
        }
        let t = self.ctx.upload_f32(&[nv, c.vis_dim], &table)?;
        self.cam_tables.borrow_mut().insert(nv, t.clone());
        Ok(t)
    }

    /// Keys and values of every block for the visual tokens `vis` (B, cameras·T, vis_dim), the
    /// DINOv2 outputs of each environment's cameras in camera order.
    pub fn visual_kv(&self, rec: &mut Recorder, vis: &Tensor) -> Result<KeyValues> {
        let c = &self.config;
        let (b, nv) = match vis.shape() {
            [b, nv, dv] if *dv == c.vis_dim && nv % c.cameras == 0 => (*b, *nv),
            s => {
                return Err(CheckpointError::File {
                    path: "visual tokens".into(),
                    message: format!(
                        "shape {s:?} is not (B, {} cameras × T, {})",
                        c.cameras, c.vis_dim
                    ),
                })
            }
        };
        let table = self.cam_table(nv)?;
        let v = ops::add(rec, vis, &table)?;
        let v = ops::layer_norm(rec, &v, &self.vis_norm.0, &self.vis_norm.1, c.eps)?;
        let v = ops::linear(
            rec,
            &v,
            &self.vis_proj.w,
            Some(&self.vis_proj.b),
            Epilogue::default(),
        )?;
        let kv = self
            .blocks
            .iter()
            .map(|blk| {
                let kv = ops::linear(
                    rec,
                    &v,
                    &blk.cv_kv.w,
                    Some(&blk.cv_kv.b),
                    Epilogue::default(),
                )?;
                Ok(kv.reshape(&[b, nv, 2 * c.width])?)
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(KeyValues {
            kv,
            len: nv,
            batch_stride: nv * 2 * c.width,
            mask: None,
        })
    }

    /// Keys and values of every block for text features `t5` (.., L, txt_dim): per block
    /// (.., L, 2d), `[K | V]` per token.
    pub fn text_kv(&self, rec: &mut Recorder, t5: &Tensor) -> Result<Vec<Tensor>> {
        let c = &self.config;
        if t5.cols() != c.txt_dim {
            return Err(CheckpointError::File {
                path: "text features".into(),
                message: format!("shape {:?} does not end in {}", t5.shape(), c.txt_dim),
            });
        }
        let t = ops::layer_norm(rec, t5, &self.txt_norm.0, &self.txt_norm.1, c.eps)?;
        let t = ops::linear(
            rec,
            &t,
            &self.txt_proj.w,
            Some(&self.txt_proj.b),
            Epilogue::default(),
        )?;
        self.blocks
            .iter()
            .map(|blk| {
                Ok(ops::linear(
                    rec,
                    &t,
                    &blk.ct_kv.w,
                    Some(&blk.ct_kv.b),
                    Epilogue::default(),
                )?)
            })
            .collect()
    }

    /// The text K/V of a batch from each environment's cached per-block (L_b, 2d) tensors
    /// ([`Expert::text_kv`]). With `shared` (every environment has the same instruction) one set
    /// serves the whole batch; otherwise the rows are copied into zero-padded (B, L_max, 2d)
    /// tensors with a key mask (padding keys are skipped, so the result equals the unpadded
    /// attention).
    pub fn batch_text(
        &self,
        rec: &mut Recorder,
        kvs: &[&[Tensor]],
        shared: bool,
    ) -> Result<KeyValues> {
        let c = &self.config;
        let width = 2 * c.width;
        for kv in kvs {
            if kv.len() != c.blocks
                || kv
                    .iter()
                    .any(|t| t.cols() != width || t.rows() != kv[0].rows())
            {
                return Err(CheckpointError::File {
                    path: "text keys/values".into(),
                    message: format!(
                        "{} tensors {:?}, expected {} blocks of (L, {width})",
                        kv.len(),
                        kv.first().map(|t| t.shape().to_vec()),
                        c.blocks
                    ),
                });
            }
        }
        if shared || kvs.len() == 1 {
            return Ok(KeyValues {
                kv: kvs[0].to_vec(),
                len: kvs[0][0].rows(),
                batch_stride: 0,
                mask: None,
            });
        }
        let b = kvs.len();
        let lmax = kvs.iter().map(|t| t[0].rows()).max().unwrap_or(1);
        let mut mask = vec![0u32; b * lmax];
        for (i, t) in kvs.iter().enumerate() {
            mask[i * lmax..i * lmax + t[0].rows()].fill(1);
        }
        let mut out = Vec::with_capacity(c.blocks);
        for l in 0..c.blocks {
            let kv = self
                .ctx
                .upload_f32(&[b, lmax, width], &vec![0.0; b * lmax * width])?;
            for (i, t) in kvs.iter().enumerate() {
                let rows = t[l].rows();
                ops::copy_strided_into(
                    rec,
                    &t[l],
                    ops::Strided {
                        offset: 0,
                        strides: [0, 0, width, 1],
                    },
                    &kv,
                    ops::Strided {
                        offset: i * lmax * width,
                        strides: [0, 0, width, 1],
                    },
                    [1, 1, rows, width],
                )?;
            }
            out.push(kv);
        }
        Ok(KeyValues {
            kv: out,
            len: lmax,
            batch_stride: lmax * width,
            mask: Some(self.ctx.upload_u32(&[b, lmax], &mask)?),
        })
    }

    fn time_table(&self, steps: usize) -> Result<Tensor> {
        if let Some(t) = self.time_tables.borrow().get(&steps) {
            return Ok(t.clone());
        }
        let d = self.config.width;
        let mut rec = self.ctx.recorder("expert time table");
        let t = self.time_embedding(&mut rec, &flow::euler_times(steps))?;
        rec.submit();
        self.time_tables.borrow_mut().insert(steps, t.clone());
        debug_assert_eq!(t.shape(), &[steps, d]);
        Ok(t)
    }

    /// time.fc2(SiLU(time.fc1(sincos(t)))) for each t: (len, d).
    fn time_embedding(&self, rec: &mut Recorder, times: &[f64]) -> Result<Tensor> {
        let d = self.config.width;
        let sincos: Vec<f32> = times
            .iter()
            .flat_map(|t| flow::sinusoidal_time_embedding(*t, d))
            .collect();
        let s = self.ctx.upload_f32(&[times.len(), d], &sincos)?;
        let h = ops::linear(
            rec,
            &s,
            &self.time_fc1.w,
            Some(&self.time_fc1.b),
            Epilogue::act(Activation::Silu),
        )?;
        Ok(ops::linear(
            rec,
            &h,
            &self.time_fc2.w,
            Some(&self.time_fc2.b),
            Epilogue::default(),
        )?)
    }

    /// Modulation rows (B, n_t, mod_width) for the normalised states (B, S) and the time
    /// embeddings `e_t` (n_t, d): `ada(SiLU(e_t + state.fc2(SiLU(state.fc1(s)))))`.
    fn modulation(&self, rec: &mut Recorder, state: &Tensor, e_t: &Tensor) -> Result<Modulation> {
        let c = &self.config;
        let (b, d, nt) = (state.rows(), c.width, e_t.rows());
        let h = ops::linear(
            rec,
            state,
            &self.state_fc1.w,
            Some(&self.state_fc1.b),
            Epilogue::act(Activation::Silu),
        )?;
        // e_s broadcast over the n_t rows of each environment (x row stride 0), plus e_t
        let pre = self.ctx.empty(&[b, nt, d], DType::F32)?;
        let spec = Matmul {
            bias: Some(&self.state_fc2.b),
            residual: Some(View {
                tensor: e_t,
                offset: 0,
                row_stride: d,
                batch_stride: 0,
            }),
            ..Matmul::nt(
                b,
                nt,
                d,
                d,
                View {
                    tensor: &h,
                    offset: 0,
                    row_stride: 0,
                    batch_stride: d,
                },
                View {
                    batch_stride: 0,
                    ..View::contiguous(&self.state_fc2.w)
                },
            )
        };
        ops::matmul_into(rec, &spec, View::contiguous(&pre))?;
        let cond = ops::activation(rec, &pre, Activation::Silu)?;
        let blocks = self
            .blocks
            .iter()
            .map(|blk| {
                blk.ada
                    .as_ref()
                    .map(|a| ops::linear(rec, &cond, &a.w, Some(&a.b), Epilogue::default()))
                    .transpose()
            })
            .collect::<engine::Result<Vec<_>>>()?;
        let fin = ops::linear(
            rec,
            &cond,
            &self.final_ada.w,
            Some(&self.final_ada.b),
            Epilogue::default(),
        )?;
        Ok(Modulation { blocks, fin, nt })
    }

    fn norm_in(
        &self,
        rec: &mut Recorder,
        x: &Tensor,
        blk: &Block,
        s: usize,
        m: Option<ModRows<'_>>,
    ) -> Result<Tensor> {
        let c = &self.config;
        Ok(match (&blk.norms[s], c.mod_col(s), m) {
            (Some((w, b)), _, _) => ops::layer_norm(rec, x, w, b, c.eps)?,
            (None, Some(col), Some(m)) => {
                ops::modulated_layer_norm(rec, x, m, c.chunk, col, col + c.width, c.eps)?
            }
            _ => unreachable!("a sub-layer is adaptive or has a norm"),
        })
    }

    /// `x + g ⊙ (a·Wᵀ + b)`, g the sub-layer's gate row per environment (1 if not adaptive).
    #[allow(clippy::too_many_arguments)]
    fn gated_residual(
        &self,
        rec: &mut Recorder,
        a: &Tensor,
        lin: &Linear,
        x: &Tensor,
        s: usize,
        m: Option<ModRows<'_>>,
    ) -> Result<Tensor> {
        let c = &self.config;
        let rows = x.rows();
        let (n, k) = (lin.w.shape()[0], lin.w.shape()[1]);
        let a = a.reshape(&[rows, k])?;
        let y = self.ctx.empty(x.shape(), DType::F32)?;
        let spec = Matmul {
            bias: Some(&lin.b),
            residual: Some(View::contiguous(x)),
            gate: c.mod_col(s).zip(m).map(|(col, m)| Gate {
                tensor: m.tensor,
                offset: m.offset + col + 2 * c.width,
                row_stride: m.row_stride,
                group: c.chunk,
            }),
            ..Matmul::nt(
                1,
                rows,
                n,
                k,
                View::contiguous(&a),
                View::contiguous(&lin.w),
            )
        };
        ops::matmul_into(rec, &spec, View::contiguous(&y))?;
        Ok(y)
    }

    fn cross_attention(
        &self,
        rec: &mut Recorder,
        q: &Tensor,
        kv: &KeyValues,
        l: usize,
        b: usize,
    ) -> Result<Tensor> {
        let c = &self.config;
        let (d, hd) = (c.width, c.head_dim());
        let q = q.reshape(&[b, c.chunk, d])?;
        let k = View {
            tensor: &kv.kv[l],
            offset: 0,
            row_stride: 2 * d,
            batch_stride: kv.batch_stride,
        };
        Ok(ops::attention(
            rec,
            &Attention {
                batch: b,
                lq: c.chunk,
                lk: kv.len,
                heads: c.heads,
                head_dim: hd,
                q: View::contiguous(&q),
                k,
                v: View { offset: d, ..k },
                scale: 1.0 / (hd as f32).sqrt(),
                bias: None,
                key_mask: kv.mask.as_ref(),
                causal: false,
            },
        )?)
    }

    /// One Euler step: `x (B, C, A) → x + dt·v(x, t_k)`, modulation rows of step k in `mods`.
    #[allow(clippy::too_many_arguments)]
    fn euler_step(
        &self,
        rec: &mut Recorder,
        x: &Tensor,
        mods: &Modulation,
        k: usize,
        vis: &KeyValues,
        txt: &KeyValues,
        dt: &Tensor,
    ) -> Result<Tensor> {
        let c = &self.config;
        let (b, cc, d) = (x.shape()[0], c.chunk, c.width);
        // X = x·in_projᵀ + b + pos_embed (pos_embed broadcast over environments)
        let mut h = self.ctx.empty(&[b * cc, d], DType::F32)?;
        let spec = Matmul {
            bias: Some(&self.in_proj.b),
            residual: Some(View {
                tensor: &self.pos_embed,
                offset: 0,
                row_stride: d,
                batch_stride: 0,
            }),
            ..Matmul::nt(
                b,
                cc,
                d,
                c.action_dim,
                View::contiguous(x),
                View {
                    batch_stride: 0,
                    ..View::contiguous(&self.in_proj.w)
                },
            )
        };
        ops::matmul_into(
            rec,
            &spec,
            View {
                tensor: &h,
                offset: 0,
                row_stride: d,
                batch_stride: cc * d,
            },
        )?;
        let nt = mods.nt;
        for (l, blk) in self.blocks.iter().enumerate() {
            let m = mods.blocks[l].as_ref().map(|t| Modulation::rows(t, k, nt));
            // self-attention over the chunk's tokens (bidirectional)
            let n = self.norm_in(rec, &h, blk, 0, m)?;
            let qkv = ops::linear(
                rec,
                &n,
                &blk.sa_qkv.w,
                Some(&blk.sa_qkv.b),
                Epilogue::default(),
            )?;
            let a = ops::fused_self_attention(
                rec,
                &qkv,
                b,
                cc,
                c.heads,
                c.head_dim(),
                1.0 / (c.head_dim() as f32).sqrt(),
                None,
                None,
            )?;
            h = self.gated_residual(rec, &a, &blk.sa_o, &h, 0, m)?;
            // visual cross-attention
            let n = self.norm_in(rec, &h, blk, 1, m)?;
            let q = ops::linear(rec, &n, &blk.cv_q.w, Some(&blk.cv_q.b), Epilogue::default())?;
            let a = self.cross_attention(rec, &q, vis, l, b)?;
            h = self.gated_residual(rec, &a, &blk.cv_o, &h, 1, m)?;
            // text cross-attention
            let n = self.norm_in(rec, &h, blk, 2, m)?;
            let q = ops::linear(rec, &n, &blk.ct_q.w, Some(&blk.ct_q.b), Epilogue::default())?;
            let a = self.cross_attention(rec, &q, txt, l, b)?;
            h = self.gated_residual(rec, &a, &blk.ct_o, &h, 2, m)?;
            // MLP
            let n = self.norm_in(rec, &h, blk, 3, m)?;
            let f = ops::linear(
                rec,
                &n,
                &blk.fc1.w,
                Some(&blk.fc1.b),
                Epilogue::act(Activation::GeluTanh),
            )?;
            h = self.gated_residual(rec, &f, &blk.fc2, &h, 3, m)?;
        }
        let fm = Modulation::rows(&mods.fin, k, nt);
        let n = ops::modulated_layer_norm(rec, &h, fm, cc, 0, d, c.eps)?;
        // x + dt·(n·headᵀ + b): dt as a gate row shared by every row
        let y = self.ctx.empty(x.shape(), DType::F32)?;
        let spec = Matmul {
            bias: Some(&self.head.b),
            residual: Some(View {
                row_stride: c.action_dim,
                ..View::contiguous(x)
            }),
            gate: Some(Gate {
                tensor: dt,
                offset: 0,
                row_stride: 0,
                group: 1,
            }),
            ..Matmul::nt(
                1,
                b * cc,
                c.action_dim,
                d,
                View::contiguous(&n),
                View::contiguous(&self.head.w),
            )
        };
        ops::matmul_into(
            rec,
            &spec,
            View {
                row_stride: c.action_dim,
                ..View::contiguous(&y)
            },
        )?;
        Ok(y)
    }

    /// Records the whole flow integration: noise `x` (B, C, A) at t = 1 to the action chunk at
    /// t = 0 (normalised units), for visual tokens `vis` (B, cameras·T, vis_dim), text and the
    /// normalised states (B, S).
    #[allow(clippy::too_many_arguments)]
    pub fn sample(
        &self,
        rec: &mut Recorder,
        noise: &Tensor,
        vis: &Tensor,
        text: TextInput<'_>,
        state: &Tensor,
        steps: usize,
        caching: Caching,
    ) -> Result<Tensor> {
        let c = &self.config;
        let b = noise.shape()[0];
        if noise.shape() != [b, c.chunk, c.action_dim] || state.shape() != [b, c.state_dim] {
            return Err(CheckpointError::File {
                path: "expert inputs".into(),
                message: format!(
                    "noise {:?} / state {:?} are not (B, {}, {}) / (B, {})",
                    noise.shape(),
                    state.shape(),
                    c.chunk,
                    c.action_dim,
                    c.state_dim
                ),
            });
        }
        if vis.shape()[0] != b {
            return Err(CheckpointError::File {
                path: "visual tokens".into(),
                message: format!("batch {} for {b} environments", vis.shape()[0]),
            });
        }
        let dt = self.ctx.upload_f32(
            &[c.action_dim],
            &vec![(-1.0 / steps as f64) as f32; c.action_dim],
        )?;
        let times = flow::euler_times(steps);
        let text_kv = |rec: &mut Recorder| -> Result<Option<KeyValues>> {
            Ok(match &text {
                TextInput::Cached(_) => None,
                TextInput::Features { t5, len, mask } => {
                    let kv = self.text_kv(rec, t5)?;
                    let width = 2 * c.width;
                    Some(KeyValues {
                        batch_stride: if t5.shape()[0] == 1 { 0 } else { len * width },
                        kv,
                        len: *len,
                        mask: mask.map(|m| (*m).clone()),
                    })
                }
            })
        };
        let mut vis_kv = if caching.visual {
            Some(self.visual_kv(rec, vis)?)
        } else {
            None
        };
        let mut txt_kv = if caching.text { text_kv(rec)? } else { None };
        let all_mod = if caching.time {
            Some(self.modulation(rec, state, &self.time_table(steps)?)?)
        } else {
            None
        };
        let mut x = noise.clone();
        for (k, t) in times.iter().enumerate() {
            let step_vis = if caching.visual {
                None
            } else {
                Some(self.visual_kv(rec, vis)?)
            };
            let step_txt = if caching.text { None } else { text_kv(rec)? };
            let step_mod = if caching.time {
                None
            } else {
                let e_t = self.time_embedding(rec, &[*t])?;
                Some(self.modulation(rec, state, &e_t)?)
            };
            let (mods, mk) = match (&all_mod, &step_mod) {
                (Some(all), _) => (all, k),
                (None, Some(one)) => (one, 0),
                _ => unreachable!(),
            };
            let vkv = step_vis.as_ref().or(vis_kv.as_ref()).unwrap();
            let tkv = match (&text, step_txt.as_ref().or(txt_kv.as_ref())) {
                (_, Some(kv)) => kv,
                (TextInput::Cached(kv), None) => *kv,
                _ => unreachable!(),
            };
            x = self.euler_step(rec, &x, mods, mk, vkv, tkv, &dt)?;
        }
        vis_kv.take();
        txt_kv.take();
        Ok(x)
    }
}

/// The expert on the CPU in f64, straight from the equations of models.md §6.3 (no fused or
/// batched GEMMs, no caches): the parity reference for [`Expert`].
pub mod reference {
    use super::*;

    pub struct HostExpert {
        pub config: ExpertConfig,
        w: HashMap<String, Vec<f32>>,
    }

    fn linear(x: &[f64], k: usize, w: &[f32], b: &[f32]) -> Vec<f64> {
        let n = b.len();
        x.chunks_exact(k)
            .flat_map(|row| {
                (0..n).map(move |j| {
                    b[j] as f64
                        + row
                            .iter()
                            .zip(&w[j * k..(j + 1) * k])
                            .map(|(a, w)| a * *w as f64)
                            .sum::<f64>()
                })
            })
            .collect()
    }

    fn layer_norm(x: &[f64], d: usize, eps: f64) -> Vec<f64> {
        x.chunks_exact(d)
            .flat_map(|r| {
                let mu = r.iter().sum::<f64>() / d as f64;
                let var = r.iter().map(|v| (v - mu) * (v - mu)).sum::<f64>() / d as f64;
                let inv = 1.0 / (var + eps).sqrt();
                r.iter().map(move |v| (v - mu) * inv).collect::<Vec<_>>()
            })
            .collect()
    }

    fn silu(v: f64) -> f64 {
        v / (1.0 + (-v).exp())
    }

    fn gelu_tanh(v: f64) -> f64 {
        0.5 * v * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (v + 0.044715 * v * v * v)).tanh())
    }

    /// softmax(q·kᵀ/√hd)·v per head; q (Lq, d), k/v (Lk, d).
    fn attention(q: &[f64], k: &[f64], v: &[f64], d: usize, heads: usize) -> Vec<f64> {
        let hd = d / heads;
        let (lq, lk) = (q.len() / d, k.len() / d);
        let mut out = vec![0.0; lq * d];
        for h in 0..heads {
            for i in 0..lq {
                let s: Vec<f64> = (0..lk)
                    .map(|j| {
                        (0..hd)
                            .map(|e| q[i * d + h * hd + e] * k[j * d + h * hd + e])
                            .sum::<f64>()
                            / (hd as f64).sqrt()
                    })
                    .collect();
                let mx = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let p: Vec<f64> = s.iter().map(|v| (v - mx).exp()).collect();
                let z: f64 = p.iter().sum();
                for e in 0..hd {
                    out[i * d + h * hd + e] =
                        (0..lk).map(|j| p[j] * v[j * d + h * hd + e]).sum::<f64>() / z;
                }
            }
        }
        out
    }

    impl HostExpert {
        pub fn new(ck: &Checkpoint, heads: usize, eps: f32) -> Result<HostExpert> {
            let config = ExpertConfig::from_checkpoint(ck, heads, eps)?;
            let mut w = HashMap::new();
            for (name, shape) in config.tensor_shapes() {
                w.insert(name.clone(), ck.f32s(&name, &shape)?);
            }
            Ok(HostExpert { config, w })
        }

        fn t(&self, name: &str) -> &[f32] {
            &self.w[name]
        }

        fn lin(&self, x: &[f64], k: usize, p: &str) -> Vec<f64> {
            linear(
                x,
                k,
                self.t(&format!("{p}.weight")),
                self.t(&format!("{p}.bias")),
            )
        }

        /// One environment: visual tokens (cameras·T, vis_dim) in camera order, T5 features
        /// (L, txt_dim), normalised state (S), noise (C, A) → the chunk at t = 0.
        pub fn sample(
            &self,
            vis: &[f32],
            text: &[f32],
            state: &[f32],
            noise: &[f32],
            steps: usize,
        ) -> Vec<f64> {
            let c = &self.config;
            let (d, eps) = (c.width, c.eps as f64);
            let f = |v: &[f32]| v.iter().map(|x| *x as f64).collect::<Vec<f64>>();
            let affine = |x: Vec<f64>, p: &str, dim: usize| -> Vec<f64> {
                let (w, b) = (self.t(&format!("{p}.weight")), self.t(&format!("{p}.bias")));
                x.iter()
                    .enumerate()
                    .map(|(i, v)| v * w[i % dim] as f64 + b[i % dim] as f64)
                    .collect()
            };
            // visual tokens → policy width
            let nv = vis.len() / c.vis_dim;
            let cam = self.t("vis.cam_embed");
            let v: Vec<f64> = vis
                .iter()
                .enumerate()
                .map(|(i, x)| {
                    let (tok, j) = (i / c.vis_dim, i % c.vis_dim);
                    *x as f64 + cam[(tok / (nv / c.cameras)) * c.vis_dim + j] as f64
                })
                .collect();
            let v = affine(layer_norm(&v, c.vis_dim, eps), "vis.norm", c.vis_dim);
            let vp = self.lin(&v, c.vis_dim, "vis.proj");
            let t = affine(layer_norm(&f(text), c.txt_dim, eps), "txt.norm", c.txt_dim);
            let tp = self.lin(&t, c.txt_dim, "txt.proj");
            let e_s = {
                let h: Vec<f64> = self
                    .lin(&f(state), c.state_dim, "state.fc1")
                    .into_iter()
                    .map(silu)
                    .collect();
                self.lin(&h, d, "state.fc2")
            };
            let mut x = f(noise);
            let dt = -1.0 / steps as f64;
            for tk in flow::euler_times(steps) {
                let st: Vec<f64> = flow::sinusoidal_time_embedding(tk, d)
                    .iter()
                    .map(|v| *v as f64)
                    .collect();
                let h: Vec<f64> = self.lin(&st, d, "time.fc1").into_iter().map(silu).collect();
                let e_t = self.lin(&h, d, "time.fc2");
                let cond: Vec<f64> = e_t.iter().zip(&e_s).map(|(a, b)| silu(a + b)).collect();
                let pos = self.t("act.pos_embed");
                let mut hx: Vec<f64> = self
                    .lin(&x, c.action_dim, "act.in_proj")
                    .iter()
                    .enumerate()
                    .map(|(i, v)| v + pos[i] as f64)
                    .collect();
                for l in 0..c.blocks {
                    let p = |s: &str| format!("blocks.{l}.{s}");
                    let ada = if c.n_adaptive() > 0 {
                        self.lin(&cond, d, &p("ada"))
                    } else {
                        vec![]
                    };
                    let mut j = 0;
                    for (s, name) in SUBLAYERS.iter().enumerate() {
                        let n = layer_norm(&hx, d, eps);
                        let (n, gate) = if c.adaptive[s] {
                            let m = &ada[j * 3 * d..(j + 1) * 3 * d];
                            j += 1;
                            let n: Vec<f64> = n
                                .iter()
                                .enumerate()
                                .map(|(i, v)| v * (1.0 + m[d + i % d]) + m[i % d])
                                .collect();
                            (n, m[2 * d..].to_vec())
                        } else {
                            (affine(n, &p(&format!("norm_{name}")), d), vec![1.0; d])
                        };
                        let out = match *name {
                            "sa" => {
                                let q = self.lin(&n, d, &p("sa.q"));
                                let k = self.lin(&n, d, &p("sa.k"));
                                let v = self.lin(&n, d, &p("sa.v"));
                                self.lin(&attention(&q, &k, &v, d, c.heads), d, &p("sa.o"))
                            }
                            "cv" | "ct" => {
                                let src = if *name == "cv" { &vp } else { &tp };
                                let q = self.lin(&n, d, &p(&format!("{name}.q")));
                                let k = self.lin(src, d, &p(&format!("{name}.k")));
                                let v = self.lin(src, d, &p(&format!("{name}.v")));
                                self.lin(
                                    &attention(&q, &k, &v, d, c.heads),
                                    d,
                                    &p(&format!("{name}.o")),
                                )
                            }
                            _ => {
                                let hmid: Vec<f64> = self
                                    .lin(&n, d, &p("mlp.fc1"))
                                    .into_iter()
                                    .map(gelu_tanh)
                                    .collect();
                                self.lin(&hmid, c.mlp_hidden, &p("mlp.fc2"))
                            }
                        };
                        for (i, o) in out.iter().enumerate() {
                            hx[i] += gate[i % d] * o;
                        }
                    }
                }
                let fm = self.lin(&cond, d, "final.ada");
                let n: Vec<f64> = layer_norm(&hx, d, eps)
                    .iter()
                    .enumerate()
                    .map(|(i, v)| v * (1.0 + fm[d + i % d]) + fm[i % d])
                    .collect();
                let vel = self.lin(&n, d, "head");
                for (xi, vi) in x.iter_mut().zip(&vel) {
                    *xi += dt * vi;
                }
            }
            x
        }
    }
}
