//! Kind `avoidance-n` (`kind = "controller"`, `law = "avoidance-n"`): one
//! agent of Chapter 8's N-agent collision avoidance, the input (8.2) =
//! objective (8.3)/(8.17) + avoidance (8.4) with the bounded avoidance
//! function (8.8)-(8.9) and the gains μ̄_i (8.5), γ_i (8.6).
//!
//! Same wiring as `avoidance` (Chapter 7): inputs `state` (own plant,
//! direct) and `others` (each other agent through this agent's own channel
//! route); outputs `force` and `monitor`. Δ = max_i Δ_i, each computed from
//! the routes and loops as in `avoidance`. r and h are given or designed
//! (`from_design = true`: Theorem 8.4.1's synthesis as Table 8.1 does it),
//! and the graph is refused unless Theorem 8.4.1 (Corollary 8.4.1 when
//! ε = 0) holds, with `certify = "warn"` to run anyway.

use crate::config::{ConfigError, Reader};
use crate::design::{certify8, crowd_bound8, design8, Agent8, Condition, CrowdBound, Design8};
use crate::graph::net_bounds::NetBounds;
use crate::graph::{Graph, NodeSpec};
use crate::kinds::avoidance::{
    checks_the_team, locate_team_error, member_index, parse_certify, refuse_failed, team,
    team_error_text, Certify, Member, Sensing, TeamError, TeamMember,
};
use crate::kinds::plant::PlantFacts;
use crate::kinds::{from_json, CheckCtx, Kind, KindEntry, KindSpec, ParseCtx, PortDecl, Select};
use crate::laws::avoidance::{saturate, Avoidance8, Law8, Objective8};
use crate::metrics::{diff, norm};
use crate::msg::{Body, Envelope};
use crate::node::{Emit, LoopTiming, NodeLogic};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use std::any::Any;

