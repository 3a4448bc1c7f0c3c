//! Where the files that `deploy/setup.sh` installs are: the dm-control model files (DMC
//! suite XMLs, the Kinova Jaco arm and hand) and the native-library folder.
//!
//! `.cargo/config.toml` gives the compiler absolute paths into the repository's `.venv/`;
//! they are baked in at build time, so built binaries find them without any exported
//! variable. `MMRL_ASSETS_DIR` / `MMRL_NATIVE_DIR` at run time override them.

use std::path::PathBuf;

/// The assets or libraries are not where setup puts them.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{what} not found at {path}: run deploy/setup.sh first (it installs them into .venv/)")]
pub struct MissingNative {
    /// What was looked for.
    pub what: &'static str,
    /// Where.
    pub path: String,
}

fn resolve(
    runtime_var: &str,
    built: Option<&'static str>,
    what: &'static str,
    probe: &str,
) -> Result<PathBuf, MissingNative> {
    let dir = std::env::var_os(runtime_var)
        .map(PathBuf::from)
        .or_else(|| built.map(PathBuf::from))
        .ok_or_else(|| MissingNative {
            what,
            path: format!("${runtime_var} (unset)"),
        })?;
    if dir.join(probe).exists() {
        Ok(dir)
    } else {
        Err(MissingNative {
            what,
            path: dir.display().to_string(),
        })
    }
}

/// The `dm_control` package folder of the dm-control wheel (holds `suite/` and
/// `third_party/kinova/`).
pub fn dm_control_dir() -> Result<PathBuf, MissingNative> {
    resolve(
        "MMRL_ASSETS_DIR",
        option_env!("MMRL_ASSETS_DIR"),
        "dm-control model files",
        "suite/cartpole.xml",
    )
}

/// The folder of links to libtorch and libmujoco.
pub fn native_dir() -> Result<PathBuf, MissingNative> {
    resolve(
        "MMRL_NATIVE_DIR",
        option_env!("MMRL_NATIVE_DIR"),
        "native libraries",
        "READY",
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_assets_name_the_fix() {
        let err =
            resolve("MMRL_TEST_UNSET_VAR", Some("/nonexistent/x"), "things", "y").unwrap_err();
        assert!(err.to_string().contains("deploy/setup.sh"), "{err}");
        assert!(err.to_string().contains("/nonexistent/x"), "{err}");
    }

    #[test]
    fn setup_installed_the_assets() {
        let dir = dm_control_dir().unwrap();
        assert!(dir.join("suite/cheetah.xml").is_file());
        assert!(dir.join("third_party/kinova").is_dir());
    }
}
