//! The launch-file schema: a graph of nodes and the keys that connect them.
//!
//! A graph file is TOML with a `[scenario]` table, optional `[supervision]`,
//! `[metrics]`, `[vars]` and `[[figures]]` tables, and one `[nodes.<name>]`
//! table per node (or per template of nodes, see [`expand`]).
//! [`Graph::from_toml`] expands templates, applies `--set` overrides and
//! validates everything before anything is started — shapes, units, wiring,
//! dimensions and the stability conditions of the laws — and every error
//! names the file, line and field (and, inside a template, the index).
//!
//! What a node table may say beyond `kind`, `rate`, `phase`, `inputs` and `process`
//! is the business of its kind (`kinds/`), found through the registry.
//!
//! Keys are written relative to the run (`plant/state`); on the transport
//! they become `lagnet/<run>/plant/state`.

pub mod expand;
pub mod hosts;

use crate::config::{apply_override_as, parse_toml, ConfigError, FileReader, Item, Reader, Val};
use crate::kinds::channel::ChannelSpec;
use crate::kinds::{self, CheckCtx, Kind, MetricsSpec, ParseCtx, PortDecl};
use crate::laws::passivity::Remedy;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// What the launcher does when a node exits before the end of the run (or
/// with a failure status): `[supervision] on_node_exit` for every node,
/// `on_exit` on a node for that node, `[supervision] recorder` for the
/// recorder.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ExitPolicy {
    /// Stop every other node and fail the run, naming the node.
    StopAll,
    /// Leave the node out and let the rest of the graph go on: its readers
    /// see their inputs go stale and apply their kinds' safe actions (a
    /// plant: zero input); the run ends `degraded`, naming the node. E.g. a
    /// crashed recorder must not stop the control loop.
    KeepSafe,
    /// Start the node's process again (on failure or early exit), up to
    /// `restart.max` times, waiting `restart.backoff` s of wall time before
    /// the first attempt and twice as long before each next one; it joins
    /// the running graph at the current time, from its initial state. After
    /// the last attempt the graph is stopped as with `stop-all`. The run
    /// ends `degraded`, naming the restarts.
    Restart,
}

/// Limits of the `restart` policy (`restart = { max = 3, backoff = 0.5 }`
/// on a node or in `[supervision]`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RestartLimits {
    pub max: u32,
    /// Wall seconds before the first restart; doubled for each next one.
    pub backoff: f64,
}

impl Default for RestartLimits {
    fn default() -> Self {
        Self {
            max: 3,
            backoff: 0.5,
        }
    }
}

/// `restart = { max, backoff }` of `r`, if given.
fn restart_limits(r: &Reader) -> Result<Option<RestartLimits>, ConfigError> {
    let Some(t) = r.opt_table("restart")? else {
        return Ok(None);
    };
    let d = RestartLimits::default();
    let max = t.opt_u64("max")?.unwrap_or(d.max as u64);
    if !(1..=100).contains(&max) {
        return Err(t.error("max", format!("{max}: restarts from 1 to 100")));
    }
    let backoff = t.f64_or("backoff", d.backoff)?;
    if !(0.0..=60.0).contains(&backoff) {
        return Err(t.error(
            "backoff",
            format!("{backoff} s: from 0 to 60 s of wall time"),
        ));
    }
    t.finish()?;
    Ok(Some(RestartLimits {
        max: max as u32,
        backoff,
    }))
}

impl ExitPolicy {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "stop-all" => Some(Self::StopAll),
            "keep-safe" => Some(Self::KeepSafe),
            "restart" => Some(Self::Restart),
            _ => None,
        }
    }

    pub fn name(&self) -> &'static str {
        match self {
            Self::StopAll => "stop-all",
            Self::KeepSafe => "keep-safe",
            Self::Restart => "restart",
        }
    }
}

/// The exit policy named in field `f` of `r`, if any.
fn exit_policy(r: &Reader, f: &str) -> Result<Option<ExitPolicy>, ConfigError> {
    match r.opt_str(f)? {
        None => Ok(None),
        Some(p) => ExitPolicy::parse(&p).map(Some).ok_or_else(|| {
            r.error(
                f,
                format!("unknown policy \"{p}\" (known: stop-all, keep-safe, restart)"),
            )
        }),
    }
}

/// When a run that ended is not `ok` (`[verdict]`): it is `degraded` when
/// a node missed more than `max_missed` of its deadlines, messages were
/// lost between nodes outside the configured impairments, messages were
/// malformed, the recorder missed messages, or a metric or figure could
/// not be computed; `failed` when a node failed or the run was stopped.
/// A degraded run exits with `degraded_exit` (default 0; the launcher's
/// failures use 1).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct VerdictPolicy {
    pub max_missed: f64,
    pub degraded_exit: u8,
}

impl Default for VerdictPolicy {
    fn default() -> Self {
        Self {
            max_missed: 0.01,
            degraded_exit: 0,
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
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
    /// What a crash of the recorder does (default: as any node).
    #[serde(default = "stop_all")]
    pub recorder_exit: ExitPolicy,
    /// Limits of the `restart` policy for nodes that set none.
    #[serde(default)]
    pub restart: RestartLimits,
    #[serde(default)]
    pub verdict: VerdictPolicy,
    /// `[passivity] remedy`: the default remedy of every wave line.
    #[serde(default)]
    pub passivity: Remedy,
    pub metrics: Option<MetricsSpec>,
    pub nodes: Vec<NodeSpec>,
    /// The `--set` overrides that were applied, for the record.
    pub overrides: Vec<String>,
    /// Figures the scenario draws at the end of a run (`[[figures]]`).
    pub figures: Vec<FigureSpec>,
    /// The hosts the graph runs on (`[hosts]`, [`hosts`]); empty: one host.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub hosts: Vec<hosts::HostSpec>,
    /// How keys read straight across hosts travel (`[hosts] crossing`).
    #[serde(default)]
    pub crossing: hosts::CrossingMode,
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
    /// One metre on x is as long as one on y (`aspect = "equal"`), for
    /// paths in the plane.
    pub equal_axes: bool,
    pub series: Vec<SeriesSpec>,
    /// Closed outlines drawn under the lines (`[[figures.polygons]]`).
    pub polygons: Vec<PolygonSpec>,
    /// Circles around a recorded point (`[[figures.circles]]`).
    pub circles: Vec<CircleSpec>,
    /// Only the samples with t in [from, to] (`t_range = [from, to]`), as
    /// the printed figures split a run into intervals.
    pub t_range: Option<(f64, f64)>,
}

/// A circle of recorded radius around a recorded point, both fields of
/// one sample of one topic (nearest to `at`; default the last): e.g. an
/// agent's avoidance and conflict radii from its monitor (Fig. 7.4). With
/// no `key`, `x`, `y` and `radius` are numbers: a fixed circle (an
/// obstacle of Figs 6.8-6.10).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CircleSpec {
    pub source: CircleSource,
    pub label: String,
    pub dashed: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum CircleSource {
    Recorded {
        key: String,
        x: String,
        y: String,
        radius: String,
        at: Option<f64>,
    },
    Fixed {
        x: f64,
        y: f64,
        radius: f64,
    },
}

/// A closed outline whose vertices are recorded fields of one topic at one
/// instant: vertex j is (`x[j]`, `y[j]`) of the sample nearest to `at`
/// (default: the last sample of the run). E.g. the
/// desired formation, from the formation evaluator's `desired_x[i]`,
/// `desired_y[i]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolygonSpec {
    pub key: String,
    pub x: Vec<String>,
    pub y: Vec<String>,
    /// Simulated time of the sample (the nearest is taken); `None`: the last.
    pub at: Option<f64>,
    pub label: String,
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
    /// Marks along the line every this many simulated seconds (the first
    /// sample at or after each multiple, from t = 0).
    pub marks_every: Option<f64>,
    /// With marks: a field holding an angle (rad, from the +x axis); each
    /// mark is then a triangle pointing that way (a vehicle's heading).
    pub heading: Option<String>,
}

/// The key(s) wired to one input port.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum InputKeys {
    One(String),
    Many(Vec<String>),
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct NodeSpec {
    pub name: String,
    /// Loop rate in Hz (simulation time); `None` for event-driven nodes.
    pub rate: Option<f64>,
    /// Phase of the loop as a fraction of the period, in [0, 1).
    pub phase: f64,
    /// Input port -> relative key(s).
    pub inputs: BTreeMap<String, InputKeys>,
    pub kind: Kind,
    /// The OS process this node shares with the other nodes of the same
    /// name (composition, `process = "fleet-a"`); `None`: its own process.
    /// `sim` ignores it: placement changes no result.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub process: Option<String>,
    /// The host this node runs on (`host = "b"`), if not the home host.
    /// `sim` ignores it: placement changes no result.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub host: Option<String>,
    /// This node's exit policy (`on_exit`), if not the graph's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub on_exit: Option<ExitPolicy>,
    /// This node's restart limits, if not the graph's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub restart: Option<RestartLimits>,
    /// Per input port, how stale it may get (s) before the node applies its
    /// safe action (`deadlines = { command = 0.05 }`; 0: never stale); ports
    /// not named get the default of [`Graph::input_deadlines`].
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub deadlines: BTreeMap<String, f64>,
}

fn stop_all() -> ExitPolicy {
    ExitPolicy::StopAll
}

impl Graph {
    /// The exit policy of node `n` (its own, or the graph's).
    pub fn exit_policy_of(&self, n: &NodeSpec) -> ExitPolicy {
        n.on_exit.unwrap_or(self.on_node_exit)
    }

