//! Kind `teleop-slave` (`kind = "controller"`, `law = "teleop-slave"`): the
//! slave controller of a bilateral teleoperator (Chapter 5): the PBC law
//! (5.4) and the scattering (5.10)-(5.12); the slave robot and its wall are
//! a plain plant node. Inputs `wave` (u_s with b_s = b_m(t - T_m)) and
//! `state` (the local robot); outputs `torque`, `wave` (v_s with f_s) and
//! `monitor`. Paired with one teleoperation master by name.

use crate::config::{ConfigError, Reader};
use crate::dynamics::{LagrangianModel, ModelSpec};
use crate::graph::{Graph, NodeSpec};
use crate::kinds::teleop::master::TeleopMasterSpec;
use crate::kinds::{
    from_json, own_ports, CheckCtx, Kind, KindEntry, KindSpec, ParseCtx, PortDecl, Select,
};
use crate::laws::passivity::{LineReceiver, LineSender, Remedy};
use crate::laws::teleop::{pbc_torque, r_of, scatter_joints};
use crate::msg::{Body, Envelope};
use crate::node::{Emit, LoopTiming, NodeLogic};
use nalgebra::DVector;
use serde::{Deserialize, Serialize};
use std::any::Any;

pub static ENTRY: KindEntry = KindEntry {
    name: "teleop-slave",
    kind: "controller",
    select: Some(Select {
        field: "law",
        value: "teleop-slave",
        default: false,
    }),
    binary: "controller-node",
    periodic: true,
    parse,
    from_json: from_json::<TeleopSlaveSpec>,
    doc: "teleoperation slave controller: PBC and scattering (Chapter 5)",
};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TeleopSlaveSpec {
    /// The teleoperation master this slave is paired with.
    pub master: String,
    /// The slave controller's model of its robot, for (5.4).
    pub model: ModelSpec,
    pub lambda: Vec<f64>,
    /// How the slave treats the master's wave line (`laws::passivity`).
    #[serde(default)]
    pub passivity: Remedy,
}

fn parse(r: &Reader, cx: &ParseCtx) -> Result<Kind, ConfigError> {
    let model = ModelSpec::parse(r, "model")?;
    let passivity = crate::kinds::parse_remedy(r, cx)?;
    let n = model
        .build()
        .map_err(|e| r.error("model", e.to_string()))?
        .dof();
    let lambda = r.vec_len("lambda", n)?;
    r.positive_entries("lambda", &lambda, "Λ must be positive definite (5.4)")?;
    let master = r.str("master")?;
    Ok(Kind::new(TeleopSlaveSpec {
        master,
        model,
        lambda,
        passivity,
    }))
}

impl TeleopSlaveSpec {
    fn master_spec<'a>(&self, nodes: &'a [NodeSpec]) -> Option<&'a TeleopMasterSpec> {
        nodes
            .iter()
            .find(|n| n.name == self.master)
            .and_then(|n| n.kind.get::<TeleopMasterSpec>())
    }
}

impl KindSpec for TeleopSlaveSpec {
    fn entry(&self) -> &'static KindEntry {
        &ENTRY
    }
    fn output_message(&self, port: &str) -> Option<crate::msg::MessageDecl> {
        crate::msg::MessageDecl::of_body(match port {
            "torque" => "torque",
            "wave" => "teleop_wave",
            "monitor" => "teleop_monitor",
            _ => return None,
        })
    }
    fn outputs(&self, node: &str) -> Vec<(String, String)> {
        own_ports(node, &["torque", "wave", "monitor"])
    }
    fn input_ports(&self) -> Vec<PortDecl> {
        vec![PortDecl::one("wave"), PortDecl::one("state")]
    }
    /// The slave runs the master's Λ and the same robot model.
    fn check(&self, _me: &NodeSpec, cx: &CheckCtx) -> Result<(), ConfigError> {
        let r = cx.table;
        let Some(m) = self.master_spec(cx.nodes) else {
            return Err(r.error(
                "master",
                format!("no teleoperation master named \"{}\"", self.master),
            ));
        };
        if m.lambda != self.lambda {
            return Err(r.error(
                "lambda",
                format!(
                    "{:?} differs from the master's Λ {:?}: both sides run (5.4) with one Λ",
                    self.lambda, m.lambda
                ),
            ));
        }
        if m.model != self.model {
            return Err(r.error("model", format!("{} differs from the master's model {}: the teleoperators of Chapter 5 are identical", self.model.name, m.model.name)));
        }
        Ok(())
    }
    fn wave_outputs(&self) -> Vec<String> {
        vec!["wave".into()]
    }
    fn wave_inputs(&self) -> &'static [&'static str] {
        &["wave"]
    }
    fn remedy(&self) -> Remedy {
        self.passivity
    }
    /// b_s starts from the master's b_free until the first wave arrives.
    fn build(&self, me: &NodeSpec, g: &Graph) -> Result<Box<dyn NodeLogic>, String> {
        let m = self
            .master_spec(&g.nodes)
            .ok_or_else(|| format!("no teleoperation master named {}", self.master))?;
        Ok(Box::new(TeleopSlaveLogic::new(
            me,
            self,
            &m.impedance.b_free,
        )?))
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
}

