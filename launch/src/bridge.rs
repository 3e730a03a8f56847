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
//! publishes them on iceoryx2, both once per window ([`WINDOW_NS`]; with
//! `LAGNET_BRIDGE_WINDOW_US=0`, woken by each arrival instead). It is
//! ready when every import has a publisher on the zenoh side (the other
//! bridges declared their subscribers before their publishers, so by then
//! they also know ours); it stops when the launcher says so, after the
//! taps. (The hosts' clocks are measured by the launcher over the links to
//! their agents, `crate::agent`, before any process starts.)

use lagnet::graph::Graph;
use lagnet_runtime::{handshake, install_signal_handlers, stop_requested, Clock, DRAIN_NS};
use lagnet_transport::{
    monotonic_ns, Bus, DeadlineTimer, Doorbell, Limits, Publisher, Reactor, Subscriber, Transport,
    Wake,
};
use lagnet_transport_zenoh::ZBus;
use serde_json::json;
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::time::Duration;

/// The process name of host `host`'s bridge.
pub fn process_name(host: &str) -> String {
    format!("bridge-{host}")
}

/// Is `name` a bridge's process name?
pub fn is_bridge(name: &str) -> bool {
    name.starts_with("bridge-")
}

/// How long (wall) a bridge outlives the end of the run on its own, when
/// no launcher stops it: the taps stop `DRAIN_NS` after the end.
const LINGER_NS: u64 = 2 * DRAIN_NS + 1_000_000_000;

/// The exports are read once per window (wall ns) and put in a burst,
/// which zenoh sends as one batch: a wake-up costs ~30-40 us of CPU on
/// this VM, more than forwarding a message, and waking for each of them
/// (2000 per second per 200 Hz key at speed 10) took a third of a core
/// per bridge and made the control loops miss deadlines. The window adds
/// at most this much latency to a crossing, which a route delivering at
/// stamp + delay absorbs (see `lagnet::graph::hosts`).
pub const WINDOW_NS: u64 = 1_000_000;

/// The window of this bridge (ns): `LAGNET_BRIDGE_WINDOW_US` (0: woken
/// by every message, each put on its own, the least latency and the most
/// wake-ups), or [`WINDOW_NS`].
fn window_ns() -> u64 {
    std::env::var("LAGNET_BRIDGE_WINDOW_US")
        .ok()
        .and_then(|v| v.parse::<u64>().ok())
        .map_or(WINDOW_NS, |us| us.saturating_mul(1000))
}

/// How long a bridge waits for the other hosts' bridges at start-up.
const JOIN_TIMEOUT: Duration = Duration::from_secs(25);

/// What one direction forwarded.
#[derive(Default)]
struct Flow {
    per_key: BTreeMap<String, u64>,
    wakeups: u64,
    error: Option<String>,
    /// Per message forwarded in: stamp to arrival here (wall us).
    latency_us: Vec<f64>,
}

