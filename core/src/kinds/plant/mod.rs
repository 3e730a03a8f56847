//! Kind `plant`: a Lagrangian plant (2.3) integrated with RK4 under a held
//! input. It takes a wave (τ = √(2b) w, (3.10)) or a torque on `command`,
//! and publishes its state with the applied wave echoed (3.41) on `state`;
//! with a wall it also reads the contact force (Chapter 5).

use super::{from_json, own_ports, Kind, KindEntry, KindSpec, ParseCtx, PortDecl};
use crate::config::{ConfigError, Reader};
use crate::dynamics::{ModelSpec, Rk4Plant, Wall};
use crate::graph::{Graph, NodeSpec};
use crate::laws::passivity::{LineReceiver, LineSender, Remedy};
use crate::laws::scattering;
use crate::msg::{Body, Envelope};
use crate::node::{Emit, LoopTiming, NodeLogic};
use nalgebra::DVector;
use serde::{Deserialize, Serialize};
use std::any::Any;

pub static ENTRY: KindEntry = KindEntry {
    name: "plant",
    kind: "plant",
    select: None,
    binary: "plant-node",
    periodic: true,
    parse,
    from_json: from_json::<PlantSpec>,
    doc: "Lagrangian plant (model + parameters), wave or torque in, state out",
};

/// What a plant tells the controllers, teams and metrics that ask
/// (`node.kind.ask::<PlantFacts>()`): how many coordinates it has, the
/// dissipation bound ρ of (2.2) it advertises (Theorem 3.3.1's b < ρ),
/// its model's name and parameters, where it starts, and its inertia there.
/// lagnet's plant kind offers it; a plant kind of one's own offers it to be
/// driven by lagnet's controllers of Chapters 3, 4, 6, 7 and 8.
#[derive(Debug, Clone, PartialEq)]
pub struct PlantFacts {
    pub dof: usize,
    pub rho: f64,
    pub model: String,
    /// The model's parameters by name (`mass`, `drag_quadratic`, ...), as
    /// the graph gives them.
    pub params: std::collections::BTreeMap<String, f64>,
    /// The initial state q(0), q̇(0).
    pub q0: Vec<f64>,
    pub qd0: Vec<f64>,
    /// The inertia matrix M(q(0)), row by row (Chapter 8's bounds on the
    /// eigenvalues of M); `Err` says why the model could not give it.
    pub inertia_q0: Result<Vec<Vec<f64>>, String>,
    /// A bound the plant itself keeps on its speed, ‖q̇‖ <= it, by its
    /// actuators' limits (the unicycle's look-ahead point); `None`: the
    /// plant promises none (a Lagrangian model moves as fast as its input
    /// drives it). Chapter 8's Δ may rest on it instead of on the energy.
    pub speed_limit: Option<f64>,
}

impl PlantFacts {
    /// A parameter of the model, 0 when the graph does not give it.
    pub fn param(&self, name: &str) -> f64 {
        self.params.get(name).copied().unwrap_or(0.0)
    }

    /// The largest and smallest eigenvalue of M(q(0)).
    pub fn inertia_eigen_range(&self) -> Result<(f64, f64), String> {
        let rows = self.inertia_q0.as_ref().map_err(|e| e.clone())?;
        let n = rows.len();
        let m = nalgebra::DMatrix::from_fn(n, n, |i, j| rows[i][j]);
        let e = m.symmetric_eigen().eigenvalues;
        Ok((e.max(), e.min()))
    }
}

/// Which velocity a plant's returning wave v = w - √(2b) q̇ (3.11) is made
/// of, as the node that sends its command asks (`KindSpec::offer`; a
/// source that says nothing gets `Sampled`, the text's form).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum ReturnVelocity {
    /// The velocity at the tick, with the wave about to be applied: (3.11)
    /// evaluated at the sample instant.
    #[default]
    Sampled,
    /// The mean velocity over the period that just ended, (q(t_k) -
    /// q(t_k-1))/h, with the wave applied over it: the state at t_k
    /// carries that wave as `w` and that mean as `qd`, so the returning
    /// wave it encodes integrates exactly to the distance moved,
    /// Σ v h = Σ w h - √(2b) (q(t_k) - q(0)) (no quadrature error of the
    /// held samples: the sampled form of the identity (4.21) then holds).
    /// The plant stays passive: over a period ½(w² - v²) h = √(2b) w Δq -
    /// b q̄̇² h, and b q̄̇² h ≤ b ∫ q̇² dt (Jensen), which the plant's own
    /// dissipation ρ > b covers as in continuous time.
    PeriodMean,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlantSpec {
    pub model: ModelSpec,
    /// Generalized coordinates of the model (its dof).
    pub dof: usize,
    /// The model's dissipation bound ρ of (2.2), for stability checks.
    pub rho: f64,
    pub q0: Vec<f64>,
    pub qd0: Vec<f64>,
    pub substeps: usize,
    /// A wall the plant can touch, with its force sensor.
    pub wall: Option<Wall>,
    /// How the commanded generalized force reaches a model with an input
    /// map B(q) (the omni-wheels of (4.29)).
    pub input_map: InputMap,
    /// How the plant treats the wave line it reads (`laws::passivity`).
    #[serde(default)]
    pub passivity: Remedy,
}

