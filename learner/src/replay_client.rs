//! The learner's side of the replay server over iceoryx2 (`mmrl_shared::ipc`): sample
//! requests for n-step transitions, parsed into [`Batch`]es by
//! [`crate::batch::parse_transitions`], and for sub-sequences (CoRAL), parsed into
//! [`SequenceBatch`]es by [`crate::sequences::parse_sequences`]; the replay's stats (inserted steps, for σ
//! schedules and metrics); and weight publishing to the actors ([`publish_weights`], the
//! one function that puts weights on the wire).

use std::time::{Duration, Instant};

use iceoryx2::port::client::Client;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::service::port_factory::PortFactory as _;
use mmrl_shared::ipc::{self, RunIpc, Service};
use mmrl_shared::wire::{
    BatchHeader, EnvSpec, ReplayStats, SCHEMA_VERSION, SampleRequest, WeightsHeader, sample_kind,
};

use crate::batch::{Batch, BatchError, BatchSpec, parse_transitions};
use crate::sequences::{SequenceBatch, SequenceSpec, parse_sequences};

/// Why talking to the replay failed.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error(transparent)]
    Ipc(#[from] ipc::IpcError),
    #[error("sample request failed: {0}")]
    Send(String),
    #[error("no batch response within {0:?}")]
    NoResponse(Duration),
    #[error("stopped while waiting for a batch")]
    Stopped,
    #[error(transparent)]
    Batch(#[from] BatchError),
    #[error("weights publish failed: {0}")]
    Publish(String),
    #[error("this batch source does not serve {0}")]
    Unsupported(&'static str),
}

/// Parses one batch response (header and bytes) into a batch of some kind.
type ParseFn<'a, T> = dyn Fn(&BatchHeader, &[u8]) -> Result<T, BatchError> + 'a;

/// Where batches come from: the replay server, or a generator in-process (tests,
/// benchmarks).
pub trait BatchSource {
    /// The next batch (blocking up to the source's timeout).
    fn next_batch(&mut self) -> Result<Batch, ReplayError>;
    /// The next batch of sub-sequences (CoRAL), for sources that serve them.
    fn next_sequences(&mut self) -> Result<SequenceBatch, ReplayError> {
        Err(ReplayError::Unsupported("sub-sequences"))
    }
    /// Env steps inserted so far, as far as the source knows.
    fn env_steps(&mut self) -> u64;
    /// The replay's latest stats, when the source has a replay.
    fn replay_stats(&mut self) -> Option<ReplayStats> {
        None
    }
}

/// A sample client of the run's replay server.
pub struct ReplaySource {
    ipc: RunIpc,
    client: Client<Service, SampleRequest, (), [u8], BatchHeader>,
    stats: Subscriber<Service, ReplayStats, ()>,
    spec: BatchSpec,
    sequences: Option<SequenceSpec>,
    n_step: u32,
    gamma: f32,
    timeout: Duration,
    next_id: u64,
    last_stats: Option<ReplayStats>,
    stop: Option<&'static std::sync::atomic::AtomicBool>,
}

impl std::fmt::Debug for ReplaySource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ReplaySource").field("run", &self.ipc.run_id()).field("spec", &self.spec).finish()
    }
}

impl ReplaySource {
    /// Connects to run `ipc`'s replay for batches of `spec`.
    pub fn connect(
        ipc: RunIpc,
        env: &EnvSpec,
        spec: BatchSpec,
        n_step: u32,
        gamma: f32,
        timeout: Duration,
    ) -> Result<Self, ReplayError> {
        let sample = ipc.sample(env)?;
        let label = sample.name().to_string();
        let client = ipc::port(&label, "client", sample.client_builder().create())?;
        let stats_service = ipc.replay_stats()?;
        let stats_label = stats_service.name().to_string();
        let stats = ipc::port(&stats_label, "subscriber", stats_service.subscriber_builder().create())?;
        Ok(ReplaySource {
            ipc,
            client,
            stats,
            spec,
            sequences: None,
            n_step,
            gamma,
            timeout,
            next_id: 1,
            last_stats: None,
            stop: None,
        })
    }

