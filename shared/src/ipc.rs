//! The iceoryx2 services of a run: the one place in the workspace that names them.
//!
//! Every service lives under `mmrl/<run-id>/` and every file a run creates carries the run's
//! own prefix ([`run_prefix`]), so two runs on one host never see each other and the
//! leftovers of a killed run can be found and removed by name. One function per service
//! opens or creates it with its settings:
//!
//! | service | pattern | settings |
//! |---|---|---|
//! | `steps` | pub/sub `[u8]` + [`StepHeader`] | slice = one step ([`StepLayout`]), publishers = actors (+ restarts), backpressure: publishers wait (bounded), no history |
//! | `sample` | request/response [`SampleRequest`] → `[u8]` + [`BatchHeader`] | one server, clients = learners, responses grow (power-of-two) up to the batch size |
//! | `weights` | pub/sub `[f32]` + [`WeightsHeader`] | latest only: history 1, buffer 1, overflow drops the older version |
//! | `episodes` | pub/sub [`EpisodeStats`] | buffer 1024, overflow drops the oldest (telemetry must never stall an actor) |
//! | `replay_stats` | pub/sub [`ReplayStats`] | latest only, beside the episodes |
//! | `control` | event | ids of [`crate::wire::control_event`] |
//! | `wake-replay`, `wake-learner`, `wake-actors` | event | ids of [`wake::wake_event`]: wake the role that waits ([`wake::Wake`]) |
//!
//! The `steps` and `sample` services carry the run's [`EnvSpec`] as service attributes; a
//! process that opens them with another spec is refused with [`IpcError::SpecMismatch`],
//! which prints both.
//!
//! Access control: iceoryx2 (built without its `dev_permissions` feature, as here) creates
//! every shared-memory segment and event socket of a run with mode 0600 and its static
//! service files 0400, owned by the creating user: other (non-root) users can neither open
//! nor write a run's memory. That is the strictest setting iceoryx2 offers; see
//! `docs/architecture.md` ("Access control").

use std::time::{Duration, Instant};

use iceoryx2::config::Config;
use iceoryx2::node::NodeView;
use iceoryx2::port::BackpressureAction;
use iceoryx2::port::backpressure_strategy::BackpressureStrategy;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::attribute::{AttributeKey, AttributeValue, AttributeVerifier};
use iceoryx2::service::ipc;
use iceoryx2::service::port_factory::{event, publish_subscribe, request_response};

use crate::wire::{
    BatchHeader, EnvSpec, EpisodeStats, ReplayStats, SampleRequest, StepHeader, StepLayout,
    WeightsHeader,
};

/// The iceoryx2 service flavour of every mmrl service (inter-process, shared memory).
pub type Service = ipc::Service;
/// The `steps` service.
pub type StepsService = publish_subscribe::PortFactory<Service, [u8], StepHeader>;
/// A publisher of steps.
pub type StepPublisher = Publisher<Service, [u8], StepHeader>;
/// The replay server's subscriber of steps.
pub type StepSubscriber = Subscriber<Service, [u8], StepHeader>;
/// The `sample` service.
pub type SampleService =
    request_response::PortFactory<Service, SampleRequest, (), [u8], BatchHeader>;
/// The `weights` service.
pub type WeightsService = publish_subscribe::PortFactory<Service, [f32], WeightsHeader>;
/// A publisher of episode stats.
pub type EpisodePublisher = Publisher<Service, EpisodeStats, ()>;
/// The `episodes` service.
pub type EpisodesService = publish_subscribe::PortFactory<Service, EpisodeStats, ()>;
/// The `replay_stats` service.
pub type ReplayStatsService = publish_subscribe::PortFactory<Service, ReplayStats, ()>;
/// The learner's port on the `weights` service (latest only).
pub type WeightsPublisher = Publisher<Service, [f32], WeightsHeader>;
/// An actor's weights subscriber.
pub type WeightsSubscriber = Subscriber<Service, [f32], WeightsHeader>;

/// A sample request in flight: the learner's handle on the replay's response.
pub type PendingBatch =
    iceoryx2::pending_response::PendingResponse<Service, SampleRequest, (), [u8], BatchHeader>;
/// A step as the replay server received it (borrowed from shared memory until dropped).
pub type ReceivedStep = iceoryx2::sample::Sample<Service, [u8], StepHeader>;
/// The identity of a publisher (a replaced actor's queued steps carry the old one).
pub type PublisherId = iceoryx2::identifiers::UniquePublisherId;
/// The replay server's port on the `sample` service.
pub type SampleServer =
    iceoryx2::port::server::Server<Service, SampleRequest, (), [u8], BatchHeader>;
/// A sample request the replay server has received and not yet answered.
pub type ActiveSampleRequest =
    iceoryx2::active_request::ActiveRequest<Service, SampleRequest, (), [u8], BatchHeader>;
/// The replay server's port on the `replay_stats` service.
pub type ReplayStatsPublisher = Publisher<Service, ReplayStats, ()>;
/// A listener on the `control` service (every process but the launcher).
pub type ControlListener = iceoryx2::port::listener::Listener<Service>;
/// The launcher's port on the `episodes` service.
pub type EpisodeSubscriber = Subscriber<Service, EpisodeStats, ()>;
/// A port on the `replay_stats` service (the launcher, the actors).
pub type ReplayStatsSubscriber = Subscriber<Service, ReplayStats, ()>;
/// The `control` service.
pub type ControlService = EventService;
/// An event service (the `control` service and the wake services).
pub type EventService = event::PortFactory<Service>;

pub mod roles;
pub mod wake;

/// iceoryx2's view of a service's ports (`dynamic_config()`: how many publishers,
/// subscribers, servers are connected), for the tests and benchmarks that wait for a peer.
pub use iceoryx2::service::port_factory::PortFactory as ServicePorts;

/// The run's service names (under `mmrl/<run-id>/`; the wake services are [`wake::Wake`]'s).
pub mod names {
    /// Actor → replay steps.
    pub const STEPS: &str = "steps";
    /// Learner ↔ replay batches.
    pub const SAMPLE: &str = "sample";
    /// Learner → actor weights.
    pub const WEIGHTS: &str = "weights";
    /// Actor → learner/launcher episode stats.
    pub const EPISODES: &str = "episodes";
    /// Replay → learner/launcher telemetry.
    pub const REPLAY_STATS: &str = "replay_stats";
    /// Launcher → all control events.
    pub const CONTROL: &str = "control";
}

