//! Transport benchmark (prints figures; not a test).
//!
//! 1. Round trip between two processes, measured in the same run:
//!    - bare iceoryx2: `[u8]` pub/sub + event notify, WaitSet wake-ups,
//!      a payload of the size of a state envelope;
//!    - lagnet: the real plant logic publishes its state envelope, the
//!      real MRRC controller logic in the other process answers with its
//!      wave envelope, through lagnet-transport (encode, send, notify,
//!      WaitSet + timerfd reactor, decode, validate).
//!    - the fair floor: the bare iceoryx2 ping-pong doing, between receive
//!      and reply, the work lagnet's nodes do there (the same plant RK4
//!      step and MRRC control law, fed the messages they would get,
//!      decoded once before the run): lagnet's own cost is what it adds
//!      over this, its encode, decode, validation and reactor.
//! 2. Loop period error at 1 kHz: a bare absolute-deadline timerfd loop
//!    alone (the machine's own timer jitter), then the four-node
//!    manipulator graph with plant and controller at 1 kHz, speed 1.
//!
//! Run: `cargo bench -p lagnet-transport --bench roundtrip` after
//! `cargo build --release --workspace`.

use iceoryx2::prelude::*;
use lagnet::graph::Graph;
use lagnet::msg::Envelope;
use lagnet::node::{build_logic, Emit};
use lagnet::stats::Percentiles;
use lagnet_transport::{monotonic_ns, Bus, DeadlineTimer, Publisher, Subscriber, Transport, Wake};
use std::process::Command;
use std::time::Duration;

/// Round trips per block; the three kinds alternate in BLOCKS blocks each,
/// so a drift of the machine's state (frequency, idle states, neighbours)
/// hits all alike.
const N: usize = 1_000;
const BLOCKS: usize = 20;
const WARMUP: usize = 300;

fn graph() -> Graph {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../launch/graphs/mrrc_manipulator.toml"
    );
    Graph::from_toml(
        &lagnet::kinds::builtin(),
        path,
        &std::fs::read_to_string(path).unwrap(),
        &[],
    )
    .unwrap()
}

// ---------- bare iceoryx2 ----------

fn bare_services(run: &str) -> (Node<ipc::Service>, ServiceName, ServiceName) {
    let cfg = lagnet_transport::run_config(run).unwrap();
    let node = NodeBuilder::new()
        .config(&cfg)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .unwrap();
    let ping: ServiceName = "bench/ping".try_into().unwrap();
    let pong: ServiceName = "bench/pong".try_into().unwrap();
    (node, ping, pong)
}

fn bare_side(
    run: &str,
    send_on: &ServiceName,
    recv_on: &ServiceName,
    node: &Node<ipc::Service>,
    pinger: bool,
    len: usize,
    work: bool,
) -> Vec<f64> {
    let mk = |n: &ServiceName| {
        let ps = node
            .service_builder(n)
            .publish_subscribe::<[u8]>()
            .subscriber_max_buffer_size(16)
            .open_or_create()
            .unwrap();
        let ev = node.service_builder(n).event().open_or_create().unwrap();
        (ps, ev)
    };
    let (ps_tx, ev_tx) = mk(send_on);
    let (ps_rx, ev_rx) = mk(recv_on);
    let publisher = ps_tx
        .publisher_builder()
        .initial_max_slice_len(4096)
        .create()
        .unwrap();
    let notifier = ev_tx.notifier_builder().create().unwrap();
    let subscriber = ps_rx.subscriber_builder().create().unwrap();
    let listener = ev_rx.listener_builder().create().unwrap();
    let ws = WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .unwrap();
    let _g = ws.attach_notification(&listener).unwrap();
    let payload = vec![7u8; len];
    let _ = run;
    // the work of the node between receive and reply (the fair floor)
    let mut node_work = work.then(|| NodeWork::new(pinger));
    barrier(pinger);
    let mut rtt = Vec::with_capacity(N);
    let send = |p: &[u8]| {
        let s = publisher.loan_slice_uninit(p.len()).unwrap();
        s.write_from_slice(p).send().unwrap();
        notifier.notify().unwrap();
    };
    let recv_one = || loop {
        let _ = ws.wait_and_process_once_with_timeout(
            |_| CallbackProgression::Continue,
            Duration::from_millis(100),
        );
        let _ = listener.try_wait(|_| {});
        if let Some(s) = subscriber.receive().unwrap() {
            return s.payload().len();
        }
    };
    for i in 0..N + WARMUP {
        if pinger {
            let t0 = monotonic_ns();
            if let Some(w) = &mut node_work {
                w.tick();
            }
            send(&payload);
            recv_one();
            if let Some(w) = &mut node_work {
                w.take();
            }
            if i >= WARMUP {
                rtt.push((monotonic_ns() - t0) as f64 / 1e3);
            }
        } else {
            recv_one();
            if let Some(w) = &mut node_work {
                w.take();
                w.tick();
            }
            send(&payload);
        }
    }
    rtt
}

