//! What the master and slave nodes share around their controllers: the Zenoh link (state
//! streams with real-time QoS, liveliness, round-trip stamps), the periodic real-time loop
//! with its jitter statistics, the recorder that writes CSV off the loop, the live delay and
//! stability monitor, and shutdown on SIGINT/SIGTERM.
//!
//! Map: [`zenoh_link`] (session, publisher thread, subscriber into an [`inbox`]), [`stamp`]
//! (round-trip bookkeeping), [`rt`] (loop timer, thread setup, lateness histogram),
//! [`recorder`], [`monitor`] (live delay and Llewellyn margin), [`shutdown`], [`logging`],
//! [`peer`] (the peer's stream as a loop sees it), [`hardware`] (the missing-reading policy),
//! [`node`] (flags, start-up and summary lines, the loop report), [`rig`] (`udp` drivers) and
//! [`plant_server`] (the reference rig).

pub mod hardware;
pub mod inbox;
pub mod logging;
pub mod monitor;
pub mod node;
pub mod peer;
pub mod plant_server;
pub mod recorder;
pub mod rig;
pub mod rt;
pub mod shutdown;
pub mod stamp;
pub mod zenoh_link;
