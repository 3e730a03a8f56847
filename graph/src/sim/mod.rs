//! Deterministic one-process execution of a graph in virtual time.
//!
//! Every node's logic is the object its binary would run; messages pass
//! with zero transport latency, channel deliveries happen exactly at their
//! due times, and ticks happen exactly at their deadlines. At equal times a
//! tick runs before a delivery, and ticks run in node order; the runtime
//! applies a message that arrived early by the same rule
//! (`node::applies_by`), so instants that coincide do not make a run
//! differ from `sim`.

mod partition;
mod pipe;
pub mod queue;
pub use partition::Partitioned;
pub use pipe::run_piped;

use crate::graph::Graph;
use crate::msg::Envelope;
use crate::node::{Emit, Liveliness, LivelinessChange, NodeLogic};
use queue::InOrderQueue;
use std::cmp::Ordering;
use std::collections::BTreeMap;

/// Receives everything the simulated nodes publish and refuse.
pub trait SimSink {
    /// `node` published `env` on output `port` (key `key`) at time `now`.
    fn published(&mut self, node: &str, port: &str, key: &str, now: f64, env: &Envelope);
    /// [`SimSink::published`] with the publisher's number: (node, port)
    /// pairs are numbered 0..[`Simulator::slots`], so a sink can index by
    /// it instead of looking names up per message.
    fn published_slot(
        &mut self,
        _slot: usize,
        node: &str,
        port: &str,
        key: &str,
        now: f64,
        env: &Envelope,
    ) {
        self.published(node, port, key, now, env)
    }
    /// `node` refused a message on input `port`.
    fn refused(&mut self, node: &str, port: &str, why: &str);
    /// Ground-truth packet records of a channel node.
    fn packets(&mut self, _node: &str, _recs: &[crate::node::PacketRecord]) {}
    /// Partitioned stepping ([`Partitioned`]): the calls that follow take
    /// this place in the one-thread run's order of calls. A sink of a
    /// one-thread run is never told.
    fn at(&mut self, _place: Place) {}
    /// Partitioned stepping: a sink for one partition's calls, for a sink
    /// whose results do not depend on how the calls of different
    /// publishers interleave (series per publisher, counts, packet logs
    /// per route: every publisher's and every route's calls still come
    /// in their order). Each partition then calls its own, on its own
    /// thread, and [`SimSink::join`] takes them back at the end. `None`
    /// (the default): the sink is given every call in the one-thread
    /// order (a recording that interleaves every topic).
    fn fork(&self) -> Option<Box<dyn PartSink>> {
        None
    }
    /// Take back what a sink of [`SimSink::fork`] kept.
    fn join(&mut self, _part: Box<dyn std::any::Any>) {}
}

/// A sink of one partition ([`SimSink::fork`]).
pub trait PartSink: SimSink + Send {
    fn into_any(self: Box<Self>) -> Box<dyn std::any::Any>;
}

/// A sink call by names, kept to be replayed later ([`run_piped`],
/// [`Partitioned`]).
enum NamedCall {
    Published {
        node: String,
        port: String,
        key: String,
        now: f64,
        env: Box<Envelope>,
    },
    Refused {
        node: String,
        port: String,
        why: String,
    },
    Packets {
        node: String,
        recs: Vec<crate::node::PacketRecord>,
    },
}

impl NamedCall {
    fn replay(self, sink: &mut dyn SimSink) {
        match self {
            NamedCall::Published {
                node,
                port,
                key,
                now,
                env,
            } => sink.published(&node, &port, &key, now, &env),
            NamedCall::Refused { node, port, why } => sink.refused(&node, &port, &why),
            NamedCall::Packets { node, recs } => sink.packets(&node, &recs),
        }
    }
    fn published(node: &str, port: &str, key: &str, now: f64, env: &Envelope) -> Self {
        NamedCall::Published {
            node: node.into(),
            port: port.into(),
            key: key.into(),
            now,
            env: Box::new(env.clone()),
        }
    }
    fn refused(node: &str, port: &str, why: &str) -> Self {
        NamedCall::Refused {
            node: node.into(),
            port: port.into(),
            why: why.into(),
        }
    }
    fn packets(node: &str, recs: &[crate::node::PacketRecord]) -> Self {
        NamedCall::Packets {
            node: node.into(),
            recs: recs.to_vec(),
        }
    }
}

