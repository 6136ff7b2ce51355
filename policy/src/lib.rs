//! The interface between policies and whatever drives them (the evaluator, `paravla act`, a
//! server): plain data and one trait, so models stay independent of MuJoCo and the evaluator of
//! the GPU stack. [`Factory`] turns a policy spec (`noop`, `replay:FILE`, a checkpoint folder)
//! into a policy through the loaders the crates that implement policies register.

mod factory;

pub use factory::{Factory, Loader};

/// A 7-d LIBERO action `[dx, dy, dz, rx, ry, rz, gripper]` in [-1, 1] (delta end-effector pose;
/// gripper < 0 opens).
pub type Action = [f64; 7];

/// Both camera frames of one environment, RGB8, `size × size × 3`, in the orientation the
/// policy was trained on (LIBERO policies: rotated 180°, as openpi and lerobot feed them).
#[derive(Clone, Debug)]
pub struct Frames {
    pub size: usize,
    pub agentview: Vec<u8>,
    pub wrist: Vec<u8>,
}

/// Simulator ground truth for scripted experts: world positions of the task's objects (root
/// bodies) and sites, by name.
pub type Privileged = std::collections::BTreeMap<String, [f64; 3]>;

/// What a policy sees of one environment when it is asked for actions.
#[derive(Clone, Debug)]
pub struct Observation {
    /// Environment slot; stable for the whole episode.
    pub env: usize,
    /// Per-episode seed (noise is drawn from (seed, step) so results reproduce on any backend).
    pub episode_seed: u64,
    /// Policy steps already taken in this episode.
    pub step: u64,
    pub task_id: usize,
    pub instruction: String,
    /// `[eef_pos(3), axis_angle(3), gripper_qpos(2)]` (openpi's LIBERO state).
    pub state: [f64; 8],
    /// Present when [`Policy::frame_size`] asks for frames.
    pub frames: Option<Frames>,
    /// Present when [`Policy::privileged`] is true.
    pub privileged: Option<Privileged>,
}

/// One batched call's probe readings ([`Policy::probe`]).
#[derive(Clone, Debug)]
pub struct Probe {
    /// Per observation, the trace flattened (`trace_dims` = (rows, width), e.g. (C, A)).
    pub trace: Vec<Vec<f64>>,
    pub trace_dims: (usize, usize),
    /// Hidden states at the model's capture points, in depth order.
    pub points: Vec<ProbePoint>,
}

/// One capture point: its name, (rows, width) per observation, and per observation the values.
#[derive(Clone, Debug)]
pub struct ProbePoint {
    pub name: String,
    pub dims: (usize, usize),
    pub values: Vec<Vec<f64>>,
}

/// Orthonormal directions (each of a point's width) removed from that point's features:
/// h ← h − Σ_j (u_j · h) u_j for every token (the wording-subspace probe, docs/probes.md).
pub type Directions = std::sync::Arc<Vec<Vec<f64>>>;

/// Removes orthonormal directions from `v` in place: v ← v − Σ_j (u_j · v) u_j, one direction
/// after another (for orthonormal u_j the same as the projector I − UUᵀ, and stable in f64).
/// The one definition that both a policy's removal and the probe's "feature shift left" use.
pub fn remove_directions(v: &mut [f64], dirs: &[Vec<f64>]) {
    for u in dirs {
        let dot: f64 = u.iter().zip(v.iter()).map(|(a, b)| a * b).sum();
        for (x, a) in v.iter_mut().zip(u) {
            *x -= dot * a;
        }
    }
}

/// [`remove_directions`] on every row of `h` (rows of `width`, e.g. tokens), in f64.
pub fn remove_directions_rows(h: &mut [f32], width: usize, dirs: &[Vec<f64>]) {
    let mut v = vec![0f64; width];
    for row in h.chunks_exact_mut(width) {
        for (y, &x) in v.iter_mut().zip(row.iter()) {
            *y = x as f64;
        }
        remove_directions(&mut v, dirs);
        for (o, &y) in row.iter_mut().zip(&v) {
            *o = y as f32;
        }
    }
}

#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct PolicyError(pub String);

impl PolicyError {
    pub fn new(message: impl std::fmt::Display) -> Self {
        PolicyError(message.to_string())
    }
}

