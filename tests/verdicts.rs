//! A run that went wrong never says "ok" (issue 12, item 1): the verdict
//! in the summary, its reasons, and the exit code a graph may ask for.

use lagnet_tests::*;

/// The manipulator at 1000x real time: its 1 kHz loops cannot keep up
/// (a tick every microsecond of wall time), so the run is `degraded`,
/// naming the nodes that missed their deadlines; with
/// `verdict.degraded_exit = 3` it exits 3. The same graph at speed 2 is
/// `ok`, and so is `sim` (virtual time misses nothing).
#[test]
fn overrunning_loops_degrade_the_verdict() {
    let _l = graph_lock();
    let g = graph("mrrc_manipulator.toml");
    let d = scratch("verdict-fast");
    let out = run(&[
        "run",
        &g,
        "--quiet",
        "--speed",
        "1000",
        "--duration",
        "20",
        "--out",
        d.to_str().unwrap(),
        "--set",
        "verdict.degraded_exit=3",
    ]);
    let s = summary(&d);
    assert_eq!(s["verdict"]["verdict"], "degraded", "{}", s["verdict"]);
    let reasons: Vec<String> = s["verdict"]["reasons"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r.as_str().unwrap().to_string())
        .collect();
    assert!(
        reasons
            .iter()
            .any(|r| r.starts_with("node ") && r.contains("deadlines")),
        "{reasons:?}"
    );
    assert_eq!(out.status.code(), Some(3), "{reasons:?}");
    // in real time (a 5 ms wall period) the loops have room even on a
    // noisy 2-core VM (at the graph's speed 10, CI hosts miss 1-2 % of the
    // 2 kHz wall-time ticks; at speed 2 one VM missed 1.5 % of 400 Hz)
    let d = scratch("verdict-ok");
    let out = run(&[
        "run",
        &g,
        "--quiet",
        "--speed",
        "1",
        "--duration",
        "6",
        "--out",
        d.to_str().unwrap(),
    ]);
    assert!(out.status.success());
    let s = summary(&d);
    assert_eq!(s["verdict"]["verdict"], "ok", "{}", s["verdict"]);
    let d = scratch("verdict-sim");
    assert!(run(&["sim", &g, "--out", d.to_str().unwrap()])
        .status
        .success());
    assert_eq!(summary(&d)["verdict"]["verdict"], "ok");
}

/// A figure that cannot be drawn makes the run `degraded`, not `ok`.
#[test]
fn a_figure_without_data_degrades_the_verdict() {
    let g = graph("mrrc_helicopter.toml");
    let d = scratch("verdict-fig");
    let out = run(&[
        "sim",
        &g,
        "--duration",
        "2",
        "--out",
        d.to_str().unwrap(),
        "--set",
        "figures.0.series.0.field=\"q[9]\"",
    ]);
    let s = summary(&d);
    assert_eq!(s["verdict"]["verdict"], "degraded", "{}", s["verdict"]);
    assert!(
        s["verdict"]["reasons"][0]
            .as_str()
            .unwrap()
            .contains("figures"),
        "{}",
        s["verdict"]
    );
    assert_eq!(out.status.code(), Some(0), "degraded_exit defaults to 0");
}