const ATTR_LAYOUT_HASH: &str = "mmrl.layout_hash";
const ATTR_ENV_SPEC: &str = "mmrl.env_spec";

/// How long a publisher held back by a full step queue sleeps before it tries again, in
/// microseconds: long enough to leave the core to the replay server (several publishers
/// share few cores), short against the time the server takes to drain the queue
/// (`STEPS_BUFFER` steps of ~2.5 µs each).
pub const BACKPRESSURE_SLEEP_US: u64 = 200;

/// Depth of the replay server's step queue per publisher.
pub const STEPS_BUFFER: usize = 256;

/// Steps the replay server may hold borrowed from one `steps` publisher (its intake, see
/// `mmrl_replay::Intake`): enough that every actor with data gets steps in.
pub const STEPS_MAX_BORROWED: usize = 4;
/// Depth of the episode-stats queue per subscriber.
pub const EPISODES_BUFFER: usize = 1024;

/// An iceoryx2 error kept as the source of an [`IpcError`] (each iceoryx2 call has its
/// own error type; the variants that name one keep it unboxed).
pub type Iceoryx2Error = Box<dyn std::error::Error + Send + Sync + 'static>;

/// How an IPC operation failed.
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    /// The run id is not 1-64 characters of `[A-Za-z0-9_-]`; holds it.
    #[error("invalid run id {0:?}: use 1-64 characters of [A-Za-z0-9_-]")]
    BadRunId(String),
    /// The process's iceoryx2 node could not be created.
    #[error("cannot create the iceoryx2 node {name:?}: {source}")]
    Node {
        /// The node's name.
        name: String,
        /// iceoryx2's error.
        #[source]
        source: Iceoryx2Error,
    },
    /// A service could not be named, opened or created.
    #[error("cannot open or create service {service:?}: {source}")]
    Service {
        /// The service's name.
        service: String,
        /// iceoryx2's error.
        #[source]
        source: Iceoryx2Error,
    },
    /// The service exists for another environment layout than this process's.
    #[error(
        "service {service:?} was created for another environment layout; refusing to mix \
         them.\n  this process: {ours}\n  the run's:    {theirs}"
    )]
    SpecMismatch {
        /// The service's name.
        service: String,
        /// This process's spec, summarised.
        ours: String,
        /// The spec the service was created with, summarised.
        theirs: String,
    },
    /// A port on a service could not be created.
    #[error("cannot create a {port} port on {service:?}: {source}")]
    Port {
        /// The service's name.
        service: String,
        /// The port's kind (`publisher`, `client`, ...).
        port: &'static str,
        /// iceoryx2's error.
        #[source]
        source: Iceoryx2Error,
    },
    /// The nodes of a run's domain could not be listed.
    #[error("cannot list the iceoryx2 nodes of {prefix}")]
    NodeList {
        /// The domain's file prefix (`mmrl_<hash>_`).
        prefix: String,
        /// iceoryx2's error.
        #[source]
        source: iceoryx2::node::NodeListFailure,
    },
    /// A publisher could not update its connections (to hand its history to new
    /// subscribers).
    #[error("cannot update the connections of a publisher on {service:?}")]
    Connections {
        /// The service's name.
        service: String,
        /// iceoryx2's error.
        #[source]
        source: iceoryx2::port::update_connections::ConnectionFailure,
    },
    /// A listener could not take or wait for notifications.
    #[error("cannot wait for a wake-up: {source}")]
    Wait {
        /// iceoryx2's error.
        #[source]
        source: iceoryx2::port::listener::ListenerWaitError,
    },
    /// A WaitSet could not be made or waited on.
    #[error("event loop: {detail}")]
    WaitSet {
        /// What failed (iceoryx2's error, named).
        detail: String,
    },
    /// A sample request could not be sent.
    #[error("cannot send a sample request: {source}")]
    Request {
        /// iceoryx2's error.
        #[source]
        source: Iceoryx2Error,
    },
    /// A subscriber could not receive.
    #[error("cannot receive from {service:?}")]
    Receive {
        /// The service's name.
        service: String,
        /// iceoryx2's error.
        #[source]
        source: iceoryx2::port::ReceiveError,
    },
    /// A sample could not be loaned or sent on a publish-subscribe service.
    #[error("cannot publish on {service:?}: {detail}")]
    Publish {
        /// The service's name.
        service: String,
        /// iceoryx2's error, named.
        detail: String,
    },
    /// A control event could not be sent.
    #[error("cannot send control event {event}")]
    Notify {
        /// The event id ([`crate::wire::control_event`]).
        event: usize,
        /// iceoryx2's error.
        #[source]
        source: iceoryx2::port::notifier::NotifierNotifyError,
    },
}

/// The prefix of every iceoryx2 file of a run (`mmrl_<hash of run id>_`).
pub fn run_prefix(run_id: &str) -> String {
    let mut hash = crate::wire::Fnv1a::new();
    hash.write(run_id.as_bytes());
    format!("mmrl_{:08x}_", hash.finish() as u32)
}

/// Checks a run id: 1-64 characters of `[A-Za-z0-9_-]`.
pub fn check_run_id(run_id: &str) -> Result<(), IpcError> {
    let ok = !run_id.is_empty()
        && run_id.len() <= 64
        && run_id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-');
    if ok {
        Ok(())
    } else {
        Err(IpcError::BadRunId(run_id.to_string()))
    }
}

/// The iceoryx2 config of a run: the default config with the run's file prefix.
pub fn run_config(run_id: &str) -> Result<Config, IpcError> {
    check_run_id(run_id)?;
    let mut config = Config::default();
    let prefix = run_prefix(run_id);
    config.global.prefix = FileName::new(prefix.as_bytes())
        .map_err(|e| IpcError::BadRunId(format!("{run_id} (prefix {prefix}: {e:?})")))?;
    Ok(config)
}

/// Sample requests one learner may have in flight at once (`learner.run.prefetch` is
/// clamped to it).
pub const SAMPLE_REQUESTS_PER_CLIENT: usize = 4;

