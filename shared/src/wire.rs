//! The wire schema: every `#[repr(C)]` type that crosses shared memory between mmrl
//! processes, and the byte layout of the `[u8]` payloads they describe.
//!
//! Each type's iceoryx2 type name carries [`SCHEMA_VERSION`] (`mmrl.StepHeader.v1`), so a
//! process built against another schema cannot even open the service; every header also
//! carries the version and the [`EnvSpec::layout_hash`], which readers check anyway
//! (see [`crate::validate`]).
//!
//! Step convention (dm_env / DrQ-v2): the step record of time `t` holds the observation
//! `o_t` (frame, proprio, state), the action `a_{t-1}` that led to it (zeros on the first
//! step), the reward `r_t` and discount `d_t` received on arriving (0 and 1 on the first
//! step). A terminal step has discount 0; a truncated one (time limit, dead actor) keeps
//! its discount so returns bootstrap through it.

use iceoryx2::prelude::ZeroCopySend;

/// Version of this schema; bump on any layout change of a type in this file.
pub const SCHEMA_VERSION: u32 = 1;

/// Sample requests a learner keeps in flight to the replay by default (`replay.prefetch`,
/// `learner.run.prefetch`).
pub const DEFAULT_PREFETCH: usize = 2;

/// Largest action vector any task uses (humanoid: 21, Jaco: 9), rounded up.
pub const MAX_ACTION: usize = 32;

/// The image size `(channels, height, width)` of a task without an image modality.
pub const NO_IMAGE: (u32, u32, u32) = (0, 0, 0);

/// Length of the fixed task-name field of [`EnvSpec`].
pub const TASK_NAME_LEN: usize = 48;

/// Describes the observations and actions of one task as they travel on the wire.
/// Every process of a run must agree on it: the [`EnvSpec::layout_hash`] is checked in
/// every header.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("mmrl.EnvSpec.v1")]
#[repr(C)]
pub struct EnvSpec {
    /// [`SCHEMA_VERSION`] of the writer.
    pub schema_version: u32,
    /// Colour channels of one frame (3 for RGB); 0 when the task has no image modality
    /// (then height and width are 0 too, and no frame is rendered, stored or sent).
    pub image_channels: u32,
    /// Frame height in pixels (0: no image).
    pub image_height: u32,
    /// Frame width in pixels (0: no image).
    pub image_width: u32,
    /// Length of the proprioceptive vector.
    pub proprio_size: u32,
    /// Length of the privileged state vector.
    pub state_size: u32,
    /// Length of the action vector (at most [`MAX_ACTION`]).
    pub action_size: u32,
    /// Frames stacked for acting (the replay rebuilds stacks of this depth).
    pub frame_stack: u32,
    /// Lower action bounds; entries past `action_size` are 0.
    pub action_low: [f32; MAX_ACTION],
    /// Upper action bounds; entries past `action_size` are 0.
    pub action_high: [f32; MAX_ACTION],
    /// Task name, UTF-8, NUL-padded (`dmc/cheetah-run`).
    pub task: [u8; TASK_NAME_LEN],
    /// Hash of every field above ([`EnvSpec::compute_layout_hash`]).
    pub layout_hash: u64,
}

/// Why an [`EnvSpec`] could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SpecError {
    /// The action has more values than the wire carries; holds its size.
    #[error("action size {0} exceeds the wire maximum {MAX_ACTION}")]
    ActionTooLarge(usize),
    /// The low and high action bounds differ in length.
    #[error("action bounds have {low} low and {high} high values for action size {size}")]
    BoundsLength {
        /// The action size (the low bounds' length).
        size: usize,
        /// Low bounds given.
        low: usize,
        /// High bounds given.
        high: usize,
    },
    /// An action's bounds are not finite, or low is not below high.
    #[error("action bound {index} is not a finite interval: [{low}, {high}]")]
    BadBound {
        /// The bound's position in the action.
        index: usize,
        /// The low bound.
        low: f32,
        /// The high bound.
        high: f32,
    },
    /// The task name does not fit the wire's task field; holds it.
    #[error("task name {0:?} is longer than {TASK_NAME_LEN} bytes")]
    TaskNameTooLong(String),
    /// A size that must be at least 1 is 0.
    #[error("{field} must be at least 1")]
    Zero {
        /// The size (`frame_stack`, `action_size`).
        field: &'static str,
    },
    /// Some image sizes are 0 and others not.
    #[error(
        "image {channels}x{height}x{width} is neither a frame (every size at least 1) nor no image (every size 0)"
    )]
    PartialImage {
        /// Colour channels.
        channels: u32,
        /// Height in pixels.
        height: u32,
        /// Width in pixels.
        width: u32,
    },
}

