//! The benchmark's metrics, exactly as the official LIBERO-Para code computes them
//! (`analyze_results.py::compute_model_pride`; docs/metrics.md), plus standard
//! statistics. Percentages are 0-100.
//!
//!   PD_i(α)  = 1 − (α·S_K,i + (1−α)·S_T,i)
//!   PRIDE(α) = 100 · Σ_i y_i·PD_i(α) / Σ_i PD_i(α)      (official: round(·, 1))
//!   SR       = 100 · Σ_i y_i / N

/// One finished episode as the metrics see it.
#[derive(Clone, Debug, PartialEq)]
pub struct Outcome {
    pub success: bool,
    pub s_k: f64,
    pub s_t: f64,
    pub task_id: usize,
}

impl Outcome {
    fn pd(&self, alpha: f64) -> f64 {
        1.0 - (alpha * self.s_k + (1.0 - alpha) * self.s_t)
    }
}

/// Python's `round(x, 1)` (the exact binary value rounded half to even).
pub fn round1(x: f64) -> f64 {
    format!("{x:.1}").parse().expect("a formatted float parses")
}

pub fn success_rate(o: &[Outcome]) -> f64 {
    if o.is_empty() {
        return f64::NAN;
    }
    100.0 * o.iter().filter(|x| x.success).count() as f64 / o.len() as f64
}

/// Unrounded PRIDE(α); None when Σ PD is 0 (canonical episodes carry no paraphrase distance).
pub fn pride(o: &[Outcome], alpha: f64) -> Option<f64> {
    let (mut num, mut den) = (0.0, 0.0);
    for x in o {
        let pd = x.pd(alpha);
        den += pd;
        if x.success {
            num += pd;
        }
    }
    (den != 0.0).then(|| 100.0 * num / den)
}

/// Wilson score interval, 95% (z = 1.959963984540054), in percent.
pub fn wilson95(successes: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (f64::NAN, f64::NAN);
    }
    let z = 1.959963984540054;
    let nf = n as f64;
    let p = successes as f64 / nf;
    let denom = 1.0 + z * z / nf;
    let centre = (p + z * z / (2.0 * nf)) / denom;
    let half = z * (p * (1.0 - p) / nf + z * z / (4.0 * nf * nf)).sqrt() / denom;
    (100.0 * (centre - half), 100.0 * (centre + half))
}

/// Exact two-sided McNemar test on the discordant counts b, c:
/// p = min(1, 2·Σ_{k ≤ min(b,c)} C(b+c, k)·2^−(b+c)); 1 when b + c = 0.
pub fn mcnemar_exact(b: usize, c: usize) -> f64 {
    let n = b + c;
    if n == 0 {
        return 1.0;
    }
    let m = b.min(c);
    // log-space binomial pmf with p = 1/2, summed by log-sum-exp
    let mut log_pk = -(n as f64) * std::f64::consts::LN_2;
    let mut terms = Vec::with_capacity(m + 1);
    for k in 0..=m {
        terms.push(log_pk);
        log_pk += ((n - k) as f64).ln() - ((k + 1) as f64).ln();
    }
    let mx = terms.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let tail = mx.exp() * terms.iter().map(|t| (t - mx).exp()).sum::<f64>();
    (2.0 * tail).min(1.0)
}

/// NumPy's default percentile (linear interpolation between order statistics).
fn percentile(sorted: &[f64], q: f64) -> f64 {
    let pos = q / 100.0 * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = pos.ceil() as usize;
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

/// SplitMix64 (Steele, Lea, Flood 2014): a small seeded generator for resampling.
struct SplitMix64(u64);

impl SplitMix64 {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: usize) -> usize {
        ((self.next() as u128 * n as u128) >> 64) as usize
    }
}

/// Which bootstrap: the paper's task bootstrap, or resampling within each task.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Bootstrap {
    /// Draw as many tasks as there are, with replacement; each drawn task brings all its
    /// episodes (twice if drawn twice). Paraphrases of one task are not independent units, so
    /// this is the interval the paper means (spec: eval.md, "Task bootstrap").
    Tasks,
    /// Resample episodes with replacement within each task (each task keeps its size): treats
    /// paraphrases as independent, so it is narrower; reported only under its own name.
    WithinTask,
}

