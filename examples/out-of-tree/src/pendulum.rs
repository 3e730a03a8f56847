//! A damped pendulum as a new plant model, and the plant kind that runs it.
//!
//! The model is a lagnet `LagrangianModel` (2.3): angle q from the
//! downward vertical, M = m l², no Coriolis term (one coordinate),
//! dissipation ∂F/∂q̇ = d q̇, gravity g(q) = m g₀ l sin q. lagnet's RK4
//! (`Rk4Plant`) steps it. The kind (`kind = "pendulum"`) reads a wave on
//! `command`, applies τ = √(2b) w ((3.10), through `laws::scattering`),
//! and publishes its state on `state` with the applied wave echoed
//! ((3.41): the controller decodes the returning wave from it), in
//! lagnet's own `state` message, so lagnet's channel, figures and tools
//! take it as they take lagnet's plants.

use lagnet::config::{ConfigError, Reader};
use lagnet::dynamics::{LagrangianModel, Rk4Plant};
use lagnet::graph::{Graph, NodeSpec};
use lagnet::kind::{from_json, own_ports, Kind, KindEntry, KindSpec, ParseCtx, PortDecl};
use lagnet::laws::scattering;
use lagnet::msg::{Body, Envelope, MessageDecl};
use lagnet::node::{Emit, LoopTiming, NodeLogic};
use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};
use std::any::{Any, TypeId};

/// The kind: one line of the registry (`lib.rs`) makes it known.
pub static ENTRY: KindEntry = KindEntry {
    name: "pendulum",
    kind: "pendulum",
    select: None,
    // no such binary beside the launcher: the launcher runs the node in
    // its own executable (`pendulum-lab node --as pendulum-node ...`)
    binary: "pendulum-node",
    periodic: true,
    parse,
    from_json: from_json::<PendulumSpec>,
    doc: "a damped pendulum (m, l, d), wave in, state out",
};

/// The pendulum's parameters: what other kinds may ask of it
/// (`node.kind.ask::<Pendulum>()`), e.g. a controller that compensates
/// its gravity.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pendulum {
    /// Mass at the tip (kg).
    pub m: f64,
    /// Length (m).
    pub l: f64,
    /// Viscous damping at the joint (N m s).
    pub d: f64,
    /// Gravity (m/s²).
    pub g0: f64,
}

impl Pendulum {
    /// g(q) = m g₀ l sin q.
    pub fn gravity_torque(&self, q: f64) -> f64 {
        self.m * self.g0 * self.l * q.sin()
    }
}

impl LagrangianModel for Pendulum {
    fn name(&self) -> &'static str {
        "pendulum"
    }
    fn dof(&self) -> usize {
        1
    }
    fn inertia(&self, _q: &DVector<f64>) -> DMatrix<f64> {
        DMatrix::from_element(1, 1, self.m * self.l * self.l)
    }
    fn coriolis(&self, _q: &DVector<f64>, _qd: &DVector<f64>) -> DMatrix<f64> {
        DMatrix::zeros(1, 1)
    }
    fn dissipation(&self, qd: &DVector<f64>) -> DVector<f64> {
        qd * self.d
    }
    /// q̇ d q̇ ≥ d |q̇|²: the bound (2.2) is the damping itself.
    fn rho(&self) -> f64 {
        self.d
    }
    fn gravity(&self, q: &DVector<f64>) -> DVector<f64> {
        DVector::from_element(1, self.gravity_torque(q[0]))
    }
    fn potential(&self, q: &DVector<f64>) -> f64 {
        self.m * self.g0 * self.l * (1.0 - q[0].cos())
    }
}

/// What a graph says about a pendulum node.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PendulumSpec {
    pub model: Pendulum,
    pub q0: f64,
    pub qd0: f64,
    pub substeps: usize,
}

fn parse(r: &Reader, _cx: &ParseCtx) -> Result<Kind, ConfigError> {
    let model = Pendulum {
        m: r.positive("m")?,
        l: r.positive("l")?,
        d: r.f64_or("d", 0.0)?,
        g0: r.f64_or("g0", 9.81)?,
    };
    if model.d < 0.0 {
        return Err(r.error("d", "damping cannot be negative"));
    }
    Ok(Kind::new(PendulumSpec {
        model,
        q0: r.f64_or("q0", 0.0)?,
        qd0: r.f64_or("qd0", 0.0)?,
        substeps: lagnet::kind::parse_substeps(r, 4)?,
    }))
}

