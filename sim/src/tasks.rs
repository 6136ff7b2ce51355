//! The 10 LIBERO-Goal tasks: goal predicates, objects, sites, init states and per-episode fixture
//! poses, parsed from the vendored task files (data/libero_goal).

use std::collections::{BTreeMap, HashMap};

use serde::Deserialize;

use crate::error::{data_err, Error, Result};

/// The vendored task files in LIBERO-Goal's official order (benchmark `task_orders[0]`), folders
/// `<id>_<name>`.
macro_rules! task_files {
    ($($dir:literal),*) => {
        const TASK_DIRS: [&str; 10] = [$($dir),*];
        const TASK_FILES: [(&str, &str); 10] = [$((
            include_str!(concat!("../data/libero_goal/tasks/", $dir, "/task.json")),
            include_str!(concat!("../data/libero_goal/tasks/", $dir, "/init_states.json")),
        )),*];
    };
}

task_files!(
    "0_open_the_middle_drawer_of_the_cabinet",
    "1_put_the_bowl_on_the_stove",
    "2_put_the_wine_bottle_on_top_of_the_cabinet",
    "3_open_the_top_drawer_and_put_the_bowl_inside",
    "4_put_the_bowl_on_top_of_the_cabinet",
    "5_push_the_plate_to_the_front_of_the_stove",
    "6_put_the_cream_cheese_in_the_bowl",
    "7_turn_on_the_stove",
    "8_put_the_bowl_on_the_plate",
    "9_put_the_wine_bottle_on_the_rack"
);

pub(crate) const MODEL_XML: &str = include_str!("../data/libero_goal/model.xml");
const FIXTURE_POSES: &str = include_str!("../data/libero_goal/fixture_poses_openpi_seed7.json");

/// A state row: `[time, qpos(41), qvel(37)]` (robosuite `MjSimState.flatten()`).
pub const STATE_LEN: usize = 79;
pub const NQ: usize = 41;
pub const NV: usize = 37;

#[derive(Clone, Debug, Deserialize)]
pub struct ObjectSpec {
    pub root_body: String,
    pub is_fixture: bool,
    pub joints: Vec<String>,
    pub contact_geoms: Vec<String>,
    pub articulation: Option<Articulation>,
}

#[derive(Clone, Debug, Deserialize)]
pub struct Articulation {
    #[serde(default)]
    pub default_open_ranges: Vec<f64>,
    #[serde(default)]
    pub default_close_ranges: Vec<f64>,
    #[serde(default)]
    pub default_turnon_ranges: Vec<f64>,
    #[serde(default)]
    pub default_turnoff_ranges: Vec<f64>,
}

#[derive(Clone, Debug, Deserialize)]
pub struct SiteSpec {
    pub kind: String,
    pub parent: Option<String>,
    pub size: [f64; 3],
    pub joints: Vec<String>,
}

#[derive(Clone, Debug, Deserialize)]
pub struct RobotSpec {
    pub init_qpos: [f64; 7],
    pub gripper_init_qpos: [f64; 2],
    pub arm_joints: Vec<String>,
    pub gripper_joints: Vec<String>,
    pub eef_site: String,
    pub arm_actuators: Vec<String>,
    pub gripper_actuators: Vec<String>,
    pub gripper_speed: f64,
}

#[derive(Clone, Debug, Deserialize)]
pub struct ControllerSpec {
    pub kp: [f64; 6],
    pub output_max: [f64; 6],
    pub output_min: [f64; 6],
    pub input_max: [f64; 6],
    pub input_min: [f64; 6],
    pub nullspace_joint_kp: f64,
    pub substeps_per_action: usize,
}

/// A BDDL region: the object or fixture it belongs to (`target`), its placement ranges
/// `[x_min, y_min, x_max, y_max]` (in the target's frame; the table's is the world's in x, y)
/// and its yaw range.
#[derive(Clone, Debug, Deserialize)]
pub struct Region {
    pub target: String,
    pub ranges: Vec<[f64; 4]>,
    pub yaw_rotation: [f64; 2],
}

#[derive(Deserialize)]
struct TaskJson {
    task_id: usize,
    name: String,
    language: String,
    goal_state: Vec<Vec<String>>,
    initial_state: Vec<Vec<String>>,
    regions: BTreeMap<String, Region>,
    objects: BTreeMap<String, ObjectSpec>,
    sites: BTreeMap<String, SiteSpec>,
    robot: RobotSpec,
    controller: ControllerSpec,
    files: BTreeMap<String, String>,
}

#[derive(Deserialize)]
struct InitStatesJson {
    states: Vec<Vec<f64>>,
}

/// One goal predicate of LIBERO's BDDL goal (all libero_goal goals have exactly one).
#[derive(Clone, Debug, PartialEq)]
pub enum Predicate {
    /// `(Open region)`: the region's articulated joint below max(default_open_ranges).
    Open { region: String },
    /// `(TurnOn object)`: the object's joint at least min(default_turnon_ranges).
    TurnOn { object: String },
    /// `(On a b)`: b an object or a site.
    On { a: String, b: String },
    /// `(In a site)`.
    In { a: String, site: String },
}

