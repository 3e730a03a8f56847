//! `sim --threads N`: the graph stepped in partitions on N threads, with
//! the one-thread run's results bit for bit.
//!
//! Conservative windows (Chandy-Misra-Bryant with a global lookahead):
//! every partition steps the events of a window [E_{k-1}, E_k) at once,
//! on whichever thread takes it (up to [`PARTS_PER_THREAD`] partitions a
//! thread, so that the threads' loads even out). What crosses from one partition to another is a message into
//! a channel's route that delays it by at least the window's length L:
//! the channel is stepped in parts ([`KindSpec::parts_by_routes`]), each
//! part with the readers of its routes, so the edge with the lookahead is
//! sender -> part and part -> reader stays inside a partition. A message
//! published at t in window k cannot be due before t + L >= E_k, so the
//! part takes the window's messages once the window is stepped (before
//! window k+1), in the one-thread order, and nothing it delivers changes:
//! a channel's route queues a message, and its deliveries before t + L
//! do not depend on it. (A message due before its part's window end
//! anyway, a stamp lagging its publication, stops the run, saying so.)
//!
//! Every other edge (a node reading another directly, a route without a
//! positive smallest delay, a channel that cannot be split: a shared
//! network, an energy port) joins its ends in one partition. Nodes whose
//! outputs nobody stepped in a partition reads (monitors, loggers: the
//! *trailing* nodes) step one window behind, as a partition of their
//! own, with every message they read handed over at its exact place
//! among their events. The components are spread over the partitions by
//! their load (largest first, to the least loaded); each window the
//! threads take the partitions' steps from one queue, the longest of the
//! last window first.
//!
//! The sink sees every call the one-thread run makes, in its order: each
//! partition logs its calls with their place ([`Place`]), and a window's
//! calls are sorted (stably) by place and replayed on the calling thread
//! once every partition has stepped past the window, while the next
//! window steps.
//!
//! [`KindSpec::parts_by_routes`]: crate::graph::KindSpec::parts_by_routes

use super::{Crossing, Member, NamedCall, PartSink, Place, Remote, SimSink, Simulator};
use crate::graph::Graph;
use crate::msg::Envelope;
use crate::net::PacketRecord;
use std::collections::{BTreeMap, VecDeque};
use std::sync::mpsc::{channel, Receiver, Sender};

/// Windows shorter than this do not pay their hand-over: the graph steps
/// on one thread.
const MIN_WINDOW: f64 = 1e-3;

/// Partitions per thread where the graph has the components for them.
/// The threads take the partitions' steps from one queue, the longest
/// first, so many small partitions even out what each thread does, and
/// each thread works on fewer agents' state at a time. Measured,
/// formation_n at N = 1024 on 2 threads (3.2 s, alternating runs): 2
/// partitions 4.3-4.7 s of wall time and 7.7 s of the threads' stepping,
/// 32 partitions 3.2-3.4 s and 5.4-5.8 s, 128 partitions 3.6 s and 5.8 s
/// (one thread does the work in about 4.5 s, and 32 partitions on one
/// thread take as long). At N = 64, 4 to 32 partitions alike, all faster
/// than 2 (docs/internals/performance.md).
pub const PARTS_PER_THREAD: usize = 16;

/// A sink call, kept for its replay.
enum Call {
    Slot {
        slot: usize,
        now: f64,
        env: Envelope,
    },
    Named(NamedCall),
}

/// A partition's sink: its calls with their places.
#[derive(Default)]
struct Log {
    place: Option<Place>,
    calls: Vec<(Place, Call)>,
}

impl Log {
    fn push(&mut self, c: Call) {
        let p = self.place.expect("a partition places every call");
        self.calls.push((p, c));
    }
}

impl SimSink for Log {
    fn at(&mut self, place: Place) {
        self.place = Some(place);
    }
    fn published(&mut self, node: &str, port: &str, key: &str, now: f64, env: &Envelope) {
        self.push(Call::Named(NamedCall::published(node, port, key, now, env)));
    }
    fn published_slot(
        &mut self,
        slot: usize,
        _node: &str,
        _port: &str,
        _key: &str,
        now: f64,
        env: &Envelope,
    ) {
        self.push(Call::Slot {
            slot,
            now,
            env: env.clone(),
        });
    }
    fn refused(&mut self, node: &str, port: &str, why: &str) {
        self.push(Call::Named(NamedCall::refused(node, port, why)));
    }
    fn packets(&mut self, node: &str, recs: &[PacketRecord]) {
        self.push(Call::Named(NamedCall::packets(node, recs)));
    }
}