/// The plain parameters of an [`EnvSpec`], for building one.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvSpecParams<'a> {
    /// Task name (`dmc/cheetah-run`).
    pub task: &'a str,
    /// Colour channels, height, width of one frame; [`NO_IMAGE`] for a task without one.
    pub image: (u32, u32, u32),
    /// Proprio vector length.
    pub proprio_size: u32,
    /// Privileged state vector length.
    pub state_size: u32,
    /// Lower action bounds (their count is the action size).
    pub action_low: &'a [f32],
    /// Upper action bounds.
    pub action_high: &'a [f32],
    /// Frames stacked for acting.
    pub frame_stack: u32,
}

impl EnvSpec {
    /// Builds a spec and its layout hash, checking sizes and bounds.
    pub fn new(params: &EnvSpecParams<'_>) -> Result<Self, SpecError> {
        let size = params.action_low.len();
        if size > MAX_ACTION {
            return Err(SpecError::ActionTooLarge(size));
        }
        if params.action_high.len() != size {
            return Err(SpecError::BoundsLength {
                size,
                low: params.action_low.len(),
                high: params.action_high.len(),
            });
        }
        for (index, (&low, &high)) in params.action_low.iter().zip(params.action_high).enumerate() {
            if !(low.is_finite() && high.is_finite() && low < high) {
                return Err(SpecError::BadBound { index, low, high });
            }
        }
        if params.task.len() > TASK_NAME_LEN {
            return Err(SpecError::TaskNameTooLong(params.task.to_string()));
        }
        let (image_channels, image_height, image_width) = params.image;
        let zeros = [image_channels, image_height, image_width]
            .iter()
            .filter(|&&size| size == 0)
            .count();
        if zeros != 0 && zeros != 3 {
            return Err(SpecError::PartialImage {
                channels: image_channels,
                height: image_height,
                width: image_width,
            });
        }
        for (field, value) in [
            ("frame_stack", params.frame_stack),
            ("action_size", size as u32),
        ] {
            if value == 0 {
                return Err(SpecError::Zero { field });
            }
        }
        let mut spec = EnvSpec {
            schema_version: SCHEMA_VERSION,
            image_channels,
            image_height,
            image_width,
            proprio_size: params.proprio_size,
            state_size: params.state_size,
            action_size: size as u32,
            frame_stack: params.frame_stack,
            action_low: [0.0; MAX_ACTION],
            action_high: [0.0; MAX_ACTION],
            task: [0; TASK_NAME_LEN],
            layout_hash: 0,
        };
        spec.action_low[..size].copy_from_slice(params.action_low);
        spec.action_high[..size].copy_from_slice(params.action_high);
        spec.task[..params.task.len()].copy_from_slice(params.task.as_bytes());
        spec.layout_hash = spec.compute_layout_hash();
        Ok(spec)
    }

    /// FNV-1a over every field except the hash itself.
    pub fn compute_layout_hash(&self) -> u64 {
        let mut hash = Fnv1a::new();
        for value in [
            self.schema_version,
            self.image_channels,
            self.image_height,
            self.image_width,
            self.proprio_size,
            self.state_size,
            self.action_size,
            self.frame_stack,
        ] {
            hash.write(&value.to_le_bytes());
        }
        for value in self.action_low.iter().chain(&self.action_high) {
            hash.write(&value.to_bits().to_le_bytes());
        }
        hash.write(&self.task);
        hash.finish()
    }

    /// The task name as text (up to the first NUL).
    pub fn task_name(&self) -> String {
        let end = self
            .task
            .iter()
            .position(|&b| b == 0)
            .unwrap_or(TASK_NAME_LEN);
        String::from_utf8_lossy(&self.task[..end]).into_owned()
    }

    /// Lower action bounds, `action_size` long.
    pub fn low(&self) -> &[f32] {
        &self.action_low[..(self.action_size as usize).min(MAX_ACTION)]
    }

    /// Upper action bounds, `action_size` long.
    pub fn high(&self) -> &[f32] {
        &self.action_high[..(self.action_size as usize).min(MAX_ACTION)]
    }

    /// Whether the task has an image modality (a spec without one has a 0×0×0 frame).
    pub fn has_image(&self) -> bool {
        self.frame_bytes() > 0
    }

