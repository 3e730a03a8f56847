//! Kind `formation-mrrc` (`kind = "controller"`, `law = "formation-mrrc"`):
//! the centralized multi-agent MRRC of Chapter 4 (Fig. 4.2), one reference
//! model and one scattering block per agent (`laws/formation.rs`).
//!
//! Inputs: `reference` (q_d) and `states` (one key per agent, in the order
//! of `agents`, each the agent's state through its own channel route).
//! Outputs: `wave_<agent>` (w_m_i with b_i and the measured q echoed for
//! (4.30)) and `monitor`. Cross-checks: every agent is a plant with as many
//! coordinates, its state input comes from it, b_i < ρ_i (Theorem 4.3.1),
//! and the offsets satisfy (4.3). q_md_i(0) = q_i(0) - γ_i (Corollary
//! 4.3.1) from the agents' q0. Owns the formation metrics.

pub mod errors;

use super::plant::{PlantFacts, ReturnVelocity};
use super::reference::check_reference_input;
use super::{
    from_json, CheckCtx, Kind, KindEntry, KindSpec, MetricEntry, MetricsSpec, ParseCtx, PortDecl,
    Select, SeriesRead,
};
use crate::config::{ConfigError, Reader};
use crate::graph::{Graph, NodeSpec};
use crate::laws::formation::{AgentBlock, FormationMrrc, FormationParams, Sampling};
use crate::laws::passivity::{LineReceiver, LineSender, Remedy};
use crate::metrics::{norm, Series, SeriesSource};
use crate::msg::{Body, Envelope};
use crate::node::{Emit, LoopTiming, NodeLogic};
use nalgebra::DVector;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use std::any::Any;

pub static ENTRY: KindEntry = KindEntry {
    name: "formation-mrrc",
    kind: "controller",
    select: Some(Select {
        field: "law",
        value: "formation-mrrc",
        default: false,
    }),
    binary: "controller-node",
    periodic: true,
    parse,
    from_json: from_json::<FormationSpec>,
    doc: "multi-agent MRRC: one reference model, N scattering blocks (Chapter 4)",
};

pub static METRICS: MetricEntry = MetricEntry {
    name: "formation",
    roles: &["controller", "reference"],
    // `pairs = 1`: also every pair's closest approach over the run and its
    // final distance against the offsets' (N² per sample: off by default)
    params: &[("settle_tolerance", 0.05), ("pairs", 0.0)],
    reads: &[],
    reads_in: Some(metrics_reads),
    compute: metrics,
};

/// What [`metrics`] reads: q_d of the reference; the coordinator's
/// reference model and q_md_i for (4.21) and (4.26); q and q̇ of every
/// agent (its list is the coordinator's).
fn metrics_reads(m: &MetricsSpec, g: &Graph) -> Vec<SeriesRead> {
    let mut out = vec![
        SeriesRead::new(m.role("reference"), "reference", &["q_d"]),
        SeriesRead::new(m.role("controller"), "monitor", &["q_m", "qd_m", "q_md"]),
    ];
    if let Some(ctl) = g
        .node(m.role("controller"))
        .and_then(|n| n.kind.get::<FormationSpec>())
    {
        out.extend(
            ctl.agents
                .iter()
                .map(|a| SeriesRead::new(a, "state", &["q", "qd"])),
        );
    }
    out
}