impl KindSpec for PendulumSpec {
    fn entry(&self) -> &'static KindEntry {
        &ENTRY
    }
    fn outputs(&self, node: &str) -> Vec<(String, String)> {
        own_ports(node, &["state"])
    }
    fn input_ports(&self) -> Vec<PortDecl> {
        vec![PortDecl::one("command")]
    }
    fn output_message(&self, port: &str) -> Option<MessageDecl> {
        (port == "state").then(|| MessageDecl::of_body("state"))?
    }
    fn offer(&self, what: TypeId) -> Option<Box<dyn Any>> {
        lagnet::kind::offer_one(what, || self.model)
    }
    fn model_name(&self) -> Option<&str> {
        Some("pendulum")
    }
    fn build(&self, me: &NodeSpec, _g: &Graph) -> Result<Box<dyn NodeLogic>, String> {
        Ok(Box::new(PendulumLogic {
            plant: Rk4Plant::new(
                Box::new(self.model),
                DVector::from_element(1, self.q0),
                DVector::from_element(1, self.qd0),
                self.substeps,
            ),
            timing: LoopTiming::of(me),
            w: 0.0,
            b: 0.0,
        }))
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
}

/// The running pendulum: holds the last wave (zero-order hold) and applies
/// τ = √(2b) w over each period.
pub struct PendulumLogic {
    plant: Rk4Plant,
    timing: LoopTiming,
    w: f64,
    b: f64,
}

impl NodeLogic for PendulumLogic {
    fn timing(&self) -> Option<LoopTiming> {
        Some(self.timing)
    }
    fn on_message(&mut self, _now: f64, _input: usize, env: &Envelope) -> Result<(), String> {
        match &env.body {
            Body::Wave { w, b, .. } if w.len() == 1 && b.len() == 1 && b[0] > 0.0 => {
                self.w = w[0];
                self.b = b[0];
                Ok(())
            }
            other => Err(format!(
                "a pendulum takes a one-coordinate wave with b > 0, not this {}",
                other.kind()
            )),
        }
    }
    /// A command gone stale: no input until one arrives again.
    fn on_stale(&mut self, _input: usize, stale: bool) {
        if stale {
            self.w = 0.0;
        }
    }
    fn on_tick(&mut self, _now: f64, out: &mut Vec<Emit>) {
        let s = &self.plant.state;
        out.push(Emit::Body {
            port: 0,
            body: Body::State {
                q: vec![s.q[0]],
                qd: vec![s.qd[0]],
                w: vec![self.w],
                // one entry from the start (0 before a wave arrived): a
                // port's messages keep one shape, as its CSV does
                b: vec![self.b],
                f: vec![0.0],
                e: 0.0,
                line: vec![],
            },
        });
        // (3.10): the torque the arriving wave stands for
        let tau = if self.b > 0.0 {
            scattering::plant_tau(self.b, self.w)
        } else {
            0.0
        };
        self.plant
            .step(&DVector::from_element(1, tau), self.timing.period);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The model's energy balance: with no input, E = ½ m l² q̇² + P(q)
    /// only decreases, by ∫ d q̇² dt (to the integrator's accuracy).
    #[test]
    fn an_unforced_pendulum_loses_exactly_what_its_damping_takes() {
        let p = Pendulum {
            m: 1.5,
            l: 0.8,
            d: 0.3,
            g0: 9.81,
        };
        let energy = |q: f64, qd: f64| {
            0.5 * p.m * p.l * p.l * qd * qd + p.potential(&DVector::from_element(1, q))
        };
        let mut plant = Rk4Plant::new(
            Box::new(p),
            DVector::from_element(1, 1.0),
            DVector::zeros(1),
            4,
        );
        let (h, mut lost) = (1e-3, 0.0);
        let e0 = energy(1.0, 0.0);
        for _ in 0..5000 {
            let qd0 = plant.state.qd[0];
            plant.step(&DVector::zeros(1), h);
            let qd1 = plant.state.qd[0];
            lost += p.d * 0.5 * (qd0 * qd0 + qd1 * qd1) * h;
        }
        let e1 = energy(plant.state.q[0], plant.state.qd[0]);
        assert!(e1 < e0);
        assert!((e0 - e1 - lost).abs() < 1e-3 * e0, "{e0} {e1} {lost}");
    }
}
