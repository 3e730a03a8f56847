//! The passivity grid (issue: wave lines under time-varying delays and
//! losses): every channel condition x every remedy x the Chapter 3 and 5
//! scenarios, in `sim` (the same logics `lagnet sim` runs, in-process), with
//! each wave line's minimum stored energy, the energy the remedy took out
//! and the scenario's performance metrics.
//!
//! cargo run --release -p lagnet-launch --example passivity_grid -- [--out docs/passivity] [--jobs 2]
//!
//! Writes `grid.md` (a table per scenario) and `grid.json` to --out, and the
//! markdown to stdout. The conditions are relative to each route's own
//! nominal delay T0 (`amplitude 0.5` is 0.5 T0), except the replayed trace
//! (absolute, `launch/graphs/traces/delay_trace.csv`, synthetic) and the
//! jitter (sigma 20 ms).

use lagnet::graph::Graph;
use lagnet::sim::{KeepSeries, Simulator};
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// (name, the route field set for a route of nominal delay d).
type Condition = (&'static str, fn(f64, usize) -> Vec<String>);

fn sine(d: f64, amp: f64, f: f64) -> Vec<String> {
    vec![format!(
        "delay={{model=\"sine\",base={d},amplitude={},frequency={f}}}",
        amp * d
    )]
}

const CONDITIONS: &[Condition] = &[
    ("constant", |_, _| vec![]),
    ("sine 0.1 T0, 0.05 Hz", |d, _| sine(d, 0.1, 0.05)),
    ("sine 0.3 T0, 0.05 Hz", |d, _| sine(d, 0.3, 0.05)),
    ("sine 0.5 T0, 0.05 Hz", |d, _| sine(d, 0.5, 0.05)),
    ("sine 0.1 T0, 0.2 Hz", |d, _| sine(d, 0.1, 0.2)),
    ("sine 0.3 T0, 0.2 Hz", |d, _| sine(d, 0.3, 0.2)),
    ("sine 0.5 T0, 0.2 Hz", |d, _| sine(d, 0.5, 0.2)),
    ("walk [0.5, 1.5] T0, 0.2/s", |d, _| {
        vec![format!(
            "delay={{model=\"walk\",min={},max={},max_rate=0.2}}",
            0.5 * d,
            1.5 * d
        )]
    }),
    ("trace (replayed)", |_, _| {
        vec!["delay={model=\"trace\",file=\"traces/delay_trace.csv\"}".into()]
    }),
    ("jitter normal 20 ms, fifo", |_, _| {
        vec!["jitter={dist=\"normal\",sigma=0.02}".into()]
    }),
    ("bernoulli 1 %", |_, _| {
        vec!["loss={model=\"bernoulli\",p=0.01}".into()]
    }),
    ("bernoulli 5 %", |_, _| {
        vec!["loss={model=\"bernoulli\",p=0.05}".into()]
    }),
    ("bernoulli 20 %", |_, _| {
        vec!["loss={model=\"bernoulli\",p=0.2}".into()]
    }),
    ("gilbert-elliott p 0.05 r 0.25", |_, _| {
        vec!["loss={model=\"gilbert-elliott\",p=0.05,r=0.25}".into()]
    }),
];

const REMEDIES: &[&str] = &["none", "tv-gain", "energy-limit"];

/// (scenario, the metrics shown: (column, path in the metrics JSON)).
const SCENARIOS: &[(&str, &[(&str, &str)])] = &[
    (
        "mrrc_manipulator",
        &[
            ("max abs q_m - q (rad)", "final_tracking_error"),
            ("max settle (s)", "settle_time_s"),
        ],
    ),
    (
        "teleop_1dof_wall",
        &[
            ("contact err mean (m)", "contact_error.mean"),
            ("force refl err", "force_reflection_error"),
            ("rms track (m)", "rms_tracking_error"),
        ],
    ),
    (
        "teleop_2dof_wall",
        &[
            ("contact err mean (m)", "contact_error.mean"),
            ("force refl err", "force_reflection_error"),
            ("rms track (m)", "rms_tracking_error"),
        ],
    ),
];

fn graph(dir: &Path, name: &str, sets: &[String]) -> Result<Graph, String> {
    let file = dir.join(format!("{name}.toml"));
    let text = std::fs::read_to_string(&file).map_err(|e| format!("{}: {e}", file.display()))?;
    let base = dir.to_path_buf();
    let read = move |f: &str| -> Result<String, String> {
        std::fs::read_to_string(base.join(f)).map_err(|e| format!("{f}: {e}"))
    };
    Graph::from_toml_with_files(
        &lagnet::kinds::builtin(),
        &file.to_string_lossy(),
        &text,
        sets,
        &read,
    )
    .map_err(|e| e.to_string())
}

fn run(dir: &Path, scenario: &str, cond: &Condition, remedy: &str) -> Result<Value, String> {
    let g0 = graph(dir, scenario, &[])?;
    let chan = g0
        .node("net")
        .and_then(|n| n.kind.get::<lagnet::kinds::channel::ChannelSpec>())
        .ok_or("no channel named net")?;
    let mut sets = vec![format!("passivity.remedy=\"{remedy}\"")];
    for (i, r) in chan.routes.iter().enumerate() {
        for s in (cond.1)(r.imp.delay.max_delay(), i) {
            sets.push(format!("net.routes.{i}.{s}"));
        }
    }
    let g = graph(dir, scenario, &sets)?;
    let mut s = Simulator::new(&g)?;
    let mut k = KeepSeries::default();
    s.run(g.duration, &mut k);
    let reports: BTreeMap<String, Value> = s.finish(&mut k).into_iter().collect();
    let metrics = lagnet::kinds::builtin().compute_metrics(
        g.metrics.as_ref().ok_or("no metrics")?,
        &g,
        &k.series,
    )?;
    Ok(json!({
        "scenario": scenario,
        "condition": cond.0,
        "remedy": remedy,
        "metrics": metrics,
        "passivity": g.wave_line_report(&reports),
    }))
}

/// A metric as one number: the largest absolute entry of a vector.
fn metric(m: &Value, path: &str) -> Option<f64> {
    let mut v = m;
    for p in path.split('.') {
        v = v.get(p)?;
    }
    match v {
        Value::Number(n) => n.as_f64(),
        Value::Array(a) => a
            .iter()
            .map(|x| x.as_f64().map(f64::abs))
            .collect::<Option<Vec<f64>>>()
            .and_then(|xs| xs.into_iter().reduce(f64::max)),
        _ => None,
    }
}

fn fmt(x: Option<f64>) -> String {
    match x {
        None => "unknown".into(),
        Some(0.0) => "0".into(),
        Some(x) if x.abs() >= 0.01 && x.abs() < 1e4 => format!("{x:.3}"),
        Some(x) => format!("{x:.2e}"),
    }
}

fn main() -> Result<(), String> {
    let mut out: Option<PathBuf> = None;
    let mut jobs = 2usize;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--out" => out = args.next().map(PathBuf::from),
            "--jobs" => {
                jobs = args
                    .next()
                    .and_then(|j| j.parse().ok())
                    .filter(|j| *j > 0)
                    .ok_or("--jobs N")?
            }
            other => return Err(format!("unknown argument {other}")),
        }
    }
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("graphs");
    let mut work = Vec::new();
    for (s, _) in SCENARIOS {
        for c in CONDITIONS {
            for r in REMEDIES {
                work.push((*s, c, *r));
            }
        }
    }
    let t0 = std::time::Instant::now();
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results: Vec<(usize, Result<Value, String>)> = std::thread::scope(|sc| {
        let handles: Vec<_> = (0..jobs)
            .map(|_| {
                sc.spawn(|| {
                    let mut got = Vec::new();
                    loop {
                        let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        let Some((s, c, r)) = work.get(i) else { break };
                        got.push((i, run(&dir, s, c, r)));
                    }
                    got
                })
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().expect("worker"))
            .collect()
    });
    let mut results = results;
    results.sort_by_key(|(i, _)| *i);
    let wall = t0.elapsed().as_secs_f64();
    let mut md = format!(
        "# Passivity grid\n\n{} runs in `sim` ({} conditions x {} remedies x {} scenarios) in {wall:.1} s of wall time ({jobs} threads).\n\
         Per line (in the graph's receiver order): E min = the minimum over the run of the line's stored energy, energy sent minus energy output at the receiving end, at every receiver tick (J; negative: the line generated energy); passive = every line >= -epsilon; dissipated = the energy the remedies took out (J, both lines).\n",
        work.len(),
        CONDITIONS.len(),
        REMEDIES.len(),
        SCENARIOS.len()
    );
    let mut rows_json = Vec::new();
    for (s, cols) in SCENARIOS {
        md.push_str(&format!("\n## {s}\n\n| condition | remedy | E min, line 1 | E min, line 2 | passive | dissipated |"));
        for (c, _) in cols.iter() {
            md.push_str(&format!(" {c} |"));
        }
        md.push_str("\n|---|---|---|---|---|---|");
        md.push_str(&"---|".repeat(cols.len()));
        md.push('\n');
        for ((ws, c, r), (_, res)) in work.iter().zip(&results) {
            if ws != s {
                continue;
            }
            match res {
                Err(e) => md.push_str(&format!("| {} | {r} | error: {e} |\n", c.0)),
                Ok(v) => {
                    let lines = v["passivity"]["lines"]
                        .as_array()
                        .cloned()
                        .unwrap_or_default();
                    let mins: Vec<String> = lines
                        .iter()
                        .map(|l| fmt(l["min_stored"].as_f64()))
                        .collect();
                    let diss: f64 = lines.iter().filter_map(|l| l["dissipated"].as_f64()).sum();
                    md.push_str(&format!(
                        "| {} | {r} | {} | {} | {} | {} |",
                        c.0,
                        mins.first().cloned().unwrap_or_default(),
                        mins.get(1).cloned().unwrap_or_default(),
                        match v["passivity"]["passive"].as_bool() {
                            Some(true) => "yes",
                            Some(false) => "**no**",
                            None => "unknown",
                        },
                        fmt(Some(diss))
                    ));
                    for (_, path) in cols.iter() {
                        md.push_str(&format!(" {} |", fmt(metric(&v["metrics"], path))));
                    }
                    md.push('\n');
                    rows_json.push(v.clone());
                }
            }
        }
    }
    print!("{md}");
    if let Some(o) = out {
        std::fs::create_dir_all(&o).map_err(|e| format!("{}: {e}", o.display()))?;
        std::fs::write(o.join("grid.md"), &md).map_err(|e| e.to_string())?;
        std::fs::write(
            o.join("grid.json"),
            serde_json::to_string_pretty(&rows_json).expect("json"),
        )
        .map_err(|e| e.to_string())?;
        eprintln!("wrote {}", o.join("grid.md").display());
    }
    eprintln!("{} runs, {wall:.1} s", work.len());
    Ok(())
}
