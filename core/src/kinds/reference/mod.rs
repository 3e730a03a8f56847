//! Kind `reference` (`kind = "master"`, `mode = "reference"` or no mode):
//! the command source, publishing q_d(t) on `reference` from a schedule of
//! entries `at`, `q_d` and an optional `rate` (q_d(t) = q_d + rate (t - at)
//! until the next entry: Chapter 4's q_d(t) = [t/20, 5, 0]).

use super::{from_json, own_ports, CheckCtx, Kind, KindEntry, KindSpec, ParseCtx, Select};
use crate::config::{ConfigError, Reader};
use crate::graph::{Graph, NodeSpec};
use crate::msg::{Body, Envelope};
use crate::node::{Emit, LoopTiming, NodeLogic};
use serde::{Deserialize, Serialize};
use std::any::Any;

pub static ENTRY: KindEntry = KindEntry {
    name: "reference",
    kind: "master",
    select: Some(Select {
        field: "mode",
        value: "reference",
        default: true,
    }),
    binary: "master-node",
    periodic: true,
    parse,
    from_json: from_json::<ReferenceSpec>,
    doc: "q_d(t) from a schedule of (at, q_d) entries",
};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReferenceSpec {
    /// (start time, q_d) pairs, sorted by time, the first at t = 0.
    pub schedule: Vec<(f64, Vec<f64>)>,
    /// Per entry, dq_d/dt while it holds (empty: constant).
    #[serde(default)]
    pub rates: Vec<Vec<f64>>,
}

impl ReferenceSpec {
    /// Number of coordinates of q_d.
    pub fn dof(&self) -> usize {
        self.schedule[0].1.len()
    }
}

/// The cross-check of a node whose `reference` input must come (possibly
/// through routes) from a reference source with `n` coordinates.
pub fn check_reference_input(me: &NodeSpec, cx: &CheckCtx, n: usize) -> Result<(), ConfigError> {
    let r = cx.table;
    let src = cx
        .origin_of(&me.input_key("reference").unwrap_or_default())
        .unwrap_or_default();
    let src_node = src.split('/').next().unwrap_or_default();
    match cx
        .node(src_node)
        .and_then(|x| x.kind.get::<ReferenceSpec>())
    {
        Some(m) if m.dof() != n => Err(r.error(
            "inputs",
            format!(
                "reference from `{src_node}` has {} coordinates, `{}` expects {n}",
                m.dof(),
                me.name
            ),
        )),
        Some(_) => Ok(()),
        None => Err(r.error(
            "inputs",
            format!("input `reference` ({src}) must come from a master node"),
        )),
    }
}

fn parse(r: &Reader, _cx: &ParseCtx) -> Result<Kind, ConfigError> {
    let mut schedule: Vec<(f64, Vec<f64>)> = Vec::new();
    let mut rates = Vec::new();
    for s in r.tables("schedule")? {
        let at = s.f64("at")?;
        let q_d = s.vec_f64("q_d")?;
        let rate = match s.opt_vec_f64("rate")? {
            None => vec![0.0; q_d.len()],
            Some(_) => s.vec_len("rate", q_d.len())?,
        };
        s.finish()?;
        rates.push(rate);
        if let Some((prev, q)) = schedule.last() {
            if at <= *prev {
                return Err(s.error(
                    "at",
                    format!("schedule times must increase ({at} after {prev})"),
                ));
            }
            if q.len() != q_d.len() {
                return Err(s.error(
                    "q_d",
                    "every schedule entry needs the same number of coordinates",
                ));
            }
        } else if at != 0.0 {
            return Err(s.error("at", "the first schedule entry must start at 0"));
        }
        schedule.push((at, q_d));
    }
    if schedule.is_empty() {
        return Err(r.error(
            "schedule",
            "missing (expected [[nodes.<name>.schedule]] entries with `at` and `q_d`)",
        ));
    }
    if rates.iter().all(|r| r.iter().all(|x| *x == 0.0)) {
        rates.clear(); // constant pieces: the Chapter 3 schedules
    }
    Ok(Kind::new(ReferenceSpec { schedule, rates }))
}

impl KindSpec for ReferenceSpec {
    fn entry(&self) -> &'static KindEntry {
        &ENTRY
    }
    fn output_message(&self, port: &str) -> Option<crate::msg::MessageDecl> {
        crate::msg::MessageDecl::of_body(match port {
            "reference" => "reference",
            _ => return None,
        })
    }
    fn outputs(&self, node: &str) -> Vec<(String, String)> {
        own_ports(node, &["reference"])
    }
    fn build(&self, me: &NodeSpec, _g: &Graph) -> Result<Box<dyn NodeLogic>, String> {
        Ok(Box::new(ReferenceLogic {
            schedule: self.schedule.clone(),
            rates: self.rates.clone(),
            timing: LoopTiming::of(me),
        }))
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
}

/// Publishes q_d(t) at every tick.
pub struct ReferenceLogic {
    schedule: Vec<(f64, Vec<f64>)>,
    rates: Vec<Vec<f64>>,
    timing: LoopTiming,
}

impl ReferenceLogic {
    pub fn q_d(&self, t: f64) -> Vec<f64> {
        let i = self
            .schedule
            .iter()
            .rposition(|(at, _)| *at <= t)
            .unwrap_or(0);
        let (at, q) = &self.schedule[i];
        match self.rates.get(i) {
            Some(r) => q.iter().zip(r).map(|(q, r)| q + r * (t - at)).collect(),
            None => q.clone(),
        }
    }
}

impl NodeLogic for ReferenceLogic {
    fn timing(&self) -> Option<LoopTiming> {
        Some(self.timing)
    }
    fn on_message(&mut self, _now: f64, input: usize, _env: &Envelope) -> Result<(), String> {
        Err(format!("the reference source has no input {input}"))
    }
    fn on_tick(&mut self, now: f64, out: &mut Vec<Emit>) {
        out.push(Emit::Body {
            port: 0,
            body: Body::Reference { q_d: self.q_d(now) },
        });
    }
}