    /// Bytes of one frame (C × H × W u8; 0 without an image modality).
    pub fn frame_bytes(&self) -> usize {
        self.image_channels as usize * self.image_height as usize * self.image_width as usize
    }

    /// The byte layout of one step payload on the `steps` service.
    pub fn step_layout(&self) -> StepLayout {
        StepLayout::new(self)
    }
}

impl std::fmt::Display for EnvSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "EnvSpec {{ task: {:?}, schema: v{}, image: {}, proprio: {}, state: {}, \
             action: {} in {:?}..{:?}, frame_stack: {}, layout_hash: {:#018x} }}",
            self.task_name(),
            self.schema_version,
            if self.has_image() {
                format!(
                    "{}x{}x{}",
                    self.image_channels, self.image_height, self.image_width
                )
            } else {
                "none".to_string()
            },
            self.proprio_size,
            self.state_size,
            self.action_size,
            self.low(),
            self.high(),
            self.frame_stack,
            self.layout_hash
        )
    }
}

/// Where each part of a step payload lies (bytes from the payload start). The frame comes
/// first, then f32 arrays at 4-byte aligned offsets: proprio, state, action.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StepLayout {
    /// Frame bytes (C × H × W).
    pub frame_len: usize,
    /// Offset of the proprio f32 array.
    pub proprio_offset: usize,
    /// Proprio length in f32s.
    pub proprio_len: usize,
    /// Offset of the state f32 array.
    pub state_offset: usize,
    /// State length in f32s.
    pub state_len: usize,
    /// Offset of the action f32 array.
    pub action_offset: usize,
    /// Action length in f32s.
    pub action_len: usize,
    /// Total payload bytes.
    pub total: usize,
}

impl StepLayout {
    /// The layout for a spec.
    pub fn new(spec: &EnvSpec) -> Self {
        let frame_len = spec.frame_bytes();
        let proprio_offset = frame_len.next_multiple_of(4);
        let proprio_len = spec.proprio_size as usize;
        let state_offset = proprio_offset + 4 * proprio_len;
        let state_len = spec.state_size as usize;
        let action_offset = state_offset + 4 * state_len;
        let action_len = spec.action_size as usize;
        StepLayout {
            frame_len,
            proprio_offset,
            proprio_len,
            state_offset,
            state_len,
            action_offset,
            action_len,
            total: action_offset + 4 * action_len,
        }
    }

    /// Writes a step payload into `out` (exactly `total` bytes long).
    pub fn write(
        &self,
        out: &mut [u8],
        frame: &[u8],
        proprio: &[f32],
        state: &[f32],
        action: &[f32],
    ) -> Result<(), LayoutError> {
        self.check_parts(
            out.len(),
            frame.len(),
            proprio.len(),
            state.len(),
            action.len(),
        )?;
        out[..self.frame_len].copy_from_slice(frame);
        out[self.frame_len..self.proprio_offset].fill(0);
        write_f32s(&mut out[self.proprio_offset..self.state_offset], proprio);
        write_f32s(&mut out[self.state_offset..self.action_offset], state);
        write_f32s(&mut out[self.action_offset..self.total], action);
        Ok(())
    }

    fn check_parts(
        &self,
        total: usize,
        frame: usize,
        proprio: usize,
        state: usize,
        action: usize,
    ) -> Result<(), LayoutError> {
        for (part, got, want) in [
            ("payload", total, self.total),
            ("frame", frame, self.frame_len),
            ("proprio", proprio, self.proprio_len),
            ("state", state, self.state_len),
            ("action", action, self.action_len),
        ] {
            if got != want {
                return Err(LayoutError { part, got, want });
            }
        }
        Ok(())
    }

    /// The frame bytes of a payload of the right length.
    pub fn frame<'a>(&self, payload: &'a [u8]) -> &'a [u8] {
        &payload[..self.frame_len]
    }

    /// Reads the proprio f32s of a payload of the right length.
    pub fn proprio(&self, payload: &[u8], out: &mut [f32]) {
        read_f32s(&payload[self.proprio_offset..self.state_offset], out);
    }

    /// Reads the state f32s of a payload of the right length.
    pub fn state(&self, payload: &[u8], out: &mut [f32]) {
        read_f32s(&payload[self.state_offset..self.action_offset], out);
    }

    /// Reads the action f32s of a payload of the right length.
    pub fn action(&self, payload: &[u8], out: &mut [f32]) {
        read_f32s(&payload[self.action_offset..self.total], out);
    }
}

