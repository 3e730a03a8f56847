//! The node contract seen from a kind: what a kind of node is
//! ([`KindEntry`], [`KindSpec`]), how a graph file selects one, the ports it
//! declares, what its parser and its cross-checks may see, and the scenario
//! metrics a kind may bring ([`MetricEntry`]); and the helpers kinds share.
//! Every kind, built in or a user's, implements this; the graph layer names
//! none of them. Which kinds a program knows is a
//! [`crate::registry::Registry`] value its `main` builds.

use crate::config::{ConfigError, Reader};
pub use crate::graph::model::{
    AsJson, BusProgram, CheckCtx, Kind, KindEntry, KindSpec, MetricEntry, MetricsSpec, ParseCtx,
    PortDecl, Select, SeriesRead,
};
use serde::de::DeserializeOwned;
use serde_json::Value;
use std::any::{Any, TypeId};

/// The remedy a receiving end applies to the wave lines it reads: its own
/// `passivity = "..."`, else the graph's `[passivity] remedy`.
pub fn parse_remedy(r: &Reader, cx: &ParseCtx) -> Result<crate::passivity::Remedy, ConfigError> {
    read_remedy(r, "passivity", cx.passivity)
}

/// A remedy named in field `field` of table `r`, or `default`.
pub fn read_remedy(
    r: &Reader,
    field: &str,
    default: crate::passivity::Remedy,
) -> Result<crate::passivity::Remedy, ConfigError> {
    use crate::passivity::Remedy;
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
) -> crate::passivity::Arrival<'a> {
    crate::passivity::Arrival {
        seq: env.seq,
        stamp: env.stamp,
        arrival: env.due,
        energy,
        wave,
    }
}

/// Output ports named `ports`, each on the key `<node>/<port>`.
pub fn own_ports(node: &str, ports: &[&str]) -> Vec<(String, String)> {
    ports
        .iter()
        .map(|p| (p.to_string(), format!("{node}/{p}")))
        .collect()
}

/// `from_json` of a kind whose spec type is `T`.
pub fn from_json<T: KindSpec + DeserializeOwned>(v: Value) -> Result<Kind, String> {
    serde_json::from_value::<T>(v)
        .map(Kind::new)
        .map_err(|e| e.to_string())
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

/// What [`KindSpec::offer`] returns for a kind that offers one fact of
/// type `T`: the fact when `what` asks for a `T`, else nothing.
///
/// [`KindSpec::offer`]: crate::kind::KindSpec::offer
pub fn offer_one<T: Any>(what: TypeId, fact: impl FnOnce() -> T) -> Option<Box<dyn Any>> {
    (what == TypeId::of::<T>()).then(|| Box::new(fact()) as Box<dyn Any>)
}