/// (4.3) for a set of offsets (one row per agent, `names` in the same
/// order): what is wrong, if anything. The offsets must sum to zero and be
/// distinct. Shared by Chapter 4's coordinator and Chapter 6's formations.
pub fn offsets_error(gamma: &[Vec<f64>], names: &[String]) -> Option<String> {
    let n = gamma.first().map_or(0, Vec::len);
    for j in 0..n {
        let s: f64 = gamma.iter().map(|g| g[j]).sum();
        if s.abs() > 1e-9 {
            return Some(format!(
                "coordinate {j} of the offsets sums to {s}: (4.3) needs Σ γ_i = 0"
            ));
        }
    }
    for i in 0..gamma.len() {
        for k in i + 1..gamma.len() {
            if gamma[i] == gamma[k] {
                return Some(format!(
                    "agents {} and {} have the same offset: (4.3) needs γ_i ≠ γ_j",
                    names[i], names[k]
                ));
            }
        }
    }
    None
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FormationSpec {
    /// The agents' plant nodes, in the order of the `states` input.
    pub agents: Vec<String>,
    pub a_m: Vec<f64>,
    pub k_d: Vec<f64>,
    /// Per agent: diagonal b_i, diagonal K_m_i, offset γ_i.
    pub b: Vec<Vec<f64>>,
    pub k_m: Vec<Vec<f64>>,
    pub gamma: Vec<Vec<f64>>,
    /// q_m(0); `None`: the centroid of the q_md_i(0).
    pub q_m0: Option<Vec<f64>>,
    pub substeps: usize,
    /// How the coordinator turns the continuous blocks into samples
    /// (`laws::formation::Sampling`): `exact` (the default, the identity
    /// (4.21) holds at the samples and the formation converges) or `held`
    /// (the text's equations evaluated at each tick with the samples held).
    #[serde(default)]
    pub sampling: Sampling,
    /// How the coordinator treats the agents' returning lines (`laws::passivity`).
    #[serde(default)]
    pub passivity: Remedy,
}

fn parse(r: &Reader, cx: &ParseCtx) -> Result<Kind, ConfigError> {
    let passivity = super::parse_remedy(r, cx)?;
    let agents = r
        .opt_strings("agents")?
        .ok_or_else(|| r.error("agents", "missing (expected the agents' plant nodes)"))?;
    if agents.is_empty() {
        return Err(r.error("agents", "name at least one agent"));
    }
    let a_m = r.vec_f64("a_m")?;
    let n = a_m.len();
    if let Some((j, x)) = a_m.iter().enumerate().find(|(_, x)| **x >= 0.0) {
        return Err(r.error(
            "a_m",
            format!("entry {j} = {x}: A_m must be Hurwitz, (4.4)"),
        ));
    }
    let k_d = r.vec_len("k_d", n)?;
    r.positive_entries("k_d", &k_d, "K_d must be positive definite, (4.5)")?;
    let per_agent = |key: &str| -> Result<Vec<Vec<f64>>, ConfigError> {
        let m = r
            .opt_matrix(key, n)?
            .ok_or_else(|| r.error(key, "missing (one row per agent)"))?;
        if m.len() != agents.len() {
            return Err(r.error(
                key,
                format!("has {} rows, there are {} agents", m.len(), agents.len()),
            ));
        }
        Ok(m)
    };
    let b = per_agent("b")?;
    let k_m = per_agent("k_m")?;
    let gamma = per_agent("gamma")?;
    for (i, (bi, ki)) in b.iter().zip(&k_m).enumerate() {
        if bi.iter().chain(ki).any(|x| *x <= 0.0) {
            return Err(r.error(
                if bi.iter().any(|x| *x <= 0.0) {
                    "b"
                } else {
                    "k_m"
                },
                format!(
                    "agent {} ({}): b_i and K_m_i must be positive definite, (4.6)",
                    i + 1,
                    agents[i]
                ),
            ));
        }
    }
    if let Some(e) = offsets_error(&gamma, &agents) {
        return Err(r.error("gamma", e));
    }
    let q_m0 = match r.opt_vec_f64("q_m0")? {
        None => None,
        Some(_) => Some(r.vec_len("q_m0", n)?),
    };
    let substeps = super::parse_substeps(r, 1)?;
    let sampling = match r.opt_str("sampling")?.as_deref() {
        None | Some("exact") => Sampling::Exact,
        Some("held") => Sampling::Held,
        Some(x) => {
            return Err(r.error(
                "sampling",
                format!("unknown sampling \"{x}\" (known: exact, the default, whose formation converges at any rate; held, the text's equations at each tick with the samples held)"),
            ))
        }
    };
    Ok(Kind::new(FormationSpec {
        agents,
        a_m,
        k_d,
        b,
        k_m,
        gamma,
        q_m0,
        substeps,
        sampling,
        passivity,
    }))
}

impl FormationSpec {
    /// What agent i's plant says of itself (any plant kind that offers
    /// [`PlantFacts`]).
    fn plant(&self, nodes: &[NodeSpec], i: usize) -> Option<PlantFacts> {
        nodes
            .iter()
            .find(|n| n.name == self.agents[i])
            .and_then(|n| n.kind.ask::<PlantFacts>())
    }

    /// The law's parameters, with q_md_i(0) = q_i(0) - γ_i (Corollary 4.3.1).
    pub fn law(&self, nodes: &[NodeSpec]) -> Result<FormationParams, String> {
        let n = self.a_m.len();
        let mut agents = Vec::new();
        for i in 0..self.agents.len() {
            let p = self
                .plant(nodes, i)
                .ok_or_else(|| format!("no plant node named {}", self.agents[i]))?;
            agents.push(AgentBlock {
                b: self.b[i].clone(),
                k_m: self.k_m[i].clone(),
                q_md0: (0..n).map(|j| p.q0[j] - self.gamma[i][j]).collect(),
            });
        }
        let q_m0 = self.q_m0.clone().unwrap_or_else(|| {
            (0..n)
                .map(|j| agents.iter().map(|a| a.q_md0[j]).sum::<f64>() / agents.len() as f64)
                .collect()
        });
        Ok(FormationParams {
            a_m: self.a_m.clone(),
            k_d: self.k_d.clone(),
            q_m0,
            agents,
        })
    }
}

impl KindSpec for FormationSpec {
    fn entry(&self) -> &'static KindEntry {
        &ENTRY
    }
    fn output_message(&self, port: &str) -> Option<crate::msg::MessageDecl> {
        crate::msg::MessageDecl::of_body(match port {
            "monitor" => "formation_monitor",
            p if p.starts_with("wave_") => "wave",
            _ => return None,
        })
    }
    fn outputs(&self, node: &str) -> Vec<(String, String)> {
        let mut v: Vec<(String, String)> = self
            .agents
            .iter()
            .map(|a| (format!("wave_{a}"), format!("{node}/wave_{a}")))
            .collect();
        v.push(("monitor".into(), format!("{node}/monitor")));
        v
    }
    fn input_ports(&self) -> Vec<PortDecl> {
        vec![PortDecl::one("reference"), PortDecl::many("states")]
    }
    fn check(&self, me: &NodeSpec, cx: &CheckCtx) -> Result<(), ConfigError> {
        let r = cx.table;
        let n = self.a_m.len();
        let states = me.input_list("states");
        if states.len() != self.agents.len() {
            return Err(r.error(
                "inputs",
                format!(
                    "`states` has {} keys, there are {} agents (one state per agent, in order)",
                    states.len(),
                    self.agents.len()
                ),
            ));
        }
        for (i, agent) in self.agents.iter().enumerate() {
            let Some(p) = self.plant(cx.nodes, i) else {
                return Err(r.error("agents", format!("no plant node named \"{agent}\"")));
            };
            if p.dof != n {
                return Err(r.error(
                    "agents",
                    format!(
                        "agent {agent} (model {}) has {} coordinates, the reference model {n}",
                        p.model, p.dof
                    ),
                ));
            }
            // Theorem 4.3.1: b_i < ρ_i (a diagonal b_i: its largest entry)
            let b_max = self.b[i].iter().cloned().fold(f64::MIN, f64::max);
            if b_max >= p.rho {
                return Err(r.error(
                    "b",
                    format!(
                        "agent {} ({agent}): violates the stability condition b_i < ρ_i of Theorem 4.3.1: max b_i = {b_max} but plant `{agent}` (model {}) advertises ρ_i = {}",
                        i + 1,
                        p.model,
                        p.rho
                    ),
                ));
            }
            if cx.origin_of(&states[i]).as_deref() != Some(&format!("{agent}/state")) {
                return Err(r.error(
                    "inputs",
                    format!(
                        "`states` entry {i} ({}) is not the state of agent {agent}",
                        states[i]
                    ),
                ));
            }
        }
        check_reference_input(me, cx, n)
    }
    /// Its agents' plants ask what their returning waves are to be made
    /// of: period means for the exact sampling (`plant::ReturnVelocity`).
    fn offer(&self, what: std::any::TypeId) -> Option<Box<dyn Any>> {
        super::offer_one(what, || match self.sampling {
            Sampling::Exact => ReturnVelocity::PeriodMean,
            Sampling::Held => ReturnVelocity::Sampled,
        })
    }
    fn wave_outputs(&self) -> Vec<String> {
        self.agents.iter().map(|a| format!("wave_{a}")).collect()
    }
    fn wave_inputs(&self) -> &'static [&'static str] {
        &["states"]
    }
    fn remedy(&self) -> Remedy {
        self.passivity
    }
    fn build(&self, me: &NodeSpec, g: &Graph) -> Result<Box<dyn NodeLogic>, String> {
        let mut ctl = FormationMrrc::new(self.law(&g.nodes)?);
        ctl.substeps = self.substeps;
        ctl.sampling = self.sampling;
        let (na, n) = (self.agents.len(), self.a_m.len());
        // q̂_i before the first measurement: the initial history of a delay
        // system at rest, q_i(t) = q_i(0) for t < 0
        let q_hat = (0..na)
            .map(|i| {
                self.plant(&g.nodes, i)
                    .map(|p| p.q0)
                    .ok_or_else(|| format!("no plant node named {}", self.agents[i]))
            })
            .collect::<Result<Vec<_>, String>>()?;
        Ok(Box::new(FormationLogic {
            timing: LoopTiming::of(me),
            q_d: None,
            q_hat,
            lines: vec![LineReceiver::new(self.passivity); na],
            sent: vec![LineSender::default(); na],
            v: vec![DVector::zeros(n); na],
            ctl,
        }))
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
}

