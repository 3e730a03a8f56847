//! The graph's data model and the node contract, in one file because they
//! are one recursive type: a graph holds node specs, a node spec holds its
//! kind, and a kind's behaviour ([`KindSpec`]) is given the node spec and
//! the graph. The queries on a graph live beside it (`routes`, `hosts`,
//! `mod.rs`); the parsing of a graph file in `mod.rs`; which kinds exist in
//! a [`crate::registry::Registry`].

use super::figures::FigureSpec;
use super::hosts_spec::{CrossingMode, HostSpec};
use super::policy::{ExitPolicy, RestartLimits, VerdictPolicy};
use crate::config::{ConfigError, FileReader, Reader};
use crate::metrics::SeriesSource;
use crate::net::route::Route;
use crate::node::contract::NodeLogic;
use crate::passivity::Remedy;
use serde::{Deserialize, Serialize, Serializer};
use serde_json::Value;
use std::any::Any;
use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Debug;
use std::sync::{Arc, OnceLock};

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
    pub hosts: Vec<HostSpec>,
    /// How keys read straight across hosts travel (`[hosts] crossing`).
    #[serde(default)]
    pub crossing: CrossingMode,
    /// `[hosts] insecure = true`: plain TCP between machines is meant
    /// (without it such a graph is refused; with it the summary warns).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub insecure: bool,
    /// The loops' place in the scheduler (`[realtime]`), for every node
    /// without its own.
    #[serde(default, skip_serializing_if = "super::realtime::Realtime::is_default")]
    pub realtime: super::realtime::Realtime,
    /// The shared networks routes cross (`[networks]`).
    #[serde(default)]
    pub networks: std::collections::BTreeMap<String, super::networks::NetworkDecl>,
    /// Which route delivers on each key, built at the first question
    /// ([`Graph::route_into`]); the nodes do not change after validation.
    #[serde(skip)]
    pub(crate) routes: OnceLock<RouteIndex>,
    /// The network routes' delay bounds, derived at the first question
    /// ([`Graph::net_bounds`]).
    #[serde(skip)]
    pub(crate) net_bounds: OnceLock<super::net_bounds::NetBounds>,
    /// Per node, its kind's wave output ports
    /// ([`crate::kind::KindSpec::wave_outputs`]), listed at the first
    /// question: every receiver's wave lines ask about their sender's, and
    /// a coordinator of N agents lists N names per question.
    #[serde(skip)]
    pub(crate) wave_outputs: OnceLock<Vec<BTreeSet<String>>>,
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
    /// In a shared process: keep a thread of its own (`thread = "own"`)
    /// instead of ticking from the container's one timer with the loops
    /// it lines up with (the default, `"shared"`).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub own_thread: bool,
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
    /// This node's `realtime` table over the graph's, if it has one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub realtime: Option<super::realtime::Realtime>,
}

fn stop_all() -> ExitPolicy {
    ExitPolicy::StopAll
}

impl Graph {
    /// What node `n` asks of the scheduler: its own `realtime`, else the
    /// graph's.
    pub fn realtime_of<'a>(&'a self, n: &'a NodeSpec) -> &'a super::realtime::Realtime {
        n.realtime.as_ref().unwrap_or(&self.realtime)
    }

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
            match self.inputs.get(d.name.as_ref()) {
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

/// How a graph file selects a kind: `kind = "<kind>"`, and where several
/// kinds share that word, a second field (`law = "mrrc"`, `mode = "teleop"`).
#[derive(Debug)]
pub struct Select {
    pub field: &'static str,
    pub value: &'static str,
    /// Taken when the field is absent.
    pub default: bool,
}

/// One node kind.
pub struct KindEntry {
    /// Unique name (the `type` of a node in `graph.resolved.json`).
    pub name: &'static str,
    /// The word of the `kind` field in a graph file.
    pub kind: &'static str,
    pub select: Option<Select>,
    /// The node binary that runs it.
    pub binary: &'static str,
    /// Does the node need a loop `rate`?
    pub periodic: bool,
    /// Read and validate a node table (fields other than name, kind, rate,
    /// phase and inputs). Must consume every field it accepts.
    pub parse: fn(&Reader, &ParseCtx) -> Result<Kind, ConfigError>,
    /// Rebuild from `graph.resolved.json`.
    pub from_json: fn(Value) -> Result<Kind, String>,
    /// One line for `lagnet kinds` and error messages.
    pub doc: &'static str,
}

/// What a kind's parser may know besides its own table.
pub struct ParseCtx<'a> {
    pub node: &'a str,
    pub read: &'a FileReader,
    /// The graph's `[passivity] remedy`, the default of every wave line.
    pub passivity: Remedy,
    /// The graph's `[networks]`, which routes may cross.
    pub networks: &'a std::collections::BTreeMap<String, super::networks::NetworkDecl>,
}

/// What a kind's cross-check sees: every node of the graph and the located
/// table of the node being checked.
pub struct CheckCtx<'a> {
    pub nodes: &'a [NodeSpec],
    pub table: &'a Reader<'a>,
    /// The routes of `nodes`, indexed once for every kind's check.
    pub index: &'a RouteIndex,
    /// The delay bounds of the routes that cross a shared network.
    pub bounds: &'a super::net_bounds::NetBounds,
}