/// Slave controller: inputs `wave` (0) = u_s(t) = u_m(t - T_m) with
/// b_s(t) = b_m(t - T_m), `state` (1) = the slave robot (local, undelayed);
/// outputs `torque` (0) to the robot, `wave` (1) = v_s with f_s, `monitor` (2).
pub struct TeleopSlaveLogic {
    model: Box<dyn LagrangianModel>,
    lambda: Vec<f64>,
    b: Vec<f64>,
    /// The master's wave line (what is applied of u_s each tick) and the
    /// returning line's energy.
    line: LineReceiver,
    sent: LineSender,
    u_s: Vec<f64>,
    /// The master's wave is stale: brake (see `on_stale`).
    wave_stale: bool,
    state: Option<(DVector<f64>, DVector<f64>, Vec<f64>)>,
    timing: LoopTiming,
}

impl TeleopSlaveLogic {
    pub fn new(spec: &NodeSpec, c: &TeleopSlaveSpec, b0: &[f64]) -> Result<Self, String> {
        let model = c.model.build().map_err(|e| e.to_string())?;
        Ok(Self {
            model,
            lambda: c.lambda.clone(),
            b: b0.to_vec(),
            line: LineReceiver::new(c.passivity),
            sent: LineSender::default(),
            u_s: vec![0.0; b0.len()],
            wave_stale: false,
            state: None,
            timing: LoopTiming::of(spec),
        })
    }
}

