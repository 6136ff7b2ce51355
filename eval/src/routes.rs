//! Route conflict (the seed's diagnostic for policies with two language routes, docs/probes.md):
//! the native route (the VLM's own language input) and the text route (a frozen text encoder's
//! grounding) are given different instructions, and closed-loop success says which one controls
//! the arm. Conditions `NATIVE/TEXT`:
//!
//! - `c`: the episode's own instruction (for LIBERO-Para, its paraphrase);
//! - `w`: a wrong one: the instruction of another task's episode of the same rewrite type
//!   (`axis`: act, obj, comp; canonical for LIBERO-Goal), the next task cyclically that the set
//!   has in that type;
//! - `neutral` (native only): the policy's neutral prompt ("perform the task.");
//! - `off` (text only): the grounding switched off (h~ = h).
//!
//! The seed's five: c/c, w/c, c/w, w/w, neutral/off. A GSR policy's own behaviour is
//! neutral/c; a Native+T5 policy's is c/c.

use std::collections::{BTreeMap, HashMap};

use policy::{Action, Observation, Policy, PolicyError};

use crate::episodes::Episode;
use crate::error::{Error, Result};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Route {
    Own,
    Wrong,
    Neutral,
    Off,
}

/// What each route reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Routes {
    pub native: Route,
    pub text: Route,
}

/// The seed's conditions, in its order.
pub const CONDITIONS: [&str; 5] = ["c/c", "w/c", "c/w", "w/w", "neutral/off"];

impl Routes {
    /// `NATIVE/TEXT`: native c, w or neutral; text c, w or off.
    pub fn parse(s: &str) -> Result<Routes> {
        let bad = || {
            Error::Invalid(format!(
                "routes {s:?}: NATIVE/TEXT with NATIVE c, w or neutral and TEXT c, w or off (e.g. w/c)"
            ))
        };
        let (n, t) = s.split_once('/').ok_or_else(bad)?;
        let native = match n {
            "c" => Route::Own,
            "w" => Route::Wrong,
            "neutral" => Route::Neutral,
            _ => return Err(bad()),
        };
        let text = match t {
            "c" => Route::Own,
            "w" => Route::Wrong,
            "off" => Route::Off,
            _ => return Err(bad()),
        };
        Ok(Routes { native, text })
    }

    pub fn name(&self) -> String {
        let n = match self.native {
            Route::Own => "c",
            Route::Wrong => "w",
            _ => "neutral",
        };
        let t = match self.text {
            Route::Own => "c",
            Route::Wrong => "w",
            _ => "off",
        };
        format!("{n}/{t}")
    }
}

/// The wrong instruction of each episode's instruction: within its rewrite type (`axis`), the
/// instruction of the first episode (in key order) of the next task, cyclically, that the set
/// has in that type.
pub fn wrong_instructions(episodes: &[Episode]) -> Result<HashMap<String, String>> {
    let mut by_axis: BTreeMap<&str, BTreeMap<usize, Vec<&Episode>>> = BTreeMap::new();
    for e in episodes {
        by_axis
            .entry(e.axis.as_str())
            .or_default()
            .entry(e.task_id)
            .or_default()
            .push(e);
    }
    let mut out = HashMap::new();
    for (axis, tasks) in &by_axis {
        if tasks.len() < 2 {
            return Err(Error::Invalid(format!(
                "route conflict: the episodes of rewrite type `{axis}` are all of task {}; a wrong instruction needs another task",
                tasks.keys().next().expect("a task")
            )));
        }
        let ids: Vec<usize> = tasks.keys().copied().collect();
        for (i, t) in ids.iter().enumerate() {
            let next = ids[(i + 1) % ids.len()];
            let mut donors = tasks[&next].clone();
            donors.sort_by(|a, b| a.key.cmp(&b.key));
            for e in &tasks[t] {
                out.entry(e.instruction.clone())
                    .or_insert_with(|| donors[0].instruction.clone());
            }
        }
    }
    Ok(out)
}

/// A policy run under a route condition: each call gives its routes what the condition says.
pub struct Routed<'a> {
    pub inner: &'a mut dyn Policy,
    pub routes: Routes,
    wrong: HashMap<String, String>,
    neutral: String,
}

