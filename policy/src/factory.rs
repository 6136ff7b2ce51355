//! One policy factory for every command: a spec is matched against the registered forms in
//! order (exact names, then prefixes such as `replay:`, then a checkpoint folder), and the
//! matching loader builds the policy. The crates that implement policies register their forms
//! (`eval::policies::register` for the built-ins, `models::register` for checkpoint folders),
//! so this crate knows none of them.

use std::path::Path;

use crate::{Policy, PolicyError};

/// Builds a policy from the spec (the whole string for names and folders, the part after the
/// prefix for prefixes).
pub type Loader = Box<dyn Fn(&str) -> Result<Box<dyn Policy>, PolicyError>>;

enum Form {
    Name(&'static str),
    Prefix(&'static str),
    Folder,
}

struct Entry {
    form: Form,
    /// How the form reads in help and errors (`noop`, `replay:FILE`, `a ParaVLA checkpoint folder`).
    usage: &'static str,
    load: Loader,
}

#[derive(Default)]
pub struct Factory {
    entries: Vec<Entry>,
}

impl Factory {
    /// A policy named exactly `name`.
    pub fn name(&mut self, name: &'static str, load: Loader) -> &mut Self {
        self.entries.push(Entry {
            form: Form::Name(name),
            usage: name,
            load,
        });
        self
    }

    /// Specs `prefix` + argument; the loader receives the argument.
    pub fn prefix(&mut self, prefix: &'static str, usage: &'static str, load: Loader) -> &mut Self {
        self.entries.push(Entry {
            form: Form::Prefix(prefix),
            usage,
            load,
        });
        self
    }

    /// Specs that are a directory; the loader receives the path.
    pub fn folder(&mut self, usage: &'static str, load: Loader) -> &mut Self {
        self.entries.push(Entry {
            form: Form::Folder,
            usage,
            load,
        });
        self
    }

    /// The registered forms, for help texts: `noop, scripted, replay:FILE, or a … folder`.
    pub fn usage(&self) -> String {
        let forms: Vec<&str> = self.entries.iter().map(|e| e.usage).collect();
        match forms.split_last() {
            None => "no policies are registered".into(),
            Some((last, [])) => last.to_string(),
            Some((last, rest)) => format!("{}, or {last}", rest.join(", ")),
        }
    }

    /// The policy `spec` names.
    pub fn load(&self, spec: &str) -> Result<Box<dyn Policy>, PolicyError> {
        let by_name = self
            .entries
            .iter()
            .find(|e| matches!(e.form, Form::Name(n) if n == spec));
        if let Some(e) = by_name {
            return (e.load)(spec);
        }
        for e in &self.entries {
            if let Form::Prefix(p) = e.form {
                if let Some(arg) = spec.strip_prefix(p) {
                    return (e.load)(arg);
                }
            }
        }
        if Path::new(spec).is_dir() {
            if let Some(e) = self.entries.iter().find(|e| matches!(e.form, Form::Folder)) {
                return (e.load)(spec);
            }
        }
        Err(PolicyError(format!(
            "unknown policy `{spec}` ({})",
            self.usage()
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Action, Observation};

    struct Named(String);
    impl Policy for Named {
        fn id(&self) -> String {
            self.0.clone()
        }
        fn act(&mut self, _: &[Observation]) -> Result<Vec<Vec<Action>>, PolicyError> {
            Ok(vec![])
        }
    }

    fn factory() -> Factory {
        let mut f = Factory::default();
        f.name(
            "noop",
            Box::new(|s| Ok(Box::new(Named(format!("name {s}"))))),
        )
        .prefix(
            "replay:",
            "replay:FILE",
            Box::new(|s| Ok(Box::new(Named(format!("replay {s}"))))),
        )
        .folder(
            "a checkpoint folder",
            Box::new(|s| Ok(Box::new(Named(format!("folder {s}"))))),
        );
        f
    }

    #[test]
    fn specs_pick_their_loader() {
        let f = factory();
        assert_eq!(f.load("noop").unwrap().id(), "name noop");
        assert_eq!(f.load("replay:a.json").unwrap().id(), "replay a.json");
        let dir = std::env::temp_dir();
        let d = dir.to_str().unwrap();
        assert_eq!(f.load(d).unwrap().id(), format!("folder {d}"));
        let e = f.load("nothing-like-this").err().unwrap().to_string();
        assert_eq!(
            e,
            "unknown policy `nothing-like-this` (noop, replay:FILE, or a checkpoint folder)"
        );
    }
}
