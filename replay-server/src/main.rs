//! `mmrl-replay`: the replay server process. It joins a run's iceoryx2 services
//! (`mmrl_shared::ipc`), stores every step from the `steps` service in a [`Table`],
//! answers `sample` requests with batches assembled straight into the loaned response
//! memory, publishes [`mmrl_shared::wire::ReplayStats`] on `replay_stats` (and logs them),
//! writes incremental checkpoints on a period and on SIGTERM / the control SHUTDOWN event,
//! and restores the newest complete checkpoint on start. `--verify` restores it and runs the
//! full consistency check instead of serving.
//!
//! Both sides wait without blocking each other: steps the rate limiter holds back stay
//! borrowed from the subscriber in the [`Intake`] (a few per actor; then the actors feel
//! backpressure) and are inserted from the actors in turn, so that no actor starves, a request the limiter holds back stays pending until it can be served or
//! its `timeout_ms` passes (then it is answered TIMEOUT). The iceoryx2 ports live on the
//! main thread; batch rows are copied by the table's worker threads, checkpoints are
//! written by their own thread.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, PoisonError};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use clap::Parser;
use mmrl_replay::checkpoint::{Checkpointer, RestoreInfo, restore};
use mmrl_replay::intake::Incarnations;
use mmrl_replay::journal::{self, AfterReplay, Journal};
use mmrl_replay::{InsertError, Intake, ReplayConfig, SampleError, Table};
use mmrl_shared::batch::{HEADER_BYTES, empty_header, encode_header};
use mmrl_shared::ipc::roles::{ReplayPorts, ReplayWakeups};
use mmrl_shared::ipc::wake::{Flow, LoopEnd, event_loop, wake_event};
use mmrl_shared::ipc::{
    ActiveSampleRequest, PublisherId, ReceivedStep, RunIpc, RunLimits, STEPS_MAX_BORROWED,
    StepReceipt,
};
use mmrl_shared::signals;
use mmrl_shared::spec_file::SpecFile;
use mmrl_shared::validate::Rejection;
use mmrl_shared::wire::{EnvSpec, ReplayStats, SampleRequest, batch_status, control_event};

/// Command line.
#[derive(Debug, Parser)]
#[command(name = "mmrl-replay", about = "mmrl replay server")]
struct Cli {
    /// Run id (namespaces every iceoryx2 service of the run).
    #[arg(long)]
    run_id: String,
    /// TOML file with the run's environment spec (`mmrl_shared::spec_file`).
    #[arg(long)]
    spec: PathBuf,
    /// TOML file with the `ReplayConfig` (defaults when absent).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Actor processes of the run (sizes the services).
    #[arg(long, default_value_t = 4)]
    actors: usize,
    /// Evaluator processes of the run.
    #[arg(long, default_value_t = 0)]
    evaluators: usize,
    /// Check the spec and the config (build the table once) and exit, starting nothing.
    #[arg(long)]
    check: bool,
    /// With --check: write the config with every default filled in (TOML) to this file.
    #[arg(long, requires = "check")]
    resolved: Option<PathBuf>,
    /// Restore the newest complete checkpoint of `checkpoint.dir`, check every stored step,
    /// link and window (`Table::check_consistency`), print the report and exit (non-zero
    /// when there is no checkpoint or a problem), starting nothing.
    #[arg(long)]
    verify: bool,
}

fn read_spec(path: &Path) -> anyhow::Result<EnvSpec> {
    SpecFile::read(path).context("reading the run's spec file")
}

/// The last two checkpoints' cuts, older first, for the journal thread.
type Cuts = Arc<[AtomicU64; 2]>;

/// Tells the durability threads to write once more and end; they sleep on it between
/// writes (no polling).
#[derive(Debug, Default)]
struct Stop {
    stopped: Mutex<bool>,
    changed: Condvar,
}

