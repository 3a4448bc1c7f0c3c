//! The hub's bridge (`mmrl-bridge hub`): steps from every actor host go into the run's
//! `steps` service as if from local actors, weights, replay stats and shutdown go out.
//!
//! Each remote actor keeps its identity: the bridge opens, for actor `a` of a host, an
//! iceoryx2 node named `actor-<a>` with its own step publisher, so the replay's fair
//! intake (one queue per actor), its incarnation check (a new publisher for a restarted
//! actor) and its truncation of a dead actor's open episodes (the node is gone) work as
//! for a local actor. An actor that its host no longer lists as alive, or every actor of a
//! host not heard from for `host_timeout`, is dropped that way. An actor index belongs to
//! the first host that sends it; another host's steps for it are refused (logged). A
//! step's bytes pass the replay's validation like any other; the bridge checks only the
//! framing and the payload length. Each host's step messages pass through its
//! [`Inbox`]: once each, in order, each acknowledged to the host ([`crate::reliable`]).

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use mmrl_shared::ipc::{RunIpc, RunLimits, StepSender, port, spec_summary, write_step_payload};
use mmrl_shared::wire::{EnvSpec, StepHeader, StepLayout, WeightsHeader, control_event};
use zenoh::Wait as _;
use zenoh::qos::CongestionControl;

use crate::codec::{self, Down, Hello, Up};
use crate::link::{self, Keys, Role, Tls};
use crate::reliable::{Envelope, Inbox, Verdict, unix_us};

/// `mmrl-bridge hub` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct HubArgs {
    /// Run id (namespaces the run's iceoryx2 services and Zenoh keys).
    #[arg(long)]
    pub run_id: String,
    /// The run's name on the link (the Zenoh key prefix; `cluster.name`), the same on the
    /// hub and every actor host. Default: the run id.
    #[arg(long)]
    pub link_name: Option<String>,
    /// The run's EnvSpec file (`mmrl_shared::spec_file`); a host with another is refused.
    #[arg(long)]
    pub spec: PathBuf,
    /// Zenoh endpoints to listen on (repeatable); loopback only unless given.
    #[arg(long, default_value = link::DEFAULT_LISTEN)]
    pub listen: Vec<String>,
    /// Actor processes of the whole run, on every host (sizes the services).
    #[arg(long)]
    pub actors: usize,
    /// Evaluator processes of the run.
    #[arg(long, default_value_t = 0)]
    pub evaluators: usize,
    /// Seconds without a word from a host before its actors count as gone.
    #[arg(long, default_value_t = mmrl_shared::config::cluster::DEFAULT_HOST_TIMEOUT_S)]
    pub host_timeout_s: f64,
    /// Seconds a step waits for the replay to take it before it is logged and sent again.
    #[arg(long, default_value_t = 10.0)]
    pub step_send_timeout_s: f64,
    /// A file the hub rewrites every 2 s and at its end with one line per actor host:
    /// `host steps steps_per_s latency_p50_ms latency_p99_ms state` (the launcher's summary
    /// lists them; the latency is from the host bridge's first send of a message to the
    /// replay holding its steps, over the newest 8192 messages).
    #[arg(long)]
    pub hosts_file: Option<PathBuf>,
    #[command(flatten)]
    pub tls: crate::TlsArgs,
}

/// A remote actor as the replay sees it: its own node and step publisher.
struct RemoteActor {
    host: String,
    sender: StepSender,
    // Dropped last: the node is what the replay's liveness check looks for.
    _ipc: RunIpc,
}

/// What the hub knows of one actor host.
struct HostState {
    first_heard: Instant,
    last_heard: Instant,
    steps: u64,
    /// Its step messages' numbers.
    inbox: Inbox,
    /// An acknowledgement is owed (messages arrived since the last).
    ack_due: bool,
    /// Duplicates and messages past a gap, dropped.
    refused_messages: u64,
    /// Latencies of the newest [`LATENCY_WINDOW`] messages passed on, µs: from the host's
    /// first send to the replay holding the message's last step.
    latencies_us: std::collections::VecDeque<u64>,
    /// Not heard from for the host timeout: its actors were dropped. It keeps its
    /// [`Inbox`], so that what the hub passed on before the cut and the host sends again
    /// after it (the acknowledgements were lost in the cut) is not passed on twice.
    lost: bool,
}

