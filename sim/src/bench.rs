//! Control-step throughput of batched worlds: seeded random actions, the task and init states an
//! evaluation would use; optionally both cameras rendered every k-th step (on the render
//! threads of a [`RenderPool`], as many as the simulation's).

use std::time::Instant;

use crate::batch::Batch;
use crate::error::Result;
use crate::render::{RenderMode, RenderPool};
use crate::scene::Scene;

#[derive(Clone, Debug)]
pub struct SimBench {
    pub envs: usize,
    pub threads: usize,
    pub steps: usize,
    pub seconds: f64,
    /// Control steps (25 physics substeps each) per second, all worlds together.
    pub steps_per_second: f64,
    /// Frame size rendered (both cameras of every world) every `render_every` steps, if any.
    pub render: Option<(usize, usize)>,
    pub render_mode: RenderMode,
}

/// Steps `envs` worlds of task 0 (init states 0..envs) for `steps` control steps with actions
/// from a fixed linear congruential sequence in [-1, 1].
pub fn run(
    scene: &Scene,
    envs: usize,
    steps: usize,
    threads: usize,
    render: Option<(usize, usize)>,
    render_mode: RenderMode,
) -> Result<SimBench> {
    let mut renderer = match render {
        Some((size, _)) => Some(RenderPool::new(scene, size, render_mode, threads)?),
        None => None,
    };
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
    for (t, a) in actions.iter().enumerate() {
        batch.step(a);
        if let (Some(r), Some((_, every))) = (renderer.as_mut(), render) {
            if t % every.max(1) == 0 {
                let all: Vec<usize> = (0..envs).collect();
                r.render(&mut batch.worlds_mut(&all))?;
            }
        }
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
        render,
        render_mode,
    })
}
