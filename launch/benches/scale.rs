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
//! 400 * 8 / N s at N), with `--threads 1` and `--threads 2` (the graph
//! stepped in two partitions), three runs of each in turn (medians, and
//! min-max); the ratio to N = 8 says what grows with N. Then the graph's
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

/// One `lagnet sim` of formation_n at `n` for `seconds`: (wall ns per
/// message stepping, CPU ns per message of the whole process, simulated
/// s per wall s, messages, peak resident MiB).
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
    let msgs = t["messages"].as_f64().unwrap();
    let wall = t["stepping_wall_s"].as_f64().unwrap();
    (
        wall / msgs * 1e9,
        cpu / msgs * 1e9,
        t["sim_seconds_per_wall_second"].as_f64().unwrap(),
        msgs,
        t["max_rss_kb"].as_f64().unwrap_or(f64::NAN) / 1024.0,
    )
}

fn sim_table() {
    println!();
    println!(
        "sim: formation_n.toml at 200 Hz, about 2.7 M messages per run, 3 runs per cell in turn"
    );
    println!(
        "{:>5} {:>8} {:>9} {:>22} {:>22} {:>10} {:>10} {:>9} {:>9} {:>8}",
        "N",
        "sim s",
        "messages",
        "ns/msg 1 thread",
        "ns/msg 2 threads",
        "vs N=8 (1)",
        "vs N=8 (2)",
        "CPU ns 1",
        "CPU ns 2",
        "RSS MiB"
    );
    let mut base = [f64::NAN; 2];
    for n in [8usize, 64, 256, 1024] {
        let seconds = 400.0 * 8.0 / n as f64;
        let (mut wall, mut cpu) = ([vec![], vec![]], [vec![], vec![]]);
        let (mut msgs, mut rss) = (0.0, 0.0);
        for _ in 0..3 {
            for (k, threads) in [1usize, 2].into_iter().enumerate() {
                let (w, c, _, m, r) = sim_once(n, seconds, threads);
                wall[k].push(w);
                cpu[k].push(c);
                (msgs, rss) = (m, r);
            }
        }
        let cell = |v: &mut Vec<f64>| {
            let lo = v.iter().cloned().fold(f64::INFINITY, f64::min);
            let hi = v.iter().cloned().fold(0.0, f64::max);
            (median(v), format!("{:.0} ({lo:.0}-{hi:.0})", median(v)))
        };
        let (m1, c1) = cell(&mut wall[0]);
        let (m2, c2) = cell(&mut wall[1]);
        if n == 8 {
            base = [m1, m2];
        }
        println!(
            "{n:>5} {seconds:>8.3} {msgs:>9.0} {c1:>22} {c2:>22} {:>10.2} {:>10.2} {:>9.0} {:>9.0} {rss:>8.0}",
            m1 / base[0],
            m2 / base[1],
            median(&mut cpu[0]),
            median(&mut cpu[1]),
        );
    }
    for threads in [1, 2] {
        let (w, _, speed, m, r) = sim_once(1024, 80.0, threads);
        println!(
            "N = 1024, the graph's 80 s, {threads} thread(s): {speed:.2} simulated s per wall s ({m:.0} messages, {w:.0} ns each, {r:.0} MiB)"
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
