//! SIGTERM / SIGINT as a stop flag and a wake descriptor. Every mmrl process checks the
//! flag in its loops, flushes what it promised to keep (checkpoints, the last steps) and
//! exits cleanly; a loop blocked on a WaitSet (`shared::ipc::wake::event_loop`) has the
//! descriptor attached, which turns readable when a signal arrives, so it wakes at once.
//! Both are set by signal-hook's async-signal-safe handlers: no thread polls.

use std::os::fd::{AsRawFd, RawFd};
use std::os::unix::net::UnixStream;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, LazyLock, Mutex, OnceLock, PoisonError};

use signal_hook::consts::{SIGINT, SIGTERM};

/// The signals that ask a process to stop.
const STOP_SIGNALS: [libc::c_int; 2] = [SIGTERM, SIGINT];

static TERMINATE: LazyLock<Arc<AtomicBool>> = LazyLock::new(|| Arc::new(AtomicBool::new(false)));

/// The read end of the wake pair; the handlers write a byte to the other end. It is never
/// read: once a stop signal came, every wait returns at once (the process is stopping).
static WAKE: OnceLock<UnixStream> = OnceLock::new();

/// Installs the handlers for SIGTERM and SIGINT (once a process; later calls do nothing):
/// they set [`flag`] and make [`wake_fd`] readable.
pub fn install() -> std::io::Result<()> {
    static INSTALLING: Mutex<()> = Mutex::new(());
    let _once = INSTALLING.lock().unwrap_or_else(PoisonError::into_inner);
    if WAKE.get().is_some() {
        return Ok(());
    }
    let (read, write) = UnixStream::pair()?;
    read.set_nonblocking(true)?;
    write.set_nonblocking(true)?;
    for signal in STOP_SIGNALS {
        signal_hook::flag::register(signal, Arc::clone(&TERMINATE))?;
        signal_hook::low_level::pipe::register(signal, write.try_clone()?)?;
    }
    let _ = WAKE.set(read);
    Ok(())
}

/// The flag the handlers set, for code that takes a `&'static AtomicBool`.
pub fn flag() -> &'static AtomicBool {
    &TERMINATE
}

/// Whether SIGTERM or SIGINT arrived since [`install`].
pub fn terminated() -> bool {
    TERMINATE.load(Ordering::SeqCst)
}

/// A descriptor that turns readable (and stays so) when a stop signal arrives; `None`
/// before [`install`].
pub fn wake_fd() -> Option<RawFd> {
    WAKE.get().map(AsRawFd::as_raw_fd)
}

/// A stop flag of its own that the handlers set too, for code that takes an
/// `Arc<AtomicBool>` and can also be stopped for other reasons (e.g. a control event).
pub fn stop_flag() -> std::io::Result<Arc<AtomicBool>> {
    install()?;
    let stop = Arc::new(AtomicBool::new(terminated()));
    for signal in STOP_SIGNALS {
        signal_hook::flag::register(signal, Arc::clone(&stop))?;
    }
    Ok(stop)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sigterm_sets_the_flags_and_wakes_the_descriptor() {
        let stop = stop_flag().unwrap();
        let fd = wake_fd().unwrap();
        let mut poll = libc::pollfd {
            fd,
            events: libc::POLLIN,
            revents: 0,
        };
        // SAFETY: polls one valid descriptor owned by this module, without waiting.
        let ready = unsafe { libc::poll(&mut poll, 1, 0) };
        assert_eq!(ready, 0, "readable before a signal");
        assert!(!stop.load(Ordering::SeqCst));
        // SAFETY: raising a signal this process handles.
        unsafe {
            libc::raise(libc::SIGTERM);
        }
        // The handler ran before `raise` returned (a signal raised by a thread to itself).
        assert!(terminated() && stop.load(Ordering::SeqCst));
        // SAFETY: as above, waiting up to 5 s.
        let ready = unsafe { libc::poll(&mut poll, 1, 5000) };
        assert_eq!(ready, 1, "woken by the signal");
    }
}
