//! The taps of `lagnet run`: processes that subscribe to every key of the
//! graph before t = 0 (they take part in the start barrier like nodes).
//! The recorder writes everything into the run's MCAP file (what it could
//! not keep up with shows at the end as published minus recorded, per
//! topic, in the summary); the live view (`--live`, [`crate::live`]) serves
//! it to Foxglove over WebSocket.

use lagnet::graph::Graph;
use lagnet::msg::Envelope;
use lagnet_record::{McapRecorder, RECORDING_FILE};
use lagnet_runtime::{handshake, install_signal_handlers, stop_requested, Clock, DRAIN_NS};
use lagnet_transport::{
    full_key, monotonic_ns, Bus, DeadlineTimer, Limits, Subscriber, Transport, Wake,
};
use serde_json::json;
use std::collections::BTreeMap;
use std::path::Path;
use std::time::Duration;

/// Every output key of a graph (run-relative), in a stable order.
pub fn all_keys(g: &Graph) -> Vec<String> {
    let mut keys: Vec<String> = g
        .nodes
        .iter()
        .flat_map(|n| n.outputs().into_iter().map(|(_, k)| k))
        .collect();
    keys.sort();
    keys.dedup();
    keys
}

/// How often the recorder reads its subscribers (wall-clock ns).
const POLL_NS: u64 = 10_000_000;
/// How often (wall ns) the recorder closes a chunk and writes it out.
const FLUSH_NS: u64 = 1_000_000_000;

/// What a tap does with what it reads.
pub trait TapSink {
    /// `env` arrived on the full key `topic`.
    fn take(&mut self, topic: &str, env: &Envelope) -> Result<(), String>;
    /// After each poll of the subscribers, at simulated time `sim_now`.
    fn polled(&mut self, sim_now: f64) -> Result<(), String>;
    /// The run is over: finish, and say what was kept per full key and
    /// anything else the stats file should hold.
    fn finish(self: Box<Self>) -> Result<(BTreeMap<String, u64>, serde_json::Value), String>;
}

/// The recording: every message into the run's MCAP file.
struct McapSink {
    rec: McapRecorder,
    next_flush: u64,
}

impl TapSink for McapSink {
    fn take(&mut self, topic: &str, env: &Envelope) -> Result<(), String> {
        self.rec.record(topic, env)
    }
    fn polled(&mut self, _sim_now: f64) -> Result<(), String> {
        // a finished chunk a second: killing the recorder loses at most
        // the last second of the recording
        if monotonic_ns() >= self.next_flush {
            self.rec.flush()?;
            self.next_flush = monotonic_ns() + FLUSH_NS;
        }
        Ok(())
    }
    fn finish(self: Box<Self>) -> Result<(BTreeMap<String, u64>, serde_json::Value), String> {
        Ok((self.rec.finish()?, json!({ "file": RECORDING_FILE })))
    }
}

/// The recorder process of `lagnet run`.
pub fn record_node(graph: &Path, run: &str, out: &Path) -> Result<u8, String> {
    let rec = McapRecorder::create(&out.join(RECORDING_FILE))?;
    tap_node(
        graph,
        run,
        out,
        RECORDER,
        "recorded",
        Box::new(McapSink {
            rec,
            next_flush: monotonic_ns() + FLUSH_NS,
        }),
    )
}

/// Why an internal process of the run (a tap, a bridge) stops now, if it
/// does: a signal or the launcher's STOP, the launcher gone (`parent` is
/// no longer our parent), or the wall deadline `end_ns` passed.
pub fn stop_reason(parent: i32, end_ns: u64) -> Option<&'static str> {
    if stop_requested() {
        Some("signal")
    } else if unsafe { libc::getppid() } != parent {
        Some("launcher-gone")
    } else if monotonic_ns() >= end_ns {
        Some("duration")
    } else {
        None
    }
}

/// The process name of the recorder and of the live view.
pub const RECORDER: &str = "recorder";
pub const LIVE: &str = "live";