    /// The restart limits of node `n` (its own, or the graph's).
    pub fn restart_limits_of(&self, n: &NodeSpec) -> RestartLimits {
        n.restart.unwrap_or(self.restart)
    }
}

/// The node binary that runs a kind.
pub fn binary_of(kind: &Kind) -> &'static str {
    kind.binary()
}

impl NodeSpec {
    /// Output port names and their relative keys.
    pub fn outputs(&self) -> Vec<(String, String)> {
        self.kind.spec().outputs(&self.name)
    }

    /// Input ports with their keys, in port order (the logic's input index).
    pub fn input_keys(&self) -> Vec<(String, String)> {
        self.kind.spec().input_keys(self)
    }

    /// The key wired to a single-key input port.
    pub fn input_key(&self, port: &str) -> Option<String> {
        match self.inputs.get(port)? {
            InputKeys::One(k) => Some(k.clone()),
            InputKeys::Many(_) => None,
        }
    }

    /// The keys wired to a list port (empty if none).
    pub fn input_list(&self, port: &str) -> Vec<String> {
        match self.inputs.get(port) {
            Some(InputKeys::Many(ks)) => ks.clone(),
            Some(InputKeys::One(k)) => vec![k.clone()],
            None => Vec::new(),
        }
    }

    /// Ports and keys of the declared inputs: `p` for a single key,
    /// `p[0]`, `p[1]`, ... for a list.
    pub fn declared_input_keys(&self, decls: &[PortDecl]) -> Vec<(String, String)> {
        let mut out = Vec::new();
        for d in decls {
            match self.inputs.get(d.name) {
                Some(InputKeys::One(k)) => out.push((d.name.to_string(), k.clone())),
                Some(InputKeys::Many(ks)) => {
                    for (i, k) in ks.iter().enumerate() {
                        out.push((format!("{}[{i}]", d.name), k.clone()));
                    }
                }
                None => {}
            }
        }
        out
    }

    pub fn period(&self) -> Option<f64> {
        self.rate.map(|r| 1.0 / r)
    }
}

/// The longest run a graph may ask for, simulated or wall-clock seconds
/// (about 116 days): beyond it the clock's nanosecond arithmetic would
/// overflow long before the run could end.
pub const MAX_DURATION_S: f64 = 1e7;
/// Speed factors (simulated seconds per wall second) a run may take.
pub const SPEED_RANGE: (f64, f64) = (1e-3, 1e3);
/// The fastest loop a node may run (simulated Hz).
pub const MAX_RATE_HZ: f64 = 1e5;

/// A number for an error message: plain, or in exponent form when huge or
/// tiny (1e300 rather than three hundred digits).
pub fn show(x: f64) -> String {
    if x != 0.0 && x.is_finite() && !(1e-3..1e7).contains(&x.abs()) {
        format!("{x:e}")
    } else {
        format!("{x}")
    }
}

/// A run's simulated duration: (0, MAX_DURATION_S] s.
pub fn check_duration(d: f64) -> Result<(), String> {
    if d.is_finite() && d > 0.0 && d <= MAX_DURATION_S {
        Ok(())
    } else {
        Err(format!("{} s: expected (0, {MAX_DURATION_S}] s", show(d)))
    }
}

/// A run's speed factor, and the wall time it makes of `duration`.
pub fn check_speed(speed: f64, duration: f64) -> Result<(), String> {
    let (lo, hi) = SPEED_RANGE;
    if !(speed.is_finite() && (lo..=hi).contains(&speed)) {
        return Err(format!(
            "{}: expected a speed factor in [{lo}, {hi}]",
            show(speed)
        ));
    }
    if duration / speed > MAX_DURATION_S {
        return Err(format!(
            "{} s at speed {} is {} s of wall time (at most {MAX_DURATION_S} s)",
            show(duration),
            show(speed),
            show(duration / speed)
        ));
    }
    Ok(())
}

/// The shortest default input deadline in wall seconds (see
/// [`Graph::input_deadlines`]).
pub const DEADLINE_WALL_FLOOR_S: f64 = 0.1;

/// Top-level tables of a graph file.
pub const TOP_LEVEL: &[&str] = &[
    "scenario",
    "supervision",
    "verdict",
    "metrics",
    "nodes",
    "figures",
    "vars",
    "passivity",
];

impl Graph {
    pub fn node(&self, name: &str) -> Option<&NodeSpec> {
        self.nodes.iter().find(|n| n.name == name)
    }

