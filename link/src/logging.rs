//! Logs to stderr through `tracing` (`RUST_LOG` respected; default: info for the project,
//! warnings for Zenoh), so stdout stays free for machine-readable lines.

use std::sync::atomic::{AtomicBool, Ordering};
use tracing::{Event, Level, Subscriber};
use tracing_subscriber::layer::{Context, Layer, SubscriberExt};
use tracing_subscriber::util::SubscriberInitExt;

/// Set once this process has begun closing its Zenoh session ([`session_closing`]).
static CLOSING: AtomicBool = AtomicBool::new(false);

/// What Zenoh 1.x logs at ERROR when a peer's message lands while its own session closes:
/// `close_inner` (zenoh `api/session.rs`) drops the peer's declared key expressions before it
/// closes the transport, so a message arriving in between names an id it no longer knows.
/// Harmless (the message is dropped, as it would be a moment later), and it came in about
/// one node shutdown in twelve on loopback.
const CLOSE_RACE_MESSAGE: &str = "Received Data for unknown expr_id";

/// What Zenoh 1.10 warns at every start in peer mode without gossip, which the link turns off
/// on purpose (`[link]` in config/teleop.toml: the only path is the one configured). It is
/// about region gateways, which the link does not use.
const GOSSIP_OFF_MESSAGE: &str = "Gossip is disabled: cannot de-duplicate data traversing";

pub fn init() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
        tracing_subscriber::EnvFilter::new("info,zenoh=warn,zenoh_transport=warn,zenoh_link=warn")
    });
    use std::io::IsTerminal;
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(std::io::stderr().is_terminal())
        .with_writer(std::io::stderr)
        .with_target(false)
        .finish()
        .with(ZenohNoise { closing: &CLOSING })
        .try_init();
}

/// Called just before the session closes: from then on Zenoh's close race is not logged.
pub fn session_closing() {
    CLOSING.store(true, Ordering::Release);
}

/// Drops Zenoh's [`GOSSIP_OFF_MESSAGE`], and its [`CLOSE_RACE_MESSAGE`] once the session is
/// closing; nothing else.
struct ZenohNoise {
    closing: &'static AtomicBool,
}

impl<S: Subscriber> Layer<S> for ZenohNoise {
    fn event_enabled(&self, event: &Event<'_>, _: Context<'_, S>) -> bool {
        let meta = event.metadata();
        let noise = match *meta.level() {
            Level::WARN => GOSSIP_OFF_MESSAGE,
            Level::ERROR if self.closing.load(Ordering::Acquire) => CLOSE_RACE_MESSAGE,
            _ => return true,
        };
        if !meta.target().starts_with("zenoh") {
            return true;
        }
        let mut message = Message(None);
        event.record(&mut message);
        !message.0.is_some_and(|m| m.starts_with(noise))
    }
}

struct Message(Option<String>);

impl tracing::field::Visit for Message {
    fn record_debug(&mut self, field: &tracing::field::Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            self.0 = Some(format!("{value:?}"));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::{Arc, Mutex};

    /// Counts the events that reach the layers below the filter.
    struct Seen(Arc<Mutex<Vec<String>>>);

    impl<S: Subscriber> Layer<S> for Seen {
        fn on_event(&self, event: &Event<'_>, _: Context<'_, S>) {
            let mut m = Message(None);
            event.record(&mut m);
            self.0.lock().unwrap().push(m.0.unwrap_or_default());
        }
    }

    #[test]
    fn only_zenohs_two_known_messages_are_dropped_the_close_race_only_while_closing() {
        static CLOSING_HERE: AtomicBool = AtomicBool::new(false);
        let seen = Arc::new(Mutex::new(Vec::new()));
        let subscriber = tracing_subscriber::registry()
            .with(Seen(seen.clone()))
            .with(ZenohNoise {
                closing: &CLOSING_HERE,
            });
        tracing::subscriber::with_default(subscriber, || {
            let all = || {
                tracing::error!(target: "zenoh::api::session", "Received Data for unknown expr_id: {}", 1);
                tracing::error!(target: "zenoh::api::session", "some other failure");
                tracing::warn!(target: "zenoh::api::session", "Received Data for unknown expr_id: 1");
                tracing::error!(target: "teleop", "Received Data for unknown expr_id: 1");
                tracing::warn!(target: "zenoh::net::routing::hat::peer", "Gossip is disabled: cannot de-duplicate data traversing region gateways");
                tracing::error!(target: "zenoh::net::routing::hat::peer", "Gossip is disabled: cannot de-duplicate data traversing region gateways");
            };
            all();
            CLOSING_HERE.store(true, Ordering::Release);
            all();
        });
        let seen = seen.lock().unwrap();
        // Of 2 × 6: the gossip warning twice, the close race once.
        assert_eq!(seen.len(), 9, "{seen:?}");
        assert_eq!(
            seen.iter()
                .filter(|m| m.starts_with(CLOSE_RACE_MESSAGE))
                .count(),
            5,
            "{seen:?}"
        );
        assert_eq!(
            seen.iter().filter(|m| m.starts_with("Gossip")).count(),
            2,
            "{seen:?}"
        );
    }
}
