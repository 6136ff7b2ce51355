//! The expert on the CPU in f64, straight from the equations of docs/models/expert.md (no
//! fused or batched GEMMs, no caches): the parity reference for [`super::Expert`].

use std::collections::HashMap;

use super::train::Sample;
use super::{ExpertConfig, SUBLAYERS};
use crate::checkpoint::{Checkpoint, Result};
use crate::flow;

pub struct HostExpert {
    pub config: ExpertConfig,
    /// Every tensor by its checkpoint name, in f64 (so finite differences can perturb them).
    pub w: HashMap<String, Vec<f64>>,
}

fn linear(x: &[f64], k: usize, w: &[f64], b: &[f64]) -> Vec<f64> {
    let n = b.len();
    x.chunks_exact(k)
        .flat_map(|row| {
            (0..n).map(move |j| {
                b[j] + row
                    .iter()
                    .zip(&w[j * k..(j + 1) * k])
                    .map(|(a, w)| a * w)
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

/// softmax(q·kᵀ/√hd)·v per head; q (Lq, d), k/v (Lk, d); keys with `valid[j]` false are
/// skipped.
fn attention(q: &[f64], k: &[f64], v: &[f64], d: usize, heads: usize, valid: &[bool]) -> Vec<f64> {
    let hd = d / heads;
    let (lq, lk) = (q.len() / d, k.len() / d);
    let mut out = vec![0.0; lq * d];
    for h in 0..heads {
        for i in 0..lq {
            let s: Vec<f64> = (0..lk)
                .map(|j| {
                    if !valid[j] {
                        return f64::NEG_INFINITY;
                    }
                    (0..hd)
                        .map(|e| q[i * d + h * hd + e] * k[j * d + h * hd + e])
                        .sum::<f64>()
                        / (hd as f64).sqrt()
                })
                .collect();
            let mx = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let p: Vec<f64> = s
                .iter()
                .map(|v| if v.is_finite() { (v - mx).exp() } else { 0.0 })
                .collect();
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
            let v = ck.f32s(&name, &shape)?;
            w.insert(name.clone(), v.iter().map(|x| *x as f64).collect());
        }
        Ok(HostExpert { config, w })
    }

    fn t(&self, name: &str) -> &[f64] {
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

    fn affine(&self, x: Vec<f64>, p: &str, dim: usize) -> Vec<f64> {
        let (w, b) = (self.t(&format!("{p}.weight")), self.t(&format!("{p}.bias")));
        x.iter()
            .enumerate()
            .map(|(i, v)| v * w[i % dim] + b[i % dim])
            .collect()
    }

    /// The visual and text tokens at policy width: (V', T').
    fn inputs(&self, vis: &[f32], text: &[f32]) -> (Vec<f64>, Vec<f64>) {
        let c = &self.config;
        let eps = c.eps as f64;
        let nv = vis.len() / c.vis_dim;
        let cam = self.t("vis.cam_embed");
        let v: Vec<f64> = vis
            .iter()
            .enumerate()
            .map(|(i, x)| {
                let (tok, j) = (i / c.vis_dim, i % c.vis_dim);
                *x as f64 + cam[(tok / (nv / c.cameras)) * c.vis_dim + j]
            })
            .collect();
        let v = self.affine(layer_norm(&v, c.vis_dim, eps), "vis.norm", c.vis_dim);
        let vp = self.lin(&v, c.vis_dim, "vis.proj");
        let t: Vec<f64> = text.iter().map(|x| *x as f64).collect();
        let t = self.affine(layer_norm(&t, c.txt_dim, eps), "txt.norm", c.txt_dim);
        (vp, self.lin(&t, c.txt_dim, "txt.proj"))
    }

    /// The velocity v(x, t) (C, A) for one environment, with V' and T' from [`Self::inputs`].
    fn velocity(&self, vp: &[f64], tp: &[f64], state: &[f32], x: &[f64], t: f64) -> Vec<f64> {
        let c = &self.config;
        let (d, eps) = (c.width, c.eps as f64);
        let state: Vec<f64> = state.iter().map(|x| *x as f64).collect();
        let h: Vec<f64> = self
            .lin(&state, c.state_dim, "state.fc1")
            .into_iter()
            .map(silu)
            .collect();
        let e_s = self.lin(&h, d, "state.fc2");
        let st: Vec<f64> = flow::sinusoidal_time_embedding(t, d)
            .iter()
            .map(|v| *v as f64)
            .collect();
        let h: Vec<f64> = self.lin(&st, d, "time.fc1").into_iter().map(silu).collect();
        let e_t = self.lin(&h, d, "time.fc2");
        let cond: Vec<f64> = e_t.iter().zip(&e_s).map(|(a, b)| silu(a + b)).collect();
        let pos = self.t("act.pos_embed");
        let mut hx: Vec<f64> = self
            .lin(x, c.action_dim, "act.in_proj")
            .iter()
            .enumerate()
            .map(|(i, v)| v + pos[i])
            .collect();
        let all = |n: usize| vec![true; n];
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
                    (self.affine(n, &p(&format!("norm_{name}")), d), vec![1.0; d])
                };
                let out = match *name {
                    "sa" => {
                        let q = self.lin(&n, d, &p("sa.q"));
                        let k = self.lin(&n, d, &p("sa.k"));
                        let v = self.lin(&n, d, &p("sa.v"));
                        let a = attention(&q, &k, &v, d, c.heads, &all(c.chunk));
                        self.lin(&a, d, &p("sa.o"))
                    }
                    "cv" | "ct" => {
                        let src = if *name == "cv" { vp } else { tp };
                        let q = self.lin(&n, d, &p(&format!("{name}.q")));
                        let k = self.lin(src, d, &p(&format!("{name}.k")));
                        let v = self.lin(src, d, &p(&format!("{name}.v")));
                        let a = attention(&q, &k, &v, d, c.heads, &all(src.len() / d));
                        self.lin(&a, d, &p(&format!("{name}.o")))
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
        self.lin(&n, d, "head")
    }

    /// One environment's velocity v(x, t) (C, A), inputs as for [`HostExpert::sample`].
    pub fn velocity_of(
        &self,
        vis: &[f32],
        text: &[f32],
        state: &[f32],
        x: &[f32],
        t: f64,
    ) -> Vec<f64> {
        let (vp, tp) = self.inputs(vis, text);
        let x: Vec<f64> = x.iter().map(|v| *v as f64).collect();
        self.velocity(&vp, &tp, state, &x, t)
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
        let (vp, tp) = self.inputs(vis, text);
        let mut x: Vec<f64> = noise.iter().map(|v| *v as f64).collect();
        let dt = -1.0 / steps as f64;
        for tk in flow::euler_times(steps) {
            let vel = self.velocity(&vp, &tp, state, &x, tk);
            for (xi, vi) in x.iter_mut().zip(&vel) {
                *xi += dt * vi;
            }
        }
        x
    }

    /// The flow-matching loss of a batch as docs/models/expert.md ("Training") defines it:
    /// `x_t = t·ε + (1 − t)·a`, `u = ε − a`, the mean of `(v(x_t, t) − u)²` over every valid
    /// (sample, chunk step, action dim).
    pub fn loss(&self, batch: &[Sample<'_>]) -> f64 {
        let a_dim = self.config.action_dim;
        let (mut sum, mut count) = (0.0, 0usize);
        for s in batch {
            let (vp, tp) = self.inputs(s.vis, s.text);
            let x: Vec<f64> = s
                .noise
                .iter()
                .zip(s.actions)
                .map(|(e, a)| s.t * *e as f64 + (1.0 - s.t) * *a as f64)
                .collect();
            let v = self.velocity(&vp, &tp, s.state, &x, s.t);
            for (i, vi) in v.iter().enumerate() {
                if s.pad[i / a_dim] {
                    continue;
                }
                let u = s.noise[i] as f64 - s.actions[i] as f64;
                sum += (vi - u) * (vi - u);
                count += 1;
            }
        }
        sum / count as f64
    }
}
