//! Headless frames through MuJoCo's own OpenGL renderer (mujoco-rs `MjRenderer`: glutin + EGL,
//! Mesa llvmpipe on a machine without a GPU). One renderer, and so one GL context, per env.

use mujoco_rs::prelude::*;
use mujoco_rs::renderer::MjRenderer;
use mujoco_rs::wrappers::mj_model::traits::ModelType;

use crate::error::DmcError;

/// An offscreen renderer for one fixed camera.
pub struct FrameRenderer {
    inner: MjRenderer,
    width: usize,
    height: usize,
    /// The GL context is current on the thread that created it; EGL refuses it elsewhere.
    thread: std::thread::ThreadId,
}

impl std::fmt::Debug for FrameRenderer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FrameRenderer")
            .field("width", &self.width)
            .field("height", &self.height)
            .finish()
    }
}

impl FrameRenderer {
    /// Creates the GL context and MuJoCo's render context for `model`. The camera id and size
    /// must already be validated against the model (MuJoCo ends the process on bad ones).
    pub fn new(model: &MjModel, width: u32, height: u32, camera: usize) -> Result<Self, DmcError> {
        let inner = MjRenderer::builder()
            .width(width)
            .height(height)
            .camera(MjvCamera::new_fixed(camera))
            .build(model)
            .map_err(|e| {
                let detail = std::error::Error::source(&e)
                    .map(|s| format!(": {s}"))
                    .unwrap_or_default();
                DmcError::Renderer(format!(
                    "cannot start the OpenGL renderer ({e}{detail}); headless rendering needs the \
                     Debian packages libegl1 and libgl1-mesa-dri (scripts/setup-mujoco.sh installs \
                     them), or use state observations only (image_size = 0)"
                ))
            })?;
        Ok(Self {
            inner,
            width: width as usize,
            height: height as usize,
            thread: std::thread::current().id(),
        })
    }

    /// Fails unless called on the thread that created the renderer.
    pub fn check_thread(&self) -> Result<(), DmcError> {
        if std::thread::current().id() != self.thread {
            return Err(DmcError::Renderer(
                "this env was created on another thread: an env with pixels must be reset and \
                 stepped on the thread that created it (its OpenGL context is bound there)"
                    .into(),
            ));
        }
        Ok(())
    }

    /// Bytes in one frame (H × W × 3).
    pub fn frame_len(&self) -> usize {
        self.width * self.height * 3
    }

    /// Renders the current state of `data` into `out` (row-major HWC RGB, top row first).
    pub fn render<M: ModelType>(
        &mut self,
        data: &mut MjData<M>,
        out: &mut [u8],
    ) -> Result<(), DmcError> {
        if out.len() != self.frame_len() {
            return Err(DmcError::InvalidInput(format!(
                "pixel buffer has {} bytes, a frame has {}",
                out.len(),
                self.frame_len()
            )));
        }
        self.check_thread()?;
        self.inner
            .sync_data(data)
            .map_err(|e| DmcError::Renderer(format!("scene update failed: {e}")))?;
        self.inner
            .render()
            .map_err(|e| DmcError::Renderer(format!("render failed: {e}")))?;
        let rgb = self
            .inner
            .rgb_flat()
            .ok_or_else(|| DmcError::Renderer("RGB output is disabled".into()))?;
        out.copy_from_slice(rgb);
        Ok(())
    }
}