/// The coordinator: input 0 = reference, 1..=N = agent states; outputs
/// 0..N = waves, N = monitor.
pub struct FormationLogic {
    ctl: FormationMrrc,
    timing: LoopTiming,
    q_d: Option<DVector<f64>>,
    /// Per agent, the configuration echoed with its wave for (4.30): the
    /// last one measured, q_i(0) before the first (so every wave has the
    /// same shape: a recorder keeps one CSV per port), kept while stale
    /// (what the vehicle would hold anyway).
    q_hat: Vec<Vec<f64>>,
    /// Per agent: its returning line (v_i decoded from each state as it
    /// arrives), its outgoing line's energy, the v_i of this tick.
    lines: Vec<LineReceiver>,
    sent: Vec<LineSender>,
    v: Vec<DVector<f64>>,
}

impl NodeLogic for FormationLogic {
    /// The certificates of the agents' returning lines (inputs 1..=N).
    fn report(&self) -> Value {
        let lines: Vec<(usize, &LineReceiver)> = self
            .lines
            .iter()
            .enumerate()
            .map(|(i, l)| (i + 1, l))
            .collect();
        crate::laws::passivity::report(&lines)
    }
    /// Safe action of the formation coordinator: a stale state of agent i
    /// (input i) makes its returning line empty (zero wave, as before its
    /// first sample), so no energy enters the reference through it; a stale
    /// reference keeps the last q_d.
    fn on_stale(&mut self, input: usize, stale: bool) {
        if input >= 1 {
            if let Some(l) = self.lines.get_mut(input - 1) {
                l.set_stale(stale);
            }
        }
    }
    fn timing(&self) -> Option<LoopTiming> {
        Some(self.timing)
    }
    fn on_message(&mut self, _now: f64, input: usize, env: &Envelope) -> Result<(), String> {
        let n = self.ctl.dof();
        match (input, &env.body) {
            (0, Body::Reference { q_d }) if q_d.len() == n => {
                self.q_d = Some(DVector::from_vec(q_d.clone()));
            }
            (i, Body::State { q, qd, w, e, .. })
                if i >= 1
                    && i <= self.lines.len()
                    && q.len() == n
                    && qd.len() == n
                    && w.len() == n =>
            {
                let a = i - 1;
                // v_i = w - √(2 b_i) q̇ (4.12), (3.41), into agent i's line
                let b = &self.ctl.params().agents[a].b;
                for j in 0..n {
                    self.v[a][j] = crate::laws::scattering::plant_return_wave(b[j], w[j], qd[j]);
                }
                // a remedy drops a reordered sample: its measurement too
                if self.lines[a].take(super::arrival(env, *e, self.v[a].as_slice())) {
                    self.q_hat[a].copy_from_slice(q);
                }
            }
            (i, b) => {
                return Err(format!(
                    "unexpected {} ({n} coordinates expected) on input {i}",
                    b.kind()
                ))
            }
        }
        Ok(())
    }
    fn on_tick(&mut self, now: f64, out: &mut Vec<Emit>) {
        let q_d = self.q_d.clone().unwrap_or_else(|| self.ctl.q_m.clone());
        let (q_m, qd_m) = (self.ctl.q_m.clone(), self.ctl.qd_m.clone());
        let q_md: Vec<f64> = self
            .ctl
            .q_md
            .iter()
            .flat_map(|v| v.iter().copied())
            .collect();
        // each v_i as its line delivers it (zero before its first sample
        // and while stale: an empty line)
        let h = self.timing.period;
        let mut line = Vec::with_capacity(4 * self.lines.len());
        for (l, v) in self.lines.iter_mut().zip(&mut self.v) {
            let t = l.tick(now, h, v.as_mut_slice());
            line.extend(l.line_values(&t));
        }
        let o = self.ctl.step_with_waves(&q_d, &self.v, h);
        for (i, w) in o.w_m.iter().enumerate() {
            let sq: f64 = w.iter().map(|x| x * x).sum();
            out.push(Emit::Body {
                port: i,
                body: Body::Wave {
                    w: w.as_slice().to_vec(),
                    b: self.ctl.params().agents[i].b.clone(),
                    q_hat: self.q_hat[i].clone(),
                    e: self.sent[i].send(sq, h),
                },
            });
        }
        out.push(Emit::Body {
            port: o.w_m.len(),
            body: Body::FormationMonitor {
                q_m: q_m.as_slice().to_vec(),
                qd_m: qd_m.as_slice().to_vec(),
                q_d: q_d.as_slice().to_vec(),
                q_md,
                tau_m: o.tau_m.iter().flat_map(|v| v.iter().copied()).collect(),
                line,
            },
        });
    }
}