/// Where a sink call falls in the one-thread run's order: the event that
/// made it (its time, class and node, as events are ordered) and its
/// place within the event (`2 k` the k-th message published, `2 k + 1`
/// what its readers refused, [`Place::RECORDS`] the packet records given
/// at the event's end). A channel's part publishes its route `k`'s
/// deliveries at `2 k`: the whole channel delivers in route order.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Place {
    pub t: f64,
    pub class: u8,
    pub node: u32,
    pub sub: u64,
}

impl Place {
    pub const RECORDS: u64 = u64::MAX;
    /// The one-thread order (stable sorts keep equal places in order).
    pub fn order(&self, o: &Self) -> Ordering {
        self.t
            .total_cmp(&o.t)
            .then(self.class.cmp(&o.class))
            .then(self.node.cmp(&o.node))
            .then(self.sub.cmp(&o.sub))
    }
}

/// A sink that keeps every published sample as typed series (at its due
/// time once a channel forwarded it, as the recorders do) and the
/// refusals, for callers that want a run's series in memory (tests, the
/// passivity grid).
#[derive(Default)]
pub struct KeepSeries {
    pub series: crate::metrics::SeriesStore,
    /// `node.port: why` of every refused message.
    pub refused: Vec<String>,
}

impl SimSink for KeepSeries {
    fn published(&mut self, node: &str, port: &str, _key: &str, now: f64, env: &Envelope) {
        let t = if env.hops > 0 { env.due } else { now };
        self.series.push(node, port, t, env);
    }
    fn published_slot(
        &mut self,
        slot: usize,
        node: &str,
        port: &str,
        _key: &str,
        now: f64,
        env: &Envelope,
    ) {
        let t = if env.hops > 0 { env.due } else { now };
        self.series.push_slot(slot, node, port, t, env);
    }
    fn refused(&mut self, node: &str, port: &str, why: &str) {
        self.refused.push(format!("{node}.{port}: {why}"));
    }
    fn fork(&self) -> Option<Box<dyn PartSink>> {
        Some(Box::new(KeepSeries {
            series: self.series.fork(),
            refused: Vec::new(),
        }))
    }
    fn join(&mut self, part: Box<dyn std::any::Any>) {
        if let Ok(p) = part.downcast::<KeepSeries>() {
            self.series.absorb(p.series);
            self.refused.extend(p.refused);
        }
    }
}

impl PartSink for KeepSeries {
    fn into_any(self: Box<Self>) -> Box<dyn std::any::Any> {
        self
    }
}

struct SimNode {
    /// The node's number in the graph: events are ordered by it (a
    /// channel's parts all have their channel's).
    key: u32,
    /// A part of a node ([`KindSpec::parts_by_routes`]): each of its
    /// output ports' (and routes') index in the whole node.
    ///
    /// [`KindSpec::parts_by_routes`]: crate::graph::KindSpec::parts_by_routes
    part_ports: Option<Vec<usize>>,
    name: String,
    /// `name`, shared by every envelope the node publishes.
    sender: std::sync::Arc<str>,
    logic: Box<dyn NodeLogic>,
    outputs: Vec<(String, String)>,
    /// Per output port: the (node, input) pairs subscribed to its key.
    readers: Vec<Vec<(usize, usize)>>,
    /// Per output port: its readers stepped in other partitions.
    remote: Vec<Vec<Remote>>,
    inputs: Vec<String>,
    /// The key each input reads.
    input_keys: Vec<String>,
    seq: Vec<u64>,
    /// Publisher number of output port 0; port k is `slot + k`.
    slot: usize,
    tick: u64,
    /// Per input: its deadline and staleness, as a process would track it.
    live: Vec<Liveliness>,
}

#[derive(Debug, PartialEq)]
struct Event {
    t: f64,
    class: u8, // 0 = tick, 1 = due
    /// The node's number in the graph (its order at equal times).
    key: u32,
    /// The node's index here.
    node: usize,
    order: u64,
}

/// A reader of an output stepped in another partition: (partition, node
/// index there, input).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Remote {
    pub part: usize,
    pub node: usize,
    pub input: usize,
}

/// A message to a reader in another partition, at the place of its
/// publication ([`Place`]; `sub` = 2 k + 1 for the k-th message of the
/// event).
pub(crate) struct Crossing {
    pub at: Place,
    pub part: usize,
    pub node: usize,
    pub input: usize,
    pub env: Envelope,
}

