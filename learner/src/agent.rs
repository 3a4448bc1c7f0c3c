//! The [`Agent`] trait every learner agent implements (MERL-family DDPG in
//! [`crate::agents::merl`], SAC in [`crate::agents::sac`], CoRAL on sub-sequences in [`crate::agents::coral`]), its [`Metrics`], and the checkpoint format
//! they share: one `agent.safetensors` with every tensor (networks, targets, optimiser
//! moments), one `state.json` with the counters and one `checksums` manifest (length and
//! CRC-32 of both, and a CRC of the manifest itself), written to a temporary folder,
//! fsynced and renamed into place so a crash never leaves half a checkpoint. The checkpoint
//! before it is kept beside it (`<dir>.previous`); a torn or corrupted one is refused on
//! load with the file and the mismatch named ([`read_checkpoint`]), and the learner then
//! resumes from the previous one ([`checkpoint_candidates`]).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tch::nn::VarStore;
use tch::{Device, Tensor};

use crate::core::optim::Adam;
use crate::data::source::{Batch, Sampling, WrongBatch};

/// Named scalars of one update, in a fixed order per agent.
pub type Metrics = Vec<(&'static str, f64)>;

/// Why an agent could not be built, updated, saved or loaded.
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    /// Building a network or moving its weights failed.
    #[error(transparent)]
    Net(#[from] mmrl_shared::nets::NetError),
    /// A libtorch call failed.
    #[error(transparent)]
    Tch(#[from] tch::TchError),
    /// A checkpoint cannot be written, read or restored into this agent.
    #[error("checkpoint {path}: {message}")]
    Checkpoint {
        /// The checkpoint folder (or file).
        path: String,
        /// What went wrong.
        message: String,
    },
    /// The batch lacks something this agent reads; holds what.
    #[error("batch is missing {0}, which this agent reads")]
    BatchMissing(&'static str),
    /// The batch is of another kind than the agent trains on.
    #[error(transparent)]
    WrongBatch(#[from] WrongBatch),
}

/// A learner agent.
pub trait Agent {
    /// What the agent trains on: the learner asks its batch source for exactly this.
    fn sampling(&self) -> Sampling;
    /// One gradient update on a batch of the kind [`Agent::sampling`] says (already on
    /// the agent's device or CPU).
    fn update(&mut self, batch: &Batch) -> Result<Metrics, AgentError>;
    /// The policy's VarStore: what the actors load.
    fn policy_vs(&self) -> &VarStore;
    /// The agent's counters.
    fn progress(&self) -> &Progress;
    /// The agent's counters, writable.
    fn progress_mut(&mut self) -> &mut Progress;
    /// The weights the actors load, flat f32 in VarStore name order.
    fn actor_weights(&self) -> Result<Vec<f32>, AgentError> {
        Ok(mmrl_shared::nets::flat_weights(self.policy_vs())?)
    }
    /// Layout hash of those weights (`nets::weights_layout_hash` of the policy).
    fn actor_layout_hash(&self) -> u64 {
        mmrl_shared::nets::weights_layout_hash(self.policy_vs())
    }
    /// Tells the agent how many env steps the replay has seen (for σ schedules).
    fn set_env_steps(&mut self, env_steps: u64) {
        self.progress_mut().env_steps = env_steps;
    }
    /// Updates done so far.
    fn updates(&self) -> u64 {
        self.progress().updates
    }
    /// Deterministic actions for observations (evaluation), in `[-1, 1]`.
    fn act(&self, obs: &mmrl_shared::nets::ObsTensors) -> Result<Tensor, AgentError>;
    /// What a checkpoint of the agent holds: its named parts and its counters.
    fn checkpoint(&self) -> Checkpoint<'_>;
    /// Every tensor a checkpoint holds (networks, targets, optimiser moments), by name,
    /// sharing storage with the agent's own.
    fn tensors(&self) -> Vec<(String, Tensor)> {
        self.checkpoint().tensors()
    }
    /// Writes a checkpoint folder.
    fn save(&self, dir: &Path) -> Result<(), AgentError> {
        self.checkpoint()
            .save(dir, self.progress(), self.actor_layout_hash())
    }
    /// Restores a checkpoint folder written by `save` of the same config.
    fn load(&mut self, dir: &Path) -> Result<(), AgentError> {
        let progress = self.checkpoint().load(dir, self.actor_layout_hash())?;
        *self.progress_mut() = progress;
        Ok(())
    }
}

/// The three state accessors of [`Agent`] for an agent struct whose fields are named
/// `policy_vs` (a `VarStore`) and `progress` (a [`Progress`]), written once for every
/// agent: `impl Agent for X { agent_state_accessors!(); … }`.
macro_rules! agent_state_accessors {
    () => {
        fn policy_vs(&self) -> &tch::nn::VarStore {
            &self.policy_vs
        }

        fn progress(&self) -> &$crate::agent::Progress {
            &self.progress
        }

        fn progress_mut(&mut self) -> &mut $crate::agent::Progress {
            &mut self.progress
        }
    };
}
pub(crate) use agent_state_accessors;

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
    AgentError::Checkpoint {
        path: path.display().to_string(),
        message: message.to_string(),
    }
}

/// First line of a checkpoint's `checksums` manifest.
const MANIFEST_MAGIC: &str = "mmrl-learner-checkpoint v1";
/// The files a checkpoint's manifest covers, in order.
const CHECKPOINT_FILES: [&str; 2] = ["agent.safetensors", "state.json"];

/// The folder the checkpoint before `dir` is kept in (`<dir>.previous`).
pub fn previous_dir(dir: &Path) -> PathBuf {
    PathBuf::from(format!("{}.previous", dir.display()))
}

/// The checkpoint folders to resume from, newest first: `dir`, then the one before it.
pub fn checkpoint_candidates(dir: &Path) -> [PathBuf; 2] {
    [dir.to_path_buf(), previous_dir(dir)]
}

fn file_checksum(path: &Path) -> Result<(u64, u32), AgentError> {
    let bytes = std::fs::read(path).map_err(|e| checkpoint_error(path, e))?;
    Ok((bytes.len() as u64, crc32fast::hash(&bytes)))
}

fn sync_file(path: &Path) -> Result<(), AgentError> {
    std::fs::File::open(path)
        .and_then(|f| f.sync_all())
        .map_err(|e| checkpoint_error(path, e))
}

/// The manifest text of a checkpoint folder's files (without its closing `self` line).
fn manifest_body(dir: &Path) -> Result<String, AgentError> {
    let mut body = format!("{MANIFEST_MAGIC}\n");
    for name in CHECKPOINT_FILES {
        let (len, crc) = file_checksum(&dir.join(name))?;
        body.push_str(&format!("{name} {len} {crc:08x}\n"));
    }
    Ok(body)
}

/// Checks a checkpoint folder against its `checksums` manifest: every file has the length
/// and CRC-32 written with it, and the manifest its own CRC. The error names the file and
/// the mismatch (a torn write, flipped bytes, a missing file).
pub fn verify_checkpoint(dir: &Path) -> Result<(), AgentError> {
    let manifest_path = dir.join("checksums");
    let text = std::fs::read_to_string(&manifest_path).map_err(|e| {
        checkpoint_error(
            dir,
            format!("no readable checksums manifest ({e}); not a complete checkpoint"),
        )
    })?;
    let (body, last) = text
        .trim_end_matches('\n')
        .rsplit_once('\n')
        .ok_or_else(|| checkpoint_error(dir, "checksums manifest is truncated"))?;
    let body = format!("{body}\n");
    let stored_self = last
        .strip_prefix("self ")
        .and_then(|v| u32::from_str_radix(v, 16).ok());
    if stored_self != Some(crc32fast::hash(body.as_bytes())) {
        return Err(checkpoint_error(
            dir,
            "checksums manifest is corrupted (its own CRC-32 does not match)",
        ));
    }
    let mut lines = body.lines();
    if lines.next() != Some(MANIFEST_MAGIC) {
        return Err(checkpoint_error(
            dir,
            format!("checksums manifest does not start with {MANIFEST_MAGIC:?}"),
        ));
    }
    for name in CHECKPOINT_FILES {
        let line = lines
            .next()
            .ok_or_else(|| checkpoint_error(dir, format!("checksums manifest lacks {name}")))?;
        let fields: Vec<&str> = line.split(' ').collect();
        let parsed = match fields.as_slice() {
            [file, len, crc] if *file == name => len
                .parse::<u64>()
                .ok()
                .zip(u32::from_str_radix(crc, 16).ok()),
            _ => None,
        };
        let (want_len, want_crc) = parsed.ok_or_else(|| {
            checkpoint_error(
                dir,
                format!("checksums manifest line {line:?} is not `{name} <len> <crc>`"),
            )
        })?;
        let (len, crc) = file_checksum(&dir.join(name))?;
        if len != want_len {
            return Err(checkpoint_error(
                dir,
                format!("{name} is {len} bytes, {want_len} were written (torn write)"),
            ));
        }
        if crc != want_crc {
            return Err(checkpoint_error(
                dir,
                format!(
                    "{name} fails its checksum (CRC-32 {crc:08x}, written {want_crc:08x}): the file is corrupted"
                ),
            ));
        }
    }
    Ok(())
}

/// Writes `tensors` and `state` into `dir` atomically: a temporary folder with the files
/// and their `checksums` manifest, fsynced, then renamed into place; the checkpoint that
/// was there moves to [`previous_dir`] (the one before that is removed). On an error
/// (a full disk, say) the temporary folder is removed and `dir` and the previous
/// checkpoint are left as they were.
pub fn write_checkpoint(
    dir: &Path,
    tensors: &[(String, Tensor)],
    state: &CheckpointState,
) -> Result<(), AgentError> {
    let tmp = PathBuf::from(format!("{}.tmp", dir.display()));
    let result = write_checkpoint_files(&tmp, tensors, state);
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
        return result;
    }
    let previous = previous_dir(dir);
    if dir.exists() {
        let _ = std::fs::remove_dir_all(&previous);
        std::fs::rename(dir, &previous).map_err(|e| checkpoint_error(dir, e))?;
    }
    std::fs::rename(&tmp, dir).map_err(|e| checkpoint_error(dir, e))?;
    if let Some(parent) = dir.parent() {
        let _ = std::fs::File::open(parent).and_then(|f| f.sync_all());
    }
    Ok(())
}

fn write_checkpoint_files(
    tmp: &Path,
    tensors: &[(String, Tensor)],
    state: &CheckpointState,
) -> Result<(), AgentError> {
    let _ = std::fs::remove_dir_all(tmp);
    std::fs::create_dir_all(tmp).map_err(|e| checkpoint_error(tmp, e))?;
    let cpu: Vec<(String, Tensor)> = tensors
        .iter()
        .map(|(name, t)| (name.clone(), t.detach().to_device(Device::Cpu).contiguous()))
        .collect();
    Tensor::write_safetensors(&cpu, tmp.join("agent.safetensors"))
        .map_err(|e| checkpoint_error(tmp, e))?;
    let json = serde_json::to_string_pretty(state).map_err(|e| checkpoint_error(tmp, e))?;
    std::fs::write(tmp.join("state.json"), json).map_err(|e| checkpoint_error(tmp, e))?;
    let body = manifest_body(tmp)?;
    let manifest = format!("{body}self {:08x}\n", crc32fast::hash(body.as_bytes()));
    std::fs::write(tmp.join("checksums"), manifest).map_err(|e| checkpoint_error(tmp, e))?;
    for name in CHECKPOINT_FILES.iter().chain(&["checksums"]) {
        sync_file(&tmp.join(name))?;
    }
    sync_file(tmp)
}

/// Reads a checkpoint folder, after [`verify_checkpoint`]: its tensors by name and its
/// counters.
pub fn read_checkpoint(
    dir: &Path,
) -> Result<(HashMap<String, Tensor>, CheckpointState), AgentError> {
    verify_checkpoint(dir)?;
    let text =
        std::fs::read_to_string(dir.join("state.json")).map_err(|e| checkpoint_error(dir, e))?;
    let state: CheckpointState =
        serde_json::from_str(&text).map_err(|e| checkpoint_error(dir, e))?;
    let tensors = Tensor::read_safetensors(dir.join("agent.safetensors"))
        .map_err(|e| checkpoint_error(dir, e))?;
    Ok((tensors.into_iter().collect(), state))
}

/// The counters every agent keeps beside its tensors.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Progress {
    /// Updates done.
    pub updates: u64,
    /// Env steps last reported.
    pub env_steps: u64,
    /// The run seed.
    pub seed: u64,
}

/// One named part of an agent's checkpoint.
#[derive(Debug)]
pub enum Part<'a> {
    /// The variables of a VarStore, saved as `{prefix}{name}`.
    Vars(&'static str, &'a VarStore),
    /// One tensor under its name (a learnable scalar such as log α), copied in place on
    /// load.
    Tensor(&'static str, &'a Tensor),
    /// An optimiser: its step count under the first name in `state.json`, its moments
    /// under the prefix.
    Optimiser(&'static str, &'static str, &'a Adam),
}

/// An agent's checkpoint, declared once ([`Agent::checkpoint`]): [`Checkpoint::save`]
/// writes it with the agent's counters and [`Checkpoint::load`] restores it in place,
/// refusing a checkpoint of another agent or actor network.
#[derive(Debug)]
pub struct Checkpoint<'a> {
    /// The agent's kind as `state.json` names it (`merl`, `sac_state`, `coral`, …).
    pub agent: &'static str,
    /// Its parts, in the order of [`Agent::tensors`].
    pub parts: Vec<Part<'a>>,
}

