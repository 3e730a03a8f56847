//! Kind `avoidance` (`kind = "controller"`, `law = "avoidance"`): one
//! agent's bounded collision avoidance of Chapter 7, the input (7.4) with
//! the objective (7.20) and the avoidance input (7.6) (its saturated sum of
//! Section 7.4.2 with more than one other agent: with one it is (7.6)).
//!
//! Inputs: `state` (the agent's own plant, a direct edge) and `others`
//! (one key per other agent, each that agent's state through this agent's
//! own channel route: the agent never reads another's true state).
//! Outputs: `force` (m u to the plant) and `monitor`.
//!
//! Δ_i, the sensing uncertainty bound the law uses (h_i = r̄_i + Δ_i), is
//! computed from the graph: per sensing route, η_j times the largest age
//! of the held sample (delay, jitter, sample-and-hold and the loops'
//! sampling, `net::staleness`) plus the route's noise radius and
//! quantization, and η_i times the age of the agent's own state. r and r̄_i
//! are given, or designed (`from_design = true`, `design.rs`), and the
//! graph is refused unless Theorem 7.3.1 (some agents do not avoid) or
//! Theorem 7.3.2 (all do) holds, with `certify = "warn"` to run anyway.
//! Owns the avoidance metrics (shared with `avoidance-n`).

pub mod distances;
pub mod n_agents;

use super::plant::PlantFacts;
use super::{from_json, CheckCtx, Kind, KindEntry, KindSpec, ParseCtx, PortDecl, Select};
use crate::config::{ConfigError, Reader};
use crate::design::{certify7, design7, Agent7, Condition, Design7, Mode};
use crate::graph::net_bounds::NetBounds;
use crate::graph::{producers, Graph, NodeSpec};
use crate::laws::avoidance::{control7, objective7, saturate, Avoidance7};
use crate::metrics::{diff, norm};
use crate::msg::{Body, Envelope};
use crate::net::staleness::{max_age, payload_bound};
use crate::net::Impairments;
use crate::node::{Emit, LoopTiming, NodeLogic};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use std::any::Any;
use std::collections::BTreeMap;

pub static ENTRY: KindEntry = KindEntry {
    name: "avoidance",
    kind: "controller",
    select: Some(Select {
        field: "law",
        value: "avoidance",
        default: false,
    }),
    binary: "controller-node",
    periodic: true,
    parse,
    from_json: from_json::<AvoidanceSpec>,
    doc: "bounded collision avoidance of one agent under sensing uncertainty (Chapter 7)",
};

/// What an avoidance agent of either chapter publishes: its force on
/// `force`, its monitor on `monitor`.
pub fn agent_message(port: &str) -> Option<crate::msg::MessageDecl> {
    crate::msg::MessageDecl::of_body(match port {
        "force" => "torque",
        "monitor" => "avoidance_monitor",
        _ => return None,
    })
}

/// What an avoidance agent of either chapter tells the team about itself
/// ([`KindSpec::offer`]): the speed bound the Δ_i of the agents sensing it
/// rest on (η_i in Chapter 7; the stated `speed_bound` in Chapter 8), its
/// stated Δ_i if any, and the chapter whose law it runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TeamMember {
    pub eta: f64,
    pub delta: Option<f64>,
    pub chapter: u8,
}

/// What happens when the theorem's conditions fail.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Certify {
    /// `lagnet check` and `run` refuse the graph (default).
    Refuse,
    /// The graph runs; the failed conditions are logged and reported.
    Warn,
}

pub fn parse_certify(r: &Reader) -> Result<Certify, ConfigError> {
    match r.opt_str("certify")?.as_deref() {
        None | Some("refuse") => Ok(Certify::Refuse),
        Some("warn") => Ok(Certify::Warn),
        Some(x) => Err(r.error("certify", format!("unknown \"{x}\" (known: refuse, warn)"))),
    }
}