/// One node of a partition, as [`Simulator::build`] takes it.
pub(crate) struct Member {
    /// Its number in the graph.
    pub key: u32,
    /// The node, or the part of it stepped here.
    pub spec: crate::graph::NodeSpec,
    /// A part: its routes' indices in the whole node.
    pub part_routes: Option<Vec<usize>>,
}

impl Eq for Event {}
impl PartialOrd for Event {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Event {
    // BinaryHeap is a max-heap: reverse for earliest first.
    fn cmp(&self, o: &Self) -> Ordering {
        o.t.total_cmp(&self.t)
            .then(o.class.cmp(&self.class))
            .then(o.key.cmp(&self.key))
            .then(o.order.cmp(&self.order))
    }
}

/// [`Simulator::expected_rows`] of some nodes (a partitioned run's, all
/// partitions together).
fn expected_rows<'a>(
    nodes: impl Iterator<Item = &'a SimNode> + Clone,
    until: f64,
) -> Vec<(String, String, usize)> {
    let mut per_key: BTreeMap<&str, usize> = BTreeMap::new();
    let mut rows: Vec<Vec<usize>> = nodes.clone().map(|n| vec![0; n.outputs.len()]).collect();
    for (i, n) in nodes.clone().enumerate() {
        if let Some(l) = n.logic.timing() {
            let ticks = ((until - l.phase) / l.period).ceil().max(0.0) as usize + 1;
            for (k, (_, key)) in n.outputs.iter().enumerate() {
                rows[i][k] = ticks;
                per_key.insert(key.as_str(), ticks);
            }
        }
    }
    // event-driven nodes may feed each other: a few passes settle chains
    for _ in 0..4 {
        for (i, n) in nodes.clone().enumerate() {
            if n.logic.timing().is_some() {
                continue;
            }
            let inputs: Vec<usize> = n
                .input_keys
                .iter()
                .map(|k| per_key.get(k.as_str()).copied().unwrap_or(0))
                .collect();
            for (k, (_, key)) in n.outputs.iter().enumerate() {
                let m = n.logic.expected_output(k, &inputs);
                rows[i][k] = m;
                per_key.insert(key.as_str(), m);
            }
        }
    }
    nodes
        .zip(rows)
        .flat_map(|(n, r)| {
            n.outputs
                .iter()
                .zip(r)
                .map(|((port, _), rows)| (n.name.clone(), port.clone(), rows))
        })
        .collect()
}

/// The most tick periods given a lane of the event queue of their own
/// (the rest share its heap).
const TICK_LANES: usize = 8;

/// The simulator of one graph.
pub struct Simulator {
    nodes: Vec<SimNode>,
    queue: InOrderQueue<Event>,
    /// Per node, the queue's lane of its ticks: one per period (the
    /// ticks of one period come in order), up to [`TICK_LANES`]; wake-ups
    /// go to the queue's heap.
    lanes: Vec<Option<usize>>,
    order: u64,
    pub messages: u64,
    /// Nodes that ran or received during the current event, in the order
    /// they were first touched, and per node whether it is among them.
    /// (A channel's event delivers to up to every node: at 1024 agents
    /// some 2 000 messages to 1 025 readers at each tick, and asking the
    /// list whether it held each reader already was quadratic in N.)
    touched: Vec<usize>,
    is_touched: Vec<bool>,
    /// Scratch for the records a node hands over (kept: no allocation per
    /// event).
    records: Vec<crate::node::PacketRecord>,
    /// Why the run stopped early: a node's logic failed
    /// ([`crate::node::NodeLogic::fault`]).
    pub fault: Option<String>,
    /// Partitioned: sink calls are placed ([`SimSink::at`]).
    placed: bool,
    /// The event being run, for [`Place`]s.
    now_at: Place,
    /// Messages to readers in other partitions, in the order published.
    pub(crate) outbox: Vec<Crossing>,
    /// Everything before this time has been stepped (partitioned: a late
    /// message due before it would break the one-thread order).
    stepped_to: f64,
}

impl Simulator {
    pub fn new(graph: &Graph) -> Result<Self, String> {
        let members = graph
            .nodes
            .iter()
            .enumerate()
            .map(|(i, spec)| Member {
                key: i as u32,
                spec: spec.clone(),
                part_routes: None,
            })
            .collect();
        Self::build(graph, members, &|_, _| Vec::new())
    }

