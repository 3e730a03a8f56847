//! The channel node's logic: one impaired route per (from, to) key pair.
//!
//! Per message, in this order and from the route's own seeded RNG: loss;
//! payload impairments (quantization, then noise); nominal delay at the
//! sample time plus jitter (clamped at 0); the ordering policy; duplication.
//! Deliveries happen at due times, or, with sample-and-hold, at the instants
//! k/f_s with the latest sample that has arrived by then.

use super::{from_json, CheckCtx, Kind, KindEntry, KindSpec, ParseCtx};
use crate::config::{ConfigError, Reader};
use crate::graph::{producers, published_list, valid_key, Graph, NodeSpec};
use crate::msg::{Body, Envelope, Field, FlatBody, Head, Header};
use crate::net::medium::{Frame, Network, Outcome};
use crate::net::route::RouteNet;
use crate::net::schedule::Schedule;
use crate::net::{parse_impairments, Impairments, NetRecord, Order, PacketRecord, RouteRng};
use energy::{wave_power, Energy};
use std::collections::BTreeSet;

pub mod energy;
mod slab;
use crate::node::{Emit, LoopTiming, NodeLogic};
use crate::sim::queue::InOrderQueue;
use serde::{Deserialize, Serialize};
use serde_json::json;
use slab::{Slab, Slot};
use std::any::Any;
use std::cmp::{Ordering, Reverse};
use std::collections::VecDeque;

/// A due time ordered by `total_cmp`, then its route (so that routes due
/// at one instant are served in route order, as they always were).
#[derive(Debug, Clone, Copy, PartialEq)]
struct DueAt(f64, usize);
impl Eq for DueAt {}
impl PartialOrd for DueAt {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for DueAt {
    fn cmp(&self, o: &Self) -> Ordering {
        self.0.total_cmp(&o.0).then(self.1.cmp(&o.1))
    }
}

pub static ENTRY: KindEntry = KindEntry {
    name: "channel",
    kind: "channel",
    select: None,
    binary: "channel-node",
    periodic: false,
    parse,
    from_json: from_json::<ChannelSpec>,
    doc: "the network: impaired routes from key to key (docs/channel.md)",
};

/// A channel's route is a route of the graph (`lagnet_graph::graph::Route`).
pub type RouteSpec = crate::graph::Route;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChannelSpec {
    pub routes: Vec<RouteSpec>,
    /// `wake = "arrival"`: woken by every arrival even when its routes'
    /// delays would let it batch (see `crate::node::polls_inputs`); the
    /// default `"auto"` batches whenever that changes nothing.
    #[serde(default)]
    pub wake_on_arrival: bool,
    /// `split = K`: the routes run in K channel processes instead of one
    /// ([`split_channel`], after validation); 1 here once split.
    #[serde(default = "one")]
    pub split: usize,
    /// A part of a split channel: which channel, and the routes' indices
    /// in it, so that every route draws from the RNG it would have drawn
    /// from unsplit (a split changes no result).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub part_of: Option<PartOf>,
    /// Keys the channel reads for the positions of a wireless network's
    /// stations (`track`), beside its routes' keys.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub tracks: Vec<TrackSpec>,
    /// The networks it carries with `trace = true`, in the order their
    /// activity ports follow its other outputs.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub traced: Vec<String>,
}

/// A station of a wireless network whose position follows a key.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrackSpec {
    pub network: String,
    pub station: String,
    pub key: String,
    pub x: (String, usize),
    pub y: (String, usize),
}

/// What a part of a split channel was ([`ChannelSpec::part_of`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PartOf {
    pub channel: String,
    /// The index in the whole channel of each of this part's routes.
    pub routes: Vec<usize>,
}

fn one() -> usize {
    1
}

/// The most processes one channel may be split into.
pub const MAX_SPLIT: usize = 64;

fn parse(r: &Reader, cx: &ParseCtx) -> Result<Kind, ConfigError> {
    let mut routes = Vec::new();
    for s in r.tables("routes")? {
        let from = s.str("from")?;
        if !valid_key(&from) {
            return Err(s.error("from", "a key like node/signal"));
        }
        let to = s.opt_str("to")?.unwrap_or_else(|| format!("{from}/rx"));
        if !valid_key(&to) {
            return Err(s.error("to", "a key like node/signal/rx"));
        }
        let imp = parse_impairments(&s, cx.read)?;
        let net = parse_route_net(&s, cx)?;
        s.finish()?;
        routes.push(RouteSpec { from, to, imp, net });
    }
    if routes.is_empty() {
        return Err(r.error(
            "routes",
            "missing (expected [[nodes.<name>.routes]] with `from` and `delay`)",
        ));
    }
    let wake_on_arrival = match r.opt_str("wake")?.as_deref() {
        None | Some("auto") => false,
        Some("arrival") => true,
        Some(_) => {
            return Err(r.error(
                "wake",
                "\"auto\" (batch deliveries when every route's delay allows) or \"arrival\"",
            ))
        }
    };
    let split = match r.opt_u64("split")? {
        None => 1,
        Some(k) if (1..=MAX_SPLIT as u64).contains(&k) => k as usize,
        Some(k) => {
            return Err(r.error(
                "split",
                format!("{k}: a channel runs in 1 to {MAX_SPLIT} processes"),
            ))
        }
    };
    if split > 1 && routes.iter().any(|r| r.net.is_some()) {
        return Err(r.error(
            "split",
            "a channel whose routes cross a shared network runs in one process (the network is one model)",
        ));
    }
    // a wireless network's senders follow their `track` key (a node
    // publishes its keys under its own name)
    let mut tracks: Vec<TrackSpec> = Vec::new();
    for route in &routes {
        let Some(net) = &route.net else { continue };
        let Some(track) = cx.networks[&net.network]
            .radio()
            .and_then(|r| r.track.as_ref())
        else {
            continue;
        };
        let station = match &net.from_station {
            Some(s) => s.clone(),
            None => route.from.split('/').next().unwrap_or_default().to_string(),
        };
        if !tracks
            .iter()
            .any(|t| t.network == net.network && t.station == station)
        {
            tracks.push(TrackSpec {
                network: net.network.clone(),
                key: track.key_of(&station),
                station,
                x: track.x.clone(),
                y: track.y.clone(),
            });
        }
    }
    let mut traced: Vec<String> = Vec::new();
    for net in routes.iter().filter_map(|r| r.net.as_ref()) {
        if cx.networks[&net.network].trace.is_some() && !traced.contains(&net.network) {
            traced.push(net.network.clone());
        }
    }
    let ch = ChannelSpec {
        routes,
        wake_on_arrival,
        split,
        part_of: None,
        tracks,
        traced,
    };
    let keys = ch.sources().len();
    if split > keys {
        return Err(r.error(
            "split",
            format!("{split} processes, but the routes read {keys} key{}: at most {keys} (the routes of one key stay in one process, which reads the key once)", if keys == 1 { "" } else { "s" }),
        ));
    }
    Ok(Kind::new(ch))
}

/// A route's `network`, `bits` and `priority` (graph::networks).
fn parse_route_net(s: &Reader, cx: &ParseCtx) -> Result<Option<RouteNet>, ConfigError> {
    let Some(network) = s.opt_str("network")? else {
        for k in ["bits", "priority", "station", "to_station"] {
            if s.has(k) {
                return Err(s.error(
                    k,
                    "only a route that crosses a network (network = \"...\") has it",
                ));
            }
        }
        return Ok(None);
    };
    if !cx.networks.contains_key(&network) {
        let known: Vec<&str> = cx.networks.keys().map(String::as_str).collect();
        return Err(s.error(
            "network",
            format!(
                "no network \"{network}\" (declared in [networks]: {})",
                if known.is_empty() {
                    "none".to_string()
                } else {
                    known.join(", ")
                }
            ),
        ));
    }
    let bits = match s.opt_u64("bits")? {
        None => None,
        Some(b) if (1..=u32::MAX as u64).contains(&b) => Some(b as u32),
        Some(b) => return Err(s.error("bits", format!("{b}: a frame of 1 to {} bits", u32::MAX))),
    };
    let priority = match s.opt_u64("priority")? {
        None => 0,
        Some(p) if p <= u32::MAX as u64 => p as u32,
        Some(p) => return Err(s.error("priority", format!("{p}: at most {}", u32::MAX))),
    };
    let station = |k: &str| -> Result<Option<String>, ConfigError> {
        match s.opt_str(k)? {
            Some(v) if !crate::graph::valid_name(&v) => Err(s.error(
                k,
                format!("\"{v}\": a station's name (lowercase letters, digits, '_' or '-')"),
            )),
            v => Ok(v),
        }
    };
    Ok(Some(RouteNet {
        network,
        bits,
        priority,
        from_station: station("station")?,
        to_station: station("to_station")?,
    }))
}

impl ChannelSpec {
    /// The distinct keys the routes read, in order of first appearance:
    /// the channel subscribes once per key (input `from<k>`) and fans each
    /// message out to every route from that key (N agents sensing one agent
    /// through N - 1 routes are one subscription, not N - 1).
    pub fn sources(&self) -> Vec<String> {
        // (a set beside the list: a scan of the list per route was
        // quadratic in the routes)
        let mut seen: std::collections::HashSet<&str> = std::collections::HashSet::new();
        let mut v: Vec<String> = Vec::new();
        for r in &self.routes {
            if seen.insert(&r.from) {
                v.push(r.from.clone());
            }
        }
        // then the keys only a wireless network's positions read
        for t in &self.tracks {
            if seen.insert(&t.key) {
                v.push(t.key.clone());
            }
        }
        v
    }
    /// The input port of route `i` (`from<k>`).
    pub fn input_port_of_route(&self, i: usize) -> String {
        let k = self
            .sources()
            .iter()
            .position(|s| *s == self.routes[i].from)
            .expect("a route reads one of the sources");
        format!("from{k}")
    }
}