impl<'a> Routed<'a> {
    /// Refuses a policy with one language route.
    pub fn new(
        inner: &'a mut dyn Policy,
        routes: Routes,
        wrong: HashMap<String, String>,
    ) -> Result<Routed<'a>> {
        let neutral = inner.language_routes().ok_or_else(|| {
            Error::Invalid(format!(
                "{} has one language route; route conflict needs a GSR or Native+T5 policy",
                inner.id()
            ))
        })?;
        Ok(Routed {
            inner,
            routes,
            wrong,
            neutral,
        })
    }

    fn pick(&self, o: &Observation, r: Route) -> std::result::Result<String, PolicyError> {
        Ok(match r {
            Route::Own => o.instruction.clone(),
            Route::Wrong => self.wrong.get(&o.instruction).cloned().ok_or_else(|| {
                PolicyError(format!(
                    "route conflict: no wrong instruction for {:?}",
                    o.instruction
                ))
            })?,
            Route::Neutral | Route::Off => self.neutral.clone(),
        })
    }
}

impl Policy for Routed<'_> {
    fn id(&self) -> String {
        self.inner.id()
    }
    fn identity(&self) -> String {
        format!("{}; routes {}", self.inner.identity(), self.routes.name())
    }
    fn frame_size(&self) -> Option<usize> {
        self.inner.frame_size()
    }
    fn privileged(&self) -> bool {
        self.inner.privileged()
    }
    fn chunk_len(&self) -> Option<usize> {
        self.inner.chunk_len()
    }
    fn execute_len(&self) -> Option<usize> {
        self.inner.execute_len()
    }
    fn reset(&mut self, env: usize, key: &str) {
        self.inner.reset(env, key)
    }
    fn act(&mut self, obs: &[Observation]) -> std::result::Result<Vec<Vec<Action>>, PolicyError> {
        let native = obs
            .iter()
            .map(|o| self.pick(o, self.routes.native))
            .collect::<std::result::Result<Vec<_>, _>>()?;
        let text = match self.routes.text {
            Route::Off => None,
            r => Some(
                obs.iter()
                    .map(|o| self.pick(o, r))
                    .collect::<std::result::Result<Vec<_>, _>>()?,
            ),
        };
        self.inner.act_routed(obs, &native, text.as_deref())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episodes::Suite;

    fn ep(key: &str, axis: &str, task: usize, instruction: &str) -> Episode {
        Episode {
            key: key.into(),
            suite: Suite::LiberoPara,
            axis: axis.into(),
            cell: "c".into(),
            task_id: task,
            instruction: instruction.into(),
            init_state: 0,
            fixture_episode: 0,
            s_k: 1.0,
            s_t: 1.0,
            start: None,
        }
    }

    #[test]
    fn wrong_instructions_cycle_through_tasks_within_a_rewrite_type() {
        let eps = [
            ep("a0", "act", 0, "act zero"),
            ep("a2", "act", 2, "act two"),
            ep("a5b", "act", 5, "act five b"),
            ep("a5a", "act", 5, "act five a"),
            ep("o1", "obj", 1, "obj one"),
            ep("o3", "obj", 3, "obj three"),
        ];
        let w = wrong_instructions(&eps).unwrap();
        assert_eq!(w["act zero"], "act two");
        assert_eq!(w["act two"], "act five a", "the donor is the first by key");
        assert_eq!(w["act five b"], "act zero", "cyclic");
        assert_eq!(w["obj one"], "obj three");
        assert_eq!(w["obj three"], "obj one", "never across rewrite types");
        let e = wrong_instructions(&eps[4..5]).unwrap_err().to_string();
        assert!(
            e.contains("rewrite type `obj`") && e.contains("task 1"),
            "{e}"
        );
        assert_eq!(Routes::parse("neutral/off").unwrap().name(), "neutral/off");
        for c in CONDITIONS {
            assert_eq!(Routes::parse(c).unwrap().name(), c);
        }
        assert!(Routes::parse("off/c").is_err() && Routes::parse("c").is_err());
    }
}
