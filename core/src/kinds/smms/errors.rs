//! Kind `smms-errors` (`kind = "monitor"`, `of = "smms"`): the evaluator
//! of a Chapter 6 scenario. It reads the slaves' true states straight from
//! their plants and the master's monitor (q_v and the commanded γ_i), and
//! publishes on `errors` what Figs 6.7, 6.9 and 6.11 plot: |e_cf| with
//! e_cf = q_v - (1/N) Σ q_i, and |e_γi| with e_γi = γ_i - (q_i - (1/N) Σ q_j),
//! plus the pairwise distances and each slave's distance to its nearest
//! obstacle. It takes no part in the loop. Owns the `smms` metrics.
//!
//! Decision (misprint): Section 6.5 prints e_γ1 = γ_1 - ½(q_2 - q_1). In the
//! desired formation q_1 - q_2 = 2γ_1, so that expression is 2γ_1, not 0;
//! the sign inside is flipped. We use γ_i - (q_i - centre), which for N = 2
//! is γ_1 - ½(q_1 - q_2) = -e_γ2, as the text says.

use crate::config::{ConfigError, Reader};
use crate::graph::{Graph, NodeSpec};
use crate::kinds::smms::master::{SmmsMasterSpec, DIM};
use crate::kinds::smms::slave::SmmsSlaveSpec;
use crate::kinds::{
    from_json, own_ports, CheckCtx, Kind, KindEntry, KindSpec, MetricEntry, MetricsSpec, ParseCtx,
    PortDecl, Select,
};
use crate::laws::smms::Obstacle;
use crate::metrics::{norm, SeriesSource};
use crate::msg::{Body, Envelope};
use crate::node::{Emit, LoopTiming, NodeLogic};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use std::any::Any;

pub static ENTRY: KindEntry = KindEntry {
    name: "smms-errors",
    kind: "monitor",
    select: Some(Select {
        field: "of",
        value: "smms",
        default: false,
    }),
    binary: "controller-node",
    periodic: true,
    parse,
    from_json: from_json::<SmmsErrorsSpec>,
    doc: "SMMS coordination and formation errors from the true states (Figs 6.7, 6.9, 6.11)",
};

pub static METRICS: MetricEntry = MetricEntry {
    name: "smms",
    roles: &["master", "errors"],
    params: &[("settle_time", 5.0), ("static_speed", 1e-3)],
    reads: &[],
    reads_in: None,
    compute: metrics,
};

/// The Chapter 6 metrics of a graph with several operators, each with its
/// master and group of slaves (Section 9.2: "multiple master robots as
/// well as multiple operators"): the `smms` metrics of every errors
/// monitor's master, in graph order, and the closest approach of any two
/// slaves of the whole graph, across groups.
pub static OPERATORS_METRICS: MetricEntry = MetricEntry {
    name: "smms-operators",
    roles: &[],
    params: &[("settle_time", 5.0), ("static_speed", 1e-3)],
    reads: &[],
    reads_in: None,
    compute: operators_metrics,
};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SmmsErrorsSpec {
    pub master: String,
}

fn parse(r: &Reader, _cx: &ParseCtx) -> Result<Kind, ConfigError> {
    Ok(Kind::new(SmmsErrorsSpec {
        master: r.str("master")?,
    }))
}

fn master_of<'a>(nodes: &'a [NodeSpec], name: &str) -> Result<&'a SmmsMasterSpec, String> {
    nodes
        .iter()
        .find(|n| n.name == name)
        .and_then(|n| n.kind.get::<SmmsMasterSpec>())
        .ok_or_else(|| format!("\"{name}\" is not an SMMS master"))
}

