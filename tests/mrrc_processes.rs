//! Chapter 3 end to end, as real processes: the manipulator of Section 3.4
//! (Figs 3.4 and 3.5) and the helicopter of Section 3.5.

use lagnet_tests::*;
use std::f64::consts::PI;

fn run_id_of(s: &serde_json::Value) -> String {
    s["run_id"].as_str().expect("run_id").to_string()
}

/// Fig. 3.5: with the compensator the plant reaches q_d = [π, π] although it
/// starts at [-1/2, -π/4] unknown to the controller. Tolerance 0.05 rad: the
/// issue's criterion; link 2 is still converging slowly at 120 s.
/// The same graph in `sim` must agree sample by sample (see below).
#[test]
fn fig_3_5_compensator_brings_plant_to_q_d_and_run_matches_sim() {
    let _l = graph_lock();
    let dir = scratch("fig35");
    // a run whose samples came late for their ticks in bulk is retried
    // (`run_ok_unless_stalled`): this test checks the law and its
    // processes, not the host. Where the hypervisor stalled every try,
    // what depends on the timing (where the plant ends, the share of late
    // samples, run against sim after the first late one) is not judged.
    let stalled =
        run_ok_unless_stalled(&graph("mrrc_manipulator.toml"), &dir, &["--force"], 10).stalled;
    let timely = stalled.is_none();
    let s = summary(&dir);
    assert_eq!(s["mode"], "run");
    assert_eq!(s["status"], "ok");
    assert_eq!(s["scenario"], "mrrc_manipulator");
    assert_eq!(s["speed"], 10.0);
    assert_eq!(s["duration_s"], 120.0);
    assert!(s["parameters"].is_array());
    let m = &s["metrics"];
    let q = vec_of(&m["final_q"]);
    assert!(
        !timely || (q[0] - PI).abs() < 0.05 && (q[1] - PI).abs() < 0.05,
        "final q = {q:?}"
    );
    let settle = m["settle_time_s"].as_array().unwrap();
    assert!(
        !timely
            || settle
                .iter()
                .all(|x| x.as_f64().is_some_and(|t| t > 0.0 && t < 120.0)),
        "settle {settle:?}"
    );
    assert_eq!(vec_of(&m["final_tracking_error"]).len(), 2);
    // E_i(t) >= 0 throughout: the compensator never made the channel active (3.27)
    assert!(vec_of(&m["compensator_energy_min"])
        .iter()
        .all(|e| *e >= 0.0));
    assert!(vec_of(&m["compensator_energy_final"])
        .iter()
        .all(|e| *e >= 0.0));
    // the graph's [realtime]: every node says what the kernel gave it (a
    // real-time policy, or why not), and the recorder runs below them
    for node in ["controller", "plant", "master", "net"] {
        let log = std::fs::read_to_string(dir.join(format!("{node}.log"))).unwrap();
        assert!(
            log.contains("realtime: SCHED_FIFO priority 20"),
            "{node}: {log}"
        );
    }
    let rec = std::fs::read_to_string(dir.join("recorder.log")).unwrap();
    assert!(
        rec.contains("tap: below the node loops (SCHED_BATCH set"),
        "{rec}"
    );
    // four kinds of processes (and the recorder), each exited cleanly at the end of the run
    assert_graph_processes(&s);
    let nodes = s["nodes"].as_array().unwrap();
    for n in nodes {
        assert_eq!(n["exit_status"], "exit code 0", "{n}");
        assert_eq!(n["exit_reason"], "duration", "{n}");
        assert!(n["pid"].as_u64().unwrap() > 0);
    }
    // every sample delivered, nothing malformed; timing figures present
    let t = &s["timing"];
    assert_eq!(t["dropped"], 0, "{t}");
    assert_eq!(t["malformed"], 0);
    for n in ["plant", "controller", "master"] {
        let p = &t["nodes"][n]["period_error_us"];
        assert!(
            p["p50"].as_f64().unwrap() >= 0.0
                && p["p99"].as_f64().unwrap() >= p["p50"].as_f64().unwrap(),
            "{n}: {p}"
        );
    }
    let routes = t["routes"].as_array().unwrap();
    assert_eq!(routes.len(), 2);
    for r in routes {
        // the channel sends ahead of due (DELIVERY_LEAD_NS, 2 ms) and the
        // reader holds each sample until due: most arrive early, and at
        // most 1 % too late for the tick that should have used them
        assert!(
            r["age_beyond_delay_us"]["p50"].as_f64().unwrap() < 0.0,
            "{r}"
        );
        let late = r["late"].as_u64().unwrap();
        assert!(
            !timely || late * 100 <= r["received"].as_u64().unwrap(),
            "{r}"
        );
        // at the end, what is still in the line is one delay's worth of samples
        let in_flight = r["in_flight_at_end"].as_u64().unwrap() as f64;
        let expect = r["delay_s"].as_f64().unwrap() * 200.0;
        assert!((in_flight - expect).abs() <= 2.0, "{r}");
    }
    // (3.15): with constant delays the lines only store energy
    let emin = s["channel"]["energy_min"]
        .as_f64()
        .expect("energy accounted");
    assert!(emin >= -1e-9, "channel energy went to {emin}");
    for f in [
        "net.energy.csv",
        "net.route0.packets.csv",
        "net.route1.packets.csv",
        "plant.state.csv",
        "controller.wave.csv",
        "controller.monitor.csv",
        "master.reference.csv",
        "net.route0.csv",
        "plant.log",
        "plant.stats.json",
        "graph.resolved.json",
    ] {
        assert!(dir.join(f).exists(), "{f} missing");
    }
    assert_clean(&run_id_of(&s));

    // run vs sim, sample by sample. In `sim` every sample reaches its reader
    // at the first tick after its due time; in `run` too (the channel sends
    // it ahead, the reader holds it, a late tick only sees samples due by
    // its own time). They differ only from a delivery that came too late
    // for its tick on: until the first one the run is `sim`, every number
    // of every series. After it the reader used the previous sample for a
    // period, which moves q by well under 1e-3 rad (measured: max 1.3e-5):
    // tolerance 5e-3 rad. A sample applied L > 1 periods late (a stall that
    // outlived the retries; CI: 62 periods, p99 0.018 rad) is an input held
    // L times as long, and the tolerance is L times as wide (the loop's
    // answer is, to first order, linear in it).
    let sdir = scratch("fig35-sim");
    let out = run(&[
        "sim",
        &graph("mrrc_manipulator.toml"),
        "--out",
        sdir.to_str().unwrap(),
    ]);
    assert!(out.status.success());
    let ss = summary(&sdir);
    assert_eq!(ss["mode"], "sim");
    let (until, rows) = assert_same_as_sim_until_late(
        &dir,
        &sdir,
        &[
            "plant.state.csv",
            "controller.wave.csv",
            "controller.monitor.csv",
            "net.route0.csv",
            "net.route1.csv",
        ],
    );
    eprintln!("{rows} rows as in sim, until t = {until} s");
    if let Some(why) = stalled {
        eprintln!(
            "run and sim not compared after t = {until} s: the host stalled every try ({why})"
        );
        return;
    }
    let (hr, rr) = csv(&dir.join("plant.state.csv"));
    let (hs, rs) = csv(&sdir.join("plant.state.csv"));
    assert_eq!(hr, hs);
    assert_eq!(rr.len(), rs.len(), "same number of samples");
    assert_eq!(rr.len(), 24_000);
    let q0 = hr.iter().position(|c| c == "q[0]").unwrap();
    // A stall of the shared host (every process frozen for a while) makes
    // the catching-up ticks use stale samples: a transient the stable loop
    // removes. So the 99th percentile and the final state are held to the
    // tolerance, the maximum only to a sanity bound.
    let mut diffs = Vec::with_capacity(rr.len());
    for (a, b) in rr.iter().zip(&rs) {
        assert!(
            (a[0] - b[0]).abs() < 1e-9,
            "sample times differ: {} vs {}",
            a[0],
            b[0]
        );
        assert_eq!(a[1], b[1], "sequence numbers differ");
        diffs.push((a[q0] - b[q0]).abs().max((a[q0 + 1] - b[q0 + 1]).abs()));
    }
    let last = *diffs.last().unwrap();
    diffs.sort_by(f64::total_cmp);
    let (p99, worst) = (diffs[diffs.len() * 99 / 100], *diffs.last().unwrap());
    let periods = late_periods(&s);
    eprintln!("|q_run - q_sim| p99 {p99:e}, max {worst:e}, final {last:e} rad; a sample applied {periods:.0} periods late");
    let tol = lateness_factor(&s);
    assert!(
        p99 < 5e-3 * tol && last < 5e-3 * tol,
        "run and sim differ: p99 {p99}, final {last} rad"
    );
    assert!(worst < 0.1 * tol, "run and sim differ by {worst} rad");
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&sdir);
}

