//! The launch-file schema: a graph of nodes and the keys that connect them.
//!
//! A graph file is TOML with a `[scenario]` table, an optional
//! `[supervision]` and `[metrics]` table, and one `[nodes.<name>]` table per
//! node. [`Graph::from_toml`] validates everything before anything is
//! started — shapes, units, wiring, dimensions and the stability condition
//! of the law — and every error names the file, line and field.
//!
//! Keys are written relative to the run (`plant/state`); on the transport
//! they become `lagnet/<run>/plant/state`.

use crate::config::{apply_override_as, parse_toml, ConfigError, Item, Reader};
use crate::control::mrrc::{CompensatorParams, MrrcParams};
use crate::control::teleop::{Impedance, ImpedanceLaw, Operator};
use crate::dynamics::Wall;
use crate::dynamics::{model_by_name, ModelOverrides};
use crate::netem::{
    parse_trace, DelayModel, Impairments, Jitter, JitterDist, LossModel, Noise, Order, Quantize,
    JITTER_DISTS,
};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};

/// What the launcher does when a node exits before the end of the run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ExitPolicy {
    /// Stop every other node and fail the run, naming the node.
    StopAll,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Graph {
    pub name: String,
    pub title: String,
    pub source_file: String,
    /// Default duration (simulation seconds); `--duration` overrides.
    pub duration: f64,
    /// Default speed factor; `--speed` overrides.
    pub speed: f64,
    pub seed: u64,
    pub on_node_exit: ExitPolicy,
    pub metrics: Option<MetricsSpec>,
    pub nodes: Vec<NodeSpec>,
    /// The `--set` overrides that were applied, for the record.
    pub overrides: Vec<String>,
    /// Figures the scenario draws at the end of a run (`[[figures]]`).
    pub figures: Vec<FigureSpec>,
}

