//! Perturbation wrappers of CoRAL's DMC suites (TASKS.md, "Perturbations"):
//!
//! - [`Occlusions`]: slowly moving opaque disks drawn over the image (after Becker &
//!   Neumann 2022), slow enough to hide the same part of the scene for many consecutive
//!   steps;
//! - [`DistractingBackground`]: the pixels that MuJoCo's segmentation rendering assigns to
//!   the skybox and the floor replaced by a moving, coloured, procedurally generated video,
//!   different for every episode and disjoint between the train and eval splits (no
//!   dataset download is possible here, so the video is generated).
//!
//! Both are deterministic given the episode seed.

pub use mmrl_shared::config::env::{BackgroundConfig, OcclusionConfig, PerturbConfig, Split};
use mmrl_shared::wire::{EnvSpec, Fnv1a};

use crate::dmc::DmcEnv;
use crate::env::{Env, EnvError, TimeStep};
use crate::rng::RandomState;

/// The 32-bit seed of a perturbation stream for `(what, split, episode seed)`.
fn stream_seed(what: &str, split: Split, seed: u64) -> u32 {
    let mut h = Fnv1a::new();
    h.write(what.as_bytes());
    h.write(match split {
        Split::Train => b"/train",
        Split::Eval => b"/eval",
    });
    h.write(&seed.to_le_bytes());
    let v = h.finish();
    (v ^ (v >> 32)) as u32
}

#[derive(Debug, Clone, PartialEq)]
struct Disk {
    x: f64,
    y: f64,
    vx: f64,
    vy: f64,
    r: f64,
    colour: [u8; 3],
}

/// Draws moving opaque disks over the frames of `inner`.
#[derive(Debug)]
pub struct Occlusions<E> {
    inner: E,
    config: OcclusionConfig,
    disks: Vec<Disk>,
}

impl<E: Env> Occlusions<E> {
    /// Wraps `inner`.
    pub fn new(inner: E, config: OcclusionConfig) -> Result<Self, EnvError> {
        if !inner.spec().has_image() {
            return Err(EnvError::Config(
                "the occluders need pixels on (the task has no image)".into(),
            ));
        }
        let [r0, r1] = config.radius;
        let [s0, s1] = config.speed;
        if !(r0 > 0.0 && r0 <= r1 && r1 <= 1.0 && s0 >= 0.0 && s0 <= s1 && s1 < 1.0) {
            return Err(EnvError::Config(format!(
                "occlusion radius {:?} must be in (0, 1] and speed {:?} in [0, 1), low <= high",
                config.radius, config.speed
            )));
        }
        Ok(Occlusions {
            inner,
            config,
            disks: vec![],
        })
    }

    /// The disks' current (centre x, centre y, radius) in pixels.
    pub fn disk_geometry(&self) -> Vec<(f64, f64, f64)> {
        self.disks.iter().map(|d| (d.x, d.y, d.r)).collect()
    }

    /// The wrapped env.
    pub fn inner(&self) -> &E {
        &self.inner
    }

    fn draw(&self, frame: &mut [u8]) {
        let spec = self.inner.spec();
        let (h, w) = (spec.image_height as usize, spec.image_width as usize);
        let plane = h * w;
        if frame.len() != 3 * plane {
            return;
        }
        for d in &self.disks {
            let (y0, y1) = (
                (d.y - d.r).floor().max(0.0) as usize,
                ((d.y + d.r).ceil() as usize).min(h),
            );
            let (x0, x1) = (
                (d.x - d.r).floor().max(0.0) as usize,
                ((d.x + d.r).ceil() as usize).min(w),
            );
            for y in y0..y1 {
                for x in x0..x1 {
                    let (dx, dy) = (x as f64 + 0.5 - d.x, y as f64 + 0.5 - d.y);
                    if dx * dx + dy * dy <= d.r * d.r {
                        for (c, &v) in d.colour.iter().enumerate() {
                            frame[c * plane + y * w + x] = v;
                        }
                    }
                }
            }
        }
    }

