//! Kind `mrrc` (`kind = "controller"`, `law = "mrrc"`): the passivity-based
//! model reference robust controller of Chapter 3 with the full-state
//! compensator (3.27)-(3.30). Inputs `reference` (q_d from a reference
//! source) and `state` (the plant's state through the channel); outputs
//! `wave` (w_m, to the plant through the channel) and `monitor`.
//! Cross-checks: the plant it names exists, has as many coordinates, and
//! advertises ρ > b (Theorem 3.3.1); its state input comes from that plant.

use super::plant::PlantFacts;
use super::reference::check_reference_input;
use super::{
    from_json, own_ports, CheckCtx, Kind, KindEntry, KindSpec, MetricEntry, MetricsSpec, ParseCtx,
    PortDecl, Select,
};
use crate::config::{ConfigError, Reader};
use crate::graph::{Graph, NodeSpec};
use crate::laws::mrrc::{CompensatorParams, DelayedPlant, Mrrc, MrrcParams};
use crate::laws::passivity::{LineReceiver, LineSender, Remedy};
use crate::metrics::{settle_times, Series, SeriesSource};
use crate::msg::{Body, Envelope};
use crate::node::{Emit, LoopTiming, NodeLogic};
use nalgebra::DVector;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use std::any::Any;

pub static ENTRY: KindEntry = KindEntry {
    name: "mrrc",
    kind: "controller",
    select: Some(Select {
        field: "law",
        value: "mrrc",
        default: false,
    }),
    binary: "controller-node",
    periodic: true,
    parse,
    from_json: from_json::<MrrcSpec>,
    doc: "MRRC with scattering and the full-state compensator (Chapter 3)",
};

pub static METRICS: MetricEntry = MetricEntry {
    name: "mrrc",
    roles: &["plant", "controller", "reference"],
    params: &[("settle_tolerance", 0.05)],
    reads: &[
        ("plant", "state", &["q"]),
        ("controller", "monitor", &["q_m", "energy"]),
        ("reference", "reference", &["q_d"]),
    ],
    reads_in: None,
    compute: metrics,
};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MrrcSpec {
    /// The plant node this controller drives.
    pub plant: String,
    pub params: MrrcParams,
    pub substeps: usize,
    /// How the controller treats the returning line (`laws::passivity`).
    #[serde(default)]
    pub passivity: Remedy,
}

fn parse(r: &Reader, cx: &ParseCtx) -> Result<Kind, ConfigError> {
    let plant = r.str("plant")?;
    let passivity = super::parse_remedy(r, cx)?;
    let b = r.f64("b")?;
    let a_m = r.vec_f64("a_m")?;
    let n = a_m.len();
    let compensator = if r.opt_bool("compensator")?.unwrap_or(true) {
        Some(CompensatorParams {
            gamma: r.vec_len("gamma", n)?,
            delta: r.vec_len("delta", n)?,
            sigma: r.vec_len("sigma", n)?,
            alpha: r.vec_len("alpha", n)?,
        })
    } else {
        for k in ["gamma", "delta", "sigma", "alpha"] {
            r.opt_vec_f64(k)?; // allowed, unused
        }
        None
    };
    let params = MrrcParams {
        a_m,
        k_d: r.vec_len("k_d", n)?,
        b,
        k_m: r.vec_len("k_m", n)?,
        compensator,
        q_m0: match r.opt_vec_f64("q_m0")? {
            None => vec![0.0; n],
            Some(_) => r.vec_len("q_m0", n)?,
        },
    };
    params
        .validate(n)
        .map_err(|e| r.error(e.field, e.message))?;
    let substeps = super::parse_substeps(r, 1)?;
    Ok(Kind::new(MrrcSpec {
        plant,
        params,
        substeps,
        passivity,
    }))
}

