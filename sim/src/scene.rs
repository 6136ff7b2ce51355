//! The LIBERO-Goal scene: the vendored MJCF compiled once per process against an assets folder,
//! plus the 10 tasks, the openpi fixture poses and the controller's reset-pose snapshot.

use std::path::{Path, PathBuf};

use mujoco_rs::mujoco_c::{mj_forward, mjtObj};
use mujoco_rs::prelude::{MjData, MjModel};

use crate::controller::{read_arm_state, ArmIds, ArmState, Scratch};
use crate::error::{data_err, Error, Result};
use crate::mj;
use crate::tasks::{self, FixturePoses, Task, MODEL_XML, STATE_LEN};

/// Environment variable naming the LIBERO asset folder (the one holding `libero/` and
/// `robosuite/`).
pub const ASSETS_ENV: &str = "PARAVLA_LIBERO_ASSETS";

/// Where assets are looked for: `$PARAVLA_LIBERO_ASSETS`, else `third_party/libero-assets`
/// (what `scripts/setup_libero_assets.sh` fills) under the current directory.
pub fn default_assets_dir() -> PathBuf {
    std::env::var_os(ASSETS_ENV)
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("third_party/libero-assets"))
}

/// Asset files the scene references (`assets/...` paths of model.xml).
pub fn referenced_assets() -> Vec<String> {
    let mut out = Vec::new();
    for part in MODEL_XML.split("file=\"").skip(1) {
        if let Some(end) = part.find('"') {
            out.push(part[..end].to_string());
        }
    }
    out.sort();
    out.dedup();
    out
}

/// Where an episode starts: its task, init state and fixture poses ([`Scene::episode_start`]).
#[derive(Clone, Copy, Debug)]
pub struct EpisodeStart<'a> {
    pub task: &'a Task,
    pub state: &'a [f64; STATE_LEN],
    pub fixtures: &'a FixturePoses,
}

pub struct Scene {
    pub(crate) model: MjModel,
    pub tasks: Vec<Task>,
    pub fixtures: Vec<FixturePoses>,
    pub(crate) arm: ArmIds,
    pub(crate) hand_body: usize,
    pub(crate) finger_qpos: [usize; 2],
    pub(crate) fixture_bodies: Vec<(String, usize)>,
    /// The controller's cached state when robosuite creates it at reset (arm at init_qpos).
    pub(crate) reset_pose: ArmState,
    pub assets: PathBuf,
}

