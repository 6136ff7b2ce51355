//! Fresh initial states for a task (docs/sim.md, "Sampled starts"): LIBERO's placement of the
//! task's BDDL `:init`, seeded, so that training never starts from the 50 official states that
//! evaluation uses.
//!
//! ```text
//! fixtures   (On fixture main_table_R): x, y ~ U(R's range), yaw ~ U(R's yaw range), z as placed
//! objects    (On object main_table_R):  x, y ~ U(R's range); z and orientation as the official
//!            states place them (identical in all 50: LIBERO's sampler fixes both)
//! robot      arm joints = init_qpos + N(0, 0.02²) each (robosuite's default "gaussian"
//!            initialization noise, magnitude 0.02), fingers at the gripper's init, qvel 0
//! accepted   every :init condition holds; no two objects or fixtures interpenetrate by more
//!            than 1 mm, before or after the wait steps; every object at rest after them
//! ```
//!
//! Draws come from a counter-based generator keyed by (seed, task, index, attempt, draw), so
//! a start depends only on those and any machine reproduces it.

use std::collections::BTreeMap;

use crate::error::{data_err, Result};
use crate::mj;
use crate::predicates::Goal;
use crate::scene::Scene;
use crate::tasks::{BodyPose, FixturePoses, Predicate, Task, NQ, STATE_LEN};
use crate::world::{World, WAIT_ACTION};

/// robosuite's default arm initialization noise (gaussian, per joint, radians).
pub const ARM_NOISE_STD: f64 = 0.02;

#[derive(Clone, Debug)]
pub struct SampleConfig {
    pub seed: u64,
    pub count: usize,
    /// Wait steps simulated for the rest check (the evaluation's 10).
    pub wait_steps: usize,
    /// The deepest interpenetration accepted (m).
    pub max_penetration: f64,
    /// The fastest object accepted after the wait steps (m/s).
    pub rest_speed: f64,
    pub max_attempts: usize,
}

impl Default for SampleConfig {
    fn default() -> Self {
        SampleConfig {
            seed: 0,
            count: 50,
            wait_steps: 10,
            max_penetration: 0.001,
            rest_speed: 0.02,
            max_attempts: 200,
        }
    }
}

/// One sampled episode start.
#[derive(Clone, Debug)]
pub struct Start {
    pub state: [f64; STATE_LEN],
    pub fixture_poses: FixturePoses,
    pub seed: u64,
    pub index: usize,
    /// Draws rejected before this one.
    pub rejected: usize,
    /// What the acceptance checks found on it.
    pub check: Check,
}

/// What a start (sampled or official) looks like under the acceptance checks.
#[derive(Clone, Debug, Default)]
pub struct Check {
    pub init_holds: bool,
    /// Deepest interpenetration (m) before and after the wait steps, with the pair.
    pub penetration: f64,
    pub pair: Option<(String, String)>,
    /// Fastest object after the wait steps (m/s).
    pub speed: f64,
    pub fastest: String,
}

impl Check {
    pub fn accepted(&self, cfg: &SampleConfig) -> Option<&'static str> {
        if !self.init_holds {
            Some("an :init condition fails")
        } else if self.penetration > cfg.max_penetration {
            Some("objects interpenetrate")
        } else if self.speed > cfg.rest_speed {
            Some("not at rest after the wait steps")
        } else {
            None
        }
    }
}

/// splitmix64's finaliser.
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58476d1ce4e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d049bb133111eb);
    z ^ (z >> 31)
}