/// Sort `msgs` stably by their places, moving each message once: the
/// order of a stable sort of the messages themselves (equal places keep
/// the order they came in), found on their indices. A window's list is a
/// run per partition it came from, each already in order; a crossing
/// holds a whole envelope (some 300 bytes), which a merge sort of the
/// list would move once per pass.
fn put_in_order(msgs: &mut Vec<Crossing>) {
    if msgs.windows(2).all(|w| w[0].at.order(&w[1].at).is_le()) {
        return;
    }
    let mut idx: Vec<u32> = (0..msgs.len() as u32).collect();
    idx.sort_by(|&a, &b| msgs[a as usize].at.order(&msgs[b as usize].at));
    let mut old: Vec<Option<Crossing>> = msgs.drain(..).map(Some).collect();
    msgs.extend(idx.iter().filter_map(|&i| old[i as usize].take()));
}

/// Replay `calls` into `sink`, sorted by place.
fn replay(
    mut calls: Vec<(Place, Call)>,
    slots: &[(String, String, String)],
    sink: &mut dyn SimSink,
) {
    calls.sort_by(|a, b| a.0.order(&b.0));
    for (_, c) in calls {
        match c {
            Call::Slot { slot, now, env } => {
                let (node, port, key) = &slots[slot];
                sink.published_slot(slot, node, port, key, now, &env);
            }
            Call::Named(c) => c.replay(sink),
        }
    }
}

/// Union-find over the graph's nodes and channel routes.
struct Sets(Vec<usize>);

impl Sets {
    fn find(&mut self, mut a: usize) -> usize {
        while self.0[a] != a {
            self.0[a] = self.0[self.0[a]];
            a = self.0[a];
        }
        a
    }
    fn union(&mut self, a: usize, b: usize) {
        let (a, b) = (self.find(a), self.find(b));
        if a != b {
            self.0[a.max(b)] = a.min(b);
        }
    }
}

/// How a graph is stepped in partitions.
struct Plan {
    /// Per partition (the trailing one last, if any): its members.
    parts: Vec<Vec<Member>>,
    trailing: bool,
    lookahead: f64,
}

/// The smallest delay route `r` gives every message, less a margin for
/// the hold's rounding; 0 when it has none (jitter, a shared network).
fn route_lookahead(r: &crate::net::Route) -> f64 {
    if r.imp.jitter.is_some() || r.net.is_some() {
        return 0.0;
    }
    (r.imp.delay.min_delay() - 4.0 * crate::net::staleness::TIME_EPS).max(0.0)
}

