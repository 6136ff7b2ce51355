//! A privileged-state scripted expert for LIBERO-Goal: it reads object and site positions from
//! the simulator (never images) and drives the end effector through waypoints with the same
//! 7-d delta actions a learned policy outputs: `a[:3] = clip((waypoint − eef)/0.05, −1, 1)`,
//! no rotation (the controller keeps the reset orientation, gripper down), gripper ±1.
//! It ignores the instruction, so paraphrases cannot change what it does.
//!
//! Programs exist for tasks 1, 2, 4, 5, 6, 7, 8 and 9; the two drawer tasks (0, 3) are refused,
//! naming the task: with the hand's reset orientation its 20 cm width meets the cabinet front
//! before the fingers reach a handle (it needs a yaw turn, or a partly opened gripper).

use std::collections::{BTreeMap, HashMap};

use models::{Action, Observation, Policy, PolicyError};

#[derive(Clone, Copy, Debug)]
enum Target {
    /// (x, y) of an object or site, absolute z.
    Above(&'static str, f64),
    /// (x + dx, y + dy) of an object or site, absolute z.
    Offset(&'static str, f64, f64, f64),
    /// Stay at the current position (for gripper actions).
    Hold,
}

#[derive(Clone, Copy, Debug)]
struct Waypoint {
    target: Target,
    grip: f64,
    /// Advance when within this distance (m) …
    tol: f64,
    /// … or after this many steps.
    max_steps: usize,
}

const fn wp(target: Target, grip: f64, tol: f64, max_steps: usize) -> Waypoint {
    Waypoint {
        target,
        grip,
        tol,
        max_steps,
    }
}

const OPEN: f64 = -1.0;
/// Fingertip target for pushing the plate: below its floor (0.906), so the compliant controller
/// keeps the closed fingers pressed inside the dish (0.905 rides over the rim half the time).
const PLATE_Z: f64 = 0.898;
const CLOSED: f64 = 1.0;

/// Pick `obj` (grasped `dy` off its origin along y) and place it on `dest`:
/// `at` = [approach, grasp, lift] heights over the object, `to` = [carry, release, clear]
/// heights over the destination (absolute z, m).
const fn pick_place(
    obj: &'static str,
    dy: f64,
    at: [f64; 3],
    dest: &'static str,
    to: [f64; 3],
) -> [Waypoint; 8] {
    use Target::*;
    [
        wp(Offset(obj, 0.0, dy, at[0]), OPEN, 0.01, 60),
        wp(Offset(obj, 0.0, dy, at[1]), OPEN, 0.005, 40),
        wp(Hold, CLOSED, 0.0, 12),
        wp(Offset(obj, 0.0, dy, at[2]), CLOSED, 0.01, 60),
        wp(Offset(dest, 0.0, dy, to[0]), CLOSED, 0.01, 100),
        wp(Offset(dest, 0.0, dy, to[1]), CLOSED, 0.005, 40),
        wp(Hold, OPEN, 0.0, 10),
        wp(Offset(dest, 0.0, dy, to[2]), OPEN, 0.01, 1000),
    ]
}

/// Waypoint programs by LIBERO-Goal task id.
fn program(task: usize) -> Option<&'static [Waypoint]> {
    use Target::*;
    const CHEESE_IN_BOWL: &[Waypoint] = &pick_place(
        "cream_cheese_1",
        0.0,
        [1.0, 0.915, 1.05],
        "akita_black_bowl_1",
        [1.05, 0.975, 1.10],
    );
    // The bowl is wider than the gripper opens: grasp its rim 6 cm off centre along +y (the
    // fingers close along y in the reset orientation), release 9 cm above the bowl's origin.
    const BOWL_ON_STOVE: &[Waypoint] = &pick_place(
        "akita_black_bowl_1",
        0.06,
        [1.02, 0.93, 1.07],
        "flat_stove_1_cook_region",
        [1.07, 0.98, 1.10],
    );
    const BOWL_ON_PLATE: &[Waypoint] = &pick_place(
        "akita_black_bowl_1",
        0.06,
        [1.02, 0.93, 1.07],
        "plate_1",
        [1.07, 0.98, 1.10],
    );
    // Onto the cabinet (top at 1.127 m): carry high enough that the bowl clears it.
    const BOWL_ON_CABINET: &[Waypoint] = &pick_place(
        "akita_black_bowl_1",
        0.06,
        [1.02, 0.93, 1.25],
        "wooden_cabinet_1_top_side",
        [1.25, 1.19, 1.30],
    );
    // The wine bottle is 16 cm tall: grasp its 1 cm neck 11.5 cm above the base (the palm then
    // clears the cork), carry it upright, release with the base 1 cm above the destination.
    const BOTTLE_ON_CABINET: &[Waypoint] = &pick_place(
        "wine_bottle_1",
        0.0,
        [1.12, 1.015, 1.36],
        "wooden_cabinet_1_top_side",
        [1.36, 1.25, 1.40],
    );
    const BOTTLE_ON_RACK: &[Waypoint] = &pick_place(
        "wine_bottle_1",
        0.0,
        [1.12, 1.015, 1.36],
        "wine_rack_1_top_region",
        [1.36, 1.26, 1.40],
    );
    // The knob sits at the stove's origin and turns about z (on at ≥ 0.5 rad). Push its fin
    // counter-clockwise with the closed gripper twice: one end along +y on the +x side (about
    // 0.4 rad before the gripper stalls on the fin's end), then the other end along −y on the −x
    // side.
    const TURN_ON_STOVE: &[Waypoint] = &[
        wp(Offset("flat_stove_1", 0.035, -0.07, 1.05), CLOSED, 0.01, 80),
        wp(
            Offset("flat_stove_1", 0.035, -0.07, 0.935),
            CLOSED,
            0.005,
            40,
        ),
        wp(
            Offset("flat_stove_1", 0.035, 0.07, 0.935),
            CLOSED,
            0.005,
            45,
        ),
        wp(Offset("flat_stove_1", 0.035, 0.02, 1.0), CLOSED, 0.01, 30),
        wp(Offset("flat_stove_1", -0.035, 0.07, 1.0), CLOSED, 0.01, 40),
        wp(
            Offset("flat_stove_1", -0.035, 0.07, 0.935),
            CLOSED,
            0.005,
            30,
        ),
        wp(
            Offset("flat_stove_1", -0.035, -0.07, 0.935),
            CLOSED,
            0.005,
            50,
        ),
        wp(
            Offset("flat_stove_1", -0.035, -0.07, 1.05),
            CLOSED,
            0.01,
            1000,
        ),
    ];
    // Push the plate (13 cm across, 11 g, a 2 cm rim) from inside: the hand is too wide to push
    // from behind (the cabinet is in the way), so lower the closed fingers onto the plate's
    // floor at its centre and move towards the stove's front region; the fingers meet the rim
    // ahead and push it along. Aim 3 cm past the region (success is checked every step).
    const PUSH_PLATE: &[Waypoint] = &[
        wp(Above("plate_1", 1.05), CLOSED, 0.01, 80),
        wp(Above("plate_1", PLATE_Z), CLOSED, 0.005, 40),
        wp(
            Offset("main_table_stove_front_region", -0.027, 0.072, PLATE_Z),
            CLOSED,
            0.005,
            150,
        ),
        wp(
            Offset("main_table_stove_front_region", -0.027, 0.072, 1.05),
            CLOSED,
            0.01,
            1000,
        ),
    ];
    match task {
        1 => Some(BOWL_ON_STOVE),
        2 => Some(BOTTLE_ON_CABINET),
        4 => Some(BOWL_ON_CABINET),
        5 => Some(PUSH_PLATE),
        6 => Some(CHEESE_IN_BOWL),
        7 => Some(TURN_ON_STOVE),
        8 => Some(BOWL_ON_PLATE),
        9 => Some(BOTTLE_ON_RACK),
        _ => None,
    }
}

struct EnvState {
    phase: usize,
    steps: usize,
    /// Where Hold holds (the end effector when the phase began).
    anchor: Option<[f64; 3]>,
    /// (x, y) of the phase's object, fixed when the phase begins (a grasped object moves).
    xy: Option<[f64; 2]>,
}

#[derive(Default)]
pub struct Scripted {
    envs: HashMap<usize, EnvState>,
}

impl Scripted {
    pub fn supported(task: usize) -> bool {
        program(task).is_some()
    }
}

fn target_of(
    t: Target,
    priv_: &BTreeMap<String, [f64; 3]>,
    st: &mut EnvState,
    eef: [f64; 3],
) -> Result<[f64; 3], String> {
    match t {
        Target::Hold => Ok(*st.anchor.get_or_insert(eef)),
        Target::Above(name, z) => target_of(Target::Offset(name, 0.0, 0.0, z), priv_, st, eef),
        Target::Offset(name, dx, dy, z) => {
            let xy = match st.xy {
                Some(xy) => xy,
                None => {
                    let p = priv_
                        .get(name)
                        .ok_or_else(|| format!("no position for `{name}` in the observation"))?;
                    *st.xy.insert([p[0], p[1]])
                }
            };
            Ok([xy[0] + dx, xy[1] + dy, z])
        }
    }
}

impl Policy for Scripted {
    fn id(&self) -> String {
        "scripted".into()
    }
    fn privileged(&self) -> bool {
        true
    }
    fn reset(&mut self, env: usize, _episode_key: &str) {
        self.envs.insert(
            env,
            EnvState {
                phase: 0,
                steps: 0,
                anchor: None,
                xy: None,
            },
        );
    }
    fn act(&mut self, obs: &[Observation]) -> Result<Vec<Vec<Action>>, PolicyError> {
        obs.iter()
            .map(|o| {
                let prog = program(o.task_id).ok_or_else(|| {
                    PolicyError(format!(
                        "no scripted program for LIBERO-Goal task {} yet",
                        o.task_id
                    ))
                })?;
                let priv_ = o
                    .privileged
                    .as_ref()
                    .ok_or_else(|| PolicyError("scripted needs privileged observations".into()))?;
                let st = self.envs.entry(o.env).or_insert(EnvState {
                    phase: 0,
                    steps: 0,
                    anchor: None,
                    xy: None,
                });
                let eef = [o.state[0], o.state[1], o.state[2]];
                loop {
                    let w = prog[st.phase.min(prog.len() - 1)];
                    let target = target_of(w.target, priv_, st, eef).map_err(PolicyError)?;
                    let err = ((0..3).map(|k| (target[k] - eef[k]).powi(2)).sum::<f64>()).sqrt();
                    let done = st.phase + 1 < prog.len()
                        && (st.steps >= w.max_steps || (w.tol > 0.0 && err < w.tol));
                    if done {
                        st.phase += 1;
                        st.steps = 0;
                        st.anchor = None;
                        st.xy = None;
                        continue;
                    }
                    st.steps += 1;
                    let mut a = [0.0; 7];
                    for k in 0..3 {
                        a[k] = ((target[k] - eef[k]) / 0.05).clamp(-1.0, 1.0);
                    }
                    a[6] = w.grip;
                    return Ok(vec![a]);
                }
            })
            .collect()
    }
}