impl Stop {
    fn set(&self) {
        *self.stopped.lock().unwrap_or_else(PoisonError::into_inner) = true;
        self.changed.notify_all();
    }

    /// Sleeps until `deadline` or until stopped; true when stopped.
    fn wait_until(&self, deadline: Instant) -> bool {
        let mut stopped = self.stopped.lock().unwrap_or_else(PoisonError::into_inner);
        while !*stopped {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                break;
            }
            stopped = self
                .changed
                .wait_timeout(stopped, left)
                .unwrap_or_else(PoisonError::into_inner)
                .0;
        }
        *stopped
    }
}

/// Writes checkpoints every `period` and once more when `stop` is set; after each, tells
/// the journal their cuts.
fn checkpoint_thread(
    table: Arc<Table>,
    mut checkpointer: Checkpointer,
    period: Duration,
    cuts: Cuts,
    stop: Arc<Stop>,
) {
    let mut last = Instant::now();
    loop {
        let stopping = stop.wait_until(last + period);
        if stopping || last.elapsed() >= period {
            let started = Instant::now();
            match checkpointer.write(&table) {
                Ok(info) => tracing::info!(
                    seq = info.seq,
                    steps = info.cut - info.from,
                    cut = info.cut,
                    mb = info.bytes as f64 / 1e6,
                    seconds = started.elapsed().as_secs_f64(),
                    "replay checkpoint written"
                ),
                Err(err) => tracing::error!(%err, "replay checkpoint failed"),
            }
            for (cut, stored) in checkpointer.cuts().iter().zip(cuts.iter()) {
                stored.store(*cut, Ordering::SeqCst);
            }
            last = Instant::now();
            if stopping {
                return;
            }
        }
    }
}

/// Appends the insert journal every `period` and once more when `stop` is set, and lets it
/// follow the checkpoints' `cuts`.
fn journal_thread(
    table: Arc<Table>,
    mut journal: Journal,
    period: Duration,
    cuts: Cuts,
    stop: Arc<Stop>,
) {
    let mut failing = false;
    let mut paused = false;
    let mut stopping = false;
    loop {
        let due = Instant::now() + period;
        match journal.append(&table) {
            Ok(info) => {
                if failing {
                    tracing::info!("the replay journal is written again");
                    failing = false;
                }
                if info.paused && !paused {
                    tracing::warn!(
                        lapped = info.lapped,
                        "inserts outran the replay journal by a whole table (the disk is \
                         slower than the inserts): it pauses until the next checkpoint, and a \
                         crash before then restores only the steps before the gap"
                    );
                } else if paused && !info.paused {
                    tracing::info!("the replay journal resumes after the checkpoint");
                }
                paused = info.paused;
            }
            Err(err) => {
                if !failing {
                    tracing::error!(%err, "replay journal append failed (retried every period)");
                }
                failing = true;
            }
        }
        let cuts = [0, 1].map(|index| cuts[index].load(Ordering::SeqCst));
        if let Err(err) = journal.follow_checkpoints(cuts) {
            tracing::error!(%err, "starting a new replay journal file failed");
        }
        if stopping {
            return;
        }
        stopping = stop.wait_until(due);
    }
}

