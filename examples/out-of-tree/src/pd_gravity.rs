//! A PD controller with gravity compensation behind the scattering
//! transformation (`kind = "controller"`, `law = "pd-gravity"`).
//!
//! The controller sees the pendulum's state T1 late (`state`, through a
//! route) and its reference q_d (`reference`, lagnet's `master` kind). It
//! computes a PD command with gravity compensation on the measured state,
//!
//!   u = K_p (q_d − q̂) − K_d q̂̇ + g(q̂)
//!
//! (g(q̂): the pendulum's gravity at the measured angle, asked of the plant
//! node: `Pendulum`), and terminates its end of the wave line as the
//! dissertation's controller end is ((3.5)-(3.7)), with u in place of
//! K_m e_m and q̇_d = 0:
//!
//! - v_m = w_echo − √(2b) q̂̇: the returning wave (3.11), from the wave the
//!   plant echoed with its state (3.41);
//! - τ_m = (√(2b) v_m + u) / 2 (3.5 solved with (3.7));
//! - w_m = √(2/b) τ_m − v_m (3.6), sent to the plant, which applies
//!   τ = √(2b) w (3.10).
//!
//! What this shows, and what it does not: (3.6) then reduces to
//! w_m = u / √(2b), so the plant applies τ(t) = u(t − T2) exactly; the
//! returning wave cancels out of the command. The loop is a PD on a state
//! T1 + T2 old, whose gains the round trip bounds (stable at the example
//! graph's gains and delays in `sim`); the wave line's passivity does not
//! make it delay-independent, because the command is computed from
//! measurements rather than from the line (as Chapter 3's reference model
//! is). At rest τ = u = g(q) gives K_p (q_d − q) = 0: q = q_d exactly.

use crate::pendulum::Pendulum;
use lagnet::config::{ConfigError, Reader};
use lagnet::graph::{Graph, NodeSpec};
use lagnet::kind::{
    from_json, own_ports, CheckCtx, Kind, KindEntry, KindSpec, MetricEntry, MetricsSpec, ParseCtx,
    PortDecl, Select,
};
use lagnet::laws::scattering;
use lagnet::metrics::SeriesSource;
use lagnet::msg::{Body, Envelope, FieldDecl, MessageDecl};
use lagnet::node::{Emit, LoopTiming, NodeLogic};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use std::any::Any;

pub static ENTRY: KindEntry = KindEntry {
    name: "pd-gravity",
    kind: "controller",
    // lagnet's controllers are told apart by `law`: this one joins them
    select: Some(Select {
        field: "law",
        value: "pd-gravity",
        default: false,
    }),
    binary: "pd-gravity-node",
    periodic: true,
    parse,
    from_json: from_json::<PdGravitySpec>,
    doc: "PD with gravity compensation behind the scattering transformation",
};

/// The scenario's metrics (`[metrics] kind = "pendulum-pd"`).
pub static METRICS: MetricEntry = MetricEntry {
    name: "pendulum-pd",
    roles: &["plant", "controller"],
    params: &[("tolerance", 0.01)],
    // checked by `check`: the plant publishes q, the controller q_d
    reads: &[
        ("plant", "state", &["q"]),
        ("controller", "monitor", &["q_d"]),
    ],
    reads_in: None,
    compute: metrics,
};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PdGravitySpec {
    /// The pendulum node whose gravity is compensated.
    pub plant: String,
    /// K_p (N m/rad).
    pub kp: f64,
    /// K_d (N m s/rad).
    pub kd: f64,
    /// Wave impedance b > 0 (N m s/rad).
    pub b: f64,
}

fn parse(r: &Reader, _cx: &ParseCtx) -> Result<Kind, ConfigError> {
    Ok(Kind::new(PdGravitySpec {
        plant: r.str("plant")?,
        kp: r.positive("kp")?,
        kd: r.positive("kd")?,
        b: r.positive("b")?,
    }))
}