/// A channel with `split = K > 1` as K channels `<name>-1` ..
/// `<name>-K`, each with the routes of some of its source keys (all the
/// routes of one key in one part, which reads the key once; keys given
/// to parts in order, each to the part with the fewest routes so far),
/// in the channel's place in the graph and with everything else of its
/// node (host, process, policies). Each part keeps its routes' RNG
/// streams ([`PartOf`]): a split graph gives the results of the unsplit
/// one. The graph runs it after validation (its errors point into the
/// graph file); `Err` names a part whose name another node has.
fn split_channel(
    c: &ChannelSpec,
    n: &NodeSpec,
    taken: &BTreeSet<String>,
) -> Result<Vec<NodeSpec>, String> {
    let mut out = Vec::with_capacity(c.split);
    {
        let k = c.split;
        let whole = c.sources();
        let mut parts: Vec<Vec<usize>> = vec![Vec::new(); k];
        for key in &whole {
            let of_key: Vec<usize> = (0..c.routes.len())
                .filter(|&i| c.routes[i].from == *key)
                .collect();
            let least = (0..k).min_by_key(|&j| (parts[j].len(), j)).expect("k >= 2");
            parts[least].extend(of_key);
        }
        for (j, mut idx) in parts.into_iter().enumerate() {
            idx.sort_unstable();
            let name = format!("{}-{}", n.name, j + 1);
            if taken.contains(&name) {
                return Err(format!(
                    "split = {k} names its parts {}-1 .. {}-{k}, but {name} is another node's name",
                    n.name, n.name
                ));
            }
            out.push(part_node(c, n, &idx, name));
        }
    }
    Ok(out)
}

/// Node `n` (channel `c`) as the part `name` that carries routes `idx`
/// (ascending) of it, with the rest of its node (host, process,
/// policies) and its deadlines renumbered to the part's inputs. The part
/// keeps its routes' RNG streams ([`PartOf`]; a part of a part is a part
/// of the first channel). Networks stay with the whole channel.
fn part_node(c: &ChannelSpec, n: &NodeSpec, idx: &[usize], name: String) -> NodeSpec {
    let part = ChannelSpec {
        routes: idx.iter().map(|&i| c.routes[i].clone()).collect(),
        wake_on_arrival: c.wake_on_arrival,
        split: 1,
        part_of: Some(match &c.part_of {
            Some(p) => PartOf {
                channel: p.channel.clone(),
                routes: idx.iter().map(|&i| p.routes[i]).collect(),
            },
            None => PartOf {
                channel: n.name.clone(),
                routes: idx.to_vec(),
            },
        }),
        tracks: vec![],
        traced: vec![],
    };
    // a deadline names an input `from<k>`: renumbered in the part
    let (whole, mine) = (c.sources(), part.sources());
    let deadlines = n
        .deadlines
        .iter()
        .filter_map(|(port, d)| {
            let k: usize = port.strip_prefix("from")?.parse().ok()?;
            let at = mine.iter().position(|m| *m == whole[k])?;
            Some((format!("from{at}"), *d))
        })
        .collect();
    NodeSpec {
        name,
        kind: Kind::new(part),
        deadlines,
        ..n.clone()
    }
}

/// The message type of a traced network's activity: `at` the instant of
/// a change, `station` each station's level from then on (0 idle, 1
/// sending, 2 colliding; in the order of the network's stations, sorted
/// by name). Two messages per change, the levels before and after, so
/// that a figure draws steps.
pub const ACTIVITY_KIND: &str = "network_activity";

/// The output port of network `n`'s activity.
fn activity_port(n: &str) -> String {
    format!("activity_{n}")
}

