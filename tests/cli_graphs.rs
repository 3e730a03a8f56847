//! `lagnet check` on template graphs, through the real binary: the expanded
//! 64-agent graph, `--set` on one expanded node, and a bad template refused
//! with its location and index. No processes of a graph are started.

use lagnet_tests::{graph, lagnet, run, scratch, summary};

fn check(args: &[&str]) -> (i32, String, String) {
    let o = lagnet()
        .arg("check")
        .args(args)
        .output()
        .expect("lagnet runs");
    (
        o.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&o.stdout).to_string(),
        String::from_utf8_lossy(&o.stderr).to_string(),
    )
}

#[test]
fn check_names_a_few_nodes_and_counts_the_rest() {
    let g = graph("formation_n.toml");
    let (code, out, err) = check(&[&g, "--set", "vars.n=64"]);
    assert_eq!(code, 0, "{err}");
    assert!(
        out.contains("ok (68 nodes: coord, errors, master, net, vehicle1,"),
        "{out}"
    );
    assert!(out.contains("vehicle8, ... and 56 more"), "{out}");
    assert!(!out.contains("vehicle9"), "{out}");
    let (code, out, err) = check(&[&graph("mrrc_manipulator.toml")]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("ok (4 nodes: "), "{out}");
    assert!(!out.contains("more"), "{out}");
}

#[test]
fn check_expand_prints_64_agents_and_their_routes() {
    let g = graph("scale_helicopters.toml");
    let (code, out, err) = check(&["--expand", &g]);
    assert_eq!(code, 0, "{err}");
    assert!(
        out.starts_with("graph scale_helicopters: 130 nodes, 128 channel routes"),
        "{out}"
    );
    let plants = out.lines().filter(|l| l.starts_with("node heli")).count();
    let controllers = out.lines().filter(|l| l.starts_with("node ctl")).count();
    assert_eq!((plants, controllers), (64, 64));
    assert!(
        out.contains("  route127: heli64/state -> heli64/state/rx  delay 0.815 s"),
        "{out}"
    );
    assert!(out.contains("  in  state <- heli64/state/rx"), "{out}");

    // the JSON form is what the nodes receive; --set reaches one expanded node
    let (code, out, err) = check(&[
        "--json",
        &g,
        "--set",
        "vars.n=4",
        "--set",
        "heli3.q0=[0.6,0.9,-0.5,0.0]",
    ]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).expect("JSON");
    let nodes = v["nodes"].as_array().unwrap();
    assert_eq!(nodes.len(), 10);
    let heli3 = nodes.iter().find(|n| n["name"] == "heli3").unwrap();
    assert_eq!(
        heli3["kind"]["spec"]["q0"],
        serde_json::json!([0.6, 0.9, -0.5, 0.0])
    );
}

#[test]
fn a_bad_template_is_refused_with_its_location_and_index() {
    let g = graph("scale_helicopters.toml");
    let (code, _, err) = check(&[&g, "--set", "heli7.q0=[1.0]"]);
    assert_eq!(code, 2);
    assert!(
        err.contains("--set heli7.q0=[1.0]: field `nodes.heli7.q0`: has 1 entries, model helicopter4 has 4 coordinates"),
        "{err}"
    );
    let bad = lagnet_tests::workspace().join("tests/graphs/invalid/stability_in_template.toml");
    let (code, _, err) = check(&[bad.to_str().unwrap()]);
    assert_eq!(code, 2);
    assert!(
        err.contains(
            "stability_in_template.toml:41:5 (template `ctl{i}`, i = 11): field `nodes.ctl11.b`"
        ) && err.contains("Theorem 3.3.1"),
        "{err}"
    );
}

/// Out-of-range run arguments are refused before anything starts, with
/// the range in the message (they used to panic after the nodes had
/// started: `--duration 1e300`, `--speed 1e-300`; `--duration -1` got
/// clap's "unexpected argument").
#[test]
fn out_of_range_run_arguments_start_nothing() {
    let g = graph("mrrc_manipulator.toml");
    let dir = lagnet_tests::scratch("bad-args");
    for (args, want) in [
        (
            vec!["--duration", "1e300"],
            "--duration 1e300 s: expected (0, 10000000] s",
        ),
        (
            vec!["--speed", "1e-300"],
            "expected a speed factor in [0.001, 1000]",
        ),
        (vec!["--duration", "-1"], "--duration -1 s: expected"),
        (
            vec!["--speed", "0.001", "--duration", "1e6"],
            "of wall time (at most 10000000 s)",
        ),
    ] {
        let o = lagnet()
            .args(["run", &g, "--out", dir.to_str().unwrap()])
            .args(&args)
            .output()
            .expect("lagnet runs");
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(want), "{args:?}: {err}");
        assert!(!dir.exists(), "{args:?}: a run directory was made");
    }
}