    fn advance(&mut self) {
        let spec = self.inner.spec();
        let (h, w) = (spec.image_height as f64, spec.image_width as f64);
        for d in &mut self.disks {
            d.x += d.vx;
            d.y += d.vy;
            // Bounce off the image borders (the centre stays inside).
            if d.x < 0.0 || d.x > w {
                d.vx = -d.vx;
                d.x = d.x.clamp(0.0, w);
            }
            if d.y < 0.0 || d.y > h {
                d.vy = -d.vy;
                d.y = d.y.clamp(0.0, h);
            }
        }
    }
}

impl<E: Env> Env for Occlusions<E> {
    fn spec(&self) -> &EnvSpec {
        self.inner.spec()
    }
    fn reset(&mut self, seed: u64) -> Result<TimeStep, EnvError> {
        let mut t = self.inner.reset(seed)?;
        let spec = self.inner.spec();
        let (h, w) = (spec.image_height as f64, spec.image_width as f64);
        let mut rng = RandomState::new(stream_seed("occlusions", self.config.split, seed));
        let c = &self.config;
        self.disks = (0..c.disks)
            .map(|_| {
                let x = rng.uniform(0.0, w);
                let y = rng.uniform(0.0, h);
                let r = rng.uniform(c.radius[0], c.radius[1]) * w;
                let angle = rng.uniform(0.0, 2.0 * std::f64::consts::PI);
                let speed = rng.uniform(c.speed[0], c.speed[1]) * w;
                let colour = [0, 0, 0].map(|_: u8| (rng.random_sample() * 256.0) as u8);
                Disk {
                    x,
                    y,
                    vx: speed * angle.cos(),
                    vy: speed * angle.sin(),
                    r,
                    colour,
                }
            })
            .collect();
        self.draw(&mut t.frame);
        Ok(t)
    }
    fn step(&mut self, action: &[f32]) -> Result<TimeStep, EnvError> {
        let mut t = self.inner.step(action)?;
        self.advance();
        self.draw(&mut t.frame);
        Ok(t)
    }
    fn step_unseen(&mut self, action: &[f32]) -> Result<TimeStep, EnvError> {
        // The disks move on every control step; they are drawn only on a frame.
        let mut t = self.inner.step_unseen(action)?;
        self.advance();
        if !t.frame.is_empty() {
            self.draw(&mut t.frame);
        }
        Ok(t)
    }
}

#[derive(Debug, Clone)]
struct Wave {
    kx: f64,
    ky: f64,
    omega: f64,
    phase: f64,
    colour: [f64; 3],
}

#[derive(Debug, Clone)]
struct Blob {
    x: f64,
    y: f64,
    vx: f64,
    vy: f64,
    r: f64,
    colour: [f64; 3],
}

/// One episode's video: a sum of moving coloured plane waves with moving blobs on top.
#[derive(Debug, Clone)]
pub struct ProceduralVideo {
    waves: Vec<Wave>,
    blobs: Vec<Blob>,
    base: [f64; 3],
}

impl ProceduralVideo {
    /// The video of episode `seed` of `config.split`.
    pub fn new(config: &BackgroundConfig, seed: u64) -> Self {
        let mut rng = RandomState::new(stream_seed("background", config.split, seed));
        let colour = |rng: &mut RandomState| {
            [
                rng.random_sample(),
                rng.random_sample(),
                rng.random_sample(),
            ]
        };
        let base = colour(&mut rng);
        let waves = (0..config.waves)
            .map(|_| {
                let angle = rng.uniform(0.0, 2.0 * std::f64::consts::PI);
                let freq = rng.uniform(1.0, 6.0) * 2.0 * std::f64::consts::PI;
                Wave {
                    kx: freq * angle.cos(),
                    ky: freq * angle.sin(),
                    omega: config.speed
                        * rng.uniform(0.5, 1.5)
                        * if rng.random_sample() < 0.5 { -1.0 } else { 1.0 },
                    phase: rng.uniform(0.0, 2.0 * std::f64::consts::PI),
                    colour: colour(&mut rng),
                }
            })
            .collect();
        let blobs = (0..config.blobs)
            .map(|_| {
                let angle = rng.uniform(0.0, 2.0 * std::f64::consts::PI);
                let speed = config.speed * 0.05 * rng.uniform(0.5, 1.5);
                Blob {
                    x: rng.random_sample(),
                    y: rng.random_sample(),
                    vx: speed * angle.cos(),
                    vy: speed * angle.sin(),
                    r: rng.uniform(0.1, 0.3),
                    colour: colour(&mut rng),
                }
            })
            .collect();
        ProceduralVideo { waves, blobs, base }
    }

