//! Kind `smms-master` (`kind = "master"`, `mode = "smms"`): the master side
//! of the single-master multi-slave teleoperator of Chapter 6, run by
//! master-node at the haptic rate (1 kHz in Section 6.4.1). One process
//! holds what the testbed's haptic computer held: the device (a 3-DOF
//! point mass with damping), the operator's hand on it, and the virtual
//! helicopter of Section 6.4.3 with its coupling to the device. The
//! coupling is digital: the device is integrated continuously, the force
//! K̄_p(q_v - q_m) + K̄_v(q̇_v - q̇_m) is computed from the samples at each
//! tick and held (zero-order hold) on both sides, which is the setting of
//! the passivity condition the launcher checks (`laws::smms`).
//!
//! Inputs: `slaves`, one key per slave in the order of `slaves` (each the
//! slave controller's uplink q_i, q̇_i, through its channel route).
//! Outputs: `coord_<slave>` per slave (q_v, q̇_v, γ_i, every
//! `downlink_every` ticks) and `monitor` (every tick).
//!
//! Checks before launch: the dissipation condition under (6.3) for every
//! slave with the delays configured on its two routes (nominal + jitter
//! margin), and the passivity of the sampled haptic coupling.

use crate::config::{ConfigError, Reader};
use crate::graph::net_bounds::NetBounds;
use crate::graph::{trace_origin, Graph, NodeSpec};
use crate::kinds::{from_json, CheckCtx, Kind, KindEntry, KindSpec, ParseCtx, PortDecl, Select};
use crate::laws::smms::{
    apply_key, dissipation_conditions, haptic_passivity_conditions, Condition, KeyDecoder,
    PathOperator, PdGains, VirtualHelicopter,
};
use crate::msg::{Body, Envelope};
use crate::net::JitterDist;
use crate::node::{Emit, LoopTiming, NodeLogic};
use serde::{Deserialize, Serialize};
use std::any::Any;

pub static ENTRY: KindEntry = KindEntry {
    name: "smms-master",
    kind: "master",
    select: Some(Select {
        field: "mode",
        value: "smms",
        default: false,
    }),
    binary: "master-node",
    periodic: true,
    parse,
    from_json: from_json::<SmmsMasterSpec>,
    doc: "SMMS teleoperation master: haptic device, operator, virtual helicopter (Chapter 6)",
};

/// The coordinates of the Chapter 6 agents (x, y, z).
pub const DIM: usize = 3;

/// What a slave's controller tells the masters that ask
/// (`node.kind.ask::<SlaveAuthority>()`): the plant it drives, the masters
/// it takes coordination from and each one's authority over it.
#[derive(Debug, Clone, PartialEq)]
pub struct SlaveAuthority {
    pub plant: String,
    pub masters: Vec<String>,
    pub weights: Vec<f64>,
}

/// One formation of the schedule: from `at` on, slave i keeps offset γ_i.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Formation {
    pub at: f64,
    pub gamma: Vec<Vec<f64>>,
}

/// Who moves the device.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum OperatorSpec {
    /// A scripted hand following waypoints with a bounded PD grip.
    Path(PathOperator),
    /// A live operator at the terminal: the arrow and page keys move the
    /// hand's commanded position by `step` metres a press (from q0); the
    /// same bounded PD grip follows it.
    Keyboard {
        step: f64,
        kp: Vec<f64>,
        kd: Vec<f64>,
        f_max: Vec<f64>,
    },
}