    /// The simulator of some of `graph`'s nodes (or parts of them):
    /// `remote(m, k)` gives the readers in other partitions of member
    /// `m`'s output `k`.
    pub(crate) fn build(
        graph: &Graph,
        members: Vec<Member>,
        remote: &dyn Fn(usize, usize) -> Vec<Remote>,
    ) -> Result<Self, String> {
        // publisher numbers are the whole graph's: (node, port) in order
        let mut slot_base = Vec::with_capacity(graph.nodes.len());
        let mut slots = 0;
        for n in &graph.nodes {
            slot_base.push(slots);
            slots += n.outputs().len();
        }
        let mut nodes = Vec::new();
        let mut subscribers: BTreeMap<String, Vec<(usize, usize)>> = BTreeMap::new();
        for (i, m) in members.into_iter().enumerate() {
            let spec = &m.spec;
            let logic = spec.kind.spec().build(spec, graph)?;
            if logic.wants_terminal() {
                return Err(format!(
                    "node {} reads the terminal (a live operator): run the graph with `lagnet run`; `sim` runs in virtual time, with no one at the keyboard",
                    spec.name
                ));
            }
            let inputs = spec.input_keys();
            for (j, (_, key)) in inputs.iter().enumerate() {
                subscribers.entry(key.clone()).or_default().push((i, j));
            }
            // a part publishes on its whole node's ports, named as there
            let outputs = match &m.part_routes {
                None => spec.outputs(),
                Some(routes) => {
                    let whole = graph.nodes[m.key as usize].outputs();
                    routes.iter().map(|&r| whole[r].clone()).collect()
                }
            };
            let live = graph
                .input_deadlines(spec)
                .into_iter()
                .map(Liveliness::new)
                .collect();
            nodes.push(SimNode {
                key: m.key,
                part_ports: m.part_routes,
                live,
                name: spec.name.clone(),
                sender: spec.name.as_str().into(),
                seq: vec![0; outputs.len()],
                slot: slot_base[m.key as usize],
                readers: Vec::new(),
                remote: (0..outputs.len()).map(|k| remote(i, k)).collect(),
                outputs,
                input_keys: inputs.iter().map(|(_, k)| k.clone()).collect(),
                inputs: inputs.into_iter().map(|(p, _)| p).collect(),
                logic,
                tick: 0,
            });
        }
        for n in &mut nodes {
            n.readers = n
                .outputs
                .iter()
                .map(|(_, key)| subscribers.get(key).cloned().unwrap_or_default())
                .collect();
        }
        let is_touched = vec![false; nodes.len()];
        let mut periods: Vec<u64> = Vec::new();
        let lanes = nodes
            .iter()
            .map(|n| {
                let p = n.logic.timing()?.period.to_bits();
                periods.iter().position(|&q| q == p).or_else(|| {
                    (periods.len() < TICK_LANES).then(|| {
                        periods.push(p);
                        periods.len() - 1
                    })
                })
            })
            .collect();
        let mut s = Simulator {
            nodes,
            queue: InOrderQueue::with_lanes(periods.len()),
            lanes,
            order: 0,
            messages: 0,
            touched: Vec::new(),
            is_touched,
            records: Vec::new(),
            fault: None,
            placed: false,
            now_at: Place {
                t: 0.0,
                class: 0,
                node: 0,
                sub: 0,
            },
            outbox: Vec::new(),
            stepped_to: f64::NEG_INFINITY,
        };
        for i in 0..s.nodes.len() {
            if let Some(l) = s.nodes[i].logic.timing() {
                s.push(l.tick(0), 0, i);
            }
        }
        Ok(s)
    }

    /// About how many messages each (node, output port) publishes in a run
    /// of `until` s: a periodic node one per tick, an event-driven node (a
    /// channel) what its logic expects ([`NodeLogic::expected_output`]). A
    /// sink sizes its buffers with it once instead of growing them by
    /// copies. An over-estimate is not free: the allocator backs the
    /// series with transparent huge pages, so reserved rows next to
    /// written ones are faulted in and zeroed with them (at N = 1024 a
    /// channel's former margin of twice its busiest input doubled the
    /// memory a message touched). An under-estimate costs a copy per
    /// doubling of the series.
    pub fn expected_rows(&self, until: f64) -> Vec<(String, String, usize)> {
        expected_rows(self.nodes.iter(), until)
    }

