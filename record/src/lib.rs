//! Recording, export and plots of a run.
//!
//! - [`McapRecorder`] writes every topic of a run into one MCAP file. Each
//!   message type has a JSON Schema and each message is a JSON object
//!   (`jsonschema` + `json` encodings), which Foxglove decodes and plots
//!   natively. Log time is the simulation time (ns) at which the sample was
//!   taken, or for a channel's output the time it was due.
//! - [`export_csv`] turns a recording into one CSV per topic.
//! - [`plots`] draws the figures a graph file declares, as PNG and SVG.

mod mcap_io;
pub mod plots;

pub use mcap_io::{
    envelope_json, export_csv, log_time_ns, read_recording, McapRecorder, RecordedMessage,
    RECORDING_FILE,
};
