//! Recordings as MCAP (the format Foxglove and PlotJuggler open), written from the same rows
//! as the CSV recordings. One channel per signal group of a side (`/slave/state`,
//! `/slave/link`, `/slave/loop`, `/slave/events`, and the same under `/master`), JSON messages
//! described by `jsonschema` schemas (derived from the message structs with `schemars`), log
//! and publish times on the steady clock (CLOCK_MONOTONIC ns for the nodes, simulated time for
//! the simulator) with the wall-clock start in the `run` metadata record, and the run's
//! configuration (and calibration) as attachments.
//!
//! The file is chunked and zstd-compressed; [`McapRecording::end_chunk`] closes the open chunk
//! and flushes, so a process killed afterwards leaves a file a streaming reader reads up to
//! that chunk (the recorder closes one every second). [`merge`] joins the nodes' files into one
//! (`teleop demo`'s `run.mcap`).

mod channels;
mod join;
mod read;
mod writer;

pub use channels::{GroupSink, McapRow, SideState, GROUPS};
pub use join::merge;
pub use mcap::McapError;
pub use read::{read_states, StateRows};
pub use writer::{write_sim, Attachment, Clock, McapRecording, Side};
