//! robosuite 1.4.1's OSC_POSE controller with LIBERO's parameters, and the Panda gripper ramp,
//! reproducing every behaviour docs/sim.md lists ("A control step"):
//!
//! * the controller caches the arm state at `update()` and refreshes it only when `new_update`
//!   is set, which `run_controller` sets at its end; it is created at the reset pose
//!   (`init_qpos`), and `set_init_state` moves the arm without telling it, so the first substep of
//!   the first step still uses the reset pose (stale state);
//! * the orientation goal is replaced only when a rotation component exceeds 1e-8
//!   (`np.isclose(delta[3:], 0).all()`);
//! * gravity compensation (`qfrc_bias`) is read live, not cached;
//! * the gripper command moves ±0.01 per substep toward `sign(g)`.
//!
//!   τ = Jᵀ [Λpos F ; Λori T] + qfrc_bias + Nᵀ M (kp_n (q₀ − q) − kd_n q̇),
//!   Λ = pinv(J M⁻¹ Jᵀ) (also for the position and orientation rows), N = I − M⁻¹ Jᵀ Λ J.

use mujoco_rs::mujoco_c::{mjData, mjModel, mj_fullM, mj_jacSite};
use nalgebra::{Matrix3, SMatrix, SVector, Vector3};

use crate::mj;
use crate::tasks::{ControllerSpec, RobotSpec};

type Mat67 = SMatrix<f64, 6, 7>;
type Mat37 = SMatrix<f64, 3, 7>;
type Mat7 = SMatrix<f64, 7, 7>;
type Vec7 = SVector<f64, 7>;

/// Model indices the controller reads and writes.
#[derive(Clone, Debug)]
pub struct ArmIds {
    pub eef_site: usize,
    /// qpos / dof addresses of the 7 arm joints (the Panda's are 0..7 in this scene).
    pub arm_qpos: [usize; 7],
    pub arm_dof: [usize; 7],
    pub arm_actuators: [usize; 7],
    pub gripper_actuators: [usize; 2],
}

/// What robosuite's `Controller.update()` caches.
#[derive(Clone, Debug)]
pub struct ArmState {
    pub ee_pos: Vector3<f64>,
    pub ee_ori: Matrix3<f64>,
    pub ee_pos_vel: Vector3<f64>,
    pub ee_ori_vel: Vector3<f64>,
    pub q: Vec7,
    pub qd: Vec7,
    pub j_pos: Mat37,
    pub j_ori: Mat37,
    pub mass: Mat7,
}

/// Scratch buffers for Jacobians and the full mass matrix (no allocation per substep).
#[derive(Clone)]
pub struct Scratch {
    jacp: Vec<f64>,
    jacr: Vec<f64>,
    full_m: Vec<f64>,
}

impl Scratch {
    pub fn new(nv: usize) -> Self {
        Scratch {
            jacp: vec![0.0; 3 * nv],
            jacr: vec![0.0; 3 * nv],
            full_m: vec![0.0; nv * nv],
        }
    }
}

/// Reads the arm state from data whose kinematics are current (after mj_forward).
pub fn read_arm_state(m: &mjModel, d: &mjData, ids: &ArmIds, s: &mut Scratch) -> ArmState {
    let nv = m.nv as usize;
    // SAFETY: buffers are sized 3·nv and nv²; the site id is valid for this model.
    unsafe {
        mj_jacSite(
            m,
            d,
            s.jacp.as_mut_ptr(),
            s.jacr.as_mut_ptr(),
            ids.eef_site as i32,
        );
        mj_fullM(m, d, s.full_m.as_mut_ptr());
    }
    let qvel = unsafe { mj::view(d.qvel, 0, nv) };
    let qpos = unsafe { mj::view(d.qpos, 0, m.nq as usize) };
    // robosuite: site velocity = jac @ qvel over all dofs
    let dot = |jac: &[f64], r: usize| (0..nv).fold(0.0, |acc, c| acc + jac[r * nv + c] * qvel[c]);
    let ee_pos_vel = Vector3::new(dot(&s.jacp, 0), dot(&s.jacp, 1), dot(&s.jacp, 2));
    let ee_ori_vel = Vector3::new(dot(&s.jacr, 0), dot(&s.jacr, 1), dot(&s.jacr, 2));
    let j_pos = Mat37::from_fn(|r, c| s.jacp[r * nv + ids.arm_dof[c]]);
    let j_ori = Mat37::from_fn(|r, c| s.jacr[r * nv + ids.arm_dof[c]]);
    let mass = Mat7::from_fn(|r, c| s.full_m[ids.arm_dof[r] * nv + ids.arm_dof[c]]);
    let p = mj::vec3(d.site_xpos, ids.eef_site);
    let o = mj::mat3(d.site_xmat, ids.eef_site);
    ArmState {
        ee_pos: Vector3::from(p),
        ee_ori: Matrix3::from_row_slice(&o),
        ee_pos_vel,
        ee_ori_vel,
        q: Vec7::from_fn(|i, _| qpos[ids.arm_qpos[i]]),
        qd: Vec7::from_fn(|i, _| qvel[ids.arm_dof[i]]),
        j_pos,
        j_ori,
        mass,
    }
}