/// One tick of the law: (τ_m, v_m, w_m) from the measured state (q̂, q̂̇),
/// the wave the plant echoed, q_d and the gravity at q̂. Pure.
pub fn controller_end(
    s: &PdGravitySpec,
    q_d: f64,
    q: f64,
    qd: f64,
    w_echo: f64,
    gravity: f64,
) -> (f64, f64, f64) {
    let u = s.kp * (q_d - q) - s.kd * qd + gravity;
    let v_m = scattering::plant_return_wave(s.b, w_echo, qd); // (3.11)
                                                              // (3.5) with q̇_d = 0 and u in place of K_m e_m
    let tau_m = scattering::controller_tau(s.b, 0.0, v_m, u);
    let w_m = scattering::controller_wave(s.b, tau_m, v_m); // (3.6)
    (tau_m, v_m, w_m)
}

impl KindSpec for PdGravitySpec {
    fn entry(&self) -> &'static KindEntry {
        &ENTRY
    }
    fn outputs(&self, node: &str) -> Vec<(String, String)> {
        own_ports(node, &["wave", "monitor"])
    }
    fn input_ports(&self) -> Vec<PortDecl> {
        vec![PortDecl::one("reference"), PortDecl::one("state")]
    }
    fn output_message(&self, port: &str) -> Option<MessageDecl> {
        match port {
            "wave" => MessageDecl::of_body("wave"),
            "monitor" => Some(MessageDecl {
                kind: "pd_monitor".into(),
                fields: ["q_d", "q_hat", "tau_m", "gravity", "v_m"]
                    .iter()
                    .map(|f| FieldDecl::vector(f, Some(1)))
                    .collect(),
            }),
            _ => None,
        }
    }
    /// The plant must be a pendulum: its gravity is what is compensated.
    fn check(&self, _me: &NodeSpec, cx: &CheckCtx) -> Result<(), ConfigError> {
        match cx.node(&self.plant) {
            Some(n) if n.kind.ask::<Pendulum>().is_some() => Ok(()),
            Some(n) => Err(cx.table.error(
                "plant",
                format!(
                    "{} is a {}: pd-gravity compensates a pendulum's gravity",
                    self.plant,
                    n.kind.name()
                ),
            )),
            None => Err(cx
                .table
                .error("plant", format!("no node named \"{}\"", self.plant))),
        }
    }
    fn build(&self, me: &NodeSpec, g: &Graph) -> Result<Box<dyn NodeLogic>, String> {
        let model = g
            .node(&self.plant)
            .and_then(|n| n.kind.ask::<Pendulum>())
            .ok_or_else(|| format!("{} is not a pendulum", self.plant))?;
        Ok(Box::new(PdGravityLogic {
            spec: self.clone(),
            model,
            timing: LoopTiming::of(me),
            q_d: None,
            state: None,
        }))
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
}

pub struct PdGravityLogic {
    spec: PdGravitySpec,
    model: Pendulum,
    timing: LoopTiming,
    q_d: Option<f64>,
    /// (q̂, q̂̇, echoed w) of the newest state.
    state: Option<(f64, f64, f64)>,
}

impl NodeLogic for PdGravityLogic {
    fn timing(&self) -> Option<LoopTiming> {
        Some(self.timing)
    }
    fn on_message(&mut self, _now: f64, input: usize, env: &Envelope) -> Result<(), String> {
        match (input, &env.body) {
            (0, Body::Reference { q_d }) if q_d.len() == 1 => self.q_d = Some(q_d[0]),
            (1, Body::State { q, qd, w, .. }) if q.len() == 1 && qd.len() == 1 => {
                // before any wave reached the plant it echoes none
                self.state = Some((q[0], qd[0], w.first().copied().unwrap_or(0.0)));
            }
            (i, b) => return Err(format!("input {i}: unexpected {}", b.kind())),
        }
        Ok(())
    }
    fn on_tick(&mut self, _now: f64, out: &mut Vec<Emit>) {
        // nothing to act on before both the reference and a state arrived
        let (Some(q_d), Some((q, qd, w_echo))) = (self.q_d, self.state) else {
            return;
        };
        let gravity = self.model.gravity_torque(q);
        let (tau_m, v_m, w_m) = controller_end(&self.spec, q_d, q, qd, w_echo, gravity);
        out.push(Emit::Body {
            port: 0,
            body: Body::Wave {
                w: vec![w_m],
                b: vec![self.spec.b],
                q_hat: vec![],
                e: 0.0,
            },
        });
        let monitor = Body::fields_message(
            "pd_monitor",
            vec![
                ("q_d".into(), vec![q_d]),
                ("q_hat".into(), vec![q]),
                ("tau_m".into(), vec![tau_m]),
                ("gravity".into(), vec![gravity]),
                ("v_m".into(), vec![v_m]),
            ],
        );
        // the names above are valid: building the message cannot fail
        if let Ok(body) = monitor {
            out.push(Emit::Body { port: 1, body });
        }
    }
}