/// What a lagnet node computes between receive and reply, without the
/// transport: the plant's or the controller's logic applying the message
/// it would receive (decoded once, before the run) and ticking.
struct NodeWork {
    logic: Box<dyn lagnet::node::NodeLogic>,
    input: usize,
    msg: Envelope,
    out: Vec<Emit>,
    t: f64,
}

impl NodeWork {
    fn new(pinger: bool) -> Self {
        let g = graph();
        // the message the other side sends: its first output
        let (me, other, input) = if pinger {
            ("plant", "controller", 0)
        } else {
            ("controller", "plant", 1)
        };
        let mut o = build_logic(&g, other).unwrap();
        let mut out = Vec::new();
        o.on_tick(0.0, &mut out);
        let Emit::Body { body, .. } = out.remove(0) else {
            unreachable!()
        };
        NodeWork {
            logic: build_logic(&g, me).unwrap(),
            input,
            msg: Envelope::new(0, other, 0.0, body),
            out,
            t: 0.0,
        }
    }
    fn take(&mut self) {
        self.logic
            .on_message(self.t, self.input, &self.msg)
            .expect("accepted");
    }
    fn tick(&mut self) {
        self.out.clear();
        self.logic.on_tick(self.t, &mut self.out);
        std::hint::black_box(&self.out);
        self.t += 0.005;
    }
}

// ---------- lagnet ----------

fn lagnet_side(run: &str, pinger: bool) -> Vec<f64> {
    let g = graph();
    let bus = Bus::open(run, if pinger { "plant" } else { "controller" }).unwrap();
    let (tx_key, rx_key) = if pinger {
        ("plant/state", "controller/wave")
    } else {
        ("controller/wave", "plant/state")
    };
    let mut publ = bus.publisher(tx_key).unwrap();
    let subs = vec![bus.subscriber(rx_key).unwrap()];
    let timer = DeadlineTimer::new().unwrap();
    let name = if pinger { "plant" } else { "controller" };
    let mut logic = build_logic(&g, name).unwrap();
    // a node stamps every message with one shared name
    let me: std::sync::Arc<str> = name.into();
    barrier(pinger);
    let mut rtt = Vec::with_capacity(N);
    let mut out = Vec::new();
    let mut seq = 0u64;
    let mut last = None;
    bus.with_reactor(&subs, &timer, |r| {
        // a node waits for arrivals with its next tick's deadline armed:
        // one deadline, far ahead, for the whole block
        let next_tick = monotonic_ns() + 100_000_000_000;
        let mut t = 0.0;
        for i in 0..N + WARMUP {
            let t0 = monotonic_ns();
            if pinger {
                out.clear();
                logic.on_tick(t, &mut out);
                let Emit::Body { body, .. } = out.remove(0) else {
                    unreachable!()
                };
                publ.send(&Envelope::from(seq, me.clone(), t, body))
                    .unwrap();
                seq += 1;
            }
            // wait for one message
            let mut got = false;
            while !got {
                timer.arm_at(next_tick);
                if r.wait(Duration::from_millis(100)).unwrap() == Wake::Interrupted {
                    continue;
                }
                subs[0]
                    .drain(&mut |b| {
                        // as a node's input decodes: into the last envelope
                        let env = Envelope::decode_reusing(b, &mut last).expect("valid envelope");
                        logic
                            .on_message(t, if pinger { 0 } else { 1 }, &env)
                            .expect("accepted");
                        got = true;
                    })
                    .unwrap();
            }
            if pinger {
                if i >= WARMUP {
                    rtt.push((monotonic_ns() - t0) as f64 / 1e3);
                }
            } else {
                out.clear();
                logic.on_tick(t, &mut out);
                let Emit::Body { body, .. } = out.remove(0) else {
                    unreachable!()
                };
                publ.send(&Envelope::from(seq, me.clone(), t, body))
                    .unwrap();
                seq += 1;
            }
            t += 0.005;
        }
    })
    .unwrap();
    rtt
}

// ---------- process plumbing ----------