/// A part of a payload has the wrong length.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{part} has {got} elements, the layout wants {want}")]
pub struct LayoutError {
    /// Which part (payload, frame, proprio, state, action).
    pub part: &'static str,
    /// Its length.
    pub got: usize,
    /// The expected length.
    pub want: usize,
}

/// Writes f32s little-endian into `out` (`4 × values.len()` bytes).
pub fn write_f32s(out: &mut [u8], values: &[f32]) {
    for (chunk, value) in out.chunks_exact_mut(4).zip(values) {
        chunk.copy_from_slice(&value.to_le_bytes());
    }
}

/// Reads little-endian f32s from `bytes` into `out`.
pub fn read_f32s(bytes: &[u8], out: &mut [f32]) {
    for (chunk, value) in bytes.chunks_exact(4).zip(out.iter_mut()) {
        *value = f32::from_le_bytes([chunk[0], chunk[1], chunk[2], chunk[3]]);
    }
}

/// Bits of [`StepHeader::flags`].
pub mod step_flags {
    /// First step of an episode (action zeros, reward 0, discount 1).
    pub const FIRST: u8 = 1;
    /// Last step of an episode ended by the task (discount 0).
    pub const TERMINAL: u8 = 2;
    /// Last step of an episode cut by a time limit or a dead actor (discount kept).
    pub const TRUNCATED: u8 = 4;
    /// The task's success condition holds at this step.
    pub const SUCCESS: u8 = 8;
    /// Every defined bit.
    pub const ALL: u8 = FIRST | TERMINAL | TRUNCATED | SUCCESS;
}

/// User header of one step on the `steps` service; the payload is laid out by
/// [`StepLayout`].
#[derive(
    Debug, Clone, Copy, PartialEq, ZeroCopySend, Default, serde::Serialize, serde::Deserialize,
)]
#[type_name("mmrl.StepHeader.v1")]
#[repr(C)]
pub struct StepHeader {
    /// [`SCHEMA_VERSION`] of the writer.
    pub schema_version: u32,
    /// Actor process index (0-based).
    pub actor: u32,
    /// Environment slot inside the actor.
    pub env_slot: u32,
    /// Step index within the episode (0 on the first step).
    pub step_index: u32,
    /// Episode number of this (actor, slot): the actor process's first number
    /// ([`crate::validate::episode_base`]) plus its count of the slot's episodes, so
    /// unique across the actor's restarts; increasing within one process.
    pub episode: u64,
    /// Version of the policy weights that chose the action leading here.
    pub policy_version: u64,
    /// [`EnvSpec::layout_hash`] of the writer.
    pub layout_hash: u64,
    /// Reward received on arriving at this step.
    pub reward: f32,
    /// Discount received on arriving (0 at a terminal).
    pub discount: f32,
    /// [`step_flags`] bits.
    pub flags: u8,
    /// Zero.
    pub reserved: [u8; 7],
}

impl StepHeader {
    /// A zeroed header carrying this schema's version.
    pub fn versioned() -> Self {
        StepHeader {
            schema_version: SCHEMA_VERSION,
            ..Default::default()
        }
    }

    /// True when the flag bit is set.
    pub fn has(&self, flag: u8) -> bool {
        self.flags & flag != 0
    }
}

/// Which kind of batch a [`SampleRequest`] asks for.
pub mod sample_kind {
    /// n-step transitions (MERL, DDPG, SAC).
    pub const TRANSITIONS: u32 = 1;
    /// Contiguous sub-sequences (CoRAL).
    pub const SEQUENCES: u32 = 2;
}

/// A learner's request on the `sample` service.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Default)]
#[type_name("mmrl.SampleRequest.v1")]
#[repr(C)]
pub struct SampleRequest {
    /// [`SCHEMA_VERSION`] of the writer.
    pub schema_version: u32,
    /// A [`sample_kind`] value.
    pub kind: u32,
    /// Items in the batch.
    pub batch: u32,
    /// n of the n-step return (transitions).
    pub n_step: u32,
    /// Sub-sequence length (sequences).
    pub sequence_len: u32,
    /// How long the server may wait (rate limiter) before answering with a timeout.
    pub timeout_ms: u32,
    /// Discount of the n-step return (transitions).
    pub gamma: f32,
    /// The observation modalities to send, a [`modality_bits`] mask; 0 sends every one
    /// (the arrays of the others are left out of the batch and never copied).
    pub modalities: u32,
    /// Echoed in the response.
    pub request_id: u64,
    /// [`EnvSpec::layout_hash`] the learner expects.
    pub layout_hash: u64,
}

