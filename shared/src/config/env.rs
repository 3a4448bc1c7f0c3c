//! The `[env]` section: which task a run steps and how it is built (rendering, pixels),
//! wrapped (action repeat, action scaling, frame stack) and perturbed (occluders, a
//! distracting background). Plain data with the papers' defaults; the actor builds the
//! MuJoCo tasks, renderers and wrappers from it (`mmrl_actor`), the launcher and tools
//! read it through these types.

use serde::{Deserialize, Serialize};

/// The environment of a run: which task and how it is built and wrapped.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct EnvConfig {
    /// Task name (`dmc/cheetah-run`, `jaco/reach-duplo`).
    pub task: String,
    /// How a DMC task is built (rendering settings, pixels on/off).
    #[serde(default)]
    pub dmc: DmcConfig,
    /// Action scaling, action repeat, frame stack.
    #[serde(default)]
    pub wrappers: WrapperConfig,
    /// Perturbations of the frames (moving occluders, distracting backgrounds; DMC tasks).
    /// The evaluator draws them from the eval split.
    #[serde(default)]
    pub perturb: PerturbConfig,
}

/// How a DMC environment is built.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct DmcConfig {
    /// Camera rendering settings (size, shadows, reflections, multisampling, camera).
    pub render: RenderConfig,
    /// Render a frame every step. Off: the task has no image modality (its spec's image is
    /// 0×0×0), no GL context is made and no frame is rendered, stored or sent (for
    /// state-only agents and benchmarks). Default on.
    pub pixels: bool,
}

impl Default for DmcConfig {
    fn default() -> Self {
        Self::with_pixels()
    }
}

impl DmcConfig {
    /// Pixels on, default render settings.
    pub fn with_pixels() -> Self {
        DmcConfig {
            render: RenderConfig::default(),
            pixels: true,
        }
    }

    /// No rendering.
    pub fn without_pixels() -> Self {
        DmcConfig {
            render: RenderConfig::default(),
            pixels: false,
        }
    }
}

/// How frames are rendered.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct RenderConfig {
    /// Frame height in pixels (84, as in DrQ-v2, MERL and CoRAL).
    pub height: u32,
    /// Frame width in pixels (84).
    pub width: u32,
    /// Shadow-map size in texels; 0 turns shadows off. dm_control's suite uses 2048, which
    /// costs tens of milliseconds per frame on llvmpipe (the largest single cost). Default 0.
    pub shadow_size: u32,
    /// Keep the floor's reflections (material reflectance). Reflections re-render the scene
    /// mirrored; off by default (reflectance set to 0 on every material).
    pub reflections: bool,
    /// Multisample anti-aliasing samples of the offscreen buffer (MuJoCo's default is 4);
    /// each sample multiplies the fragment work. Default 0 (off).
    pub offscreen_samples: u32,
    /// A fixed camera id to render from instead of the task's own (camera 0; quadruped 2).
    pub camera: Option<u32>,
    /// Render with dm_control's own settings (shadows 2048, reflections, 4 samples), as the
    /// papers and DrQ-v2's published curves do: for comparisons with them. Overrides the
    /// three settings above; 10–20× slower on llvmpipe (DESIGN.md, "Measured facts").
    pub dm_control: bool,
}

impl Default for RenderConfig {
    fn default() -> Self {
        RenderConfig {
            height: 84,
            width: 84,
            shadow_size: 0,
            reflections: false,
            offscreen_samples: 0,
            camera: None,
            dm_control: false,
        }
    }
}

impl RenderConfig {
    /// dm_control's own settings for the suite (shadows 2048, reflections, 4 samples), for
    /// comparisons; slow on CPU.
    pub fn dm_control_defaults() -> Self {
        RenderConfig {
            shadow_size: 2048,
            reflections: true,
            offscreen_samples: 4,
            ..Self::default()
        }
    }

