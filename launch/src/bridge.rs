//! The bridge of one host of a run across hosts (`[hosts]`): the keys that
//! cross hosts, between this host's iceoryx2 bus and zenoh.
//!
//! Nodes stay iceoryx2 publishers and subscribers whatever host they run
//! on; the bridge of each host forwards its exports (published here, read
//! elsewhere) to zenoh and its imports (published elsewhere, read here)
//! from zenoh to iceoryx2, as dora's daemons route between machines. The
//! envelopes are forwarded as received (no decode, no re-encode); the
//! local event-driven readers of an import (channels) are rung as the
//! publisher on their own host would ring them.
//!
//! Why a bridge rather than nodes publishing on both transports: a node's
//! code and its process stay the same on one host and on many, one zenoh
//! session per host (one TCP link between two hosts, not one per pair of
//! nodes), and the recorder and the tools of the home host see every key
//! on their own bus. Its cost is two more shared-memory hops per crossing,
//! measured by `cargo bench -p lagnet-launch --bench hosts`.
//!
//! Two threads, each with its own iceoryx2 node: *out* reads the exports
//! (iceoryx2) and puts them on zenoh, *in* reads the imports (zenoh) and
//! publishes them on iceoryx2, both once per window (`WINDOW_NS` of
//! `crate::bridge_process`, 1 ms; with
//! `LAGNET_BRIDGE_WINDOW_US=0`, woken by each arrival instead). It is
//! ready when every import has a publisher on the zenoh side (the other
//! bridges declared their subscribers before their publishers, so by then
//! they also know ours); it stops when the launcher says so, after the
//! taps. (The hosts' clocks are measured by the launcher over the links to
//! their agents, `crate::agent`, before any process starts.)

use lagnet::graph::Graph;
use serde_json::json;
use std::path::Path;

/// Run the bridge of `host` (`lagnet node --as bridge`).
#[cfg(feature = "zenoh")]
pub use crate::bridge_process::bridge_node;

/// Without zenoh there is no bridge to run: refused, saying how to build one.
#[cfg(not(feature = "zenoh"))]
pub fn bridge_node(_graph: &Path, _run: &str, _out: &Path, host: &str) -> Result<u8, String> {
    Err(format!("the bridge of host {host}: {}", without_zenoh()))
}

/// Why a graph that crosses hosts cannot run on this build, and what to do.
pub fn without_zenoh() -> String {
    "this lagnet was built without zenoh, which runs across hosts need: build it with `cargo build --release --features lagnet-launch/zenoh`".to_string()
}

/// Refuse, before anything starts, a graph whose keys cross hosts when
/// this build has no zenoh to carry them.
pub fn require_zenoh(g: &Graph) -> Result<(), String> {
    if cfg!(feature = "zenoh") || g.hosts.is_empty() {
        return Ok(());
    }
    Err(format!(
        "graph {} runs across hosts ({}): {}",
        g.name,
        g.hosts
            .iter()
            .map(|h| h.name.as_str())
            .collect::<Vec<_>>()
            .join(", "),
        without_zenoh()
    ))
}

/// The process name of host `host`'s bridge.
pub fn process_name(host: &str) -> String {
    format!("bridge-{host}")
}

/// Is `name` a bridge's process name?
pub fn is_bridge(name: &str) -> bool {
    name.starts_with("bridge-")
}

/// What the launcher knows of one host's agent after the run.
pub struct AgentInfo {
    pub host: String,
    /// The machine's hostname.
    pub machine: String,
    /// Started by the launcher on its own machine.
    pub local: bool,
    /// The host's clock minus the launcher's, as measured over the link.
    pub clock: lagnet::clock_sync::OffsetEstimate,
    /// Its cleanup at the end (files removed, leftovers), or why the link
    /// ended otherwise.
    pub end: Result<(i64, Vec<String>), String>,
}

