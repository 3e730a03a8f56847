//! The launcher as a platform: a launcher with no node binaries beside it
//! runs every node in its own executable (`<launcher> node --as <binary>`),
//! as a user's launcher built with `lagnet_launch::main_with` does; the
//! run is the one the separate node binaries give.

use lagnet_tests::*;

/// The last row of a CSV, as numbers.
fn last_row(path: &std::path::Path) -> Vec<f64> {
    let (_, rows) = csv(path);
    rows.last().cloned().unwrap_or_default()
}

#[test]
fn a_launcher_without_node_binaries_runs_every_node_in_its_own_executable() {
    let _l = graph_lock();
    // a launcher alone in a directory: a hard link keeps its path there
    // (a symbolic link would resolve back to target/release)
    let alone = scratch("launcher-alone");
    std::fs::create_dir_all(&alone).expect("a scratch directory");
    let exe = alone.join("my-launcher");
    std::fs::hard_link(bin_dir().join("lagnet"), &exe)
        .or_else(|_| std::fs::copy(bin_dir().join("lagnet"), &exe).map(|_| ()))
        .expect("a launcher in its own directory");
    let g = graph("mrrc_manipulator.toml");
    let dir = scratch("launcher-alone-run");
    let out = std::process::Command::new(&exe)
        .current_dir(workspace())
        .args(["run", &g, "--out", dir.to_str().unwrap(), "--force"])
        .args(["--duration", "4", "--no-record"])
        .output()
        .expect("the launcher runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let s = summary(&dir);
    assert_eq!(s["status"], "ok", "{}", s["status"]);
    // every node ran as the launcher's own executable, standing in for
    // its kind's binary
    let nodes = s["nodes"].as_array().expect("nodes");
    assert_eq!(nodes.len(), 4);
    for n in nodes {
        assert!(n["pid"].as_u64().is_some(), "{n}");
        assert!(
            n["binary"].as_str().is_some_and(|b| b.ends_with("-node")),
            "{n}"
        );
        assert_eq!(n["program"], "my-launcher", "{n}");
    }
    let log = std::fs::read_to_string(dir.join("plant.log")).unwrap_or_default();
    assert!(!log.contains("not found"), "{log}");
    // the same series as sim until the first late sample (the plant's state)
    let sim = scratch("launcher-alone-sim");
    let o = run(&[
        "sim",
        &g,
        "--out",
        sim.to_str().unwrap(),
        "--force",
        "--duration",
        "4",
    ]);
    assert!(o.status.success());
    if late_samples(&s) == 0 {
        let a = last_row(&dir.join("plant.state.csv"));
        let b = last_row(&sim.join("plant.state.csv"));
        assert_eq!(a.len(), b.len());
        assert_eq!(a, b, "no sample came late, so the run is sim's to the bit");
    }
    std::fs::remove_file(&exe).ok();
}

/// Which composed loops tick from one timer: those whose periods are
/// whole multiples of the shortest, at one phase, with the same real-time
/// options, none asking for a thread of its own (`thread = "own"`); an
/// event-driven node never does.
#[test]
fn composed_loops_share_a_timer_only_where_they_line_up() {
    let reg = lagnet::kinds::builtin();
    let path = graph("formation_static.toml");
    let text = std::fs::read_to_string(&path).unwrap();
    let line_up = |sets: &[&str], names: &[&str]| {
        let mut s: Vec<String> = vec!["vehicle{i}.process=fleet".into()];
        s.extend(sets.iter().map(|x| x.to_string()));
        let g = lagnet::graph::Graph::from_toml(&reg, "f.toml", &text, &s).unwrap();
        let specs: Vec<&lagnet::graph::NodeSpec> =
            names.iter().map(|n| g.node(n).unwrap()).collect();
        lagnet_runtime::loops_line_up(&g, &specs)
    };
    let two = ["vehicle1", "vehicle2"];
    assert!(line_up(&[], &two), "one rate");
    assert!(line_up(&["vehicle2.rate=100"], &two), "twice the period");
    assert!(!line_up(&["vehicle2.rate=300"], &two), "1.5 periods");
    assert!(!line_up(&["vehicle2.phase=0.5"], &two), "another phase");
    assert!(
        !line_up(&["vehicle2.thread=own"], &two),
        "asked for its own"
    );
    assert!(
        !line_up(&["vehicle2.realtime={spin_us=20}"], &two),
        "other real-time options"
    );
    assert!(
        !line_up(&["net.process=fleet"], &["vehicle1", "net"]),
        "a channel"
    );
}
