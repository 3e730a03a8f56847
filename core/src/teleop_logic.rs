//! Node logics of bilateral teleoperation (Chapter 5): the master side
//! (robot, operator, PBC law, scattering, impedance update) and the slave
//! controller (PBC law and scattering; the slave robot and its wall are a
//! plain plant node).

use crate::control::teleop::{pbc_torque, r_of, scatter, Impedance, Operator};
use crate::dynamics::{model_by_name, LagrangianModel, ModelOverrides, Rk4Plant};
use crate::graph::{NodeSpec, TeleopMasterSpec, TeleopSlaveSpec};
use crate::logic::{Emit, LoopTiming, NodeLogic};
use crate::msg::{Body, Envelope};
use nalgebra::DVector;

/// The wave a side would receive if the other side mirrored it exactly,
/// √(b/2) r: it makes the coordination torque zero.
///
/// Decision (start-up): until the first wave arrives from the other side,
/// each side behaves as if the lines held the waves of a teleoperator at
/// rest in the same configuration (filled, not empty). Empty lines (zero
/// waves) with r = q̇ + Λq ≠ 0 at q0 ≠ 0 would pull both robots towards
/// q = 0 for a round trip, a start-up kick the experiment of 5.5.2 (which
/// starts at q0 = [0, -π]) does not have. For q0 = 0 both choices agree.
fn mirror(b: f64, r: f64) -> f64 {
    (b / 2.0).sqrt() * r
}

/// Every joint's scattering (one side): the coordination torques τ and the
/// outgoing waves, from the arriving waves (or the mirror, before any).
fn scatter_joints(b: &[f64], incoming: Option<&[f64]>, r: &[f64]) -> (Vec<f64>, Vec<f64>) {
    (0..r.len())
        .map(|j| {
            let arriving = incoming.map_or_else(|| mirror(b[j], r[j]), |w| w[j]);
            let (tau, _, out) = scatter(b[j], arriving, r[j]);
            (tau, out)
        })
        .unzip()
}

/// Master: input `wave` (0) = v_m(t) = v_s(t - T_s) with f_s(t - T_s);
/// outputs `wave` (0) = u_m with b_m(t), `monitor` (1).
pub struct TeleopMasterLogic {
    robot: Rk4Plant,
    lambda: Vec<f64>,
    impedance: Impedance,
    operator: Operator,
    b: Vec<f64>,
    /// The last wave from the slave; None until the first one arrives.
    v_m: Option<Vec<f64>>,
    f_remote: Vec<f64>,
    timing: LoopTiming,
}

impl TeleopMasterLogic {
    pub fn new(spec: &NodeSpec, m: &TeleopMasterSpec) -> Result<Self, String> {
        let model =
            model_by_name(&m.model, &ModelOverrides::default()).map_err(|e| e.to_string())?;
        let n = model.dof();
        Ok(Self {
            robot: Rk4Plant::new(
                model,
                DVector::from_vec(m.q0.clone()),
                DVector::from_vec(m.qd0.clone()),
                m.substeps,
            ),
            lambda: m.lambda.clone(),
            b: m.impedance.b_free.clone(),
            impedance: m.impedance.clone(),
            operator: m.operator.clone(),
            v_m: None,
            f_remote: vec![0.0; n],
            timing: LoopTiming::of(spec),
        })
    }
}

