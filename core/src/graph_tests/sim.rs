use crate::graph::Graph;
use crate::msg::*;
use crate::sim::*;
use std::collections::BTreeMap;

#[derive(Default)]
struct Collect {
    last: BTreeMap<String, Envelope>,
    count: BTreeMap<String, usize>,
    refused: usize,
}
impl SimSink for Collect {
    fn published(&mut self, _n: &str, _p: &str, key: &str, _now: f64, env: &Envelope) {
        self.last.insert(key.to_string(), env.clone());
        *self.count.entry(key.to_string()).or_default() += 1;
    }
    fn refused(&mut self, _n: &str, _p: &str, _w: &str) {
        self.refused += 1;
    }
}

fn graph(sets: &[&str]) -> Graph {
    let src = include_str!("../../../launch/graphs/mrrc_manipulator.toml");
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    Graph::from_toml(
        &crate::kinds::builtin(),
        "mrrc_manipulator.toml",
        src,
        &sets,
    )
    .unwrap()
}

fn final_state(sets: &[&str], until: f64) -> (Vec<f64>, Vec<f64>, Collect) {
    let g = graph(sets);
    let mut sim = Simulator::new(&g).unwrap();
    let mut c = Collect::default();
    sim.run(until, &mut c);
    let crate::msg::Body::State { q, .. } = c.last["plant/state"].body.clone() else {
        panic!()
    };
    let crate::msg::Body::MrrcMonitor { q_m, .. } = c.last["controller/monitor"].body.clone()
    else {
        panic!()
    };
    (q, q_m, c)
}

/// Fig. 3.4: without the compensator q_m → q_d and q_m - q → q_m(0) - q(0)
/// = [1/2, π/4] (3.26).
#[test]
fn fig_3_4_offset_without_compensator() {
    let (q, q_m, c) = final_state(&["controller.compensator=false"], 120.0);
    let pi = std::f64::consts::PI;
    assert_eq!(c.refused, 0);
    assert!(
        (q_m[0] - pi).abs() < 0.02 && (q_m[1] - pi).abs() < 0.02,
        "q_m = {q_m:?}"
    );
    assert!(
        (q_m[0] - q[0] - 0.5).abs() < 0.02,
        "offset 1 = {}",
        q_m[0] - q[0]
    );
    assert!(
        (q_m[1] - q[1] - pi / 4.0).abs() < 0.02,
        "offset 2 = {}",
        q_m[1] - q[1]
    );
}

/// The simulator's size estimate covers what each publisher sends: one
/// message per tick of a periodic node; a channel's route what its input
/// receives (this graph's channel neither loses nor duplicates), less what
/// is still in flight at the end, and its energy report one per delivery.
#[test]
fn expected_rows_bound_the_published_counts() {
    let g = graph(&[]);
    let mut sim = Simulator::new(&g).unwrap();
    let expected = sim.expected_rows(g.duration);
    let mut c = Collect::default();
    sim.run(g.duration, &mut c);
    let keys: BTreeMap<(String, String), String> = g
        .nodes
        .iter()
        .flat_map(|n| {
            n.outputs()
                .into_iter()
                .map(|(p, k)| ((n.name.clone(), p), k))
        })
        .collect();
    assert_eq!(expected.len(), keys.len());
    for (node, port, rows) in expected {
        let got = c
            .count
            .get(&keys[&(node.clone(), port.clone())])
            .copied()
            .unwrap_or(0);
        assert!(got <= rows, "{node}.{port}: {got} of {rows}");
        if !node.starts_with("net") {
            assert!(got + 1 >= rows, "{node}.{port}: {got} of {rows}");
        }
    }
    assert_eq!(sim.slots(), keys.len());
}

/// Fig. 3.5: with the compensator q → [π, π].
#[test]
fn fig_3_5_compensator_reaches_q_d() {
    let (q, _, c) = final_state(&[], 120.0);
    let pi = std::f64::consts::PI;
    assert!(
        (q[0] - pi).abs() < 0.05 && (q[1] - pi).abs() < 0.05,
        "q = {q:?}"
    );
    // every sample the plant published reached the controller
    assert_eq!(
        c.count["plant/state"],
        c.count["plant/state/rx"] + 200,
        "1.0 s of samples still in flight"
    );
}