/// The checkpoint settings a server cannot run with, named.
fn check_checkpoint_config(config: &ReplayConfig) -> anyhow::Result<()> {
    let checkpoint = &config.checkpoint;
    for (key, value) in [
        ("replay.checkpoint.period_s", checkpoint.period_s),
        (
            "replay.checkpoint.journal_period_s",
            checkpoint.journal_period_s,
        ),
    ] {
        if !(value.is_finite() && value >= 0.0) {
            bail!("{key} = {value}: give a finite number of seconds ≥ 0");
        }
    }
    Ok(())
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let spec = read_spec(&cli.spec)?;
    let config: ReplayConfig = match &cli.config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            toml::from_str(&text)
                .with_context(|| format!("parsing replay config {}", path.display()))?
        }
        None => ReplayConfig::default(),
    };
    check_checkpoint_config(&config)?;
    if cli.check {
        let capacity = Table::check_config(spec, &config).context("checking the replay config")?;
        if let Some(path) = &cli.resolved {
            std::fs::write(path, toml::to_string(&config)?)
                .with_context(|| format!("writing {}", path.display()))?;
        }
        println!("replay config ok: {spec}, capacity {capacity} steps");
        return Ok(());
    }
    if cli.verify {
        let dir = config
            .checkpoint
            .dir
            .as_ref()
            .context("--verify needs replay.checkpoint.dir")?;
        let restored = restore(dir, spec, &config).context("restoring the replay checkpoint")?;
        let (table, what) = match restored {
            Some((table, info)) => (
                table,
                format!(
                    "checkpoint {} (cut {}, {} newer skipped)",
                    info.seq, info.cut, info.skipped
                ),
            ),
            None => (
                Table::new(spec, &config).context("building the replay table")?,
                "no checkpoint".to_string(),
            ),
        };
        let journaled = journal::replay(dir, &table, AfterReplay::Keep)
            .context("replaying the replay journal")?;
        if table.next_id() == 0 {
            bail!(
                "no complete replay checkpoint and no journal in {}",
                dir.display()
            );
        }
        let report = table.check_consistency();
        println!(
            "replay consistency of {what} and {} journaled steps (next id {}): {report}",
            journaled.steps,
            table.next_id()
        );
        if !report.is_consistent() {
            bail!("the replay checkpoint is inconsistent");
        }
        return Ok(());
    }
    signals::install().context("installing the signal handlers")?;

    let mut restored: Option<RestoreInfo> = None;
    let journaling = config.checkpoint.journal_period_s > 0.0;
    let table = match (&config.checkpoint.dir, config.checkpoint.restore) {
        (Some(dir), true) => {
            let table =
                match restore(dir, spec, &config).context("restoring the replay checkpoint")? {
                    Some((table, info)) => {
                        restored = Some(info);
                        table
                    }
                    None => Table::new(spec, &config).context("building the replay table")?,
                };
            // The steps stored after that checkpoint (or since the start, without one).
            journal::replay(dir, &table, AfterReplay::Tidy)
                .context("replaying the replay journal")?;
            if !journaling {
                journal::clear(dir).context("removing the replay journal")?;
            }
            table
        }
        (Some(dir), false) => {
            journal::clear(dir).context("removing the replay journal")?;
            Table::new(spec, &config).context("building the replay table")?
        }
        (None, _) => Table::new(spec, &config).context("building the replay table")?,
    };
    let table = Arc::new(table);
    tracing::info!(
        %spec,
        capacity = table.capacity(),
        bytes_per_step = table.bytes_per_step(),
        restored_cut = restored.map(|info| info.cut),
        next_id = table.next_id(),
        "replay table ready"
    );

    let stop_durability = Arc::new(Stop::default());
    let mut durability = Vec::new();
    if let Some(dir) = &config.checkpoint.dir {
        let checkpointer = Checkpointer::new(dir, restored.as_ref())?;
        let cuts: Cuts = Arc::new(checkpointer.cuts().map(AtomicU64::new));
        if journaling {
            let journal = Journal::start(dir, &table).context("starting the replay journal")?;
            let (table, cuts, stop) = (
                Arc::clone(&table),
                Arc::clone(&cuts),
                Arc::clone(&stop_durability),
            );
            let period = Duration::from_secs_f64(config.checkpoint.journal_period_s);
            durability.push(
                std::thread::Builder::new()
                    .name("replay-journal".into())
                    .spawn(move || journal_thread(table, journal, period, cuts, stop))
                    .context("starting the journal thread")?,
            );
        }
        let (table, stop) = (Arc::clone(&table), Arc::clone(&stop_durability));
        let period = Duration::from_secs_f64(config.checkpoint.period_s.max(0.1));
        durability.push(
            std::thread::Builder::new()
                .name("replay-checkpoint".into())
                .spawn(move || checkpoint_thread(table, checkpointer, period, cuts, stop))
                .context("starting the checkpoint thread")?,
        );
    }

    let result = serve(&cli, &spec, &config, &table);
    table.shutdown();
    stop_durability.set();
    for handle in durability {
        if handle.join().is_err() {
            tracing::error!("a checkpoint or journal thread panicked");
        }
    }
    result
}