/// The cylinders slave `plant`'s controller avoids (the walls are not
/// obstacles of the metrics: the room bounds the flight, it is not
/// something to collide with in Figs 6.8-6.10).
fn cylinders(nodes: &[NodeSpec], plant: &str) -> Vec<Obstacle> {
    nodes
        .iter()
        .filter_map(|n| n.kind.get::<SmmsSlaveSpec>())
        .find(|s| s.plant == plant)
        .map(|s| s.obstacles.clone())
        .unwrap_or_default()
}

impl KindSpec for SmmsErrorsSpec {
    fn entry(&self) -> &'static KindEntry {
        &ENTRY
    }
    fn output_message(&self, port: &str) -> Option<crate::msg::MessageDecl> {
        crate::msg::MessageDecl::of_body(match port {
            "errors" => "smms_errors",
            _ => return None,
        })
    }
    fn outputs(&self, node: &str) -> Vec<(String, String)> {
        own_ports(node, &["errors"])
    }
    fn input_ports(&self) -> Vec<PortDecl> {
        vec![PortDecl::one("master"), PortDecl::many("states")]
    }
    fn check(&self, me: &NodeSpec, cx: &CheckCtx) -> Result<(), ConfigError> {
        let m = master_of(cx.nodes, &self.master).map_err(|e| cx.table.error("master", e))?;
        let want: Vec<String> = m.slaves.iter().map(|s| format!("{s}/state")).collect();
        if me.input_list("states") != want {
            return Err(cx.table.error(
                "inputs",
                format!(
                    "`states` must be the slaves' own plant states, in order: {}",
                    want.join(", ")
                ),
            ));
        }
        if me.input_list("master") != vec![format!("{}/monitor", self.master)] {
            return Err(cx.table.error(
                "inputs",
                format!("`master` must be {}/monitor", self.master),
            ));
        }
        Ok(())
    }
    fn build(&self, me: &NodeSpec, g: &Graph) -> Result<Box<dyn NodeLogic>, String> {
        let m = master_of(&g.nodes, &self.master)?;
        Ok(Box::new(SmmsErrorsLogic {
            timing: LoopTiming::of(me),
            q_v: None,
            gamma: Vec::new(),
            q: vec![None; m.slaves.len()],
            obstacles: m.slaves.iter().map(|s| cylinders(&g.nodes, s)).collect(),
        }))
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
}

pub struct SmmsErrorsLogic {
    timing: LoopTiming,
    q_v: Option<Vec<f64>>,
    gamma: Vec<f64>,
    q: Vec<Option<Vec<f64>>>,
    obstacles: Vec<Vec<Obstacle>>,
}

impl NodeLogic for SmmsErrorsLogic {
    fn timing(&self) -> Option<LoopTiming> {
        Some(self.timing)
    }
    fn on_message(&mut self, _now: f64, input: usize, env: &Envelope) -> Result<(), String> {
        match (input, &env.body) {
            (0, Body::SmmsMaster { q_v, gamma, .. })
                if q_v.len() == DIM && gamma.len() == DIM * self.q.len() =>
            {
                self.q_v = Some(q_v.clone());
                self.gamma = gamma.clone();
                Ok(())
            }
            (i, Body::State { q, .. }) if i >= 1 && i - 1 < self.q.len() && q.len() == DIM => {
                self.q[i - 1] = Some(q.clone());
                Ok(())
            }
            (i, b) => Err(format!(
                "unexpected {} on input {i} of the SMMS errors",
                b.kind()
            )),
        }
    }
    fn on_tick(&mut self, _now: f64, out: &mut Vec<Emit>) {
        let (Some(q_v), Some(q)) = (
            &self.q_v,
            self.q.iter().cloned().collect::<Option<Vec<_>>>(),
        ) else {
            return;
        };
        let n = q.len();
        let centre: Vec<f64> = (0..DIM)
            .map(|k| q.iter().map(|x| x[k]).sum::<f64>() / n as f64)
            .collect();
        let e_cf = norm(&(0..DIM).map(|k| q_v[k] - centre[k]).collect::<Vec<_>>());
        let e_gamma = (0..n)
            .map(|i| {
                norm(
                    &(0..DIM)
                        .map(|k| self.gamma[i * DIM + k] - (q[i][k] - centre[k]))
                        .collect::<Vec<_>>(),
                )
            })
            .collect();
        let mut d_agents = Vec::new();
        for i in 0..n {
            for j in i + 1..n {
                d_agents.push(norm(
                    &(0..DIM).map(|k| q[i][k] - q[j][k]).collect::<Vec<_>>(),
                ));
            }
        }
        let d_obstacles = (0..n)
            .map(|i| {
                self.obstacles[i]
                    .iter()
                    .map(|o| o.distance(&q[i]).0)
                    .fold(f64::INFINITY, f64::min)
                    .min(1e6)
            })
            .collect();
        out.push(Emit::Body {
            port: 0,
            body: Body::SmmsErrors {
                e_cf: vec![e_cf],
                centre,
                e_gamma,
                d_agents,
                d_obstacles,
            },
        });
    }
}

