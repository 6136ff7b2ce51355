//! What each optimiser step trains on, from the seed and the step alone (so a resumed run
//! draws exactly what an uninterrupted one does): the data order is a sequence of epochs, each
//! a Philox-driven Fisher–Yates permutation of the samples; the flow noise and flow times of
//! slot i of step k are Philox streams keyed by the seed and k.

use engine::rng::philox4x32_10;

/// Distinct Philox keys for the three draws.
const ORDER: u64 = 0x6f72_6465_7200_0001;
const NOISE: u64 = 0x6e6f_6973_6500_0002;
const TIME: u64 = 0x7469_6d65_0000_0003;

fn key(seed: u64, purpose: u64) -> [u32; 2] {
    let k = seed ^ purpose;
    [k as u32, (k >> 32) as u32]
}

/// A uniform double in (0, 1) from counter `(a, b)` under `key` (53 random bits, never 0).
fn uniform(key: [u32; 2], a: u64, b: u64) -> f64 {
    let r = philox4x32_10(
        [a as u32, (a >> 32) as u32, b as u32, (b >> 32) as u32],
        key,
    );
    let bits = ((r[0] as u64) << 21) ^ (r[1] as u64 >> 11);
    ((bits & ((1 << 53) - 1)) as f64 + 0.5) / (1u64 << 53) as f64
}

pub struct Sampler {
    seed: u64,
    n: usize,
    epoch: Option<(u64, Vec<usize>)>,
}

impl Sampler {
    pub fn new(seed: u64, n: usize) -> Sampler {
        assert!(n > 0, "a sampler over no samples");
        Sampler {
            seed,
            n,
            epoch: None,
        }
    }

    /// The samples of epoch `e` in order.
    pub fn permutation(&self, e: u64) -> Vec<usize> {
        let k = key(self.seed, ORDER);
        let mut p: Vec<usize> = (0..self.n).collect();
        for i in (1..self.n).rev() {
            let j = (uniform(k, e, i as u64) * (i + 1) as f64) as usize;
            p.swap(i, j.min(i));
        }
        p
    }

    /// Sample indices of step `step` with `batch` slots: positions `step·batch ..` of the
    /// endless sequence of epochs.
    pub fn batch(&mut self, step: u64, batch: usize) -> Vec<usize> {
        (0..batch as u64)
            .map(|i| {
                let pos = step * batch as u64 + i;
                let (e, at) = (pos / self.n as u64, (pos % self.n as u64) as usize);
                if self.epoch.as_ref().map(|(x, _)| *x) != Some(e) {
                    self.epoch = Some((e, self.permutation(e)));
                }
                self.epoch.as_ref().unwrap().1[at]
            })
            .collect()
    }

    /// Standard normal noise of slot `i` of step `step`: `n` values.
    pub fn noise(&self, step: u64, i: usize, n: usize) -> Vec<f32> {
        engine::rng::normal(self.seed ^ NOISE, step, (i * n) as u64, n)
    }

    /// A uniform (0, 1) draw for the flow time of slot `i` of step `step`.
    pub fn time_uniform(&self, step: u64, i: usize) -> f64 {
        uniform(key(self.seed, TIME), step, i as u64)
    }
}

/// `offset + scale·Beta(alpha, 1)` from a uniform u by inversion (the CDF of Beta(α, 1) is
/// x^α).
pub fn flow_time(u: f64, alpha: f64, scale: f64, offset: f64) -> f64 {
    offset + scale * u.powf(1.0 / alpha)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn epochs_are_permutations_and_steps_are_stateless() {
        let mut s = Sampler::new(7, 10);
        let mut seen = s.permutation(3);
        seen.sort();
        assert_eq!(seen, (0..10).collect::<Vec<_>>());
        assert_ne!(s.permutation(0), s.permutation(1));
        // step 5 with batch 4 covers positions 20..24: epoch 2, places 0..4
        let b = s.batch(5, 4);
        assert_eq!(b, s.permutation(2)[0..4]);
        let mut fresh = Sampler::new(7, 10);
        assert_eq!(fresh.batch(5, 4), b);
    }

    #[test]
    fn flow_times_follow_beta() {
        // Beta(1.5, 1) has mean α/(α+1) = 0.6; 20000 draws give it within ±0.01
        let s = Sampler::new(1, 1);
        let n = 20000;
        let mean: f64 = (0..n)
            .map(|i| flow_time(s.time_uniform(i as u64 / 8, i % 8), 1.5, 1.0, 0.0))
            .sum::<f64>()
            / n as f64;
        assert!((mean - 0.6).abs() < 0.01, "{mean}");
        let t = flow_time(1e-12, 1.5, 0.999, 0.001);
        assert!(t >= 0.001 && t < 0.0011);
    }
}