/// Most processes a run's services admit: the sizes the services are created with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RunLimits {
    /// Actor processes (each publishes steps and episodes).
    pub actors: usize,
    /// Evaluator processes (publish episodes, read weights).
    pub evaluators: usize,
}

impl RunLimits {
    /// Step publishers: every actor, twice, so that a restarted actor can connect before
    /// its dead predecessor's port is cleaned up.
    pub fn step_publishers(&self) -> usize {
        2 * self.actors.max(1)
    }

    /// Nodes of the run: actors and evaluators (twice, for restarts), replay, learner and
    /// its sampler thread (twice, for a restart), launcher, and two spare for tools and
    /// tests.
    pub fn nodes(&self) -> usize {
        2 * (self.actors + self.evaluators) + 8
    }
}

/// One process's membership of a run: its iceoryx2 node and the run id.
#[derive(Debug)]
pub struct RunIpc {
    run_id: String,
    node: Node<Service>,
    limits: RunLimits,
}

impl RunIpc {
    /// Joins run `run_id` as node `node_name` (e.g. `actor-3`), first removing what dead
    /// nodes of this run left behind (a SIGKILLed process cannot clean up after itself).
    pub fn join(run_id: &str, node_name: &str, limits: RunLimits) -> Result<Self, IpcError> {
        let config = run_config(run_id)?;
        let name = NodeName::new(node_name).map_err(|e| IpcError::Node {
            name: node_name.to_string(),
            source: e.into(),
        })?;
        let node = NodeBuilder::new()
            .name(&name)
            .config(&config)
            // Signals are the launcher's business: iceoryx2 must not swallow SIGTERM.
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Service>()
            .map_err(|e| IpcError::Node {
                name: node_name.to_string(),
                source: e.into(),
            })?;
        let ipc = RunIpc {
            run_id: run_id.to_string(),
            node,
            limits,
        };
        restrict_to_owner(SHM_DIR, &run_prefix(run_id));
        ipc.cleanup_dead_nodes();
        Ok(ipc)
    }

    /// Removes the resources of dead nodes of this run; returns how many were cleaned.
    pub fn cleanup_dead_nodes(&self) -> u64 {
        let state = self.node.try_cleanup_dead_nodes();
        if state.cleanups > 0 || state.failed_cleanups > 0 {
            tracing::info!(
                cleaned = state.cleanups,
                failed = state.failed_cleanups,
                "removed stale iceoryx2 resources of dead nodes"
            );
        }
        state.cleanups
    }

    /// The run id.
    pub fn run_id(&self) -> &str {
        &self.run_id
    }

    /// The node (for `node.wait` loops).
    pub fn node(&self) -> &Node<Service> {
        &self.node
    }

    /// The limits the services are created with.
    pub fn limits(&self) -> RunLimits {
        self.limits
    }

    /// `mmrl/<run-id>/<service>`.
    pub fn service_name(&self, service: &str) -> Result<ServiceName, IpcError> {
        let full = format!("mmrl/{}/{}", self.run_id, service);
        ServiceName::new(&full).map_err(|e| IpcError::Service {
            service: full,
            source: e.into(),
        })
    }

    fn spec_verifier(&self, spec: &EnvSpec, service: &str) -> Result<AttributeVerifier, IpcError> {
        let err = |source: Iceoryx2Error| IpcError::Service {
            service: service.to_string(),
            source,
        };
        let key = |k: &str| AttributeKey::new(k.as_bytes()).map_err(|e| err(e.into()));
        let value = |v: &str| AttributeValue::new(v.as_bytes()).map_err(|e| err(e.into()));
        let (hash_key, hash_value) = (
            key(ATTR_LAYOUT_HASH)?,
            value(&format!("{:016x}", spec.layout_hash))?,
        );
        let (spec_key, spec_value) = (key(ATTR_ENV_SPEC)?, value(&spec_summary(spec))?);
        AttributeVerifier::new()
            .require(&hash_key, &hash_value)
            .and_then(|v| v.require(&spec_key, &spec_value))
            .map_err(|e| err(e.into()))
    }