impl NodeLogic for TeleopMasterLogic {
    fn timing(&self) -> Option<LoopTiming> {
        Some(self.timing)
    }
    fn on_message(&mut self, _now: f64, _input: usize, env: &Envelope) -> Result<(), String> {
        let n = self.b.len();
        match &env.body {
            Body::TeleopWave { wave, force, .. } if wave.len() == n && force.len() == n => {
                self.v_m = Some(wave.clone());
                self.f_remote = force.clone();
                Ok(())
            }
            other => Err(format!(
                "the master takes a {n}-joint teleop wave, not {}",
                other.kind()
            )),
        }
    }
    fn on_tick(&mut self, t: f64, out: &mut Vec<Emit>) {
        let (q, qd) = (self.robot.state.q.clone(), self.robot.state.qd.clone());
        let n = q.len();
        let r = r_of(q.as_slice(), qd.as_slice(), &self.lambda);
        let (tau, u) = scatter_joints(&self.b, self.v_m.as_deref(), &r);
        let f_h = self.operator.force(t, &q, &qd);
        out.push(Emit::Body {
            port: 0,
            body: Body::TeleopWave {
                wave: u,
                b: self.b.clone(),
                force: vec![0.0; n],
            },
        });
        out.push(Emit::Body {
            port: 1,
            body: Body::TeleopMonitor {
                q: q.as_slice().to_vec(),
                qd: qd.as_slice().to_vec(),
                f: f_h.as_slice().to_vec(),
                tau: tau.clone(),
                b: self.b.clone(),
                f_remote: self.f_remote.clone(),
            },
        });
        // (5.16), driven by the contact force as it arrived, f_s(t - T_s)
        self.impedance
            .step(&mut self.b, &self.f_remote, self.timing.period);
        // (5.4) with the model known exactly (Remark 5.4.2), held over the sample
        let tau_bar = pbc_torque(
            self.robot.model.as_ref(),
            &q,
            &qd,
            &self.lambda,
            &DVector::from_vec(tau),
        );
        let op = self.operator.clone();
        self.robot
            .step_with(&tau_bar, self.timing.period, |q, qd| op.force(t, q, qd));
    }
}

/// Slave controller: inputs `wave` (0) = u_s(t) = u_m(t - T_m) with
/// b_s(t) = b_m(t - T_m), `state` (1) = the slave robot (local, undelayed);
/// outputs `torque` (0) to the robot, `wave` (1) = v_s with f_s, `monitor` (2).
pub struct TeleopSlaveLogic {
    model: Box<dyn LagrangianModel>,
    lambda: Vec<f64>,
    b: Vec<f64>,
    /// The last wave from the master; None until the first one arrives.
    u_s: Option<Vec<f64>>,
    state: Option<(DVector<f64>, DVector<f64>, Vec<f64>)>,
    timing: LoopTiming,
}

impl TeleopSlaveLogic {
    pub fn new(spec: &NodeSpec, c: &TeleopSlaveSpec) -> Result<Self, String> {
        let model =
            model_by_name(&c.model, &ModelOverrides::default()).map_err(|e| e.to_string())?;
        Ok(Self {
            model,
            lambda: c.lambda.clone(),
            b: c.b0.clone(),
            u_s: None,
            state: None,
            timing: LoopTiming::of(spec),
        })
    }
}

impl NodeLogic for TeleopSlaveLogic {
    fn timing(&self) -> Option<LoopTiming> {
        Some(self.timing)
    }
    fn on_message(&mut self, _now: f64, input: usize, env: &Envelope) -> Result<(), String> {
        let n = self.b.len();
        match (input, &env.body) {
            (0, Body::TeleopWave { wave, b, .. }) if wave.len() == n && b.len() == n => {
                if b.iter().any(|x| *x <= 0.0) {
                    return Err(format!("wave impedance {b:?} must be > 0"));
                }
                self.u_s = Some(wave.clone());
                self.b = b.clone();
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
    fn on_tick(&mut self, _t: f64, out: &mut Vec<Emit>) {
        let n = self.b.len();
        let Some((q, qd, f)) = self.state.clone() else {
            out.push(Emit::Body {
                port: 0,
                body: Body::Torque { tau: vec![0.0; n] },
            });
            return;
        };
        let r = r_of(q.as_slice(), qd.as_slice(), &self.lambda);
        let (tau, v) = scatter_joints(&self.b, self.u_s.as_deref(), &r);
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
            },
        });
    }
}