/// Where r and r̄_i come from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Radii {
    /// Given in the graph: the avoidance radius r and this agent's r̄_i.
    Given { r: f64, r_bar: f64 },
    /// From `design7` over every avoidance agent of the graph, on a grid.
    Design { step: f64 },
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AvoidanceSpec {
    /// μ_i: the input bound (μ̄_i = μ_i/2 bounds u^o and u^a).
    pub mu: f64,
    /// η_i, the velocity bound (>= μ̄_i / k_i, Lemma 7.2.1).
    pub eta: f64,
    /// k_i, the velocity damping of (7.4).
    pub k: f64,
    /// R_i: the detection radius.
    pub detection_radius: f64,
    /// r*: the minimum safe separation.
    pub r_star: f64,
    /// ε of Theorems 7.3.1/7.3.2 (r_ε = r + ε).
    pub epsilon: f64,
    /// Does this agent run the avoidance input (7.6)? (Section 7.4.1's
    /// second agent does not.)
    pub avoids: bool,
    pub goal: Vec<f64>,
    /// Diagonal K_p of (7.20).
    pub kp: Vec<f64>,
    /// The agent's mass: the plant gets the force m u.
    pub mass: f64,
    pub radii: Radii,
    /// A stated Δ_i (m), which must not be below what the routes give.
    pub delta: Option<f64>,
    pub certify: Certify,
}

impl AvoidanceSpec {
    pub fn mu_bar(&self) -> f64 {
        self.mu / 2.0
    }
    pub fn k(&self) -> f64 {
        self.k
    }
}

/// `v` (already read from `key`) must be a finite number > 0.
fn positive(r: &Reader, key: &str, v: f64) -> Result<f64, ConfigError> {
    if !(v.is_finite() && v > 0.0) {
        return Err(r.error(key, format!("{v}: expected a positive number")));
    }
    Ok(v)
}

fn parse(r: &Reader, _cx: &ParseCtx) -> Result<Kind, ConfigError> {
    let goal = r.vec_f64("goal")?;
    let n = goal.len();
    if !(2..=3).contains(&n) {
        return Err(r.error(
            "goal",
            format!("{n} coordinates: the agents are 2-D or 3-D (7.1)"),
        ));
    }
    let mu = r.positive("mu")?;
    // k_i alone: eta_i = mu_bar_i/k_i (Lemma 7.2.1). eta_i alone: k_i =
    // mu_bar_i/eta_i. Both (Section 7.5 prints k = 7 with a measured eta =
    // 0.6): the law damps with k_i, the bounds use eta_i, which must be at
    // least mu_bar_i/k_i for Lemma 7.2.1 to guarantee it.
    let (k, eta) = match (r.opt_f64("k")?, r.opt_f64("eta")?) {
        (Some(k), None) => {
            let k = positive(r, "k", k)?;
            (k, mu / 2.0 / k)
        }
        (None, Some(e)) => {
            let e = positive(r, "eta", e)?;
            (mu / 2.0 / e, e)
        }
        (Some(k), Some(e)) => {
            let (k, e) = (positive(r, "k", k)?, positive(r, "eta", e)?);
            if e < mu / 2.0 / k - 1e-12 {
                return Err(r.error(
                    "eta",
                    format!("{e} m/s is below mu_bar_i/k_i = {} m/s: Lemma 7.2.1 bounds the speed by mu_bar_i/k_i, not by eta_i", mu / 2.0 / k),
                ));
            }
            (k, e)
        }
        (None, None) => return Err(r.error(
            "k",
            "give the damping k_i or the velocity bound eta_i (k_i = mu_i/(2 eta_i), Lemma 7.2.1)",
        )),
    };
    let kp = if r.is_array("kp") {
        let v = r.vec_len("kp", n)?;
        r.positive_entries("kp", &v, "K_p of (7.20) must be positive")?;
        v
    } else {
        vec![r.positive("kp")?; n]
    };
    let radii = if r.opt_bool("from_design")?.unwrap_or(false) {
        if r.has("r") || r.has("r_bar") {
            return Err(r.error(
                "from_design",
                "with from_design = true, r and r_bar come from the design: remove them",
            ));
        }
        let step = r.f64_or("design_step", 0.01)?;
        if !(crate::design::MIN_STEP..=0.1).contains(&step) {
            return Err(r.error(
                "design_step",
                format!("{step}: expected [{}, 0.1]", crate::design::MIN_STEP),
            ));
        }
        Radii::Design { step }
    } else {
        let rr = r.positive("r")?;
        let rb = r.positive("r_bar")?;
        Radii::Given { r: rr, r_bar: rb }
    };
    let spec = AvoidanceSpec {
        mu,
        eta,
        k,
        detection_radius: r.positive("detection_radius")?,
        r_star: r.positive("r_star")?,
        epsilon: r.positive("epsilon")?,
        avoids: r.opt_bool("avoid")?.unwrap_or(true),
        goal,
        kp,
        mass: positive(r, "mass", r.f64_or("mass", 1.0)?)?,
        radii,
        delta: r.opt_non_negative("delta")?,
        certify: parse_certify(r)?,
    };
    Ok(Kind::new(spec))
}

