//! One LIBERO-Goal environment: its own model copy (fixture poses differ per episode), MuJoCo
//! data, the OSC controller and the task's goal. `step` is robosuite's `env.step`:
//!
//! ```text
//! for i in 0..25:            # 500 Hz, 0.002 s
//!     mj_forward               # (mj_step1 here and mj_step2 below: the same for Euler)
//!     if i == 0: controller.set_goal(action)
//!     ctrl[arm] = controller.torques(); ctrl[fingers] = gripper ramp
//!     mj_step
//!     if i == 23: observation (robosuite samples observables after substep 24 of 25)
//! success = goal on the final data, without a forward (as LIBERO reads sim.data)
//! ```

use mujoco_rs::mujoco_c::{
    mj_camlight, mj_forward, mj_kinematics, mj_resetData, mj_step1, mj_step2,
};
use mujoco_rs::prelude::{MjData, MjModel};

use crate::controller::{OscController, Scratch};
use crate::error::{data_err, Result};
use crate::mj;
use crate::predicates::Goal;
use crate::scene::Scene;
use crate::tasks::{FixturePoses, Task, NQ, NV, STATE_LEN};

pub const SUBSTEPS: usize = 25;
/// The substep (0-based) after which robosuite samples observations.
pub const OBS_SUBSTEP: usize = 23;
/// LIBERO's wait action: no motion, gripper open.
pub const WAIT_ACTION: [f64; 7] = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0];

/// The 8-d policy state of openpi's LIBERO client: eef position, axis-angle of the hand body,
/// finger qpos.
pub type Obs8 = [f64; 8];

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepOutput {
    pub obs: Obs8,
    pub success: bool,
    /// A MuJoCo instability warning raised during the step (bad qpos, qvel, qacc or ctrl:
    /// MuJoCo then resets the state to the model's default, so the episode is void).
    pub warning: Option<&'static str>,
}

/// MuJoCo's warnings that void a simulation (mjtWarning 3–6) and what they mean.
const INSTABILITY: [(usize, &str); 4] = [
    (
        3,
        "MuJoCo warning: bad qpos (non-finite or huge); the state was reset",
    ),
    (
        4,
        "MuJoCo warning: bad qvel (non-finite or huge); the state was reset",
    ),
    (
        5,
        "MuJoCo warning: bad qacc (the simulation became unstable); the state was reset",
    ),
    (6, "MuJoCo warning: bad ctrl (non-finite control)"),
];

/// One row of a replay: the full state after a step, its 8-d observation and the goal
/// (fields in the order they are written).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct ReplayRow {
    pub obs: Obs8,
    /// `[time, qpos(41), qvel(37)]`.
    pub state: Vec<f64>,
    pub success: bool,
}

/// openpi `_quat2axisangle` on an (x, y, z, w) quaternion.
pub fn quat2axisangle(q_xyzw: [f64; 4]) -> [f64; 3] {
    let w = q_xyzw[3].clamp(-1.0, 1.0);
    let den = (1.0 - w * w).sqrt();
    if den == 0.0 {
        return [0.0; 3];
    }
    let a = w.acos();
    [
        q_xyzw[0] * 2.0 * a / den,
        q_xyzw[1] * 2.0 * a / den,
        q_xyzw[2] * 2.0 * a / den,
    ]
}

pub struct World {
    data: MjData<Box<MjModel>>,
    controller: OscController,
    scratch: Scratch,
    arm: crate::controller::ArmIds,
    hand_body: usize,
    finger_qpos: [usize; 2],
    fixture_bodies: Vec<(String, usize)>,
    goal: Goal,
    task_id: usize,
    steps: usize,
    /// Record the observation-time qpos during the next step (a policy will read frames).
    capture: bool,
    frame_qpos: Option<Vec<f64>>,
}

impl World {
    /// A world with its own copy of the scene's model, reset to `task`'s init state 0 and
    /// fixture episode 0.
    pub fn new(scene: &Scene, task: &Task) -> Result<World> {
        let model = Box::new(scene.model.clone());
        let nv = model.ffi().nv as usize;
        let goal = Goal::compile(model.ffi(), task)?;
        let controller = OscController::new(
            &task.controller,
            &task.robot,
            model.ffi(),
            &scene.arm,
            &scene.reset_pose,
        );
        let mut w = World {
            data: MjData::new(model),
            controller,
            scratch: Scratch::new(nv),
            arm: scene.arm.clone(),
            hand_body: scene.hand_body,
            finger_qpos: scene.finger_qpos,
            fixture_bodies: scene.fixture_bodies.clone(),
            goal,
            task_id: task.id,
            steps: 0,
            capture: false,
            frame_qpos: None,
        };
        w.reset(scene, task, &task.init_states[0], &scene.fixtures[0])?;
        Ok(w)
    }