/// Bootstrap 95% interval of `stat` (2.5th and 97.5th percentiles of `draws` draws, seeded).
pub fn bootstrap95(
    o: &[Outcome],
    kind: Bootstrap,
    draws: usize,
    seed: u64,
    stat: impl Fn(&[Outcome]) -> Option<f64>,
) -> Option<(f64, f64)> {
    if o.is_empty() || draws == 0 {
        return None;
    }
    let mut tasks: Vec<usize> = o.iter().map(|x| x.task_id).collect();
    tasks.sort();
    tasks.dedup();
    let groups: Vec<Vec<&Outcome>> = tasks
        .iter()
        .map(|t| o.iter().filter(|x| x.task_id == *t).collect())
        .collect();
    let mut rng = SplitMix64(seed);
    let mut sample = Vec::with_capacity(o.len());
    let mut values = Vec::with_capacity(draws);
    for _ in 0..draws {
        sample.clear();
        match kind {
            Bootstrap::Tasks => {
                for _ in 0..groups.len() {
                    let g = &groups[rng.below(groups.len())];
                    sample.extend(g.iter().map(|x| (*x).clone()));
                }
            }
            Bootstrap::WithinTask => {
                for g in &groups {
                    for _ in 0..g.len() {
                        sample.push(g[rng.below(g.len())].clone());
                    }
                }
            }
        }
        if let Some(v) = stat(&sample) {
            values.push(v);
        }
    }
    if values.is_empty() {
        return None;
    }
    values.sort_by(|a, b| a.partial_cmp(b).unwrap());
    Some((percentile(&values, 2.5), percentile(&values, 97.5)))
}

/// The α-sweep of the official plots: α = 0.0, 0.1, …, 1.0.
pub fn alpha_sweep(o: &[Outcome]) -> Vec<(f64, Option<f64>)> {
    (0..=10)
        .map(|i| i as f64 / 10.0)
        .map(|a| (a, pride(o, a)))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn python_rounding() {
        // values from CPython 3.11 round(x, 1)
        for (x, want) in [
            (0.25, 0.2),
            (0.75, 0.8),
            (0.35, 0.3),
            (0.45, 0.5),
            (69.25111811305288, 69.3),
            (99.95, 100.0),
            (-0.25, -0.2),
        ] {
            assert_eq!(round1(x), want, "{x}");
        }
    }

    #[test]
    fn percentile_matches_numpy_linear() {
        // numpy.percentile([1, 2, 3, 4], [2.5, 97.5]) = [1.075, 3.925]
        let v = [1.0, 2.0, 3.0, 4.0];
        assert!((percentile(&v, 2.5) - 1.075).abs() < 1e-12);
        assert!((percentile(&v, 97.5) - 3.925).abs() < 1e-12);
    }

    #[test]
    fn bootstrap_is_seeded_and_brackets_the_estimate() {
        let o: Vec<Outcome> = (0..400)
            .map(|i| Outcome {
                success: i % 3 != 0,
                s_k: 0.9,
                s_t: 0.7 + (i % 5) as f64 * 0.05,
                task_id: i % 10,
            })
            .collect();
        let sr = success_rate(&o);
        for kind in [Bootstrap::Tasks, Bootstrap::WithinTask] {
            let a = bootstrap95(&o, kind, 2000, 7, |s| Some(success_rate(s))).unwrap();
            let b = bootstrap95(&o, kind, 2000, 7, |s| Some(success_rate(s))).unwrap();
            assert_eq!(a, b, "{kind:?}");
            assert!(
                a.0 < sr && sr < a.1 && a.1 - a.0 < 15.0,
                "{kind:?}: {a:?} around {sr}"
            );
            if kind == Bootstrap::WithinTask {
                // (with 10 tasks of near-equal SR the task bootstrap's percentiles take few
                // values, so another seed may give the same interval)
                assert_ne!(
                    bootstrap95(&o, kind, 2000, 8, |s| Some(success_rate(s))).unwrap(),
                    a
                );
            }
        }
    }
}
