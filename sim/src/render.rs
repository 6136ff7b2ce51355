//! Camera frames through MuJoCo's offscreen renderer (EGL, headless: Mesa's software rasteriser
//! on CPU machines, the GPU's EGL elsewhere), set up as robosuite/LIBERO render:
//! MuJoCo's 640×480 offscreen buffer with a size×size viewport, default `mjvOption` except
//! geom group 0 (collision) hidden, the gripper's helper sites hidden (negative alpha), and the
//! stove burner site shown only while the knob is at or above 0.5.
//!
//! Orientation: frames are returned top row first (the picture as seen), which is robosuite's
//! raw array flipped vertically (`raw[::-1]`; robosuite's arrays are bottom-row first). openpi
//! and lerobot feed policies `raw[::-1, ::-1]`: see [`rotate_180`].

use mujoco_rs::mujoco_c::{mjtObj, mjvOption};
use mujoco_rs::renderer::MjRenderer;
use mujoco_rs::wrappers::mj_model::MjModel;
use mujoco_rs::wrappers::mj_visualization::MjvCamera;

use std::sync::mpsc;

use crate::error::{Error, Result};
use crate::mj;
use crate::scene::Scene;
use crate::world::World;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Camera {
    AgentView,
    EyeInHand,
}

impl Camera {
    pub fn name(self) -> &'static str {
        match self {
            Camera::AgentView => "agentview",
            Camera::EyeInHand => "robot0_eye_in_hand",
        }
    }
    pub fn parse(s: &str) -> Result<Camera> {
        match s {
            "agentview" => Ok(Camera::AgentView),
            "robot0_eye_in_hand" | "eye_in_hand" | "wrist" => Ok(Camera::EyeInHand),
            _ => Err(Error::Render(format!(
                "unknown camera `{s}` (agentview or robot0_eye_in_hand)"
            ))),
        }
    }
}

/// Sites robosuite hides by negating their alpha.
const HIDDEN_SITES: [&str; 3] = [
    "gripper0_ft_frame",
    "gripper0_grip_site",
    "gripper0_grip_site_cylinder",
];
const BURNER_SITE: &str = "flat_stove_1_burner";
const KNOB_JOINT: &str = "flat_stove_1_button";

/// How frames are rasterised.
///
/// - `Exact`: robosuite's set-up (the model's 640×480 offscreen buffer, a size×size viewport in
///   it, the model's 4× MSAA): the frames of `sim/tests/render.rs`.
/// - `Fast { msaa }`: a framebuffer of exactly size×size, with the model's MSAA or none. With
///   MSAA the frames are robosuite's, bit for bit (the buffer's size does not enter the
///   picture), and no faster; without it (`fast`) rendering is about twice as fast on Mesa's
///   llvmpipe and the frames differ from robosuite's by 26–31 dB PSNR (docs/sim.md, "Render
///   modes"; `sim/tests/render.rs`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum RenderMode {
    #[default]
    Exact,
    Fast {
        msaa: bool,
    },
}

impl RenderMode {
    /// `exact`, `fast` (size×size buffer, no MSAA) or `fast-msaa` (size×size buffer, MSAA).
    pub fn parse(s: &str) -> Result<RenderMode> {
        match s {
            "exact" => Ok(RenderMode::Exact),
            "fast" => Ok(RenderMode::Fast { msaa: false }),
            "fast-msaa" => Ok(RenderMode::Fast { msaa: true }),
            _ => Err(Error::Render(format!(
                "unknown render mode `{s}` (exact, fast or fast-msaa)"
            ))),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            RenderMode::Exact => "exact",
            RenderMode::Fast { msaa: false } => "fast",
            RenderMode::Fast { msaa: true } => "fast-msaa",
        }
    }
}

/// An offscreen renderer for frames of one size. Holds a GL context: create it on the thread
/// that renders.
pub struct Renderer {
    inner: MjRenderer,
    size: usize,
    mode: RenderMode,
    cameras: [usize; 2],
    hidden: Vec<usize>,
    burner: usize,
    knob_qposadr: usize,
}

impl Renderer {
    /// robosuite's renderer ([`RenderMode::Exact`]).
    pub fn new(scene: &Scene, size: usize) -> Result<Renderer> {
        Renderer::with_mode(scene, size, RenderMode::Exact)
    }

    pub fn with_mode(scene: &Scene, size: usize, mode: RenderMode) -> Result<Renderer> {
        Renderer::of_model(&scene.model, size, mode)
    }