fn energy_min(sets: &[&str]) -> (Vec<f64>, Vec<f64>) {
    let g = graph(sets);
    let mut sim = Simulator::new(&g).unwrap();
    let mut c = Collect::default();
    sim.run(g.duration, &mut c);
    let rep = sim
        .finish(&mut c)
        .into_iter()
        .find(|(n, _)| n == "net")
        .unwrap()
        .1;
    let mins = rep["routes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["energy"]["min"].as_f64().unwrap())
        .collect();
    let crate::msg::Body::State { q, .. } = c.last["plant/state"].body.clone() else {
        panic!()
    };
    (mins, q)
}

const SINE: &str = "net.routes=[{from=\"controller/wave\",to=\"controller/wave/rx\",delay={model=\"sine\",base=0.5,amplitude=0.3,frequency=0.1},energy=true},{from=\"plant/state\",to=\"plant/state/rx\",delay={model=\"sine\",base=1.0,amplitude=0.5,frequency=0.07},energy=true}]";
const LOSSY: &str = "net.routes=[{from=\"controller/wave\",to=\"controller/wave/rx\",delay=0.5,loss={model=\"bernoulli\",p=0.1},energy=true},{from=\"plant/state\",to=\"plant/state/rx\",delay=1.0,loss={model=\"bernoulli\",p=0.1},energy=true}]";

/// (3.15) made observable: with constant delays the energy stored in
/// each line never goes below zero (the bound is the rounding of a sum
/// of 24 000 terms); with a sinusoidal delay it does, and is reported.
#[test]
fn channel_energy_is_nonnegative_with_constant_delays_only() {
    let (mins, _) = energy_min(&[]);
    assert!(mins.iter().all(|m| *m >= -1e-12), "{mins:?}");
    let (mins, _) = energy_min(&[SINE]);
    assert!(
        mins.iter().any(|m| *m < -1e-3),
        "a time-varying delay should make a line active: {mins:?}"
    );
}

/// Section 3.3's claim that the compensator recovers from transmission
/// losses: 10 % Bernoulli loss on both lines, and the plant still ends
/// within 0.05 rad of q_d.
#[test]
fn compensator_recovers_from_ten_percent_loss() {
    let (_, q) = energy_min(&[LOSSY]);
    let pi = std::f64::consts::PI;
    assert!(
        (q[0] - pi).abs() < 0.05 && (q[1] - pi).abs() < 0.05,
        "q = {q:?}"
    );
}

/// Every call a sink is given, in order, folded into one hash.
#[derive(Default)]
struct Transcript {
    h: std::collections::hash_map::DefaultHasher,
    calls: u64,
}

impl Transcript {
    fn env(&mut self, now: f64, env: &Envelope) {
        use std::hash::Hash;
        self.calls += 1;
        (now.to_bits(), env.magic, env.version, env.run, env.seq).hash(&mut self.h);
        (
            &*env.sender,
            env.stamp.to_bits(),
            env.due.to_bits(),
            env.hops,
        )
            .hash(&mut self.h);
        env.body.kind().hash(&mut self.h);
        for (name, v) in env.body.fields() {
            name.hash(&mut self.h);
            v.iter().for_each(|x| x.to_bits().hash(&mut self.h));
        }
    }
}

impl SimSink for Transcript {
    fn published(&mut self, node: &str, port: &str, key: &str, now: f64, env: &Envelope) {
        use std::hash::Hash;
        ("named", node, port, key).hash(&mut self.h);
        self.env(now, env);
    }
    fn published_slot(
        &mut self,
        slot: usize,
        node: &str,
        port: &str,
        key: &str,
        now: f64,
        env: &Envelope,
    ) {
        use std::hash::Hash;
        ("slot", slot, node, port, key).hash(&mut self.h);
        self.env(now, env);
    }
    fn refused(&mut self, node: &str, port: &str, why: &str) {
        use std::hash::Hash;
        self.calls += 1;
        ("refused", node, port, why).hash(&mut self.h);
    }
    fn packets(&mut self, node: &str, recs: &[crate::node::PacketRecord]) {
        use std::hash::Hash;
        self.calls += 1;
        ("packets", node).hash(&mut self.h);
        for r in recs {
            (r.route, r.seq, r.stamp.to_bits(), r.due.to_bits()).hash(&mut self.h);
            (r.delivered.to_bits(), r.dropped, r.duplicate, r.reordered).hash(&mut self.h);
        }
    }
}

/// `lagnet sim --threads 2` records on a thread of its own
/// ([`run_piped`]): for every graph of launch/graphs (their first 10 s),
/// its sink is given exactly the calls, in exactly the order, the
/// one-thread run gives, and the nodes' reports are the same.
#[test]
fn a_sink_on_its_own_thread_sees_what_the_one_thread_run_gives_it() {
    use std::hash::Hasher;
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../launch/graphs");
    let mut n = 0;
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    files.sort();
    for p in files {
        let src = std::fs::read_to_string(&p).unwrap();
        let name = p.file_name().unwrap().to_string_lossy().to_string();
        // a node of another language runs a program (the launcher's kind)
        if src.contains("kind = \"external\"") {
            continue;
        }
        let g = Graph::from_toml(&crate::kinds::builtin(), &name, &src, &[]).unwrap();
        let until = g.duration.min(10.0);
        let mut one = Transcript::default();
        let mut s = Simulator::new(&g).unwrap();
        s.run(until, &mut one);
        let r1 = s.finish(&mut one);
        let mut two = Transcript::default();
        let mut s = Simulator::new(&g).unwrap();
        let r2 = run_piped(&mut two, |sink| {
            s.run(until, sink);
            s.finish(sink)
        });
        assert!(one.calls > 100, "{name}: {} calls", one.calls);
        assert_eq!(one.calls, two.calls, "{name}");
        assert_eq!(one.h.finish(), two.h.finish(), "{name}");
        assert_eq!(r1, r2, "{name}");
        n += 1;
    }
    assert!(n >= 18, "{n} graphs");
}

/// What a partitioned run must give a sink: every message published and
/// every refusal in the one-thread order (one hash over them), and each
/// channel route's packet records in order (one hash per route: a channel
/// stepped in parts hands its records over per part). With `fork`, each
/// partition gets a sink of its own ([`SimSink::fork`]), and only each
/// publisher's own order is kept (one hash per slot).
#[derive(Default)]
struct Order {
    fork: bool,
    calls: Transcript,
    slots: BTreeMap<usize, Transcript>,
    routes: BTreeMap<(String, usize), Transcript>,
}

impl SimSink for Order {
    fn published(&mut self, node: &str, port: &str, key: &str, now: f64, env: &Envelope) {
        self.calls.published(node, port, key, now, env);
    }
    fn published_slot(
        &mut self,
        slot: usize,
        node: &str,
        port: &str,
        key: &str,
        now: f64,
        env: &Envelope,
    ) {
        if self.fork {
            self.slots
                .entry(slot)
                .or_default()
                .published_slot(slot, node, port, key, now, env);
        } else {
            self.calls.published_slot(slot, node, port, key, now, env);
        }
    }
    fn refused(&mut self, node: &str, port: &str, why: &str) {
        // (refusals by readers in two partitions of one message come in
        // either order: counted, as every sink of lagnet counts them)
        if self.fork {
            self.slots.entry(usize::MAX).or_default().calls += 1;
        } else {
            self.calls.refused(node, port, why);
        }
    }
    fn packets(&mut self, node: &str, recs: &[crate::node::PacketRecord]) {
        for r in recs {
            self.routes
                .entry((node.to_string(), r.route))
                .or_default()
                .packets(node, std::slice::from_ref(r));
        }
    }
    fn fork(&self) -> Option<Box<dyn PartSink>> {
        self.fork.then(|| {
            Box::new(Order {
                fork: true,
                ..Order::default()
            }) as Box<dyn PartSink>
        })
    }
    fn join(&mut self, part: Box<dyn std::any::Any>) {
        let p = part.downcast::<Order>().expect("a part of an Order");
        for (k, v) in p.slots {
            let mine = self.slots.entry(k).or_default();
            assert!(
                mine.calls == 0 || k == usize::MAX,
                "slot {k} in two partitions"
            );
            mine.calls += v.calls;
            if k != usize::MAX {
                mine.h = v.h;
            }
        }
        for (k, v) in p.routes {
            assert!(
                !self.routes.contains_key(&k),
                "route {k:?} in two partitions"
            );
            self.routes.insert(k, v);
        }
    }
}

impl PartSink for Order {
    fn into_any(self: Box<Self>) -> Box<dyn std::any::Any> {
        self
    }
}

impl Order {
    fn digest(
        &self,
    ) -> (
        u64,
        u64,
        Vec<(usize, u64, u64)>,
        Vec<(String, usize, u64, u64)>,
    ) {
        use std::hash::Hasher;
        (
            self.calls.calls,
            self.calls.h.finish(),
            self.slots
                .iter()
                .map(|(k, v)| (*k, v.calls, v.h.finish()))
                .collect(),
            self.routes
                .iter()
                .map(|((n, r), v)| (n.clone(), *r, v.calls, v.h.finish()))
                .collect(),
        )
    }
}

/// `lagnet sim --threads N` steps a graph in partitions (issue 33): for
/// every graph of launch/graphs that splits (their first 10 s), on 2 and
/// 3 threads, its sink is given what the one-thread run gives it (every
/// message in order, or each publisher's in order with a sink per
/// partition), each route's packet records in order, and every node's
/// report is the same, the channels stepped in parts included.
#[test]
fn a_partitioned_run_gives_the_sink_what_the_one_thread_run_gives_it() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../launch/graphs");
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    files.sort();
    let mut split = Vec::new();
    for p in files {
        let src = std::fs::read_to_string(&p).unwrap();
        let name = p.file_name().unwrap().to_string_lossy().to_string();
        if src.contains("kind = \"external\"") {
            continue;
        }
        let g = Graph::from_toml(&crate::kinds::builtin(), &name, &src, &[]).unwrap();
        let until = g.duration.min(10.0);
        for fork in [false, true] {
            let mut one = Order {
                fork,
                ..Order::default()
            };
            let mut s = Simulator::new(&g).unwrap();
            s.run(until, &mut one);
            let r1 = s.finish(&mut one);
            let stale1 = s.stale_inputs(until);
            // as many partitions as threads, more (each thread stepping
            // several, any of them), and `--threads 2`'s
            for (parts, threads) in [(2, 2), (3, 3), (7, 2), (0, 2)] {
                let p = match parts {
                    0 => Partitioned::new(&g, threads),
                    _ => Partitioned::with_parts(&g, parts, threads),
                };
                let Some(mut p) = p.unwrap() else {
                    continue;
                };
                assert!(p.partitions() >= 2, "{name}");
                let mut many = Order {
                    fork,
                    ..Order::default()
                };
                p.run(until, &mut many);
                assert!(p.fault.is_none(), "{name}: {:?}", p.fault);
                let r2 = p.finish(&mut many);
                assert_eq!(p.messages, s.messages, "{name}");
                assert_eq!(
                    one.digest(),
                    many.digest(),
                    "{name}, {parts} partitions on {threads} threads, fork {fork}"
                );
                assert_eq!(r1, r2, "{name}, {parts} partitions on {threads} threads");
                assert_eq!(stale1, p.stale_inputs(until), "{name}");
                if !fork && (parts, threads) == (2, 2) {
                    split.push(name.clone());
                }
            }
        }
    }
    // (every graph with a channel between its agents and no shared
    // network: the avoidance graphs, the formations at scale, the rings)
    assert!(split.len() >= 8, "{split:?}");
    for g in [
        "formation_n.toml",
        "avoid_n_ring.toml",
        "scale_helicopters.toml",
    ] {
        assert!(
            split.iter().any(|s| s == g),
            "{g} does not split: {split:?}"
        );
    }
}