/// Bits of [`SampleRequest::modalities`].
pub mod modality_bits {
    /// Frames (`obs`, `next_obs`, `frames`).
    pub const IMAGE: u32 = 1;
    /// Proprioception (`proprio`, `next_proprio`).
    pub const PROPRIO: u32 = 2;
    /// Privileged state (`state`, `next_state`).
    pub const STATE: u32 = 4;
    /// Every modality.
    pub const ALL: u32 = IMAGE | PROPRIO | STATE;
    /// The sampled items' `key` and (transitions) `priority_weight` arrays. No learner
    /// asks for them: priorities are not updated over IPC (the papers' agents sample
    /// uniformly); the replay's tests check what was sampled through them.
    pub const ITEM_INFO: u32 = 8;
    /// Every array a batch can carry (what a mask of 0 asks for).
    pub const EVERYTHING: u32 = ALL | ITEM_INFO;

    /// Whether a request's mask (`0` = every modality) asks for `bit`.
    pub fn wants(mask: u32, bit: u32) -> bool {
        mask == 0 || mask & bit != 0
    }
}

/// Element type of one array of a batch.
pub mod dtype {
    /// u8 (frames).
    pub const U8: u32 = 1;
    /// f32 (vectors, rewards, discounts).
    pub const F32: u32 = 2;
    /// u64 (keys for priority updates).
    pub const U64: u32 = 3;

    /// Bytes of one element, or None for an unknown dtype.
    pub fn size(dtype: u32) -> Option<usize> {
        match dtype {
            U8 => Some(1),
            F32 => Some(4),
            U64 => Some(8),
            _ => None,
        }
    }
}

/// Names of the arrays in batch responses (the [`ArrayDesc::name`] values).
///
/// Transitions (`batch` B, frame stack S, frame C×H×W): `obs` u8 [B, S·C, H, W],
/// `proprio` f32 [B, P], `state` f32 [B, X], `action` f32 [B, A], `reward` f32 [B]
/// (discounted n-step sum), `discount` f32 [B] (γ^k times the product of step discounts,
/// 0 after a terminal), `next_obs`, `next_proprio`, `next_state` like their firsts, and
/// `key` u64 [B] (item keys), `priority_weight` f32 [B] (these two only for a request
/// asking for [`modality_bits::ITEM_INFO`]).
///
/// Sequences (B sub-sequences of length L): `frames` u8 [B, L, C, H, W], `proprio` f32
/// [B, L, P], `state` f32 [B, L, X], `action` f32 [B, L, A] (the action leading to each
/// step), `reward` f32 [B, L], `discount` f32 [B, L], `first` u8 [B, L], `terminal` u8
/// [B, L], `key` u64 [B] (only for [`modality_bits::ITEM_INFO`]).
pub mod array_names {
    /// Transitions: the frame stack at t, u8 [B, S·C, H, W].
    pub const OBS: &str = "obs";
    /// Proprio vectors, f32 [B, P] (sequences: [B, L, P]).
    pub const PROPRIO: &str = "proprio";
    /// Privileged state vectors, f32 [B, X] (sequences: [B, L, X]).
    pub const STATE: &str = "state";
    /// Actions, f32 [B, A] (sequences: [B, L, A], the action leading to each step).
    pub const ACTION: &str = "action";
    /// Transitions: the discounted n-step reward sum, f32 [B] (sequences: each step's
    /// reward, [B, L]).
    pub const REWARD: &str = "reward";
    /// Transitions: γ^k times the product of step discounts, 0 after a terminal, f32 [B]
    /// (sequences: each step's discount, [B, L]).
    pub const DISCOUNT: &str = "discount";
    /// Transitions: the frame stack at t+k, like `obs`.
    pub const NEXT_OBS: &str = "next_obs";
    /// Transitions: the proprio vector at t+k, like `proprio`.
    pub const NEXT_PROPRIO: &str = "next_proprio";
    /// Transitions: the state vector at t+k, like `state`.
    pub const NEXT_STATE: &str = "next_state";
    /// Item keys, u64 [B] (only for a request asking for `modality_bits::ITEM_INFO`).
    pub const KEY: &str = "key";
    /// Transitions: importance weights of the prioritized selector, f32 [B] (1 with the
    /// other selectors).
    pub const PRIORITY_WEIGHT: &str = "priority_weight";
    /// Sequences: the frames, u8 [B, L, C, H, W].
    pub const FRAMES: &str = "frames";
    /// Sequences: 1 at an episode's first step, u8 [B, L].
    pub const FIRST: &str = "first";
    /// Sequences: 1 at a terminal step, u8 [B, L].
    pub const TERMINAL: &str = "terminal";
}