/// The hub says shutdown for at least this long, and until no host subscribes ...
const SHUTDOWN_LINGER_MIN: Duration = Duration::from_secs(1);
/// ... or this long at most (a host cut off at the end does not hold the hub).
const SHUTDOWN_LINGER_MAX: Duration = Duration::from_secs(5);

/// After a stop signal, how long the hub waits for the run's shutdown (which the launcher
/// sends whenever it stops the run) before it goes without telling the hosts that the run
/// ended: a signal alone ends this process, not the run (a hub restarted or resumed later
/// is found again by every host).
const SIGNAL_GRACE: Duration = Duration::from_secs(2);

/// Outbox windows of every host the hub's queue of step messages holds (the first send
/// and resends without progress: [`crate::reliable::Outbox::resend_due`] backs off, so a
/// hub that stalls for `step_send_timeout_s` gets at most two resends). Memory: at most
/// this many times [`crate::host::OUTBOX_BYTES`] per host.
const UP_QUEUE_WINDOWS: usize = 4;

/// Messages whose latency a host's percentiles are taken over.
const LATENCY_WINDOW: usize = 8192;

/// How often every host hears an acknowledgement, new messages or not (a lost one is
/// repaired by the next).
const ACK_PERIOD: Duration = Duration::from_millis(250);

/// The longest pass over the hosts' messages before the hub acknowledges and looks at the
/// rest (weights, the run's shutdown, quiet hosts).
const PASS: Duration = Duration::from_millis(20);

/// Most remote steps sent before the replay server is woken. Far below its queue of
/// [`mmrl_shared::ipc::STEPS_BUFFER`] steps per actor: it sleeps only after a turn that
/// took no step (its queues empty, or its rate limiter holding steps back until a
/// learner's request wakes it), so the steps sent before a wake-up always fit.
const WAKE_EVERY: usize = 32;
const _: () = assert!(WAKE_EVERY < mmrl_shared::ipc::STEPS_BUFFER);

/// How often a step that reached no replay server is sent again.
const NO_REPLAY_RETRY: Duration = Duration::from_millis(5);

/// How long a gone actor's node stays, for the replay to take its last steps.
const RETIRE_GRACE: Duration = Duration::from_secs(2);

/// The hub's state between messages.
struct Hub {
    run_id: String,
    spec: EnvSpec,
    layout: StepLayout,
    limits: RunLimits,
    send_timeout: Duration,
    actors: BTreeMap<u32, RemoteActor>,
    /// Actors gone, kept until [`RETIRE_GRACE`] has passed so that the replay takes the
    /// steps their publishers still hold (iceoryx2 discards what a dropped publisher left
    /// undelivered) before their node goes.
    retiring: Vec<(Instant, RemoteActor)>,
    hosts: BTreeMap<String, HostState>,
    refused: u64,
}

impl Hub {
    fn remote(&mut self, host: &str, actor: u32) -> Result<Option<&RemoteActor>> {
        if let Some(owner) = self.actors.get(&actor).map(|a| a.host.clone()) {
            if owner != host {
                self.refused += 1;
                if self.refused.is_power_of_two() {
                    tracing::warn!(
                        actor,
                        host,
                        owner,
                        refused = self.refused,
                        "bridge/refused_actor: a second host sends steps for an actor index another host owns"
                    );
                }
                return Ok(None);
            }
            return Ok(self.actors.get(&actor));
        }
        let ipc = RunIpc::join(&self.run_id, &format!("actor-{actor}"), self.limits)
            .with_context(|| format!("joining the run for remote actor {actor}"))?;
        let service = ipc.steps(&self.spec)?;
        let sender = ipc.step_publisher(&service, &self.spec, self.send_timeout)?;
        tracing::info!(actor, host, "remote actor joined");
        self.actors.insert(
            actor,
            RemoteActor {
                host: host.to_string(),
                sender,
                _ipc: ipc,
            },
        );
        Ok(self.actors.get(&actor))
    }

