//! What the live view's front door costs (`front.rs`: the public port in
//! front of the `foxglove` crate's server, which translates the
//! `foxglove.websocket.v1` handshake and then copies bytes both ways).
//!
//! `cargo bench -p lagnet-live --bench front [-- --reps N --messages M]`
//! starts a live server, connects one client subscribed to everything
//! either through the front (what every client gets) or straight to the
//! crate's server on its loopback port (what it would cost without the
//! front), publishes M state envelopes over 7 topics at 20 000 messages
//! per second (twice the main job's rate at speed 10), and reports per
//! path the process CPU per message (server, front and client together:
//! the client's share is the same on both paths), messages received and
//! sequence gaps. The paths alternate, N repetitions each.

use lagnet::msg::{Body, Envelope};
use lagnet_live::{probe, LiveServer, ProbeOptions};
use std::time::{Duration, Instant};

fn arg(name: &str, default: usize) -> usize {
    let a: Vec<String> = std::env::args().collect();
    a.iter()
        .position(|x| x == name)
        .and_then(|i| a.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn cpu_s() -> f64 {
    // SAFETY: getrusage fills the struct it is given.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) };
    let t = |v: libc::timeval| v.tv_sec as f64 + v.tv_usec as f64 / 1e6;
    t(u.ru_utime) + t(u.ru_stime)
}

struct Trial {
    cpu_us_per_msg: f64,
    received: u64,
    gaps: u64,
}

fn trial(front: bool, messages: usize) -> Trial {
    let mut srv = LiveServer::start("127.0.0.1:0", "front bench").expect("live server");
    let url = if front {
        srv.url()
    } else {
        format!("ws://127.0.0.1:{}", srv.inner_port().expect("running"))
    };
    let client = std::thread::spawn(move || {
        probe(
            &url,
            &ProbeOptions {
                connect_timeout: 10.0,
                seconds: 120.0,
                until_quiet: None,
                keep: 0,
            },
        )
        .expect("probe")
    });
    let t = Instant::now();
    while srv.clients() == 0 && t.elapsed() < Duration::from_secs(10) {
        std::thread::sleep(Duration::from_millis(5));
    }
    let topics: Vec<String> = (0..7)
        .map(|i| format!("lagnet/bench/node{i}/state"))
        .collect();
    let body = Body::State {
        q: vec![0.1, 0.2],
        qd: vec![0.3, 0.4],
        w: vec![0.5, 0.6],
        b: vec![0.3],
        f: vec![0.0, 0.0],
        e: 0.01,
        line: vec![0.0, 0.0, 0.5, 1.0],
    };
    // advertise every channel, let the client subscribe, then measure
    for tp in &topics {
        srv.publish(tp, &Envelope::new(0, "bench", 0.0, body.clone()))
            .unwrap();
    }
    std::thread::sleep(Duration::from_millis(300));
    let c0 = cpu_s();
    let start = Instant::now();
    let per_ms = 20;
    for k in 0..messages {
        let i = k % topics.len();
        let seq = (k / topics.len() + 1) as u64;
        let env = Envelope::new(seq, "bench", seq as f64 * 1e-3, body.clone());
        srv.publish(&topics[i], &env).unwrap();
        if (k + 1) % per_ms == 0 {
            let due = start + Duration::from_micros(((k + 1) / per_ms) as u64 * 1000);
            if let Some(d) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(d);
            }
        }
    }
    std::thread::sleep(Duration::from_millis(300));
    let cpu = cpu_s() - c0;
    srv.stop(Duration::from_secs(2));
    let rep = client.join().expect("client");
    Trial {
        cpu_us_per_msg: cpu / messages as f64 * 1e6,
        received: rep.received(),
        gaps: rep.gaps(),
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    if std::env::args().any(|a| a == "--list" || a == "--test") {
        return;
    }
    let reps = arg("--reps", 5);
    let messages = arg("--messages", 100_000);
    println!("live view front: {messages} messages at 20 000/s over 7 topics, {reps} alternating repetitions per path");
    let (mut direct, mut front) = (Vec::new(), Vec::new());
    for _ in 0..reps {
        direct.push(trial(false, messages));
        front.push(trial(true, messages));
    }
    println!(
        "{:<34} {:>16} {:>16} {:>12} {:>8}",
        "path", "CPU us/msg p50", "CPU us/msg max", "received", "gaps"
    );
    for (name, t) in [
        ("straight to the crate's server", &direct),
        ("through the front", &front),
    ] {
        let cpu: Vec<f64> = t.iter().map(|x| x.cpu_us_per_msg).collect();
        let max = cpu.iter().copied().fold(0.0, f64::max);
        println!(
            "{name:<34} {:>16.2} {:>16.2} {:>12.0} {:>8}",
            median(cpu),
            max,
            median(t.iter().map(|x| x.received as f64).collect()),
            t.iter().map(|x| x.gaps).max().unwrap_or(0)
        );
    }
    let d = median(direct.iter().map(|x| x.cpu_us_per_msg).collect());
    let f = median(front.iter().map(|x| x.cpu_us_per_msg).collect());
    println!(
        "front / direct CPU per message: {:.2} ({:+.2} us)",
        f / d,
        f - d
    );
}
