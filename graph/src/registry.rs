//! Which kinds of node and which scenario metrics a program knows: a value,
//! assembled by the program's `main` (lagnet's own binaries take
//! `lagnet::kinds::builtin()`, a user's launcher adds its kinds with
//! [`Registry::with`]) and handed to everything that reads a graph: load,
//! check, sim, the node shells, sweep, design.
//!
//! Architecture invariant: nothing below this module lists a kind. The
//! graph layer selects a node's kind, parses it, rebuilds it from
//! `graph.resolved.json` and computes metrics only through a registry.

use crate::config::{ConfigError, Reader};
use crate::graph::model::{Graph, Kind, KindEntry, MetricEntry, MetricsSpec, NodeSpec};
use crate::metrics::SeriesSource;
use serde::{Deserialize, Deserializer};
use serde_json::Value;
use std::cell::RefCell;
use std::collections::BTreeMap;

/// The kinds and metrics a program knows.
#[derive(Clone, Default)]
pub struct Registry {
    kinds: Vec<&'static KindEntry>,
    metrics: Vec<&'static MetricEntry>,
}

impl std::fmt::Debug for Registry {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Registry")
            .field(
                "kinds",
                &self.kinds.iter().map(|e| e.name).collect::<Vec<_>>(),
            )
            .field(
                "metrics",
                &self.metrics.iter().map(|e| e.name).collect::<Vec<_>>(),
            )
            .finish()
    }
}

/// Why a kind could not join a registry.
#[derive(Debug, Clone, PartialEq)]
pub struct RegistryError(pub String);

impl std::fmt::Display for RegistryError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for RegistryError {}

impl Registry {
    /// A registry that knows nothing.
    pub fn new() -> Self {
        Self::default()
    }

    /// This registry and kind `e`. Panics (at the program's start, where
    /// registries are built) when `e` clashes with a kind already known;
    /// [`Registry::try_with`] says why instead.
    pub fn with(self, e: &'static KindEntry) -> Self {
        self.try_with(e).unwrap_or_else(|err| panic!("{err}"))
    }

    /// This registry and kind `e`, unless its name is taken or a graph
    /// file could not tell it from a kind already known (the same `kind`
    /// word with no selecting field, or the same field value).
    pub fn try_with(mut self, e: &'static KindEntry) -> Result<Self, RegistryError> {
        if self.kinds.iter().any(|k| k.name == e.name) {
            return Err(RegistryError(format!(
                "a kind named \"{}\" is already registered",
                e.name
            )));
        }
        for k in self.kinds.iter().filter(|k| k.kind == e.kind) {
            match (&k.select, &e.select) {
                (Some(a), Some(b)) if a.field == b.field && a.value != b.value && !(a.default && b.default) => {}
                _ => {
                    return Err(RegistryError(format!(
                        "kinds \"{}\" and \"{}\" share `kind = \"{}\"` and a graph file could not tell them apart (give both a `select` with the same field and different values, at most one the default)",
                        k.name, e.name, e.kind
                    )))
                }
            }
        }
        self.kinds.push(e);
        Ok(self)
    }

    /// This registry and the scenario metrics `m` (panics on a taken name).
    pub fn with_metrics(mut self, m: &'static MetricEntry) -> Self {
        assert!(
            !self.metrics.iter().any(|x| x.name == m.name),
            "a metrics kind named \"{}\" is already registered",
            m.name
        );
        self.metrics.push(m);
        self
    }

    /// Every kind, in registration order.
    pub fn kinds(&self) -> &[&'static KindEntry] {
        &self.kinds
    }

    /// Every metrics kind, in registration order.
    pub fn metric_kinds(&self) -> &[&'static MetricEntry] {
        &self.metrics
    }

