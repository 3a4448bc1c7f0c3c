//! The run's [`EnvSpec`] as a TOML file: the launcher asks `mmrl-actor spec` for it (the
//! actor links MuJoCo and knows the task) and hands the file to the replay server and the
//! learner, which link neither MuJoCo nor each other.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::wire::{EnvSpec, EnvSpecParams};

/// The fields of an [`EnvSpec`] (the hash is recomputed on reading).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SpecFile {
    /// Task name (`dmc/cheetah-run`).
    pub task: String,
    /// Frame channels, height, width.
    pub image: [u32; 3],
    /// Proprio vector length.
    pub proprio_size: u32,
    /// Privileged state vector length.
    pub state_size: u32,
    /// Lower action bounds.
    pub action_low: Vec<f32>,
    /// Upper action bounds.
    pub action_high: Vec<f32>,
    /// Frames stacked for acting (the replay's stack depth).
    pub frame_stack: u32,
    /// Env steps per agent step (the action repeat), for the `frame` column of the run's
    /// CSVs. Not part of the [`EnvSpec`]: nothing on the wire depends on it. Absent (a spec
    /// file of an earlier build): 1.
    #[serde(default = "one")]
    pub action_repeat: u32,
}

fn one() -> u32 {
    1
}

/// A spec file could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum SpecFileError {
    /// Reading or writing the file failed.
    #[error("{path}: {detail}")]
    Io {
        /// The spec file.
        path: String,
        /// The I/O error.
        detail: String,
    },
    /// The file is not a spec file's TOML, or its fields do not make a valid spec (or the
    /// spec cannot be serialized).
    #[error("{path}: {detail}")]
    Invalid {
        /// The spec file.
        path: String,
        /// What is wrong.
        detail: String,
    },
}

impl SpecFile {
    /// The file form of a spec of a task run at `action_repeat`.
    pub fn from_spec(spec: &EnvSpec, action_repeat: u32) -> Self {
        SpecFile {
            task: spec.task_name(),
            image: [spec.image_channels, spec.image_height, spec.image_width],
            proprio_size: spec.proprio_size,
            state_size: spec.state_size,
            action_low: spec.low().to_vec(),
            action_high: spec.high().to_vec(),
            frame_stack: spec.frame_stack,
            action_repeat,
        }
    }

    /// The spec (checked, hash recomputed).
    pub fn to_spec(&self) -> Result<EnvSpec, crate::wire::SpecError> {
        EnvSpec::new(&EnvSpecParams {
            task: &self.task,
            image: (self.image[0], self.image[1], self.image[2]),
            proprio_size: self.proprio_size,
            state_size: self.state_size,
            action_low: &self.action_low,
            action_high: &self.action_high,
            frame_stack: self.frame_stack,
        })
    }

    /// Reads and checks a spec file.
    pub fn read(path: &Path) -> Result<EnvSpec, SpecFileError> {
        Self::read_with_repeat(path).map(|(spec, _)| spec)
    }

    /// Reads and checks a spec file: the spec and the action repeat.
    pub fn read_with_repeat(path: &Path) -> Result<(EnvSpec, u32), SpecFileError> {
        let name = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| SpecFileError::Io {
            path: name.clone(),
            detail: e.to_string(),
        })?;
        let file: SpecFile = toml::from_str(&text).map_err(|e| SpecFileError::Invalid {
            path: name.clone(),
            detail: e.to_string(),
        })?;
        if file.action_repeat == 0 {
            return Err(SpecFileError::Invalid {
                path: name,
                detail: "action_repeat must be at least 1".into(),
            });
        }
        let spec = file.to_spec().map_err(|e| SpecFileError::Invalid {
            path: name,
            detail: e.to_string(),
        })?;
        Ok((spec, file.action_repeat))
    }

    /// Writes the spec file of a task run at `action_repeat`.
    pub fn write(spec: &EnvSpec, action_repeat: u32, path: &Path) -> Result<(), SpecFileError> {
        let name = path.display().to_string();
        let text = toml::to_string(&SpecFile::from_spec(spec, action_repeat)).map_err(|e| {
            SpecFileError::Invalid {
                path: name.clone(),
                detail: e.to_string(),
            }
        })?;
        std::fs::write(path, text).map_err(|e| SpecFileError::Io {
            path: name,
            detail: e.to_string(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_keeps_the_layout_hash() {
        let spec = EnvSpec::new(&EnvSpecParams {
            task: "dmc/walker-walk",
            image: (3, 84, 84),
            proprio_size: 14,
            state_size: 10,
            action_low: &[-1.0; 6],
            action_high: &[1.0; 6],
            frame_stack: 3,
        })
        .unwrap();
        let dir = std::env::temp_dir().join(format!("mmrl-specfile-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("spec.toml");
        SpecFile::write(&spec, 4, &path).unwrap();
        let (read, action_repeat) = SpecFile::read_with_repeat(&path).unwrap();
        assert_eq!((read.layout_hash, action_repeat), (spec.layout_hash, 4));
        // A spec file of an earlier build has no action repeat: 1.
        let text = std::fs::read_to_string(&path).unwrap();
        let old: String = text
            .lines()
            .filter(|l| !l.starts_with("action_repeat"))
            .map(|l| format!("{l}\n"))
            .collect();
        std::fs::write(&path, old).unwrap();
        assert_eq!(SpecFile::read_with_repeat(&path).unwrap().1, 1);
        std::fs::write(&path, "task = \"x\"\nbogus = 1\n").unwrap();
        let err = SpecFile::read(&path).unwrap_err().to_string();
        assert!(err.contains("bogus") || err.contains("unknown"), "{err}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