    /// The latest replay stats seen.
    pub fn stats(&mut self) -> Option<ReplayStats> {
        while let Ok(Some(sample)) = self.stats.receive() {
            self.last_stats = Some(*sample);
        }
        self.last_stats
    }

    /// Makes [`BatchSource::next_sequences`] ask the replay for sub-sequences of `spec`.
    pub fn with_sequences(mut self, spec: SequenceSpec) -> Self {
        self.sequences = Some(spec);
        self
    }

    /// Makes waiting for a batch give up (with [`ReplayError::Stopped`]) once `stop` is set.
    pub fn with_stop(mut self, stop: &'static std::sync::atomic::AtomicBool) -> Self {
        self.stop = Some(stop);
        self
    }

    fn stopped(&self) -> bool {
        self.stop.is_some_and(|s| s.load(std::sync::atomic::Ordering::SeqCst))
    }

    /// Sends one request and waits for its answer: `Some(batch)`, or `None` when the
    /// server answered TIMEOUT. A request sent while no server is connected (the replay
    /// server still starting, or restarting) reaches nobody: it waits for a server and
    /// sends again.
    fn request_once<T>(
        &mut self,
        request: &SampleRequest,
        parse: &ParseFn<'_, T>,
    ) -> Result<Option<T>, ReplayError> {
        let pending = loop {
            if self.stopped() {
                return Err(ReplayError::Stopped);
            }
            let pending = self.client.send_copy(*request).map_err(|e| ReplayError::Send(format!("{e:?}")))?;
            if pending.number_of_server_connections() > 0 {
                break pending;
            }
            let _ = self.ipc.node().wait(Duration::from_millis(20));
        };
        let start = Instant::now();
        // The server answers within the request's timeout; allow it a margin.
        let deadline = self.timeout + Duration::from_secs(2);
        // Poll fast at first (a batch is usually ready in well under a millisecond), then
        // back off to 1 ms so that a learner held by the rate limiter stays idle.
        let mut idle = Duration::from_micros(50);
        loop {
            match pending.receive() {
                Ok(Some(response)) => {
                    let header = *response.user_header();
                    return match parse(&header, response.payload()) {
                        Ok(batch) => Ok(Some(batch)),
                        Err(BatchError::Timeout) => Ok(None),
                        Err(e) => Err(e.into()),
                    };
                }
                // The server went away with the request (it was killed, and a restarted
                // one does not know it): send it again to whichever server is there.
                Ok(None) if !pending.is_connected() && !pending.has_response() => {
                    tracing::warn!("learner/replay_lost: the replay server dropped the request; sending it again");
                    return self.request_once(request, parse);
                }
                Ok(None) => {}
                Err(e) => return Err(ReplayError::Send(format!("{e:?}"))),
            }
            if self.stopped() {
                return Err(ReplayError::Stopped);
            }
            if start.elapsed() > deadline {
                return Err(ReplayError::NoResponse(deadline));
            }
            let _ = self.ipc.node().wait(idle);
            idle = (idle * 2).min(Duration::from_millis(1));
        }
    }

    /// The node, for publishing ports on the same run.
    pub fn ipc(&self) -> &RunIpc {
        &self.ipc
    }
}

impl BatchSource for ReplaySource {
    fn next_batch(&mut self) -> Result<Batch, ReplayError> {
        let request = SampleRequest {
            schema_version: SCHEMA_VERSION,
            kind: sample_kind::TRANSITIONS,
            batch: self.spec.batch as u32,
            n_step: self.n_step,
            sequence_len: 0,
            timeout_ms: self.timeout.as_millis().min(u128::from(u32::MAX)) as u32,
            gamma: self.gamma,
            reserved: 0,
            request_id: self.next_id,
            layout_hash: self.spec.layout_hash,
        };
        self.next_id += 1;
        let spec = self.spec.clone();
        self.request_until_served(&request, &|header, bytes| parse_transitions(header, bytes, &spec))
    }

