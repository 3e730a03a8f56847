//! The example's kinds under lagnet: in `sim`, as processes, and refused
//! by `check` where they are misused. Runs the crate's own launcher.

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn lab(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_pendulum-lab"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(args)
        .output()
        .expect("pendulum-lab runs")
}

/// A fresh run directory, removed when the test is done with it (kept
/// for a failing test's logs).
fn scratch(name: &str) -> Scratch {
    let d = std::env::temp_dir().join(format!("pendulum-lab-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    Scratch(d)
}

struct Scratch(PathBuf);

impl std::ops::Deref for Scratch {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

fn summary(dir: &Path) -> Value {
    let text = std::fs::read_to_string(dir.join("summary.json")).expect("summary.json");
    serde_json::from_str(&text).expect("JSON")
}

fn ok(out: &Output) {
    assert!(
        out.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn the_pendulum_settles_at_its_reference_in_sim_with_its_own_message_recorded() {
    let dir = scratch("sim");
    let out = lab(&[
        "sim",
        "graphs/pendulum_pd.toml",
        "--out",
        dir.to_str().unwrap(),
    ]);
    ok(&out);
    let s = summary(&dir);
    assert_eq!(s["status"], "ok");
    let m = &s["metrics"];
    // gravity compensated: no steady-state error (the integrator's only)
    assert!(m["final_error"].as_f64().unwrap() < 1e-4, "{m}");
    assert!(m["settle_time_s"].as_f64().is_some(), "{m}");
    // the user's own message, as a CSV and in the recording
    let csv = std::fs::read_to_string(dir.join("pd.monitor.csv")).unwrap();
    let header = csv.lines().next().unwrap();
    assert_eq!(
        header,
        "t,seq,stamp,due,q_d[0],q_hat[0],tau_m[0],gravity[0],v_m[0]"
    );
    assert!(dir.join("recording.mcap").exists());
    assert!(dir.join("plots/torque.png").exists());
}

#[test]
fn the_same_graph_runs_as_processes_and_ends_where_sim_does() {
    let (run, sim) = (scratch("run"), scratch("run-sim"));
    ok(&lab(&[
        "sim",
        "graphs/pendulum_pd.toml",
        "--out",
        sim.to_str().unwrap(),
        "--no-record",
    ]));
    let out = lab(&[
        "run",
        "graphs/pendulum_pd.toml",
        "--out",
        run.to_str().unwrap(),
    ]);
    ok(&out);
    let (r, s) = (summary(&run), summary(&sim));
    assert_eq!(r["status"], "ok", "{}", r["status"]);
    let q = |v: &Value| v["metrics"]["final_q"].as_f64().unwrap();
    // a sample applied late shifts the run from sim a little; at rest
    // both are at q_d
    assert!((q(&r) - q(&s)).abs() < 1e-3, "run {} sim {}", q(&r), q(&s));
    let nodes: Vec<&str> = r["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|n| n["name"].as_str())
        .collect();
    for n in ["master", "pd", "arm", "net"] {
        assert!(nodes.contains(&n), "{nodes:?}");
    }
}

#[test]
fn check_refuses_a_figure_on_a_field_the_message_lacks_and_a_plant_that_is_no_pendulum() {
    // a figure on the controller's own message, naming a field it lacks
    let dir = scratch("check");
    std::fs::create_dir_all(&*dir).unwrap();
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("graphs/pendulum_pd.toml"),
    )
    .unwrap();
    let bad = text.replace("field = \"tau_m[0]\"", "field = \"tau[0]\"");
    assert_ne!(bad, text);
    let file = dir.join("bad_field.toml");
    std::fs::write(&file, &bad).unwrap();
    let out = lab(&["check", file.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("a pd_monitor message has no field \"tau\""),
        "{err}"
    );
    let line = bad.lines().position(|l| l.contains("\"tau[0]\"")).unwrap() + 1;
    assert!(
        err.contains(&format!("bad_field.toml:{line}:")),
        "located at line {line}: {err}"
    );
    // the same through --set names the override
    let out = lab(&[
        "check",
        "graphs/pendulum_pd.toml",
        "--set",
        "figures.1.series.0.field=tau[0]",
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--set figures.1.series.0.field=tau[0]"),
        "{err}"
    );
    // a controller whose plant is no pendulum
    let out = lab(&[
        "check",
        "graphs/pendulum_pd.toml",
        "--set",
        "pd.plant=master",
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("pd-gravity compensates a pendulum's gravity"),
        "{err}"
    );
}

/// This crate asks lagnet-launch for no zenoh (its Cargo.toml): its
/// launcher checks and simulates a graph across hosts as any other, and
/// refuses to run one, saying how to build it, before anything starts.
#[test]
fn a_launcher_without_zenoh_refuses_a_run_across_hosts_before_it_starts() {
    let g = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../launch/graphs/mrrc_manipulator_two_hosts.toml"
    );
    ok(&lab(&["check", g]));
    let dir = scratch("hosts");
    let out = lab(&["run", g, "--duration", "1", "--out", dir.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("runs across hosts (a, b)") && err.contains("--features lagnet-launch/zenoh"),
        "{err}"
    );
    assert!(!dir.exists(), "nothing was started or written");
}