/// Per agent, from its true state and q_d(t) + γ_i: the final position
/// error ‖(x_d + γ_i1, y_d + γ_i2) - (x_i, y_i)‖ (Figs 4.5, 4.8), the
/// final heading error |φ_d + γ_i3 - φ_i| (Figs 4.6, 4.9), and when the
/// position error last entered the tolerance; the centroid's final error
/// ‖(1/N) Σ q_i - q_d‖ (4.28); how far the identity (4.26) that drives
/// Corollary 4.3.1, q_md_i(t) - q_md_i(0) → q_i(t) - q_i(0), is from holding
/// at the end of the run; and (4.21), the identity it is the limit of,
/// along the whole run: its largest violation, when, per coordinate, and
/// the sampled loop's tolerance (`laws::formation::identity_4_21`), or why
/// it was not checked. Coordinates past the first two count as heading.
fn metrics(m: &MetricsSpec, g: &Graph, src: &dyn SeriesSource) -> Result<Value, String> {
    let me = g.node(m.role("controller"));
    let (me, ctl) = me
        .and_then(|n| Some((n, n.kind.get::<FormationSpec>()?)))
        .ok_or_else(|| format!("{} is not a formation controller", m.role("controller")))?;
    let reference = src.series(m.role("reference"), "reference")?;
    let monitor = src.series(m.role("controller"), "monitor")?;
    let law = ctl.law(&g.nodes)?;
    let q_md_end = monitor.last_vector("q_md").unwrap_or_default();
    let tol = m.param("settle_tolerance");
    let state_keys = me.input_list("states");
    let coord = CoordinatorRecord {
        node: m.role("controller").to_string(),
        monitor: monitor.as_ref(),
        t: monitor.times(),
        q_m: vectors(&monitor, "q_m"),
        qd_m: vectors(&monitor, "qd_m"),
        q_md_cols: monitor.vector_cols("q_md"),
    };
    let mut agents = Vec::new();
    let mut finals: Vec<Vec<f64>> = Vec::new();
    let mut t_end = f64::NAN;
    let mut states = Vec::new();
    for (i, a) in ctl.agents.iter().enumerate() {
        let s: std::borrow::Cow<Series> = src.series(a, "state")?;
        let qc = s.vector_cols("q");
        let tc = s.col("t").unwrap_or(0);
        let n = qc.len();
        let split = n.min(2);
        let err_at = |row: &[f64]| -> Option<(f64, f64)> {
            let qd = reference.vector_at("q_d", row[tc])?;
            let e: Vec<f64> = (0..n)
                .map(|j| qd[j] + ctl.gamma[i][j] - row[qc[j]])
                .collect();
            Some((norm(&e[..split]), norm(&e[split..])))
        };
        let mut settled: Option<f64> = None;
        for row in s.rows() {
            match err_at(row) {
                Some((p, _)) if p < tol => {
                    settled.get_or_insert(row[tc]);
                }
                Some(_) => settled = None,
                None => {}
            }
        }
        let last = s.last_row().ok_or_else(|| format!("{a}: no samples"))?;
        t_end = last[tc];
        let (pos, head) = err_at(last).unwrap_or((f64::NAN, f64::NAN));
        finals.push(qc.iter().map(|&c| last[c]).collect());
        // (4.26): q_md_i(t) - q_md_i(0) -> q_i(t) - q_i(0); at the end of the run
        let q0 = s.row(0);
        let identity = (0..n)
            .map(|j| {
                let md = q_md_end.get(i * n + j).copied().unwrap_or(f64::NAN);
                (md - law.agents[i].q_md0[j]) - (last[qc[j]] - q0[qc[j]])
            })
            .map(|x| x * x)
            .sum::<f64>()
            .sqrt();
        let along = identity_along_run(
            g,
            (i, a),
            state_keys.get(i).map(String::as_str),
            &law.agents[i],
            &coord,
            s.as_ref(),
            src,
        );
        let mut entry = json!({
            "agent": a,
            "final_q": qc.iter().map(|&c| last[c]).collect::<Vec<f64>>(),
            "final_position_error": pos,
            "final_heading_error": head,
            "settle_time_s": settled,
            "identity_4_26_final_violation": identity,
        });
        match along {
            Ok(Some(v)) => {
                entry["identity_4_21_max_violation"] = json!(v.max);
                entry["identity_4_21_max_violation_at_s"] = json!(v.at);
                entry["identity_4_21_max_per_coordinate"] = json!(v.per_coordinate);
                entry["identity_4_21_tolerance"] = json!(v.tolerance);
                entry["identity_4_21_lateness_s"] = json!(v.late);
            }
            Ok(None) => {
                entry["identity_4_21_not_checked"] = json!("the run is shorter than T_i");
            }
            Err(why) => entry["identity_4_21_not_checked"] = json!(why),
        }
        agents.push(entry);
        states.push(s);
    }
    let q_d = reference.vector_at("q_d", t_end).unwrap_or_default();
    let centroid: Vec<f64> = (0..q_d.len())
        .map(|j| finals.iter().map(|f| f[j]).sum::<f64>() / finals.len() as f64)
        .collect();
    let c_err: Vec<f64> = centroid.iter().zip(&q_d).map(|(c, d)| c - d).collect();
    let worst = |k: &str| {
        agents
            .iter()
            .map(|a| a[k].as_f64().unwrap_or(f64::NAN))
            .fold(0.0f64, f64::max)
    };
    let checked: Vec<f64> = agents
        .iter()
        .filter_map(|a| a["identity_4_21_max_violation"].as_f64())
        .collect();
    let pairs = (m.param("pairs") != 0.0).then(|| pair_metrics(&ctl.agents, &ctl.gamma, &states));
    let mut out = json!({
        "final_t": t_end,
        "final_q_d": q_d,
        "agents": agents,
        "max_identity_4_21_violation": (checked.len() == agents.len())
            .then(|| checked.iter().copied().fold(0.0f64, f64::max)),
        "max_final_position_error": worst("final_position_error"),
        "max_final_heading_error": worst("final_heading_error"),
        "final_centroid": centroid,
        "final_centroid_error": norm(&c_err),
        "settle_tolerance": tol,
    });
    if let Some(p) = pairs {
        out["pairs"] = p;
    }
    Ok(out)
}

