//! Scale benchmark (prints figures; not a test): the Chapter 4 formation
//! law with N vehicles (`launch/graphs/formation_n.toml`, loops at 100 Hz)
//! as processes for N = 4, 16, 64, the same graphs composed (the vehicles
//! in four container processes), the same processes with every vehicle on
//! one phase (`vars.stagger=0`; the graph spreads them over the period),
//! and N = 1024 in `sim`.
//!
//! Per run: loop period error (wake-up minus deadline) p50 and p99, the
//! median over the periodic nodes and the worst node; missed deadlines
//! (ticks that started more than one period late) as % of all ticks; CPU
//! per node (% of one core, thread time over the run's wall time); peak
//! resident memory per OS process; start-up (spawn until every process
//! had opened its ports). The bare timerfd loop of the channel benchmark
//! is this machine's floor for the period error.
//!
//! Then `sim` against N: the cost of a message (stepping wall time over
//! messages, and the process's CPU per message) for N = 8, 64, 256, 1024,
//! each run simulating about the same number of messages (400 s at N = 8,
//! 400 * 8 / N s at N), and its marginal cost (a run twice as long, less
//! that run, over the messages it adds: what a run pays once, filling the
//! channel's queues, drops out), with `--threads 1` and `--threads 2`
//! (the graph stepped in partitions on two threads), three runs of each in turn
//! (medians, and min-max); the ratio to N = 8 says what grows with N. Then the graph's
//! own 80 s at N = 1024 once on each: simulated seconds per wall second.
//! Before those, what a `sim` costs besides stepping against N (set-up,
//! metrics, summary), as wall time per agent.
//!
//! Run: `cargo build --release --workspace && cargo bench -p lagnet-launch --bench scale`
//! (`LAGNET_SCALE_SECONDS`, default 20, sets each process run's length;
//! `-- sim` runs the `sim` part only). `LAGNET_BIN` measures another
//! `lagnet` binary (an earlier build, for before/after tables).

#[path = "common/mod.rs"]
mod common;
use common::{require_build, root};

/// The binary measured: `LAGNET_BIN`, else the build next to this bench.
fn lagnet() -> std::path::PathBuf {
    std::env::var_os("LAGNET_BIN")
        .map(Into::into)
        .unwrap_or_else(common::lagnet)
}
use serde_json::Value;
use std::process::Command;

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        f64::NAN
    } else {
        v[v.len() / 2]
    }
}

/// The composed variant: the vehicles as threads of four containers.
const COMPOSED: &str = "vehicle{i}.process=fleet-{i % 4}";
/// The graph spreads the vehicles' loops over the period (vehicle i ticks
/// (i - 1)/N of a period after vehicle 1); this variant puts them all on
/// one phase, so the N loops wake at one instant.
const ONE_PHASE: &str = "vars.stagger=0";