impl KindSpec for MrrcSpec {
    fn entry(&self) -> &'static KindEntry {
        &ENTRY
    }
    fn output_message(&self, port: &str) -> Option<crate::msg::MessageDecl> {
        crate::msg::MessageDecl::of_body(match port {
            "wave" => "wave",
            "monitor" => "mrrc_monitor",
            _ => return None,
        })
    }
    fn outputs(&self, node: &str) -> Vec<(String, String)> {
        own_ports(node, &["wave", "monitor"])
    }
    fn input_ports(&self) -> Vec<PortDecl> {
        vec![PortDecl::one("reference"), PortDecl::one("state")]
    }
    fn check(&self, me: &NodeSpec, cx: &CheckCtx) -> Result<(), ConfigError> {
        let r = cx.table;
        let plant = &self.plant;
        // any plant kind that offers its facts (lagnet's, or one's own)
        let Some(p) = cx.node(plant).and_then(|n| n.kind.ask::<PlantFacts>()) else {
            return Err(r.error("plant", format!("no plant node named \"{plant}\"")));
        };
        let n = self.params.a_m.len();
        if p.dof != n {
            return Err(r.error(
                "a_m",
                format!(
                    "has {n} entries, plant `{plant}` (model {}) has {} coordinates",
                    p.model, p.dof
                ),
            ));
        }
        // Stability: Theorem 3.3.1 needs b < ρ (ρ: the plant's advertised bound).
        if self.params.b >= p.rho {
            return Err(r.error(
                "b",
                format!(
                    "violates the stability condition b < ρ of Theorem 3.3.1 (Remark 3.3.1): b = {} but plant `{plant}` (model {}) advertises ρ = {}",
                    self.params.b, p.model, p.rho
                ),
            ));
        }
        // The state input must come from that plant, possibly through routes.
        let state = me.input_key("state").unwrap_or_default();
        if cx.origin_of(&state).as_deref() != Some(&format!("{plant}/state")) {
            return Err(r.error(
                "plant",
                format!("input `state` ({state}) is not the state of plant `{plant}`"),
            ));
        }
        check_reference_input(me, cx, n)
    }
    fn wave_outputs(&self) -> Vec<String> {
        vec!["wave".into()]
    }
    fn wave_inputs(&self) -> &'static [&'static str] {
        &["state"]
    }
    fn remedy(&self) -> Remedy {
        self.passivity
    }
    fn build(&self, me: &NodeSpec, _g: &Graph) -> Result<Box<dyn NodeLogic>, String> {
        let mut m = Mrrc::new(self.params.clone()).map_err(|e| e.to_string())?;
        m.substeps = self.substeps;
        Ok(Box::new(MrrcLogic::new(me, m, self.passivity)))
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
}

fn metrics(m: &MetricsSpec, _g: &Graph, src: &dyn SeriesSource) -> Result<Value, String> {
    let plant = src.series(m.role("plant"), "state")?;
    let monitor = src.series(m.role("controller"), "monitor")?;
    let reference = src.series(m.role("reference"), "reference")?;
    Ok(mrrc_metrics(
        m.param("settle_tolerance"),
        &plant,
        &monitor,
        &reference,
    ))
}

/// The MRRC controller node: inputs `reference` (0) and `state` (1);
/// outputs `wave` (0) and `monitor` (1).
pub struct MrrcLogic {
    ctl: Mrrc,
    timing: LoopTiming,
    q_d: Option<DVector<f64>>,
    plant: Option<DelayedPlant>,
    /// The returning line (v decoded from each state as it arrives) and
    /// the outgoing one's energy.
    line: LineReceiver,
    sent: LineSender,
    v: DVector<f64>,
}

impl MrrcLogic {
    pub fn new(spec: &NodeSpec, ctl: Mrrc, remedy: Remedy) -> Self {
        let n = ctl.dof();
        Self {
            ctl,
            timing: LoopTiming::of(spec),
            q_d: None,
            plant: None,
            line: LineReceiver::new(remedy),
            sent: LineSender::default(),
            v: DVector::zeros(n),
        }
    }
}

