//! The learner's side of the replay server over iceoryx2 (`mmrl_shared::ipc`): sample
//! requests for n-step transitions, parsed into [`Batch`]es by
//! [`crate::batch::parse_transitions`], and for sub-sequences (CoRAL), parsed into
//! [`SequenceBatch`]es by [`crate::sequences::parse_sequences`]; the replay's stats (inserted steps, for σ
//! schedules and metrics); and weight publishing to the actors ([`publish_weights`], the
//! one function that puts weights on the wire).

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use mmrl_shared::ipc::wake::Wake;
use mmrl_shared::ipc::{self, RunIpc, RunLimits};
use mmrl_shared::wire::{
    BatchHeader, EnvSpec, ReplayStats, SCHEMA_VERSION, SampleRequest, WeightsHeader, sample_kind,
};

use crate::batch::{Batch, BatchError, BatchSpec, parse_transitions};
use crate::sequences::{SequenceBatch, SequenceSpec, parse_sequences};

/// Why talking to the replay failed.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// Opening the run's iceoryx2 services or ports failed.
    #[error(transparent)]
    Ipc(#[from] ipc::IpcError),
    /// A sample request could not be sent or its response not received (or the sampler
    /// thread not started); says why.
    #[error("sample request failed: {0}")]
    Send(String),
    /// The oldest request in flight got no response within this time.
    #[error("no batch response within {0:?}")]
    NoResponse(Duration),
    /// The learner was told to stop (or the sampler thread ended) while it waited.
    #[error("stopped while waiting for a batch")]
    Stopped,
    /// The batch response was refused.
    #[error(transparent)]
    Batch(#[from] BatchError),
    /// Weights could not be put on the `weights` service; says why.
    #[error("weights publish failed: {0}")]
    Publish(String),
    /// The source serves no batches of this kind; holds the kind.
    #[error("this batch source does not serve {0}")]
    Unsupported(&'static str),
}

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

/// What the sampler thread asks for and how it hands batches over.
#[derive(Debug, Clone)]
struct SamplerPlan {
    run_id: String,
    limits: RunLimits,
    env: EnvSpec,
    spec: BatchSpec,
    sequences: Option<SequenceSpec>,
    n_step: u32,
    gamma: f32,
    timeout: Duration,
    prefetch: usize,
    pin: bool,
}

/// One batch as the sampler thread delivers it: the id of the request that brought it.
type Delivered = Result<(u64, Sampled), ReplayError>;

/// A batch of either kind.
enum Sampled {
    Transitions(Batch),
    Sequences(SequenceBatch),
}

/// The running sampler thread.
struct Sampler {
    batches: std::sync::mpsc::Receiver<Delivered>,
    quit: std::sync::Arc<AtomicBool>,
    handle: Option<std::thread::JoinHandle<()>>,
    sequences: bool,
}

impl Drop for Sampler {
    fn drop(&mut self) {
        self.quit.store(true, Ordering::SeqCst);
        // Unblock a thread waiting to hand over a batch.
        while self.batches.try_recv().is_ok() {}
        if let Some(handle) = self.handle.take() {
            let _ = handle.join();
        }
    }
}

/// A sample client of the run's replay server. A sampler thread with its own iceoryx2
/// node keeps `prefetch` requests in flight and parses each response as it arrives (into
/// pinned memory when the learner trains on CUDA), so that the replay assembles, and this
/// process copies and parses, the next batches while the current one trains. Batches are
/// handed over in the order they were requested, each exactly once.
pub struct ReplaySource {
    ipc: RunIpc,
    stats: ipc::ReplayStatsSubscriber,
    plan: SamplerPlan,
    sampler: Option<Sampler>,
    last_request_id: u64,
    last_stats: Option<ReplayStats>,
    stop: Option<&'static AtomicBool>,
}

impl std::fmt::Debug for ReplaySource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ReplaySource")
            .field("run", &self.ipc.run_id())
            .field("spec", &self.plan.spec)
            .finish()
    }
}