/// The keyboard hand's grip when `operator = "keyboard"` gives no table:
/// the scripted operator's of the Chapter 6 graphs (50 N/m, 2 N·s/m, 5 N)
/// and 0.1 m a key press.
const KEYBOARD_DEFAULT: (f64, f64, f64, f64) = (0.1, 50.0, 2.0, 5.0);

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SmmsMasterSpec {
    /// The slaves' plant nodes, in the order of the `slaves` input.
    pub slaves: Vec<String>,
    pub gains: PdGains,
    /// K_di per slave.
    pub kd: Vec<Vec<f64>>,
    /// The device: mass m_m and damping b_m (diagonal), start q_m(0).
    pub device_mass: f64,
    pub device_damping: Vec<f64>,
    pub q0: Vec<f64>,
    /// The virtual helicopter's m_v and the coupling K̄_p, K̄_v.
    pub virtual_mass: f64,
    pub kp_bar: Vec<f64>,
    pub kv_bar: Vec<f64>,
    pub formations: Vec<Formation>,
    pub operator: OperatorSpec,
    pub downlink_every: u64,
    pub substeps: usize,
}

impl SmmsMasterSpec {
    /// The offsets in force at t.
    pub fn gamma_at(&self, t: f64) -> &[Vec<f64>] {
        let mut g = &self.formations[0].gamma;
        for f in &self.formations {
            if f.at <= t {
                g = &f.gamma;
            }
        }
        g
    }
    pub fn virtual_helicopter(&self) -> VirtualHelicopter {
        VirtualHelicopter {
            mass: self.virtual_mass,
            gains: self.gains.clone(),
            kd: self.kd.clone(),
            kp_bar: self.kp_bar.clone(),
            kv_bar: self.kv_bar.clone(),
            weights: Vec::new(),
        }
    }

    /// This master's authority over each of its slaves, as their
    /// controllers tell it ([`SlaveAuthority`]: `weights` beside `master =
    /// [...]`); 1 where a slave has this master alone.
    pub fn weights_of(&self, me: &str, nodes: &[NodeSpec]) -> Vec<f64> {
        self.slaves
            .iter()
            .map(|p| {
                nodes
                    .iter()
                    .filter_map(|n| n.kind.ask::<SlaveAuthority>())
                    .find(|s| s.plant == *p)
                    .and_then(|s| {
                        let k = s.masters.iter().position(|m| m == me)?;
                        s.weights.get(k).copied()
                    })
                    .unwrap_or(1.0)
            })
            .collect()
    }
    /// The slave index of plant `plant`.
    pub fn index_of(&self, plant: &str) -> Option<usize> {
        self.slaves.iter().position(|s| s == plant)
    }
}

fn diag(r: &Reader, key: &str, why: &str) -> Result<Vec<f64>, ConfigError> {
    let v = r.vec_len(key, DIM)?;
    if let Some((k, x)) = v
        .iter()
        .enumerate()
        .find(|(_, x)| !(x.is_finite() && **x > 0.0))
    {
        return Err(r.error(key, format!("entry {k} = {x}: {why}")));
    }
    Ok(v)
}