/// `lagnet sim` of launch/graphs/`file` into `dir` with `extra`, which
/// must succeed: its standard error.
fn sim_into(dir: &std::path::Path, file: &str, extra: &[&str]) -> String {
    let g = graph(file);
    let mut args = vec!["sim", &g, "--force", "--out", dir.to_str().unwrap()];
    args.extend_from_slice(extra);
    let out = run(&args);
    assert!(out.status.success(), "lagnet sim {file} {extra:?} failed");
    String::from_utf8_lossy(&out.stderr).to_string()
}

/// A channel split over processes changes no result: `sim` of Section
/// 7.4.2's four agents (each sensing the three others through its own
/// route, with 0.3 m of noise drawn per route from the route's seeded
/// RNG) gives the same metrics, to the bit, with its channel in one part
/// or three.
#[test]
fn a_split_channel_gives_the_results_of_the_whole_one() {
    let metrics = |sets: &[&str]| -> serde_json::Value {
        let dir = scratch(&format!("split-sim-{}", sets.len()));
        let args = [&["--no-record"][..], sets].concat();
        sim_into(&dir, "avoid_four_coop.toml", &args);
        let s = summary(&dir);
        let _ = std::fs::remove_dir_all(&dir);
        s["metrics"].clone()
    };
    let whole = metrics(&[]);
    let split = metrics(&["--set", "net.split=3"]);
    assert!(whole.as_object().is_some_and(|m| !m.is_empty()), "{whole}");
    assert_eq!(whole, split);
}

/// An unrecorded sim keeps only what its metrics and figures say they
/// read, and counts the rest; its summary is the recorded sim's all the
/// same (counts per topic included). A figure that plots a channel's
/// delivery says so itself: the delivery is kept from the start and the
/// figure is the recorded run's. Where the metrics say nothing (the
/// teleoperation metrics declare no reads), deliveries are only counted;
/// a figure of one then makes the run be stepped again keeping every
/// series, which the run says, and draws what the recorded run draws.
#[test]
fn an_unrecorded_sim_keeps_the_deliveries_only_when_read() {
    let sim = |file: &str, tag: &str, extra: &[&str]| {
        let dir = scratch(&format!("keep-{tag}"));
        let args = [&["--duration", "10"][..], extra].concat();
        let stderr = sim_into(&dir, file, &args);
        let s = summary(&dir);
        (dir, s, stderr)
    };
    let again = "stepping the run again keeping every series";
    let same = |s: &serde_json::Value, rec: &serde_json::Value, route: &str| {
        assert_eq!(s["metrics"], rec["metrics"]);
        assert_eq!(s["passivity"], rec["passivity"]);
        assert_eq!(s["channel"], rec["channel"]);
        // the deliveries counted as the recorded run counts them
        let p = &s["timing"]["published"];
        assert_eq!(p, &rec["timing"]["published"]);
        assert!(p[route].as_u64().unwrap() > 1000, "{p}");
    };
    let fig =
        |d: &std::path::Path, f: &str| std::fs::read(d.join(format!("plots/{f}.svg"))).unwrap();
    // the MRRC metrics say what they read
    let mrrc = "mrrc_manipulator.toml";
    let plot_rx = "figures.0.series.0.key=\"plant/state/rx\"";
    let (d_rec, rec, _) = sim(mrrc, "rec", &["--set", plot_rx]);
    let (d_plain, plain, e_plain) = sim(mrrc, "plain", &["--no-record"]);
    let (d_rx, rx, e_rx) = sim(mrrc, "rx", &["--no-record", "--set", plot_rx]);
    assert!(!e_plain.contains(again), "{e_plain}");
    assert!(!e_rx.contains(again), "{e_rx}");
    for s in [&plain, &rx] {
        same(s, &rec, "net.route0");
    }
    let proximal = "fig3_5_proximal";
    assert_eq!(
        fig(&d_rx, proximal),
        fig(&d_rec, proximal),
        "the figure of a delivery"
    );
    assert_ne!(
        fig(&d_plain, proximal),
        fig(&d_rec, proximal),
        "(the plain run plots the plant's own state)"
    );
    // the teleoperation metrics do not
    let teleop = "teleop_1dof_wall.toml";
    let plot_wave = [
        "--set",
        "figures.0.series.0.key=\"master/wave/rx\"",
        "--set",
        "figures.0.series.0.field=\"wave[0]\"",
    ];
    let (d_trec, trec, _) = sim(teleop, "trec", &plot_wave);
    let (d_twave, twave, e_twave) = sim(
        teleop,
        "twave",
        &[&["--no-record"][..], &plot_wave].concat(),
    );
    assert!(
        e_twave.contains(again) && e_twave.contains("net.route0"),
        "{e_twave}"
    );
    same(&twave, &trec, "net.route0");
    let positions = "fig5_3_positions";
    assert_eq!(fig(&d_twave, positions), fig(&d_trec, positions));
    for d in [d_rec, d_plain, d_rx, d_trec, d_twave] {
        let _ = std::fs::remove_dir_all(d);
    }
}