impl NodeLogic for TeleopSlaveLogic {
    /// The certificate of the master's wave line (input 0).
    fn report(&self) -> serde_json::Value {
        crate::laws::passivity::report(&[(0, &self.line)])
    }
    /// Safe action of the teleoperation slave: while the master's wave
    /// (input 0) is stale, the slave acts as if its partner were at rest
    /// where the slave is (`at_rest_waves`): τ = -b q̇/2, a brake; a stale
    /// robot state (input 1) commands zero torque until it returns.
    fn on_stale(&mut self, input: usize, stale: bool) {
        match input {
            0 => {
                self.wave_stale = stale;
                self.line.set_stale(stale);
            }
            _ if stale => self.state = None,
            _ => {}
        }
    }
    fn timing(&self) -> Option<LoopTiming> {
        Some(self.timing)
    }
    fn on_message(&mut self, _now: f64, input: usize, env: &Envelope) -> Result<(), String> {
        let n = self.b.len();
        match (input, &env.body) {
            (0, Body::TeleopWave { wave, b, e, .. }) if wave.len() == n && b.len() == n => {
                if b.iter().any(|x| *x <= 0.0) {
                    return Err(format!("wave impedance {b:?} must be > 0"));
                }
                // b_s = b_m(t - T_m) of the sample applied: a remedy drops
                // a reordered one, its impedance too
                if self.line.take(crate::kinds::arrival(env, *e, wave)) {
                    self.b.copy_from_slice(b);
                }
            }
            (1, Body::State { q, qd, f, .. }) if q.len() == n && qd.len() == n && f.len() == n => {
                self.state = Some((
                    DVector::from_vec(q.clone()),
                    DVector::from_vec(qd.clone()),
                    f.clone(),
                ));
            }
            (i, other) => {
                return Err(format!(
                    "unexpected {} on input {i} ({n} joints)",
                    other.kind()
                ))
            }
        }
        Ok(())
    }
    fn on_tick(&mut self, t: f64, out: &mut Vec<Emit>) {
        let n = self.b.len();
        let h = self.timing.period;
        // u_s as the line delivers it this tick (None: before the first
        // wave, the start-up mirror of `scatter_joints`; while stale, the brake)
        let tick = self.line.tick(t, h, &mut self.u_s);
        let line = self.line.line_values(&tick).to_vec();
        let Some((q, qd, f)) = self.state.clone() else {
            out.push(Emit::Body {
                port: 0,
                body: Body::Torque { tau: vec![0.0; n] },
            });
            return;
        };
        let r = r_of(q.as_slice(), qd.as_slice(), &self.lambda);
        let brake = self
            .wave_stale
            .then(|| crate::laws::teleop::at_rest_waves(&self.b, q.as_slice(), &self.lambda));
        let arriving = tick.some.then_some(self.u_s.as_slice());
        let (tau, v) = scatter_joints(&self.b, brake.as_deref().or(arriving), &r);
        let sq: f64 = v.iter().map(|x| x * x).sum();
        let e = self.sent.send(sq, h);
        let tau_bar = pbc_torque(
            self.model.as_ref(),
            &q,
            &qd,
            &self.lambda,
            &DVector::from_vec(tau.clone()),
        );
        out.push(Emit::Body {
            port: 0,
            body: Body::Torque {
                tau: tau_bar.as_slice().to_vec(),
            },
        });
        out.push(Emit::Body {
            port: 1,
            body: Body::TeleopWave {
                wave: v,
                b: self.b.clone(),
                force: f.clone(),
                e,
            },
        });
        out.push(Emit::Body {
            port: 2,
            body: Body::TeleopMonitor {
                q: q.as_slice().to_vec(),
                qd: qd.as_slice().to_vec(),
                f,
                tau,
                b: self.b.clone(),
                f_remote: vec![0.0; n],
                line,
            },
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::Graph;
    use crate::node::build_logic;

    /// The messages below carry no energy counters (e = 0): the plain hold
    /// applies them as they are (a remedy would output nothing of a line
    /// that received no energy), and the safe actions are what is tested.
    fn plain_hold() -> Vec<String> {
        vec!["passivity.remedy=\"none\"".into()]
    }

    fn w0_waves(lambda: &[f64]) -> Vec<f64> {
        crate::laws::teleop::at_rest_waves(&[10.0], &[0.5], lambda)
    }

    fn torque(out: &[Emit]) -> Vec<f64> {
        out.iter()
            .find_map(|e| match e {
                Emit::Body {
                    port: 0,
                    body: Body::Torque { tau },
                } => Some(tau.clone()),
                _ => None,
            })
            .expect("a torque")
    }

    /// The slave's safe action: with the master's wave stale it acts as if
    /// its partner were at rest where it is (a brake, -b q̇/2 of
    /// coordination torque); with its robot's state stale, zero torque.
    #[test]
    fn a_stale_master_wave_brakes_and_a_stale_state_gives_zero_torque() {
        let src = include_str!("../../../../launch/graphs/teleop_1dof_wall.toml");
        let g = Graph::from_toml(
            &crate::kinds::builtin(),
            "teleop_1dof_wall.toml",
            src,
            &plain_hold(),
        )
        .unwrap();
        let state = Envelope::new(
            0,
            "robot",
            0.0,
            Body::State {
                q: vec![0.5],
                qd: vec![0.2],
                w: vec![],
                b: vec![],
                f: vec![0.0],
                e: 0.0,
                line: vec![],
            },
        );
        let wave = Envelope::new(
            0,
            "master",
            0.0,
            Body::TeleopWave {
                wave: vec![3.0],
                b: vec![10.0],
                force: vec![0.0],
                e: 0.0,
            },
        );
        // the reference: no wave yet
        let mut fresh = build_logic(&g, "slave").unwrap();
        fresh.on_message(0.0, 1, &state).unwrap();
        let mut out = Vec::new();
        fresh.on_tick(0.004, &mut out);
        let no_wave = torque(&out);

        let mut l = build_logic(&g, "slave").unwrap();
        l.on_message(0.0, 1, &state).unwrap();
        l.on_message(0.0, 0, &wave).unwrap();
        out.clear();
        l.on_tick(0.004, &mut out);
        let with_wave = torque(&out);
        assert_ne!(with_wave, no_wave);
        l.on_stale(0, true);
        out.clear();
        l.on_tick(0.008, &mut out);
        let stale = torque(&out);
        // the same as receiving the waves of a partner at rest here
        let lambda = g
            .node("slave")
            .unwrap()
            .kind
            .get::<TeleopSlaveSpec>()
            .unwrap()
            .lambda
            .clone();
        let mut rest = build_logic(&g, "slave").unwrap();
        rest.on_message(0.0, 1, &state).unwrap();
        let mut w0 = wave.clone();
        w0.body = Body::TeleopWave {
            wave: crate::laws::teleop::at_rest_waves(&[10.0], &[0.5], &lambda),
            b: vec![10.0],
            force: vec![0.0],
            e: 0.0,
        };
        rest.on_message(0.0, 0, &w0).unwrap();
        out.clear();
        rest.on_tick(0.004, &mut out);
        assert_eq!(stale, torque(&out), "stale wave = a partner at rest");
        assert_ne!(stale, with_wave);
        // and the coordination torque of those waves is the brake -b q̇/2
        let r = crate::laws::teleop::r_of(&[0.5], &[0.2], &lambda);
        let (tau, _) = crate::laws::teleop::scatter_joints(&[10.0], Some(&w0_waves(&lambda)), &r);
        assert!((tau[0] + 10.0 * 0.2 / 2.0).abs() < 1e-12, "{tau:?}");
        l.on_stale(1, true);
        out.clear();
        l.on_tick(0.012, &mut out);
        assert_eq!(torque(&out), vec![0.0]);
    }
}