/// Instants that coincide: with the controller's phase at 0 its ticks fall
/// on the plant's, and every delivery of both lines (delays that are
/// multiples of the period) is due at a tick of its reader. `sim` runs
/// the ticks of an instant before its deliveries, so each sample is
/// applied a period after its due time; the processes, which get every
/// sample ahead of due, must hold it as long. The run then applies what
/// `sim` applies, sample for sample, until a sample comes late (none, on
/// a quiet host): the first returning wave reaches the plant's tick at
/// 0.5 s and the first measurement the controller's at 1.0 s, so the
/// comparison must reach past 1.0 s (up to two reruns if the host
/// stalled earlier; see below for a host that stalls all three).
#[test]
fn coinciding_ticks_and_deliveries_apply_what_sim_applies() {
    let _l = graph_lock();
    let (dr, ds) = (scratch("ties-run"), scratch("ties-sim"));
    let g = graph("mrrc_manipulator.toml");
    let args = [
        "--duration",
        "3",
        "--speed",
        "2",
        "--set",
        "controller.phase=0",
    ];
    let out = run(&[&["sim", &g, "--out", ds.to_str().unwrap()][..], &args[..]].concat());
    assert!(out.status.success(), "lagnet sim failed");
    let files = [
        "plant.state.csv",
        "controller.wave.csv",
        "controller.monitor.csv",
        "net.route0.csv",
        "net.route1.csv",
    ];
    // Up to three runs, each after the hypervisor has left the machine its
    // CPUs for a second; one that comes late before 1.1 s while the
    // hypervisor took more than STOLEN_S of the run's CPU time measured the
    // host (CI, 2026-12-25: 0.66 s and then 0.44 s of a 1.5 s run, samples
    // late at 0.60 and 0.965 s). Each is still compared row for row up to
    // its first late sample. Late with the CPUs left to it is a failure.
    let mut stalls = Vec::new();
    for attempt in 0..3 {
        if attempt > 0 {
            let waited = wait_for_a_quiet_host(std::time::Duration::from_secs(30));
            eprintln!("waited {:.1} s for a quiet host", waited.as_secs_f64());
        }
        let s = run_ok(&g, &dr, &[&["--force"][..], &args[..]].concat());
        let (until, rows) = assert_same_as_sim_until_late(&dr, &ds, &files);
        assert_clean(&run_id_of(&s));
        let stolen = stolen_s(&s);
        eprintln!(
            "attempt {attempt}: {rows} rows as in sim, until t = {until} s; {stolen:.2} s stolen"
        );
        if until > 1.1 {
            // what the five files hold before t = 1.1 s: the plant's state,
            // the wave and the monitor at 200 Hz (220 rows each), route0's
            // deliveries from 0.5 s (120) and route1's from 1.0 s (20)
            assert!(rows >= 3 * 220 + 120 + 20, "{rows} rows");
            return;
        }
        assert!(
            stolen > STOLEN_S,
            "attempt {attempt}: a sample came late at t = {until} s with only {stolen:.3} s of CPU stolen from the run"
        );
        stalls.push(format!("late at {until} s, {stolen:.2} s stolen"));
    }
    eprintln!(
        "not shown past t = 1.1 s: the hypervisor stalled all three runs ({}); each was as in sim up to its first late sample",
        stalls.join("; ")
    );
}

