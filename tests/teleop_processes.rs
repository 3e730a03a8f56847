//! Chapter 5 end to end, as real processes: master-node (robot, operator,
//! impedance), channel-node (T_m, T_s), controller-node (slave law),
//! plant-node (slave robot, wall, force sensor).

use lagnet_tests::*;
use serde_json::Value;

/// The speed the process runs are compared with `sim` at: see
/// [`assert_run_matches_sim`] for why not the graphs' speed 10.
const COMPARE_SPEED: &str = "4";

fn run_teleop(graph_file: &str, impedance: &str, name: &str) -> (Value, Scratch) {
    let dir = scratch(name);
    let set = format!("master.impedance={impedance}");
    let out = run(&[
        "run",
        &graph(graph_file),
        "--set",
        &set,
        "--speed",
        COMPARE_SPEED,
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "lagnet run {graph_file} {impedance} failed"
    );
    let s = summary(&dir);
    assert_eq!(s["status"], "ok");
    assert_eq!(s["timing"]["dropped"], 0, "{}", s["timing"]);
    // the wave lines are passive for any b(t), (5.13): stored energy >= 0
    let emin = s["channel"]["energy_min"].as_f64().unwrap();
    assert!(emin >= -1e-9, "channel energy {emin}");
    assert_graph_processes(&s);
    assert_clean(s["run_id"].as_str().unwrap());
    (s, dir)
}

fn static_error(s: &Value) -> f64 {
    s["metrics"]["contact_error"]["static"]
        .as_f64()
        .expect("a static contact was reached")
}

/// `run` and `sim` of the same graph agree sample by sample: every number
/// of every series until the first sample that reached its reader after
/// the tick that should have used it (`timing.first_late_s`), and the
/// master's position after it within the tolerance below. The two differ
/// only from such a sample on (`late` per input in the summary). Each
/// such sample shifts the stiff wall contact
/// (and, with the adaptive b, the switching of (5.16)) by one 4 ms period.
/// At the graphs' speed 10 a period is 400 us of wall time, and on the
/// shared 2-core CI host 1-2 % of ticks overran by more than that (CI,
/// 2026-12-13: 184-323 overruns per loop, 22 late deliveries per route,
/// adaptive-b p99 difference 0.037 m); so the comparison runs at speed 4
/// (1 ms of wall time per period), where the measured differences are
/// 2e-5..1e-4 at the p99 even with a busy loop taking one of the two cores
/// (250-350 overruns per loop, tick p99 1.5 ms late). The check is on the 99th percentile of the per-sample
/// difference (1e-2, under 1 % of the motion) and on the final state
/// (1e-2), not on the maximum, which one stall of the host can set. A
/// sample applied L > 1 periods late (a stall longer than the channel's
/// sending lead and a period) is a held input L times as long: the
/// tolerance is L times as wide (to first order the loop's answer is
/// linear in how long its input was held).
fn assert_run_matches_sim(
    graph_file: &str,
    impedance: &str,
    run_dir: &std::path::Path,
    name: &str,
) {
    let sdir = scratch(name);
    let set = format!("master.impedance={impedance}");
    let out = run(&[
        "sim",
        &graph(graph_file),
        "--set",
        &set,
        "--out",
        sdir.to_str().unwrap(),
    ]);
    assert!(out.status.success());
    let files = [
        "master.monitor.csv",
        "master.wave.csv",
        "slave.monitor.csv",
        "robot.state.csv",
    ];
    let (until, rows) = assert_same_as_sim_until_late(run_dir, &sdir, &files);
    eprintln!("{graph_file} {impedance}: {rows} rows as in sim, until t = {until} s");
    let (h, rr) = csv(&run_dir.join("master.monitor.csv"));
    let (_, rs) = csv(&sdir.join("master.monitor.csv"));
    assert_eq!(rr.len(), rs.len());
    let qc: Vec<usize> = h
        .iter()
        .enumerate()
        .filter(|(_, c)| c.starts_with("q["))
        .map(|(i, _)| i)
        .collect();
    let mut diffs: Vec<f64> = Vec::with_capacity(rr.len());
    for (a, b) in rr.iter().zip(&rs) {
        assert!((a[0] - b[0]).abs() < 1e-9);
        diffs.push(qc.iter().map(|&c| (a[c] - b[c]).abs()).fold(0.0, f64::max));
    }
    let last = *diffs.last().unwrap();
    diffs.sort_by(f64::total_cmp);
    let p99 = diffs[diffs.len() * 99 / 100];
    let worst = *diffs.last().unwrap();
    eprintln!(
        "{graph_file} {impedance}: |q_m run - sim| p99 {p99:e}, max {worst:e}, final {last:e}"
    );
    let s = summary(run_dir);
    let tol = 1e-2 * lateness_factor(&s);
    assert!(
        p99 < tol,
        "{graph_file}: run and sim differ by {p99} at the 99th percentile (timing: {})",
        s["timing"]
    );
    assert!(
        last < tol,
        "{graph_file}: run and sim end {last} apart (tolerance {tol})"
    );
    let _ = std::fs::remove_dir_all(&sdir);
}

/// Section 5.5.1. Constant b: the drift is the quasi-static 2|f_m|/(bΛ) =
/// 4.8 m (printed 4.800 m) and static force reflection holds (Theorem
/// 5.4.1: f_m → -f_s at rest in contact). Adaptive b: the drift falls by
/// more than two orders of magnitude (printed 0.016 m; see the graph file
/// for why it is Γ, not the quasi-static error, that makes it so small).
#[test]
fn one_dof_wall_constant_and_adaptive_impedance() {
    let _l = graph_lock();
    let (c, cdir) = run_teleop("teleop_1dof_wall.toml", "constant", "t1c");
    let drift_c = static_error(&c);
    assert!((drift_c - 4.8).abs() < 0.01, "constant-b drift {drift_c}");
    let refl = c["metrics"]["force_reflection_error"].as_f64().unwrap();
    assert!(
        refl < 0.01,
        "static force reflection |f_m + f_s| = {refl} N"
    );
    let pred = c["metrics"]["quasi_static_error_prediction"]
        .as_f64()
        .unwrap();
    assert!(
        (pred - drift_c).abs() < 0.01,
        "2|f_m|/(bΛ) = {pred} vs {drift_c}"
    );
    assert_eq!(c["metrics"]["b_m_final"][0], 1.0);
    assert_run_matches_sim("teleop_1dof_wall.toml", "constant", &cdir, "t1c-sim");

    let (a, adir) = run_teleop("teleop_1dof_wall.toml", "adaptive", "t1a");
    let drift_a = static_error(&a);
    assert!(
        drift_a < 0.05 && drift_a < drift_c / 100.0,
        "adaptive-b drift {drift_a}"
    );
    let b_static = a["metrics"]["last_static_contact"]["b_m"][0]
        .as_f64()
        .unwrap();
    assert!(b_static > 40.0, "b_m grew to {b_static} in contact");
    // back in free motion b returns to b_free and the robots to the origin
    assert!((a["metrics"]["b_m_final"][0].as_f64().unwrap() - 1.0).abs() < 1e-9);
    assert!(a["metrics"]["final_q_s"][0].as_f64().unwrap().abs() < 0.01);
    assert_run_matches_sim("teleop_1dof_wall.toml", "adaptive", &adir, "t1a-sim");
    let _ = std::fs::remove_dir_all(&cdir);
    let _ = std::fs::remove_dir_all(&adir);
}

/// Section 5.5.2: the contact error with the adaptive b is several times
/// smaller than with b = b_free (the experiment: 0.79 → 0.12 rad).
#[test]
fn two_dof_wall_adaptive_impedance_cuts_the_contact_error() {
    let _l = graph_lock();
    let (c, cdir) = run_teleop("teleop_2dof_wall.toml", "constant", "t2c");
    let (a, adir) = run_teleop("teleop_2dof_wall.toml", "adaptive", "t2a");
    let (ec, ea) = (static_error(&c), static_error(&a));
    eprintln!("2-DOF static contact error: constant {ec:.3} rad, adaptive {ea:.3} rad");
    assert!(
        ea * 3.0 < ec,
        "adaptive {ea} is not several times below constant {ec}"
    );
    // the impedance reached b_cont in contact and went back to b_free
    let b = &a["metrics"]["last_static_contact"]["b_m"];
    assert!(
        (b[0].as_f64().unwrap() - 12.0).abs() < 0.1 && (b[1].as_f64().unwrap() - 9.0).abs() < 0.1,
        "{b}"
    );
    let bf = vec_of(&a["metrics"]["b_m_final"]);
    assert!(
        (bf[0] - 0.8).abs() < 1e-6 && (bf[1] - 0.6).abs() < 1e-6,
        "{bf:?}"
    );
    // static force reflection with b = b_free (Theorem 5.4.1)
    assert!(c["metrics"]["force_reflection_error"].as_f64().unwrap() < 0.01);
    assert_run_matches_sim("teleop_2dof_wall.toml", "adaptive", &adir, "t2a-sim");
    let _ = std::fs::remove_dir_all(&cdir);
    let _ = std::fs::remove_dir_all(&adir);
}
