//! Graphs across two hosts on one machine (`[hosts]`): each host with its
//! own iceoryx2 domain and its own agent (started by the launcher, or on
//! its own as on another machine), the crossing keys carried by the
//! hosts' bridges over zenoh. The results must be those of the same graph
//! on one host: once each host's processes run on the shared epoch (an
//! agent's clock offset is measured to tens of us, a small fraction of the
//! 1 ms tick at speed 10) the tolerance is the one-host run's against
//! `sim` (a sample applied one period late on a loaded machine moves q by
//! well under 1e-3 rad). The 30 s runs across a veth pair go at speed 5:
//! with two zenoh sessions, two bridges and seven processes on the two
//! cores, speed 10 stalled CI's host twice in a row (1.3 % of deadlines
//! missed, a sample applied 30 ms late).

use lagnet_tests::*;
use std::f64::consts::PI;
use std::time::Duration;

fn run_id_of(s: &serde_json::Value) -> String {
    s["run_id"].as_str().expect("run_id").to_string()
}

fn zenoh_dir(run: &str) -> std::path::PathBuf {
    std::path::Path::new("/tmp/lagnet-zenoh").join(run)
}

/// What host `h`'s bridge wrote of its run in `dir`.
fn bridge_stats(dir: &std::path::Path, h: &str) -> serde_json::Value {
    serde_json::from_str(
        &std::fs::read_to_string(dir.join(format!("bridge-{h}.stats.json"))).unwrap(),
    )
    .unwrap()
}

/// Two hosts' bridges agree: what b exported per key, a imported; b's
/// clock offset was measured as `offset_us` (0 on this machine's clock).
fn assert_bridges_agree(dir: &std::path::Path, s: &serde_json::Value, offset_us: f64) {
    assert_bridges_agree_but(dir, s, offset_us, &[]);
}

/// [`assert_bridges_agree`], but for `direct`: keys a's bridge imports
/// from b's node itself (`crossing = "direct"`), not from b's bridge.
fn assert_bridges_agree_but(
    dir: &std::path::Path,
    s: &serde_json::Value,
    offset_us: f64,
    direct: &[&str],
) {
    let (a, b) = (bridge_stats(dir, "a"), bridge_stats(dir, "b"));
    assert_eq!(a["exported"], b["imported"], "a -> b");
    let mut a_in = a["imported"].clone();
    for k in direct {
        assert!(
            a_in.as_object_mut().unwrap().remove(*k).is_some(),
            "a's bridge did not import {k}: {a}"
        );
    }
    assert_eq!(a_in, b["exported"], "b -> a");
    for st in [&a, &b] {
        assert_eq!(st["error"], serde_json::Value::Null, "{st}");
        assert!(
            st["imported"]
                .as_object()
                .unwrap()
                .values()
                .all(|v| v.as_u64().unwrap() > 0),
            "every import carried something: {st}"
        );
    }
    let hosts = s["timing"]["hosts"].as_array().expect("timing.hosts");
    assert_eq!(hosts.len(), 2);
    // one machine: b's clock is a's (plus the offset its agent was given),
    // so the estimate's interval holds it (the bound is rigorous, whatever
    // the path's asymmetry)
    let b = hosts.iter().find(|h| h["host"] == "b").unwrap();
    let (off, unc) = (
        b["clock_offset_us"].as_f64().expect("b's clock measured"),
        b["clock_uncertainty_us"].as_f64().unwrap(),
    );
    assert!(
        (off - offset_us).abs() <= unc + 1e-3,
        "offset {off} us ± {unc} us excludes {offset_us} us"
    );
    assert!(unc > 0.0 && unc < 2_000.0, "{b}");
    assert_eq!(s["timing"]["clock_warnings"], serde_json::json!([]));
    for h in hosts {
        let lat = &h["crossing_latency_us"];
        if !direct.is_empty() && lat["n"] == 0 {
            continue; // (a bridge left with nothing timed to bring in)
        }
        // stamp -> the other host's bridge: > 0, and far below the routes'
        // delays (50 ms of wall time at speed 10) that absorb it
        assert!(lat["p50"].as_f64().unwrap() > 0.0, "{h}");
        assert!(lat["p50"].as_f64().unwrap() < 20_000.0, "{h}");
    }
}

/// The manipulator run in `dir` follows `sim` in `sdir` sample by sample:
/// the same numbers until its first late sample (`timing.first_late_s`),
/// then the same sample times, and |q_run - q_sim| within 5e-3 rad at the
/// 99th percentile and at the end, times the most periods a sample was
/// applied late when more than one (`late_periods`; see fig 3.5's test).
fn assert_plant_follows(dir: &std::path::Path, sdir: &std::path::Path) {
    let (until, rows) = assert_same_as_sim_until_late(dir, sdir, &["plant.state.csv"]);
    eprintln!("{rows} plant samples as in sim, until t = {until} s");
    let (hr, rr) = csv(&dir.join("plant.state.csv"));
    let (hs, rs) = csv(&sdir.join("plant.state.csv"));
    assert_eq!(hr, hs);
    assert_eq!(rr.len(), rs.len());
    let q0 = hr.iter().position(|c| c == "q[0]").unwrap();
    let mut diffs: Vec<f64> = rr
        .iter()
        .zip(&rs)
        .map(|(a, b)| {
            assert!((a[0] - b[0]).abs() < 1e-9, "sample times differ");
            (a[q0] - b[q0]).abs().max((a[q0 + 1] - b[q0 + 1]).abs())
        })
        .collect();
    let last = *diffs.last().unwrap();
    diffs.sort_by(f64::total_cmp);
    let p99 = diffs[diffs.len() * 99 / 100];
    let s = summary(dir);
    let periods = late_periods(&s);
    eprintln!("|q_run - q_sim| p99 {p99:e}, final {last:e} rad; a sample applied {periods:.0} periods late");
    let tol = 5e-3 * lateness_factor(&s);
    assert!(p99 < tol, "p99 |q_run - q_sim| = {p99} (tolerance {tol})");
    assert!(
        last < tol,
        "final |q_run - q_sim| = {last} (tolerance {tol})"
    );
}

/// [`assert_plant_follows`] the one-host manipulator simulated for
/// `duration` s into scratch directory `name`.
fn assert_plant_follows_sim(dir: &std::path::Path, name: &str, duration: f64) {
    let sdir = scratch(name);
    let d = duration.to_string();
    let out = run(&[
        "sim",
        &graph("mrrc_manipulator.toml"),
        "--out",
        sdir.to_str().unwrap(),
        "--duration",
        &d,
    ]);
    assert!(out.status.success());
    assert_plant_follows(dir, &sdir);
}

