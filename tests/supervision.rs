//! Supervision and robustness of a running graph: refusal before launch,
//! a crashing node, a killed launcher, Ctrl-C, and garbage on a topic.

use lagnet::msg::{Body, Envelope};
use lagnet_tests::*;
use std::time::Duration;

fn write_graph(name: &str, edit: impl Fn(String) -> String) -> std::path::PathBuf {
    let src = std::fs::read_to_string(graph("mrrc_manipulator.toml")).unwrap();
    let p = std::env::temp_dir().join(format!("lagnet-{name}-{}.toml", std::process::id()));
    std::fs::write(&p, edit(src)).unwrap();
    p
}

/// Bad input is refused before anything starts, with file, line and field.
#[test]
fn bad_graphs_are_refused_before_launch() {
    // b ≥ ρ violates Theorem 3.3.1
    let g = write_graph("unstable", |s| s.replace("b = \"=b\"", "b = 0.55"));
    let line = std::fs::read_to_string(&g)
        .unwrap()
        .lines()
        .position(|l| l.starts_with("b = 0.55"))
        .unwrap()
        + 1;
    let dir = scratch("refused");
    let out = run(&["run", g.to_str().unwrap(), "--out", dir.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains(&format!("{}:{line}:", g.display())), "{err}");
    assert!(
        err.contains("nodes.controller.b")
            && err.contains("Theorem 3.3.1")
            && err.contains("0.55")
            && err.contains("0.5"),
        "{err}"
    );
    assert!(
        !dir.exists(),
        "nothing may be half-started: {} exists",
        dir.display()
    );
    assert!(pids_with(&[dir.to_str().unwrap()]).is_empty());

    // the same through --set, and through `check`
    let out = run(&[
        "check",
        &graph("mrrc_manipulator.toml"),
        "--set",
        "controller.b=0.7",
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr)
        .contains("--set controller.b=0.7: field `nodes.controller.b`"));

    // unknown model, malformed TOML, negative delay, unknown field
    for (name, edit, want) in [
        (
            "model",
            ("manipulator2", "scara9"),
            "unknown model \"scara9\"",
        ),
        (
            "syntax",
            ("kind = \"plant\"", "kind = = \"plant\""),
            "TOML syntax error",
        ),
        (
            "delay",
            ("delay = 0.5", "delay = -0.5"),
            "a delay cannot be negative",
        ),
        (
            "field",
            ("substeps = 4", "substep = 4"),
            "nodes.plant.substep`: unknown field",
        ),
    ] {
        let g = write_graph(name, |s| s.replacen(edit.0, edit.1, 1));
        let out = run(&["check", g.to_str().unwrap()]);
        assert_eq!(out.status.code(), Some(2), "{name}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains(want) && err.contains(&format!("{}:", g.display())),
            "{name}: {err}"
        );
        let _ = std::fs::remove_file(g);
    }
    // a delay trace is read relative to the graph file: missing, unsorted, fine
    let tdir = scratch("trace");
    std::fs::create_dir_all(&tdir).unwrap();
    let tg = tdir.join("g.toml");
    let src = std::fs::read_to_string(graph("mrrc_manipulator.toml")).unwrap();
    std::fs::write(
        &tg,
        src.replacen(
            "delay = 0.5",
            "delay = { model = \"trace\", file = \"wifi.csv\" }",
            1,
        ),
    )
    .unwrap();
    let out = run(&["check", tg.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("routes[0].delay.file")
            && err.contains("cannot read")
            && err.contains("wifi.csv"),
        "{err}"
    );
    std::fs::write(tdir.join("wifi.csv"), "time,delay\n0,0.5\n10,0.6\n5,0.4\n").unwrap();
    let err = String::from_utf8_lossy(&run(&["check", tg.to_str().unwrap()]).stderr).to_string();
    assert!(
        err.contains("wifi.csv:4:") && err.contains("sorted"),
        "{err}"
    );
    std::fs::write(tdir.join("wifi.csv"), "time,delay\n0,0.5\n10,0.6\n").unwrap();
    assert!(run(&["check", tg.to_str().unwrap()]).status.success());
    let _ = std::fs::remove_dir_all(&tdir);

    let out = run(&["check", &graph("mrrc_manipulator.toml")]);
    assert!(out.status.success());
    let _ = std::fs::remove_file(g);
}

/// A node killed mid-run is detected: the launcher stops the others, exits
/// non-zero naming the node and its status, and nothing is left behind.
#[test]
fn a_crashed_node_stops_the_graph_and_is_named() {
    let _l = graph_lock();
    let run_id = format!("crash{}", std::process::id());
    let dir = scratch("crash");
    let child = spawn_run(&run_id, &dir, &[]);
    wait_nodes(&run_id, 4);
    wait_running(&dir);
    std::thread::sleep(Duration::from_millis(800));
    let plant = pids_with(&["--run", &run_id, "--node plant"]);
    assert_eq!(plant.len(), 1);
    // SAFETY: signalling a process this test started.
    unsafe { libc::kill(plant[0] as i32, libc::SIGKILL) };
    let (code, err) = finish(child);
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("node `plant`")
            && err.contains("killed by signal 9")
            && err.contains("stop-all"),
        "{err}"
    );
    let s = summary(&dir);
    assert!(s["status"].as_str().unwrap().starts_with("failed"));
    assert_eq!(s["verdict"]["verdict"], "failed", "{}", s["verdict"]);
    // the killed plant wrote no report: the route into it has no ages
    // measured, and says so (null, printed "unknown"), not 0
    let into_plant = s["timing"]["routes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| {
            r["to"]
                .as_str()
                .is_some_and(|k| k.starts_with("controller/"))
        })
        .expect("the route into the plant");
    assert!(
        into_plant["age_beyond_delay_us"]["p50"].is_null(),
        "{into_plant}"
    );
    for n in s["nodes"].as_array().unwrap() {
        if n["name"] != "plant" {
            assert_eq!(
                n["exit_status"], "exit code 0",
                "the others stop cleanly: {n}"
            );
        }
    }
    assert_clean(&run_id);
    let _ = std::fs::remove_dir_all(&dir);
}

