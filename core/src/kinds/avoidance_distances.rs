//! Kind `avoidance-distances` (`kind = "monitor"`, `of = "avoidance"`): the
//! evaluator of an avoidance scenario. It reads every agent's true state
//! straight from the plants (as a motion-capture system would; not through
//! the network the agents sense each other by) and publishes on
//! `distances` the distance of every pair i < j, in order, with the team's
//! avoidance radius r (Figs 7.5, 7.7, 8.3). It takes no part in the loop.

use super::avoidance::team_summary;
use super::{
    from_json, own_ports, CheckCtx, Kind, KindEntry, KindSpec, ParseCtx, PortDecl, Select,
};
use crate::config::{ConfigError, Reader};
use crate::graph::{Graph, NodeSpec};
use crate::metrics::{diff, norm};
use crate::msg::{Body, Envelope};
use crate::node::{Emit, LoopTiming, NodeLogic};
use serde::{Deserialize, Serialize};
use std::any::Any;

pub static ENTRY: KindEntry = KindEntry {
    name: "avoidance-distances",
    kind: "monitor",
    select: Some(Select {
        field: "of",
        value: "avoidance",
        default: false,
    }),
    binary: "controller-node",
    periodic: true,
    parse,
    from_json: from_json::<DistancesSpec>,
    doc: "pairwise distances of the avoidance agents from their true states (Figs 7.5, 7.7, 8.3)",
};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DistancesSpec {}

fn parse(_r: &Reader, _cx: &ParseCtx) -> Result<Kind, ConfigError> {
    Ok(Kind::new(DistancesSpec {}))
}

/// The team's plants' state keys, in team order, and its r.
fn plants(nodes: &[NodeSpec]) -> Result<(Vec<String>, f64), String> {
    let t = super::avoidance::team(nodes).map_err(super::avoidance::team_error_text)?;
    let s = team_summary(nodes)?;
    Ok((
        t.iter().map(|m| format!("{}/state", m.plant)).collect(),
        s["r"].as_f64().unwrap_or(f64::NAN),
    ))
}

impl KindSpec for DistancesSpec {
    fn entry(&self) -> &'static KindEntry {
        &ENTRY
    }
    fn outputs(&self, node: &str) -> Vec<(String, String)> {
        own_ports(node, &["distances"])
    }
    fn input_ports(&self) -> Vec<PortDecl> {
        vec![PortDecl::many("states")]
    }
    /// The states are the team's own plants', in team order, undelayed.
    fn check(&self, me: &NodeSpec, cx: &CheckCtx) -> Result<(), ConfigError> {
        let (want, _) = plants(cx.nodes).map_err(|e| cx.table.error("inputs", e))?;
        if me.input_list("states") != want {
            return Err(cx.table.error(
                "inputs",
                format!(
                    "`states` must be the agents' own plant states, in order: {}",
                    want.join(", ")
                ),
            ));
        }
        Ok(())
    }
    fn build(&self, me: &NodeSpec, g: &Graph) -> Result<Box<dyn NodeLogic>, String> {
        let (keys, r) = plants(&g.nodes)?;
        Ok(Box::new(DistancesLogic {
            timing: LoopTiming::of(me),
            q: vec![None; keys.len()],
            r,
        }))
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
}

pub struct DistancesLogic {
    timing: LoopTiming,
    q: Vec<Option<Vec<f64>>>,
    r: f64,
}

impl NodeLogic for DistancesLogic {
    fn timing(&self) -> Option<LoopTiming> {
        Some(self.timing)
    }
    fn on_message(&mut self, _now: f64, input: usize, env: &Envelope) -> Result<(), String> {
        match (&env.body, self.q.get_mut(input)) {
            (Body::State { q, .. }, Some(slot)) => {
                *slot = Some(q.clone());
                Ok(())
            }
            (b, _) => Err(format!("unexpected {} on input {input}", b.kind())),
        }
    }
    fn on_tick(&mut self, _now: f64, out: &mut Vec<Emit>) {
        let mut d = Vec::new();
        for i in 0..self.q.len() {
            for j in i + 1..self.q.len() {
                let (Some(a), Some(b)) = (&self.q[i], &self.q[j]) else {
                    return; // every agent heard from first
                };
                d.push(norm(&diff(a, b)));
            }
        }
        out.push(Emit::Body {
            port: 0,
            body: Body::Distances { d, r: vec![self.r] },
        });
    }
}