/// Most arrays one batch response carries.
pub const MAX_ARRAYS: usize = 16;
/// Most dimensions of one array.
pub const MAX_DIMS: usize = 6;
/// Length of an array name.
pub const ARRAY_NAME_LEN: usize = 16;

/// Where one array of a batch lies in the response slice.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend, Default)]
#[type_name("mmrl.ArrayDesc.v1")]
#[repr(C)]
pub struct ArrayDesc {
    /// Name, ASCII, NUL-padded (`obs`, `action`, `reward`, ...).
    pub name: [u8; ARRAY_NAME_LEN],
    /// A [`dtype`] value.
    pub dtype: u32,
    /// Number of used entries of `shape`.
    pub ndim: u32,
    /// Shape (row-major), entries past `ndim` are 0.
    pub shape: [u32; MAX_DIMS],
    /// Byte offset in the response slice.
    pub offset: u64,
}

/// Status of a batch response.
pub mod batch_status {
    /// The arrays are valid.
    pub const OK: u32 = 0;
    /// The rate limiter or an empty table held the request past its timeout.
    pub const TIMEOUT: u32 = 1;
    /// The request was malformed or did not match the table (see `detail`).
    pub const REJECTED: u32 = 2;
    /// The server is shutting down.
    pub const SHUTDOWN: u32 = 3;
}

/// Header of one batch response on the `sample` service.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Default)]
#[type_name("mmrl.BatchHeader.v1")]
#[repr(C)]
pub struct BatchHeader {
    /// [`SCHEMA_VERSION`] of the writer.
    pub schema_version: u32,
    /// A [`batch_status`] value.
    pub status: u32,
    /// Used entries of `arrays`.
    pub array_count: u32,
    /// A rejection-reason code when status is REJECTED.
    pub detail: u32,
    /// The request's id.
    pub request_id: u64,
    /// [`EnvSpec::layout_hash`] of the server's table.
    pub layout_hash: u64,
    /// Total bytes of the response slice that the arrays use.
    pub total_bytes: u64,
    /// The arrays.
    pub arrays: [ArrayDesc; MAX_ARRAYS],
}

/// Header of one weight broadcast on the `weights` service; the payload is every
/// parameter as f32, in VarStore name order.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend, Default, serde::Serialize, serde::Deserialize,
)]
#[type_name("mmrl.WeightsHeader.v3")]
#[repr(C)]
pub struct WeightsHeader {
    /// [`SCHEMA_VERSION`] of the writer.
    pub schema_version: u32,
    /// Which start of the run's learner took these weights: 1 for its first, one more at
    /// each restart or resume (0: not known, a policy file exported from a checkpoint). A
    /// restarted learner goes on from its last checkpoint, so it publishes again version
    /// numbers its predecessor had already published after that checkpoint, with other
    /// weights: weights are newer than others when their `(learner_start, version)` is
    /// greater ([`WeightsHeader::is_newer_than`]), never by `version` alone.
    pub learner_start: u32,
    /// Policy version, increasing from 1 within one learner start.
    pub version: u64,
    /// Learner updates done when these weights were taken.
    pub learner_step: u64,
    /// Number of f32 parameters in the payload.
    pub parameter_count: u64,
    /// Hash of the parameter names and shapes (the network layout).
    pub layout_hash: u64,
    /// [`EnvSpec::layout_hash`] of the run.
    pub env_layout_hash: u64,
    /// The run's env steps (agent steps, all actors together) inserted into the replay
    /// when these weights were taken: actors follow it, not their own count, for the
    /// uniform-action phase and the exploration schedule.
    pub env_steps: u64,
}

impl WeightsHeader {
    /// Whether these weights come after weights of `learner_start` and `version`: a later
    /// learner start, or a later version of the same start.
    pub fn is_newer_than(&self, learner_start: u32, version: u64) -> bool {
        (self.learner_start, self.version) > (learner_start, version)
    }
}