    /// The deadline of each input of `node` (in input order; None: never
    /// stale). A port named in the node's `deadlines` takes that value (0:
    /// none). Otherwise: three times the slowest of the reader's period,
    /// the source's period and the route's hold period, plus twice the
    /// route's jitter margin (its bound for uniform jitter, 3 sigma for the
    /// others), and never less than 0.1 s of wall time at the run's speed
    /// (a loaded machine's scheduling hiccups are not a fault: at speed 10
    /// a 1 kHz loop would otherwise be stale after 0.3 ms of wall time);
    /// none for an event-driven reader or source, and none for a route
    /// configured to lose samples (losses are the experiment there; give
    /// the deadline explicitly to watch such a route).
    pub fn input_deadlines(&self, node: &NodeSpec) -> Vec<Option<f64>> {
        let reader = node.period();
        node.input_keys()
            .iter()
            .map(|(port, key)| {
                let base = port.split('[').next().unwrap_or(port);
                if let Some(d) = node.deadlines.get(base) {
                    return (*d > 0.0).then_some(*d);
                }
                let reader = reader?;
                let route = self.nodes.iter().find_map(|n| {
                    n.kind
                        .get::<ChannelSpec>()
                        .and_then(|c| c.routes.iter().find(|r| r.to == *key))
                });
                let origin = trace_origin(&self.nodes, key)?;
                let src = self
                    .nodes
                    .iter()
                    .find(|n| n.outputs().iter().any(|(_, k)| *k == origin))?
                    .period()?;
                let mut slowest = reader.max(src);
                let mut margin = 0.0;
                if let Some(r) = route {
                    if r.imp.loss != crate::net::LossModel::None {
                        return None;
                    }
                    if let Some(h) = r.imp.hold_rate {
                        slowest = slowest.max(1.0 / h);
                    }
                    if let Some(j) = &r.imp.jitter {
                        margin = 2.0
                            * crate::net::staleness::jitter_bound(&r.imp).unwrap_or(3.0 * j.sigma);
                    }
                }
                Some((3.0 * slowest + margin).max(DEADLINE_WALL_FLOOR_S * self.speed))
            })
            .collect()
    }

    /// Readers of the busiest key: what the transport sizes every key's
    /// subscriber slots (and shared memory) for.
    pub fn max_fan_out(&self) -> usize {
        let mut readers: BTreeMap<String, usize> = BTreeMap::new();
        for n in &self.nodes {
            for (_, k) in n.input_keys() {
                *readers.entry(k).or_default() += 1;
            }
        }
        readers.into_values().max().unwrap_or(0)
    }

    /// The event-driven readers of `key` (nodes of a kind with no loop,
    /// which act on each arrival): `(node, input index of key, number of
    /// inputs)`, one entry per input that reads the key (a channel with
    /// several routes from one key, as when every agent senses one agent
    /// through its own route, has several). Periodic readers are absent:
    /// they read at their ticks, and so are event-driven nodes that poll
    /// their inputs ([`crate::node::polls_inputs`]).
    pub fn event_readers_of(&self, key: &str) -> Vec<(String, usize, usize)> {
        let mut out = Vec::new();
        for n in self.nodes.iter().filter(|n| {
            !n.kind.spec().entry().periodic && !crate::node::polls_inputs(n, self.speed)
        }) {
            let ins = n.input_keys();
            for (i, (_, k)) in ins.iter().enumerate() {
                if k == key {
                    out.push((n.name.clone(), i, ins.len()));
                }
            }
        }
        out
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
        let root = expanded_tree(path, src, overrides)?;
        let mut g = build(&root, read)?;
        g.source_file = path.to_string();
        g.overrides = overrides.to_vec();
        Ok(g)
    }
}

/// The located tree of a graph file after template expansion, with every
/// `--set` applied: an override that names a table of the file as written
/// (a template, `vars`, `scenario`) is applied before expansion, one that
/// names an expanded node (`vehicle3.q0=[...]`) after it.
pub fn expanded_tree(path: &str, src: &str, overrides: &[String]) -> Result<Item, ConfigError> {
    let mut root = parse_toml(path, src)?;
    let resolve = |o: &str| {
        // `--set controller.b=0.3` is short for `--set nodes.controller.b=0.3`.
        let first = o.split(['.', '=']).next().unwrap_or_default();
        if TOP_LEVEL.contains(&first) {
            o.to_string()
        } else {
            format!("nodes.{o}")
        }
    };
    let names_existing = |root: &Item, resolved: &str| -> bool {
        let mut parts = resolved.split(['.', '=']);
        let (top, node) = (parts.next(), parts.next());
        if top != Some("nodes") {
            return true;
        }
        let Val::Table(t) = &root.val else {
            return true;
        };
        match (t.get("nodes"), node) {
            (
                Some(Item {
                    val: Val::Table(nodes),
                    ..
                }),
                Some(n),
            ) => nodes.contains_key(n),
            _ => true,
        }
    };
    let mut late = Vec::new();
    for o in overrides {
        let r = resolve(o);
        if names_existing(&root, &r) {
            apply_override_as(&mut root, &r, o)?;
        } else {
            late.push((r, o.clone()));
        }
    }
    expand::expand(&mut root)?;
    for (r, o) in late {
        if !names_existing(&root, &r) {
            let node = r.split(['.', '=']).nth(1).unwrap_or_default().to_string();
            return Err(ConfigError {
                origin: crate::config::Origin::Override(o),
                field: String::new(),
                message: format!(
                    "no node named `{node}` in the graph, even after expanding its templates"
                ),
            });
        }
        apply_override_as(&mut root, &r, &o)?;
    }
    Ok(root)
}

/// Sort key that orders the digit runs of a name by value.
fn natural_key(s: &str) -> Vec<(String, u64)> {
    let mut out = Vec::new();
    let mut text = String::new();
    let mut num: Option<u64> = None;
    for c in s.chars() {
        match (c.to_digit(10), num) {
            (Some(d), Some(n)) => num = Some(n.saturating_mul(10).saturating_add(d as u64)),
            (Some(d), None) => num = Some(d as u64),
            (None, Some(n)) => {
                out.push((std::mem::take(&mut text), n.saturating_add(1)));
                num = None;
                text.push(c);
            }
            (None, None) => text.push(c),
        }
    }
    out.push((text, num.map_or(0, |n| n.saturating_add(1))));
    out
}

/// The longest scenario, node, process or figure name (characters): a
/// name becomes part of keys, file names and iceoryx2 service names.
pub const MAX_NAME: usize = 64;

pub fn valid_name(s: &str) -> bool {
    !s.is_empty()
        && s.len() <= MAX_NAME
        && s.chars()
            .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_' || c == '-')
}

pub fn valid_key(s: &str) -> bool {
    !s.is_empty() && s.split('/').all(valid_name)
}

/// The `inputs` table of a node: port -> key or list of keys.
fn read_inputs(r: &Reader) -> Result<BTreeMap<String, InputKeys>, ConfigError> {
    let mut out = BTreeMap::new();
    if let Some(t) = r.opt_table("inputs")? {
        for k in t.keys() {
            let v = if t.is_array(&k) {
                InputKeys::Many(t.opt_strings(&k)?.unwrap_or_default())
            } else {
                InputKeys::One(t.str(&k)?)
            };
            out.insert(k, v);
        }
    }
    Ok(out)
}

/// Why a figure cannot draw `key`.
fn unpublished(key: &str) -> String {
    let mut m = format!("no node or route publishes key {key}");
    if key.ends_with("/energy") {
        m.push_str(" (a channel split over processes publishes its energy per part: <channel>-1/energy, <channel>-2/energy, ...)");
    }
    m
}

