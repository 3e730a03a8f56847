//! The node contract: what every node logic implements, what it emits, its
//! loop timing, and the factory that builds the logic of a graph's node
//! through the kinds registry. Pure: time is an argument, messages are
//! values. The node binaries (real processes) and `lagnet sim` (one
//! process, virtual time) drive the very same objects.
//!
//! Nothing here knows any kind: this module sits below `kinds/`, which
//! depends on it, never the other way round.

use crate::graph::{Graph, NodeSpec};
use crate::msg::{Body, Envelope};
pub use crate::net::PacketRecord;

/// Something a node wants published on one of its output ports.
#[derive(Debug, Clone, PartialEq)]
pub enum Emit {
    /// A new sample; the shell wraps it in an envelope stamped with `now`.
    Body { port: usize, body: Body },
    /// A forwarded envelope (channels), published unchanged but for `due`.
    Forward { port: usize, env: Envelope },
}

/// The behaviour of a node.
pub trait NodeLogic: Send {
    /// The periodic loop, `None` if event-driven.
    fn timing(&self) -> Option<LoopTiming>;
    /// A message arrived on input port `input`. An `Err` means the message
    /// is well-formed but unusable here (wrong body, wrong dimension); the
    /// shell drops and counts it.
    fn on_message(&mut self, now: f64, input: usize, env: &Envelope) -> Result<(), String>;
    /// A tick of the periodic loop at exactly `now`.
    fn on_tick(&mut self, _now: f64, _out: &mut Vec<Emit>) {}
    /// Earliest time the node has something due (event-driven nodes).
    fn next_due(&self) -> Option<f64> {
        None
    }
    /// Emit whatever is due at `now`.
    fn on_due(&mut self, _now: f64, _out: &mut Vec<Emit>) {}
    /// How far ahead of their due time (simulation s) this node may emit
    /// what [`NodeLogic::on_due`] gives, knowing that its inputs up to
    /// `now` may not all have arrived: a reader holds every message until
    /// its due time, so emitting ahead changes no result as long as what
    /// is emitted does not depend on messages still to come.
    fn max_lead(&self) -> f64 {
        f64::INFINITY
    }
    /// Ground-truth records accumulated since the last call (channels).
    fn take_records(&mut self) -> Vec<PacketRecord> {
        Vec::new()
    }
    /// The run is over: account for what is still queued.
    fn finish(&mut self) {}
    /// Does the logic read the terminal (a live operator)? The process
    /// shell then opens the controlling terminal, unbuffered and without
    /// echo, and hands over what was typed before each tick; `sim` refuses
    /// such a node (virtual time has no one at the keyboard).
    fn wants_terminal(&self) -> bool {
        false
    }
    /// Bytes typed on the terminal since the last tick.
    fn on_terminal(&mut self, _bytes: &[u8]) {}
    /// The logic's own statistics for the summary (channels), or null.
    fn report(&self) -> serde_json::Value {
        serde_json::Value::Null
    }
}

/// The periodic loop of a node, in simulation seconds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopTiming {
    pub period: f64,
    /// Offset of the ticks within a period.
    pub phase: f64,
}

impl LoopTiming {
    /// The loop of a validated node spec (periodic nodes have a rate).
    pub fn of(spec: &NodeSpec) -> Self {
        let period = spec
            .period()
            .expect("validated: periodic nodes have a rate");
        Self {
            period,
            phase: spec.phase * period,
        }
    }

    /// t_k = phase + k·period, computed from k so that no rounding error
    /// accumulates.
    pub fn tick(&self, k: u64) -> f64 {
        self.phase + k as f64 * self.period
    }
}

/// Build the logic of node `name` of a validated graph.
pub fn build_logic(graph: &Graph, name: &str) -> Result<Box<dyn NodeLogic>, String> {
    let spec = graph
        .node(name)
        .ok_or_else(|| format!("no node named {name} in graph {}", graph.name))?;
    spec.kind.spec().build(spec, graph)
}
