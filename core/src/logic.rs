//! Node logics: what each node does with the messages it receives and at
//! each tick of its loop. Pure: time is an argument, messages are values.
//! The node binaries (real processes) and `lagnet sim` (one process,
//! virtual time) drive the very same objects.

pub use crate::channel::{ChannelLogic, PacketRecord};
use crate::control::mrrc::{DelayedPlant, Mrrc};
use crate::dynamics::{model_by_name, Rk4Plant};
use crate::graph::{ControllerSpec, Graph, MasterSpec, NodeKind, NodeSpec, PlantSpec};
use crate::msg::{Body, Envelope};
use nalgebra::DVector;

/// Something a node wants published on one of its output ports.
#[derive(Debug, Clone, PartialEq)]
pub enum Emit {
    /// A new sample; the shell wraps it in an envelope stamped with `now`.
    Body { port: usize, body: Body },
    /// A forwarded envelope (channels), published unchanged but for `due`.
    Forward { port: usize, env: Envelope },
}

/// The behaviour of a node.
pub trait NodeLogic: Send {
    /// The periodic loop, `None` if event-driven.
    fn timing(&self) -> Option<LoopTiming>;
    /// A message arrived on input port `input`. An `Err` means the message
    /// is well-formed but unusable here (wrong body, wrong dimension); the
    /// shell drops and counts it.
    fn on_message(&mut self, now: f64, input: usize, env: &Envelope) -> Result<(), String>;
    /// A tick of the periodic loop at exactly `now`.
    fn on_tick(&mut self, _now: f64, _out: &mut Vec<Emit>) {}
    /// Earliest time the node has something due (event-driven nodes).
    fn next_due(&self) -> Option<f64> {
        None
    }
    /// Emit whatever is due at `now`.
    fn on_due(&mut self, _now: f64, _out: &mut Vec<Emit>) {}
    /// Ground-truth records accumulated since the last call (channels).
    fn take_records(&mut self) -> Vec<PacketRecord> {
        Vec::new()
    }
    /// The run is over: account for what is still queued.
    fn finish(&mut self) {}
    /// The logic's own statistics for the summary (channels), or null.
    fn report(&self) -> serde_json::Value {
        serde_json::Value::Null
    }
}

/// The periodic loop of a node, in simulation seconds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopTiming {
    pub period: f64,
    /// Offset of the ticks within a period.
    pub phase: f64,
}

impl LoopTiming {
    /// The loop of a validated node spec (periodic nodes have a rate).
    pub fn of(spec: &NodeSpec) -> Self {
        let period = spec
            .period()
            .expect("validated: periodic nodes have a rate");
        Self {
            period,
            phase: spec.phase * period,
        }
    }

    /// t_k = phase + k·period, computed from k so that no rounding error
    /// accumulates.
    pub fn tick(&self, k: u64) -> f64 {
        self.phase + k as f64 * self.period
    }
}

/// Build the logic of node `name` of a validated graph.
pub fn build_logic(graph: &Graph, name: &str) -> Result<Box<dyn NodeLogic>, String> {
    let spec = graph
        .node(name)
        .ok_or_else(|| format!("no node named {name} in graph {}", graph.name))?;
    Ok(match &spec.kind {
        NodeKind::Plant(p) => Box::new(PlantLogic::new(spec, p)?),
        NodeKind::Controller(ControllerSpec::Mrrc { params, substeps }) => {
            let mut m = Mrrc::new(params.clone()).map_err(|e| e.to_string())?;
            m.substeps = *substeps;
            Box::new(MrrcLogic::new(spec, m))
        }
        NodeKind::Master(m) => Box::new(MasterLogic::new(spec, m)),
        NodeKind::TeleopMaster(m) => {
            Box::new(crate::teleop_logic::TeleopMasterLogic::new(spec, m)?)
        }
        NodeKind::Controller(ControllerSpec::TeleopSlave(c)) => {
            Box::new(crate::teleop_logic::TeleopSlaveLogic::new(spec, c)?)
        }
        NodeKind::Channel(c) => Box::new(ChannelLogic::new(c, graph.seed, &spec.name)),
    })
}

/// The plant: applies the latest input (zero-order hold) and publishes its
/// state with the applied wave echoed.
pub struct PlantLogic {
    plant: Rk4Plant,
    timing: LoopTiming,
    tau: DVector<f64>,
    w: DVector<f64>,
    b: f64,
    wall: Option<crate::dynamics::Wall>,
}

impl PlantLogic {
    pub fn new(spec: &NodeSpec, p: &PlantSpec) -> Result<Self, String> {
        let model = model_by_name(&p.model, &p.overrides).map_err(|e| e.to_string())?;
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
            b: 0.0,
            wall: p.wall.clone(),
        })
    }
}