/// One agent of a graph's avoidance team, whatever its law.
#[derive(Debug, Clone)]
pub struct Member {
    /// The controller node.
    pub node: String,
    /// Its plant node (the producer of its `state` input).
    pub plant: String,
    pub dim: usize,
    pub eta: f64,
    pub q0: Vec<f64>,
    pub qd0: Vec<f64>,
    /// Per `others` entry: the member index of the sensed agent.
    pub sources: Vec<usize>,
    /// Δ_i from the routes and loops.
    pub delta_routes: f64,
    /// The Δ_i the law uses (the stated one if any, else the routes').
    pub delta: f64,
    /// Sensing routes whose delay has no bound (a shared network that
    /// gives none, or loses frames), each with why: `delta_routes`
    /// leaves their network out, and the certificate fails
    /// ([`unbounded_conditions`]).
    pub unbounded: Vec<String>,
}

/// A failed condition per member with sensing routes whose delay has no
/// bound (the first one named): Delta_i rests on one (Theorems 7.3.1,
/// 7.3.2 and 8.4.1 take the sensing error as bounded).
pub fn unbounded_conditions(members: &[Member]) -> Vec<Condition> {
    members
        .iter()
        .filter_map(|m| {
            let first = m.unbounded.first()?;
            let more = match m.unbounded.len() - 1 {
                0 => String::new(),
                1 => " (and 1 more sensing route)".into(),
                n => format!(" (and {n} more sensing routes)"),
            };
            Some(Condition {
                name: format!(
                    "Delta_i of {} bounds its sensing error: {first}{more}",
                    m.node
                ),
                lhs: f64::INFINITY,
                rhs: m.delta,
                holds: false,
            })
        })
        .collect()
}

/// The common view of the two avoidance kinds the team needs.
struct View<'a> {
    node: &'a NodeSpec,
    /// The speed bound the Δ_i of the agents sensing this one rest on
    /// (η_i in Chapter 7; the stated `speed_bound` in Chapter 8).
    eta: f64,
    delta: Option<f64>,
}

fn view(n: &NodeSpec) -> Option<View<'_>> {
    n.kind.ask::<TeamMember>().map(|m| View {
        node: n,
        eta: m.eta,
        delta: m.delta,
    })
}

fn timing_of(n: &NodeSpec) -> Option<LoopTiming> {
    n.period().map(|p| LoopTiming {
        period: p,
        phase: n.phase * p,
    })
}

/// Why a team cannot be formed: (node, field, message).
pub type TeamError = (String, String, String);

/// A team error as text (`node.field: message`), for builds and metrics.
pub fn team_error_text((node, field, m): TeamError) -> String {
    format!("{node}.{field}: {m}")
}

/// A team error located in the checked node's table: at the field when it
/// is this node's, else at the table naming the other node.
pub fn locate_team_error(
    me: &NodeSpec,
    table: &Reader,
    (node, field, m): TeamError,
) -> ConfigError {
    if node == me.name {
        table.error(&field, m)
    } else {
        table.error("", format!("{node}.{field}: {m}"))
    }
}

/// How many seconds of reader ticks the age of a held sample is evaluated
/// over: the pattern of source ticks, hold instants and reader ticks
/// repeats with the longest of their periods, which is well under this
/// for every loop and hold rate a graph uses.
const AGE_HORIZON_S: f64 = 2.0;

/// Is `me` the first avoidance agent of the graph? The team is checked
/// once, by it (every member's check used to recompute the whole team:
/// 12 s for 64 agents).
pub fn checks_the_team(me: &NodeSpec, nodes: &[NodeSpec]) -> bool {
    nodes
        .iter()
        .find(|n| view(n).is_some())
        .is_some_and(|n| n.name == me.name)
}

/// The team error of a member whose goal does not have its plant's
/// coordinates.
pub fn goal_mismatch(m: &Member, goal_len: usize) -> TeamError {
    (
        m.node.clone(),
        "goal".into(),
        format!(
            "{goal_len} coordinates, its plant {} has {}",
            m.plant, m.dim
        ),
    )
}

/// The index of node `name` in a team.
pub fn member_index(members: &[Member], name: &str) -> Result<usize, String> {
    members
        .iter()
        .position(|m| m.node == name)
        .ok_or_else(|| format!("{name} is not an avoidance agent of the graph"))
}

