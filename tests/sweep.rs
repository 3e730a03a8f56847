//! `lagnet sweep` through the real binary, in `sim` mode: the cartesian
//! product of two parameters, a point refused by its stability
//! certificate, the table and the plot, and resuming a half-finished sweep
//! runs only what is missing. A key that does not exist starts nothing.

use lagnet_tests::{graph, lagnet, run, scratch};
use serde_json::Value;

fn table(dir: &std::path::Path) -> Vec<serde_json::Map<String, Value>> {
    let t = std::fs::read_to_string(dir.join("table.json")).expect("table.json");
    serde_json::from_str(&t).expect("table is JSON")
}

#[test]
fn sweep_runs_the_product_refuses_what_the_theorem_refuses_and_resumes() {
    let dir = scratch("sweep");
    let d = dir.to_str().unwrap();
    let g = graph("mrrc_manipulator.toml");
    // b = 0.6 violates b < rho = 0.5 (Theorem 3.3.1): refused, not run
    let args = [
        "sweep",
        &g,
        "--vary",
        "controller.b=0.2,0.6",
        "--vary",
        "net.routes.1.delay=0.5:1.0:2",
        "--duration",
        "20",
        "--jobs",
        "2",
        "--plot",
        "final_error_to_q_d[0]",
        "--out",
        d,
    ];
    let out = run(&args);
    assert!(out.status.success(), "sweep failed");
    let rows = table(&dir);
    assert_eq!(rows.len(), 4);
    let status: Vec<&str> = rows.iter().map(|r| r["status"].as_str().unwrap()).collect();
    assert_eq!(status, ["ok", "ok", "refused", "refused"], "{rows:?}");
    assert!(rows[2]["reasons"][0].as_str().unwrap().contains("3.3.1"));
    assert_eq!(rows[0]["controller.b"], 0.2);
    assert_eq!(rows[1]["net.routes.1.delay"], 1.0);
    // the two run points differ (T1 changes the transient) and are real runs
    let e = |r: &serde_json::Map<String, Value>| r["final_error_to_q_d[0]"].as_f64().unwrap();
    assert!(e(&rows[0]) != e(&rows[1]));
    // points that do not record step on one thread each
    // (sweep::threads_per_point)
    let threads = |r: &serde_json::Map<String, Value>| -> u64 {
        let p = dir.join(r["point"].as_str().unwrap()).join("summary.json");
        let s: Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
        s["timing"]["threads"].as_u64().unwrap()
    };
    for r in &rows[..2] {
        assert_eq!(threads(r), 1);
    }
    let csv = std::fs::read_to_string(dir.join("sweep.csv")).unwrap();
    assert_eq!(csv.lines().count(), 5);
    assert!(csv
        .lines()
        .next()
        .unwrap()
        .starts_with("point,controller.b,net.routes.1.delay,seed,status"));
    assert!(dir.join("final_error_to_q_d_0_.png").exists());
    assert!(dir.join("final_error_to_q_d_0_.svg").exists());

    // half-finished: lose one point's result; the rerun runs only it
    let lost = dir.join(rows[1]["point"].as_str().unwrap());
    std::fs::remove_file(lost.join("summary.json")).unwrap();
    let again = run(&args);
    assert!(again.status.success());
    let err = String::from_utf8_lossy(&again.stderr);
    assert!(
        err.contains("1 finished earlier, 2 refused, 1 to run"),
        "{err}"
    );
    assert_eq!(
        table(&dir)[1]["final_error_to_q_d[0]"],
        rows[1]["final_error_to_q_d[0]"],
        "sim is deterministic"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// Recorded points share the cores: alone on the machine a point records
/// on a thread of its own, two at once on two cores get one each.
#[test]
fn recorded_points_get_their_share_of_the_cores() {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    for (values, jobs, want) in [
        ("0.1", "1", cores.clamp(1, 2)),
        ("0.1,0.2", "2", (cores / 2).clamp(1, 2)),
    ] {
        let dir = scratch("sweep-threads");
        let g = graph("mrrc_manipulator.toml");
        let args = [
            "sweep",
            &g,
            "--vary",
            &format!("controller.b={values}"),
            "--duration",
            "5",
            "--jobs",
            jobs,
            "--record",
            "--out",
            dir.to_str().unwrap(),
        ];
        assert!(run(&args).status.success());
        for r in table(&dir) {
            let p = dir.join(r["point"].as_str().unwrap());
            assert!(p.join("recording.mcap").exists());
            let s: Value =
                serde_json::from_str(&std::fs::read_to_string(p.join("summary.json")).unwrap())
                    .unwrap();
            assert_eq!(
                s["timing"]["threads"], want as u64,
                "{values} --jobs {jobs}"
            );
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}

#[test]
fn a_key_the_graph_does_not_have_starts_nothing() {
    let dir = scratch("sweep-bad");
    let out = run(&[
        "sweep",
        &graph("mrrc_manipulator.toml"),
        "--vary",
        "controler.b=0.1,0.2",
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("controler"), "{err}");
    assert!(
        !dir.exists(),
        "nothing written for a sweep that cannot start"
    );
    let out = run(&[
        "sweep",
        &graph("mrrc_manipulator.toml"),
        "--vary",
        "controller.b=0.1:0.2:0",
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("count"));
}

/// A new user's sweep (issue 31): loss settings as tables on the x axis,
/// the compensator on and off, seeds. The loss values are categories of
/// the plot, not an error after every point ran; a metric the graph does
/// not have is refused before any point runs.
#[test]
fn tables_as_categories_and_a_plot_checked_before_the_points() {
    let dir = scratch("sweep-categories");
    let d = dir.to_str().unwrap();
    let g = graph("mrrc_manipulator.toml");
    let loss = "net.routes.1.loss={model=\"bernoulli\",p=0.0},{model=\"gilbert-elliott\",p=0.05,r=0.25},{model=\"gilbert-elliott\",p=0.2,r=0.1}";
    let base = [
        "sweep",
        g.as_str(),
        "--vary",
        loss,
        "--vary",
        "controller.compensator=true,false",
        "--seeds",
        "2",
        "--duration",
        "20",
        "--out",
        d,
    ];
    let mut bad = base.to_vec();
    bad.extend(["--plot", "final_q[7]"]);
    let out = run(&bad);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--plot final_q[7]") && err.contains("final_q[1]"),
        "{err}"
    );
    assert!(!dir.exists(), "nothing written, nothing run: {err}");

    let mut good = base.to_vec();
    good.extend(["--plot", "final_q[1]"]);
    let out = run(&good);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    let rows = table(&dir);
    assert_eq!(rows.len(), 12);
    assert!(rows.iter().all(|r| r["status"] == "ok"), "{rows:?}");
    // the table keeps the loss setting as its text
    assert_eq!(rows[0]["net.routes.1.loss"], "{model=\"bernoulli\",p=0.0}");
    assert!(dir.join("final_q_1_.png").exists(), "{err}");
    assert!(dir.join("final_q_1_.svg").exists());
    let svg = std::fs::read_to_string(dir.join("final_q_1_.svg")).unwrap();
    assert!(
        svg.contains("gilbert-elliott"),
        "the categories label the axis"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[path = "slurm_cluster.rs"]
mod slurm_cluster;

/// The rows of a sweep's table without what depends on the machine's
/// moment (the wall time of each point).
fn rows_without_wall(dir: &std::path::Path) -> Vec<serde_json::Map<String, Value>> {
    table(dir)
        .into_iter()
        .map(|mut r| {
            r.remove("wall_s");
            r
        })
        .collect()
}

/// `--engine slurm` against a real (one-node) Slurm cluster the test
/// starts: the 32 points of the book's delay-margin sweep go out as a job
/// array, four points per task; a point whose run cannot start (a file
/// stands where its run directory goes) fails and is reported while the
/// 31 others finish, the three beside it in its task among them; the same
/// command resumes, runs only that point (as a task of its own), and the
/// table is `--engine local`'s, row for row.
#[test]
fn a_sweep_on_slurm_makes_the_table_a_local_sweep_makes_and_resumes() {
    let Some(cluster) = slurm_cluster::Cluster::start("sweep") else {
        return;
    };
    let g = graph("mrrc_manipulator.toml");
    let (local, on_slurm) = (scratch("sweep-local"), scratch("sweep-slurm"));
    let args = |dir: &std::path::Path| -> Vec<String> {
        [
            "sweep",
            g.as_str(),
            "--vary",
            "net.routes.1.delay=0.25:2.0:8",
            "--vary",
            "vars.b=0.1,0.2,0.3,0.45",
            "--duration",
            "10",
            "--plot",
            "final_error_to_q_d[1]",
            "--out",
            dir.to_str().unwrap(),
        ]
        .map(String::from)
        .to_vec()
    };
    let sweep = |extra: &[&str], dir: &std::path::Path| {
        let mut a = args(dir);
        a.extend(extra.iter().map(|s| s.to_string()));
        lagnet()
            .args(&a)
            .env("SLURM_CONF", &cluster.conf)
            .output()
            .unwrap()
    };
    let out = sweep(&["--jobs", "2"], &local);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let want = rows_without_wall(&local);
    assert_eq!(want.len(), 32);
    assert!(want.iter().all(|r| r["status"] == "ok"), "{want:?}");

    // point 5 cannot start: its run directory's place is taken
    let blocked = on_slurm.join(want[5]["point"].as_str().unwrap());
    std::fs::create_dir_all(&on_slurm).unwrap();
    std::fs::write(&blocked, "not a directory").unwrap();
    let out = sweep(&["--engine", "slurm", "--per-task", "4"], &on_slurm);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}\n{}", cluster.logs());
    assert!(err.contains("submitted Slurm job"), "{err}");
    assert!(err.contains("as Slurm job arrays"), "{err}");
    let first = rows_without_wall(&on_slurm);
    assert_eq!(first.len(), 32);
    let failed: Vec<usize> = (0..32).filter(|&i| first[i]["status"] != "ok").collect();
    assert_eq!(failed, [5], "{first:?}");
    let why = first[5]["reasons"][0].as_str().unwrap();
    assert!(
        why.contains("exit code 2") && why.contains("File exists"),
        "{why}"
    );
    for i in (0..32).filter(|&i| i != 5) {
        assert_eq!(first[i], want[i], "point {i}");
    }
    // the job script is there for the user to read (and resubmit by hand)
    let script = std::fs::read_to_string(on_slurm.join("slurm/sweep.sbatch")).unwrap();
    assert!(script.contains("SLURM_ARRAY_TASK_ID") && script.contains("\n7)\n"));
    assert!(!script.contains("\n8)\n"), "32 points, 4 per task: 8 tasks");

    std::fs::remove_file(&blocked).unwrap();
    let out = sweep(&["--engine", "slurm"], &on_slurm);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}\n{}", cluster.logs());
    assert!(
        err.contains("31 finished earlier, 0 refused, 1 to run"),
        "{err}"
    );
    assert_eq!(
        rows_without_wall(&on_slurm),
        want,
        "the table --engine local made"
    );
    assert!(on_slurm.join("final_error_to_q_d_1_.png").exists());
    let spec: Value =
        serde_json::from_str(&std::fs::read_to_string(on_slurm.join("sweep.json")).unwrap())
            .unwrap();
    assert_eq!(spec["engine"], "slurm");
    let _ = std::fs::remove_dir_all(&local);
    let _ = std::fs::remove_dir_all(&on_slurm);
}