fn parse(r: &Reader, _cx: &ParseCtx) -> Result<Kind, ConfigError> {
    let slaves = r
        .opt_strings("slaves")?
        .ok_or_else(|| r.error("slaves", "missing (expected the slaves' plant nodes)"))?;
    if slaves.is_empty() {
        return Err(r.error("slaves", "name at least one slave"));
    }
    let n = slaves.len();
    let gains = PdGains {
        kp: diag(r, "kp", "K_p must be positive definite (6.2)")?,
        kv: diag(r, "kv", "K_v must be positive definite (6.2)")?,
    };
    // K_di: one row for every slave, or one row per slave
    let kd = match r.opt_matrix("kd", DIM) {
        Ok(Some(m)) if m.len() == n => m,
        Ok(Some(m)) => {
            return Err(r.error(
                "kd",
                format!(
                    "has {} rows, there are {n} slaves (or give one row for all)",
                    m.len()
                ),
            ))
        }
        _ => vec![diag(r, "kd", "K_di must be positive definite (6.2)")?; n],
    };
    if let Some((i, k)) = kd.iter().enumerate().find_map(|(i, row)| {
        row.iter()
            .position(|x| !(x.is_finite() && *x > 0.0))
            .map(|k| (i, k))
    }) {
        return Err(r.error(
            "kd",
            format!(
                "slave {} ({}), entry {k}: K_di must be positive definite (6.2)",
                i + 1,
                slaves[i]
            ),
        ));
    }
    let device_mass = r.positive("device_mass")?;
    let device_damping = diag(r, "device_damping", "the device's damping b_m must be > 0")?;
    let q0 = r.vec_len("q0", DIM)?;
    let virtual_mass = r.positive("virtual_mass")?;
    let kp_bar = diag(r, "kp_bar", "K̄_p must be positive definite (Section 6.4.3)")?;
    let kv_bar = diag(r, "kv_bar", "K̄_v must be positive definite (Section 6.4.3)")?;
    let mut formations = Vec::new();
    for f in r.tables("formations")? {
        let at = f.f64("at")?;
        let gamma = f
            .opt_matrix("gamma", DIM)?
            .ok_or_else(|| f.error("gamma", "missing (one offset per slave)"))?;
        if gamma.len() != n {
            return Err(f.error(
                "gamma",
                format!("has {} rows, there are {n} slaves", gamma.len()),
            ));
        }
        if let Some(e) = crate::kinds::formation::offsets_error(&gamma, &slaves) {
            return Err(f.error("gamma", e));
        }
        if let Some(prev) = formations.last().map(|p: &Formation| p.at) {
            if at <= prev {
                return Err(f.error(
                    "at",
                    format!("{at} s: formations must be in increasing time"),
                ));
            }
        } else if at != 0.0 {
            return Err(f.error("at", "the first formation must start at 0 s"));
        }
        f.finish()?;
        formations.push(Formation { at, gamma });
    }
    if formations.is_empty() {
        return Err(r.error("formations", "missing (at least the formation at 0 s)"));
    }
    let operator = if r.opt_str("operator").ok().flatten().as_deref() == Some("keyboard") {
        let (step, kp, kd, f_max) = KEYBOARD_DEFAULT;
        OperatorSpec::Keyboard {
            step,
            kp: vec![kp; DIM],
            kd: vec![kd; DIM],
            f_max: vec![f_max; DIM],
        }
    } else {
        parse_operator(r)?
    };
    let downlink_every = r.opt_u64("downlink_every")?.unwrap_or(1);
    if downlink_every == 0 {
        return Err(r.error("downlink_every", "0: expected a number of ticks >= 1"));
    }
    let substeps = crate::kinds::parse_substeps(r, 4)?;
    Ok(Kind::new(SmmsMasterSpec {
        slaves,
        gains,
        kd,
        device_mass,
        device_damping,
        q0,
        virtual_mass,
        kp_bar,
        kv_bar,
        formations,
        operator,
        downlink_every,
        substeps,
    }))
}

/// The `operator` table: a scripted path or a keyboard hand.
fn parse_operator(r: &Reader) -> Result<OperatorSpec, ConfigError> {
    let o = r.table("operator")?;
    let operator = match o.str("model")?.as_str() {
        "path" => {
            let mut path = Vec::new();
            let rows = o
                .opt_matrix("path", DIM + 1)?
                .ok_or_else(|| o.error("path", "missing (rows [t, x, y, z])"))?;
            for (i, row) in rows.iter().enumerate() {
                if i > 0 && row[0] <= rows[i - 1][0] {
                    return Err(o.error("path", format!("row {i}: times must increase")));
                }
                path.push((row[0], row[1..].to_vec()));
            }
            if path.is_empty() {
                return Err(o.error("path", "give at least one waypoint"));
            }
            let f_max = diag(
                &o,
                "f_max",
                "Theorem 6.2.2 (ii) assumes a bounded operator force",
            )?;
            OperatorSpec::Path(PathOperator {
                path,
                kp: diag(&o, "kp", "the hand's stiffness must be > 0")?,
                kd: o.vec_len("kd", DIM)?,
                f_max,
            })
        }
        "keyboard" => {
            let step = o.positive("step")?;
            OperatorSpec::Keyboard {
                step,
                kp: diag(&o, "kp", "the hand's stiffness must be > 0")?,
                kd: o.vec_len("kd", DIM)?,
                f_max: diag(
                    &o,
                    "f_max",
                    "Theorem 6.2.2 (ii) assumes a bounded operator force",
                )?,
            }
        }
        other => {
            return Err(o.error(
                "model",
                format!("unknown operator \"{other}\" (known: path, keyboard)"),
            ))
        }
    };
    o.finish()?;
    Ok(operator)
}

