//! Kind `teleop-master` (`kind = "master"`, `mode = "teleop"`): the master
//! side of a bilateral teleoperator (Chapter 5), run by master-node: the
//! master robot and its operator, the PBC law (5.4), the scattering
//! (5.7)-(5.9) and the impedance update (5.16). Input `wave` (v_m with the
//! slave's f_s); outputs `wave` (u_m with b_m(t)) and `monitor`. Owns the
//! teleoperation metrics.

use crate::config::{ConfigError, Reader};
use crate::dynamics::{ModelSpec, Rk4Plant};
use crate::graph::{Graph, NodeSpec};
use crate::kinds::{
    from_json, own_ports, Kind, KindEntry, KindSpec, MetricEntry, MetricsSpec, ParseCtx, PortDecl,
    Select,
};
use crate::laws::passivity::{LineReceiver, LineSender, Remedy};
use crate::laws::teleop::{pbc_torque, r_of, scatter_joints, Impedance, ImpedanceLaw, Operator};
use crate::metrics::{diff, norm, Series, SeriesSource};
use crate::msg::{Body, Envelope};
use crate::net::DelayModel;
use crate::node::{Emit, LoopTiming, NodeLogic};
use nalgebra::DVector;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use std::any::Any;

pub static ENTRY: KindEntry = KindEntry {
    name: "teleop-master",
    kind: "master",
    select: Some(Select {
        field: "mode",
        value: "teleop",
        default: false,
    }),
    binary: "master-node",
    periodic: true,
    parse,
    from_json: from_json::<TeleopMasterSpec>,
    doc: "teleoperation master: robot, operator, PBC, scattering, b_m(t) (Chapter 5)",
};

