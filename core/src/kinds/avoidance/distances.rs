//! Kind `avoidance-distances` (`kind = "monitor"`, `of = "avoidance"`): the
//! evaluator of an avoidance scenario. It reads every agent's true state
//! straight from the plants (as a motion-capture system would; not through
//! the network the agents sense each other by) and publishes on
//! `distances` the distance of every pair i < j, in order, with the team's
//! avoidance radius r (Figs 7.5, 7.7, 8.3). It takes no part in the loop.

use crate::config::{ConfigError, Reader};
use crate::graph::net_bounds::NetBounds;
use crate::graph::{Graph, NodeSpec};
use crate::kind::{MetricEntry, MetricsSpec, SeriesRead};
use crate::kinds::avoidance::n_agents::team_summary8;
use crate::kinds::avoidance::{team, team_error_text, team_summary7, TeamMember};
use crate::kinds::{
    from_json, own_ports, CheckCtx, Kind, KindEntry, KindSpec, ParseCtx, PortDecl, Select,
};
use crate::metrics::{diff, norm};
use crate::metrics::{Series, SeriesSource};
use crate::msg::{Body, Envelope};
use crate::node::{Emit, LoopTiming, NodeLogic};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use std::any::Any;

/// The metrics of an avoidance scenario, either chapter's law.
pub static METRICS: MetricEntry = MetricEntry {
    name: "avoidance",
    roles: &[],
    params: &[],
    reads: &[],
    reads_in: Some(metrics_reads),
    compute: metrics,
};

/// What [`metrics`] reads: q and q̇ of every team member's plant, and
/// what each member's monitor says it sensed (`own`, `sensed`). A graph
/// with no team reads nothing (its metrics say why).
fn metrics_reads(_m: &MetricsSpec, g: &Graph) -> Vec<SeriesRead> {
    let Ok(members) = team(&g.nodes, g.net_bounds()) else {
        return Vec::new();
    };
    members
        .iter()
        .flat_map(|m| {
            [
                SeriesRead::new(&m.plant, "state", &["q", "qd"]),
                SeriesRead::new(&m.node, "monitor", &["own", "sensed"]),
            ]
        })
        .collect()
}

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
fn plants(nodes: &[NodeSpec], bounds: &NetBounds) -> Result<(Vec<String>, f64), String> {
    let t = crate::kinds::avoidance::team(nodes, bounds)
        .map_err(crate::kinds::avoidance::team_error_text)?;
    let s = team_summary(nodes, bounds)?;
    Ok((
        t.iter().map(|m| format!("{}/state", m.plant)).collect(),
        s["r"].as_f64().unwrap_or(f64::NAN),
    ))
}