/// Every pair's distance in the plane (the first two coordinates): its
/// closest approach over the run (agent i's samples against agent j's
/// latest at each of them) and its final value against the offsets'
/// ‖γ_i - γ_j‖, the distance the formation asks for.
fn pair_metrics(
    names: &[String],
    gamma: &[Vec<f64>],
    states: &[std::borrow::Cow<Series>],
) -> Value {
    let planar = |q: &[f64]| [q[0], q.get(1).copied().unwrap_or(0.0)];
    let dist = |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).hypot(a[1] - b[1]);
    let (mut closest, mut closest_pair, mut closest_at) = (f64::INFINITY, (0, 0), f64::NAN);
    let mut finals = Vec::new();
    let mut worst_final = 0.0f64;
    for i in 0..states.len() {
        let (si, qi, ti) = (
            &states[i],
            states[i].vector_cols("q"),
            states[i].col("t").unwrap_or(0),
        );
        for j in i + 1..states.len() {
            for row in si.rows() {
                let Some(qj) = states[j].vector_at("q", row[ti]) else {
                    continue;
                };
                let qi_row: Vec<f64> = qi.iter().map(|&c| row[c]).collect();
                let d = dist(planar(&qi_row), planar(&qj));
                if d < closest {
                    (closest, closest_pair, closest_at) = (d, (i, j), row[ti]);
                }
            }
            let (Some(a), Some(b)) = (si.last_row(), states[j].last_row()) else {
                continue;
            };
            let qa: Vec<f64> = qi.iter().map(|&c| a[c]).collect();
            let qb: Vec<f64> = states[j].vector_cols("q").iter().map(|&c| b[c]).collect();
            let got = dist(planar(&qa), planar(&qb));
            let want = dist(planar(&gamma[i]), planar(&gamma[j]));
            worst_final = worst_final.max((got - want).abs());
            finals.push(json!({
                "pair": [names[i], names[j]],
                "desired": want,
                "final": got,
                "error": got - want,
            }));
        }
    }
    json!({
        "closest_approach": closest,
        "closest_approach_pair": [names[closest_pair.0], names[closest_pair.1]],
        "closest_approach_at_s": closest_at,
        "max_final_distance_error": worst_final,
        "final_distances": finals,
    })
}

/// Vector `name` of every row.
fn vectors(s: &Series, name: &str) -> Vec<Vec<f64>> {
    columns_of(s, &s.vector_cols(name))
}

/// Columns `cols` of every row.
fn columns_of(s: &Series, cols: &[usize]) -> Vec<Vec<f64>> {
    s.rows()
        .map(|r| cols.iter().map(|&c| r[c]).collect())
        .collect()
}

/// The coordinator's recorded side of (4.21), shared by every agent.
struct CoordinatorRecord<'a> {
    node: String,
    monitor: &'a Series,
    t: Vec<f64>,
    q_m: Vec<Vec<f64>>,
    qd_m: Vec<Vec<f64>>,
    q_md_cols: Vec<usize>,
}

/// (4.21) along the run for agent `i` (`laws::formation::identity_4_21`),
/// with T1_i the delay of the route that brings its state to the
/// coordinator (`state_key`) and T2_i that of the route that brings its
/// command. Err: why it cannot be checked (only exact delay lines make
/// the identity's T1_i and T_i what every message gets). The tolerance
/// takes the lateness with which the coordinator applied the agent's
/// states and the agent its commands (a process run's; none in `sim`).
fn identity_along_run(
    g: &Graph,
    (i, agent): (usize, &str),
    state_key: Option<&str>,
    blk: &AgentBlock,
    coord: &CoordinatorRecord,
    state: &Series,
    late: &dyn SeriesSource,
) -> Result<Option<crate::laws::formation::IdentityViolation>, String> {
    let n = blk.b.len();
    let state_key = state_key.ok_or("the coordinator has no state input for it")?;
    let command = g
        .node(agent)
        .and_then(|p| p.input_list("command").first().cloned())
        .ok_or("it reads no command")?;
    // the graph's own route index: built once, not once per vehicle
    let t1 = g.exact_delay_to(state_key)?;
    let t2 = g.exact_delay_to(&command)?;
    let cols = coord
        .q_md_cols
        .get(i * n..(i + 1) * n)
        .ok_or("the monitor has no q_md for it")?;
    let q_md = columns_of(coord.monitor, cols);
    let qc = state.vector_cols("q");
    if qc.len() != n {
        return Err(format!("its state has {} coordinates, not {n}", qc.len()));
    }
    let q = vectors(state, "q");
    let qd = vectors(state, "qd");
    if qd.first().is_some_and(|v| v.len() != n) {
        return Err(format!("its state has no {n} velocities"));
    }
    let t_p = state.times();
    let rec = crate::laws::formation::IdentityRecord {
        t_c: &coord.t,
        q_m: &coord.q_m,
        qd_m: &coord.qd_m,
        q_md: &q_md,
        t_p: &t_p,
        q: &q,
        qd: &qd,
    };
    Ok(crate::laws::formation::identity_4_21(
        &rec,
        blk,
        t1,
        t1 + t2,
        late.applied_late_s(&coord.node, state_key) + late.applied_late_s(agent, &command),
    ))
}