pub static METRICS: MetricEntry = MetricEntry {
    name: "teleop",
    roles: &["plant", "controller", "reference"],
    params: &[],
    reads: &[],
    reads_in: None,
    compute: metrics,
};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TeleopMasterSpec {
    pub model: ModelSpec,
    pub q0: Vec<f64>,
    pub qd0: Vec<f64>,
    /// Λ of (5.4)/(5.6), diagonal.
    pub lambda: Vec<f64>,
    pub impedance: Impedance,
    pub operator: Operator,
    pub substeps: usize,
    /// How the master treats the slave's wave line (`laws::passivity`).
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
    let q0 = r.opt_vec_f64("q0")?.unwrap_or_else(|| vec![0.0; n]);
    let qd0 = r.opt_vec_f64("qd0")?.unwrap_or_else(|| vec![0.0; n]);
    if q0.len() != n || qd0.len() != n {
        return Err(r.error("q0", format!("q0 and qd0 need {n} entries")));
    }
    let lambda = r.vec_len("lambda", n)?;
    r.positive_entries("lambda", &lambda, "Λ must be positive definite (5.4)")?;
    let lambda_hat = match r.opt_vec_f64("lambda_hat")? {
        None => lambda.iter().map(|l| l / 1.01).collect(),
        Some(v) => {
            if v.len() != n {
                return Err(r.error(
                    "lambda_hat",
                    format!("has {} entries, expected {n} (one per coordinate)", v.len()),
                ));
            }
            v
        }
    };
    r.positive_entries(
        "lambda_hat",
        &lambda_hat,
        "Λ̂ must be positive definite (5.16)",
    )?;
    if let Some(j) = (0..n).find(|&j| lambda_hat[j] >= lambda[j]) {
        return Err(r.error(
            "lambda_hat",
            format!(
                "Λ̂[{j}] = {} >= Λ[{j}] = {}: Theorems 5.4.1-5.4.2 need Λ̂ < Λ (the proof of (5.20) uses Λ - Λ̂ > 0)",
                lambda_hat[j], lambda[j]
            ),
        ));
    }
    let b_free = r.vec_len("b_free", n)?;
    r.positive_entries(
        "b_free",
        &b_free,
        "the free-motion wave impedance must be > 0",
    )?;
    let b_cont = r.vec_len("b_cont", n)?;
    if let Some(j) = (0..n).find(|&j| b_cont[j] < b_free[j]) {
        return Err(r.error("b_cont", format!("b_cont[{j}] = {} < b_free[{j}] = {}: the contact impedance must be >= the free one", b_cont[j], b_free[j])));
    }
    let mode = r.opt_str("impedance")?.unwrap_or_else(|| "adaptive".into());
    let law = match (mode.as_str(), r.opt_str("law")?.as_deref()) {
        ("constant", _) => ImpedanceLaw::Constant,
        ("adaptive", Some("ramp") | None) => ImpedanceLaw::Ramp,
        ("adaptive", Some("proportional")) => ImpedanceLaw::Proportional,
        ("adaptive", Some(l)) => {
            return Err(r.error(
                "law",
                format!(
                    "unknown impedance law \"{l}\" (known: ramp (5.5.1), proportional (5.5.2))"
                ),
            ))
        }
        (m, _) => {
            return Err(r.error(
                "impedance",
                format!("unknown impedance mode \"{m}\" (known: adaptive, constant)"),
            ))
        }
    };
    let o = r.table("operator")?;
    let operator = match o.str("model")?.as_str() {
        "force-then-pd" => Operator::ForceThenPd {
            force: o.vec_len("force", n)?,
            switch_time: o.f64("switch_time")?,
            kp: o.vec_len("kp", n)?,
            kd: o.vec_len("kd", n)?,
        },
        "pd-hand" => {
            let (t_go, t_move, t_hold) = (o.f64("t_go")?, o.f64("t_move")?, o.f64("t_hold")?);
            if t_move <= 0.0 || t_go < 0.0 || t_hold < 0.0 {
                return Err(o.error("t_move", "need t_go >= 0, t_move > 0, t_hold >= 0"));
            }
            let f_max = o.vec_len("f_max", n)?;
            o.positive_entries(
                "f_max",
                &f_max,
                "Theorem 5.4.2 assumes a bounded human force",
            )?;
            Operator::PdHand {
                q0: o.vec_len("q0", n)?,
                q_c: o.vec_len("q_c", n)?,
                t_go,
                t_move,
                t_hold,
                kp: o.vec_len("kp", n)?,
                kd: o.vec_len("kd", n)?,
                f_max,
            }
        }
        other => {
            return Err(o.error(
                "model",
                format!("unknown operator \"{other}\" (known: force-then-pd, pd-hand)"),
            ))
        }
    };
    o.finish()?;
    let substeps = r.opt_u64("substeps")?.unwrap_or(4).max(1) as usize;
    Ok(Kind::new(TeleopMasterSpec {
        model,
        q0,
        qd0,
        lambda,
        impedance: Impedance {
            law,
            b_free,
            b_cont,
            lambda_hat,
        },
        operator,
        substeps,
        passivity,
    }))
}

impl KindSpec for TeleopMasterSpec {
    fn entry(&self) -> &'static KindEntry {
        &ENTRY
    }
    fn output_message(&self, port: &str) -> Option<crate::msg::MessageDecl> {
        crate::msg::MessageDecl::of_body(match port {
            "wave" => "teleop_wave",
            "monitor" => "teleop_monitor",
            _ => return None,
        })
    }
    fn outputs(&self, node: &str) -> Vec<(String, String)> {
        own_ports(node, &["wave", "monitor"])
    }
    fn input_ports(&self) -> Vec<PortDecl> {
        vec![PortDecl::one("wave")]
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
    fn build(&self, me: &NodeSpec, _g: &Graph) -> Result<Box<dyn NodeLogic>, String> {
        Ok(Box::new(TeleopMasterLogic::new(me, self)?))
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
}

/// The teleoperation metrics: plant = the slave robot, reference = the master.
fn metrics(m: &MetricsSpec, g: &Graph, src: &dyn SeriesSource) -> Result<Value, String> {
    let slave = src.series(m.role("plant"), "state")?;
    let master_name = m.role("reference");
    let master = src.series(master_name, "monitor")?;
    let lambda = g
        .node(master_name)
        .and_then(|n| n.kind.get::<TeleopMasterSpec>())
        .map(|s| s.lambda.clone())
        .unwrap_or_default();
    // the nominal delay of the route that carries the master's wave
    let key = format!("{master_name}/wave");
    let t_m = g
        .routes_from(&key)
        .next()
        .map(|e| match &e.imp().delay {
            DelayModel::Constant(d) => *d,
            _ => 0.0,
        })
        .unwrap_or(0.0);
    Ok(teleop_metrics(&master, &slave, t_m, &lambda))
}

/// Master: input `wave` (0) = v_m(t) = v_s(t - T_s) with f_s(t - T_s);
/// outputs `wave` (0) = u_m with b_m(t), `monitor` (1).
pub struct TeleopMasterLogic {
    robot: Rk4Plant,
    lambda: Vec<f64>,
    impedance: Impedance,
    operator: Operator,
    b: Vec<f64>,
    /// The slave's wave line (what is applied of v_m each tick) and the
    /// outgoing line's energy.
    line: LineReceiver,
    sent: LineSender,
    v_m: Vec<f64>,
    /// The slave's wave is stale: brake (see `on_stale`).
    wave_stale: bool,
    f_remote: Vec<f64>,
    timing: LoopTiming,
}

impl TeleopMasterLogic {
    pub fn new(spec: &NodeSpec, m: &TeleopMasterSpec) -> Result<Self, String> {
        let model = m.model.build().map_err(|e| e.to_string())?;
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
            line: LineReceiver::new(m.passivity),
            sent: LineSender::default(),
            v_m: vec![0.0; n],
            wave_stale: false,
            f_remote: vec![0.0; n],
            timing: LoopTiming::of(spec),
        })
    }
}

