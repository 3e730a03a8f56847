//! Watching a running graph: the live view in Foxglove's protocol
//! (`lagnet run --live`) and `lagnet top`.

use lagnet_tests::*;
use serde_json::Value;
use std::collections::BTreeMap;
use std::time::Duration;

fn json_file(p: &std::path::Path) -> Value {
    let text = std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).expect("json")
}

/// The live view's address, once the run writing into `dir` has written it.
fn live_url(dir: &std::path::Path) -> String {
    wait_for("live.json", Duration::from_secs(30), || {
        let v: Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("live.json")).ok()?).ok()?;
        v["url"].as_str().map(str::to_string)
    })
}

/// A WebSocket client connects to a running graph's live view, receives
/// an advertisement for every key of the graph with the recording's
/// schemas and CDR messages whose content is the recording's, and the
/// simulated clock; what the live view served is what the nodes published.
#[test]
fn live_view_serves_every_topic_as_the_recording_has_it() {
    let _l = graph_lock();
    let run_id = format!("live{}", std::process::id());
    let dir = scratch("live");
    let child = spawn_run(&run_id, &dir, &["--duration", "30", "--live", ":0"]);
    let url = live_url(&dir);
    let rep = lagnet_live::probe(
        &url,
        &lagnet_live::ProbeOptions {
            connect_timeout: 10.0,
            seconds: 60.0,
            until_quiet: Some(3.0),
            keep: 40,
        },
    )
    .expect("probe");
    let (code, err) = finish(child);
    assert_eq!(code, 0, "{err}");
    assert_clean(&run_id);

    // the server, its channels
    assert!(rep.server_name.contains(&run_id), "{}", rep.server_name);
    assert!(
        rep.capabilities.iter().any(|c| c == "time"),
        "{:?}",
        rep.capabilities
    );
    let g: Value = json_file(&dir.join("graph.resolved.json"));
    let recorder = json_file(&dir.join("recorder.stats.json"));
    let keys: Vec<String> = recorder["recorded"]
        .as_object()
        .unwrap()
        .keys()
        .cloned()
        .collect();
    assert_eq!(keys.len(), 7, "{keys:?}");
    let mut advertised: Vec<String> = rep.channels.iter().map(|c| c.topic.clone()).collect();
    advertised.sort();
    let want: Vec<String> = keys
        .iter()
        .map(|k| format!("lagnet/{run_id}/{k}"))
        .collect();
    assert_eq!(advertised, want, "one channel per key of the graph");
    for c in &rep.channels {
        assert_eq!(c.encoding, "cdr", "{c:?}");
        assert_eq!(c.schema_encoding, "ros2msg", "{c:?}");
        assert!(c.schema_name.starts_with("lagnet_msgs/msg/"), "{c:?}");
        assert!(c.schema.contains("uint64 seq"), "{c:?}");
    }
    let state = rep
        .channels
        .iter()
        .find(|c| c.topic.ends_with("/plant/state"))
        .expect("plant/state advertised");
    assert_eq!(state.schema_name, "lagnet_msgs/msg/State");
    assert!(state.schema.contains("float64[] q\n"), "{}", state.schema);

    // the live view's own count: everything the recorder got (same data,
    // another reader), nothing it lost
    let live = json_file(&dir.join("live.stats.json"));
    assert_eq!(live["exit"], "duration", "{live}");
    assert_eq!(live["served_per_key"], recorder["recorded"], "{live}");
    assert_eq!(live["gaps_seen_live"], serde_json::json!({}), "{live}");
    assert_eq!(live["peak_clients"], 1, "{live}");
    let served = live["served"].as_u64().unwrap();
    let received = rep.received();
    eprintln!(
        "live view: served {served}, this client received {received} ({:.0}/s over {:.2} s), {} sequence gaps, {} time messages",
        rep.rate(),
        rep.active_s,
        rep.gaps(),
        rep.time_messages
    );
    // The client connected while the graph was starting: it misses at
    // most what came before its subscription (under a second of wall).
    assert!(
        received * 10 >= served * 7,
        "received {received} of {served}"
    );
    assert_eq!(rep.undecodable, 0);

    // content: the first messages of every topic are the recording's,
    // field by field, with the recording's log time
    let recs = lagnet_record::read_recording(&dir.join(lagnet_record::RECORDING_FILE)).unwrap();
    let mut by_topic_seq: BTreeMap<(String, u64), (u64, Value)> = BTreeMap::new();
    for m in recs {
        let seq = m.json["seq"].as_u64().unwrap();
        by_topic_seq.insert((m.topic.clone(), seq), (m.log_time, m.json));
    }
    let mut compared = 0;
    for (topic, t) in &rep.topics {
        assert!(t.received > 0, "{topic}");
        assert!(!t.kept.is_empty(), "{topic}");
        for (log_time, json) in &t.kept {
            let seq = json["seq"].as_u64().unwrap();
            let (rec_time, rec) = by_topic_seq
                .get(&(topic.clone(), seq))
                .unwrap_or_else(|| panic!("{topic} seq {seq} is not in the recording"));
            assert_eq!(log_time, rec_time, "{topic} seq {seq}");
            assert_eq!(json, rec, "{topic} seq {seq}");
            compared += 1;
        }
    }
    assert!(compared >= 7 * 20, "{compared} messages compared");
    // the simulated clock: broadcast while the run went on, up to its end
    assert!(rep.time_messages > 10, "{}", rep.time_messages);
    let last = rep.last_time_ns.unwrap() as f64 / 1e9;
    let duration = g["duration"].as_f64().unwrap();
    assert!(
        last > 0.8 * duration && last < duration + 5.0,
        "last time {last}"
    );
}