/// The `timing.hosts` section of a run across hosts: per host, its
/// endpoint, what its bridge forwarded (from `bridge-<host>.stats.json`)
/// and its agent (machine, clock offset and bound, how it ended).
pub fn hosts_summary(g: &Graph, dir: &Path, agents: &[AgentInfo]) -> serde_json::Value {
    let read = |h: &str| -> serde_json::Value {
        std::fs::read_to_string(lagnet_runtime::stats_path(dir, &process_name(h)))
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok())
            .unwrap_or_default()
    };
    let hosts: Vec<serde_json::Value> = g
        .hosts
        .iter()
        .map(|h| {
            let st = read(&h.name);
            let total = |k: &str| -> u64 {
                st[k]
                    .as_object()
                    .map_or(0, |m| m.values().filter_map(|v| v.as_u64()).sum())
            };
            let lat = &st["crossing_latency_us"];
            let ag = agents.iter().find(|a| a.host == h.name);
            json!({
                "host": h.name,
                "home": h.home,
                "endpoint": st["locators"][0].as_str().unwrap_or(&h.endpoint),
                "exported": total("exported"),
                "imported": total("imported"),
                "crossing_latency_us": { "p50": lat["p50"], "p99": lat["p99"], "max": lat["max"], "n": lat["n"] },
                "cpu_s": st["cpu_s"],
                "exit": st["exit"],
                // this host's clock minus the home host's, and the bound
                // on it (null for the home host itself)
                "clock_offset_us": ag.map(|a| a.clock.offset_ns * 1e-3),
                "clock_uncertainty_us": ag.map(|a| a.clock.uncertainty_ns * 1e-3),
                "clock_exchanges": ag.map(|a| a.clock.exchanges),
                "clock_min_round_trip_us": ag.map(|a| a.clock.min_round_trip_ns as f64 * 1e-3),
                "agent": ag.map(|a| json!({
                    "machine": a.machine,
                    "started_by": if a.local { "launcher" } else { "itself (agent = ...)" },
                    "end": match &a.end { Ok(_) => "done".to_string(), Err(e) => e.clone() },
                    "shared_memory_removed": a.end.as_ref().ok().map(|x| x.0),
                })),
            })
        })
        .collect();
    json!(hosts)
}

/// Routes across hosts whose delay (in wall time) is shorter than what
/// the clocks of their two ends are known to: their delay top-up cannot be
/// trusted to that precision. `hosts` is [`hosts_summary`]'s.
pub fn clock_warnings(g: &Graph, hosts: &serde_json::Value) -> Vec<String> {
    let unc = |h: &str| -> f64 {
        hosts
            .as_array()
            .into_iter()
            .flatten()
            .find(|x| x["host"] == h)
            .and_then(|x| x["clock_uncertainty_us"].as_f64())
            .unwrap_or(0.0)
    };
    let mut out = Vec::new();
    for e in g.routes() {
        let (n, r) = (e.node, e.route);
        let at = g.host_of(n);
        let Some(p) = g
            .nodes
            .iter()
            .find(|p| p.outputs().iter().any(|(_, k)| *k == r.from))
        else {
            continue;
        };
        let from = g.host_of(p);
        if from == at || matches!(r.imp.delay, lagnet::net::DelayModel::Network) {
            continue;
        }
        let bound_us = unc(from) + unc(at);
        let delay_us = r.imp.delay.min_delay() / g.speed * 1e6;
        if delay_us < bound_us {
            out.push(format!(
                "route {} -> {} (host {from} to host {at}): its delay, {delay_us:.0} us of wall time at speed {}, is shorter than the hosts' clock uncertainty ({bound_us:.0} us): the delivered delay is only known to that",
                r.from, r.to, g.speed
            ));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn two_hosts(overrides: &[String]) -> Graph {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/graphs/mrrc_manipulator_two_hosts.toml"
        );
        let src = std::fs::read_to_string(path).unwrap();
        Graph::from_toml(&lagnet::kinds::builtin(), path, &src, overrides).unwrap()
    }

    #[test]
    fn routes_shorter_than_the_clock_bound_are_warned_about() {
        let hosts = json!([
            { "host": "a", "clock_uncertainty_us": null },
            { "host": "b", "clock_uncertainty_us": 120.0 },
        ]);
        // 0.5 s and 1 s at speed 10: 50 ms and 100 ms of wall time
        assert!(clock_warnings(&two_hosts(&[]), &hosts).is_empty());
        // 1 ms at speed 10 = 100 us < 120 us: only the crossing routes
        let g = two_hosts(&[
            "net_b.routes.0.delay=0.001".to_string(),
            "net.routes.0.delay=0.001".to_string(),
        ]);
        let w = clock_warnings(&g, &hosts);
        assert_eq!(w.len(), 2, "{w:?}");
        assert!(w[0].contains("100 us") && w[0].contains("120 us"), "{w:?}");
        // a network route injects nothing: nothing to top up
        let g = two_hosts(&[
            "net_b.routes.0.delay=\"network\"".to_string(),
            "net.routes.0.delay=0.001".to_string(),
        ]);
        assert_eq!(clock_warnings(&g, &hosts).len(), 1);
    }
}