/// Closes (as truncated) the open episodes of actors whose node (`actor-<index>`, see
/// `mmrl-actor`) is no longer alive in the run, and returns those actors (what their
/// publishers still have queued is stale then). A restarted actor needs no help: its first
/// step closes its old episode.
fn close_dead_actors(ipc: &RunIpc, table: &Table) -> Vec<u32> {
    let open = table.actors_with_open_episodes();
    if open.is_empty() {
        return Vec::new();
    }
    let Ok(live) = ipc.live_nodes() else {
        return Vec::new();
    };
    let alive: std::collections::BTreeSet<u32> = live
        .iter()
        .filter_map(|node| node.name.as_deref()?.strip_prefix("actor-")?.parse().ok())
        .collect();
    let mut gone = Vec::new();
    for actor in open {
        if !alive.contains(&actor) {
            let closed = table.close_actor(actor);
            tracing::warn!(
                actor,
                episodes = closed,
                "actor is gone; its open episodes end as truncated"
            );
            gone.push(actor);
        }
    }
    gone
}

/// How often the server looks for actors whose process is gone.
const LIVENESS_PERIOD: Duration = Duration::from_secs(1);

/// A request held until the limiter lets it through or its deadline passes.
struct Pending {
    active: ActiveSampleRequest,
    request: SampleRequest,
    deadline: Instant,
}

/// The replay server's side of the run's services, a method per service: steps in, sample
/// requests answered, dead actors' episodes closed, stats out, control heard.
struct ReplayServer<'a> {
    spec: &'a EnvSpec,
    table: &'a Table,
    ipc: RunIpc,
    ports: ReplayPorts,
    /// Actors that asked to hear once the server holds every step they sent.
    flush_asked: Vec<u32>,
    /// Received steps not yet inserted (borrowed, no copy), taken round-robin by actor.
    intake: Intake<ReceivedStep>,
    incarnations: Incarnations<PublisherId>,
    stale_dropped: u64,
    /// The limiter holds the intake back.
    held: bool,
    pending: Vec<Pending>,
    max_pending: usize,
    workers: usize,
    stats_period: Duration,
    last_stats: (Instant, ReplayStats),
    last_liveness: Instant,
}

impl<'a> ReplayServer<'a> {
    /// Joins the run and opens the server's ports, and the listeners its loop waits on.
    fn open(
        cli: &Cli,
        spec: &'a EnvSpec,
        config: &ReplayConfig,
        table: &'a Table,
    ) -> anyhow::Result<(Self, ReplayWakeups)> {
        let run_id = cli.run_id.as_str();
        let limits = RunLimits {
            actors: cli.actors,
            evaluators: cli.evaluators,
        };
        let ipc = RunIpc::join(run_id, "replay", limits).context("joining the run")?;
        let (ports, wakeups) = (ipc.replay_ports(spec, HEADER_BYTES)).context("the ports")?;
        tracing::info!(run_id = %run_id, "replay server serving");
        let server = ReplayServer {
            spec,
            table,
            ipc,
            ports,
            flush_asked: Vec::new(),
            intake: Intake::new(STEPS_MAX_BORROWED * limits.step_publishers()),
            incarnations: Incarnations::default(),
            stale_dropped: 0,
            held: false,
            pending: Vec::new(),
            max_pending: config.prefetch.max(1) * 4,
            workers: config.worker_count(),
            stats_period: Duration::from_secs_f64(config.stats_period_s.max(0.1)),
            last_stats: (Instant::now(), table.stats()),
            last_liveness: Instant::now(),
        };
        Ok((server, wakeups))
    }

