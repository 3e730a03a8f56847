//! What the live view costs and how much of the run it delivers.
//!
//! `cargo bench -p lagnet-launch --bench live [-- --reps N --graph G]`
//! runs the graph (default the 120 s manipulator at its speed 10) N times
//! in each of three set-ups, interleaved so that machine noise falls on
//! all alike: without `--live` (the baseline), with `--live` and nobody
//! connected, and with `--live` and one client subscribed to every topic
//! (`lagnet_live::probe`, what Foxglove's app would receive). Prints, per
//! set-up, the median and worst over the repetitions of: messages served
//! per wall second, messages the client received and the sequence gaps it
//! saw (messages dropped on the way to it), the live view's CPU, and the
//! control loops' missed deadlines and period error p99.

#[path = "common/mod.rs"]
mod common;

use serde_json::Value;
use std::process::Command;
use std::time::Duration;

fn arg(name: &str) -> Option<String> {
    let a: Vec<String> = std::env::args().collect();
    a.iter()
        .position(|x| x == name)
        .and_then(|i| a.get(i + 1).cloned())
}

fn json(p: &std::path::Path) -> Value {
    std::fs::read_to_string(p)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or(Value::Null)
}

#[derive(Default, Clone)]
struct Sample {
    served_per_s: f64,
    received: f64,
    served: f64,
    gaps: f64,
    client_rate: f64,
    live_cpu_s: f64,
    overruns: f64,
    period_p99_us: f64,
}

fn once(graph: &str, mode: &str, i: usize) -> Sample {
    let dir = std::env::temp_dir().join(format!(
        "lagnet-bench-live-{mode}-{i}-{}",
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&dir);
    let mut c = Command::new(common::lagnet());
    c.current_dir(common::root())
        .args(["run", graph, "--quiet", "--out"])
        .arg(&dir);
    if mode != "off" {
        c.args(["--live", ":0"]);
    }
    let mut child = c
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("lagnet run");
    let mut probe = None;
    if mode == "client" {
        let url = loop {
            if let Some(u) = json(&dir.join("live.json"))["url"].as_str() {
                break u.to_string();
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        probe = Some(
            lagnet_live::probe(
                &url,
                &lagnet_live::ProbeOptions {
                    connect_timeout: 10.0,
                    seconds: 600.0,
                    until_quiet: Some(3.0),
                    keep: 0,
                },
            )
            .expect("probe"),
        );
    }
    child.wait().expect("wait");
    let s = json(&dir.join("summary.json"));
    let live = json(&dir.join("live.stats.json"));
    let mut out = Sample::default();
    for n in s["nodes"].as_array().into_iter().flatten() {
        let name = n["name"].as_str().unwrap_or_default();
        if name == "recorder" || name == "live" {
            continue;
        }
        let st = json(&dir.join(format!("{name}.stats.json")));
        out.overruns += st["overruns"].as_f64().unwrap_or(0.0);
        out.period_p99_us = out
            .period_p99_us
            .max(st["period_error_us"]["p99"].as_f64().unwrap_or(0.0));
    }
    out.served_per_s = live["served_per_s"].as_f64().unwrap_or(0.0);
    out.served = live["served"].as_f64().unwrap_or(0.0);
    out.live_cpu_s = live["cpu_s"].as_f64().unwrap_or(0.0);
    if let Some(p) = probe {
        out.received = p.received() as f64;
        out.gaps = p.gaps() as f64;
        out.client_rate = p.rate();
    }
    let _ = std::fs::remove_dir_all(&dir);
    out
}

fn med_max(v: &[f64]) -> (f64, f64) {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    // the lower middle for an even count
    (s[(s.len() - 1) / 2], *s.last().unwrap())
}

fn main() {
    common::require_build();
    let reps: usize = arg("--reps").and_then(|r| r.parse().ok()).unwrap_or(3);
    let graph = arg("--graph").unwrap_or_else(|| "launch/graphs/mrrc_manipulator.toml".into());
    let modes = ["off", "idle", "client"];
    let mut all: Vec<Vec<Sample>> = vec![Vec::new(); modes.len()];
    for i in 0..reps {
        for (m, mode) in modes.iter().enumerate() {
            all[m].push(once(&graph, mode, i));
        }
    }
    println!("live view, {graph}, {reps} repetitions per set-up (median / worst)");
    println!(
        "{:<8} {:>16} {:>20} {:>14} {:>16} {:>16} {:>18}",
        "set-up",
        "served msg/s",
        "client received",
        "client gaps",
        "client msg/s",
        "live CPU s",
        "missed deadlines"
    );
    for (m, mode) in modes.iter().enumerate() {
        let col = |f: fn(&Sample) -> f64| med_max(&all[m].iter().map(f).collect::<Vec<_>>());
        let (sr, _) = col(|s| s.served_per_s);
        let (rc, _) = col(|s| {
            if s.served > 0.0 {
                s.received / s.served
            } else {
                0.0
            }
        });
        let (gp, gpx) = col(|s| s.gaps);
        let (cr, _) = col(|s| s.client_rate);
        let (cpu, cpux) = col(|s| s.live_cpu_s);
        let (ov, ovx) = col(|s| s.overruns);
        let (p99, p99x) = col(|s| s.period_p99_us);
        println!(
            "{mode:<8} {sr:>16.0} {:>19.2}% {gp:>7.0}/{gpx:<6.0} {cr:>16.0} {cpu:>8.2}/{cpux:<7.2} {ov:>9.0}/{ovx:<8.0} period p99 {p99:.0}/{p99x:.0} us",
            rc * 100.0
        );
    }
}
