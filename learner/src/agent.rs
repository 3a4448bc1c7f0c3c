//! The [`Agent`] trait every learner agent implements (MERL-family DDPG in
//! [`crate::merl`], SAC in [`crate::sac`]), its [`Metrics`], and the checkpoint format
//! they share: one `agent.safetensors` with every tensor (networks, targets, optimiser
//! moments) and one `state.json` with the counters, written to a temporary folder and
//! renamed into place so a crash never leaves half a checkpoint.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tch::{Device, Tensor};

use crate::batch::Batch;

/// Named scalars of one update, in a fixed order per agent.
pub type Metrics = Vec<(&'static str, f64)>;

/// Why an agent could not be built, updated, saved or loaded.
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    #[error(transparent)]
    Net(#[from] mmrl_shared::nets::NetError),
    #[error(transparent)]
    Tch(#[from] tch::TchError),
    #[error("checkpoint {path}: {message}")]
    Checkpoint { path: String, message: String },
    #[error("batch is missing {0}, which this agent reads")]
    BatchMissing(&'static str),
}

/// A learner agent.
pub trait Agent {
    /// One gradient update on a batch (already on the agent's device or CPU).
    fn update(&mut self, batch: &Batch) -> Result<Metrics, AgentError>;
    /// The weights the actors load, flat f32 in VarStore name order.
    fn actor_weights(&self) -> Result<Vec<f32>, AgentError>;
    /// Layout hash of those weights (`nets::weights_layout_hash` of the policy).
    fn actor_layout_hash(&self) -> u64;
    /// Tells the agent how many env steps the replay has seen (for σ schedules).
    fn set_env_steps(&mut self, env_steps: u64);
    /// Updates done so far.
    fn updates(&self) -> u64;
    /// Deterministic actions for observations (evaluation), in `[-1, 1]`.
    fn act(&self, obs: &mmrl_shared::nets::ObsTensors) -> Result<Tensor, AgentError>;
    /// Writes a checkpoint folder.
    fn save(&self, dir: &Path) -> Result<(), AgentError>;
    /// Restores a checkpoint folder written by `save` of the same config.
    fn load(&mut self, dir: &Path) -> Result<(), AgentError>;
}

/// The counters of a checkpoint (`state.json`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct CheckpointState {
    /// Agent kind (`merl`, `sac_state`).
    pub agent: String,
    /// Updates done.
    pub updates: u64,
    /// Env steps last reported.
    pub env_steps: u64,
    /// The run seed (per-update noise is seeded from seed and update index).
    pub seed: u64,
    /// Steps of each optimiser, by name.
    pub optimiser_steps: Vec<(String, u64)>,
    /// Layout hash of the actor weights, to refuse a checkpoint of another network.
    pub actor_layout_hash: u64,
}

fn checkpoint_error(path: &Path, message: impl ToString) -> AgentError {
    AgentError::Checkpoint { path: path.display().to_string(), message: message.to_string() }
}

/// Writes `tensors` and `state` into `dir` atomically.
pub fn write_checkpoint(dir: &Path, tensors: &[(String, Tensor)], state: &CheckpointState) -> Result<(), AgentError> {
    let tmp = PathBuf::from(format!("{}.tmp", dir.display()));
    let old = PathBuf::from(format!("{}.old", dir.display()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(|e| checkpoint_error(&tmp, e))?;
    let cpu: Vec<(String, Tensor)> =
        tensors.iter().map(|(name, t)| (name.clone(), t.detach().to_device(Device::Cpu).contiguous())).collect();
    Tensor::write_safetensors(&cpu, tmp.join("agent.safetensors")).map_err(|e| checkpoint_error(&tmp, e))?;
    let json = serde_json::to_string_pretty(state).map_err(|e| checkpoint_error(&tmp, e))?;
    std::fs::write(tmp.join("state.json"), json).map_err(|e| checkpoint_error(&tmp, e))?;
    let _ = std::fs::remove_dir_all(&old);
    if dir.exists() {
        std::fs::rename(dir, &old).map_err(|e| checkpoint_error(dir, e))?;
    }
    std::fs::rename(&tmp, dir).map_err(|e| checkpoint_error(dir, e))?;
    let _ = std::fs::remove_dir_all(&old);
    Ok(())
}

/// Reads a checkpoint folder: its tensors by name and its counters.
pub fn read_checkpoint(dir: &Path) -> Result<(HashMap<String, Tensor>, CheckpointState), AgentError> {
    let text = std::fs::read_to_string(dir.join("state.json")).map_err(|e| checkpoint_error(dir, e))?;
    let state: CheckpointState = serde_json::from_str(&text).map_err(|e| checkpoint_error(dir, e))?;
    let tensors = Tensor::read_safetensors(dir.join("agent.safetensors")).map_err(|e| checkpoint_error(dir, e))?;
    Ok((tensors.into_iter().collect(), state))
}

/// Copies `{prefix}{name}` tensors of a checkpoint into the variables of a VarStore.
pub fn restore_vars(
    dir: &Path,
    vs: &tch::nn::VarStore,
    prefix: &str,
    tensors: &HashMap<String, Tensor>,
) -> Result<(), AgentError> {
    for (name, mut var) in vs.variables() {
        let key = format!("{prefix}{name}");
        let source = tensors.get(&key).ok_or_else(|| checkpoint_error(dir, format!("{key} is missing")))?;
        if source.size() != var.size() {
            return Err(checkpoint_error(dir, format!("{key} has shape {:?}, expected {:?}", source.size(), var.size())));
        }
        tch::no_grad(|| var.f_copy_(source))?;
    }
    Ok(())
}

/// The variables of a VarStore as `{prefix}{name}` tensors.
pub fn prefixed_vars(vs: &tch::nn::VarStore, prefix: &str) -> Vec<(String, Tensor)> {
    mmrl_shared::nets::sorted_variables(vs).into_iter().map(|(name, t)| (format!("{prefix}{name}"), t)).collect()
}

/// Per-update seed: the run seed mixed with the update index (splitmix64), so the noise
/// of update k is the same whether or not the run was resumed before it.
pub fn update_seed(seed: u64, update: u64) -> i64 {
    let mut z = seed.wrapping_add(update.wrapping_mul(0x9e37_79b9_7f4a_7c15));
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    ((z ^ (z >> 31)) >> 1) as i64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn checkpoint_round_trip_and_replace() {
        let dir = std::env::temp_dir().join(format!("mmrl-ckpt-{}", std::process::id()));
        let state = CheckpointState {
            agent: "merl".into(),
            updates: 5,
            env_steps: 9,
            seed: 1,
            optimiser_steps: vec![("critic".into(), 5)],
            actor_layout_hash: 3,
        };
        let tensors = vec![("a.w".to_string(), Tensor::from_slice(&[1.0f32, 2.0]))];
        write_checkpoint(&dir, &tensors, &state).unwrap();
        let second = CheckpointState { updates: 6, ..state.clone() };
        write_checkpoint(&dir, &tensors, &second).unwrap();
        let (read, read_state) = read_checkpoint(&dir).unwrap();
        assert_eq!(read_state, second);
        assert!(read["a.w"].equal(&tensors[0].1));
        std::fs::remove_dir_all(&dir).unwrap();
        assert!(matches!(read_checkpoint(&dir), Err(AgentError::Checkpoint { .. })));
    }

    #[test]
    fn update_seeds_differ() {
        assert_ne!(update_seed(1, 0), update_seed(1, 1));
        assert_ne!(update_seed(1, 0), update_seed(2, 0));
        assert!(update_seed(7, 123) >= 0);
    }
}
