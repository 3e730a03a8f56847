//! A client of the Foxglove WebSocket protocol, as much as lagnet's live
//! view needs: connect, read the server's info and channel
//! advertisements, subscribe to every channel, and count (and partly
//! decode) what arrives. What Foxglove's app would receive, measured.

use futures_util::{SinkExt, StreamExt};
use lagnet_record::cdr_to_json;
use serde_json::{json, Value};
use std::collections::{BTreeMap, HashMap};
use std::time::{Duration, Instant};
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::Message;

/// What to listen for and how long.
#[derive(Debug, Clone)]
pub struct ProbeOptions {
    /// Keep trying to connect this long (wall s): the server may not be up yet.
    pub connect_timeout: f64,
    /// Listen at most this long after connecting (wall s).
    pub seconds: f64,
    /// Stop once nothing arrived for this long after the first message.
    pub until_quiet: Option<f64>,
    /// Messages decoded and kept per topic (the first ones).
    pub keep: usize,
}

impl Default for ProbeOptions {
    fn default() -> Self {
        Self {
            connect_timeout: 10.0,
            seconds: 5.0,
            until_quiet: None,
            keep: 0,
        }
    }
}

/// One advertised channel.
#[derive(Debug, Clone, PartialEq)]
pub struct Advertised {
    pub id: u64,
    pub topic: String,
    pub encoding: String,
    pub schema_name: String,
    pub schema_encoding: String,
    pub schema: String,
    pub metadata: BTreeMap<String, String>,
}

/// What arrived on one topic.
#[derive(Debug, Clone, Default)]
pub struct TopicCount {
    pub received: u64,
    pub bytes: u64,
    /// Sequence numbers skipped between consecutive messages (the
    /// envelope's `seq`, the first field of every message): for a node's
    /// own port these are messages lost on the way to this client (the
    /// server's outbox drops the oldest when a client falls behind).
    pub gaps: u64,
    pub first_seq: Option<u64>,
    pub last_seq: Option<u64>,
    /// Log times (ns) of the first and last message.
    pub first_log_time: Option<u64>,
    pub last_log_time: Option<u64>,
    /// The first [`ProbeOptions::keep`] messages, decoded: (log time, JSON).
    pub kept: Vec<(u64, Value)>,
}

/// What a probe saw.
#[derive(Debug, Clone, Default)]
pub struct ProbeReport {
    pub server_name: String,
    pub capabilities: Vec<String>,
    pub channels: Vec<Advertised>,
    pub topics: BTreeMap<String, TopicCount>,
    /// Time broadcasts received, and the last one (ns).
    pub time_messages: u64,
    pub last_time_ns: Option<u64>,
    /// Binary messages that did not parse (bad opcode, short, unknown
    /// subscription, CDR that does not match its schema).
    pub undecodable: u64,
    /// Wall seconds from connection to the end of listening.
    pub wall_s: f64,
    /// Wall seconds from the first message to the last.
    pub active_s: f64,
    /// The server closed the connection (the run ended).
    pub closed_by_server: bool,
}

impl ProbeReport {
    pub fn received(&self) -> u64 {
        self.topics.values().map(|t| t.received).sum()
    }
    pub fn gaps(&self) -> u64 {
        self.topics.values().map(|t| t.gaps).sum()
    }
    /// Messages per wall second while messages were arriving.
    pub fn rate(&self) -> f64 {
        if self.active_s > 0.0 {
            self.received() as f64 / self.active_s
        } else {
            0.0
        }
    }
    pub fn to_json(&self) -> Value {
        let topics: serde_json::Map<String, Value> = self
            .topics
            .iter()
            .map(|(k, t)| {
                (
                    k.clone(),
                    json!({ "received": t.received, "bytes": t.bytes, "gaps": t.gaps, "first_seq": t.first_seq, "last_seq": t.last_seq }),
                )
            })
            .collect();
        json!({
            "server": self.server_name,
            "capabilities": self.capabilities,
            "channels": self.channels.iter().map(|c| json!({ "id": c.id, "topic": c.topic, "encoding": c.encoding, "schema_name": c.schema_name, "schema_encoding": c.schema_encoding })).collect::<Vec<_>>(),
            "received": self.received(),
            "gaps": self.gaps(),
            "messages_per_s": self.rate(),
            "time_messages": self.time_messages,
            "last_time_s": self.last_time_ns.map(|t| t as f64 / 1e9),
            "undecodable": self.undecodable,
            "wall_s": self.wall_s,
            "active_s": self.active_s,
            "closed_by_server": self.closed_by_server,
            "topics": topics,
        })
    }
}

/// The `seq` of a lagnet CDR message (u64 right after the 4-byte header).
fn cdr_seq(data: &[u8]) -> Option<u64> {
    data.get(4..12)
        .map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")))
}

/// Connect to `url` (`ws://host:port`), subscribe to every channel as it
/// is advertised, and listen as `opt` says.
pub fn probe(url: &str, opt: &ProbeOptions) -> Result<ProbeReport, String> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| e.to_string())?;
    rt.block_on(probe_async(url, opt))
}

