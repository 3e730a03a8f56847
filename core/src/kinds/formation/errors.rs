//! Kind `formation-errors` (`kind = "monitor"`): the evaluator of a
//! formation. It reads every agent's true state (straight from the plants,
//! as a motion-capture system would, not through the control network) and
//! q_d, and publishes on `errors` each agent's position error
//! ‖(x_d + γ_i1, y_d + γ_i2) - (x_i, y_i)‖ and heading error
//! |φ_d + γ_i3 - φ_i| (Figs 4.5-4.6, 4.8-4.9), with the agents and offsets
//! of the formation controller it names. It takes no part in the loop.

use crate::config::{ConfigError, Reader};
use crate::graph::{Graph, NodeSpec};
use crate::kinds::formation::FormationSpec;
use crate::kinds::{
    from_json, own_ports, CheckCtx, Kind, KindEntry, KindSpec, ParseCtx, PortDecl, Select,
};
use crate::metrics::norm;
use crate::msg::{Body, Envelope};
use crate::node::{Emit, LoopTiming, NodeLogic};
use serde::{Deserialize, Serialize};
use std::any::Any;

pub static ENTRY: KindEntry = KindEntry {
    name: "formation-errors",
    kind: "monitor",
    select: Some(Select {
        field: "of",
        value: "formation",
        default: true,
    }),
    binary: "controller-node",
    periodic: true,
    parse,
    from_json: from_json::<FormationErrorsSpec>,
    doc: "per-agent formation errors from the true states (Figs 4.5-4.6)",
};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FormationErrorsSpec {
    /// The formation controller whose agents and offsets are evaluated.
    pub controller: String,
}

fn parse(r: &Reader, _cx: &ParseCtx) -> Result<Kind, ConfigError> {
    let _ = r.opt_str("of")?; // the selector, consumed
    Ok(Kind::new(FormationErrorsSpec {
        controller: r.str("controller")?,
    }))
}

impl FormationErrorsSpec {
    fn formation<'a>(&self, nodes: &'a [NodeSpec]) -> Option<&'a FormationSpec> {
        nodes
            .iter()
            .find(|n| n.name == self.controller)
            .and_then(|n| n.kind.get::<FormationSpec>())
    }
}

impl KindSpec for FormationErrorsSpec {
    fn entry(&self) -> &'static KindEntry {
        &ENTRY
    }
    fn output_message(&self, port: &str) -> Option<crate::msg::MessageDecl> {
        crate::msg::MessageDecl::of_body(match port {
            "errors" => "formation_errors",
            _ => return None,
        })
    }
    fn outputs(&self, node: &str) -> Vec<(String, String)> {
        own_ports(node, &["errors"])
    }
    fn input_ports(&self) -> Vec<PortDecl> {
        vec![PortDecl::one("reference"), PortDecl::many("states")]
    }
    /// The states are the agents' own, in order and undelayed.
    fn check(&self, me: &NodeSpec, cx: &CheckCtx) -> Result<(), ConfigError> {
        let r = cx.table;
        let Some(f) = self.formation(cx.nodes) else {
            return Err(r.error(
                "controller",
                format!("no formation-mrrc controller named \"{}\"", self.controller),
            ));
        };
        let states = me.input_list("states");
        let want: Vec<String> = f.agents.iter().map(|a| format!("{a}/state")).collect();
        if states != want {
            return Err(r.error(
                "inputs",
                format!(
                    "`states` must be the agents' own states, in order: {}",
                    want.join(", ")
                ),
            ));
        }
        Ok(())
    }
    fn build(&self, me: &NodeSpec, g: &Graph) -> Result<Box<dyn NodeLogic>, String> {
        let f = self
            .formation(&g.nodes)
            .ok_or_else(|| format!("no formation controller {}", self.controller))?;
        Ok(Box::new(ErrorsLogic {
            timing: LoopTiming::of(me),
            gamma: f.gamma.clone(),
            q_d: None,
            q: vec![None; f.agents.len()],
        }))
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
}

/// Input 0 = reference, 1..=N = the agents' states.
pub struct ErrorsLogic {
    timing: LoopTiming,
    gamma: Vec<Vec<f64>>,
    q_d: Option<Vec<f64>>,
    q: Vec<Option<Vec<f64>>>,
}

impl NodeLogic for ErrorsLogic {
    fn timing(&self) -> Option<LoopTiming> {
        Some(self.timing)
    }
    fn on_message(&mut self, _now: f64, input: usize, env: &Envelope) -> Result<(), String> {
        let n = self.gamma[0].len();
        match (input, &env.body) {
            (0, Body::Reference { q_d }) if q_d.len() == n => self.q_d = Some(q_d.clone()),
            (i, Body::State { q, .. }) if i >= 1 && i <= self.q.len() && q.len() == n => {
                self.q[i - 1] = Some(q.clone())
            }
            (i, b) => return Err(format!("unexpected {} on input {i}", b.kind())),
        }
        Ok(())
    }
    fn on_tick(&mut self, _now: f64, out: &mut Vec<Emit>) {
        let Some(q_d) = &self.q_d else {
            return;
        };
        let split = q_d.len().min(2);
        let (mut position, mut heading) = (Vec::new(), Vec::new());
        let (mut desired_x, mut desired_y) = (Vec::new(), Vec::new());
        for (q, g) in self.q.iter().zip(&self.gamma) {
            let Some(q) = q else {
                return; // every agent heard from first
            };
            let e: Vec<f64> = (0..q.len()).map(|j| q_d[j] + g[j] - q[j]).collect();
            position.push(norm(&e[..split]));
            heading.push(norm(&e[split..]));
            desired_x.push(q_d[0] + g[0]);
            desired_y.push(
                q_d.get(1)
                    .map_or(0.0, |y| y + g.get(1).copied().unwrap_or(0.0)),
            );
        }
        out.push(Emit::Body {
            port: 0,
            body: Body::FormationErrors {
                position,
                heading,
                desired_x,
                desired_y,
            },
        });
    }
}
