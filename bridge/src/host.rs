//! An actor host's bridge (`mmrl-bridge host`): takes the place of the replay server and
//! the learner for the host's actors. It subscribes to the host's `steps` and `episodes`
//! and sends them to the hub; it publishes the hub's weights and replay stats on the
//! host's services and passes the hub's shutdown on to the host's processes.
//!
//! Before anything flows it asks the hub for the run's spec and refuses to start, printing
//! both, when the host's differs. Every step message is held until the hub acknowledges
//! it and sent again when it did not arrive ([`crate::reliable`]). Backpressure: while no
//! hub subscribes (a partition, a hub restart), or once the held messages fill
//! [`OUTBOX_BYTES`], the bridge stops taking steps, so they wait in the host's bounded
//! `steps` queues (`mmrl_shared::ipc::STEPS_BUFFER` per actor) and the actors then block in
//! their sends, as they do when a local replay holds them back; memory never grows. The
//! Zenoh client keeps reconnecting; once the hub is back, what the host holds goes out
//! again and the steps flow again. Steps of an episode cut by a partition that the hub
//! gave up on are refused by the replay's episode-order rule: no episode is stored
//! half-way.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use mmrl_shared::ipc::wake::{Wake, take_events, wait_events, wake_event};
use mmrl_shared::ipc::{RunIpc, RunLimits, StepReceipt, WeightsSender, receive_step, spec_summary};
use mmrl_shared::wire::EnvSpec;
use zenoh::Wait as _;
use zenoh::bytes::ZBytes;
use zenoh::handlers::RingChannel;
use zenoh::qos::CongestionControl;

use crate::codec::{self, Down, Hello, Up};
use crate::link::{self, Keys, Role, Tls};
use crate::reliable::{Ack, Envelope, Outbox, unix_us};

/// `mmrl-bridge host` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct HostArgs {
    /// Run id (the hub's).
    #[arg(long)]
    pub run_id: String,
    /// The run's name on the link (the Zenoh key prefix; `cluster.name`), the same on the
    /// hub and every actor host. Default: the run id.
    #[arg(long)]
    pub link_name: Option<String>,
    /// This host's EnvSpec file: it must be the hub's.
    #[arg(long)]
    pub spec: PathBuf,
    /// The hub's Zenoh endpoints (`tcp/10.0.0.1:7447`, `tls/hub:7447`; repeatable).
    #[arg(long, required = true)]
    pub connect: Vec<String>,
    /// This host's name on the link (unique per run; letters, digits, `-`, `_`).
    #[arg(long)]
    pub host: String,
    /// Actor processes of the whole run (sizes the host's services as the hub's).
    #[arg(long)]
    pub actors: usize,
    /// Started by the launcher (`mmrl --role actors`): on the hub's shutdown this bridge
    /// only exits (0), and the launcher stops the host's processes as it stops a run.
    /// Without it the bridge sends the host's processes the run's shutdown itself.
    #[arg(long)]
    pub launched: bool,
    /// Evaluator processes on this host (0: the evaluator runs on the hub).
    #[arg(long, default_value_t = 0)]
    pub evaluators: usize,
    /// Seconds to wait for the hub's hello before giving up.
    #[arg(long, default_value_t = 30.0)]
    pub hello_timeout_s: f64,
    #[command(flatten)]
    pub tls: crate::TlsArgs,
}

/// Most steps one message carries.
const STEPS_PER_MESSAGE: usize = 32;
/// Most bytes of step messages held unacknowledged (about 780 real-size steps: some tens
/// of ms of a fast link's flow, so that waiting for acknowledgements does not slow it).
pub const OUTBOX_BYTES: usize = 16 << 20;
/// ... and most messages: fewer than the hub's Zenoh subscriber queues (256), so that a
/// slow hub holds this host back through its acknowledgements, never by a put that waits
/// (a put that waits 5 s makes Zenoh close the link).
pub const OUTBOX_MESSAGES: usize = 128;
/// Messages of the hub kept while the host's bridge is busy (the newest; see `run`) ...
const DOWN_QUEUE: usize = 16;
/// ... and acknowledgements.
const ACK_QUEUE: usize = 8;
/// How often the host says which of its actors are alive ...
const ALIVE_PERIOD: Duration = Duration::from_secs(1);
/// ... and how often it looks (a change is sent at once).
const ALIVE_CHECK_PERIOD: Duration = Duration::from_millis(250);
/// The longest the loop waits for steps (or, with a full outbox, for an acknowledgement)
/// before it looks at the rest again.
const WAIT: Duration = Duration::from_millis(5);