#[test]
fn manipulator_with_the_plant_on_another_host_matches_one_host() {
    let _l = graph_lock();
    let dir = scratch("two-hosts-mrrc");
    let tried = run_ok_unless_stalled(&graph("mrrc_manipulator_two_hosts.toml"), &dir, &[], 10);
    let s = tried.summary;
    // five nodes, the recorder and one bridge per host, each exited cleanly
    let names: Vec<&str> = s["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| n["name"].as_str().unwrap())
        .collect();
    for n in ["plant", "controller", "master", "net", "net_b", "recorder"] {
        assert!(names.contains(&n), "{names:?}");
    }
    let stats_hosts: Vec<String> = ["a", "b"]
        .iter()
        .filter(|h| dir.join(format!("bridge-{h}.stats.json")).exists())
        .map(|h| h.to_string())
        .collect();
    assert_eq!(stats_hosts, ["a", "b"]);
    for n in s["nodes"].as_array().unwrap() {
        assert_eq!(n["exit_status"], "exit code 0", "{n}");
    }
    assert_bridges_agree(&dir, &s, 0.0);
    let t = &s["timing"];
    assert_eq!(t["dropped"], 0, "{t}");
    // the recording on the home host holds the other host's keys too
    let rec = &s["recording"]["topics"];
    for k in ["plant/state", "controller/wave/rx", "net_b/energy"] {
        assert!(
            rec[k]["recorded"].as_u64().unwrap() > 0 && rec[k]["recorded"] == rec[k]["published"],
            "{k}: {}",
            rec[k]
        );
    }
    let run_id = run_id_of(&s);
    assert_clean(&run_id);
    assert!(!zenoh_dir(&run_id).exists(), "zenoh rendezvous left");
    if let Some(why) = tried.stalled {
        eprintln!("not compared with one host: the host stalled every try ({why})");
        return;
    }

    // the same scenario on one host, in sim
    let sdir = scratch("two-hosts-mrrc-sim");
    let out = run(&[
        "sim",
        &graph("mrrc_manipulator.toml"),
        "--out",
        sdir.to_str().unwrap(),
    ]);
    assert!(out.status.success());
    assert_plant_follows(&dir, &sdir);
    let (m, ms) = (&s["metrics"], &summary(&sdir)["metrics"]);
    let tol = 5e-3 * lateness_factor(&s);
    for (a, b) in vec_of(&m["final_q"]).iter().zip(vec_of(&ms["final_q"])) {
        assert!((a - b).abs() < tol, "final_q {a} vs {b}");
    }
    let q = vec_of(&m["final_q"]);
    assert!(
        (q[0] - PI).abs() < 0.05 && (q[1] - PI).abs() < 0.05,
        "{q:?}"
    );
}

#[test]
fn teleoperator_with_the_slave_on_another_host_matches_one_host() {
    let _l = graph_lock();
    let dir = scratch("two-hosts-teleop");
    let tried = run_ok_unless_stalled(&graph("teleop_1dof_wall_two_hosts.toml"), &dir, &[], 10);
    let s = tried.summary;
    assert_bridges_agree(&dir, &s, 0.0);
    assert_clean(&run_id_of(&s));
    for n in s["nodes"].as_array().unwrap() {
        assert_eq!(n["exit_status"], "exit code 0", "{n}");
    }
    // (CI's emulation, 2026-12-25: 10-11 s of the CPUs' time stolen in
    // each 6 s run, 66-82 % of the deadlines missed; the line, without a
    // remedy, went active and rms tracking was 7.2 against 0.71)
    if let Some(why) = tried.stalled {
        eprintln!("not compared with one host: the host stalled every try ({why})");
        return;
    }
    let sdir = scratch("two-hosts-teleop-sim");
    let out = run(&[
        "sim",
        &graph("teleop_1dof_wall.toml"),
        "--out",
        sdir.to_str().unwrap(),
    ]);
    assert!(out.status.success());
    let (m, ms) = (&s["metrics"], &summary(&sdir)["metrics"]);
    // Section 5.5.1's figures: the drift at rest (0.0153 m, printed 0.016),
    // force reflection, tracking, the contact interval. Each tolerance is
    // for a run whose samples came at most one period late, widened by
    // the periods they were held where the host stalled more (as the
    // manipulator's above; CI, 2026-12-25: three runs in a row under 1.6-3
    // s of steal, samples held up to 44 ms, rms tracking 0.0072 apart).
    let widen = lateness_factor(&s);
    let close = |a: &serde_json::Value, b: &serde_json::Value, tol: f64, what: &str| {
        let (a, b) = (a.as_f64().unwrap(), b.as_f64().unwrap());
        let tol = tol * widen;
        assert!(
            (a - b).abs() <= tol,
            "{what}: {a} across hosts, {b} on one (tolerance {tol}, widened {widen:.1}x)"
        );
    };
    close(
        &m["contact_error"]["static"],
        &ms["contact_error"]["static"],
        1e-3,
        "static drift",
    );
    close(
        &m["rms_tracking_error"],
        &ms["rms_tracking_error"],
        5e-3,
        "rms tracking",
    );
    close(
        &m["force_reflection_error"],
        &ms["force_reflection_error"],
        0.05,
        "force reflection",
    );
    close(
        &m["contact_interval_s"][0],
        &ms["contact_interval_s"][0],
        0.02,
        "contact start",
    );
}

#[test]
fn routes_on_the_real_network_alone_still_converge() {
    // delay = "network": nothing injected, the hop between the hosts is
    // the whole delay; MRRC's stability does not depend on its size
    let _l = graph_lock();
    let dir = scratch("two-hosts-network");
    // (run again while the host stalled the loops: CI had a run whose
    // loops missed 3.8 % of their deadlines, 1.27 s of steal, end 0.022
    // rad from sim. Every sample counts as late here, a zero-delay route
    // being due at its reader's tick: only missed deadlines say stalled.)
    let tried = run_ok_unless_stalled(
        &graph("mrrc_manipulator_two_hosts.toml"),
        &dir,
        &[
            "--no-record",
            "--set",
            "net.routes.0.delay=\"network\"",
            "--set",
            "net_b.routes.0.delay=\"network\"",
        ],
        u64::MAX,
    );
    let s = tried.summary;
    assert_clean(&run_id_of(&s));
    if let Some(why) = tried.stalled {
        eprintln!("not compared with sim: the host stalled every try ({why})");
        return;
    }
    // In sim there is no network. The reference is the same graph with, on
    // each route, the hop the run's readers measured (wall time, at the
    // graph's speed 10): once as a constant delay of the median hop, once
    // with that hop's spread as jitter (normal, sigma from its p50-p99).
    // Link 1 reaches q_d in both. Link 2 converges slowly (its
    // compensator, alpha = 25: q2(120 s) = 2.87 in sim at zero delay as at
    // 20 ms) and a varying delay slows it: the energy-limit remedy
    // dissipates what a late sample would have generated. In sim,
    // 2026-12-25, 13.1 ms median: q2 = 2.8724 constant, 2.8637 with 5 ms of
    // jitter, 2.8577 with 10 ms (2.8698 with 10 ms and no remedy). So runs
    // end below the constant-delay sim (CI: 0.010-0.022 rad on three runs
    // of one test, quiet here 0.003-0.014): they are judged against the
    // band between the two sims.
    let hop = |i: usize, p: &str| {
        s["timing"]["routes"][i]["age_beyond_delay_us"][p]
            .as_f64()
            .unwrap()
            .max(0.0)
            * 1e-6
            * 10.0
    };
    let routes = s["timing"]["routes"].as_array().unwrap().len();
    let median_of = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let hops: Vec<f64> = (0..routes).map(|i| hop(i, "p50")).collect();
    let median = median_of(hops.clone());
    // (2.326: the normal's 99th percentile in sigmas)
    let sigma = median_of(
        (0..routes)
            .map(|i| (hop(i, "p99") - hop(i, "p50")).max(0.0) / 2.326)
            .collect(),
    );
    println!(
        "hops {hops:?} (simulated s): sim with {median} s on each route, and with {sigma} s of jitter"
    );
    let sim_final_q = |tag: &str, jitter: Option<f64>| {
        let sdir = scratch(tag);
        let mut args: Vec<String> = [
            "sim",
            &graph("mrrc_manipulator_two_hosts.toml"),
            "--out",
            sdir.to_str().unwrap(),
            "--no-record",
        ]
        .iter()
        .map(|a| a.to_string())
        .collect();
        for ch in ["net", "net_b"] {
            args.push("--set".into());
            args.push(format!("{ch}.routes.0.delay={median}"));
            if let Some(sg) = jitter {
                args.push("--set".into());
                args.push(format!(
                    "{ch}.routes.0.jitter={{ dist = \"normal\", sigma = {sg} }}"
                ));
            }
        }
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let out = run(&args);
        assert!(out.status.success(), "lagnet sim {args:?}");
        let q = vec_of(&summary(&sdir)["metrics"]["final_q"]);
        let _ = std::fs::remove_dir_all(&sdir);
        q
    };
    let q = vec_of(&s["metrics"]["final_q"]);
    let q_const = sim_final_q("two-hosts-network-sim", None);
    let q_jit = sim_final_q("two-hosts-network-sim-jitter", Some(sigma));
    assert!((q[0] - PI).abs() < 0.05, "{q:?}");
    // A run whose loops still missed deadlines after the reruns (the host
    // stalled three times in a row: CI, 6.9 % missed under 2.92 s of
    // steal, q2 0.0215 from sim) is held to a looser bound, and says so.
    let missed = missed_deadline_share(&s);
    let tol = if missed <= 0.01 {
        0.02
    } else {
        println!(
            "the loops missed {:.1} % of their deadlines in every attempt: compared within 0.05 rad",
            100.0 * missed
        );
        0.05
    };
    for k in 0..q.len() {
        let (lo, hi) = (q_const[k].min(q_jit[k]), q_const[k].max(q_jit[k]));
        assert!(
            q[k] > lo - tol && q[k] < hi + tol,
            "final q {q:?} across hosts; in sim with {median} s delays {q_const:?}, with {sigma} s of jitter too {q_jit:?} (tolerance {tol})"
        );
    }
    // the readers measured the real latency: positive, below the window
    // sums and zenoh's own (a few ms of wall time)
    for r in s["timing"]["routes"].as_array().unwrap() {
        let a = &r["age_beyond_delay_us"];
        assert!(a["p50"].as_f64().unwrap() > 0.0, "{r}");
        assert!(a["p50"].as_f64().unwrap() < 50_000.0, "{r}");
    }
}

#[test]
fn a_lost_host_stops_the_graph_and_leaves_nothing_on_either_host() {
    let _l = graph_lock();
    let dir = scratch("two-hosts-kill");
    let run_id = "hostkill1";
    let child = spawn_lagnet(&[
        "run",
        &graph("mrrc_manipulator_two_hosts.toml"),
        "--quiet",
        "--run-id",
        run_id,
        "--out",
        dir.to_str().unwrap(),
    ]);
    wait_running(&dir);
    // each host has its own shared memory: the home host's root and b's
    let roots: Vec<String> = std::fs::read_dir(lagnet_transport::ROOT)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().to_string())
        .filter(|n| n.starts_with(run_id))
        .collect();
    assert!(roots.contains(&run_id.to_string()), "{roots:?}");
    assert!(roots.contains(&format!("{run_id}+b")), "{roots:?}");
    let bridge = wait_for("bridge-b", Duration::from_secs(10), || {
        pids_with(&["bridge-node", "--host b", run_id])
            .first()
            .copied()
    });
    // `lagnet top` on the home host sees host b's nodes too (their status
    // keys come over the bridges)
    let top = wait_for("host b's nodes in top", Duration::from_secs(10), || {
        let out = run(&["top", "--run", run_id, "--count", "1", "--plain"]);
        let text = String::from_utf8_lossy(&out.stdout).to_string();
        (text.contains("net_b") && text.contains("plant")).then_some(text)
    });
    assert!(top.contains("controller"), "{top}");
    // the bridges accept only this run's peers: the run's secret is in
    // their environment and in a file only its owner reads
    let environ = std::fs::read(format!("/proc/{bridge}/environ")).unwrap();
    let environ = String::from_utf8_lossy(&environ);
    assert!(
        environ.contains(&format!("LAGNET_ZENOH_USER=lagnet-{run_id}")),
        "no credentials"
    );
    let peers = dir.join("zenoh-peers");
    use std::os::unix::fs::PermissionsExt;
    assert_eq!(
        std::fs::metadata(&peers).unwrap().permissions().mode() & 0o777,
        0o600
    );
    // SAFETY: killing a process this test's run started.
    unsafe { libc::kill(bridge as i32, libc::SIGKILL) };
    let (code, err) = finish(child);
    assert_eq!(code, 1, "{err}");
    let s = summary(&dir);
    let status = s["status"].as_str().unwrap();
    assert!(status.contains("bridge-b"), "{status}");
    assert!(!peers.exists(), "the run's secret outlived it");
    assert_clean(run_id);
    assert!(!zenoh_dir(run_id).exists(), "zenoh rendezvous left");
}