impl Scene {
    /// Compiles the scene with meshes and textures from `assets` (2-3 s: mesh processing).
    pub fn load(assets: &Path) -> Result<Scene> {
        let abs = assets.canonicalize().map_err(|e| {
            Error::Assets(format!("{}: {e}; set {ASSETS_ENV} to the LIBERO asset folder or run scripts/setup_libero_assets.sh", assets.display()))
        })?;
        for f in referenced_assets() {
            let rel = f.strip_prefix("assets/").unwrap_or(&f);
            if !abs.join(rel).is_file() {
                return Err(Error::Assets(format!(
                    "{} is missing (referenced by model.xml as {f})",
                    abs.join(rel).display()
                )));
            }
        }
        let xml = MODEL_XML.replace("file=\"assets/", &format!("file=\"{}/", abs.display()));
        let model = MjModel::from_xml_string(&xml)
            .map_err(|e| Error::MuJoCo(format!("compiling model.xml: {e}")))?;
        let tasks = tasks::tasks()?;
        let fixtures = tasks::fixture_episodes()?;
        let m = model.ffi();
        let robot = &tasks[0].robot;
        let joint = |n: &str| mj::id(m, mjtObj::mjOBJ_JOINT, n);
        let arm_names = [
            "robot0_joint1",
            "robot0_joint2",
            "robot0_joint3",
            "robot0_joint4",
            "robot0_joint5",
            "robot0_joint6",
            "robot0_joint7",
        ];
        let mut arm_qpos = [0; 7];
        let mut arm_dof = [0; 7];
        for (i, n) in arm_names.iter().enumerate() {
            let j = joint(n)?;
            // SAFETY: j is a valid joint id of m.
            unsafe {
                arm_qpos[i] = *m.jnt_qposadr.add(j) as usize;
                arm_dof[i] = *m.jnt_dofadr.add(j) as usize;
            }
        }
        let mut finger_qpos = [0; 2];
        for (i, n) in ["gripper0_finger_joint1", "gripper0_finger_joint2"]
            .iter()
            .enumerate()
        {
            // SAFETY: as above.
            finger_qpos[i] = unsafe { *m.jnt_qposadr.add(joint(n)?) } as usize;
        }
        let act = |n: &String| mj::id(m, mjtObj::mjOBJ_ACTUATOR, n);
        let arm = ArmIds {
            eef_site: mj::id(m, mjtObj::mjOBJ_SITE, &robot.eef_site)?,
            arm_qpos,
            arm_dof,
            arm_actuators: std::array::from_fn(|i| {
                act(&robot.arm_actuators[i]).unwrap_or(usize::MAX)
            }),
            gripper_actuators: std::array::from_fn(|i| {
                act(&robot.gripper_actuators[i]).unwrap_or(usize::MAX)
            }),
        };
        if arm.arm_actuators.contains(&usize::MAX) || arm.gripper_actuators.contains(&usize::MAX) {
            return Err(Error::MuJoCo(
                "an actuator named in task.json is not in the model".into(),
            ));
        }
        let hand_body = mj::id(m, mjtObj::mjOBJ_BODY, "robot0_right_hand")?;
        let fixture_bodies = fixtures[0]
            .keys()
            .map(|b| Ok((b.clone(), mj::id(m, mjtObj::mjOBJ_BODY, b)?)))
            .collect::<Result<Vec<_>>>()?;

        // robosuite's reset: arm at init_qpos, fingers at the gripper's init, qvel 0, forward.
        let mut data = MjData::new(&model);
        // SAFETY: indices come from the model's joint tables.
        unsafe {
            let d = data.ffi_mut();
            for i in 0..7 {
                *d.qpos.add(arm_qpos[i]) = robot.init_qpos[i];
            }
            for i in 0..2 {
                *d.qpos.add(finger_qpos[i]) = robot.gripper_init_qpos[i];
            }
            mj_forward(m, d);
        }
        let reset_pose = read_arm_state(m, data.ffi(), &arm, &mut Scratch::new(m.nv as usize));
        drop(data);
        Ok(Scene {
            model,
            tasks,
            fixtures,
            arm,
            hand_body,
            finger_qpos,
            fixture_bodies,
            reset_pose,
            assets: abs,
        })
    }

    /// [`Scene::load`] from [`default_assets_dir`].
    pub fn load_default() -> Result<Scene> {
        Scene::load(&default_assets_dir())
    }

    pub fn task(&self, key: &str) -> Result<&Task> {
        tasks::find_task(&self.tasks, key)
    }

    /// The start of a LIBERO episode: task `task_id`, row `init_state` of its init states and the
    /// openpi fixture poses of episode `fixture_episode`, each checked against its range.
    pub fn episode_start(
        &self,
        task_id: usize,
        init_state: usize,
        fixture_episode: usize,
    ) -> Result<EpisodeStart<'_>> {
        let task = self
            .tasks
            .get(task_id)
            .ok_or_else(|| Error::UnknownTask(task_id.to_string()))?;
        let state = task.init_states.get(init_state).ok_or_else(|| {
            data_err(
                format!("task {task_id}"),
                format!(
                    "init state {init_state} is out of range (0..{})",
                    task.init_states.len()
                ),
            )
        })?;
        let fixtures = self.fixtures.get(fixture_episode).ok_or_else(|| {
            data_err(
                "fixture poses",
                format!(
                    "fixture episode {fixture_episode} is out of range (0..{})",
                    self.fixtures.len()
                ),
            )
        })?;
        Ok(EpisodeStart {
            task,
            state,
            fixtures,
        })
    }

    pub fn nq(&self) -> usize {
        self.model.ffi().nq as usize
    }
}