/// kill -9 of the launcher: every node notices (PR_SET_PDEATHSIG, the
/// closed stdin) and exits; the next launcher sweeps the stale files.
#[test]
fn killing_the_launcher_leaves_no_node_running() {
    let _l = graph_lock();
    let run_id = format!("orphan{}", std::process::id());
    let dir = scratch("orphan");
    let mut child = spawn_run(&run_id, &dir, &[]);
    wait_nodes(&run_id, 4);
    wait_running(&dir);
    std::thread::sleep(Duration::from_millis(300));
    child.kill().expect("kill -9 the launcher");
    let _ = child.wait();
    wait_for(
        "nodes to exit after the launcher died",
        Duration::from_secs(5),
        || {
            lagnet_transport::processes_of_run(&run_id)
                .is_empty()
                .then_some(())
        },
    );
    let out = run(&["clean"]);
    assert!(out.status.success());
    assert_clean(&run_id);
    // the directory of the killed run is summarised afterwards from what
    // the nodes left: verdict failed, metrics from the CSVs, figures
    assert!(!dir.join("summary.json").exists());
    let out = run(&["report", dir.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(1), "a failed verdict");
    let s = summary(&dir);
    assert!(
        s["status"]
            .as_str()
            .unwrap()
            .contains("the launcher did not finish"),
        "{}",
        s["status"]
    );
    assert_eq!(s["verdict"]["verdict"], "failed");
    assert_eq!(s["run_id"], run_id.as_str());
    assert!(s["metrics"]["final_q"].is_array(), "{}", s["metrics"]);
    assert!(s["timing"]["nodes"]["plant"]["ticks"].as_u64().unwrap() > 0);
    for n in s["nodes"].as_array().unwrap() {
        if n["name"] != "recorder" {
            // the parent-death signal or the parent check, whichever first
            assert!(
                n["exit_reason"] == "signal" || n["exit_reason"] == "launcher-gone",
                "{n}"
            );
        }
    }
    assert!(dir.join("plots").exists());
    let _ = std::fs::remove_dir_all(&dir);
}

/// SIGINT (Ctrl-C) to the launcher stops every node cleanly; the summary
/// says so and the exit code is 130.
#[test]
fn ctrl_c_stops_every_node_cleanly() {
    let _l = graph_lock();
    let run_id = format!("sigint{}", std::process::id());
    let dir = scratch("sigint");
    let child = spawn_run(&run_id, &dir, &[]);
    wait_nodes(&run_id, 4);
    wait_running(&dir);
    std::thread::sleep(Duration::from_millis(800));
    // SAFETY: signalling a process this test started.
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let (code, err) = finish(child);
    assert_eq!(code, 130);
    let s = summary(&dir);
    assert_eq!(s["status"], "interrupted");
    // the recorder stops after the nodes and records their last samples:
    // no false "fell behind"
    assert_eq!(s["recording"]["missed"], 0, "{}", s["recording"]);
    assert!(!err.contains("fell behind"), "{err}");
    for n in s["nodes"].as_array().unwrap() {
        assert_eq!(n["exit_status"], "exit code 0", "{n}");
        assert_eq!(n["exit_reason"], "signal", "{n}");
    }
    assert_clean(&run_id);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Garbage, NaN, a foreign schema version and a wrong dimension on the
/// plant's input topic: the plant drops and counts each, and keeps running.
#[test]
fn nodes_survive_and_count_bad_messages() {
    let _l = graph_lock();
    let run_id = format!("fuzz{}", std::process::id());
    let dir = scratch("fuzz");
    let child = spawn_run(&run_id, &dir, &["--duration", "20"]);
    wait_nodes(&run_id, 4);
    wait_running(&dir);
    std::thread::sleep(Duration::from_millis(500));
    {
        use lagnet_transport::{Publisher, Transport};
        let bus = <lagnet_transport::Bus as Transport>::open_sized(
            &run_id,
            "intruder",
            lagnet_transport::Limits::minimal(),
        )
        .expect("bus");
        let mut p = bus.publisher("controller/wave/rx").expect("publisher");
        p.send_raw(&[0xde, 0xad, 0xbe, 0xef]).unwrap();
        p.send_raw(&[]).unwrap();
        let mut nan = Envelope::new(
            0,
            "intruder",
            0.0,
            Body::Wave {
                w: vec![f64::NAN, 0.0],
                b: vec![0.3],
                q_hat: vec![],
                e: 0.0,
            },
        );
        p.send(&nan).unwrap();
        nan.version = 999;
        nan.body = Body::Wave {
            w: vec![0.0, 0.0],
            b: vec![0.3],
            q_hat: vec![],
            e: 0.0,
        };
        p.send(&nan).unwrap();
        // a wrong dimension, tagged as this run's: the logic refuses it
        let mut wrong = Envelope::new(
            1,
            "intruder",
            0.0,
            Body::Wave {
                w: vec![1.0, 2.0, 3.0],
                b: vec![0.3],
                q_hat: vec![],
                e: 0.0,
            },
        );
        wrong.run = lagnet::msg::run_tag(&run_id);
        p.send(&wrong).unwrap();
        // a well-formed wave of another run (or of none): dropped before
        // the logic, counted apart
        let mut other = Envelope::new(
            2,
            "intruder",
            0.0,
            Body::Wave {
                w: vec![0.0, 0.0],
                b: vec![0.3],
                q_hat: vec![],
                e: 0.0,
            },
        );
        other.run = lagnet::msg::run_tag("another-run");
        p.send(&other).unwrap();
        other.run = 0;
        p.send(&other).unwrap();
        std::thread::sleep(Duration::from_millis(300));
    }
    let (code, err) = finish(child);
    assert_eq!(code, 0, "{err}");
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("plant.stats.json")).unwrap())
            .unwrap();
    let cmd = &stats["inputs"]["command"];
    assert_eq!(cmd["malformed"], 3, "{cmd}");
    assert_eq!(cmd["version_mismatch"], 1, "{cmd}");
    assert_eq!(cmd["refused"], 1, "{cmd}");
    assert_eq!(cmd["foreign"], 2, "{cmd}");
    let log = std::fs::read_to_string(dir.join("plant.log")).unwrap();
    assert!(log.contains("dropped message"), "{log}");
    let s = summary(&dir);
    assert_eq!(s["status"], "ok");
    assert!(s["timing"]["malformed"].as_u64().unwrap() >= 4);
    assert_eq!(s["timing"]["foreign_run"], 2);
    assert!(
        s["verdict"]["reasons"].to_string().contains("another run"),
        "{}",
        s["verdict"]
    );
    assert_clean(&run_id);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A channel frozen for half a second (SIGSTOP, then SIGCONT): the nodes it
/// feeds notice their inputs went stale at once (deadline: three of the
/// slower loop's periods), the plant applies its safe action (no input),
/// the run finishes, and its verdict is `degraded`, naming the stale
/// inputs (it used to say "ok" with thousands of samples lost).
#[test]
fn a_frozen_channel_makes_its_readers_stale_and_the_run_degraded() {
    let _l = graph_lock();
    let run_id = format!("freeze{}", std::process::id());
    let dir = scratch("freeze");
    let child = spawn_run(&run_id, &dir, &[]);
    wait_nodes(&run_id, 4);
    wait_running(&dir);
    std::thread::sleep(Duration::from_millis(500));
    let net = pids_with(&["--run", &run_id, "--node net"]);
    assert_eq!(net.len(), 1);
    // SAFETY: signalling a process this test started.
    unsafe { libc::kill(net[0] as i32, libc::SIGSTOP) };
    std::thread::sleep(Duration::from_millis(500));
    unsafe { libc::kill(net[0] as i32, libc::SIGCONT) };
    let (code, err) = finish(child);
    assert_eq!(code, 0, "degraded exits 0 by default: {err}");
    let s = summary(&dir);
    assert_eq!(s["status"], "ok");
    assert_eq!(s["verdict"]["verdict"], "degraded", "{}", s["verdict"]);
    let stale = s["timing"]["stale"].as_array().unwrap();
    let plant = stale
        .iter()
        .find(|x| x["node"] == "plant" && x["input"] == "command")
        .unwrap_or_else(|| panic!("the plant's command went stale: {stale:?}"));
    assert!(plant["events"].as_u64().unwrap() >= 1);
    // half a second of wall time at the graph's speed 10: ~5 s simulated
    assert!(plant["stale_s"].as_f64().unwrap() > 2.0, "{plant}");
    let reasons = s["verdict"]["reasons"].to_string();
    assert!(
        reasons.contains("input command of plant went stale"),
        "{reasons}"
    );
    let log = std::fs::read_to_string(dir.join("plant.log")).unwrap();
    assert!(log.contains("stale input"), "logged at once: {log}");
    assert_clean(&run_id);
}

/// `keep-safe`: a controller killed mid-run is left out, the rest of the
/// graph runs to the end; the plant's command goes stale and its safe
/// action (zero input) runs; the run ends degraded, naming the node, and
/// (default `degraded_exit`) exits 0. The recorder under `keep-safe` too:
/// killing it leaves the control loop running.
#[test]
fn keep_safe_leaves_a_crashed_node_out_and_the_rest_runs_on() {
    for (victim, set) in [
        ("--node controller", "controller.on_exit=keep-safe"),
        ("record-node", "supervision.recorder=keep-safe"),
    ] {
        let _l = graph_lock();
        let run_id = format!("keep{}{}", std::process::id(), victim.len());
        let dir = scratch(&format!("keep-{}", victim.len()));
        let child = spawn_run(&run_id, &dir, &["--set", set]);
        wait_nodes(&run_id, 4);
        wait_running(&dir);
        std::thread::sleep(Duration::from_millis(800));
        let pid = pids_with(&["--run", &run_id, victim]);
        assert_eq!(pid.len(), 1, "{victim}");
        // SAFETY: signalling a process this test started.
        unsafe { libc::kill(pid[0] as i32, libc::SIGKILL) };
        let (code, err) = finish(child);
        assert_eq!(code, 0, "{err}");
        assert!(
            err.contains("keep-safe") && err.contains("killed by signal 9"),
            "{err}"
        );
        let s = summary(&dir);
        assert_eq!(s["status"], "ok", "the run was not stopped");
        assert_eq!(s["verdict"]["verdict"], "degraded", "{}", s["verdict"]);
        let reasons = s["verdict"]["reasons"].to_string();
        assert!(reasons.contains("went on without it"), "{reasons}");
        let name = if victim.contains("controller") {
            "controller"
        } else {
            "recorder"
        };
        for n in s["nodes"].as_array().unwrap() {
            if n["name"] == name {
                assert_eq!(n["kept_out"], true, "{n}");
                assert_eq!(n["policy"], "keep-safe");
            } else {
                assert_eq!(n["exit_status"], "exit code 0", "{n}");
                assert_eq!(
                    n["exit_reason"], "duration",
                    "the others ran to the end: {n}"
                );
            }
        }
        if name == "controller" {
            // the plant's command stopped: stale, and its safe action ran
            let stale = s["timing"]["stale"].to_string();
            assert!(
                stale.contains("plant") && stale.contains("command"),
                "{stale}"
            );
        }
        assert_clean(&run_id);
        let _ = std::fs::remove_dir_all(&dir);
    }
}

/// `restart`: a controller killed mid-run is started again after its
/// backoff, joins the running graph at the current time and runs to the
/// end; its CSV continues the first process's file (one header); the run
/// is degraded, naming the restart. Killed more often than `max`, the graph
/// stops as with stop-all.
#[test]
fn restart_starts_a_crashed_node_again_within_its_limit() {
    let _l = graph_lock();
    let run_id = format!("restart{}", std::process::id());
    let dir = scratch("restart");
    let child = spawn_run(
        &run_id,
        &dir,
        &[
            "--set",
            "controller.on_exit=restart",
            "--set",
            "controller.restart={ max = 1, backoff = 0.2 }",
        ],
    );
    wait_nodes(&run_id, 4);
    wait_running(&dir);
    std::thread::sleep(Duration::from_millis(800));
    let first = pids_with(&["--run", &run_id, "--node controller"]);
    assert_eq!(first.len(), 1);
    // SAFETY: signalling a process this test started.
    unsafe { libc::kill(first[0] as i32, libc::SIGKILL) };
    let second = wait_for("the controller restarted", Duration::from_secs(10), || {
        let p = pids_with(&["--run", &run_id, "--node controller"]);
        (p.len() == 1 && p[0] != first[0]).then(|| p[0])
    });
    assert_ne!(second, first[0]);
    let (code, err) = finish(child);
    assert_eq!(code, 0, "{err}");
    assert!(
        err.contains("starting it again") && err.contains("started again (restart 1 of 1)"),
        "{err}"
    );
    let s = summary(&dir);
    assert_eq!(s["status"], "ok");
    assert_eq!(s["verdict"]["verdict"], "degraded", "{}", s["verdict"]);
    assert!(s["verdict"]["reasons"]
        .to_string()
        .contains("started again 1 time"));
    let ctl = s["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|n| n["name"] == "controller")
        .unwrap()
        .clone();
    assert_eq!(ctl["restarts"], 1, "{ctl}");
    assert_eq!(
        ctl["exit_reason"], "duration",
        "the restarted one ran to the end: {ctl}"
    );
    // one file, one header, rows from before and after the crash
    let text = std::fs::read_to_string(dir.join("controller.wave.csv")).unwrap();
    assert_eq!(text.lines().filter(|l| l.starts_with("t,")).count(), 1);
    let (_, rows) = csv(&dir.join("controller.wave.csv"));
    let t: Vec<f64> = rows.iter().map(|r| r[0]).collect();
    assert!(
        t.first().unwrap() < &5.0 && t.last().unwrap() > &119.0,
        "{:?}",
        (t.first(), t.last())
    );
    let gap = t.windows(2).map(|w| w[1] - w[0]).fold(0.0, f64::max);
    assert!(gap > 0.1, "the restart left a gap of its downtime: {gap}");
    assert!(std::fs::read_to_string(dir.join("controller.log"))
        .unwrap()
        .contains("restart 1 of this process"));
    assert_clean(&run_id);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Past its restart limit, a node stops the graph as under stop-all.
#[test]
fn a_node_past_its_restart_limit_stops_the_graph() {
    let _l = graph_lock();
    let run_id = format!("relimit{}", std::process::id());
    let dir = scratch("relimit");
    let child = spawn_run(
        &run_id,
        &dir,
        &[
            "--set",
            "controller.on_exit=restart",
            "--set",
            "controller.restart={ max = 1, backoff = 0.1 }",
        ],
    );
    wait_nodes(&run_id, 4);
    wait_running(&dir);
    let mut last = 0;
    for _ in 0..2 {
        let pid = wait_for("a controller process", Duration::from_secs(10), || {
            let p = pids_with(&["--run", &run_id, "--node controller"]);
            (p.len() == 1 && p[0] != last).then(|| p[0])
        });
        std::thread::sleep(Duration::from_millis(500));
        // SAFETY: signalling a process this test started.
        unsafe { libc::kill(pid as i32, libc::SIGKILL) };
        last = pid;
    }
    let (code, err) = finish(child);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("started again 1 times already"), "{err}");
    assert_eq!(summary(&dir)["verdict"]["verdict"], "failed");
    assert_clean(&run_id);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Liveliness from the transport (issue 12, item 2): the reference source
/// is killed mid-run and left out (`keep-safe`); the controller reads it
/// directly and has no deadline on that input (`deadlines = { reference =
/// 0 }`), so only iceoryx2's node liveness can tell it that the publisher
/// is gone. It does within the check period: the input goes stale at once
/// (the safe action: the last q_d is held), logged, counted, and the run
/// is degraded naming it.
#[test]
fn a_dead_publisher_is_found_by_node_liveness_without_a_deadline() {
    let _l = graph_lock();
    let run_id = format!("alive{}", std::process::id());
    let dir = scratch("alive");
    let child = spawn_run(
        &run_id,
        &dir,
        &[
            "--set",
            "master.on_exit=keep-safe",
            "--set",
            "controller.deadlines={reference=0}",
            "--duration",
            "40",
        ],
    );
    wait_nodes(&run_id, 4);
    wait_running(&dir);
    std::thread::sleep(Duration::from_millis(800));
    let pid = pids_with(&["--run", &run_id, "--node master"]);
    assert_eq!(pid.len(), 1);
    // SAFETY: signalling a process this test started.
    unsafe { libc::kill(pid[0] as i32, libc::SIGKILL) };
    let killed_at = std::time::Instant::now();
    let log = dir.join("controller.log");
    wait_for("the controller to notice", Duration::from_secs(10), || {
        std::fs::read_to_string(&log)
            .ok()
            .filter(|t| t.contains("publisher of this input is gone"))
    });
    let noticed = killed_at.elapsed();
    let (code, err) = finish(child);
    assert_eq!(code, 0, "{err}");
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("controller.stats.json")).unwrap())
            .unwrap();
    let input = &stats["inputs"]["reference"];
    assert_eq!(input["publisher_lost"], 1, "{input}");
    assert_eq!(input["stale_events"], 1, "{input}");
    assert!(input["deadline_s"].is_null(), "no deadline: {input}");
    let s = summary(&dir);
    let stale = s["timing"]["stale"].to_string();
    assert!(
        stale.contains("controller") && stale.contains("reference"),
        "{stale}"
    );
    eprintln!("the controller noticed the dead publisher {noticed:?} after the kill");
    assert_clean(&run_id);
    let _ = std::fs::remove_dir_all(&dir);
}