/// Crude cross-process start barrier through a file, so neither side sends
/// before the other has its ports.
fn barrier(pinger: bool) {
    let dir = std::env::var("LAGNET_BENCH_DIR").unwrap();
    let mine = format!("{dir}/{}", if pinger { "ping.ready" } else { "pong.ready" });
    let theirs = format!("{dir}/{}", if pinger { "pong.ready" } else { "ping.ready" });
    std::fs::write(&mine, b"1").unwrap();
    while !std::path::Path::new(&theirs).exists() {
        std::thread::sleep(Duration::from_millis(5));
    }
    std::thread::sleep(Duration::from_millis(100));
}

fn pair(kind: &str, place: Place) -> Vec<f64> {
    let run = format!("bench{}{kind}", std::process::id());
    let _files = lagnet_transport::RunFilesGuard::new(&run);
    let dir = std::env::temp_dir().join(format!("lagnet-bench-{run}"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let mut child = Command::new(std::env::current_exe().unwrap())
        .env("LAGNET_BENCH_ROLE", format!("pong-{kind}"))
        .env("LAGNET_BENCH_RUN", &run)
        .env("LAGNET_BENCH_DIR", &dir)
        .env("LAGNET_BENCH_PLACE", place.name())
        .spawn()
        .unwrap();
    std::env::set_var("LAGNET_BENCH_DIR", &dir);
    let rtt = role(kind, &run, true, place);
    child.wait().unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    rtt
}

/// The first message a node of the graph publishes (its first tick's first output).
fn first_body(g: &Graph, node: &str) -> lagnet::msg::Body {
    let mut l = build_logic(g, node).unwrap();
    let mut out = Vec::new();
    l.on_tick(0.0, &mut out);
    let Emit::Body { body, .. } = out.remove(0) else {
        unreachable!()
    };
    body
}

fn state_len() -> usize {
    Envelope::new(0, "plant", 0.0, first_body(&graph(), "plant"))
        .encode()
        .len()
}

/// Where the two sides of a pair run. The scheduler left to itself puts a
/// pair on one CPU in some blocks and on two in others (measured here:
/// the floor's p50 went 12.4-32.2 us from run to run, the kinds' shares
/// of one-CPU blocks differing), which compares placements, not kinds;
/// so each kind is measured with the same placement, pinned.
#[derive(Clone, Copy, PartialEq)]
enum Place {
    /// The pinger on CPU 0, the ponger on CPU 1: two processes on two
    /// cores, as a graph's nodes run.
    Apart,
    /// Both on CPU 0: every microsecond either side spends is on the
    /// round trip's path.
    Together,
    /// Wherever the scheduler puts them.
    Free,
}

impl Place {
    fn name(self) -> &'static str {
        match self {
            Place::Apart => "apart",
            Place::Together => "together",
            Place::Free => "free",
        }
    }
    fn parse(s: &str) -> Option<Place> {
        [Place::Apart, Place::Together, Place::Free]
            .into_iter()
            .find(|p| p.name() == s)
    }
    fn pin(self, pinger: bool) {
        let cpu = match self {
            Place::Apart => usize::from(!pinger),
            Place::Together => 0,
            Place::Free => return,
        };
        // SAFETY: a zeroed cpu_set_t is a valid empty set; the call only
        // changes this thread's affinity.
        unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            libc::CPU_SET(cpu, &mut set);
            libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set);
        }
    }
}

fn role(kind: &str, run: &str, pinger: bool, place: Place) -> Vec<f64> {
    place.pin(pinger);
    match kind {
        "bare" | "barework" => {
            let (node, ping, pong) = bare_services(run);
            let len = state_len();
            let work = kind == "barework";
            if pinger {
                bare_side(run, &ping, &pong, &node, true, len, work)
            } else {
                bare_side(run, &pong, &ping, &node, false, len, work)
            }
        }
        _ => lagnet_side(run, pinger),
    }
}