impl NodeLogic for PlantLogic {
    fn timing(&self) -> Option<LoopTiming> {
        Some(self.timing)
    }
    fn on_message(&mut self, _now: f64, _input: usize, env: &Envelope) -> Result<(), String> {
        let n = self.plant.model.dof();
        match &env.body {
            Body::Wave { w, b } => {
                if w.len() != n {
                    return Err(format!(
                        "wave with {} entries for a {n}-coordinate plant",
                        w.len()
                    ));
                }
                if *b <= 0.0 {
                    return Err(format!("wave impedance b = {b} must be > 0"));
                }
                self.w = DVector::from_vec(w.clone());
                self.b = *b;
                // (3.10): τ = √(2b) w
                self.tau = &self.w * (2.0 * b).sqrt();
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
                self.b = 0.0;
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
    fn on_tick(&mut self, _now: f64, out: &mut Vec<Emit>) {
        let s = &self.plant.state;
        let n = s.q.len();
        // the force sensor reads the environment's reaction at the sample time
        let f = self
            .wall
            .as_ref()
            .map(|w| w.force(&s.q, &s.qd))
            .unwrap_or_else(|| DVector::zeros(n));
        out.push(Emit::Body {
            port: 0,
            body: Body::State {
                q: s.q.as_slice().to_vec(),
                qd: s.qd.as_slice().to_vec(),
                w: self.w.as_slice().to_vec(),
                b: self.b,
                f: f.as_slice().to_vec(),
            },
        });
        let tau = self.tau.clone();
        match self.wall.clone() {
            // the contact force acts continuously within the step
            Some(wall) => self
                .plant
                .step_with(&tau, self.timing.period, |q, qd| wall.force(q, qd)),
            None => self.plant.step(&tau, self.timing.period),
        }
    }
}

/// The MRRC controller node: inputs `reference` (0) and `state` (1);
/// outputs `wave` (0) and `monitor` (1).
pub struct MrrcLogic {
    ctl: Mrrc,
    timing: LoopTiming,
    q_d: Option<DVector<f64>>,
    plant: Option<DelayedPlant>,
}

impl MrrcLogic {
    pub fn new(spec: &NodeSpec, ctl: Mrrc) -> Self {
        Self {
            ctl,
            timing: LoopTiming::of(spec),
            q_d: None,
            plant: None,
        }
    }
}

impl NodeLogic for MrrcLogic {
    fn timing(&self) -> Option<LoopTiming> {
        Some(self.timing)
    }
    fn on_message(&mut self, _now: f64, input: usize, env: &Envelope) -> Result<(), String> {
        let n = self.ctl.dof();
        match (input, &env.body) {
            (0, Body::Reference { q_d }) if q_d.len() == n => {
                self.q_d = Some(DVector::from_vec(q_d.clone()))
            }
            (1, Body::State { q, qd, w, .. }) if q.len() == n && qd.len() == n && w.len() == n => {
                self.plant = Some(DelayedPlant {
                    q: DVector::from_vec(q.clone()),
                    qd: DVector::from_vec(qd.clone()),
                    w: DVector::from_vec(w.clone()),
                });
            }
            (i, b) => {
                return Err(format!(
                    "unexpected {} ({} coordinates expected) on input {i}",
                    b.kind(),
                    n
                ))
            }
        }
        Ok(())
    }
    fn on_tick(&mut self, _now: f64, out: &mut Vec<Emit>) {
        // Until the first reference arrives the model holds its own state.
        let q_d = self.q_d.clone().unwrap_or_else(|| self.ctl.q_m.clone());
        let before = (
            self.ctl.q_m.clone(),
            self.ctl.qd_m.clone(),
            self.ctl.q_md.clone(),
            self.ctl.energy.clone(),
        );
        let o = self.ctl.step(&q_d, self.plant.as_ref(), self.timing.period);
        out.push(Emit::Body {
            port: 0,
            body: Body::Wave {
                w: o.w_m.as_slice().to_vec(),
                b: self.ctl.params().b,
            },
        });
        out.push(Emit::Body {
            port: 1,
            body: Body::MrrcMonitor {
                q_m: before.0.as_slice().to_vec(),
                qd_m: before.1.as_slice().to_vec(),
                q_md: before.2.as_slice().to_vec(),
                q_d: q_d.as_slice().to_vec(),
                v: o.v.as_slice().to_vec(),
                v_m: o.v_m.as_slice().to_vec(),
                energy: before.3.as_slice().to_vec(),
            },
        });
    }
}

/// The command source: publishes q_d(t) from a piecewise-constant schedule.
pub struct MasterLogic {
    schedule: Vec<(f64, Vec<f64>)>,
    timing: LoopTiming,
}

impl MasterLogic {
    pub fn new(spec: &NodeSpec, m: &MasterSpec) -> Self {
        Self {
            schedule: m.schedule.clone(),
            timing: LoopTiming::of(spec),
        }
    }

    pub fn q_d(&self, t: f64) -> &[f64] {
        let i = self
            .schedule
            .iter()
            .rposition(|(at, _)| *at <= t)
            .unwrap_or(0);
        &self.schedule[i].1
    }
}

impl NodeLogic for MasterLogic {
    fn timing(&self) -> Option<LoopTiming> {
        Some(self.timing)
    }
    fn on_message(&mut self, _now: f64, input: usize, _env: &Envelope) -> Result<(), String> {
        Err(format!("the master has no input {input}"))
    }
    fn on_tick(&mut self, now: f64, out: &mut Vec<Emit>) {
        out.push(Emit::Body {
            port: 0,
            body: Body::Reference {
                q_d: self.q_d(now).to_vec(),
            },
        });
    }
}