impl ReplaySource {
    /// Connects to run `ipc`'s replay for batches of `spec`, keeping `prefetch` requests
    /// in flight (at least 1, at most the service's 4 per client).
    #[allow(clippy::too_many_arguments)]
    pub fn connect(
        ipc: RunIpc,
        env: &EnvSpec,
        spec: BatchSpec,
        n_step: u32,
        gamma: f32,
        timeout: Duration,
        prefetch: usize,
    ) -> Result<Self, ReplayError> {
        // Opening the service here checks the spec against the replay's before training.
        let sample = ipc.sample(env)?;
        drop(sample);
        let stats = ipc.replay_stats_subscriber()?;
        let plan = SamplerPlan {
            run_id: ipc.run_id().to_string(),
            limits: ipc.limits(),
            env: *env,
            spec,
            sequences: None,
            n_step,
            gamma,
            timeout,
            prefetch: prefetch.clamp(1, ipc::SAMPLE_REQUESTS_PER_CLIENT),
            pin: false,
        };
        Ok(ReplaySource {
            ipc,
            stats,
            plan,
            sampler: None,
            last_request_id: 0,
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
        self.plan.sequences = Some(spec);
        self
    }

    /// Makes waiting for a batch give up (with [`ReplayError::Stopped`]) once `stop` is set.
    pub fn with_stop(mut self, stop: &'static AtomicBool) -> Self {
        self.stop = Some(stop);
        self
    }

    /// Parses batches into page-locked (pinned) host memory, so that the agent's copy to
    /// its CUDA device is asynchronous. Only where CUDA is available.
    pub fn with_pinned_memory(mut self, pin: bool) -> Self {
        self.plan.pin = pin && tch::Cuda::is_available();
        self
    }

    /// Starts the sampler thread now (for sub-sequences, or for transitions), so that the
    /// first requests are in flight before the first batch is needed.
    pub fn prefetch(&mut self, sequences: bool) -> Result<(), ReplayError> {
        if sequences && self.plan.sequences.is_none() {
            return Err(ReplayError::Unsupported(
                "sub-sequences (no sequence spec given)",
            ));
        }
        if self
            .sampler
            .as_ref()
            .is_some_and(|s| s.sequences != sequences)
        {
            self.sampler = None;
        }
        if self.sampler.is_none() {
            self.sampler = Some(start_sampler(self.plan.clone(), sequences, self.stop)?);
        }
        Ok(())
    }

    /// The id of the request whose batch was delivered last (ids count from 1).
    pub fn last_request_id(&self) -> u64 {
        self.last_request_id
    }

    /// The node, for publishing ports on the same run.
    pub fn ipc(&self) -> &RunIpc {
        &self.ipc
    }

    /// The next batch from the sampler thread (started at the first call).
    fn next(&mut self, sequences: bool) -> Result<Sampled, ReplayError> {
        self.prefetch(sequences)?;
        let sampler = self.sampler.as_ref().ok_or(ReplayError::Stopped)?;
        let (request_id, batch) = sampler.batches.recv().map_err(|_| ReplayError::Stopped)??;
        self.last_request_id = request_id;
        Ok(batch)
    }
}

impl BatchSource for ReplaySource {
    fn next_batch(&mut self) -> Result<Batch, ReplayError> {
        match self.next(false)? {
            Sampled::Transitions(batch) => Ok(batch),
            Sampled::Sequences(_) => Err(ReplayError::Unsupported(
                "transitions from a sequence sampler",
            )),
        }
    }

    fn next_sequences(&mut self) -> Result<SequenceBatch, ReplayError> {
        match self.next(true)? {
            Sampled::Sequences(batch) => Ok(batch),
            Sampled::Transitions(_) => Err(ReplayError::Unsupported(
                "sub-sequences from a transition sampler",
            )),
        }
    }

    fn env_steps(&mut self) -> u64 {
        self.stats().map_or(0, |stats| stats.inserts)
    }

    fn replay_stats(&mut self) -> Option<ReplayStats> {
        self.stats()
    }
}

/// Starts the sampler thread for batches of one kind.
fn start_sampler(
    plan: SamplerPlan,
    sequences: bool,
    stop: Option<&'static AtomicBool>,
) -> Result<Sampler, ReplayError> {
    // One parsed batch waits in the channel; `prefetch` more are requested behind it.
    let (sender, batches) = std::sync::mpsc::sync_channel(1);
    let quit = std::sync::Arc::new(AtomicBool::new(false));
    let thread_quit = quit.clone();
    let handle = std::thread::Builder::new()
        .name("learner-sampler".into())
        .spawn(move || {
            let stopped = || {
                thread_quit.load(Ordering::SeqCst) || stop.is_some_and(|s| s.load(Ordering::SeqCst))
            };
            if let Err(err) = sample_loop(&plan, sequences, &sender, &stopped) {
                let _ = sender.send(Err(err));
            }
        })
        .map_err(|e| ReplayError::Send(format!("cannot start the sampler thread: {e}")))?;
    Ok(Sampler {
        batches,
        quit,
        handle: Some(handle),
        sequences,
    })
}

/// A request in flight.
struct InFlight {
    request: SampleRequest,
    pending: ipc::PendingBatch,
    sent: Instant,
}

/// The sampler thread: keeps `plan.prefetch` requests in flight, hands their batches over
/// in request order, asks again for a request the rate limiter timed out (in its place),
/// and sends every request again to a restarted replay server.
fn sample_loop(
    plan: &SamplerPlan,
    sequences: bool,
    sender: &std::sync::mpsc::SyncSender<Delivered>,
    stopped: &dyn Fn() -> bool,
) -> Result<(), ReplayError> {
    let ipc = RunIpc::join(&plan.run_id, "learner-sampler", plan.limits)?;
    // Each request wakes the replay (which sleeps until one comes); it wakes this thread
    // when it answered.
    let client = ipc.sample_client(&plan.env)?;
    let answers = ipc.wake_listener(Wake::Learner)?;
    let timeout_ms = plan.timeout.as_millis().min(u128::from(u32::MAX)) as u32;
    let request_for = |request_id: u64| match (&plan.sequences, sequences) {
        (Some(spec), true) => SampleRequest {
            schema_version: SCHEMA_VERSION,
            kind: sample_kind::SEQUENCES,
            batch: spec.batch as u32,
            n_step: 0,
            sequence_len: spec.len as u32,
            timeout_ms,
            gamma: 0.0,
            reserved: 0,
            request_id,
            layout_hash: spec.layout_hash,
        },
        _ => SampleRequest {
            schema_version: SCHEMA_VERSION,
            kind: sample_kind::TRANSITIONS,
            batch: plan.spec.batch as u32,
            n_step: plan.n_step,
            sequence_len: 0,
            timeout_ms,
            gamma: plan.gamma,
            reserved: 0,
            request_id,
            layout_hash: plan.spec.layout_hash,
        },
    };
    let parse = |header: &BatchHeader, bytes: &[u8]| -> Result<Sampled, BatchError> {
        Ok(match (&plan.sequences, sequences) {
            (Some(spec), true) => {
                let batch = parse_sequences(header, bytes, spec)?;
                Sampled::Sequences(if plan.pin { batch.pinned() } else { batch })
            }
            _ => {
                let batch = parse_transitions(header, bytes, &plan.spec)?;
                Sampled::Transitions(if plan.pin { batch.pinned() } else { batch })
            }
        })
    };
    // Sends `request`, waiting for a server while none is connected (the replay server
    // still starting, or restarting: a request then reaches nobody).
    let send = |request: SampleRequest| -> Result<Option<InFlight>, ReplayError> {
        loop {
            if stopped() {
                return Ok(None);
            }
            let pending = client.send_copy(request)?;
            if pending.number_of_server_connections() > 0 {
                return Ok(Some(InFlight {
                    request,
                    pending,
                    sent: Instant::now(),
                }));
            }
            let _ = ipc.node().wait(Duration::from_millis(20));
        }
    };
    // The server answers within the request's timeout; allow it a margin.
    let deadline = plan.timeout + Duration::from_secs(2);
    let mut in_flight: std::collections::VecDeque<InFlight> = std::collections::VecDeque::new();
    let mut next_id = 1u64;
    let mut last_log = Instant::now();
    loop {
        while in_flight.len() < plan.prefetch {
            let Some(item) = send(request_for(next_id))? else {
                return Ok(());
            };
            in_flight.push_back(item);
            next_id += 1;
        }
        if stopped() {
            return Ok(());
        }
        let Some(front) = in_flight.front_mut() else {
            continue;
        };
        match front.pending.receive() {
            Ok(Some(response)) => {
                let header = *response.user_header();
                let parsed = parse(&header, response.payload());
                drop(response);
                match parsed {
                    Ok(batch) => {
                        let request_id = front.request.request_id;
                        in_flight.pop_front();
                        if sender.send(Ok((request_id, batch))).is_err() {
                            return Ok(());
                        }
                        continue;
                    }
                    // The rate limiter held it past its timeout (the table is below
                    // `min_size_to_sample`, or the learner is ahead of the actors): ask
                    // again, in its place.
                    Err(BatchError::Timeout) => {
                        if last_log.elapsed() > Duration::from_secs(30) {
                            tracing::info!("learner/batch_wait: the replay holds requests back");
                            last_log = Instant::now();
                        }
                        let request = front.request;
                        let Some(item) = send(request)? else {
                            return Ok(());
                        };
                        *front = item;
                        continue;
                    }
                    Err(e) => return Err(e.into()),
                }
            }
            // The server went away with the requests (it was killed, and a restarted one
            // does not know them): send each again to whichever server is there.
            Ok(None) if !front.pending.is_connected() && !front.pending.has_response() => {
                tracing::warn!(
                    "learner/replay_lost: the replay server dropped the requests; sending them again"
                );
                let requests: Vec<SampleRequest> =
                    in_flight.drain(..).map(|item| item.request).collect();
                for request in requests {
                    let Some(item) = send(request)? else {
                        return Ok(());
                    };
                    in_flight.push_back(item);
                }
                continue;
            }
            Ok(None) => {}
            Err(e) => return Err(ReplayError::Send(format!("{e:?}"))),
        }
        if front.sent.elapsed() > deadline {
            return Err(ReplayError::NoResponse(deadline));
        }
        // Asleep until the replay says it answered (a notification sent since the look
        // above is kept, so none is missed), or 100 ms to look at `stopped` and
        // at a replay that went away with the requests.
        ipc::wake::wait_events(&answers, Duration::from_millis(100))?;
    }
}

pub use mmrl_shared::ipc::WeightsSender;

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
    /// The run's env steps inserted into the replay so far (all actors).
    pub env_steps: u64,
}

/// Publishes actor weights and wakes the evaluators: the one function that puts weights
/// on the wire.
pub fn publish_weights(
    sender: &WeightsSender,
    weights: &[f32],
    version: WeightsVersion,
) -> Result<(), ReplayError> {
    let mut sample = sender
        .publisher()
        .loan_slice_uninit(weights.len())
        .map_err(|e| ReplayError::Publish(format!("{e:?}")))?;
    *sample.user_header_mut() = WeightsHeader {
        schema_version: SCHEMA_VERSION,
        reserved: 0,
        version: version.version,
        learner_step: version.learner_step,
        parameter_count: weights.len() as u64,
        layout_hash: version.layout_hash,
        env_layout_hash: version.env_layout_hash,
        env_steps: version.env_steps,
    };
    sample
        .write_from_slice(weights)
        .send()
        .map_err(|e| ReplayError::Publish(format!("{e:?}")))?;
    sender.sent();
    Ok(())
}