/// robosuite `transform_utils.axisangle2quat` (x, y, z, w).
fn axisangle2quat(v: &Vector3<f64>) -> [f64; 4] {
    let angle = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    if angle == 0.0 {
        return [0.0, 0.0, 0.0, 1.0];
    }
    let axis = v / angle;
    let s = (angle / 2.0).sin();
    [axis[0] * s, axis[1] * s, axis[2] * s, (angle / 2.0).cos()]
}

/// robosuite `transform_utils.quat2mat` (x, y, z, w) in float64. Some robosuite versions cast
/// the quaternion to float32 here; the MuJoCo 3.17 reference trajectories match float64 (task 0:
/// 1.4e-7 against 2.9e-7, task 3: 6e-6 against 8e-5), so float64 it is.
fn quat2mat(q_xyzw: [f64; 4]) -> Matrix3<f64> {
    let mut q = [q_xyzw[3], q_xyzw[0], q_xyzw[1], q_xyzw[2]];
    let n = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3];
    if n < f64::EPSILON * 4.0 {
        return Matrix3::identity();
    }
    let s = (2.0 / n).sqrt();
    for v in q.iter_mut() {
        *v *= s;
    }
    let o = |i: usize, j: usize| q[i] * q[j];
    Matrix3::new(
        1.0 - o(2, 2) - o(3, 3),
        o(1, 2) - o(3, 0),
        o(1, 3) + o(2, 0),
        o(1, 2) + o(3, 0),
        1.0 - o(1, 1) - o(3, 3),
        o(2, 3) - o(1, 0),
        o(1, 3) - o(2, 0),
        o(2, 3) + o(1, 0),
        1.0 - o(1, 1) - o(2, 2),
    )
}

/// robosuite `control_utils.orientation_error`: 0.5 Σ_i c[:, i] × d[:, i].
pub fn orientation_error(desired: &Matrix3<f64>, current: &Matrix3<f64>) -> Vector3<f64> {
    let c = |m: &Matrix3<f64>, i: usize| Vector3::new(m[(0, i)], m[(1, i)], m[(2, i)]);
    let e = c(current, 0).cross(&c(desired, 0))
        + c(current, 1).cross(&c(desired, 1))
        + c(current, 2).cross(&c(desired, 2));
    e * 0.5
}

/// NumPy's `pinv` (rcond 1e-15 relative to the largest singular value).
fn pinv3(a: &Matrix3<f64>) -> Matrix3<f64> {
    let svd = a.svd(true, true);
    let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
    let smax = svd.singular_values.max();
    let mut s_inv = Matrix3::zeros();
    for i in 0..3 {
        let s = svd.singular_values[i];
        if s > 1e-15 * smax {
            s_inv[(i, i)] = 1.0 / s;
        }
    }
    vt.transpose() * s_inv * u.transpose()
}

fn pinv6(a: &SMatrix<f64, 6, 6>) -> SMatrix<f64, 6, 6> {
    let svd = a.svd(true, true);
    let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
    let smax = svd.singular_values.max();
    let mut s_inv = SMatrix::<f64, 6, 6>::zeros();
    for i in 0..6 {
        let s = svd.singular_values[i];
        if s > 1e-15 * smax {
            s_inv[(i, i)] = 1.0 / s;
        }
    }
    vt.transpose() * s_inv * u.transpose()
}

