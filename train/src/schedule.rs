//! The learning rate of each optimiser step: lerobot's `cosine_decay_with_warmup` (the pi0 and
//! SmolVLA recipe). With W warmup and D decay steps, at step k (0-based):
//!
//! ```text
//! k < W:  lr = peak · (1/(W+1) + (1 − 1/(W+1)) · k/W)       linear from peak/(W+1) to peak
//! else:   lr = peak · ((1 − α)·½(1 + cos(π·min(k, D)/D)) + α),  α = decay_lr / peak
//! ```
//! When the run is shorter than D, both are scaled: W ← ⌊W·N/D⌋, D ← N (N the run's steps).

use crate::config::{ScheduleConfig, TrainConfig};

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Schedule {
    pub peak: f64,
    pub floor: f64,
    pub warmup: u64,
    pub decay: u64,
}

impl Schedule {
    pub fn new(c: &TrainConfig) -> Schedule {
        let ScheduleConfig {
            warmup_steps,
            decay_steps,
            decay_lr,
        } = c.schedule;
        let (warmup, decay) = if c.steps < decay_steps {
            (
                (warmup_steps as f64 * c.steps as f64 / decay_steps as f64) as u64,
                c.steps,
            )
        } else {
            (warmup_steps, decay_steps)
        };
        Schedule {
            peak: c.optimizer.lr,
            floor: decay_lr,
            warmup,
            decay,
        }
    }

    pub fn lr(&self, k: u64) -> f64 {
        if k < self.warmup {
            let w = self.warmup as f64;
            let start = 1.0 / (w + 1.0);
            return self.peak * (start + (1.0 - start) * k as f64 / w);
        }
        let d = self.decay.max(1) as f64;
        let cos = 0.5 * (1.0 + (std::f64::consts::PI * (k.min(self.decay) as f64) / d).cos());
        let alpha = self.floor / self.peak;
        self.peak * ((1.0 - alpha) * cos + alpha)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Values of lerobot's lr_lambda(step)·peak for its defaults (1000 warmup, 30000 decay,
    /// peak 1e-4, decay 2.5e-6), evaluated by hand from the formula above.
    #[test]
    fn the_schedule_follows_lerobot() {
        let s = Schedule::new(&TrainConfig::default());
        assert_eq!((s.warmup, s.decay), (1000, 30000));
        assert!((s.lr(0) - 1e-4 / 1001.0).abs() < 1e-15);
        assert!((s.lr(500) - 1e-4 * (1.0 / 1001.0 + (1000.0 / 1001.0) * 0.5)).abs() < 1e-15);
        // at the end of warmup the cosine has already run 1000/30000 of its way
        let c = 0.5 * (1.0 + (std::f64::consts::PI / 30.0).cos());
        assert!((s.lr(1000) - (1e-4 - 2.5e-6) * c - 2.5e-6).abs() < 1e-15);
        assert!((s.lr(30000) - 2.5e-6).abs() < 1e-15);
        assert!((s.lr(40000) - 2.5e-6).abs() < 1e-15);
        // a 3000-step run: warmup 100, decay 3000
        let short = Schedule::new(&TrainConfig {
            steps: 3000,
            ..TrainConfig::default()
        });
        assert_eq!((short.warmup, short.decay), (100, 3000));
    }
}