impl CheckCtx<'_> {
    pub fn node(&self, name: &str) -> Option<&NodeSpec> {
        self.nodes.iter().find(|n| n.name == name)
    }

    /// The key a node outside the networks published that arrives on
    /// `key` (through any routes): [`crate::graph::trace_origin`] from the
    /// index every check shares (one per check made the coordinator's
    /// check of N vehicles O(N^2)).
    pub fn origin_of(&self, key: &str) -> Option<String> {
        self.index.origin(self.nodes, key)
    }
}

/// An input port a kind declares (a name of the kind's code, or one a
/// graph gave: an external node's).
#[derive(Debug, Clone, PartialEq)]
pub struct PortDecl {
    pub name: std::borrow::Cow<'static, str>,
    /// A list of keys (`neighbors = ["a/state", "b/state"]`), delivered on
    /// ports `name[0]`, `name[1]`, ... in that order.
    pub many: bool,
}

impl PortDecl {
    pub const fn one(name: &'static str) -> Self {
        Self {
            name: std::borrow::Cow::Borrowed(name),
            many: false,
        }
    }
    pub const fn many(name: &'static str) -> Self {
        Self {
            name: std::borrow::Cow::Borrowed(name),
            many: true,
        }
    }
    /// A port named at run time.
    pub fn named(name: String, many: bool) -> Self {
        Self {
            name: std::borrow::Cow::Owned(name),
            many,
        }
    }
}