    /// LIBERO's episode start: `env.reset()` (fresh data and controller, fixture poses written
    /// into the model) then `set_init_state(state)` (state written, forward).
    pub fn reset(
        &mut self,
        scene: &Scene,
        task: &Task,
        state: &[f64; STATE_LEN],
        fixtures: &FixturePoses,
    ) -> Result<StepOutput> {
        if task.id != self.task_id {
            self.goal = Goal::compile(self.data.model().ffi(), task)?;
            self.task_id = task.id;
        }
        self.set_fixtures(fixtures)?;
        self.controller = OscController::new(
            &task.controller,
            &task.robot,
            self.data.model().ffi(),
            &self.arm,
            &scene.reset_pose,
        );
        self.steps = 0;
        self.frame_qpos = None;
        self.set_state(state);
        Ok(self.observe_now())
    }

    fn set_fixtures(&mut self, fixtures: &FixturePoses) -> Result<()> {
        for (name, body) in &self.fixture_bodies {
            let pose = fixtures
                .get(name)
                .ok_or_else(|| data_err("fixture poses", format!("no pose for body `{name}`")))?;
            // SAFETY: body ids come from this model; body_pos/body_quat hold nbody rows.
            unsafe {
                let m = self.data.model_mut().ffi_mut();
                for k in 0..3 {
                    *m.body_pos.add(3 * body + k) = pose.pos[k];
                }
                for k in 0..4 {
                    *m.body_quat.add(4 * body + k) = pose.quat_wxyz[k];
                }
            }
        }
        Ok(())
    }

    /// Fresh data with `state` = [time, qpos, qvel], then mj_forward (robosuite
    /// `set_state_from_flattened` + `sim.forward()`).
    pub fn set_state(&mut self, state: &[f64; STATE_LEN]) {
        // SAFETY: model and data match; qpos/qvel have NQ/NV entries (checked at scene load).
        unsafe {
            let m: *const _ = self.data.model().ffi();
            let d = self.data.ffi_mut();
            mj_resetData(m, d);
            d.time = state[0];
            std::ptr::copy_nonoverlapping(state[1..1 + NQ].as_ptr(), d.qpos, NQ);
            std::ptr::copy_nonoverlapping(state[1 + NQ..].as_ptr(), d.qvel, NV);
            mj_forward(m, d);
        }
    }

    /// Sets fixture poses and a state, runs forward kinematics and evaluates the goal (what
    /// `paravla sim success` does for each row).
    pub fn success_of(
        &mut self,
        state: &[f64; STATE_LEN],
        fixtures: &FixturePoses,
    ) -> Result<bool> {
        self.set_fixtures(fixtures)?;
        self.set_state(state);
        Ok(self.success())
    }

    /// One control step of 25 physics substeps.
    pub fn step(&mut self, action: &[f64; 7]) -> StepOutput {
        let mut obs = [0.0; 8];
        let warnings_before = self.instability_counts();
        if !self.capture {
            self.frame_qpos = None;
        }
        for i in 0..SUBSTEPS {
            // SAFETY: model and data match for the lifetime of self.
            unsafe {
                let m: *const _ = self.data.model().ffi();
                let d: *mut _ = self.data.ffi_mut();
                // robosuite: `sim.forward()`, controller, `sim.step()`. With the Euler integrator
                // mj_step1 (position/velocity stages: everything the controller reads) + mj_step2
                // computes the same as forward + step, without the solver running twice.
                mj_step1(m, d);
                if i == OBS_SUBSTEP && self.capture {
                    // robosuite renders after this substep with the kinematics of this qpos
                    self.frame_qpos = Some(mj::view((*d).qpos, 0, NQ).to_vec());
                }
                if i == 0 {
                    self.controller
                        .set_goal(&*m, &*d, &self.arm, &mut self.scratch, action);
                }
                let tau = self
                    .controller
                    .torques(&*m, &*d, &self.arm, &mut self.scratch);
                let grip = self.controller.gripper(action[6]);
                for k in 0..7 {
                    *(*d).ctrl.add(self.arm.arm_actuators[k]) = tau[k];
                }
                for k in 0..2 {
                    *(*d).ctrl.add(self.arm.gripper_actuators[k]) = grip[k];
                }
                mj_step2(m, d);
            }
            if i == OBS_SUBSTEP {
                obs = self.observe_obs8();
            }
        }
        self.steps += 1;
        self.capture = false;
        let after = self.instability_counts();
        let warning = INSTABILITY
            .iter()
            .zip(warnings_before.iter().zip(after))
            .find(|(_, (b, a))| a > *b)
            .map(|((_, what), _)| *what);
        StepOutput {
            obs,
            success: self.success(),
            warning,
        }
    }