/// Fig. 3.4: without the compensator q_m → q_d and the offset
/// q_m - q → q_m(0) - q(0) = [1/2, π/4] (3.26). Tolerance 0.02 rad: (3.26)
/// is asymptotic and the reference model is within 1e-3 of q_d by 120 s.
#[test]
fn fig_3_4_without_compensator_keeps_the_initial_offset() {
    let _l = graph_lock();
    let dir = scratch("fig34");
    let out = run(&[
        "run",
        &graph("mrrc_manipulator.toml"),
        "--set",
        "controller.compensator=false",
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert!(out.status.success());
    let s = summary(&dir);
    let m = &s["metrics"];
    let qm = vec_of(&m["final_qm"]);
    let err = vec_of(&m["final_tracking_error"]);
    assert!(
        (qm[0] - PI).abs() < 0.02 && (qm[1] - PI).abs() < 0.02,
        "q_m = {qm:?}"
    );
    assert!(
        (err[0] - 0.5).abs() < 0.02 && (err[1] - PI / 4.0).abs() < 0.02,
        "q_m - q = {err:?}"
    );
    assert_eq!(vec_of(&m["compensator_energy_final"]), vec![0.0, 0.0]);
    assert_eq!(s["overrides"][0], "controller.compensator=false");
    assert_clean(&run_id_of(&s));
    let _ = std::fs::remove_dir_all(&dir);
}

/// Section 3.5: the same controller binary drives the 4-DOF helicopter to
/// the second configuration of (3.40), [0, 0, 0.4 m, π], by the end.
#[test]
fn helicopter_reaches_q_d_with_the_same_controller_binary() {
    let _l = graph_lock();
    let dir = scratch("heli");
    let out = run(&[
        "run",
        &graph("mrrc_helicopter.toml"),
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert!(out.status.success());
    let s = summary(&dir);
    let q = vec_of(&s["metrics"]["final_q"]);
    let qd = [0.0, 0.0, 0.4, PI];
    for i in 0..4 {
        assert!((q[i] - qd[i]).abs() < 0.05, "q = {q:?}");
    }
    let ctl = s["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|n| n["name"] == "controller")
        .unwrap();
    assert_eq!(ctl["binary"], "controller-node");
    assert_eq!(s["timing"]["dropped"], 0);
    assert_clean(&run_id_of(&s));
    let _ = std::fs::remove_dir_all(&dir);
}