    /// How many (node, output port) publishers the graph has.
    pub fn slots(&self) -> usize {
        self.nodes.iter().map(|n| n.outputs.len()).sum()
    }

    fn push(&mut self, t: f64, class: u8, node: usize) {
        self.order += 1;
        // a tick in its period's lane, a wake-up in the heap
        let lane = if class == 0 { self.lanes[node] } else { None };
        let e = Event {
            t,
            class,
            key: self.nodes[node].key,
            node,
            order: self.order,
        };
        self.queue.push_in(lane, e);
    }

    /// Run every event with t < `until`.
    pub fn run(&mut self, until: f64, sink: &mut dyn SimSink) {
        self.run_merged(until, sink, &mut std::collections::VecDeque::new());
    }

    /// Run every event with t < `until`, and hand each message of
    /// `inbox` (in the one-thread order, from other partitions) to its
    /// reader at its place among them.
    pub(crate) fn run_merged(
        &mut self,
        until: f64,
        sink: &mut dyn SimSink,
        inbox: &mut std::collections::VecDeque<Crossing>,
    ) {
        let (mut out, mut emits) = (Vec::new(), Vec::new());
        loop {
            let next = self.queue.peek().filter(|ev| ev.t < until);
            if let Some(m) = inbox.front() {
                let before = next.is_none_or(|ev| {
                    m.at.order(&Place {
                        t: ev.t,
                        class: ev.class,
                        node: ev.key,
                        sub: 0,
                    })
                    .is_lt()
                });
                if m.at.t < until && before {
                    let m = inbox.pop_front().expect("front checked");
                    self.take_crossing(m, sink);
                    continue;
                }
            }
            if self.fault.is_some() || !self.queue.peek().is_some_and(|ev| ev.t < until) {
                break;
            }
            let ev = self.queue.pop().expect("peeked");
            let i = ev.node;
            self.now_at = Place {
                t: ev.t,
                class: ev.class,
                node: ev.key,
                sub: 0,
            };
            out.clear();
            if ev.class == 0 {
                let n = &mut self.nodes[i];
                for (k, l) in n.live.iter_mut().enumerate() {
                    match l.check(ev.t) {
                        LivelinessChange::Same => {}
                        LivelinessChange::WentStale { .. } => n.logic.on_stale(k, true),
                        LivelinessChange::Recovered { .. } => n.logic.on_stale(k, false),
                    }
                }
                self.nodes[i].logic.on_tick(ev.t, &mut out);
                if let Some(f) = self.nodes[i].logic.fault() {
                    self.fault = Some(format!(
                        "node {} failed at t = {:.4} s: {f}",
                        self.nodes[i].name, ev.t
                    ));
                    break;
                }
                let n = &mut self.nodes[i];
                n.tick += 1;
                let next = n
                    .logic
                    .timing()
                    .expect("ticking node is periodic")
                    .tick(n.tick);
                self.push(next, 0, i);
            } else {
                match self.nodes[i].logic.next_due() {
                    Some(d) if d <= ev.t => self.nodes[i].logic.on_due(ev.t, &mut out),
                    _ => continue, // stale wake-up
                }
                if let Some(f) = self.nodes[i].logic.fault() {
                    self.fault = Some(format!(
                        "node {} failed at t = {:.4} s: {f}",
                        self.nodes[i].name, ev.t
                    ));
                    break;
                }
                if let Some(d) = self.nodes[i].logic.next_due() {
                    self.push(d, 1, i);
                }
            }
            if self.placed && ev.t < self.stepped_to && !out.is_empty() {
                // (partitioned: a message taken late was due before the
                // window it came in had been stepped)
                self.fault = Some(format!(
                    "partitioned stepping: node {} publishes at t = {:.6} s, inside a window already stepped: a message it was handed late was due before the window's end (its stamp lags its publication by more than its route's smallest delay); run with --threads 1",
                    self.nodes[i].name, ev.t
                ));
                break;
            }
            // swapped, not taken: both buffers keep their capacity
            std::mem::swap(&mut out, &mut emits);
            self.touch(i);
            for (k, e) in emits.drain(..).enumerate() {
                self.publish(i, ev.t, k, e, sink);
            }
            self.flush_touched(sink);
        }
        // (the event popped at `until` or later stays for the next call)
        self.stepped_to = self.stepped_to.max(until);
    }