#[cfg(test)]
mod tests {
    use crate::graph::Graph;
    use crate::sim::{KeepSeries, Simulator};
    use serde_json::Value;

    fn graph(src: &str, sets: &[&str]) -> Graph {
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        Graph::from_toml(&crate::kinds::builtin(), "f.toml", src, &sets)
            .unwrap_or_else(|e| panic!("{e}"))
    }

    /// The run's series and the channel's report.
    fn simulate(g: &Graph) -> (KeepSeries, Value) {
        let mut s = Simulator::new(g).unwrap();
        let mut k = KeepSeries::default();
        s.run(g.duration, &mut k);
        assert!(k.refused.is_empty(), "{:?}", k.refused);
        let net = s
            .finish(&mut k)
            .into_iter()
            .find(|(n, _)| n == "net")
            .unwrap()
            .1;
        (k, net)
    }

    fn metrics_of(g: &Graph, k: &KeepSeries) -> Value {
        crate::kinds::builtin()
            .compute_metrics(g.metrics.as_ref().unwrap(), g, &k.series)
            .unwrap()
    }

    fn run(src: &str, sets: &[&str]) -> (Value, Value) {
        let g = graph(src, sets);
        let (k, net) = simulate(&g);
        (metrics_of(&g, &k), net)
    }

    fn err(m: &Value, i: usize, k: &str) -> f64 {
        m["agents"][i][k].as_f64().unwrap()
    }

    /// Figs 4.4-4.6: with per-vehicle delays the four vehicles reach the
    /// trapezoid around q_d (Corollary 4.3.1): with the exact sampling
    /// (the default) within 5 mm at 100 s and settled in 5 cm by 75 s, as
    /// the continuous-time loop (scripts/formation_continuous.py: 0.39-0.67
    /// mm, settled by 55.4 s), and no line of the channel ever generates
    /// energy.
    #[test]
    fn static_formation_converges_with_per_vehicle_delays() {
        let src = include_str!("../../../../launch/graphs/formation_static.toml");
        let (m, net) = run(src, &[]);
        assert_eq!(m["final_t"].as_f64().unwrap().round(), 100.0, "{m}");
        let mut last_settle = 0.0f64;
        for i in 0..4 {
            assert!(
                err(&m, i, "final_position_error") < 0.005,
                "{}",
                m["agents"][i]
            );
            // the headings' blocks (k_m = 1, b = 1 and 0.8) are the slow
            // ones: 4-7 mrad left at 100 s, in continuous time too
            assert!(
                err(&m, i, "final_heading_error") < 0.01,
                "{}",
                m["agents"][i]
            );
            last_settle = last_settle.max(err(&m, i, "settle_time_s"));
        }
        assert!((40.0..75.0).contains(&last_settle), "{m}");
        assert!(m["final_centroid_error"].as_f64().unwrap() < 0.01, "{m}");
        // (4.26) at the end holds to the transient still decaying; and
        // (4.21) along the run within its tolerance
        for i in 0..4 {
            assert!(
                err(&m, i, "identity_4_26_final_violation") < 0.005,
                "{}",
                m["agents"][i]
            );
            assert!(
                err(&m, i, "identity_4_21_max_violation") <= err(&m, i, "identity_4_21_tolerance"),
                "{}",
                m["agents"][i]
            );
        }
        for r in net["routes"].as_array().unwrap() {
            assert!(r["energy"]["min"].as_f64().unwrap() >= -1e-9, "{r}");
        }
        // the printed (4.30) and the exact inversion end in the same place
        let (mx, _) = run(src, &["nodes.vehicle{i}.input_map=exact"]);
        for i in 0..4 {
            let d = err(&m, i, "final_position_error") - err(&mx, i, "final_position_error");
            assert!(d.abs() < 0.005, "vehicle {}: {d}", i + 1);
        }
    }

    /// Why the exact sampling is the default: the text's equations run at
    /// the ticks with the samples held (`sampling = "held"`) leave every
    /// vehicle off its place for good, by the held waves' quadrature error,
    /// which halves when the rates double and never vanishes; the exact
    /// sampling ends within 5 mm at 100 s from the graph's start and from
    /// another, and the offset it leaves at 100 s is the transient still
    /// decaying (gone at 200 s), not a drift.
    #[test]
    fn exact_sampling_removes_the_held_loops_offset() {
        let src = include_str!("../../../../launch/graphs/formation_static.toml");
        let worst = |m: &Value| {
            (0..4)
                .map(|i| err(m, i, "final_position_error"))
                .fold(0.0, f64::max)
        };
        let (held, _) = run(src, &["coord.sampling=\"held\""]);
        let (held2, _) = run(
            src,
            &[
                "coord.sampling=\"held\"",
                "coord.rate=400",
                "nodes.vehicle{i}.rate=400",
            ],
        );
        assert!(worst(&held) > 0.03, "{held}");
        let r = worst(&held2) / worst(&held);
        assert!(
            (0.4..0.6).contains(&r),
            "held: {} -> {}",
            worst(&held),
            worst(&held2)
        );
        let elsewhere = "nodes.vehicle{i}.per_index.q0=[[3.0,2.0,-0.8],[6.0,3.0,0.2],[7.0,6.0,0.9],[2.0,7.0,-0.3]]";
        for sets in [vec![], vec![elsewhere]] {
            let (m, net) = run(src, &sets);
            assert!(worst(&m) < 0.005, "{sets:?}: {m}");
            for r in net["routes"].as_array().unwrap() {
                assert!(r["energy"]["min"].as_f64().unwrap() >= -1e-9, "{r}");
            }
        }
        let (long, _) = run(src, &["scenario.duration=200"]);
        assert!(worst(&long) < 2e-4, "{long}");
    }

