//! A privileged-state scripted expert for LIBERO-Goal: it reads object and site positions from
//! the simulator (never images) and drives the end effector through waypoints with the same
//! 7-d delta actions a learned policy outputs: `a[:3] = clip((waypoint − eef)/0.05, −1, 1)`,
//! no rotation (the controller keeps the reset orientation, gripper down), gripper ±1.
//! It ignores the instruction, so paraphrases cannot change what it does.
//!
//! Every LIBERO-Goal task has a program. Most keep the reset orientation (no rotation action);
//! the drawer programs servo the hand's orientation (pitched horizontal to pinch a handle, then
//! back down), closed loop on the state's axis-angle. An unknown task id is refused by name.

use std::collections::{BTreeMap, HashMap};

use std::f64::consts::FRAC_PI_2;

use policy::{Action, Observation, Policy, PolicyError};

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
    /// Hand orientation to servo to: (pitch about world x, then yaw about world z) from the
    /// reset orientation (gripper down, fingers closing along y); None sends no rotation (the
    /// controller holds its orientation goal).
    ori: Option<(f64, f64)>,
}

/// The waypoint with the hand turned by `pitch` rad about world x (−π/2: fingers horizontal,
/// pointing to −y, closing vertically).
const fn pitched(w: Waypoint, pitch: f64) -> Waypoint {
    Waypoint {
        ori: Some((pitch, 0.0)),
        ..w
    }
}

/// The waypoint as a via point: passed within 3 cm (the long task 3 needs the steps).
const fn loose(w: Waypoint) -> Waypoint {
    Waypoint { tol: 0.03, ..w }
}

/// The rotation action towards `rot_z(yaw)·rot_x(pitch)·R0`, R0 = rot_x(π) (robosuite's
/// OSC_POSE applies `R(0.5·a)·R_current`, so a = rotvec(R_goal·R_currentᵀ)/0.5, clipped).
fn rotation_action(axis_angle: [f64; 3], (pitch, yaw): (f64, f64)) -> [f64; 3] {
    use nalgebra::{Rotation3, Vector3};
    let cur = Rotation3::from_scaled_axis(Vector3::from(axis_angle));
    let goal = Rotation3::from_axis_angle(&Vector3::z_axis(), yaw)
        * Rotation3::from_axis_angle(&Vector3::x_axis(), pitch + std::f64::consts::PI);
    let e = (goal * cur.inverse()).scaled_axis();
    [e.x, e.y, e.z].map(|v| (v / 0.5).clamp(-1.0, 1.0))
}

