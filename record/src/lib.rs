//! Recording, export and plots of a run.
//!
//! - [`McapRecorder`] writes every topic of a run into one MCAP file with
//!   zstd-compressed chunks. Each message type has a `ros2msg` schema
//!   (`lagnet_msgs/msg/State`, ...) and each message is CDR, which Foxglove
//!   decodes and plots natively. Log time is the simulation time (ns) at
//!   which the sample was taken, or for a channel's output the time it was
//!   due. [`read_recording`] also reads older JSON recordings.
//! - [`export_csv`] turns a recording into one CSV per topic.
//! - [`plots`] draws the figures a graph file declares, as PNG and SVG.

mod mcap_io;
pub mod plots;

pub use mcap_io::{
    cdr_to_json, envelope_cdr, envelope_json, export_csv, log_time_ns, read_recording,
    read_recording_recovering, schema_name, schema_text, McapRecorder, RecordedMessage,
    RECORDING_FILE,
};
