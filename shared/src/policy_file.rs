//! A saved policy: the actor weights a learner publishes on the `weights` service, with
//! their [`WeightsHeader`], in one file (`mmrl-learner export-policy` writes it from a
//! checkpoint, `mmrl-actor evaluate` loads it; `mmrl eval RUN_DIR` runs both).
//!
//! Layout, little-endian: the magic `MMRLPOL1`, the header's eight fields (schema version
//! and learner start as u32, then version, learner step, parameter count, layout hash, env
//! layout hash, env steps as u64), the `parameter_count` f32 weights, and a CRC-32 of every
//! byte before it. Written as `.tmp` and renamed; a torn or altered file is refused.

use std::path::Path;

use crate::wire::{SCHEMA_VERSION, WeightsHeader};

const MAGIC: &[u8; 8] = b"MMRLPOL1";
const HEADER_BYTES: usize = 8 + 4 + 4 + 6 * 8;

/// Why a policy file could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum PolicyFileError {
    /// Reading, writing or renaming the file failed.
    #[error("policy file {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file is not a policy file, is torn or altered, or the weights do not match
    /// their header.
    #[error("policy file {path} is not an mmrl policy file or is torn: {why}")]
    Invalid {
        /// The file.
        path: String,
        /// What is wrong with it.
        why: String,
    },
}

/// Writes `weights` and their header to `path`.
pub fn write(path: &Path, header: &WeightsHeader, weights: &[f32]) -> Result<(), PolicyFileError> {
    let io = |source| PolicyFileError::Io {
        path: path.display().to_string(),
        source,
    };
    if header.parameter_count != weights.len() as u64 {
        return Err(PolicyFileError::Invalid {
            path: path.display().to_string(),
            why: format!(
                "the header counts {} parameters, {} given",
                header.parameter_count,
                weights.len()
            ),
        });
    }
    let mut bytes = Vec::with_capacity(HEADER_BYTES + 4 * weights.len() + 4);
    bytes.extend_from_slice(MAGIC);
    bytes.extend_from_slice(&header.schema_version.to_le_bytes());
    bytes.extend_from_slice(&header.learner_start.to_le_bytes());
    for value in [
        header.version,
        header.learner_step,
        header.parameter_count,
        header.layout_hash,
        header.env_layout_hash,
        header.env_steps,
    ] {
        bytes.extend_from_slice(&value.to_le_bytes());
    }
    for w in weights {
        bytes.extend_from_slice(&w.to_le_bytes());
    }
    let crc = crc32fast::hash(&bytes);
    bytes.extend_from_slice(&crc.to_le_bytes());
    let partial = path.with_extension("tmp");
    std::fs::write(&partial, &bytes).map_err(io)?;
    std::fs::rename(&partial, path).map_err(io)
}

/// Reads a policy file: its header and weights, checked (magic, schema, length, CRC).
pub fn read(path: &Path) -> Result<(WeightsHeader, Vec<f32>), PolicyFileError> {
    let name = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|source| PolicyFileError::Io {
        path: name.clone(),
        source,
    })?;
    let invalid = |why: String| PolicyFileError::Invalid {
        path: name.clone(),
        why,
    };
    if bytes.len() < HEADER_BYTES + 4 || &bytes[..8] != MAGIC {
        return Err(invalid("no MMRLPOL1 header".into()));
    }
    let (body, trailer) = bytes.split_at(bytes.len() - 4);
    let crc = u32::from_le_bytes([trailer[0], trailer[1], trailer[2], trailer[3]]);
    if crc32fast::hash(body) != crc {
        return Err(invalid(
            "its CRC-32 does not match (truncated or altered)".into(),
        ));
    }
    let u32_at =
        |at: usize| u32::from_le_bytes([body[at], body[at + 1], body[at + 2], body[at + 3]]);
    let u64_at = |at: usize| {
        let mut b = [0u8; 8];
        b.copy_from_slice(&body[at..at + 8]);
        u64::from_le_bytes(b)
    };
    let header = WeightsHeader {
        schema_version: u32_at(8),
        learner_start: u32_at(12),
        version: u64_at(16),
        learner_step: u64_at(24),
        parameter_count: u64_at(32),
        layout_hash: u64_at(40),
        env_layout_hash: u64_at(48),
        env_steps: u64_at(56),
    };
    if header.schema_version != SCHEMA_VERSION {
        return Err(invalid(format!(
            "schema v{}, this build reads v{SCHEMA_VERSION}",
            header.schema_version
        )));
    }
    let weights_bytes = &body[HEADER_BYTES..];
    if weights_bytes.len() as u64 != 4 * header.parameter_count {
        return Err(invalid(format!(
            "{} weight bytes for {} parameters",
            weights_bytes.len(),
            header.parameter_count
        )));
    }
    let weights = weights_bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    Ok((header, weights))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(count: u64) -> WeightsHeader {
        WeightsHeader {
            schema_version: SCHEMA_VERSION,
            learner_start: 3,
            version: 42,
            learner_step: 2100,
            parameter_count: count,
            layout_hash: 0xabcd,
            env_layout_hash: 0x1234,
            env_steps: 9000,
        }
    }

    #[test]
    fn a_policy_round_trips_and_a_torn_or_altered_file_is_refused() {
        let path = std::env::temp_dir().join(format!("mmrl-policy-{}.bin", std::process::id()));
        let weights: Vec<f32> = (0..1000).map(|i| i as f32 * 0.25 - 3.0).collect();
        write(&path, &header(1000), &weights).unwrap();
        let (got, back) = read(&path).unwrap();
        assert_eq!((got, back), (header(1000), weights.clone()));
        let mut bytes = std::fs::read(&path).unwrap();
        bytes[100] ^= 1;
        std::fs::write(&path, &bytes).unwrap();
        assert!(read(&path).unwrap_err().to_string().contains("CRC-32"));
        std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
        assert!(read(&path).is_err(), "a torn file is refused");
        std::fs::write(&path, b"not a policy").unwrap();
        assert!(read(&path).unwrap_err().to_string().contains("MMRLPOL1"));
        let err = write(&path, &header(3), &weights).unwrap_err();
        assert!(err.to_string().contains("counts 3 parameters"), "{err}");
        std::fs::remove_file(&path).ok();
    }
}