/// Every avoidance controller of the graph, in graph order, with its plant,
/// whom it senses and its Δ_i. Errors name the node and what is wrong.
pub fn team(nodes: &[NodeSpec], bounds: &NetBounds) -> Result<Vec<Member>, TeamError> {
    let views: Vec<View> = nodes.iter().filter_map(view).collect();
    let prod = producers(nodes);
    let routes = crate::graph::RouteIndex::of(nodes);
    let state_key = |v: &View| v.node.input_key("state").unwrap_or_default();
    let node_index: BTreeMap<&str, usize> = nodes
        .iter()
        .enumerate()
        .map(|(i, n)| (n.name.as_str(), i))
        .collect();
    let agent_of: BTreeMap<String, usize> = views
        .iter()
        .enumerate()
        .map(|(j, w)| (state_key(w), j))
        .collect();
    // many routes share one configuration (the N (N - 1) sensing routes of
    // a template): the age is evaluated once per distinct case
    let mut ages: Vec<(&Impairments, f64, LoopTiming, LoopTiming, f64)> = Vec::new();
    let mut out = Vec::new();
    for v in &views {
        let name = v.node.name.clone();
        let fail = |field: &str, m: String| (name.clone(), field.to_string(), m);
        let sk = state_key(v);
        let plant_node = prod.get(&sk).map(|p| &nodes[node_index[p.as_str()]]);
        // any plant kind that offers its facts
        let Some((pn, ps)) = plant_node.and_then(|n| n.kind.ask::<PlantFacts>().map(|p| (n, p)))
        else {
            return Err(fail("inputs", format!("`state` ({sk}) must be the state of a plant node, directly (not through a channel)")));
        };
        let me_t = timing_of(v.node).expect("controllers are periodic");
        let own_t = timing_of(pn).expect("plants are periodic");
        let own_age =
            max_age(None, 0.0, own_t, me_t, AGE_HORIZON_S).map_err(|e| fail("inputs", e))?;
        let mut sources = Vec::new();
        let mut unbounded = Vec::new();
        let mut d_routes: f64 = 0.0;
        for (k, key) in v.node.input_list("others").iter().enumerate() {
            let Some(route) = routes.into_key(nodes, key).map(|e| e.route) else {
                return Err(fail(
                    "inputs",
                    format!("`others` entry {k} ({key}) is not the output of a channel route: an agent senses the others through the channel"),
                ));
            };
            let Some(&j) = agent_of.get(&route.from) else {
                return Err(fail(
                    "inputs",
                    format!("`others` entry {k}: route {} -> {key} does not carry another avoidance agent's state", route.from),
                ));
            };
            if views[j].node.name == name {
                return Err(fail(
                    "inputs",
                    format!("`others` entry {k} ({key}) is the agent itself"),
                ));
            }
            let src_plant = timing_of(&nodes[node_index[prod[&route.from].as_str()]])
                .expect("a state key's producer is a periodic plant");
            let imp: &Impairments = &route.imp;
            // a shared network adds its worst case, where it has one; a
            // network that loses frames leaves the held sample unbounded
            // (a failed condition of the certificate: the graph still
            // runs under `certify = "warn"`, with Delta_i from the rest)
            let net = match bounds.extra(route) {
                Ok(d) => d,
                Err(e) => {
                    unbounded.push(e);
                    0.0
                }
            };
            if let Some(b) = bounds.get(key).filter(|b| b.loses) {
                unbounded.push(format!("route {} -> {key} crosses network {}, which loses frames (loss > 0): the age of the held sample has no bound", route.from, b.network));
            }
            let known = ages
                .iter()
                .find(|(i, n, s, r, _)| **i == *imp && *n == net && *s == src_plant && *r == me_t)
                .map(|a| a.4);
            let age = match known {
                Some(a) => a,
                None => {
                    let a =
                        max_age(Some(imp), net, src_plant, me_t, AGE_HORIZON_S).map_err(|e| {
                            fail("inputs", format!("route {} -> {key}: {e}", route.from))
                        })?;
                    ages.push((imp, net, src_plant, me_t, a));
                    a
                }
            };
            let d = views[j].eta * age + payload_bound(imp, "q", ps.dof);
            d_routes = d_routes.max(d);
            sources.push(j);
        }
        if sources.is_empty() {
            return Err(fail("inputs", "`others` lists no agent to avoid".into()));
        }
        let delta_routes = d_routes + v.eta * own_age;
        if let Some(d) = v.delta {
            if d < delta_routes - 1e-12 {
                return Err(fail(
                    "delta",
                    format!("Delta_i = {d} m is below what this agent's sensing can err by: {delta_routes:.6} m (delays, hold, noise, quantization and sampling of its routes, times the velocity bounds)"),
                ));
            }
        }
        out.push(Member {
            node: name,
            plant: pn.name.clone(),
            dim: ps.dof,
            eta: v.eta,
            q0: ps.q0,
            qd0: ps.qd0,
            sources,
            delta_routes,
            delta: v.delta.unwrap_or(delta_routes),
            unbounded,
        });
    }
    Ok(out)
}

