//! Headless camera rendering of a MuJoCo model through mujoco-rs (`renderer` feature, EGL;
//! Mesa's llvmpipe on CPU-only hosts): RGB frames at the configured size, and on request a
//! segmentation pass that says which pixels show the background (skybox and floor).
//!
//! The settings that dominate CPU rendering cost are config values ([`RenderConfig`]). Their
//! defaults turn shadows, reflections and multisampling off: on the 2-core development
//! machine an 84x84 DMC frame then costs 1.4–12.6 ms instead of 26–146 ms with dm_control's
//! own settings (DESIGN.md, "Measured facts"; `benchmarks/envs/run.sh` measured full env
//! steps of 80–580/s with the defaults against 8–31/s with dm_control's settings, one core);
//! agent, floor grid and target stay clearly visible under the headlight (see `docs/img/`).

use mujoco_rs::prelude::*;
use mujoco_rs::renderer::{MjRenderer, RendererError};
use mujoco_rs::wrappers::mj_rendering::MjrContext;
use mujoco_rs::wrappers::mj_visualization::MjvScene;

pub use mmrl_shared::config::actor::RenderDevice;
pub use mmrl_shared::config::env::RenderConfig;

/// Writes the quality settings of `config` ([`RenderConfig::resolved`]) into `model`,
/// before a rendering context is made for it.
pub fn apply_render_config(config: &RenderConfig, model: &mut MjModel) {
    let config = config.resolved();
    let quality = &mut model.vis_mut().quality;
    quality.shadowsize = config.shadow_size as i32;
    quality.offsamples = config.offscreen_samples as i32;
    if !config.reflections {
        for r in model.mat_reflectance_mut() {
            *r = 0.0;
        }
    }
    let global = &mut model.vis_mut().global;
    global.offwidth = global.offwidth.max(config.width as i32);
    global.offheight = global.offheight.max(config.height as i32);
}

/// Rendering failed.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// The renderer (EGL context, scene, read-back) failed.
    #[error("MuJoCo renderer: {0}")]
    Renderer(#[from] RendererError),
    /// Reading back the segmentation pass failed.
    #[error("segmentation read-back: {0}")]
    Segmentation(String),
    /// The camera id does not exist in the model.
    #[error("camera {camera} does not exist (the model has {ncam} cameras)")]
    NoSuchCamera {
        /// The asked-for camera.
        camera: u32,
        /// Cameras in the model.
        ncam: i32,
    },
    /// Width or height is 0.
    #[error("image size {width}x{height} must be at least 1x1")]
    ZeroSize {
        /// Width.
        width: u32,
        /// Height.
        height: u32,
    },
}

/// The second pass used by the distracting-background perturbation: MuJoCo's segmentation
/// rendering (`mjRND_SEGMENT` + `mjRND_IDCOLOR`), which colours each geom by its segment id
/// and leaves the skybox black.
struct SegmentationPass {
    /// The RGB scene rendered through this pass's own context (see `render_hwc`).
    rgb_scene: MjvScene,
    rgb: Vec<u8>,
    scene: MjvScene,
    context: MjrContext,
    option: MjvOption,
    camera: MjvCamera,
    pixels: Vec<u8>,
    /// Geom ids whose pixels count as background (the floor planes).
    background_geoms: Vec<i32>,
}

/// An offscreen RGB camera for one model.
pub struct CameraRenderer {
    // Declared first: the segmentation context must go while the GL context still exists.
    segmentation: Option<SegmentationPass>,
    renderer: MjRenderer,
    width: usize,
    height: usize,
}

impl Drop for CameraRenderer {
    fn drop(&mut self) {
        if self.segmentation.is_some() {
            // The segmentation context lives in this renderer's GL context: make it current
            // before freeing (another env on this thread may have rendered since).
            let _ = self.make_current();
            self.segmentation = None;
        }
    }
}

impl std::fmt::Debug for CameraRenderer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CameraRenderer")
            .field("width", &self.width)
            .field("height", &self.height)
            .field("segmentation", &self.segmentation.is_some())
            .finish()
    }
}

impl CameraRenderer {
    /// A renderer of `camera` at `config`'s size. The model must already carry the quality
    /// settings ([`apply_render_config`]).
    pub fn new(model: &MjModel, camera: u32, config: &RenderConfig) -> Result<Self, RenderError> {
        if config.width == 0 || config.height == 0 {
            return Err(RenderError::ZeroSize {
                width: config.width,
                height: config.height,
            });
        }
        let ncam = model.ffi().ncam;
        if camera as i64 >= ncam {
            return Err(RenderError::NoSuchCamera {
                camera,
                ncam: ncam as i32,
            });
        }
        let renderer = MjRenderer::builder()
            .width(config.width)
            .height(config.height)
            .rgb(true)
            .depth(false)
            .camera(MjvCamera::new_fixed(camera as usize))
            .build(model)?;
        Ok(CameraRenderer {
            renderer,
            width: config.width as usize,
            height: config.height as usize,
            segmentation: None,
        })
    }