/// The behaviour of a kind's spec. Implemented once per kind file.
pub trait KindSpec: AsJson + Debug + Send + Sync + 'static {
    fn entry(&self) -> &'static KindEntry;
    /// Output ports and their run-relative keys (`<node>/<port>` unless
    /// the kind says otherwise, as a channel does).
    fn outputs(&self, node: &str) -> Vec<(String, String)>;
    /// Declared input ports.
    fn input_ports(&self) -> Vec<PortDecl> {
        Vec::new()
    }
    /// Input ports with their keys, in port order (the logic's input index).
    fn input_keys(&self, node: &NodeSpec) -> Vec<(String, String)> {
        node.declared_input_keys(&self.input_ports())
    }
    /// Checks against the rest of the graph (dimensions, pairing,
    /// stability conditions that involve another node).
    fn check(&self, _me: &NodeSpec, _cx: &CheckCtx) -> Result<(), ConfigError> {
        Ok(())
    }
    /// The node's logic.
    fn build(&self, me: &NodeSpec, graph: &Graph) -> Result<Box<dyn NodeLogic>, String>;
    /// How long (simulated s) a message arriving on any input of this
    /// event-driven node may wait before its logic must see it without
    /// changing anything it emits. Default 0: every arrival at once. See
    /// [`crate::node::polls_inputs`].
    fn arrival_slack(&self, _me: &NodeSpec) -> f64 {
        0.0
    }
    /// Output ports whose samples are waves of a wave line: each carries
    /// the sender's cumulative energy (`laws::passivity`).
    fn wave_outputs(&self) -> Vec<String> {
        Vec::new()
    }
    /// Input ports this kind reads as the receiving end of a wave line (a
    /// list port: each of its keys), when their origin is a wave output.
    fn wave_inputs(&self) -> &'static [&'static str] {
        &[]
    }
    /// The remedy its wave inputs get (`passivity = "..."` or the graph's).
    fn remedy(&self) -> crate::passivity::Remedy {
        crate::passivity::Remedy::None
    }
    /// The network routes this node carries: edges of the graph from the
    /// key a route reads to the key it delivers on, with what the route
    /// does to each message. A node with routes is a network node (its
    /// deliveries are due later than they were stamped); the graph indexes
    /// every route ([`Graph::route_into`]) and every reader of a delay,
    /// deadline or route asks it there, never this kind.
    fn routes(&self) -> &[Route] {
        &[]
    }
    /// After validation, the nodes this node runs as, if more than itself
    /// (a channel with `split = K` becomes K parts); `taken` holds every
    /// node name of the graph. `Err` names the field and what is wrong.
    /// Default: itself.
    fn parts(
        &self,
        _me: &NodeSpec,
        _taken: &BTreeSet<String>,
    ) -> Result<Option<Vec<NodeSpec>>, (&'static str, String)> {
        Ok(None)
    }
    /// For `sim --threads`: this node as parts that each carry some of
    /// its routes (`groups[k]`: indices into [`KindSpec::routes`],
    /// ascending), so that each part can step with the readers of its
    /// routes. A part keeps the node's name; its outputs are its routes'
    /// outputs in its routes' order, its inputs its routes' distinct
    /// source keys; it makes of every message what its routes make of it
    /// in the whole node (their random streams included), its records
    /// name its routes by their place in the part, and its report holds
    /// `"routes"` in the part's order ([`crate::sim::Partitioned`] puts
    /// them back in the node's). `None` (the default): the node steps
    /// whole (it couples its routes: a shared network, one energy port).
    fn parts_by_routes(&self, _me: &NodeSpec, _groups: &[Vec<usize>]) -> Option<Vec<NodeSpec>> {
        None
    }
    /// The message this kind publishes on output `port`: its type and
    /// fields (lengths where known), for `lagnet check` to validate the
    /// figures that plot it. `None`: not declared (nothing is checked).
    /// A route's output is its origin's message; the graph follows it.
    fn output_message(&self, _port: &str) -> Option<crate::msg::MessageDecl> {
        None
    }
    /// What this kind tells other kinds about itself, by type. A kind
    /// that needs a fact of another node (a team its members' bounds, a
    /// controller its plant's model) asks `node.kind.ask::<Fact>()` for a
    /// type the asking side defines, and a kind that can answer returns
    /// it here when `what` is that type's id: neither names the other's
    /// spec, so a user's kind can answer as lagnet's do. Default: nothing.
    fn offer(&self, _what: std::any::TypeId) -> Option<Box<dyn Any>> {
        None
    }
    /// The plant model this node simulates, for a kind that simulates one
    /// (a node shell started with `--model M` refuses a node whose model is
    /// not M). Default: none.
    fn model_name(&self) -> Option<&str> {
        None
    }
    /// In `lagnet run`, the program that is this node's process itself:
    /// it opens the node's ports on the bus and does all of the node's
    /// work (`docs/protocol.md`, "On the bus"); the node shell hands it the
    /// node's plan and replaces itself with it. `sim` still builds the
    /// logic ([`KindSpec::build`]). Default: none (the shell runs the
    /// logic).
    fn bus_program(&self) -> Option<BusProgram<'_>> {
        None
    }
    /// Lines about this node for `lagnet check --expand`, besides its
    /// ports and routes (which the graph prints). Default: none.
    fn describe(&self) -> Vec<String> {
        Vec::new()
    }
    fn as_any(&self) -> &dyn Any;
}

/// The program that is a node's process in `lagnet run`
/// ([`KindSpec::bus_program`]): its command line and the parameters it is
/// handed in its plan.
#[derive(Debug, Clone, Copy)]
pub struct BusProgram<'a> {
    pub command: &'a [String],
    pub params: &'a Value,
}

/// JSON form of a spec (blanket for every serializable spec).
pub trait AsJson {
    fn to_json(&self) -> Value;
}

impl<T: Serialize> AsJson for T {
    fn to_json(&self) -> Value {
        serde_json::to_value(self).expect("a kind spec serializes")
    }
}

/// A node's kind: a shared, immutable spec.
#[derive(Clone, Debug)]
pub struct Kind(Arc<dyn KindSpec>);

