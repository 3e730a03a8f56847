//! The bridge process itself (`lagnet node --as bridge`): see
//! `crate::bridge` for what it does. Compiled with the `zenoh` feature.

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

use crate::bridge::process_name;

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
                let subs = subscribers(zb, &plan.imports, window)?;
                // our subscribers are declared: the exports may follow
                let _ = subs_tx.send(());
                if let Some(key) =
                    lagnet_transport::wait_for_publishers(&subs, JOIN_TIMEOUT, stop_requested)
                        .map_err(|e| e.to_string())?
                {
                    return Err(format!(
                        "nothing on another host publishes {key} after {} s (is the other host's bridge, or with crossing = \"direct\" its writer, up and its endpoint reachable?)",
                        JOIN_TIMEOUT.as_secs()
                    ));
                }
                Ok((bus, pubs, subs))
            };
            let setup = setup();
            if setup.is_err() {
                // the exports wait for our subscribers: do not keep them
                let _ = subs_tx.send(());
            }
            let Some(((bus, mut pubs, subs), epoch)) = join_start(setup, &tx, started, epoch, "in")
            else {
                return Flow::default();
            };
            let mut flow = Flow::default();
            let clock = Clock::new(epoch, speed);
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
                let subs = subscribers(&bus, &plan.exports, window)?;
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
            let Some(((bus, subs, mut pubs), _)) = join_start(setup(), &tx, started, epoch, "out")
            else {
                return Flow::default();
            };
            let mut flow = Flow::default();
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
    lagnet_runtime::write_stats(out, &name, &stats)?;
    match error {
        Some(e) => Err(format!("{name}: {e}")),
        None => Ok(0),
    }
}

/// One side of the bridge after its setup: say to the bridge that it is
/// ready (`side`) or why not, wait with the other side for the start, and
/// give back what was set up and the run's epoch; `None` if the setup
/// failed or the run did not start.
fn join_start<T>(
    setup: Result<T, String>,
    ready: &mpsc::Sender<Result<&'static str, String>>,
    started: &std::sync::Barrier,
    epoch: &std::sync::OnceLock<u64>,
    side: &'static str,
) -> Option<(T, u64)> {
    let _ = ready.send(setup.as_ref().map(|_| side).map_err(Clone::clone));
    started.wait();
    Some((setup.ok()?, *epoch.get()?))
}

/// A subscriber of each of `keys` on `t`: polled when the bridge batches
/// (`window` > 0), else woken by each arrival.
fn subscribers<T: Transport>(t: &T, keys: &[String], window: u64) -> Result<Vec<T::Sub>, String> {
    keys.iter()
        .map(|k| {
            if window > 0 {
                t.polled_subscriber(k)
            } else {
                t.subscriber(k)
            }
        })
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| e.to_string())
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