    fn next_sequences(&mut self) -> Result<SequenceBatch, ReplayError> {
        let spec = self.sequences.clone().ok_or(ReplayError::Unsupported("sub-sequences (no sequence spec given)"))?;
        let request = SampleRequest {
            schema_version: SCHEMA_VERSION,
            kind: sample_kind::SEQUENCES,
            batch: spec.batch as u32,
            n_step: 0,
            sequence_len: spec.len as u32,
            timeout_ms: self.timeout.as_millis().min(u128::from(u32::MAX)) as u32,
            gamma: 0.0,
            reserved: 0,
            request_id: self.next_id,
            layout_hash: spec.layout_hash,
        };
        self.next_id += 1;
        self.request_until_served(&request, &|header, bytes| parse_sequences(header, bytes, &spec))
    }

    fn env_steps(&mut self) -> u64 {
        self.stats().map_or(0, |stats| stats.inserts)
    }

    fn replay_stats(&mut self) -> Option<ReplayStats> {
        self.stats()
    }
}

impl ReplaySource {
    /// Sends `request` until the replay serves it (a TIMEOUT answer, the rate limiter
    /// holding it back, is asked again).
    fn request_until_served<T>(
        &mut self,
        request: &SampleRequest,
        parse: &ParseFn<'_, T>,
    ) -> Result<T, ReplayError> {
        let mut last_log = Instant::now();
        loop {
            match self.request_once(request, parse)? {
                Some(batch) => return Ok(batch),
                // The rate limiter held the request past its timeout (the table is below
                // `min_size_to_sample`, or the learner is ahead of the actors): ask again.
                None => {
                    if last_log.elapsed() > Duration::from_secs(30) {
                        tracing::info!(stats = ?self.stats().map(|s| s.size), "learner/batch_wait: the replay holds requests back");
                        last_log = Instant::now();
                    }
                }
            }
        }
    }
}

/// The learner's weights publisher (latest-only service).
pub type WeightsPublisher = Publisher<Service, [f32], WeightsHeader>;

/// Opens the run's weights publisher for `parameter_count` f32s.
pub fn weights_publisher(ipc: &RunIpc, parameter_count: usize) -> Result<WeightsPublisher, ReplayError> {
    let service = ipc.weights()?;
    let label = service.name().to_string();
    Ok(ipc::port(&label, "publisher", service.publisher_builder().initial_max_slice_len(parameter_count).create())?)
}

/// What one weights message says about itself.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WeightsVersion {
    /// Policy version, increasing from 1.
    pub version: u64,
    /// Learner updates done.
    pub learner_step: u64,
    /// Network layout hash (`nets::weights_layout_hash`).
    pub layout_hash: u64,
    /// The run's `EnvSpec::layout_hash`.
    pub env_layout_hash: u64,
}

/// Publishes actor weights: the one function that puts weights on the wire.
pub fn publish_weights(
    publisher: &WeightsPublisher,
    weights: &[f32],
    version: WeightsVersion,
) -> Result<(), ReplayError> {
    let mut sample =
        publisher.loan_slice_uninit(weights.len()).map_err(|e| ReplayError::Publish(format!("{e:?}")))?;
    *sample.user_header_mut() = WeightsHeader {
        schema_version: SCHEMA_VERSION,
        reserved: 0,
        version: version.version,
        learner_step: version.learner_step,
        parameter_count: weights.len() as u64,
        layout_hash: version.layout_hash,
        env_layout_hash: version.env_layout_hash,
    };
    sample.write_from_slice(weights).send().map_err(|e| ReplayError::Publish(format!("{e:?}")))?;
    Ok(())
}
