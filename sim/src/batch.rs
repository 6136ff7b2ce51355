//! N independent worlds stepped in parallel, one call per control step for all of them. Each
//! world's result depends only on its own inputs, so any thread count gives the same bits.

use rayon::prelude::*;

use crate::error::Result;
use crate::scene::Scene;
use crate::tasks::{FixturePoses, Task, STATE_LEN};
use crate::world::{StepOutput, World};

pub struct Batch {
    worlds: Vec<World>,
    pool: rayon::ThreadPool,
}

impl Batch {
    /// `n` worlds of `task`; `threads` = 0 uses all cores.
    pub fn new(scene: &Scene, task: &Task, n: usize, threads: usize) -> Result<Batch> {
        let worlds = (0..n)
            .map(|_| World::new(scene, task))
            .collect::<Result<Vec<_>>>()?;
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("a rayon pool");
        Ok(Batch { worlds, pool })
    }

    pub fn len(&self) -> usize {
        self.worlds.len()
    }
    pub fn is_empty(&self) -> bool {
        self.worlds.is_empty()
    }
    pub fn worlds(&self) -> &[World] {
        &self.worlds
    }
    pub fn world_mut(&mut self, i: usize) -> &mut World {
        &mut self.worlds[i]
    }

    /// Worlds `which` (ascending, distinct indices), mutably at once.
    pub fn worlds_mut(&mut self, which: &[usize]) -> Vec<&mut World> {
        assert!(
            which.windows(2).all(|p| p[0] < p[1]),
            "ascending, distinct worlds"
        );
        let mut want = which.iter().peekable();
        self.worlds
            .iter_mut()
            .enumerate()
            .filter_map(|(i, w)| {
                (want.peek() == Some(&&i)).then(|| {
                    want.next();
                    w
                })
            })
            .collect()
    }

    /// Resets world `i` to a task's episode.
    pub fn reset(
        &mut self,
        i: usize,
        scene: &Scene,
        task: &Task,
        state: &[f64; STATE_LEN],
        fixtures: &FixturePoses,
    ) -> Result<StepOutput> {
        self.worlds[i].reset(scene, task, state, fixtures)
    }

    /// Steps every world with its action (`actions.len()` = number of worlds).
    pub fn step(&mut self, actions: &[[f64; 7]]) -> Vec<StepOutput> {
        assert_eq!(actions.len(), self.worlds.len(), "one action per world");
        let worlds = &mut self.worlds;
        self.pool.install(|| {
            worlds
                .par_iter_mut()
                .zip(actions.par_iter())
                .map(|(w, a)| w.step(a))
                .collect()
        })
    }
}