fn plan(graph: &Graph, threads: usize) -> Option<Plan> {
    let n = graph.nodes.len();
    let outputs: Vec<Vec<String>> = graph
        .nodes
        .iter()
        .map(|s| s.outputs().into_iter().map(|(_, k)| k).collect())
        .collect();
    let mut readers: BTreeMap<&str, Vec<usize>> = BTreeMap::new();
    let inputs: Vec<Vec<String>> = graph
        .nodes
        .iter()
        .map(|s| s.input_keys().into_iter().map(|(_, k)| k).collect())
        .collect();
    for (i, keys) in inputs.iter().enumerate() {
        for k in keys {
            let v = readers.entry(k.as_str()).or_default();
            if v.last() != Some(&i) {
                v.push(i);
            }
        }
    }
    let routes: Vec<&[crate::net::Route]> =
        graph.nodes.iter().map(|s| s.kind.spec().routes()).collect();
    let split: Vec<bool> = (0..n)
        .map(|i| {
            !routes[i].is_empty()
                && graph.nodes[i]
                    .kind
                    .spec()
                    .parts_by_routes(&graph.nodes[i], &[(0..routes[i].len()).collect()])
                    .is_some()
        })
        .collect();
    // units: the nodes, then every route of a channel stepped in parts
    let mut route_unit: Vec<Vec<usize>> = vec![Vec::new(); n];
    let mut units = n;
    for i in (0..n).filter(|&i| split[i]) {
        route_unit[i] = (units..units + routes[i].len()).collect();
        units += routes[i].len();
    }
    // who publishes a key, as units
    let mut publishers: BTreeMap<&str, Vec<usize>> = BTreeMap::new();
    for i in 0..n {
        for (k, key) in outputs[i].iter().enumerate() {
            let u = if split[i] { route_unit[i][k] } else { i };
            publishers.entry(key.as_str()).or_default().push(u);
        }
    }
    // trailing: not a channel, and every reader of its outputs trailing
    let mut trailing: Vec<bool> = (0..n).map(|i| routes[i].is_empty()).collect();
    loop {
        let mut changed = false;
        for i in 0..n {
            if trailing[i]
                && outputs[i].iter().any(|k| {
                    readers
                        .get(k.as_str())
                        .is_some_and(|rs| rs.iter().any(|&j| !trailing[j]))
                })
            {
                trailing[i] = false;
                changed = true;
            }
        }
        if !changed {
            break;
        }
    }
    let mut sets = Sets((0..units).collect());
    let mut crossing: Vec<(usize, usize, f64)> = Vec::new(); // (sender unit, route unit, lookahead)
    for i in (0..n).filter(|&i| !trailing[i]) {
        if split[i] {
            for (r, route) in routes[i].iter().enumerate() {
                let u = route_unit[i][r];
                // (a channel stepped in parts that reads this route's
                // output is joined through its own routes' senders)
                let rs: Vec<usize> = readers
                    .get(route.to.as_str())
                    .map(|v| {
                        v.iter()
                            .copied()
                            .filter(|&j| !trailing[j] && !split[j])
                            .collect()
                    })
                    .unwrap_or_default();
                let senders = publishers
                    .get(route.from.as_str())
                    .cloned()
                    .unwrap_or_default();
                for &j in &rs {
                    sets.union(u, j);
                }
                let la = route_lookahead(route);
                if rs.is_empty() || la <= 0.0 || senders.len() != 1 {
                    for s in senders {
                        sets.union(u, s);
                    }
                } else {
                    crossing.push((senders[0], u, la));
                }
            }
            continue;
        }
        for key in &outputs[i] {
            for &j in readers.get(key.as_str()).into_iter().flatten() {
                if !trailing[j] && !split[j] {
                    sets.union(i, j);
                }
            }
        }
    }
    // the components, heaviest first, each to the least loaded partition
    let rate = |i: usize| graph.nodes[i].rate.unwrap_or(0.0);
    let mut weight: BTreeMap<usize, f64> = BTreeMap::new();
    for i in (0..n).filter(|&i| !trailing[i]) {
        if split[i] {
            for (r, route) in routes[i].iter().enumerate() {
                let from = publishers.get(route.from.as_str());
                let w = from
                    .and_then(|v| v.first())
                    .filter(|&&s| s < n)
                    .map_or(1.0, |&s| rate(s));
                *weight.entry(sets.find(route_unit[i][r])).or_default() += w;
            }
        } else {
            // a loop's work grows with what it reads
            let w = rate(i) * (1.0 + inputs[i].len() as f64) + 1.0;
            *weight.entry(sets.find(i)).or_default() += w;
        }
    }
    let mut comps: Vec<(usize, f64)> = weight.into_iter().collect();
    comps.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    let bins = threads.min(comps.len());
    if bins < 2 {
        return None;
    }
    let mut load = vec![0.0f64; bins];
    let mut bin_of: BTreeMap<usize, usize> = BTreeMap::new();
    for (root, w) in comps {
        let b = (0..bins)
            .min_by(|&a, &b| load[a].total_cmp(&load[b]).then(a.cmp(&b)))
            .expect("bins >= 2");
        load[b] += w;
        bin_of.insert(root, b);
    }
    let mut part_of_unit = |u: usize| bin_of[&sets.find(u)];
    let lookahead = crossing
        .iter()
        .filter(|(s, u, _)| part_of_unit(*s) != part_of_unit(*u))
        .map(|c| c.2)
        .fold(f64::INFINITY, f64::min);
    if lookahead < MIN_WINDOW {
        return None;
    }
    // the members of each partition, in the graph's order
    let mut parts: Vec<Vec<Member>> = (0..bins).map(|_| Vec::new()).collect();
    let mut tail = Vec::new();
    for (i, spec) in graph.nodes.iter().enumerate() {
        if trailing[i] {
            tail.push(Member {
                key: i as u32,
                spec: spec.clone(),
                part_routes: None,
            });
            continue;
        }
        if !split[i] {
            parts[part_of_unit(i)].push(Member {
                key: i as u32,
                spec: spec.clone(),
                part_routes: None,
            });
            continue;
        }
        let mut groups: Vec<(usize, Vec<usize>)> = Vec::new();
        for (r, &u) in route_unit[i].iter().enumerate() {
            let b = part_of_unit(u);
            match groups.iter_mut().find(|g| g.0 == b) {
                Some(g) => g.1.push(r),
                None => groups.push((b, vec![r])),
            }
        }
        if groups.len() == 1 {
            parts[groups[0].0].push(Member {
                key: i as u32,
                spec: spec.clone(),
                part_routes: None,
            });
            continue;
        }
        let idx: Vec<Vec<usize>> = groups.iter().map(|g| g.1.clone()).collect();
        let specs = spec.kind.spec().parts_by_routes(spec, &idx)?;
        for ((b, routes), s) in groups.into_iter().zip(specs) {
            parts[b].push(Member {
                key: i as u32,
                spec: s,
                part_routes: Some(routes),
            });
        }
    }
    let trailing = !tail.is_empty();
    if trailing {
        parts.push(tail);
    }
    Some(Plan {
        parts,
        trailing,
        lookahead,
    })
}