/// The Chapter 6 metrics, from the errors monitor, the master's monitor
/// and the slaves' plant states.
///
/// - `coordination_error_max`: max |e_cf| over the run and after
///   `settle_time`;
/// - `formation_error_max`: per slave, max |e_γi| after `settle_time`;
/// - `min_agent_distance`, `min_obstacle_distance` (horizontal, to the
///   cylinders' axes) and `entered_avoidance_region` (a pair closer than
///   the agents' r, or a slave closer to a cylinder than its r);
/// - `force_reflection`: at the last sample where every speed (device,
///   virtual helicopter, slaves) has stayed below `static_speed` for the
///   0.5 s before, |f_h + (1/N) Σ f_i| (6.15) and the tolerance derived in
///   `force_tolerance`; null when the run never comes to rest in contact.
fn metrics(m: &MetricsSpec, g: &Graph, src: &dyn SeriesSource) -> Result<Value, String> {
    let master_name = m.role("master");
    let spec = master_of(&g.nodes, master_name)?;
    let errors = src.series(m.role("errors"), "errors")?;
    let master = src.series(master_name, "monitor")?;
    let settle = m.param("settle_time");
    let t = errors.times();
    let col = |name: &str| errors.vector_cols(name);
    let (ecf, eg, da) = (col("e_cf"), col("e_gamma"), col("d_agents"));
    let max_over = |c: usize, after: f64| {
        errors
            .rows()
            .zip(&t)
            .filter(|(_, t)| **t >= after)
            .map(|(r, _)| r[c])
            .fold(f64::NAN, f64::max)
    };
    let min_of = |cols: &[usize]| {
        errors
            .rows()
            .flat_map(|r| cols.iter().map(move |&c| r[c]))
            .fold(f64::INFINITY, f64::min)
    };
    let slaves: Vec<&SmmsSlaveSpec> = spec
        .slaves
        .iter()
        .filter_map(|p| {
            g.nodes
                .iter()
                .filter_map(|n| n.kind.get::<SmmsSlaveSpec>())
                .find(|s| s.plant == *p)
        })
        .collect();
    let r_agents = slaves.iter().map(|s| s.r).fold(f64::NAN, f64::max);
    let min_agent = min_of(&da);
    // per slave: entered a cylinder's r?
    let mut entered_obstacle = false;
    let mut min_obstacle = f64::INFINITY;
    for s in &slaves {
        let qs = src.series(&s.plant, "state")?;
        let qc = qs.vector_cols("q");
        for row in qs.rows() {
            let q: Vec<f64> = qc.iter().map(|&c| row[c]).collect();
            for o in &s.obstacles {
                let (d, _) = o.distance(&q);
                min_obstacle = min_obstacle.min(d);
                entered_obstacle |= d <= o.radii().0;
            }
        }
    }
    let formation: Vec<Value> = spec
        .slaves
        .iter()
        .enumerate()
        .map(|(i, s)| json!({ "slave": s, "max_after_settle": max_over(eg[i], settle) }))
        .collect();
    Ok(json!({
        "coordination_error_max": { "all": max_over(ecf[0], f64::NEG_INFINITY), "after_settle": max_over(ecf[0], settle) },
        "formation_error_max": formation,
        "formation_error_max_all_slaves": eg.iter().map(|&c| max_over(c, settle)).fold(f64::NAN, f64::max),
        "settle_time": settle,
        "min_agent_distance": if da.is_empty() { Value::Null } else { json!(min_agent) },
        "min_obstacle_distance": if min_obstacle.is_finite() { json!(min_obstacle) } else { Value::Null },
        "entered_avoidance_region": (min_agent <= r_agents) || entered_obstacle,
        // (6.15) is one master's identity; slaves it shares with another
        // master feel both, and the identity is the team's
        "force_reflection": if spec.weights_of(master_name, &g.nodes).iter().all(|w| *w == 1.0) {
            force_reflection(spec, g, &slaves, &master, src, m.param("static_speed"))?
        } else {
            json!({ "not_computed": "the slaves are shared with another master: (6.15) holds for the team (smms-operators' shared_targets), not for one master" })
        },
        "final_q_v": master.last_vector("q_v"),
    }))
}