#[test]
fn clean_sweeps_a_dead_runs_zenoh_rendezvous() {
    // (a launcher starting meanwhile sweeps it too: one at a time)
    let _l = graph_lock();
    // what a run killed before its cleanup leaves: a session file of a
    // process that is gone
    let id = "zsweep1";
    let d = zenoh_dir(id);
    std::fs::create_dir_all(&d).unwrap();
    std::fs::write(d.join("bridge-b-999999-0.locators"), "tcp/127.0.0.1:1\n").unwrap();
    let out = run(&["clean"]);
    assert!(out.status.success());
    assert!(!d.exists(), "rendezvous of a dead run kept");
    assert!(String::from_utf8_lossy(&out.stdout).contains(id));
}

/// Two network namespaces' worth of hosts on this machine: host a stays
/// in the launcher's namespace, host b gets its own, joined to it by a
/// veth pair with a /30 between them. Removed on drop (deleting the
/// namespace deletes the pair).
struct VethPair {
    ns: String,
    /// The pair's end in the launcher's namespace (where a capture sees
    /// everything that crosses).
    a_if: String,
    a_ip: String,
    b_ip: String,
}

fn ip(args: &[&str]) -> Result<(), String> {
    let out = std::process::Command::new("ip")
        .args(args)
        .output()
        .map_err(|e| format!("ip {}: {e}", args.join(" ")))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "ip {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

impl VethPair {
    fn new() -> Result<Self, String> {
        let id = std::process::id();
        let ns = format!("lgnt{id}b");
        let (va, vb) = (format!("lg{id}a"), format!("lg{id}b"));
        let x = id % 250 + 1;
        let (a_ip, b_ip) = (format!("10.231.{x}.1"), format!("10.231.{x}.2"));
        ip(&["netns", "add", &ns])?;
        let pair = VethPair {
            ns,
            a_if: va.clone(),
            a_ip,
            b_ip,
        };
        let ns = pair.ns.as_str();
        ip(&["link", "add", &va, "type", "veth", "peer", "name", &vb])?;
        ip(&["link", "set", &vb, "netns", ns])?;
        ip(&["addr", "add", &format!("{}/30", pair.a_ip), "dev", &va])?;
        ip(&["link", "set", &va, "up"])?;
        ip(&[
            "-n",
            ns,
            "addr",
            "add",
            &format!("{}/30", pair.b_ip),
            "dev",
            &vb,
        ])?;
        ip(&["-n", ns, "link", "set", &vb, "up"])?;
        ip(&["-n", ns, "link", "set", "lo", "up"])?;
        Ok(pair)
    }
}

impl Drop for VethPair {
    fn drop(&mut self) {
        let _ = ip(&["netns", "del", &self.ns]);
    }
}

impl VethPair {
    /// A pair, or None (and why, said) where namespaces cannot be made:
    /// CI runs as root, where they work; the loopback tests cover the rest.
    fn or_skip() -> Option<VethPair> {
        VethPair::new()
            .map_err(|e| eprintln!("skipped: cannot make network namespaces here ({e})"))
            .ok()
    }

    /// The two-host manipulator with host a on a's side of the link and
    /// host b in the namespace, its bridge on port `b_port`.
    fn graph(&self, b_port: u16) -> String {
        two_host_graph(
            Some(&self.a_endpoint()),
            &format!(
                "endpoint = \"tcp/{}:{b_port}\"\nnetns = \"{}\"",
                self.b_ip, self.ns
            ),
        )
    }

    /// An endpoint on a's side of the link with a port free now.
    fn a_endpoint(&self) -> String {
        let port = std::net::TcpListener::bind((self.a_ip.as_str(), 0))
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        format!("tcp/{}:{port}", self.a_ip)
    }
}

/// Every frame that crosses one network interface while it runs (an
/// AF_PACKET socket: root only, as the namespaces are), for the tests
/// that say what a stranger on the path would read.
struct Capture {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<Vec<u8>>>,
}

impl Capture {
    fn start(ifname: &str) -> Capture {
        let name = std::ffi::CString::new(ifname).unwrap();
        // SAFETY: plain socket calls on values made here.
        let fd = unsafe {
            let idx = libc::if_nametoindex(name.as_ptr());
            assert!(idx > 0, "no interface {ifname}");
            let proto = (libc::ETH_P_ALL as u16).to_be();
            let fd = libc::socket(libc::AF_PACKET, libc::SOCK_RAW, proto as i32);
            assert!(
                fd >= 0,
                "AF_PACKET socket: {}",
                std::io::Error::last_os_error()
            );
            let mut sll: libc::sockaddr_ll = std::mem::zeroed();
            sll.sll_family = libc::AF_PACKET as u16;
            sll.sll_protocol = proto;
            sll.sll_ifindex = idx as i32;
            let r = libc::bind(
                fd,
                &sll as *const libc::sockaddr_ll as *const libc::sockaddr,
                std::mem::size_of::<libc::sockaddr_ll>() as u32,
            );
            assert_eq!(r, 0, "bind: {}", std::io::Error::last_os_error());
            let tv = libc::timeval {
                tv_sec: 0,
                tv_usec: 100_000,
            };
            libc::setsockopt(
                fd,
                libc::SOL_SOCKET,
                libc::SO_RCVTIMEO,
                &tv as *const libc::timeval as *const libc::c_void,
                std::mem::size_of::<libc::timeval>() as u32,
            );
            fd
        };
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let halt = stop.clone();
        let thread = std::thread::spawn(move || {
            let mut out = Vec::new();
            let mut buf = vec![0u8; 65536];
            while !halt.load(std::sync::atomic::Ordering::Relaxed) {
                // SAFETY: reading into our own buffer.
                let n = unsafe { libc::recv(fd, buf.as_mut_ptr().cast(), buf.len(), 0) };
                if n > 0 {
                    out.extend_from_slice(&buf[..n as usize]);
                }
            }
            // SAFETY: our socket.
            unsafe { libc::close(fd) };
            out
        });
        Capture {
            stop,
            thread: Some(thread),
        }
    }

    /// Stop; every byte seen.
    fn finish(mut self) -> Vec<u8> {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        self.thread.take().unwrap().join().unwrap()
    }
}

fn holds(haystack: &[u8], needle: &[u8]) -> bool {
    haystack.windows(needle.len()).any(|w| w == needle)
}

/// A scratch run directory `name` and, next to it, a graph file of `src`.
fn graph_file(name: &str, src: &str) -> (Scratch, std::path::PathBuf) {
    let dir = scratch(name);
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.with_extension("toml");
    std::fs::write(&file, src).unwrap();
    (dir, file)
}

/// `lagnet <args>` in the background, its output piped (see `finish`).
fn spawn_lagnet(args: &[&str]) -> std::process::Child {
    let mut c = lagnet();
    c.args(args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped());
    c.spawn().expect("spawn lagnet")
}

/// The two-host manipulator's text with host b's table given by `b` (its
/// lines after `[hosts.b]`) and host a's endpoint replaced if given.
fn two_host_graph(a_endpoint: Option<&str>, b: &str) -> String {
    let src = std::fs::read_to_string(graph("mrrc_manipulator_two_hosts.toml")).unwrap();
    let mut src = src.replacen(
        "[hosts.b]\nendpoint = \"tcp/127.0.0.1:0\"",
        &format!("[hosts.b]\n{b}"),
        1,
    );
    assert!(src.contains(b), "host b not rewritten");
    if let Some(a) = a_endpoint {
        src = src.replacen(
            "[hosts.a]\nhome = true\nendpoint = \"tcp/127.0.0.1:0\"",
            &format!("[hosts.a]\nhome = true\nendpoint = \"{a}\""),
            1,
        );
        assert!(src.contains(a), "host a not rewritten");
    }
    src
}

#[test]
fn hosts_in_two_network_namespaces_joined_by_a_veth_pair() {
    let _l = graph_lock();
    let Some(pair) = VethPair::or_skip() else {
        return;
    };
    // a free port on a's side of the link; b's namespace is new and empty
    let (dir, file) = graph_file("two-hosts-netns", &pair.graph(17447));
    let cap = Capture::start(&pair.a_if);
    let tried = run_ok_unless_stalled(
        file.to_str().unwrap(),
        &dir,
        &["--duration", "30", "--speed", "5", "--force"],
        10,
    );
    let s = &tried.summary;
    // over plain TCP a stranger on the link reads the run's keys (the
    // control of the TLS test's capture, which must read nothing)
    let seen = cap.finish();
    let key = format!("lagnet/{}/", run_id_of(&s));
    assert!(
        holds(&seen, key.as_bytes()),
        "{} bytes captured, {key} not among them",
        seen.len()
    );
    assert_bridges_agree(&dir, &s, 0.0);
    let (a, b) = (bridge_stats(&dir, "a"), bridge_stats(&dir, "b"));
    // each bridge in its own namespace, on its side of the link
    assert_ne!(a["netns"], b["netns"], "{a} {b}");
    assert!(
        b["locators"][0].as_str().unwrap().contains(&pair.b_ip),
        "{b}"
    );
    assert_clean(&run_id_of(&s));
    // the same as one host in sim
    match tried.stalled {
        None => assert_plant_follows_sim(&dir, "two-hosts-netns-sim", 30.0),
        Some(why) => eprintln!("not compared with one host: the host stalled every try ({why})"),
    }
    drop(pair);
    let _ = std::fs::remove_file(&file);
}

#[test]
fn direct_crossing_across_a_veth_pair_matches_one_host() {
    // crossing = "direct": the plant puts its state on zenoh itself and
    // a's channel reads it from zenoh itself (the controller's wave and b's
    // channel likewise), each over its own session across the link: no
    // bridge carries them, and the results are one host's
    let _l = graph_lock();
    let Some(pair) = VethPair::or_skip() else {
        return;
    };
    let src = pair.graph(17457).replacen(
        "[hosts.a]",
        "[hosts]\ncrossing = \"direct\"\n\n[hosts.a]",
        1,
    );
    let (dir, file) = graph_file("two-hosts-direct", &src);
    let tried = run_ok_unless_stalled(
        file.to_str().unwrap(),
        &dir,
        &["--duration", "30", "--speed", "5", "--force"],
        10,
    );
    let s = &tried.summary;
    assert_bridges_agree_but(&dir, &s, 0.0, &["plant/state"]);
    let (a, b) = (bridge_stats(&dir, "a"), bridge_stats(&dir, "b"));
    let carried = |st: &serde_json::Value, dir: &str, k: &str| st[dir].get(k).is_some();
    assert!(!carried(&a, "exported", "controller/wave"), "{a}");
    assert!(!carried(&b, "exported", "plant/state"), "{b}");
    assert!(!carried(&b, "imported", "controller/wave"), "{b}");
    // the home bridge still brings the state in for the recorder
    assert!(carried(&a, "imported", "plant/state"), "{a}");
    let rec = &s["recording"]["topics"]["plant/state"];
    assert!(
        rec["recorded"].as_u64().unwrap() > 0 && rec["recorded"] == rec["published"],
        "{rec}"
    );
    let stats = |n: &str| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(dir.join(format!("{n}.stats.json"))).unwrap())
            .unwrap()
    };
    assert_eq!(
        stats("plant")["crossing_puts"],
        serde_json::json!(["plant/state"])
    );
    assert_eq!(
        stats("net")["crossing_reads"],
        serde_json::json!(["plant/state"])
    );
    assert_eq!(
        stats("controller")["crossing_puts"],
        serde_json::json!(["controller/wave"])
    );
    assert_eq!(
        stats("net_b")["crossing_reads"],
        serde_json::json!(["controller/wave"])
    );
    // every sample crossed: what the plant sent, a's channel received
    let net = stats("net");
    let got = net["inputs"]
        .as_object()
        .unwrap()
        .values()
        .map(|i| i["received"].as_u64().unwrap_or(0))
        .sum::<u64>();
    let sent = stats("plant")["outputs"]["state"][1].as_u64().unwrap();
    assert_eq!(got, sent, "{net}");
    assert_clean(&run_id_of(&s));
    match tried.stalled {
        None => assert_plant_follows_sim(&dir, "two-hosts-direct-sim", 30.0),
        Some(why) => eprintln!("not compared with one host: the host stalled every try ({why})"),
    }
    drop(pair);
    let _ = std::fs::remove_file(&file);
}