    /// The same series seen as a process run that applied some inputs
    /// late: `late` per (node, input key).
    struct LateRun<'a> {
        series: &'a crate::metrics::SeriesStore,
        late: &'a [(&'a str, &'a str, f64)],
    }

    impl crate::metrics::SeriesSource for LateRun<'_> {
        fn series(
            &self,
            node: &str,
            port: &str,
        ) -> Result<std::borrow::Cow<'_, crate::metrics::Series>, String> {
            self.series.series(node, port)
        }
        fn applied_late_s(&self, node: &str, key: &str) -> f64 {
            self.late
                .iter()
                .find(|(n, k, _)| *n == node && *k == key)
                .map_or(0.0, |x| x.2)
        }
    }

    /// (4.21)'s tolerance takes the lateness of exactly the agent's two
    /// lines, the coordinator's reading of its state and its own reading
    /// of the command, summed: (h_v + h_c + late) in place of (h_v + h_c).
    /// The violation is the records' and does not move.
    #[test]
    fn identity_tolerance_takes_the_lateness_of_the_agents_own_lines() {
        let src = include_str!("../../../../launch/graphs/formation_static.toml");
        let g = graph(src, &["scenario.duration=4"]);
        let (k, _) = simulate(&g);
        let on_time = metrics_of(&g, &k);
        let late = [
            ("coord", "vehicle2/state/rx", 0.010),
            ("vehicle2", "coord/wave_vehicle2/rx", 0.005),
            // another reader of vehicle 2's state, and a key vehicle 3
            // does not read: neither counts for anyone
            ("errors", "vehicle2/state", 1.0),
            ("vehicle3", "vehicle2/state/rx", 1.0),
        ];
        let src = LateRun {
            series: &k.series,
            late: &late,
        };
        let m = crate::kinds::builtin()
            .compute_metrics(g.metrics.as_ref().unwrap(), &g, &src)
            .unwrap();
        for i in 0..4 {
            let (a, b) = (&on_time["agents"][i], &m["agents"][i]);
            assert_eq!(
                a["identity_4_21_max_violation"],
                b["identity_4_21_max_violation"]
            );
            assert_eq!(a["identity_4_21_lateness_s"], 0.0);
            let (t0, t) = (
                err(&on_time, i, "identity_4_21_tolerance"),
                err(&m, i, "identity_4_21_tolerance"),
            );
            if i == 1 {
                assert!((err(&m, i, "identity_4_21_lateness_s") - 0.015).abs() < 1e-15);
                // the records' spacing: 5 ms each side
                assert!((t / t0 - (0.01 + 0.015) / 0.01).abs() < 1e-9, "{t} vs {t0}");
            } else {
                assert_eq!(b["identity_4_21_lateness_s"], 0.0, "{b}");
                assert_eq!(t, t0);
            }
        }
    }

    /// The identity of Corollary 4.3.1's proof, (4.21) with the print's
    /// slips corrected (`laws::formation::identity_4_21`), along the run:
    /// within its tolerance, and first order in the sample period (half
    /// the violation at twice the rates). Read with a delay that is not
    /// the one the channel applies (vehicle 1's measurement route at
    /// 0.65 s in the graph the metrics read, 0.6 s in the run), the same
    /// run breaks it by more than the tolerance, and the error does not
    /// shrink with the period. A route with jitter is not checked, and
    /// says why.
    #[test]
    fn proof_identity_holds_along_the_run_to_first_order_in_the_period() {
        let src = include_str!("../../../../launch/graphs/formation_static.toml");
        let printed = "per_index = { delay = [0.6, 0.8, 0.5, 0.5] }";
        assert!(src.contains(printed));
        let misread = src.replace(printed, "per_index = { delay = [0.65, 0.8, 0.5, 0.5] }");
        let mut right = Vec::new();
        let mut wrong = Vec::new();
        for rate in ["200", "400"] {
            let sets = [
                "scenario.duration=6".to_string(),
                format!("coord.rate={rate}"),
                format!("nodes.vehicle{{i}}.rate={rate}"),
            ];
            let sets: Vec<&str> = sets.iter().map(String::as_str).collect();
            let g = graph(src, &sets);
            let (k, _) = simulate(&g);
            right.push(metrics_of(&g, &k));
            wrong.push(metrics_of(&graph(&misread, &sets), &k));
        }
        for i in 0..4 {
            let (v1, v2) = (
                err(&right[0], i, "identity_4_21_max_violation"),
                err(&right[1], i, "identity_4_21_max_violation"),
            );
            for m in &right {
                assert!(
                    err(m, i, "identity_4_21_max_violation")
                        <= err(m, i, "identity_4_21_tolerance"),
                    "{}",
                    m["agents"][i]
                );
            }
            assert!(
                (0.4..0.6).contains(&(v2 / v1)),
                "vehicle {}: {v1} -> {v2}",
                i + 1
            );
        }
        let (w1, w2) = (
            err(&wrong[0], 0, "identity_4_21_max_violation"),
            err(&wrong[1], 0, "identity_4_21_max_violation"),
        );
        assert!(
            w2 > err(&wrong[1], 0, "identity_4_21_tolerance"),
            "{}",
            wrong[1]["agents"][0]
        );
        assert!(
            w2 > 0.8 * w1,
            "the misread delay's error does not vanish: {w1} -> {w2}"
        );
        // the other vehicles' routes are read right
        assert_eq!(
            err(&wrong[1], 1, "identity_4_21_max_violation"),
            err(&right[1], 1, "identity_4_21_max_violation")
        );
        let jittery = src.replace(
            printed,
            &format!("{printed}\njitter = {{ dist = \"uniform\", sigma = 0.001 }}"),
        );
        let (m, _) = run(&jittery, &["scenario.duration=3"]);
        let why = m["agents"][0]["identity_4_21_not_checked"]
            .as_str()
            .unwrap();
        assert!(
            why.contains("vehicle1/state") && why.contains("jitter"),
            "{why}"
        );
        assert!(m["max_identity_4_21_violation"].is_null(), "{m}");
    }

    /// Figs 4.7-4.9: the moving formation is followed with a constant lag
    /// along the direction of motion and none across it; with the exact
    /// sampling the lag is the continuous-time loop's (0.329, 0.345, 0.400,
    /// 0.436 m at 80 s: scripts/formation_continuous.py --moving) within
    /// 5 %.
    #[test]
    fn moving_formation_follows_with_a_constant_lag() {
        let src = include_str!("../../../../launch/graphs/formation_moving.toml");
        let (m, _) = run(src, &[]);
        let q_d = m["final_q_d"].as_array().unwrap();
        assert!((q_d[0].as_f64().unwrap() - 80.0 / 20.0).abs() < 0.01, "{m}");
        let gamma = [[-0.5, 1.5], [0.5, 0.65], [0.5, -0.65], [-0.5, -1.5]];
        let continuous = [0.329, 0.345, 0.400, 0.436];
        for (i, g) in gamma.iter().enumerate() {
            let q = m["agents"][i]["final_q"].as_array().unwrap();
            let lag = q_d[0].as_f64().unwrap() + g[0] - q[0].as_f64().unwrap();
            let across = q_d[1].as_f64().unwrap() + g[1] - q[1].as_f64().unwrap();
            let off = (lag - continuous[i]).abs() / continuous[i];
            assert!(
                off < 0.05,
                "vehicle {}: lag {lag}, continuous {}",
                i + 1,
                continuous[i]
            );
            assert!(across.abs() < 0.01, "vehicle {}: {across}", i + 1);
        }
    }

    /// Section 4.4's vehicles over one radio channel (formation_wifi.toml):
    /// the delays the network gives vary from frame to frame (a few
    /// tenths of a millisecond of contention and collisions on top of the
    /// configured T1_i, T2_i and the guard), and the formation still
    /// converges (Theorem 4.3.1 needs no delay bound): within 0.05 m at
    /// 100 s, every line passive.
    #[test]
    fn the_formation_over_one_radio_channel_converges() {
        let src = include_str!("../../../../launch/graphs/formation_wifi.toml");
        let (m, net) = run(src, &[]);
        assert!(
            m["max_final_position_error"].as_f64().unwrap() < 0.05,
            "{m}"
        );
        let routes = net["routes"].as_array().unwrap();
        assert_eq!(routes.len(), 8);
        for r in routes {
            let s = r["delay_std_s"].as_f64().unwrap();
            assert!(s > 1e-6 && s < 1e-2, "{r}");
        }
    }

    /// The N-vehicle template: at N = 16, with delays drawn per vehicle,
    /// every vehicle ends within 0.1 m of its place on the ring; at N = 64
    /// the graph expands to 64 vehicles, 128 routes and a 64-block
    /// coordinator, each certificate checked.
    #[test]
    fn n_vehicle_template_converges_and_scales() {
        let src = include_str!("../../../../launch/graphs/formation_n.toml");
        let (m, _) = run(src, &["vars.n=16"]);
        assert_eq!(m["agents"].as_array().unwrap().len(), 16);
        assert!(m["max_final_position_error"].as_f64().unwrap() < 0.1, "{m}");
        assert!(m["final_centroid_error"].as_f64().unwrap() < 0.02, "{m}");
        let g = Graph::from_toml(
            &crate::kinds::builtin(),
            "f.toml",
            src,
            &["vars.n=64".to_string()],
        )
        .unwrap();
        let c = g
            .node("coord")
            .unwrap()
            .kind
            .get::<super::FormationSpec>()
            .unwrap();
        assert_eq!((c.agents.len(), c.k_d[0]), (64, 320.0));
        let net = g
            .node("net")
            .unwrap()
            .kind
            .get::<crate::kinds::channel::ChannelSpec>()
            .unwrap();
        assert_eq!(net.routes.len(), 128);
        let delays: Vec<f64> = net
            .routes
            .iter()
            .map(|r| match r.imp.delay {
                crate::net::DelayModel::Constant(d) => d,
                _ => panic!(),
            })
            .collect();
        assert!(delays.iter().all(|d| (0.2..0.8).contains(d)));
        assert!(
            delays.windows(2).any(|w| w[0] != w[1]),
            "per-vehicle delays"
        );
    }

    /// Heterogeneity: vehicle 4 swapped for a damped point mass by changing
    /// its line only; the coordinator, the channel and the other vehicles
    /// are untouched, the formation still forms, and the certificate
    /// follows the new model (Theorem 4.3.1 refuses too little damping).
    #[test]
    fn a_vehicle_swapped_for_another_model_changes_only_its_line() {
        let src = include_str!("../../../../launch/graphs/formation_static.toml");
        let line = "at.4 = { m_p = 11.58, r = 0.089, l = 0.305 }";
        assert!(src.contains(line));
        let swapped = src.replace(
            line,
            "at.4 = { model = \"double_integrator3\", mass = 12.0, damping = 12.0, input_map = \"\" }",
        );
        // a point mass has no input map: its line must not carry one
        let e = Graph::from_toml(&crate::kinds::builtin(), "f.toml", &swapped, &[])
            .unwrap_err()
            .to_string();
        assert!(e.contains("nodes.vehicle4.input_map"), "{e}");
        let swapped = src.replace(
            line,
            "at.4 = { model = \"double_integrator3\", mass = 12.0, damping = 12.0 }",
        );
        let (m, _) = run(&swapped, &[]);
        for i in 0..4 {
            assert!(
                err(&m, i, "final_position_error") < 0.1,
                "{}",
                m["agents"][i]
            );
        }
        let weak = swapped.replace("damping = 12.0", "damping = 3.0");
        let e = Graph::from_toml(&crate::kinds::builtin(), "f.toml", &weak, &[])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("agent 4 (vehicle4)")
                && e.contains("Theorem 4.3.1")
                && e.contains("ρ_i = 3"),
            "{e}"
        );
    }
}
