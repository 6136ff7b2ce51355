//! What a policy is shown of a world, assembled as openpi's LIBERO client does it
//! (docs/sim.md, "Observations"): the 8-d state of the step's observation time, both camera
//! frames rendered from that same observation-time configuration and rotated 180° (the
//! orientation openpi and lerobot train LIBERO policies on), and, for scripted experts only, the
//! world positions of the task's objects and sites.
//!
//! Frames cost a render each, so they are made only for policies that read them, and only at
//! the steps the policy is asked: [`Observer::before_step`] marks the step whose observation a
//! policy will read, so the world keeps robosuite's observation-time configuration for it.

use std::collections::BTreeMap;

use crate::error::Result;
use crate::render::{rotate_180, RenderMode, RenderPool};
use crate::scene::Scene;
use crate::tasks::Task;
use crate::world::{Obs8, World};

/// Both cameras of one world in the policy's orientation, RGB8 `size × size × 3` each.
#[derive(Clone, Debug)]
pub struct PolicyFrames {
    pub size: usize,
    pub agentview: Vec<u8>,
    pub wrist: Vec<u8>,
}

/// One world's observation.
#[derive(Clone, Debug)]
pub struct WorldObservation {
    pub state: Obs8,
    pub frames: Option<PolicyFrames>,
    /// World positions of the task's objects (root bodies) and sites, by name.
    pub privileged: Option<BTreeMap<String, [f64; 3]>>,
}

/// Observes worlds for one policy: renders at the policy's frame size (if any) and gathers
/// privileged positions (if the policy reads them). Holds GL contexts: use it on one thread.
pub struct Observer {
    renderer: Option<RenderPool>,
    privileged: bool,
}

/// How an [`Observer`] renders: the mode and the render threads (0: all cores).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RenderConfig {
    pub mode: RenderMode,
    pub threads: usize,
}

impl Observer {
    /// robosuite's renderer on the calling thread.
    pub fn new(scene: &Scene, frame_size: Option<usize>, privileged: bool) -> Result<Observer> {
        Observer::with_render(
            scene,
            frame_size,
            privileged,
            RenderConfig {
                mode: RenderMode::Exact,
                threads: 1,
            },
        )
    }

    pub fn with_render(
        scene: &Scene,
        frame_size: Option<usize>,
        privileged: bool,
        render: RenderConfig,
    ) -> Result<Observer> {
        Ok(Observer {
            renderer: frame_size
                .map(|s| RenderPool::new(scene, s, render.mode, render.threads))
                .transpose()?,
            privileged,
        })
    }

    /// Call before the step whose observation the policy reads next: frames will show that
    /// step's observation time (robosuite samples observables after substep 24 of 25).
    pub fn before_step(&self, world: &mut World) {
        if self.renderer.is_some() {
            world.capture_frame_state();
        }
    }

    /// The observation of `world` (running `task`) after its last step, whose 8-d state was
    /// `state`.
    pub fn observe(
        &mut self,
        world: &mut World,
        task: &Task,
        state: Obs8,
    ) -> Result<WorldObservation> {
        Ok(self
            .observe_many(&mut [world], &[task], &[state])?
            .pop()
            .expect("one observation"))
    }

    /// The observations of several worlds at once (their frames rendered on the render
    /// threads), in the order given.
    pub fn observe_many(
        &mut self,
        worlds: &mut [&mut World],
        tasks: &[&Task],
        states: &[Obs8],
    ) -> Result<Vec<WorldObservation>> {
        assert!(worlds.len() == tasks.len() && worlds.len() == states.len());
        let frames: Vec<Option<PolicyFrames>> = match &mut self.renderer {
            Some(r) => {
                let size = r.size();
                r.render(worlds)?
                    .into_iter()
                    .map(|[a, w]| {
                        Some(PolicyFrames {
                            size,
                            agentview: rotate_180(&a, size),
                            wrist: rotate_180(&w, size),
                        })
                    })
                    .collect()
            }
            None => vec![None; worlds.len()],
        };
        let privileged = |world: &World, task: &Task| -> BTreeMap<String, [f64; 3]> {
            let objects = task
                .objects
                .iter()
                .filter_map(|(n, o)| world.position(&o.root_body).map(|p| (n.clone(), p)));
            let sites = task
                .sites
                .keys()
                .filter_map(|n| world.position(n).map(|p| (n.clone(), p)));
            objects.chain(sites).collect()
        };
        Ok(worlds
            .iter()
            .zip(tasks)
            .zip(states)
            .zip(frames)
            .map(|(((w, t), s), frames)| WorldObservation {
                state: *s,
                frames,
                privileged: self.privileged.then(|| privileged(w, t)),
            })
            .collect())
    }
}
