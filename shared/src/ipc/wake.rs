//! Wake-ups: the event services that tell a waiting process there is work, and the one
//! WaitSet loop every waiting process runs (no sleep ladders).
//!
//! iceoryx2's publish-subscribe and request-response ports do not wake a receiver by
//! themselves, so each data service has a companion event service for the role that waits
//! on it ([`Wake`]): actors notify the replay after each step, the learner after each
//! request; the replay notifies the learner after each answer and the actors after each
//! stats message; the learner notifies the actors after each weights version. A
//! notification costs an atomic when the listener has not yet taken the last one (it is
//! only a syscall for a listener that sleeps), so a busy receiver costs its senders
//! almost nothing. Notifying is best effort: a receiver that missed one still wakes at its
//! own next deadline, so a failed notify is logged once and never stops a process.
//!
//! The flush handshake ([`flush_steps`]) replaces a fixed sleep before an actor exits:
//! iceoryx2 drops the samples a gone publisher had queued, so an actor that stops asks
//! the replay to confirm that it holds every step the actor sent, and exits on the answer.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use iceoryx2_bb_posix::file_descriptor::{FileDescriptor, FileDescriptorBased};
use iceoryx2_bb_posix::file_descriptor_set::SynchronousMultiplexing;

use super::{IpcError, RunIpc, Service, port};

/// Event ids on the wake services.
pub mod wake_event {
    /// There is work: steps or requests for the replay, answers for the learner, a new
    /// weights version for the actors.
    pub const WORK: usize = 0;
    /// Actors: the replay published its stats (the run's env-step count moved).
    pub const STATS: usize = 1;
    /// `FLUSH + actor`. To the replay: actor `actor` asks to hear once the replay holds
    /// every step it sent so far. To the actors: the replay holds them.
    pub const FLUSH: usize = 2;
}

/// Which role a wake service wakes (one service each, so that a listener only wakes for
/// its own work).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wake {
    /// The replay server: steps arrived, sample requests arrived, flush requests.
    Replay,
    /// The learner's sampler: batch responses arrived.
    Learner,
    /// Actors and evaluators: weights, replay stats, flush answers.
    Actors,
}

impl Wake {
    /// The service name under the run (`mmrl/<run>/<name>`).
    pub fn service(self) -> &'static str {
        match self {
            Wake::Replay => "wake-replay",
            Wake::Learner => "wake-learner",
            Wake::Actors => "wake-actors",
        }
    }
}

/// A listener on a wake service.
pub type WakeListener = Listener<Service>;

/// A notifier on a wake service (best effort, see the module docs).
#[derive(Debug)]
pub struct WakeNotifier {
    notifier: Notifier<Service>,
    wake: Wake,
    warned: AtomicBool,
}

impl WakeNotifier {
    /// Notifies [`wake_event::WORK`].
    pub fn notify(&self) {
        self.notify_event(wake_event::WORK);
    }

    /// Notifies event `id`; a failure is logged once.
    pub fn notify_event(&self, id: usize) {
        if let Err(error) = self.notifier.notify_with_custom_event_id(EventId::new(id))
            && !self.warned.swap(true, Ordering::Relaxed)
        {
            tracing::warn!(
                service = self.wake.service(),
                ?error,
                "ipc/notify_failed: a wake-up was not delivered (its listener wakes at its \
                 own deadline); logged once"
            );
        }
    }
}

impl RunIpc {
    fn wake_service(&self, wake: Wake) -> Result<super::EventService, IpcError> {
        let name = self.service_name(wake.service())?;
        let label = name.to_string();
        self.node
            .service_builder(&name)
            .event()
            .max_notifiers(self.limits.nodes())
            .max_listeners(self.limits.nodes())
            .max_nodes(self.limits.nodes())
            // One flush id per actor index.
            .event_id_max_value(wake_event::FLUSH + self.limits.actors.max(1))
            .open_or_create()
            .map_err(|e| IpcError::Service {
                service: label,
                source: e.into(),
            })
    }

    /// A notifier that wakes `wake`.
    pub fn wake_notifier(&self, wake: Wake) -> Result<WakeNotifier, IpcError> {
        let notifier = port(
            wake.service(),
            "notifier",
            self.wake_service(wake)?.notifier_builder().create(),
        )?;
        Ok(WakeNotifier {
            notifier,
            wake,
            warned: AtomicBool::new(false),
        })
    }

    /// A listener that `wake`'s notifiers wake.
    pub fn wake_listener(&self, wake: Wake) -> Result<WakeListener, IpcError> {
        port(
            wake.service(),
            "listener",
            self.wake_service(wake)?.listener_builder().create(),
        )
    }
}