/// The largest delay of the routes a key crossed on its way to `key`
/// (summed over hops), with a jitter margin: the exact bound of uniform
/// jitter, 3σ for the unbounded distributions (exceeded by about one
/// sample in 740 for normal jitter; the certificate says so); and what a
/// shared network the route crosses adds at most (its medium's worst case
/// and guard, [`crate::graph::net_bounds`]). Err: a route whose delay has
/// no such bound (a network that gives none, named with its route).
pub fn route_delay(
    nodes: &[NodeSpec],
    bounds: &NetBounds,
    key: &str,
) -> Result<(f64, Vec<String>), String> {
    let mut total = 0.0;
    let mut notes = Vec::new();
    for r in crate::graph::routes_into(nodes, key)? {
        let imp = &r.imp;
        total += imp.delay.max_delay();
        if let Some(j) = &imp.jitter {
            let m = imp.jitter_margin();
            total += m;
            notes.push(format!(
                "{} -> {}: jitter margin {m:.4} s ({})",
                r.from,
                r.to,
                if j.dist == JitterDist::Uniform {
                    "its bound"
                } else {
                    "3 sigma"
                }
            ));
        }
        let net = bounds.extra(r)?;
        if let Some(b) = bounds.get(&r.to) {
            total += net;
            let how = b.net.as_ref().map(|x| x.1).unwrap_or_default();
            notes.push(format!(
                "{} -> {}: network {} adds up to {net:.6} s ({how}, its guard included)",
                r.from, r.to, b.network
            ));
        }
    }
    Ok((total, notes))
}

/// The configured round trip T_mi + T_im of every slave (margins included).
pub fn round_trips(spec: &SmmsMasterSpec, g: &Graph) -> Result<Vec<f64>, String> {
    let me = g
        .nodes
        .iter()
        .find(|n| n.kind.get::<SmmsMasterSpec>().is_some_and(|s| s == spec))
        .ok_or("the SMMS master is not in the graph")?;
    let uplinks = me.input_list("slaves");
    let mut out = Vec::new();
    for (i, plant) in spec.slaves.iter().enumerate() {
        let down = coord_key_of(&g.nodes, &me.name, plant)?;
        let b = g.net_bounds();
        out.push(route_delay(&g.nodes, b, &down)?.0 + route_delay(&g.nodes, b, &uplinks[i])?.0);
    }
    Ok(out)
}

/// The key slave `plant`'s controller reads the master's coordination on:
/// the key of a `coord` input whose origin is this master's
/// `<master>/coord_<plant>` output (the slave's check insists on that
/// origin), found without knowing the slave controller's kind.
fn coord_key_of(nodes: &[NodeSpec], master: &str, plant: &str) -> Result<String, String> {
    let origin = format!("{master}/coord_{plant}");
    nodes
        .iter()
        .flat_map(|n| n.input_list("coord"))
        .find(|k| trace_origin(nodes, k).as_deref() == Some(origin.as_str()))
        .ok_or_else(|| format!("no smms slave controller drives {plant}"))
}

