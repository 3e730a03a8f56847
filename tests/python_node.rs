//! A node written in Python (`kind = "external"`, docs/protocol.md): the
//! Section 3.4 graph with the Chapter 3 controller replaced by
//! `python/examples/mrrc_controller.py`. In `sim` the plant ends where the
//! built-in controller's graph ends it; as processes the run applies what
//! its own sim applies until a sample comes late.

use lagnet_tests::*;

/// The Python environment `scripts/python-env` makes; without python3 it
/// is absent and these tests say so and pass.
fn python() -> Option<std::path::PathBuf> {
    let p = workspace().join("python/.venv/bin/python");
    if p.exists() {
        Some(p)
    } else {
        eprintln!("python/.venv is missing (scripts/python-env found no python3): skipped");
        None
    }
}

/// The Python graph's run in `dr` published what its sim in `ds` did, row
/// for row, in the four series both Python nodes and the plant write.
fn assert_graph_as_its_sim(dr: &std::path::Path, ds: &std::path::Path, stalled: Option<&str>) {
    let (until, rows) = assert_same_as_sim_until_late(
        dr,
        ds,
        &[
            "plant.state.csv",
            "controller.wave.csv",
            "controller.monitor.csv",
            "tracking.error.csv",
        ],
    );
    eprintln!("{rows} rows as in sim, until t = {until} s");
    match stalled {
        None => assert!(rows > 0),
        Some(why) => eprintln!("not held to a row as sim's: the host stalled every try ({why})"),
    }
}

fn final_q(s: &serde_json::Value) -> Vec<f64> {
    vec_of(&s["metrics"]["final_q"])
}

#[test]
fn the_python_controller_ends_where_the_built_in_one_does_in_sim() {
    if python().is_none() {
        return;
    }
    let _l = graph_lock();
    let (py, rs) = (scratch("py-sim"), scratch("rs-sim"));
    let sim = |g: &str, dir: &std::path::Path| {
        let out = run(&["sim", &graph(g), "--out", dir.to_str().unwrap(), "--force"]);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        summary(dir)
    };
    let (p, r) = (
        sim("mrrc_manipulator_python.toml", &py),
        sim("mrrc_manipulator.toml", &rs),
    );
    assert_eq!(p["status"], "ok", "{}", p["status"]);
    let (qp, qr) = (final_q(&p), final_q(&r));
    assert_eq!(qp.len(), 2);
    for (a, b) in qp.iter().zip(&qr) {
        assert!((a - b).abs() < 1e-6, "python {qp:?}, built-in {qr:?}");
    }
    // the same figures from the Python controller's monitor
    assert!(py.join("plots/fig3_5_proximal.png").exists());
    // the event-driven node answered every state delivered to the
    // controller's side, stamped with its due time, with q_d - q
    let (h, states) = csv(&py.join("net.route1.csv"));
    let (he, errs) = csv(&py.join("tracking.error.csv"));
    assert_eq!(errs.len(), states.len());
    assert!(errs.len() > 1000, "{}", errs.len());
    let col = |h: &[String], c: &str| h.iter().position(|x| x == c).unwrap();
    let pi = std::f64::consts::PI; // the graph's constant q_d
    for (s, e) in states.iter().zip(&errs) {
        assert_eq!(e[col(&he, "stamp")], s[col(&h, "due")]);
        assert_eq!(e[col(&he, "e[0]")], pi - s[col(&h, "q[0]")]);
        assert_eq!(e[col(&he, "e[1]")], pi - s[col(&h, "q[1]")]);
        let age = e[col(&he, "age[0]")];
        assert!((age - 1.0).abs() < 1e-9, "{age}"); // T1
    }
    assert!(py.join("plots/tracking_error.png").exists());
    let e = vec_of(&p["metrics"]["compensator_energy_min"]);
    assert!(e.iter().all(|x| *x >= 0.0), "{e:?}");
}

#[test]
fn the_python_controller_runs_as_a_process_of_the_run() {
    if python().is_none() {
        return;
    }
    let _l = graph_lock();
    let (dr, ds) = (scratch("py-run"), scratch("py-run-sim"));
    let g = graph("mrrc_manipulator_python.toml");
    // speed 2: the program has 2.5 ms of wall time per 200 Hz tick
    let args = ["--duration", "10", "--speed", "2", "--force"];
    let out = run(&[&["sim", &g, "--out", ds.to_str().unwrap()][..], &args[..]].concat());
    assert!(out.status.success());
    let tried = run_ok_unless_stalled(&g, &dr, &args, 10);
    let s = &tried.summary;
    // the controller is its own process, the launcher standing in for its binary
    let ctl = summary_node(&s, "controller");
    assert_eq!(ctl["binary"], "external-node", "{ctl}");
    assert_eq!(ctl["program"], "lagnet", "{ctl}");
    assert_eq!(ctl["exit_status"], "exit code 0", "{ctl}");
    let tracking = summary_node(&s, "tracking");
    assert_eq!(tracking["exit_status"], "exit code 0", "{tracking}");
    assert_graph_as_its_sim(&dr, &ds, tried.stalled.as_deref());
    assert_clean(s["run_id"].as_str().unwrap());
}