/// The Chapter 7 team: the members running `avoidance`, the theorem's mode,
/// the design (or the given radii) and the certificate.
#[derive(Debug, Clone)]
pub struct Team7 {
    pub members: Vec<Member>,
    pub specs: Vec<AvoidanceSpec>,
    pub mode: Mode,
    pub r: f64,
    /// Per member: r̄_i (NaN for agents that do not avoid).
    pub r_bar: Vec<f64>,
    pub design: Option<Design7>,
    pub conditions: Vec<Condition>,
}

impl Team7 {
    pub fn agents7(&self) -> Vec<Agent7> {
        self.members
            .iter()
            .zip(&self.specs)
            .map(|(m, s)| Agent7 {
                name: m.node.clone(),
                mu: s.mu,
                eta: s.eta,
                big_r: s.detection_radius,
                delta: m.delta,
                avoids: s.avoids,
                k: Some(s.k),
            })
            .collect()
    }
    pub fn certify(&self) -> Certify {
        if self.specs.iter().any(|s| s.certify == Certify::Refuse) {
            Certify::Refuse
        } else {
            Certify::Warn
        }
    }
}

/// Build the Chapter 7 team of a graph: (node, field, message) on error.
pub fn team7(nodes: &[NodeSpec], bounds: &NetBounds) -> Result<Team7, TeamError> {
    let members = team(nodes, bounds)?;
    let mut specs: Vec<AvoidanceSpec> = Vec::new();
    for m in &members {
        match nodes
            .iter()
            .find(|n| n.name == m.node)
            .and_then(|n| n.kind.get::<AvoidanceSpec>())
        {
            Some(s) => specs.push(s.clone()),
            None => {
                return Err((
                    m.node.clone(),
                    "law".into(),
                    "a graph mixes the laws of Chapter 7 (avoidance) and Chapter 8 (avoidance-n): use one".into(),
                ))
            }
        }
    }
    let first = specs[0].clone();
    for (m, s) in members.iter().zip(&specs) {
        let err = |f: &str, what: &str| {
            (
                m.node.clone(),
                f.to_string(),
                format!(
                    "{what} differs from {}'s: one value for the whole team",
                    members[0].node
                ),
            )
        };
        if s.epsilon != first.epsilon {
            return Err(err("epsilon", "epsilon"));
        }
        if s.r_star != first.r_star {
            return Err(err("r_star", "r_star"));
        }
        if std::mem::discriminant(&s.radii) != std::mem::discriminant(&first.radii) {
            return Err(err("from_design", "from_design"));
        }
        if let (Radii::Given { r, .. }, Radii::Given { r: r0, .. }) = (&s.radii, &first.radii) {
            if r != r0 {
                return Err(err("r", "the avoidance radius r"));
            }
        }
        if m.dim != members[0].dim || s.goal.len() != m.dim {
            return Err(goal_mismatch(m, s.goal.len()));
        }
    }
    let mode = if specs.iter().all(|s| s.avoids) {
        Mode::Cooperative
    } else {
        Mode::Noncooperative
    };
    let mut t = Team7 {
        members,
        specs,
        mode,
        r: f64::NAN,
        r_bar: Vec::new(),
        design: None,
        conditions: Vec::new(),
    };
    let agents = t.agents7();
    let (r, r_bar, design) = match first.radii {
        Radii::Design { step } => {
            let d = design7(mode, &agents, first.r_star, first.epsilon, step)
                .map_err(|e| (t.members[0].node.clone(), "from_design".to_string(), e))?;
            let rb: Vec<f64> = agents
                .iter()
                .map(|a| {
                    d.agents
                        .iter()
                        .find(|x| x.name == a.name)
                        .map_or(f64::NAN, |x| x.r_bar)
                })
                .collect();
            (d.r, rb, Some(d))
        }
        Radii::Given { r, .. } => (
            r,
            t.specs
                .iter()
                .map(|s| match (s.avoids, &s.radii) {
                    (true, Radii::Given { r_bar, .. }) => *r_bar,
                    _ => f64::NAN,
                })
                .collect(),
            None,
        ),
    };
    let pairs: Vec<(usize, f64)> = r_bar
        .iter()
        .enumerate()
        .filter(|(i, _)| mode == Mode::Cooperative || t.specs[*i].avoids)
        .map(|(i, rb)| (i, *rb))
        .collect();
    let mut conditions = certify7(mode, &agents, first.r_star, r, first.epsilon, &pairs);
    conditions.extend(unbounded_conditions(&t.members));
    // the initial conditions: q(0) outside W_i and Ω, speeds within η_i
    for (i, m) in t.members.iter().enumerate() {
        conditions.push(Condition {
            name: format!(
                "initial speed of {}: ||qd_i(0)|| <= eta_i (Lemma 7.2.1)",
                m.node
            ),
            lhs: norm(&m.qd0),
            rhs: m.eta,
            holds: norm(&m.qd0) <= m.eta,
        });
        if r_bar[i].is_nan() {
            continue;
        }
        for (j, o) in t.members.iter().enumerate() {
            if j != i {
                let d = norm(&diff(&m.q0, &o.q0));
                conditions.push(Condition {
                    name: format!("initial distance {} - {}: ||q_i(0) - q_j(0)|| > r_bar_i (q(0) outside W_i and Omega)", m.node, o.node),
                    lhs: d,
                    rhs: r_bar[i],
                    holds: d > r_bar[i],
                });
            }
        }
    }
    t.r = r;
    t.r_bar = r_bar;
    t.design = design;
    t.conditions = conditions;
    Ok(t)
}