impl Checkpoint<'_> {
    /// Every tensor of the parts, by name, sharing the agent's storage.
    pub fn tensors(&self) -> Vec<(String, Tensor)> {
        let mut tensors = Vec::new();
        for part in &self.parts {
            match part {
                Part::Vars(prefix, vs) => tensors.extend(prefixed_vars(vs, prefix)),
                Part::Tensor(name, tensor) => {
                    tensors.push(((*name).to_string(), tensor.shallow_clone()))
                }
                Part::Optimiser(_, prefix, opt) => tensors.extend(opt.state_tensors(prefix)),
            }
        }
        tensors
    }

    /// Writes the checkpoint into `dir` ([`write_checkpoint`]) with the agent's counters
    /// and its actor weights' layout hash.
    pub fn save(
        &self,
        dir: &Path,
        progress: &Progress,
        actor_layout_hash: u64,
    ) -> Result<(), AgentError> {
        let optimiser_steps = self
            .parts
            .iter()
            .filter_map(|part| match part {
                Part::Optimiser(name, _, opt) => Some(((*name).to_string(), opt.steps())),
                _ => None,
            })
            .collect();
        let state = CheckpointState {
            agent: self.agent.into(),
            updates: progress.updates,
            env_steps: progress.env_steps,
            seed: progress.seed,
            optimiser_steps,
            actor_layout_hash,
        };
        write_checkpoint(dir, &self.tensors(), &state)
    }

    /// Restores every part from the checkpoint in `dir` ([`read_checkpoint`]), written
    /// for actor weights of `actor_layout_hash`, and returns its counters.
    pub fn load(&self, dir: &Path, actor_layout_hash: u64) -> Result<Progress, AgentError> {
        let (tensors, state) = read_checkpoint(dir)?;
        if state.agent != self.agent || state.actor_layout_hash != actor_layout_hash {
            return Err(checkpoint_error(
                dir,
                format!(
                    "written by agent {:?} with actor layout {:#018x}; this is {} with {:#018x}",
                    state.agent, state.actor_layout_hash, self.agent, actor_layout_hash
                ),
            ));
        }
        for part in &self.parts {
            match part {
                Part::Vars(prefix, vs) => restore_vars(dir, vs, prefix, &tensors)?,
                Part::Tensor(name, tensor) => {
                    let source = tensors
                        .get(*name)
                        .ok_or_else(|| checkpoint_error(dir, format!("{name} is missing")))?;
                    tch::no_grad(|| tensor.shallow_clone().f_copy_(source))?;
                }
                Part::Optimiser(name, prefix, opt) => {
                    let step = state
                        .optimiser_steps
                        .iter()
                        .find(|(n, _)| n == name)
                        .map(|(_, step)| *step)
                        .ok_or_else(|| {
                            checkpoint_error(dir, format!("no {name} optimiser step"))
                        })?;
                    opt.load_state(prefix, &tensors, step)
                        .map_err(|message| checkpoint_error(dir, message))?;
                }
            }
        }
        Ok(Progress {
            updates: state.updates,
            env_steps: state.env_steps,
            seed: state.seed,
        })
    }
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
        let source = tensors
            .get(&key)
            .ok_or_else(|| checkpoint_error(dir, format!("{key} is missing")))?;
        if source.size() != var.size() {
            return Err(checkpoint_error(
                dir,
                format!(
                    "{key} has shape {:?}, expected {:?}",
                    source.size(),
                    var.size()
                ),
            ));
        }
        tch::no_grad(|| var.f_copy_(source))?;
    }
    Ok(())
}