/// An independent client: Foxglove's own `@foxglove/ws-protocol` client
/// (npm, versions pinned in tests/live-js/package-lock.json) offering only
/// the protocol's published subprotocol `foxglove.websocket.v1`, as
/// Lichtblick and older Foxglove Studio releases do, and decoding every
/// message with Foxglove's ROS 2 CDR reader from the advertised schemas.
/// It is served (the front translates the name), decodes everything it
/// receives with no error, and from its first message of a topic on
/// receives every one to the run's end; what it decoded is the recording.
#[test]
fn an_independent_foxglove_websocket_v1_client_decodes_every_message() {
    let (Some(node), Some(npm)) = (on_path("node"), on_path("npm")) else {
        eprintln!("SKIPPED: node and npm are needed for the independent live-view client");
        return;
    };
    let js = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("live-js");
    if !js.join("node_modules/@foxglove/ws-protocol").exists() {
        let st = std::process::Command::new(&npm)
            .args(["ci", "--no-audit", "--no-fund", "--loglevel=error"])
            .current_dir(&js)
            .status()
            .expect("npm ci");
        assert!(st.success(), "npm ci in {}", js.display());
    }
    let _l = graph_lock();
    // A topic the client got nothing of is reported with what the server
    // said (its status messages to the client, the live process's warnings
    // and errors, where the `foxglove` crate logs a subscription it
    // refused) and the run is made once more; twice in a row fails. CI,
    // 2026-12-25: once in some ten runs the client got nothing of the
    // first channel advertised to it (`controller/monitor`) and every
    // message of the six others from its first on. Not reproduced here in
    // 15 runs, nor by a server making 5000 channels while a client
    // subscribed to each, its publisher stalled at random points.
    let mut attempt = 0;
    let (run_id, dir, rep, live) = loop {
        attempt += 1;
        let (run_id, dir, rep, live) = live_js_run(&node, &js, attempt);
        let served = live["served_per_key"].as_object().unwrap();
        let empty: Vec<&String> = served
            .keys()
            .filter(|k| {
                rep["topics"][format!("lagnet/{run_id}/{k}")]["received"].as_u64() == Some(0)
            })
            .collect();
        if empty.is_empty() {
            break (run_id, dir, rep, live);
        }
        let said = warnings_in(&dir.join("live.log"));
        let why = format!(
            "attempt {attempt}: nothing received of {empty:?}; the server's status messages: {}; \
             the live view's warnings: {said:?}",
            rep["status"]
        );
        assert!(attempt < 2, "{why}: {rep}");
        eprintln!("{why}; running again");
    };
    assert_eq!(
        rep["status"],
        serde_json::json!([]),
        "the server said: {rep}"
    );
    let served = live["served_per_key"].as_object().unwrap();
    let topics = rep["topics"].as_object().unwrap();
    assert_eq!(
        topics.len(),
        served.len(),
        "one channel per key: {topics:?}"
    );
    let (mut received, mut total) = (0, 0);
    for (key, n) in served {
        let t = &topics[&format!("lagnet/{run_id}/{key}")];
        assert!(
            t["received"].as_u64() > Some(0),
            "{key}: nothing received: {rep}"
        );
        let (first, last, got) = (
            t["first_seq"].as_u64().unwrap(),
            t["last_seq"].as_u64().unwrap(),
            t["received"].as_u64().unwrap(),
        );
        // node ports number from 0; every one from the first it got
        assert_eq!(got, last - first + 1, "{key}: a gap");
        assert_eq!(last + 1, n.as_u64().unwrap(), "{key}: to the run's end");
        received += got;
        total += n.as_u64().unwrap();
    }
    assert!(received * 10 >= total * 7, "received {received} of {total}");
    // the first message of each topic, decoded by Foxglove's reader, is
    // the recording's (the recording holds every field by name)
    let recs = lagnet_record::read_recording(&dir.join(lagnet_record::RECORDING_FILE)).unwrap();
    for (topic, t) in topics {
        let seq = t["first_seq"].as_u64().unwrap();
        let rec = recs
            .iter()
            .find(|m| &m.topic == topic && m.json["seq"] == seq)
            .unwrap_or_else(|| panic!("{topic} seq {seq} not recorded"));
        let mine = t["first"].as_object().unwrap();
        // numbers by value (JavaScript writes 0.0 as 0)
        fn same(a: &Value, b: &Value) -> bool {
            match (a, b) {
                (Value::Number(x), Value::Number(y)) => x.as_f64() == y.as_f64(),
                (Value::Array(x), Value::Array(y)) => {
                    x.len() == y.len() && x.iter().zip(y).all(|(p, q)| same(p, q))
                }
                _ => a == b,
            }
        }
        for (field, v) in rec.json.as_object().unwrap() {
            if field == "kind" {
                continue; // the reader's name for the schema, not a field
            }
            let got = mine
                .get(field)
                .unwrap_or_else(|| panic!("{topic}: no {field} in {mine:?}"));
            assert!(same(v, got), "{topic} {field}: {v} recorded, {got} live");
        }
    }
    eprintln!(
        "foxglove.websocket.v1 client: {received} of {total} messages decoded, {} time messages",
        rep["time_messages"]
    );
}