    /// Serves until a signal or the control SHUTDOWN event, asleep on a WaitSet whenever
    /// a turn finds nothing to do (steps, requests and control wake it, and its own next
    /// deadline: stats, the liveness check, a held request's timeout).
    fn run(mut self, wakeups: ReplayWakeups) -> anyhow::Result<()> {
        let end = event_loop(&[&wakeups.work, &wakeups.control], |events| {
            self.turn(&events[0], &events[1])
        })?;
        if end == LoopEnd::Signal {
            tracing::info!("terminating on signal");
        }
        self.publish_stats();
        Ok(())
    }

    /// One turn over every service. `asks` are the wake ids (flush requests among them),
    /// `control` the control ids heard since the last turn.
    fn turn(&mut self, asks: &[usize], control: &[usize]) -> anyhow::Result<Flow> {
        if control.contains(&control_event::SHUTDOWN) {
            tracing::info!("shutdown event");
            return Ok(Flow::Stop);
        }
        for actor in asks
            .iter()
            .filter_map(|id| id.checked_sub(wake_event::FLUSH))
        {
            let actor = actor as u32;
            if !self.flush_asked.contains(&actor) {
                self.flush_asked.push(actor);
            }
        }
        let (mut progressed, drained) = self.take_steps()?;
        self.answer_flushes(drained);
        let answered = self.take_requests()? | self.answer_requests()?;
        if answered {
            self.ports.learner_wake.notify();
        }
        progressed |= answered;
        self.close_dead_actors();
        if self.last_stats.0.elapsed() >= self.stats_period {
            self.publish_stats();
        }
        Ok(if progressed {
            Flow::Busy
        } else {
            Flow::Idle(self.next_deadline())
        })
    }

    /// How long the server may sleep: until its next stats, liveness check or held
    /// request's timeout.
    fn next_deadline(&self) -> Duration {
        let due = [
            self.last_stats.0 + self.stats_period,
            self.last_liveness + LIVENESS_PERIOD,
        ]
        .into_iter()
        .chain(self.pending.iter().map(|item| item.deadline))
        .min();
        due.map_or(Duration::ZERO, |due| {
            due.saturating_duration_since(Instant::now())
        })
    }

    /// Tells each actor that asked, once the step queue was seen empty after its ask and
    /// none of its steps waits in the intake, that the server holds every step it sent.
    fn answer_flushes(&mut self, drained: bool) {
        if !drained || self.flush_asked.is_empty() {
            return;
        }
        let intake = &self.intake;
        let wake = &self.ports.actors_wake;
        self.flush_asked.retain(|&actor| {
            let holds = intake.holds(actor);
            if !holds {
                wake.notify_event(wake_event::FLUSH + actor as usize);
            }
            holds
        });
    }

