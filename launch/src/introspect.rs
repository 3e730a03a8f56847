//! Live introspection of running graphs: `lagnet topics`, `lagnet echo`,
//! `lagnet hz` (the habits of `ros2 topic list/echo/hz`).

use lagnet::graph::Graph;
use lagnet::msg::Envelope;
use lagnet_record::envelope_json;
use lagnet_transport::{
    monotonic_ns, processes_of_run, runs_on_disk, Bus, DeadlineTimer, Limits, Subscriber,
    Transport, Wake,
};
use std::time::Duration;

/// Runs with live processes, each with its resolved graph (found through
/// the `--graph` argument of one of its nodes).
pub fn running() -> Vec<(String, Option<Graph>)> {
    let mut out = Vec::new();
    for run in runs_on_disk() {
        let pids = processes_of_run(&run);
        if pids.is_empty() {
            continue;
        }
        let graph = pids.iter().find_map(|pid| {
            let args = lagnet_transport::cmdline_of(*pid)?;
            let path = args
                .windows(2)
                .find(|w| w[0] == "--graph")
                .map(|w| w[1].clone())?;
            Graph::from_json(crate::registry(), &std::fs::read_to_string(path).ok()?).ok()
        });
        out.push((run, graph));
    }
    out
}

/// `lagnet/<run>/<rest>` -> (run, rest).
pub fn split_key(key: &str) -> Result<(String, String), String> {
    let mut it = key.splitn(3, '/');
    match (it.next(), it.next(), it.next()) {
        (Some("lagnet"), Some(run), Some(rest)) if !run.is_empty() && !rest.is_empty() => {
            Ok((run.to_string(), rest.to_string()))
        }
        _ => Err(format!(
            "{key}: expected a key like lagnet/<run>/<node>/<signal> (see `lagnet topics`)"
        )),
    }
}

/// Receive on `key` until `stop` says so; `on_msg(wall_ns, env)` for each.
fn listen(
    key: &str,
    timeout: f64,
    mut on_msg: impl FnMut(u64, &Envelope) -> bool,
) -> Result<u64, String> {
    let (run, rel) = split_key(key)?;
    if processes_of_run(&run).is_empty() {
        return Err(format!("no running run {run} (see `lagnet topics`)"));
    }
    let bus =
        // the least limits: a tool opens the run's services whatever their size
        Bus::open_sized(&run, &format!("introspect{}", std::process::id()), Limits::minimal())
            .map_err(|e| e.to_string())?;
    let subs = vec![bus.subscriber(&rel).map_err(|e| e.to_string())?];
    let timer = DeadlineTimer::new().map_err(|e| e.to_string())?;
    lagnet_runtime::install_signal_handlers();
    let deadline = monotonic_ns() + (timeout * 1e9) as u64;
    let mut n = 0u64;
    bus.with_reactor(&subs, &timer, |r| {
        let mut done = false;
        while !done && !lagnet_runtime::stop_requested() && monotonic_ns() < deadline {
            timer.arm_at(deadline);
            if let Ok(Wake::Interrupted) | Err(_) = r.wait(Duration::from_millis(100)) {
                continue;
            }
            let _ = subs[0].drain(&mut |b| {
                if done {
                    return;
                }
                if let Ok(env) = Envelope::decode(b) {
                    n += 1;
                    done = !on_msg(monotonic_ns(), &env);
                }
            });
        }
    })
    .map_err(|e| e.to_string())?;
    Ok(n)
}

pub fn topics(window: f64) -> Result<u8, String> {
    let runs = running();
    if runs.is_empty() {
        println!("no running lagnet graph");
        return Ok(0);
    }
    for (run, g) in runs {
        let Some(g) = g else {
            println!("run {run}: (graph not readable)");
            continue;
        };
        println!("run {run}: {} ({}), speed x{}", g.name, g.title, g.speed);
        for key in crate::recorder::all_keys(&g) {
            let full = format!("lagnet/{run}/{key}");
            let mut first: Option<(u64, f64)> = None;
            let mut last = (0u64, 0.0);
            let mut kind = String::new();
            let n = listen(&full, window, |ns, env| {
                first.get_or_insert((ns, env.stamp));
                last = (ns, env.stamp);
                if kind != env.body.kind() {
                    kind = env.body.kind().to_string();
                }
                true
            })?;
            let rate = match first {
                Some((t0, _)) if n > 1 && last.0 > t0 => {
                    (n - 1) as f64 / ((last.0 - t0) as f64 * 1e-9)
                }
                _ => 0.0,
            };
            println!("  {full:50} {kind:16} {rate:10.1} msg/s (wall)");
        }
    }
    Ok(0)
}

pub fn echo(key: &str, count: Option<u64>, timeout: f64) -> Result<u8, String> {
    let mut left = count.unwrap_or(u64::MAX);
    let n = listen(key, timeout, |_, env| {
        println!("{}", envelope_json(env));
        left -= 1;
        left > 0
    })?;
    match count {
        Some(c) if n < c => Err(format!("{key}: {n} of {c} messages within {timeout} s")),
        _ => Ok(0),
    }
}

pub fn hz(key: &str, window: f64, count: Option<u64>, timeout: f64) -> Result<u8, String> {
    let mut windows = 0u64;
    let mut start: Option<(u64, f64)> = None;
    let mut n_in = 0u64;
    let want = count.unwrap_or(u64::MAX);
    listen(key, timeout, |ns, env| {
        let (t0, s0) = *start.get_or_insert((ns, env.stamp));
        n_in += 1;
        let dt = (ns - t0) as f64 * 1e-9;
        if dt >= window {
            let sim = env.stamp - s0;
            println!(
                "{key}: {:.1} msg/s wall, {:.1} msg/s simulated ({} messages in {dt:.2} s)",
                (n_in - 1) as f64 / dt,
                if sim > 0.0 {
                    (n_in - 1) as f64 / sim
                } else {
                    0.0
                },
                n_in - 1
            );
            windows += 1;
            start = Some((ns, env.stamp));
            n_in = 1;
        }
        windows < want
    })?;
    match count {
        Some(c) if windows < c => Err(format!(
            "{key}: {windows} of {c} windows within {timeout} s"
        )),
        _ => Ok(0),
    }
}
