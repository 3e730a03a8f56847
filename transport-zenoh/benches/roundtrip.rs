//! Round trip over zenoh between two processes on this host, lagnet's
//! zenoh backend against a bare zenoh ping-pong measured in the same run
//! (prints figures; not a test).
//!
//! - bare: the pinger puts a payload of a state envelope's size on
//!   `bench/ping`; the echo process's subscriber callback puts it back on
//!   `bench/pong`; the pinger's callback hands the arrival to the waiting
//!   thread. Both sessions peer-to-peer over TCP loopback, `Block` and
//!   `express` as lagnet's.
//! - lagnet: a state envelope through `ZBus` (encode, put, the echo's
//!   eventfd reactor wakes, drain, decode, a wave envelope encoded and put
//!   back, the pinger's reactor wakes, drain, decode).
//!
//! At 1 kHz and at 40 Hz (the Chapter 6 slaves' rate: a low send rate
//! raises zenoh's latency), in alternating blocks so that the machine's
//! drift hits both alike. `cargo bench -p lagnet-transport-zenoh --bench roundtrip`.

use lagnet::msg::{Body, Envelope};
use lagnet::stats::Percentiles;
use lagnet_transport::{DeadlineTimer, Publisher, Subscriber, Transport, Wake};
use lagnet_transport_zenoh::ZBus;
use std::time::{Duration, Instant};
use zenoh::Wait;

const CHILD: &str = "LAGNET_ZBENCH_ECHO";

fn state(seq: u64) -> Envelope {
    Envelope::new(
        seq,
        "plant",
        seq as f64 * 1e-3,
        Body::State {
            q: vec![0.1, 0.2],
            qd: vec![0.3, 0.4],
            w: vec![0.5, 0.6],
            b: vec![0.3],
            f: vec![0.0, 0.0],
            e: 1.0,
            line: vec![0.0; 4],
        },
    )
}

fn wave(seq: u64) -> Envelope {
    Envelope::new(
        seq,
        "controller",
        seq as f64 * 1e-3,
        Body::Wave {
            w: vec![0.5, 0.6],
            b: vec![0.3],
            q_hat: vec![],
            e: 1.0,
        },
    )
}

fn config(listen: &str, connect: &[String]) -> zenoh::Config {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", "\"peer\"").unwrap();
    c.insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    c.insert_json5("scouting/gossip/enabled", "false").unwrap();
    c.insert_json5("listen/endpoints", &format!("[\"{listen}\"]"))
        .unwrap();
    let list: Vec<String> = connect.iter().map(|e| format!("\"{e}\"")).collect();
    c.insert_json5("connect/endpoints", &format!("[{}]", list.join(",")))
        .unwrap();
    c
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// The echo process: bare echo in zenoh's callbacks, lagnet echo in a
/// reactor loop, until killed.
fn echo(spec: &str) {
    let (endpoint, run) = spec.split_once('|').unwrap();
    let bare = zenoh::open(config(
        &format!("tcp/127.0.0.1:{}", free_port()),
        &[endpoint.to_string()],
    ))
    .wait()
    .unwrap();
    let pong = bare
        .declare_publisher("bench/pong")
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .express(true)
        .wait()
        .unwrap();
    let _ping = bare
        .declare_subscriber("bench/ping")
        .callback(move |s| {
            pong.put(s.payload().clone()).wait().unwrap();
        })
        .wait()
        .unwrap();
    let bus = ZBus::open(run, "controller").unwrap();
    let mut out = bus.publisher("controller/wave").unwrap();
    let subs = [bus.subscriber("plant/state").unwrap()];
    let timer = DeadlineTimer::new().unwrap();
    bus.with_reactor(&subs, &timer, |r| loop {
        if let Ok(Wake::Ready) = r.wait(Duration::from_secs(1)) {
            let mut seqs = Vec::new();
            subs[0]
                .drain(&mut |b| seqs.push(Envelope::decode(b).unwrap().seq))
                .unwrap();
            for s in seqs {
                out.send(&wave(s)).unwrap();
            }
        }
    })
    .unwrap();
}

