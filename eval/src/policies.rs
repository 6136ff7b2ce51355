//! Built-in policies that need no trained weights, so the pipeline is testable end to end:
//! `noop` (LIBERO's wait action, never succeeds unless physics does it), `scripted` (the
//! privileged expert of [`crate::scripted`]) and `replay:FILE` (recorded actions: one list for
//! every episode, or a map episode key → list), registered with the policy factory by
//! [`register`].

use std::collections::HashMap;
use std::path::Path;

use policy::{Action, Factory, Observation, Policy, PolicyError};
use serde_json::Value;
use sim::WAIT_ACTION;

use crate::error::{file_err, Error, Result};

const NOOP_CHUNK: usize = 8;

pub struct Noop;

impl Policy for Noop {
    fn id(&self) -> String {
        "noop".into()
    }
    fn act(&mut self, obs: &[Observation]) -> std::result::Result<Vec<Vec<Action>>, PolicyError> {
        Ok(obs.iter().map(|_| vec![WAIT_ACTION; NOOP_CHUNK]).collect())
    }
}

/// Replays recorded actions open loop; once they run out it holds still (wait action).
pub struct Replay {
    id: String,
    all: Option<Vec<Action>>,
    per_episode: HashMap<String, Vec<Action>>,
    current: HashMap<usize, (Vec<Action>, usize)>,
}

fn actions(v: &Value, what: &str) -> Result<Vec<Action>> {
    let list = v
        .as_array()
        .ok_or_else(|| Error::Invalid(format!("{what}: expected [[7 numbers], ...]")))?;
    list.iter()
        .enumerate()
        .map(|(i, a)| {
            let r = a
                .as_array()
                .filter(|r| r.len() == 7)
                .ok_or_else(|| Error::Invalid(format!("{what} row {i}: expected 7 numbers")))?;
            let mut out = [0.0; 7];
            for (k, x) in r.iter().enumerate() {
                out[k] = x.as_f64().ok_or_else(|| {
                    Error::Invalid(format!("{what} row {i}[{k}] is not a number"))
                })?;
            }
            Ok(out)
        })
        .collect()
}

impl Replay {
    pub fn from_file(path: &Path) -> Result<Replay> {
        let text = std::fs::read_to_string(path).map_err(|e| file_err(path.display(), e))?;
        let v: Value = serde_json::from_str(&text).map_err(|e| file_err(path.display(), e))?;
        let name = path.display().to_string();
        let (all, per_episode) = match &v {
            Value::Array(_) => (Some(actions(&v, &name)?), HashMap::new()),
            Value::Object(m) if m.contains_key("actions") => {
                (Some(actions(&m["actions"], &name)?), HashMap::new())
            }
            Value::Object(m) => (
                None,
                m.iter()
                    .map(|(k, a)| Ok((k.clone(), actions(a, &format!("{name} [{k}]"))?)))
                    .collect::<Result<_>>()?,
            ),
            _ => {
                return Err(file_err(
                    &name,
                    "expected [[7 numbers], ...] or {\"episode_key\": [[...]], ...}",
                ))
            }
        };
        Ok(Replay {
            id: format!("replay:{name}"),
            all,
            per_episode,
            current: HashMap::new(),
        })
    }
}

impl Policy for Replay {
    fn id(&self) -> String {
        self.id.clone()
    }
    fn reset(&mut self, env: usize, episode_key: &str) {
        let acts = self
            .all
            .clone()
            .or_else(|| self.per_episode.get(episode_key).cloned())
            .unwrap_or_default();
        self.current.insert(env, (acts, 0));
    }
    fn act(&mut self, obs: &[Observation]) -> std::result::Result<Vec<Vec<Action>>, PolicyError> {
        Ok(obs
            .iter()
            .map(|o| {
                let (acts, at) = self.current.entry(o.env).or_default();
                if *at < acts.len() {
                    let end = (*at + NOOP_CHUNK).min(acts.len());
                    let chunk = acts[*at..end].to_vec();
                    *at = end;
                    chunk
                } else {
                    vec![WAIT_ACTION; NOOP_CHUNK]
                }
            })
            .collect())
    }
}

/// Registers `noop`, `scripted` and `replay:FILE` with a policy factory.
pub fn register(f: &mut Factory) {
    f.name("noop", Box::new(|_| Ok(Box::new(Noop))))
        .name(
            "scripted",
            Box::new(|_| Ok(Box::new(crate::scripted::Scripted::default()))),
        )
        .prefix(
            "replay:",
            "replay:FILE",
            Box::new(|file| {
                let r = Replay::from_file(Path::new(file)).map_err(PolicyError::new)?;
                Ok(Box::new(r))
            }),
        );
}
