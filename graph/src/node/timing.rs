//! The timing rules both ends of an edge derive from the graph: which
//! event-driven nodes poll their inputs, the loop of a node spec, which
//! sample of a periodic source a tick applies; and the factory that builds
//! a node's logic from its kind.

use super::contract::*;
use crate::graph::model::{Graph, NodeSpec};

/// Does event-driven node `spec` poll its inputs once per
/// [`POLL_WINDOW_NS`] instead of being woken by every arrival? Only when
/// every arrival may wait that long (its kind's `arrival_slack`, at the
/// run's speed): a message then still reaches its readers at least the
/// delivery lead before it is due, so nothing any node computes changes.
/// The publishers of its inputs ring no doorbell for it (the graph says so
/// to both sides, see `Graph::event_readers_of`).
pub fn polls_inputs(spec: &NodeSpec, speed: f64) -> bool {
    let e = spec.kind.spec();
    if e.entry().periodic {
        return false;
    }
    let need = (DELIVERY_LEAD_NS + POLL_WINDOW_NS + POLL_MARGIN_NS) as f64 * 1e-9 * speed;
    e.arrival_slack(spec) >= need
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
}

/// Per input of periodic node `spec`, its direct periodic source, if any.
/// A process whose tick at t runs before that source's sample due by t has
/// arrived waits for it briefly (the runtime's ordered read of direct
/// edges), so a run applies what `sim` applies.
pub fn direct_sources(graph: &Graph, spec: &NodeSpec) -> Vec<Option<DirectSource>> {
    let me = graph.nodes.iter().position(|n| n.name == spec.name);
    spec.input_keys()
        .iter()
        .map(|(_, key)| {
            let (j, p) = graph
                .nodes
                .iter()
                .enumerate()
                .find(|(_, n)| n.outputs().iter().any(|(_, k)| k == key))?;
            if !p.kind.spec().entry().periodic || p.period().is_none() {
                return None;
            }
            Some(DirectSource {
                timing: LoopTiming::of(p),
                first_at_ties: me.is_some_and(|m| j < m),
            })
        })
        .collect()
}

/// Build the logic of node `name` of a validated graph.
pub fn build_logic(graph: &Graph, name: &str) -> Result<Box<dyn NodeLogic>, String> {
    let spec = graph
        .node(name)
        .ok_or_else(|| format!("no node named {name} in graph {}", graph.name))?;
    spec.kind.spec().build(spec, graph)
}