/// One run of formation_n.toml with N = `n`, and `sets` on top.
fn run(mode: &str, n: usize, seconds: f64, sets: &[&str]) -> Value {
    // one directory per variant: the sets' letters and digits name it
    let variant: String = sets
        .concat()
        .chars()
        .filter(char::is_ascii_alphanumeric)
        .collect();
    let dir = std::env::temp_dir().join(format!(
        "lagnet-scale-{mode}-{n}-{variant}-{}",
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&dir);
    let graph = root().join("launch/graphs/formation_n.toml");
    let mut c = Command::new(lagnet());
    c.args([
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
    .args(["--set", &format!("vars.n={n}"), "--set", "vars.rate=100"]);
    for set in sets {
        match set.strip_prefix("--") {
            // a flag of its own, not a graph key
            Some(flag) => c.arg(format!("--{flag}")),
            None => c.args(["--set", set]),
        };
    }
    let out = c.output().expect("lagnet runs");
    assert!(
        out.status.success(),
        "{mode} N={n}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let s: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    s
}

fn row(label: &str, s: &Value) {
    let t = &s["timing"];
    let wall = s["duration_s"].as_f64().unwrap();
    let (mut p50, mut p99, mut cpu) = (Vec::new(), Vec::new(), Vec::new());
    let (mut ticks, mut over) = (0u64, 0u64);
    for v in t["nodes"].as_object().unwrap().values() {
        cpu.push(v["cpu_s"].as_f64().unwrap_or(0.0) / wall * 100.0);
        if v["period_error_us"]["n"].as_u64().unwrap_or(0) > 0 {
            p50.push(v["period_error_us"]["p50"].as_f64().unwrap());
            p99.push(v["period_error_us"]["p99"].as_f64().unwrap());
            ticks += v["ticks"].as_u64().unwrap();
            over += v["overruns"].as_u64().unwrap();
        }
    }
    let worst99 = p99.iter().cloned().fold(0.0, f64::max);
    let mut rss: Vec<f64> = Vec::new();
    let mut seen = std::collections::BTreeSet::new();
    for n in s["nodes"].as_array().unwrap() {
        let pid = n["pid"].as_u64().unwrap();
        let name = n["name"].as_str().unwrap();
        if seen.insert(pid) {
            if let Some(k) = t["nodes"][name]["max_rss_kb"].as_f64() {
                rss.push(k / 1024.0);
            }
        }
    }
    let cpu_total: f64 = cpu.iter().sum();
    println!(
        "{label:<26} {:>5} {:>9.1} {:>9.1} {:>9.1} {:>8.3} {:>8.2} {:>9.1} {:>8.1} {:>8.2}",
        t["processes"],
        median(&mut p50),
        median(&mut p99),
        worst99,
        over as f64 / ticks.max(1) as f64 * 100.0,
        median(&mut cpu),
        cpu_total,
        median(&mut rss),
        t["startup_s"].as_f64().unwrap_or(f64::NAN),
    );
}

/// CPU seconds (user + system) of the children that have ended so far.
fn children_cpu() -> f64 {
    // SAFETY: getrusage fills the struct it is given.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    unsafe { libc::getrusage(libc::RUSAGE_CHILDREN, &mut u) };
    let s = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    s(u.ru_utime) + s(u.ru_stime)
}

/// One `lagnet sim` of formation_n at `n` for `seconds`: (stepping wall
/// s, process CPU s, simulated s per wall s, messages, peak resident MiB).
fn sim_once(n: usize, seconds: f64, threads: usize) -> (f64, f64, f64, f64, f64) {
    let cpu0 = children_cpu();
    let s = run(
        "sim",
        n,
        seconds,
        &["vars.rate=200", &format!("--threads={threads}")],
    );
    let cpu = children_cpu() - cpu0;
    let t = &s["timing"];
    (
        t["stepping_wall_s"].as_f64().unwrap(),
        cpu,
        t["sim_seconds_per_wall_second"].as_f64().unwrap(),
        t["messages"].as_f64().unwrap(),
        t["max_rss_kb"].as_f64().unwrap_or(f64::NAN) / 1024.0,
    )
}

/// "median (min-max)" of `v`, and the median.
fn cell(v: &mut [f64]) -> (f64, String) {
    let lo = v.iter().cloned().fold(f64::INFINITY, f64::min);
    let hi = v.iter().cloned().fold(0.0, f64::max);
    let m = median(v);
    (m, format!("{m:.0} ({lo:.0}-{hi:.0})"))
}

/// Per N: the cost of a message over a whole run of S simulated s (S =
/// 400 * 8 / N: about 2.7 M messages), and its marginal cost, the wall
/// time that a run of 2 S takes beyond the run of S over the messages it
/// adds. The whole-run figure carries what a run pays once in proportion
/// to N: filling the channel's queues (0.2-0.8 s of delay: some 200 000
/// messages in flight at N = 1024, against 1 600 at N = 8, each queue
/// grown into fresh pages the kernel zeroes), and accounting at the end
/// for what is still in flight. At N = 8 those are a few ms of a 400 s
/// run; at N = 1024 they fall in a run of 3 s. The marginal figure is
/// what one more message costs once the graph runs steadily.
fn sim_table() {
    println!();
    println!(
        "sim: formation_n.toml at 200 Hz, runs of S = 400 * 8 / N and 2 S simulated s (about 2.7 and 5.4 M messages), 3 of each in turn; ns per message, medians (min-max)"
    );
    println!(
        "{:>5} {:>7} {:>9} {:>18} {:>18} {:>18} {:>18} {:>9} {:>9} {:>8}",
        "N",
        "S s",
        "messages",
        "whole run 1 thr",
        "marginal 1 thr",
        "whole run 2 thr",
        "marginal 2 thr",
        "CPU ns 1",
        "CPU ns 2",
        "RSS MiB"
    );
    let mut ratios = Vec::new();
    for n in [8usize, 64, 256, 1024] {
        let seconds = 400.0 * 8.0 / n as f64;
        let (mut whole, mut marginal, mut cpu) =
            ([vec![], vec![]], [vec![], vec![]], [vec![], vec![]]);
        let (mut msgs, mut rss) = (0.0, 0.0);
        for _ in 0..3 {
            for (k, threads) in [1usize, 2].into_iter().enumerate() {
                let (w1, c1, _, m1, r) = sim_once(n, seconds, threads);
                let (w2, _, _, m2, _) = sim_once(n, 2.0 * seconds, threads);
                whole[k].push(w1 / m1 * 1e9);
                marginal[k].push((w2 - w1) / (m2 - m1) * 1e9);
                cpu[k].push(c1 / m1 * 1e9);
                (msgs, rss) = (m1, r);
            }
        }
        let (w1, s_w1) = cell(&mut whole[0]);
        let (g1, s_g1) = cell(&mut marginal[0]);
        let (w2, s_w2) = cell(&mut whole[1]);
        let (g2, s_g2) = cell(&mut marginal[1]);
        ratios.push((n, [w1, g1, w2, g2]));
        println!(
            "{n:>5} {seconds:>7.3} {msgs:>9.0} {s_w1:>18} {s_g1:>18} {s_w2:>18} {s_g2:>18} {:>9.0} {:>9.0} {rss:>8.0}",
            median(&mut cpu[0]),
            median(&mut cpu[1]),
        );
    }
    println!("against N = 8 (medians): whole run 1 thread, marginal 1 thread, whole run 2 threads, marginal 2 threads");
    let base = ratios[0].1;
    for (n, r) in &ratios {
        println!(
            "{n:>5} {:>8.2} {:>8.2} {:>8.2} {:>8.2}",
            r[0] / base[0],
            r[1] / base[1],
            r[2] / base[2],
            r[3] / base[3]
        );
    }
    for threads in [1, 2] {
        let (w, _, speed, m, r) = sim_once(1024, 80.0, threads);
        println!(
            "N = 1024, the graph's 80 s, {threads} thread(s): {speed:.2} simulated s per wall s ({m:.0} messages, {:.0} ns each, {r:.0} MiB)",
            w / m * 1e9
        );
    }
}

/// What `lagnet sim` costs besides stepping, against N: the whole
/// process's wall time for 0.05 simulated s (loading and checking the
/// graph, building every logic, sizing the series, the metrics and the
/// summary) and its stepping, three runs each (medians). Linear costs
/// give a flat time per agent; a lookup that lists the graph per agent
/// shows as a time per agent growing with N.
fn fixed_costs() {
    println!();
    println!("sim: set-up and summary, formation_n.toml for 0.05 simulated s, 3 runs (medians)");
    println!(
        "{:>5} {:>10} {:>12} {:>16}",
        "N", "wall s", "stepping s", "wall ms / agent"
    );
    for n in [256usize, 1024, 4096] {
        let (mut wall, mut step) = (Vec::new(), Vec::new());
        for _ in 0..3 {
            let t = std::time::Instant::now();
            let s = run("sim", n, 0.05, &["--threads=1"]);
            wall.push(t.elapsed().as_secs_f64());
            step.push(s["timing"]["stepping_wall_s"].as_f64().unwrap());
        }
        let w = median(&mut wall);
        println!(
            "{n:>5} {w:>10.2} {:>12.2} {:>16.3}",
            median(&mut step),
            w * 1e3 / n as f64
        );
    }
}

fn main() {
    if std::env::args().any(|a| a == "--list" || a == "--test") {
        return;
    }
    require_build();
    if std::env::args().skip(1).any(|a| a == "sim") {
        fixed_costs();
        sim_table();
        return;
    }
    let seconds: f64 = std::env::var("LAGNET_SCALE_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(20.0);
    println!(
        "scale benchmark: formation_n.toml, loops at 100 Hz, {seconds} s per run, no recorder"
    );
    println!(
        "{:<26} {:>5} {:>9} {:>9} {:>9} {:>8} {:>8} {:>9} {:>8} {:>8}",
        "",
        "procs",
        "p50 us",
        "p99 us",
        "worst p99",
        "missed%",
        "cpu%/nd",
        "cpu% all",
        "RSS MiB",
        "start s"
    );
    for n in [4usize, 16, 64] {
        row(&format!("N = {n} processes"), &run("run", n, seconds, &[]));
        row(
            &format!("N = {n} composed (4 fleets)"),
            &run("run", n, seconds, &[COMPOSED]),
        );
        row(
            &format!("N = {n} one phase"),
            &run("run", n, seconds, &[ONE_PHASE]),
        );
    }
    sim_table();
}