impl KindSpec for AvoidanceSpec {
    fn entry(&self) -> &'static KindEntry {
        &ENTRY
    }
    fn output_message(&self, port: &str) -> Option<crate::msg::MessageDecl> {
        agent_message(port)
    }
    fn offer(&self, what: std::any::TypeId) -> Option<Box<dyn Any>> {
        super::offer_one(what, || TeamMember {
            eta: self.eta,
            delta: self.delta,
            chapter: 7,
        })
    }
    fn outputs(&self, node: &str) -> Vec<(String, String)> {
        super::own_ports(node, &["force", "monitor"])
    }
    fn input_ports(&self) -> Vec<PortDecl> {
        vec![PortDecl::one("state"), PortDecl::many("others")]
    }
    /// The team, its Δ_i, its design and the theorem's conditions: a failed
    /// condition refuses the graph (unless `certify = "warn"`), naming it.
    fn check(&self, me: &NodeSpec, cx: &CheckCtx) -> Result<(), ConfigError> {
        if !checks_the_team(me, cx.nodes) {
            return Ok(());
        }
        let t = team7(cx.nodes, cx.bounds).map_err(|e| locate_team_error(me, cx.table, e))?;
        let refuse = t.certify() == Certify::Refuse;
        refuse_failed(&t.conditions, refuse, cx.table)?;
        // the crowd bound of Chapter 7's proofs: two agents
        let n = t.members.len();
        if refuse && n > 2 {
            return Err(cx.table.error(
                "certify",
                format!(
                    "{n} agents are above the crowd bound of Chapter 7's law, N <= 2: Theorems 7.3.1-7.3.2 prove two agents, and the N-agent form of Section 7.4.2 reduces to them only while at most one other agent is inside an agent's detection region (nothing proves more); Chapter 8's law (law = \"avoidance-n\", Theorem 8.4.1) has an N-agent proof. Set certify = \"warn\" to run anyway"
                ),
            ));
        }
        Ok(())
    }
    fn build(&self, me: &NodeSpec, g: &Graph) -> Result<Box<dyn NodeLogic>, String> {
        let t = team7(&g.nodes, g.net_bounds()).map_err(team_error_text)?;
        let i = member_index(&t.members, &me.name)?;
        let m = &t.members[i];
        let params = Avoidance7 {
            r: t.r,
            big_r: self.detection_radius,
            h: t.r_bar[i] + m.delta,
            mu_bar: self.mu_bar(),
        };
        Ok(Box::new(AvoidanceLogic {
            timing: LoopTiming::of(me),
            spec: self.clone(),
            params: if self.avoids { Some(params) } else { None },
            radii: vec![
                t.r,
                if self.avoids { t.r_bar[i] } else { 0.0 },
                self.detection_radius,
            ],
            sensing: Sensing::new(self.goal.len(), m.sources.len()),
            saturated: 0,
        }))
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
}