const fn wp(target: Target, grip: f64, tol: f64, max_steps: usize) -> Waypoint {
    Waypoint {
        target,
        grip,
        tol,
        max_steps,
        ori: None,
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

/// Open a drawer whose handle bar is at height `z`: the bars run along x, 10.2 cm in front of
/// the cabinet origin (+y in the world: the cabinet is turned 180°), and the drawers slide out
/// along +y (open below −0.14 of −0.16). With the hand down its 20 cm width meets the cabinet,
/// so pitch it horizontal (fingers pointing −y, closing vertically), pinch the bar from the
/// front and pull it `pull` m (the drawer counts as open beyond 0.14).
const fn open_drawer(z: f64, pull: f64) -> [Waypoint; 7] {
    use Target::*;
    const P: f64 = -FRAC_PI_2;
    const CAB: &str = "wooden_cabinet_1";
    [
        pitched(wp(Offset(CAB, 0.003, 0.25, z + 0.085), OPEN, 0.01, 80), P),
        pitched(wp(Offset(CAB, 0.003, 0.25, z), OPEN, 0.01, 60), P),
        pitched(wp(Offset(CAB, 0.003, 0.095, z), OPEN, 0.005, 60), P),
        pitched(wp(Hold, CLOSED, 0.0, 15), P),
        // the drawer stops after 16 cm, with the bar at 0.26
        pitched(wp(Offset(CAB, 0.003, 0.1 + pull, z), CLOSED, 0.01, 60), P),
        pitched(wp(Hold, OPEN, 0.0, 10), P),
        pitched(wp(Offset(CAB, 0.003, 0.32, z + 0.085), OPEN, 0.01, 1000), P),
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
    const OPEN_MIDDLE_DRAWER: &[Waypoint] = &open_drawer(1.015, 0.155);
    // Open the top drawer (its handle is 7 cm higher), turn the hand back down, then put the
    // bowl into the drawer's region (the region moves out with the drawer).
    // The bowl stands where the opened top drawer's front would meet the hand above it: first
    // slide the bowl 6 cm along +y (closed fingers inside it), then open the drawer, turn the
    // hand back down and put the bowl into the drawer's region (which moved out with it).
    const TOP_DRAWER_AND_BOWL: &[Waypoint] = &{
        let d = open_drawer(1.089, 0.155);
        let p = pick_place(
            "akita_black_bowl_1",
            0.06,
            [1.02, 0.93, 1.25],
            "wooden_cabinet_1_top_region",
            [1.25, 1.14, 1.25],
        );
        const BOWL: &str = "akita_black_bowl_1";
        [
            loose(wp(Offset(BOWL, 0.0, -0.02, 1.0), CLOSED, 0.01, 40)),
            wp(Offset(BOWL, 0.0, -0.02, 0.905), CLOSED, 0.005, 30),
            wp(Offset(BOWL, 0.0, 0.07, 0.905), CLOSED, 0.005, 30),
            loose(wp(Offset(BOWL, 0.0, 0.04, 1.05), CLOSED, 0.01, 20)),
            loose(d[0]),
            d[1],
            d[2],
            d[3],
            d[4],
            d[5],
            pitched(
                wp(
                    Offset("wooden_cabinet_1", 0.003, 0.33, 1.22),
                    OPEN,
                    0.02,
                    30,
                ),
                0.0,
            ),
            pitched(loose(p[0]), 0.0),
            pitched(p[1], 0.0),
            pitched(p[2], 0.0),
            pitched(loose(p[3]), 0.0),
            pitched(loose(p[4]), 0.0),
            pitched(p[5], 0.0),
            pitched(p[6], 0.0),
            pitched(p[7], 0.0),
        ]
    };
    match task {
        0 => Some(OPEN_MIDDLE_DRAWER),
        3 => Some(TOP_DRAWER_AND_BOWL),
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
                    if let Some(p) = w.ori {
                        let r = rotation_action([o.state[3], o.state[4], o.state[5]], p);
                        a[3..6].copy_from_slice(&r);
                    }
                    a[6] = w.grip;
                    return Ok(vec![a]);
                }
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_libero_goal_task_has_a_program_and_others_are_refused() {
        assert!((0..10).all(Scripted::supported));
        let mut p = Scripted::default();
        let o = Observation {
            env: 0,
            episode_seed: 0,
            step: 0,
            task_id: 10,
            instruction: String::new(),
            state: [0.0; 8],
            frames: None,
            privileged: Some(BTreeMap::new()),
        };
        let e = p.act(&[o]).unwrap_err().to_string();
        assert!(
            e.contains("no scripted program for LIBERO-Goal task 10"),
            "{e}"
        );
    }

    #[test]
    fn rotation_action_turns_towards_the_goal() {
        // at the reset orientation (rot_x(π)) a pitch of −π/2 is a rotation about −x, clipped
        let a = rotation_action([std::f64::consts::PI, 0.0, 0.0], (-FRAC_PI_2, 0.0));
        assert!(
            (a[0] + 1.0).abs() < 1e-12 && a[1].abs() < 1e-9 && a[2].abs() < 1e-9,
            "{a:?}"
        );
        // at the goal: no rotation
        let g = [std::f64::consts::FRAC_PI_2, 0.0, 0.0];
        assert!(rotation_action(g, (-FRAC_PI_2, 0.0))
            .iter()
            .all(|v| v.abs() < 1e-12));
        // small errors are proportional: 0.1 rad off → 0.2
        let a = rotation_action(
            [std::f64::consts::FRAC_PI_2 + 0.1, 0.0, 0.0],
            (-FRAC_PI_2, 0.0),
        );
        assert!((a[0] + 0.2).abs() < 1e-9, "{a:?}");
    }
}
