//! The live view of a running graph (`lagnet run --live`).
//!
//! [`LiveServer`] is a Foxglove WebSocket server (the `foxglove` crate's)
//! that carries every topic of the run as the recording does: the same
//! topic names (`lagnet/<run>/<node>/<signal>`), the same `ros2msg` schemas
//! (`lagnet_msgs/msg/State`, ...), the same CDR bytes, and the same log time
//! (simulated time of the sample, or the due time of a channel's output).
//! A Foxglove layout made on a recording therefore works live unchanged.
//! The server announces the `time` capability and broadcasts the simulated
//! clock, so Foxglove's clock follows the run, not the wall.
//!
//! [`probe`] is a client of the same protocol (subscribe to everything,
//! decode, count): the integration test and the rate benchmark use it, and
//! so does `lagnet live-probe`, which lets a user check a live server
//! without the Foxglove app.

use foxglove::websocket::Capability;
use foxglove::{ChannelBuilder, Context, PartialMetadata, RawChannel, Schema, WebSocketServer};
use lagnet_graph::msg::Envelope;
use lagnet_record::{envelope_cdr, log_time_ns, schema_name, schema_text};
use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;
use std::time::{Duration, Instant};

pub mod client;
pub mod front;
pub use client::{probe, Advertised, ProbeOptions, ProbeReport, TopicCount};

/// The WebSocket subprotocol the server speaks (inline schemas).
pub const SUBPROTOCOL: &str = "foxglove.sdk.v1";
/// The protocol's published name, accepted too (see [`front`]).
pub use front::WEBSOCKET_V1;

/// Where Foxglove's app looks by default.
pub const DEFAULT_ADDR: &str = "127.0.0.1:8765";

/// Messages the server queues per client before it drops the oldest
/// (the SDK's lossy outbox). The SDK's default is 1024; at 10x speed the
/// 120 s manipulator publishes ~12k messages per wall second, so a client
/// that stalls for a tenth of a second would already lose data. 16384
/// messages of ~150 bytes are ~2.5 MB per client.
pub const BACKLOG: usize = 16_384;

/// `HOST:PORT`, `:PORT` or `PORT` (host 127.0.0.1) -> (host, port).
pub fn parse_addr(s: &str) -> Result<(String, u16), String> {
    let s = s.trim();
    let (host, port) = match s.rsplit_once(':') {
        Some((h, p)) => (if h.is_empty() { "127.0.0.1" } else { h }, p),
        None => ("127.0.0.1", s),
    };
    let host = host.trim_start_matches('[').trim_end_matches(']');
    let port: u16 = port.parse().map_err(|_| {
        format!("--live {s}: expected HOST:PORT, :PORT or PORT (port 0: any free port)")
    })?;
    if host.is_empty() || host.contains(char::is_whitespace) {
        return Err(format!("--live {s}: no host"));
    }
    Ok((host.to_string(), port))
}

/// A Foxglove WebSocket server fed with envelopes.
pub struct LiveServer {
    // declared before `rt`: the server's tasks must go before their runtime
    handle: Option<foxglove::WebSocketServerHandle>,
    /// The front door's accept loop ([`front`]).
    front: Option<tokio::task::JoinHandle<()>>,
    ctx: Arc<Context>,
    channels: HashMap<String, Arc<RawChannel>>,
    host: String,
    port: u16,
    /// Messages handed to the server, per topic.
    pub offered: BTreeMap<String, u64>,
    /// Most clients connected at once.
    pub peak_clients: usize,
    rt: tokio::runtime::Runtime,
}