/// Actuation of a model whose input enters through B(q).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum InputMap {
    /// The model has no input map: the command is the generalized force.
    Direct,
    /// (4.30) as printed: the wheels get û = B(q̂)⁻¹u with q̂ the
    /// configuration the controller measured (echoed in the wave, so
    /// q̂ = q(t - T1 - T2)); the plant feels B(q(t)) û ≈ u while the heading
    /// varies slowly. Until a wave with q̂ arrives the plant uses `Exact`.
    Delayed,
    /// The vehicle inverts B with its own current configuration: the plant
    /// feels exactly u.
    Exact,
}

fn parse(r: &Reader, cx: &ParseCtx) -> Result<Kind, ConfigError> {
    let model = ModelSpec::parse(r, "model")?;
    let passivity = super::parse_remedy(r, cx)?;
    let m = model.build().map_err(|e| r.error("model", e.to_string()))?;
    let (n, rho) = (m.dof(), m.rho());
    let name = &model.name;
    let vec_of = |key: &str| -> Result<Vec<f64>, ConfigError> {
        let v = r.opt_vec_f64(key)?.unwrap_or_else(|| vec![0.0; n]);
        if v.len() != n {
            return Err(r.error(
                key,
                format!("has {} entries, model {name} has {n} coordinates", v.len()),
            ));
        }
        Ok(v)
    };
    let q0 = vec_of("q0")?;
    let qd0 = vec_of("qd0")?;
    let substeps = super::parse_substeps(r, 4)?;
    let wall = parse_wall(r, n)?;
    let has_map = m.input_map(&DVector::from_vec(q0.clone())).is_some();
    let input_map = match (r.opt_str("input_map")?.as_deref(), has_map) {
        (None, false) => InputMap::Direct,
        (None | Some("delayed"), true) => InputMap::Delayed,
        (Some("exact"), true) => InputMap::Exact,
        (Some(x), true) => {
            return Err(r.error(
                "input_map",
                format!("unknown input map \"{x}\" (known: delayed (4.30), exact)"),
            ))
        }
        (Some(_), false) => {
            return Err(r.error(
                "input_map",
                format!("model {name} takes the generalized force directly: it has no input map"),
            ))
        }
    };
    Ok(Kind::new(PlantSpec {
        model,
        dof: n,
        rho,
        q0,
        qd0,
        substeps,
        wall,
        input_map,
        passivity,
    }))
}

fn parse_wall(r: &Reader, n: usize) -> Result<Option<Wall>, ConfigError> {
    let Some(w) = r.opt_table("wall")? else {
        return Ok(None);
    };
    let point = w.vec_len("point", n)?;
    let normal = w.vec_len("normal", n)?;
    let norm = normal.iter().map(|x| x * x).sum::<f64>().sqrt();
    if norm == 0.0 {
        return Err(w.error("normal", "the wall normal cannot be zero"));
    }
    let stiffness = w.f64("stiffness")?;
    let damping = w.f64_or("damping", 0.0)?;
    if stiffness <= 0.0 || damping < 0.0 {
        return Err(w.error("stiffness", "need stiffness > 0 and damping >= 0"));
    }
    w.finish()?;
    Ok(Some(Wall {
        point,
        normal: normal.iter().map(|x| x / norm).collect(),
        stiffness,
        damping,
    }))
}