    /// How often each of [`INSTABILITY`]'s warnings has been raised in this data.
    fn instability_counts(&self) -> [i32; 4] {
        let d = self.data.ffi();
        INSTABILITY.map(|(i, _)| d.warning[i].number)
    }

    fn observe_obs8(&self) -> Obs8 {
        let d = self.data.ffi();
        let eef = mj::vec3(d.site_xpos, self.arm.eef_site);
        // SAFETY: hand_body is a valid body id; xquat rows are (w, x, y, z).
        let q = unsafe { mj::view(d.xquat, 4 * self.hand_body, 4) };
        let aa = quat2axisangle([q[1], q[2], q[3], q[0]]);
        let qpos = mj::qpos(self.data.model().ffi(), d);
        [
            eef[0],
            eef[1],
            eef[2],
            aa[0],
            aa[1],
            aa[2],
            qpos[self.finger_qpos[0]],
            qpos[self.finger_qpos[1]],
        ]
    }

    fn observe_now(&self) -> StepOutput {
        StepOutput {
            obs: self.observe_obs8(),
            success: self.success(),
            warning: None,
        }
    }

    /// The goal on the data as it stands.
    pub fn success(&self) -> bool {
        self.goal.holds(self.data.model().ffi(), self.data.ffi())
    }

    /// A compiled condition (a goal, or a task's `:init`) on the data as it stands.
    pub fn holds(&self, g: &Goal) -> bool {
        g.holds(self.data.model().ffi(), self.data.ffi())
    }

    /// The deepest contact between geoms of two different objects or fixtures of `task`
    /// (the table and the robot excluded): `(a, b, depth)` with depth > 0 where they
    /// interpenetrate, from the contacts of the last forward or step.
    pub fn deepest_object_contact(&self, task: &Task) -> Result<Option<(String, String, f64)>> {
        let m = self.data.model().ffi();
        let mut owner = std::collections::HashMap::new();
        for (name, o) in &task.objects {
            for g in &o.contact_geoms {
                owner.insert(mj::id(m, mujoco_rs::mujoco_c::mjtObj::mjOBJ_GEOM, g)?, name);
            }
        }
        let d = self.data.ffi();
        // SAFETY: d.contact holds d.ncon valid entries.
        let cons = unsafe { mj::view(d.contact, 0, d.ncon.max(0) as usize) };
        let mut deepest: Option<(String, String, f64)> = None;
        for c in cons {
            let (a, b) = (
                owner.get(&(c.geom1 as usize)),
                owner.get(&(c.geom2 as usize)),
            );
            if let (Some(a), Some(b)) = (a, b) {
                if a != b && deepest.as_ref().is_none_or(|x| -c.dist > x.2) {
                    deepest = Some((a.to_string(), b.to_string(), -c.dist));
                }
            }
        }
        Ok(deepest)
    }

    /// The fastest linear speed (m/s) of a free-floating object of `task`, with its name.
    pub fn fastest_object(&self, task: &Task) -> Result<(String, f64)> {
        let m = self.data.model().ffi();
        let d = self.data.ffi();
        let mut best = (String::new(), 0.0f64);
        for (name, o) in task.objects.iter().filter(|(_, o)| !o.is_fixture) {
            for j in &o.joints {
                let id = mj::id(m, mujoco_rs::mujoco_c::mjtObj::mjOBJ_JOINT, j)?;
                // SAFETY: id is a valid joint; a free joint has 6 dofs from its dofadr.
                let (kind, adr) = unsafe { (*m.jnt_type.add(id), *m.jnt_dofadr.add(id) as usize) };
                if kind == mujoco_rs::mujoco_c::mjtJoint::mjJNT_FREE as i32 {
                    let v = unsafe { mj::view(d.qvel, adr, 3) };
                    let speed = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                    if speed > best.1 {
                        best = (name.clone(), speed);
                    }
                }
            }
        }
        Ok(best)
    }