    /// Passes on the steps of one message of `host` (sent as `envelope`) and records its
    /// latency, waiting while no replay server subscribes. `false`: a step could not be
    /// passed on because this bridge or the run is stopping;
    /// the message must not be acknowledged (the host sends it again to the next hub).
    fn steps(
        &mut self,
        host: &str,
        headers: &[StepHeader],
        payloads: &[&[u8]],
        envelope: Envelope,
        stopping: &dyn Fn() -> bool,
    ) -> Result<bool> {
        let send_timeout = self.send_timeout;
        // Steps sent since the replay server was last woken, and the actor that sent the
        // last of them: it is woken once per WAKE_EVERY steps and once after the message,
        // not after each step (a system call and often a wake-up each).
        let mut unwoken = 0usize;
        let mut last_sender = None;
        for (header, payload) in headers.iter().zip(payloads) {
            let layout = self.layout;
            let Some(remote) = self.remote(host, header.actor)? else {
                continue;
            };
            // A step the replay does not take within the send timeout (its rate limiter
            // holds the run back) is sent again, as an actor does: never dropped. So is
            // one that reached no subscriber (the replay server not up yet, or restarting):
            // acknowledged, it would be gone from the host too.
            let mut waits = 0u64;
            let mut no_replay_since: Option<Instant> = None;
            loop {
                match write_step_payload(&remote.sender, &layout, header, payload) {
                    Ok(step) => match step.send_without_wake() {
                        Ok(0) if !stopping() => {
                            let since = *no_replay_since.get_or_insert_with(Instant::now);
                            if since.elapsed() >= send_timeout {
                                tracing::warn!(
                                    actor = header.actor,
                                    waited_s = send_timeout.as_secs_f64(),
                                    "bridge/no_replay_server: no replay server subscribed to \
                                     the steps; the remote steps wait"
                                );
                                no_replay_since = Some(Instant::now());
                            }
                            std::thread::sleep(NO_REPLAY_RETRY);
                        }
                        Ok(0) => {
                            tracing::warn!(
                                actor = header.actor,
                                "no replay server at the end: a remote step was not \
                                 delivered; its message stays unacknowledged"
                            );
                            return Ok(false);
                        }
                        Ok(_) => {
                            unwoken += 1;
                            last_sender = Some(header.actor);
                            break;
                        }
                        Err(e) if !mmrl_shared::signals::terminated() => {
                            // (Steps already sent wait for it to take these.)
                            remote.sender.notify();
                            unwoken = 0;
                            waits += 1;
                            tracing::info!(
                                actor = header.actor,
                                waits,
                                "the replay holds the remote steps back ({e:?}); sending again"
                            );
                        }
                        Err(e) => {
                            tracing::warn!(
                                actor = header.actor,
                                "a remote step was not delivered at the end ({e:?}); its \
                                 message stays unacknowledged"
                            );
                            return Ok(false);
                        }
                    },
                    Err(e) => {
                        tracing::warn!(
                            actor = header.actor,
                            host,
                            "bridge/dropped_payload_length: {e}"
                        );
                        break;
                    }
                }
            }
            if unwoken >= WAKE_EVERY {
                remote.sender.notify();
                unwoken = 0;
            }
        }
        if unwoken > 0
            && let Some(remote) = last_sender.and_then(|actor| self.actors.get(&actor))
        {
            remote.sender.notify();
        }
        if let Some(state) = self.hosts.get_mut(host) {
            state.steps += headers.len() as u64;
            if state.latencies_us.len() == LATENCY_WINDOW {
                state.latencies_us.pop_front();
            }
            let latency = unix_us().saturating_sub(envelope.sent_unix_us);
            state.latencies_us.push_back(latency);
        }
        Ok(true)
    }