/// One run of the manipulator with `--live` and the JavaScript client
/// listening from before its start: (run id, run directory, the client's
/// report, live.stats.json), the client's own checks done (subprotocol,
/// server name, no error, nothing undecodable).
fn live_js_run(
    node: &std::path::Path,
    js: &std::path::Path,
    attempt: u32,
) -> (String, Scratch, Value, Value) {
    let run_id = format!("livejs{}a{attempt}", std::process::id());
    let dir = scratch(&format!("live-js-{attempt}"));
    // The client is started first and the run only once the client has
    // loaded its libraries: node's start on a busy machine may take longer
    // than the whole run (20 simulated s at speed 5 is 4 wall s), and a
    // client that connects after the last message has nothing to check.
    let port = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").expect("a free port");
        l.local_addr().unwrap().port()
    };
    let url = format!("ws://127.0.0.1:{port}");
    let mut probe = std::process::Command::new(&node)
        .arg(js.join("probe.mjs"))
        .args([url.as_str(), "3", "90"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("node probe.mjs");
    let mut probe_err = std::io::BufReader::new(probe.stderr.take().unwrap());
    let mut line = String::new();
    std::io::BufRead::read_line(&mut probe_err, &mut line).expect("the client's first line");
    assert_eq!(line.trim(), "probe: loaded", "the client did not start");
    let addr = format!("127.0.0.1:{port}");
    let child = spawn_run(
        &run_id,
        &dir,
        &["--duration", "20", "--speed", "5", "--live", addr.as_str()],
    );
    assert_eq!(live_url(&dir), url);
    let out = probe.wait_with_output().expect("the client's report");
    let mut rest = String::new();
    std::io::Read::read_to_string(&mut probe_err, &mut rest).ok();
    let (code, err) = finish(child);
    assert_eq!(code, 0, "{err}");
    assert_clean(&run_id);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}{rest}");
    let rep: Value = serde_json::from_str(text.trim()).expect("the client's report");
    assert_eq!(rep["subprotocol"], "foxglove.websocket.v1", "{rep}");
    assert!(
        rep["server_name"].as_str().unwrap().contains(&run_id),
        "{rep}"
    );
    assert_eq!(rep["errors"], serde_json::json!([]), "{rep}");
    assert_eq!(rep["decode_errors"], 0, "{}", rep["first_error"]);
    let live = json_file(&dir.join("live.stats.json"));
    (run_id, dir, rep, live)
}