    /// Records come from the node that ran and the readers it fed (asking
    /// all N nodes after every event made sim quadratic).
    fn flush_touched(&mut self, sink: &mut dyn SimSink) {
        let touched = std::mem::take(&mut self.touched);
        for &n in &touched {
            self.is_touched[n] = false;
            self.flush_node_records(n, sink);
        }
        self.touched = touched;
        self.touched.clear();
    }

    /// A message from another partition, at its place.
    fn take_crossing(&mut self, m: Crossing, sink: &mut dyn SimSink) {
        self.now_at = m.at;
        let (j, input) = (m.node, m.input);
        let due = m.env.due;
        let before = self.reader_before(j);
        let got = self.nodes[j].logic.on_message_owned(m.at.t, input, m.env);
        self.reader_after(j, input, due, m.at.sub, before, got, sink);
        self.flush_touched(sink);
    }

    /// Messages from other partitions published before [`Self::stepped_to`]
    /// (the lookahead: each is due no earlier than that), handed over in
    /// their order. A node that then publishes something at a time before
    /// it breaks the one-thread order: the run stops, saying so
    /// ([`Self::run_merged`]). (A wake-up before it that publishes
    /// nothing is what the one-thread run does too: a sample-and-hold
    /// route counts the hold instants it passed while empty.)
    pub(crate) fn take_late(&mut self, msgs: Vec<Crossing>, sink: &mut dyn SimSink) {
        for m in msgs {
            if self.fault.is_some() {
                return;
            }
            self.take_crossing(m, sink);
        }
    }

    fn flush_node_records(&mut self, i: usize, sink: &mut dyn SimSink) {
        let n = &mut self.nodes[i];
        n.logic.take_records_into(&mut self.records);
        if !self.records.is_empty() {
            if let Some(routes) = &n.part_ports {
                // a part's records name its routes as the whole node does
                for r in &mut self.records {
                    r.route = routes[r.route];
                }
            }
            if self.placed {
                sink.at(Place {
                    sub: Place::RECORDS,
                    ..self.now_at
                });
            }
            sink.packets(&n.name, &self.records);
            self.records.clear();
        }
    }

    fn flush_records(&mut self, sink: &mut dyn SimSink) {
        for i in 0..self.nodes.len() {
            self.now_at = Place {
                t: f64::INFINITY,
                class: 2,
                node: self.nodes[i].key,
                sub: 0,
            };
            self.flush_node_records(i, sink);
        }
    }

    /// End of the run: every node accounts for what it still holds; returns
    /// each node's own report.
    /// Inputs that went stale during the run: (node, input port, times,
    /// seconds stale in all), the stale spells still open closed at `end`.
    pub fn stale_inputs(&mut self, end: f64) -> Vec<(String, String, u64, f64)> {
        let mut out = Vec::new();
        for n in &mut self.nodes {
            for (k, l) in n.live.iter_mut().enumerate() {
                l.finish(end);
                if l.events > 0 {
                    out.push((n.name.clone(), n.inputs[k].clone(), l.events, l.stale_s));
                }
            }
        }
        out
    }

    pub fn finish(&mut self, sink: &mut dyn SimSink) -> Vec<(String, serde_json::Value)> {
        for n in &mut self.nodes {
            n.logic.finish();
        }
        self.flush_records(sink);
        self.nodes
            .iter()
            .map(|n| (n.name.clone(), n.logic.report()))
            .collect()
    }