    /// Drops the actors of `host` that are not in `alive` (every one for `None`).
    fn drop_actors(&mut self, host: &str, alive: Option<&BTreeSet<u32>>, why: &str) {
        let gone: Vec<u32> = self
            .actors
            .iter()
            .filter(|(id, a)| a.host == host && alive.is_none_or(|alive| !alive.contains(id)))
            .map(|(id, _)| *id)
            .collect();
        for actor in gone {
            if let Some(remote) = self.actors.remove(&actor) {
                self.retiring.push((Instant::now(), remote));
            }
            tracing::warn!(
                actor,
                host,
                "remote actor gone ({why}); the replay truncates its open episodes"
            );
        }
    }

    fn heard(&mut self, host: &str) {
        let state = self.hosts.entry(host.to_string()).or_insert_with(|| {
            tracing::info!(host, "actor host connected");
            HostState {
                first_heard: Instant::now(),
                last_heard: Instant::now(),
                steps: 0,
                inbox: Inbox::default(),
                ack_due: false,
                refused_messages: 0,
                latencies_us: std::collections::VecDeque::new(),
                lost: false,
            }
        });
        if state.lost {
            tracing::info!(host, "actor host connected again");
            state.lost = false;
        }
        state.last_heard = Instant::now();
    }

    /// Judges a step message of `host` by its envelope: the envelope when the message is
    /// the one to pass on now, `None` when it is dropped (a duplicate, past a gap, or
    /// without sequence numbers).
    fn judge(&mut self, host: &str, envelope: Option<Envelope>) -> Option<Envelope> {
        let state = self.hosts.get_mut(host)?;
        let Some(envelope) = envelope else {
            tracing::warn!(
                host,
                "bridge/dropped_message: steps without sequence numbers"
            );
            return None;
        };
        state.ack_due = true;
        if state.inbox.accept(envelope) == Verdict::Deliver {
            Some(envelope)
        } else {
            state.refused_messages += 1;
            None
        }
    }

    /// Writes `path` with a line per host (`HubArgs::hosts_file`), the whole file at once,
    /// so that a reader never sees half of it.
    fn write_hosts(&self, path: &std::path::Path) -> Result<()> {
        let mut text =
            String::from("host\tsteps\tsteps_per_s\tlatency_p50_ms\tlatency_p99_ms\tstate\n");
        for (host, state) in &self.hosts {
            let seconds = state
                .last_heard
                .duration_since(state.first_heard)
                .as_secs_f64();
            let rate = if seconds > 0.0 {
                state.steps as f64 / seconds
            } else {
                0.0
            };
            let status = if state.lost { "lost" } else { "connected" };
            let mut sorted: Vec<u64> = state.latencies_us.iter().copied().collect();
            sorted.sort_unstable();
            let [p50, p99] = [0.50, 0.99].map(|q| {
                // Nearest rank; "-" before the first message.
                let rank = ((q * sorted.len() as f64).ceil() as usize).saturating_sub(1);
                sorted
                    .get(rank)
                    .map_or("-".to_string(), |us| format!("{:.1}", *us as f64 / 1000.0))
            });
            text += &format!(
                "{host}\t{}\t{rate:.1}\t{p50}\t{p99}\t{status}\n",
                state.steps
            );
        }
        let partial = path.with_extension("partial");
        std::fs::write(&partial, text)
            .and_then(|()| std::fs::rename(&partial, path))
            .with_context(|| format!("writing {}", path.display()))
    }

    /// The acknowledgements owed now (every host's when `all`), as (host, message).
    fn acks(&mut self, all: bool) -> Result<Vec<(String, Vec<u8>)>> {
        let mut out = Vec::new();
        for (host, state) in &mut self.hosts {
            if !(all || state.ack_due) {
                continue;
            }
            if let Some(ack) = state.inbox.ack() {
                out.push((host.clone(), codec::encode(&ack, &[])?));
            }
            state.ack_due = false;
        }
        Ok(out)
    }
}

