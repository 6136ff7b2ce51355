//! LIBERO's success predicates (libero/envs/predicates, object_states/base_object_states.py),
//! compiled against model ids and evaluated on MuJoCo data as it stands.
//!
//! * `Open(region)`: the region's joint qpos < max(default_open_ranges) of its parent object.
//! * `TurnOn(obj)`: the object's joint qpos ≥ min(default_turnon_ranges).
//! * `On(A, B object)`: z_B ≤ z_A, contact(B, A) and ‖xy_A − xy_B‖ < 0.03 (root-body xpos).
//! * `On(A, site)`: d = site_xmat·(p_A − site_xpos); size_z − 0.005 < d_z < size_z + 0.10,
//!   |d_x| < size_x, |d_y| < size_y; plus contact(parent, A) when the site has a parent.
//! * `In(A, site)`: h = |site_xmat·size|; site − h − (0, 0, 0.01) < p_A < site + h, strictly.
//! * contact(X, Y): a contact pairs one of X's contact geoms with one of Y's, either order.

use mujoco_rs::mujoco_c::{mjData, mjModel, mjtObj};

use crate::error::{data_err, Result};
use crate::mj;
use crate::tasks::{Predicate, Task};

#[derive(Clone, Debug)]
struct GeomSet(Vec<bool>);

impl GeomSet {
    fn new(m: &mjModel, names: &[String]) -> Result<Self> {
        let mut s = vec![false; m.ngeom as usize];
        for n in names {
            s[mj::id(m, mjtObj::mjOBJ_GEOM, n)?] = true;
        }
        Ok(GeomSet(s))
    }
    fn has(&self, g: i32) -> bool {
        g >= 0 && self.0.get(g as usize).copied().unwrap_or(false)
    }
}

#[derive(Clone, Debug)]
enum Compiled {
    Open {
        qposadr: usize,
        below: f64,
    },
    TurnOn {
        qposadr: usize,
        at_least: f64,
    },
    OnObject {
        a: usize,
        b: usize,
        a_geoms: GeomSet,
        b_geoms: GeomSet,
    },
    OnSite {
        a: usize,
        site: usize,
        size: [f64; 3],
        contact: Option<(GeomSet, GeomSet)>,
    },
    InSite {
        a: usize,
        site: usize,
        size: [f64; 3],
    },
}

/// A task's goal (a conjunction), ready to evaluate.
#[derive(Clone, Debug)]
pub struct Goal {
    terms: Vec<Compiled>,
}

fn contact(m: &mjModel, d: &mjData, x: &GeomSet, y: &GeomSet) -> bool {
    let _ = m;
    // SAFETY: d.contact holds d.ncon valid entries.
    let cons = unsafe { mj::view(d.contact, 0, d.ncon.max(0) as usize) };
    cons.iter()
        .any(|c| (x.has(c.geom1) && y.has(c.geom2)) || (y.has(c.geom1) && x.has(c.geom2)))
}

fn matvec(r: &[f64; 9], v: [f64; 3]) -> [f64; 3] {
    std::array::from_fn(|i| r[3 * i] * v[0] + r[3 * i + 1] * v[1] + r[3 * i + 2] * v[2])
}

impl Goal {
    pub fn compile(m: &mjModel, task: &Task) -> Result<Goal> {
        Goal::compile_terms(m, task, &task.goal)
    }