/// The bridge process of host `host`.
pub fn bridge_node(graph: &Path, run: &str, out: &Path, host: &str) -> Result<u8, String> {
    install_signal_handlers();
    lagnet_transport::capacity::raise_fd_limit();
    let text = std::fs::read_to_string(graph).map_err(|e| format!("{}: {e}", graph.display()))?;
    let g = Graph::from_json(crate::registry(), &text)
        .map_err(|e| format!("{}: {e}", graph.display()))?;
    if !g.hosts.iter().any(|h| h.name == host) {
        return Err(format!("graph {} has no host {host}", g.name));
    }
    let plan = g.bridge_plan(host);
    let limits = Limits::for_fan_out(g.max_fan_out());
    let speed = g.speed;
    let window = window_ns();
    let name = process_name(host);
    let zbus = ZBus::open_sized(run, &name, limits).map_err(|e| e.to_string())?;
    // the local event-driven readers of each import
    let rings: Vec<Vec<Doorbell>> = plan
        .imports
        .iter()
        .map(|k| {
            Doorbell::of_readers(
                g.event_readers_of(k)
                    .into_iter()
                    .filter(|(n, _, _)| g.node(n).is_some_and(|n| g.host_of(n) == host))
                    // (a node reading the key from zenoh itself is woken
                    // by its own session)
                    .filter(|(n, _, _)| !g.direct_plan(n).reads.contains(k))
                    .collect(),
            )
        })
        .collect();
    // The imports whose stamp is their publication time: the samples of
    // periodic nodes (a channel's output keeps its sender's stamp and
    // leaves at its due time; a status carries wall time).
    let timed: Vec<bool> = plan
        .imports
        .iter()
        .map(|k| {
            g.nodes
                .iter()
                .any(|n| n.kind.spec().entry().periodic && n.outputs().iter().any(|(_, o)| o == k))
        })
        .collect();
    let timed = &timed;
    let stop = AtomicBool::new(false);
    let epoch = std::sync::OnceLock::<u64>::new();
    let started = std::sync::Barrier::new(3);
    let (ready_tx, ready_rx) = mpsc::channel::<Result<&'static str, String>>();
    let (subs_tx, subs_rx) = mpsc::channel::<()>();
    let (flow_in, flow_out) = std::thread::scope(|s| {
        let zb = &zbus;
        let (stop, epoch, started, plan, rings) = (&stop, &epoch, &started, &plan, &rings);
        let name = name.as_str();
        let tx = ready_tx.clone();
        let inbound = s.spawn(move || {
            // zenoh -> iceoryx2
            let setup = || -> Result<_, String> {
                let bus = Bus::open_sized(run, &format!("{name}-in"), limits)
                    .map_err(|e| e.to_string())?;
                let mut pubs = Vec::new();
                for (k, r) in plan.imports.iter().zip(rings) {
                    pubs.push(bus.publisher_ringing(k, r).map_err(|e| e.to_string())?);
                }
                let subs = plan
                    .imports
                    .iter()
                    .map(|k| {
                        if window > 0 {
                            zb.polled_subscriber(k)
                        } else {
                            zb.subscriber(k)
                        }
                    })
                    .collect::<Result<Vec<_>, _>>()
                    .map_err(|e| e.to_string())?;
                // our subscribers are declared: the exports may follow
                let _ = subs_tx.send(());
                let until = std::time::Instant::now() + JOIN_TIMEOUT;
                for s in &subs {
                    if !lagnet_transport::wait_for_publisher(s, until, stop_requested)
                        .map_err(|e| e.to_string())?
                    {
                        return Err(format!(
                            "nothing on another host publishes {} after {} s (is the other host's bridge, or with crossing = \"direct\" its writer, up and its endpoint reachable?)",
                            s.key(),
                            JOIN_TIMEOUT.as_secs()
                        ));
                    }
                }
                Ok((bus, pubs, subs))
            };
            let (bus, mut pubs, subs) = match setup() {
                Ok(x) => x,
                Err(e) => {
                    let _ = subs_tx.send(());
                    let _ = tx.send(Err(e));
                    started.wait();
                    return Flow::default();
                }
            };
            let _ = tx.send(Ok("in"));
            started.wait();
            let mut flow = Flow::default();
            if epoch.get().is_none() {
                return flow;
            }
            let clock = Clock::new(*epoch.get().expect("checked"), speed);
            let mut latency = Vec::new();
            let timer = DeadlineTimer::new().expect("timerfd");
            let r = zb.with_reactor(&subs, &timer, |r| {
                // the crossing's latency: from the sender's stamp (the
                // shared clock) to here, in wall microseconds
                pump(r, &timer, window, &subs, &mut pubs, stop, &mut flow, |i, bytes| {
                    if timed[i] {
                        if let Ok(env) = lagnet::msg::Envelope::decode(bytes) {
                            latency.push((clock.now() - env.stamp) / speed * 1e6);
                        }
                    }
                })
            });
            let counts = r.unwrap_or_else(|e| {
                flow.error.get_or_insert(e.to_string());
                Vec::new()
            });
            drop(bus);
            flow.per_key = plan.imports.iter().cloned().zip(counts).collect();
            flow.latency_us = latency;
            flow
        });
        let tx = ready_tx.clone();
        let outbound = s.spawn(move || {
            // iceoryx2 -> zenoh
            let setup = || -> Result<_, String> {
                let bus = Bus::open_sized(run, &format!("{name}-out"), limits)
                    .map_err(|e| e.to_string())?;
                let subs = plan
                    .exports
                    .iter()
                    .map(|k| {
                        if window > 0 {
                            bus.polled_subscriber(k)
                        } else {
                            bus.subscriber(k)
                        }
                    })
                    .collect::<Result<Vec<_>, _>>()
                    .map_err(|e| e.to_string())?;
                let _ = subs_rx.recv();
                let pubs = plan
                    .exports
                    .iter()
                    .map(|k| {
                        if window > 0 {
                            zb.batching_publisher(k)
                        } else {
                            zb.publisher(k)
                        }
                    })
                    .collect::<Result<Vec<_>, _>>()
                    .map_err(|e| e.to_string())?;
                Ok((bus, subs, pubs))
            };
            let (bus, subs, mut pubs) = match setup() {
                Ok(x) => x,
                Err(e) => {
                    let _ = tx.send(Err(e));
                    started.wait();
                    return Flow::default();
                }
            };
            let _ = tx.send(Ok("out"));
            started.wait();
            let mut flow = Flow::default();
            if epoch.get().is_none() {
                return flow;
            }
            let timer = DeadlineTimer::new().expect("timerfd");
            let r = bus.with_reactor(&subs, &timer, |r| {
                pump(
                    r,
                    &timer,
                    window,
                    &subs,
                    &mut pubs,
                    stop,
                    &mut flow,
                    |_, _| {},
                )
            });
            let counts = r.unwrap_or_else(|e| {
                flow.error.get_or_insert(e.to_string());
                Vec::new()
            });
            flow.per_key = plan.exports.iter().cloned().zip(counts).collect();
            drop(bus);
            flow
        });
        // both directions set up (or failed): the barrier
        let mut failed = None;
        for _ in 0..2 {
            match ready_rx.recv() {
                Ok(Ok(_)) => {}
                Ok(Err(e)) => {
                    failed.get_or_insert(e);
                }
                Err(_) => {
                    failed.get_or_insert("a bridge thread ended during start-up".to_string());
                }
            }
        }
        let start = match failed {
            Some(e) => Err(e),
            None => handshake(),
        };
        let exit = match &start {
            Ok(e) => {
                let _ = epoch.set(*e);
                started.wait();
                let clock = Clock::new(*e, g.speed);
                let end_ns = clock.deadline_ns(g.duration) + LINGER_NS;
                let parent = unsafe { libc::getppid() };
                loop {
                    if let Some(why) = crate::recorder::stop_reason(parent, end_ns) {
                        break why;
                    }
                    std::thread::sleep(Duration::from_millis(10));
                }
            }
            Err(_) => {
                started.wait();
                "start-up failed"
            }
        };
        stop.store(true, Ordering::Relaxed);
        let fin = inbound.join().unwrap_or_default();
        let fout = outbound.join().unwrap_or_default();
        ((fin, exit, start), fout)
    });
    let ((fin, exit, start), fout) = (flow_in, flow_out);
    let (cpu_s, max_rss_kb) = lagnet_runtime::process_usage();
    let error = start
        .as_ref()
        .err()
        .cloned()
        .or(fin.error.clone())
        .or(fout.error.clone());
    let stats = json!({
        "exit": exit,
        "host": host,
        // the network namespace this bridge ran in (hosts on one machine
        // as namespaces: each its own)
        "netns": std::fs::read_link("/proc/self/ns/net").ok().map(|p| p.display().to_string()),
        "locators": zbus.locators(),
        "exported": fout.per_key,
        "imported": fin.per_key,
        "wakeups": { "out": fout.wakeups, "in": fin.wakeups },
        // stamp (the sender's tick, shared clock) to this bridge, for the
        // periodic nodes' samples: the sender's own lateness, the other
        // bridge's window, zenoh and the network
        "crossing_latency_us": lagnet::stats::Percentiles::of(&fin.latency_us),
        "error": error,
        "cpu_s": cpu_s,
        "max_rss_kb": max_rss_kb,
    });
    let p = out.join(format!("{name}.stats.json"));
    std::fs::write(&p, serde_json::to_string_pretty(&stats).expect("json"))
        .map_err(|e| format!("{}: {e}", p.display()))?;
    match error {
        Some(e) => Err(format!("{name}: {e}")),
        None => Ok(0),
    }
}