/// One finished episode, on the `episodes` service.
#[derive(
    Debug, Clone, Copy, PartialEq, ZeroCopySend, Default, serde::Serialize, serde::Deserialize,
)]
#[type_name("mmrl.EpisodeStats.v1")]
#[repr(C)]
pub struct EpisodeStats {
    /// [`SCHEMA_VERSION`] of the writer.
    pub schema_version: u32,
    /// Actor process index.
    pub actor: u32,
    /// Environment slot inside the actor.
    pub env_slot: u32,
    /// Steps in the episode (agent steps, after action repeat).
    pub length: u32,
    /// This actor process's count of the slot's episodes before this one (0: its first;
    /// the steps' `episode` adds the process's base to it).
    pub episode: u64,
    /// Policy version at the episode's end.
    pub policy_version: u64,
    /// Env steps this actor had taken in all when the episode ended.
    pub actor_env_steps: u64,
    /// Undiscounted return.
    pub episode_return: f64,
    /// 1 when the task's success condition held at any step.
    pub success: u8,
    /// 1 for an evaluation episode (deterministic policy, not stored in the replay).
    pub eval: u8,
    /// 1 when the episode ended by the time limit, 0 at a terminal.
    pub truncated: u8,
    /// Zero.
    pub reserved: [u8; 5],
}

/// Slots of a rejection count (`ReplayStats::rejected_by_reason`): one per
/// [`crate::validate::Rejection`] code, then the replay table's own refusals.
pub const REJECTION_SLOTS: usize = 16;

/// Replay-server telemetry, published beside the episodes.
#[derive(
    Debug, Clone, Copy, PartialEq, ZeroCopySend, Default, serde::Serialize, serde::Deserialize,
)]
#[type_name("mmrl.ReplayStats.v3")]
#[repr(C)]
pub struct ReplayStats {
    /// [`SCHEMA_VERSION`] of the writer.
    pub schema_version: u32,
    /// Zero.
    pub reserved: u32,
    /// Steps stored now.
    pub size: u64,
    /// Bytes stored now.
    pub bytes: u64,
    /// Steps inserted since start.
    pub inserts: u64,
    /// Items sampled since start.
    pub samples: u64,
    /// Times an inserting actor was held back by the rate limiter.
    pub insert_waits: u64,
    /// Times a sample request was held back by the rate limiter.
    pub sample_waits: u64,
    /// Steps rejected by validation, all reasons.
    pub rejected: u64,
    /// Rejections per slot of [`crate::validate::RejectionCounts`] (a
    /// [`crate::validate::Rejection::code`], then the table's own refusals).
    pub rejected_by_reason: [u64; REJECTION_SLOTS],
    /// Sample requests the server holds now (waiting for the limiter or queued).
    pub pending_requests: u64,
    /// Steps dropped because they came from a replaced publisher of their actor (a killed
    /// actor's queued steps that arrived after its restart's first step).
    pub stale_dropped: u64,
    /// Steps dropped because the replay already held them (a host bridge's resend to a
    /// restarted hub, whose acknowledgement was lost): `replay/dropped_repeat`.
    pub repeats_dropped: u64,
}

/// Event ids on the `control` service. (DESIGN.md's PAUSE and RESUME were never sent or
/// handled by any process; they are not defined until they work end to end.)
pub mod control_event {
    /// Every process shuts down cleanly (checkpoints flushed).
    pub const SHUTDOWN: usize = 1;
}

/// 64-bit FNV-1a, for layout hashes (stable across processes and builds).
#[derive(Debug, Clone, Copy)]
pub struct Fnv1a(u64);

impl Fnv1a {
    /// A fresh hasher.
    pub fn new() -> Self {
        Fnv1a(0xcbf2_9ce4_8422_2325)
    }