/// A graph stepped in partitions on threads of their own ([`self`]).
pub struct Partitioned {
    sims: Vec<Simulator>,
    /// The last of `sims` steps the trailing nodes.
    trailing: bool,
    /// The windows' length (s).
    pub lookahead: f64,
    /// Per partition, per member: its node's number and, for a part, its
    /// routes in the whole node.
    members: Vec<Vec<(u32, Option<Vec<usize>>)>>,
    names: Vec<String>,
    /// Per publisher slot: (node, port, key).
    slots: Vec<(String, String, String)>,
    pub messages: u64,
    pub fault: Option<String>,
    /// Per partition (the trailing one last): the wall time its thread
    /// spent stepping (s), the rest of the run it waited for the others
    /// or for the next window. How evenly the plan spread the work.
    pub busy_s: Vec<f64>,
    /// The windows stepped.
    pub windows: u64,
    /// The wall time the calling thread spent handing messages over and
    /// replaying calls into the sink (s), not waiting for the partitions.
    pub main_busy_s: f64,
    /// Threads the partitions are stepped on.
    threads: usize,
}

/// One partition, with what it needs to step: handed to whichever
/// thread takes it, and back.
struct Lane<'a> {
    part: usize,
    sim: &'a mut Simulator,
    fork: Option<Box<dyn PartSink>>,
}

/// A partition's step: the late messages of the last window (main
/// partitions) or the window's messages at their places (the trailing
/// one), then its events up to `end`.
struct Task<'a> {
    lane: Lane<'a>,
    end: f64,
    late: Vec<Crossing>,
    exact: Vec<Crossing>,
}

struct Done<'a> {
    /// The partition, back, and how long it stepped the window.
    lane: Lane<'a>,
    busy: std::time::Duration,
    calls: Vec<(Place, Call)>,
    outbox: Vec<Crossing>,
    fault: Option<String>,
}

