//! Sampling an action chunk (docs/models/expert.md, "Sampling"): the inputs projected once
//! (text keys/values per task, visual keys/values per control step), the conditioning and
//! modulation of every integration step in one batched GEMM per block (the Euler times are
//! known in advance), then the Euler steps from noise at t = 1 to the chunk at t = 0.
//!
//! Each block's K and V are one GEMM against its K/V weights stacked as rows (layout per token
//! `[K | V]`), and each block's modulation for all integration steps is one GEMM over the
//! (env, step) rows. Per block rather than one GEMM for all blocks: Config B's stacked `ada`
//! weights (411 MB in f32) exceed a 128 MiB storage binding.

use engine::ops::{self, Activation, Epilogue, Gate, Matmul, ModRows, View};
use engine::{DType, Recorder, Tensor};

use super::Expert;
use crate::checkpoint::Result;
use crate::error::input_err;
use crate::flow;
use crate::nn::Memory;

/// Keys and values of the text or visual tokens, per block `(B, L, 2d)` laid out `[K | V]` per
/// token, with the batch stride 0 when one set is shared by the whole batch, and a key mask
/// when padded.
pub struct KeyValues {
    pub kv: Vec<Tensor>,
    pub len: usize,
    pub batch_stride: usize,
    pub mask: Option<Tensor>,
    /// Per block key masks, where blocks read texts of different lengths (a patched run:
    /// [`Expert::batch_text_blocks`]); they replace `mask`.
    pub block_masks: Option<Vec<Tensor>>,
}

impl KeyValues {
    /// Block `l`'s memory.
    pub fn layer(&self, l: usize) -> Memory<'_> {
        Memory {
            kv: &self.kv[l],
            len: self.len,
            batch_stride: self.batch_stride,
            mask: match &self.block_masks {
                Some(m) => Some(&m[l]),
                None => self.mask.as_ref(),
            },
        }
    }
}

/// Which exact savings are used (all on by default; off only to prove them exact).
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

impl Expert {
    /// cam_embed repeated over each camera's tokens: (nv, vis_dim), cached per token count.
    fn cam_table(&self, nv: usize) -> Result<Tensor> {
        if let Some(t) = self.cam_tables.borrow().get(&nv) {
            return Ok(t.clone());
        }
        let mut rec = self.ctx.recorder("expert camera table");
        let t = self
            .cam_broadcast(&mut rec, 1, nv)?
            .reshape(&[nv, self.config.vis_dim])?;
        rec.submit();
        self.cam_tables.borrow_mut().insert(nv, t.clone());
        Ok(t)
    }

    /// cam_embed repeated over the tokens of each camera of `batch` environments:
    /// (batch, nv, vis_dim), the cameras' tokens in camera order.
    pub(crate) fn cam_broadcast(
        &self,
        rec: &mut Recorder,
        batch: usize,
        nv: usize,
    ) -> Result<Tensor> {
        let c = &self.config;
        let per = nv / c.cameras;
        let t = self.ctx.empty(&[batch, nv, c.vis_dim], DType::F32)?;
        let src = ops::Strided {
            offset: 0,
            strides: [0, c.vis_dim, 0, 1],
        };
        let dst = ops::Strided {
            offset: 0,
            strides: [nv * c.vis_dim, per * c.vis_dim, c.vis_dim, 1],
        };
        ops::copy_strided_into(
            rec,
            &self.cam_embed,
            src,
            &t,
            dst,
            [batch, c.cameras, per, c.vis_dim],
        )?;
        Ok(t)
    }

    /// Forgets the tables derived from weights (after the weights change).
    pub fn clear_caches(&self) {
        self.cam_tables.borrow_mut().clear();
        self.time_tables.borrow_mut().clear();
        for blk in &self.blocks {
            for n in &blk.norms {
                if let crate::nn::PreNorm::Affine(n) = n {
                    n.forget_pair();
                }
            }
        }
    }