    /// Steps: receive into the intake (every actor with data gets steps in: a connection
    /// at its borrow limit is skipped), then insert from the actors in turn until the
    /// limiter holds one back (it is kept, first in its actor's turn, and the actors feel
    /// backpressure). Returns whether a step was stored or dropped, and whether the step
    /// queue was seen empty (every step sent before this turn was received).
    fn take_steps(&mut self) -> anyhow::Result<(bool, bool)> {
        let mut progressed = false;
        let mut drained = false;
        for _ in 0..512 {
            while self.intake.has_room() {
                let step = match mmrl_shared::ipc::receive_step(&self.ports.steps)? {
                    StepReceipt::Step(step) => step,
                    StepReceipt::Empty => {
                        drained = true;
                        break;
                    }
                    StepReceipt::AtBorrowLimit => break,
                };
                let actor = step.user_header().actor;
                self.intake.push(actor, step);
            }
            let Some((actor, step)) = self.intake.pop() else {
                break;
            };
            if !self.incarnations.admit(actor, step.header().publisher_id()) {
                if self.stale_dropped == 0 || self.stale_dropped.is_power_of_two() {
                    tracing::warn!(
                        actor,
                        dropped = self.stale_dropped + 1,
                        "replay/dropped_stale: a step still queued by a dead or replaced publisher \
                         of this actor (it restarted); dropped"
                    );
                }
                self.stale_dropped += 1;
                progressed = true;
                continue;
            }
            match self
                .table
                .insert_with_timeout(step.user_header(), step.payload(), Duration::ZERO)
            {
                Ok(_) => {
                    progressed = true;
                    self.held = false;
                }
                Err(InsertError::WouldWait { .. }) => {
                    if !self.held {
                        self.table.note_wait(true, false);
                    }
                    self.held = true;
                    self.intake.unpop(actor, step);
                    break;
                }
                Err(InsertError::Rejected { reason, detail }) => {
                    progressed = true;
                    self.held = false;
                    tracing::debug!(reason = reason.name(), %detail, "step dropped");
                }
                Err(InsertError::Repeat) => {
                    // Counted (and logged) by the table.
                    progressed = true;
                    self.held = false;
                }
                Err(err) => bail!("insert: {err}"),
            }
        }
        Ok((progressed, drained))
    }

    /// Sends a header-only answer (a refusal or a timeout).
    fn answer_empty(
        &self,
        active: &ActiveSampleRequest,
        status: u32,
        detail: u32,
        request_id: u64,
    ) -> anyhow::Result<()> {
        let header = empty_header(status, detail, request_id, self.spec.layout_hash);
        let mut response = active
            .loan_slice(HEADER_BYTES)
            .map_err(|e| anyhow::anyhow!("loan: {e:?}"))?;
        encode_header(&header, response.payload_mut());
        *response.user_header_mut() = header;
        response.send().map_err(|e| anyhow::anyhow!("send: {e:?}"))
    }

    /// Requests: take new ones (a bad one is refused at once) and hold them. True when one
    /// was refused.
    fn take_requests(&mut self) -> anyhow::Result<bool> {
        let mut progressed = false;
        while self.pending.len() < self.max_pending {
            let Some(active) = self
                .ports
                .sample
                .receive()
                .map_err(|e| anyhow::anyhow!("sample: {e:?}"))?
            else {
                break;
            };
            let request = *active.payload();
            let deadline = Instant::now() + Duration::from_millis(u64::from(request.timeout_ms));
            if let Err(SampleError::Rejected { reason, detail }) =
                self.table.response_bytes(&request)
            {
                tracing::warn!(reason = reason.name(), %detail, "sample request rejected");
                self.answer_empty(
                    &active,
                    batch_status::REJECTED,
                    reason.code(),
                    request.request_id,
                )?;
                progressed = true;
                continue;
            }
            if !self.table.ready_to_sample(request.batch) {
                self.table.note_wait(false, false);
            }
            self.pending.push(Pending {
                active,
                request,
                deadline,
            });
        }
        Ok(progressed)
    }