/// A LIBERO-Goal task.
#[derive(Clone, Debug)]
pub struct Task {
    pub id: usize,
    pub name: String,
    pub language: String,
    pub goal: Vec<Predicate>,
    /// The BDDL `:init` conditions (where each object and fixture starts).
    pub init: Vec<Predicate>,
    pub regions: BTreeMap<String, Region>,
    pub objects: BTreeMap<String, ObjectSpec>,
    pub sites: BTreeMap<String, SiteSpec>,
    pub robot: RobotSpec,
    pub controller: ControllerSpec,
    /// Asset file (relative to the assets root's parent, `assets/...`) → sha256.
    pub asset_sha256: BTreeMap<String, String>,
    /// The 50 init states, rows of [`STATE_LEN`].
    pub init_states: Vec<[f64; STATE_LEN]>,
}

/// Pose of one fixture body (model.body_pos / body_quat, quaternion w,x,y,z).
#[derive(Clone, Copy, Debug, Deserialize, serde::Serialize, PartialEq)]
pub struct BodyPose {
    pub pos: [f64; 3],
    pub quat_wxyz: [f64; 4],
}

/// Fixture poses of one episode: body name → pose.
pub type FixturePoses = BTreeMap<String, BodyPose>;

#[derive(Deserialize)]
struct FixtureJson {
    episodes: Vec<HashMap<String, BodyPose>>,
}

fn parse_predicate(task: &str, term: &[String]) -> Result<Predicate> {
    let what = || format!("task {task}: goal term {term:?}");
    match term {
        [p, region] if p == "open" => Ok(Predicate::Open {
            region: region.clone(),
        }),
        [p, object] if p == "turnon" => Ok(Predicate::TurnOn {
            object: object.clone(),
        }),
        [p, a, b] if p == "on" => Ok(Predicate::On {
            a: a.clone(),
            b: b.clone(),
        }),
        [p, a, s] if p == "in" => Ok(Predicate::In {
            a: a.clone(),
            site: s.clone(),
        }),
        _ => Err(data_err(
            what(),
            "unsupported predicate (open, turnon, on, in)",
        )),
    }
}

impl Task {
    fn parse(dir: &str, task_json: &str, init_json: &str) -> Result<Task> {
        let t: TaskJson =
            serde_json::from_str(task_json).map_err(|e| data_err(format!("{dir}/task.json"), e))?;
        let inits: InitStatesJson = serde_json::from_str(init_json)
            .map_err(|e| data_err(format!("{dir}/init_states.json"), e))?;
        let init_states = inits
            .states
            .iter()
            .enumerate()
            .map(|(i, r)| {
                <[f64; STATE_LEN]>::try_from(r.as_slice()).map_err(|_| {
                    data_err(
                        format!("{dir}/init_states.json"),
                        format!("row {i} has {} values, not {STATE_LEN}", r.len()),
                    )
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let goal = t
            .goal_state
            .iter()
            .map(|g| parse_predicate(&t.name, g))
            .collect::<Result<Vec<_>>>()?;
        let init = t
            .initial_state
            .iter()
            .map(|g| parse_predicate(&t.name, g))
            .collect::<Result<Vec<_>>>()?;
        Ok(Task {
            id: t.task_id,
            name: t.name,
            language: t.language,
            goal,
            init,
            regions: t.regions,
            objects: t.objects,
            sites: t.sites,
            robot: t.robot,
            controller: t.controller,
            asset_sha256: t.files,
            init_states,
        })
    }
}

/// All 10 tasks in LIBERO-Goal's official order.
pub fn tasks() -> Result<Vec<Task>> {
    TASK_DIRS
        .iter()
        .zip(TASK_FILES.iter())
        .map(|(d, (t, i))| Task::parse(d, t, i))
        .collect()
}

/// A task by id (`"3"`) or name (`put_the_bowl_on_the_stove` or its words with spaces).
pub fn find_task<'a>(tasks: &'a [Task], key: &str) -> Result<&'a Task> {
    let k = key.trim().replace(' ', "_");
    if let Ok(id) = k.parse::<usize>() {
        return tasks
            .iter()
            .find(|t| t.id == id)
            .ok_or_else(|| Error::UnknownTask(key.to_string()));
    }
    tasks
        .iter()
        .find(|t| t.name == k)
        .ok_or_else(|| Error::UnknownTask(key.to_string()))
}

/// Fixture poses of the 50 openpi episodes.
pub fn fixture_episodes() -> Result<Vec<FixturePoses>> {
    let f: FixtureJson = serde_json::from_str(FIXTURE_POSES)
        .map_err(|e| data_err("fixture_poses_openpi_seed7.json", e))?;
    Ok(f.episodes
        .into_iter()
        .map(|e| e.into_iter().collect())
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vendored_tasks_parse() {
        let ts = tasks().unwrap();
        assert_eq!(ts.len(), 10);
        for (i, t) in ts.iter().enumerate() {
            assert_eq!(t.id, i);
            assert_eq!(t.init_states.len(), 50);
            assert_eq!(t.goal.len(), 1);
            assert_eq!(t.language, t.name.replace('_', " "));
        }
        assert_eq!(
            ts[0].goal[0],
            Predicate::Open {
                region: "wooden_cabinet_1_middle_region".into()
            }
        );
        assert_eq!(
            ts[7].goal[0],
            Predicate::TurnOn {
                object: "flat_stove_1".into()
            }
        );
        assert_eq!(find_task(&ts, "put the bowl on the plate").unwrap().id, 8);
        assert_eq!(
            find_task(&ts, "9").unwrap().name,
            "put_the_wine_bottle_on_the_rack"
        );
        assert!(find_task(&ts, "10")
            .unwrap_err()
            .to_string()
            .contains("unknown task `10`"));
        let fx = fixture_episodes().unwrap();
        assert_eq!(fx.len(), 50);
        assert_eq!(fx[0].len(), 3);
    }
}
