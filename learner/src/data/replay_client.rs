//! The learner's side of the replay server over iceoryx2 (`mmrl_shared::ipc`): sample
//! requests for n-step transitions, parsed by [`crate::data::batch::parse_transitions`], or for
//! sub-sequences (CoRAL), parsed by [`crate::data::sequences::parse_sequences`], delivered as
//! [`Batch`]es of the one kind its agent samples; the replay's stats (inserted steps, for
//! σ schedules and metrics); and weight publishing to the actors ([`publish_weights`], the
//! one function that puts weights on the wire).

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use mmrl_shared::ipc::wake::Wake;
use mmrl_shared::ipc::{self, RunIpc, RunLimits};
use mmrl_shared::nets::{Modality, ObsDims};
use mmrl_shared::wire::{
    BatchHeader, EnvSpec, ReplayStats, SCHEMA_VERSION, SampleRequest, WeightsHeader, modality_bits,
    sample_kind,
};

use crate::data::batch::{BatchError, BatchSpec, parse_transitions};
use crate::data::sequences::{SequenceSpec, parse_sequences};
pub use crate::data::source::{Batch, BatchSource, ReplayError};
use crate::data::source::{SampleKind, Sampling};

/// What a learner asks the replay for: the one kind of batch its agent samples.
#[derive(Debug, Clone, PartialEq)]
pub enum Request {
    /// n-step transitions of `spec`, the return summed over `n_step` rewards by `gamma`.
    Transitions {
        /// Sizes and modalities.
        spec: BatchSpec,
        /// n of the n-step return.
        n_step: u32,
        /// Discount γ.
        gamma: f32,
    },
    /// Sub-sequences of `spec`.
    Sequences(SequenceSpec),
}

impl Request {
    /// The request for an agent's `sampling` in a run of `env` (transitions carry the
    /// stacked frames, sub-sequences single frames).
    pub fn for_sampling(sampling: &Sampling, env: &EnvSpec) -> Self {
        let dims = ObsDims::from_spec(env);
        match sampling.kind {
            SampleKind::Transitions { n_step, gamma } => Request::Transitions {
                spec: BatchSpec {
                    batch: sampling.batch,
                    dims,
                    modalities: sampling.modalities.clone(),
                    layout_hash: env.layout_hash,
                },
                n_step,
                gamma,
            },
            SampleKind::Sequences { len } => Request::Sequences(SequenceSpec {
                batch: sampling.batch,
                len,
                dims: ObsDims::one_frame(env),
                modalities: sampling.modalities.clone(),
                layout_hash: env.layout_hash,
            }),
        }
    }
}

/// The request's [`modality_bits`] mask for the modalities a learner reads (none listed:
/// every one), so the replay copies nothing the agent ignores.
pub fn modality_mask(modalities: &[Modality]) -> u32 {
    modalities
        .iter()
        .map(|modality| match modality {
            Modality::Image => modality_bits::IMAGE,
            Modality::Proprio => modality_bits::PROPRIO,
            Modality::State => modality_bits::STATE,
        })
        .fold(0, |mask, bit| mask | bit)
}

/// What the sampler thread asks for and how it hands batches over.
#[derive(Debug, Clone)]
struct SamplerPlan {
    run_id: String,
    limits: RunLimits,
    env: EnvSpec,
    request: Request,
    timeout: Duration,
    prefetch: usize,
    pin: bool,
}

/// One batch as the sampler thread delivers it: the id of the request that brought it.
type Delivered = Result<(u64, Batch), ReplayError>;

/// The running sampler thread.
struct Sampler {
    batches: std::sync::mpsc::Receiver<Delivered>,
    quit: std::sync::Arc<AtomicBool>,
    handle: Option<std::thread::JoinHandle<()>>,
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
            .field("request", &self.plan.request)
            .finish()
    }
}

