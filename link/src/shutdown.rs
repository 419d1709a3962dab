//! SIGINT/SIGTERM become flags the loops poll, so every node stops through its normal path:
//! recordings flushed and closed, final statistics printed.
//!
//! The first signal asks for a stop. A node that winds down first (the slave ramps its voltage
//! down) marks that time with [`Shutdown::winding_down`]: a second SIGINT (Ctrl-C again) then
//! cuts the wind-down short ([`Shutdown::forced`]). A second SIGINT at any other time (or a
//! third) exits the process at once, for a stop that hangs: the recording may then lack its
//! last rows. SIGTERM always asks for the normal stop: a supervisor that sends it after the
//! terminal's SIGINT reached the whole process group (Ctrl-C on `teleop demo`) forces nothing.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;

#[derive(Default)]
struct State {
    /// Stop requests so far (signals, or [`Shutdown::request`]).
    requests: AtomicUsize,
    /// SIGINTs among them (or [`Shutdown::request_again`]): the second forces.
    interrupts: AtomicUsize,
    /// A wind-down is under way: a second request cuts it short instead of exiting.
    winding_down: AtomicBool,
}

#[derive(Clone)]
pub struct Shutdown(Arc<State>);

/// Exit status of a forced exit: 128 + the signal, as a shell reports it.
fn forced_exit_status(signal: i32) -> i32 {
    128 + signal
}

impl Shutdown {
    /// Installs the handlers: a thread counts the signals (errors only if the OS refuses).
    pub fn install() -> std::io::Result<Shutdown> {
        use signal_hook::consts::{SIGINT, SIGTERM};
        let shutdown = Shutdown(Arc::default());
        let mut signals = signal_hook::iterator::Signals::new([SIGINT, SIGTERM])?;
        let state = Arc::clone(&shutdown.0);
        std::thread::Builder::new()
            .name("signals".into())
            .spawn(move || {
                for signal in signals.forever() {
                    state.requests.fetch_add(1, Ordering::SeqCst);
                    if signal != SIGINT {
                        continue;
                    }
                    let n = state.interrupts.fetch_add(1, Ordering::SeqCst) + 1;
                    if n >= 2 && (n >= 3 || !state.winding_down.load(Ordering::SeqCst)) {
                        let me = std::env::args().next().unwrap_or_default();
                        let me = std::path::Path::new(&me).file_name().map_or(
                            std::borrow::Cow::Borrowed("node"),
                            |n| n.to_string_lossy(),
                        );
                        eprintln!(
                            "{me}: signal {signal} again: exiting at once (the recording may lack its last rows)"
                        );
                        std::process::exit(forced_exit_status(signal));
                    }
                }
            })?;
        Ok(shutdown)
    }

    /// A flag without signal handlers (tests, embedding).
    pub fn manual() -> Shutdown {
        Shutdown(Arc::default())
    }

    /// A stop was asked for.
    pub fn requested(&self) -> bool {
        self.0.requests.load(Ordering::Relaxed) >= 1
    }

    /// A stop was asked for again (a second SIGINT) while winding down: stop now.
    pub fn forced(&self) -> bool {
        self.0.interrupts.load(Ordering::Relaxed) >= 2
    }

    /// Asks for the normal stop (as SIGTERM does).
    pub fn request(&self) {
        self.0.requests.fetch_add(1, Ordering::SeqCst);
    }

    /// Asks for a stop as Ctrl-C does: a second one forces.
    pub fn request_again(&self) {
        self.0.requests.fetch_add(1, Ordering::SeqCst);
        self.0.interrupts.fetch_add(1, Ordering::SeqCst);
    }

    /// Whether a wind-down is under way (a second signal cuts it short rather than exiting).
    pub fn winding_down(&self, on: bool) {
        self.0.winding_down.store(on, Ordering::SeqCst);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn requests_count_up_to_forced() {
        let s = Shutdown::manual();
        assert!(!s.requested() && !s.forced());
        s.request();
        s.request();
        assert!(s.requested() && !s.forced(), "SIGTERMs never force");
        let clone = s.clone();
        clone.request_again();
        assert!(!s.forced());
        clone.request_again();
        assert!(s.requested() && s.forced());
        assert_eq!(forced_exit_status(signal_hook::consts::SIGINT), 130);
    }
}