impl NodeLogic for TeleopMasterLogic {
    /// The certificate of the slave's wave line (input 0).
    fn report(&self) -> Value {
        crate::laws::passivity::report(&[(0, &self.line)])
    }
    fn timing(&self) -> Option<LoopTiming> {
        Some(self.timing)
    }
    /// Safe action of the teleoperation master: while the slave's wave is
    /// stale, the device acts as if the slave were at rest where the device
    /// is (`at_rest_waves`: τ = -b q̇/2, the operator feels a brake) and no
    /// remote force is displayed, never one that is arbitrarily old.
    fn on_stale(&mut self, _input: usize, stale: bool) {
        self.wave_stale = stale;
        self.line.set_stale(stale);
        if stale {
            self.f_remote.iter_mut().for_each(|f| *f = 0.0);
        }
    }
    fn on_message(&mut self, _now: f64, _input: usize, env: &Envelope) -> Result<(), String> {
        let n = self.b.len();
        match &env.body {
            Body::TeleopWave { wave, force, e, .. } if wave.len() == n && force.len() == n => {
                // a remedy drops a reordered sample, its force reading too
                if self.line.take(crate::kinds::arrival(env, *e, wave)) {
                    self.f_remote.copy_from_slice(force);
                }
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
        let brake = self
            .wave_stale
            .then(|| crate::laws::teleop::at_rest_waves(&self.b, q.as_slice(), &self.lambda));
        // v_m as the line delivers it this tick (None: the start-up mirror)
        let h = self.timing.period;
        let tick = self.line.tick(t, h, &mut self.v_m);
        let arriving = tick.some.then_some(self.v_m.as_slice());
        let (tau, u) = scatter_joints(&self.b, brake.as_deref().or(arriving), &r);
        let sq: f64 = u.iter().map(|x| x * x).sum();
        let e = self.sent.send(sq, h);
        let f_h = self.operator.force(t, &q, &qd);
        out.push(Emit::Body {
            port: 0,
            body: Body::TeleopWave {
                wave: u,
                b: self.b.clone(),
                force: vec![0.0; n],
                e,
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
                line: self.line.line_values(&tick).to_vec(),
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

/// Metrics of a teleoperation scenario (Chapter 5), from the master's
/// monitor (q_m, q̇_m, f_m = operator force, b_m) and the slave robot's state
/// (q_s, q̇_s, f_s = contact force). `t_m` is the master-to-slave delay,
/// `lambda` the master's Λ.
///
/// - contact interval: from the first to the last slave sample with f_s ≠ 0;
///   a sample of it is *static* when ‖q̇_m‖ and ‖q̇_s‖ are below 1e-2 then
///   and 0.1 s later;
/// - `contact_error`: ‖q_m - q_s‖ over the contact: its mean, its value at
///   the end of contact, and its value at the last static sample (the
///   position drift at rest against the wall, what Section 5.5 reports);
/// - `free_motion_error`: max ‖q_m - q_s‖ after the contact ended;
/// - `rms_tracking_error`: RMS of ‖q_m(t - T_m) - q_s(t)‖ over the run;
/// - `force_reflection_error`: ‖f_m + f_s‖ at the last static sample, (5.3);
/// - `quasi_static_error_prediction`: 2‖(b_m Λ)⁻¹ f_m‖ at that sample, the
///   steady-state error of Section 5.4.4 (exact only once b_m is constant).
pub fn teleop_metrics(master: &Series, slave: &Series, t_m: f64, lambda: &[f64]) -> Value {
    let st = slave.times();
    let sq = slave.vector_cols("q");
    let sqd = slave.vector_cols("qd");
    let sf = slave.vector_cols("f");
    let row = |r: &[f64], cols: &[usize]| cols.iter().map(|&c| r[c]).collect::<Vec<f64>>();
    let contact: Vec<usize> = (0..slave.len())
        .filter(|&i| norm(&row(slave.row(i), &sf)) > 0.0)
        .collect();
    let err_at = |i: usize| -> Option<f64> {
        let qm = master.vector_at("q", st[i])?;
        Some(norm(&diff(&qm, &row(slave.row(i), &sq))))
    };
    let is_static = |i: usize| -> bool {
        let r = slave.row(i);
        norm(&row(r, &sf)) > 0.0
            && norm(&row(r, &sqd)) < 1e-2
            && master
                .vector_at("qd", st[i])
                .is_some_and(|v| norm(&v) < 1e-2)
    };
    let mut out = json!({
        "contact_interval_s": null,
        "contact_error": null,
        "free_motion_error": null,
        "force_reflection_error": null,
        "quasi_static_error_prediction": null,
    });
    if let (Some(&a), Some(&b)) = (contact.first(), contact.last()) {
        let errs: Vec<f64> = (a..=b).filter_map(err_at).collect();
        let mean = errs.iter().sum::<f64>() / errs.len().max(1) as f64;
        let free = (b + 1..slave.len())
            .filter_map(err_at)
            .fold(None, |m: Option<f64>, e| Some(m.map_or(e, |m| m.max(e))));
        // static: at rest now and still 0.1 s later (so the instant an input
        // jumps, before the robots have had time to move, does not count)
        let later = |i: usize| st.partition_point(|t| *t < st[i] + 0.1).min(st.len() - 1);
        let last_static = (a..=b).rev().find(|&i| is_static(i) && is_static(later(i)));
        let mut stat = json!(null);
        if let Some(i) = last_static {
            let t = st[i];
            let f_s = row(slave.row(i), &sf);
            let fm = master.vector_at("f", t).unwrap_or_default();
            let bm = master.vector_at("b", t).unwrap_or_default();
            let refl = norm(&fm.iter().zip(&f_s).map(|(x, y)| x + y).collect::<Vec<_>>());
            let pred = 2.0
                * norm(
                    &fm.iter()
                        .zip(&bm)
                        .zip(lambda)
                        .map(|((f, b), l)| f / (b * l))
                        .collect::<Vec<_>>(),
                );
            out["force_reflection_error"] = json!(refl);
            out["quasi_static_error_prediction"] = json!(pred);
            stat = json!({ "t": t, "error": err_at(i), "f_m": fm, "f_s": f_s, "b_m": bm });
        }
        out["contact_interval_s"] = json!([st[a], st[b]]);
        out["contact_error"] =
            json!({ "mean": mean, "at_end_of_contact": err_at(b), "static": stat["error"] });
        out["last_static_contact"] = stat;
        out["free_motion_error"] = json!(free);
    }
    let mut sq_sum = 0.0;
    let mut count = 0usize;
    for (i, &t) in st.iter().enumerate() {
        if t < t_m {
            continue;
        }
        if let Some(qm) = master.vector_at("q", t - t_m) {
            let e = norm(&diff(&qm, &row(slave.row(i), &sq)));
            sq_sum += e * e;
            count += 1;
        }
    }
    out["rms_tracking_error"] = json!((count > 0).then(|| (sq_sum / count as f64).sqrt()));
    out["b_m_final"] = json!(master.last_vector("b"));
    out["final_q_m"] = json!(master.last_vector("q"));
    out["final_q_s"] = json!(slave.last_vector("q"));
    out
}