    /// Turns on the segmentation pass; `background_geoms` are the geoms (floors) whose
    /// pixels count as background together with the skybox.
    ///
    /// `mjr_render` draws into the framebuffer bound last while `mjr_readPixels` reads from
    /// its own context's buffer, so two contexts cannot take turns in one GL context
    /// without rebinding, which mujoco-rs's renderer does not expose. With segmentation on,
    /// both passes (RGB and segmentation) therefore run through this pass's own context
    /// and scenes; the `MjRenderer` only holds the GL context. Multisampled models are
    /// refused (the segmentation ids must not be blended).
    pub fn enable_segmentation(
        &mut self,
        model: &MjModel,
        background_geoms: Vec<i32>,
    ) -> Result<(), RenderError> {
        if model.vis().quality.offsamples > 0 {
            return Err(RenderError::Segmentation(
                "the background segmentation needs offscreen_samples = 0 (multisampling off)"
                    .into(),
            ));
        }
        self.make_current()?;
        // SAFETY: `make_current` just made this renderer's GL context current on this
        // thread (it returned early otherwise), so the context is created in it. The
        // context lives in `self.segmentation`, which is not `Send` (neither is the
        // renderer), so it stays on this thread; `Drop` makes the GL context current again
        // and frees it before the renderer that owns the GL context; and it only renders
        // scenes made from this same `model`.
        let mut context = unsafe { MjrContext::new(model) };
        context.offscreen();
        let rgb_scene = MjvScene::new(model, model.ffi().ngeom as usize + 100);
        let mut scene = MjvScene::new(model, model.ffi().ngeom as usize + 100);
        // SAFETY: only the render-flag bytes of a scene this struct owns are written.
        unsafe {
            let flags = &mut scene.ffi_mut().flags;
            flags[MjtRndFlag::mjRND_SEGMENT as usize] = 1;
            flags[MjtRndFlag::mjRND_IDCOLOR as usize] = 1;
        }
        self.segmentation = Some(SegmentationPass {
            rgb_scene,
            rgb: vec![0; self.width * self.height * 3],
            scene,
            context,
            option: MjvOption::default(),
            camera: self.renderer.camera().clone(),
            pixels: vec![0; self.width * self.height * 3],
            background_geoms,
        });
        Ok(())
    }

    /// Makes this renderer's GL context current on the calling thread. mujoco-rs has no
    /// direct call for it; setting the font scale makes the context current first (and
    /// rebuilds the font textures, a few milliseconds), so this is for rare use only.
    fn make_current(&mut self) -> Result<(), RenderError> {
        self.renderer
            .set_font_scale(MjtFontScale::mjFONTSCALE_100)?;
        Ok(())
    }

    /// Renders the current state of `data` into `out` (H x W x 3, row 0 at the top).
    pub fn render_hwc<M: mujoco_rs::wrappers::mj_model::traits::ModelType>(
        &mut self,
        data: &mut MjData<M>,
        out: &mut [u8],
    ) -> Result<(), RenderError> {
        if let Some(seg) = self.segmentation.as_mut() {
            // Make the GL context current: with no heightfields in the model this uploads
            // nothing (DMC models have none; quadruped's unused terrain is deleted).
            self.renderer.update_hfields_from(data.model())?;
            seg.context.offscreen();
            seg.rgb_scene
                .update(data, &seg.option, &MjvPerturb::default(), &mut seg.camera);
            let vp = MjrRectangle::new(0, 0, self.width as i32, self.height as i32);
            seg.rgb_scene.render(&vp, &seg.context);
            seg.context
                .read_pixels(Some(&mut seg.rgb), None, &vp)
                .map_err(|e| RenderError::Segmentation(e.to_string()))?;
            let row = self.width * 3;
            for y in 0..self.height {
                let src = (self.height - 1 - y) * row;
                out[y * row..(y + 1) * row].copy_from_slice(&seg.rgb[src..src + row]);
            }
            return Ok(());
        }
        self.renderer.sync_data(data)?;
        self.renderer.render()?;
        if let Some(rgb) = self.renderer.rgb_flat() {
            out.copy_from_slice(rgb);
        }
        Ok(())
    }