/// A number for this start of the host's bridge, unlike any other start's (the hub tells
/// a restarted host bridge's messages from the last one's by it).
fn incarnation() -> u64 {
    use std::hash::{BuildHasher, Hasher};
    let mut hasher = std::collections::hash_map::RandomState::new().build_hasher();
    hasher.write_u32(std::process::id());
    hasher.finish()
}

/// Asks the hub for the run's spec until it answers; refuses a hub of another spec.
/// Returns the hub's newest weights message, if it has one.
fn hello(
    session: &zenoh::Session,
    keys: &Keys,
    spec: &EnvSpec,
    timeout: Duration,
) -> Result<Option<Vec<u8>>> {
    let deadline = Instant::now() + timeout;
    loop {
        let replies = session
            .get(keys.hello())
            .timeout(Duration::from_secs(2))
            .wait()
            .map_err(|e| anyhow::anyhow!("asking the hub for the run's spec: {e}"))?;
        let (mut spec_answer, mut weights_answer) = (None, None);
        while let Ok(reply) = replies.recv() {
            if let Ok(sample) = reply.result() {
                let bytes = sample.payload().to_bytes().into_owned();
                let key = sample.key_expr().as_str();
                if key == keys.hello_spec() {
                    spec_answer = Some(bytes);
                } else if key == keys.hello_weights() {
                    weights_answer = Some(bytes);
                }
            }
        }
        if let Some(answer) = spec_answer {
            let (hub, _): (Hello, _) = codec::decode(&answer).context("the hub's hello")?;
            if hub.layout_hash != spec.layout_hash {
                bail!(
                    "this host's environment differs from the hub's; refusing to join.\n  \
                     this host: {}\n  the hub:   {}",
                    spec_summary(spec),
                    hub.spec_summary
                );
            }
            return Ok(weights_answer);
        }
        if Instant::now() >= deadline {
            bail!("the hub did not answer in {:.0} s", timeout.as_secs_f64());
        }
    }
}

/// The host's side of what the hub sends.
struct Local {
    ipc: RunIpc,
    weights: Option<WeightsSender>,
    stats: mmrl_shared::ipc::ReplayStatsPublisher,
    actors_wake: mmrl_shared::ipc::wake::WakeNotifier,
    control: mmrl_shared::ipc::ControlNotifier,
    /// `--launched`.
    launched: bool,
}

impl Local {
    /// Acts on one message of the hub (its shutdown is the watch's, in `run`).
    fn down(&mut self, bytes: &[u8]) -> Result<()> {
        let (message, bulk) = match codec::decode::<Down>(bytes) {
            Ok(decoded) => decoded,
            Err(e) => {
                tracing::warn!("bridge/dropped_message from the hub: {e}");
                return Ok(());
            }
        };
        match message {
            Down::Weights(header) => {
                let values = match codec::f32s(bulk, header.parameter_count) {
                    Ok(values) => values,
                    Err(e) => {
                        tracing::warn!("bridge/dropped_message: weights: {e}");
                        return Ok(());
                    }
                };
                if self.weights.is_none() {
                    self.weights = Some(self.ipc.weights_publisher(values.len())?);
                }
                if let Some(sender) = &self.weights {
                    sender.publish(&header, &values)?;
                    tracing::debug!(version = header.version, "weights from the hub");
                }
            }
            Down::Stats(stats) => {
                if let Err(e) = self.stats.send_copy(stats) {
                    tracing::warn!("publishing replay stats: {e:?}");
                }
                self.actors_wake.notify();
            }
            // Seen by the shutdown watch, which also sees it while `run` waits in a put.
            Down::Shutdown => {}
        }
        Ok(())
    }

    /// The hub ended the run: the host's processes are told (unless the launcher does it).
    fn end(&self) -> Result<()> {
        tracing::info!("the hub ends the run");
        if !self.launched {
            self.control.shutdown()?;
        }
        Ok(())
    }
}