impl KindSpec for PlantSpec {
    fn entry(&self) -> &'static KindEntry {
        &ENTRY
    }
    fn output_message(&self, port: &str) -> Option<crate::msg::MessageDecl> {
        crate::msg::MessageDecl::of_body(match port {
            "state" => "state",
            _ => return None,
        })
    }
    fn model_name(&self) -> Option<&str> {
        Some(&self.model.name)
    }
    fn offer(&self, what: std::any::TypeId) -> Option<Box<dyn Any>> {
        super::offer_one(what, || PlantFacts {
            dof: self.dof,
            rho: self.rho,
            model: self.model.name.clone(),
            params: self.model.params.clone(),
            q0: self.q0.clone(),
            qd0: self.qd0.clone(),
            inertia_q0: self
                .model
                .build()
                .map(|m| {
                    let mm = m.inertia(&DVector::from_vec(self.q0.clone()));
                    (0..mm.nrows())
                        .map(|i| mm.row(i).iter().copied().collect())
                        .collect()
                })
                .map_err(|e| e.to_string()),
            speed_limit: None,
        })
    }
    fn outputs(&self, node: &str) -> Vec<(String, String)> {
        own_ports(node, &["state"])
    }
    fn input_ports(&self) -> Vec<PortDecl> {
        vec![PortDecl::one("command")]
    }
    fn wave_outputs(&self) -> Vec<String> {
        vec!["state".into()]
    }
    fn wave_inputs(&self) -> &'static [&'static str] {
        &["command"]
    }
    fn remedy(&self) -> Remedy {
        self.passivity
    }
    fn build(&self, me: &NodeSpec, g: &Graph) -> Result<Box<dyn NodeLogic>, String> {
        Ok(Box::new(PlantLogic::new(me, self)?.wired(me, g)))
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
}

/// What the node that sends plant `me` its command (through the routes)
/// asks its returning wave to be made of; `Sampled` if it says nothing.
pub fn return_velocity_of(me: &NodeSpec, g: &Graph) -> ReturnVelocity {
    me.input_key("command")
        .and_then(|k| g.origin_of(&k))
        // (the graph's index of publishers: asking every node for its
        // outputs per plant was quadratic in the agents)
        .and_then(|origin| g.publisher_of(&origin).map(|(n, _)| n))
        .and_then(|n| n.kind.ask::<ReturnVelocity>())
        .unwrap_or_default()
}

/// What a plant node moves: the generalized coordinates its state
/// reports, and how it advances one period under a held generalized
/// force. lagnet's `plant` kind moves a Lagrangian model
/// ([`LagrangianBody`]); another plant kind (the `unicycle`'s look-ahead
/// point) gives its own and keeps [`PlantLogic`]'s wave port: the line
/// and its remedy, the echoed wave (3.41), the returning wave's velocity
/// ([`ReturnVelocity`]), the energy sent, the safe action.
pub trait Mechanism: Send {
    /// q, of the model's dof entries.
    fn q(&self) -> &DVector<f64>;
    /// q̇.
    fn qd(&self) -> &DVector<f64>;
    /// The force sensor's reading at the sample (zeros without one).
    fn sensed_force(&self) -> Vec<f64>;
    /// Advance one period `h` under the held generalized force `tau`;
    /// `q_hat` is the configuration the controller echoed with its wave
    /// ((4.30)), if it echoes one.
    fn advance(&mut self, tau: &DVector<f64>, q_hat: Option<&DVector<f64>>, h: f64);
    /// What the node publishes on its further ports (1, 2, ...) at a
    /// tick, after `state` (port 0) and before it advances.
    fn emit_more(&self, _out: &mut Vec<Emit>) {}
}

/// A Lagrangian model (2.3) integrated by RK4, with its wall and its
/// input map: what the `plant` kind moves.
pub struct LagrangianBody {
    plant: Rk4Plant,
    wall: Option<Wall>,
    /// A second copy of the model for the input map inside the step.
    map: Option<(InputMap, Box<dyn crate::dynamics::LagrangianModel>)>,
}

impl LagrangianBody {
    pub fn new(p: &PlantSpec) -> Result<Self, String> {
        let model = p.model.build().map_err(|e| e.to_string())?;
        Ok(Self {
            plant: Rk4Plant::new(
                model,
                DVector::from_vec(p.q0.clone()),
                DVector::from_vec(p.qd0.clone()),
                p.substeps,
            ),
            wall: p.wall.clone(),
            map: match p.input_map {
                InputMap::Direct => None,
                m => Some((m, p.model.build().map_err(|e| e.to_string())?)),
            },
        })
    }
}