impl ReplaySource {
    /// Connects to run `ipc`'s replay for batches of `request`, keeping `prefetch`
    /// requests in flight (at least 1, at most the service's 4 per client).
    pub fn connect(
        ipc: RunIpc,
        env: &EnvSpec,
        request: Request,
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
            request,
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

    /// Starts the sampler thread now, so that the first requests are in flight before the
    /// first batch is needed.
    pub fn prefetch(&mut self) -> Result<(), ReplayError> {
        if self.sampler.is_none() {
            self.sampler = Some(start_sampler(self.plan.clone(), self.stop)?);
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
}

impl BatchSource for ReplaySource {
    /// The next batch from the sampler thread (started at the first call), of the kind
    /// of its [`Request`].
    fn next_batch(&mut self) -> Result<Batch, ReplayError> {
        self.prefetch()?;
        let sampler = self.sampler.as_ref().ok_or(ReplayError::Stopped)?;
        let (request_id, batch) = sampler.batches.recv().map_err(|_| ReplayError::Stopped)??;
        self.last_request_id = request_id;
        Ok(batch)
    }

    fn env_steps(&mut self) -> u64 {
        self.stats().map_or(0, |stats| stats.inserts)
    }

    fn replay_stats(&mut self) -> Option<ReplayStats> {
        self.stats()
    }
}

/// Starts the sampler thread for the plan's kind of batches.
fn start_sampler(
    plan: SamplerPlan,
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
            if let Err(err) = sample_loop(&plan, &sender, &stopped) {
                let _ = sender.send(Err(err));
            }
        })
        .map_err(|e| ReplayError::Send(format!("cannot start the sampler thread: {e}")))?;
    Ok(Sampler {
        batches,
        quit,
        handle: Some(handle),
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
    sender: &std::sync::mpsc::SyncSender<Delivered>,
    stopped: &dyn Fn() -> bool,
) -> Result<(), ReplayError> {
    let ipc = RunIpc::join(&plan.run_id, "learner-sampler", plan.limits)?;
    // Each request wakes the replay (which sleeps until one comes); it wakes this thread
    // when it answered.
    let client = ipc.sample_client(&plan.env)?;
    let answers = ipc.wake_listener(Wake::Learner)?;
    let timeout_ms = plan.timeout.as_millis().min(u128::from(u32::MAX)) as u32;
    let request_for = |request_id: u64| match &plan.request {
        Request::Sequences(spec) => SampleRequest {
            modalities: modality_mask(&spec.modalities),
            schema_version: SCHEMA_VERSION,
            kind: sample_kind::SEQUENCES,
            batch: spec.batch as u32,
            n_step: 0,
            sequence_len: spec.len as u32,
            timeout_ms,
            gamma: 0.0,
            request_id,
            layout_hash: spec.layout_hash,
        },
        Request::Transitions {
            spec,
            n_step,
            gamma,
        } => SampleRequest {
            modalities: modality_mask(&spec.modalities),
            schema_version: SCHEMA_VERSION,
            kind: sample_kind::TRANSITIONS,
            batch: spec.batch as u32,
            n_step: *n_step,
            sequence_len: 0,
            timeout_ms,
            gamma: *gamma,
            request_id,
            layout_hash: spec.layout_hash,
        },
    };
    let parse = |header: &BatchHeader, bytes: &[u8]| -> Result<Batch, BatchError> {
        Ok(match &plan.request {
            Request::Sequences(spec) => {
                let batch = parse_sequences(header, bytes, spec)?;
                Batch::Sequences(if plan.pin { batch.pinned() } else { batch })
            }
            Request::Transitions { spec, .. } => {
                let batch = parse_transitions(header, bytes, spec)?;
                Batch::Transitions(if plan.pin { batch.pinned() } else { batch })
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
    /// This start of the learner in the run (`WeightsHeader::learner_start`).
    pub learner_start: u32,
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
    let header = WeightsHeader {
        schema_version: SCHEMA_VERSION,
        learner_start: version.learner_start,
        version: version.version,
        learner_step: version.learner_step,
        parameter_count: weights.len() as u64,
        layout_hash: version.layout_hash,
        env_layout_hash: version.env_layout_hash,
        env_steps: version.env_steps,
    };
    sender
        .publish(&header, weights)
        .map_err(|e| ReplayError::Publish(e.to_string()))
}