/// Every condition the master's graph must meet: (6.3) per slave with its
/// configured round trip, and the haptic coupling's passivity.
pub fn conditions(
    me: &NodeSpec,
    spec: &SmmsMasterSpec,
    nodes: &[NodeSpec],
    bounds: &NetBounds,
) -> Result<Vec<Condition>, String> {
    let mut out = Vec::new();
    let uplinks = me.input_list("slaves");
    if uplinks.len() != spec.slaves.len() {
        return Err(format!(
            "input `slaves` has {} keys, `slaves` names {} slaves",
            uplinks.len(),
            spec.slaves.len()
        ));
    }
    for (i, plant) in spec.slaves.iter().enumerate() {
        let needs = |e: String| {
            format!("(6.3) needs a bound of slave {plant}'s round trip T_mi + T_im: {e}")
        };
        let (t_mi, _) =
            route_delay(nodes, bounds, &coord_key_of(nodes, &me.name, plant)?).map_err(needs)?;
        let (t_im, _) = route_delay(nodes, bounds, &uplinks[i]).map_err(needs)?;
        out.extend(dissipation_conditions(
            plant,
            &spec.kd[i],
            &spec.gains.kp,
            t_mi + t_im,
        ));
    }
    let period = me.period().unwrap_or(f64::NAN);
    out.extend(haptic_passivity_conditions(
        &spec.device_damping,
        &spec.kp_bar,
        &spec.kv_bar,
        period,
    ));
    Ok(out)
}

impl KindSpec for SmmsMasterSpec {
    fn entry(&self) -> &'static KindEntry {
        &ENTRY
    }
    fn output_message(&self, port: &str) -> Option<crate::msg::MessageDecl> {
        crate::msg::MessageDecl::of_body(match port {
            "monitor" => "smms_master",
            p if p.starts_with("coord_") => "coordination",
            _ => return None,
        })
    }
    fn outputs(&self, node: &str) -> Vec<(String, String)> {
        let mut v: Vec<(String, String)> = self
            .slaves
            .iter()
            .map(|s| (format!("coord_{s}"), format!("{node}/coord_{s}")))
            .collect();
        v.push(("monitor".into(), format!("{node}/monitor")));
        v
    }
    fn input_ports(&self) -> Vec<PortDecl> {
        vec![PortDecl::many("slaves")]
    }
    fn check(&self, me: &NodeSpec, cx: &CheckCtx) -> Result<(), ConfigError> {
        for s in &self.slaves {
            match cx.node(s) {
                Some(n)
                    if n.kind
                        .ask::<crate::kinds::plant::PlantFacts>()
                        .is_some_and(|p| p.dof == DIM) => {}
                Some(_) => {
                    return Err(cx.table.error(
                        "slaves",
                        format!(
                        "{s} is not a 3-coordinate plant (the slaves of Chapter 6 move in x, y, z)"
                    ),
                    ))
                }
                None => return Err(cx.table.error("slaves", format!("no node named \"{s}\""))),
            }
        }
        let conds =
            conditions(me, self, cx.nodes, cx.bounds).map_err(|e| cx.table.error("slaves", e))?;
        if let Some(c) = conds.iter().find(|c| !c.holds) {
            let (field, why) = if c.name.starts_with("(6.3)") {
                (
                    "kd",
                    " (with the delays configured on the channel routes, jitter margin included)",
                )
            } else {
                (
                    "kv_bar",
                    " (the haptic coupling, sampled at the master's rate, would not be passive)",
                )
            };
            return Err(cx.table.error(
                field,
                format!("{} fails: {:.6} vs {:.6}{why}", c.name, c.lhs, c.rhs),
            ));
        }
        Ok(())
    }
    fn build(&self, me: &NodeSpec, g: &Graph) -> Result<Box<dyn NodeLogic>, String> {
        let mut l = SmmsMasterLogic::new(me, self);
        let w = self.weights_of(&me.name, &g.nodes);
        // every weight 1 (one master per slave): the text's (1/N) Σ, as is
        if w.iter().any(|x| *x != 1.0) {
            l.v.weights = w;
        }
        Ok(Box::new(l))
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
}

