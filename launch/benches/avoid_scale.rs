//! Avoidance at scale (prints figures; not a test): Chapter 7's
//! cooperative law with N agents crossing a ring, every agent sensing every
//! other through its own channel route (`launch/graphs/avoid_n_ring.toml`,
//! N (N - 1) routes, loops at 100 Hz).
//!
//! 1. The law's cost per tick against N: the saturated sum of Section 7.4.2
//!    (`Avoidance7::sum`) and Chapter 8's (8.4) (`Law8::avoidance`) over
//!    N - 1 sensed agents, median and p99 over repeated batches.
//! 2. `lagnet sim` for N = 4, 16, 64: simulated seconds per wall second,
//!    messages per wall second, the smallest distance.
//! 3. `lagnet run` (processes) for growing N until the launcher's capacity
//!    check refuses the graph or a run fails: loop period error, missed
//!    deadlines, CPU.
//!
//! Run: `cargo build --release --workspace && cargo bench -p lagnet-launch --bench avoid_scale`
//! (`LAGNET_AVOID_SECONDS`, default 20, sets the length of each sim run;
//! process runs last a quarter of it).

#[path = "common/mod.rs"]
mod common;
use common::{lagnet, require_build, root};
use lagnet::laws::avoidance::{Avoidance7, Avoidance8, Law8, Objective8};
use lagnet::stats::Percentiles;
use serde_json::Value;
use std::hint::black_box;
use std::process::Command;
use std::time::Instant;

/// Deterministic pseudo-random positions in a 20 m square.
fn positions(n: usize) -> Vec<Vec<f64>> {
    let mut x: u64 = 0x9e3779b97f4a7c15;
    (0..n)
        .map(|_| {
            let mut c = || {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                (x >> 11) as f64 / (1u64 << 53) as f64 * 20.0 - 10.0
            };
            vec![c(), c()]
        })
        .collect()
}

fn law_cost(n: usize) -> (Percentiles, Percentiles) {
    let p7 = Avoidance7 {
        r: 2.06,
        big_r: 5.0,
        h: 4.75,
        mu_bar: 30.0,
    };
    let law8 = Law8 {
        avoid: Avoidance8 {
            h: 10.19,
            r_delta: 19.85,
        },
        objective: Objective8 {
            alpha: 3.0,
            sigma: 5.0,
            delta: 7.0,
        },
        mu_bar: 29.45,
        gamma: 4.71,
        agents: n,
        big_r: 20.0,
    };
    let pos = positions(n);
    let others: Vec<&[f64]> = pos[1..].iter().map(|v| v.as_slice()).collect();
    let q = pos[0].as_slice();
    let qd = [1.0, -0.5];
    let reps = (200_000 / n).max(50);
    let (mut a, mut b) = (Vec::new(), Vec::new());
    for _ in 0..101 {
        let t = Instant::now();
        for _ in 0..reps {
            black_box(p7.sum(black_box(q), black_box(&others)));
        }
        a.push(t.elapsed().as_nanos() as f64 / reps as f64);
        let t = Instant::now();
        for _ in 0..reps {
            black_box(law8.avoidance(black_box(q), black_box(&qd), black_box(&others)));
        }
        b.push(t.elapsed().as_nanos() as f64 / reps as f64);
    }
    (Percentiles::of(&a), Percentiles::of(&b))
}