/// A graph whose routes have no smallest delay (none, or jitter) is one
/// component: it steps on one thread, as it does with `--threads 1`.
#[test]
fn a_graph_without_a_lookahead_does_not_split() {
    let src = include_str!("../../../launch/graphs/formation_n.toml");
    let g = |src: &str| {
        Graph::from_toml(&crate::kinds::builtin(), "formation_n.toml", src, &[]).unwrap()
    };
    let p = Partitioned::new(&g(src), 2)
        .unwrap()
        .expect("formation_n splits");
    // both directions cross: the windows are the smallest T1_i, T2_i
    assert!(p.lookahead > 0.2 && p.lookahead < 0.3, "{}", p.lookahead);
    assert!(Partitioned::new(&g(src), 1).unwrap().is_none());
    let down = "delay = \"=uniform(seed, 2 * i, 0.2, 0.6)\"";
    let up = "delay = \"=uniform(seed, 2 * i + 1, 0.3, 0.8)\"";
    assert!(src.contains(down) && src.contains(up));
    // one direction without delay joins every vehicle to the coordinator
    let none = src.replace(down, "delay = 0.0");
    assert!(Partitioned::new(&g(&none), 2).unwrap().is_none());
    let jitter = src.replace(
        up,
        &format!("{up}\njitter = {{ dist = \"normal\", sigma = 0.001 }}"),
    );
    assert!(Partitioned::new(&g(&jitter), 2).unwrap().is_none());
    // constant delays of their own: the window is the smaller
    let fixed = src.replace(down, "delay = 0.25").replace(up, "delay = 0.5");
    let p = Partitioned::new(&g(&fixed), 2).unwrap().expect("splits");
    assert!((p.lookahead - 0.25).abs() < 1e-6, "{}", p.lookahead);
}
