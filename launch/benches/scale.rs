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
//! Run: `cargo build --release --workspace && cargo bench -p lagnet-launch --bench scale`
//! (`LAGNET_SCALE_SECONDS`, default 20, sets each run's length).

#[path = "common/mod.rs"]
mod common;
use common::{lagnet, require_build, root};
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
        c.args(["--set", set]);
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

fn main() {
    if std::env::args().any(|a| a == "--list" || a == "--test") {
        return;
    }
    require_build();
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
    let sim_s = 20.0;
    let s = run("sim", 1024, sim_s, &[]);
    println!(
        "N = 1024 in sim ({sim_s} s simulated): {:.2} simulated s per wall s ({:.1} s wall stepping)",
        s["timing"]["sim_seconds_per_wall_second"].as_f64().unwrap_or(f64::NAN),
        s["timing"]["stepping_wall_s"].as_f64().unwrap_or(f64::NAN),
    );
}