    /// The settings a renderer applies: these, or with `dm_control` set, dm_control's
    /// quality settings at this size and camera.
    pub fn resolved(&self) -> RenderConfig {
        if self.dm_control {
            RenderConfig {
                height: self.height,
                width: self.width,
                camera: self.camera,
                ..Self::dm_control_defaults()
            }
        } else {
            self.clone()
        }
    }
}

/// Which wrappers to apply, in the order action scaling → action repeat → frame stack.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct WrapperConfig {
    /// Control steps per agent action; rewards are summed and the repeat stops early at
    /// the episode's end. MERL (paper Table: "Action repeat 1") uses 1; DrQ-v2 uses 2; CoRAL
    /// uses 2, except cartpole 8 and cheetah, ball_in_cup, reacher 4
    /// ([`coral_action_repeat`]).
    pub action_repeat: u32,
    /// Present actions in [-1, 1] and map them affinely onto the task's bounds (the
    /// agent's input is clipped to [-1, 1] first).
    pub normalize_actions: bool,
    /// Frames stacked for acting (3 in MERL and DrQ-v2).
    pub frame_stack: u32,
}

impl Default for WrapperConfig {
    fn default() -> Self {
        WrapperConfig {
            action_repeat: 1,
            normalize_actions: true,
            frame_stack: 3,
        }
    }
}

/// CoRAL's model-free action repeat per DMC task (its appendix A.1).
pub fn coral_action_repeat(task: &str) -> u32 {
    match task {
        "dmc/cartpole-swingup" => 8,
        "dmc/cheetah-run" | "dmc/ball_in_cup-catch" | "dmc/reacher-easy" => 4,
        _ => 2,
    }
}

/// Which split a perturbation draws from: train and eval episodes never share a video or
/// an occluder layout (their seeds are hashed with the split's name).
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default, schemars::JsonSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum Split {
    /// Training episodes.
    #[default]
    Train,
    /// Evaluation episodes.
    Eval,
}

/// Moving opaque disks.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct OcclusionConfig {
    /// Disks drawn over every frame.
    pub disks: u32,
    /// Disk radius range, as fractions of the image width.
    pub radius: [f64; 2],
    /// Speed range, as fractions of the image width per control step (0.005–0.015 is
    /// 0.4–1.3 pixels per step at 84 px, so a disk covers a spot for ~20+ steps).
    pub speed: [f64; 2],
    /// Train or eval split.
    pub split: Split,
}

impl Default for OcclusionConfig {
    fn default() -> Self {
        OcclusionConfig {
            disks: 2,
            radius: [0.12, 0.22],
            speed: [0.005, 0.015],
            split: Split::Train,
        }
    }
}

/// The procedural background video.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct BackgroundConfig {
    /// Plane waves summed per colour pattern (more: busier video).
    pub waves: u32,
    /// Moving coloured blobs over the waves.
    pub blobs: u32,
    /// Pattern motion in radians (waves) per control step; blobs move at the same pace.
    pub speed: f64,
    /// Train or eval split.
    pub split: Split,
}

impl Default for BackgroundConfig {
    fn default() -> Self {
        BackgroundConfig {
            waves: 4,
            blobs: 3,
            speed: 0.15,
            split: Split::Train,
        }
    }
}

/// Which perturbations a DMC env gets (none by default).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct PerturbConfig {
    /// Moving occluders drawn over the frames.
    pub occlusions: Option<OcclusionConfig>,
    /// Procedural video in place of the sky and floor.
    pub background: Option<BackgroundConfig>,
}

impl PerturbConfig {
    /// The same perturbations drawn from `split` (the eval role uses [`Split::Eval`]).
    pub fn for_split(&self, split: Split) -> Self {
        let mut c = self.clone();
        if let Some(o) = c.occlusions.as_mut() {
            o.split = split;
        }
        if let Some(b) = c.background.as_mut() {
            b.split = split;
        }
        c
    }
}