/// The event ids a listener holds, taken without waiting (each id once).
pub fn take_events(listener: &WakeListener, ids: &mut Vec<usize>) -> Result<(), IpcError> {
    wait_result(listener.try_wait(|activation| ids.push(activation.id.as_value())))
}

/// Waits up to `timeout` for a notification on `listener` and returns the event ids it
/// held (empty on a timeout, or when a signal interrupted the wait: the caller looks at
/// its stop flags).
pub fn wait_events(listener: &WakeListener, timeout: Duration) -> Result<Vec<usize>, IpcError> {
    let mut ids = Vec::new();
    wait_result(listener.timed_wait(|activation| ids.push(activation.id.as_value()), timeout))?;
    Ok(ids)
}

/// A listener's wait, with an interrupting signal counted as no event.
fn wait_result(result: Result<u64, ListenerWaitError>) -> Result<(), IpcError> {
    match result {
        Ok(_) | Err(ListenerWaitError::InterruptSignal) => Ok(()),
        Err(source) => Err(IpcError::Wait { source }),
    }
}

/// What an [`event_loop`] body did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flow {
    /// It did work: run it again at once (there may be more).
    Busy,
    /// Nothing to do: wait for a notification, a stop signal, or at most this long (the
    /// body's next deadline).
    Idle(Duration),
    /// Stop the loop.
    Stop,
}

/// Why an [`event_loop`] ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LoopEnd {
    /// The body returned [`Flow::Stop`].
    Stopped,
    /// SIGTERM or SIGINT arrived.
    Signal,
}

/// The stop signals' wake descriptor ([`crate::signals::wake_fd`]), attachable to a
/// WaitSet.
#[derive(Debug)]
struct SignalWake(FileDescriptor);

impl FileDescriptorBased for SignalWake {
    fn file_descriptor(&self) -> &FileDescriptor {
        &self.0
    }
}

impl SynchronousMultiplexing for SignalWake {}

/// How often a busy [`event_loop`] takes its listeners' events: a notification costs its
/// sender only an atomic while the listener has not taken the previous one, so taking
/// them on every turn of a busy receiver would make every step and request a syscall.
const BUSY_TAKE_PERIOD: Duration = Duration::from_millis(1);

/// Runs `body` until it stops or a stop signal arrives. Before each run it takes the
/// event ids every listener holds (`events[i]` for `listeners[i]`, empty when none;
/// after a [`Flow::Busy`] turn only every [`BUSY_TAKE_PERIOD`], so a busy body hears an
/// event at most that late); after a [`Flow::Idle`] it first sleeps on a WaitSet over
/// the listeners and the signal descriptor. A notification that comes while the body runs stays pending, so the next
/// wait returns at once: no wake-up is lost between a body's look and its sleep.
pub fn event_loop<E: From<IpcError>>(
    listeners: &[&WakeListener],
    mut body: impl FnMut(&[Vec<usize>]) -> Result<Flow, E>,
) -> Result<LoopEnd, E> {
    let waitset_error = |detail: String| IpcError::WaitSet { detail };
    crate::signals::install().map_err(|e| waitset_error(format!("signal handlers: {e}")))?;
    let signal = crate::signals::wake_fd()
        .and_then(FileDescriptor::non_owning_new)
        .map(SignalWake)
        .ok_or_else(|| waitset_error("no signal wake descriptor".into()))?;
    let waitset = WaitSetBuilder::new()
        // The signals are signal-hook's (`crate::signals`): iceoryx2 must not take them over.
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Service>()
        .map_err(|e| waitset_error(format!("create: {e:?}")))?;
    let mut guards = Vec::with_capacity(listeners.len() + 1);
    for listener in listeners {
        guards.push(
            waitset
                .attach_notification(*listener)
                .map_err(|e| waitset_error(format!("attach {}: {e:?}", listener.name())))?,
        );
    }
    guards.push(
        waitset
            .attach_notification(&signal)
            .map_err(|e| waitset_error(format!("attach the signal descriptor: {e:?}")))?,
    );
    let mut events: Vec<Vec<usize>> = vec![Vec::new(); listeners.len()];
    let mut flow = Flow::Busy;
    let mut taken = Instant::now();
    loop {
        let idle = matches!(flow, Flow::Idle(_));
        if let Flow::Idle(timeout) = flow {
            waitset
                .wait_and_process_once_with_timeout(|_| CallbackProgression::Continue, timeout)
                .map_err(|e| waitset_error(format!("wait: {e:?}")))?;
        }
        if crate::signals::terminated() {
            return Ok(LoopEnd::Signal);
        }
        // Taking events resets each listener, so that the next notification costs its
        // sender a syscall: a busy body takes them at most every BUSY_TAKE_PERIOD.
        let take = idle || taken.elapsed() >= BUSY_TAKE_PERIOD;
        for (listener, ids) in listeners.iter().zip(events.iter_mut()) {
            ids.clear();
            if take {
                take_events(listener, ids)?;
            }
        }
        if take {
            taken = Instant::now();
        }
        flow = body(&events)?;
        if flow == Flow::Stop {
            return Ok(LoopEnd::Stopped);
        }
    }
}