/// What one hop costs lagnet in one process, without the wake-up: build
/// encode the state envelope, decode and validate it, arm the timer
/// again for the deadline it has (median of `n` repetitions each, ns).
fn per_hop_costs(n: usize) -> [f64; 3] {
    let body = first_body(&graph(), "plant");
    let sender: std::sync::Arc<str> = "plant".into();
    let timer = DeadlineTimer::new().unwrap();
    let deadline = monotonic_ns() + 100_000_000_000;
    let mut buf = Vec::with_capacity(256);
    let med = |f: &mut dyn FnMut()| {
        let mut v: Vec<f64> = (0..n)
            .map(|_| {
                let t0 = monotonic_ns();
                for _ in 0..100 {
                    f();
                }
                (monotonic_ns() - t0) as f64 / 100.0
            })
            .collect();
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    // the body is the node's work (its logic builds it); the envelope
    // around it and its encoding are the transport's
    let mut env = Envelope::from(0, sender, 0.0, body);
    let encode = med(&mut || {
        env.seq += 1;
        env.encode_into(&mut buf);
        std::hint::black_box(&buf);
    });
    let bytes = buf.clone();
    let mut last = None;
    let decode = med(&mut || {
        std::hint::black_box(
            Envelope::decode_reusing(std::hint::black_box(&bytes), &mut last).unwrap(),
        );
    });
    let arm = med(&mut || timer.arm_at(deadline));
    [encode, decode, arm]
}

fn bare_timer_loop(rate: f64, seconds: f64) -> Percentiles {
    let timer = DeadlineTimer::new().unwrap();
    let period = (1e9 / rate) as u64;
    let start = monotonic_ns() + 10_000_000;
    let n = (rate * seconds) as u64;
    let mut err = Vec::with_capacity(n as usize);
    let mut fds: libc::pollfd = libc::pollfd {
        fd: 0,
        events: libc::POLLIN,
        revents: 0,
    };
    use iceoryx2_bb_posix::file_descriptor::FileDescriptorBased;
    fds.fd = unsafe { timer.file_descriptor().native_handle() };
    for k in 0..n {
        let deadline = start + k * period;
        timer.arm_at(deadline);
        unsafe { libc::poll(&mut fds, 1, 1000) };
        timer.acknowledge();
        err.push((monotonic_ns() as f64 - deadline as f64) / 1e3);
    }
    Percentiles::of(&err)
}

fn graph_at_1khz(record: bool) -> Option<serde_json::Value> {
    let exe = std::env::current_exe().ok()?;
    let lagnet = exe.parent()?.parent()?.join("lagnet");
    if !lagnet.exists() {
        eprintln!(
            "{} not found: cargo build --release --workspace first",
            lagnet.display()
        );
        return None;
    }
    let out = std::env::temp_dir().join(format!("lagnet-bench-1khz-{}", std::process::id()));
    let g = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../launch/graphs/mrrc_manipulator.toml"
    );
    let st = Command::new(&lagnet)
        .args([
            "run",
            g,
            "--quiet",
            "--speed",
            "1",
            "--duration",
            "10",
            "--set",
            "plant.rate=1000",
            "--set",
            "controller.rate=1000",
            "--set",
            "master.rate=1000",
            "--out",
        ])
        .arg(&out)
        .args(if record { vec![] } else { vec!["--no-record"] })
        .status()
        .ok()?;
    if !st.success() {
        return None;
    }
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).ok()?).ok()?;
    let _ = std::fs::remove_dir_all(&out);
    Some(s["timing"].clone())
}