impl NodeLogic for MrrcLogic {
    /// The certificate of the returning line (input 1).
    fn report(&self) -> Value {
        crate::laws::passivity::report(&[(1, &self.line)])
    }
    /// Safe action of the MRRC controller: when the plant's state (its
    /// input 1) goes stale, the line from the plant is treated as empty, as
    /// before its first sample: v(t - T1) = 0 and no compensation. A zero
    /// wave carries no energy, so the controller stays passive whatever
    /// the line does; the reference model keeps tracking q_d. A stale
    /// reference (input 0) keeps the last q_d (a set-point, safe to hold).
    fn on_stale(&mut self, input: usize, stale: bool) {
        if input == 1 {
            self.line.set_stale(stale);
        }
    }
    fn timing(&self) -> Option<LoopTiming> {
        Some(self.timing)
    }
    fn on_message(&mut self, _now: f64, input: usize, env: &Envelope) -> Result<(), String> {
        let n = self.ctl.dof();
        match (input, &env.body) {
            (0, Body::Reference { q_d }) if q_d.len() == n => match &mut self.q_d {
                Some(held) => held.copy_from_slice(q_d),
                None => self.q_d = Some(DVector::from_column_slice(q_d)),
            },
            (1, Body::State { q, qd, w, e, .. })
                if q.len() == n && qd.len() == n && w.len() == n =>
            {
                // the returning wave v = w - √(2b) q̇ (3.11), (3.41), into the line
                let b = self.ctl.params().b;
                for i in 0..n {
                    self.v[i] = crate::laws::scattering::plant_return_wave(b, w[i], qd[i]);
                }
                // a remedy drops a reordered sample: its measurement too
                if !self.line.take(super::arrival(env, *e, self.v.as_slice())) {
                    return Ok(());
                }
                // into the held sample's buffers: a measurement allocates nothing
                match &mut self.plant {
                    Some(p) => {
                        p.q.copy_from_slice(q);
                        p.qd.copy_from_slice(qd);
                        p.w.copy_from_slice(w);
                    }
                    None => {
                        self.plant = Some(DelayedPlant {
                            q: DVector::from_column_slice(q),
                            qd: DVector::from_column_slice(qd),
                            w: DVector::from_column_slice(w),
                        })
                    }
                }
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
    fn on_tick(&mut self, now: f64, out: &mut Vec<Emit>) {
        // The monitor records the state the step starts from; until the
        // first reference arrives the model holds its own state.
        let c = &self.ctl;
        let q_d = self.q_d.as_ref().unwrap_or(&c.q_m).as_slice().to_vec();
        let (q_m, qd_m, q_md, energy) = (
            c.q_m.as_slice().to_vec(),
            c.qd_m.as_slice().to_vec(),
            c.q_md.as_slice().to_vec(),
            c.energy.as_slice().to_vec(),
        );
        // v(t - T1) as the line delivers it; nothing before the first
        // sample or while stale: an empty line, v = 0, no compensation
        let h = self.timing.period;
        let tick = self.line.tick(now, h, self.v.as_mut_slice());
        let plant = if tick.some { self.plant.as_ref() } else { None };
        let q_d_now = match &self.q_d {
            Some(q_d) => std::borrow::Cow::Borrowed(q_d),
            None => std::borrow::Cow::Owned(self.ctl.q_m.clone()),
        };
        let o = self.ctl.step_with_wave(&q_d_now, plant, self.v.clone(), h);
        let sq: f64 = o.w_m.iter().map(|x| x * x).sum();
        out.push(Emit::Body {
            port: 0,
            body: Body::Wave {
                w: o.w_m.data.into(),
                b: vec![self.ctl.params().b],
                q_hat: Vec::new(),
                e: self.sent.send(sq, h),
            },
        });
        out.push(Emit::Body {
            port: 1,
            body: Body::MrrcMonitor {
                q_m,
                qd_m,
                q_md,
                q_d,
                v: o.v.data.into(),
                v_m: o.v_m.data.into(),
                energy,
                line: self.line.line_values(&tick).to_vec(),
            },
        });
    }
}

/// Metrics of an MRRC scenario (Chapter 3) as a JSON object.
pub fn mrrc_metrics(
    settle_tolerance: f64,
    plant: &Series,
    monitor: &Series,
    reference: &Series,
) -> Value {
    let q = plant.last_vector("q");
    let qm = monitor.last_vector("q_m");
    let err = match (&q, &qm) {
        (Some(q), Some(qm)) => Some(qm.iter().zip(q).map(|(a, b)| a - b).collect::<Vec<f64>>()),
        _ => None,
    };
    let q_d = reference.last_vector("q_d");
    let final_error_to_qd = match (&q, &q_d) {
        (Some(q), Some(qd)) => Some(q.iter().zip(qd).map(|(a, b)| a - b).collect::<Vec<f64>>()),
        _ => None,
    };
    json!({
        "final_t": plant.times().last(),
        "final_q": q,
        "final_qm": qm,
        "final_q_d": q_d,
        "final_tracking_error": err,
        "final_error_to_q_d": final_error_to_qd,
        "settle_tolerance": settle_tolerance,
        "settle_time_s": settle_times(plant, reference, settle_tolerance),
        "compensator_energy_final": monitor.last_vector("energy"),
        "compensator_energy_min": monitor.vector_cols("energy").iter().map(|&c| {
            monitor.rows().map(|r| r[c]).fold(f64::INFINITY, f64::min)
        }).collect::<Vec<f64>>(),
        "samples": { "plant": plant.len(), "monitor": monitor.len(), "reference": reference.len() },
    })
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

    fn monitor_v(out: &[Emit]) -> Vec<f64> {
        out.iter()
            .find_map(|e| match e {
                Emit::Body {
                    body: Body::MrrcMonitor { v, .. },
                    ..
                } => Some(v.clone()),
                _ => None,
            })
            .expect("a monitor sample")
    }

    /// The MRRC safe action: a stale plant state empties the returning
    /// line (v = 0), a fresh one brings it back.
    #[test]
    fn a_stale_plant_state_is_an_empty_line() {
        let src = include_str!("../../../../launch/graphs/mrrc_manipulator.toml");
        let g = Graph::from_toml(
            &crate::kinds::builtin(),
            "mrrc_manipulator.toml",
            src,
            &plain_hold(),
        )
        .unwrap();
        let mut l = build_logic(&g, "controller").unwrap();
        let state = Envelope::new(
            0,
            "plant",
            0.0,
            Body::State {
                q: vec![0.1, 0.2],
                qd: vec![0.3, -0.4],
                w: vec![0.5, 0.6],
                b: vec![0.3],
                f: vec![0.0, 0.0],
                e: 0.0,
                line: vec![],
            },
        );
        l.on_message(0.0, 1, &state).unwrap();
        let mut out = Vec::new();
        l.on_tick(0.0025, &mut out);
        assert!(monitor_v(&out).iter().any(|v| *v != 0.0));
        l.on_stale(1, true);
        out.clear();
        l.on_tick(0.0075, &mut out);
        assert_eq!(monitor_v(&out), vec![0.0, 0.0]);
        l.on_stale(1, false);
        l.on_message(0.01, 1, &state).unwrap();
        out.clear();
        l.on_tick(0.0125, &mut out);
        assert!(monitor_v(&out).iter().any(|v| *v != 0.0));
    }
}