/// Forward what each of `subs` queued to the publisher of the same index,
/// once per `window` (ns; 0: at each wake-up by an arrival), until `stop`
/// (and once more after it), showing each message to `seen` first.
/// Returns the messages forwarded per key.
#[allow(clippy::too_many_arguments)]
fn pump<S: Subscriber, P: Publisher>(
    r: &mut dyn Reactor,
    timer: &DeadlineTimer,
    window: u64,
    subs: &[S],
    pubs: &mut [P],
    stop: &AtomicBool,
    flow: &mut Flow,
    mut seen: impl FnMut(usize, &[u8]),
) -> Vec<u64> {
    let mut counts = vec![0u64; subs.len()];
    loop {
        let last = stop.load(Ordering::Relaxed);
        if window > 0 {
            timer.arm_at(monotonic_ns() + window);
        }
        if let Ok(Wake::Ready) = r.wait(Duration::from_millis(20)) {
            flow.wakeups += 1;
        }
        for (i, (s, p)) in subs.iter().zip(pubs.iter_mut()).enumerate() {
            let res = s.drain(&mut |bytes| {
                seen(i, bytes);
                match p.send_raw(bytes) {
                    Ok(()) => counts[i] += 1,
                    Err(e) => {
                        flow.error.get_or_insert(e.to_string());
                    }
                }
            });
            if let Err(e) = res {
                flow.error.get_or_insert(e.to_string());
            }
        }
        if last {
            return counts;
        }
    }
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
        std::fs::read_to_string(dir.join(format!("{}.stats.json", process_name(h))))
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
