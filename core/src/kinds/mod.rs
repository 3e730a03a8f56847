//! Node kinds. Each kind lives in one file of this folder and owns its spec
//! (what a graph says about such a node), its parsing and validation, its
//! ports, its cross-checks against the rest of the graph, its logic and,
//! where it has them, its scenario metrics. [`REGISTRY`] and [`METRICS`]
//! below are the only places that list them: adding a kind is its own file
//! plus one line here.

pub mod avoidance;
pub mod avoidance_distances;
pub mod avoidance_n;
pub mod channel;
pub mod formation;
pub mod formation_errors;
pub mod mrrc;
pub mod plant;
pub mod reference;
pub mod smms_errors;
pub mod smms_master;
pub mod smms_slave;
pub mod teleop_master;
pub mod teleop_slave;

use crate::config::{ConfigError, FileReader, Reader};
use crate::graph::{Graph, NodeSpec};
use crate::metrics::SeriesSource;
use crate::node::NodeLogic;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use serde_json::Value;
use std::any::Any;
use std::collections::BTreeMap;
use std::fmt::Debug;
use std::sync::Arc;

/// THE registry of node kinds: one line per kind.
pub static REGISTRY: &[&KindEntry] = &[
    &plant::ENTRY,
    &reference::ENTRY,
    &channel::ENTRY,
    &mrrc::ENTRY,
    &teleop_master::ENTRY,
    &teleop_slave::ENTRY,
    &formation::ENTRY,
    &formation_errors::ENTRY,
    &avoidance::ENTRY,
    &avoidance_n::ENTRY,
    &avoidance_distances::ENTRY,
    &smms_master::ENTRY,
    &smms_slave::ENTRY,
    &smms_errors::ENTRY,
];

/// THE registry of scenario metrics (`[metrics] kind = "..."`): one line each.
pub static METRICS: &[&MetricEntry] = &[
    &mrrc::METRICS,
    &teleop_master::METRICS,
    &formation::METRICS,
    &avoidance::METRICS,
    &smms_errors::METRICS,
];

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
    pub passivity: crate::laws::passivity::Remedy,
}

/// The remedy a receiving end applies to the wave lines it reads: its own
/// `passivity = "..."`, else the graph's `[passivity] remedy`.
pub fn parse_remedy(
    r: &Reader,
    cx: &ParseCtx,
) -> Result<crate::laws::passivity::Remedy, ConfigError> {
    read_remedy(r, "passivity", cx.passivity)
}

/// A remedy named in field `field` of table `r`, or `default`.
pub fn read_remedy(
    r: &Reader,
    field: &str,
    default: crate::laws::passivity::Remedy,
) -> Result<crate::laws::passivity::Remedy, ConfigError> {
    use crate::laws::passivity::Remedy;
    match r.opt_str(field)? {
        None => Ok(default),
        Some(s) => Remedy::parse(&s).ok_or_else(|| {
            r.error(
                field,
                format!(
                    "unknown remedy \"{s}\" (known: {})",
                    Remedy::NAMES.join(", ")
                ),
            )
        }),
    }
}

/// A wave sample of envelope `env` as the receiving end of its line sees
/// it: sequence number, send time, arrival (its due time), the sender's
/// energy counter and the wave (decoded by the kind).
pub fn arrival<'a>(
    env: &crate::msg::Envelope,
    energy: f64,
    wave: &'a [f64],
) -> crate::laws::passivity::Arrival<'a> {
    crate::laws::passivity::Arrival {
        seq: env.seq,
        stamp: env.stamp,
        arrival: env.due,
        energy,
        wave,
    }
}

/// What a kind's cross-check sees: every node of the graph and the located
/// table of the node being checked.
pub struct CheckCtx<'a> {
    pub nodes: &'a [NodeSpec],
    pub table: &'a Reader<'a>,
}

impl CheckCtx<'_> {
    pub fn node(&self, name: &str) -> Option<&NodeSpec> {
        self.nodes.iter().find(|n| n.name == name)
    }
}

/// An input port a kind declares.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PortDecl {
    pub name: &'static str,
    /// A list of keys (`neighbors = ["a/state", "b/state"]`), delivered on
    /// ports `name[0]`, `name[1]`, ... in that order.
    pub many: bool,
}

impl PortDecl {
    pub const fn one(name: &'static str) -> Self {
        Self { name, many: false }
    }
    pub const fn many(name: &'static str) -> Self {
        Self { name, many: true }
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
    fn remedy(&self) -> crate::laws::passivity::Remedy {
        crate::laws::passivity::Remedy::None
    }
    fn as_any(&self) -> &dyn Any;
}

/// Output ports named `ports`, each on the key `<node>/<port>`.
pub fn own_ports(node: &str, ports: &[&str]) -> Vec<(String, String)> {
    ports
        .iter()
        .map(|p| (p.to_string(), format!("{node}/{p}")))
        .collect()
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
    pub fn name(&self) -> &'static str {
        self.0.entry().name
    }
    pub fn binary(&self) -> &'static str {
        self.0.entry().binary
    }
}