/// Runs an actor host's bridge until the hub's shutdown or SIGTERM.
pub fn run(args: &HostArgs) -> Result<()> {
    mmrl_shared::ipc::check_run_id(&args.host).context("--host")?;
    let tls: Option<Tls> = args.tls.files()?;
    let spec = mmrl_shared::spec_file::SpecFile::read(&args.spec)
        .with_context(|| format!("reading the spec {}", args.spec.display()))?;
    let hello_timeout = Duration::from_secs_f64(args.hello_timeout_s);
    let started = Instant::now();
    // A client session opens only once the hub takes the link (it may start later).
    let session = loop {
        match link::open(
            &Role::Host {
                connect: args.connect.clone(),
            },
            tls.as_ref(),
        ) {
            Ok(session) => break session,
            Err(e) if started.elapsed() >= hello_timeout => {
                bail!(
                    "the hub did not answer in {:.0} s: {e:#}",
                    hello_timeout.as_secs_f64()
                )
            }
            Err(e) => {
                tracing::info!("no link to the hub yet ({e:#}); trying again");
                std::thread::sleep(Duration::from_millis(500));
            }
        }
    };
    let keys = Keys::for_link(args.link_name.as_deref(), &args.run_id)?;
    let newest_weights = hello(
        &session,
        &keys,
        &spec,
        hello_timeout.saturating_sub(started.elapsed()),
    )?;
    tracing::info!(host = args.host, "joined the hub");
    let limits = RunLimits {
        actors: args.actors,
        evaluators: args.evaluators,
    };
    let ipc = RunIpc::join(&args.run_id, "bridge-host", limits).context("joining the run")?;
    let steps = ipc.step_subscriber(&spec)?;
    let episodes = ipc.episode_subscriber()?;
    let work = ipc.wake_listener(Wake::Replay)?;
    let mut local = Local {
        stats: ipc.replay_stats_publisher()?,
        actors_wake: ipc.wake_notifier(Wake::Actors)?,
        control: ipc.control_notifier()?,
        weights: None,
        launched: args.launched,
        ipc,
    };
    if let Some(message) = newest_weights {
        local.down(&message)?;
    }
    let zerr = |what: &str, e: zenoh::Error| anyhow::anyhow!("{what}: {e}");
    // Ring channels: while this thread waits in a put (the hub is slow to take steps), what
    // the hub sends is kept without ever holding up Zenoh's receiving side, which would
    // hold up the hub's sends and so its taking of steps: a deadlock. What the hub sends
    // is the newest state (acknowledgements are cumulative, weights and stats latest-only,
    // shutdown said until every host has left), so the oldest may go.
    let down = session
        .declare_subscriber(keys.down())
        .with(RingChannel::new(DOWN_QUEUE))
        .wait()
        .map_err(|e| zerr("declaring the down subscriber", e))?;
    // The hub's shutdown is watched on Zenoh's side, so that it is seen even while this
    // thread waits in a put to a hub that has stopped taking steps to end the run.
    let hub_ended = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let watch = hub_ended.clone();
    let _shutdown_watch = session
        .declare_subscriber(keys.down())
        .callback(move |sample| {
            let bytes = sample.payload().to_bytes();
            if matches!(codec::decode::<Down>(&bytes), Ok((Down::Shutdown, _))) {
                watch.store(true, std::sync::atomic::Ordering::Relaxed);
            }
        })
        .wait()
        .map_err(|e| zerr("declaring the shutdown watch", e))?;
    let acks = session
        .declare_subscriber(keys.ack(&args.host))
        .with(RingChannel::new(ACK_QUEUE))
        .wait()
        .map_err(|e| zerr("declaring the ack subscriber", e))?;
    let up = session
        .declare_publisher(keys.up(&args.host))
        .congestion_control(CongestionControl::Block)
        .wait()
        .map_err(|e| zerr("declaring the up publisher", e))?;
    let send = |envelope: Envelope, message: ZBytes| {
        up.put(message)
            .attachment(envelope.to_bytes().to_vec())
            .wait()
            .map_err(|e| zerr("sending steps", e))
    };
    let mut outbox: Outbox<ZBytes> =
        Outbox::new(incarnation(), OUTBOX_BYTES, OUTBOX_MESSAGES, Instant::now());
    let mut last_alive: Option<(Instant, BTreeSet<u32>)> = None;
    // Actors whose process ended, with the first sequence number after their last steps.
    let mut ending: BTreeMap<u32, u64> = BTreeMap::new();
    let mut last_check = Instant::now() - ALIVE_CHECK_PERIOD;
    let mut linked = true;
    // Actors whose flush requests are not answered yet.
    let mut flush_asked: BTreeSet<usize> = BTreeSet::new();
    let (mut sent, mut resent): (u64, u64) = (0, 0);
    loop {
        if mmrl_shared::signals::terminated() {
            break;
        }
        if hub_ended.load(std::sync::atomic::Ordering::Relaxed) {
            return local.end();
        }
        // A full outbox is freed by an acknowledgement, not by a step (the actors, blocked
        // on their full queues, send no wake-up): then wait for that.
        let mut first_ack = None;
        let mut events = if linked && !outbox.has_room() {
            first_ack = acks
                .recv_timeout(WAIT)
                .map_err(|e| zerr("receiving acknowledgements", e))?;
            Vec::new()
        } else {
            wait_events(&work, WAIT)?
        };
        take_events(&work, &mut events)?;
        flush_asked.extend(
            events
                .iter()
                .filter_map(|id| id.checked_sub(wake_event::FLUSH)),
        );
        while let Ok(Some(sample)) = down.try_recv() {
            local.down(&sample.payload().to_bytes())?;
        }
        if let Some(sender) = &local.weights {
            sender.deliver_history()?;
        }
        let mut resend_now = false;
        while let Some(sample) = first_ack.take().or_else(|| acks.try_recv().ok().flatten()) {
            match codec::decode::<Ack>(&sample.payload().to_bytes()) {
                Ok((ack, _)) => resend_now |= outbox.ack(ack, Instant::now()),
                Err(e) => tracing::warn!("bridge/dropped_message: an ack from the hub: {e}"),
            }
        }
        let matching = link::has_subscribers(&up);
        if matching != linked {
            linked = matching;
            if linked {
                tracing::info!(
                    held = outbox.held(),
                    "the hub is back: what the host holds goes out again, and steps flow again"
                );
                resend_now = true;
            } else {
                tracing::warn!(
                    held = outbox.held(),
                    "no hub on the link: steps wait in the host's queues (actors block once they are full)"
                );
            }
        }
        if !linked {
            continue;
        }
        if resend_now || outbox.resend_due(Instant::now()) {
            let again = outbox.resend(Instant::now());
            resent += again.len() as u64;
            tracing::debug!(messages = again.len(), resent, "bridge/resent");
            for (envelope, message) in again {
                if let Err(e) = send(envelope, message) {
                    tracing::warn!("resending steps: {e:#}; they stay held");
                    break;
                }
            }
        }
        // Steps, a message of up to STEPS_PER_MESSAGE at a time, until the queues are empty
        // or the outbox is full.
        let mut drained = false;
        while outbox.has_room() {
            let mut headers = Vec::new();
            let mut payload_bytes = Vec::new();
            // Every step of the run has the same payload size: room for a full message
            // at the first step, so the bulk is not moved as it grows.
            let mut bulk: Vec<u8> = Vec::new();
            while headers.len() < STEPS_PER_MESSAGE {
                match receive_step(&steps)? {
                    StepReceipt::Step(step) => {
                        if bulk.capacity() == 0 {
                            bulk.reserve_exact(STEPS_PER_MESSAGE * step.payload().len());
                        }
                        headers.push(*step.user_header());
                        payload_bytes.push(step.payload().len() as u32);
                        bulk.extend_from_slice(step.payload());
                    }
                    StepReceipt::Empty | StepReceipt::AtBorrowLimit => break,
                }
            }
            if headers.is_empty() {
                drained = true;
                break;
            }
            sent += headers.len() as u64;
            // The head and the bulk as one message of two parts: the bulk is not copied
            // again (Zenoh reads both parts into its batches).
            let head = codec::head(
                &Up::Steps {
                    headers,
                    payload_bytes,
                },
                0,
            )?;
            let bytes = head.len() + bulk.len();
            let mut writer = ZBytes::writer();
            writer.append(ZBytes::from(head));
            writer.append(ZBytes::from(bulk));
            let message = writer.finish();
            let envelope = outbox.push(message.clone(), bytes, Instant::now(), unix_us());
            if let Err(e) = send(envelope, message) {
                // Held: it goes out again with the rest once the link is back.
                tracing::warn!("sending steps: {e:#}; they stay held");
                break;
            }
        }
        // The queues were seen empty, so every step an actor sent before its flush request
        // is held here (its publisher may go): answer the requests. Not while steps still
        // wait in the queues behind a full outbox (iceoryx2 drops what a gone publisher
        // left queued): those requests wait for a pass that empties the queues.
        if drained {
            for actor in std::mem::take(&mut flush_asked) {
                local.actors_wake.notify_event(wake_event::FLUSH + actor);
            }
        }
        let mut finished = Vec::new();
        while let Some(sample) = episodes
            .receive()
            .map_err(|e| anyhow::anyhow!("episodes: {e:?}"))?
        {
            if sample.payload().eval == 0 {
                finished.push(*sample.payload());
            }
        }
        if !finished.is_empty() {
            up.put(codec::encode(&Up::Episodes(finished), &[])?)
                .wait()
                .map_err(|e| zerr("sending episodes", e))?;
        }
        if last_check.elapsed() < ALIVE_CHECK_PERIOD {
            continue;
        }
        last_check = Instant::now();
        let live: BTreeSet<u32> = local
            .ipc
            .live_nodes()?
            .iter()
            .filter_map(|n| n.name.as_deref()?.strip_prefix("actor-")?.parse().ok())
            .collect();
        let alive = reported_alive(
            &live,
            last_alive.as_ref().map(|(_, reported)| reported),
            &mut ending,
            &outbox,
        );
        let due = last_alive
            .as_ref()
            .is_none_or(|(at, last)| at.elapsed() >= ALIVE_PERIOD || *last != alive);
        if due {
            up.put(codec::encode(
                &Up::Alive {
                    actors: alive.iter().copied().collect(),
                },
                &[],
            )?)
            .wait()
            .map_err(|e| zerr("sending the alive actors", e))?;
            tracing::debug!(sent, resent, held = outbox.held(), actors = ?alive, "host bridge");
            last_alive = Some((Instant::now(), alive));
        }
    }
    Ok(())
}

