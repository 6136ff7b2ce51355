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
use mujoco_rs::wrappers::mj_visualization::MjvCamera;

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

/// An offscreen renderer for frames of one size. Holds a GL context: create it on the thread
/// that renders.
pub struct Renderer {
    inner: MjRenderer,
    size: usize,
    cameras: [usize; 2],
    hidden: Vec<usize>,
    burner: usize,
    knob_qposadr: usize,
}

impl Renderer {
    pub fn new(scene: &Scene, size: usize) -> Result<Renderer> {
        let m = scene.model.ffi();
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
        let inner = MjRenderer::builder()
            .width(size as u32)
            .height(size as u32)
            .build(&scene.model)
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