pub static ENTRY: KindEntry = KindEntry {
    name: "avoidance-n",
    kind: "controller",
    select: Some(Select {
        field: "law",
        value: "avoidance-n",
        default: false,
    }),
    binary: "controller-node",
    periodic: true,
    parse,
    from_json: from_json::<AvoidanceNSpec>,
    doc: "N-agent bounded collision avoidance with a Lipschitz avoidance function (Chapter 8)",
};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Radii8 {
    /// r and h given in the graph.
    Given { r: f64, h: f64 },
    /// From Theorem 8.4.1's synthesis (L̄ = ε/((N-1)Δ), smallest r, largest h).
    Design,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AvoidanceNSpec {
    pub mu: f64,
    /// η_i: the bound on the initial speed (Theorem 8.4.1).
    pub eta: f64,
    /// The speed the agent is assumed never to exceed (m/s), for Δ: the
    /// theorem bounds only the initial speed, and its energy argument
    /// bounds the speed only loosely (√(2 μ̄_i V(0)/λ_min)), so the bound
    /// Δ rests on is an assumption of the graph, checked by the run
    /// (`max_speed` and the realized sensing error in the metrics).
    pub speed_bound: f64,
    /// R: the detection radius (one for the team, R = min_i R_i).
    pub detection_radius: f64,
    pub r_star: f64,
    /// ε of (8.5)-(8.6), in [0, 1).
    pub epsilon: f64,
    pub goal: Vec<f64>,
    /// The objective function (8.16): α_i, σ_i, δ_i (`power`).
    pub alpha: f64,
    pub sigma: f64,
    pub power: f64,
    pub radii: Radii8,
    pub delta: Option<f64>,
    pub certify: Certify,
}

impl AvoidanceNSpec {
    pub fn objective(&self) -> Objective8 {
        Objective8 {
            alpha: self.alpha,
            sigma: self.sigma,
            delta: self.power,
        }
    }
}

fn parse(r: &Reader, _cx: &ParseCtx) -> Result<Kind, ConfigError> {
    let goal = r.vec_f64("goal")?;
    if !(2..=3).contains(&goal.len()) {
        return Err(r.error(
            "goal",
            format!("{} coordinates: the agents are 2-D or 3-D", goal.len()),
        ));
    }
    let epsilon = r.f64("epsilon")?;
    if !(0.0..1.0).contains(&epsilon) {
        return Err(r.error(
            "epsilon",
            format!("{epsilon}: (8.5)-(8.7) take epsilon in [0, 1)"),
        ));
    }
    let power = r.positive("power")?;
    if power < 1.0 {
        return Err(r.error(
            "power",
            format!("{power}: (8.16) needs delta_i >= 1 for a bounded slope at the goal"),
        ));
    }
    let radii = if r.opt_bool("from_design")?.unwrap_or(false) {
        if r.has("r") || r.has("h") {
            return Err(r.error(
                "from_design",
                "with from_design = true, r and h come from the design: remove them",
            ));
        }
        Radii8::Design
    } else {
        Radii8::Given {
            r: r.positive("r")?,
            h: r.positive("h")?,
        }
    };
    Ok(Kind::new(AvoidanceNSpec {
        mu: r.positive("mu")?,
        eta: r.positive("eta")?,
        speed_bound: r.positive("speed_bound")?,
        detection_radius: r.positive("detection_radius")?,
        r_star: r.positive("r_star")?,
        epsilon,
        goal,
        alpha: r.positive("alpha")?,
        sigma: r.positive("sigma")?,
        power,
        radii,
        delta: r.opt_non_negative("delta")?,
        certify: parse_certify(r)?,
    }))
}

/// The Chapter 8 team: members, their specs, the design and the conditions.
#[derive(Debug, Clone)]
pub struct Team8 {
    pub members: Vec<Member>,
    pub specs: Vec<AvoidanceNSpec>,
    pub agents: Vec<Agent8>,
    pub design: Design8,
    pub from_design: bool,
    pub conditions: Vec<Condition>,
}

impl Team8 {
    /// The largest team these agents' parameters allow (Theorem 8.4.1),
    /// searched when asked for (the summary, `lagnet design`, a refusal),
    /// not by every member's check and build.
    pub fn crowd(&self) -> CrowdBound {
        let d = &self.design;
        crowd_bound8(
            &self.agents,
            self.members[0].dim,
            d.epsilon,
            d.delta,
            d.big_r,
            (!self.from_design).then_some((d.r, d.h)),
            self.specs[0].r_star,
        )
    }
}

/// The largest and smallest eigenvalues of M(q0) of a plant (λ̄_i of
/// Theorem 8.4.1, and the λ_min_i that turns energy into a speed bound).
fn eigen_range(p: &PlantFacts) -> Result<(f64, f64), String> {
    p.inertia_eigen_range()
}

pub fn team8(nodes: &[NodeSpec], bounds: &NetBounds) -> Result<Team8, TeamError> {
    let members = team(nodes, bounds)?;
    let mut specs = Vec::new();
    for m in &members {
        let s = nodes
            .iter()
            .find(|n| n.name == m.node)
            .and_then(|n| n.kind.get::<AvoidanceNSpec>())
            .cloned()
            .ok_or_else(|| (m.node.clone(), "law".to_string(), "a graph mixes the laws of Chapter 7 (avoidance) and Chapter 8 (avoidance-n): use one".to_string()))?;
        specs.push(s);
    }
    let first = specs[0].clone();
    for (m, s) in members.iter().zip(&specs) {
        let err = |f: &str| {
            (
                m.node.clone(),
                f.to_string(),
                format!(
                    "{f} differs from {}'s: Theorem 8.4.1 takes one value for the team",
                    members[0].node
                ),
            )
        };
        if s.epsilon != first.epsilon {
            return Err(err("epsilon"));
        }
        if s.detection_radius != first.detection_radius {
            return Err(err("detection_radius"));
        }
        if s.r_star != first.r_star {
            return Err(err("r_star"));
        }
        if s.radii != first.radii {
            return Err(err("r"));
        }
        if s.goal.len() != m.dim {
            return Err(crate::kinds::avoidance::goal_mismatch(m, s.goal.len()));
        }
    }
    let mut agents = Vec::new();
    let mut lambda_min = Vec::new();
    let mut speed_limits = Vec::new();
    for (m, s) in members.iter().zip(&specs) {
        let p = nodes
            .iter()
            .find(|n| n.name == m.plant)
            .and_then(|n| n.kind.ask::<PlantFacts>())
            .expect("a member's plant");
        let (hi, lo) = eigen_range(&p).map_err(|e| (m.plant.clone(), "model".to_string(), e))?;
        lambda_min.push(lo);
        speed_limits.push(p.speed_limit);
        agents.push(Agent8 {
            name: m.node.clone(),
            mu: s.mu,
            beta: s.objective().beta(),
            alpha: s.alpha,
            lambda_bar: hi,
            eta: s.eta,
        });
    }
    let delta = members.iter().map(|m| m.delta).fold(0.0, f64::max);
    let dim = members[0].dim;
    let (r_h, from_design) = match first.radii {
        Radii8::Given { r, h } => (Some((r, h)), false),
        Radii8::Design => (None, true),
    };
    let design = design8(
        &agents,
        dim,
        first.epsilon,
        delta,
        first.detection_radius,
        r_h,
    )
    .map_err(|e| (members[0].node.clone(), "from_design".to_string(), e))?;
    let mut conditions = certify8(&agents, &design, dim, first.r_star);
    conditions.extend(super::unbounded_conditions(&members));
    // Δ rests on the speed bounds; the theorem bounds the speeds only
    // through its energy, V(t) <= V(0) of (8.13), so ½ λ_min_i ‖q̇_i‖²/μ̄_i
    // <= V(0): the stated speed_bound_i must be at least √(2 μ̄_i V(0)/λ_min_i).
    let av = Avoidance8 {
        h: design.h,
        r_delta: design.r_delta,
    };
    let mut v0 = 0.0;
    for (i, (m, s)) in members.iter().zip(&specs).enumerate() {
        let d_goal = norm(&diff(&m.q0, &s.goal));
        v0 += s.objective().value(d_goal);
        v0 += agents[i].lambda_bar * norm(&m.qd0).powi(2) / (2.0 * design.agents[i].mu_bar);
        for (j, o) in members.iter().enumerate() {
            if j != i {
                let d = norm(&diff(&m.q0, &o.q0));
                v0 += 0.5 * av.value(d);
            }
        }
    }
    for (i, (m, s)) in members.iter().zip(&specs).enumerate() {
        // a plant that keeps its own speed limit (its actuators') bounds
        // the speed whatever the energy: Δ may rest on that
        if let Some(limit) = speed_limits[i] {
            conditions.push(Condition {
                name: format!(
                    "speed bound of {} (Delta rests on it) >= the speed limit its plant {} keeps",
                    m.node, m.plant
                ),
                lhs: s.speed_bound,
                rhs: limit,
                holds: s.speed_bound >= limit,
            });
            continue;
        }
        let bound = (2.0 * design.agents[i].mu_bar * v0 / lambda_min[i]).sqrt();
        conditions.push(Condition {
            name: format!(
                "speed bound of {} (Delta rests on it) >= sqrt(2 mu_bar_i V(0)/lambda_min_i), V(t) <= V(0) of (8.13), V(0) = {v0:.4}",
                m.node
            ),
            lhs: s.speed_bound,
            rhs: bound,
            holds: s.speed_bound >= bound,
        });
    }
    for (i, (m, s)) in members.iter().zip(&specs).enumerate() {
        conditions.push(Condition {
            name: format!("initial speed of {}: ||qd_i(0)|| <= eta_i", m.node),
            lhs: norm(&m.qd0),
            rhs: s.eta,
            holds: norm(&m.qd0) <= s.eta + 1e-9,
        });
        for o in &members[i + 1..] {
            let d = norm(&diff(&m.q0, &o.q0));
            conditions.push(Condition {
                name: format!(
                    "initial distance {} - {}: ||q_i(0) - q_j(0)|| >= R",
                    m.node, o.node
                ),
                lhs: d,
                rhs: first.detection_radius,
                holds: d >= first.detection_radius,
            });
        }
    }
    Ok(Team8 {
        members,
        specs,
        agents,
        design,
        from_design,
        conditions,
    })
}

/// The Chapter 8 team as JSON (see `avoidance_distances::team_summary`).
pub fn team_summary8(nodes: &[NodeSpec], bounds: &NetBounds) -> Result<Value, String> {
    let t = team8(nodes, bounds).map_err(team_error_text)?;
    let d = &t.design;
    let agents: Vec<Value> = t
        .members
        .iter()
        .zip(&t.specs)
        .zip(&d.agents)
        .zip(&t.agents)
        .map(|(((m, s), p), a)| {
            json!({
                "agent": m.node, "mu": s.mu, "eta": s.eta, "beta": p.beta, "mu_bar": p.mu_bar,
                "gamma": p.gamma, "lambda_bar": a.lambda_bar, "alpha": s.alpha,
                "delta": m.delta, "r_bar": d.h - d.delta, "goal": s.goal,
            })
        })
        .collect();
    Ok(json!({
        "law": "avoidance-n",
        "chapter": 8,
        "r": d.r,
        "agents": agents,
        "parameters": {
            "r": d.r, "h": d.h, "L": d.l, "epsilon": d.epsilon, "delta": d.delta,
            "R": d.big_r, "R_delta": d.r_delta, "h_low": d.h_low, "h_high": d.h_high,
            "from_design": t.from_design,
        },
        "conditions": t.conditions,
        "crowd_bound": crowd_json(&t.crowd(), t.members.len()),
    }))
}

/// A crowd bound as the summary and `lagnet design` show it, with the
/// team's own size against it.
pub fn crowd_json(c: &CrowdBound, n: usize) -> Value {
    json!({
        "theorem": "8.4.1",
        "largest_n": c.largest_n,
        "capped_at": c.capped.then_some(crate::design::CROWD_CAP),
        "binding": c.binding,
        "n": n,
        "above": c.largest_n.is_none_or(|m| n > m),
    })
}

/// What a refusal adds when the team is larger than its crowd bound.
pub fn crowd_text(c: &CrowdBound, n: usize) -> Option<String> {
    match c.largest_n {
        Some(m) if n <= m => None,
        Some(m) => Some(format!(
            "{n} agents are above Theorem 8.4.1's crowd bound for these parameters, N <= {m} ({} binds at N = {})",
            c.binding.join("; "),
            m + 1
        )),
        None => Some(format!(
            "no team of these parameters meets Theorem 8.4.1, not even N = 2 ({})",
            c.binding.join("; ")
        )),
    }
}

impl KindSpec for AvoidanceNSpec {
    fn entry(&self) -> &'static KindEntry {
        &ENTRY
    }
    fn output_message(&self, port: &str) -> Option<crate::msg::MessageDecl> {
        crate::kinds::avoidance::agent_message(port)
    }
    fn offer(&self, what: std::any::TypeId) -> Option<Box<dyn Any>> {
        crate::kinds::offer_one(what, || TeamMember {
            eta: self.speed_bound,
            delta: self.delta,
            chapter: 8,
        })
    }
    fn outputs(&self, node: &str) -> Vec<(String, String)> {
        crate::kinds::own_ports(node, &["force", "monitor"])
    }
    fn input_ports(&self) -> Vec<PortDecl> {
        vec![PortDecl::one("state"), PortDecl::many("others")]
    }
    fn check(&self, me: &NodeSpec, cx: &CheckCtx) -> Result<(), ConfigError> {
        if !checks_the_team(me, cx.nodes) {
            return Ok(());
        }
        let t = team8(cx.nodes, cx.bounds).map_err(|e| locate_team_error(me, cx.table, e))?;
        let refuse = t.specs.iter().any(|s| s.certify == Certify::Refuse);
        refuse_failed(&t.conditions, refuse, cx.table).map_err(|mut e| {
            if let Some(c) = crowd_text(&t.crowd(), t.members.len()) {
                e.message = format!("{c}. {}", e.message);
            }
            e
        })
    }
    fn build(&self, me: &NodeSpec, g: &Graph) -> Result<Box<dyn NodeLogic>, String> {
        let t = team8(&g.nodes, g.net_bounds()).map_err(team_error_text)?;
        let i = member_index(&t.members, &me.name)?;
        let d = &t.design;
        let p = &d.agents[i];
        let law = Law8 {
            avoid: Avoidance8 {
                h: d.h,
                r_delta: d.r_delta,
            },
            objective: self.objective(),
            mu_bar: p.mu_bar,
            gamma: p.gamma,
            agents: t.members.len(),
            big_r: d.big_r,
        };
        Ok(Box::new(AvoidanceNLogic {
            timing: LoopTiming::of(me),
            law,
            goal: self.goal.clone(),
            mu: self.mu,
            radii: vec![d.r, d.h - d.delta, d.big_r],
            sensing: Sensing::new(self.goal.len(), t.members[i].sources.len()),
            saturated: 0,
        }))
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
}

pub struct AvoidanceNLogic {
    timing: LoopTiming,
    law: Law8,
    goal: Vec<f64>,
    mu: f64,
    /// [r, r̄ = h - Δ, R] for the monitor.
    radii: Vec<f64>,
    sensing: Sensing,
    saturated: u64,
}

impl NodeLogic for AvoidanceNLogic {
    fn timing(&self) -> Option<LoopTiming> {
        Some(self.timing)
    }
    /// As the Chapter 7 agent: zero input while its own state is stale.
    fn on_stale(&mut self, input: usize, stale: bool) {
        if stale && input == 0 {
            self.sensing.own = None;
        }
    }
    fn on_message(&mut self, _now: f64, input: usize, env: &Envelope) -> Result<(), String> {
        self.sensing.on_message(input, env)
    }
    /// (8.2): u = u^o + u^a, the force itself (the Lagrangian plant (8.1)
    /// takes u as its generalized force).
    fn on_tick(&mut self, _now: f64, out: &mut Vec<Emit>) {
        let n = self.goal.len();
        let Some((q, qd)) = &self.sensing.own else {
            out.push(Emit::Body {
                port: 0,
                body: Body::Torque { tau: vec![0.0; n] },
            });
            return;
        };
        let sensed = self.sensing.sensed();
        let u_o = self.law.objective(q, &self.goal);
        let u_a = self.law.avoidance(q, qd, &sensed);
        let raw: Vec<f64> = u_o.iter().zip(&u_a).map(|(a, b)| a + b).collect();
        let u = saturate(&raw, self.mu);
        if u != raw {
            self.saturated += 1;
        }
        out.push(Emit::Body {
            port: 0,
            body: Body::Torque { tau: u.clone() },
        });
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
                    goal_error: vec![norm(&diff(q, &self.goal))],
                },
            });
        }
    }
    fn report(&self) -> Value {
        json!({ "saturated_ticks": self.saturated })
    }
}