/// The variables of a VarStore as `{prefix}{name}` tensors.
pub fn prefixed_vars(vs: &tch::nn::VarStore, prefix: &str) -> Vec<(String, Tensor)> {
    mmrl_shared::nets::sorted_variables(vs)
        .into_iter()
        .map(|(name, t)| (format!("{prefix}{name}"), t))
        .collect()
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
        let second = CheckpointState {
            updates: 6,
            ..state.clone()
        };
        write_checkpoint(&dir, &tensors, &second).unwrap();
        let (read, read_state) = read_checkpoint(&dir).unwrap();
        assert_eq!(read_state, second);
        assert!(read["a.w"].equal(&tensors[0].1));
        // The one before is kept beside it.
        let (_, previous_state) = read_checkpoint(&previous_dir(&dir)).unwrap();
        assert_eq!(previous_state, state);
        std::fs::remove_dir_all(&dir).unwrap();
        assert!(matches!(
            read_checkpoint(&dir),
            Err(AgentError::Checkpoint { .. })
        ));
        std::fs::remove_dir_all(previous_dir(&dir)).unwrap();
    }

    #[test]
    fn torn_or_corrupted_checkpoints_are_refused_with_the_file_named() {
        let dir = std::env::temp_dir().join(format!("mmrl-ckpt-bad-{}", std::process::id()));
        let state = CheckpointState {
            agent: "merl".into(),
            updates: 5,
            env_steps: 9,
            seed: 1,
            optimiser_steps: vec![],
            actor_layout_hash: 3,
        };
        let tensors = vec![("a.w".to_string(), Tensor::from_slice(&[1.0f32; 64]))];
        let fresh = || {
            let _ = std::fs::remove_dir_all(&dir);
            write_checkpoint(&dir, &tensors, &state).unwrap();
            verify_checkpoint(&dir).unwrap();
        };
        let message = |dir: &Path| match read_checkpoint(dir) {
            Err(AgentError::Checkpoint { message, .. }) => message,
            other => panic!("accepted: {:?}", other.map(|(_, s)| s)),
        };
        // Truncated tensors.
        fresh();
        let path = dir.join("agent.safetensors");
        let len = std::fs::metadata(&path).unwrap().len();
        std::fs::OpenOptions::new()
            .write(true)
            .open(&path)
            .unwrap()
            .set_len(len - 7)
            .unwrap();
        let m = message(&dir);
        assert!(m.contains("agent.safetensors") && m.contains("torn"), "{m}");
        // One byte flipped in the tensors, then in the counters.
        for name in ["agent.safetensors", "state.json"] {
            fresh();
            let path = dir.join(name);
            let mut bytes = std::fs::read(&path).unwrap();
            let at = bytes.len() - 3;
            bytes[at] ^= 0x10;
            std::fs::write(&path, bytes).unwrap();
            let m = message(&dir);
            assert!(m.contains(name) && m.contains("checksum"), "{m}");
        }
        // A corrupted or missing manifest.
        fresh();
        let manifest = std::fs::read_to_string(dir.join("checksums")).unwrap();
        std::fs::write(
            dir.join("checksums"),
            manifest.replacen("state.json", "state.jsom", 1),
        )
        .unwrap();
        assert!(message(&dir).contains("manifest"));
        std::fs::remove_file(dir.join("checksums")).unwrap();
        assert!(message(&dir).contains("manifest"));
        let _ = std::fs::remove_dir_all(&dir);
        let _ = std::fs::remove_dir_all(previous_dir(&dir));
    }

    #[test]
    fn update_seeds_differ() {
        assert_ne!(update_seed(1, 0), update_seed(1, 1));
        assert_ne!(update_seed(1, 0), update_seed(2, 0));
        assert!(update_seed(7, 123) >= 0);
    }
}