fn main() {
    if let Ok(spec) = std::env::var(CHILD) {
        echo(&spec);
        return;
    }
    let run = format!("zbench{}", std::process::id());
    let port = free_port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let bare = zenoh::open(config(&endpoint, &[])).wait().unwrap();
    let (tx, rx) = std::sync::mpsc::channel::<Instant>();
    let _pong = bare
        .declare_subscriber("bench/pong")
        .callback(move |_| {
            let _ = tx.send(Instant::now());
        })
        .wait()
        .unwrap();
    let ping = bare
        .declare_publisher("bench/ping")
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .express(true)
        .wait()
        .unwrap();
    let bus = ZBus::open(&run, "plant").unwrap();
    let mut state_pub = bus.publisher("plant/state").unwrap();
    let subs = [bus.subscriber("controller/wave").unwrap()];
    let timer = DeadlineTimer::new().unwrap();
    let mut child = std::process::Command::new(std::env::current_exe().unwrap())
        .env(CHILD, format!("{endpoint}|{run}"))
        .spawn()
        .unwrap();
    let payload = state(0).encode();
    // both paths joined: a round trip of each answers
    let t0 = Instant::now();
    loop {
        ping.put(payload.clone()).wait().unwrap();
        if rx.recv_timeout(Duration::from_millis(20)).is_ok() {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "the bare echo never answered"
        );
    }
    let mut lagnet_rtt = |seq: u64| -> Option<f64> {
        let t = Instant::now();
        state_pub.send(&state(seq)).unwrap();
        let mut back = false;
        bus.with_reactor(&subs, &timer, |r| {
            while !back && t.elapsed() < Duration::from_millis(200) {
                let _ = r.wait(Duration::from_millis(200));
                subs[0]
                    .drain(&mut |b| back |= Envelope::decode(b).is_ok_and(|e| e.seq == seq))
                    .unwrap();
            }
        })
        .unwrap();
        back.then(|| t.elapsed().as_secs_f64() * 1e6)
    };
    let t0 = Instant::now();
    while lagnet_rtt(u64::MAX).is_none() {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "the lagnet echo never answered"
        );
    }
    println!("round trip over zenoh, two processes on this host (us)");
    for (rate, period, per_block) in [("1 kHz", 1e-3, 1500usize), ("40 Hz", 0.025, 100)] {
        let (mut bare_v, mut lag_v) = (Vec::new(), Vec::new());
        let mut lost = (0, 0);
        let mut seq = 0u64;
        for _block in 0..2 {
            for lagnet in [false, true] {
                let start = Instant::now();
                for k in 0..per_block {
                    // on the period, as a node's loop sends
                    let due = start + Duration::from_secs_f64(period * k as f64);
                    if let Some(d) = due.checked_duration_since(Instant::now()) {
                        std::thread::sleep(d);
                    }
                    if lagnet {
                        seq += 1;
                        match lagnet_rtt(seq) {
                            Some(us) => lag_v.push(us),
                            None => lost.1 += 1,
                        }
                    } else {
                        while rx.try_recv().is_ok() {}
                        let t = Instant::now();
                        ping.put(payload.clone()).wait().unwrap();
                        match rx.recv_timeout(Duration::from_millis(200)) {
                            Ok(at) => bare_v.push((at - t).as_secs_f64() * 1e6),
                            Err(_) => lost.0 += 1,
                        }
                    }
                }
            }
        }
        let (b, l) = (Percentiles::of(&bare_v), Percentiles::of(&lag_v));
        let f = |x: f64| x;
        println!(
            "  {rate}: bare zenoh p50 {:.1} p99 {:.1} (n {}, lost {}) | lagnet ZBus p50 {:.1} p99 {:.1} (n {}, lost {}) | ratio p50 {:.2} p99 {:.2}",
            f(b.p50), f(b.p99), b.n, lost.0, f(l.p50), f(l.p99), l.n, lost.1,
            f(l.p50) / f(b.p50), f(l.p99) / f(b.p99)
        );
    }
    let _ = child.kill();
    let _ = child.wait();
    drop(bus);
    let _ = <ZBus as Transport>::cleanup(&run);
}