    /// Keys and values of every block for the visual tokens `vis` (B, cameras·T, vis_dim), the
    /// DINOv2 outputs of each environment's cameras in camera order:
    /// `V' = vis.proj(LN(vis + cam_embed))`, then each block's `[K | V] = V'·W_kvᵀ + b`.
    pub fn visual_kv(&self, rec: &mut Recorder, vis: &Tensor) -> Result<KeyValues> {
        let c = &self.config;
        let (b, nv) = match vis.shape() {
            [b, nv, dv] if *dv == c.vis_dim && nv % c.cameras == 0 => (*b, *nv),
            s => {
                return Err(input_err(
                    "visual tokens",
                    format!(
                        "shape {s:?} is not (B, {} cameras × T, {})",
                        c.cameras, c.vis_dim
                    ),
                ))
            }
        };
        let v = ops::add(rec, vis, &self.cam_table(nv)?)?;
        let v = self.vis_norm.forward(rec, &v)?;
        let v = self.vis_proj.forward(rec, &v, Epilogue::default())?;
        let kv = self
            .blocks
            .iter()
            .map(|blk| {
                Ok(blk
                    .cv
                    .keys_values(rec, &v)?
                    .reshape(&[b, nv, 2 * c.width])?)
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(KeyValues {
            kv,
            len: nv,
            batch_stride: nv * 2 * c.width,
            mask: None,
            block_masks: None,
        })
    }

    /// Keys and values of every block for text features `t5` (.., L, txt_dim):
    /// `T' = txt.proj(LN(t5))`, then per block (.., L, 2d), `[K | V]` per token.
    pub fn text_kv(&self, rec: &mut Recorder, t5: &Tensor) -> Result<Vec<Tensor>> {
        let c = &self.config;
        if t5.cols() != c.txt_dim {
            return Err(input_err(
                "text features",
                format!("shape {:?} does not end in {}", t5.shape(), c.txt_dim),
            ));
        }
        let t = self.txt_norm.forward(rec, t5)?;
        let t = self.txt_proj.forward(rec, &t, Epilogue::default())?;
        self.blocks
            .iter()
            .map(|blk| blk.ct.keys_values(rec, &t))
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
        if shared || kvs.len() == 1 {
            self.check_text_blocks(&kvs[0].iter().collect::<Vec<_>>(), true)?;
            return Ok(KeyValues {
                kv: kvs[0].to_vec(),
                len: kvs[0][0].rows(),
                batch_stride: 0,
                mask: None,
                block_masks: None,
            });
        }
        let blocks: Vec<Vec<&Tensor>> = kvs.iter().map(|kv| kv.iter().collect()).collect();
        self.batch_text_blocks(rec, &blocks)
    }

    /// One environment's text K/V: a (L, 2d) tensor per block, L ≥ 1 (the same L in every
    /// block when `same_len`).
    fn check_text_blocks(&self, kv: &[&Tensor], same_len: bool) -> Result<()> {
        let c = &self.config;
        let width = 2 * c.width;
        let bad = |t: &&Tensor| {
            t.cols() != width || t.rows() == 0 || (same_len && t.rows() != kv[0].rows())
        };
        if kv.len() != c.blocks || kv.iter().any(bad) {
            return Err(input_err(
                "text keys/values",
                format!(
                    "{} tensors {:?}, expected {} blocks of (L, {width})",
                    kv.len(),
                    kv.first().map(|t| t.shape().to_vec()),
                    c.blocks
                ),
            ));
        }
        Ok(())
    }

    /// The text K/V of a batch whose samples may read different texts in different blocks
    /// (activation patching: block l of sample i from another instruction's K/V): each block
    /// padded to the longest text of the batch, with its own key mask where lengths differ
    /// between blocks.
    pub fn batch_text_blocks(&self, rec: &mut Recorder, kvs: &[Vec<&Tensor>]) -> Result<KeyValues> {
        let c = &self.config;
        let width = 2 * c.width;
        for kv in kvs {
            self.check_text_blocks(kv, false)?;
        }
        let b = kvs.len();
        let lmax = kvs
            .iter()
            .flat_map(|t| t.iter().map(|x| x.rows()))
            .max()
            .unwrap_or(1);
        let mask_of = |l: usize| {
            let mut mask = vec![0u32; b * lmax];
            for (i, t) in kvs.iter().enumerate() {
                mask[i * lmax..i * lmax + t[l].rows()].fill(1);
            }
            mask
        };
        let mask = mask_of(0);
        let per_block = (1..c.blocks).any(|l| mask_of(l) != mask);
        let mut out = Vec::with_capacity(c.blocks);
        for l in 0..c.blocks {
            let kv = self
                .ctx
                .upload_f32(&[b, lmax, width], &vec![0.0; b * lmax * width])?;
            for (i, t) in kvs.iter().enumerate() {
                let rows = t[l].rows();
                let at = |offset| ops::Strided {
                    offset,
                    strides: [0, 0, width, 1],
                };
                ops::copy_strided_into(
                    rec,
                    &t[l],
                    at(0),
                    &kv,
                    at(i * lmax * width),
                    [1, 1, rows, width],
                )?;
            }
            out.push(kv);
        }
        let block_masks = per_block
            .then(|| {
                (0..c.blocks)
                    .map(|l| self.ctx.upload_u32(&[b, lmax], &mask_of(l)))
                    .collect::<std::result::Result<Vec<_>, _>>()
            })
            .transpose()?;
        Ok(KeyValues {
            kv: out,
            len: lmax,
            batch_stride: lmax * width,
            mask: Some(self.ctx.upload_u32(&[b, lmax], &mask)?),
            block_masks,
        })
    }

    fn time_table(&self, steps: usize) -> Result<Tensor> {
        if let Some(t) = self.time_tables.borrow().get(&steps) {
            return Ok(t.clone());
        }
        let mut rec = self.ctx.recorder("expert time table");
        let t = self.time_embedding(&mut rec, &flow::euler_times(steps))?;
        rec.submit();
        self.time_tables.borrow_mut().insert(steps, t.clone());
        Ok(t)
    }

    /// `e_t = time.fc2(SiLU(time.fc1(sincos(t))))` for each t: (len, d).
    fn time_embedding(&self, rec: &mut Recorder, times: &[f64]) -> Result<Tensor> {
        let d = self.config.width;
        let sincos: Vec<f32> = times
            .iter()
            .flat_map(|t| flow::sinusoidal_time_embedding(*t, d))
            .collect();
        let s = self.ctx.upload_f32(&[times.len(), d], &sincos)?;
        let h = self
            .time_fc1
            .forward(rec, &s, Epilogue::act(Activation::Silu))?;
        self.time_fc2.forward(rec, &h, Epilogue::default())
    }

    /// Modulation rows (B, n_t, ·) for the normalised states (B, S) and the time embeddings
    /// `e_t` (n_t, d): `c = SiLU(e_t + state.fc2(SiLU(state.fc1(s))))`, then each block's
    /// `ada(c)` and the final norm's `final.ada(c)`.
    fn modulation(&self, rec: &mut Recorder, state: &Tensor, e_t: &Tensor) -> Result<Modulation> {
        let (b, d, nt) = (state.rows(), self.config.width, e_t.rows());
        let h = self
            .state_fc1
            .forward(rec, state, Epilogue::act(Activation::Silu))?;
        // e_s broadcast over the n_t rows of each environment (x row stride 0), plus e_t
        let pre = self.ctx.empty(&[b, nt, d], DType::F32)?;
        let e_s = View {
            tensor: &h,
            offset: 0,
            row_stride: 0,
            batch_stride: d,
        };
        let spec = Matmul {
            bias: self.state_fc2.b.as_ref(),
            residual: Some(View::shared(e_t, d)),
            ..Matmul::nt(b, nt, d, d, e_s, View::shared(&self.state_fc2.w, d))
        };
        ops::matmul_into(rec, &spec, View::contiguous(&pre))?;
        let cond = ops::activation(rec, &pre, Activation::Silu)?;
        let blocks = self
            .blocks
            .iter()
            .map(|blk| {
                blk.ada
                    .as_ref()
                    .map(|a| a.forward(rec, &cond, Epilogue::default()))
                    .transpose()
            })
            .collect::<Result<Vec<_>>>()?;
        let fin = self.final_ada.forward(rec, &cond, Epilogue::default())?;
        Ok(Modulation { blocks, fin, nt })
    }

    /// One Euler step: `x (B, C, A) → x + dt·v(x, t_k)`, modulation rows of step k in `mods`;
    /// with `residual` false, `dt·v(x, t_k)` alone.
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
        residual: bool,
        mut captures: Option<&mut Vec<(String, Tensor)>>,
    ) -> Result<Tensor> {
        let capturing = captures.is_some();
        // a capture is a copy made in the pass at that point (later dispatches cannot touch it)
        let mut capture = |rec: &mut Recorder, name: String, t: &Tensor| -> Result<()> {
            if let Some(c) = captures.as_deref_mut() {
                c.push((name, ops::scale(rec, t, 1.0, 0.0)?));
            }
            Ok(())
        };
        let c = &self.config;
        let (b, cc, d, a) = (x.shape()[0], c.chunk, c.width, c.action_dim);
        // X = x·in_projᵀ + b + pos_embed (pos_embed broadcast over environments)
        let mut h = self.ctx.empty(&[b * cc, d], DType::F32)?;
        let spec = Matmul {
            bias: self.in_proj.b.as_ref(),
            residual: Some(View::shared(&self.pos_embed, d)),
            ..Matmul::nt(
                b,
                cc,
                d,
                a,
                View::contiguous(x),
                View::shared(&self.in_proj.w, a),
            )
        };
        let h_rows = View {
            tensor: &h,
            offset: 0,
            row_stride: d,
            batch_stride: cc * d,
        };
        ops::matmul_into(rec, &spec, h_rows)?;
        for (l, blk) in self.blocks.iter().enumerate() {
            let m = mods.blocks[l]
                .as_ref()
                .map(|t| Modulation::rows(t, k, mods.nt));
            h = blk.forward(rec, h, m, vis.layer(l), txt.layer(l), b, cc)?;
            capture(rec, format!("block{l}"), &h)?;
        }
        let fin = Modulation::rows(&mods.fin, k, mods.nt);
        // the final norm inside the head's GEMM, unless its output is a capture
        let n = if capturing {
            let n = self.final_norm.forward(rec, &h, fin)?;
            capture(rec, "final_norm".into(), &n)?;
            Some(n)
        } else {
            None
        };
        // x + dt·(n·headᵀ + b): dt as a gate row shared by every row
        let y = self.ctx.empty(x.shape(), DType::F32)?;
        let spec = Matmul {
            bias: self.head.b.as_ref(),
            residual: residual.then(|| View {
                row_stride: a,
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
                a,
                d,
                View::contiguous(n.as_ref().unwrap_or(&h)),
                View::contiguous(&self.head.w),
            )
        };
        let y_rows = View {
            row_stride: a,
            ..View::contiguous(&y)
        };
        match n {
            Some(_) => ops::matmul_into(rec, &spec, y_rows)?,
            None => {
                ops::matmul_modulated_into(rec, &spec, &h, self.final_norm.prologue(fin), y_rows)?
            }
        }
        Ok(y)
    }

    /// One velocity evaluation `v(x, t)` (B, C, A), normalised units: the seed's probe trace
    /// evaluates it at x = ε, t = 0.5 (docs/probes.md). Text as for [`Expert::sample`].
    pub fn velocity(
        &self,
        rec: &mut Recorder,
        x: &Tensor,
        vis: &Tensor,
        text: TextInput<'_>,
        state: &Tensor,
        t: f64,
    ) -> Result<Tensor> {
        self.velocity_captured(rec, x, vis, text, state, t, None)
    }

    /// [`Expert::velocity`], with the expert's capture points copied out when `captures` is
    /// given: `block0`… (each block's output, where vision and text have been fused in) and
    /// `final_norm`, each (B·C, d) (docs/probes.md). The embedded action tokens before the
    /// first block are not one: they do not depend on the observation or the instruction.
    #[allow(clippy::too_many_arguments)]
    pub fn velocity_captured(
        &self,
        rec: &mut Recorder,
        x: &Tensor,
        vis: &Tensor,
        text: TextInput<'_>,
        state: &Tensor,
        t: f64,
        captures: Option<&mut Vec<(String, Tensor)>>,
    ) -> Result<Tensor> {
        let c = &self.config;
        let ones = self
            .ctx
            .upload_f32(&[c.action_dim], &vec![1.0; c.action_dim])?;
        let vis_kv = self.visual_kv(rec, vis)?;
        let own_text;
        let txt = match text {
            TextInput::Cached(kv) => kv,
            TextInput::Features { t5, len, mask } => {
                own_text = KeyValues {
                    kv: self.text_kv(rec, t5)?,
                    len,
                    batch_stride: if t5.shape()[0] == 1 {
                        0
                    } else {
                        len * 2 * c.width
                    },
                    mask: mask.cloned(),
                    block_masks: None,
                };
                &own_text
            }
        };
        let e_t = self.time_embedding(rec, &[t])?;
        let mods = self.modulation(rec, state, &e_t)?;
        self.euler_step(rec, x, &mods, 0, &vis_kv, txt, &ones, false, captures)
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
            return Err(input_err(
                "expert inputs",
                format!(
                    "noise {:?} / state {:?} are not (B, {}, {}) / (B, {})",
                    noise.shape(),
                    state.shape(),
                    c.chunk,
                    c.action_dim,
                    c.state_dim
                ),
            ));
        }
        if vis.shape()[0] != b {
            return Err(input_err(
                "visual tokens",
                format!("batch {} for {b} environments", vis.shape()[0]),
            ));
        }
        let dt = self.ctx.upload_f32(
            &[c.action_dim],
            &vec![(-1.0 / steps as f64) as f32; c.action_dim],
        )?;
        let text_kv = |rec: &mut Recorder| -> Result<Option<KeyValues>> {
            Ok(match &text {
                TextInput::Cached(_) => None,
                TextInput::Features { t5, len, mask } => {
                    let width = 2 * c.width;
                    Some(KeyValues {
                        kv: self.text_kv(rec, t5)?,
                        len: *len,
                        batch_stride: if t5.shape()[0] == 1 { 0 } else { len * width },
                        mask: mask.map(|m| (*m).clone()),
                        block_masks: None,
                    })
                }
            })
        };
        // the exact savings: inputs projected once, all steps' modulation in one GEMM
        let vis_kv = caching
            .visual
            .then(|| self.visual_kv(rec, vis))
            .transpose()?;
        let txt_kv = if caching.text { text_kv(rec)? } else { None };
        let all_mod = caching
            .time
            .then(|| self.modulation(rec, state, &self.time_table(steps)?))
            .transpose()?;
        let mut x = noise.clone();
        for (k, t) in flow::euler_times(steps).iter().enumerate() {
            let step_vis = (!caching.visual)
                .then(|| self.visual_kv(rec, vis))
                .transpose()?;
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
                _ => unreachable!("modulation is cached or computed per step"),
            };
            let vkv = step_vis.as_ref().or(vis_kv.as_ref()).unwrap();
            let tkv = match (&text, step_txt.as_ref().or(txt_kv.as_ref())) {
                (_, Some(kv)) => kv,
                (TextInput::Cached(kv), None) => *kv,
                _ => unreachable!("text K/V are cached or computed per step"),
            };
            x = self.euler_step(rec, &x, mods, mk, vkv, tkv, &dt, true, None)?;
        }
        Ok(x)
    }
}