    /// Turns an attribute incompatibility into [`IpcError::SpecMismatch`] with both specs.
    fn mismatch_or<E: std::error::Error + Send + Sync + 'static>(
        &self,
        service: &str,
        spec: &EnvSpec,
        error: E,
        theirs: Option<String>,
    ) -> IpcError {
        if format!("{error:?}").contains("IncompatibleAttributes") {
            IpcError::SpecMismatch {
                service: service.to_string(),
                ours: spec_summary(spec),
                theirs: theirs.unwrap_or_else(|| "(unreadable)".to_string()),
            }
        } else {
            IpcError::Service {
                service: service.to_string(),
                source: error.into(),
            }
        }
    }

    fn existing_spec_attribute(&self, name: &ServiceName) -> Option<String> {
        let found = <Service as iceoryx2::service::Service>::details(
            name,
            self.node.config(),
            MessagingPattern::PublishSubscribe,
        )
        .ok()
        .flatten()
        .or_else(|| {
            <Service as iceoryx2::service::Service>::details(
                name,
                self.node.config(),
                MessagingPattern::RequestResponse,
            )
            .ok()
            .flatten()
        })?;
        let key = AttributeKey::new(ATTR_ENV_SPEC.as_bytes()).ok()?;
        found
            .static_details
            .attributes()
            .key_value(&key, 0)
            .map(|v| v.to_string())
    }

    /// The `steps` service (actors → replay), sized for one step of `spec`.
    pub fn steps(&self, spec: &EnvSpec) -> Result<StepsService, IpcError> {
        let name = self.service_name(names::STEPS)?;
        let label = name.to_string();
        let verifier = self.spec_verifier(spec, &label)?;
        self.node
            .service_builder(&name)
            .publish_subscribe::<[u8]>()
            .user_header::<StepHeader>()
            .max_publishers(self.limits.step_publishers())
            .max_subscribers(2)
            .max_nodes(self.limits.nodes())
            .history_size(0)
            .subscriber_max_buffer_size(STEPS_BUFFER)
            .subscriber_max_borrowed_samples(STEPS_MAX_BORROWED)
            .enable_safe_overflow(false)
            .open_or_create_with_attributes(&verifier)
            .map_err(|e| self.mismatch_or(&label, spec, e, self.existing_spec_attribute(&name)))
    }

    /// A step publisher that waits (backpressure) up to `max_wait` for a full replay
    /// queue to drain, then fails the send.
    /// With it, a notifier that wakes the replay server after each step it delivers (the
    /// server sleeps until a step or request wakes it).
    pub fn step_publisher(
        &self,
        service: &StepsService,
        spec: &EnvSpec,
        max_wait: Duration,
    ) -> Result<StepSender, IpcError> {
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(StepLayout::new(spec).total)
            .max_loaned_samples(2)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .set_backpressure_handler(move |info: &iceoryx2::port::BackpressureInfo| {
                if info.elapsed_time >= max_wait {
                    BackpressureAction::DiscardDataAndFail
                } else {
                    // Give the replay server's core the time slice (2 cores, many actors).
                    std::thread::sleep(Duration::from_micros(BACKPRESSURE_SLEEP_US));
                    BackpressureAction::Retry
                }
            })
            .create()
            .map_err(|e| port_error(service.name().as_str(), "publisher", e))?;
        let wake = self.wake_notifier(wake::Wake::Replay)?;
        Ok(StepSender { publisher, wake })
    }

    /// A client of the `sample` service whose requests wake the replay server.
    pub fn sample_client(&self, spec: &EnvSpec) -> Result<SampleClient, IpcError> {
        let client = port(
            names::SAMPLE,
            "client",
            self.sample(spec)?.client_builder().create(),
        )?;
        let wake = self.wake_notifier(wake::Wake::Replay)?;
        Ok(SampleClient { client, wake })
    }

    /// The `sample` service (learner ↔ replay). `max_response_bytes` is the largest batch
    /// response the server writes.
    pub fn sample(&self, spec: &EnvSpec) -> Result<SampleService, IpcError> {
        let name = self.service_name(names::SAMPLE)?;
        let label = name.to_string();
        let verifier = self.spec_verifier(spec, &label)?;
        self.node
            .service_builder(&name)
            .request_response::<SampleRequest, [u8]>()
            .response_user_header::<BatchHeader>()
            .max_servers(1)
            .max_clients(4)
            .max_nodes(self.limits.nodes())
            .max_active_requests_per_client(SAMPLE_REQUESTS_PER_CLIENT)
            .max_response_buffer_size(4)
            .max_borrowed_responses_per_pending_response(2)
            .enable_safe_overflow_for_requests(false)
            .enable_safe_overflow_for_responses(false)
            .open_or_create_with_attributes(&verifier)
            .map_err(|e| self.mismatch_or(&label, spec, e, self.existing_spec_attribute(&name)))
    }

    /// The `weights` service (learner → actors), latest version only.
    pub fn weights(&self) -> Result<WeightsService, IpcError> {
        let name = self.service_name(names::WEIGHTS)?;
        let label = name.to_string();
        self.node
            .service_builder(&name)
            .publish_subscribe::<[f32]>()
            .user_header::<WeightsHeader>()
            .max_publishers(2)
            .max_subscribers(2 * (self.limits.actors + self.limits.evaluators) + 2)
            .max_nodes(self.limits.nodes())
            .history_size(1)
            .subscriber_max_buffer_size(1)
            .subscriber_max_borrowed_samples(1)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(|e| IpcError::Service {
                service: label,
                source: e.into(),
            })
    }

    /// The `episodes` service (actors → learner and launcher).
    pub fn episodes(&self) -> Result<EpisodesService, IpcError> {
        let name = self.service_name(names::EPISODES)?;
        let label = name.to_string();
        self.node
            .service_builder(&name)
            .publish_subscribe::<EpisodeStats>()
            .max_publishers(2 * (self.limits.actors + self.limits.evaluators) + 2)
            .max_subscribers(4)
            .max_nodes(self.limits.nodes())
            .history_size(0)
            .subscriber_max_buffer_size(EPISODES_BUFFER)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(|e| IpcError::Service {
                service: label,
                source: e.into(),
            })
    }

    /// The `replay_stats` service (replay → learner and launcher), latest only.
    pub fn replay_stats(&self) -> Result<ReplayStatsService, IpcError> {
        let name = self.service_name(names::REPLAY_STATS)?;
        let label = name.to_string();
        self.node
            .service_builder(&name)
            .publish_subscribe::<ReplayStats>()
            .max_publishers(2)
            // The learner, the launcher, every actor (the run's step count) and a tool.
            .max_subscribers(2 * (self.limits.actors + self.limits.evaluators) + 4)
            .max_nodes(self.limits.nodes())
            .history_size(1)
            .subscriber_max_buffer_size(1)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(|e| IpcError::Service {
                service: label,
                source: e.into(),
            })
    }

    /// The `control` event service (launcher → all).
    pub fn control(&self) -> Result<ControlService, IpcError> {
        let name = self.service_name(names::CONTROL)?;
        let label = name.to_string();
        self.node
            .service_builder(&name)
            .event()
            .max_notifiers(4)
            .max_listeners(self.limits.nodes())
            .max_nodes(self.limits.nodes())
            .event_id_max_value(16)
            .open_or_create()
            .map_err(|e| IpcError::Service {
                service: label,
                source: e.into(),
            })
    }
}

/// Where POSIX shared memory lives on Linux.
pub const SHM_DIR: &str = "/dev/shm";

/// Removes group and other permissions from the run's files in `dir` that this user owns.
/// iceoryx2 creates its per-domain node-counter segment (`<prefix>node…global_mgmt`)
/// world-writable so that nodes of any user can share a domain; an mmrl run is one user's,
/// so it is closed to others like the data segments (which iceoryx2 creates 0600).
pub fn restrict_to_owner(dir: &str, prefix: &str) -> usize {
    use std::os::unix::fs::PermissionsExt;
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    let mut changed = 0;
    for entry in entries.flatten() {
        if !entry.file_name().to_string_lossy().starts_with(prefix) {
            continue;
        }
        let Ok(metadata) = entry.metadata() else {
            continue;
        };
        let mode = metadata.permissions().mode();
        if mode & 0o077 != 0 {
            let tightened = std::fs::Permissions::from_mode(mode & 0o700);
            match std::fs::set_permissions(entry.path(), tightened) {
                Ok(()) => changed += 1,
                Err(e) => tracing::warn!(path = %entry.path().display(), error = %e,
                    "cannot restrict a shared-memory file of the run to its owner"),
            }
        }
    }
    changed
}

