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

/// Round trips per block; bare and lagnet alternate in BLOCKS blocks each,
/// so a drift of the machine's state (frequency, idle states, neighbours)
/// hits both alike.
const N: usize = 5_000;
const BLOCKS: usize = 4;
const WARMUP: usize = 500;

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
    let mut logic = build_logic(&g, if pinger { "plant" } else { "controller" }).unwrap();
    barrier(pinger);
    let mut rtt = Vec::with_capacity(N);
    let mut out = Vec::new();
    let mut seq = 0u64;
    bus.with_reactor(&subs, &timer, |r| {
        let mut t = 0.0;
        for i in 0..N + WARMUP {
            let t0 = monotonic_ns();
            if pinger {
                out.clear();
                logic.on_tick(t, &mut out);
                let Emit::Body { body, .. } = out.remove(0) else {
                    unreachable!()
                };
                publ.send(&Envelope::new(seq, "plant", t, body)).unwrap();
                seq += 1;
            }
            // wait for one message
            let mut got = false;
            while !got {
                timer.arm_at(monotonic_ns() + 100_000_000);
                if r.wait(Duration::from_millis(100)).unwrap() == Wake::Interrupted {
                    continue;
                }
                subs[0]
                    .drain(&mut |b| {
                        let env = Envelope::decode(b).expect("valid envelope");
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
                publ.send(&Envelope::new(seq, "controller", t, body))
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

fn pair(kind: &str) -> Vec<f64> {
    let run = format!("bench{}{kind}", std::process::id());
    let _files = lagnet_transport::RunFilesGuard::new(&run);
    let dir = std::env::temp_dir().join(format!("lagnet-bench-{run}"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let mut child = Command::new(std::env::current_exe().unwrap())
        .env("LAGNET_BENCH_ROLE", format!("pong-{kind}"))
        .env("LAGNET_BENCH_RUN", &run)
        .env("LAGNET_BENCH_DIR", &dir)
        .spawn()
        .unwrap();
    std::env::set_var("LAGNET_BENCH_DIR", &dir);
    let rtt = role(kind, &run, true);
    child.wait().unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    rtt
}

fn state_len() -> usize {
    let g = graph();
    let mut l = build_logic(&g, "plant").unwrap();
    let mut out = Vec::new();
    l.on_tick(0.0, &mut out);
    let Emit::Body { body, .. } = out.remove(0) else {
        unreachable!()
    };
    Envelope::new(0, "plant", 0.0, body).encode().len()
}

fn role(kind: &str, run: &str, pinger: bool) -> Vec<f64> {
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
        role(&kind, &run, false);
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
    let (mut bare, mut work, mut lag) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..BLOCKS {
        bare.extend(pair("bare"));
        work.extend(pair("barework"));
        lag.extend(pair("lagnet"));
    }
    let (bare, work, lag) = (
        Percentiles::of(&bare),
        Percentiles::of(&work),
        Percentiles::of(&lag),
    );
    println!(
        "{:<44} {:>9} {:>9} {:>9}",
        "round trip (2 processes)", "p50", "p99", "max"
    );
    println!(
        "{:<44} {:>9.1} {:>9.1} {:>9.1}",
        "bare iceoryx2 WaitSet ping-pong", bare.p50, bare.p99, bare.max
    );
    println!(
        "{:<44} {:>9.1} {:>9.1} {:>9.1}",
        "bare ping-pong + the nodes' work (floor)", work.p50, work.p99, work.max
    );
    println!(
        "{:<44} {:>9.1} {:>9.1} {:>9.1}",
        "lagnet plant -> controller -> plant", lag.p50, lag.p99, lag.max
    );
    println!(
        "{:<44} {:>9.2} {:>9.2}",
        "ratio lagnet / bare",
        lag.p50 / bare.p50,
        lag.p99 / bare.p99
    );
    println!(
        "{:<44} {:>9.2} {:>9.2}",
        "ratio lagnet / fair floor",
        lag.p50 / work.p50,
        lag.p99 / work.p99
    );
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