/// The final error |q − q_d| and when the pendulum entered the tolerance
/// band for good (null if it is outside at the end).
fn metrics(m: &MetricsSpec, _g: &Graph, src: &dyn SeriesSource) -> Result<Value, String> {
    let state = src.series(m.role("plant"), "state")?;
    let monitor = src.series(m.role("controller"), "monitor")?;
    let q_d = monitor
        .last_vector("q_d")
        .and_then(|v| v.first().copied())
        .ok_or("the controller never acted")?;
    let (tc, qc) = (
        state.col("t").ok_or("no t")?,
        state.col("q[0]").ok_or("no q[0]")?,
    );
    let tol = m.param("tolerance");
    let mut settled: Option<f64> = None;
    for r in state.rows() {
        if (r[qc] - q_d).abs() < tol {
            settled.get_or_insert(r[tc]);
        } else {
            settled = None;
        }
    }
    let last = state.last_row().ok_or("no state")?;
    Ok(json!({
        "final_q": last[qc],
        "q_d": q_d,
        "final_error": (last[qc] - q_d).abs(),
        "settle_time_s": settled,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// At rest the wave line hands the plant exactly the controller's
    /// force: w = w_m and v = w make √(2b) w = τ_m = u ((3.6), (3.10),
    /// (3.11)).
    #[test]
    fn at_rest_the_plant_receives_the_controllers_force() {
        let s = PdGravitySpec {
            plant: "p".into(),
            kp: 4.0,
            kd: 1.0,
            b: 0.5,
        };
        let (q_d, q, g) = (1.0, 0.8, 2.5);
        // at rest: the wave the plant echoes is the one that holds it,
        // w = τ/√(2b) with τ = τ_m = K_p (q_d − q) + g(q)
        let tau_m = s.kp * (q_d - q) + g;
        let w = tau_m / (2.0 * s.b).sqrt();
        let (t, v, w_m) = controller_end(&s, q_d, q, 0.0, w, g);
        assert!((t - tau_m).abs() < 1e-12);
        assert!((v - w).abs() < 1e-12);
        assert!((w_m - w).abs() < 1e-12);
        assert!((scattering::plant_tau(s.b, w_m) - tau_m).abs() < 1e-12);
    }

    /// Whatever the returning wave, the plant applies u: (3.5) and (3.6)
    /// give w_m = u / √(2b), so √(2b) w_m = u.
    #[test]
    fn the_command_reaches_the_plant_whatever_returns() {
        let s = PdGravitySpec {
            plant: "p".into(),
            kp: 2.0,
            kd: 0.7,
            b: 0.8,
        };
        for (q, qd, w_echo) in [(0.1, 0.5, -3.0), (1.2, -2.0, 0.4), (0.0, 0.0, 9.0)] {
            let g = 1.7 * f64::sin(q);
            let (_, _, w_m) = controller_end(&s, 1.0, q, qd, w_echo, g);
            let u = s.kp * (1.0 - q) - s.kd * qd + g;
            assert!((scattering::plant_tau(s.b, w_m) - u).abs() < 1e-12);
        }
    }
}