/// The WARN and ERROR lines of a node's log (empty if it has none).
fn warnings_in(log: &std::path::Path) -> Vec<String> {
    std::fs::read_to_string(log)
        .unwrap_or_default()
        .lines()
        .filter(|l| l.contains(" WARN ") || l.contains(" ERROR "))
        .map(String::from)
        .collect()
}

/// `lagnet top` on a running graph: every node, with the pid the run
/// reports, its loop rate and its counters; a run without `--live` has no
/// live view process; an unknown run is refused.
#[test]
fn top_shows_every_node_of_a_running_graph() {
    let _l = graph_lock();
    let run_id = format!("top{}", std::process::id());
    let dir = scratch("top");
    let child = spawn_run(&run_id, &dir, &["--duration", "60"]);
    wait_running(&dir);
    let out = lagnet()
        .args(["top", "--run", &run_id, "--count", "2", "--interval", "1"])
        .output()
        .expect("lagnet top");
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    eprintln!("{text}{}", String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success());
    let (code, err) = finish(child);
    assert_eq!(code, 0, "{err}");
    assert_clean(&run_id);

    // not a terminal: plain lines, two refreshes, each a header and a table
    let blocks: Vec<&str> = text.split("# lagnet top:").skip(1).collect();
    assert_eq!(blocks.len(), 2, "{text}");
    let s = summary(&dir);
    let nodes = s["nodes"].as_array().unwrap();
    assert!(
        nodes.iter().all(|n| n["name"] != "live"),
        "no live view without --live"
    );
    assert!(!dir.join("live.json").exists());
    let last = blocks[1];
    let header = last.lines().nth(1).unwrap();
    assert!(
        header.starts_with("RUN") && header.contains("LOOP Hz") && header.contains("MISSED"),
        "{header}"
    );
    for n in nodes.iter().filter(|n| n["name"] != "recorder") {
        let name = n["name"].as_str().unwrap();
        let line = last
            .lines()
            .find(|l| l.split_whitespace().nth(1) == Some(name))
            .unwrap_or_else(|| panic!("node {name} not in\n{last}"));
        let f: Vec<&str> = line.split_whitespace().collect();
        assert_eq!(f[0], run_id);
        assert_eq!(f[2], n["pid"].to_string(), "{line}");
        let cpu: f64 = f[3].parse().unwrap_or_else(|_| panic!("CPU% in {line}"));
        assert!((0.0..=200.0).contains(&cpu), "{line}");
        let rss: f64 = f[4].parse().unwrap();
        assert!(rss > 1.0, "{line}");
        let ticks: u64 = f[7].parse().unwrap();
        if name == "net" {
            // the channel is event-driven: no loop, messages out
            assert_eq!(f[5], "-", "{line}");
            assert!(f[6].parse::<f64>().unwrap() > 100.0, "{line}");
        } else {
            // at speed 10 the plant and controller tick at 2 kHz of wall
            // time, the master at 500 Hz
            let hz: f64 = f[5].parse().unwrap();
            let want = if name == "master" { 500.0 } else { 2000.0 };
            assert!((hz - want).abs() < 0.2 * want, "{line}");
            assert!(ticks > 0, "{line}");
        }
        assert!(f[9].contains('/'), "stale inputs k/n in {line}");
        // every input has data: the oldest one's age (>= 0) and name
        if name == "master" {
            assert_eq!(f[10], "-", "no inputs: {line}");
        } else {
            let age: f64 = f[10]
                .strip_suffix('s')
                .and_then(|a| a.parse().ok())
                .unwrap_or_else(|| panic!("the oldest input's age in {line}"));
            assert!((0.0..1.0).contains(&age), "{line}");
        }
    }

    // a run that is not there
    let out = lagnet()
        .args(["top", "--run", "no-such-run", "--count", "1"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("no running run no-such-run"));
}

/// A live view address that cannot be listened on is refused before
/// anything starts: exit 2, the address named, no run directory.
#[test]
fn a_busy_live_address_starts_nothing() {
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = taken.local_addr().unwrap().port();
    let dir = scratch("live-busy");
    let out = lagnet()
        .args([
            "run",
            &graph("mrrc_manipulator.toml"),
            "--live",
            &format!("127.0.0.1:{port}"),
            "--out",
            dir.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains(&format!("--live 127.0.0.1:{port}: cannot listen")),
        "{err}"
    );
    assert!(!dir.exists(), "a run directory was made");
    // and a malformed address
    let out = lagnet()
        .args([
            "run",
            &graph("mrrc_manipulator.toml"),
            "--live",
            "host:port",
        ])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("expected HOST:PORT"));
}