/// [`OPERATORS_METRICS`]: per operator the `smms` metrics (its errors
/// monitor names its master), and across the groups the closest pair of
/// slaves (true positions, on the first slave's sample times) against the
/// larger of the two slaves' avoidance radii.
fn operators_metrics(m: &MetricsSpec, g: &Graph, src: &dyn SeriesSource) -> Result<Value, String> {
    let mut operators = Vec::new();
    let mut entered = false;
    for n in &g.nodes {
        let Some(e) = n.kind.get::<SmmsErrorsSpec>() else {
            continue;
        };
        let one = MetricsSpec {
            kind: "smms".into(),
            roles: [("master", &e.master), ("errors", &n.name)]
                .into_iter()
                .map(|(k, v)| (k.to_string(), v.clone()))
                .collect(),
            params: m.params.clone(),
        };
        let mut v = metrics(&one, g, src)?;
        entered |= v["entered_avoidance_region"] == true;
        v["master"] = json!(e.master);
        v["errors"] = json!(n.name);
        operators.push(v);
    }
    if operators.is_empty() {
        return Err("smms-operators: the graph has no SMMS errors monitor (kind = \"monitor\", of = \"smms\")".into());
    }
    // every slave of every master, with its avoidance radius
    let slaves: Vec<(&str, f64)> = g
        .nodes
        .iter()
        .filter_map(|n| n.kind.get::<SmmsSlaveSpec>())
        .map(|s| (s.plant.as_str(), s.r))
        .collect();
    let states = slaves
        .iter()
        .map(|(p, _)| src.series(p, "state"))
        .collect::<Result<Vec<_>, _>>()?;
    let (mut best, mut pair, mut at) = (f64::INFINITY, (0, 0), f64::NAN);
    if let Some(first) = states.first() {
        let tc = first.col("t").unwrap_or(0);
        for row in first.rows() {
            let t = row[tc];
            let q: Vec<Option<Vec<f64>>> = states.iter().map(|s| s.vector_at("q", t)).collect();
            for i in 0..q.len() {
                for j in i + 1..q.len() {
                    if let (Some(a), Some(b)) = (&q[i], &q[j]) {
                        let d = norm(&(0..DIM).map(|k| a[k] - b[k]).collect::<Vec<_>>());
                        if d < best {
                            (best, pair, at) = (d, (i, j), t);
                        }
                    }
                }
            }
        }
    }
    let r_pair = if slaves.is_empty() {
        f64::NAN
    } else {
        slaves[pair.0].1.max(slaves[pair.1].1)
    };
    // shared authority: each shared slave against the weighted target of
    // its masters, Σ_k w_k (q_v^k + γ_i^k), at the end of the run
    let mut shared = Vec::new();
    for s in g.nodes.iter().filter_map(|n| n.kind.get::<SmmsSlaveSpec>()) {
        if s.masters.len() < 2 {
            continue;
        }
        let q = src.series(&s.plant, "state")?;
        let Some(qe) = q.last_vector("q") else {
            continue;
        };
        let mut target = vec![0.0; DIM];
        for (k, name) in s.masters.iter().enumerate() {
            let spec = master_of(&g.nodes, name)?;
            let mon = src.series(name, "monitor")?;
            let (Some(qv), Some(i)) = (mon.last_vector("q_v"), spec.index_of(&s.plant)) else {
                continue;
            };
            let t_end = mon.last_row().map_or(0.0, |r| r[mon.col("t").unwrap_or(0)]);
            let gamma = &spec.gamma_at(t_end)[i];
            for j in 0..DIM {
                target[j] += s.weights[k] * (qv[j] + gamma[j]);
            }
        }
        let err = norm(&(0..DIM).map(|j| qe[j] - target[j]).collect::<Vec<_>>());
        shared.push(json!({ "slave": s.plant, "masters": s.masters, "weights": s.weights, "final_target": target, "final_error": err }));
    }
    let forces: Vec<Value> = operators
        .iter()
        .map(|o| {
            let name = o["master"].as_str().unwrap_or("");
            // the coupling's force on the device: what the operator feels
            let f = src
                .series(name, "monitor")
                .ok()
                .and_then(|m| m.last_vector("f_c"));
            json!({ "master": name, "final_f_c": f, "final_f_c_norm": f.as_ref().map(|v| norm(v)) })
        })
        .collect();
    Ok(json!({
        "shared_targets": shared,
        "operator_forces": forces,
        "operators": operators,
        "min_slave_distance": if best.is_finite() { json!(best) } else { Value::Null },
        "min_slave_distance_pair": slaves.get(pair.0).zip(slaves.get(pair.1)).map(|(a, b)| [a.0, b.0]),
        "min_slave_distance_at_s": at,
        "entered_avoidance_region": entered || best <= r_pair,
    }))
}