/// One RK4 step of a point mass q̈ = a(q, q̇), in place; `a` writes q̈ into
/// its third argument.
pub fn rk4_point(q: &mut [f64], qd: &mut [f64], h: f64, a: impl Fn(&[f64], &[f64], &mut [f64])) {
    let n = q.len();
    if n == 0 {
        return;
    }
    // the stages on the stack for the Cartesian points (n = 3), on the
    // heap beyond: q0 v0 q2 v2 q3 v3 q4 v4 a1 a2 a3 a4
    let (mut stack, mut heap) = ([0.0; 12 * DIM], Vec::new());
    let buf: &mut [f64] = if 12 * n <= stack.len() {
        &mut stack[..12 * n]
    } else {
        heap.resize(12 * n, 0.0);
        &mut heap
    };
    let mut parts = buf.chunks_exact_mut(n);
    let mut next = || parts.next().expect("12 parts");
    let (q0, v0, q2, v2) = (next(), next(), next(), next());
    let (q3, v3, q4, v4) = (next(), next(), next(), next());
    let (a1, a2, a3, a4) = (next(), next(), next(), next());
    let add = |out: &mut [f64], x: &[f64], d: &[f64], s: f64| {
        for k in 0..n {
            out[k] = x[k] + s * d[k];
        }
    };
    q0.copy_from_slice(q);
    v0.copy_from_slice(qd);
    a(q0, v0, a1);
    add(q2, q0, v0, h / 2.0);
    add(v2, v0, a1, h / 2.0);
    a(q2, v2, a2);
    add(q3, q0, v2, h / 2.0);
    add(v3, v0, a2, h / 2.0);
    a(q3, v3, a3);
    add(q4, q0, v3, h);
    add(v4, v0, a3, h);
    a(q4, v4, a4);
    for k in 0..n {
        q[k] = q0[k] + h / 6.0 * (v0[k] + 2.0 * v2[k] + 2.0 * v3[k] + v4[k]);
        qd[k] = v0[k] + h / 6.0 * (a1[k] + 2.0 * a2[k] + 2.0 * a3[k] + a4[k]);
    }
}

pub struct SmmsMasterLogic {
    spec: SmmsMasterSpec,
    v: VirtualHelicopter,
    timing: LoopTiming,
    q_m: Vec<f64>,
    qd_m: Vec<f64>,
    q_v: Vec<f64>,
    qd_v: Vec<f64>,
    /// Each slave's state as it last arrived.
    slaves: Vec<Option<(Vec<f64>, Vec<f64>)>>,
    ticks: u64,
    /// The hand: the scripted path, or for the keyboard operator a path of
    /// one waypoint at the commanded position.
    hand: PathOperator,
    keys: KeyDecoder,
}

impl SmmsMasterLogic {
    pub fn new(me: &NodeSpec, spec: &SmmsMasterSpec) -> Self {
        Self {
            v: spec.virtual_helicopter(),
            timing: LoopTiming::of(me),
            q_m: spec.q0.clone(),
            qd_m: vec![0.0; DIM],
            q_v: spec.q0.clone(),
            qd_v: vec![0.0; DIM],
            slaves: vec![None; spec.slaves.len()],
            ticks: 0,
            hand: match &spec.operator {
                OperatorSpec::Path(p) => p.clone(),
                OperatorSpec::Keyboard { kp, kd, f_max, .. } => PathOperator {
                    path: vec![(0.0, spec.q0.clone())],
                    kp: kp.clone(),
                    kd: kd.clone(),
                    f_max: f_max.clone(),
                },
            },
            keys: KeyDecoder::default(),
            spec: spec.clone(),
        }
    }
}