/// A thread stepping the partitions it takes from `tasks`, one at a
/// time, until the run drops the queue. A partition with a sink of its
/// own (`fork`, [`SimSink::fork`]) calls that one and logs nothing.
/// Which thread steps a partition changes nothing it computes.
fn worker<'a>(tasks: &std::sync::Mutex<Receiver<Task<'a>>>, done: Sender<Done<'a>>) {
    loop {
        let task = match tasks.lock() {
            Ok(rx) => rx.recv(),
            Err(_) => return,
        };
        let Ok(Task {
            mut lane,
            end,
            late,
            exact,
        }) = task
        else {
            return;
        };
        let start = std::time::Instant::now();
        let mut log = Log::default();
        let sink: &mut dyn SimSink = match lane.fork.as_mut() {
            Some(f) => f.as_mut(),
            None => &mut log,
        };
        let sim = &mut *lane.sim;
        sim.take_late(late, sink);
        if sim.fault.is_none() {
            sim.run_merged(end, sink, &mut VecDeque::from(exact));
        }
        let d = Done {
            outbox: std::mem::take(&mut sim.outbox),
            fault: sim.fault.clone(),
            busy: start.elapsed(),
            calls: log.calls,
            lane,
        };
        if done.send(d).is_err() {
            return;
        }
    }
}

impl Partitioned {
    /// `graph` on `threads` threads (at least 2), in up to
    /// [`PARTS_PER_THREAD`] partitions a thread (and a trailing one), or
    /// `None` if it does not split so: one thread, one component, a
    /// window shorter than [`MIN_WINDOW`].
    pub fn new(graph: &Graph, threads: usize) -> Result<Option<Self>, String> {
        if threads < 2 {
            return Ok(None);
        }
        Self::with_parts(graph, threads * PARTS_PER_THREAD, threads)
    }

    /// `graph` in up to `parts` partitions (and a trailing one), stepped
    /// on `threads` threads, or `None` if it does not split into two.
    pub fn with_parts(graph: &Graph, parts: usize, threads: usize) -> Result<Option<Self>, String> {
        let Some(plan) = plan(graph, parts) else {
            return Ok(None);
        };
        // every member's inputs, by key: (partition, index, input)
        let mut subs: BTreeMap<String, Vec<(usize, usize, usize)>> = BTreeMap::new();
        for (p, ms) in plan.parts.iter().enumerate() {
            for (m, mem) in ms.iter().enumerate() {
                for (k, (_, key)) in mem.spec.input_keys().into_iter().enumerate() {
                    subs.entry(key).or_default().push((p, m, k));
                }
            }
        }
        let mut sims = Vec::with_capacity(plan.parts.len());
        let mut members = Vec::new();
        for (p, ms) in plan.parts.into_iter().enumerate() {
            let keys: Vec<Vec<String>> = ms
                .iter()
                .map(|m| match &m.part_routes {
                    None => m.spec.outputs().into_iter().map(|(_, k)| k).collect(),
                    Some(r) => {
                        let whole = graph.nodes[m.key as usize].outputs();
                        r.iter().map(|&i| whole[i].1.clone()).collect()
                    }
                })
                .collect();
            members.push(ms.iter().map(|m| (m.key, m.part_routes.clone())).collect());
            let remote = |m: usize, k: usize| -> Vec<Remote> {
                subs.get(&keys[m][k])
                    .into_iter()
                    .flatten()
                    .filter(|s| s.0 != p)
                    .map(|&(part, node, input)| Remote { part, node, input })
                    .collect()
            };
            let mut sim = Simulator::build(graph, ms, &remote)?;
            sim.placed = true;
            sims.push(sim);
        }
        let slots = graph
            .nodes
            .iter()
            .flat_map(|n| {
                n.outputs()
                    .into_iter()
                    .map(|(port, key)| (n.name.clone(), port, key))
            })
            .collect();
        Ok(Some(Partitioned {
            sims,
            trailing: plan.trailing,
            lookahead: plan.lookahead,
            members,
            names: graph.nodes.iter().map(|n| n.name.clone()).collect(),
            slots,
            messages: 0,
            fault: None,
            busy_s: Vec::new(),
            windows: 0,
            main_busy_s: 0.0,
            threads,
        }))
    }

    /// Partitions stepped in parallel (the trailing one not counted).
    pub fn partitions(&self) -> usize {
        self.sims.len() - usize::from(self.trailing)
    }

    /// Nodes (or parts of them) in each partition, the trailing one last.
    pub fn sizes(&self) -> Vec<usize> {
        self.members.iter().map(Vec::len).collect()
    }

    /// Whether the last partition holds trailing nodes.
    pub fn has_trailing(&self) -> bool {
        self.trailing
    }