    fn publish(&mut self, i: usize, now: f64, k: usize, e: Emit, sink: &mut dyn SimSink) {
        let refuse_at = self.placed.then_some(Place {
            sub: 2 * k as u64 + 1,
            ..self.now_at
        });
        let (port, env) = {
            let n = &mut self.nodes[i];
            match e {
                Emit::Body { port, body } => {
                    let env = Envelope::from(n.seq[port], n.sender.clone(), now, body);
                    n.seq[port] += 1;
                    (port, env)
                }
                Emit::Stamped { port, body, stamp } => {
                    let env = Envelope::from(n.seq[port], n.sender.clone(), stamp, body);
                    n.seq[port] += 1;
                    (port, env)
                }
                Emit::Forward { port, env } => (port, env),
                // no logic is given bytes here (`sim` decodes nothing),
                // but one that emits them is still read right
                Emit::Bytes { port, bytes, .. } => match Envelope::decode(&bytes) {
                    Ok(env) => (port, env),
                    Err(e) => {
                        let (pname, _) = &n.outputs[port];
                        if let Some(p) = refuse_at {
                            sink.at(p);
                        }
                        sink.refused(&n.name, pname, &format!("undecodable bytes: {e}"));
                        return;
                    }
                },
            }
        };
        // its place among the event's calls: a part of a channel publishes
        // route r's deliveries where the whole channel does, in route order
        let whole_port = self.nodes[i].part_ports.as_ref().map_or(port, |p| p[port]);
        let sub = 2 * self.nodes[i].part_ports.as_ref().map_or(k, |_| whole_port) as u64;
        {
            let n = &self.nodes[i];
            let (pname, key) = &n.outputs[port];
            if self.placed {
                sink.at(Place { sub, ..self.now_at });
            }
            sink.published_slot(n.slot + whole_port, &n.name, pname, key, now, &env);
        }
        self.messages += 1;
        let due = env.due;
        let n_readers = self.nodes[i].readers[port].len();
        let remotes = self.nodes[i].remote[port].len();
        // readers in other partitions get a copy each, but the last one
        // the envelope itself where no reader here wants it (a vehicle's
        // state, read only by the coordinator's part of the channel)
        let copies = if n_readers == 0 {
            remotes.saturating_sub(1)
        } else {
            remotes
        };
        let at = Place {
            sub: sub + 1,
            ..self.now_at
        };
        let crossing = |r: &Remote, env: Envelope| Crossing {
            at,
            part: r.part,
            node: r.node,
            input: r.input,
            env,
        };
        for r in 0..copies {
            let c = crossing(&self.nodes[i].remote[port][r], env.clone());
            self.outbox.push(c);
        }
        if copies < remotes {
            let c = crossing(&self.nodes[i].remote[port][copies], env);
            self.outbox.push(c);
            return;
        }
        // the last reader is handed the envelope itself (a channel queues
        // it without a copy); the ones before it are lent it. (It was held
        // in an Option taken at the last reader: each message's ~270-byte
        // envelope was then copied in and out of it, 10 % of `sim`.)
        let Some(last) = n_readers.checked_sub(1) else {
            return;
        };
        for r in 0..last {
            let (j, input) = self.nodes[i].readers[port][r];
            let before = self.reader_before(j);
            let got = self.nodes[j].logic.on_message(now, input, &env);
            self.reader_after(j, input, due, sub + 1, before, got, sink);
        }
        let (j, input) = self.nodes[i].readers[port][last];
        let before = self.reader_before(j);
        let got = self.nodes[j].logic.on_message_owned(now, input, env);
        self.reader_after(j, input, due, sub + 1, before, got, sink);
    }

    /// Reader `j` is about to be given a message: it was touched, and its
    /// next due time before.
    fn reader_before(&mut self, j: usize) -> Option<f64> {
        self.touch(j);
        self.nodes[j].logic.next_due()
    }

    /// Node `j` ran or received in the current event.
    fn touch(&mut self, j: usize) {
        if !self.is_touched[j] {
            self.is_touched[j] = true;
            self.touched.push(j);
        }
    }

    /// Reader `j` took (or refused, a call placed at `sub`) a message on
    /// `input`: its liveliness, and a wake-up if it is now due earlier.
    #[allow(clippy::too_many_arguments)]
    fn reader_after(
        &mut self,
        j: usize,
        input: usize,
        due: f64,
        sub: u64,
        before: Option<f64>,
        got: Result<(), String>,
        sink: &mut dyn SimSink,
    ) {
        match got {
            Ok(()) => self.nodes[j].live[input].arrived(due),
            Err(why) => {
                if self.placed {
                    sink.at(Place { sub, ..self.now_at });
                }
                let n = &self.nodes[j];
                sink.refused(&n.name, &n.inputs[input], &why);
            }
        }
        if let Some(d) = self.nodes[j].logic.next_due() {
            if before.is_none_or(|b| d < b) {
                self.push(d, 1, j);
            }
        }
    }
}