/// The actors to report alive: the live ones, and those whose process ended (`ending`:
/// each with the sequence number of the first message after its last steps) until the hub
/// has acknowledged every message before that. The alive report goes outside the numbered
/// messages, so a report that an actor is gone could overtake its last steps while they
/// are sent again (a lossy link): the hub would drop the actor, the replay truncate its
/// episode, and the late steps be lost or refused. An actor that ended has sent every step
/// (its flush handshake), so the steps pushed so far are all of them.
fn reported_alive(
    live: &BTreeSet<u32>,
    reported: Option<&BTreeSet<u32>>,
    ending: &mut BTreeMap<u32, u64>,
    outbox: &Outbox<ZBytes>,
) -> BTreeSet<u32> {
    for actor in reported.into_iter().flatten() {
        if !live.contains(actor) {
            ending.entry(*actor).or_insert_with(|| outbox.next_seq());
        }
    }
    ending.retain(|actor, after| !live.contains(actor) && !outbox.acknowledged_below(*after));
    live.iter().chain(ending.keys()).copied().collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_ended_actor_is_reported_gone_only_once_its_last_steps_are_acknowledged() {
        let now = Instant::now();
        let mut outbox: Outbox<ZBytes> = Outbox::new(1, 1 << 20, 16, now);
        let mut ending = BTreeMap::new();
        let set = |actors: &[u32]| actors.iter().copied().collect::<BTreeSet<u32>>();
        // Actors 0 and 1 live; two messages of their steps are in flight.
        let first = reported_alive(&set(&[0, 1]), None, &mut ending, &outbox);
        assert_eq!(first, set(&[0, 1]));
        outbox.push(ZBytes::from(vec![0u8]), 1, now, 0);
        outbox.push(ZBytes::from(vec![1u8]), 1, now, 0);
        // Actor 1 ended: still reported while its steps are unacknowledged.
        let second = reported_alive(&set(&[0]), Some(&first), &mut ending, &outbox);
        assert_eq!(second, set(&[0, 1]));
        // Later messages (actor 0's) do not hold it back once the earlier are acknowledged.
        outbox.push(ZBytes::from(vec![2u8]), 1, now, 0);
        outbox.ack(
            Ack {
                tag: 1,
                next: 1,
                gap: false,
            },
            now,
        );
        assert_eq!(
            reported_alive(&set(&[0]), Some(&second), &mut ending, &outbox),
            set(&[0, 1])
        );
        outbox.ack(
            Ack {
                tag: 1,
                next: 2,
                gap: false,
            },
            now,
        );
        let third = reported_alive(&set(&[0]), Some(&second), &mut ending, &outbox);
        assert_eq!(
            third,
            set(&[0]),
            "every message before its end is acknowledged"
        );
        assert!(ending.is_empty());
        // An actor that comes back (a restart) is live again at once.
        assert_eq!(
            reported_alive(&set(&[0, 1]), Some(&third), &mut ending, &outbox),
            set(&[0, 1])
        );
    }
}