impl KindSpec for DistancesSpec {
    fn entry(&self) -> &'static KindEntry {
        &ENTRY
    }
    fn output_message(&self, port: &str) -> Option<crate::msg::MessageDecl> {
        crate::msg::MessageDecl::of_body(match port {
            "distances" => "distances",
            _ => return None,
        })
    }
    fn outputs(&self, node: &str) -> Vec<(String, String)> {
        own_ports(node, &["distances"])
    }
    fn input_ports(&self) -> Vec<PortDecl> {
        vec![PortDecl::many("states")]
    }
    /// The states are the team's own plants', in team order, undelayed.
    fn check(&self, me: &NodeSpec, cx: &CheckCtx) -> Result<(), ConfigError> {
        let (want, _) = plants(cx.nodes, cx.bounds).map_err(|e| cx.table.error("inputs", e))?;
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
        let (keys, r) = plants(&g.nodes, g.net_bounds())?;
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

/// q of a plant series at time t, linearly interpolated between samples.
fn q_at(s: &Series, qc: &[usize], tc: usize, t: f64) -> Option<Vec<f64>> {
    let i = s.partition_point(|r| r[tc] <= t);
    if i == 0 {
        return None;
    }
    let a = s.row(i - 1);
    let Some(b) = s.get(i) else {
        return Some(qc.iter().map(|&c| a[c]).collect());
    };
    let w = if b[tc] > a[tc] {
        (t - a[tc]) / (b[tc] - a[tc])
    } else {
        0.0
    };
    Some(qc.iter().map(|&c| a[c] + w * (b[c] - a[c])).collect())
}

/// Metrics of an avoidance scenario (both laws): the smallest pairwise
/// distance of the true states over the run (with the pair and the time),
/// against r; per agent the final goal error, the largest speed (against
/// η_i), the Δ_i the law used and the largest sensing error it actually
/// had: ‖(q_i - q̂_j) - (q_i(t) - q_j(t))‖ over its ticks, with q_i, q̂_j as
/// the monitor recorded them and the true positions interpolated from the
/// plants' states at the tick's time; and the certificate.
fn metrics(_m: &MetricsSpec, g: &Graph, src: &dyn SeriesSource) -> Result<Value, String> {
    let members = team(&g.nodes, g.net_bounds()).map_err(team_error_text)?;
    let summary = team_summary(&g.nodes, g.net_bounds())?;
    let mut plants = Vec::new();
    for m in &members {
        let s = src.series(&m.plant, "state")?.into_owned();
        plants.push(s);
    }
    let cols: Vec<(Vec<usize>, Vec<usize>, usize)> = plants
        .iter()
        .map(|s| {
            (
                s.vector_cols("q"),
                s.vector_cols("qd"),
                s.col("t").unwrap_or(0),
            )
        })
        .collect();
    // each agent's detection radius R_i (Chapter 8: the team's R)
    let big_r: Vec<f64> = (0..members.len())
        .map(|i| {
            summary["agents"][i]["detection_radius"]
                .as_f64()
                .or(summary["parameters"]["R"].as_f64())
                .unwrap_or(f64::INFINITY)
        })
        .collect();
    // the density the run creates: the most other agents inside one
    // agent's detection region at once (true positions), who and when
    let (mut crowd, mut crowd_agent, mut crowd_t) = (0usize, 0usize, f64::NAN);
    // pairwise distances on the first agent's sample times
    let (mut dmin, mut pair, mut tmin) = (f64::INFINITY, [0usize, 0usize], f64::NAN);
    let (q0c, _, t0c) = &cols[0];
    let _ = q0c;
    for row in plants[0].rows() {
        let t = row[*t0c];
        let qs: Vec<Option<Vec<f64>>> = plants
            .iter()
            .zip(&cols)
            .map(|(s, (qc, _, tc))| q_at(s, qc, *tc, t))
            .collect();
        let mut inside = vec![0usize; qs.len()];
        for i in 0..qs.len() {
            for j in i + 1..qs.len() {
                if let (Some(a), Some(b)) = (&qs[i], &qs[j]) {
                    let d = norm(&diff(a, b));
                    if d < dmin {
                        (dmin, pair, tmin) = (d, [i + 1, j + 1], t);
                    }
                    inside[i] += usize::from(d < big_r[i]);
                    inside[j] += usize::from(d < big_r[j]);
                }
            }
        }
        for (i, k) in inside.into_iter().enumerate() {
            if k > crowd {
                (crowd, crowd_agent, crowd_t) = (k, i, t);
            }
        }
    }
    let mut agents = Vec::new();
    for (i, m) in members.iter().enumerate() {
        let (qc, qdc, tc) = &cols[i];
        let last = plants[i]
            .last_row()
            .ok_or_else(|| format!("{}: no samples", m.plant))?;
        let goal = summary["agents"][i]["goal"]
            .as_array()
            .map(|a| a.iter().filter_map(Value::as_f64).collect::<Vec<f64>>())
            .unwrap_or_default();
        let fq: Vec<f64> = qc.iter().map(|&c| last[c]).collect();
        let goal_err = norm(&diff(&fq, &goal));
        let vmax = plants[i]
            .rows()
            .map(|r| norm(&qdc.iter().map(|&c| r[c]).collect::<Vec<_>>()))
            .fold(0.0, f64::max);
        // realized sensing error, from the monitor
        let mon = src.series(&m.node, "monitor").ok();
        let mut worst: f64 = 0.0;
        let mut samples = 0u64;
        if let Some(mon) = mon {
            let (oc, sc, mt) = (
                mon.vector_cols("own"),
                mon.vector_cols("sensed"),
                mon.col("t").unwrap_or(0),
            );
            let n = m.dim;
            for row in mon.rows() {
                let t = row[mt];
                let Some(qi) = q_at(&plants[i], qc, *tc, t) else {
                    continue;
                };
                for (k, &j) in m.sources.iter().enumerate() {
                    let (qjc, _, tjc) = &cols[j];
                    let Some(qj) = q_at(&plants[j], qjc, *tjc, t) else {
                        continue;
                    };
                    let e: Vec<f64> = (0..n)
                        .map(|c| (row[oc[c]] - row[sc[k * n + c]]) - (qi[c] - qj[c]))
                        .collect();
                    worst = worst.max(norm(&e));
                }
                samples += 1;
            }
        }
        agents.push(json!({
            "agent": m.node,
            "plant": m.plant,
            "final_q": fq,
            "final_goal_error": goal_err,
            "max_speed": vmax,
            "eta": m.eta,
            "delta_bound": m.delta,
            "delta_from_routes": m.delta_routes,
            "realized_sensing_error": if samples > 0 { json!(worst) } else { Value::Null },
            "sensing_error_within_bound": samples > 0 && worst <= m.delta + 1e-9,
            "conflict_radius": summary["agents"][i]["r_bar"].clone(),
        }));
    }
    let r = summary["r"].as_f64().unwrap_or(f64::NAN);
    Ok(json!({
        "law": summary["law"],
        "min_distance": dmin,
        "min_distance_pair": pair,
        "min_distance_time_s": tmin,
        "avoidance_radius": r,
        "entered_avoidance_region": dmin <= r,
        "agents": agents,
        "parameters": summary["parameters"],
        "certificate": summary["conditions"],
        "certificate_holds": summary["conditions"].as_array().is_some_and(|c| c.iter().all(|x| x["holds"] == true)),
        "crowd_bound": summary["crowd_bound"],
        "max_others_in_detection": crowd,
        "max_others_in_detection_agent": members.get(crowd_agent).map(|m| m.node.clone()),
        "max_others_in_detection_at_s": crowd_t,
    }))
}

/// The team's law, radii, design and certificate as JSON (for `lagnet
/// design <graph>` and the metrics), whichever chapter's law it runs.
pub fn team_summary(nodes: &[NodeSpec], bounds: &NetBounds) -> Result<Value, String> {
    let chapter8 = nodes
        .iter()
        .any(|n| n.kind.ask::<TeamMember>().is_some_and(|m| m.chapter == 8));
    if chapter8 {
        team_summary8(nodes, bounds)
    } else {
        team_summary7(nodes, bounds)
    }
}