    /// A renderer for worlds of `model` (the scene's).
    fn of_model(scene_model: &MjModel, size: usize, mode: RenderMode) -> Result<Renderer> {
        let m = scene_model.ffi();
        let (ow, oh) = (
            m.vis.global.offwidth as usize,
            m.vis.global.offheight as usize,
        );
        if size == 0 || size > ow || size > oh {
            return Err(Error::Render(format!(
                "size {size} must be in 1..={} (the model's offscreen buffer is {ow}x{oh})",
                ow.min(oh)
            )));
        }
        let mut opt = mjvOption::default();
        opt.geomgroup[0] = 0;
        // the GL context's framebuffer comes from the model's visual settings: a copy of the
        // model with the fast mode's buffer size and samples
        let fast_model;
        let model = match mode {
            RenderMode::Exact => scene_model,
            RenderMode::Fast { msaa } => {
                let mut fm = scene_model.clone();
                // SAFETY: plain fields of the copy's visual settings.
                unsafe {
                    let v = &mut fm.ffi_mut().vis;
                    v.global.offwidth = size as i32;
                    v.global.offheight = size as i32;
                    if !msaa {
                        v.quality.offsamples = 0;
                    }
                }
                fast_model = fm;
                &fast_model
            }
        };
        let inner = MjRenderer::builder()
            .width(size as u32)
            .height(size as u32)
            .build(model)
            .map_err(|e| Error::Render(format!("creating the offscreen renderer (EGL): {e}")))?
            .with_opts(opt);
        let cam = |c: Camera| mj::id(m, mjtObj::mjOBJ_CAMERA, c.name());
        let hidden = HIDDEN_SITES
            .iter()
            .map(|s| mj::id(m, mjtObj::mjOBJ_SITE, s))
            .collect::<Result<Vec<_>>>()?;
        let knob = mj::id(m, mjtObj::mjOBJ_JOINT, KNOB_JOINT)?;
        Ok(Renderer {
            inner,
            size,
            mode,
            cameras: [cam(Camera::AgentView)?, cam(Camera::EyeInHand)?],
            hidden,
            burner: mj::id(m, mjtObj::mjOBJ_SITE, BURNER_SITE)?,
            // SAFETY: knob is a valid joint id.
            knob_qposadr: unsafe { *m.jnt_qposadr.add(knob) } as usize,
        })
    }

    pub fn size(&self) -> usize {
        self.size
    }

    pub fn mode(&self) -> RenderMode {
        self.mode
    }

    /// Both cameras of `world`: agentview, then the wrist camera.
    pub fn render_pair(&mut self, world: &mut World) -> Result<FramePair> {
        Ok([
            self.render(world, Camera::AgentView)?,
            self.render(world, Camera::EyeInHand)?,
        ])
    }

    /// RGB8 frame (size × size × 3, top row first): of the observation the last step captured
    /// ([`World::capture_frame_state`]), else of the world's current state.
    pub fn render(&mut self, world: &mut World, camera: Camera) -> Result<Vec<u8>> {
        let on = world.qpos()[self.knob_qposadr] >= 0.5;
        for &s in &self.hidden {
            world.set_site_alpha(s, -world.model_site_alpha(s).abs());
        }
        world.set_site_alpha(self.burner, if on { 2.0 } else { -1.0 });
        let id = self.cameras[match camera {
            Camera::AgentView => 0,
            Camera::EyeInHand => 1,
        }];
        self.inner.set_camera(MjvCamera::new_fixed(id));
        let inner = &mut self.inner;
        world
            .with_frame_kinematics(|d| inner.sync_data(d))
            .map_err(|e| Error::Render(e.to_string()))?;
        self.inner
            .render()
            .map_err(|e| Error::Render(e.to_string()))?;
        Ok(self
            .inner
            .rgb_flat()
            .ok_or_else(|| Error::Render("no RGB buffer".into()))?
            .to_vec())
    }
}

/// Both cameras of one world (agentview, wrist), each RGB8 size × size × 3, top row first.
pub type FramePair = [Vec<u8>; 2];

/// A world handed to a render thread for the length of one [`RenderPool::render`] call, which
/// holds the `&mut` borrow of every world it hands out until all of them are done.
struct WorldPtr(*mut World);
// SAFETY: a World is Send (batches step them on worker threads); each pointer goes to exactly
// one thread, and `render` waits for every reply before its borrow ends.
unsafe impl Send for WorldPtr {}

struct RenderJob {
    worlds: Vec<(usize, WorldPtr)>,
    reply: mpsc::Sender<Vec<(usize, Result<FramePair>)>>,
}

/// Frames of many worlds on several threads, one GL context each (a context serves only the
/// thread that made it): frames scale with cores. One thread renders on the calling thread.
/// Every frame is what [`Renderer::render`] makes of that world, whatever the thread count.
pub struct RenderPool {
    size: usize,
    mode: RenderMode,
    local: Option<Renderer>,
    workers: Vec<(mpsc::Sender<RenderJob>, std::thread::JoinHandle<()>)>,
}