/// A uniform draw in [0, 1) keyed by its counters.
fn uniform(key: [u64; 5]) -> f64 {
    let h = key.iter().fold(0x9e3779b97f4a7c15u64, |h, &k| {
        mix(h ^ k.wrapping_add(0x9e3779b97f4a7c15))
    });
    (h >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// A standard normal draw keyed by its counters (Box–Muller over two keyed uniforms): the same
/// value for the same key on every machine (e.g. `demos record --action-noise`).
pub fn keyed_normal(key: [u64; 4]) -> f64 {
    let u1 = 1.0 - uniform([key[0], key[1], key[2], key[3], 1]); // (0, 1]
    let u2 = uniform([key[0], key[1], key[2], key[3], 2]);
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

struct Draws {
    key: [u64; 4],
    n: u64,
}

impl Draws {
    fn u(&mut self) -> f64 {
        self.n += 1;
        uniform([self.key[0], self.key[1], self.key[2], self.key[3], self.n])
    }
    fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.u()
    }
    /// Box–Muller.
    fn normal(&mut self) -> f64 {
        let u1 = 1.0 - self.u(); // (0, 1]
        let u2 = self.u();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
}

/// The table region an `(On x main_table_R)` condition places `x` in.
fn table_region<'a>(task: &'a Task, name: &str) -> Option<&'a crate::tasks::Region> {
    task.init.iter().find_map(|p| match p {
        Predicate::On { a, b } if a == name => task
            .regions
            .get(b)
            .filter(|r| r.target == "main_table" && !r.ranges.is_empty()),
        _ => None,
    })
}

fn qposadr(world: &World, joint: &str) -> Result<usize> {
    let m = world.model().ffi();
    let j = mj::id(m, mujoco_rs::mujoco_c::mjtObj::mjOBJ_JOINT, joint)?;
    // SAFETY: j is a valid joint id.
    Ok(unsafe { *m.jnt_qposadr.add(j) } as usize)
}

/// Draws one candidate start.
fn draw(
    scene: &Scene,
    task: &Task,
    world: &World,
    d: &mut Draws,
) -> Result<([f64; STATE_LEN], FixturePoses)> {
    let mut fixtures = scene.fixtures[0].clone();
    let mut state = task.init_states[0];
    state[0] = 0.0;
    state[1 + NQ..].iter_mut().for_each(|v| *v = 0.0);
    for (name, o) in &task.objects {
        let Some(r) = table_region(task, name) else {
            continue;
        };
        let [x0, y0, x1, y1] = r.ranges[0];
        let (x, y) = (d.range(x0, x1), d.range(y0, y1));
        if o.is_fixture {
            let yaw = d.range(r.yaw_rotation[0], r.yaw_rotation[1]);
            let pose = fixtures.get(&o.root_body).copied().ok_or_else(|| {
                data_err(
                    format!("task {}", task.name),
                    format!("no fixture pose for `{}`", o.root_body),
                )
            })?;
            fixtures.insert(
                o.root_body.clone(),
                BodyPose {
                    pos: [x, y, pose.pos[2]],
                    quat_wxyz: [(yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()],
                },
            );
        } else {
            let j = o.joints.first().ok_or_else(|| {
                data_err(
                    format!("task {}", task.name),
                    format!("`{name}` has no joint"),
                )
            })?;
            let a = qposadr(world, j)?;
            state[1 + a] = x;
            state[1 + a + 1] = y;
        }
    }
    for (i, j) in task.robot.arm_joints.iter().enumerate() {
        state[1 + qposadr(world, j)?] = task.robot.init_qpos[i] + ARM_NOISE_STD * d.normal();
    }
    for (i, j) in task.robot.gripper_joints.iter().enumerate() {
        state[1 + qposadr(world, j)?] = task.robot.gripper_init_qpos[i];
    }
    Ok((state, fixtures))
}

/// The acceptance checks on a start: `:init` and interpenetration at the start, then the rest
/// check and interpenetration after `wait_steps` wait actions.
pub fn check(
    scene: &Scene,
    task: &Task,
    world: &mut World,
    init: &Goal,
    state: &[f64; STATE_LEN],
    fixtures: &FixturePoses,
    wait_steps: usize,
) -> Result<Check> {
    world.reset(scene, task, state, fixtures)?;
    let mut c = Check {
        init_holds: world.holds(init),
        ..Default::default()
    };
    let deepest = |w: &World, c: &mut Check| -> Result<()> {
        if let Some((a, b, depth)) = w.deepest_object_contact(task)? {
            if depth > c.penetration {
                c.penetration = depth;
                c.pair = Some((a, b));
            }
        }
        Ok(())
    };
    deepest(world, &mut c)?;
    for _ in 0..wait_steps {
        world.step(&WAIT_ACTION);
    }
    deepest(world, &mut c)?;
    let (fastest, speed) = world.fastest_object(task)?;
    c.speed = speed;
    c.fastest = fastest;
    Ok(c)
}

/// The `:init` conditions of `task`, compiled for `world`'s model.
pub fn init_conditions(world: &World, task: &Task) -> Result<Goal> {
    Goal::compile_terms(world.model().ffi(), task, &task.init)
}

/// Samples `cfg.count` accepted starts; also returns the rejections by reason.
pub fn sample_starts(
    scene: &Scene,
    task: &Task,
    cfg: &SampleConfig,
) -> Result<(Vec<Start>, BTreeMap<&'static str, usize>)> {
    let mut world = World::new(scene, task)?;
    let init = init_conditions(&world, task)?;
    let mut starts = Vec::with_capacity(cfg.count);
    let mut rejections: BTreeMap<&'static str, usize> = BTreeMap::new();
    for index in 0..cfg.count {
        let mut rejected = 0;
        loop {
            let mut d = Draws {
                key: [cfg.seed, task.id as u64, index as u64, rejected as u64],
                n: 0,
            };
            let (state, fixtures) = draw(scene, task, &world, &mut d)?;
            let c = check(
                scene,
                task,
                &mut world,
                &init,
                &state,
                &fixtures,
                cfg.wait_steps,
            )?;
            let official = task
                .init_states
                .iter()
                .any(|s| s[1..1 + NQ] == state[1..1 + NQ]);
            let why = if official {
                Some("reproduces an official init state")
            } else {
                c.accepted(cfg)
            };
            match why {
                None => {
                    starts.push(Start {
                        state,
                        fixture_poses: fixtures,
                        seed: cfg.seed,
                        index,
                        rejected,
                        check: c,
                    });
                    break;
                }
                Some(why) => {
                    *rejections.entry(why).or_default() += 1;
                    rejected += 1;
                    if rejected >= cfg.max_attempts {
                        return Err(data_err(
                            format!("task {}", task.name),
                            format!(
                                "start {index}: {rejected} draws rejected in a row (last: {why}; {:?})",
                                c
                            ),
                        ));
                    }
                }
            }
        }
    }
    Ok((starts, rejections))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_are_uniform_and_keyed() {
        let mut d = Draws {
            key: [1, 2, 3, 4],
            n: 0,
        };
        let v: Vec<f64> = (0..20000).map(|_| d.u()).collect();
        let mean = v.iter().sum::<f64>() / v.len() as f64;
        assert!((mean - 0.5).abs() < 0.01, "{mean}");
        assert!(v.iter().all(|&x| (0.0..1.0).contains(&x)));
        let mut e = Draws {
            key: [1, 2, 3, 5],
            n: 0,
        };
        assert_ne!(e.u(), v[0]);
        let mut f = Draws {
            key: [1, 2, 3, 4],
            n: 0,
        };
        assert_eq!(f.u(), v[0]);
        let mut g = Draws {
            key: [9, 9, 9, 9],
            n: 0,
        };
        let n: Vec<f64> = (0..20000).map(|_| g.normal()).collect();
        let var = n.iter().map(|x| x * x).sum::<f64>() / n.len() as f64;
        assert!((var - 1.0).abs() < 0.05, "{var}");
    }
}