    /// `[time, qpos(41), qvel(37)]`.
    pub fn state(&self) -> [f64; STATE_LEN] {
        let d = self.data.ffi();
        let mut s = [0.0; STATE_LEN];
        s[0] = d.time;
        // SAFETY: qpos/qvel have NQ/NV entries.
        unsafe {
            s[1..1 + NQ].copy_from_slice(mj::view(d.qpos, 0, NQ));
            s[1 + NQ..].copy_from_slice(mj::view(d.qvel, 0, NV));
        }
        s
    }

    /// The 9 controls applied in the last substep.
    pub fn ctrl(&self) -> [f64; 9] {
        let mut c = [0.0; 9];
        // SAFETY: nu = 9 in this scene (checked by the reference tests).
        unsafe { c.copy_from_slice(mj::view(self.data.ffi().ctrl, 0, 9)) };
        c
    }

    /// Control steps since the last reset.
    pub fn steps(&self) -> usize {
        self.steps
    }

    pub fn task_id(&self) -> usize {
        self.task_id
    }

    pub fn model(&self) -> &MjModel {
        self.data.model()
    }

    pub fn qpos(&self) -> &[f64] {
        mj::qpos(self.data.model().ffi(), self.data.ffi())
    }

    /// Makes the next [`World::step`] keep the configuration robosuite renders observations
    /// from (qpos at the start of substep 24, whose kinematics stand after that substep).
    pub fn capture_frame_state(&mut self) {
        self.capture = true;
    }

    /// Runs `f` on data whose kinematics are those of the last captured observation (if the
    /// last step captured one), then restores the current configuration.
    pub(crate) fn with_frame_kinematics<R>(
        &mut self,
        f: impl FnOnce(&mut MjData<Box<MjModel>>) -> R,
    ) -> R {
        let Some(snap) = self.frame_qpos.clone() else {
            return f(&mut self.data);
        };
        // SAFETY: qpos has NQ entries; model and data match.
        unsafe {
            let m: *const _ = self.data.model().ffi();
            let d = self.data.ffi_mut();
            let now = mj::view(d.qpos, 0, NQ).to_vec();
            std::ptr::copy_nonoverlapping(snap.as_ptr(), d.qpos, NQ);
            mj_kinematics(m, d);
            mj_camlight(m, d);
            let r = f(&mut self.data);
            let d = self.data.ffi_mut();
            std::ptr::copy_nonoverlapping(now.as_ptr(), d.qpos, NQ);
            mj_kinematics(m, d);
            mj_camlight(m, d);
            r
        }
    }

    /// World position of a body or site by name (current kinematics), if it exists.
    pub fn position(&self, name: &str) -> Option<[f64; 3]> {
        let m = self.data.model().ffi();
        let d = self.data.ffi();
        if let Ok(b) = mj::id(m, mujoco_rs::mujoco_c::mjtObj::mjOBJ_BODY, name) {
            return Some(mj::vec3(d.xpos, b));
        }
        mj::id(m, mujoco_rs::mujoco_c::mjtObj::mjOBJ_SITE, name)
            .ok()
            .map(|s| mj::vec3(d.site_xpos, s))
    }

    /// The configuration the last step captured for frames, if any.
    pub fn frame_qpos(&self) -> Option<&[f64]> {
        self.frame_qpos.as_deref()
    }

    pub(crate) fn model_site_alpha(&self, site: usize) -> f32 {
        // SAFETY: site ids come from this model; site_rgba has 4 floats per site.
        unsafe { *self.data.model().ffi().site_rgba.add(4 * site + 3) }
    }

    /// The replay row after a step that gave `out`.
    pub fn row(&self, out: &StepOutput) -> ReplayRow {
        ReplayRow {
            obs: out.obs,
            state: self.state().to_vec(),
            success: out.success,
        }
    }

    /// Render-only: robosuite hides sites by negative alpha.
    pub(crate) fn set_site_alpha(&mut self, site: usize, alpha: f32) {
        // SAFETY: as above; colours do not affect physics.
        unsafe { *self.data.model_mut().ffi_mut().site_rgba.add(4 * site + 3) = alpha }
    }
}