/// Every file of run `run_id` under `/dev/shm` and iceoryx2's root folder.
pub fn run_files(run_id: &str) -> Vec<std::path::PathBuf> {
    let root = run_config(run_id)
        .map(|c| c.global.root_path().to_string())
        .unwrap_or_default();
    prefix_files(&run_prefix(run_id), std::path::Path::new(&root))
}

/// Files under `/dev/shm` and the folder `root` (recursively) whose names start with `prefix`.
fn prefix_files(prefix: &str, root: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut found = Vec::new();
    let mut dirs = vec![std::path::PathBuf::from(SHM_DIR), root.to_path_buf()];
    while let Some(dir) = dirs.pop() {
        let Ok(entries) = std::fs::read_dir(&dir) else {
            continue;
        };
        for entry in entries.flatten() {
            if entry.file_type().is_ok_and(|t| t.is_dir()) {
                dirs.push(entry.path());
            } else if entry.file_name().to_string_lossy().starts_with(prefix) {
                found.push(entry.path());
            }
        }
    }
    found
}

/// Removes every file of run `run_id` ([`run_files`]): what a crashed run left, and the
/// node-counter segment that iceoryx2 keeps after the last node of a domain is gone. Call
/// it only when no process of the run is alive (the launcher does, before the first and
/// after the last process). Returns how many files it removed.
pub fn remove_run_leftovers(run_id: &str) -> Result<usize, IpcError> {
    check_run_id(run_id)?;
    Ok(run_files(run_id)
        .iter()
        .filter(|path| std::fs::remove_file(path).is_ok())
        .count())
}

/// A node of a run's domain not known to be dead: alive, or one whose state cannot be read
/// (being created, or another user's).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LiveNode {
    /// Its name (`actor-3`, `replay`, `launcher`, …) when its details can be read.
    pub name: Option<String>,
}

/// The nodes of the domain of `config` that are not dead: the one node listing of the
/// workspace (the launcher's live-run check and dead-run cleanup, the replay server's scan
/// for dead actors).
fn live_nodes_of(config: &Config) -> Result<Vec<LiveNode>, IpcError> {
    list_nodes(config).map(|(live, _)| live)
}