/// Input 0 = own state, 1.. = the sensed agents. Output 0 = force, 1 = monitor.
pub struct AvoidanceLogic {
    timing: LoopTiming,
    spec: AvoidanceSpec,
    /// None: the agent does not avoid (u^a = 0).
    params: Option<Avoidance7>,
    /// [r, r̄_i, R_i] for the monitor.
    radii: Vec<f64>,
    sensing: Sensing,
    /// Ticks whose input had to be clipped to μ_i (the law keeps within
    /// it when ‖q̇‖ <= η_i; counted, not expected).
    saturated: u64,
}

/// What an avoidance controller has heard (both laws): its own state on
/// input 0 and, on inputs 1.., where it last sensed each other agent.
pub struct Sensing {
    n: usize,
    pub own: Option<(Vec<f64>, Vec<f64>)>,
    others: Vec<Option<Vec<f64>>>,
}

impl Sensing {
    pub fn new(n: usize, others: usize) -> Self {
        Self {
            n,
            own: None,
            others: vec![None; others],
        }
    }
    pub fn on_message(&mut self, input: usize, env: &Envelope) -> Result<(), String> {
        let n = self.n;
        let (q, qd) = match &env.body {
            Body::State { q, qd, .. } if q.len() == n && qd.len() == n => (q, qd),
            b => {
                return Err(format!(
                    "expected a {n}-D state on input {input}, got {}",
                    b.kind()
                ))
            }
        };
        if input == 0 {
            self.own = Some((q.clone(), qd.clone()));
        } else if let Some(slot) = self.others.get_mut(input - 1) {
            *slot = Some(q.clone());
        } else {
            return Err(format!("no input {input}"));
        }
        Ok(())
    }
    /// The sensed positions heard so far.
    pub fn sensed(&self) -> Vec<&[f64]> {
        self.others.iter().flatten().map(|v| v.as_slice()).collect()
    }
    /// Every other agent heard from (the monitor waits for it).
    pub fn complete(&self) -> bool {
        self.others.iter().all(Option::is_some)
    }
}

/// A team's failed conditions refuse the graph unless every member says
/// `certify = "warn"` (reported on the checking member's table).
pub fn refuse_failed(
    conditions: &[Condition],
    refuse: bool,
    table: &Reader,
) -> Result<(), ConfigError> {
    let failed: Vec<String> = conditions
        .iter()
        .filter(|c| !c.holds)
        .map(|c| format!("{} (lhs {:.6}, rhs {:.6})", c.name, c.lhs, c.rhs))
        .collect();
    if refuse && !failed.is_empty() {
        return Err(table.error(
            "certify",
            format!(
                "the avoidance parameters fail: {}; fix them, use from_design = true, or set certify = \"warn\" to run anyway",
                failed.join("; ")
            ),
        ));
    }
    Ok(())
}

impl NodeLogic for AvoidanceLogic {
    fn timing(&self) -> Option<LoopTiming> {
        Some(self.timing)
    }
    /// Safe action of an avoidance agent: with its own state stale it
    /// commands zero input (as before its first sample); a stale other
    /// agent keeps its last sensed position (the run is degraded: the
    /// certificate's sensing bound no longer holds for it).
    fn on_stale(&mut self, input: usize, stale: bool) {
        if stale && input == 0 {
            self.sensing.own = None;
        }
    }
    fn on_message(&mut self, _now: f64, input: usize, env: &Envelope) -> Result<(), String> {
        self.sensing.on_message(input, env)
    }
    fn on_tick(&mut self, _now: f64, out: &mut Vec<Emit>) {
        let n = self.spec.goal.len();
        let Some((q, qd)) = &self.sensing.own else {
            out.push(Emit::Body {
                port: 0,
                body: Body::Torque { tau: vec![0.0; n] },
            });
            return;
        };
        let mb = self.spec.mu_bar();
        let sensed = self.sensing.sensed();
        let u_a = match &self.params {
            Some(p) => p.sum(q, &sensed),
            None => vec![0.0; n],
        };
        let u_o = objective7(&self.spec.kp, &self.spec.goal, q, mb);
        let u_raw = control7(&u_o, &u_a, qd, mb, self.spec.k());
        let u = saturate(&u_raw, self.spec.mu);
        if u != u_raw {
            self.saturated += 1;
        }
        out.push(Emit::Body {
            port: 0,
            body: Body::Torque {
                tau: u.iter().map(|x| self.spec.mass * x).collect(),
            },
        });
        // the monitor once every other agent has been sensed
        if self.sensing.complete() {
            out.push(Emit::Body {
                port: 1,
                body: Body::AvoidanceMonitor {
                    u,
                    u_o,
                    u_a,
                    own: q.clone(),
                    sensed: sensed.iter().flat_map(|v| v.iter().copied()).collect(),
                    radii: self.radii.clone(),
                    goal_error: vec![norm(&diff(q, &self.spec.goal))],
                },
            });
        }
    }
    fn report(&self) -> Value {
        json!({ "saturated_ticks": self.saturated })
    }
}