    /// Serves the held requests the limiter admits, straight into the response memory,
    /// and times out the rest at their deadlines. True when one was answered.
    fn answer_requests(&mut self) -> anyhow::Result<bool> {
        let mut progressed = false;
        let mut index = 0;
        while index < self.pending.len() {
            let item = &self.pending[index];
            let ready = self.table.ready_to_sample(item.request.batch);
            if !ready && Instant::now() < item.deadline {
                index += 1;
                continue;
            }
            let item = self.pending.remove(index);
            progressed = true;
            let mut request = item.request;
            request.timeout_ms = 0;
            if !ready {
                self.table.note_wait(false, true);
                self.answer_empty(&item.active, batch_status::TIMEOUT, 0, request.request_id)?;
                continue;
            }
            let bytes = self.table.response_bytes(&request).unwrap_or(HEADER_BYTES);
            let mut response = item
                .active
                .loan_slice_uninit(bytes)
                .map_err(|e| anyhow::anyhow!("loan {bytes} bytes: {e:?}"))?;
            // Straight into the response memory, no zeroing pass first; the header it wrote
            // there comes back with the result.
            let header =
                match self
                    .table
                    .sample_into_uninit(&request, response.payload_mut(), self.workers)
                {
                    Ok(summary) => summary.header,
                    Err(err) => {
                        tracing::debug!(%err, "sample not served");
                        err.header(request.request_id, self.spec.layout_hash)
                    }
                };
            // SAFETY: `sample_into_uninit` initializes every byte of the slice it is given.
            let mut response = unsafe { response.assume_init() };
            *response.user_header_mut() = header;
            response
                .send()
                .map_err(|e| anyhow::anyhow!("send: {e:?}"))?;
        }
        Ok(progressed)
    }

    /// Once a second: the open episodes of actors whose process is gone end as truncated,
    /// and what their publishers still have queued is stale.
    fn close_dead_actors(&mut self) {
        if self.last_liveness.elapsed() < LIVENESS_PERIOD {
            return;
        }
        self.last_liveness = Instant::now();
        for actor in close_dead_actors(&self.ipc, self.table) {
            self.incarnations.retire(actor);
        }
    }

    /// The table's stats on `replay_stats` and in the log: every `stats_period`, and once
    /// more on the way out, so that a run shorter than one period is reported too.
    fn publish_stats(&mut self) {
        let stats = ReplayStats {
            pending_requests: self.pending.len() as u64,
            stale_dropped: self.stale_dropped,
            ..self.table.stats()
        };
        let (then, before) = self.last_stats;
        let seconds = then.elapsed().as_secs_f64().max(1e-3);
        let _ = self.ports.stats.send_copy(stats);
        self.ports.actors_wake.notify_event(wake_event::STATS);
        let dropped: Vec<String> = (0..stats.rejected_by_reason.len())
            .filter(|&code| stats.rejected_by_reason[code] > 0)
            .map(|code| {
                format!(
                    "{}={}",
                    Rejection::name_of(code),
                    stats.rejected_by_reason[code]
                )
            })
            .collect();
        tracing::info!(
            size = stats.size,
            mb = stats.bytes as f64 / 1e6,
            inserts = stats.inserts,
            inserts_per_s = (stats.inserts - before.inserts) as f64 / seconds,
            samples_per_s = (stats.samples - before.samples) as f64 / seconds,
            insert_waits = stats.insert_waits,
            sample_waits = stats.sample_waits,
            rejected = stats.rejected,
            dropped = %dropped.join(" "),
            dropped_repeat = stats.repeats_dropped,
            dropped_stale = stats.stale_dropped,
            "replay stats"
        );
        self.last_stats = (Instant::now(), stats);
    }
}

/// The IPC loop (the transport wiring): drains steps, serves requests, publishes stats.
fn serve(cli: &Cli, spec: &EnvSpec, config: &ReplayConfig, table: &Table) -> anyhow::Result<()> {
    let (server, wakeups) = ReplayServer::open(cli, spec, config, table)?;
    server.run(wakeups)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cli_takes_the_launchers_arguments() {
        let cli = Cli::try_parse_from([
            "mmrl-replay",
            "--check",
            "--run-id",
            "r1",
            "--spec",
            "s.toml",
            "--config",
            "c.toml",
            "--actors",
            "3",
            "--evaluators",
            "1",
        ])
        .unwrap();
        assert!(cli.check && !cli.verify);
        assert_eq!((cli.actors, cli.evaluators), (3, 1));
        assert!(
            Cli::try_parse_from(["mmrl-replay", "--run-id", "r1"]).is_err(),
            "--spec is required"
        );
    }
}
