//! SIGTERM / SIGINT as a stop flag: every mmrl process checks it in its main loop, flushes
//! what it promised to keep (checkpoints, the last steps) and exits cleanly.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

static TERMINATE: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    TERMINATE.store(true, Ordering::SeqCst);
}

/// Installs handlers for SIGTERM and SIGINT that only set a flag (async-signal-safe).
pub fn install() {
    let handler = on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
    // SAFETY: `signal` with a handler that only stores to a static atomic, which is
    // async-signal-safe; no other state is touched from the handler.
    unsafe {
        libc::signal(libc::SIGTERM, handler);
        libc::signal(libc::SIGINT, handler);
    }
}

/// The flag the handlers set, for code that takes a `&'static AtomicBool`.
pub fn flag() -> &'static AtomicBool {
    &TERMINATE
}

/// Whether SIGTERM or SIGINT arrived since [`install`].
pub fn terminated() -> bool {
    TERMINATE.load(Ordering::SeqCst)
}

/// A stop flag that a thread copies [`terminated`] into, for code that takes an
/// `Arc<AtomicBool>` (and can also be set by other stop reasons, e.g. a control event).
pub fn stop_flag() -> Arc<AtomicBool> {
    install();
    let flag = Arc::new(AtomicBool::new(false));
    let watched = Arc::clone(&flag);
    std::thread::spawn(move || {
        while !terminated() {
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        watched.store(true, Ordering::SeqCst);
    });
    flag
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sigterm_sets_the_flag() {
        let flag = stop_flag();
        assert!(!flag.load(Ordering::SeqCst));
        // SAFETY: raising a signal this process handles.
        unsafe {
            libc::raise(libc::SIGTERM);
        }
        let start = std::time::Instant::now();
        while !flag.load(Ordering::SeqCst) && start.elapsed().as_secs() < 5 {
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        assert!(terminated() && flag.load(Ordering::SeqCst));
    }
}
