//! Runs that cannot collide (issue 12, item 4): a run id is claimed
//! atomically, a run directory is locked and must be new or empty, and
//! `--force` replaces only an earlier lagnet run's files.

use lagnet_tests::*;
use std::process::Stdio;
use std::time::Duration;

fn spawn(args: &[&str]) -> std::process::Child {
    lagnet()
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn lagnet")
}

/// Two launchers started together with the same `--run-id`: one runs, the
/// other is refused before it starts anything (it used to pass a process
/// scan too and share the topics, each node receiving twice).
#[test]
fn the_same_run_id_twice_runs_once() {
    let _l = graph_lock();
    let id = format!("collide{}", std::process::id());
    let g = graph("mrrc_manipulator.toml");
    let (da, db) = (scratch("collide-a"), scratch("collide-b"));
    let run = |d: &std::path::Path| {
        spawn(&[
            "run",
            &g,
            "--quiet",
            "--run-id",
            &id,
            "--duration",
            "3",
            "--out",
            d.to_str().unwrap(),
        ])
    };
    let (a, b) = (run(&da), run(&db));
    let (oa, ob) = (
        wait_for_output(a, Duration::from_secs(60)),
        wait_for_output(b, Duration::from_secs(60)),
    );
    let ok = [oa.status.success(), ob.status.success()];
    assert_eq!(
        ok.iter().filter(|x| **x).count(),
        1,
        "exactly one runs: {ok:?}"
    );
    let loser = if ok[0] { &ob } else { &oa };
    let err = String::from_utf8_lossy(&loser.stderr);
    assert!(
        err.contains(&format!("run id {id} is held by another launcher")),
        "{err}"
    );
    let (winner, refused) = if ok[0] { (&da, &db) } else { (&db, &da) };
    let s = summary(winner);
    assert_eq!(s["status"], "ok");
    assert_eq!(s["timing"]["dropped"], 0, "{}", s["timing"]);
    assert!(!refused.join("summary.json").exists());
    assert_clean(&id);
    assert!(
        !lagnet_transport::run_claim_path(&id).exists(),
        "the claim is released"
    );
}

/// Two runs into one `--out` at the same time: the second is refused while
/// the first writes (they used to interleave their CSVs).
#[test]
fn two_runs_into_one_directory_are_refused() {
    let _l = graph_lock();
    let g = graph("mrrc_manipulator.toml");
    let d = scratch("collide-out");
    let first = spawn(&[
        "run",
        &g,
        "--quiet",
        "--duration",
        "4",
        "--out",
        d.to_str().unwrap(),
    ]);
    // the first holds the directory once it wrote its resolved graph
    wait_for("the first run to start", Duration::from_secs(20), || {
        d.join("graph.resolved.json").exists().then_some(())
    });
    let second = run(&[
        "run",
        &g,
        "--quiet",
        "--duration",
        "4",
        "--out",
        d.to_str().unwrap(),
    ]);
    assert!(!second.status.success());
    let err = String::from_utf8_lossy(&second.stderr);
    assert!(
        err.contains("another run") && err.contains("is writing into this directory"),
        "{err}"
    );
    let out = wait_for_output(first, Duration::from_secs(60));
    assert!(out.status.success());
    assert_eq!(summary(&d)["status"], "ok");
}

/// A finished run's directory is not reused silently: refused without
/// `--force`; with it the earlier run's files are gone (a `--no-record`
/// rerun keeps no old recording); `--force` never empties a directory that
/// is not a lagnet run's.
#[test]
fn reruns_need_force_and_leave_nothing_old() {
    let g = graph("mrrc_helicopter.toml");
    let d = scratch("collide-rerun");
    let ds = d.to_str().unwrap();
    assert!(run(&["sim", &g, "--duration", "2", "--out", ds])
        .status
        .success());
    assert!(d.join("recording.mcap").exists());
    let again = run(&["sim", &g, "--duration", "2", "--out", ds]);
    assert!(!again.status.success());
    let err = String::from_utf8_lossy(&again.stderr);
    assert!(
        err.contains("is not empty (an earlier run's files)") && err.contains("--force"),
        "{err}"
    );
    let forced = run(&[
        "sim",
        &g,
        "--duration",
        "2",
        "--no-record",
        "--force",
        "--out",
        ds,
    ]);
    assert!(forced.status.success());
    assert!(
        !d.join("recording.mcap").exists(),
        "the old recording survived --force"
    );
    assert_eq!(summary(&d)["status"], "ok");
    // not a run directory: --force refuses to empty it
    let other = scratch("collide-notes");
    std::fs::create_dir_all(&other).unwrap();
    std::fs::write(other.join("notes.txt"), "mine").unwrap();
    let r = run(&[
        "sim",
        &g,
        "--duration",
        "2",
        "--force",
        "--out",
        other.to_str().unwrap(),
    ]);
    assert!(!r.status.success());
    assert!(String::from_utf8_lossy(&r.stderr).contains("replaces only a lagnet run directory"));
    assert_eq!(
        std::fs::read_to_string(other.join("notes.txt")).unwrap(),
        "mine"
    );
}
