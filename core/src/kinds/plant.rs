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

/// What a plant tells the controllers that ask
/// (`node.kind.ask::<PlantFacts>()`): how many coordinates it has, the
/// dissipation bound ρ of (2.2) it advertises (Theorem 3.3.1's b < ρ), and
/// its model's name. lagnet's plant kind offers it; a plant kind of one's
/// own offers it to be driven by lagnet's Chapter 3 controller.
#[derive(Debug, Clone, PartialEq)]
pub struct PlantFacts {
    pub dof: usize,
    pub rho: f64,
    pub model: String,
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
        let mut l = PlantLogic::new(me, self)?;
        // fed by a wave line: its receiving end from the start, so every
        // state carries the line's figures (a fixed shape)
        if !g.wave_lines_into(me).is_empty() {
            l.line = Some(LineReceiver::new(self.passivity));
        }
        Ok(Box::new(l))
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
}

/// The plant: applies the latest input (zero-order hold, or what the wave
/// line's remedy gives) and publishes its state with the applied wave
/// echoed.
pub struct PlantLogic {
    plant: Rk4Plant,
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
    wall: Option<Wall>,
    /// A second copy of the model for the input map inside the step.
    map: Option<(InputMap, Box<dyn crate::dynamics::LagrangianModel>)>,
    /// q̂ echoed by the controller with the wave, for (4.30).
    q_hat: Option<DVector<f64>>,
}

impl PlantLogic {
    pub fn new(spec: &NodeSpec, p: &PlantSpec) -> Result<Self, String> {
        let model = p.model.build().map_err(|e| e.to_string())?;
        let n = model.dof();
        Ok(Self {
            plant: Rk4Plant::new(
                model,
                DVector::from_vec(p.q0.clone()),
                DVector::from_vec(p.qd0.clone()),
                p.substeps,
            ),
            timing: LoopTiming::of(spec),
            tau: DVector::zeros(n),
            w: DVector::zeros(n),
            line: None,
            remedy: p.passivity,
            sent: LineSender::default(),
            b: vec![0.0; n],
            wall: p.wall.clone(),
            map: match p.input_map {
                InputMap::Direct => None,
                m => Some((m, p.model.build().map_err(|e| e.to_string())?)),
            },
            q_hat: None,
        })
    }
}

impl NodeLogic for PlantLogic {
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
            let n = self.plant.model.dof();
            self.tau = DVector::zeros(n);
            self.w = DVector::zeros(n);
        }
    }
    fn on_message(&mut self, _now: f64, _input: usize, env: &Envelope) -> Result<(), String> {
        let n = self.plant.model.dof();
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
        // the wave applied over this period: the line's output
        let line = self.line.as_mut().map(|l| {
            let t = l.tick(now, h, self.w.as_mut_slice());
            for j in 0..self.w.len() {
                // (3.10), (4.11), per coordinate
                self.tau[j] = scattering::plant_tau(self.b[j], self.w[j]);
            }
            l.line_values(&t).to_vec()
        });
        let s = &self.plant.state;
        let n = s.q.len();
        // the returning wave v = w - √(2b) q̇ (3.11) enters its line now
        let e = if line.is_some() {
            let sq = scattering::return_wave_power(&self.b, self.w.as_slice(), s.qd.as_slice());
            self.sent.send(sq, h)
        } else {
            0.0
        };
        // the force sensor reads the environment's reaction at the sample time
        let f = match &self.wall {
            Some(w) => w.force(&s.q, &s.qd).data.into(),
            None => vec![0.0; n],
        };
        out.push(Emit::Body {
            port: 0,
            body: Body::State {
                q: s.q.as_slice().to_vec(),
                qd: s.qd.as_slice().to_vec(),
                w: self.w.as_slice().to_vec(),
                b: self.b.clone(),
                f,
                e,
                line: line.unwrap_or_default(),
            },
        });
        let tau = &self.tau;
        // (4.30) as printed: wheel forces from the echoed q̂, felt through
        // B(q(t)) continuously within the step
        if let (Some((InputMap::Delayed, model)), Some(q_hat)) = (&self.map, &self.q_hat) {
            let u_hat = model.input_map(q_hat).and_then(|b| b.lu().solve(tau));
            if let Some(u_hat) = u_hat {
                let zero = DVector::zeros(n);
                let wall = self.wall.clone();
                self.plant.step_with(&zero, self.timing.period, |q, qd| {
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
            Some(wall) => self
                .plant
                .step_with(tau, self.timing.period, |q, qd| wall.force(q, qd)),
            None => self.plant.step(tau, self.timing.period),
        }
    }
}