    /// After [`Self::render_hwc`]: marks in `mask` (H x W, row 0 at the top) the pixels
    /// that show the skybox or a background geom. Needs [`Self::enable_segmentation`].
    pub fn background_mask<M: mujoco_rs::wrappers::mj_model::traits::ModelType>(
        &mut self,
        data: &mut MjData<M>,
        mask: &mut [bool],
    ) -> Result<(), RenderError> {
        let Some(seg) = self.segmentation.as_mut() else {
            return Err(RenderError::Segmentation(
                "segmentation was not enabled".into(),
            ));
        };
        // The GL context is current: render_hwc made it so on this thread just before.
        seg.scene
            .update(data, &seg.option, &MjvPerturb::default(), &mut seg.camera);
        let vp = MjrRectangle::new(0, 0, self.width as i32, self.height as i32);
        // Bind this context's offscreen buffer: mjr_render draws into the bound one.
        seg.context.offscreen();
        seg.scene.render(&vp, &seg.context);
        seg.context
            .read_pixels(Some(&mut seg.pixels), None, &vp)
            .map_err(|e| RenderError::Segmentation(e.to_string()))?;
        // Segment id + 1 is encoded in the colour; 0 is the skybox.
        let geoms = seg.scene.geoms();
        for row in 0..self.height {
            // OpenGL reads bottom-up.
            let src_row = self.height - 1 - row;
            for col in 0..self.width {
                let p = (src_row * self.width + col) * 3;
                let id = seg.pixels[p] as u32
                    | (seg.pixels[p + 1] as u32) << 8
                    | (seg.pixels[p + 2] as u32) << 16;
                let background = if id == 0 {
                    true
                } else {
                    let segid = id as usize - 1;
                    geoms.get(segid).is_some_and(|g| {
                        g.objtype == MjtObjBase::mjOBJ_GEOM as i32
                            && seg.background_geoms.contains(&g.objid)
                    })
                };
                mask[row * self.width + col] = background;
            }
        }
        Ok(())
    }

    /// Frame width.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Frame height.
    pub fn height(&self) -> usize {
        self.height
    }
}

/// H x W x 3 to 3 x H x W (the wire's frame layout).
pub fn hwc_to_chw(hwc: &[u8], height: usize, width: usize, chw: &mut [u8]) {
    let plane = height * width;
    for (i, px) in hwc.chunks_exact(3).enumerate() {
        chw[i] = px[0];
        chw[plane + i] = px[1];
        chw[2 * plane + i] = px[2];
    }
}

/// 3 x H x W to H x W x 3 (for image files).
pub fn chw_to_hwc(chw: &[u8], height: usize, width: usize) -> Vec<u8> {
    let plane = height * width;
    let mut hwc = vec![0u8; plane * 3];
    for i in 0..plane {
        hwc[3 * i] = chw[i];
        hwc[3 * i + 1] = chw[plane + i];
        hwc[3 * i + 2] = chw[2 * plane + i];
    }
    hwc
}

/// Writes an RGB (H x W x 3) image as PNG.
pub fn write_png(
    path: &std::path::Path,
    hwc: &[u8],
    width: u32,
    height: u32,
) -> std::io::Result<()> {
    use mujoco_rs::renderer::png;
    let file = std::fs::File::create(path)?;
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), width, height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header().map_err(std::io::Error::other)?;
    writer
        .write_image_data(hwc)
        .map_err(std::io::Error::other)?;
    Ok(())
}

/// Folders where glvnd looks for EGL vendor files.
const EGL_VENDOR_DIRS: [&str; 4] = [
    "/etc/glvnd/egl_vendor.d",
    "/usr/share/glvnd/egl_vendor.d",
    "/usr/local/share/glvnd/egl_vendor.d",
    "/usr/local/nvidia/share/glvnd/egl_vendor.d",
];

/// The EGL vendor file of a driver (`nvidia` or `mesa`), if installed.
fn egl_vendor_file(driver: &str) -> Option<std::path::PathBuf> {
    EGL_VENDOR_DIRS
        .iter()
        .filter_map(|dir| std::fs::read_dir(dir).ok())
        .flatten()
        .flatten()
        .map(|e| e.path())
        .find(|p| {
            p.extension().is_some_and(|x| x == "json")
                && p.file_name()
                    .is_some_and(|n| n.to_string_lossy().contains(driver))
        })
}

