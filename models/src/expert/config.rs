//! The expert's configuration, read from a checkpoint's tensor shapes: its dimensions, which
//! sub-layers are adaptive, every tensor it needs with its shape (the names of
//! docs/paravla-checkpoint.md), parameter and FLOP counts.

use crate::checkpoint::Checkpoint;
use crate::error::{Error, Result};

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
    /// Config A (docs/models/expert.md): d = 384, adaLN on {sa, mlp}, 32.3M parameters.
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

    /// Every tensor of the expert with its shape (docs/paravla-checkpoint.md).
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
            ck.shape(n).ok_or_else(|| Error::Missing {
                folder: ck.folder.display().to_string(),
                name: n.into(),
            })
        };
        let in_proj = shape("act.in_proj.weight")?;
        let width = in_proj[0];
        // the state and action sizes from the normalisation statistics where the checkpoint
        // has them (an independent witness), so a mis-shaped projection is reported against
        // the right expected shape
        let stat = |n: &str| ck.shape(n).filter(|s| s.len() == 1).map(|s| s[0]);
        let action_dim = stat("normalization.action.mean").unwrap_or(in_proj[1]);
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
            state_dim: match stat("normalization.state.mean") {
                Some(s) => s,
                None => shape("state.fc1.weight")?[1],
            },
            vis_dim: cam[1],
            txt_dim: shape("txt.proj.weight")?[1],
            cameras: cam[0],
            adaptive,
            eps,
        };
        if blocks == 0 || heads == 0 || width % heads != 0 {
            return Err(crate::error::file_err(
                ck.folder.display(),
                format!(
                    "expert with {blocks} blocks, width {width} and {heads} heads is not valid"
                ),
            ));
        }
        // every tensor the definition needs, with its exact shape
        for (name, want) in c.tensor_shapes() {
            let got = shape(&name)?;
            if got != want {
                return Err(Error::Shape {
                    folder: ck.folder.display().to_string(),
                    name,
                    got,
                    want,
                });
            }
        }
        Ok(c)
    }
}