fn main() {
    if let Ok(r) = std::env::var("LAGNET_BENCH_ROLE") {
        let run = std::env::var("LAGNET_BENCH_RUN").unwrap();
        let kind = r.trim_start_matches("pong-").to_string();
        let place = std::env::var("LAGNET_BENCH_PLACE")
            .ok()
            .and_then(|p| Place::parse(&p))
            .unwrap_or(Place::Free);
        role(&kind, &run, false, place);
        return;
    }
    if std::env::args().any(|a| a == "--list" || a == "--test") {
        return; // `cargo test --benches` asks for a listing
    }
    println!(
        "lagnet transport benchmark ({} round trips each in {BLOCKS} alternating blocks, {} warm-up per block; wall-clock microseconds)",
        N * BLOCKS,
        WARMUP
    );
    println!("payload: state envelope of {} bytes", state_len());
    let [enc, dec, arm] = per_hop_costs(200);
    println!(
        "per hop in one process (ns, median): encode {enc:.0}, decode + validate {dec:.0}, re-arm the timer for its deadline {arm:.0}"
    );
    // LAGNET_BENCH_KINDS=lagnet (for a profiler) runs only the kinds named;
    // LAGNET_BENCH_PLACES=apart,together,free the placements named
    let kinds = std::env::var("LAGNET_BENCH_KINDS").unwrap_or_default();
    let runs = |k: &str| kinds.is_empty() || kinds.split(',').any(|x| x == k);
    let places: Vec<Place> = std::env::var("LAGNET_BENCH_PLACES")
        .ok()
        .map(|v| v.split(',').filter_map(Place::parse).collect())
        .unwrap_or_else(|| vec![Place::Apart, Place::Together]);
    let two_cpus = std::thread::available_parallelism().is_ok_and(|n| n.get() >= 2);
    for place in places {
        if place == Place::Apart && !two_cpus {
            println!("(one CPU: no apart placement)");
            continue;
        }
        let (mut bare, mut work, mut lag) = (Vec::new(), Vec::new(), Vec::new());
        for _ in 0..BLOCKS {
            if runs("bare") {
                bare.extend(pair("bare", place));
            }
            if runs("barework") {
                work.extend(pair("barework", place));
            }
            if runs("lagnet") {
                lag.extend(pair("lagnet", place));
            }
        }
        let (bare, work, lag) = (
            Percentiles::of(&bare),
            Percentiles::of(&work),
            Percentiles::of(&lag),
        );
        println!();
        println!(
            "{:<44} {:>9} {:>9} {:>9}",
            format!("round trip, 2 processes {}", place.name()),
            "p50",
            "p99",
            "max"
        );
        for (label, p) in [
            ("bare iceoryx2 WaitSet ping-pong", &bare),
            ("bare ping-pong + the nodes' work (floor)", &work),
            ("lagnet plant -> controller -> plant", &lag),
        ] {
            println!("{label:<44} {:>9.1} {:>9.1} {:>9.1}", p.p50, p.p99, p.max);
        }
        for (label, base) in [
            ("ratio lagnet / bare", &bare),
            ("ratio lagnet / fair floor", &work),
        ] {
            println!(
                "{label:<44} {:>9.2} {:>9.2}",
                lag.p50 / base.p50,
                lag.p99 / base.p99
            );
        }
    }
    if std::env::var("LAGNET_BENCH_ONLY").is_ok_and(|v| v == "roundtrip") {
        return;
    }
    let bt = bare_timer_loop(1000.0, 5.0);
    println!();
    println!(
        "{:<44} {:>9} {:>9} {:>9}",
        "loop period error at 1 kHz", "p50", "p99", "max"
    );
    println!(
        "{:<44} {:>9.1} {:>9.1} {:>9.1}",
        "bare timerfd deadline loop (alone, 5 s)", bt.p50, bt.p99, bt.max
    );
    // 3. recording overhead: the same 1 kHz graph without and with the
    // MCAP recorder process, one after the other in this run
    let plain = graph_at_1khz(false);
    if let (Some(a), Some(b)) = (plain.as_ref(), graph_at_1khz(true).as_ref()) {
        println!();
        println!(
            "{:<44} {:>9} {:>9} {:>9} {:>9}",
            "recording overhead, period error (us)", "p50 off", "p50 on", "p99 off", "p99 on"
        );
        for n in ["plant", "controller", "master"] {
            let (x, y) = (
                &a["nodes"][n]["period_error_us"],
                &b["nodes"][n]["period_error_us"],
            );
            println!(
                "{:<44} {:>9.1} {:>9.1} {:>9.1} {:>9.1}",
                format!("graph node {n}"),
                x["p50"].as_f64().unwrap_or(f64::NAN),
                y["p50"].as_f64().unwrap_or(f64::NAN),
                x["p99"].as_f64().unwrap_or(f64::NAN),
                y["p99"].as_f64().unwrap_or(f64::NAN)
            );
        }
        println!();
    }
    match plain {
        Some(t) => {
            for (n, v) in t["nodes"].as_object().into_iter().flatten() {
                let p = &v["period_error_us"];
                if p["n"].as_u64().unwrap_or(0) == 0 {
                    continue;
                }
                let label = format!("graph node {n} (4 nodes running, 10 s)");
                println!(
                    "{label:<44} {:>9.1} {:>9.1} {:>9.1}",
                    p["p50"].as_f64().unwrap(),
                    p["p99"].as_f64().unwrap(),
                    p["max"].as_f64().unwrap()
                );
            }
            for r in t["routes"].as_array().into_iter().flatten() {
                let label = format!("age beyond delay {}", r["to"].as_str().unwrap_or(""));
                let a = &r["age_beyond_delay_us"];
                println!(
                    "{label:<44} {:>9.1} {:>9.1} {:>9.1}",
                    a["p50"].as_f64().unwrap(),
                    a["p99"].as_f64().unwrap(),
                    a["max"].as_f64().unwrap()
                );
            }
            println!(
                "dropped {}  overruns: {}",
                t["dropped"],
                t["nodes"]
                    .as_object()
                    .map(|o| o
                        .iter()
                        .map(|(k, v)| format!("{k}={}", v["overruns"]))
                        .collect::<Vec<_>>()
                        .join(" "))
                    .unwrap_or_default()
            );
        }
        None => println!("(1 kHz graph run failed or lagnet binary missing)"),
    }
}