    /// Frame `t` (3 x H x W) into `out`, only where `mask` is set.
    pub fn paint(&self, t: u64, height: usize, width: usize, mask: &[bool], out: &mut [u8]) {
        let plane = height * width;
        let tf = t as f64;
        let blobs: Vec<(f64, f64, f64, [f64; 3])> = self
            .blobs
            .iter()
            .map(|b| {
                // Positions wrap around the unit square.
                let x = (b.x + b.vx * tf).rem_euclid(1.0);
                let y = (b.y + b.vy * tf).rem_euclid(1.0);
                (x, y, b.r, b.colour)
            })
            .collect();
        let n = self.waves.len().max(1) as f64;
        for y in 0..height {
            let v = (y as f64 + 0.5) / height as f64;
            for x in 0..width {
                let i = y * width + x;
                if !mask[i] {
                    continue;
                }
                let u = (x as f64 + 0.5) / width as f64;
                let mut rgb = [self.base[0] * 0.3, self.base[1] * 0.3, self.base[2] * 0.3];
                for w in &self.waves {
                    let s = 0.5 + 0.5 * (w.kx * u + w.ky * v + w.omega * tf + w.phase).sin();
                    for (channel, colour) in rgb.iter_mut().zip(&w.colour) {
                        *channel += 0.7 * s * colour / n;
                    }
                }
                for &(bx, by, r, colour) in &blobs {
                    let (dx, dy) = (u - bx, v - by);
                    if dx * dx + dy * dy < r * r {
                        rgb = colour;
                    }
                }
                for c in 0..3 {
                    out[c * plane + i] = (rgb[c].clamp(0.0, 1.0) * 255.0) as u8;
                }
            }
        }
    }
}

/// Replaces the skybox and floor pixels of a DMC env's frames with a procedural video.
pub struct DistractingBackground {
    inner: DmcEnv,
    config: BackgroundConfig,
    video: Option<ProceduralVideo>,
    t: u64,
    mask: Vec<bool>,
}

impl std::fmt::Debug for DistractingBackground {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DistractingBackground")
            .field("inner", &self.inner)
            .field("config", &self.config)
            .finish()
    }
}

impl DistractingBackground {
    /// Wraps `inner`, which must render pixels.
    pub fn new(mut inner: DmcEnv, config: BackgroundConfig) -> Result<Self, EnvError> {
        let floors = inner.floor_geoms();
        let (renderer, data) = inner.renderer_and_data();
        let Some(renderer) = renderer else {
            return Err(EnvError::Config(
                "the distracting background needs pixels on".into(),
            ));
        };
        renderer.enable_segmentation(data.model(), floors)?;
        let n = (inner.spec().image_height * inner.spec().image_width) as usize;
        Ok(DistractingBackground {
            inner,
            config,
            video: None,
            t: 0,
            mask: vec![false; n],
        })
    }

    /// The background mask of the last frame (H x W, true: sky or floor).
    pub fn mask(&self) -> &[bool] {
        &self.mask
    }

    /// The wrapped env.
    pub fn inner(&self) -> &DmcEnv {
        &self.inner
    }

