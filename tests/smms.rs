//! Chapter 6: single-master multi-slave teleoperation. The three
//! experiments of Section 6.5 and the static force reflection in `sim`, the
//! same template with four slaves, the certificate refusal, and experiment
//! 1 as real processes (the master at 1 kHz, the slaves at 40 Hz) against
//! `sim`.

use lagnet_tests::*;
use serde_json::Value;

fn sim(graph_file: &str, name: &str, extra: &[&str]) -> Value {
    sim_in(graph_file, name, extra).0
}

fn sim_in(graph_file: &str, name: &str, extra: &[&str]) -> (Value, Scratch) {
    let d = scratch(name);
    let out = run(&[
        &["sim", graph_file, "--out", d.to_str().unwrap()][..],
        extra,
    ]
    .concat());
    assert!(out.status.success(), "lagnet sim {graph_file} failed");
    let s = summary(&d);
    assert_eq!(s["status"], "ok", "{s}");
    (s, d)
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

/// Experiment 1: the formation within 0.2 m after 5 s, the centre within
/// 0.15 m of the virtual helicopter throughout, the swap at the start done
/// without entering each other's avoidance region (the text's figures).
#[test]
fn experiment_1_free_room() {
    let s = sim(&graph("smms_free.toml"), "smms-free", &[]);
    let m = &s["metrics"];
    assert!(f(&m["formation_error_max_all_slaves"]) < 0.2, "{m}");
    assert!(f(&m["coordination_error_max"]["all"]) < 0.15, "{m}");
    assert_eq!(m["entered_avoidance_region"], false, "{m}");
    // they did swap: they start 1.41 m apart on each other's side
    assert!(f(&m["min_agent_distance"]) < 0.9, "{m}");
    // and came back: the virtual helicopter ends where the path does
    let q_v = vec_of(&m["final_q_v"]);
    assert!(
        (q_v[0] + 1.2).abs() < 0.01 && (q_v[1] + 0.9).abs() < 0.01,
        "{q_v:?}"
    );
}

/// Experiment 2: past the obstacles and the wall, no entry, the formation
/// error within the 0.35 m the text reports.
#[test]
fn experiment_2_obstacles() {
    let s = sim(&graph("smms_obstacles.toml"), "smms-obst", &[]);
    let m = &s["metrics"];
    assert_eq!(m["entered_avoidance_region"], false, "{m}");
    assert!(f(&m["formation_error_max_all_slaves"]) < 0.35, "{m}");
    // the obstacle was felt: a slave came inside its detection radius (1 m)
    assert!(f(&m["min_obstacle_distance"]) < 1.0, "{m}");
}

/// Experiment 3: the formation ends at the front, beyond the obstacles,
/// having flown between them (each slave crossed x = 0.4 with y inside
/// the gap) without entering an avoidance region; after the switch at
/// 26 s the slaves take the new offsets (the formation error settles to
/// zero before the switch back at 37.9 s).
#[test]
fn experiment_3_switch() {
    let d = scratch("smms-switch");
    let out = run(&[
        "sim",
        &graph("smms_switch.toml"),
        "--out",
        d.to_str().unwrap(),
    ]);
    assert!(out.status.success());
    let s = summary(&d);
    let m = &s["metrics"];
    assert_eq!(m["entered_avoidance_region"], false, "{m}");
    for h in ["heli1", "heli2"] {
        let (cols, rows) = csv(&d.join(format!("{h}.state.csv")));
        let (x, y) = (
            cols.iter().position(|c| c == "q[0]").unwrap(),
            cols.iter().position(|c| c == "q[1]").unwrap(),
        );
        let last = rows.last().unwrap();
        assert!(last[x] > 1.0, "{h} ends at x = {}", last[x]);
        let cross = rows
            .iter()
            .find(|r| r[x] >= 0.4)
            .expect("crossed the obstacles' line");
        assert!(
            cross[y] > -0.738 && cross[y] < 0.856,
            "{h} crossed at y = {}",
            cross[y]
        );
    }
    let (cols, rows) = csv(&d.join("errors.errors.csv"));
    let t = cols.iter().position(|c| c == "t").unwrap();
    let eg = cols.iter().position(|c| c == "e_gamma[0]").unwrap();
    let at = |time: f64| rows.iter().find(|r| r[t] >= time).unwrap()[eg];
    assert!(at(26.5) > 0.1, "the switch moves the target: {}", at(26.5));
    assert!(at(37.5) < 0.05, "the new formation is held: {}", at(37.5));
}

/// (6.15) at rest through the virtual helicopter: the operator feels
/// -(1/N) Σ f_i, within the tolerance derived from what motion is left.
#[test]
fn static_force_reflection() {
    let s = sim(&graph("smms_contact.toml"), "smms-contact", &[]);
    let fr = &s["metrics"]["force_reflection"];
    assert!(fr.is_object(), "never at rest in contact: {fr}");
    let f_h = vec_of(&fr["f_h"]);
    let mean = vec_of(&fr["mean_f_slaves"]);
    let push: f64 = f_h.iter().map(|x| x * x).sum::<f64>().sqrt();
    assert!(push > 0.1, "the operator pushes: {fr}");
    assert!(mean[0] < 0.0, "the wall pushes helicopter 1 back: {fr}");
    assert!(f(&fr["error"]) <= f(&fr["tolerance"]), "{fr}");
    assert!(
        f(&fr["tolerance"]) < 0.01 * push,
        "a tolerance that proves something: {fr}"
    );
}

/// The template with four slaves: the same graph file with n = 4, four
/// starts, offsets and delays.
#[test]
fn four_slaves_from_the_same_template() {
    let text = std::fs::read_to_string(graph("smms_free.toml")).unwrap();
    let text = text
        .replace("n = 2\n", "n = 4\n")
        .replace(
            "per_index = { q0 = [[-1.7, -0.4, 1.05], [-0.7, -1.4, 0.95]] }",
            "per_index = { q0 = [[-0.2, -0.9, 1.0], [-2.2, -0.9, 1.0], [-1.2, 0.1, 1.0], [-1.2, -1.9, 1.0]] }",
        )
        .replace(
            "gamma = [[0.5, -0.5, 0.0], [-0.5, 0.5, 0.0]]",
            "gamma = [[0.6, 0.0, 0.0], [-0.6, 0.0, 0.0], [0.0, 0.6, 0.0], [0.0, -0.6, 0.0]]",
        )
        .replace("[0.0465, 0.062]", "[0.0465, 0.062, 0.05, 0.07]");
    assert!(text.contains("n = 4") && text.contains("0.07]"));
    let graph_dir = scratch("smms-four-graph");
    let p = graph_dir.join("smms_four.toml");
    std::fs::create_dir_all(p.parent().unwrap()).unwrap();
    std::fs::write(&p, text).unwrap();
    let (s, d) = sim_in(p.to_str().unwrap(), "smms-four", &["--duration", "20"]);
    let m = &s["metrics"];
    assert_eq!(m["formation_error_max"].as_array().unwrap().len(), 4, "{m}");
    assert_eq!(m["entered_avoidance_region"], false, "{m}");
    assert!(f(&m["formation_error_max_all_slaves"]) < 0.2, "{m}");
    // six pairs of slaves
    let (cols, _) = csv(&d.join("errors.errors.csv"));
    assert!(cols.iter().any(|c| c == "d_agents[5]"), "{cols:?}");
}

/// K_di too small for the configured delays: refused before anything
/// starts, naming the condition, the slave and both sides.
#[test]
fn dissipation_condition_refuses_the_graph() {
    let g = workspace().join("tests/graphs/invalid/smms_kd_too_small.toml");
    let out = run(&[
        "run",
        g.to_str().unwrap(),
        "--out",
        scratch("smms-refused").to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("(6.3) heli2: K_di[0] >= (T_mi + T_im)/2 K_p[0] fails: 0.050000 vs 0.064100"),
        "{err}"
    );
    assert!(!scratch("smms-refused").join("summary.json").exists());
}

/// Experiment 1 for 15 s as processes: master-node at 1 kHz, two
/// plant-nodes at 120 Hz, two controller-nodes at 40 Hz, the channel and
/// the evaluator; every series is `sim`'s, number for number, until the
/// first sample that came late for its tick, the helicopters end where
/// `sim`'s do (0.05 m, times the most periods a sample was applied late
/// when more than one), and every loop's timing is in the summary.
#[test]
fn experiment_1_as_processes() {
    let _l = graph_lock();
    let (dr, ds) = (scratch("smms-run"), scratch("smms-run-sim"));
    let g = graph("smms_free.toml");
    let common = ["--duration", "15"];
    let out = run(&[&["run", &g, "--out", dr.to_str().unwrap()][..], &common[..]].concat());
    assert!(out.status.success(), "lagnet run failed");
    let out = run(&[&["sim", &g, "--out", ds.to_str().unwrap()][..], &common[..]].concat());
    assert!(out.status.success());
    let (r, s) = (summary(&dr), summary(&ds));
    assert_eq!(r["status"], "ok");
    assert_eq!(s["status"], "ok");
    let files = [
        "master.monitor.csv",
        "heli1.state.csv",
        "heli2.state.csv",
        "pd1.force.csv",
        "pd2.force.csv",
        "errors.errors.csv",
    ];
    let (until, rows) = assert_same_as_sim_until_late(&dr, &ds, &files);
    eprintln!("{rows} rows as in sim, until t = {until} s");
    // the recorder is `lagnet` itself
    assert_processes(
        &r,
        &[
            "channel-node",
            "controller-node",
            "lagnet",
            "master-node",
            "plant-node",
        ],
    );
    let t = &r["timing"];
    assert_eq!(t["dropped"], 0, "{t}");
    // the haptic loop at 1 kHz, the MoCap at 120 Hz, the slaves at 40 Hz:
    // every tick of the 15 s ran, and its lateness is measured
    for (n, hz) in [
        ("master", 1000.0),
        ("heli1", 120.0),
        ("pd1", 40.0),
        ("pd2", 40.0),
    ] {
        let node = &t["nodes"][n];
        assert_eq!(f(&node["rate_hz"]), hz, "{n}: {node}");
        let ticks = f(&node["ticks"]);
        assert!(
            (ticks - hz * 15.0).abs() <= 1.0,
            "{n}: {ticks} ticks at {hz} Hz in 15 s"
        );
        let p = &node["period_error_us"];
        assert!(f(&p["p99"]) >= f(&p["p50"]), "{n}: {p}");
    }
    let last_q = |dir: &std::path::Path, h: &str| -> Vec<f64> {
        let (cols, rows) = csv(&dir.join(format!("{h}.state.csv")));
        let last = rows.last().unwrap().clone();
        (0..3)
            .map(|k| last[cols.iter().position(|c| *c == format!("q[{k}]")).unwrap()])
            .collect()
    };
    for h in ["heli1", "heli2"] {
        let (a, b) = (last_q(&dr, h), last_q(&ds, h));
        let d: f64 = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).powi(2))
            .sum::<f64>()
            .sqrt();
        // after the first late sample: the loop's answer to the inputs
        // it held, one period or, in a stall, that many
        let tol = 0.05 * lateness_factor(&r);
        assert!(d < tol, "{h}: run {a:?} vs sim {b:?} (tolerance {tol})");
    }
    let mr = &r["metrics"];
    assert!(f(&mr["coordination_error_max"]["all"]) < 0.15, "{mr}");
    assert_eq!(mr["entered_avoidance_region"], false, "{mr}");
    assert_clean(r["run_id"].as_str().unwrap());
}