#[test]
fn a_python_node_on_the_bus_opens_its_own_ports_and_runs_as_its_sim() {
    if python().is_none() {
        return;
    }
    let _l = graph_lock();
    let (dr, ds) = (scratch("py-bus"), scratch("py-bus-sim"));
    let g = graph("mrrc_manipulator_python.toml");
    let args = [
        "--duration",
        "10",
        "--speed",
        "2",
        "--force",
        "--set",
        "controller.transport=\"bus\"",
        // the event-driven node reads q_d from the controller's monitor:
        // the bus controller then rings its doorbell
        "--set",
        "tracking.inputs.reference=\"controller/monitor\"",
        // the loop's real-time options reach the program (the shell sets
        // the policy before exec, the program locks its own memory)
        "--set",
        "controller.realtime={policy=\"fifo\",priority=11,lock_memory=true}",
    ];
    let out = run(&[&["sim", &g, "--out", ds.to_str().unwrap()][..], &args[..]].concat());
    assert!(out.status.success());
    let tried = run_ok_unless_stalled(&g, &dr, &args, 10);
    let s = &tried.summary;
    // the program was handed its plan and wrote the node's report itself
    let plan: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dr.join("controller.plan.json")).unwrap())
            .unwrap();
    assert_eq!(plan["op"], "bus");
    assert_eq!(plan["inputs"][1]["key"], "plant/state/rx");
    // the monitor goes to an event-driven reader: its doorbell, input 0
    // (the channel, which polls its inputs, has none)
    let port = |p: &str| {
        plan["outputs"]
            .as_array()
            .unwrap()
            .iter()
            .find(|o| o["port"] == p)
            .cloned()
            .unwrap()
    };
    assert_eq!(port("monitor")["doorbells"][0]["event_id"], 0, "{plan}");
    assert_eq!(port("wave")["doorbells"], serde_json::json!([]), "{plan}");
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dr.join("controller.stats.json")).unwrap())
            .unwrap();
    assert_eq!(stats["logic"]["transport"], "bus", "{stats}");
    assert_eq!(stats["ticks"], 2000, "{stats}");
    assert_eq!(plan["realtime"]["policy"], "fifo", "{plan}");
    let rt = &stats["realtime"];
    if unsafe { libc::geteuid() } == 0 {
        assert_eq!(
            (rt["policy"].as_str(), rt["priority"].as_i64()),
            (Some("fifo"), Some(11)),
            "{rt}"
        );
        assert!(rt["locked_kb"].as_u64().unwrap() > 0, "{rt}");
    } else {
        // refused by the kernel: said in the log, the run as without
        assert_eq!(rt["policy"], "other", "{rt}");
    }
    let ctl = summary_node(&s, "controller");
    assert_eq!(ctl["exit_status"], "exit code 0", "{ctl}");
    // what it published reached the plant through the channel, and the
    // plant's state reached it: the same numbers as sim, row for row
    assert_graph_as_its_sim(&dr, &ds, tried.stalled.as_deref());
    // its messages are in the recording, and its shared memory is gone
    let rec = &s["recording"]["topics"]["controller/wave"];
    assert_eq!(rec["recorded"], 2000, "{}", s["recording"]);
    assert_clean(s["run_id"].as_str().unwrap());
}

#[test]
fn a_python_node_that_breaks_the_protocol_stops_the_graph_and_says_why() {
    if python().is_none() {
        return;
    }
    let _l = graph_lock();
    // a program that answers the start and then writes garbage
    let dir = scratch("py-bad");
    std::fs::create_dir_all(&dir).unwrap();
    let script = dir.join("bad.py");
    std::fs::write(
        &script,
        "import sys, json\nfor line in sys.stdin:\n    r = json.loads(line)\n    print(json.dumps({'op': 'ready'}) if r['op'] == 'start' else 'not json', flush=True)\n",
    )
    .unwrap();
    let py = python().unwrap();
    let cmd = format!(
        "controller.command=[\"{}\", \"{}\"]",
        py.display(),
        script.display()
    );
    let g = graph("mrrc_manipulator_python.toml");
    let out = run(&[
        "sim",
        &g,
        "--out",
        dir.join("sim").to_str().unwrap(),
        "--duration",
        "2",
        "--set",
        &cmd,
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("not JSON") && err.contains("controller"),
        "{err}"
    );
    let out = run(&[
        "run",
        &g,
        "--out",
        dir.join("run").to_str().unwrap(),
        "--duration",
        "2",
        "--set",
        &cmd,
    ]);
    assert!(!out.status.success());
    let s = summary(&dir.join("run"));
    assert!(
        s["status"].as_str().unwrap().contains("controller"),
        "{}",
        s["status"]
    );
    let log = std::fs::read_to_string(dir.join("run/controller.log")).unwrap();
    assert!(log.contains("not JSON"), "{log}");
    assert_clean(s["run_id"].as_str().unwrap());
}