async fn probe_async(url: &str, opt: &ProbeOptions) -> Result<ProbeReport, String> {
    let give_up = Instant::now() + Duration::from_secs_f64(opt.connect_timeout.max(0.0));
    let mut ws = loop {
        let mut req = url
            .into_client_request()
            .map_err(|e| format!("{url}: {e}"))?;
        req.headers_mut().insert(
            "Sec-WebSocket-Protocol",
            crate::SUBPROTOCOL.parse().expect("header value"),
        );
        match tokio_tungstenite::connect_async(req).await {
            Ok((ws, _)) => break ws,
            Err(e) if Instant::now() >= give_up => {
                return Err(format!("{url}: cannot connect: {e}"))
            }
            Err(_) => tokio::time::sleep(Duration::from_millis(50)).await,
        }
    };
    let t0 = Instant::now();
    let end = t0 + Duration::from_secs_f64(opt.seconds.max(0.0));
    let mut rep = ProbeReport::default();
    // subscription id -> channel index
    let mut subs: HashMap<u32, usize> = HashMap::new();
    let mut first: Option<Instant> = None;
    let mut last: Option<Instant> = None;
    loop {
        let now = Instant::now();
        let mut until = end;
        if let (Some(q), Some(l)) = (opt.until_quiet, last) {
            until = until.min(l + Duration::from_secs_f64(q));
        }
        if now >= until {
            break;
        }
        let msg = match tokio::time::timeout(until - now, ws.next()).await {
            Err(_) => break,
            Ok(None) | Ok(Some(Err(_))) => {
                rep.closed_by_server = true;
                break;
            }
            Ok(Some(Ok(m))) => m,
        };
        match msg {
            Message::Text(t) => {
                let v: Value = match serde_json::from_str(t.as_str()) {
                    Ok(v) => v,
                    Err(_) => {
                        rep.undecodable += 1;
                        continue;
                    }
                };
                match v["op"].as_str() {
                    Some("serverInfo") => {
                        rep.server_name = v["name"].as_str().unwrap_or_default().to_string();
                        rep.capabilities = v["capabilities"]
                            .as_array()
                            .map(|a| {
                                a.iter()
                                    .filter_map(|c| c.as_str().map(String::from))
                                    .collect()
                            })
                            .unwrap_or_default();
                    }
                    Some("advertise") => {
                        let mut new = Vec::new();
                        for c in v["channels"].as_array().into_iter().flatten() {
                            let s = |k: &str| c[k].as_str().unwrap_or_default().to_string();
                            let Some(id) = c["id"].as_u64() else {
                                rep.undecodable += 1;
                                continue;
                            };
                            let metadata = c["metadata"]
                                .as_object()
                                .map(|m| {
                                    m.iter()
                                        .map(|(k, v)| {
                                            (k.clone(), v.as_str().unwrap_or_default().to_string())
                                        })
                                        .collect()
                                })
                                .unwrap_or_default();
                            let sub = (rep.channels.len() + 1) as u32;
                            subs.insert(sub, rep.channels.len());
                            rep.channels.push(Advertised {
                                id,
                                topic: s("topic"),
                                encoding: s("encoding"),
                                schema_name: s("schemaName"),
                                schema_encoding: s("schemaEncoding"),
                                schema: s("schema"),
                                metadata,
                            });
                            new.push(json!({ "id": sub, "channelId": id }));
                        }
                        if !new.is_empty() {
                            let m = json!({ "op": "subscribe", "subscriptions": new }).to_string();
                            ws.send(Message::Text(m.into()))
                                .await
                                .map_err(|e| format!("{url}: subscribe: {e}"))?;
                        }
                    }
                    _ => {}
                }
            }
            Message::Binary(b) => match b.first() {
                Some(1) if b.len() >= 13 => {
                    let sub = u32::from_le_bytes(b[1..5].try_into().expect("4 bytes"));
                    let log_time = u64::from_le_bytes(b[5..13].try_into().expect("8 bytes"));
                    let data = &b[13..];
                    let Some(ch) = subs.get(&sub).map(|&i| &rep.channels[i]) else {
                        rep.undecodable += 1;
                        continue;
                    };
                    let Some(seq) = cdr_seq(data) else {
                        rep.undecodable += 1;
                        continue;
                    };
                    let now = Instant::now();
                    first.get_or_insert(now);
                    last = Some(now);
                    let t = rep.topics.entry(ch.topic.clone()).or_default();
                    t.received += 1;
                    t.bytes += data.len() as u64;
                    if let Some(prev) = t.last_seq {
                        t.gaps += seq.saturating_sub(prev + 1);
                    }
                    t.first_seq.get_or_insert(seq);
                    t.last_seq = Some(seq);
                    t.first_log_time.get_or_insert(log_time);
                    t.last_log_time = Some(log_time);
                    if t.kept.len() < opt.keep {
                        let kind = ch.metadata.get("lagnet.kind").cloned().unwrap_or_default();
                        match cdr_to_json(&ch.schema, &kind, data) {
                            Ok(v) => t.kept.push((log_time, v)),
                            Err(_) => rep.undecodable += 1,
                        }
                    }
                }
                Some(2) if b.len() >= 9 => {
                    rep.time_messages += 1;
                    rep.last_time_ns =
                        Some(u64::from_le_bytes(b[1..9].try_into().expect("8 bytes")));
                }
                _ => rep.undecodable += 1,
            },
            Message::Close(_) => {
                rep.closed_by_server = true;
                break;
            }
            _ => {}
        }
    }
    let _ = ws.close(None).await;
    rep.wall_s = t0.elapsed().as_secs_f64();
    if let (Some(f), Some(l)) = (first, last) {
        rep.active_s = (l - f).as_secs_f64();
    }
    Ok(rep)
}
