//! Flow-matching conventions shared by ParaVLA and the GSR heads (docs/models/paravla.md,
//! docs/models/expert.md): the pi0/SmolVLA time convention (noise at t = 1, Euler from 1 to 0), openpi's
//! sinusoidal time embedding, and ACT-style temporal ensembling of action chunks.

use std::collections::VecDeque;

/// Euler integration times `t_s = 1 + s·dt`, dt = −1/steps (1.00, 0.95, …, 0.05 for 20).
pub fn euler_times(steps: usize) -> Vec<f64> {
    let dt = -1.0 / steps as f64;
    (0..steps).map(|s| 1.0 + s as f64 * dt).collect()
}

/// openpi `create_sinusoidal_pos_embedding(t, dim, 4e-3, 4.0)`: `[sin(ω·t), cos(ω·t)]` (sin
/// half first), ω_i = 2π / (4e-3·(4/4e-3)^(i/(dim/2−1))), computed in f64 then cast.
pub fn sinusoidal_time_embedding(t: f64, dim: usize) -> Vec<f32> {
    sinusoidal_embedding(t, dim, 4e-3, 4.0)
}

/// [`sinusoidal_time_embedding`] with the periods ranging over [min_period, max_period]
/// (lerobot SmolVLA's `min_period`/`max_period`).
pub fn sinusoidal_embedding(t: f64, dim: usize, min_period: f64, max_period: f64) -> Vec<f32> {
    assert!(
        dim % 2 == 0 && dim >= 4,
        "time embedding width must be even and >= 4"
    );
    let half = dim / 2;
    let (min_p, max_p) = (min_period, max_period);
    let mut out = vec![0f32; dim];
    for i in 0..half {
        let frac = i as f64 / (half - 1) as f64;
        let period = min_p * (max_p / min_p).powf(frac);
        let x = (1.0 / period * 2.0 * std::f64::consts::PI) * t;
        out[i] = x.sin() as f32;
        out[half + i] = x.cos() as f32;
    }
    out
}

/// Temporal ensembling (ACT, Zhao et al. 2023, Algorithm 2; lerobot `ACTTemporalEnsembler`):
/// each executed action averages every prediction made for that step, weights `exp(−m·i)` with
/// i = 0 the oldest prediction (`oldest_first`, as ACT) or the newest.
#[derive(Clone, Debug)]
pub struct TemporalEnsembler {
    pub m: f64,
    pub oldest_first: bool,
    /// Average the gripper dimension too (some forks take the newest gripper command).
    pub ensemble_gripper: bool,
    /// Earlier chunks still covering future steps: (first step, actions).
    chunks: VecDeque<(usize, Vec<[f64; 7]>)>,
    step: usize,
}

impl TemporalEnsembler {
    pub fn new(m: f64, oldest_first: bool) -> Self {
        TemporalEnsembler {
            m,
            oldest_first,
            ensemble_gripper: true,
            chunks: VecDeque::new(),
            step: 0,
        }
    }

    /// Forgets all predictions (episode start).
    pub fn reset(&mut self) {
        self.chunks.clear();
        self.step = 0;
    }

    /// Adds the chunk predicted at the current step and returns the next `execute` actions.
    pub fn push(&mut self, chunk: Vec<[f64; 7]>, execute: usize) -> Vec<[f64; 7]> {
        assert!(
            execute >= 1 && execute <= chunk.len(),
            "execute 1..=chunk length"
        );
        self.chunks.push_back((self.step, chunk));
        let mut out = Vec::with_capacity(execute);
        for t in self.step..self.step + execute {
            // predictions for step t, oldest first
            let preds: Vec<&[f64; 7]> = self
                .chunks
                .iter()
                .filter_map(|(s, c)| c.get(t - s))
                .collect();
            let n = preds.len();
            let mut a = [0.0; 7];
            let mut total = 0.0;
            for (age, p) in preds.iter().enumerate() {
                let i = if self.oldest_first { age } else { n - 1 - age };
                let w = (-self.m * i as f64).exp();
                total += w;
                for k in 0..7 {
                    a[k] += w * p[k];
                }
            }
            for v in a.iter_mut() {
                *v /= total;
            }
            if !self.ensemble_gripper {
                a[6] = preds[n - 1][6];
            }
            out.push(a);
        }
        self.step += execute;
        let now = self.step;
        self.chunks.retain(|(s, c)| s + c.len() > now);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn euler_schedule_runs_from_noise_to_data() {
        let t = euler_times(20);
        assert_eq!(t.len(), 20);
        assert!(
            (t[0] - 1.0).abs() < 1e-15
                && (t[1] - 0.95).abs() < 1e-12
                && (t[19] - 0.05).abs() < 1e-12
        );
    }

    #[test]
    fn time_embedding_follows_the_openpi_formula() {
        let e = sinusoidal_time_embedding(0.0, 8);
        assert_eq!(&e[..4], &[0.0; 4]);
        assert_eq!(&e[4..], &[1.0; 4]);
        // the first frequency has period 4e-3, the last period 4
        let e = sinusoidal_time_embedding(0.5, 8);
        let w0 = 2.0 * std::f64::consts::PI / 4e-3;
        assert!((e[0] as f64 - (w0 * 0.5).sin()).abs() < 1e-6);
        assert!((e[3] as f64 - (2.0 * std::f64::consts::PI / 4.0 * 0.5).sin()).abs() < 1e-6);
        assert!((e[7] as f64 - (2.0 * std::f64::consts::PI / 4.0 * 0.5).cos()).abs() < 1e-6);
    }

    #[test]
    fn ensembling_weights_match_the_spec() {
        // chunk 16, execute 8, m = 0.9: a_t = 0.71095·old + 0.28905·new (oldest first)
        let chunk = |v: f64| vec![[v; 7]; 16];
        let mut te = TemporalEnsembler::new(0.9, true);
        assert_eq!(te.push(chunk(1.0), 8), vec![[1.0; 7]; 8]);
        let out = te.push(chunk(0.0), 8);
        let w_old = 1.0 / (1.0 + (-0.9f64).exp());
        assert!((w_old - 0.71095).abs() < 1e-5);
        assert!(out.iter().all(|a| (a[0] - w_old).abs() < 1e-12));
        // newest first swaps the weights
        let mut te = TemporalEnsembler::new(0.9, false);
        te.push(chunk(1.0), 8);
        let out = te.push(chunk(0.0), 8);
        assert!((out[0][0] - (1.0 - w_old)).abs() < 1e-12);
        // reset forgets the old chunk
        te.reset();
        assert_eq!(te.push(chunk(3.0), 8)[0], [3.0; 7]);
        // gripper from the newest prediction when not ensembled
        let mut te = TemporalEnsembler::new(0.9, true);
        te.ensemble_gripper = false;
        te.push(chunk(1.0), 8);
        assert_eq!(te.push(chunk(-1.0), 8)[0][6], -1.0);
    }
}