impl Mechanism for LagrangianBody {
    fn q(&self) -> &DVector<f64> {
        &self.plant.state.q
    }
    fn qd(&self) -> &DVector<f64> {
        &self.plant.state.qd
    }
    fn sensed_force(&self) -> Vec<f64> {
        let s = &self.plant.state;
        match &self.wall {
            Some(w) => w.force(&s.q, &s.qd).data.into(),
            None => vec![0.0; s.q.len()],
        }
    }
    fn advance(&mut self, tau: &DVector<f64>, q_hat: Option<&DVector<f64>>, h: f64) {
        // (4.30) as printed: wheel forces from the echoed q̂, felt through
        // B(q(t)) continuously within the step
        if let (Some((InputMap::Delayed, model)), Some(q_hat)) = (&self.map, q_hat) {
            let u_hat = model.input_map(q_hat).and_then(|b| b.lu().solve(tau));
            if let Some(u_hat) = u_hat {
                let zero = DVector::zeros(tau.len());
                let wall = self.wall.clone();
                self.plant.step_with(&zero, h, |q, qd| {
                    let mut f = model.input_force(q, &u_hat);
                    if let Some(w) = &wall {
                        f += w.force(q, qd);
                    }
                    f
                });
                return;
            }
        }
        match &self.wall {
            // the contact force acts continuously within the step
            Some(wall) => self.plant.step_with(tau, h, |q, qd| wall.force(q, qd)),
            None => self.plant.step(tau, h),
        }
    }
}

/// The plant: applies the latest input (zero-order hold, or what the wave
/// line's remedy gives) to its mechanism and publishes its state with the
/// applied wave echoed.
pub struct PlantLogic<M: Mechanism = LagrangianBody> {
    body: M,
    /// Coordinates of the mechanism.
    n: usize,
    timing: LoopTiming,
    tau: DVector<f64>,
    w: DVector<f64>,
    /// The wave line in (`None` until a wave arrives: a plant driven by
    /// torques has none) and the returning line's energy out.
    line: Option<LineReceiver>,
    remedy: Remedy,
    sent: LineSender,
    /// Impedance per coordinate of the applied wave (0 before any).
    b: Vec<f64>,
    /// q̂ echoed by the controller with the wave, for (4.30).
    q_hat: Option<DVector<f64>>,
    /// What the returning wave is made of ([`ReturnVelocity`]).
    pub return_velocity: ReturnVelocity,
    /// `PeriodMean`: the wave and impedance applied over the period that
    /// is ending, and q at its start (None before the first tick).
    last: Option<(DVector<f64>, Vec<f64>, DVector<f64>)>,
    /// `PeriodMean`: the mean velocity over the period that is ending
    /// (kept from tick to tick, as `last` is: a tick allocates only the
    /// state it publishes).
    mean_qd: DVector<f64>,
}

impl PlantLogic {
    pub fn new(spec: &NodeSpec, p: &PlantSpec) -> Result<Self, String> {
        Ok(PlantLogic::of(LagrangianBody::new(p)?, spec, p.passivity))
    }
}

impl<M: Mechanism> PlantLogic<M> {
    /// The plant node of node `spec` moving `body`, its wave line treated
    /// by `remedy`.
    pub fn of(body: M, spec: &NodeSpec, remedy: Remedy) -> Self {
        let n = body.q().len();
        Self {
            body,
            n,
            timing: LoopTiming::of(spec),
            tau: DVector::zeros(n),
            w: DVector::zeros(n),
            line: None,
            remedy,
            sent: LineSender::default(),
            b: vec![0.0; n],
            q_hat: None,
            return_velocity: ReturnVelocity::Sampled,
            last: None,
            mean_qd: DVector::zeros(n),
        }
    }

    /// Set up as [`KindSpec::build`] does for a plant node `me` of graph
    /// `g`: the returning wave the sender of its command asks for, and the
    /// receiving end of a wave line from the start when one feeds it (so
    /// every state carries the line's figures: a fixed shape).
    pub fn wired(mut self, me: &NodeSpec, g: &Graph) -> Self {
        // what the node that sends the command wants the returning wave
        // made of (the Chapter 4 coordinator's exact sampling asks for
        // period means)
        self.return_velocity = return_velocity_of(me, g);
        if !g.wave_lines_into(me).is_empty() {
            self.line = Some(LineReceiver::new(self.remedy));
        }
        self
    }

    /// The mechanism.
    pub fn body(&self) -> &M {
        &self.body
    }
}

