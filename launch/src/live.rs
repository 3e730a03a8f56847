//! The live view process of `lagnet run --live [ADDR]`: a tap (see
//! [`crate::recorder::tap_node`]) whose sink is a Foxglove WebSocket
//! server ([`lagnet_live::LiveServer`]). Started only when asked: a run
//! without `--live` has no such process and pays nothing.

use crate::recorder::{tap_node, TapSink, LIVE};
use lagnet::msg::Envelope;
use lagnet_live::LiveServer;
use lagnet_transport::monotonic_ns;
use serde_json::json;
use std::collections::BTreeMap;
use std::path::Path;
use std::time::Duration;

/// File (in the run directory) where the live view writes its address as
/// soon as it listens, before the start barrier: `{"url": ..., "port": ...}`.
pub const LIVE_FILE: &str = "live.json";

struct LiveSink {
    server: Option<LiveServer>,
    started_ns: u64,
    /// Messages served by the last poll, and the polls (wall ns) that first
    /// and last found new ones: the span the rate is taken over, read once
    /// per poll, not per message.
    seen: u64,
    first_ns: Option<u64>,
    last_ns: u64,
}

impl TapSink for LiveSink {
    fn take(&mut self, topic: &str, env: &Envelope) -> Result<(), String> {
        self.seen += 1;
        self.server
            .as_mut()
            .expect("running until finish")
            .publish(topic, env)
    }
    fn polled(&mut self, sim_now: f64) -> Result<(), String> {
        if self.seen > 0 {
            let now = monotonic_ns();
            self.first_ns.get_or_insert(now);
            self.last_ns = now;
            self.seen = 0;
        }
        let s = self.server.as_mut().expect("running until finish");
        // Foxglove's clock follows the simulated one (log times are
        // simulated too), every poll: 100 times a wall second
        s.broadcast_time(sim_now);
        s.clients();
        Ok(())
    }
    fn finish(mut self: Box<Self>) -> Result<(BTreeMap<String, u64>, serde_json::Value), String> {
        let mut s = self.server.take().expect("finished once");
        s.clients();
        let offered = std::mem::take(&mut s.offered);
        let total: u64 = offered.values().sum();
        let active_s = self
            .first_ns
            .map_or(0.0, |f| (self.last_ns - f) as f64 / 1e9);
        let extra = json!({
            "url": s.url(),
            "peak_clients": s.peak_clients,
            "served": total,
            "served_per_s": if active_s > 0.0 { total as f64 / active_s } else { 0.0 },
            "wall_s": (monotonic_ns() - self.started_ns) as f64 / 1e9,
            "backlog_per_client": lagnet_live::BACKLOG,
        });
        s.stop(Duration::from_secs(2));
        Ok((offered, extra))
    }
}

/// The live view process: listen on `addr`, say where in `live.json`,
/// then serve every message of the run until it ends.
pub fn live_node(graph: &Path, run: &str, out: &Path, addr: &str) -> Result<u8, String> {
    let server = LiveServer::start(addr, &format!("lagnet run {run}"))?;
    let p = out.join(LIVE_FILE);
    let info = json!({ "url": server.url(), "port": server.port(), "pid": std::process::id() });
    std::fs::write(&p, serde_json::to_string_pretty(&info).expect("json"))
        .map_err(|e| format!("{}: {e}", p.display()))?;
    tracing::info!("live view on {}", server.url());
    tap_node(
        graph,
        run,
        out,
        LIVE,
        "served_per_key",
        Box::new(LiveSink {
            server: Some(server),
            started_ns: monotonic_ns(),
            seen: 0,
            first_ns: None,
            last_ns: 0,
        }),
    )
}

/// `lagnet live-probe`: connect, listen, print what arrived per topic.
pub fn probe_cmd(url: &str, seconds: f64, as_json: bool) -> Result<u8, String> {
    let rep = lagnet_live::probe(
        url,
        &lagnet_live::ProbeOptions {
            connect_timeout: 2.0,
            seconds,
            until_quiet: None,
            keep: 0,
        },
    )?;
    if as_json {
        println!(
            "{}",
            serde_json::to_string_pretty(&rep.to_json()).expect("json")
        );
        return Ok(0);
    }
    println!(
        "{url}: server \"{}\", capabilities [{}], {} channels; {} messages in {:.2} s ({:.0}/s), {} sequence gaps{}",
        rep.server_name,
        rep.capabilities.join(", "),
        rep.channels.len(),
        rep.received(),
        rep.active_s,
        rep.rate(),
        rep.gaps(),
        rep.last_time_ns
            .map(|t| format!(", simulated time {:.3} s", t as f64 / 1e9))
            .unwrap_or_default()
    );
    println!(
        "{:<52} {:>9} {:>7} {:>10}  schema",
        "topic", "messages", "gaps", "bytes"
    );
    for c in &rep.channels {
        let t = rep.topics.get(&c.topic).cloned().unwrap_or_default();
        println!(
            "{:<52} {:>9} {:>7} {:>10}  {} ({})",
            c.topic, t.received, t.gaps, t.bytes, c.schema_name, c.encoding
        );
    }
    Ok(0)
}