/// Restricts EGL to the chosen driver (glvnd's `__EGL_VENDOR_LIBRARY_FILENAMES`). Call
/// before the first render, while the process is single-threaded.
pub fn select_render_device(device: RenderDevice) -> Result<(), String> {
    let driver = match device {
        RenderDevice::Auto => return Ok(()),
        RenderDevice::Nvidia => "nvidia",
        RenderDevice::Llvmpipe => "mesa",
    };
    // A vendor file chosen by the environment already (a carried Mesa, say) names the
    // driver's own file: keep it when it is that driver's.
    if std::env::var("__EGL_VENDOR_LIBRARY_FILENAMES").is_ok_and(|f| f.contains(driver)) {
        return Ok(());
    }
    let file = egl_vendor_file(driver).ok_or_else(|| {
        format!(
            "actor.render_device = {device:?}: no {driver} EGL vendor file in {}",
            EGL_VENDOR_DIRS.join(", ")
        )
    })?;
    // SAFETY: the caller runs this before any other thread starts.
    unsafe { std::env::set_var("__EGL_VENDOR_LIBRARY_FILENAMES", &file) };
    Ok(())
}

/// The GL drivers this process has loaded, from its memory map: "nvidia" (NVIDIA's GL
/// core) and/or "llvmpipe" (Mesa's gallium / swrast). Read after the first frame to log
/// which renderer an actor got.
pub fn loaded_renderers() -> Vec<&'static str> {
    let maps = std::fs::read_to_string("/proc/self/maps").unwrap_or_default();
    let mut found = Vec::new();
    if maps.contains("libnvidia-glcore") || maps.contains("libnvidia-eglcore") {
        found.push("nvidia");
    }
    if maps.contains("libgallium") || maps.contains("swrast_dri") {
        found.push("llvmpipe");
    }
    found
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chw_round_trip() {
        let hwc: Vec<u8> = (0..2 * 3 * 3).map(|x| x as u8).collect();
        let mut chw = vec![0; hwc.len()];
        hwc_to_chw(&hwc, 2, 3, &mut chw);
        assert_eq!(chw[0], 0);
        assert_eq!(chw[6], 1);
        assert_eq!(chw[12], 2);
        assert_eq!(chw_to_hwc(&chw, 2, 3), hwc);
    }

    #[test]
    fn defaults_are_the_fast_settings() {
        let c = RenderConfig::default();
        assert_eq!(
            (
                c.height,
                c.width,
                c.shadow_size,
                c.reflections,
                c.offscreen_samples
            ),
            (84, 84, 0, false, 0)
        );
        let parsed: RenderConfig = toml::from_str("shadow_size = 1024").unwrap();
        assert_eq!(parsed.shadow_size, 1024);
        assert!(toml::from_str::<RenderConfig>("shadows = 1").is_err());
    }

    #[test]
    fn the_render_device_parses_and_a_missing_driver_is_named() {
        #[derive(serde::Deserialize)]
        struct T {
            d: RenderDevice,
        }
        let parsed: T = toml::from_str("d = \"llvmpipe\"").unwrap();
        assert_eq!(parsed.d, RenderDevice::Llvmpipe);
        assert!(toml::from_str::<T>("d = \"vulkan\"").is_err());
        assert_eq!(select_render_device(RenderDevice::Auto), Ok(()));
        if egl_vendor_file("nvidia").is_none() {
            let err = select_render_device(RenderDevice::Nvidia).unwrap_err();
            assert!(
                err.contains("actor.render_device") && err.contains("nvidia"),
                "{err}"
            );
        }
    }

    #[test]
    fn the_dm_control_switch_renders_with_dm_control_s_settings() {
        let xml = "<mujoco><asset><material name='m' reflectance='0.3'/></asset><worldbody>\
                   <geom type='plane' size='1 1 .1' material='m'/></worldbody></mujoco>";
        let config: RenderConfig = toml::from_str("dm_control = true\nheight = 64").unwrap();
        let mut model = MjModel::from_xml_string(xml).unwrap();
        apply_render_config(&config, &mut model);
        assert_eq!(
            (
                model.vis().quality.shadowsize,
                model.vis().quality.offsamples
            ),
            (2048, 4)
        );
        assert!(
            model.mat_reflectance().iter().all(|&r| r > 0.0),
            "reflections kept"
        );
        assert!(model.vis().global.offheight >= 64);
        let mut fast = MjModel::from_xml_string(xml).unwrap();
        apply_render_config(&RenderConfig::default(), &mut fast);
        assert_eq!(
            (fast.vis().quality.shadowsize, fast.vis().quality.offsamples),
            (0, 0)
        );
        assert!(fast.mat_reflectance().iter().all(|&r| r == 0.0));
    }
}