    /// [`Simulator::expected_rows`] of the whole graph.
    pub fn expected_rows(&self, until: f64) -> Vec<(String, String, usize)> {
        let mut nodes: Vec<&super::SimNode> =
            self.sims.iter().flat_map(|s| s.nodes.iter()).collect();
        nodes.sort_by_key(|n| n.key);
        super::expected_rows(nodes.into_iter(), until)
    }

    /// Step every event with t < `until` (once per run), every call on
    /// `sink` in the one-thread order.
    pub fn run(&mut self, until: f64, sink: &mut dyn SimSink) {
        let parts = self.sims.len();
        let main = parts - usize::from(self.trailing);
        let slots = &self.slots;
        let lookahead = self.lookahead;
        let has_trailing = self.trailing;
        let started = std::time::Instant::now();
        let mut waited = std::time::Duration::ZERO;
        let (fault, busy, windows) = std::thread::scope(|sc| {
            let (done_tx, done_rx) = channel::<Done>();
            let (task_tx, task_rx) = channel::<Task>();
            // a sink per partition where the sink can be split so
            let forks: Option<Vec<Box<dyn PartSink>>> = (0..parts).map(|_| sink.fork()).collect();
            let mut forks = forks.map(|v| v.into_iter().map(Some).collect::<Vec<_>>());
            let mut lanes: Vec<Option<Lane>> = self
                .sims
                .iter_mut()
                .enumerate()
                .map(|(part, sim)| {
                    let fork = forks.as_mut().and_then(|f| f[part].take());
                    Some(Lane { part, sim, fork })
                })
                .collect();
            // threads take the partitions' steps from one queue, the
            // longest of the last window first
            let tasks = std::sync::Arc::new(std::sync::Mutex::new(task_rx));
            let threads = self.threads.clamp(1, parts);
            let mut handles = Vec::new();
            for t in 0..threads {
                let (done, tasks) = (done_tx.clone(), tasks.clone());
                let h = std::thread::Builder::new()
                    .name(format!("sim-part-{t}"))
                    .spawn_scoped(sc, move || worker(&tasks, done))
                    .expect("a thread for partitions");
                handles.push(h);
            }
            drop(done_tx);
            let mut last_busy = vec![std::time::Duration::ZERO; parts];
            let mut late: Vec<Vec<Crossing>> = (0..parts).map(|_| Vec::new()).collect();
            let mut exact: Vec<Crossing> = Vec::new();
            // calls of windows not yet complete, and the windows' ends
            let mut pending: Vec<(Place, Call)> = Vec::new();
            let mut ready: Vec<(Place, Call)> = Vec::new();
            let (mut prev_end, mut k, mut last) = (0.0f64, 1u64, false);
            let mut fault: Option<String> = None;
            let (mut busy, mut windows) = (vec![std::time::Duration::ZERO; parts], 0u64);
            loop {
                // the last step steps no event: it hands over the last
                // window's messages (and steps it for the trailing nodes)
                let end = if last {
                    until
                } else {
                    (k as f64 * lookahead).min(until)
                };
                let mut order: Vec<usize> = (0..parts).collect();
                order.sort_by(|&a, &b| last_busy[b].cmp(&last_busy[a]).then(a.cmp(&b)));
                for p in order {
                    let trailing = has_trailing && p == main;
                    let task = Task {
                        lane: lanes[p].take().expect("every partition is back"),
                        // the trailing nodes step one window behind
                        end: if trailing { prev_end } else { end },
                        late: std::mem::take(&mut late[p]),
                        exact: if trailing {
                            std::mem::take(&mut exact)
                        } else {
                            Vec::new()
                        },
                    };
                    let _ = task_tx.send(task);
                }
                // while they step: the window that is complete
                replay(std::mem::take(&mut ready), slots, sink);
                let mut got = 0;
                while got < parts {
                    let asked = std::time::Instant::now();
                    let d = done_rx.recv();
                    waited += asked.elapsed();
                    let Ok(d) = d else {
                        break;
                    };
                    got += 1;
                    let p = d.lane.part;
                    busy[p] += d.busy;
                    last_busy[p] = d.busy;
                    lanes[p] = Some(d.lane);
                    if fault.is_none() {
                        fault = d.fault;
                    }
                    pending.extend(d.calls);
                    for c in d.outbox {
                        if has_trailing && c.part == main {
                            exact.push(c);
                        } else {
                            late[c.part].push(c);
                        }
                    }
                }
                // messages from several partitions, in the one-thread order
                for l in &mut late {
                    put_in_order(l);
                }
                put_in_order(&mut exact);
                // every call placed before the last window's start is in
                let (now_ready, still): (Vec<_>, Vec<_>) = std::mem::take(&mut pending)
                    .into_iter()
                    .partition(|(p, _)| last || p.t < prev_end);
                ready = now_ready;
                pending = still;
                if fault.is_some() || last {
                    break;
                }
                windows += 1;
                prev_end = end;
                k += 1;
                last = end >= until;
            }
            drop(task_tx);
            replay(ready, slots, sink);
            for h in handles {
                if let Err(p) = h.join() {
                    std::panic::resume_unwind(p);
                }
            }
            // the forks back in the partitions' order
            for f in lanes.into_iter().flatten().filter_map(|l| l.fork) {
                sink.join(f.into_any());
            }
            (fault, busy, windows)
        });
        self.busy_s = busy.iter().map(std::time::Duration::as_secs_f64).collect();
        self.windows = windows;
        self.main_busy_s = started.elapsed().saturating_sub(waited).as_secs_f64();
        self.messages = self.sims.iter().map(|s| s.messages).sum();
        self.fault = fault;
    }