/// Runs the hub's bridge until the run's control SHUTDOWN (told to every host) or a stop
/// signal without it ([`SIGNAL_GRACE`]: the hosts wait for the next hub).
pub fn run(args: &HubArgs) -> Result<()> {
    let tls: Option<Tls> = args.tls.files()?;
    let spec = mmrl_shared::spec_file::SpecFile::read(&args.spec)
        .with_context(|| format!("reading the spec {}", args.spec.display()))?;
    let limits = RunLimits {
        actors: args.actors,
        evaluators: args.evaluators,
    };
    let ipc = RunIpc::join(&args.run_id, "bridge-hub", limits).context("joining the run")?;
    let weights = port(
        "weights",
        "subscriber",
        ipc.weights()?.subscriber_builder().create(),
    )?;
    let replay_stats = ipc.replay_stats_subscriber()?;
    let episodes = port(
        "episodes",
        "publisher",
        ipc.episodes()?.publisher_builder().create(),
    )?;
    let control = ipc.control_listener()?;
    let session = link::open(
        &Role::Hub {
            listen: args.listen.clone(),
        },
        tls.as_ref(),
    )?;
    let keys = Keys::for_link(args.link_name.as_deref(), &args.run_id)?;
    let zerr = |what: &str, e: zenoh::Error| anyhow::anyhow!("{what}: {e}");
    // Every host's messages in flight fit, so that Zenoh never blocks a link on a full
    // queue (Zenoh closes a link whose sender waits too long): a host has at most one
    // outbox window unacknowledged, and sends it again after a time without progress
    // ([`crate::reliable::RESEND_AFTER`], backing off), so a few windows per host.
    let up_queue = UP_QUEUE_WINDOWS * crate::host::OUTBOX_MESSAGES * args.actors.max(1) + 64;
    let up = session
        .declare_subscriber(keys.up_any())
        .with(zenoh::handlers::FifoChannel::new(up_queue))
        .wait()
        .map_err(|e| zerr("declaring the steps subscriber", e))?;
    let down = session
        .declare_publisher(keys.down())
        .congestion_control(CongestionControl::Block)
        .wait()
        .map_err(|e| zerr("declaring the down publisher", e))?;
    let hello_queries = session
        .declare_queryable(keys.hello())
        .wait()
        .map_err(|e| zerr("declaring the hello queryable", e))?;
    let hello = codec::encode(
        &Hello {
            run_id: args.run_id.clone(),
            layout_hash: spec.layout_hash,
            spec_summary: spec_summary(&spec),
        },
        &[],
    )?;
    tracing::info!(listen = ?args.listen, tls = tls.is_some(), "hub bridge serving");
    let mut hub = Hub {
        run_id: args.run_id.clone(),
        layout: StepLayout::new(&spec),
        spec,
        limits,
        send_timeout: Duration::from_secs_f64(args.step_send_timeout_s),
        actors: BTreeMap::new(),
        hosts: BTreeMap::new(),
        refused: 0,
        retiring: Vec::new(),
    };
    let host_timeout = Duration::from_secs_f64(args.host_timeout_s);
    let mut latest_weights: Option<Vec<u8>> = None;
    let mut last_stats = Instant::now();
    let mut last_report = Instant::now();
    let mut last_ack = Instant::now();
    let mut last_hosts_file = Instant::now();
    // The run's shutdown, once seen (also while a step waits for a replay server).
    let shutdown_seen = std::cell::Cell::new(false);
    let run_ended = |ended: &mut bool| {
        let mut seen = shutdown_seen.get();
        control
            .try_wait(|event| seen |= event.id.as_value() == control_event::SHUTDOWN)
            .map_err(|e| anyhow::anyhow!("control: {e:?}"))?;
        shutdown_seen.set(seen);
        *ended |= seen;
        Ok::<(), anyhow::Error>(())
    };
    let stopping = || {
        let mut ended = false;
        // A control error here is seen again, and returned, by the loop's own check.
        let _ = run_ended(&mut ended);
        ended || mmrl_shared::signals::terminated()
    };
    loop {
        let mut shutdown = false;
        run_ended(&mut shutdown)?;
        if !shutdown && mmrl_shared::signals::terminated() {
            // A stop signal: the run's own shutdown follows at once when the launcher
            // stops the run; without it this process alone goes (its launcher died, or it
            // was stopped by hand), and the hosts keep their steps for the next hub.
            let since = Instant::now();
            while !shutdown && since.elapsed() < SIGNAL_GRACE {
                std::thread::sleep(Duration::from_millis(50));
                run_ended(&mut shutdown)?;
            }
            if !shutdown {
                tracing::info!(
                    "hub bridge: stopped by a signal, not by the run's shutdown; the actor \
                     hosts hold their steps for the next hub"
                );
                break;
            }
        }
        if shutdown {
            // Said again until every host has left (a host that just reconnected may not
            // have subscribed again yet), for at least SHUTDOWN_LINGER_MIN.
            let message = codec::encode(&Down::Shutdown, &[])?;
            let since = Instant::now();
            loop {
                down.put(message.clone())
                    .wait()
                    .map_err(|e| zerr("sending shutdown", e))?;
                let matching = link::has_subscribers(&down);
                let waited = since.elapsed();
                if waited >= SHUTDOWN_LINGER_MAX || (!matching && waited >= SHUTDOWN_LINGER_MIN) {
                    break;
                }
                std::thread::sleep(Duration::from_millis(100));
            }
            tracing::info!(
                waited_s = since.elapsed().as_secs_f64(),
                "hub bridge: shutdown sent to every actor host"
            );
            break;
        }
        // Steps and the rest from the hosts: up to PASS for the first message, then what is
        // queued, until the queue is empty or PASS is over. The pass ends as soon as the
        // queue is empty, so a host hears its acknowledgement at once and its outbox (a
        // bounded window of messages in flight) never waits on the hub's timer.
        let deadline = Instant::now() + PASS;
        let mut undelivered = false;
        // Messages were still queued when the pass ended: the hub is behind, and a host
        // whose messages wait in the queue is not quiet.
        let mut behind = false;
        let mut first = true;
        loop {
            let received = if first {
                up.recv_timeout(deadline.saturating_duration_since(Instant::now()))
            } else {
                up.try_recv()
            };
            let Some(sample) = received.map_err(|e| zerr("receiving from the hosts", e))? else {
                break;
            };
            first = false;
            let key = sample.key_expr().as_str().to_string();
            let Some(host) = keys.host_of(&key).map(str::to_string) else {
                continue;
            };
            hub.heard(&host);
            let bytes = sample.payload().to_bytes();
            let (message, bulk) = match codec::decode::<Up>(&bytes) {
                Ok(decoded) => decoded,
                Err(e) => {
                    tracing::warn!(host, "bridge/dropped_message: {e}");
                    continue;
                }
            };
            match message {
                Up::Steps {
                    headers,
                    payload_bytes,
                } => {
                    let envelope = sample
                        .attachment()
                        .and_then(|a| Envelope::from_bytes(&a.to_bytes()));
                    let Some(envelope) = hub.judge(&host, envelope) else {
                        continue;
                    };
                    match codec::step_payloads(&headers, &payload_bytes, bulk) {
                        Ok(payloads) => {
                            if !hub.steps(&host, &headers, &payloads, envelope, &stopping)? {
                                undelivered = true;
                                break;
                            }
                        }
                        Err(e) => tracing::warn!(host, "bridge/dropped_message: {e}"),
                    }
                }
                Up::Alive { actors } => {
                    let alive: BTreeSet<u32> = actors.into_iter().collect();
                    hub.drop_actors(&host, Some(&alive), "its process ended");
                }
                Up::Episodes(stats) => {
                    for episode in stats {
                        if let Err(e) = episodes.send_copy(episode) {
                            tracing::warn!("forwarding an episode: {e:?}");
                        }
                    }
                }
            }
            if Instant::now() >= deadline {
                behind = true;
                break;
            }
        }
        if undelivered {
            // Stopping: no acknowledgement of what did not reach the replay. The run's
            // shutdown (seen while a step waited) is still said to every host first, at
            // the top of the loop; a stop signal alone ends this process here.
            if shutdown_seen.get() {
                continue;
            }
            break;
        }
        // Acknowledgements: to the hosts heard from, and to every host now and then.
        let all = last_ack.elapsed() >= ACK_PERIOD;
        if all {
            last_ack = Instant::now();
        }
        for (host, ack) in hub.acks(all)? {
            // Dropped rather than waited for when the link is full: the next one repairs it.
            let put = session.put(keys.ack(&host), ack);
            if let Err(e) = put.congestion_control(CongestionControl::Drop).wait() {
                tracing::warn!(host, "acknowledging steps: {e}");
            }
        }
        // New weights: to every host, and kept for hosts that join later.
        let mut newest: Option<(WeightsHeader, Vec<f32>)> = None;
        while let Some(sample) = weights
            .receive()
            .map_err(|e| anyhow::anyhow!("weights: {e:?}"))?
        {
            newest = Some((*sample.user_header(), sample.payload().to_vec()));
        }
        if let Some((header, values)) = newest {
            let message = codec::encode(&Down::Weights(header), &[&codec::f32_bytes(&values)])?;
            down.put(message.clone())
                .wait()
                .map_err(|e| zerr("sending weights", e))?;
            latest_weights = Some(message);
        }
        if last_stats.elapsed() >= Duration::from_millis(200) {
            last_stats = Instant::now();
            let mut stats = None;
            while let Some(sample) = replay_stats
                .receive()
                .map_err(|e| anyhow::anyhow!("replay stats: {e:?}"))?
            {
                stats = Some(*sample.payload());
            }
            if let Some(stats) = stats {
                down.put(codec::encode(&Down::Stats(stats), &[])?)
                    .wait()
                    .map_err(|e| zerr("sending replay stats", e))?;
            }
        }
        // Joining hosts: the spec, then the newest weights.
        while let Ok(Some(query)) = hello_queries.try_recv() {
            let mut replies = vec![(keys.hello_spec(), hello.clone())];
            replies.extend(latest_weights.clone().map(|w| (keys.hello_weights(), w)));
            for (key, reply) in replies {
                if let Err(e) = query.reply(key, reply).wait() {
                    tracing::warn!("answering a joining host: {e}");
                }
            }
        }
        // Hosts gone quiet: their actors are gone (a partition, a dead host). Judged only
        // once the hub has read every queued message (a busy hub has not heard yet what
        // waits in its queue).
        let quiet: Vec<String> = hub
            .hosts
            .iter()
            .filter(|(_, s)| !behind && !s.lost && s.last_heard.elapsed() > host_timeout)
            .map(|(h, _)| h.clone())
            .collect();
        for host in quiet {
            hub.drop_actors(&host, None, "its host is not heard from");
            if let Some(state) = hub.hosts.get_mut(&host) {
                state.lost = true;
            }
            tracing::warn!(host, "actor host lost");
        }
        hub.retiring
            .retain(|(since, _)| since.elapsed() < RETIRE_GRACE);
        if last_hosts_file.elapsed() >= Duration::from_secs(2) {
            last_hosts_file = Instant::now();
            if let Some(path) = &args.hosts_file {
                hub.write_hosts(path)?;
            }
        }
        if last_report.elapsed() >= Duration::from_secs(10) {
            last_report = Instant::now();
            for (host, state) in hub.hosts.iter().filter(|(_, s)| !s.lost) {
                tracing::info!(
                    host,
                    steps = state.steps,
                    refused_messages = state.refused_messages,
                    "actor host"
                );
            }
        }
    }
    // The last word on every host, however the loop ended.
    if let Some(path) = &args.hosts_file {
        hub.write_hosts(path)?;
    }
    Ok(())
}