/// A policy evaluated by the runner: one batched call returns an action chunk per observation;
/// the runner executes the whole chunk before asking that environment again, so the chunk
/// length is the replanning horizon.
pub trait Policy {
    /// Identifier written into results (`noop`, `replay:FILE`, a checkpoint path).
    fn id(&self) -> String;
    /// What identifies the policy's behaviour for a results file (weights' digests and the
    /// options that change actions); by default its id.
    fn identity(&self) -> String {
        self.id()
    }
    /// Frame size the policy reads; frames are rendered only when this is Some.
    fn frame_size(&self) -> Option<usize> {
        None
    }
    /// Whether the policy reads simulator ground truth ([`Observation::privileged`]).
    fn privileged(&self) -> bool {
        false
    }
    /// Length of the chunk the model samples per call, where it has a fixed one (servers
    /// advertise it).
    fn chunk_len(&self) -> Option<usize> {
        None
    }
    /// How many actions [`Policy::act`] returns per call, where that is fixed (after temporal
    /// ensembling, the executed prefix of the chunk).
    fn execute_len(&self) -> Option<usize> {
        None
    }
    /// A new episode starts in slot `env`.
    fn reset(&mut self, _env: usize, _episode_key: &str) {}
    /// The episode in slot `env` has ended; the runner calls this before it records the
    /// episode's result, so a policy that keeps per-episode data (the demonstration recorder)
    /// writes it here and a recorded result always has its data, whatever stops the run next.
    fn episode_end(&mut self, _env: usize) -> Result<(), PolicyError> {
        Ok(())
    }
    /// The actions to execute for each observation, then ask again.
    fn act(&mut self, obs: &[Observation]) -> Result<Vec<Vec<Action>>, PolicyError>;
    /// The whole sampled chunk per observation, before temporal ensembling and truncation to
    /// the executed steps: what a policy server returns when the client decides how many
    /// actions it executes. By default what [`Policy::act`] returns.
    fn raw_chunks(&mut self, obs: &[Observation]) -> Result<Vec<Vec<Action>>, PolicyError> {
        self.act(obs)
    }
    /// What the probes read of one batched call, where the model offers it (docs/probes.md):
    /// flow-matching policies give the seed's trace (one velocity evaluation at x = ε, t = 0.5)
    /// and their hidden states at declared capture points; `None` for policies without.
    fn probe(&mut self, _obs: &[Observation]) -> Option<Result<Probe, PolicyError>> {
        None
    }
    /// The points where [`Policy::raw_chunks_patched`] can substitute the state another
    /// instruction gives the same observation (activation patching, docs/probes.md); empty for
    /// policies without.
    fn patch_points(&self) -> Vec<String> {
        Vec::new()
    }
    /// [`Policy::act`] with [`Policy::raw_chunks_patched`]'s chunks (closed-loop patching: the
    /// executed actions of the patched run, ensembled as the policy ensembles).
    fn act_patched(
        &mut self,
        obs: &[Observation],
        sources: &[String],
        point: &str,
    ) -> Result<Vec<Vec<Action>>, PolicyError> {
        self.raw_chunks_patched(obs, sources, point)
    }
    /// [`Policy::raw_chunks`], with the state at `point` of observation i taken from a run of
    /// the same observation with instruction `sources[i]`.
    fn raw_chunks_patched(
        &mut self,
        _obs: &[Observation],
        _sources: &[String],
        point: &str,
    ) -> Result<Vec<Vec<Action>>, PolicyError> {
        Err(PolicyError(format!(
            "{} has no patch points (asked for `{point}`)",
            self.id()
        )))
    }
    /// Points whose features depend on the instruction alone, where [`Policy::set_removal`]
    /// can remove directions (ParaVLA: `text`, the text encoder's token features); empty for
    /// policies without.
    fn feature_points(&self) -> Vec<String> {
        Vec::new()
    }
    /// Each instruction's features at `point`, mean-pooled over its tokens (width d), as the
    /// model computes them without any removal.
    fn instruction_features(
        &mut self,
        point: &str,
        _instructions: &[String],
    ) -> Result<Vec<Vec<f64>>, PolicyError> {
        Err(PolicyError(format!(
            "{} has no feature points (asked for `{point}`)",
            self.id()
        )))
    }
    /// From now on, every call reads the features at `point` of each instruction in `removal`
    /// with those directions removed (every token); instructions not in the map, and an empty
    /// map, as without removal.
    fn set_removal(
        &mut self,
        point: &str,
        _removal: std::collections::HashMap<String, Directions>,
    ) -> Result<(), PolicyError> {
        Err(PolicyError(format!(
            "{} has no feature points (asked for `{point}`)",
            self.id()
        )))
    }
    /// The neutral prompt of a policy with two language routes (GSR and Native+T5: the VLM's
    /// own language input and a frozen text encoder's grounding), None for one route.
    fn language_routes(&self) -> Option<String> {
        None
    }
    /// [`Policy::act`] with the native route reading `native[i]` and the text encoder reading
    /// `text[i]` for observation i (`text` None: the text route off), whatever the
    /// observations' instructions: the route-conflict probe (docs/probes.md).
    fn act_routed(
        &mut self,
        _obs: &[Observation],
        _native: &[String],
        _text: Option<&[String]>,
    ) -> Result<Vec<Vec<Action>>, PolicyError> {
        Err(PolicyError(format!(
            "{} has one language route; route conflict needs GSR or Native+T5",
            self.id()
        )))
    }
    /// [`Policy::act`] with one result per environment, for policies where one environment can
    /// fail alone (a remote server's connection lost mid-episode): the runner records that
    /// episode as an error and goes on. An `Err` of the whole call stops the run.
    #[allow(clippy::type_complexity)]
    fn act_each(
        &mut self,
        obs: &[Observation],
    ) -> Result<Vec<Result<Vec<Action>, PolicyError>>, PolicyError> {
        Ok(self.act(obs)?.into_iter().map(Ok).collect())
    }
}