/// An actor's last act before its step publisher goes: asks the replay (through
/// `replay`, the [`super::StepSender::wake`] of its steps) to confirm that it holds every step `actor` sent so far, and waits up to
/// `timeout` for the answer on `answers` (a listener on [`Wake::Actors`]). True when it
/// came; false when the replay did not answer in time (gone, or holding steps back).
pub fn flush_steps(
    replay: &WakeNotifier,
    answers: &WakeListener,
    actor: u32,
    timeout: Duration,
) -> Result<bool, IpcError> {
    let mine = wake_event::FLUSH + actor as usize;
    // Answers to earlier asks say nothing about the steps sent since.
    take_events(answers, &mut Vec::new())?;
    replay.notify_event(mine);
    let deadline = Instant::now() + timeout;
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Ok(false);
        }
        if wait_events(answers, left)?.contains(&mine) {
            return Ok(true);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ipc::RunLimits;

    fn limits() -> RunLimits {
        RunLimits {
            actors: 2,
            evaluators: 1,
        }
    }

    #[test]
    fn a_notification_wakes_an_idle_loop_before_its_deadline() {
        let run = format!("wake-{}", std::process::id());
        let ipc = RunIpc::join(&run, "waiter", limits()).unwrap();
        let listener = ipc.wake_listener(Wake::Replay).unwrap();
        let notifier = {
            let run = run.clone();
            std::thread::spawn(move || {
                let ipc = RunIpc::join(&run, "notifier", limits()).unwrap();
                let notifier = ipc.wake_notifier(Wake::Replay).unwrap();
                std::thread::sleep(Duration::from_millis(50));
                notifier.notify_event(wake_event::FLUSH + 1);
            })
        };
        let start = Instant::now();
        let mut runs = 0;
        let mut seen = Vec::new();
        let end = event_loop::<IpcError>(&[&listener], |events| {
            runs += 1;
            seen.extend_from_slice(&events[0]);
            Ok(if seen.is_empty() {
                Flow::Idle(Duration::from_secs(20))
            } else {
                Flow::Stop
            })
        })
        .unwrap();
        notifier.join().unwrap();
        assert_eq!(end, LoopEnd::Stopped);
        assert_eq!(seen, vec![wake_event::FLUSH + 1]);
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "{:?}",
            start.elapsed()
        );
        assert!(runs >= 2, "the body ran before and after the wait");
    }

    #[test]
    fn a_flush_is_answered_only_by_its_own_actor_id() {
        let run = format!("flush-{}", std::process::id());
        let ipc = RunIpc::join(&run, "actor", limits()).unwrap();
        let to_replay = ipc.wake_notifier(Wake::Replay).unwrap();
        let answers = ipc.wake_listener(Wake::Actors).unwrap();
        // Nobody answers: false after the timeout.
        assert!(!flush_steps(&to_replay, &answers, 1, Duration::from_millis(30)).unwrap());
        // A replay that answers another actor first, then ours.
        let (ready, is_ready) = std::sync::mpsc::channel();
        let replay = std::thread::spawn(move || {
            let ipc = RunIpc::join(&run, "replay", limits()).unwrap();
            let asks = ipc.wake_listener(Wake::Replay).unwrap();
            let answer = ipc.wake_notifier(Wake::Actors).unwrap();
            ready.send(()).unwrap();
            let asked = wait_events(&asks, Duration::from_secs(10)).unwrap();
            answer.notify_event(wake_event::FLUSH);
            std::thread::sleep(Duration::from_millis(20));
            for id in &asked {
                answer.notify_event(*id);
            }
            asked
        });
        is_ready.recv().unwrap();
        assert!(flush_steps(&to_replay, &answers, 1, Duration::from_secs(10)).unwrap());
        assert_eq!(replay.join().unwrap(), vec![wake_event::FLUSH + 1]);
    }
}
