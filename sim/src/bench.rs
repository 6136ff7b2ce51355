//! Control-step throughput of batched worlds (no rendering): seeded random actions, the same
//! task and init states as an evaluation would use.

use std::time::Instant;

use crate::batch::Batch;
use crate::error::Result;
use crate::scene::Scene;

#[derive(Clone, Debug)]
pub struct SimBench {
    pub envs: usize,
    pub threads: usize,
    pub steps: usize,
    pub seconds: f64,
    /// Control steps (25 physics substeps each) per second, all worlds together.
    pub steps_per_second: f64,
}

/// Steps `envs` worlds of task 0 (init states 0..envs) for `steps` control steps with actions
/// from a fixed linear congruential sequence in [-1, 1].
pub fn run(scene: &Scene, envs: usize, steps: usize, threads: usize) -> Result<SimBench> {
    let task = &scene.tasks[0];
    let mut batch = Batch::new(scene, task, envs, threads)?;
    for i in 0..envs {
        batch.reset(
            i,
            scene,
            task,
            &task.init_states[i % task.init_states.len()],
            &scene.fixtures[i % scene.fixtures.len()],
        )?;
    }
    let mut x: u64 = 0x9E37_79B9_7F4A_7C15;
    let mut next = || {
        x = x
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((x >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
    };
    let actions: Vec<Vec<[f64; 7]>> = (0..steps)
        .map(|_| (0..envs).map(|_| std::array::from_fn(|_| next())).collect())
        .collect();
    let t0 = Instant::now();
    for a in &actions {
        batch.step(a);
    }
    let seconds = t0.elapsed().as_secs_f64();
    let threads = if threads == 0 {
        rayon::current_num_threads()
    } else {
        threads
    };
    Ok(SimBench {
        envs,
        threads,
        steps,
        seconds,
        steps_per_second: (envs * steps) as f64 / seconds,
    })
}