/// OSC_POSE plus the gripper, one instance per episode (robosuite builds a fresh controller at
/// every reset).
#[derive(Clone, Debug)]
pub struct OscController {
    kp: [f64; 6],
    kd: [f64; 6],
    action_scale: [f64; 6],
    action_in: [f64; 6],
    action_out: [f64; 6],
    input_min: [f64; 6],
    input_max: [f64; 6],
    null_kp: f64,
    null_kd: f64,
    init_q: Vec7,
    torque_lo: [f64; 7],
    torque_hi: [f64; 7],
    grip_lo: [f64; 2],
    grip_hi: [f64; 2],
    grip_speed: f64,
    goal_pos: Vector3<f64>,
    goal_ori: Matrix3<f64>,
    state: ArmState,
    new_update: bool,
    grip: [f64; 2],
}

impl OscController {
    /// A controller as robosuite creates it at reset: state read at the reset pose, goal = that
    /// pose, `new_update` false, gripper command 0.
    pub fn new(
        c: &ControllerSpec,
        r: &RobotSpec,
        m: &mjModel,
        ids: &ArmIds,
        reset_pose: &ArmState,
    ) -> Self {
        let kp = c.kp;
        let kd = kp.map(|k| 2.0 * k.sqrt());
        let mut action_scale = [0.0; 6];
        let mut action_in = [0.0; 6];
        let mut action_out = [0.0; 6];
        for i in 0..6 {
            action_scale[i] =
                (c.output_max[i] - c.output_min[i]).abs() / (c.input_max[i] - c.input_min[i]).abs();
            action_out[i] = (c.output_max[i] + c.output_min[i]) / 2.0;
            action_in[i] = (c.input_max[i] + c.input_min[i]) / 2.0;
        }
        // SAFETY: actuator ids come from this model.
        let range = |a: usize| unsafe {
            (
                *m.actuator_ctrlrange.add(2 * a),
                *m.actuator_ctrlrange.add(2 * a + 1),
            )
        };
        let mut torque_lo = [0.0; 7];
        let mut torque_hi = [0.0; 7];
        for (i, &a) in ids.arm_actuators.iter().enumerate() {
            (torque_lo[i], torque_hi[i]) = range(a);
        }
        let mut grip_lo = [0.0; 2];
        let mut grip_hi = [0.0; 2];
        for (i, &a) in ids.gripper_actuators.iter().enumerate() {
            (grip_lo[i], grip_hi[i]) = range(a);
        }
        OscController {
            kp,
            kd,
            action_scale,
            action_in,
            action_out,
            input_min: c.input_min,
            input_max: c.input_max,
            null_kp: c.nullspace_joint_kp,
            null_kd: c.nullspace_joint_kp.sqrt() * 2.0,
            init_q: Vec7::from_column_slice(&r.init_qpos),
            torque_lo,
            torque_hi,
            grip_lo,
            grip_hi,
            grip_speed: r.gripper_speed,
            goal_pos: reset_pose.ee_pos,
            goal_ori: reset_pose.ee_ori,
            state: reset_pose.clone(),
            new_update: false,
            grip: [0.0, 0.0],
        }
    }

    fn update(&mut self, m: &mjModel, d: &mjData, ids: &ArmIds, s: &mut Scratch) {
        if self.new_update {
            self.state = read_arm_state(m, d, ids, s);
            self.new_update = false;
        }
    }

    /// The policy step: new position goal, and a new orientation goal if the action rotates.
    pub fn set_goal(
        &mut self,
        m: &mjModel,
        d: &mjData,
        ids: &ArmIds,
        s: &mut Scratch,
        action: &[f64],
    ) {
        self.update(m, d, ids, s);
        let mut delta = [0.0; 6];
        for i in 0..6 {
            let a = action[i].clamp(self.input_min[i], self.input_max[i]);
            delta[i] = (a - self.action_in[i]) * self.action_scale[i] + self.action_out[i];
        }
        let rot = Vector3::new(delta[3], delta[4], delta[5]);
        if rot.iter().any(|v| v.abs() > 1e-8) {
            self.goal_ori = quat2mat(axisangle2quat(&rot)) * self.state.ee_ori;
        }
        self.goal_pos = self.state.ee_pos + Vector3::new(delta[0], delta[1], delta[2]);
    }

