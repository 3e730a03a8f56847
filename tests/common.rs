//! Helpers for the integration tests: find the built binaries, serialize
//! graph runs (two cores: two graphs at once would starve each other's
//! loops), run the launcher, read what it wrote, and check that nothing of
//! a run is left behind.

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

/// target/<profile>/, where cargo put the binaries.
pub fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("target/<profile>/deps/..")
        .to_path_buf();
    for b in [
        "lagnet",
        "plant-node",
        "controller-node",
        "channel-node",
        "master-node",
    ] {
        assert!(
            dir.join(b).exists(),
            "{} is missing: build the workspace first (cargo build --release --workspace), then run the tests with the same profile",
            dir.join(b).display()
        );
    }
    dir
}

pub fn lagnet() -> Command {
    let mut c = Command::new(bin_dir().join("lagnet"));
    c.current_dir(workspace());
    c
}

pub fn workspace() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("workspace root")
        .to_path_buf()
}

pub fn graph(name: &str) -> String {
    workspace()
        .join("launch/graphs")
        .join(name)
        .to_string_lossy()
        .to_string()
}

/// Holds an exclusive lock so that only one test at a time runs a graph of
/// processes, across every test binary of the workspace.
pub struct GraphLock {
    _fd: std::fs::File,
}

pub fn graph_lock() -> GraphLock {
    let p = bin_dir().join("lagnet-graph-tests.lock");
    let f = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&p)
        .expect("lock file");
    use std::os::fd::AsRawFd;
    // SAFETY: flock on a descriptor we own; released when the file closes.
    let r = unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX) };
    assert_eq!(r, 0, "flock {}", p.display());
    GraphLock { _fd: f }
}