    fn composite(&mut self, t: &mut TimeStep) -> Result<(), EnvError> {
        let (renderer, data) = self.inner.renderer_and_data();
        if let Some(renderer) = renderer {
            renderer.background_mask(data, &mut self.mask)?;
        }
        let spec = self.inner.spec();
        if let Some(video) = &self.video {
            video.paint(
                self.t,
                spec.image_height as usize,
                spec.image_width as usize,
                &self.mask,
                &mut t.frame,
            );
        }
        Ok(())
    }
}

impl Env for DistractingBackground {
    fn spec(&self) -> &EnvSpec {
        self.inner.spec()
    }
    fn reset(&mut self, seed: u64) -> Result<TimeStep, EnvError> {
        let mut t = self.inner.reset(seed)?;
        self.video = Some(ProceduralVideo::new(&self.config, seed));
        self.t = 0;
        self.composite(&mut t)?;
        Ok(t)
    }
    fn step(&mut self, action: &[f32]) -> Result<TimeStep, EnvError> {
        let mut t = self.inner.step(action)?;
        self.t += 1;
        self.composite(&mut t)?;
        Ok(t)
    }
    fn step_unseen(&mut self, action: &[f32]) -> Result<TimeStep, EnvError> {
        // The video plays on every control step; it is composited only on a frame.
        let mut t = self.inner.step_unseen(action)?;
        self.t += 1;
        if !t.frame.is_empty() {
            self.composite(&mut t)?;
        }
        Ok(t)
    }
}