/// One figure: lines of recorded fields against time (or another field).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FigureSpec {
    /// File stem in the run's `plots/` directory.
    pub file: String,
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    /// Where the legend goes: upper-right (default), upper-left, lower-right, lower-left.
    pub legend: String,
    pub series: Vec<SeriesSpec>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SeriesSpec {
    /// Run-relative key of the topic.
    pub key: String,
    /// Column of the topic's CSV, e.g. `q[0]`.
    pub field: String,
    /// x column (default `t`).
    pub x_field: Option<String>,
    pub label: String,
    pub dashed: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NodeSpec {
    pub name: String,
    /// Loop rate in Hz (simulation time); `None` for event-driven nodes.
    pub rate: Option<f64>,
    /// Phase of the loop as a fraction of the period, in [0, 1).
    pub phase: f64,
    /// Input port -> relative key.
    pub inputs: BTreeMap<String, String>,
    pub kind: NodeKind,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum NodeKind {
    Plant(PlantSpec),
    Controller(ControllerSpec),
    Channel(ChannelSpec),
    Master(MasterSpec),
    /// The master side of a teleoperator (Chapter 5), run by master-node.
    TeleopMaster(TeleopMasterSpec),
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TeleopMasterSpec {
    pub model: String,
    pub q0: Vec<f64>,
    pub qd0: Vec<f64>,
    /// Λ of (5.4)/(5.6), diagonal.
    pub lambda: Vec<f64>,
    pub impedance: Impedance,
    pub operator: Operator,
    pub substeps: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TeleopSlaveSpec {
    /// The teleoperation master this slave is paired with.
    pub master: String,
    /// The slave controller's model of its robot, for (5.4).
    pub model: String,
    pub lambda: Vec<f64>,
    /// b_s before the first wave arrives (the master's b_free).
    pub b0: Vec<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlantSpec {
    pub model: String,
    pub overrides: ModelOverrides,
    pub q0: Vec<f64>,
    pub qd0: Vec<f64>,
    pub substeps: usize,
    /// A wall the plant can touch, with its force sensor.
    pub wall: Option<Wall>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum ControllerSpec {
    Mrrc { params: MrrcParams, substeps: usize },
    TeleopSlave(TeleopSlaveSpec),
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RouteSpec {
    pub from: String,
    pub to: String,
    /// What the route does to each message (delay, loss, ...).
    pub imp: Impairments,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChannelSpec {
    pub routes: Vec<RouteSpec>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MasterSpec {
    /// (start time, q_d) pairs, sorted by time, the first at t = 0.
    pub schedule: Vec<(f64, Vec<f64>)>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetricsSpec {
    pub kind: String,
    pub plant: String,
    pub controller: String,
    pub reference: String,
    pub settle_tolerance: f64,
}

/// The node binary that runs a kind.
pub fn binary_of(kind: &NodeKind) -> &'static str {
    match kind {
        NodeKind::Plant(_) => "plant-node",
        NodeKind::Controller(_) => "controller-node",
        NodeKind::Channel(_) => "channel-node",
        NodeKind::Master(_) | NodeKind::TeleopMaster(_) => "master-node",
    }
}

impl NodeSpec {
    /// Output port names and their relative keys.
    pub fn outputs(&self) -> Vec<(String, String)> {
        let own = |p: &str| (p.to_string(), format!("{}/{p}", self.name));
        match &self.kind {
            NodeKind::Plant(_) => vec![own("state")],
            NodeKind::Controller(ControllerSpec::Mrrc { .. }) => vec![own("wave"), own("monitor")],
            NodeKind::Controller(ControllerSpec::TeleopSlave(_)) => {
                vec![own("torque"), own("wave"), own("monitor")]
            }
            NodeKind::TeleopMaster(_) => vec![own("wave"), own("monitor")],
            NodeKind::Master(_) => vec![own("reference")],
            NodeKind::Channel(c) => {
                let mut v: Vec<(String, String)> = c
                    .routes
                    .iter()
                    .enumerate()
                    .map(|(i, r)| (format!("route{i}"), r.to.clone()))
                    .collect();
                if c.routes.iter().any(|r| r.imp.energy) {
                    v.push(own("energy"));
                }
                v
            }
        }
    }

    /// Required input ports.
    pub fn input_ports(&self) -> Vec<String> {
        match &self.kind {
            NodeKind::Plant(_) => vec!["command".into()],
            NodeKind::Controller(ControllerSpec::Mrrc { .. }) => {
                vec!["reference".into(), "state".into()]
            }
            NodeKind::Master(_) => vec![],
            NodeKind::TeleopMaster(_) => vec!["wave".into()],
            NodeKind::Controller(ControllerSpec::TeleopSlave(_)) => {
                vec!["wave".into(), "state".into()]
            }
            NodeKind::Channel(c) => (0..c.routes.len()).map(|i| format!("route{i}")).collect(),
        }
    }

    /// Input ports with their keys, in port order.
    pub fn input_keys(&self) -> Vec<(String, String)> {
        match &self.kind {
            NodeKind::Channel(c) => c
                .routes
                .iter()
                .enumerate()
                .map(|(i, r)| (format!("route{i}"), r.from.clone()))
                .collect(),
            _ => self
                .input_ports()
                .into_iter()
                .map(|p| (p.clone(), self.inputs[&p].clone()))
                .collect(),
        }
    }

    pub fn period(&self) -> Option<f64> {
        self.rate.map(|r| 1.0 / r)
    }
}

/// Top-level tables of a graph file.
pub const TOP_LEVEL: &[&str] = &["scenario", "supervision", "metrics", "nodes"];

impl Graph {
    pub fn node(&self, name: &str) -> Option<&NodeSpec> {
        self.nodes.iter().find(|n| n.name == name)
    }

    /// Parse, apply `--set` overrides, and validate a graph file that
    /// references no other file.
    pub fn from_toml(path: &str, src: &str, overrides: &[String]) -> Result<Graph, ConfigError> {
        Self::from_toml_with_files(path, src, overrides, &|f: &str| {
            Err(format!("cannot read {f}: no file access here"))
        })
    }

    /// As [`Graph::from_toml`], with `read` giving the text of files the
    /// graph references (delay traces), by the path written in the graph.
    pub fn from_toml_with_files(
        path: &str,
        src: &str,
        overrides: &[String],
        read: &FileReader,
    ) -> Result<Graph, ConfigError> {
        let mut root = parse_toml(path, src)?;
        for o in overrides {
            // `--set controller.b=0.3` is short for `--set nodes.controller.b=0.3`.
            let first = o.split(['.', '=']).next().unwrap_or_default();
            let resolved = if TOP_LEVEL.contains(&first) {
                o.clone()
            } else {
                format!("nodes.{o}")
            };
            apply_override_as(&mut root, &resolved, o)?;
        }
        let mut g = build(&root, read)?;
        g.source_file = path.to_string();
        g.overrides = overrides.to_vec();
        Ok(g)
    }
}

fn valid_name(s: &str) -> bool {
    !s.is_empty()
        && s.chars()
            .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_' || c == '-')
}

fn valid_key(s: &str) -> bool {
    !s.is_empty() && s.split('/').all(valid_name)
}

/// Gives the text of a file the graph refers to.
pub type FileReader = dyn Fn(&str) -> Result<String, String>;

fn probability(r: &Reader, key: &str) -> Result<f64, ConfigError> {
    let p = r.f64(key)?;
    if !(0.0..=1.0).contains(&p) {
        return Err(r.error(key, format!("{p} is not a probability in [0, 1]")));
    }
    Ok(p)
}

fn parse_impairments(s: &Reader, read: &FileReader) -> Result<Impairments, ConfigError> {
    let delay = if s.is_table("delay") {
        let d = s.table("delay")?;
        let model = d.str("model")?;
        let m = match model.as_str() {
            "constant" => {
                let v = d.f64("value")?;
                if v < 0.0 {
                    return Err(d.error("value", format!("{v} s: a delay cannot be negative")));
                }
                DelayModel::Constant(v)
            }
            "sine" => {
                let (base, amplitude, frequency) =
                    (d.f64("base")?, d.f64("amplitude")?, d.f64("frequency")?);
                if amplitude < 0.0 || frequency < 0.0 {
                    return Err(d.error("amplitude", "amplitude and frequency must be >= 0"));
                }
                if base - amplitude < 0.0 {
                    return Err(d.error(
                        "amplitude",
                        format!(
                            "base - amplitude = {} s: the delay would become negative",
                            base - amplitude
                        ),
                    ));
                }
                DelayModel::Sine {
                    base,
                    amplitude,
                    frequency,
                }
            }
            "walk" => {
                let (min, max, max_rate) = (d.f64("min")?, d.f64("max")?, d.f64("max_rate")?);
                let start = d.f64_or("start", 0.5 * (min + max))?;
                if min < 0.0 {
                    return Err(d.error("min", format!("{min} s: a delay cannot be negative")));
                }
                if max < min || !(min..=max).contains(&start) {
                    return Err(d.error("max", "need 0 <= min <= start <= max"));
                }
                if max_rate < 0.0 {
                    return Err(d.error("max_rate", "|dT/dt| bound must be >= 0"));
                }
                DelayModel::Walk {
                    min,
                    max,
                    max_rate,
                    start,
                }
            }
            "trace" => {
                let file = d.str("file")?;
                let text = read(&file).map_err(|e| d.error("file", e))?;
                let points = parse_trace(&text)
                    .map_err(|(line, m)| d.error("file", format!("{file}:{line}: {m}")))?;
                DelayModel::Trace { file, points }
            }
            other => {
                return Err(d.error(
                    "model",
                    format!("unknown delay model \"{other}\" (known: constant, sine, walk, trace)"),
                ))
            }
        };
        d.finish()?;
        m
    } else {
        let v = s.f64("delay")?;
        if v < 0.0 {
            return Err(s.error("delay", format!("{v} s: a delay cannot be negative")));
        }
        DelayModel::Constant(v)
    };
    let jitter = match s.opt_table("jitter")? {
        None => None,
        Some(j) => {
            let name = j.str("dist")?;
            let dist = JitterDist::parse(&name).ok_or_else(|| {
                j.error(
                    "dist",
                    format!(
                        "unknown distribution \"{name}\" (known: {})",
                        JITTER_DISTS.join(", ")
                    ),
                )
            })?;
            let sigma = j.f64("sigma")?;
            if sigma < 0.0 {
                return Err(j.error("sigma", "a standard deviation must be >= 0"));
            }
            let correlation = j.f64_or("correlation", 0.0)?;
            if !(0.0..1.0).contains(&correlation) {
                return Err(j.error("correlation", format!("{correlation}: must be in [0, 1)")));
            }
            j.finish()?;
            Some(Jitter {
                dist,
                sigma,
                correlation,
            })
        }
    };
    let order = match s.opt_str("order")?.as_deref() {
        None | Some("fifo") => Order::Fifo,
        Some("reorder") => Order::Reorder,
        Some(o) => {
            return Err(s.error(
                "order",
                format!("unknown ordering \"{o}\" (known: fifo, reorder)"),
            ))
        }
    };
    let loss = match s.opt_table("loss")? {
        None => LossModel::None,
        Some(l) => {
            let model = l.str("model")?;
            let m = match model.as_str() {
                "bernoulli" => LossModel::Bernoulli {
                    p: probability(&l, "p")?,
                },
                "gilbert-elliott" => LossModel::GilbertElliott {
                    p: probability(&l, "p")?,
                    r: probability(&l, "r")?,
                    loss_bad: if l.has("loss_bad") {
                        probability(&l, "loss_bad")?
                    } else {
                        1.0
                    },
                    loss_good: if l.has("loss_good") {
                        probability(&l, "loss_good")?
                    } else {
                        0.0
                    },
                },
                other => {
                    return Err(l.error(
                        "model",
                        format!(
                            "unknown loss model \"{other}\" (known: bernoulli, gilbert-elliott)"
                        ),
                    ))
                }
            };
            l.finish()?;
            m
        }
    };
    let duplicate = if s.has("duplicate") {
        probability(s, "duplicate")?
    } else {
        0.0
    };
    let hold_rate = s.opt_f64("hold_rate")?;
    if let Some(f) = hold_rate {
        if f <= 0.0 {
            return Err(s.error("hold_rate", "a sample rate must be > 0 Hz"));
        }
    }
    let fields = |t: &Reader| -> Result<Vec<String>, ConfigError> {
        let f = t.opt_strings("fields")?.unwrap_or_else(|| vec!["q".into()]);
        if f.is_empty() {
            return Err(t.error("fields", "name at least one field"));
        }
        Ok(f)
    };
    let quantize = match s.opt_table("quantize")? {
        None => None,
        Some(q) => {
            let step = q.f64("step")?;
            if step <= 0.0 {
                return Err(q.error("step", "a quantization step must be > 0"));
            }
            let f = fields(&q)?;
            q.finish()?;
            Some(Quantize { step, fields: f })
        }
    };
    let noise = match s.opt_table("noise")? {
        None => None,
        Some(n) => {
            let radius = n.f64("radius")?;
            if radius < 0.0 {
                return Err(n.error("radius", "a noise bound must be >= 0"));
            }
            let f = fields(&n)?;
            n.finish()?;
            Some(Noise { radius, fields: f })
        }
    };
    let energy = s.opt_bool("energy")?.unwrap_or(false);
    Ok(Impairments {
        delay,
        jitter,
        order,
        loss,
        duplicate,
        hold_rate,
        quantize,
        noise,
        energy,
    })
}

/// A vector of exactly `n` numbers.
fn vec_n(r: &Reader, key: &str, n: usize) -> Result<Vec<f64>, ConfigError> {
    let v = r.vec_f64(key)?;
    if v.len() != n {
        return Err(r.error(
            key,
            format!("has {} entries, expected {n} (one per coordinate)", v.len()),
        ));
    }
    Ok(v)
}

fn positive_entries(r: &Reader, key: &str, v: &[f64], why: &str) -> Result<(), ConfigError> {
    if let Some((i, x)) = v.iter().enumerate().find(|(_, x)| **x <= 0.0) {
        return Err(r.error(key, format!("entry {i} = {x}: {why}")));
    }
    Ok(())
}

fn parse_wall(r: &Reader, n: usize) -> Result<Option<Wall>, ConfigError> {
    let Some(w) = r.opt_table("wall")? else {
        return Ok(None);
    };
    let point = vec_n(&w, "point", n)?;
    let normal = vec_n(&w, "normal", n)?;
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

fn parse_teleop_master(r: &Reader) -> Result<TeleopMasterSpec, ConfigError> {
    let model = r.str("model")?;
    let m = model_by_name(&model, &ModelOverrides::default())
        .map_err(|e| r.error("model", e.to_string()))?;
    let n = m.dof();
    let q0 = r.opt_vec_f64("q0")?.unwrap_or_else(|| vec![0.0; n]);
    let qd0 = r.opt_vec_f64("qd0")?.unwrap_or_else(|| vec![0.0; n]);
    if q0.len() != n || qd0.len() != n {
        return Err(r.error("q0", format!("q0 and qd0 need {n} entries")));
    }
    let lambda = vec_n(r, "lambda", n)?;
    positive_entries(r, "lambda", &lambda, "Λ must be positive definite (5.4)")?;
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
    positive_entries(
        r,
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
    let b_free = vec_n(r, "b_free", n)?;
    positive_entries(
        r,
        "b_free",
        &b_free,
        "the free-motion wave impedance must be > 0",
    )?;
    let b_cont = vec_n(r, "b_cont", n)?;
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
            force: vec_n(&o, "force", n)?,
            switch_time: o.f64("switch_time")?,
            kp: vec_n(&o, "kp", n)?,
            kd: vec_n(&o, "kd", n)?,
        },
        "pd-hand" => {
            let (t_go, t_move, t_hold) = (o.f64("t_go")?, o.f64("t_move")?, o.f64("t_hold")?);
            if t_move <= 0.0 || t_go < 0.0 || t_hold < 0.0 {
                return Err(o.error("t_move", "need t_go >= 0, t_move > 0, t_hold >= 0"));
            }
            let f_max = vec_n(&o, "f_max", n)?;
            positive_entries(
                &o,
                "f_max",
                &f_max,
                "Theorem 5.4.2 assumes a bounded human force",
            )?;
            Operator::PdHand {
                q0: vec_n(&o, "q0", n)?,
                q_c: vec_n(&o, "q_c", n)?,
                t_go,
                t_move,
                t_hold,
                kp: vec_n(&o, "kp", n)?,
                kd: vec_n(&o, "kd", n)?,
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
    Ok(TeleopMasterSpec {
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
    })
}

fn build(root: &Item, read: &FileReader) -> Result<Graph, ConfigError> {
    let top = Reader::new("", root)?;
    let sc = top.table("scenario")?;
    let name = sc.str("name")?;
    if !valid_name(&name) {
        return Err(sc.error("name", "use lowercase letters, digits, '_' or '-'"));
    }
    let title = sc.opt_str("title")?.unwrap_or_default();
    let duration = sc.f64("duration")?;
    if duration <= 0.0 {
        return Err(sc.error("duration", "must be > 0 s"));
    }
    let speed = sc.f64_or("speed", 1.0)?;
    if speed <= 0.0 {
        return Err(sc.error("speed", "must be > 0"));
    }
    let seed = sc.opt_u64("seed")?.unwrap_or(1);
    sc.opt_str("source")?; // free text: the dissertation section reproduced
    sc.finish()?;

    let on_node_exit = match top.opt_table("supervision")? {
        None => ExitPolicy::StopAll,
        Some(s) => {
            let p = s
                .opt_str("on_node_exit")?
                .unwrap_or_else(|| "stop-all".into());
            s.finish()?;
            match p.as_str() {
                "stop-all" => ExitPolicy::StopAll,
                _ => {
                    return Err(s.error(
                        "on_node_exit",
                        format!("unknown policy \"{p}\" (known: stop-all)"),
                    ))
                }
            }
        }
    };

    let nodes_r = top.table("nodes")?;
    let names = nodes_r.keys();
    if names.is_empty() {
        return Err(nodes_r.error("", "a graph needs at least one node"));
    }
    // First pass: kinds and plants, so controllers can be checked against
    // the plant dimension they drive.
    let mut readers = Vec::new();
    for n in &names {
        let r = nodes_r.table(n)?;
        if !valid_name(n) {
            return Err(r.error(
                "",
                format!("node name \"{n}\": use lowercase letters, digits, '_' or '-'"),
            ));
        }
        readers.push((n.clone(), r));
    }
    let mut nodes = Vec::new();
    let mut plant_dof: BTreeMap<String, (usize, f64, String)> = BTreeMap::new();
    for (n, r) in &readers {
        let kind = r.str("kind")?;
        if kind == "plant" {
            let model_name = r.str("model")?;
            let overrides = ModelOverrides {
                rho: r.opt_f64("rho")?,
                mass: r.opt_f64("mass")?,
                drag_quadratic: r.opt_f64("drag_quadratic")?,
            };
            let model = model_by_name(&model_name, &overrides).map_err(|e| {
                let key = match &e {
                    crate::dynamics::ModelError::Unknown(_) => "model",
                    crate::dynamics::ModelError::BadParameter { name, .. } => {
                        if r.has(name) {
                            name
                        } else {
                            "model"
                        }
                    }
                };
                r.error(key, e.to_string())
            })?;
            plant_dof.insert(n.clone(), (model.dof(), model.rho(), model_name));
        }
    }
    for (n, r) in &readers {
        let kind_s = r.str("kind")?;
        let rate = r.opt_f64("rate")?;
        if let Some(x) = rate {
            if x <= 0.0 {
                return Err(r.error("rate", "must be > 0 Hz"));
            }
        }
        let phase = r.f64_or("phase", 0.0)?;
        if !(0.0..1.0).contains(&phase) {
            return Err(r.error("phase", "a fraction of the period, in [0, 1)"));
        }
        let inputs = r.string_map("inputs")?;
        let need_rate = |r: &Reader| -> Result<f64, ConfigError> {
            rate.ok_or_else(|| r.error("rate", "missing (expected the loop rate in Hz)"))
        };
        let kind = match kind_s.as_str() {
            "plant" => {
                need_rate(r)?;
                let (n_dof, _, model) = plant_dof[n].clone();
                let q0 = r.opt_vec_f64("q0")?.unwrap_or_else(|| vec![0.0; n_dof]);
                if q0.len() != n_dof {
                    return Err(r.error(
                        "q0",
                        format!(
                            "has {} entries, model {model} has {n_dof} coordinates",
                            q0.len()
                        ),
                    ));
                }
                let qd0 = r.opt_vec_f64("qd0")?.unwrap_or_else(|| vec![0.0; n_dof]);
                if qd0.len() != n_dof {
                    return Err(r.error(
                        "qd0",
                        format!(
                            "has {} entries, model {model} has {n_dof} coordinates",
                            qd0.len()
                        ),
                    ));
                }
                let substeps = r.opt_u64("substeps")?.unwrap_or(4).max(1) as usize;
                NodeKind::Plant(PlantSpec {
                    model,
                    overrides: ModelOverrides {
                        rho: r.opt_f64("rho")?,
                        mass: r.opt_f64("mass")?,
                        drag_quadratic: r.opt_f64("drag_quadratic")?,
                    },
                    q0,
                    qd0,
                    substeps,
                    wall: parse_wall(r, n_dof)?,
                })
            }
            "controller" => {
                need_rate(r)?;
                let law = r.str("law")?;
                match law.as_str() {
                    "mrrc" => {
                        let plant = r.str("plant")?;
                        let Some((n_dof, _, _)) = plant_dof.get(&plant).cloned() else {
                            return Err(
                                r.error("plant", format!("no plant node named \"{plant}\""))
                            );
                        };
                        let b = r.f64("b")?;
                        let compensator = if r.opt_bool("compensator")?.unwrap_or(true) {
                            Some(CompensatorParams {
                                gamma: vec_n(r, "gamma", n_dof)?,
                                delta: vec_n(r, "delta", n_dof)?,
                                sigma: vec_n(r, "sigma", n_dof)?,
                                alpha: vec_n(r, "alpha", n_dof)?,
                            })
                        } else {
                            for k in ["gamma", "delta", "sigma", "alpha"] {
                                r.opt_vec_f64(k)?; // allowed, unused
                            }
                            None
                        };
                        let params = MrrcParams {
                            a_m: vec_n(r, "a_m", n_dof)?,
                            k_d: vec_n(r, "k_d", n_dof)?,
                            b,
                            k_m: vec_n(r, "k_m", n_dof)?,
                            compensator,
                            q_m0: r.opt_vec_f64("q_m0")?.unwrap_or_else(|| vec![0.0; n_dof]),
                        };
                        params
                            .validate(n_dof)
                            .map_err(|e| r.error(e.field, e.message))?;
                        let substeps = r.opt_u64("substeps")?.unwrap_or(1).max(1) as usize;
                        NodeKind::Controller(ControllerSpec::Mrrc { params, substeps })
                    }
                    "teleop-slave" => {
                        let model = r.str("model")?;
                        let m = model_by_name(&model, &ModelOverrides::default())
                            .map_err(|e| r.error("model", e.to_string()))?;
                        let lambda = vec_n(r, "lambda", m.dof())?;
                        positive_entries(
                            r,
                            "lambda",
                            &lambda,
                            "Λ must be positive definite (5.4)",
                        )?;
                        // b0 is filled in from the master once all nodes are read
                        let master = r.str("master")?;
                        NodeKind::Controller(ControllerSpec::TeleopSlave(TeleopSlaveSpec {
                            master,
                            model,
                            lambda,
                            b0: vec![],
                        }))
                    }
                    other => {
                        return Err(r.error(
                            "law",
                            format!("unknown law \"{other}\" (known: mrrc, teleop-slave)"),
                        ))
                    }
                }
            }
            "master" if r.opt_str("mode")?.as_deref() == Some("teleop") => {
                need_rate(r)?;
                NodeKind::TeleopMaster(parse_teleop_master(r)?)
            }
            "master" => {
                need_rate(r)?;
                if let Some(m) = r.opt_str("mode")? {
                    if m != "reference" {
                        return Err(r.error(
                            "mode",
                            format!("unknown master mode \"{m}\" (known: reference, teleop)"),
                        ));
                    }
                }
                let mut schedule = Vec::new();
                for s in r.tables("schedule")? {
                    let at = s.f64("at")?;
                    let q_d = s.vec_f64("q_d")?;
                    s.finish()?;
                    if let Some((prev, q)) = schedule.last() {
                        if at <= *prev {
                            return Err(s.error(
                                "at",
                                format!("schedule times must increase ({at} after {prev})"),
                            ));
                        }
                        let q: &Vec<f64> = q;
                        if q.len() != q_d.len() {
                            return Err(s.error(
                                "q_d",
                                "every schedule entry needs the same number of coordinates",
                            ));
                        }
                    } else if at != 0.0 {
                        return Err(s.error("at", "the first schedule entry must start at 0"));
                    }
                    schedule.push((at, q_d));
                }
                if schedule.is_empty() {
                    return Err(r.error(
                        "schedule",
                        "missing (expected [[nodes.<name>.schedule]] entries with `at` and `q_d`)",
                    ));
                }
                NodeKind::Master(MasterSpec { schedule })
            }
            "channel" => {
                let mut routes = Vec::new();
                for s in r.tables("routes")? {
                    let from = s.str("from")?;
                    if !valid_key(&from) {
                        return Err(s.error("from", "a key like node/signal"));
                    }
                    let to = s.opt_str("to")?.unwrap_or_else(|| format!("{from}/rx"));
                    if !valid_key(&to) {
                        return Err(s.error("to", "a key like node/signal/rx"));
                    }
                    let imp = parse_impairments(&s, read)?;
                    s.finish()?;
                    routes.push(RouteSpec { from, to, imp });
                }
                if routes.is_empty() {
                    return Err(r.error(
                        "routes",
                        "missing (expected [[nodes.<name>.routes]] with `from` and `delay`)",
                    ));
                }
                NodeKind::Channel(ChannelSpec { routes })
            }
            other => {
                return Err(r.error(
                    "kind",
                    format!("unknown kind \"{other}\" (known: plant, controller, channel, master)"),
                ))
            }
        };
        r.finish()?;
        nodes.push(NodeSpec {
            name: n.clone(),
            rate,
            phase,
            inputs,
            kind,
        });
    }

    // Wiring: every output key is produced once; every input is produced.
    let mut producers: BTreeMap<String, String> = BTreeMap::new();
    for n in &nodes {
        for (_, key) in n.outputs() {
            if let Some(other) = producers.insert(key.clone(), n.name.clone()) {
                let r = &readers.iter().find(|(x, _)| *x == n.name).unwrap().1;
                return Err(r.error(
                    "",
                    format!("key {key} is published by both {other} and {}", n.name),
                ));
            }
        }
    }
    for (n, (_, r)) in nodes.iter().zip(&readers) {
        let need: BTreeSet<String> = n.input_ports().into_iter().collect();
        if !matches!(n.kind, NodeKind::Channel(_)) {
            let inputs = r.table("inputs").ok();
            for p in &need {
                if !n.inputs.contains_key(p) {
                    return Err(r.error(
                        "inputs",
                        format!(
                            "input port `{p}` is not wired (ports: {})",
                            need.iter().cloned().collect::<Vec<_>>().join(", ")
                        ),
                    ));
                }
            }
            for (p, key) in &n.inputs {
                let ir = inputs.as_ref().unwrap();
                if !need.contains(p) {
                    return Err(ir.error(
                        p,
                        format!(
                            "no input port `{p}` on this node (ports: {})",
                            need.iter().cloned().collect::<Vec<_>>().join(", ")
                        ),
                    ));
                }
                if !producers.contains_key(key) {
                    return Err(ir.error(
                        p,
                        format!(
                            "no node or route publishes key {key} (published: {})",
                            producers.keys().cloned().collect::<Vec<_>>().join(", ")
                        ),
                    ));
                }
            }
        } else {
            let routes = r.tables("routes")?;
            for ((_, key), rr) in n.input_keys().iter().zip(&routes) {
                if !producers.contains_key(key) {
                    return Err(rr.error(
                        "from",
                        format!(
                            "no node publishes key {key} (published: {})",
                            producers.keys().cloned().collect::<Vec<_>>().join(", ")
                        ),
                    ));
                }
            }
        }
    }

    // Teleoperation: the slave runs the master's Λ and starts from its b_free;
    // the slave controller's model must be the robot it drives.
    let masters: Vec<(String, TeleopMasterSpec)> = nodes
        .iter()
        .filter_map(|n| {
            if let NodeKind::TeleopMaster(m) = &n.kind {
                Some((n.name.clone(), m.clone()))
            } else {
                None
            }
        })
        .collect();
    for (n, (_, r)) in nodes.iter_mut().zip(&readers) {
        if let NodeKind::Controller(ControllerSpec::TeleopSlave(c)) = &mut n.kind {
            let master = c.master.clone();
            let Some((_, m)) = masters.iter().find(|(name, _)| *name == master) else {
                return Err(r.error(
                    "master",
                    format!("no teleoperation master named \"{master}\""),
                ));
            };
            if m.lambda != c.lambda {
                return Err(r.error(
                    "lambda",
                    format!(
                        "{:?} differs from the master's Λ {:?}: both sides run (5.4) with one Λ",
                        c.lambda, m.lambda
                    ),
                ));
            }
            if m.model != c.model {
                return Err(r.error("model", format!("{} differs from the master's model {}: the teleoperators of Chapter 5 are identical", c.model, m.model)));
            }
            c.b0 = m.impedance.b_free.clone();
        }
    }

    // Stability: Theorem 3.3.1 needs b < ρ (ρ: the plant's advertised bound).
    for (n, (_, r)) in nodes.iter().zip(&readers) {
        if let NodeKind::Controller(ControllerSpec::Mrrc { params, .. }) = &n.kind {
            let plant = r.str("plant")?;
            let (_, rho, model) = &plant_dof[&plant];
            if params.b >= *rho {
                return Err(r.error(
                    "b",
                    format!(
                        "violates the stability condition b < ρ of Theorem 3.3.1 (Remark 3.3.1): b = {} but plant `{plant}` (model {model}) advertises ρ = {rho}",
                        params.b
                    ),
                ));
            }
            // The state input must come from that plant, possibly through routes.
            let origin = trace_origin(&nodes, &n.inputs["state"]);
            if origin.as_deref() != Some(&format!("{plant}/state")) {
                return Err(r.error(
                    "plant",
                    format!(
                        "input `state` ({}) is not the state of plant `{plant}`",
                        n.inputs["state"]
                    ),
                ));
            }
        }
    }
    // Dimensions of the reference source.
    for (n, (_, r)) in nodes.iter().zip(&readers) {
        if let NodeKind::Controller(ControllerSpec::Mrrc { params, .. }) = &n.kind {
            let src = trace_origin(&nodes, &n.inputs["reference"]).unwrap_or_default();
            let src_node = src.split('/').next().unwrap_or_default();
            if let Some(NodeSpec {
                kind: NodeKind::Master(m),
                ..
            }) = nodes.iter().find(|x| x.name == src_node)
            {
                if m.schedule[0].1.len() != params.a_m.len() {
                    return Err(r.error(
                        "inputs",
                        format!(
                            "reference from `{src_node}` has {} coordinates, the plant has {}",
                            m.schedule[0].1.len(),
                            params.a_m.len()
                        ),
                    ));
                }
            } else {
                return Err(r.error(
                    "inputs",
                    format!("input `reference` ({src}) must come from a master node"),
                ));
            }
        }
    }

    let metrics = match top.opt_table("metrics")? {
        None => None,
        Some(m) => {
            let spec = MetricsSpec {
                kind: m.str("kind")?,
                plant: m.str("plant")?,
                controller: m.str("controller")?,
                reference: m.str("reference")?,
                settle_tolerance: m.f64_or("settle_tolerance", 0.05)?,
            };
            m.finish()?;
            if spec.kind != "mrrc" && spec.kind != "teleop" {
                return Err(m.error(
                    "kind",
                    format!(
                        "unknown metrics kind \"{}\" (known: mrrc, teleop)",
                        spec.kind
                    ),
                ));
            }
            for (k, v) in [
                ("plant", &spec.plant),
                ("controller", &spec.controller),
                ("reference", &spec.reference),
            ] {
                if !nodes.iter().any(|n| &n.name == v) {
                    return Err(m.error(k, format!("no node named \"{v}\"")));
                }
            }
            Some(spec)
        }
    };
    let mut figures = Vec::new();
    for f in top.tables("figures")? {
        let file = f.str("file")?;
        if !valid_name(&file) {
            return Err(f.error("file", "use lowercase letters, digits, '_' or '-'"));
        }
        let mut series = Vec::new();
        for s in f.tables("series")? {
            let key = s.str("key")?;
            if !producers.contains_key(&key) {
                return Err(s.error("key", format!("no node or route publishes key {key}")));
            }
            let field = s.str("field")?;
            series.push(SeriesSpec {
                label: s
                    .opt_str("label")?
                    .unwrap_or_else(|| format!("{key} {field}")),
                key,
                field,
                x_field: s.opt_str("x_field")?,
                dashed: s.opt_bool("dashed")?.unwrap_or(false),
            });
            s.finish()?;
        }
        if series.is_empty() {
            return Err(f.error("series", "a figure needs at least one series"));
        }
        figures.push(FigureSpec {
            title: f.opt_str("title")?.unwrap_or_else(|| file.clone()),
            x_label: f.opt_str("x_label")?.unwrap_or_else(|| "time (s)".into()),
            y_label: f.opt_str("y_label")?.unwrap_or_default(),
            legend: match f.opt_str("legend")?.as_deref() {
                None => "upper-right".into(),
                Some(l @ ("upper-right" | "upper-left" | "lower-right" | "lower-left")) => l.to_string(),
                Some(l) => return Err(f.error("legend", format!("unknown position \"{l}\" (known: upper-right, upper-left, lower-right, lower-left)"))),
            },
            file,
            series,
        });
        f.finish()?;
    }
    top.finish()?;
    Ok(Graph {
        figures,
        name,
        title,
        source_file: String::new(),
        duration,
        speed,
        seed,
        on_node_exit,
        metrics,
        nodes,
        overrides: vec![],
    })
}

/// Follow channel routes back from a key to the key a non-channel node
/// published.
pub fn trace_origin(nodes: &[NodeSpec], key: &str) -> Option<String> {
    let mut key = key.to_string();
    for _ in 0..nodes.len() + 1 {
        let mut next = None;
        for n in nodes {
            if let NodeKind::Channel(c) = &n.kind {
                if let Some(r) = c.routes.iter().find(|r| r.to == key) {
                    next = Some(r.from.clone());
                }
            } else if n.outputs().iter().any(|(_, k)| *k == key) {
                return Some(key);
            }
        }
        key = next?;
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) const MANIP: &str = r#"
[scenario]
name = "t"
duration = 10.0
speed = 10.0

[nodes.master]
kind = "master"
rate = 50.0
[[nodes.master.schedule]]
at = 0.0
q_d = [3.14, 3.14]

[nodes.controller]
kind = "controller"
law = "mrrc"
plant = "plant"
rate = 200.0
phase = 0.5
inputs = { reference = "master/reference", state = "plant/state/rx" }
b = 0.3
a_m = [-10.0, -10.0]
k_d = [4.0, 4.0]
k_m = [0.09, 0.09]
gamma = [2.0, 10.0]
delta = [2.0, 10.0]
sigma = [0.01, 0.0001]
alpha = [6.0, 25.0]

[nodes.plant]
kind = "plant"
model = "manipulator2"
rate = 200.0
inputs = { command = "controller/wave/rx" }
q0 = [-0.5, -0.785]

[nodes.net]
kind = "channel"
[[nodes.net.routes]]
from = "controller/wave"
delay = 0.5
[[nodes.net.routes]]
from = "plant/state"
delay = 1.0
"#;

    fn err(src: &str, sets: &[&str]) -> String {
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        Graph::from_toml("g.toml", src, &sets)
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn parses_the_manipulator_graph() {
        let g = Graph::from_toml("g.toml", MANIP, &[]).unwrap();
        assert_eq!(g.nodes.len(), 4);
        let net = g.node("net").unwrap();
        assert_eq!(net.outputs()[1].1, "plant/state/rx");
        assert_eq!(
            trace_origin(&g.nodes, "plant/state/rx").as_deref(),
            Some("plant/state")
        );
    }

    #[test]
    fn stability_condition_is_checked_with_location() {
        let e = err(MANIP, &["controller.b=0.6"]);
        assert!(
            e.starts_with("--set controller.b=0.6: field `nodes.controller.b`"),
            "{e}"
        );
        assert!(e.contains("Theorem 3.3.1"), "{e}");
        let e2 = err(MANIP, &["nodes.controller.b=0.6"]);
        assert!(e2.contains("ρ = 0.5") && e2.contains("b = 0.6"), "{e2}");
        let src = MANIP.replace("b = 0.3", "b = 0.5");
        let e = err(&src, &[]);
        let line = src.lines().position(|l| l == "b = 0.5").unwrap() + 1;
        assert!(e.starts_with(&format!("g.toml:{line}:")), "{e}");
    }

    #[test]
    fn unknown_model_and_fields_are_refused() {
        let e = err(&MANIP.replace("manipulator2", "quadrotor"), &[]);
        assert!(
            e.contains("field `nodes.plant.model`") && e.contains("unknown model \"quadrotor\""),
            "{e}"
        );
        let e = err(&MANIP.replace("q0 =", "qzero ="), &[]);
        assert!(
            e.contains("field `nodes.plant.qzero`: unknown field"),
            "{e}"
        );
        let e = err(&MANIP.replace("delay = 0.5", "delay = -0.5"), &[]);
        assert!(
            e.contains("routes[0].delay") && e.contains("negative"),
            "{e}"
        );
        let e = err(
            &MANIP.replace("\"plant/state/rx\"", "\"plant/stat/rx\""),
            &[],
        );
        assert!(
            e.contains("nodes.controller.inputs.state") && e.contains("no node or route publishes"),
            "{e}"
        );
        let e = err(&MANIP.replace("k_d = [4.0, 4.0]", "k_d = [4.0]"), &[]);
        assert!(
            e.contains("nodes.controller.k_d") && e.contains("1 entries"),
            "{e}"
        );
        let e = err(
            &MANIP.replace("a_m = [-10.0, -10.0]", "a_m = [-10.0, 1.0]"),
            &[],
        );
        assert!(e.contains("Hurwitz"), "{e}");
    }

    #[test]
    fn compensator_can_be_switched_off() {
        let g =
            Graph::from_toml("g.toml", MANIP, &["controller.compensator=false".into()]).unwrap();
        match &g.node("controller").unwrap().kind {
            NodeKind::Controller(ControllerSpec::Mrrc { params, .. }) => {
                assert!(params.compensator.is_none())
            }
            _ => panic!(),
        }
    }

    #[test]
    fn teleop_graphs_parse_and_bad_impedance_designs_are_refused() {
        let src = include_str!("../../launch/graphs/teleop_2dof_wall.toml");
        let g = Graph::from_toml("t2.toml", src, &[]).unwrap();
        let NodeKind::Controller(ControllerSpec::TeleopSlave(s)) = &g.node("slave").unwrap().kind
        else {
            panic!()
        };
        assert_eq!(
            s.b0,
            vec![0.8, 0.6],
            "the slave starts from the master's b_free"
        );
        Graph::from_toml(
            "t1.toml",
            include_str!("../../launch/graphs/teleop_1dof_wall.toml"),
            &[],
        )
        .unwrap();
        let e = |set: &str| {
            Graph::from_toml("t2.toml", src, &[set.to_string()])
                .unwrap_err()
                .to_string()
        };
        let m = e("master.lambda_hat=[10.0, 7.0]");
        assert!(
            m.contains("nodes.master.lambda_hat") && m.contains("Λ̂ < Λ") && m.contains("5.20"),
            "{m}"
        );
        let m = e("master.b_free=[0.0, 0.6]");
        assert!(
            m.contains("nodes.master.b_free") && m.contains("must be > 0"),
            "{m}"
        );
        let m = e("master.b_cont=[12.0, 0.5]");
        assert!(
            m.contains("nodes.master.b_cont") && m.contains("b_cont[1] = 0.5 < b_free[1] = 0.6"),
            "{m}"
        );
        let m = e("master.impedance=wobbly");
        assert!(m.contains("unknown impedance mode"), "{m}");
        let m = e("slave.lambda=[10.0, 7.0]");
        assert!(m.contains("differs from the master's Λ"), "{m}");
        // a line of the file is named for errors written in it
        let bad = src.replace("b_free = [0.8, 0.6]", "b_free = [-0.8, 0.6]");
        let line = bad
            .lines()
            .position(|l| l.starts_with("b_free = [-0.8"))
            .unwrap()
            + 1;
        let m = Graph::from_toml("t2.toml", &bad, &[])
            .unwrap_err()
            .to_string();
        assert!(m.starts_with(&format!("t2.toml:{line}:")), "{m}");
    }
}