/// The nodes of the domain of `config`: those not known to be dead, and how many are dead.
fn list_nodes(config: &Config) -> Result<(Vec<LiveNode>, u64), IpcError> {
    let mut live = Vec::new();
    let mut dead = 0;
    Node::<Service>::list(config, |state| {
        match &state {
            NodeState::Alive(view) => live.push(LiveNode {
                name: view
                    .details()
                    .as_ref()
                    .map(|d| d.name().as_str().to_string()),
            }),
            NodeState::Dead(_) => dead += 1,
            NodeState::Inaccessible(_) | NodeState::Undefined(_) => {
                live.push(LiveNode { name: None })
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|source| IpcError::NodeList {
        prefix: config.global.prefix.to_string(),
        source,
    })?;
    Ok((live, dead))
}

/// The nodes of run `run_id` that are not dead (a run with any is running on this host).
pub fn live_nodes(run_id: &str) -> Result<Vec<LiveNode>, IpcError> {
    live_nodes_of(&run_config(run_id)?)
}

impl RunIpc {
    /// The nodes of this run that are not dead ([`live_nodes`]).
    pub fn live_nodes(&self) -> Result<Vec<LiveNode>, IpcError> {
        live_nodes_of(self.node.config())
    }

    /// How many nodes of this run are dead and not cleaned up yet.
    pub fn dead_node_count(&self) -> Result<u64, IpcError> {
        list_nodes(self.node.config()).map(|(_, dead)| dead)
    }

    /// A subscriber to the `episodes` service (the launcher's).
    pub fn episode_subscriber(&self) -> Result<EpisodeSubscriber, IpcError> {
        port(
            names::EPISODES,
            "subscriber",
            self.episodes()?.subscriber_builder().create(),
        )
    }

    /// A subscriber to the `replay_stats` service.
    pub fn replay_stats_subscriber(&self) -> Result<ReplayStatsSubscriber, IpcError> {
        port(
            names::REPLAY_STATS,
            "subscriber",
            self.replay_stats()?.subscriber_builder().create(),
        )
    }

    /// The replay server's steps subscriber (the service opened for `spec`).
    pub fn step_subscriber(&self, spec: &EnvSpec) -> Result<StepSubscriber, IpcError> {
        port(
            names::STEPS,
            "subscriber",
            self.steps(spec)?.subscriber_builder().create(),
        )
    }

    /// The replay server's sample server: responses start at `initial_bytes` and grow by
    /// powers of two up to the batch size.
    pub fn sample_server(
        &self,
        spec: &EnvSpec,
        initial_bytes: usize,
    ) -> Result<SampleServer, IpcError> {
        port(
            names::SAMPLE,
            "server",
            self.sample(spec)?
                .server_builder()
                .initial_max_slice_len(initial_bytes)
                .allocation_strategy(AllocationStrategy::PowerOfTwo)
                .create(),
        )
    }

    /// The replay server's stats publisher.
    pub fn replay_stats_publisher(&self) -> Result<ReplayStatsPublisher, IpcError> {
        port(
            names::REPLAY_STATS,
            "publisher",
            self.replay_stats()?.publisher_builder().create(),
        )
    }

    /// A listener on the `control` service.
    pub fn control_listener(&self) -> Result<ControlListener, IpcError> {
        port(
            names::CONTROL,
            "listener",
            self.control()?.listener_builder().create(),
        )
    }

    /// The learner's weights publisher, for `parameter_count` f32s, with the notifier that
    /// wakes the evaluators (they sleep until a new version or replay stats come).
    pub fn weights_publisher(&self, parameter_count: usize) -> Result<WeightsSender, IpcError> {
        let publisher = port(
            names::WEIGHTS,
            "publisher",
            self.weights()?
                .publisher_builder()
                .initial_max_slice_len(parameter_count)
                .create(),
        )?;
        let wake = self.wake_notifier(wake::Wake::Actors)?;
        Ok(WeightsSender { publisher, wake })
    }

    /// The notifier of the `control` service, for the launcher.
    pub fn control_notifier(&self) -> Result<ControlNotifier, IpcError> {
        ControlNotifier::new(&self.control()?)
    }
}

/// What [`receive_step`] found.
#[derive(Debug)]
pub enum StepReceipt {
    /// The next step.
    Step(ReceivedStep),
    /// No step queued: every step sent so far has been received.
    Empty,
    /// The subscriber holds as many steps of a publisher as it may borrow: they must be
    /// dropped before more can be taken.
    AtBorrowLimit,
}

/// The next step a steps subscriber holds, if any.
pub fn receive_step(subscriber: &StepSubscriber) -> Result<StepReceipt, IpcError> {
    match subscriber.receive() {
        Ok(Some(step)) => Ok(StepReceipt::Step(step)),
        Ok(None) => Ok(StepReceipt::Empty),
        Err(iceoryx2::port::ReceiveError::ExceedsMaxBorrows) => Ok(StepReceipt::AtBorrowLimit),
        Err(source) => Err(IpcError::Receive {
            service: names::STEPS.to_string(),
            source,
        }),
    }
}

/// The learner's weights publisher with the notifier that wakes the actors' side: a
/// version is loaned from [`WeightsSender::publisher`], sent, and announced with
/// [`WeightsSender::sent`] (`learner::replay_client::publish_weights` does all three).
#[derive(Debug)]
pub struct WeightsSender {
    publisher: WeightsPublisher,
    wake: wake::WakeNotifier,
}

impl WeightsSender {
    /// The publisher.
    pub fn publisher(&self) -> &WeightsPublisher {
        &self.publisher
    }

    /// Wakes the evaluators after a version was sent.
    pub fn sent(&self) {
        self.wake.notify();
    }

    /// Sends one version: `header` (its `parameter_count` must be `values.len()`) and the
    /// values, then wakes the actors' side.
    pub fn publish(&self, header: &WeightsHeader, values: &[f32]) -> Result<(), IpcError> {
        let failed = |detail: String| IpcError::Publish {
            service: names::WEIGHTS.to_string(),
            detail,
        };
        if header.parameter_count != values.len() as u64 {
            return Err(failed(format!(
                "the header says {} parameters, {} were given",
                header.parameter_count,
                values.len()
            )));
        }
        let mut sample = self
            .publisher
            .loan_slice_uninit(values.len())
            .map_err(|e| failed(format!("{e:?}")))?;
        *sample.user_header_mut() = *header;
        sample
            .write_from_slice(values)
            .send()
            .map_err(|e| failed(format!("{e:?}")))?;
        self.sent();
        Ok(())
    }

    /// Hands the newest weights to subscribers that connected since the publisher last
    /// sent (a restarted actor): iceoryx2 delivers a service's history (1, the latest
    /// version) to a new subscriber only when the publisher updates its connections.
    /// Cheap when no subscriber came or went.
    pub fn deliver_history(&self) -> Result<(), IpcError> {
        use iceoryx2::port::update_connections::UpdateConnections as _;
        self.publisher
            .update_connections()
            .map_err(|source| IpcError::Connections {
                service: names::WEIGHTS.to_string(),
                source,
            })
    }
}

/// The launcher's port on the `control` event service: tells every process of the run to
/// shut down.
#[derive(Debug)]
pub struct ControlNotifier {
    notifier: iceoryx2::port::notifier::Notifier<Service>,
}

impl ControlNotifier {
    fn new(control: &ControlService) -> Result<Self, IpcError> {
        let notifier = port(
            names::CONTROL,
            "notifier",
            control.notifier_builder().create(),
        )?;
        Ok(ControlNotifier { notifier })
    }

    /// Sends [`crate::wire::control_event::SHUTDOWN`] to every listener of the run.
    pub fn shutdown(&self) -> Result<(), IpcError> {
        let event = crate::wire::control_event::SHUTDOWN;
        self.notifier
            .notify_with_custom_event_id(EventId::new(event))
            .map(|_listeners| ())
            .map_err(|source| IpcError::Notify { event, source })
    }
}

/// The iceoryx2 run prefixes (`mmrl_<8 hex>_`) that files under `/dev/shm` carry.
fn shm_run_prefixes() -> std::collections::BTreeSet<String> {
    let mut prefixes = std::collections::BTreeSet::new();
    let Ok(entries) = std::fs::read_dir(SHM_DIR) else {
        return prefixes;
    };
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().to_string();
        if let Some(hex) = name.strip_prefix("mmrl_").and_then(|rest| rest.get(..9))
            && hex.ends_with('_')
            && hex[..8].bytes().all(|b| b.is_ascii_hexdigit())
        {
            prefixes.insert(format!("mmrl_{hex}"));
        }
    }
    prefixes
}

/// What [`remove_dead_runs_leftovers`] removed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DeadRunsCleanup {
    /// Earlier runs whose files were removed.
    pub runs: usize,
    /// Files removed.
    pub files: usize,
}

/// Removes the iceoryx2 files of earlier runs (any run id) that have no live node: what a
/// crashed or killed run left. A run whose files changed in the last 5 s is left alone (it
/// may be starting), and so is one whose nodes cannot be listed.
pub fn remove_dead_runs_leftovers() -> DeadRunsCleanup {
    let mut cleanup = DeadRunsCleanup::default();
    for prefix in shm_run_prefixes() {
        let mut config = Config::default();
        let Ok(name) = FileName::new(prefix.as_bytes()) else {
            continue;
        };
        config.global.prefix = name;
        if !live_nodes_of(&config).is_ok_and(|live| live.is_empty()) {
            continue;
        }
        let root = std::path::PathBuf::from(config.global.root_path().to_string());
        let paths = prefix_files(&prefix, &root);
        let recent = paths.iter().any(|path| {
            std::fs::metadata(path)
                .and_then(|m| m.modified())
                .ok()
                .and_then(|t| t.elapsed().ok())
                .is_none_or(|age| age < Duration::from_secs(5))
        });
        if recent || paths.is_empty() {
            continue;
        }
        cleanup.runs += 1;
        cleanup.files += paths
            .iter()
            .filter(|path| std::fs::remove_file(path).is_ok())
            .count();
    }
    cleanup
}

fn port_error<E: std::error::Error + Send + Sync + 'static>(
    service: &str,
    port: &'static str,
    error: E,
) -> IpcError {
    IpcError::Port {
        service: service.to_string(),
        port,
        source: error.into(),
    }
}