impl NodeLogic for SmmsMasterLogic {
    fn timing(&self) -> Option<LoopTiming> {
        Some(self.timing)
    }
    fn wants_terminal(&self) -> bool {
        matches!(self.spec.operator, OperatorSpec::Keyboard { .. })
    }
    fn on_terminal(&mut self, bytes: &[u8]) {
        if let OperatorSpec::Keyboard { step, .. } = self.spec.operator {
            for k in self.keys.feed(bytes) {
                apply_key(&mut self.hand.path[0].1, k, step);
            }
        }
    }
    fn on_message(&mut self, _now: f64, input: usize, env: &Envelope) -> Result<(), String> {
        match (&env.body, self.slaves.get_mut(input)) {
            (Body::State { q, qd, .. }, Some(slot)) if q.len() == DIM && qd.len() == DIM => {
                *slot = Some((q.clone(), qd.clone()));
                Ok(())
            }
            (b, _) => Err(format!(
                "the SMMS master takes a slave's 3-D state on input {input}, not {}",
                b.kind()
            )),
        }
    }
    fn on_tick(&mut self, t: f64, out: &mut Vec<Emit>) {
        let n = self.spec.slaves.len();
        let (q_m, qd_m) = (self.q_m.clone(), self.qd_m.clone());
        // the coupling force from this tick's samples, held over the period
        let f_c = self
            .v
            .coupling_on_master(&q_m, &qd_m, &self.q_v, &self.qd_v);
        let op = &self.hand;
        let f_h = op.force(t, &q_m, &qd_m);
        let gamma = self.spec.gamma_at(t).to_vec();
        if self.ticks.is_multiple_of(self.spec.downlink_every) {
            for (i, g) in gamma.iter().enumerate() {
                out.push(Emit::Body {
                    port: i,
                    body: Body::Coordination {
                        q: self.q_v.clone(),
                        qd: self.qd_v.clone(),
                        gamma: g.clone(),
                    },
                });
            }
        }
        out.push(Emit::Body {
            port: n,
            body: Body::SmmsMaster {
                q_m: q_m.clone(),
                qd_m: qd_m.clone(),
                q_v: self.q_v.clone(),
                qd_v: self.qd_v.clone(),
                f_h,
                f_c: f_c.clone(),
                reference: op.reference(t),
                gamma: gamma.concat(),
            },
        });
        self.ticks += 1;
        let h = self.timing.period / self.spec.substeps as f64;
        // the virtual helicopter against the held device samples and the
        // slaves' states as they arrived
        let v = &self.v;
        let slaves = &self.slaves;
        for _ in 0..self.spec.substeps {
            rk4_point(&mut self.q_v, &mut self.qd_v, h, |q, qd, a| {
                let mut f = [0.0; DIM];
                v.slaves_force_into(q, qd, slaves, &mut f);
                v.accel_into(&f, &q_m, &qd_m, q, qd, a)
            });
        }
        // the device: the hand acts continuously, the coupling is held
        let (m, b) = (self.spec.device_mass, &self.spec.device_damping);
        for s in 0..self.spec.substeps {
            let t0 = t + s as f64 * h;
            // the hand's reference at the sub-step's start, for its stages
            let r = op.reference(t0);
            rk4_point(&mut self.q_m, &mut self.qd_m, h, |q, qd, a| {
                for k in 0..DIM {
                    a[k] = (op.force_at(&r, q, qd, k) + f_c[k] - b[k] * qd[k]) / m;
                }
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rk4_point_integrates_a_spring_exactly_enough() {
        // q̈ = -q from (1, 0): q(t) = cos t
        let (mut q, mut v) = (vec![1.0], vec![0.0]);
        for _ in 0..1000 {
            rk4_point(&mut q, &mut v, 1e-3, |q, _, a| a[0] = -q[0]);
        }
        assert!((q[0] - 1f64.cos()).abs() < 1e-10);
        assert!((v[0] + 1f64.sin()).abs() < 1e-10);
    }
}