/// A free TCP port on loopback (free when asked).
fn free_port() -> u16 {
    std::net::TcpListener::bind(("127.0.0.1", 0))
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// `lagnet agent --listen` started on its own, as on another machine:
/// its clock `offset_ns` ahead of this one's (`LAGNET_CLOCK_OFFSET_NS`
/// reaches it and every process it starts), its own work directory, a
/// secret shared with the launcher. Stopped (SIGTERM) and its directories
/// removed on drop.
struct Agent {
    child: std::process::Child,
    /// Where it listens: ip and port.
    ip: String,
    port: u16,
    secret: std::path::PathBuf,
    work: std::path::PathBuf,
    log: std::path::PathBuf,
    /// Over TLS: the launcher's identity directory (the agent has its
    /// own); the graph's endpoints and agent are then tls/.
    launcher_tls: Option<std::path::PathBuf>,
    /// Its directory (secret, work directory, log), removed after it.
    _base: Scratch,
}

impl Agent {
    fn start(name: &str, offset_ns: u64) -> Agent {
        Agent::start_in(name, offset_ns, None)
    }

    /// In network namespace `ns` (with its address), as a machine of its
    /// own on the namespace's link.
    fn start_in(name: &str, offset_ns: u64, ns: Option<(&str, &str)>) -> Agent {
        Agent::start_with(name, offset_ns, ns, None)
    }

    /// Over TLS: `tls` the agent's identity and the launcher's (a lab's
    /// machines, `lagnet certs`); no shared secret.
    fn start_with(
        name: &str,
        offset_ns: u64,
        ns: Option<(&str, &str)>,
        tls: Option<(&std::path::Path, &std::path::Path)>,
    ) -> Agent {
        use std::os::unix::fs::PermissionsExt;
        let base = scratch(name);
        std::fs::create_dir_all(&base).unwrap();
        let secret = base.join("agent-secret");
        std::fs::write(
            &secret,
            format!("lagnet-test-secret-{}\n", std::process::id()),
        )
        .unwrap();
        std::fs::set_permissions(&secret, std::fs::Permissions::from_mode(0o600)).unwrap();
        let work = base.join("work");
        let log = base.join("agent.log");
        let port = free_port();
        let ip = ns.map_or("127.0.0.1".to_string(), |n| n.1.to_string());
        let mut cmd = match ns {
            None => lagnet(),
            Some((ns, _)) => {
                let mut c = std::process::Command::new("ip");
                c.args(["netns", "exec", ns]).arg(lagnet().get_program());
                c
            }
        };
        let mut args: Vec<String> = vec!["agent".into(), "--listen".into()];
        match tls {
            None => {
                args.push(format!("tcp/{ip}:{port}"));
                args.extend(["--secret-file".into(), secret.display().to_string()]);
                if ip != "127.0.0.1" {
                    // another machine's address in the clear: said so
                    args.push("--insecure".into());
                }
            }
            Some((agent, _)) => {
                args.push(format!("tls/{ip}:{port}"));
                args.extend(["--tls-dir".into(), agent.display().to_string()]);
            }
        }
        args.extend(["--work-dir".into(), work.display().to_string()]);
        let child = cmd
            .args(&args)
            .env(lagnet_transport::CLOCK_OFFSET_ENV, offset_ns.to_string())
            .stdout(std::process::Stdio::null())
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .expect("spawn lagnet agent");
        wait_for("the agent to listen", Duration::from_secs(10), || {
            std::fs::read_to_string(&log)
                .unwrap_or_default()
                .contains("listening on")
                .then_some(())
        });
        Agent {
            child,
            ip,
            port,
            secret,
            work,
            log,
            launcher_tls: tls.map(|t| t.1.to_path_buf()),
            _base: base,
        }
    }

    /// The launcher's arguments for this agent: its secret, or over TLS
    /// the launcher's identity.
    fn credentials(&self) -> Vec<String> {
        match &self.launcher_tls {
            None => vec!["--agent-secret".into(), self.secret.display().to_string()],
            Some(d) => vec!["--tls-dir".into(), d.display().to_string()],
        }
    }

    /// The two-host manipulator with host b served by this agent (host
    /// a's endpoint, if given, replaces the loopback one).
    fn graph(&self, dir: &std::path::Path) -> std::path::PathBuf {
        self.graph_with(dir, None)
    }

    fn graph_with(&self, dir: &std::path::Path, a_endpoint: Option<&str>) -> std::path::PathBuf {
        let b_port = if self.ip == "127.0.0.1" {
            free_port()
        } else {
            17449
        };
        // encrypted: the hosts' zenoh over QUIC, the agent's link TLS
        let (t, ta) = if self.launcher_tls.is_some() {
            ("quic", "tls")
        } else {
            ("tcp", "tcp")
        };
        let a_endpoint = a_endpoint.map(|e| e.replacen("tcp/", &format!("{t}/"), 1));
        let mut src = two_host_graph(
            a_endpoint.as_deref(),
            &format!(
                "endpoint = \"{t}/{}:{b_port}\"\nagent = \"{ta}/{}:{}\"",
                self.ip, self.ip, self.port
            ),
        );
        if t == "quic" && a_endpoint.is_none() {
            src = src.replacen(
                "endpoint = \"tcp/127.0.0.1:0\"",
                "endpoint = \"quic/127.0.0.1:0\"",
                1,
            );
        }
        if t == "tcp" && self.ip != "127.0.0.1" {
            // another machine's address in the clear: said so
            src = src.replacen("[hosts.a]", "[hosts]\ninsecure = true\n\n[hosts.a]", 1);
        }
        let file = dir.with_extension("toml");
        std::fs::write(&file, src).unwrap();
        file
    }

    /// `lagnet run` of `file` into `dir` with this agent's secret (and
    /// `extra`): it must succeed with status ok; its summary.
    fn run_ok(
        &self,
        file: &std::path::Path,
        dir: &std::path::Path,
        extra: &[&str],
    ) -> serde_json::Value {
        let cred = self.credentials();
        let mut args = vec!["--force"];
        args.extend(cred.iter().map(String::as_str));
        args.extend_from_slice(extra);
        run_ok(file.to_str().unwrap(), dir, &args)
    }

    /// `lagnet run` of `file` as run `run_id` in the background (with
    /// `extra`), and the directory where b's processes write, once they
    /// do (the run is past its start).
    fn spawn_run(
        &self,
        file: &std::path::Path,
        dir: &std::path::Path,
        run_id: &str,
        extra: &[&str],
    ) -> (std::process::Child, std::path::PathBuf) {
        let mut args = vec![
            "run",
            file.to_str().unwrap(),
            "--quiet",
            "--run-id",
            run_id,
            "--out",
            dir.to_str().unwrap(),
            "--force",
        ];
        let cred = self.credentials();
        args.extend(cred.iter().map(String::as_str));
        args.extend_from_slice(extra);
        let child = spawn_lagnet(&args);
        let b_dir = self.work.join(format!("{run_id}+b"));
        // (the plant's log, during the run: it becomes the CSV at its end)
        wait_for("the run to start", Duration::from_secs(30), || {
            b_dir.join("plant.state.frames").exists().then_some(())
        });
        (child, b_dir)
    }

    fn alive(&mut self) -> bool {
        self.child.try_wait().unwrap().is_none()
    }
}

impl Drop for Agent {
    fn drop(&mut self) {
        // SAFETY: signalling the agent this test started.
        unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
        let _ = self.child.wait();
        eprintln!(
            "--- agent log\n{}",
            std::fs::read_to_string(&self.log).unwrap_or_default()
        );
    }
}

#[test]
fn an_agent_on_another_machine_with_its_own_clock_runs_host_b() {
    let _l = graph_lock();
    // b's clock 7 s ahead: without the epoch translated by the measured
    // offset, b's processes would start 7 s (70 simulated s) out of step
    let offset_ns = 7_000_000_000u64;
    let mut agent = Agent::start("agent-remote", offset_ns);
    let dir = scratch("agent-remote-run");
    let file = agent.graph(&dir);
    let s = agent.run_ok(&file, &dir, &["--duration", "30"]);
    assert_bridges_agree(&dir, &s, offset_ns as f64 * 1e-3);
    let b = s["timing"]["hosts"]
        .as_array()
        .unwrap()
        .iter()
        .find(|h| h["host"] == "b")
        .unwrap()
        .clone();
    assert_eq!(b["agent"]["end"], "done", "{b}");
    assert!(
        b["agent"]["started_by"]
            .as_str()
            .unwrap()
            .contains("itself"),
        "{b}"
    );
    // what b's processes wrote came back into the launcher's directory,
    // and the agent's copy is gone
    for f in [
        "plant.log",
        "plant.stats.json",
        "plant.state.csv",
        "net_b.stats.json",
        "bridge-b.stats.json",
    ] {
        assert!(dir.join(f).exists(), "{f} not brought back");
    }
    let left: Vec<_> = std::fs::read_dir(&agent.work).unwrap().flatten().collect();
    assert!(left.is_empty(), "the agent kept {left:?}");
    let run_id = run_id_of(&s);
    assert_clean(&run_id);
    assert_plant_follows_sim(&dir, "agent-remote-sim", 30.0);

    // a launcher without the secret is refused before anything starts;
    // the agent goes on serving
    let wrong = dir.with_extension("wrong-secret");
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::write(&wrong, "not-the-agents-secret-at-all").unwrap();
        std::fs::set_permissions(&wrong, std::fs::Permissions::from_mode(0o600)).unwrap();
    }
    let dir2 = scratch("agent-remote-refused");
    let out = run(&[
        "run",
        file.to_str().unwrap(),
        "--out",
        dir2.to_str().unwrap(),
        "--duration",
        "5",
        "--force",
        "--agent-secret",
        wrong.to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(1));
    let s2 = summary(&dir2);
    let status = s2["status"].as_str().unwrap();
    assert!(
        status.contains("host b") && status.contains("wrong secret"),
        "{status}"
    );
    assert_clean(&run_id_of(&s2));
    assert!(agent.alive(), "the agent stopped after refusing a launcher");
    let _ = std::fs::remove_file(&wrong);
    let _ = std::fs::remove_file(&file);
}

#[test]
fn a_lost_agent_stops_the_graph_and_leaves_nothing_behind() {
    let _l = graph_lock();
    let mut agent = Agent::start("agent-lost", 0);
    let dir = scratch("agent-lost-run");
    let file = agent.graph(&dir);
    let run_id = "agentlost1";
    // past the start: b's plant writes rows in the agent's directory
    let (child, b_dir) = agent.spawn_run(&file, &dir, run_id, &[]);
    // a second launcher meanwhile is told the agent is busy, at once
    let dir2 = scratch("agent-busy-run");
    let t = std::time::Instant::now();
    let out = run(&[
        "run",
        file.to_str().unwrap(),
        "--out",
        dir2.to_str().unwrap(),
        "--force",
        "--agent-secret",
        agent.secret.to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(1));
    assert!(t.elapsed() < Duration::from_secs(20), "{:?}", t.elapsed());
    let busy = summary(&dir2);
    assert!(
        busy["status"].as_str().unwrap().contains("busy"),
        "{}",
        busy["status"]
    );
    assert_clean(&run_id_of(&busy));
    std::thread::sleep(Duration::from_millis(500));
    // SAFETY: killing the agent this test started.
    unsafe { libc::kill(agent.child.id() as i32, libc::SIGKILL) };
    let (code, err) = finish(child);
    assert_eq!(code, 1, "{err}");
    assert!(!agent.alive());
    let s = summary(&dir);
    let status = s["status"].as_str().unwrap();
    assert!(
        status.contains("host b") && status.contains("lost"),
        "{status}"
    );
    // b's processes died with their agent (their parent-death signal);
    // the shared memory of both hosts' domains is gone
    assert_clean(run_id);
    assert!(!zenoh_dir(run_id).exists(), "zenoh rendezvous left");
    // what b's processes wrote stays where they wrote it, for a look
    assert!(b_dir.join("plant.log").exists());
}

#[test]
fn killing_a_hosts_whole_namespace_stops_the_graph() {
    let _l = graph_lock();
    let Some(pair) = VethPair::or_skip() else {
        return;
    };
    let (dir, file) = graph_file("netns-kill", &pair.graph(17448));
    let run_id = "nskill1";
    let child = spawn_lagnet(&[
        "run",
        file.to_str().unwrap(),
        "--quiet",
        "--run-id",
        run_id,
        "--out",
        dir.to_str().unwrap(),
        "--force",
    ]);
    wait_running(&dir);
    // every process in b's namespace: its agent, its nodes, its bridge
    let pids = String::from_utf8(
        std::process::Command::new("ip")
            .args(["netns", "pids", &pair.ns])
            .output()
            .unwrap()
            .stdout,
    )
    .unwrap();
    let pids: Vec<i32> = pids
        .split_whitespace()
        .filter_map(|p| p.parse().ok())
        .collect();
    assert!(pids.len() >= 4, "agent, plant, net_b, bridge-b: {pids:?}");
    for p in &pids {
        // SAFETY: processes of this test's run, in its own namespace.
        unsafe { libc::kill(*p, libc::SIGKILL) };
    }
    let (code, err) = finish(child);
    assert_eq!(code, 1, "{err}");
    let s = summary(&dir);
    let status = s["status"].as_str().unwrap();
    // the agent's end or one of its processes' is seen first
    assert!(
        ["host b", "plant", "net_b", "bridge-b"]
            .iter()
            .any(|n| status.contains(n)),
        "{status}"
    );
    assert_clean(run_id);
    assert!(!zenoh_dir(run_id).exists(), "zenoh rendezvous left");
    drop(pair);
    let _ = std::fs::remove_file(&file);
}

#[test]
fn a_node_restarted_on_a_remote_host_joins_the_run_on_that_hosts_clock() {
    let _l = graph_lock();
    // the agent's clock 3 s ahead: a restarted plant must be told the
    // run's epoch on it too
    let agent = Agent::start("agent-restart", 3_000_000_000);
    let dir = scratch("agent-restart-run");
    let file = agent.graph(&dir);
    let run_id = "agentrestart1";
    let (child, _) = agent.spawn_run(
        &file,
        &dir,
        run_id,
        &[
            "--duration",
            "60",
            "--set",
            "plant.on_exit=restart",
            "--set",
            "plant.restart={ max = 1, backoff = 0.2 }",
        ],
    );
    std::thread::sleep(Duration::from_millis(800));
    let first = pids_with(&["--run", run_id, "--node plant"]);
    assert_eq!(first.len(), 1);
    // SAFETY: a process of this test's run.
    unsafe { libc::kill(first[0] as i32, libc::SIGKILL) };
    let (code, err) = finish(child);
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("started again (restart 1 of 1)"), "{err}");
    let s = summary(&dir);
    assert_eq!(s["status"], "ok");
    let plant = s["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|n| n["name"] == "plant")
        .unwrap()
        .clone();
    assert_eq!(plant["restarts"], 1, "{plant}");
    assert_eq!(plant["exit_reason"], "duration", "ran to the end: {plant}");
    // the restarted plant's rows continue on the run's time line: from
    // before the kill to the end, none from a clock 3 s (30 simulated s)
    // off
    let (_, rows) = csv(&dir.join("plant.state.csv"));
    let t: Vec<f64> = rows.iter().map(|r| r[0]).collect();
    assert!(
        t.first().unwrap() < &5.0 && t.last().unwrap() > &59.0,
        "{:?}",
        (t.first(), t.last())
    );
    assert!(
        t.windows(2).all(|w| w[1] > w[0]),
        "rows out of order: not one time line"
    );
    let gap = t.windows(2).map(|w| w[1] - w[0]).fold(0.0, f64::max);
    assert!(gap > 0.1 && gap < 20.0, "the restart's downtime: {gap} s");
    assert!(std::fs::read_to_string(dir.join("plant.log"))
        .unwrap()
        .contains("restart 1 of this process"));
    assert_clean(run_id);
}

/// `lagnet run` of `file` with the identity `tls_dir`, which an agent
/// must refuse before anything starts: exit 1, no process started,
/// nothing left; the run's status.
fn refused_run(file: &std::path::Path, name: &str, tls_dir: &std::path::Path) -> String {
    let dir = scratch(name);
    let out = run(&[
        "run",
        file.to_str().unwrap(),
        "--out",
        dir.to_str().unwrap(),
        "--duration",
        "5",
        "--force",
        "--tls-dir",
        tls_dir.to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(1));
    let s = summary(&dir);
    assert!(
        s["nodes"]
            .as_array()
            .unwrap()
            .iter()
            .all(|n| n["pid"].is_null() || n["pid"] == 0),
        "a process started: {}",
        s["nodes"]
    );
    assert_clean(&run_id_of(&s));
    s["status"].as_str().unwrap().to_string()
}

/// A lab made with `lagnet certs` in `base`: its CA in `base/ca`, and per
/// machine (name, addresses) an identity directory `base/<name>`.
fn lab(base: &std::path::Path, machines: &[(&str, &[&str])]) -> Vec<std::path::PathBuf> {
    let ca = base.join("ca");
    if !ca.join("ca.pem").exists() {
        let out = run(&["certs", "ca", "--dir", ca.to_str().unwrap(), "--days", "2"]);
        assert!(out.status.success());
    }
    machines
        .iter()
        .map(|(name, ips)| {
            let dir = base.join(name);
            let mut args = vec!["certs", "host", name, "--ca", ca.to_str().unwrap()];
            for ip in *ips {
                args.extend(["--ip", ip]);
            }
            args.extend(["--days", "1", "--out", dir.to_str().unwrap()]);
            let out = run(&args);
            assert!(out.status.success());
            dir
        })
        .collect()
}

#[test]
fn an_agent_in_its_own_network_namespace_is_reached_over_tls() {
    let _l = graph_lock();
    let Some(pair) = VethPair::or_skip() else {
        return;
    };
    // b is a machine of its own: its agent started there (not by the
    // launcher), listening on b's side of the link only; every link
    // across it is TLS with the lab's certificates, and a stranger on the
    // link reads nothing of the run
    let base = scratch("lab-netns");
    let _ = std::fs::remove_dir_all(&base);
    let ids = lab(&base, &[("robot", &[&pair.b_ip]), ("desk", &[&pair.a_ip])]);
    let mut agent = Agent::start_with(
        "agent-netns",
        0,
        Some((&pair.ns, &pair.b_ip)),
        Some((&ids[0], &ids[1])),
    );
    let dir = scratch("agent-netns-run");
    let file = agent.graph_with(&dir, Some(&pair.a_endpoint()));
    let src = std::fs::read_to_string(&file).unwrap();
    assert!(
        src.contains("agent = \"tls/") && !src.contains("endpoint = \"tcp/"),
        "{src}"
    );
    // a launcher of another lab across the link: refused at the
    // handshake, nothing started, the certificate named
    let strangers = lab(&base.join("other"), &[("stranger", &[&pair.a_ip])]);
    let status = refused_run(&file, "agent-netns-stranger", &strangers[0]);
    assert!(
        status.contains(&format!("the agent at tls/{}", pair.b_ip))
            && status.contains("shows a certificate that the lab CA did not sign"),
        "{status}"
    );
    // (run again if the machine stalled, as run_ok_unless_stalled does:
    // the run must follow sim below)
    let stalled = Stalled::late_or_missed(10, 0.01);
    let mut attempt = 0;
    let (run_id, peers, seen) = loop {
        attempt += 1;
        let cap = Capture::start(&pair.a_if);
        let run_id = format!("tlsnetns{}-{attempt}", std::process::id());
        let (child, _) = agent.spawn_run(
            &file,
            &dir,
            &run_id,
            &["--duration", "20", "--speed", "5", "--no-record"],
        );
        // the run's zenoh secret, while it exists (removed at the end)
        let peers = std::fs::read_to_string(dir.join("zenoh-peers")).unwrap();
        let (code, err) = finish(child);
        assert_eq!(code, 0, "{err}");
        let seen = cap.finish();
        let s = summary(&dir);
        if attempt == 3 || stalled.why(&s).is_none() {
            break (run_id, peers, seen);
        }
        let waited = wait_for_a_quiet_host(std::time::Duration::from_secs(30));
        eprintln!(
            "the host stalled: running again, after {:.1} s waiting for a quiet host",
            waited.as_secs_f64()
        );
    };
    let s = summary(&dir);
    assert_eq!(s["status"], "ok", "{}", s["status"]);
    assert_eq!(s["links"]["transport"], "quic", "{}", s["links"]);
    assert_eq!(s["links"]["warning"], serde_json::Value::Null);
    assert_bridges_agree(&dir, &s, 0.0);
    let (a, b) = (bridge_stats(&dir, "a"), bridge_stats(&dir, "b"));
    assert_ne!(
        a["netns"], b["netns"],
        "b's bridge ran in the agent's namespace"
    );
    assert!(
        b["locators"][0]
            .as_str()
            .unwrap()
            .starts_with(&format!("quic/{}", pair.b_ip)),
        "{b}"
    );
    assert!(dir.join("plant.state.csv").exists(), "b's files came back");
    // what crossed the link: plenty, and none of it readable
    assert!(seen.len() > 200_000, "{} bytes captured", seen.len());
    let password = peers
        .lines()
        .find_map(|l| l.split_once(':').map(|(_, p)| p.trim().to_string()))
        .expect("the run's zenoh password");
    assert!(password.len() >= 16, "{peers}");
    for (what, needle) in [
        ("the run id", run_id.as_bytes().to_vec()),
        ("a key", format!("lagnet/{run_id}/").into_bytes()),
        ("the zenoh password", password.as_bytes().to_vec()),
        ("the graph's name", b"mrrc_manipulator".to_vec()),
    ] {
        assert!(!holds(&seen, &needle), "{what} crossed the link in clear");
    }
    assert_clean(&run_id);
    // the same as one host in sim
    match stalled.by_the_host(&s) {
        None => assert_plant_follows_sim(&dir, "agent-netns-tls-sim", 20.0),
        Some(why) => eprintln!("not compared with one host: the host stalled every try ({why})"),
    }
    assert!(agent.alive());
    drop(agent);
    drop(pair);
    let _ = std::fs::remove_file(&file);
    let _ = std::fs::remove_dir_all(&base);
}

/// Over TLS on one machine's loopback (no namespace needed): a run with
/// the lab's certificates; a launcher of another lab, with an expired
/// certificate or with none is refused before anything starts, the error
/// naming the certificate; an agent with an expired one does not start;
/// plain TCP on an address other machines reach is refused unless said.
#[test]
fn tls_links_take_the_labs_machines_and_name_what_they_refuse() {
    let _l = graph_lock();
    let base = scratch("lab-loopback");
    let _ = std::fs::remove_dir_all(&base);
    let ids = lab(
        &base,
        &[("robot", &["127.0.0.1"]), ("desk", &["127.0.0.1"])],
    );
    let other = lab(&base.join("other"), &[("stranger", &["127.0.0.1"])]);
    let old = base.join("old");
    let out = run(&[
        "certs",
        "host",
        "old",
        "--ca",
        base.join("ca").to_str().unwrap(),
        "--ip",
        "127.0.0.1",
        "--valid-from",
        "2020-01-01",
        "--valid-until",
        "2021-01-01",
        "--out",
        old.to_str().unwrap(),
    ]);
    assert!(out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("already expired"));
    let mut agent = Agent::start_with("agent-tls", 0, None, Some((&ids[0], &ids[1])));
    let dir = scratch("agent-tls-run");
    let file = agent.graph(&dir);
    // the lab's machines: a run as over TCP, while another client holds
    // a connection that never starts its handshake (served meanwhile:
    // the stalled one is only dropped at its 10 s timeout, after the run)
    let stall = std::net::TcpStream::connect(("127.0.0.1", agent.port)).unwrap();
    let stall_at = stall.local_addr().unwrap();
    let s = agent.run_ok(&file, &dir, &["--duration", "5", "--no-record"]);
    let log = std::fs::read_to_string(&agent.log).unwrap();
    assert!(
        !log.contains(&format!("launcher at {stall_at}: no TLS handshake")),
        "the run waited for the stalled handshake: {log}"
    );
    drop(stall);
    assert_eq!(s["links"]["transport"], "quic", "{}", s["links"]);
    assert_bridges_agree(&dir, &s, 0.0);
    assert_clean(&run_id_of(&s));
    // a launcher of another lab: the agent refuses its certificate
    let status = refused_run(&file, "agent-tls-stranger", &other[0]);
    // (the stranger trusts its own lab only: it refuses the agent's
    // certificate first, and the agent hears its certificate refused)
    assert!(
        status.contains("host b: the agent at tls/127.0.0.1")
            && status.contains("shows a certificate that the lab CA did not sign"),
        "{status}"
    );
    let log = std::fs::read_to_string(&agent.log).unwrap();
    assert!(
        log.contains("refused: launcher at 127.0.0.1")
            && log.contains("refused our certificate: it is not signed by the CA that side trusts"),
        "{log}"
    );
    // an expired certificate, or none: refused by the launcher itself
    for (id, why) in [
        (&old, "expired on 2021-01-01"),
        (&base.join("empty"), "no TLS identity"),
    ] {
        let out = run(&[
            "run",
            file.to_str().unwrap(),
            "--duration",
            "5",
            "--tls-dir",
            id.to_str().unwrap(),
        ]);
        assert_eq!(out.status.code(), Some(2));
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(why) && err.contains("--tls-dir"), "{err}");
    }
    assert!(agent.alive(), "the agent stopped after refusing a launcher");
    // an agent whose own certificate expired does not start
    let out = run(&[
        "agent",
        "--listen",
        &format!("tls/127.0.0.1:{}", free_port()),
        "--tls-dir",
        old.to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("host.pem") && err.contains("expired on 2021-01-01"),
        "{err}"
    );
    // plain TCP where other machines reach it: refused unless said
    let out = run(&[
        "agent",
        "--listen",
        "tcp/10.255.0.1:7600",
        "--secret-file",
        agent.secret.to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("plain TCP") && err.contains("--insecure"),
        "{err}"
    );
    drop(agent);
    let _ = std::fs::remove_file(&file);
    let _ = std::fs::remove_dir_all(&base);
}
