//! Network scale benchmark (prints figures; not a test; issue 29): the
//! largest shared network one channel process emulates in real time.
//!
//! A graph of N sources at 1 kHz (one composed process, one phase: they
//! sample together, as a synchronized bus does) whose routes all cross one
//! CAN bus at 1 Gbit/s (so the medium itself never saturates: what is
//! measured is the emulation), against the same routes without the
//! network (today's per-route cost), for N = 4 to 128: `lagnet run` at
//! speed 1 for 10 s each, `--no-record`.
//!
//! Per run: frames per wall second; the channel process's CPU (% of one
//! core, and us per message); its wake-ups; the frames that reached the
//! channel after their guard (`late_frames`: from then on `run` may
//! differ from `sim`); the delivery error (publish minus due) of the
//! median route, p50 and p99; the sources' missed deadlines. The largest
//! network emulated in real time is the largest N with under 1 % of its
//! frames late.
//!
//! Run: `cargo build --release --workspace && cargo bench -p lagnet-launch --bench network_scale`
//! (`LAGNET_NETWORK_SECONDS`, default 10, sets each run's length;
//! `LAGNET_NETWORK_N=4,16` the N measured).

#[path = "common/mod.rs"]
mod common;
use common::{lagnet, require_build};
#[allow(dead_code)]
const _ROOT: fn() -> std::path::PathBuf = common::root;
use serde_json::Value;
use std::process::Command;

const RATE: f64 = 1000.0;

fn graph(n: usize, network: bool, seconds: f64) -> String {
    let mut s =
        format!("[scenario]\nname = \"network_scale\"\nduration = {seconds}\nspeed = 1.0\n\n");
    if network {
        s += "[networks.bus]\nmedium = \"can\"\nrate = 1e9\n\n";
    }
    for i in 0..n {
        s += &format!(
            "[nodes.src{i}]\nkind = \"master\"\nrate = {RATE}\nprocess = \"sources\"\n[[nodes.src{i}.schedule]]\nat = 0.0\nq_d = [0.0, 0.0]\n\n"
        );
    }
    s += "[nodes.net]\nkind = \"channel\"\n";
    for i in 0..n {
        s += &format!("[[nodes.net.routes]]\nfrom = \"src{i}/reference\"\ndelay = 0.01\n");
        if network {
            s += &format!("network = \"bus\"\nbits = 200\npriority = {i}\n");
        }
    }
    s
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

/// One run: (frames per s, channel CPU %, us per message, wake-ups per
/// s, late %, delivery error p50 and p99 of the median route, sources'
/// missed deadlines %).
fn run(n: usize, network: bool, seconds: f64) -> Option<[f64; 8]> {
    let dir = std::env::temp_dir().join(format!(
        "lagnet-network-scale-{n}-{network}-{}",
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("network_scale.toml");
    std::fs::write(&file, graph(n, network, seconds)).unwrap();
    let out_dir = dir.join("run");
    let out = Command::new(lagnet())
        .args(["run", file.to_str().unwrap(), "--quiet", "--no-record"])
        .args(["--out", out_dir.to_str().unwrap()])
        .output()
        .expect("lagnet runs");
    assert!(
        out.status.success() || out.status.code() == Some(1),
        "N={n}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let read = |f: &str| -> Option<Value> {
        serde_json::from_str(&std::fs::read_to_string(out_dir.join(f)).ok()?).ok()
    };
    let (Some(stats), Some(summary)) = (read("net.stats.json"), read("summary.json")) else {
        let err = String::from_utf8_lossy(&out.stderr);
        println!(
            "{n:>4} the run left no report: {}",
            err.lines().last().unwrap_or("")
        );
        let _ = std::fs::remove_dir_all(&dir);
        return None;
    };
    let _ = std::fs::remove_dir_all(&dir);
    let wall = summary["duration_s"].as_f64().unwrap();
    let frames: f64 = stats["logic"]["routes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["in"].as_f64().unwrap())
        .sum();
    let delivered: f64 = stats["logic"]["routes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["out"].as_f64().unwrap())
        .sum();
    let late = stats["logic"]["networks"]
        .as_array()
        .and_then(|a| a.first())
        .map_or(0.0, |x| x["late_frames"].as_f64().unwrap());
    let errs = stats["delivery_error_us"].as_object().unwrap();
    let p = |k: &str| median(errs.values().map(|v| v[k].as_f64().unwrap()).collect());
    let cpu = stats["cpu_s"].as_f64().unwrap();
    let wakes = stats["wakeups"].as_f64().unwrap_or(f64::NAN);
    let (mut ticks, mut over) = (0.0, 0.0);
    for (name, v) in summary["timing"]["nodes"].as_object().unwrap() {
        if name.starts_with("src") {
            ticks += v["ticks"].as_f64().unwrap();
            over += v["overruns"].as_f64().unwrap();
        }
    }
    Some([
        frames / wall,
        cpu / wall * 100.0,
        cpu / delivered * 1e6,
        wakes / wall,
        late / frames * 100.0,
        p("p50"),
        p("p99"),
        over / ticks.max(1.0) * 100.0,
    ])
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.iter().any(|a| a == "--list" || a == "--test") {
        return;
    }
    require_build();
    let seconds: f64 = std::env::var("LAGNET_NETWORK_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(10.0);
    println!(
        "network scale: N sources at {RATE} Hz through one channel process, {seconds} s each (lagnet run, speed 1, --no-record)"
    );
    println!(
        "{:>4} {:<9} {:>9} {:>8} {:>9} {:>9} {:>8} {:>10} {:>10} {:>9}",
        "N",
        "routes",
        "frames/s",
        "CPU %",
        "us/msg",
        "wakes/s",
        "late %",
        "err p50",
        "err p99",
        "missed %"
    );
    let mut largest = None;
    let ladder: Vec<usize> = std::env::var("LAGNET_NETWORK_N")
        .ok()
        .map(|s| s.split(',').filter_map(|x| x.trim().parse().ok()).collect())
        .unwrap_or_else(|| vec![4, 8, 16, 32, 64, 96, 128]);
    for n in ladder {
        let mut per_msg = [f64::NAN; 2];
        for (k, network) in [false, true].into_iter().enumerate() {
            let Some(r) = run(n, network, seconds) else {
                continue;
            };
            per_msg[k] = r[2];
            println!(
                "{n:>4} {:<9} {:>9.0} {:>8.1} {:>9.2} {:>9.0} {:>8.3} {:>10.1} {:>10.1} {:>9.3}",
                if network { "CAN bus" } else { "plain" },
                r[0],
                r[1],
                r[2],
                r[3],
                r[4],
                r[5],
                r[6],
                r[7]
            );
            if network && r[4] < 1.0 {
                largest = Some((n, r[0]));
            }
        }
        println!(
            "     network / plain CPU per message: {:.2}x",
            per_msg[1] / per_msg[0]
        );
    }
    match largest {
        Some((n, f)) => println!(
            "largest network emulated in real time (under 1 % of frames late): N = {n}, {f:.0} frames/s"
        ),
        None => println!("no N kept its frames within the guard"),
    }
}