    /// Arm torques for this substep, clipped to the actuators' range (`run_controller`).
    pub fn torques(&mut self, m: &mjModel, d: &mjData, ids: &ArmIds, s: &mut Scratch) -> [f64; 7] {
        self.update(m, d, ids, s);
        let st = &self.state;
        let kp = Vector3::new(self.kp[0], self.kp[1], self.kp[2]);
        let kd = Vector3::new(self.kd[0], self.kd[1], self.kd[2]);
        let kpr = Vector3::new(self.kp[3], self.kp[4], self.kp[5]);
        let kdr = Vector3::new(self.kd[3], self.kd[4], self.kd[5]);
        let force =
            (self.goal_pos - st.ee_pos).component_mul(&kp) + (-st.ee_pos_vel).component_mul(&kd);
        let torque = orientation_error(&self.goal_ori, &st.ee_ori).component_mul(&kpr)
            + (-st.ee_ori_vel).component_mul(&kdr);

        let m_inv = st
            .mass
            .try_inverse()
            .expect("arm mass matrix is invertible");
        let mut j_full = Mat67::zeros();
        j_full.fixed_view_mut::<3, 7>(0, 0).copy_from(&st.j_pos);
        j_full.fixed_view_mut::<3, 7>(3, 0).copy_from(&st.j_ori);
        let lambda_full = pinv6(&(j_full * m_inv * j_full.transpose()));
        let lambda_pos = pinv3(&(st.j_pos * m_inv * st.j_pos.transpose()));
        let lambda_ori = pinv3(&(st.j_ori * m_inv * st.j_ori.transpose()));
        let j_bar = m_inv * j_full.transpose() * lambda_full;
        let nullspace = Mat7::identity() - j_bar * j_full;

        let f = lambda_pos * force;
        let t = lambda_ori * torque;
        let wrench = SVector::<f64, 6>::new(f[0], f[1], f[2], t[0], t[1], t[2]);
        // SAFETY: dof ids belong to this model.
        let bias = Vec7::from_fn(|i, _| unsafe { *d.qfrc_bias.add(ids.arm_dof[i]) });
        let mut tau = j_full.transpose() * wrench + bias;
        let pose_torques = st.mass * ((self.init_q - st.q) * self.null_kp - st.qd * self.null_kd);
        tau += nullspace.transpose() * pose_torques;
        self.new_update = true;
        std::array::from_fn(|i| tau[i].clamp(self.torque_lo[i], self.torque_hi[i]))
    }

    /// Finger position targets for this substep: the command ramps ±speed toward sign(g).
    pub fn gripper(&mut self, g: f64) -> [f64; 2] {
        let sign = if g > 0.0 {
            1.0
        } else if g < 0.0 {
            -1.0
        } else {
            0.0
        };
        let dir = [-1.0, 1.0];
        std::array::from_fn(|i| {
            self.grip[i] = (self.grip[i] + dir[i] * self.grip_speed * sign).clamp(-1.0, 1.0);
            let bias = 0.5 * (self.grip_hi[i] + self.grip_lo[i]);
            let weight = 0.5 * (self.grip_hi[i] - self.grip_lo[i]);
            bias + weight * self.grip[i]
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quat2mat_is_a_rotation_and_orientation_error_inverts_it() {
        let v = Vector3::new(0.1, -0.2, 0.3);
        let r = quat2mat(axisangle2quat(&v));
        assert!(((r * r.transpose()) - Matrix3::identity()).abs().max() < 1e-6);
        // orientation_error(R·C, C) recovers the rotation vector for small angles
        let c = Matrix3::identity();
        let e = orientation_error(&(r * c), &c);
        assert!((e - v).abs().max() < 0.01, "{e}");
        assert_eq!(
            quat2mat(axisangle2quat(&Vector3::zeros())),
            Matrix3::identity()
        );
        // agrees with Rodrigues' formula
        let rod = nalgebra::Rotation3::from_scaled_axis(v).into_inner();
        assert!((r - rod).abs().max() < 1e-15);
    }
}