fn build(root: &Item, read: &FileReader) -> Result<Graph, ConfigError> {
    let top = Reader::new("", root)?;
    // template variables were used by the expansion
    top.opt_table("vars")?;
    let sc = top.table("scenario")?;
    let name = sc.str("name")?;
    if !valid_name(&name) {
        return Err(sc.error(
            "name",
            "use at most 64 lowercase letters, digits, '_' or '-'",
        ));
    }
    let title = sc.opt_str("title")?.unwrap_or_default();
    let duration = sc.f64("duration")?;
    if let Err(m) = check_duration(duration) {
        return Err(sc.error("duration", m));
    }
    let speed = sc.f64_or("speed", 1.0)?;
    if let Err(m) = check_speed(speed, duration) {
        return Err(sc.error("speed", m));
    }
    let seed = sc.opt_u64("seed")?.unwrap_or(1);
    sc.opt_str("source")?; // free text: the dissertation section reproduced
    sc.finish()?;

    let verdict = match top.opt_table("verdict")? {
        None => VerdictPolicy::default(),
        Some(v) => {
            let max_missed = v.f64_or("max_missed", 0.01)?;
            if !(0.0..=1.0).contains(&max_missed) {
                return Err(v.error(
                    "max_missed",
                    format!("{max_missed}: a fraction of a node's deadlines, 0..=1"),
                ));
            }
            let degraded_exit = v.opt_u64("degraded_exit")?.unwrap_or(0);
            if degraded_exit == 1 || degraded_exit > 125 {
                return Err(v.error(
                    "degraded_exit",
                    format!("{degraded_exit}: 0 (a degraded run exits like an ok one) or 2..=125 (1 is a failed run's)"),
                ));
            }
            v.finish()?;
            VerdictPolicy {
                max_missed,
                degraded_exit: degraded_exit as u8,
            }
        }
    };
    let (on_node_exit, recorder_exit, restart) = match top.opt_table("supervision")? {
        None => (
            ExitPolicy::StopAll,
            ExitPolicy::StopAll,
            RestartLimits::default(),
        ),
        Some(s) => {
            let all = exit_policy(&s, "on_node_exit")?.unwrap_or(ExitPolicy::StopAll);
            let rec = match exit_policy(&s, "recorder")? {
                Some(ExitPolicy::Restart) => return Err(s.error(
                    "recorder",
                    "stop-all or keep-safe: a restarted recorder would start its recording over",
                )),
                Some(p) => p,
                None if all == ExitPolicy::Restart => ExitPolicy::StopAll,
                None => all,
            };
            let limits = restart_limits(&s)?.unwrap_or_default();
            s.finish()?;
            (all, rec, limits)
        }
    };

    let passivity = match top.opt_table("passivity")? {
        None => Remedy::None,
        Some(p) => {
            let remedy = kinds::read_remedy(&p, "remedy", Remedy::None)?;
            p.finish()?;
            remedy
        }
    };

    let (host_list, crossing) = hosts::parse_hosts(&top)?;
    let nodes_r = top.table("nodes")?;
    let mut names = nodes_r.keys();
    // natural order: heli2 before heli10 (templates number their nodes)
    names.sort_by_cached_key(|n| natural_key(n));
    if names.is_empty() {
        return Err(nodes_r.error("", "a graph needs at least one node"));
    }
    let mut readers = Vec::new();
    for n in &names {
        let r = nodes_r.table(n)?;
        // A leading '_' is kept for the transport's own services (a node's
        // doorbell is `_doorbell/<node>`).
        if !valid_name(n) || n.starts_with('_') {
            return Err(r.error(
                "",
                format!("node name \"{n}\": use at most {MAX_NAME} lowercase letters, digits, '_' or '-', starting with a letter or digit"),
            ));
        }
        readers.push((n.clone(), r));
    }
    // Each node through its kind's parser.
    let mut nodes = Vec::new();
    for (n, r) in &readers {
        let entry = kinds::select(r)?;
        let rate = r.opt_f64("rate")?;
        if let Some(x) = rate {
            if !(x > 0.0 && x <= MAX_RATE_HZ) {
                return Err(r.error(
                    "rate",
                    format!("{} Hz: expected (0, {MAX_RATE_HZ}] Hz", show(x)),
                ));
            }
        }
        if entry.periodic && rate.is_none() {
            return Err(r.error("rate", "missing (expected the loop rate in Hz)"));
        }
        let phase = r.f64_or("phase", 0.0)?;
        if !(0.0..1.0).contains(&phase) {
            return Err(r.error("phase", "a fraction of the period, in [0, 1)"));
        }
        let inputs = read_inputs(r)?;
        let process = r.opt_str("process")?;
        if let Some(p) = &process {
            if !valid_name(p) {
                return Err(r.error(
                    "process",
                    format!("process name \"{p}\": use at most {MAX_NAME} lowercase letters, digits, '_' or '-'"),
                ));
            }
        }
        let mut deadlines = BTreeMap::new();
        if let Some(t) = r.opt_table("deadlines")? {
            for port in t.keys() {
                if !inputs.contains_key(&port) {
                    return Err(t.error(
                        &port,
                        format!(
                            "not an input of {n} (its inputs: {})",
                            inputs.keys().cloned().collect::<Vec<_>>().join(", ")
                        ),
                    ));
                }
                let d = t.f64(&port)?;
                if !(0.0..=1e7).contains(&d) {
                    return Err(t.error(
                        &port,
                        format!(
                            "{} s: a deadline is in [0, 1e7] s (0: never stale)",
                            show(d)
                        ),
                    ));
                }
                deadlines.insert(port, d);
            }
        }
        let on_exit = exit_policy(r, "on_exit")?;
        let restart = restart_limits(r)?;
        let host = hosts::read_node_host(r, &host_list)?;
        let kind = (entry.parse)(
            r,
            &ParseCtx {
                node: n,
                read,
                passivity,
            },
        )?;
        r.finish()?;
        nodes.push(NodeSpec {
            name: n.clone(),
            rate,
            phase,
            inputs,
            kind,
            process,
            host,
            on_exit,
            restart,
            deadlines,
        });
    }
    // A process name is not also a node's own process.
    for n in &nodes {
        if let Some(p) = &n.process {
            if let Some(other) = nodes
                .iter()
                .find(|m| &m.name == p && m.process.as_ref() != Some(p))
            {
                let (_, r) = readers
                    .iter()
                    .find(|(x, _)| x == &n.name)
                    .expect("read above");
                return Err(r.error(
                    "process",
                    format!("\"{p}\" is the name of node {} (which runs in its own process); name the shared process otherwise", other.name),
                ));
            }
        }
    }

    wire(&nodes, &readers)?;
    hosts::check_placement(&nodes, &host_list, &readers)?;
    hosts::check_direct_ports(&nodes, &host_list, crossing, &top)?;

    // Cross-checks of each kind against the rest of the graph.
    for (n, (_, r)) in nodes.iter().zip(&readers) {
        n.kind.spec().check(
            n,
            &CheckCtx {
                nodes: &nodes,
                table: r,
            },
        )?;
    }

    let metrics = match top.opt_table("metrics")? {
        None => None,
        Some(m) => Some(kinds::parse_metrics(&m, &nodes)?),
    };
    // Channels with `split = K`: K processes each (checked as one above);
    // a split channel's energy goes out per part, on <part>/energy.
    let nodes = kinds::channel::split_channels(nodes).map_err(|(ch, m)| {
        let (_, r) = readers
            .iter()
            .find(|(x, _)| *x == ch)
            .expect("a node read above");
        r.error("split", m)
    })?;
    let producers = crate::graph::producers(&nodes);

    let mut figures = Vec::new();
    for f in top.tables("figures")? {
        let file = f.str("file")?;
        if !valid_name(&file) {
            return Err(f.error(
                "file",
                "use at most 64 lowercase letters, digits, '_' or '-'",
            ));
        }
        let mut series = Vec::new();
        for s in f.tables("series")? {
            let key = s.str("key")?;
            if !producers.contains_key(&key) {
                return Err(s.error("key", unpublished(&key)));
            }
            let field = s.str("field")?;
            let marks_every = s.opt_f64("marks_every")?;
            if let Some(m) = marks_every {
                if !(m.is_finite() && m > 0.0) {
                    return Err(s.error("marks_every", "expected a positive number of seconds"));
                }
            }
            let heading = s.opt_str("heading")?;
            if heading.is_some() && marks_every.is_none() {
                return Err(s.error(
                    "heading",
                    "a heading is drawn as marks: give `marks_every` (seconds) too",
                ));
            }
            series.push(SeriesSpec {
                marks_every,
                heading,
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
        let mut polygons = Vec::new();
        for p in f.tables("polygons")? {
            let key = p.str("key")?;
            if !producers.contains_key(&key) {
                return Err(p.error("key", unpublished(&key)));
            }
            let x = p.opt_strings("x")?.unwrap_or_default();
            let y = p.opt_strings("y")?.unwrap_or_default();
            if x.len() < 2 || x.len() != y.len() {
                return Err(p.error(
                    "x",
                    format!(
                        "a polygon needs the same number (>= 2) of x and y fields (got {} and {})",
                        x.len(),
                        y.len()
                    ),
                ));
            }
            let at = p.opt_f64("at")?;
            if let Some(a) = at {
                if !(a.is_finite() && a >= 0.0) {
                    return Err(p.error("at", "expected a simulated time >= 0 (s)"));
                }
            }
            polygons.push(PolygonSpec {
                label: p.opt_str("label")?.unwrap_or_default(),
                key,
                x,
                y,
                at,
            });
            p.finish()?;
        }
        let mut circles = Vec::new();
        for c in f.tables("circles")? {
            let source = match c.opt_str("key")? {
                None => {
                    let radius = c.f64("radius")?;
                    if !(radius.is_finite() && radius > 0.0) {
                        return Err(c.error("radius", "expected a radius > 0 (m)"));
                    }
                    CircleSource::Fixed {
                        x: c.f64("x")?,
                        y: c.f64("y")?,
                        radius,
                    }
                }
                Some(key) => {
                    if !producers.contains_key(&key) {
                        return Err(c.error("key", unpublished(&key)));
                    }
                    let at = c.opt_f64("at")?;
                    if let Some(a) = at {
                        if !(a.is_finite() && a >= 0.0) {
                            return Err(c.error("at", "expected a simulated time >= 0 (s)"));
                        }
                    }
                    CircleSource::Recorded {
                        x: c.str("x")?,
                        y: c.str("y")?,
                        radius: c.str("radius")?,
                        key,
                        at,
                    }
                }
            };
            circles.push(CircleSpec {
                source,
                label: c.opt_str("label")?.unwrap_or_default(),
                dashed: c.opt_bool("dashed")?.unwrap_or(false),
            });
            c.finish()?;
        }
        let t_range = match f.opt_vec_f64("t_range")? {
            None => None,
            Some(v) if v.len() == 2 && v[0].is_finite() && v[1].is_finite() && v[0] < v[1] => {
                Some((v[0], v[1]))
            }
            Some(v) => {
                return Err(f.error(
                    "t_range",
                    format!("{v:?}: expected [from, to] with from < to (s)"),
                ))
            }
        };
        let equal_axes = match f.opt_str("aspect")?.as_deref() {
            None | Some("auto") => false,
            Some("equal") => true,
            Some(a) => {
                return Err(f.error(
                    "aspect",
                    format!("unknown aspect \"{a}\" (known: auto, equal)"),
                ))
            }
        };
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
            polygons,
            circles,
            t_range,
            equal_axes,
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
        recorder_exit,
        restart,
        verdict,
        passivity,
        metrics,
        nodes,
        overrides: vec![],
        hosts: host_list,
        crossing,
    })
}

impl Graph {
    /// The launcher's host, if the graph names hosts.
    pub fn home_host(&self) -> Option<&str> {
        self.hosts.iter().find(|h| h.home).map(|h| h.name.as_str())
    }

    /// The host node `n` runs on (`""` for a graph on one host).
    pub fn host_of<'a>(&'a self, n: &'a NodeSpec) -> &'a str {
        hosts::host_of(n, &self.hosts)
    }

    /// What the bridge of `host` carries.
    pub fn bridge_plan(&self, host: &str) -> hosts::BridgePlan {
        hosts::bridge_plan(&self.nodes, &self.hosts, self.crossing, host)
    }

    /// What node `node` puts on and reads from zenoh itself.
    pub fn direct_plan(&self, node: &str) -> hosts::DirectPlan {
        hosts::direct_plan(&self.nodes, &self.hosts, self.crossing, node)
    }

    /// The nodes of `host` with a zenoh session of their own, in the
    /// order of their listening ports.
    pub fn direct_nodes(&self, host: &str) -> Vec<String> {
        hosts::direct_nodes(&self.nodes, &self.hosts, self.crossing, host)
    }

    /// The graph as it will run, templates expanded: every node with its
    /// kind, binary, loop, inputs and outputs, and every channel route with
    /// its delay (`lagnet check --expand`).
    pub fn describe(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let routes: usize = self
            .nodes
            .iter()
            .filter_map(|n| n.kind.get::<ChannelSpec>())
            .map(|c| c.routes.len())
            .sum();
        let _ = writeln!(
            s,
            "graph {}: {} nodes, {} channel routes",
            self.name,
            self.nodes.len(),
            routes
        );
        let mut count: BTreeMap<&str, usize> = BTreeMap::new();
        for n in &self.nodes {
            *count.entry(n.kind.name()).or_default() += 1;
        }
        let _ = writeln!(
            s,
            "kinds: {}",
            count
                .iter()
                .map(|(k, c)| format!("{c} {k}"))
                .collect::<Vec<_>>()
                .join(", ")
        );
        for h in &self.hosts {
            let plan = self.bridge_plan(&h.name);
            let _ = writeln!(
                s,
                "host {}{} at {}: bridge exports {}, imports {}{}",
                h.name,
                if h.home { " (home)" } else { "" },
                h.endpoint,
                plan.exports.len(),
                plan.imports.len(),
                match self.direct_nodes(&h.name).len() {
                    0 => String::new(),
                    n => format!(
                        "; {n} nodes put or read keys on zenoh themselves (crossing = \"direct\")"
                    ),
                }
            );
        }
        for n in &self.nodes {
            let timing = match n.rate {
                Some(r) if n.phase > 0.0 => format!("{r} Hz, phase {}", n.phase),
                Some(r) => format!("{r} Hz"),
                None => "event-driven".into(),
            };
            let on = match &self.hosts[..] {
                [] => String::new(),
                h => format!(", host {}", hosts::host_of(n, h)),
            };
            let _ = writeln!(
                s,
                "node {} ({}, {}, {timing}{on})",
                n.name,
                n.kind.name(),
                n.kind.binary()
            );
            match n.kind.get::<ChannelSpec>() {
                Some(c) => {
                    if let Some(p) = &c.part_of {
                        let _ = writeln!(
                            s,
                            "  a part of channel {} (its routes {})",
                            p.channel,
                            p.routes
                                .iter()
                                .map(|i| i.to_string())
                                .collect::<Vec<_>>()
                                .join(", ")
                        );
                    }
                    for (i, r) in c.routes.iter().enumerate() {
                        let _ = writeln!(
                            s,
                            "  route{i}: {} -> {}  delay {}",
                            r.from,
                            r.to,
                            r.imp.delay.short()
                        );
                    }
                }
                None => {
                    for (p, k) in n.input_keys() {
                        let _ = writeln!(s, "  in  {p} <- {k}");
                    }
                }
            }
            for (p, k) in n.outputs() {
                if !p.starts_with("route") || n.kind.get::<ChannelSpec>().is_none() {
                    let _ = writeln!(s, "  out {p} -> {k}");
                }
            }
        }
        s
    }
}

/// Which node publishes each key: every output key is produced once.
pub fn producers(nodes: &[NodeSpec]) -> BTreeMap<String, String> {
    let mut p = BTreeMap::new();
    for n in nodes {
        for (_, key) in n.outputs() {
            p.entry(key).or_insert_with(|| n.name.clone());
        }
    }
    p
}

/// The published keys for an error message (the first 24, then a count).
pub fn published_list(p: &BTreeMap<String, String>) -> String {
    const SHOWN: usize = 24;
    let mut s: Vec<String> = p.keys().take(SHOWN).cloned().collect();
    if p.len() > SHOWN {
        s.push(format!("... {} more", p.len() - SHOWN));
    }
    s.join(", ")
}

/// Wiring: every output key is published by one node; every declared input
/// port is wired, to keys that some node or route publishes.
fn wire(nodes: &[NodeSpec], readers: &[(String, Reader)]) -> Result<(), ConfigError> {
    let mut producers: BTreeMap<String, String> = BTreeMap::new();
    for (n, (_, r)) in nodes.iter().zip(readers) {
        for (_, key) in n.outputs() {
            if let Some(other) = producers.insert(key.clone(), n.name.clone()) {
                return Err(r.error(
                    "",
                    format!("key {key} is published by both {other} and {}", n.name),
                ));
            }
        }
    }
    for (n, (_, r)) in nodes.iter().zip(readers) {
        let decls = n.kind.spec().input_ports();
        let names = || decls.iter().map(|d| d.name).collect::<Vec<_>>().join(", ");
        for d in &decls {
            match n.inputs.get(d.name) {
                None => {
                    return Err(r.error(
                        "inputs",
                        format!("input port `{}` is not wired (ports: {})", d.name, names()),
                    ))
                }
                Some(InputKeys::Many(_)) if !d.many => {
                    return Err(r
                        .table("inputs")?
                        .error(d.name, "this port takes one key, not a list"))
                }
                Some(_) => {}
            }
        }
        let Some(ir) = r.opt_table("inputs")? else {
            continue;
        };
        for (p, keys) in &n.inputs {
            if !decls.iter().any(|d| d.name == p) {
                return Err(ir.error(
                    p,
                    format!("no input port `{p}` on this node (ports: {})", names()),
                ));
            }
            let keys: Vec<&String> = match keys {
                InputKeys::One(k) => vec![k],
                InputKeys::Many(ks) => ks.iter().collect(),
            };
            for (i, key) in keys.into_iter().enumerate() {
                if !producers.contains_key(key) {
                    let which = match &n.inputs[p] {
                        InputKeys::Many(_) => format!(" (entry {i})"),
                        InputKeys::One(_) => String::new(),
                    };
                    return Err(ir.error(
                        p,
                        format!(
                            "no node or route publishes key {key}{which} (published: {})",
                            published_list(&producers)
                        ),
                    ));
                }
            }
        }
    }
    Ok(())
}

/// Follow channel routes back from a key to the key a non-channel node
/// published.
pub fn trace_origin(nodes: &[NodeSpec], key: &str) -> Option<String> {
    let mut key = key.to_string();
    for _ in 0..nodes.len() + 1 {
        let mut next = None;
        for n in nodes {
            if let Some(c) = n.kind.get::<ChannelSpec>() {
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

/// One wave line of a graph: a wave output of `sender` read by input
/// `input` (the logic's input index; `port` its name) of `receiver`, on
/// `key`, through channel route `route` (node, index) if any.
#[derive(Debug, Clone, PartialEq)]
pub struct WaveLine {
    pub sender: String,
    pub origin: String,
    pub receiver: String,
    pub input: usize,
    pub port: String,
    pub key: String,
    pub route: Option<(String, usize)>,
    pub remedy: Remedy,
}

impl Graph {
    /// What `lagnet check` warns about (the graph is valid, but): every
    /// wave line whose route has a time-varying delay, jitter, losses or
    /// duplicates while its receiving end has no passivity remedy; such a
    /// line can generate energy (the dissertation's Section 9.2), and the
    /// stability argument of its chapter no longer holds.
    pub fn warnings(&self) -> Vec<String> {
        let mut out = hosts::direct_crossings(&self.nodes, &self.hosts);
        for l in wave_lines(&self.nodes) {
            let Some((chan, i)) = &l.route else { continue };
            if l.remedy != Remedy::None {
                continue;
            }
            let Some(r) = self
                .node(chan)
                .and_then(|n| n.kind.get::<ChannelSpec>())
                .and_then(|c| c.routes.get(*i))
            else {
                continue;
            };
            let imp = &r.imp;
            let mut why = Vec::new();
            match &imp.delay {
                crate::net::DelayModel::Constant(_) => {}
                crate::net::DelayModel::Network => {
                    why.push("the real network's delay (it varies)".to_string())
                }
                d => why.push(format!("a time-varying delay ({})", d.name())),
            }
            if imp.jitter.is_some() {
                why.push("jitter".to_string());
            }
            if imp.loss != crate::net::LossModel::None {
                why.push("losses".to_string());
            }
            if imp.duplicate > 0.0 {
                why.push("duplicates".to_string());
            }
            if why.is_empty() {
                continue;
            }
            out.push(format!(
                "{}: nodes.{chan}.routes[{i}] ({} -> {}) has {} and carries a wave line that {} reads with passivity = \"none\": the line can generate energy (Section 9.2) and the stability argument of the chapter does not hold; set [passivity] remedy = \"tv-gain\" or \"energy-limit\" (or passivity = ... on node {})",
                if self.source_file.is_empty() { "<graph>" } else { &self.source_file },
                r.from,
                r.to,
                why.join(", "),
                l.receiver,
                l.receiver,
            ));
        }
        out
    }
}

/// The certificate of every wave line (`laws::passivity`), from the
/// receiving ends' own reports (`NodeLogic::report`, keyed by node; the
/// same in `run` and `sim`): per line its sender, the input that reads it,
/// the route, the remedy, the minimum stored energy E_rx and whether the
/// line stayed passive (>= -epsilon); `passive` over all lines.
pub fn wave_line_report(
    nodes: &[NodeSpec],
    logic: &BTreeMap<String, serde_json::Value>,
) -> serde_json::Value {
    use serde_json::{json, Value};
    let mut lines = Vec::new();
    for l in wave_lines(nodes) {
        let cert = logic
            .get(&l.receiver)
            .and_then(|v| v["wave_lines"].as_array())
            .and_then(|a| {
                a.iter()
                    .find(|c| c["input"].as_u64() == Some(l.input as u64))
            })
            .cloned();
        let mut e = json!({
            "from": l.origin,
            "sender": l.sender,
            "receiver": l.receiver,
            "input": l.port,
            "key": l.key,
            "route": l.route.as_ref().map(|(c, i)| format!("{c}.routes[{i}]")),
            "remedy": l.remedy.as_str(),
        });
        match cert {
            Some(Value::Object(c)) => {
                for (k, v) in c {
                    if k != "input" && k != "remedy" {
                        e[k] = v;
                    }
                }
            }
            // the receiver never reported (it did not finish): unknown, not passive
            _ => e["passive"] = Value::Null,
        }
        lines.push(e);
    }
    let passive = if lines.is_empty() {
        Value::Null
    } else if lines.iter().all(|l| l["passive"] == true) {
        json!(true)
    } else if lines.iter().any(|l| l["passive"] == false) {
        json!(false)
    } else {
        Value::Null
    };
    json!({ "lines": lines, "passive": passive })
}

/// Every wave line of a graph, receiver by receiver in node order.
pub fn wave_lines(nodes: &[NodeSpec]) -> Vec<WaveLine> {
    nodes
        .iter()
        .flat_map(|r| wave_lines_into(nodes, r))
        .collect()
}

/// The wave lines whose receiving end is `r`, in its inputs' order. A
/// node that only asks about itself calls this, not [`wave_lines`]: with N
/// receivers asking about the whole graph, building a graph's logics cost
/// O(N^3) (N = 1024 vehicles took 23 minutes before the first step).
pub fn wave_lines_into(nodes: &[NodeSpec], r: &NodeSpec) -> Vec<WaveLine> {
    let mut out = Vec::new();
    let spec = r.kind.spec();
    let ports = spec.wave_inputs();
    if !ports.is_empty() {
        for (input, (port, key)) in r.input_keys().into_iter().enumerate() {
            let base = port.split('[').next().unwrap_or(&port);
            if !ports.contains(&base) {
                continue;
            }
            let Some(origin) = trace_origin(nodes, &key) else {
                continue;
            };
            let Some(sender) = nodes.iter().find(|n| {
                let waves = n.kind.spec().wave_outputs();
                n.outputs()
                    .iter()
                    .any(|(p, k)| *k == origin && waves.contains(p))
            }) else {
                continue;
            };
            let route = nodes.iter().find_map(|n| {
                let c = n.kind.get::<ChannelSpec>()?;
                let i = c.routes.iter().position(|x| x.to == key)?;
                Some((n.name.clone(), i))
            });
            out.push(WaveLine {
                sender: sender.name.clone(),
                origin,
                receiver: r.name.clone(),
                input,
                port,
                key,
                route,
                remedy: spec.remedy(),
            });
        }
    }
    out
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
        let m = g
            .node("controller")
            .unwrap()
            .kind
            .get::<crate::kinds::mrrc::MrrcSpec>();
        assert!(m.unwrap().params.compensator.is_none());
    }

    #[test]
    fn teleop_graphs_parse_and_bad_impedance_designs_are_refused() {
        let src = include_str!("../../../launch/graphs/teleop_2dof_wall.toml");
        let g = Graph::from_toml("t2.toml", src, &[]).unwrap();
        // before any wave arrives the slave encodes with the master's b_free
        let mut slave = crate::node::build_logic(&g, "slave").unwrap();
        let state = crate::msg::Body::State {
            q: vec![0.0, -1.5],
            qd: vec![0.0, 0.0],
            w: vec![0.0, 0.0],
            b: vec![0.0, 0.0],
            f: vec![0.0, 0.0],
            e: 0.0,
            line: vec![],
        };
        slave
            .on_message(0.0, 1, &crate::msg::Envelope::new(0, "plant", 0.0, state))
            .unwrap();
        let mut out = Vec::new();
        slave.on_tick(0.0, &mut out);
        let b = out.iter().find_map(|e| match e {
            crate::node::Emit::Body {
                body: crate::msg::Body::TeleopWave { b, .. },
                ..
            } => Some(b.clone()),
            _ => None,
        });
        assert_eq!(
            b,
            Some(vec![0.8, 0.6]),
            "the slave starts from the master's b_free"
        );
        Graph::from_toml(
            "t1.toml",
            include_str!("../../../launch/graphs/teleop_1dof_wall.toml"),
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

    /// A channel reads a key once, however many routes it feeds (the
    /// N-agent sensing pattern: one agent's state to N - 1 routes), and
    /// the key's publisher rings that one input. (With one input per route
    /// only the first was rung and the others starved at 512 samples.)
    #[test]
    fn a_channel_reads_each_key_once() {
        let src = r#"
[scenario]
name = "t"
duration = 1.0
[nodes.a]
kind = "plant"
model = "mass1"
rate = 10.0
inputs = { command = "a/state/x" }
[nodes.net]
kind = "channel"
wake = "arrival"
[[nodes.net.routes]]
from = "a/state"
to = "a/state/x"
delay = 0.1
[[nodes.net.routes]]
from = "a/state"
to = "a/state/y"
delay = 0.2
"#;
        let g = Graph::from_toml("t.toml", src, &[]).unwrap();
        let r = g.event_readers_of("a/state");
        assert_eq!(r, vec![("net".to_string(), 0, 1)]);
        assert_eq!(g.max_fan_out(), 1);
    }

    /// A channel polls its inputs (and nobody rings it) exactly when every
    /// route's delay leaves room for the lead, a batching window and the
    /// margin at the run's speed, and no route has jitter or a hold.
    #[test]
    fn a_channel_polls_only_when_every_arrival_may_wait() {
        let g = |route: &str, speed: f64| {
            let src = format!(
                "[scenario]\nname = \"t\"\nduration = 1.0\nspeed = {speed}\n[nodes.a]\nkind = \"plant\"\nmodel = \"mass1\"\nrate = 10.0\ninputs = {{ command = \"a/state/rx\" }}\n[nodes.net]\nkind = \"channel\"\n[[nodes.net.routes]]\nfrom = \"a/state\"\n{route}\n"
            );
            Graph::from_toml("t.toml", &src, &[]).unwrap()
        };
        let polls = |g: &Graph| crate::node::polls_inputs(g.node("net").unwrap(), g.speed);
        // 8 ms of wall time are needed (2 lead + 4 window + 2 margin)
        assert!(polls(&g("delay = 0.1", 1.0)));
        assert!(
            polls(&g("delay = 0.1", 12.0)),
            "0.1 s at speed 12 is 8.3 ms of wall time"
        );
        assert!(!polls(&g("delay = 0.1", 13.0)));
        assert!(!polls(&g("delay = 0.005", 1.0)));
        assert!(!polls(&g(
            "delay = 0.1\njitter = { dist = \"normal\", sigma = 0.01 }",
            1.0
        )));
        assert!(!polls(&g("delay = 0.1\nhold_rate = 100.0", 1.0)));
        assert!(g("delay = 0.1", 1.0).event_readers_of("a/state").is_empty());
        assert_eq!(g("delay = 0.005", 1.0).event_readers_of("a/state").len(), 1);
        assert!(crate::node::polls_inputs(
            g("delay = 0.1", 1.0).node("net").unwrap(),
            1.0
        ));
        assert!(
            !crate::node::polls_inputs(g("delay = 0.1", 1.0).node("a").unwrap(), 1.0),
            "a periodic node never polls this way"
        );
    }

    /// Invalid graphs as data: every file of `tests/graphs/invalid/` must be
    /// refused with the messages its `# expect:` lines give (and, with
    /// `# expect-line: <prefix>`, located at the first line starting with
    /// that prefix); `# set:` lines are `--set` overrides.
    #[test]
    fn invalid_graph_files_give_their_errors() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/graphs/invalid");
        let mut n = 0;
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_none_or(|x| x != "toml") {
                continue;
            }
            let src = std::fs::read_to_string(&p).unwrap();
            let name = p.file_name().unwrap().to_string_lossy().to_string();
            let tag = |t: &str| -> Vec<String> {
                src.lines()
                    .filter_map(|l| l.strip_prefix(t))
                    .map(|x| x.trim().to_string())
                    .collect()
            };
            let expects = tag("# expect:");
            assert!(!expects.is_empty(), "{name}: no `# expect:` line");
            let e = match Graph::from_toml(&name, &src, &tag("# set:")) {
                Ok(_) => panic!("{name}: accepted"),
                Err(e) => e.to_string(),
            };
            for x in &expects {
                assert!(
                    e.contains(x.as_str()),
                    "{name}: error does not contain `{x}`:\n{e}"
                );
            }
            for prefix in tag("# expect-line:") {
                let line = src
                    .lines()
                    .position(|l| l.starts_with(&prefix))
                    .unwrap_or_else(|| panic!("{name}: no line starts with {prefix}"))
                    + 1;
                assert!(
                    e.starts_with(&format!("{name}:{line}:")),
                    "{name}: not at line {line}: {e}"
                );
            }
            n += 1;
        }
        assert!(n >= 10, "only {n} invalid graph files");
    }

    fn scale(sets: &[&str]) -> Graph {
        let src = include_str!("../../../launch/graphs/scale_helicopters.toml");
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        Graph::from_toml("scale.toml", src, &sets).unwrap_or_else(|e| panic!("{e}"))
    }

    fn q0(g: &Graph, node: &str) -> Vec<f64> {
        g.node(node)
            .unwrap()
            .kind
            .get::<crate::kinds::plant::PlantSpec>()
            .unwrap()
            .q0
            .clone()
    }

    /// `split = 3` on the 64 helicopters' channel (128 routes, 128 source
    /// keys): three channel nodes in its place, every route in exactly one
    /// of them with its RNG identity (channel and index) and its delay,
    /// the keys dealt out evenly, inputs renumbered, every reader still
    /// fed; bad splits refused with their field.
    #[test]
    fn a_split_channel_becomes_parts_that_cover_its_routes_once() {
        let whole = scale(&[]);
        let g = scale(&["nodes.net.split=3"]);
        let net = whole
            .node("net")
            .unwrap()
            .kind
            .get::<ChannelSpec>()
            .unwrap();
        assert!(g.node("net").is_none());
        let mut seen = vec![0usize; net.routes.len()];
        let mut sizes = Vec::new();
        for j in 1..=3 {
            let n = g
                .node(&format!("net-{j}"))
                .unwrap_or_else(|| panic!("net-{j}"));
            let c = n.kind.get::<ChannelSpec>().unwrap();
            let p = c.part_of.as_ref().unwrap();
            assert_eq!((p.channel.as_str(), c.split), ("net", 1));
            assert_eq!(p.routes.len(), c.routes.len());
            for (r, &i) in c.routes.iter().zip(&p.routes) {
                assert_eq!(r, &net.routes[i], "route {i} changed in the part");
                seen[i] += 1;
            }
            // each of its keys read once, under its own input numbering
            let keys: Vec<String> = n.input_keys().into_iter().map(|(_, k)| k).collect();
            assert_eq!(keys, c.sources());
            sizes.push(c.routes.len());
        }
        assert!(seen.iter().all(|&k| k == 1), "{seen:?}");
        assert!(
            sizes.iter().max().unwrap() - sizes.iter().min().unwrap() <= 1,
            "{sizes:?}"
        );
        // the graph's producers are the same keys as before the split
        let keys = |g: &Graph| {
            producers(&g.nodes)
                .into_keys()
                .filter(|k| !k.ends_with("/energy"))
                .collect::<Vec<_>>()
        };
        assert_eq!(keys(&g), keys(&whole));
        for bad in [
            "nodes.net.split=0",
            "nodes.net.split=65",
            "nodes.net.split=129",
        ] {
            let e = Graph::from_toml(
                "scale.toml",
                include_str!("../../../launch/graphs/scale_helicopters.toml"),
                &[bad.to_string()],
            )
            .unwrap_err()
            .to_string();
            assert!(e.contains("nodes.net.split"), "{bad}: {e}");
        }
    }

    /// The 64-agent template: 64 plants, 64 controllers, 128 routes with
    /// the per-agent delays of their formulas, per-index overrides, and
    /// `--set` on the variables and on one expanded node.
    #[test]
    fn sixty_four_agents_expand_with_their_own_parameters() {
        let g = scale(&[]);
        let count = |k: &str| g.nodes.iter().filter(|n| n.kind.name() == k).count();
        assert_eq!(
            (count("plant"), count("mrrc"), count("channel")),
            (64, 64, 1)
        );
        let net = g.node("net").unwrap().kind.get::<ChannelSpec>().unwrap();
        assert_eq!(net.routes.len(), 128);
        let r = net
            .routes
            .iter()
            .find(|r| r.from == "heli64/state")
            .unwrap();
        assert_eq!(r.to, "heli64/state/rx");
        assert_eq!(
            r.imp.delay,
            crate::net::DelayModel::Constant(0.50 + 0.005 * 63.0)
        );
        let w = net.routes.iter().find(|r| r.from == "ctl7/wave").unwrap();
        assert_eq!(
            w.imp.delay,
            crate::net::DelayModel::Constant(0.03 + 0.001 * 6.0)
        );
        let pi = std::f64::consts::PI;
        let q = q0(&g, "heli16");
        assert!((q[0] - (1.0 + (2.0 * pi * 16.0 / 64.0).cos())).abs() < 1e-15 && q[2] == 0.2);
        assert_eq!(q0(&g, "heli3"), vec![1.0, 0.9, 0.7, 0.0], "at.3 override");
        assert_eq!(
            g.node("ctl5").unwrap().input_key("state").as_deref(),
            Some("heli5/state/rx")
        );
        // natural order of the expanded nodes
        let names: Vec<&str> = g.nodes.iter().map(|n| n.name.as_str()).take(3).collect();
        assert_eq!(names, ["ctl1", "ctl2", "ctl3"]);
        assert!(g
            .describe()
            .contains("graph scale_helicopters: 130 nodes, 128 channel routes"));

        let g8 = scale(&["vars.n=8", "heli5.q0=[0.6, 0.9, -0.5, 0.0]"]);
        assert_eq!(g8.nodes.len(), 8 * 2 + 2);
        assert_eq!(q0(&g8, "heli5"), vec![0.6, 0.9, -0.5, 0.0]);
        assert_ne!(
            q0(&g8, "heli4"),
            vec![0.6, 0.9, -0.5, 0.0],
            "only heli5 changed"
        );
        // an override of a template changes every instance
        let gt = scale(&["vars.n=4", "nodes.ctl{i}.b=0.4"]);
        let b = |n: &str| {
            gt.node(n)
                .unwrap()
                .kind
                .get::<crate::kinds::mrrc::MrrcSpec>()
                .unwrap()
                .params
                .b
        };
        assert_eq!((b("ctl1"), b("ctl4")), (0.4, 0.4));
    }
}