/// Creates a port, naming the service and port kind on failure (for callers' builders).
pub fn port<T, E: std::error::Error + Send + Sync + 'static>(
    service: &str,
    port: &'static str,
    result: Result<T, E>,
) -> Result<T, IpcError> {
    result.map_err(|e| port_error(service, port, e))
}

/// A loaned, not yet written step sample.
pub type StepSampleUninit =
    iceoryx2::sample_mut_uninit::SampleMutUninit<Service, [std::mem::MaybeUninit<u8>], StepHeader>;
/// A written step sample, ready to send.
pub type StepSample = iceoryx2::sample_mut::SampleMut<Service, [u8], StepHeader>;

/// An actor's step publisher with the notifier that wakes the replay server: a step
/// goes out through [`write_step`] and [`OutgoingStep::send`], which wakes the server.
#[derive(Debug)]
pub struct StepSender {
    publisher: StepPublisher,
    wake: wake::WakeNotifier,
}

impl StepSender {
    /// The publisher, for a caller that loans and writes a sample itself (it then calls
    /// [`StepSender::notify`] after sending).
    pub fn publisher(&self) -> &StepPublisher {
        &self.publisher
    }

    /// Wakes the replay server.
    pub fn notify(&self) {
        self.wake.notify();
    }

    /// The notifier that wakes the replay server (for [`wake::flush_steps`]).
    pub fn wake(&self) -> &wake::WakeNotifier {
        &self.wake
    }
}

/// A written step, not yet sent.
#[derive(Debug)]
pub struct OutgoingStep<'s> {
    sample: StepSample,
    wake: &'s wake::WakeNotifier,
}

impl OutgoingStep<'_> {
    /// Sends the step and, when a subscriber got it, wakes the replay server. Returns the
    /// subscribers that got it (0: no replay server is connected).
    pub fn send(self) -> Result<usize, iceoryx2::port::SendError> {
        let wake = self.wake;
        let delivered = self.send_without_wake()?;
        if delivered > 0 {
            wake.notify();
        }
        Ok(delivered)
    }

    /// Sends the step without waking the replay server, for a sender of many steps at once
    /// that wakes it once after them ([`StepSender::notify`]). The replay server sleeps only
    /// after a turn that took no step (its queues empty, or its rate limiter holding steps
    /// back until a learner's request wakes it), so fewer than [`STEPS_BUFFER`] steps sent
    /// this way before the wake-up wait in its queue, not in the sender's backpressure.
    pub fn send_without_wake(self) -> Result<usize, iceoryx2::port::SendError> {
        self.sample.send()
    }
}

/// A sample client whose requests wake the replay server.
#[derive(Debug)]
pub struct SampleClient {
    client: iceoryx2::port::client::Client<Service, SampleRequest, (), [u8], BatchHeader>,
    wake: wake::WakeNotifier,
}

impl SampleClient {
    /// Sends `request` and wakes the replay server; the answer comes on the returned
    /// pending response.
    pub fn send_copy(&self, request: SampleRequest) -> Result<PendingBatch, IpcError> {
        let pending = self
            .client
            .send_copy(request)
            .map_err(|e| IpcError::Request { source: e.into() })?;
        self.wake.notify();
        Ok(pending)
    }
}

/// Loans a step from `sender` and writes header and payload into shared memory in one
/// pass (every byte written once, no staging copy).
pub fn write_step<'s>(
    sender: &'s StepSender,
    layout: &StepLayout,
    header: &StepHeader,
    parts: StepParts<'_>,
) -> Result<OutgoingStep<'s>, StepWriteError> {
    parts.check(layout)?;
    let mut sample: StepSampleUninit = sender
        .publisher
        .loan_slice_uninit(layout.total)
        .map_err(|e| StepWriteError::Loan(format!("{e:?}")))?;
    *sample.user_header_mut() = *header;
    let payload = sample.payload_mut();
    if payload.len() != layout.total {
        return Err(StepWriteError::Layout(crate::wire::LayoutError {
            part: "loaned payload",
            got: payload.len(),
            want: layout.total,
        }));
    }
    payload[..layout.frame_len].write_copy_of_slice(parts.frame);
    for byte in &mut payload[layout.frame_len..layout.proprio_offset] {
        byte.write(0);
    }
    write_f32s_uninit(
        &mut payload[layout.proprio_offset..layout.state_offset],
        parts.proprio,
    );
    write_f32s_uninit(
        &mut payload[layout.state_offset..layout.action_offset],
        parts.state,
    );
    write_f32s_uninit(
        &mut payload[layout.action_offset..layout.total],
        parts.action,
    );
    // SAFETY: the payload is exactly `layout.total` bytes (checked above) and every byte
    // was written: the frame, the alignment padding, and the three f32 arrays whose
    // lengths `parts.check` matched to the layout's offsets.
    let sample = unsafe { sample.assume_init() };
    Ok(OutgoingStep {
        sample,
        wake: &sender.wake,
    })
}

/// Loans a step from `sender` and copies into it a whole step payload that arrived over
/// another transport (the cross-host bridge), after checking its length against `layout`
/// (its contents are checked by the replay's intake, as every step's are).
pub fn write_step_payload<'s>(
    sender: &'s StepSender,
    layout: &StepLayout,
    header: &StepHeader,
    payload: &[u8],
) -> Result<OutgoingStep<'s>, StepWriteError> {
    if payload.len() != layout.total {
        return Err(StepWriteError::Layout(crate::wire::LayoutError {
            part: "step payload",
            got: payload.len(),
            want: layout.total,
        }));
    }
    let mut sample: StepSampleUninit = sender
        .publisher
        .loan_slice_uninit(layout.total)
        .map_err(|e| StepWriteError::Loan(format!("{e:?}")))?;
    *sample.user_header_mut() = *header;
    let out = sample.payload_mut();
    if out.len() != payload.len() {
        return Err(StepWriteError::Layout(crate::wire::LayoutError {
            part: "loaned payload",
            got: out.len(),
            want: layout.total,
        }));
    }
    out.write_copy_of_slice(payload);
    // SAFETY: every byte of the payload was written by the copy (lengths checked equal).
    let sample = unsafe { sample.assume_init() };
    Ok(OutgoingStep {
        sample,
        wake: &sender.wake,
    })
}