impl<M: Mechanism> NodeLogic for PlantLogic<M> {
    /// The certificate of the wave line the plant reads, if it reads one.
    fn report(&self) -> serde_json::Value {
        match &self.line {
            Some(l) => crate::laws::passivity::report(&[(0, l)]),
            None => serde_json::Value::Null,
        }
    }
    fn timing(&self) -> Option<LoopTiming> {
        Some(self.timing)
    }
    /// Safe action: a plant whose command went stale applies no input
    /// (zero torque, zero wave) until a command arrives again, instead of
    /// holding a command that may be arbitrarily old.
    fn on_stale(&mut self, _input: usize, stale: bool) {
        if let Some(l) = &mut self.line {
            l.set_stale(stale);
        }
        if stale {
            let n = self.n;
            self.tau = DVector::zeros(n);
            self.w = DVector::zeros(n);
        }
    }
    fn on_message(&mut self, _now: f64, _input: usize, env: &Envelope) -> Result<(), String> {
        let n = self.n;
        match &env.body {
            Body::Wave { w, b, q_hat, e } => {
                if w.len() != n {
                    return Err(format!(
                        "wave with {} entries for a {n}-coordinate plant",
                        w.len()
                    ));
                }
                if !(b.len() == 1 || b.len() == n) || b.iter().any(|x| *x <= 0.0) {
                    return Err(format!("wave impedance {b:?}: one entry or {n}, each > 0"));
                }
                if !(q_hat.is_empty() || q_hat.len() == n) {
                    return Err(format!(
                        "q_hat with {} entries for a {n}-coordinate plant",
                        q_hat.len()
                    ));
                }
                // the line decides what is applied at the tick (w, b, tau
                // have n entries from the start: a wave allocates nothing)
                let remedy = self.remedy;
                self.line
                    .get_or_insert_with(|| LineReceiver::new(remedy))
                    .accept(super::arrival(env, *e, w));
                for j in 0..n {
                    self.b[j] = scattering::impedance(b, j);
                }
                if !q_hat.is_empty() {
                    self.q_hat = Some(DVector::from_column_slice(q_hat));
                }
            }
            Body::Torque { tau } => {
                if tau.len() != n {
                    return Err(format!(
                        "torque with {} entries for a {n}-coordinate plant",
                        tau.len()
                    ));
                }
                self.tau = DVector::from_vec(tau.clone());
                self.w = DVector::zeros(n);
                self.b = vec![0.0; n];
            }
            other => {
                return Err(format!(
                    "a plant takes wave or torque, not {}",
                    other.kind()
                ))
            }
        }
        Ok(())
    }
    fn on_tick(&mut self, now: f64, out: &mut Vec<Emit>) {
        let h = self.timing.period;
        // PeriodMean: what was applied over the period now ending, and the
        // mean velocity over it (before the line gives this period's wave);
        // on the first tick nothing was applied yet, and the velocity is
        // the initial one
        let period_mean = self.return_velocity == ReturnVelocity::PeriodMean;
        if period_mean {
            let q = self.body.q();
            if self.mean_qd.len() != q.len() {
                self.mean_qd = DVector::zeros(q.len());
            }
            match &self.last {
                Some((_, _, q_start)) if q_start.len() == q.len() => {
                    for ((m, a), s) in self.mean_qd.iter_mut().zip(q.iter()).zip(q_start.iter()) {
                        // (q - q_start) / h, element by element
                        *m = (a - s) / h;
                    }
                }
                _ => self.mean_qd.copy_from(self.body.qd()),
            }
        }
        // (the first tick's applied wave: none; the line's tick below
        // changes `w`, not `b`)
        let w_first = if period_mean && self.last.is_none() {
            vec![0.0; self.w.len()]
        } else {
            Vec::new()
        };
        // the wave applied over this period: the line's output
        let line = self.line.as_mut().map(|l| {
            let t = l.tick(now, h, self.w.as_mut_slice());
            for j in 0..self.w.len() {
                // (3.10), (4.11), per coordinate
                self.tau[j] = scattering::plant_tau(self.b[j], self.w[j]);
            }
            l.line_values(&t).to_vec()
        });
        let (q, qd) = (self.body.q(), self.body.qd());
        // the returning wave v = w - √(2b) q̇ (3.11) enters its line now:
        // of the wave about to be applied and the velocity now (Sampled),
        // or of the period that ended (PeriodMean)
        let (w_rep, b_rep, qd_rep): (&[f64], &[f64], &[f64]) = match (period_mean, &self.last) {
            (true, Some((w, b, _))) => (w.as_slice(), b.as_slice(), self.mean_qd.as_slice()),
            (true, None) => (&w_first, self.b.as_slice(), self.mean_qd.as_slice()),
            (false, _) => (self.w.as_slice(), self.b.as_slice(), qd.as_slice()),
        };
        let e = if line.is_some() {
            let sq = scattering::return_wave_power(b_rep, w_rep, qd_rep);
            self.sent.send(sq, h)
        } else {
            0.0
        };
        // the force sensor reads the environment's reaction at the sample time
        let f = self.body.sensed_force();
        out.push(Emit::Body {
            port: 0,
            body: Body::State {
                q: q.as_slice().to_vec(),
                qd: qd_rep.to_vec(),
                w: w_rep.to_vec(),
                b: b_rep.to_vec(),
                f,
                e,
                line: line.unwrap_or_default(),
            },
        });
        if period_mean {
            // what this period applies, and q at its start, in place
            match &mut self.last {
                Some((w, b, q_start)) if w.len() == self.w.len() && q_start.len() == q.len() => {
                    w.copy_from(&self.w);
                    b.clear();
                    b.extend_from_slice(&self.b);
                    q_start.copy_from(q);
                }
                last => *last = Some((self.w.clone(), self.b.clone(), q.clone())),
            }
        }
        self.body.emit_more(out);
        self.body
            .advance(&self.tau, self.q_hat.as_ref(), self.timing.period);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `ReturnVelocity::PeriodMean` changes what a state reports, not how
    /// the plant moves: at tick k+1 it carries the wave the `Sampled`
    /// plant applied from tick k and the mean velocity over that period,
    /// so the returning wave it encodes integrates to the distance moved.
    #[test]
    fn a_period_mean_state_reports_the_period_that_ended() {
        let src = include_str!("../../../../launch/graphs/mrrc_manipulator.toml");
        let g = Graph::from_toml(&crate::kinds::builtin(), "g.toml", src, &[]).unwrap();
        let me = g.node("plant").unwrap();
        let spec = me.kind.get::<PlantSpec>().unwrap();
        let h = LoopTiming::of(me).period;
        let drive = |mode: ReturnVelocity| -> Vec<(Vec<f64>, Vec<f64>, Vec<f64>)> {
            let mut l = PlantLogic::new(me, spec).unwrap();
            l.line = Some(LineReceiver::new(spec.passivity));
            l.return_velocity = mode;
            let mut out = Vec::new();
            let mut states = Vec::new();
            for k in 0..40u64 {
                let t = k as f64 * h;
                if k % 3 == 0 {
                    let w = vec![(k as f64 * 0.37).sin(), -0.5 + 0.01 * k as f64];
                    let env = Envelope::new(
                        k,
                        "ctl",
                        t,
                        Body::Wave {
                            w,
                            b: vec![0.3],
                            q_hat: vec![],
                            e: 0.0,
                        },
                    );
                    l.on_message(t, 0, &env).unwrap();
                }
                out.clear();
                l.on_tick(t, &mut out);
                for e in &out {
                    if let Emit::Body {
                        body: Body::State { q, qd, w, .. },
                        ..
                    } = e
                    {
                        states.push((q.clone(), qd.clone(), w.clone()));
                    }
                }
            }
            states
        };
        let (sampled, mean) = (
            drive(ReturnVelocity::Sampled),
            drive(ReturnVelocity::PeriodMean),
        );
        assert_eq!(sampled.len(), mean.len());
        for k in 1..sampled.len() {
            // the same motion
            assert_eq!(sampled[k].0, mean[k].0, "tick {k}");
            // the wave applied over [t_k-1, t_k), and the mean velocity
            assert_eq!(mean[k].2, sampled[k - 1].2, "tick {k}");
            for j in 0..2 {
                let qd = (mean[k].0[j] - mean[k - 1].0[j]) / h;
                assert!((mean[k].1[j] - qd).abs() < 1e-12, "tick {k}");
            }
        }
        // who asks what: the Chapter 3 controller says nothing (the
        // text's form); the Chapter 4 coordinator asks for period means
        // unless its sampling is the text's
        assert_eq!(return_velocity_of(me, &g), ReturnVelocity::Sampled);
        let src = include_str!("../../../../launch/graphs/formation_static.toml");
        for (sets, want) in [
            (vec![], ReturnVelocity::PeriodMean),
            (
                vec!["coord.sampling=\"held\"".to_string()],
                ReturnVelocity::Sampled,
            ),
        ] {
            let g = Graph::from_toml(&crate::kinds::builtin(), "f.toml", src, &sets).unwrap();
            for i in 1..=4 {
                let v = g.node(&format!("vehicle{i}")).unwrap();
                assert_eq!(return_velocity_of(v, &g), want, "{sets:?}");
            }
        }
    }
}
