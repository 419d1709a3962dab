//! The node runtime: what the master and slave nodes share around their controllers. The
//! Zenoh link (state streams with real-time QoS, liveliness, round-trip stamps), the periodic
//! real-time loop with its jitter statistics, the `udp` hardware drivers (and the reference
//! rig they talk to), the recorder that
//! writes CSV and MCAP off the loop, the live delay and stability monitor, the one node frame (link,
//! READY/SUMMARY lines, recorder, monitor, control thread, shutdown) and the launcher that
//! starts nodes and reads those lines.
//!
//! Map: [`alloc_count`] (the control thread's allocations, counted), [`zenoh_link`] (session, publisher thread, subscriber into an [`inbox`]), [`stamp`]
//! (round-trip bookkeeping), [`peer`] (the peer's stream as a loop sees it), [`rt`] (loop
//! timer, thread setup), [`reading_guard`] (the missing-reading policy), [`udp_driver`] (the
//! `udp` hardware drivers) and [`plant_server`] (the reference rig at the other end of the
//! same packets, behind `teleop plant serve`), [`security`] (certificates and access control
//! of the secure link), [`recorder`] (with [`mcap_record`], the MCAP format, and
//! [`output_path`], the file a write lands in), [`monitor`] (live delay and Llewellyn margin),
//! [`harness`] (the node frame both nodes run their tick in), [`node`] (flags, configuration,
//! start-up and summary lines), [`launch`] (starting the processes and reading those lines),
//! [`shutdown`] and [`logging`].

pub mod alloc_count;
pub mod harness;
pub mod inbox;
pub mod launch;
pub mod logging;
pub mod mcap_record;
pub mod monitor;
pub mod node;
pub mod output_path;
pub mod peer;
pub mod plant_server;
pub mod reading_guard;
pub mod recorder;
pub mod rt;
pub mod security;
pub mod shutdown;
pub mod stamp;
pub mod udp_driver;
pub mod zenoh_link;