impl Kind {
    pub fn new<T: KindSpec>(spec: T) -> Self {
        Kind(Arc::new(spec))
    }
    pub fn spec(&self) -> &dyn KindSpec {
        self.0.as_ref()
    }
    /// The concrete spec, if the kind is a `T`.
    pub fn get<T: 'static>(&self) -> Option<&T> {
        self.0.as_any().downcast_ref::<T>()
    }
    /// The fact `T` this kind offers ([`KindSpec::offer`]), if it does.
    pub fn ask<T: 'static>(&self) -> Option<T> {
        self.0
            .offer(std::any::TypeId::of::<T>())
            .and_then(|b| b.downcast::<T>().ok())
            .map(|b| *b)
    }
    pub fn name(&self) -> &'static str {
        self.0.entry().name
    }
    pub fn binary(&self) -> &'static str {
        self.0.entry().binary
    }
}

impl Serialize for Kind {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut m = serde_json::Map::new();
        m.insert("type".into(), Value::from(self.name()));
        m.insert("spec".into(), self.0.to_json());
        Value::Object(m).serialize(s)
    }
}

/// A scenario's metrics: which nodes play which role, and its parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetricsSpec {
    pub kind: String,
    /// Role -> node name.
    pub roles: BTreeMap<String, String>,
    pub params: BTreeMap<String, f64>,
}

impl MetricsSpec {
    pub fn role(&self, r: &str) -> &str {
        self.roles.get(r).map(String::as_str).unwrap_or_default()
    }
    pub fn param(&self, p: &str) -> f64 {
        self.params.get(p).copied().unwrap_or(f64::NAN)
    }
}

/// One kind of scenario metrics.
pub struct MetricEntry {
    pub name: &'static str,
    /// Roles the `[metrics]` table must give a node for (`plant = "arm"`).
    pub roles: &'static [&'static str],
    /// Numeric parameters with their defaults.
    pub params: &'static [(&'static str, f64)],
    /// What `compute` reads: (role, output port of the role's node, the
    /// fields it takes from that port's messages). `lagnet check` refuses
    /// a `[metrics]` table whose nodes do not publish them. Empty: not
    /// declared, nothing checked.
    pub reads: &'static [(&'static str, &'static str, &'static [&'static str])],
    /// What `compute` reads of `graph`'s series, for a kind whose reads
    /// depend on the graph (one state per agent of a coordinator's list)
    /// and so cannot be written in `reads`. An unrecorded `lagnet sim`
    /// keeps only the series, and the fields of them, that its readers
    /// say they read ([`MetricEntry::series_read`]); `None` here and an
    /// empty `reads`: nothing said, every series but a channel's
    /// deliveries is kept. Saying too
    /// little costs time, not results: a read of anything not kept makes
    /// the run be stepped again keeping everything.
    pub reads_in: Option<fn(&MetricsSpec, &Graph) -> Vec<SeriesRead>>,
    pub compute: fn(&MetricsSpec, &Graph, &dyn SeriesSource) -> Result<Value, String>,
}

/// One series a reader of a run takes (a node's output port), and the
/// fields of its messages it reads: `q` for the columns `q[0]`, `q[1]`,
/// ...; the columns every series starts with (`t`, `seq`, `stamp`, `due`)
/// are always there.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub struct SeriesRead {
    pub node: String,
    pub port: String,
    pub fields: Vec<String>,
}

impl SeriesRead {
    pub fn new(node: &str, port: &str, fields: &[&str]) -> Self {
        SeriesRead {
            node: node.to_string(),
            port: port.to_string(),
            fields: fields.iter().map(|f| f.to_string()).collect(),
        }
    }
}

impl MetricEntry {
    /// What `compute` reads in graph `g` under `spec`: `reads_in`'s
    /// answer, else `reads` with its roles named; `None` if the kind says
    /// neither.
    pub fn series_read(&self, spec: &MetricsSpec, g: &Graph) -> Option<Vec<SeriesRead>> {
        if let Some(f) = self.reads_in {
            return Some(f(spec, g));
        }
        if self.reads.is_empty() {
            return None;
        }
        Some(
            self.reads
                .iter()
                .map(|(role, port, fields)| SeriesRead::new(spec.role(role), port, fields))
                .collect(),
        )
    }
}

/// Which route delivers on each key: (node index, route index); and,
/// built at the first question, which node publishes each key outside the
/// networks: (node index, port). A graph keeps one (`Graph::route_into`):
/// asking every node's outputs per question (their names are formatted
/// anew each time) made building the logics of `formation_n` at N = 1024
/// spend seconds formatting port names.
#[derive(Debug, Clone, Default)]
pub struct RouteIndex {
    pub(crate) into: BTreeMap<String, (usize, usize)>,
    pub(crate) published: OnceLock<BTreeMap<String, (usize, String)>>,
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