/// A process that reads every key of the graph from before t = 0 (it
/// takes part in the start barrier like a node) and hands each message to
/// `sink`; its `<name>.stats.json` says what it kept per key (`counted`),
/// the sequence gaps it saw (its own queue overflowed), and why it stopped.
pub fn tap_node(
    graph: &Path,
    run: &str,
    out: &Path,
    name: &str,
    counted: &str,
    mut sink: Box<dyn TapSink>,
) -> Result<u8, String> {
    install_signal_handlers();
    lagnet_transport::capacity::raise_fd_limit();
    // below the node loops: a tap may fall behind and catch up, a loop
    // may not miss its deadline for it
    tracing::info!("{}", lagnet_runtime::realtime::run_as_tap());
    let text = std::fs::read_to_string(graph).map_err(|e| format!("{}: {e}", graph.display()))?;
    let g = Graph::from_json(crate::registry(), &text)
        .map_err(|e| format!("{}: {e}", graph.display()))?;
    let keys = all_keys(&g);
    let limits = Limits::for_fan_out(g.max_fan_out());
    let bus = Bus::open_sized(run, name, limits).map_err(|e| e.to_string())?;
    let subs = keys
        .iter()
        .map(|k| bus.polled_subscriber(k))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| e.to_string())?;
    let timer = DeadlineTimer::new().map_err(|e| e.to_string())?;
    let epoch = handshake()?;
    let clock = Clock::new(epoch, g.speed);
    let parent = unsafe { libc::getppid() };
    let mut malformed = 0u64;
    let mut error: Option<String> = None;
    let topics: Vec<String> = keys.iter().map(|k| full_key(run, k)).collect();
    // a route forwards its sender's sequence numbers (gaps there are the
    // route's losses, not the recorder's)
    let channel_outputs: Vec<String> = g.routes().map(|e| e.to().to_string()).collect();
    let numbered: Vec<bool> = keys.iter().map(|k| !channel_outputs.contains(k)).collect();
    let mut last_seq: Vec<Option<u64>> = vec![None; keys.len()];
    let mut gaps: Vec<u64> = vec![0; keys.len()];
    let end_ns = clock.deadline_ns(g.duration) + DRAIN_NS;
    // Everything queued on every topic, to the sink.
    let mut drain_all = |sink: &mut dyn TapSink| {
        for (i, s) in subs.iter().enumerate() {
            let res = s.drain(&mut |bytes| match Envelope::decode(bytes) {
                Ok(env) => {
                    // A node's own port numbers its samples 0, 1, 2, ...: a
                    // gap there is a sample the tap lost (its queue
                    // overflowed), said at once. (A channel's outputs keep
                    // the sender's numbers, so their gaps are the channel's
                    // losses, not ours; those are counted at the end.)
                    if numbered[i] {
                        if let Some(prev) = last_seq[i] {
                            if env.seq > prev + 1 {
                                let n = env.seq - prev - 1;
                                gaps[i] += n;
                                tracing::warn!(topic = %topics[i], "the {name} fell behind: {n} samples lost (seq {} -> {})", prev, env.seq);
                            }
                        }
                        last_seq[i] = Some(env.seq);
                    }
                    if let Err(e) = sink.take(&topics[i], &env) {
                        error.get_or_insert(e);
                    }
                }
                Err(_) => malformed += 1,
            });
            if let Err(e) = res {
                error.get_or_insert(e.to_string());
            }
        }
        if let Err(e) = sink.polled(clock.now()) {
            error.get_or_insert(e);
        }
    };
    let exit = bus
        .with_reactor(&subs, &timer, |r| loop {
            if let Some(why) = stop_reason(parent, end_ns) {
                break why;
            }
            // Polled every 10 ms (wall): no publisher has to wake the tap,
            // and 10 ms of the fastest topic (1 kHz) is far within its queue.
            timer.arm_at(end_ns.min(monotonic_ns() + POLL_NS));
            if let Ok(Wake::Interrupted) | Err(_) = r.wait(Duration::from_millis(50)) {
                continue;
            }
            drain_all(sink.as_mut());
        })
        .map_err(|e| e.to_string())?;
    // Stopped by a signal: the launcher stops the taps after every node
    // has exited, so what is still queued is the nodes' last samples.
    if exit != "launcher-gone" {
        drain_all(sink.as_mut());
    }
    let (counts, extra) = sink.finish()?;
    let per_key: BTreeMap<String, u64> = keys
        .iter()
        .zip(&topics)
        .map(|(k, t)| (k.clone(), counts.get(t).copied().unwrap_or(0)))
        .collect();
    let gaps: BTreeMap<String, u64> = keys
        .iter()
        .zip(&gaps)
        .filter(|(_, g)| **g > 0)
        .map(|(k, g)| (k.clone(), *g))
        .collect();
    let (cpu_s, max_rss_kb) = lagnet_runtime::process_usage();
    let mut stats = json!({ "exit": exit, counted: per_key, "gaps_seen_live": gaps, "malformed": malformed, "error": error, "cpu_s": cpu_s, "max_rss_kb": max_rss_kb });
    if let (Some(m), Some(x)) = (stats.as_object_mut(), extra.as_object()) {
        for (k, v) in x {
            m.insert(k.clone(), v.clone());
        }
    }
    lagnet_runtime::write_stats(out, name, &stats)?;
    match error {
        Some(e) => Err(format!("{name} failed: {e}")),
        None => Ok(0),
    }
}
