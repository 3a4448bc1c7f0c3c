//! Writes the perturbed example frames of `docs/img/` (cheetah-run with moving occluders,
//! and with the procedural video background), 84x84, after reset(0) and 20 zero actions.
//!
//! Usage: perturbed_frames OUT_DIR

use mmrl_actor::dmc::DmcConfig;
use mmrl_actor::env::Env;
use mmrl_actor::perturb::{BackgroundConfig, OcclusionConfig, PerturbConfig, perturbed_dmc};
use mmrl_actor::render::{chw_to_hwc, write_png};

fn main() -> anyhow::Result<()> {
    let dir =
        std::path::PathBuf::from(std::env::args().nth(1).unwrap_or_else(|| "docs/img".into()));
    let cases = [
        (
            "occlusions",
            PerturbConfig {
                occlusions: Some(OcclusionConfig::default()),
                background: None,
            },
        ),
        (
            "background",
            PerturbConfig {
                occlusions: None,
                background: Some(BackgroundConfig::default()),
            },
        ),
    ];
    for (name, perturb) in cases {
        let mut env = perturbed_dmc("dmc/cheetah-run", &DmcConfig::with_pixels(), &perturb)?;
        let mut t = env.reset(0)?;
        for _ in 0..20 {
            t = env.step(&[0.0; 6])?;
        }
        let path = dir.join(format!("dmc-cheetah-run-{name}.png"));
        write_png(&path, &chw_to_hwc(&t.frame, 84, 84), 84, 84)?;
        println!("{}", path.display());
    }
    Ok(())
}