/// A DMC task with `perturb` applied: the background first (it needs the simulation), the
/// occluders on top.
pub fn perturbed_dmc(
    task: &str,
    dmc: &crate::dmc::DmcConfig,
    perturb: &PerturbConfig,
) -> Result<Box<dyn Env>, EnvError> {
    let base = DmcEnv::new(task, dmc)?;
    let with_background: Box<dyn Env> = match &perturb.background {
        Some(b) => Box::new(DistractingBackground::new(base, b.clone())?),
        None => Box::new(base),
    };
    Ok(match &perturb.occlusions {
        Some(o) => Box::new(Occlusions::new(with_background, o.clone())?),
        None => with_background,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dmc::DmcConfig;

    #[test]
    fn perturb_config_builds_the_stack_and_switches_split() {
        let cfg: PerturbConfig =
            toml::from_str("[occlusions]\ndisks = 1\n[background]\nwaves = 2\n").unwrap();
        assert_eq!(cfg.occlusions.as_ref().unwrap().disks, 1);
        let eval = cfg.for_split(Split::Eval);
        assert_eq!(eval.background.as_ref().unwrap().split, Split::Eval);
        assert_eq!(eval.occlusions.as_ref().unwrap().split, Split::Eval);
        let mut env =
            perturbed_dmc("dmc/cartpole-swingup", &DmcConfig::with_pixels(), &cfg).unwrap();
        let mut plain = DmcEnv::new("dmc/cartpole-swingup", &DmcConfig::with_pixels()).unwrap();
        let (a, b) = (env.reset(0).unwrap(), plain.reset(0).unwrap());
        assert_eq!(a.proprio, b.proprio);
        assert_ne!(a.frame, b.frame);
        assert!(toml::from_str::<PerturbConfig>("[occlusion]\ndisks = 1\n").is_err());
    }

    fn cheetah() -> DmcEnv {
        DmcEnv::new("dmc/cheetah-run", &DmcConfig::with_pixels()).unwrap()
    }

    #[test]
    fn action_repeat_skips_inner_renders_and_gives_the_same_time_steps() {
        // Occluders and the background video on cartpole, action repeat 4: the wrapper
        // (inner steps unseen) against the same env stepped four times with `step`.
        use crate::wrappers::{ActionRepeat, NormalizeActions};
        let cfg: PerturbConfig =
            toml::from_str("[occlusions]\ndisks = 2\n[background]\nwaves = 2\n").unwrap();
        let make =
            || perturbed_dmc("dmc/cartpole-swingup", &DmcConfig::with_pixels(), &cfg).unwrap();
        let mut repeated = ActionRepeat::new(NormalizeActions::new(make()).unwrap(), 4).unwrap();
        let mut manual = NormalizeActions::new(make()).unwrap();
        assert_eq!(
            repeated.reset(3).unwrap().frame,
            manual.reset(3).unwrap().frame
        );
        let mut steps = 0;
        loop {
            let action = [((steps as f32) * 0.37).sin()];
            let a = repeated.step(&action).unwrap();
            let mut reward = 0.0;
            let mut b = manual.step(&action).unwrap();
            reward += b.reward;
            for _ in 1..4 {
                if b.last() {
                    break;
                }
                b = manual.step(&action).unwrap();
                reward += b.reward;
            }
            assert_eq!(a.frame.len(), 3 * 84 * 84);
            assert!(a.frame == b.frame, "frames differ at agent step {steps}");
            assert_eq!(
                (a.proprio, a.state, a.truncated),
                (b.proprio, b.state, b.truncated)
            );
            assert!((a.reward - reward).abs() < 1e-12);
            steps += 1;
            if a.truncated {
                break;
            }
        }
        assert_eq!(steps, 250);
        // An unseen step skips the frame unless it ends the episode.
        let mut env = make();
        env.reset(0).unwrap();
        assert!(env.step_unseen(&[0.0]).unwrap().frame.is_empty());
        let mut last = env.step_unseen(&[0.0]).unwrap();
        while !last.last() {
            last = env.step_unseen(&[0.0]).unwrap();
        }
        assert_eq!(last.frame.len(), 3 * 84 * 84);
    }

    #[test]
    fn occluders_change_pixels_only_inside_the_disks_and_move_slowly() {
        let mut plain = cheetah();
        let mut occluded = Occlusions::new(cheetah(), OcclusionConfig::default()).unwrap();
        let (mut a, mut b) = (plain.reset(5).unwrap(), occluded.reset(5).unwrap());
        let mut previous = occluded.disk_geometry();
        for step in 0..6 {
            let (h, w) = (84usize, 84usize);
            let disks = occluded.disk_geometry();
            let mut changed = 0;
            for y in 0..h {
                for x in 0..w {
                    let inside = disks.iter().any(|&(cx, cy, r)| {
                        let (dx, dy) = (x as f64 + 0.5 - cx, y as f64 + 0.5 - cy);
                        dx * dx + dy * dy <= r * r
                    });
                    let differs = (0..3)
                        .any(|c| a.frame[c * h * w + y * w + x] != b.frame[c * h * w + y * w + x]);
                    assert!(
                        !differs || inside,
                        "step {step}: pixel ({x}, {y}) changed outside every disk"
                    );
                    changed += differs as usize;
                }
            }
            assert!(changed > 100, "step {step}: only {changed} pixels occluded");
            assert_eq!(a.proprio, b.proprio, "occlusion leaves the vectors alone");
            for (p, d) in previous.iter().zip(&disks) {
                let moved = ((p.0 - d.0).powi(2) + (p.1 - d.1).powi(2)).sqrt();
                assert!(moved <= 0.015 * 84.0 + 1e-9, "a disk jumped {moved} px");
            }
            previous = disks;
            a = plain.step(&[0.3; 6]).unwrap();
            b = occluded.step(&[0.3; 6]).unwrap();
        }
        // Layouts differ between episodes and between the train and eval splits.
        let first = occluded.disk_geometry();
        occluded.reset(6).unwrap();
        assert_ne!(occluded.disk_geometry(), first);
        let mut eval = Occlusions::new(
            cheetah(),
            OcclusionConfig {
                split: Split::Eval,
                ..Default::default()
            },
        )
        .unwrap();
        occluded.reset(5).unwrap();
        eval.reset(5).unwrap();
        assert_ne!(eval.disk_geometry(), occluded.disk_geometry());
    }

    #[test]
    fn segmentation_finds_sky_and_floor_and_spares_the_agent() {
        let mut env = DistractingBackground::new(cheetah(), BackgroundConfig::default()).unwrap();
        let mut plain = cheetah();
        let p = plain.reset(2).unwrap();
        env.reset(2).unwrap();
        let mask = env.mask().to_vec();
        let plane = 84 * 84;
        let background = mask.iter().filter(|&&m| m).count();
        assert!(
            background > plane / 2 && background < plane - 100,
            "{background} background pixels"
        );
        // The cheetah's material is orange-brown (r > b); sky and floor are blue (b >= r).
        let (mut agent_warm, mut agent, mut bg_blue) = (0, 0, 0);
        for (i, &background_pixel) in mask.iter().enumerate() {
            let (r, b) = (p.frame[i], p.frame[2 * plane + i]);
            if background_pixel {
                bg_blue += (b >= r) as usize;
            } else {
                agent += 1;
                agent_warm += (r > b) as usize;
            }
        }
        assert!(
            agent_warm * 10 >= agent * 8,
            "{agent_warm} of {agent} agent pixels are warm"
        );
        assert!(
            bg_blue * 10 >= background * 9,
            "{bg_blue} of {background} background pixels are blue"
        );
    }

    #[test]
    fn background_video_changes_only_background_pixels_and_moves() {
        let mut env = DistractingBackground::new(cheetah(), BackgroundConfig::default()).unwrap();
        let mut plain = cheetah();
        let mut frames = vec![];
        let (mut a, mut b) = (plain.reset(3).unwrap(), env.reset(3).unwrap());
        for _ in 0..3 {
            let plane = 84 * 84;
            let mask = env.mask();
            let mut changed = 0;
            for (i, &background_pixel) in mask.iter().enumerate() {
                let differs = (0..3).any(|c| a.frame[c * plane + i] != b.frame[c * plane + i]);
                assert!(
                    !differs || background_pixel,
                    "pixel {i} changed but is not background"
                );
                changed += differs as usize;
            }
            assert!(changed > plane / 3, "only {changed} pixels replaced");
            frames.push(b.frame.clone());
            a = plain.step(&[0.0; 6]).unwrap();
            b = env.step(&[0.0; 6]).unwrap();
        }
        assert_ne!(frames[0], frames[1], "the video moves");
        // Different per episode and per split.
        let mask = vec![true; 16 * 16];
        let paint = |cfg: &BackgroundConfig, seed| {
            let mut out = vec![0u8; 3 * 256];
            ProceduralVideo::new(cfg, seed).paint(0, 16, 16, &mask, &mut out);
            out
        };
        let train = BackgroundConfig::default();
        let eval = BackgroundConfig {
            split: Split::Eval,
            ..Default::default()
        };
        assert_ne!(paint(&train, 0), paint(&train, 1));
        assert_ne!(paint(&train, 0), paint(&eval, 0));
        assert_eq!(paint(&train, 0), paint(&train, 0));
    }

    #[test]
    fn bad_configs_are_refused() {
        let e = Occlusions::new(
            cheetah(),
            OcclusionConfig {
                radius: [0.3, 0.1],
                ..Default::default()
            },
        )
        .unwrap_err();
        assert!(e.to_string().contains("radius"), "{e}");
        let blind = DmcEnv::new("dmc/cheetah-run", &DmcConfig::without_pixels()).unwrap();
        assert!(!blind.spec().has_image(), "no pixels, no image modality");
        let e = DistractingBackground::new(blind, BackgroundConfig::default()).unwrap_err();
        assert!(e.to_string().contains("pixels"), "{e}");
        let blind = DmcEnv::new("dmc/cheetah-run", &DmcConfig::without_pixels()).unwrap();
        let e = Occlusions::new(blind, OcclusionConfig::default()).unwrap_err();
        assert!(e.to_string().contains("pixels"), "{e}");
    }
}
