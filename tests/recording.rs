//! Recording (MCAP), CSV export, plots and live introspection of real runs.

use lagnet_tests::*;
use std::collections::BTreeMap;
use std::time::Duration;

fn all_keys(s: &serde_json::Value) -> Vec<String> {
    s["recording"]["topics"]
        .as_object()
        .unwrap()
        .keys()
        .cloned()
        .collect()
}

/// The MCAP file of a run, read back with the mcap crate's reader: every
/// topic is there with its ros2msg schema (CDR messages), each topic holds exactly the
/// messages its publisher sent (= the counts of summary.json), and log
/// times never go backwards within a topic. The CSV export of the
/// recording equals the recorded values and the node's own CSV.
#[test]
fn mcap_recording_matches_the_summary_and_exports_to_csv() {
    let _l = graph_lock();
    let dir = scratch("mcap");
    let out = run(&[
        "run",
        &graph("mrrc_manipulator.toml"),
        "--duration",
        "20",
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert!(out.status.success());
    let s = summary(&dir);
    let run_id = s["run_id"].as_str().unwrap().to_string();
    assert_eq!(s["recording"]["missed"], 0);
    let msgs = lagnet_record::read_recording(&dir.join(lagnet_record::RECORDING_FILE))
        .expect("readable MCAP");
    let mut count: BTreeMap<String, u64> = BTreeMap::new();
    let mut last: BTreeMap<String, u64> = BTreeMap::new();
    for m in &msgs {
        let (name, enc) = m.schema.clone().expect("every channel has a schema");
        assert_eq!(enc, "ros2msg");
        assert_eq!(
            name,
            lagnet_record::schema_name(m.json["kind"].as_str().unwrap())
        );
        *count.entry(m.topic.clone()).or_default() += 1;
        let prev = last.insert(m.topic.clone(), m.log_time).unwrap_or(0);
        assert!(
            m.log_time >= prev,
            "{}: log time went back {prev} -> {}",
            m.topic,
            m.log_time
        );
    }
    let keys = all_keys(&s);
    assert_eq!(keys.len(), 7, "{keys:?}");
    for k in &keys {
        let full = format!("lagnet/{run_id}/{k}");
        let rec = s["recording"]["topics"][k]["recorded"].as_u64().unwrap();
        let publ = s["recording"]["topics"][k]["published"].as_u64().unwrap();
        assert_eq!(count.get(&full).copied(), Some(rec), "{k}: MCAP vs summary");
        assert_eq!(rec, publ, "{k}: recorded vs published");
        assert!(rec > 0);
    }
    // CSV export equals the recording, and the plant's own CSV
    let out = run(&["export", dir.to_str().unwrap(), "--csv"]);
    assert!(out.status.success());
    let exported = dir
        .join("export")
        .join(format!("lagnet_{run_id}_plant_state.csv"));
    let (eh, erows) = csv(&exported);
    let (nh, nrows) = csv(&dir.join("plant.state.csv"));
    assert_eq!(eh, nh, "same columns");
    assert_eq!(erows.len(), nrows.len());
    for (i, (e, n)) in erows.iter().zip(&nrows).enumerate() {
        // t is the MCAP log time, kept in whole nanoseconds
        assert!(
            (e[0] - n[0]).abs() < 1e-9,
            "row {i}: t {} vs {}",
            e[0],
            n[0]
        );
        assert!(
            e[1..] == n[1..],
            "row {i}: exported {:?} vs recorded {:?}",
            &e[1..],
            &n[1..]
        );
    }
    let plant: Vec<&lagnet_record::RecordedMessage> = msgs
        .iter()
        .filter(|m| m.topic.ends_with("/plant/state"))
        .collect();
    assert_eq!(plant.len(), erows.len());
    for (m, r) in plant.iter().zip(&erows) {
        let q: Vec<f64> = m.json["q"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        assert_eq!((q[0], q[1]), (r[4], r[5]));
        assert_eq!(m.json["seq"].as_f64().unwrap(), r[1]);
    }
    // every declared figure exists as a PNG and an SVG; `report` redraws them
    let plots = s["plots"].as_array().unwrap();
    let declared = std::fs::read_to_string(graph("mrrc_manipulator.toml"))
        .unwrap()
        .matches("[[figures]]")
        .count();
    assert_eq!(plots.len(), 2 * declared, "{plots:?}");
    for p in plots {
        let p = std::path::PathBuf::from(p.as_str().unwrap());
        let bytes = std::fs::read(&p).unwrap();
        if p.extension().unwrap() == "png" {
            assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{}", p.display());
            assert!(bytes.len() > 20_000, "{} looks empty", p.display());
        } else {
            assert!(String::from_utf8_lossy(&bytes).contains("<svg"));
        }
        std::fs::remove_file(&p).unwrap();
    }
    let out = run(&["report", dir.to_str().unwrap()]);
    assert!(out.status.success());
    assert!(dir.join("plots/fig3_6_energy.png").exists());
    // `--no-record` skips it
    let d2 = scratch("norecord");
    assert!(run(&[
        "sim",
        &graph("mrrc_manipulator.toml"),
        "--duration",
        "2",
        "--no-record",
        "--out",
        d2.to_str().unwrap()
    ])
    .status
    .success());
    assert!(!d2.join(lagnet_record::RECORDING_FILE).exists());
    assert_eq!(summary(&d2)["recording"]["enabled"], false);
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&d2);
}

/// `lagnet topics`, `lagnet echo` and `lagnet hz` against a running graph.
#[test]
fn topics_echo_and_hz_on_a_running_graph() {
    let _l = graph_lock();
    let run_id = format!("live{}", std::process::id());
    let dir = scratch("live");
    let mut child = spawn_run(&run_id, &dir, &["--no-record", "--duration", "80"]);
    wait_nodes(&run_id, 4);
    std::thread::sleep(Duration::from_millis(500));
    let key = format!("lagnet/{run_id}/plant/state");

    let out = lagnet()
        .args(["echo", &key, "--count", "5", "--timeout", "10"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let lines: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).expect("JSON line"))
        .collect();
    assert_eq!(lines.len(), 5);
    for (a, b) in lines.iter().zip(lines.iter().skip(1)) {
        assert_eq!(
            b["seq"].as_u64().unwrap(),
            a["seq"].as_u64().unwrap() + 1,
            "consecutive samples"
        );
    }
    assert_eq!(lines[0]["kind"], "state");
    assert_eq!(lines[0]["q"].as_array().unwrap().len(), 2);

    let out = lagnet()
        .args([
            "hz",
            &key,
            "--window",
            "0.5",
            "--count",
            "2",
            "--timeout",
            "10",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    let last = text.lines().last().unwrap();
    // "…: X msg/s wall, Y msg/s simulated …": the plant runs at 200 Hz simulated
    let sim: f64 = last
        .split("msg/s wall, ")
        .nth(1)
        .unwrap()
        .split(' ')
        .next()
        .unwrap()
        .parse()
        .unwrap();
    assert!((sim - 200.0).abs() < 10.0, "{last}");
    let wall: f64 = last
        .split(": ")
        .nth(1)
        .unwrap()
        .split(' ')
        .next()
        .unwrap()
        .parse()
        .unwrap();
    assert!(
        wall > 1000.0 && wall < 3000.0,
        "speed 10 x 200 Hz ≈ 2000 msg/s: {last}"
    );

    let out = lagnet()
        .args(["topics", "--window", "0.3"])
        .output()
        .unwrap();
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        text.contains(&format!("run {run_id}: mrrc_manipulator")),
        "{text}"
    );
    for k in [
        "plant/state",
        "controller/wave",
        "plant/state/rx",
        "net/energy",
        "master/reference",
    ] {
        assert!(
            text.contains(&format!("lagnet/{run_id}/{k} ")),
            "{k} missing from:\n{text}"
        );
    }
    // a key that does not exist in a run that does not exist
    let out = lagnet()
        .args([
            "echo",
            "lagnet/nosuchrun/plant/state",
            "--count",
            "1",
            "--timeout",
            "1",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("no running run nosuchrun"));

    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let _ = child.wait();
    assert_clean(&run_id);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A recorder that falls behind says so: freeze it (SIGSTOP) for 1.5 s of
/// wall time while the graph publishes at 2000 samples/s per topic, more
/// than its 512-sample queues hold; the recording then misses samples, and
/// the recorder's log, the launcher's stderr and the summary all say how
/// many.
#[test]
fn a_recorder_that_falls_behind_says_so() {
    let _l = graph_lock();
    let run_id = format!("slowrec{}", std::process::id());
    let dir = scratch("slowrec");
    let child = spawn_run(&run_id, &dir, &["--duration", "40"]);
    wait_nodes(&run_id, 5);
    std::thread::sleep(Duration::from_millis(500));
    let rec = pids_with(&["record-node", "--run", &run_id]);
    assert_eq!(rec.len(), 1, "one recorder process");
    unsafe { libc::kill(rec[0] as i32, libc::SIGSTOP) };
    std::thread::sleep(Duration::from_millis(1500));
    unsafe { libc::kill(rec[0] as i32, libc::SIGCONT) };
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("the recorder fell behind"), "{err}");
    let s = summary(&dir);
    let missed = s["recording"]["missed"].as_u64().unwrap();
    assert!(missed > 1000, "missed {missed}");
    let t = &s["recording"]["topics"]["plant/state"];
    assert!(t["recorded"].as_u64().unwrap() < t["published"].as_u64().unwrap());
    let log = std::fs::read_to_string(dir.join("recorder.log")).unwrap();
    assert!(
        log.contains("the recorder fell behind") && log.contains("plant/state"),
        "{log}"
    );
    // what the recording holds is still a valid MCAP file
    let msgs = lagnet_record::read_recording(&dir.join(lagnet_record::RECORDING_FILE)).unwrap();
    assert_eq!(
        msgs.len() as u64,
        s["recording"]["topics"]
            .as_object()
            .unwrap()
            .values()
            .map(|v| v["recorded"].as_u64().unwrap())
            .sum::<u64>()
    );
    assert_clean(&run_id);
    let _ = std::fs::remove_dir_all(&dir);
}

/// kill -9 of the recorder in the middle of a run: the recording it leaves
/// is read back up to its last complete chunk (the recorder closes one a
/// second), `lagnet export` says how much it recovered, and the graph is
/// stopped and reported as failed, naming the recorder.
#[test]
fn a_killed_recorder_leaves_a_readable_recording() {
    let _l = graph_lock();
    let run_id = format!("reckill{}", std::process::id());
    let dir = scratch("reckill");
    let child = spawn_run(&run_id, &dir, &[]);
    wait_nodes(&run_id, 5);
    std::thread::sleep(std::time::Duration::from_millis(1600));
    let rec = pids_with(&["--run", &run_id, "record-node"]);
    assert_eq!(rec.len(), 1, "the recorder's process");
    // SAFETY: signalling a process this test started.
    unsafe { libc::kill(rec[0] as i32, libc::SIGKILL) };
    let (code, err) = finish(child);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("recorder"), "{err}");
    let file = dir.join(lagnet_record::RECORDING_FILE);
    assert!(
        lagnet_record::read_recording(&file).is_err(),
        "a killed recording is not complete"
    );
    let (msgs, note) = lagnet_record::read_recording_recovering(&file).unwrap();
    let note = note.expect("the recovery says so");
    assert!(note.contains("recovered"), "{note}");
    // 1.6 s in: the chunk closed at 1 s (without the periodic flush the
    // first 4 MB chunk is still open and nothing is recovered)
    eprintln!("recovered {} messages", msgs.len());
    assert!(msgs.len() > 1000, "{} messages recovered", msgs.len());
    let out = run(&["export", dir.to_str().unwrap(), "--csv"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stderr).contains("recovered"));
    assert!(std::fs::read_dir(dir.join("export")).unwrap().count() > 3);
    assert_clean(&run_id);
}