impl LiveServer {
    /// Listen on `addr` (see [`parse_addr`]). The server's I/O runs on one
    /// worker thread of its own: it shares the machine with control loops.
    pub fn start(addr: &str, name: &str) -> Result<Self, String> {
        let (host, port) = parse_addr(addr)?;
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .thread_name("lagnet-live")
            .enable_all()
            .build()
            .map_err(|e| format!("live view: {e}"))?;
        // the address clients use is the front's ([`front`]); the
        // crate's server listens on a loopback port of its own behind it
        let public = rt
            .block_on(tokio::net::TcpListener::bind((host.as_str(), port)))
            .map_err(|e| format!("live view on {host}:{port}: {e}"))?;
        let port = public
            .local_addr()
            .map_err(|e| format!("live view on {host}:{port}: {e}"))?
            .port();
        let ctx = Context::new();
        let handle = rt
            .block_on(
                WebSocketServer::new()
                    .name(name)
                    .bind("127.0.0.1", 0)
                    .context(&ctx)
                    .capabilities([Capability::Time])
                    .message_backlog_size(BACKLOG)
                    .tokio_runtime(rt.handle())
                    .start(),
            )
            .map_err(|e| format!("live view (its server behind {host}:{port}): {e}"))?;
        let inner = std::net::SocketAddr::from(([127, 0, 0, 1], handle.port()));
        let front = rt.spawn(front::run(public, inner));
        Ok(Self {
            handle: Some(handle),
            front: Some(front),
            ctx,
            channels: HashMap::new(),
            host,
            port,
            offered: BTreeMap::new(),
            peak_clients: 0,
            rt,
        })
    }

    /// The port it listens on (the one chosen when asked for port 0).
    pub fn port(&self) -> u16 {
        self.port
    }

    /// The loopback port of the crate's server behind the front ([`front`]):
    /// for measuring what the front costs (`cargo bench -p lagnet-live`);
    /// clients use [`LiveServer::url`].
    pub fn inner_port(&self) -> Option<u16> {
        self.handle.as_ref().map(|h| h.port())
    }

    /// `ws://host:port`, what Foxglove's app is given.
    pub fn url(&self) -> String {
        format!("ws://{}:{}", self.host, self.port)
    }

    /// Clients connected now.
    pub fn clients(&mut self) -> usize {
        let n = self.handle.as_ref().map_or(0, |h| h.client_count());
        self.peak_clients = self.peak_clients.max(n);
        n
    }

    /// Serve `env`, published on the full key `topic`. A topic's channel
    /// is advertised with its first message (its schema is the body's).
    pub fn publish(&mut self, topic: &str, env: &Envelope) -> Result<(), String> {
        let ch = match self.channels.get(topic) {
            Some(c) => c,
            None => {
                let kind = env.body.kind();
                let schema = Schema::new(
                    schema_name(kind),
                    "ros2msg",
                    schema_text(&env.body).into_bytes(),
                );
                let ch = ChannelBuilder::new(topic)
                    .message_encoding("cdr")
                    .schema(schema)
                    .add_metadata("lagnet.kind", kind)
                    .context(&self.ctx)
                    .build_raw()
                    .map_err(|e| format!("live view: channel {topic}: {e}"))?;
                self.channels.entry(topic.to_string()).or_insert(ch)
            }
        };
        ch.log_with_meta(
            &envelope_cdr(env),
            PartialMetadata {
                log_time: Some(log_time_ns(env)),
            },
        );
        *self.offered.entry(topic.to_string()).or_default() += 1;
        Ok(())
    }

    /// Tell the clients the simulated time (seconds).
    pub fn broadcast_time(&self, sim_s: f64) {
        if let Some(h) = &self.handle {
            h.broadcast_time((sim_s.max(0.0) * 1e9).round() as u64);
        }
    }

    /// Close the connections and stop (waits at most `grace` for the
    /// server's tasks).
    pub fn stop(mut self, grace: Duration) {
        if let Some(f) = self.front.take() {
            f.abort();
        }
        if let Some(h) = self.handle.take() {
            let wait = h.stop();
            let _ = self
                .rt
                .block_on(async { tokio::time::timeout(grace, wait.wait()).await });
        }
        for (_, c) in self.channels.drain() {
            c.close();
        }
        let t = Instant::now();
        self.rt.shutdown_timeout(grace.saturating_sub(t.elapsed()));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn addresses() {
        assert_eq!(parse_addr("8765").unwrap(), ("127.0.0.1".into(), 8765));
        assert_eq!(parse_addr(":0").unwrap(), ("127.0.0.1".into(), 0));
        assert_eq!(
            parse_addr("0.0.0.0:9000").unwrap(),
            ("0.0.0.0".into(), 9000)
        );
        assert_eq!(parse_addr("[::1]:9000").unwrap(), ("::1".into(), 9000));
        for bad in ["", "host:", "1.2.3.4:99999", "x:y"] {
            assert!(parse_addr(bad).is_err(), "{bad}");
        }
    }
}