/// A fresh, empty directory for one run: removed when the test is done
/// with it, kept (and its path printed) when the test fails, for the
/// run's logs. (Before, every test run left its directories in /tmp: 842
/// of them, 12 GB, on the CI machine.)
pub fn scratch(name: &str) -> Scratch {
    let d = std::env::temp_dir().join(format!("lagnet-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    Scratch(d)
}

/// The directory [`scratch`] names, removed on drop unless the thread is
/// panicking (a failed assertion).
#[derive(Debug)]
pub struct Scratch(PathBuf);

impl std::ops::Deref for Scratch {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<Path> for Scratch {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        if std::thread::panicking() {
            if self.0.exists() {
                eprintln!("kept for the failure: {}", self.0.display());
            }
        } else {
            let _ = std::fs::remove_dir_all(&self.0);
            // a graph file written beside it (`<dir>.toml`)
            let _ = std::fs::remove_file(self.0.with_extension("toml"));
        }
    }
}

pub fn summary(dir: &Path) -> Value {
    let p = dir.join("summary.json");
    let text = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).expect("summary.json is JSON")
}

/// `lagnet run <graph> --out <dir> <extra>`: it must succeed with status
/// ok; its summary.
pub fn run_ok(graph: &str, dir: &Path, extra: &[&str]) -> Value {
    let mut args = vec!["run", graph, "--out", dir.to_str().unwrap()];
    args.extend_from_slice(extra);
    let out = run(&args);
    assert!(out.status.success(), "lagnet run failed");
    let s = summary(dir);
    assert_eq!(s["status"], "ok");
    s
}

/// Samples that reached their reader after the tick that should have used
/// them, over every route of a run's summary: the only way a run differs
/// from `sim`, and what a stalled host (a shared 2-core CI machine) makes
/// by the dozen at once.
pub fn late_samples(s: &Value) -> u64 {
    s["timing"]["routes"]
        .as_array()
        .map_or(0, |r| r.iter().filter_map(|x| x["late"].as_u64()).sum())
}

/// The largest share of its ticks any node started more than a period
/// late (`timing.nodes.<node>.overruns / ticks`): the verdict calls a run
/// degraded above 1 %.
pub fn missed_deadline_share(s: &Value) -> f64 {
    s["timing"]["nodes"].as_object().map_or(0.0, |nodes| {
        nodes
            .values()
            .filter_map(|n| {
                let ticks = n["ticks"].as_u64().filter(|&t| t > 0)?;
                Some(n["overruns"].as_u64().unwrap_or(0) as f64 / ticks as f64)
            })
            .fold(0.0, f64::max)
    })
}

/// The most periods of its reader by which a sample was applied late
/// (`timing.edges[].applied_late_max_s` times the reader's rate). One: the
/// reader used the previous sample for a period. More: a process was held
/// off the CPU for longer than the channel's sending lead and a period
/// besides (a stall of the shared host), and the reader held its input
/// that many periods; run-vs-`sim` tolerances widen by it.
pub fn late_periods(s: &Value) -> f64 {
    let t = &s["timing"];
    t["edges"].as_array().map_or(0.0, |edges| {
        edges
            .iter()
            .filter_map(|e| {
                let late = e["applied_late_max_s"].as_f64()?;
                let rate = t["nodes"][e["to"].as_str()?]["rate_hz"].as_f64()?;
                Some(late * rate)
            })
            .fold(0.0, f64::max)
    })
}

/// The factor a run-vs-`sim` tolerance argued for one late period is
/// widened by: the most periods a sample was applied late, at least one
/// (a held input L periods long; to first order the loop's answer is
/// linear in L).
pub fn lateness_factor(s: &Value) -> f64 {
    late_periods(s).max(1.0)
}

/// [`run_ok`], run again (`--force`, at most twice) while more than
/// `max_late` samples came late or a node missed more than 1 % of its
/// deadlines: such a run measured the host, not the law or its processes
/// (CI: 48 late waves moved the manipulator's q2(120 s) to 3.031; 181
/// late waves moved the teleoperator's force reflection error by 0.43 N; a
/// two-host run whose plant missed 9 % of its deadlines, with no sample
/// late, was 0.0126 rad from `sim` at p99; and twice in a row a two-host
/// run stalled, 1.3 % then 3.1 % of the controller's deadlines missed, the
/// second 0.0095 rad from `sim` at p99).
pub fn run_ok_unless_stalled(graph: &str, dir: &Path, extra: &[&str], max_late: u64) -> Tried {
    run_ok_unless_stalled_by(graph, dir, extra, max_late, 0.01)
}

/// The last try of [`run_ok_unless_stalled`]: its summary, and whether
/// the host stalled it as well as the tries before it.
#[derive(Debug)]
pub struct Tried {
    pub summary: Value,
    /// Why the run measured the host and not the law or its processes:
    /// it still stalled after the reruns, with more than [`STOLEN_S`] of
    /// its CPU time taken by the hypervisor (CI's emulation, 2026-12-25:
    /// 10-11 s of the CPUs' time in each of three 6 s runs). Such a run is
    /// checked for what holds whatever the timing (clean processes, rows
    /// as `sim`'s up to the first late sample), not for where it ends.
    /// None for a run that stalled with its CPUs left to it: that is
    /// judged in full, and fails where it went astray.
    pub stalled: Option<String>,
}

/// [`run_ok_unless_stalled`] with the share of missed deadlines that
/// counts as stalled (`max_missed`) chosen by the test.
pub fn run_ok_unless_stalled_by(
    graph: &str,
    dir: &Path,
    extra: &[&str],
    max_late: u64,
    max_missed: f64,
) -> Tried {
    let stalled = Stalled::late_or_missed(max_late, max_missed);
    let summary = run_ok_unless(graph, dir, extra, stalled);
    let stalled = stalled.by_the_host(&summary);
    if let Some(why) = &stalled {
        eprintln!(
            "the host stalled all three runs ({why}): judged for what holds whatever the timing"
        );
    }
    Tried { summary, stalled }
}

/// What makes a run one that measured the host rather than the law or
/// its processes, for [`run_ok_unless`]: more than `late` samples applied
/// after their tick, a sample held more than `held` periods of its reader
/// ([`late_periods`]), or a node that missed more than the share `missed`
/// of its deadlines.
#[derive(Debug, Clone, Copy)]
pub struct Stalled {
    pub late: u64,
    pub held: f64,
    pub missed: f64,
}

impl Stalled {
    /// More than `late` samples late, or a node that missed more than
    /// the share `missed` of its deadlines (however long a sample was held).
    pub fn late_or_missed(late: u64, missed: f64) -> Self {
        Stalled {
            late,
            held: f64::INFINITY,
            missed,
        }
    }

    /// Why the run of summary `s` is one that stalled (None: it is not).
    pub fn why(&self, s: &Value) -> Option<String> {
        let (n, periods, missed) = (late_samples(s), late_periods(s), missed_deadline_share(s));
        (n > self.late || periods > self.held || missed > self.missed).then(|| {
            format!(
                "{n} samples late for their tick, one held {periods:.1} periods, {:.1} % of a node's deadlines missed",
                missed * 100.0
            )
        })
    }

    /// [`Stalled::why`], for a run that also had more than [`STOLEN_S`]
    /// of its CPU time stolen (how much, said).
    pub fn by_the_host(&self, s: &Value) -> Option<String> {
        let stolen = stolen_s(s);
        self.why(s)
            .filter(|_| stolen > STOLEN_S)
            .map(|why| format!("{why}, {stolen:.2} s of CPU stolen"))
    }
}

/// [`run_ok`], run again (`--force`, at most twice) while the run
/// `stalled` (the host took the processes off the CPU); the last run's
/// summary.
pub fn run_ok_unless(graph: &str, dir: &Path, extra: &[&str], stalled: Stalled) -> Value {
    let mut again = extra.to_vec();
    if !again.contains(&"--force") {
        again.push("--force");
    }
    let mut s = run_ok(graph, dir, extra);
    for _ in 0..2 {
        let Some(why) = stalled.why(&s) else { break };
        let waited = wait_for_a_quiet_host(Duration::from_secs(30));
        eprintln!(
            "{why} (the host stalled); running again, after {:.1} s waiting for the hypervisor to leave this machine its CPUs",
            waited.as_secs_f64()
        );
        s = run_ok(graph, dir, &again);
    }
    s
}

/// Seconds of CPU the machine's hypervisor took during the run of summary
/// `s` (`timing.machine.steal_s`, both CPUs together; 0 where /proc/stat
/// has no steal column). On a quiet host a few milliseconds per run; CI
/// has had 0.44 s and 0.66 s in a 1.5 s run.
pub fn stolen_s(s: &Value) -> f64 {
    s["timing"]["machine"]["steal_s"].as_f64().unwrap_or(0.0)
}

/// Stolen time above which a run that came late is taken to have
/// measured the host: 20 ms, ten times the channel's sending lead
/// (`DELIVERY_LEAD_NS`), the longest the processes can be held off
/// their CPUs before a sample misses its tick.
pub const STOLEN_S: f64 = 0.02;

/// Wait, at most `most`, until the hypervisor has left this machine its
/// CPUs for a whole second (stolen time under 2 % of one CPU, /proc/stat);
/// how long it waited. Steal comes in spells (CI: 2.6 s, then 12.7 s of
/// a 10 s run's CPU time): a run made again at once would likely fall in
/// the same one.
pub fn wait_for_a_quiet_host(most: Duration) -> Duration {
    let start = Instant::now();
    let Some(mut before) = lagnet_launch::steal_s() else {
        return Duration::ZERO;
    };
    while start.elapsed() < most {
        std::thread::sleep(Duration::from_secs(1));
        let Some(now) = lagnet_launch::steal_s() else {
            break;
        };
        if now - before < 0.02 {
            break;
        }
        before = now;
    }
    start.elapsed()
}

/// The entry of node `name` in a summary's `nodes` (panics if absent).
pub fn summary_node(s: &Value, name: &str) -> Value {
    s["nodes"]
        .as_array()
        .and_then(|n| n.iter().find(|n| n["name"] == name))
        .cloned()
        .unwrap_or_else(|| panic!("no node {name} in the summary"))
}

pub fn vec_of(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap_or_else(|| panic!("not an array: {v}"))
        .iter()
        .map(|x| x.as_f64().expect("number"))
        .collect()
}

/// Run `lagnet <args>` to completion.
pub fn run(args: &[&str]) -> Output {
    let out = lagnet().args(args).output().expect("spawn lagnet");
    eprintln!(
        "--- lagnet {}\n{}{}",
        args.join(" "),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// After a run: no process of it alive, no file of it left.
pub fn assert_clean(run_id: &str) {
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        let alive = lagnet_transport::processes_of_run(run_id);
        if alive.is_empty() {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "processes of run {run_id} still alive: {alive:?}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let left = lagnet_transport::leftovers(run_id);
    assert!(left.is_empty(), "run {run_id} left files behind: {left:?}");
}

/// Pids of processes whose command line contains every one of `needles`.
pub fn pids_with(needles: &[&str]) -> Vec<u32> {
    let mut out = Vec::new();
    for e in std::fs::read_dir("/proc").into_iter().flatten().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let Ok(cmd) = std::fs::read(e.path().join("cmdline")) else {
            continue;
        };
        let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
        if needles.iter().all(|n| cmd.contains(n)) {
            out.push(pid);
        }
    }
    out
}

pub fn wait_for<T>(what: &str, timeout: Duration, mut f: impl FnMut() -> Option<T>) -> T {
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(x) = f() {
            return x;
        }
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Recorded CSV as (header, rows).
pub fn csv(path: &Path) -> (Vec<String>, Vec<Vec<f64>>) {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let s = lagnet::metrics::Series::parse_csv(&text).expect("csv");
    (s.columns().to_vec(), s.to_rows())
}

/// The run in `run_dir` applied what `sim` applies until its first late
/// sample (`timing.first_late_s` of its summary; the whole run when none
/// was late), so every series named in `files` holds, row for row before
/// then, the same numbers as `sim`'s in `sim_dir`: times, sequence
/// numbers, stamps, due times and bodies, equal as f64. Returns the
/// instant compared up to and the rows compared.
pub fn assert_same_as_sim_until_late(
    run_dir: &Path,
    sim_dir: &Path,
    files: &[&str],
) -> (f64, usize) {
    let until = summary(run_dir)["timing"]["first_late_s"]
        .as_f64()
        .unwrap_or(f64::INFINITY);
    let mut rows = 0;
    for f in files {
        let (hr, rr) = csv(&run_dir.join(f));
        let (hs, rs) = csv(&sim_dir.join(f));
        assert_eq!(hr, hs, "{f}: columns");
        let before = |r: &Vec<Vec<f64>>| r.iter().take_while(|x| x[0] < until).count();
        let n = before(&rr);
        assert_eq!(n, before(&rs), "{f}: rows before t = {until}");
        for (a, b) in rr[..n].iter().zip(&rs[..n]) {
            let same = a
                .iter()
                .zip(b)
                .all(|(x, y)| x == y || (x.is_nan() && y.is_nan()));
            assert!(same, "{f}: at t = {} the run differs from sim (first late sample due at {until})\n run {a:?}\n sim {b:?}", a[0]);
        }
        rows += n;
    }
    (until, rows)
}

/// The processes of a finished run: the four kinds of node, plus the
/// launcher's recorder, each exited cleanly.
pub fn assert_graph_processes(s: &Value) {
    assert_processes(
        s,
        &[
            "channel-node",
            "controller-node",
            "lagnet",
            "master-node",
            "plant-node",
        ],
    );
}

/// The processes of a finished run ran exactly these binaries (sorted),
/// and each exited cleanly.
pub fn assert_processes(s: &Value, want: &[&str]) {
    let mut binaries: Vec<&str> = s["nodes"]
        .as_array()
        .expect("nodes")
        .iter()
        .map(|n| n["binary"].as_str().unwrap())
        .collect();
    binaries.sort();
    binaries.dedup();
    assert_eq!(binaries, want);
    for n in s["nodes"].as_array().unwrap() {
        assert_eq!(n["exit_status"], "exit code 0", "{n}");
    }
}

/// `lagnet run` of the manipulator graph with a known run id, in the background.
pub fn spawn_run(run_id: &str, dir: &std::path::Path, extra: &[&str]) -> std::process::Child {
    let mut c = lagnet();
    c.args([
        "run",
        &graph("mrrc_manipulator.toml"),
        "--quiet",
        "--run-id",
        run_id,
        "--out",
        dir.to_str().unwrap(),
    ]);
    c.args(extra);
    c.stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped());
    c.spawn().expect("spawn lagnet run")
}

/// Wait until at least `n` processes of the run are alive.
pub fn wait_nodes(run_id: &str, n: usize) -> Vec<u32> {
    wait_for("all nodes started", Duration::from_secs(20), || {
        let p = lagnet_transport::processes_of_run(run_id);
        (p.len() >= n).then_some(p)
    })
}

/// Wait until the manipulator run writing into `dir` is past its start
/// (its plant has logged states: `plant.state.frames`, which becomes the
/// CSV when the plant ends): a node killed before that fails the
/// start-up, which is not what a mid-run kill tests, and a loaded machine
/// may start a run later than any fixed sleep allows.
pub fn wait_running(dir: &std::path::Path) {
    wait_for("the run to start", Duration::from_secs(30), || {
        dir.join("plant.state.frames").exists().then_some(())
    });
}

/// Wait for the launcher (60 s at most): exit code and stderr.
pub fn finish(child: std::process::Child) -> (i32, String) {
    let out = wait_for_output(child, Duration::from_secs(60));
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    eprintln!("{}{err}", String::from_utf8_lossy(&out.stdout));
    (out.status.code().unwrap_or(-1), err)
}

pub fn wait_for_output(mut child: std::process::Child, timeout: Duration) -> std::process::Output {
    let deadline = std::time::Instant::now() + timeout;
    while child.try_wait().expect("try_wait").is_none() {
        if std::time::Instant::now() > deadline {
            let _ = child.kill();
            panic!("lagnet did not exit within {timeout:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.wait_with_output().expect("output")
}

/// Where a command is: PATH, then the system's sbin directories (root's
/// daemons are there, and a test's PATH may not have them).
pub fn on_path(cmd: &str) -> Option<PathBuf> {
    let path = std::env::var_os("PATH").unwrap_or_default();
    std::env::split_paths(&path)
        .chain(["/usr/sbin", "/sbin", "/usr/local/sbin"].map(PathBuf::from))
        .map(|d| d.join(cmd))
        .find(|f| f.is_file())
}

#[cfg(test)]
mod judging_the_host {
    use super::*;
    use serde_json::json;

    /// A summary with `late` samples late on its one route, a node that
    /// missed `missed` of 100 ticks, and `stolen` s of CPU stolen.
    fn run(late: u64, missed: u64, stolen: f64) -> Value {
        json!({"timing": {
            "routes": [{"late": late}],
            "nodes": {"plant": {"ticks": 100, "overruns": missed}},
            "machine": {"steal_s": stolen},
        }})
    }

    #[test]
    fn only_a_stalled_run_with_its_cpu_stolen_is_the_hosts() {
        let st = Stalled::late_or_missed(10, 0.01);
        // stalled, and the hypervisor took the time: the host's
        let why = st.by_the_host(&run(50, 0, 0.5)).expect("the host's");
        assert!(
            why.contains("50 samples late") && why.contains("0.50 s of CPU stolen"),
            "{why}"
        );
        assert!(st.by_the_host(&run(0, 5, 0.5)).is_some());
        // stalled with the CPUs left to it: judged in full
        assert_eq!(st.by_the_host(&run(50, 5, STOLEN_S)), None);
        // on time, however much was stolen: judged in full
        assert_eq!(st.by_the_host(&run(10, 1, 3.0)), None);
        // a summary without a steal column stole nothing
        assert_eq!(
            st.by_the_host(&json!({"timing": {"routes": [{"late": 99}]}})),
            None
        );
    }
}