    /// A conjunction of `terms` of `task` (its goal, or its BDDL `:init` conditions).
    pub fn compile_terms(m: &mjModel, task: &Task, terms: &[Predicate]) -> Result<Goal> {
        let what = |p: &Predicate| format!("task {} condition {p:?}", task.name);
        let object = |name: &str, p: &Predicate| {
            task.objects
                .get(name)
                .ok_or_else(|| data_err(what(p), format!("no object `{name}` in task.json")))
        };
        let root = |name: &str, p: &Predicate| -> Result<usize> {
            mj::id(m, mjtObj::mjOBJ_BODY, &object(name, p)?.root_body)
        };
        let geoms = |name: &str, p: &Predicate| -> Result<GeomSet> {
            GeomSet::new(m, &object(name, p)?.contact_geoms)
        };
        let qposadr = |joint: &str| -> Result<usize> {
            let j = mj::id(m, mjtObj::mjOBJ_JOINT, joint)?;
            // SAFETY: j is a valid joint id.
            Ok(unsafe { *m.jnt_qposadr.add(j) } as usize)
        };
        let mut compiled = Vec::new();
        for p in terms {
            compiled.push(match p {
                Predicate::Open { region } => {
                    let site = task
                        .sites
                        .get(region)
                        .ok_or_else(|| data_err(what(p), format!("no site `{region}`")))?;
                    let parent = site
                        .parent
                        .as_deref()
                        .ok_or_else(|| data_err(what(p), "region without a parent object"))?;
                    let art = object(parent, p)?.articulation.as_ref().ok_or_else(|| {
                        data_err(what(p), format!("`{parent}` is not articulated"))
                    })?;
                    let below = art
                        .default_open_ranges
                        .iter()
                        .cloned()
                        .fold(f64::NEG_INFINITY, f64::max);
                    let joint = site
                        .joints
                        .first()
                        .ok_or_else(|| data_err(what(p), "region has no joint"))?;
                    Compiled::Open {
                        qposadr: qposadr(joint)?,
                        below,
                    }
                }
                Predicate::TurnOn { object: o } => {
                    let spec = object(o, p)?;
                    let art = spec
                        .articulation
                        .as_ref()
                        .ok_or_else(|| data_err(what(p), format!("`{o}` is not articulated")))?;
                    let at_least = art
                        .default_turnon_ranges
                        .iter()
                        .cloned()
                        .fold(f64::INFINITY, f64::min);
                    let joint = spec
                        .joints
                        .first()
                        .ok_or_else(|| data_err(what(p), format!("`{o}` has no joint")))?;
                    Compiled::TurnOn {
                        qposadr: qposadr(joint)?,
                        at_least,
                    }
                }
                Predicate::On { a, b } if task.objects.contains_key(b) => Compiled::OnObject {
                    a: root(a, p)?,
                    b: root(b, p)?,
                    a_geoms: geoms(a, p)?,
                    b_geoms: geoms(b, p)?,
                },
                Predicate::On { a, b } => {
                    let site = task.sites.get(b).ok_or_else(|| {
                        data_err(what(p), format!("`{b}` is neither an object nor a site"))
                    })?;
                    let contact = match &site.parent {
                        Some(parent) => Some((geoms(parent, p)?, geoms(a, p)?)),
                        None => None,
                    };
                    Compiled::OnSite {
                        a: root(a, p)?,
                        site: mj::id(m, mjtObj::mjOBJ_SITE, b)?,
                        size: site.size,
                        contact,
                    }
                }
                Predicate::In { a, site: s } => {
                    let site = task
                        .sites
                        .get(s)
                        .ok_or_else(|| data_err(what(p), format!("no site `{s}`")))?;
                    Compiled::InSite {
                        a: root(a, p)?,
                        site: mj::id(m, mjtObj::mjOBJ_SITE, s)?,
                        size: site.size,
                    }
                }
            });
        }
        Ok(Goal { terms: compiled })
    }

    /// Evaluates the goal on `d` as it stands (LIBERO reads sim.data without a forward).
    pub fn holds(&self, m: &mjModel, d: &mjData) -> bool {
        let qpos = mj::qpos(m, d);
        self.terms.iter().all(|t| match t {
            Compiled::Open { qposadr, below } => qpos[*qposadr] < *below,
            Compiled::TurnOn { qposadr, at_least } => qpos[*qposadr] >= *at_least,
            Compiled::OnObject {
                a,
                b,
                a_geoms,
                b_geoms,
            } => {
                let (pa, pb) = (mj::vec3(d.xpos, *a), mj::vec3(d.xpos, *b));
                let dxy = ((pa[0] - pb[0]).powi(2) + (pa[1] - pb[1]).powi(2)).sqrt();
                pb[2] <= pa[2] && contact(m, d, b_geoms, a_geoms) && dxy < 0.03
            }
            Compiled::OnSite {
                a,
                site,
                size,
                contact: c,
            } => {
                let pa = mj::vec3(d.xpos, *a);
                let sp = mj::vec3(d.site_xpos, *site);
                let r = mj::mat3(d.site_xmat, *site);
                let dv = matvec(&r, [pa[0] - sp[0], pa[1] - sp[1], pa[2] - sp[2]]);
                let under = size[2] - 0.005 < dv[2]
                    && dv[2] < size[2] + 0.10
                    && dv[0].abs() < size[0]
                    && dv[1].abs() < size[1];
                under
                    && c.as_ref()
                        .is_none_or(|(parent, obj)| contact(m, d, parent, obj))
            }
            Compiled::InSite { a, site, size } => {
                let pa = mj::vec3(d.xpos, *a);
                let sp = mj::vec3(d.site_xpos, *site);
                let r = mj::mat3(d.site_xmat, *site);
                let h = matvec(&r, *size).map(f64::abs);
                (0..3).all(|i| {
                    let lo = sp[i] - h[i] - if i == 2 { 0.01 } else { 0.0 };
                    lo < pa[i] && pa[i] < sp[i] + h[i]
                })
            }
        })
    }
}