impl RenderPool {
    /// `threads` render threads (0: all cores; 1: the calling thread).
    pub fn new(scene: &Scene, size: usize, mode: RenderMode, threads: usize) -> Result<RenderPool> {
        let threads = if threads == 0 {
            std::thread::available_parallelism().map_or(1, |n| n.get())
        } else {
            threads
        };
        if threads <= 1 {
            return Ok(RenderPool {
                size,
                mode,
                local: Some(Renderer::with_mode(scene, size, mode)?),
                workers: Vec::new(),
            });
        }
        let mut workers = Vec::with_capacity(threads);
        for t in 0..threads {
            let model = scene.model.clone();
            let (tx, rx) = mpsc::channel::<RenderJob>();
            let (ready_tx, ready_rx) = mpsc::channel::<Result<()>>();
            let handle = std::thread::Builder::new()
                .name(format!("render-{t}"))
                .spawn(move || {
                    let mut r = match Renderer::of_model(&model, size, mode) {
                        Ok(r) => {
                            let _ = ready_tx.send(Ok(()));
                            r
                        }
                        Err(e) => {
                            let _ = ready_tx.send(Err(e));
                            return;
                        }
                    };
                    drop(model);
                    for job in rx {
                        let out = job
                            .worlds
                            .into_iter()
                            .map(|(i, w)| {
                                // SAFETY: see WorldPtr: the caller's borrow outlives this job.
                                let w = unsafe { &mut *w.0 };
                                (i, r.render_pair(w))
                            })
                            .collect();
                        let _ = job.reply.send(out);
                    }
                })
                .map_err(|e| Error::Render(format!("starting a render thread: {e}")))?;
            ready_rx
                .recv()
                .map_err(|_| Error::Render("a render thread stopped while starting".into()))??;
            workers.push((tx, handle));
        }
        Ok(RenderPool {
            size,
            mode,
            local: None,
            workers,
        })
    }

    pub fn size(&self) -> usize {
        self.size
    }

    pub fn mode(&self) -> RenderMode {
        self.mode
    }

    pub fn threads(&self) -> usize {
        self.workers.len().max(1)
    }

    /// Both cameras of every world, in the order given (worlds split over the threads in
    /// contiguous runs).
    pub fn render(&mut self, worlds: &mut [&mut World]) -> Result<Vec<FramePair>> {
        if let Some(r) = self.local.as_mut() {
            return worlds.iter_mut().map(|w| r.render_pair(w)).collect();
        }
        let n = worlds.len();
        let per = n.div_ceil(self.workers.len()).max(1);
        let (reply, replies) = mpsc::channel();
        let mut sent = 0;
        for (c, chunk) in worlds.chunks_mut(per).enumerate() {
            let job = RenderJob {
                worlds: chunk
                    .iter_mut()
                    .enumerate()
                    .map(|(j, w)| (c * per + j, WorldPtr(&mut **w as *mut World)))
                    .collect(),
                reply: reply.clone(),
            };
            self.workers[c]
                .0
                .send(job)
                .map_err(|_| Error::Render("a render thread has stopped".into()))?;
            sent += 1;
        }
        drop(reply);
        let mut out: Vec<Option<Result<FramePair>>> = (0..n).map(|_| None).collect();
        // every job must be answered before the borrows end, even when one thread failed
        for _ in 0..sent {
            match replies.recv() {
                Ok(done) => {
                    for (i, f) in done {
                        out[i] = Some(f);
                    }
                }
                Err(_) => {
                    // a thread died mid-job (a panic): its worlds may be half-used; nothing
                    // else holds them once every live thread has replied
                    return Err(Error::Render("a render thread panicked".into()));
                }
            }
        }
        out.into_iter()
            .map(|f| f.unwrap_or_else(|| Err(Error::Render("a frame was not rendered".into()))))
            .collect()
    }
}

impl Drop for RenderPool {
    fn drop(&mut self) {
        for (tx, h) in self.workers.drain(..) {
            drop(tx);
            let _ = h.join();
        }
    }
}

/// `img[::-1, ::-1]`: what openpi and lerobot feed to LIBERO policies.
pub fn rotate_180(rgb: &[u8], size: usize) -> Vec<u8> {
    let mut out = vec![0; rgb.len()];
    for y in 0..size {
        for x in 0..size {
            let (src, dst) = (
                (y * size + x) * 3,
                ((size - 1 - y) * size + (size - 1 - x)) * 3,
            );
            out[dst..dst + 3].copy_from_slice(&rgb[src..src + 3]);
        }
    }
    out
}