    /// Feeds bytes.
    pub fn write(&mut self, bytes: &[u8]) {
        for &byte in bytes {
            self.0 ^= u64::from(byte);
            self.0 = self.0.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }

    /// The hash.
    pub fn finish(&self) -> u64 {
        self.0
    }
}

impl Default for Fnv1a {
    fn default() -> Self {
        Self::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(task: &str, proprio: u32) -> EnvSpec {
        EnvSpec::new(&EnvSpecParams {
            task,
            image: (3, 84, 84),
            proprio_size: proprio,
            state_size: 17,
            action_low: &[-1.0; 6],
            action_high: &[1.0; 6],
            frame_stack: 3,
        })
        .unwrap()
    }

    #[test]
    fn layout_hash_changes_with_every_field() {
        let base = spec("dmc/cheetah-run", 8);
        assert_eq!(base.layout_hash, base.compute_layout_hash());
        assert_ne!(base.layout_hash, spec("dmc/cheetah-run", 9).layout_hash);
        assert_ne!(base.layout_hash, spec("dmc/walker-walk", 8).layout_hash);
        let mut other = base;
        other.action_high[0] = 2.0;
        assert_ne!(base.layout_hash, other.compute_layout_hash());
    }

    #[test]
    fn bad_specs_are_refused() {
        let too_many = [0.0f32; MAX_ACTION + 1];
        let mut params = EnvSpecParams {
            task: "x",
            image: (3, 84, 84),
            proprio_size: 1,
            state_size: 1,
            action_low: &too_many,
            action_high: &too_many,
            frame_stack: 3,
        };
        assert_eq!(
            EnvSpec::new(&params),
            Err(SpecError::ActionTooLarge(MAX_ACTION + 1))
        );
        params.action_low = &[1.0];
        params.action_high = &[-1.0];
        assert!(matches!(
            EnvSpec::new(&params),
            Err(SpecError::BadBound { index: 0, .. })
        ));
        params.action_high = &[f32::NAN];
        assert!(matches!(
            EnvSpec::new(&params),
            Err(SpecError::BadBound { .. })
        ));
        params.action_low = &[-1.0];
        params.action_high = &[1.0];
        params.frame_stack = 0;
        assert_eq!(
            EnvSpec::new(&params),
            Err(SpecError::Zero {
                field: "frame_stack"
            })
        );
    }

    #[test]
    fn a_spec_without_an_image_has_no_frame_bytes_and_a_partial_image_is_refused() {
        let mut params = EnvSpecParams {
            task: "dmc/cartpole-swingup",
            image: NO_IMAGE,
            proprio_size: 2,
            state_size: 3,
            action_low: &[-1.0],
            action_high: &[1.0],
            frame_stack: 3,
        };
        let blind = EnvSpec::new(&params).unwrap();
        assert!(!blind.has_image());
        assert_eq!(blind.frame_bytes(), 0);
        let layout = blind.step_layout();
        assert_eq!(
            (layout.frame_len, layout.proprio_offset, layout.total),
            (0, 0, 4 * (2 + 3 + 1))
        );
        assert!(blind.to_string().contains("image: none"), "{blind}");
        params.image = (3, 8, 8);
        let seeing = EnvSpec::new(&params).unwrap();
        assert!(seeing.has_image());
        assert_ne!(
            blind.layout_hash, seeing.layout_hash,
            "an image-less spec is another layout"
        );
        params.image = (3, 0, 8);
        let err = EnvSpec::new(&params).unwrap_err();
        assert_eq!(
            err,
            SpecError::PartialImage {
                channels: 3,
                height: 0,
                width: 8
            }
        );
        assert!(err.to_string().contains("3x0x8"), "{err}");
    }

    #[test]
    fn step_layout_round_trips() {
        let spec = spec("dmc/cheetah-run", 8);
        let layout = spec.step_layout();
        assert_eq!(layout.total, 84 * 84 * 3 + 4 * (8 + 17 + 6));
        let frame: Vec<u8> = (0..layout.frame_len).map(|i| (i % 251) as u8).collect();
        let proprio: Vec<f32> = (0..8).map(|i| i as f32 * 0.5).collect();
        let state: Vec<f32> = (0..17).map(|i| -(i as f32)).collect();
        let action = [0.1f32, -0.2, 0.3, -0.4, 0.5, -0.6];
        let mut out = vec![0u8; layout.total];
        layout
            .write(&mut out, &frame, &proprio, &state, &action)
            .unwrap();
        assert_eq!(layout.frame(&out), &frame[..]);
        let mut p = vec![0.0; 8];
        layout.proprio(&out, &mut p);
        assert_eq!(p, proprio);
        let mut s = vec![0.0; 17];
        layout.state(&out, &mut s);
        assert_eq!(s, state);
        let mut a = vec![0.0; 6];
        layout.action(&out, &mut a);
        assert_eq!(a, action);
        let err = layout
            .write(&mut out, &frame, &proprio[..7], &state, &action)
            .unwrap_err();
        assert_eq!(
            err,
            LayoutError {
                part: "proprio",
                got: 7,
                want: 8
            }
        );
    }

    #[test]
    fn display_names_the_task_and_hash() {
        let text = spec("dmc/cheetah-run", 8).to_string();
        assert!(
            text.contains("dmc/cheetah-run") && text.contains("layout_hash"),
            "{text}"
        );
    }
}