/// `from_json` of a kind whose spec type is `T`.
pub fn from_json<T: KindSpec + DeserializeOwned>(v: Value) -> Result<Kind, String> {
    serde_json::from_value::<T>(v)
        .map(Kind::new)
        .map_err(|e| e.to_string())
}

impl Serialize for Kind {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut m = serde_json::Map::new();
        m.insert("type".into(), Value::from(self.name()));
        m.insert("spec".into(), self.0.to_json());
        Value::Object(m).serialize(s)
    }
}

impl<'de> Deserialize<'de> for Kind {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        use serde::de::Error;
        let v = Value::deserialize(d)?;
        let name = v["type"]
            .as_str()
            .ok_or_else(|| D::Error::custom("node kind without a type"))?;
        let e = REGISTRY
            .iter()
            .find(|e| e.name == name)
            .ok_or_else(|| D::Error::custom(format!("unknown node type {name}")))?;
        (e.from_json)(v["spec"].clone()).map_err(D::Error::custom)
    }
}

/// Every `kind` word, for error messages.
pub fn kind_words() -> Vec<&'static str> {
    let mut v: Vec<&'static str> = Vec::new();
    for e in REGISTRY {
        if !v.contains(&e.kind) {
            v.push(e.kind);
        }
    }
    v
}

/// The kind a node table selects (`kind`, and `law`/`mode` where shared).
pub fn select(r: &Reader) -> Result<&'static KindEntry, ConfigError> {
    let word = r.str("kind")?;
    let candidates: Vec<&'static KindEntry> = REGISTRY
        .iter()
        .copied()
        .filter(|e| e.kind == word)
        .collect();
    match candidates.as_slice() {
        [] => Err(r.error(
            "kind",
            format!(
                "unknown kind \"{word}\" (known: {})",
                kind_words().join(", ")
            ),
        )),
        [one] if one.select.is_none() => Ok(one),
        many => {
            let field = many[0]
                .select
                .as_ref()
                .expect("kinds sharing a word are told apart by a field")
                .field;
            let value = r.opt_str(field)?;
            let known: Vec<&str> = many
                .iter()
                .filter_map(|e| e.select.as_ref().map(|s| s.value))
                .collect();
            let hit = many.iter().find(|e| {
                e.select.as_ref().is_some_and(|s| match &value {
                    Some(v) => s.value == v,
                    None => s.default,
                })
            });
            hit.copied().ok_or_else(|| match value {
                Some(v) => r.error(
                    field,
                    format!(
                        "unknown {word} {field} \"{v}\" (known: {})",
                        known.join(", ")
                    ),
                ),
                None => r.error(
                    field,
                    format!("missing (expected one of: {})", known.join(", ")),
                ),
            })
        }
    }
}

/// Integration substeps per tick (`substeps`): 1..=10000, `default` when
/// absent. 0 is refused, not made 1.
pub fn parse_substeps(r: &Reader, default: u64) -> Result<usize, ConfigError> {
    let n = r.opt_u64("substeps")?.unwrap_or(default);
    if !(1..=10_000).contains(&n) {
        return Err(r.error(
            "substeps",
            format!("{n}: expected 1..=10000 substeps per tick"),
        ));
    }
    Ok(n as usize)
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
    pub compute: fn(&MetricsSpec, &Graph, &dyn SeriesSource) -> Result<Value, String>,
}

/// Read a `[metrics]` table.
pub fn parse_metrics(m: &Reader, nodes: &[NodeSpec]) -> Result<MetricsSpec, ConfigError> {
    let kind = m.str("kind")?;
    let Some(e) = METRICS.iter().find(|e| e.name == kind) else {
        let known: Vec<&str> = METRICS.iter().map(|e| e.name).collect();
        return Err(m.error(
            "kind",
            format!(
                "unknown metrics kind \"{kind}\" (known: {})",
                known.join(", ")
            ),
        ));
    };
    let mut roles = BTreeMap::new();
    for role in e.roles {
        let v = m.str(role)?;
        if !nodes.iter().any(|n| n.name == v) {
            return Err(m.error(role, format!("no node named \"{v}\"")));
        }
        roles.insert(role.to_string(), v);
    }
    let mut params = BTreeMap::new();
    for (p, default) in e.params {
        params.insert(p.to_string(), m.f64_or(p, *default)?);
    }
    m.finish()?;
    Ok(MetricsSpec {
        kind,
        roles,
        params,
    })
}

/// Compute a scenario's metrics from its recorded series.
pub fn compute_metrics(
    spec: &MetricsSpec,
    g: &Graph,
    src: &dyn SeriesSource,
) -> Result<Value, String> {
    let e = METRICS
        .iter()
        .find(|e| e.name == spec.kind)
        .ok_or_else(|| format!("unknown metrics kind {}", spec.kind))?;
    (e.compute)(spec, g, src)
}