    /// End of the run: every node's account, in the graph's order (a
    /// part's route statistics put back in their places in the node's).
    pub fn finish(&mut self, sink: &mut dyn SimSink) -> Vec<(String, serde_json::Value)> {
        let mut log = Log::default();
        let mut reports: BTreeMap<u32, Vec<PartReport>> = BTreeMap::new();
        for (p, sim) in self.sims.iter_mut().enumerate() {
            let r = sim.finish(&mut log);
            for ((key, routes), (_, v)) in self.members[p].iter().zip(r) {
                reports.entry(*key).or_default().push((routes.clone(), v));
            }
        }
        replay(log.calls, &self.slots, sink);
        reports
            .into_iter()
            .map(|(key, parts)| {
                let name = self.names[key as usize].clone();
                if parts.len() == 1 && parts[0].0.is_none() {
                    return (name, parts.into_iter().next().expect("one").1);
                }
                (name, merge_reports(parts))
            })
            .collect()
    }

    /// [`Simulator::stale_inputs`] over every partition, in the graph's
    /// order.
    pub fn stale_inputs(&mut self, end: f64) -> Vec<(String, String, u64, f64)> {
        let mut out: Vec<(u32, (String, String, u64, f64))> = Vec::new();
        for (p, sim) in self.sims.iter_mut().enumerate() {
            let keys: BTreeMap<&str, u32> = self.members[p]
                .iter()
                .map(|(k, _)| (self.names[*k as usize].as_str(), *k))
                .collect();
            for s in sim.stale_inputs(end) {
                out.push((keys.get(s.0.as_str()).copied().unwrap_or(u32::MAX), s));
            }
        }
        out.sort_by_key(|(k, _)| *k);
        out.into_iter().map(|(_, s)| s).collect()
    }
}

/// A member's report, with its routes in the whole node if a part.
type PartReport = (Option<Vec<usize>>, serde_json::Value);

/// A node's report from its parts' ([`KindSpec::parts_by_routes`]):
/// the first part's, with `"routes"` gathered in the node's order.
///
/// [`KindSpec::parts_by_routes`]: crate::graph::KindSpec::parts_by_routes
fn merge_reports(parts: Vec<PartReport>) -> serde_json::Value {
    let mut routes: BTreeMap<usize, serde_json::Value> = BTreeMap::new();
    let mut first = None;
    for (idx, mut v) in parts {
        if let (Some(idx), Some(serde_json::Value::Array(rs))) =
            (idx, v.get_mut("routes").map(serde_json::Value::take))
        {
            routes.extend(idx.into_iter().zip(rs));
        }
        first.get_or_insert(v);
    }
    let mut v = first.unwrap_or_default();
    if let Some(o) = v.as_object_mut() {
        o.insert(
            "routes".into(),
            serde_json::Value::Array(routes.into_values().collect()),
        );
    }
    v
}