/// (6.15) at rest. Summing the device's, the virtual helicopter's and the
/// slaves' equations (the coupling force cancels between the first two):
///
///   f_h + (1/N) Σ f_i = m_m q̈_m + b_m q̇_m + m_v q̈_v + (1/N) Σ (m q̈_i + f̃(q̇_i) - u_i)
///                       + (1/N) Σ [K_p (q_v - q_v(t - T_mi)) + K_p (q_i - q_i(t - T_im))
///                                  + K_v (q̇_v - q̇_i(t - T_im)) + K_v (q̇_i - q̇_v(t - T_mi))
///                                  + K_di (q̇_v + q̇_i)],
///
/// which is -(1/N) Σ u_i at an exact rest. With every speed below v̄ and
/// every acceleration below ā over the window, each bracket is bounded,
/// giving the tolerance
///
///   |(1/N) Σ u_i| + ā (m_m + m_v + m) + v̄ (b_m + ρ + c v̄ + K_p T_round + 4 K_v + 2 K_di)
///
/// per coordinate (largest gains, longest configured round trip), √3 of it
/// in norm. ā and v̄ come from the recorded velocities (finite differences
/// over 50 ms) in the 0.5 s before the sample.
fn force_reflection(
    spec: &SmmsMasterSpec,
    g: &Graph,
    slaves: &[&SmmsSlaveSpec],
    master: &crate::metrics::Series,
    src: &dyn SeriesSource,
    v_static: f64,
) -> Result<Value, String> {
    let n = spec.slaves.len();
    let states: Vec<_> = spec
        .slaves
        .iter()
        .map(|p| src.series(p, "state"))
        .collect::<Result<_, _>>()?;
    let mut monitors = Vec::new();
    for s in slaves {
        if let Some(node) = g.nodes.iter().find(|nd| {
            nd.kind
                .get::<SmmsSlaveSpec>()
                .is_some_and(|x| x.plant == s.plant)
        }) {
            monitors.push(src.series(&node.name, "monitor")?);
        }
    }
    let plant = spec
        .slaves
        .first()
        .and_then(|p| g.node(p))
        .and_then(|nd| nd.kind.ask::<crate::kinds::plant::PlantFacts>())
        .ok_or("the first slave is not a plant")?;
    let (m_s, rho, c_q) = (
        plant.param("mass"),
        plant.rho,
        plant.param("drag_quadratic"),
    );
    let velocities = |t: f64| -> Option<Vec<Vec<f64>>> {
        let mut v = vec![master.vector_at("qd_m", t)?, master.vector_at("qd_v", t)?];
        for s in &states {
            v.push(s.vector_at("qd", t)?);
        }
        Some(v)
    };
    let mt = master.times();
    let (dt, steps) = (0.05, 10);
    let mut found = None;
    for &t in mt.iter().rev() {
        if t < dt * steps as f64 {
            break;
        }
        let f_sum: Vec<f64> = (0..DIM)
            .map(|k| {
                states
                    .iter()
                    .filter_map(|s| s.vector_at("f", t))
                    .map(|f| f[k])
                    .sum::<f64>()
            })
            .collect();
        if norm(&f_sum) == 0.0 {
            continue;
        }
        let window: Vec<Vec<Vec<f64>>> = (0..=steps)
            .filter_map(|j| velocities(t - dt * j as f64))
            .collect();
        if window.len() != steps + 1 {
            continue;
        }
        let vbar = window.iter().flatten().map(|v| norm(v)).fold(0.0, f64::max);
        if vbar >= v_static {
            continue;
        }
        let abar = window
            .windows(2)
            .flat_map(|w| {
                w[0].iter()
                    .zip(&w[1])
                    .map(|(a, b)| norm(&(0..DIM).map(|k| a[k] - b[k]).collect::<Vec<_>>()) / dt)
            })
            .fold(0.0, f64::max);
        found = Some((t, f_sum, vbar, abar));
        break;
    }
    let Some((t, f_sum, vbar, abar)) = found else {
        return Ok(Value::Null);
    };
    let f_h = master.vector_at("f_h", t).unwrap_or_default();
    let err: Vec<f64> = (0..DIM).map(|k| f_h[k] + f_sum[k] / n as f64).collect();
    let mut u_mean = vec![0.0; DIM];
    for m in &monitors {
        if let Some(u) = m.vector_at("u_a", t) {
            for k in 0..DIM {
                u_mean[k] += u[k] / n as f64;
            }
        }
    }
    let t_round = crate::kinds::smms::master::round_trips(spec, g)?
        .into_iter()
        .fold(0.0, f64::max);
    let per_coord = (0..DIM)
        .map(|k| {
            let kd = spec.kd.iter().map(|r| r[k]).fold(0.0, f64::max);
            let (kp, kv) = (spec.gains.kp[k], spec.gains.kv[k]);
            abar * (spec.device_mass + spec.virtual_mass + m_s)
                + vbar
                    * (spec.device_damping[k]
                        + rho
                        + c_q * vbar
                        + kp * t_round
                        + 4.0 * kv
                        + 2.0 * kd)
        })
        .fold(0.0, f64::max);
    let tol = norm(&u_mean) + per_coord * (DIM as f64).sqrt();
    Ok(json!({
        "t": t,
        "f_h": f_h,
        "mean_f_slaves": f_sum.iter().map(|x| x / n as f64).collect::<Vec<_>>(),
        "error": norm(&err),
        "tolerance": tol,
        "speed_bound": vbar,
        "acceleration_bound": abar,
    }))
}
