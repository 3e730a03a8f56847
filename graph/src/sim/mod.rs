//! Deterministic one-process execution of a graph in virtual time.
//!
//! Every node's logic is the object its binary would run; messages pass
//! with zero transport latency, channel deliveries happen exactly at their
//! due times, and ticks happen exactly at their deadlines. At equal times a
//! tick runs before a delivery, and ticks run in node order; the runtime
//! applies a message that arrived early by the same rule
//! (`node::applies_by`), so instants that coincide do not make a run
//! differ from `sim`.

mod pipe;
pub use pipe::run_piped;

use crate::graph::Graph;
use crate::msg::Envelope;
use crate::node::{build_logic, Emit, Liveliness, LivelinessChange, NodeLogic};
use std::cmp::Ordering;
use std::collections::{BTreeMap, BinaryHeap};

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
}

struct SimNode {
    name: String,
    /// `name`, shared by every envelope the node publishes.
    sender: std::sync::Arc<str>,
    logic: Box<dyn NodeLogic>,
    outputs: Vec<(String, String)>,
    /// Per output port: the (node, input) pairs subscribed to its key.
    readers: Vec<Vec<(usize, usize)>>,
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
    node: usize,
    order: u64,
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
            .then(o.node.cmp(&self.node))
            .then(o.order.cmp(&self.order))
    }
}

/// The simulator of one graph.
pub struct Simulator {
    nodes: Vec<SimNode>,
    queue: BinaryHeap<Event>,
    order: u64,
    pub messages: u64,
    /// Nodes that ran or received during the current event.
    touched: Vec<usize>,
    /// Scratch for the records a node hands over (kept: no allocation per
    /// event).
    records: Vec<crate::node::PacketRecord>,
    /// Why the run stopped early: a node's logic failed
    /// ([`crate::node::NodeLogic::fault`]).
    pub fault: Option<String>,
}

impl Simulator {
    pub fn new(graph: &Graph) -> Result<Self, String> {
        let mut nodes = Vec::new();
        let mut subscribers: BTreeMap<String, Vec<(usize, usize)>> = BTreeMap::new();
        for (i, spec) in graph.nodes.iter().enumerate() {
            let logic = build_logic(graph, &spec.name)?;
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
            let outputs = spec.outputs();
            let live = graph
                .input_deadlines(spec)
                .into_iter()
                .map(Liveliness::new)
                .collect();
            nodes.push(SimNode {
                live,
                name: spec.name.clone(),
                sender: spec.name.as_str().into(),
                seq: vec![0; outputs.len()],
                slot: nodes.iter().map(|n: &SimNode| n.outputs.len()).sum(),
                readers: Vec::new(),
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
        let mut s = Simulator {
            nodes,
            queue: BinaryHeap::new(),
            order: 0,
            messages: 0,
            touched: Vec::new(),
            records: Vec::new(),
            fault: None,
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
        let mut per_key: BTreeMap<&str, usize> = BTreeMap::new();
        let mut rows: Vec<Vec<usize>> = self
            .nodes
            .iter()
            .map(|n| vec![0; n.outputs.len()])
            .collect();
        for (i, n) in self.nodes.iter().enumerate() {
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
            for (i, n) in self.nodes.iter().enumerate() {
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
        self.nodes
            .iter()
            .zip(rows)
            .flat_map(|(n, r)| {
                n.outputs
                    .iter()
                    .zip(r)
                    .map(|((port, _), rows)| (n.name.clone(), port.clone(), rows))
            })
            .collect()
    }

    /// How many (node, output port) publishers the graph has.
    pub fn slots(&self) -> usize {
        self.nodes.iter().map(|n| n.outputs.len()).sum()
    }

    fn push(&mut self, t: f64, class: u8, node: usize) {
        self.order += 1;
        self.queue.push(Event {
            t,
            class,
            node,
            order: self.order,
        });
    }

    /// Run every event with t < `until`.
    pub fn run(&mut self, until: f64, sink: &mut dyn SimSink) {
        let (mut out, mut emits) = (Vec::new(), Vec::new());
        while let Some(ev) = self.queue.pop() {
            if ev.t >= until {
                break;
            }
            let i = ev.node;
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
            // swapped, not taken: both buffers keep their capacity
            std::mem::swap(&mut out, &mut emits);
            self.touched.push(i);
            for e in emits.drain(..) {
                self.publish(i, ev.t, e, sink);
            }
            // Records come from the node that ran and the readers it fed
            // (asking all N nodes after every event made sim quadratic).
            let touched = std::mem::take(&mut self.touched);
            for &n in &touched {
                self.flush_node_records(n, sink);
            }
            self.touched = touched;
            self.touched.clear();
        }
    }

    fn flush_node_records(&mut self, i: usize, sink: &mut dyn SimSink) {
        let n = &mut self.nodes[i];
        n.logic.take_records_into(&mut self.records);
        if !self.records.is_empty() {
            sink.packets(&n.name, &self.records);
            self.records.clear();
        }
    }

    fn flush_records(&mut self, sink: &mut dyn SimSink) {
        for i in 0..self.nodes.len() {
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

    fn publish(&mut self, i: usize, now: f64, e: Emit, sink: &mut dyn SimSink) {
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
                        sink.refused(&n.name, pname, &format!("undecodable bytes: {e}"));
                        return;
                    }
                },
            }
        };
        {
            let n = &self.nodes[i];
            let (pname, key) = &n.outputs[port];
            sink.published_slot(n.slot + port, &n.name, pname, key, now, &env);
        }
        self.messages += 1;
        let due = env.due;
        let n_readers = self.nodes[i].readers[port].len();
        // the last reader is handed the envelope itself (a channel queues
        // it without a copy); the ones before it are lent it. (It was held
        // in an Option taken at the last reader: each message's ~270-byte
        // envelope was then copied in and out of it, 10 % of `sim`.)
        let Some(last) = n_readers.checked_sub(1) else {
            return;
        };
        for k in 0..last {
            let (j, input) = self.nodes[i].readers[port][k];
            let before = self.reader_before(j);
            let got = self.nodes[j].logic.on_message(now, input, &env);
            self.reader_after(j, input, due, before, got, sink);
        }
        let (j, input) = self.nodes[i].readers[port][last];
        let before = self.reader_before(j);
        let got = self.nodes[j].logic.on_message_owned(now, input, env);
        self.reader_after(j, input, due, before, got, sink);
    }

    /// Reader `j` is about to be given a message: it was touched, and its
    /// next due time before.
    fn reader_before(&mut self, j: usize) -> Option<f64> {
        if !self.touched.contains(&j) {
            self.touched.push(j);
        }
        self.nodes[j].logic.next_due()
    }

    /// Reader `j` took (or refused) a message on `input`: its liveliness,
    /// and a wake-up if it is now due earlier.
    fn reader_after(
        &mut self,
        j: usize,
        input: usize,
        due: f64,
        before: Option<f64>,
        got: Result<(), String>,
        sink: &mut dyn SimSink,
    ) {
        match got {
            Ok(()) => self.nodes[j].live[input].arrived(due),
            Err(why) => {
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