/// A pseudo-terminal pair: the master side (the test types there) and
/// the path of the slave side (the launcher's controlling terminal).
fn open_pty() -> (std::fs::File, std::ffi::CString) {
    use std::os::fd::FromRawFd;
    // SAFETY: plain libc calls on a descriptor we own; ptsname_r writes a
    // NUL-terminated path into our buffer.
    unsafe {
        let m = libc::posix_openpt(libc::O_RDWR | libc::O_NOCTTY);
        assert!(m >= 0, "posix_openpt: {}", std::io::Error::last_os_error());
        assert_eq!(libc::grantpt(m), 0);
        assert_eq!(libc::unlockpt(m), 0);
        let mut buf = [0 as libc::c_char; 128];
        assert_eq!(libc::ptsname_r(m, buf.as_mut_ptr(), buf.len()), 0);
        let path = std::ffi::CStr::from_ptr(buf.as_ptr()).to_owned();
        (std::fs::File::from_raw_fd(m), path)
    }
}

/// `--set master.operator=keyboard`: the same graph, driven from a
/// terminal. `lagnet run` gets a pseudo-terminal as its controlling
/// terminal; the test types Up five times and PageUp twice; the master's
/// commanded position moves 0.5 m in x and 0.2 m in z from q0, the device
/// and the virtual helicopter follow it, and `sim` refuses the operator.
#[test]
fn keyboard_operator_through_a_pseudo_terminal() {
    use std::io::Write;
    use std::os::unix::process::CommandExt;
    let _l = graph_lock();
    let g = graph("smms_free.toml");
    let d = scratch("smms-keyboard");
    let (mut pty, slave) = open_pty();
    let mut cmd = lagnet();
    cmd.args([
        "run",
        &g,
        "--quiet",
        "--out",
        d.to_str().unwrap(),
        "--duration",
        "9",
        "--set",
        "master.operator=keyboard",
    ]);
    cmd.stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped());
    // SAFETY: only async-signal-safe calls between fork and exec.
    unsafe {
        cmd.pre_exec(move || {
            if libc::setsid() < 0 {
                return Err(std::io::Error::last_os_error());
            }
            let fd = libc::open(slave.as_ptr(), libc::O_RDWR);
            if fd < 0 || libc::ioctl(fd, libc::TIOCSCTTY, 0) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            libc::close(fd);
            Ok(())
        });
    }
    let child = cmd.spawn().expect("spawn lagnet run");
    // the master node opens the terminal once it runs: type after that
    std::thread::sleep(std::time::Duration::from_secs(3));
    for _ in 0..5 {
        pty.write_all(b"\x1b[A").unwrap();
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    pty.write_all(b"\x1b[5~\x1b[5~").unwrap();
    let out = wait_for_output(child, std::time::Duration::from_secs(60));
    assert!(
        out.status.success(),
        "lagnet run: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let s = summary(&d);
    let (cols, rows) = csv(&d.join("master.monitor.csv"));
    let col = |c: &str| cols.iter().position(|x| x == c).unwrap();
    let last = rows.last().unwrap();
    let reference = [
        last[col("reference[0]")],
        last[col("reference[1]")],
        last[col("reference[2]")],
    ];
    let want = [-1.2 + 0.5, -0.9, 1.0 + 0.2];
    for k in 0..3 {
        assert!(
            (reference[k] - want[k]).abs() < 1e-9,
            "commanded {reference:?}, want {want:?}"
        );
    }
    // the virtual helicopter followed the hand (within the coupling's lag)
    let q_v = vec_of(&s["metrics"]["final_q_v"]);
    assert!(
        (q_v[0] - want[0]).abs() < 0.1 && (q_v[2] - want[2]).abs() < 0.1,
        "{q_v:?}"
    );
    assert_clean(s["run_id"].as_str().unwrap());
    // virtual time has no one at the keyboard
    let out = run(&[
        "sim",
        &g,
        "--out",
        scratch("smms-kb-sim").to_str().unwrap(),
        "--set",
        "master.operator=keyboard",
    ]);
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("reads the terminal"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Two operators (Section 9.2), each with its master and group: each
/// group keeps its formation and follows its virtual helicopter as one
/// master's does (Chapter 6's bounds of experiment 1), the groups avoid
/// each other as they pass (each pair of the group flying the lower line
/// is pushed off it and back: the other group's slaves are in its
/// detection region), and no two slaves of the graph come within r.
#[test]
fn two_operators_with_their_groups_pass_each_other() {
    let (s, d) = sim_in(&graph("smms_two_operators.toml"), "smms-two", &[]);
    let m = &s["metrics"];
    let ops = m["operators"].as_array().unwrap();
    assert_eq!(ops.len(), 2);
    for (o, master) in ops.iter().zip(["master1", "master2"]) {
        assert_eq!(o["master"], master);
        assert!(
            f(&o["coordination_error_max"]["after_settle"]) < 0.15,
            "{o}"
        );
        assert!(f(&o["formation_error_max_all_slaves"]) < 0.2, "{o}");
        assert_eq!(o["entered_avoidance_region"], false, "{o}");
    }
    assert_eq!(m["entered_avoidance_region"], false, "{m}");
    assert!(f(&m["min_slave_distance"]) > 0.4, "{m}");
    // the cross-group avoidance acted: every slave left its line (y =
    // +-0.35 m) by more than 3 cm while the groups passed (7.3 cm); with
    // only its own group in `others` none leaves it by 1 mm
    let off_line = |d: &std::path::Path| -> Vec<f64> {
        ["heli1", "heli2", "heli3", "heli4"]
            .iter()
            .map(|h| {
                let (cols, rows) = csv(&d.join(format!("{h}.state.csv")));
                let y = cols.iter().position(|c| c == "q[1]").unwrap();
                rows.iter()
                    .map(|r| (r[y].abs() - 0.35).abs())
                    .fold(0.0, f64::max)
            })
            .collect()
    };
    let with = off_line(&d);
    assert!(with.iter().all(|o| *o > 0.03), "{with:?}");
    let own_group = [
        "pd1.inputs.others=[\"heli2/state/rx\"]",
        "pd2.inputs.others=[\"heli1/state/rx\"]",
        "pd3.inputs.others=[\"heli4/state/rx\"]",
        "pd4.inputs.others=[\"heli3/state/rx\"]",
    ];
    let sets: Vec<&str> = own_group.iter().flat_map(|s| ["--set", *s]).collect();
    let (_, alone) = sim_in(&graph("smms_two_operators.toml"), "smms-two-alone", &sets);
    let without = off_line(&alone);
    assert!(without.iter().all(|o| *o < 1e-3), "{without:?}");
    let _ = std::fs::remove_dir_all(&alone);
    let _ = std::fs::remove_dir_all(&d);
}

/// Shared authority (`vars.shared = 1`): both masters command all four
/// slaves, half each. While operator 1 holds its centre at x = +1.2 and
/// operator 2 at -1.2 (25-30 s), the group sits at the weighted mean of
/// the two virtual helicopters, each operator feels the other through the
/// group (equal and opposite coupling forces, K_p times its virtual
/// helicopter's distance from that mean), and no slave enters another's r.
#[test]
fn two_operators_share_authority_over_the_group() {
    let (s, d) = sim_in(
        &graph("smms_two_operators.toml"),
        "smms-shared",
        &["--set", "vars.shared=1"],
    );
    let m = &s["metrics"];
    assert_eq!(m["entered_avoidance_region"], false, "{m}");
    assert_eq!(m["shared_targets"].as_array().unwrap().len(), 4);
    for o in m["operators"].as_array().unwrap() {
        assert!(o["force_reflection"]["not_computed"].is_string(), "{o}");
    }
    let at = |file: &str, t: f64, col: &str| -> f64 {
        let (cols, rows) = csv(&d.join(file));
        let c = cols.iter().position(|x| x == col).unwrap();
        let row = rows
            .iter()
            .min_by(|a, b| (a[0] - t).abs().total_cmp(&(b[0] - t).abs()))
            .unwrap();
        row[c]
    };
    let t = 29.9;
    let (v1, v2) = (
        at("master1.monitor.csv", t, "q_v[0]"),
        at("master2.monitor.csv", t, "q_v[0]"),
    );
    let centre: f64 = (1..=4)
        .map(|i| at(&format!("heli{i}.state.csv"), t, "q[0]"))
        .sum::<f64>()
        / 4.0;
    let mean = 0.5 * v1 + 0.5 * v2;
    eprintln!("q_v = {v1:.4}, {v2:.4}; the group's centre {centre:.4} (weighted mean {mean:.4})");
    assert!(
        v1 > 1.0 && v2 < -1.0,
        "each virtual helicopter near its operator"
    );
    assert!((centre - mean).abs() < 0.01, "{centre} vs {mean}");
    let (f1, f2) = (
        at("master1.monitor.csv", t, "f_c[0]"),
        at("master2.monitor.csv", t, "f_c[0]"),
    );
    eprintln!("coupling forces on the devices: {f1:.4} N, {f2:.4} N");
    // K_p = 1 N/m: each feels K_p (mean - q_v^k)
    assert!(
        (f1 - (mean - v1)).abs() < 0.02 && (f2 - (mean - v2)).abs() < 0.02,
        "{f1} {f2}"
    );
    assert!((f1 + f2).abs() < 0.02, "equal and opposite: {f1} {f2}");
    let _ = std::fs::remove_dir_all(&d);
    // authorities that do not sum to 1 are refused, naming the field
    let out = run(&[
        "check",
        &graph("smms_two_operators.toml"),
        "--set",
        "vars.shared=1",
        "--set",
        "pd1.weights=[0.7, 0.7]",
    ]);
    assert_eq!(out.status.code(), Some(2));
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(
        e.contains("nodes.pd1.weights") && e.contains("sum to 1.4"),
        "{e}"
    );
}

/// The two operators' graph as processes (two 1 kHz masters among 13
/// processes) against `sim`, in both modes: every series the same until
/// a sample came late; subgroups: both groups' coordination within
/// experiment 1's bound.
#[test]
fn two_operators_as_processes() {
    let _l = graph_lock();
    two_operators_run(&[]);
    two_operators_run(&["--set", "vars.shared=1"]);
}

fn two_operators_run(mode: &[&str]) {
    let (dr, ds) = (scratch("smms-two-run"), scratch("smms-two-sim"));
    let g = graph("smms_two_operators.toml");
    let common = [&["--duration", "12"][..], mode].concat();
    let out = run(&[&["run", &g, "--out", dr.to_str().unwrap()][..], &common[..]].concat());
    assert!(out.status.success(), "lagnet run failed");
    let out = run(&[&["sim", &g, "--out", ds.to_str().unwrap()][..], &common[..]].concat());
    assert!(out.status.success());
    let r = summary(&dr);
    assert_eq!(r["status"], "ok");
    let files = [
        "master1.monitor.csv",
        "master2.monitor.csv",
        "heli1.state.csv",
        "heli4.state.csv",
        "pd3.force.csv",
        "errors2.errors.csv",
    ];
    let (until, rows) = assert_same_as_sim_until_late(&dr, &ds, &files);
    eprintln!("{rows} rows as in sim, until t = {until} s");
    assert_graph_processes(&r);
    if mode.is_empty() {
        for o in r["metrics"]["operators"].as_array().unwrap() {
            assert!(f(&o["coordination_error_max"]["all"]) < 0.15, "{o}");
        }
    }
    assert_eq!(r["metrics"]["entered_avoidance_region"], false);
    assert_clean(r["run_id"].as_str().unwrap());
    let _ = std::fs::remove_dir_all(&dr);
    let _ = std::fs::remove_dir_all(&ds);
}
