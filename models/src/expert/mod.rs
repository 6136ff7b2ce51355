//! The ParaVLA flow-matching action expert (docs/models/expert.md). Every dimension is read from
//! the checkpoint's tensor shapes, so Config A (d = 384, adaLN on {sa, mlp}) and Config B
//! (d = 1024, adaLN on all four sub-layers) run through the same code:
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
//! otherwise. Noise is at t = 1 and Euler runs from 1 to 0 (the pi0/SmolVLA convention).
//!
//! - [`config`]: dimensions, tensor shapes, parameter and FLOP counts;
//! - [`block`]: one block's four residual sub-layers;
//! - [`sampling`]: the per-task and per-control-step caches and the Euler integration;
//! - [`reference`]: the f64 CPU reference.

use std::cell::RefCell;
use std::collections::HashMap;

use engine::{Context, DType, Tensor};

use crate::checkpoint::{Checkpoint, Result, Weights};
use crate::nn::{AdaLn, LayerNorm, Linear};

pub mod block;
pub mod config;
pub mod reference;
pub mod sampling;
pub mod train;

pub use block::Block;
pub use config::{ExpertConfig, SUBLAYERS};
pub use sampling::{Caching, KeyValues, TextInput};
pub use train::{Param, Sample, TrainBatch};

pub struct Expert {
    pub config: ExpertConfig,
    ctx: Context,
    /// (cameras, vis_dim), always f32 (it is added to f32 features).
    cam_embed: Tensor,
    vis_norm: LayerNorm,
    vis_proj: Linear,
    txt_norm: LayerNorm,
    txt_proj: Linear,
    state_fc1: Linear,
    state_fc2: Linear,
    time_fc1: Linear,
    time_fc2: Linear,
    in_proj: Linear,
    pos_embed: Tensor,
    blocks: Vec<Block>,
    final_ada: Linear,
    /// The output norm's modulation (shift, scale; no gate) in `final_ada`'s rows.
    final_norm: AdaLn,
    head: Linear,
    /// cam_embed repeated per token, per visual token count.
    cam_tables: RefCell<HashMap<usize, Tensor>>,
    /// time.fc2(SiLU(time.fc1(sincos(t_k)))) for every k, per step count.
    time_tables: RefCell<HashMap<usize, Tensor>>,
    /// Digest of the checkpoint the weights were loaded from (0 for derived experts: gradients,
    /// moments).
    pub fingerprint: u64,
}

impl Expert {
    pub fn load(ctx: &Context, ck: &Checkpoint, heads: usize, eps: f32) -> Result<Expert> {
        let config = ExpertConfig::from_checkpoint(ck, heads, eps)?;
        let c = &config;
        let w = Weights::new(ctx, ck);
        let d = c.width;
        let blocks = (0..c.blocks)
            .map(|l| Block::load(&w, c, l))
            .collect::<Result<Vec<_>>>()?;
        let (pos, _) = ck.f32s_shape("act.pos_embed")?;
        Ok(Expert {
            fingerprint: ck.fingerprint,
            ctx: ctx.clone(),
            cam_embed: ctx.upload_f32(
                &[c.cameras, c.vis_dim],
                &w.host("vis.cam_embed", &[c.cameras, c.vis_dim])?,
            )?,
            vis_norm: LayerNorm::load(&w, "vis.norm", c.vis_dim, eps)?,
            vis_proj: Linear::load(&w, "vis.proj", d, c.vis_dim)?,
            txt_norm: LayerNorm::load(&w, "txt.norm", c.txt_dim, eps)?,
            txt_proj: Linear::load(&w, "txt.proj", d, c.txt_dim)?,
            state_fc1: Linear::load(&w, "state.fc1", d, c.state_dim)?,
            state_fc2: Linear::load(&w, "state.fc2", d, d)?,
            time_fc1: Linear::load(&w, "time.fc1", d, d)?,
            time_fc2: Linear::load(&w, "time.fc2", d, d)?,
            in_proj: Linear::load(&w, "act.in_proj", d, c.action_dim)?,
            pos_embed: ctx.upload_f32(&[c.chunk, d], &pos)?,
            blocks,
            final_ada: Linear::load(&w, "final.ada", 2 * d, d)?,
            final_norm: AdaLn {
                col: 0,
                width: d,
                group: c.chunk,
                eps,
            },
            head: Linear::load(&w, "head", c.action_dim, d)?,
            cam_tables: RefCell::new(HashMap::new()),
            time_tables: RefCell::new(HashMap::new()),
            config,
        })
    }

    /// Bytes of every weight on the device.
    pub fn weight_bytes(&self) -> u64 {
        let linears = [
            &self.vis_proj,
            &self.txt_proj,
            &self.state_fc1,
            &self.state_fc2,
            &self.time_fc1,
            &self.time_fc2,
            &self.in_proj,
            &self.final_ada,
            &self.head,
        ];
        self.cam_embed.bytes()
            + self.pos_embed.bytes()
            + self.vis_norm.bytes()
            + self.txt_norm.bytes()
            + linears.iter().map(|l| l.bytes()).sum::<u64>()
            + self.blocks.iter().map(Block::bytes).sum::<u64>()
    }

    pub fn weight_dtype(&self) -> DType {
        self.head.w.dtype()
    }
}