/// The Chapter 7 team's law, radii, design and certificate as JSON (see
/// `avoidance_distances::team_summary`, which picks the chapter).
pub fn team_summary7(nodes: &[NodeSpec], bounds: &NetBounds) -> Result<Value, String> {
    let t = team7(nodes, bounds).map_err(team_error_text)?;
    let agents: Vec<Value> = t
        .members
        .iter()
        .zip(&t.specs)
        .zip(&t.r_bar)
        .map(|((m, s), rb)| {
            json!({
                "agent": m.node, "mu": s.mu, "mu_bar": s.mu_bar(), "eta": s.eta, "k": s.k(),
                "detection_radius": s.detection_radius, "delta": m.delta, "avoids": s.avoids,
                "r_bar": if rb.is_nan() { Value::Null } else { json!(rb) },
                "theta": if rb.is_nan() { Value::Null } else { json!(rb / (t.r + s.epsilon) - 1.0) },
                "h": if rb.is_nan() { Value::Null } else { json!(rb + m.delta) },
                "goal": s.goal,
            })
        })
        .collect();
    Ok(json!({
        "law": "avoidance",
        "chapter": 7,
        "mode": t.mode,
        "r": t.r,
        "epsilon": t.specs[0].epsilon,
        "r_star": t.specs[0].r_star,
        "agents": agents,
        "parameters": {
            "r": t.r,
            "epsilon": t.specs[0].epsilon,
            "r_plus_epsilon": t.r + t.specs[0].epsilon,
            "from_design": t.design.is_some(),
            "design": t.design,
        },
        "conditions": t.conditions,
        "crowd_bound": crowd7(&t),
    }))
}

/// The crowd bound of a Chapter 7 team. Theorem 7.3.2 (7.3.1) proves two
/// agents; the N-agent form of Section 7.4.2 reduces to (7.6) while at
/// most one other agent is inside an agent's detection region, and has no
/// proof beyond that. What the N-agent theorem of Chapter 8 would allow
/// at this team's sensing (its R and Δ, r*), with ε -> 1 and objectives,
/// speeds and masses too small to matter (conditions i-ii alone), says
/// how far the sensing itself lets a crowd grow.
fn crowd7(t: &Team7) -> Value {
    let big_r = t
        .specs
        .iter()
        .map(|s| s.detection_radius)
        .fold(f64::INFINITY, f64::min);
    let delta = t.members.iter().map(|m| m.delta).fold(0.0, f64::max);
    let dim = t.members.first().map_or(2, |m| m.dim);
    let faint = crate::design::Agent8 {
        name: "agent".into(),
        mu: 1e300,
        beta: 0.0,
        alpha: 1e-300,
        lambda_bar: 0.0,
        eta: 0.0,
    };
    let c = crate::design::crowd_bound8(
        &[faint],
        dim,
        1.0 - 1e-9,
        delta,
        big_r,
        None,
        t.specs[0].r_star,
    );
    json!({
        "theorem": "7.3.2 (two agents; Section 7.4.2 reduces to it with one other agent in a detection region at once)",
        "largest_n": 2,
        "n": t.members.len(),
        "above": t.members.len() > 2,
        "theorem_8_4_1_at_this_sensing": {
            "largest_n": c.largest_n,
            "binding": c.binding,
            "detection_radius": big_r,
            "delta": delta,
        },
    })
}