fn lagnet_run(mode: &str, n: usize, seconds: f64, extra: &[&str]) -> Result<Value, String> {
    let dir = std::env::temp_dir().join(format!("lagnet-avoid-{mode}-{n}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let graph = root().join("launch/graphs/avoid_n_ring.toml");
    let out = Command::new(lagnet())
        .args([
            mode,
            graph.to_str().unwrap(),
            "--quiet",
            "--no-record",
            "--speed",
            "1",
        ])
        .args([
            "--duration",
            &seconds.to_string(),
            "--out",
            dir.to_str().unwrap(),
        ])
        .args(["--set", &format!("vars.n={n}")])
        .args(extra)
        .output()
        .expect("lagnet runs");
    let text = std::fs::read_to_string(dir.join("summary.json"));
    let _ = std::fs::remove_dir_all(&dir);
    if !out.status.success() && text.is_err() {
        return Err(String::from_utf8_lossy(&out.stderr).trim().to_string());
    }
    serde_json::from_str(&text.map_err(|e| e.to_string())?).map_err(|e| e.to_string())
}

fn main() {
    if std::env::args().any(|a| a == "--list" || a == "--test") {
        return;
    }
    require_build();
    let seconds: f64 = std::env::var("LAGNET_AVOID_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(20.0);
    println!("avoidance law cost per tick (ns), over N - 1 sensed agents: median / p99");
    println!(
        "{:>6} {:>22} {:>22} {:>14}",
        "N", "Ch. 7 sum (7.4.2)", "Ch. 8 (8.4)", "Ch. 7 ns/agent"
    );
    for n in [4usize, 16, 64, 256] {
        let (a, b) = law_cost(n);
        println!(
            "{n:>6} {:>10.0} / {:>9.0} {:>10.0} / {:>9.0} {:>14.1}",
            a.p50,
            a.p99,
            b.p50,
            b.p99,
            a.p50 / (n - 1) as f64
        );
    }
    println!("\nlagnet sim of avoid_n_ring.toml, {seconds} s simulated, no recording");
    println!(
        "{:>6} {:>8} {:>14} {:>14} {:>12} {:>10}",
        "N", "routes", "sim s/wall s", "msgs/wall s", "min dist m", "entered"
    );
    for n in [4usize, 16, 64] {
        match lagnet_run("sim", n, seconds, &[]) {
            Ok(s) => {
                let rate = s["timing"]["sim_seconds_per_wall_second"]
                    .as_f64()
                    .unwrap_or(f64::NAN);
                let routes = n * (n - 1);
                // each tick: n plant states, n forces, n monitors (~), routes deliveries
                let msgs = (routes + 3 * n) as f64 * 100.0 * rate;
                println!(
                    "{n:>6} {routes:>8} {rate:>14.2} {msgs:>14.0} {:>12.3} {:>10}",
                    s["metrics"]["min_distance"].as_f64().unwrap_or(f64::NAN),
                    s["metrics"]["entered_avoidance_region"]
                );
            }
            Err(e) => println!("{n:>6} failed: {e}"),
        }
    }
    let secs = (seconds / 4.0).max(5.0);
    println!("\nlagnet run (processes), {secs} s at speed 1, no recorder");
    println!(
        "{:>6} {:>6} {:>6} {:>10} {:>10} {:>9} {:>10} {:>12}",
        "N", "split", "procs", "p50 us", "p99 us", "missed%", "cpu% all", "channel cpu%"
    );
    // the channel in one process, and split over two (`split = 2`): its
    // N (N - 1) routes on both cores
    let rows = [
        (4usize, 1usize),
        (8, 1),
        (16, 1),
        (16, 2),
        (24, 1),
        (24, 2),
        (32, 1),
        (32, 2),
        (48, 1),
        (48, 2),
    ];
    for (n, split) in rows {
        let set = format!("net.split={split}");
        let extra: &[&str] = if split > 1 { &["--set", &set] } else { &[] };
        match lagnet_run("run", n, secs, extra) {
            Ok(s) => {
                let t = &s["timing"];
                let (mut p50, mut p99, mut cpu, mut ch) = (Vec::new(), Vec::new(), 0.0, 0.0);
                let (mut ticks, mut over) = (0u64, 0u64);
                for (name, v) in t["nodes"].as_object().unwrap() {
                    cpu += v["cpu_s"].as_f64().unwrap_or(0.0) / secs * 100.0;
                    if name == "net" || name.starts_with("net-") {
                        ch += v["cpu_s"].as_f64().unwrap_or(0.0) / secs * 100.0;
                    }
                    if v["period_error_us"]["n"].as_u64().unwrap_or(0) > 0 {
                        p50.push(v["period_error_us"]["p50"].as_f64().unwrap());
                        p99.push(v["period_error_us"]["p99"].as_f64().unwrap());
                        ticks += v["ticks"].as_u64().unwrap();
                        over += v["overruns"].as_u64().unwrap();
                    }
                }
                p50.sort_by(f64::total_cmp);
                p99.sort_by(f64::total_cmp);
                println!(
                    "{n:>6} {split:>6} {:>6} {:>10.1} {:>10.1} {:>9.3} {:>10.1} {:>12.1}",
                    t["processes"],
                    p50[p50.len() / 2],
                    p99[p99.len() / 2],
                    over as f64 / ticks.max(1) as f64 * 100.0,
                    cpu,
                    ch
                );
            }
            Err(e) => {
                println!(
                    "{n:>6} refused or failed: {}",
                    e.lines().last().unwrap_or("")
                );
                break;
            }
        }
    }
}