impl KindSpec for ChannelSpec {
    fn entry(&self) -> &'static KindEntry {
        &ENTRY
    }
    fn output_message(&self, port: &str) -> Option<crate::msg::MessageDecl> {
        // a route's output is its origin's message (the graph follows it)
        if self.traced.iter().any(|n| activity_port(n) == port) {
            return Some(crate::msg::MessageDecl {
                kind: ACTIVITY_KIND.into(),
                fields: vec![
                    crate::msg::FieldDecl::vector("at", Some(1)),
                    crate::msg::FieldDecl::vector("station", None),
                ],
            });
        }
        (port == "energy").then(|| crate::msg::MessageDecl::of_body("channel_energy"))?
    }
    fn routes(&self) -> &[RouteSpec] {
        &self.routes
    }
    /// `split = K > 1`: K channels ([`split_channel`]).
    fn parts(
        &self,
        me: &NodeSpec,
        taken: &BTreeSet<String>,
    ) -> Result<Option<Vec<NodeSpec>>, (&'static str, String)> {
        if self.split <= 1 {
            return Ok(None);
        }
        split_channel(self, me, taken)
            .map(Some)
            .map_err(|m| ("split", m))
    }
    /// Parts by routes for a partitioned `sim`, as [`split_channel`]
    /// makes them ([`part_node`]), each keeping its routes' RNG streams.
    /// Not for a channel whose routes share something: a network, or the
    /// one energy port of all its routes.
    fn parts_by_routes(&self, me: &NodeSpec, groups: &[Vec<usize>]) -> Option<Vec<NodeSpec>> {
        let shared = self.routes.iter().any(|r| r.net.is_some() || r.imp.energy)
            || !self.tracks.is_empty()
            || !self.traced.is_empty();
        if shared || groups.iter().flatten().any(|&i| i >= self.routes.len()) {
            return None;
        }
        Some(
            groups
                .iter()
                .map(|idx| part_node(self, me, idx, me.name.clone()))
                .collect(),
        )
    }
    fn describe(&self) -> Vec<String> {
        match &self.part_of {
            None => Vec::new(),
            Some(p) => vec![format!(
                "a part of channel {} (its routes {})",
                p.channel,
                p.routes
                    .iter()
                    .map(|i| i.to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            )],
        }
    }
    /// Route i publishes on its `to` key; with energy accounting, the
    /// stored energy of every route goes out on `<node>/energy`.
    fn outputs(&self, node: &str) -> Vec<(String, String)> {
        let mut v: Vec<(String, String)> = self
            .routes
            .iter()
            .enumerate()
            .map(|(i, r)| (format!("route{i}"), r.to.clone()))
            .collect();
        if self.routes.iter().any(|r| r.imp.energy) {
            v.push(("energy".into(), format!("{node}/energy")));
        }
        for n in &self.traced {
            v.push((activity_port(n), format!("{node}/{n}/activity")));
        }
        v
    }
    /// A message is due no earlier than its route's smallest delay after
    /// it was sent, and nothing a route emits depends on it before then.
    /// Routes with jitter (which may make a delay shorter than its base)
    /// or a sample-and-hold (whose output at a hold instant depends on what
    /// arrived just before it) need every arrival at once.
    fn arrival_slack(&self, _me: &NodeSpec) -> f64 {
        if self.wake_on_arrival {
            return 0.0;
        }
        self.routes
            .iter()
            .map(|r| {
                if r.imp.jitter.is_some() || r.imp.hold_rate.is_some() || r.net.is_some() {
                    0.0
                } else {
                    r.imp.delay.min_delay()
                }
            })
            .fold(f64::INFINITY, f64::min)
    }
    /// One input `from<k>` per distinct key the routes read.
    fn input_keys(&self, _node: &NodeSpec) -> Vec<(String, String)> {
        self.sources()
            .into_iter()
            .enumerate()
            .map(|(k, key)| (format!("from{k}"), key))
            .collect()
    }
    /// Every route reads a key some node publishes.
    fn check(&self, _me: &NodeSpec, cx: &CheckCtx) -> Result<(), ConfigError> {
        let producers = producers(cx.nodes);
        for (r, rr) in self.routes.iter().zip(cx.table.tables("routes")?) {
            if !producers.contains_key(&r.from) {
                return Err(rr.error(
                    "from",
                    format!(
                        "no node publishes key {} (published: {})",
                        r.from,
                        published_list(&producers)
                    ),
                ));
            }
        }
        Ok(())
    }
    fn build(&self, me: &NodeSpec, g: &Graph) -> Result<Box<dyn NodeLogic>, String> {
        Ok(Box::new(ChannelLogic::with_networks(self, g, &me.name)?))
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
}

/// From how many messages in flight (all routes of a channel together) a
/// decoded message waits flat ([`Packet::Flat`]). Below it the queues stay
/// in the cache and flattening (an allocation and a copy each way) is pure
/// cost, about 90 ns of CPU a message at 8 agents. 4096 messages are some
/// 2 MB as envelopes, twice the L2 of a core here (1 MB). Which form a message
/// waits in changes no result.
const FLAT_FROM: usize = 4096;

/// A message a route holds: decoded (in `sim`, and on routes whose
/// impairments or energy accounting read the body), or as the bytes it
/// arrived in (a channel process's routes that only schedule: see
/// [`ChannelLogic::takes_bytes`]), with what scheduling needs of its header.
///
/// With more than [`FLAT_FROM`] messages in flight a decoded message waits
/// flat ([`Packet::Flat`]): its header and its body's numbers in one
/// block. Routes hold many messages for long (the dissertation's delays
/// are 0.2-0.8 s, so at 200 Hz a route holds up to 160), and an
/// envelope's fields are allocations of their own: at 1024 agents the
/// 200 000 messages in flight made every delivery miss the cache once per
/// field (`sim` stepped 2.2x slower per message than at 8 agents, 1.5x
/// with the delays shortened to 5-10 ms, same message count). A flat
/// message is made whole again when it is delivered, equal value for
/// value.
#[derive(Debug, Clone)]
enum Packet {
    /// Decoded, as it arrived (fewer than [`FLAT_FROM`] in flight, or a
    /// body with no flat form: [`Body::Fields`]).
    Env(Box<Envelope>),
    /// Flat, a block of its own (a route whose messages change shape, or
    /// one that crosses a shared network or samples and holds).
    Flat { head: Box<Head>, body: FlatBody },
    /// Flat, in a row of its route's [`Slab`] (most messages in flight).
    Slot(Slot),
    /// (boxed: a queue entry stays a few words, see [`Queued`])
    Bytes(Box<Raw>),
}

/// A message taken as bytes, with what scheduling needs of its header.
#[derive(Debug, Clone)]
struct Raw {
    bytes: Vec<u8>,
    body_at: usize,
    seq: u64,
    stamp: f64,
    due: f64,
    hops: u8,
}

impl Packet {
    fn seq(&self) -> u64 {
        match self {
            Packet::Env(e) => e.seq,
            Packet::Flat { head, .. } => head.seq,
            Packet::Slot(s) => s.seq,
            Packet::Bytes(r) => r.seq,
        }
    }
    fn stamp(&self) -> f64 {
        match self {
            Packet::Env(e) => e.stamp,
            Packet::Flat { head, .. } => head.stamp,
            Packet::Slot(s) => s.stamp,
            Packet::Bytes(r) => r.stamp,
        }
    }
    fn due(&self) -> f64 {
        match self {
            Packet::Env(e) => e.due,
            Packet::Flat { head, .. } => head.due,
            Packet::Slot(s) => s.due,
            Packet::Bytes(r) => r.due,
        }
    }
    /// Scheduled for `due`, one more hop.
    fn forwarded(&mut self, at: f64) {
        let (due, hops) = match self {
            Packet::Env(e) => (&mut e.due, &mut e.hops),
            Packet::Flat { head, .. } => (&mut head.due, &mut head.hops),
            Packet::Slot(s) => (&mut s.due, &mut s.hops),
            Packet::Bytes(r) => (&mut r.due, &mut r.hops),
        };
        *due = at;
        *hops = hops.saturating_add(1);
    }
    fn set_due(&mut self, at: f64) {
        match self {
            Packet::Env(e) => e.due = at,
            Packet::Flat { head, .. } => head.due = at,
            Packet::Slot(s) => s.due = at,
            Packet::Bytes(r) => r.due = at,
        }
    }
    /// A decoded message as it waits in a queue: in a row of `slab` if
    /// given one and the message has its shape, else flat in a block of
    /// its own if its body has a flat form, else as it is.
    fn waiting(e: Envelope, slab: Option<&mut Slab>) -> Packet {
        let Some(slab) = slab else {
            return Packet::flat(e);
        };
        match slab.put(e) {
            Ok(slot) => Packet::Slot(slot),
            Err(e) => Packet::flat(e),
        }
    }
    fn flat(e: Envelope) -> Packet {
        match FlatBody::of(&e.body) {
            Some(body) => Packet::Flat {
                head: Box::new(e.split().0),
                body,
            },
            None => Packet::Env(Box::new(e)),
        }
    }
    /// What goes out on `port`: a flat message made whole again (from
    /// `slab`, its route's, if it waited there), bytes with their header
    /// rewritten.
    fn emit(self, port: usize, slab: &mut Slab) -> Emit {
        match self {
            Packet::Env(env) => Emit::Forward { port, env: *env },
            Packet::Flat { head, body } => Emit::Forward {
                port,
                env: (*head).with(body.body()),
            },
            Packet::Slot(s) => Emit::Forward {
                port,
                env: slab.take(&s),
            },
            Packet::Bytes(raw) => {
                let Raw {
                    mut bytes,
                    body_at,
                    due,
                    hops,
                    ..
                } = *raw;
                Envelope::patch(&mut bytes, body_at, due, hops);
                Emit::Bytes { port, bytes, due }
            }
        }
    }
}

/// A message as it reaches a route: decoded, its route's payload
/// impairments still to apply, or bytes (in the form it waits in).
#[derive(Debug, Clone)]
enum Arrival {
    Env(Envelope),
    Bytes(Box<Raw>),
}

impl Arrival {
    fn seq(&self) -> u64 {
        match self {
            Arrival::Env(e) => e.seq,
            Arrival::Bytes(r) => r.seq,
        }
    }
    fn stamp(&self) -> f64 {
        match self {
            Arrival::Env(e) => e.stamp,
            Arrival::Bytes(r) => r.stamp,
        }
    }
    fn wave_power(&self) -> Option<f64> {
        match self {
            Arrival::Env(e) => wave_power(&e.body),
            // energy accounting reads decoded messages only
            Arrival::Bytes(_) => None,
        }
    }
}

#[derive(Debug, Clone)]
struct Queued {
    pkt: Packet,
    dup: bool,
    /// Its passage through the route's shared network (boxed: most
    /// routes cross none, and a queue entry stays a few words).
    net: Option<Box<NetRecord>>,
}

/// How a route crosses a shared network: which of the channel's
/// networks, its sender's and reader's stations there, its frames.
#[derive(Debug, Clone, Copy)]
struct OnNet {
    net: usize,
    station: usize,
    to: usize,
    bits: Option<u32>,
    priority: u32,
}

/// One shared network the channel emulates.
struct NetState {
    name: String,
    net: Network,
    guard: f64,
    background: u64,
    /// `trace`: the output port of its activity, the window, and the
    /// sweep that turns the medium's trace into changes.
    trace: Option<(usize, (f64, f64), Schedule)>,
}

/// A message inside a network: what its route does to it once it is out.
#[derive(Debug)]
struct InNet {
    route: usize,
    pkt: Packet,
    /// The route's own delay (and jitter), added to the network's.
    extra: f64,
    dup: bool,
    net: usize,
    /// The earliest it can come out: entered, plus its transmit time.
    bound: f64,
}

#[derive(Debug, Clone)]
struct Route {
    from: String,
    to: String,
    imp: Impairments,
    rng: RouteRng,
    queue: VecDeque<Queued>,
    /// The rows of the messages in `queue` that wait in one ([`Packet::Slot`]).
    slab: Slab,
    last_due: f64,
    hold_k: u64,
    held: Option<Packet>,
    /// The held sample's passage through its network.
    held_net: Option<NetRecord>,
    max_seq: Option<u64>,
    energy: Option<Energy>,
    net: Option<OnNet>,
    // statistics
    n_in: u64,
    n_out: u64,
    dropped: u64,
    duplicated: u64,
    reordered: u64,
    clamped: u64,
    in_flight_at_end: u64,
    realized: MeanStd,
    nominal: MeanStd,
}

impl Route {
    fn hold_time(&self, k: u64) -> Option<f64> {
        self.imp.hold_rate.map(|f| k as f64 / f)
    }

    fn next_due(&self) -> Option<f64> {
        if self.imp.hold_rate.is_some() {
            if self.held.is_some() || !self.queue.is_empty() {
                return self.hold_time(self.hold_k);
            }
            return None;
        }
        self.queue.front().map(|q| q.pkt.due())
    }

    /// Queue in due order (ties in arrival order: after every message
    /// due no later). A message is due no earlier than the ones before it
    /// on most routes: the search starts from the back.
    fn insert(&mut self, pkt: Packet, dup: bool, net: Option<NetRecord>) {
        let net = net.map(Box::new);
        let due = pkt.due();
        let pos = if self.queue.back().is_none_or(|q| q.pkt.due() <= due) {
            self.queue.len()
        } else {
            self.queue.partition_point(|q| q.pkt.due() <= due)
        };
        self.queue.insert(pos, Queued { pkt, dup, net });
    }

    /// A copy of `pkt` (a duplicate): a row of its own if it waits in one.
    fn copy(&mut self, pkt: &Packet) -> Packet {
        match pkt {
            Packet::Slot(s) => Packet::Slot(self.slab.copy(s)),
            p => p.clone(),
        }
    }

    /// `pkt` in a block of its own (out of the slab if it was in it).
    fn own(&mut self, pkt: Packet) -> Packet {
        match pkt {
            Packet::Slot(s) => Packet::flat(self.slab.take(&s)),
            p => p,
        }
    }

    /// Does this route keep its messages in its slab? Not when it samples
    /// and holds (a held message is delivered again and again) or crosses
    /// a shared network (a frame lost there never reaches the queue).
    fn slabs(&self) -> bool {
        self.imp.hold_rate.is_none() && self.net.is_none()
    }
}

/// A hint to bring the `len` bytes at `p` into the caches (x86-64; a
/// no-op elsewhere). Prefetching reads nothing and cannot fault.
fn prefetch(p: *const u8, len: usize) {
    #[cfg(target_arch = "x86_64")]
    for off in (0..len).step_by(64) {
        // SAFETY: a prefetch is a hint that never dereferences or faults,
        // whatever the address (`wrapping_add` keeps it a valid pointer
        // value).
        unsafe {
            std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(
                p.wrapping_add(off).cast(),
            )
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (p, len);
}

pub struct ChannelLogic {
    routes: Vec<Route>,
    /// Per input (distinct source key): the routes it feeds.
    fan_out: Vec<Vec<usize>>,
    /// Per route: the input that feeds it (its place in `fan_out`).
    fed_by: Vec<usize>,
    /// Per input: may it be taken as bytes ([`NodeLogic::takes_bytes`])?
    bytes_ok: Vec<bool>,
    records: Vec<PacketRecord>,
    has_energy: bool,
    /// Each route's next due time, earliest first; an entry is current
    /// only while it equals `scheduled[route]` (older ones are skipped).
    /// With 2N routes for N agents, scanning every route per event made
    /// `sim` quadratic in N (62 % of a 1024-agent run).
    heap: InOrderQueue<Reverse<DueAt>>,
    scheduled: Vec<Option<f64>>,
    next: Option<f64>,
    /// Messages in the routes' queues, all routes together.
    queued: usize,
    /// The shared networks its routes cross, and the messages inside them
    /// (by the frame's tag; freed slots reused).
    nets: Vec<NetState>,
    in_net: Vec<Option<InNet>>,
    free: Vec<usize>,
    outcomes: Vec<Outcome>,
    scratch: Vec<u8>,
    /// Per input: the wireless stations whose position it carries
    /// (network, station, x field, y field).
    tracked: Vec<Vec<(usize, usize, (String, usize), (String, usize))>>,
}

fn apply_payload(imp: &Impairments, rng: &mut RouteRng, body: &mut Body) {
    if let Some(q) = &imp.quantize {
        for f in &q.fields {
            if let Some(v) = body.field_mut(f) {
                v.iter_mut()
                    .for_each(|x| *x = (*x / q.step).round() * q.step);
            }
        }
    }
    if let Some(n) = &imp.noise {
        for f in &n.fields {
            if let Some(v) = body.field_mut(f) {
                let d = rng.in_ball(v.len(), n.radius);
                v.iter_mut().zip(d).for_each(|(x, e)| *x += e);
            }
        }
    }
}

impl ChannelLogic {
    pub fn new(c: &ChannelSpec, seed: u64, name: &str) -> Self {
        let routes: Vec<Route> = c
            .routes
            .iter()
            .enumerate()
            .map(|(i, r)| Route {
                from: r.from.clone(),
                to: r.to.clone(),
                imp: r.imp.clone(),
                rng: match &c.part_of {
                    // the stream the route has in the whole channel
                    Some(p) => RouteRng::new(seed, p.routes[i], &p.channel),
                    None => RouteRng::new(seed, i, name),
                },
                queue: VecDeque::new(),
                slab: Slab::default(),
                last_due: f64::NEG_INFINITY,
                hold_k: 0,
                held: None,
                held_net: None,
                max_seq: None,
                energy: r.imp.energy.then(Energy::default),
                net: None,
                n_in: 0,
                n_out: 0,
                dropped: 0,
                duplicated: 0,
                reordered: 0,
                clamped: 0,
                in_flight_at_end: 0,
                realized: MeanStd::default(),
                nominal: MeanStd::default(),
            })
            .collect();
        let has_energy = routes.iter().any(|r| r.energy.is_some());
        let n = routes.len();
        let sources = c.sources();
        let input_of: std::collections::HashMap<&str, usize> = sources
            .iter()
            .enumerate()
            .map(|(k, key)| (key.as_str(), k))
            .collect();
        // per route, the input that feeds it; per input, its routes in order
        let fed_by: Vec<usize> = c.routes.iter().map(|r| input_of[r.from.as_str()]).collect();
        let mut fan_out: Vec<Vec<usize>> = vec![Vec::new(); sources.len()];
        for (i, &k) in fed_by.iter().enumerate() {
            fan_out[k].push(i);
        }
        let bytes_ok = fan_out
            .iter()
            .map(|routes| {
                routes.iter().all(|&i| {
                    let imp = &c.routes[i].imp;
                    imp.quantize.is_none() && imp.noise.is_none() && !imp.energy
                })
            })
            .collect();
        Self {
            routes,
            fan_out,
            fed_by,
            bytes_ok,
            records: Vec::new(),
            has_energy,
            heap: InOrderQueue::new(),
            scheduled: vec![None; n],
            next: None,
            queued: 0,
            nets: Vec::new(),
            in_net: Vec::new(),
            free: Vec::new(),
            outcomes: Vec::new(),
            scratch: Vec::new(),
            tracked: vec![Vec::new(); c.sources().len()],
        }
    }

    /// The channel of graph `g`, with the shared networks its routes
    /// cross (`graph::networks`): each one model, its stations the nodes
    /// at the ends of every route on it.
    pub fn with_networks(c: &ChannelSpec, g: &Graph, name: &str) -> Result<Self, String> {
        let mut me = Self::new(c, g.seed, name);
        let mut names: Vec<&str> = Vec::new();
        for r in &c.routes {
            if let Some(n) = &r.net {
                if !names.contains(&n.network.as_str()) {
                    names.push(&n.network);
                }
            }
        }
        for (k, net_name) in names.iter().enumerate() {
            let decl = g
                .networks
                .get(*net_name)
                .ok_or_else(|| format!("no network {net_name} in the graph"))?;
            let on: Vec<usize> = (0..c.routes.len())
                .filter(|&i| {
                    c.routes[i]
                        .net
                        .as_ref()
                        .is_some_and(|n| n.network == *net_name)
                })
                .collect();
            let ends: Vec<(String, String)> = on
                .iter()
                .map(|&i| crate::graph::network_ends::route_ends(&g.nodes, &c.routes[i]))
                .collect();
            let stations = decl.stations(&ends);
            let spec = decl.spec(&stations, g.seed)?;
            for (&i, (a, b)) in on.iter().zip(&ends) {
                let rn = c.routes[i].net.as_ref().expect("on the network");
                let at = |s: &str| stations.iter().position(|x| x == s).expect("a station");
                me.routes[i].net = Some(OnNet {
                    net: k,
                    station: at(a),
                    to: at(b),
                    bits: rn.bits,
                    priority: rn.priority,
                });
            }
            let sources = c.sources();
            for t in c.tracks.iter().filter(|t| t.network == *net_name) {
                let (Some(st), Some(input)) = (
                    stations.iter().position(|s| *s == t.station),
                    sources.iter().position(|s| *s == t.key),
                ) else {
                    continue;
                };
                me.tracked[input].push((k, st, t.x.clone(), t.y.clone()));
                // its body is read: never as bytes
                me.bytes_ok[input] = false;
            }
            // activity ports follow the routes' and the energy's
            let base = c.routes.len() + usize::from(c.routes.iter().any(|r| r.imp.energy));
            let trace = c
                .traced
                .iter()
                .position(|n| n == net_name)
                .zip(decl.trace)
                .map(|(k, w)| (base + k, w, Schedule::new(stations.len())));
            let mut net = Network::new(spec);
            net.set_trace(trace.is_some());
            me.nets.push(NetState {
                name: net_name.to_string(),
                net,
                guard: decl.guard,
                background: 0,
                trace,
            });
        }
        Ok(me)
    }

    /// The frame size of a message: its encoded bytes, with the run tag
    /// counted as `sim` encodes it (tag 0, one byte), so that `run` and
    /// `sim` give the network frames of one size.
    fn frame_bits(pkt: &Arrival, scratch: &mut Vec<u8>) -> u32 {
        let bytes: &[u8] = match pkt {
            Arrival::Env(e) => {
                e.encode_into(scratch);
                scratch
            }
            Arrival::Bytes(r) => &r.bytes,
        };
        // the run tag's varint: 1, 3 or 5 bytes (bincode's standard
        // encoding), after the 4 magic bytes and the 1-byte version
        let tag_len = match bytes.get(5) {
            Some(251) => 3,
            Some(252) => 5,
            _ => 1,
        };
        ((bytes.len() + 1 - tag_len) * 8) as u32
    }

    /// Decide what every shared network may decide at `now` and queue the
    /// frames that came out on their routes.
    fn drain_networks(&mut self, now: f64) {
        for k in 0..self.nets.len() {
            let mut outs = std::mem::take(&mut self.outcomes);
            outs.clear();
            let guard = self.nets[k].guard;
            self.nets[k].net.advance_lagged(now, guard, &mut outs);
            for o in &outs {
                if o.background {
                    self.nets[k].background += 1;
                    continue;
                }
                let Some(m) = self.in_net.get_mut(o.tag as usize).and_then(Option::take) else {
                    continue;
                };
                self.free.push(o.tag as usize);
                let rec = NetRecord {
                    queued: o.queued(),
                    tx: o.tx,
                    collisions: o.collisions,
                    lost: o.lost,
                };
                let r = &mut self.routes[m.route];
                if o.lost.is_some() {
                    r.dropped += 1;
                    self.records.push(PacketRecord {
                        route: m.route,
                        seq: m.pkt.seq(),
                        stamp: m.pkt.stamp(),
                        due: f64::NAN,
                        delivered: f64::NAN,
                        dropped: true,
                        duplicate: false,
                        reordered: false,
                        net: Some(rec),
                    });
                    continue;
                }
                let stamp = m.pkt.stamp();
                let mut due = o.finish + guard + m.extra;
                if r.imp.order == Order::Fifo {
                    due = due.max(r.last_due);
                    r.last_due = due;
                }
                let mut pkt = m.pkt;
                pkt.forwarded(due);
                r.realized.push(due - stamp);
                if m.dup {
                    let copy = r.copy(&pkt);
                    r.insert(copy, true, Some(rec));
                    self.queued += 1;
                }
                r.insert(pkt, false, Some(rec));
                self.queued += 1;
                self.reschedule(m.route);
            }
            self.outcomes = outs;
        }
    }

    /// Each traced network's activity decided so far: two messages per
    /// change, the levels before and after ([`ACTIVITY_KIND`]).
    fn emit_activity(&mut self, out: &mut Vec<Emit>) {
        for n in &mut self.nets {
            let Some((port, (from, to), sched)) = &mut n.trace else {
                continue;
            };
            sched.push(n.net.take_trace());
            let mut changes = Vec::new();
            let settled = n.net.trace_settled();
            sched.drain(settled, &mut changes);
            let port = *port;
            let (from, to) = (*from, *to);
            if settled > to {
                // the window is over: trace no more
                n.net.set_trace(false);
                n.trace = None;
            }
            for c in changes.into_iter().filter(|c| c.t >= from && c.t <= to) {
                for levels in [c.before, c.after] {
                    out.push(Emit::Body {
                        port,
                        body: Body::Fields {
                            kind: ACTIVITY_KIND.into(),
                            fields: vec![
                                Field {
                                    name: "at".into(),
                                    values: vec![c.t],
                                },
                                Field {
                                    name: "station".into(),
                                    values: levels,
                                },
                            ],
                        },
                    });
                }
            }
        }
    }

    /// When a network may next give out a message: not before the
    /// earliest of its messages has entered and been sent (background
    /// frames alone wake nothing: they are decided with the next message),
    /// nor before its next event, plus its guard.
    fn network_wake(&self) -> Option<f64> {
        (0..self.nets.len())
            .filter_map(|k| {
                let bound = self
                    .in_net
                    .iter()
                    .flatten()
                    .filter(|m| m.net == k)
                    .map(|m| m.bound)
                    .fold(f64::INFINITY, f64::min);
                let n = &self.nets[k];
                let t = bound.max(n.net.next_event()) + n.guard;
                (bound.is_finite() && t.is_finite()).then_some(t)
            })
            .reduce(f64::min)
    }

    /// Route `input` takes one message: loss, payload impairments, delay,
    /// ordering, duplication, in that order, from the route's own RNG.
    fn accept(&mut self, input: usize, pkt: Arrival) {
        let flat = self.queued >= FLAT_FROM;
        let r = &mut self.routes[input];
        r.n_in += 1;
        let stamp = pkt.stamp();
        if let (Some(e), Some(sq)) = (r.energy.as_mut(), pkt.wave_power()) {
            e.add_in(stamp, sq);
        }
        if r.rng.lost(&r.imp.loss) {
            r.dropped += 1;
            self.records.push(PacketRecord {
                route: input,
                seq: pkt.seq(),
                stamp,
                due: f64::NAN,
                delivered: f64::NAN,
                dropped: true,
                duplicate: false,
                reordered: false,
                net: None,
            });
            return;
        }
        // a frame's size, read from the message before anything else is
        // made of it (payload impairments change no size)
        let net_bits = r.net.map(|on| {
            on.bits
                .unwrap_or_else(|| Self::frame_bits(&pkt, &mut self.scratch))
        });
        let mut pkt = match pkt {
            Arrival::Env(mut e) => {
                apply_payload(&r.imp, &mut r.rng, &mut e.body);
                if flat {
                    let slabs = r.slabs();
                    Packet::waiting(e, slabs.then_some(&mut r.slab))
                } else {
                    Packet::Env(Box::new(e))
                }
            }
            Arrival::Bytes(raw) => Packet::Bytes(raw),
        };
        let base = r.rng.base_delay(&r.imp.delay, stamp);
        let jit = r.imp.jitter.map(|j| r.rng.jitter(&j)).unwrap_or(0.0);
        let mut d = base + jit;
        if d < 0.0 {
            r.clamped += 1;
            d = 0.0;
        }
        if let Some(on) = r.net {
            // into the shared network: its route's delay is added when it
            // comes out ([`ChannelLogic::drain_networks`])
            r.nominal.push(base);
            let dup = r.imp.duplicate > 0.0 && r.rng.uniform() < r.imp.duplicate;
            if dup {
                r.duplicated += 1;
            }
            let bits = net_bits.expect("a route on a network has its frame's size");
            let m = InNet {
                route: input,
                pkt,
                extra: d,
                dup,
                net: on.net,
                bound: stamp + self.nets[on.net].net.spec.tx_time(bits),
            };
            let tag = match self.free.pop() {
                Some(t) => {
                    self.in_net[t] = Some(m);
                    t
                }
                None => {
                    self.in_net.push(Some(m));
                    self.in_net.len() - 1
                }
            };
            self.nets[on.net].net.offer(Frame {
                tag: tag as u64,
                station: on.station,
                to: on.to,
                enter: stamp,
                bits,
                priority: on.priority,
            });
            return;
        }
        let mut due = stamp + d;
        if r.imp.order == Order::Fifo {
            due = due.max(r.last_due);
            r.last_due = due;
        }
        pkt.forwarded(due);
        r.nominal.push(base);
        r.realized.push(due - stamp);
        let dup = r.imp.duplicate > 0.0 && r.rng.uniform() < r.imp.duplicate;
        if dup {
            r.duplicated += 1;
            let copy = r.copy(&pkt);
            r.insert(copy, true, None);
            self.queued += 1;
        }
        r.insert(pkt, false, None);
        self.queued += 1;
        self.reschedule(input);
        self.settle();
    }

    /// Hand one message to every route from input `input`, each its own
    /// copy (the last one gets `pkt` itself).
    fn fan_out(&mut self, input: usize, pkt: Arrival) -> Result<(), String> {
        if let (Some(tracks), Arrival::Env(e)) = (self.tracked.get(input), &pkt) {
            for (net, station, x, y) in tracks {
                let fields = e.body.fields();
                let at = |f: &(String, usize)| {
                    fields
                        .iter()
                        .find(|(n, _)| *n == f.0)
                        .and_then(|(_, v)| v.get(f.1))
                        .copied()
                };
                if let (Some(px), Some(py)) = (at(x), at(y)) {
                    self.nets[*net]
                        .net
                        .set_position(*station, e.stamp, [px, py]);
                }
            }
        }
        let n = self
            .fan_out
            .get(input)
            .map(Vec::len)
            .ok_or_else(|| format!("no input {input}"))?;
        let mut pkt = Some(pkt);
        for k in 0..n {
            let i = self.fan_out[input][k];
            let p = if k + 1 == n {
                pkt.take().expect("moved once, at the last route")
            } else {
                pkt.clone().expect("kept until the last route")
            };
            self.accept(i, p);
        }
        Ok(())
    }

    /// Route `i` changed: put its next due time in the heap.
    fn reschedule(&mut self, i: usize) {
        let d = self.routes[i].next_due();
        if d != self.scheduled[i] {
            self.scheduled[i] = d;
            if let Some(d) = d {
                self.heap.push(Reverse(DueAt(d, i)));
            }
        }
    }

    /// Drop stale heap entries and cache the earliest due time.
    fn settle(&mut self) {
        while let Some(Reverse(DueAt(d, i))) = self.heap.peek().copied() {
            if self.scheduled[i] == Some(d) {
                break;
            }
            self.heap.pop();
        }
        self.next = self.heap.peek().map(|Reverse(DueAt(d, _))| *d);
    }

    /// Ask the processor to bring in what the next delivery reads: its
    /// route, the route's first queued message and that message's body.
    /// With N agents some 400 N messages a second wait 0.2-0.8 s, far
    /// more than the caches hold (64 MB at N = 1024), so each delivery
    /// reads a message from memory; the events stepped before the next
    /// delivery (other nodes' ticks) give the fetch time to arrive. A
    /// hint only: nothing is read here, and no result depends on it.
    fn prefetch_next(&self) {
        let Some(Reverse(DueAt(_, i))) = self.heap.peek() else {
            return;
        };
        let Some(r) = self.routes.get(*i) else {
            return;
        };
        prefetch(std::ptr::from_ref(r).cast(), std::mem::size_of::<Route>());
        let Some(q) = r.queue.front() else {
            return;
        };
        prefetch(std::ptr::from_ref(q).cast(), std::mem::size_of::<Queued>());
        match &q.pkt {
            Packet::Env(e) => prefetch(
                std::ptr::from_ref::<Envelope>(e).cast(),
                std::mem::size_of::<Envelope>(),
            ),
            Packet::Flat { body, .. } => {
                let v = body.values();
                prefetch(v.as_ptr().cast(), std::mem::size_of_val(v));
            }
            Packet::Slot(s) => {
                let v = r.slab.values(s);
                prefetch(v.as_ptr().cast(), std::mem::size_of_val(v));
            }
            Packet::Bytes(raw) => prefetch(raw.bytes.as_ptr(), raw.bytes.len()),
        }
    }

    /// Deliver what route `i` has due by `now`.
    fn serve_route(&mut self, i: usize, now: f64, out: &mut Vec<Emit>) {
        if self.routes[i].imp.hold_rate.is_some() {
            // sample-and-hold: at each instant k/f_s, the latest sample due by then
            while let Some(th) = self.routes[i].next_due().filter(|t| *t <= now) {
                let r = &mut self.routes[i];
                // within TIME_EPS: a sample due at the hold instant (up to
                // rounding of stamp + delay) is taken there, which is what
                // the Δ bounds of net::staleness assume
                while r
                    .queue
                    .front()
                    .is_some_and(|q| q.pkt.due() <= th + crate::net::staleness::TIME_EPS)
                {
                    let q = r.queue.pop_front().expect("front checked");
                    self.queued -= 1;
                    if r.held.as_ref().is_none_or(|h| q.pkt.stamp() >= h.stamp()) {
                        // (held, it is delivered again: a block of its own)
                        r.held = Some(r.own(q.pkt));
                        r.held_net = q.net.map(|n| *n);
                    }
                }
                r.hold_k += 1;
                if let Some(mut h) = r.held.clone() {
                    h.set_due(th);
                    self.deliver(
                        i,
                        Queued {
                            pkt: h,
                            dup: false,
                            net: self.routes[i].held_net.map(Box::new),
                        },
                        now,
                        out,
                    );
                }
            }
        } else {
            while self.routes[i]
                .queue
                .front()
                .is_some_and(|q| q.pkt.due() <= now)
            {
                let q = self.routes[i].queue.pop_front().expect("front checked");
                self.queued -= 1;
                self.deliver(i, q, now, out);
            }
        }
    }

    fn deliver(&mut self, i: usize, q: Queued, now: f64, out: &mut Vec<Emit>) {
        let r = &mut self.routes[i];
        let (seq, due, stamp) = (q.pkt.seq(), q.pkt.due(), q.pkt.stamp());
        let emit = q.pkt.emit(i, &mut r.slab);
        let reordered = r.max_seq.is_some_and(|m| seq < m);
        if reordered {
            r.reordered += 1;
        }
        r.max_seq = Some(r.max_seq.map_or(seq, |m| m.max(seq)));
        if let Some(e) = r.energy.as_mut() {
            // energy accounting reads decoded messages only: a route with
            // it never takes bytes
            if let Emit::Forward { env, .. } = &emit {
                if let Some(sq) = wave_power(&env.body) {
                    e.add_out(due, sq);
                }
            }
        }
        r.n_out += 1;
        self.records.push(PacketRecord {
            route: i,
            seq,
            stamp,
            due,
            delivered: now,
            dropped: false,
            duplicate: q.dup,
            reordered,
            net: q.net.map(|n| *n),
        });
        out.push(emit);
    }
}

impl NodeLogic for ChannelLogic {
    fn timing(&self) -> Option<LoopTiming> {
        None
    }

    /// A message on input `input` (one source key) goes to every route
    /// from that key, each with its own impairments and RNG.
    fn on_message(&mut self, _now: f64, input: usize, env: &Envelope) -> Result<(), String> {
        self.fan_out(input, Arrival::Env(env.clone()))
    }

    fn on_message_owned(&mut self, _now: f64, input: usize, env: Envelope) -> Result<(), String> {
        self.fan_out(input, Arrival::Env(env))
    }

    /// Bytes, when no route from the input reads the body: no payload
    /// impairment (quantization, noise) and no energy accounting. Those
    /// routes then forward what arrived with only `due` and `hops`
    /// rewritten, never decoding or encoding it; a malformed body passes
    /// as a network passes it, and its reader refuses it.
    fn takes_bytes(&self, input: usize) -> bool {
        self.bytes_ok.get(input).copied().unwrap_or(false)
    }

    fn on_bytes(
        &mut self,
        now: f64,
        input: usize,
        h: &Header<'_>,
        bytes: &[u8],
    ) -> Result<(), String> {
        if !self.takes_bytes(input) {
            return crate::node::decode_for(self, now, input, bytes);
        }
        self.fan_out(
            input,
            Arrival::Bytes(Box::new(Raw {
                bytes: bytes.to_vec(),
                body_at: h.body_at,
                seq: h.seq,
                stamp: h.stamp,
                due: h.due,
                hops: h.hops,
            })),
        )
    }

    fn max_lead(&self) -> f64 {
        // A shared network decides what happens at t once its guard has
        // passed (every frame that entered by t has arrived): half the
        // guard for the messages to arrive, half to send ahead.
        let nets = self
            .nets
            .iter()
            .map(|n| 0.5 * n.guard)
            .fold(f64::INFINITY, f64::min);
        // A queued message does not change when others arrive; a held one
        // does: the sample held at t_h is the latest due by t_h, which may
        // still be in flight unless the route's delay keeps it from being
        // due before t_h + lead.
        self.routes
            .iter()
            .filter(|r| r.imp.hold_rate.is_some())
            .map(|r| {
                if r.imp.jitter.is_some() {
                    0.0
                } else {
                    r.imp.delay.min_delay()
                }
            })
            .fold(nets, f64::min)
    }

    fn next_due(&self) -> Option<f64> {
        match (self.next, self.network_wake()) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        }
    }

    fn on_due(&mut self, now: f64, out: &mut Vec<Emit>) {
        if !self.nets.is_empty() {
            self.drain_networks(now);
            self.settle();
        }
        while let Some(Reverse(DueAt(d, i))) = self.heap.peek().copied() {
            if d > now {
                break;
            }
            self.heap.pop();
            if self.scheduled[i] != Some(d) {
                continue; // stale
            }
            self.scheduled[i] = None;
            self.serve_route(i, now, out);
            // (a constant delay's next due is the latest queued: it goes
            // to the back of the queue's lane, `InOrderQueue`)
            self.reschedule(i);
        }
        self.settle();
        self.prefetch_next();
        if self.has_energy && !out.is_empty() {
            let stored = self
                .routes
                .iter()
                .map(|r| r.energy.as_ref().map(Energy::stored).unwrap_or(0.0))
                .collect();
            out.push(Emit::Body {
                port: self.routes.len(),
                body: Body::ChannelEnergy { stored },
            });
        }
        self.emit_activity(out);
    }

    /// A route sends what its input receives (more with duplication);
    /// the energy report goes out at each delivery, so about once per
    /// message of every input.
    fn expected_output(&self, output: usize, inputs: &[usize]) -> usize {
        let Some(r) = self.routes.get(output) else {
            return inputs.iter().sum();
        };
        let fed = self
            .fed_by
            .get(output)
            .and_then(|&k| inputs.get(k))
            .copied()
            .unwrap_or(0);
        (fed as f64 * (1.0 + r.imp.duplicate)).ceil() as usize
    }

    fn take_records_into(&mut self, out: &mut Vec<PacketRecord>) {
        // moved, not swapped: both vectors keep their capacity, so a
        // steady stream of records allocates nothing
        out.append(&mut self.records);
    }

    fn finish(&mut self) {
        self.queued = 0;
        for (i, r) in self.routes.iter_mut().enumerate() {
            r.in_flight_at_end = r.queue.len() as u64;
            for q in r.queue.drain(..) {
                self.records.push(PacketRecord {
                    route: i,
                    seq: q.pkt.seq(),
                    stamp: q.pkt.stamp(),
                    due: q.pkt.due(),
                    delivered: f64::NAN,
                    dropped: false,
                    duplicate: q.dup,
                    reordered: false,
                    net: q.net.map(|n| *n),
                });
            }
            r.slab.clear();
        }
    }

    fn report(&self) -> serde_json::Value {
        let routes: Vec<serde_json::Value> = self
            .routes
            .iter()
            .map(|r| {
                let (rm, rs) = r.realized.get();
                let (nm, ns) = r.nominal.get();
                let sigma = r.imp.jitter.map(|j| j.sigma).unwrap_or(0.0);
                json!({
                    "from": r.from, "to": r.to,
                    "in": r.n_in, "out": r.n_out, "dropped": r.dropped, "duplicated": r.duplicated,
                    "reordered": r.reordered, "clamped_at_zero": r.clamped, "in_flight_at_end": r.in_flight_at_end,
                    "loss_rate": if r.n_in > 0 { r.dropped as f64 / r.n_in as f64 } else { 0.0 },
                    "loss_rate_configured": r.imp.loss.stationary_loss(),
                    "delay_mean_s": rm, "delay_std_s": rs,
                    "delay_mean_configured_s": nm,
                    "delay_std_configured_s": (ns * ns + sigma * sigma).sqrt(),
                    "error_bounds": r.imp.error_bounds(),
                    "energy": r.energy.as_ref().map(|e| json!({ "min": e.min, "final": e.stored(), "in": e.e_in, "out": e.e_out })),
                })
            })
            .collect();
        if self.nets.is_empty() {
            return json!({ "routes": routes });
        }
        let networks: Vec<serde_json::Value> = self
            .nets
            .iter()
            .map(|n| {
                json!({
                    "name": n.name, "medium": n.net.spec.access.name(),
                    "background_frames": n.background, "late_frames": n.net.late(),
                    "background_load": n.net.spec.background_load(),
                })
            })
            .collect();
        json!({ "routes": routes, "networks": networks })
    }
}

/// Mean and sample standard deviation of a stream of delays, without
/// keeping the stream (a list of every message's delay grew by doubling
/// and was a tenth of the simulator's page faults). The sums are taken
/// about the first value, so a nearly constant delay (the common case)
/// loses no digits to cancellation: Σ(x - x₀) and Σ(x - x₀)².
#[derive(Debug, Default, Clone, Copy)]
struct MeanStd {
    n: u64,
    x0: f64,
    s1: f64,
    s2: f64,
}

impl MeanStd {
    fn push(&mut self, x: f64) {
        if self.n == 0 {
            self.x0 = x;
        }
        let d = x - self.x0;
        self.n += 1;
        self.s1 += d;
        self.s2 += d * d;
    }

    /// (mean, sample standard deviation); NaN for no value, std 0 for one.
    fn get(&self) -> (f64, f64) {
        if self.n == 0 {
            return (f64::NAN, f64::NAN);
        }
        let n = self.n as f64;
        let m = self.s1 / n;
        let var = if self.n > 1 {
            ((self.s2 - self.s1 * m) / (n - 1.0)).max(0.0)
        } else {
            0.0
        };
        (self.x0 + m, var.sqrt())
    }
}

#[cfg(test)]
mod tests {
    //! The emulator, tested in `sim` mode (deterministic) through real graph
    //! files, each with ≥ 10^4 messages. Tolerances are 4 standard errors of
    //! the estimator at the sample size used (a false alarm about 1 in 16 000
    //! per check), with the dependence of the samples accounted for.
    use crate::graph::Graph;
    use crate::msg::{Body, Envelope, Header};
    use crate::net::interpolate;
    use crate::net::PacketRecord;
    use crate::sim::{SimSink, Simulator};

    #[derive(Default)]
    struct Tap {
        delivered: Vec<(f64, Envelope)>,
        records: Vec<PacketRecord>,
    }
    impl SimSink for Tap {
        fn published(&mut self, node: &str, _p: &str, _k: &str, now: f64, env: &Envelope) {
            if node == "net" && env.hops > 0 {
                self.delivered.push((now, env.clone()));
            }
        }
        fn refused(&mut self, n: &str, p: &str, w: &str) {
            panic!("{n}.{p} refused: {w}");
        }
        fn packets(&mut self, _n: &str, r: &[PacketRecord]) {
            self.records.extend_from_slice(r);
        }
    }

    /// A 1 kHz source (a master whose q_d changes every 10 ms through
    /// `levels` values) feeding one route with the given TOML body.
    fn graph(route: &str, seconds: f64, seed: u64) -> Graph {
        let mut src = format!("[scenario]\nname = \"t\"\nduration = {seconds}\nseed = {seed}\n\n[nodes.src]\nkind = \"master\"\nrate = 1000.0\n");
        let steps = (seconds * 100.0) as usize;
        for k in 0..steps.min(2000) {
            let v = ((k * 7919) % 1000) as f64 * 0.001_234 - 0.6;
            src += &format!(
                "[[nodes.src.schedule]]\nat = {}\nq_d = [{v}, {}]\n",
                k as f64 * 0.01,
                -v * 0.5
            );
        }
        src += &format!("\n[nodes.net]\nkind = \"channel\"\n[[nodes.net.routes]]\nfrom = \"src/reference\"\n{route}\n");
        Graph::from_toml(&crate::kinds::builtin(), "t.toml", &src, &[])
            .unwrap_or_else(|e| panic!("{e}"))
    }

    fn run(route: &str, seconds: f64, seed: u64) -> (Tap, serde_json::Value, Graph) {
        let g = graph(route, seconds, seed);
        let mut sim = Simulator::new(&g).unwrap();
        let mut tap = Tap::default();
        sim.run(g.duration, &mut tap);
        let rep = sim
            .finish(&mut tap)
            .into_iter()
            .find(|(n, _)| n == "net")
            .unwrap()
            .1;
        tap.records.sort_by_key(|r| (r.seq, r.duplicate));
        (tap, rep["routes"][0].clone(), g)
    }

    /// A channel process's routes that only schedule take the bytes as
    /// they arrived and forward them with `due`/`hops` rewritten; what
    /// they send and log is exactly what the same logic does with decoded
    /// messages (`sim`), message for message.
    #[test]
    fn routes_fed_bytes_forward_what_routes_fed_envelopes_do() {
        use super::{ChannelLogic, ChannelSpec, Emit, NodeLogic};
        for route in [
            "delay = 0.05\njitter = { dist = \"normal\", sigma = 0.02 }\norder = \"reorder\"\nduplicate = 0.1\nloss = { model = \"bernoulli\", p = 0.1 }",
            "delay = { model = \"sine\", base = 0.2, amplitude = 0.1, frequency = 0.3 }\nloss = { model = \"gilbert-elliott\", p = 0.05, r = 0.3 }",
            "delay = 0.03\nhold_rate = 100.0",
        ] {
            let g = graph(route, 1.0, 11);
            let spec = g.node("net").unwrap().kind.get::<ChannelSpec>().unwrap();
            let mut decoded = ChannelLogic::new(spec, 11, "net");
            let mut raw = ChannelLogic::new(spec, 11, "net");
            assert!(raw.takes_bytes(0), "{route}");
            let (mut out_d, mut out_r) = (Vec::new(), Vec::new());
            for k in 0..3000u64 {
                let t = k as f64 * 1e-3;
                let mut e = Envelope::new(k, "src", t, Body::Reference { q_d: vec![t.sin(), -t] });
                e.run = 42;
                let bytes = e.encode();
                let h: Header = Envelope::peek(&bytes).unwrap();
                decoded.on_message(t, 0, &e).unwrap();
                raw.on_bytes(t, 0, &h, &bytes).unwrap();
                decoded.on_due(t, &mut out_d);
                raw.on_due(t, &mut out_r);
            }
            decoded.finish();
            raw.finish();
            // (Debug, not ==: a dropped message's NaNs are equal there)
            assert_eq!(
                format!("{:?}", decoded.take_records()),
                format!("{:?}", raw.take_records()),
                "{route}"
            );
            assert!(out_d.len() > 250, "{route}: {} delivered", out_d.len());
            assert_eq!(out_d.len(), out_r.len(), "{route}");
            for (d, r) in out_d.iter().zip(&out_r) {
                let (Emit::Forward { port: pd, env }, Emit::Bytes { port: pr, bytes, due }) = (d, r)
                else {
                    panic!("{route}: {d:?} / {r:?}");
                };
                assert_eq!((pd, env.due), (pr, *due));
                assert_eq!(&Envelope::decode(bytes).unwrap(), env, "{route}");
                assert_eq!(bytes, &env.encode(), "{route}: the bytes are the encoding");
            }
        }
    }

    /// With more than [`super::FLAT_FROM`] messages in flight the routes
    /// hold them flat: what they deliver is still exactly what arrived
    /// (against the same route fed bytes, which it never flattens), every
    /// field of a state, the scalar `e` among them; in the route's slab,
    /// duplicates included, and in blocks of their own for the messages
    /// of another shape that arrive meanwhile (a wave now and then, the
    /// sender renamed for a while).
    #[test]
    fn messages_held_flat_are_delivered_as_they_arrived() {
        use super::{ChannelLogic, ChannelSpec, Emit, NodeLogic, FLAT_FROM};
        let route = "delay = 0.5\njitter = { dist = \"normal\", sigma = 0.01 }\norder = \"reorder\"\nduplicate = 0.05";
        let g = graph(route, 1.0, 5);
        let spec = g.node("net").unwrap().kind.get::<ChannelSpec>().unwrap();
        let mut decoded = ChannelLogic::new(spec, 5, "net");
        let mut raw = ChannelLogic::new(spec, 5, "net");
        let (mut out_d, mut out_r) = (Vec::new(), Vec::new());
        let (mut most, mut in_slab, mut on_own) = (0, 0, 0);
        for k in 0..12_000u64 {
            let t = k as f64 * 1e-4;
            let odd = k % 97 == 0;
            let body = Body::State {
                q: vec![t.sin(), t.cos(), -t],
                qd: vec![1.0 / (1.0 + t), t * t],
                w: if odd { vec![t] } else { vec![] },
                b: vec![0.5],
                f: vec![0.0, -0.0],
                e: t / 3.0,
                line: vec![k as f64; 5],
            };
            let sender = if (8000..8100).contains(&k) {
                "other"
            } else {
                "src"
            };
            let e = Envelope::new(k, sender, t, body);
            let bytes = e.encode();
            let h: Header = Envelope::peek(&bytes).unwrap();
            decoded.on_message_owned(t, 0, e).unwrap();
            raw.on_bytes(t, 0, &h, &bytes).unwrap();
            most = most.max(decoded.queued);
            let q = &decoded.routes[0].queue;
            in_slab = in_slab.max(decoded.routes[0].slab.held());
            on_own = on_own.max(
                q.iter()
                    .filter(|q| matches!(q.pkt, super::Packet::Flat { .. }))
                    .count(),
            );
            decoded.on_due(t, &mut out_d);
            raw.on_due(t, &mut out_r);
        }
        assert!(most > FLAT_FROM + 500, "{most} in flight at most");
        assert!(in_slab > 4000, "{in_slab} in the slab at most");
        assert!(on_own > 50, "{on_own} of another shape at most");
        assert!(out_d.len() > 6000, "{} delivered", out_d.len());
        assert_eq!(out_d.len(), out_r.len());
        for (d, r) in out_d.iter().zip(&out_r) {
            let (Emit::Forward { env, .. }, Emit::Bytes { bytes, .. }) = (d, r) else {
                panic!("{d:?} / {r:?}");
            };
            assert_eq!(&Envelope::decode(bytes).unwrap(), env);
        }
    }

    #[test]
    fn routes_that_read_the_body_take_no_bytes() {
        use super::{ChannelLogic, ChannelSpec, NodeLogic};
        for route in [
            "delay = 0.05\nenergy = true",
            "delay = 0.05\nquantize = { step = 0.01, fields = [\"q_d\"] }",
            "delay = 0.05\nnoise = { radius = 0.01, fields = [\"q_d\"] }",
        ] {
            let g = graph(route, 0.1, 1);
            let spec = g.node("net").unwrap().kind.get::<ChannelSpec>().unwrap();
            let mut c = ChannelLogic::new(spec, 1, "net");
            assert!(!c.takes_bytes(0), "{route}");
            // handed bytes anyway, it decodes them
            let e = Envelope::new(
                0,
                "src",
                0.0,
                Body::Reference {
                    q_d: vec![0.5, 0.25],
                },
            );
            let b = e.encode();
            c.on_bytes(0.0, 0, &Envelope::peek(&b).unwrap(), &b)
                .unwrap();
            let mut out = Vec::new();
            c.on_due(1.0, &mut out);
            assert!(matches!(out[0], super::Emit::Forward { .. }), "{route}");
        }
    }

    fn moments(v: &[f64]) -> (f64, f64) {
        let n = v.len() as f64;
        let m = v.iter().sum::<f64>() / n;
        (
            m,
            (v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (n - 1.0)).sqrt(),
        )
    }

    #[test]
    fn jitter_distributions_have_the_configured_mean_and_std() {
        // kurtosis of each standardized distribution (uniform 1.8, normal 3,
        // pareto α=5: 3 + 70.8, paretonormal: (0.25⁴·3 + 6·0.25²·0.75² + 0.75⁴·73.8)/0.625²)
        let k_pn =
            (0.25f64.powi(4) * 3.0 + 6.0 * 0.0625 * 0.5625 + 0.75f64.powi(4) * 73.8) / 0.390625;
        for (dist, kurt) in [
            ("uniform", 1.8),
            ("normal", 3.0),
            ("pareto", 73.8),
            ("paretonormal", k_pn),
        ] {
            let (base, sigma) = (0.1, 0.01);
            let (_, rep, _) = run(&format!("delay = {base}\njitter = {{ dist = \"{dist}\", sigma = {sigma} }}\norder = \"reorder\""), 100.0, 7);
            let n = rep["out"].as_f64().unwrap();
            assert!(n >= 99_000.0, "{n}");
            let m = rep["delay_mean_s"].as_f64().unwrap();
            let s = rep["delay_std_s"].as_f64().unwrap();
            let tol_m = 4.0 * sigma / n.sqrt();
            let tol_s = 4.0 * sigma * ((kurt - 1.0) / (4.0 * n)).sqrt();
            assert!(
                (m - base).abs() < tol_m,
                "{dist}: mean {m} vs {base} ± {tol_m}"
            );
            assert!(
                (s - sigma).abs() < tol_s,
                "{dist}: std {s} vs {sigma} ± {tol_s}"
            );
            assert_eq!(rep["clamped_at_zero"], 0);
            assert!((rep["delay_std_configured_s"].as_f64().unwrap() - sigma).abs() < 1e-12);
        }
    }

    #[test]
    fn correlated_jitter_keeps_its_std() {
        // AR(1) with ρ = 0.5: effective sample size n(1-ρ²)/(1+ρ²) for the
        // variance estimate of a normal AR(1), n(1-ρ)/(1+ρ) for the mean.
        let (rho, sigma) = (0.5f64, 0.01);
        let (tap, rep, _) = run(&format!("delay = 0.1\njitter = {{ dist = \"normal\", sigma = {sigma}, correlation = {rho} }}\norder = \"reorder\""), 50.0, 3);
        let n = rep["out"].as_f64().unwrap();
        let s = rep["delay_std_s"].as_f64().unwrap();
        let n_var = n * (1.0 - rho * rho) / (1.0 + rho * rho);
        assert!(
            (s - sigma).abs() < 4.0 * sigma / (2.0 * n_var).sqrt(),
            "std {s}"
        );
        // successive delays really are correlated
        let d: Vec<f64> = tap
            .records
            .iter()
            .filter(|r| !r.duplicate)
            .map(|r| r.due - r.stamp - 0.1)
            .collect();
        let (_, sd) = moments(&d);
        let lag1 =
            d.windows(2).map(|w| w[0] * w[1]).sum::<f64>() / (d.len() - 1) as f64 / (sd * sd);
        assert!((lag1 - rho).abs() < 0.05, "lag-1 correlation {lag1}");
    }

    #[test]
    fn bernoulli_loss_rate() {
        let p = 0.1;
        let (_, rep, _) = run(
            &format!("delay = 0.01\nloss = {{ model = \"bernoulli\", p = {p} }}"),
            50.0,
            11,
        );
        let n = rep["in"].as_f64().unwrap();
        let rate = rep["loss_rate"].as_f64().unwrap();
        assert!(
            (rate - p).abs() < 4.0 * (p * (1.0 - p) / n).sqrt(),
            "{rate}"
        );
        assert_eq!(rep["loss_rate_configured"].as_f64().unwrap(), p);
    }

    #[test]
    fn gilbert_elliott_loss_rate_and_burst_length() {
        let (p, r) = (0.05, 0.25);
        let (tap, rep, _) = run(
            &format!("delay = 0.01\nloss = {{ model = \"gilbert-elliott\", p = {p}, r = {r} }}"),
            100.0,
            5,
        );
        let n = rep["in"].as_f64().unwrap();
        let pi_b = p / (p + r);
        let rate = rep["loss_rate"].as_f64().unwrap();
        // a two-state chain with eigenvalue λ = 1 - p - r: variance of the
        // loss fraction ≈ π(1-π)/n · (1+λ)/(1-λ)
        let lam = 1.0 - p - r;
        let tol = 4.0 * (pi_b * (1.0 - pi_b) / n * (1.0 + lam) / (1.0 - lam)).sqrt();
        assert!((rate - pi_b).abs() < tol, "loss {rate} vs {pi_b} ± {tol}");
        assert!((rep["loss_rate_configured"].as_f64().unwrap() - pi_b).abs() < 1e-12);
        // bursts: maximal runs of consecutive lost sequence numbers; with
        // 1-h = 1, 1-k = 0 their length is geometric with mean 1/r
        let mut bursts = Vec::new();
        let mut run_len = 0usize;
        for rec in &tap.records {
            if rec.dropped {
                run_len += 1;
            } else if run_len > 0 {
                bursts.push(run_len as f64);
                run_len = 0;
            }
        }
        let (mean, _) = moments(&bursts);
        let sd = (1.0 - r).sqrt() / r;
        let tol = 4.0 * sd / (bursts.len() as f64).sqrt();
        assert!(
            (mean - 1.0 / r).abs() < tol,
            "mean burst {mean} vs {} ± {tol} over {} bursts",
            1.0 / r,
            bursts.len()
        );
        // general four-parameter form: stationary loss (1-π_B)(1-k) + π_B(1-h)
        let (_, rep, _) = run("delay = 0.01\nloss = { model = \"gilbert-elliott\", p = 0.02, r = 0.2, loss_bad = 0.7, loss_good = 0.01 }", 100.0, 9);
        let pib = 0.02 / 0.22;
        let want = (1.0 - pib) * 0.01 + pib * 0.7;
        let got = rep["loss_rate"].as_f64().unwrap();
        assert!((got - want).abs() < 0.01, "{got} vs {want}");
    }

    #[test]
    fn fifo_never_reorders_under_large_jitter_while_reorder_does() {
        // jitter std 20 ms on a 1 ms sample period
        let route = "delay = 0.1\njitter = { dist = \"normal\", sigma = 0.02 }";
        let (tap, rep, _) = run(&format!("{route}\norder = \"fifo\""), 20.0, 1);
        assert_eq!(rep["reordered"], 0);
        let seqs: Vec<u64> = tap.delivered.iter().map(|(_, e)| e.seq).collect();
        assert!(
            seqs.windows(2).all(|w| w[0] < w[1]),
            "fifo delivered out of order"
        );
        assert!(tap.delivered.windows(2).all(|w| w[0].0 <= w[1].0));
        let (tap, rep, _) = run(&format!("{route}\norder = \"reorder\""), 20.0, 1);
        assert!(
            rep["reordered"].as_u64().unwrap() > 1000,
            "{}",
            rep["reordered"]
        );
        assert!(tap.delivered.windows(2).any(|w| w[0].1.seq > w[1].1.seq));
    }

    #[test]
    fn duplication_rate() {
        let (tap, rep, _) = run("delay = 0.01\nduplicate = 0.05", 20.0, 2);
        let n = rep["in"].as_f64().unwrap();
        let d = rep["duplicated"].as_f64().unwrap();
        assert!((d / n - 0.05).abs() < 4.0 * (0.05 * 0.95 / n).sqrt());
        assert_eq!(tap.records.iter().filter(|r| r.duplicate).count() as f64, d);
    }

    #[test]
    fn sample_and_hold_delivers_at_its_rate() {
        let f: f64 = 25.0;
        let (tap, rep, g) = run(&format!("delay = 0.05\nhold_rate = {f}"), 400.0, 1);
        let times: Vec<f64> = tap.delivered.iter().map(|(t, _)| *t).collect();
        // the first sample arrives at 0.05 s; from then on one delivery per 1/f
        let first = (0.05 * f).ceil() as u64;
        let expect = (g.duration * f) as u64 - first;
        assert_eq!(times.len() as u64, expect);
        assert_eq!(rep["out"].as_u64().unwrap(), expect);
        for (i, t) in times.iter().enumerate() {
            assert!((t - (first + i as u64) as f64 / f).abs() < 1e-9, "{t}");
        }
        // each delivery is the latest sample due by then: staleness ≤ 1/f + delay
        for (t, e) in &tap.delivered {
            assert!(t - e.stamp <= 1.0 / f + 0.05 + 1e-9 && t - e.stamp >= 0.05 - 1e-9);
        }
        assert!(
            (rep["error_bounds"]["hold_staleness_s"].as_f64().unwrap() - 1.0 / f).abs() < 1e-12
        );
    }

    fn original(g: &Graph, t: f64) -> Vec<f64> {
        let m = g
            .node("src")
            .unwrap()
            .kind
            .get::<crate::kinds::reference::ReferenceSpec>()
            .unwrap();
        let pts: Vec<&(f64, Vec<f64>)> = m.schedule.iter().collect();
        let i = pts.iter().rposition(|(at, _)| *at <= t).unwrap();
        pts[i].1.clone()
    }

    #[test]
    fn quantization_and_noise_stay_within_their_bounds() {
        let (tap, rep, g) = run(
            "delay = 0.01\nquantize = { step = 0.01, fields = [\"q_d\"] }",
            15.0,
            1,
        );
        let mut worst = 0.0f64;
        for (_, e) in &tap.delivered {
            let Body::Reference { q_d } = &e.body else {
                panic!()
            };
            let o = original(&g, e.stamp);
            for (a, b) in q_d.iter().zip(&o) {
                worst = worst.max((a - b).abs());
                assert!(
                    ((a / 0.01).round() * 0.01 - a).abs() < 1e-12,
                    "{a} is not on the grid"
                );
            }
        }
        assert!(
            worst <= 0.005 + 1e-12 && worst > 0.004,
            "quantization error {worst}"
        );
        assert_eq!(rep["error_bounds"]["quantization_per_component"], 0.005);
        let (tap, rep, g) = run(
            "delay = 0.01\nnoise = { radius = 0.05, fields = [\"q_d\"] }",
            15.0,
            1,
        );
        let mut worst = 0.0f64;
        for (_, e) in &tap.delivered {
            let Body::Reference { q_d } = &e.body else {
                panic!()
            };
            let o = original(&g, e.stamp);
            let err = q_d
                .iter()
                .zip(&o)
                .map(|(a, b)| (a - b) * (a - b))
                .sum::<f64>()
                .sqrt();
            worst = worst.max(err);
        }
        assert!(worst <= 0.05 + 1e-12 && worst > 0.045, "noise {worst}");
        assert_eq!(rep["error_bounds"]["noise_norm"], 0.05);
    }

    #[test]
    fn same_seed_same_packet_log_other_seed_other_log() {
        let route = "delay = 0.05\njitter = { dist = \"paretonormal\", sigma = 0.01, correlation = 0.3 }\nloss = { model = \"gilbert-elliott\", p = 0.01, r = 0.3 }\nduplicate = 0.01\norder = \"reorder\"";
        let (a, _, _) = run(route, 12.0, 42);
        let (b, _, _) = run(route, 12.0, 42);
        let (c, _, _) = run(route, 12.0, 43);
        assert!(a.records.len() >= 12_000);
        let rows = |t: &Tap| {
            t.records
                .iter()
                .map(PacketRecord::csv_row)
                .collect::<Vec<_>>()
        };
        assert_eq!(rows(&a), rows(&b));
        assert_ne!(rows(&a), rows(&c));
    }

    #[test]
    fn time_varying_delays_follow_their_model() {
        // trace replay, linear interpolation
        let pts = vec![(0.0, 0.1), (5.0, 0.3), (10.0, 0.05)];
        let text: String = pts.iter().map(|(t, d)| format!("{t},{d}\n")).collect();
        let read = move |_: &str| Ok(text.clone());
        let gsrc = graph_src_with("delay = { model = \"trace\", file = \"d.csv\" }", 12.0);
        let g = Graph::from_toml_with_files(&crate::kinds::builtin(), "t.toml", &gsrc, &[], &read)
            .unwrap();
        let mut sim = Simulator::new(&g).unwrap();
        let mut tap = Tap::default();
        sim.run(g.duration, &mut tap);
        for r in &tap.records {
            let want = interpolate(&pts, r.stamp);
            assert!(
                (r.due - r.stamp - want).abs() < 1e-9,
                "at {}: {} vs {want}",
                r.stamp,
                r.due - r.stamp
            );
        }
        assert!(tap.records.len() > 10_000);
        // sinusoid
        let (tap, _, _) = run("delay = { model = \"sine\", base = 0.2, amplitude = 0.1, frequency = 0.5 }\norder = \"reorder\"", 12.0, 1);
        for r in &tap.records {
            let want = 0.2 + 0.1 * (std::f64::consts::TAU * 0.5 * r.stamp).sin();
            assert!((r.due - r.stamp - want).abs() < 1e-9);
        }
        // bounded random walk with bounded rate
        let (tap, _, _) = run("delay = { model = \"walk\", min = 0.1, max = 0.3, max_rate = 0.05 }\norder = \"reorder\"", 12.0, 1);
        let d: Vec<f64> = tap.records.iter().map(|r| r.due - r.stamp).collect();
        assert!(d.iter().all(|x| (0.1 - 1e-12..=0.3 + 1e-12).contains(x)));
        assert!(d
            .windows(2)
            .all(|w| (w[1] - w[0]).abs() <= 0.05 * 0.001 + 1e-9));
    }

    fn graph_src_with(route: &str, seconds: f64) -> String {
        format!(
            "[scenario]\nname = \"t\"\nduration = {seconds}\n\n[nodes.src]\nkind = \"master\"\nrate = 1000.0\n[[nodes.src.schedule]]\nat = 0.0\nq_d = [1.0]\n\n[nodes.net]\nkind = \"channel\"\n[[nodes.net.routes]]\nfrom = \"src/reference\"\n{route}\n"
        )
    }

    #[test]
    fn bad_impairments_are_refused_with_their_field() {
        let cases = [
            (
                "delay = 0.1\nloss = { model = \"bernoulli\", p = 1.5 }",
                "routes[0].loss.p",
                "not a probability",
            ),
            ("delay = -0.1", "routes[0].delay", "cannot be negative"),
            (
                "delay = { model = \"sine\", base = 0.1, amplitude = 0.2, frequency = 1.0 }",
                "amplitude",
                "negative",
            ),
            (
                "delay = 0.1\njitter = { dist = \"cauchy\", sigma = 0.01 }",
                "routes[0].jitter.dist",
                "unknown distribution \"cauchy\"",
            ),
            (
                "delay = 0.1\nduplicate = -0.1",
                "routes[0].duplicate",
                "not a probability",
            ),
            (
                "delay = 0.1\nloss = { model = \"gilbert-elliott\", p = 0.1, r = 2.0 }",
                "loss.r",
                "not a probability",
            ),
            (
                "delay = 0.1\norder = \"random\"",
                "routes[0].order",
                "unknown ordering",
            ),
        ];
        for (route, field, want) in cases {
            let e = Graph::from_toml(
                &crate::kinds::builtin(),
                "t.toml",
                &graph_src_with(route, 1.0),
                &[],
            )
            .unwrap_err()
            .to_string();
            assert!(
                e.starts_with("t.toml:") && e.contains(field) && e.contains(want),
                "{route}: {e}"
            );
        }
        let trace = "delay = { model = \"trace\", file = \"d.csv\" }";
        for (text, want) in [
            ("0,0.1\n2,0.2\n1,0.3\n", "d.csv:3:"),
            ("0,0.1\n1,x\n", "d.csv:2:"),
        ] {
            let t = text.to_string();
            let read = move |_: &str| Ok(t.clone());
            let e = Graph::from_toml_with_files(
                &crate::kinds::builtin(),
                "t.toml",
                &graph_src_with(trace, 1.0),
                &[],
                &read,
            )
            .unwrap_err()
            .to_string();
            assert!(
                e.contains(want) && e.contains("routes[0].delay.file"),
                "{e}"
            );
        }
        let missing = |f: &str| Err(format!("cannot read {f}: No such file or directory"));
        let e = Graph::from_toml_with_files(
            &crate::kinds::builtin(),
            "t.toml",
            &graph_src_with(trace, 1.0),
            &[],
            &missing,
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("cannot read d.csv"), "{e}");
    }

    /// The streaming delay statistics against the two-pass mean and
    /// sample standard deviation they replaced: a constant delay with
    /// rounding noise, a spread one far from zero, one value, none.
    #[test]
    fn streaming_delay_statistics_match_two_passes() {
        fn two_pass(v: &[f64]) -> (f64, f64) {
            let n = v.len() as f64;
            let m = v.iter().sum::<f64>() / n;
            let var = v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (n - 1.0);
            (m, var.sqrt())
        }
        let mut state = 12345u64;
        let mut u = move || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let constant: Vec<f64> = (0..50_000)
            .map(|k| (k as f64 * 0.005 + 0.5) - k as f64 * 0.005)
            .collect();
        let spread: Vec<f64> = (0..50_000).map(|_| 1e3 + 0.2 * u()).collect();
        for v in [constant, spread] {
            let mut s = super::MeanStd::default();
            v.iter().for_each(|&x| s.push(x));
            let ((m, sd), (m2, sd2)) = (s.get(), two_pass(&v));
            assert!((m - m2).abs() <= 1e-12 * m2.abs(), "{m} {m2}");
            assert!((sd - sd2).abs() <= 1e-9 * sd2 + 1e-15, "{sd} {sd2}");
        }
        let mut one = super::MeanStd::default();
        one.push(0.25);
        assert_eq!(one.get(), (0.25, 0.0));
        let none = super::MeanStd::default().get();
        assert!(none.0.is_nan() && none.1.is_nan());
    }
}