    /// The kind named `name` (the `type` of `graph.resolved.json`).
    pub fn kind(&self, name: &str) -> Option<&'static KindEntry> {
        self.kinds.iter().copied().find(|e| e.name == name)
    }

    /// Every `kind` word, for error messages.
    pub fn kind_words(&self) -> Vec<&'static str> {
        let mut v: Vec<&'static str> = Vec::new();
        for e in &self.kinds {
            if !v.contains(&e.kind) {
                v.push(e.kind);
            }
        }
        v
    }

    /// The kind a node table selects (`kind`, and `law`/`mode` where shared).
    pub fn select(&self, r: &Reader) -> Result<&'static KindEntry, ConfigError> {
        let word = r.str("kind")?;
        let candidates: Vec<&'static KindEntry> = self
            .kinds
            .iter()
            .copied()
            .filter(|e| e.kind == word)
            .collect();
        match candidates.as_slice() {
            [] => Err(r.error(
                "kind",
                format!(
                    "unknown kind \"{word}\" (known: {})",
                    self.kind_words().join(", ")
                ),
            )),
            [one] if one.select.is_none() => Ok(one),
            many => {
                // try_with admits several kinds on one word only when all
                // of them select by the same field
                let field = many
                    .iter()
                    .find_map(|e| e.select.as_ref())
                    .map_or("kind", |s| s.field);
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

    /// Read a `[metrics]` table.
    pub fn parse_metrics(
        &self,
        m: &Reader,
        nodes: &[NodeSpec],
    ) -> Result<MetricsSpec, ConfigError> {
        let kind = m.str("kind")?;
        let Some(e) = self.metrics.iter().find(|e| e.name == kind) else {
            let known: Vec<&str> = self.metrics.iter().map(|e| e.name).collect();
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
        // the fields the metrics read are on the messages of those nodes
        for (role, port, fields) in e.reads {
            let Some(node) = roles
                .get(*role)
                .and_then(|n| nodes.iter().find(|x| x.name == *n))
            else {
                continue;
            };
            let Some((_, key)) = node.outputs().into_iter().find(|(p, _)| p == port) else {
                return Err(m.error(
                    role,
                    format!(
                        "metrics {kind} read {}'s `{port}` output, and {} (a {}) has none",
                        node.name,
                        node.name,
                        node.kind.name()
                    ),
                ));
            };
            let Some(decl) = crate::graph::routes::message_on(nodes, &key) else {
                continue;
            };
            for f in *fields {
                if !decl.fields.iter().any(|d| d.name == *f) {
                    return Err(m.error(
                        role,
                        format!(
                            "metrics {kind} read field {f} of {key}, and its {} message has none (its fields: {})",
                            decl.kind,
                            decl.fields.iter().map(|d| d.name.as_str()).collect::<Vec<_>>().join(", ")
                        ),
                    ));
                }
            }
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
        &self,
        spec: &MetricsSpec,
        g: &Graph,
        src: &dyn SeriesSource,
    ) -> Result<Value, String> {
        let e = self
            .metrics
            .iter()
            .find(|e| e.name == spec.kind)
            .ok_or_else(|| format!("unknown metrics kind {}", spec.kind))?;
        (e.compute)(spec, g, src)
    }

    /// Run `f` with this registry as the one [`Kind`]'s deserializer
    /// looks node types up in (on this thread; scopes nest). What reads a
    /// `graph.resolved.json` goes through [`Graph::from_json`], which
    /// does this.
    pub fn scope<R>(&self, f: impl FnOnce() -> R) -> R {
        struct Restore(Option<Registry>);
        impl Drop for Restore {
            fn drop(&mut self) {
                let prev = self.0.take();
                IN_SCOPE.with(|s| *s.borrow_mut() = prev);
            }
        }
        let prev = IN_SCOPE.with(|s| s.borrow_mut().replace(self.clone()));
        let _restore = Restore(prev);
        f()
    }
}

thread_local! {
    /// The registry of the innermost [`Registry::scope`] on this thread.
    static IN_SCOPE: RefCell<Option<Registry>> = const { RefCell::new(None) };
}

impl<'de> Deserialize<'de> for Kind {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        use serde::de::Error;
        let v = Value::deserialize(d)?;
        let name = v["type"]
            .as_str()
            .ok_or_else(|| D::Error::custom("node kind without a type"))?;
        let entry = IN_SCOPE.with(|s| {
            let s = s.borrow();
            let reg = s.as_ref().ok_or_else(|| {
                format!("node type {name}: no registry to look it up in (read a graph with Graph::from_json)")
            })?;
            reg.kind(name).ok_or_else(|| {
                format!(
                    "unknown node type {name} (this program knows: {})",
                    reg.kinds.iter().map(|e| e.name).collect::<Vec<_>>().join(", ")
                )
            })
        });
        let e = entry.map_err(D::Error::custom)?;
        (e.from_json)(v["spec"].clone()).map_err(D::Error::custom)
    }
}