fn write_f32s_uninit(out: &mut [std::mem::MaybeUninit<u8>], values: &[f32]) {
    for (chunk, value) in out.chunks_exact_mut(4).zip(values) {
        chunk.write_copy_of_slice(&value.to_le_bytes());
    }
}

/// The parts of one step payload.
#[derive(Debug, Clone, Copy)]
pub struct StepParts<'a> {
    /// One frame, C × H × W bytes.
    pub frame: &'a [u8],
    /// Proprio values.
    pub proprio: &'a [f32],
    /// Privileged state values.
    pub state: &'a [f32],
    /// The action that led to this step.
    pub action: &'a [f32],
}

impl StepParts<'_> {
    fn check(&self, layout: &StepLayout) -> Result<(), crate::wire::LayoutError> {
        for (part, got, want) in [
            ("frame", self.frame.len(), layout.frame_len),
            ("proprio", self.proprio.len(), layout.proprio_len),
            ("state", self.state.len(), layout.state_len),
            ("action", self.action.len(), layout.action_len),
        ] {
            if got != want {
                return Err(crate::wire::LayoutError { part, got, want });
            }
        }
        Ok(())
    }
}

/// A step could not be written.
#[derive(Debug, thiserror::Error)]
pub enum StepWriteError {
    /// A part of the step, or the loaned payload, has another length than the layout's.
    #[error("step parts do not match the layout: {0}")]
    Layout(#[from] crate::wire::LayoutError),
    /// No sample could be loaned from the publisher; holds iceoryx2's error.
    #[error("cannot loan a step sample: {0}")]
    Loan(String),
}

/// A one-line description of a spec that fits an iceoryx2 attribute value (256 bytes).
pub fn spec_summary(spec: &EnvSpec) -> String {
    let mut text = format!(
        "v{} {} image={}x{}x{} proprio={} state={} action={} frame_stack={} hash={:016x}",
        spec.schema_version,
        spec.task_name(),
        spec.image_channels,
        spec.image_height,
        spec.image_width,
        spec.proprio_size,
        spec.state_size,
        spec.action_size,
        spec.frame_stack,
        spec.layout_hash
    );
    text.truncate(250);
    text
}

/// Waits until `done()` holds, polling every `step` and waking on node events, up to
/// `timeout`. Returns whether it held.
pub fn wait_until(
    node: &Node<Service>,
    timeout: Duration,
    step: Duration,
    mut done: impl FnMut() -> bool,
) -> bool {
    let start = Instant::now();
    loop {
        if done() {
            return true;
        }
        if start.elapsed() >= timeout || node.wait(step).is_err() {
            return done();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::EnvSpecParams;

    fn spec(proprio: u32) -> EnvSpec {
        EnvSpec::new(&EnvSpecParams {
            task: "test/ipc",
            image: (3, 8, 8),
            proprio_size: proprio,
            state_size: 2,
            action_low: &[-1.0; 2],
            action_high: &[1.0; 2],
            frame_stack: 3,
        })
        .unwrap()
    }

    #[test]
    fn iceoryx2_errors_are_kept_as_the_source() {
        let limits = RunLimits {
            actors: 1,
            evaluators: 0,
        };
        // A node name longer than iceoryx2 allows: refused before anything is created.
        let err = RunIpc::join("unit-source", &"n".repeat(4096), limits).unwrap_err();
        assert!(matches!(err, IpcError::Node { .. }), "{err}");
        let source = std::error::Error::source(&err).expect("the iceoryx2 error");
        assert!(err.to_string().ends_with(&source.to_string()), "{err}");
        assert!(run_files("unit-source").is_empty());
    }

    fn unique_run(tag: &str) -> String {
        format!(
            "unit-{tag}-{}-{}",
            std::process::id(),
            Instant::now().elapsed().as_nanos()
        )
    }

    #[test]
    fn run_ids_are_checked_and_prefixed() {
        assert!(check_run_id("run-1_a").is_ok());
        assert!(check_run_id("").is_err());
        assert!(check_run_id("a/b").is_err());
        assert!(check_run_id(&"x".repeat(65)).is_err());
        assert_ne!(run_prefix("a"), run_prefix("b"));
        assert!(run_prefix("a").starts_with("mmrl_"));
    }

    #[test]
    fn steps_flow_in_process_and_spec_mismatch_is_refused() {
        let run = unique_run("steps");
        let limits = RunLimits {
            actors: 1,
            evaluators: 0,
        };
        let a = RunIpc::join(&run, "a", limits).unwrap();
        let spec_a = spec(4);
        let steps = a.steps(&spec_a).unwrap();
        let subscriber = steps.subscriber_builder().create().unwrap();
        let publisher = a
            .step_publisher(&steps, &spec_a, Duration::from_millis(100))
            .unwrap();
        let layout = spec_a.step_layout();
        let sample = publisher
            .publisher()
            .loan_slice_uninit(layout.total)
            .unwrap();
        let mut sample = sample.write_from_fn(|i| (i % 7) as u8);
        sample.user_header_mut().reward = 0.5;
        sample.send().unwrap();
        let got = subscriber.receive().unwrap().unwrap();
        assert_eq!(got.payload().len(), layout.total);
        assert_eq!(got.user_header().reward, 0.5);
        assert_eq!(got.payload()[8], 1);

        let b = RunIpc::join(&run, "b", limits).unwrap();
        let err = b.steps(&spec(5)).unwrap_err();
        let text = err.to_string();
        assert!(matches!(err, IpcError::SpecMismatch { .. }), "{text}");
        assert!(
            text.contains("proprio=4") && text.contains("proprio=5"),
            "{text}"
        );
    }
}
