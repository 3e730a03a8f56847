//! The node loop.

use crate::clock::Clock;
use crate::recorder::{PacketLog, PortLog};
use crate::signals::{install_signal_handlers, request_stop, stop_requested};
use clap::Parser;
use lagnet_graph::graph::{binary_of, Graph, NodeSpec};
use lagnet_graph::msg::{DecodeError, Envelope, Header};
use lagnet_graph::node::{build_logic, Emit, NodeLogic};
use lagnet_graph::stats::Percentiles;
use lagnet_graph::Registry;
use lagnet_transport::{
    monotonic_ns, Bus, DeadlineTimer, Doorbell, Limits, Publisher, Reactor, Subscriber, Transport,
    Wake,
};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Command line shared by every node binary.
#[derive(Parser, Debug, Clone)]
pub struct NodeArgs {
    /// Graph file: the launcher's resolved JSON, or a TOML launch file.
    #[arg(long)]
    pub graph: PathBuf,
    /// Which node of the graph this process is.
    #[arg(long)]
    pub node: String,
    /// Run id (isolates this run's topics and shared memory).
    #[arg(long)]
    pub run: String,
    /// Run directory for CSVs and statistics.
    #[arg(long, default_value = ".")]
    pub out: PathBuf,
    /// `--set node.param=value` overrides (TOML graphs only).
    #[arg(long = "set")]
    pub set: Vec<String>,
    /// Start at this CLOCK_MONOTONIC epoch (ns) instead of the stdin handshake.
    #[arg(long)]
    pub epoch_ns: Option<u64>,
    /// plant-node: the model this process must run (checked against the graph).
    #[arg(long)]
    pub model: Option<String>,
    /// controller-node: the law this process must run (checked against the graph).
    #[arg(long)]
    pub law: Option<String>,
    /// The launcher's restart count of this process (0: first start). A
    /// restarted node joins the running graph at the current time (no
    /// catching up on the ticks it missed) and appends to its CSVs.
    #[arg(long, default_value_t = 0)]
    pub attempt: u32,
}

/// Per-input statistics.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct InputReport {
    pub key: String,
    pub received: u64,
    pub malformed: u64,
    pub version_mismatch: u64,
    pub refused: u64,
    /// Messages of another run (their [`Envelope::run`] tag is not this
    /// run's): dropped before the logic sees them.
    #[serde(default)]
    pub foreign: u64,
    /// Messages that arrived after the tick that should have applied them
    /// (due by a tick already run): the only way a run's inputs can
    /// differ from `sim`'s. Periodic nodes only.
    #[serde(default)]
    pub late: u64,
    /// The largest lateness of an applied message, simulation seconds: the
    /// tick that applied it minus the tick `sim` applies it at
    /// (`LoopTiming::applying_tick`). 0 when every message was on time; a
    /// whole number of periods otherwise.
    #[serde(default)]
    pub applied_late_max_s: f64,
    /// The due time of that message (None: none was late).
    #[serde(default)]
    pub applied_late_max_due_s: Option<f64>,
    /// The due time of the first message that came late: until then the
    /// node applied on this input exactly what `sim` applies.
    #[serde(default)]
    pub first_late_due_s: Option<f64>,
    /// Reception time minus due time, wall-clock microseconds (negative:
    /// a channel sent it ahead and the node held it until due).
    pub age_beyond_due_us: Percentiles,
    /// Times the input went stale (nothing new within its deadline) and
    /// the seconds (simulation) it stayed so; its deadline (None: never).
    #[serde(default)]
    pub stale_events: u64,
    #[serde(default)]
    pub stale_s: f64,
    /// Times the input's publisher was found gone (iceoryx2 node liveness).
    #[serde(default)]
    pub publisher_lost: u64,
    #[serde(default)]
    pub deadline_s: Option<f64>,
    /// Ticks that waited for this direct input's sample (published by its
    /// periodic source for that tick, not yet arrived), and those whose
    /// wait ran out ([`lagnet_graph::node::DIRECT_WAIT_NS`]).
    #[serde(default)]
    pub waited: u64,
    #[serde(default)]
    pub wait_timeouts: u64,
}

/// What a node writes to `<node>.stats.json` when it exits.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct NodeReport {
    pub node: String,
    pub binary: String,
    pub exit: String,
    pub speed: f64,
    pub ticks: u64,
    /// Ticks that started more than one period late.
    pub overruns: u64,
    /// Wake-up time minus deadline, wall-clock microseconds.
    pub period_error_us: Percentiles,
    /// What one check of the inputs' publishers' liveness took (wall us).
    #[serde(default)]
    pub liveness_check_us: Percentiles,
    pub inputs: BTreeMap<String, InputReport>,
    pub outputs: BTreeMap<String, (String, u64)>,
    /// Channels: delivery time minus due time per route, wall-clock microseconds.
    pub delivery_error_us: BTreeMap<String, Percentiles>,
    pub publish_errors: u64,
    pub last_t: f64,
    /// The logic's own report (channels: per-route statistics).
    #[serde(default)]
    pub logic: serde_json::Value,
    /// CPU time of the node's thread (user + system), seconds.
    #[serde(default)]
    pub cpu_s: f64,
    /// Of which the loop's, until the run's end (the rest: start-up, and
    /// the end's work off the loop's path, as turning logs into CSVs).
    #[serde(default)]
    pub loop_cpu_s: f64,
    /// Peak resident memory of the node's process, KiB (in a container:
    /// the container's, shared by its nodes).
    #[serde(default)]
    pub max_rss_kb: u64,
    /// The OS process it ran in, if composed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub process: Option<String>,
    /// Rows of its CSVs not written because a body changed shape on the
    /// port (output port -> rows).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub csv_skipped: BTreeMap<String, u64>,
    /// Keys it put on zenoh itself and read from zenoh itself
    /// (`crossing = "direct"`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub crossing_puts: Vec<String>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub crossing_reads: Vec<String>,
    /// Wake-ups of the node's loop (in a loop group: of the group's one
    /// loop, which ticks them all).
    #[serde(default)]
    pub wakeups: u64,
    /// The thread its loop ran on (Linux thread id).
    #[serde(default)]
    pub loop_thread: u64,
    /// The nodes ticked from one timer on that thread with it, itself
    /// included, in the order they tick (empty: a loop of its own).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub loop_group: Vec<String>,
}

fn rusage(who: i32) -> libc::rusage {
    // SAFETY: getrusage fills the struct we own.
    let mut r: libc::rusage = unsafe { std::mem::zeroed() };
    unsafe { libc::getrusage(who, &mut r) };
    r
}

fn cpu_seconds(r: &libc::rusage) -> f64 {
    let tv = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    tv(r.ru_utime) + tv(r.ru_stime)
}

/// CPU seconds (user + system) and peak resident memory (KiB) of this
/// whole process so far.
pub fn process_usage() -> (f64, u64) {
    let r = rusage(libc::RUSAGE_SELF);
    (cpu_seconds(&r), r.ru_maxrss.max(0) as u64)
}

fn load_graph(reg: &Registry, a: &NodeArgs) -> Result<Graph, String> {
    let text =
        std::fs::read_to_string(&a.graph).map_err(|e| format!("{}: {e}", a.graph.display()))?;
    if a.graph.extension().is_some_and(|e| e == "json") {
        if !a.set.is_empty() {
            return Err("--set applies to TOML graphs; a resolved JSON graph is final".into());
        }
        Graph::from_json(reg, &text).map_err(|e| format!("{}: {e}", a.graph.display()))
    } else {
        Graph::from_toml(reg, &a.graph.to_string_lossy(), &text, &a.set).map_err(|e| e.to_string())
    }
}

/// `tracing` to stderr (the launcher sends it to `<node>.log`), level from
/// `RUST_LOG` (default info).
pub fn init_logging() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .with_ansi(false)
        .init();
}

/// Entry point of a node binary: `binary` is its own name, `reg` the
/// kinds it can run (lagnet's node binaries: `lagnet::kinds::builtin()`).
pub fn node_main(binary: &str, reg: &Registry) -> ! {
    node_main_with(reg, binary, NodeArgs::parse())
}

/// [`node_main`] with the arguments already parsed (a launcher that runs
/// nodes in its own executable, `lagnet node --as <binary> ...`).
pub fn node_main_with(reg: &Registry, binary: &str, args: NodeArgs) -> ! {
    install_signal_handlers();
    lagnet_transport::capacity::raise_fd_limit();
    init_logging();
    match run_node(reg, binary, &args) {
        Ok(r) => {
            tracing::info!(exit = %r.exit, ticks = r.ticks, "node {} done", r.node);
            std::process::exit(0)
        }
        Err(e) => {
            tracing::error!("{e}");
            eprintln!("{binary} {}: {e}", args.node);
            std::process::exit(2)
        }
    }
}

struct Port<P> {
    name: String,
    pubr: P,
    seq: u64,
    rec: PortLog,
}

/// Statistics of one input; indexed like the subscribers (which the
/// WaitSet borrows for the whole loop).
struct Input {
    name: String,
    report: InputReport,
    ages: Vec<f64>,
    warned: bool,
    live: lagnet_graph::node::Liveliness,
    /// The last wait for this direct input ran out with nothing new: the
    /// source is gone or stalled, so ticks stop waiting until it sends
    /// again (a dead source must not make every tick late).
    gave_up_at: Option<f64>,
    /// A publisher of the key has been seen alive (a key whose publisher
    /// has not started yet is not "gone").
    publishers_seen: bool,
    /// The newest due time received (for the status' input age).
    newest_due: Option<f64>,
    /// This run's tag ([`lagnet_graph::msg::run_tag`]): a message with another
    /// is not this run's.
    run_tag: u32,
    /// The logic takes this input's messages as bytes (only their header
    /// is read here: [`NodeLogic::takes_bytes`]).
    bytes: bool,
    /// The envelope the last message was decoded into: the next state or
    /// wave is decoded into its buffers ([`Envelope::decode_reusing`]).
    last: Option<Envelope>,
}

impl Input {
    /// A message with a readable header arrived at `t`: is it this run's?
    /// If so it is counted, with its age past due.
    fn admit(&mut self, run: u32, sender: &str, due: f64, t: f64, clock: &Clock) -> bool {
        if run != self.run_tag {
            self.report.foreign += 1;
            self.warn_once(&format!(
                "dropped a message of another run (tag {run:08x}, this run's {:08x}) from {sender}",
                self.run_tag
            ));
            return false;
        }
        self.report.received += 1;
        if self.newest_due.is_none_or(|d| due > d) {
            self.newest_due = Some(due);
        }
        self.ages.push(clock.wall_us(t - due));
        true
    }

    /// Count a message the logic refused; log the first one.
    fn refused(&mut self, why: &str) {
        self.report.refused += 1;
        self.warn_once(&format!("refused message: {why}"));
    }

    /// Count a message that could not be decoded; log the first one.
    fn undecodable(&mut self, e: &DecodeError) {
        if matches!(e, DecodeError::Version { .. }) {
            self.report.version_mismatch += 1;
        } else {
            self.report.malformed += 1;
        }
        self.warn_once(&format!("dropped message: {e}"));
    }

    fn warn_once(&mut self, what: &str) {
        if !self.warned {
            tracing::warn!(input = %self.name, "{what} (further ones are counted silently)");
            self.warned = true;
        }
    }
}

/// The launcher's start barrier, seen from a process of the graph: say
/// `READY` once every port is open, wait for `START <epoch_ns>`, and from
/// then on stop when the launcher's end of stdin closes (or says `STOP`).
pub fn handshake() -> Result<u64, String> {
    println!("READY");
    std::io::stdout().flush().map_err(|e| e.to_string())?;
    let e = read_start_line()?;
    watch_stdin();
    Ok(e)
}

/// How long a node waits at start-up for the writers on other hosts of
/// the keys it reads from zenoh itself.
const CROSSING_JOIN: Duration = Duration::from_secs(25);

/// Ready only once every key read from another host's writer has that
/// writer on zenoh: a sample put before the writer's session knows this
/// reader would be lost, and the run starts right after READY.
fn await_crossing_writers<S: Subscriber>(
    run: &str,
    node: &str,
    subs: &[S],
    reads: &[String],
) -> Result<(), String> {
    if reads.is_empty() {
        return Ok(());
    }
    let crossing = subs.iter().filter(|s| {
        reads
            .iter()
            .any(|k| s.key() == lagnet_transport::full_key(run, k))
    });
    match lagnet_transport::wait_for_publishers(crossing, CROSSING_JOIN, stop_requested)
        .map_err(|e| e.to_string())?
    {
        None => Ok(()),
        Some(key) => Err(format!(
            "node {node}: no writer of {key} on zenoh after {} s (is the writer's host up and its endpoint reachable?)",
            CROSSING_JOIN.as_secs()
        )),
    }
}

fn read_start_line() -> Result<u64, String> {
    let mut line = String::new();
    std::io::stdin()
        .lock()
        .read_line(&mut line)
        .map_err(|e| format!("reading START: {e}"))?;
    let l = line.trim();
    if l.is_empty() {
        return Err("launcher closed the pipe before START".into());
    }
    l.strip_prefix("START ")
        .and_then(|x| x.trim().parse::<u64>().ok())
        .ok_or_else(|| format!("expected `START <epoch_ns>`, got `{l}`"))
}

fn watch_stdin() {
    std::thread::spawn(|| {
        let stdin = std::io::stdin();
        let mut line = String::new();
        loop {
            line.clear();
            match stdin.lock().read_line(&mut line) {
                Ok(0) | Err(_) => break,
                Ok(_) if line.trim() == "STOP" => break,
                Ok(_) => {}
            }
        }
        request_stop();
    });
}

/// Run one node to completion on the host's transport (iceoryx2).
pub fn run_node(reg: &Registry, binary: &str, a: &NodeArgs) -> Result<NodeReport, String> {
    run_node_on::<Bus>(reg, binary, a)
}

/// Run one node to completion on transport `T`.
pub fn run_node_on<T: Transport>(
    reg: &Registry,
    binary: &str,
    a: &NodeArgs,
) -> Result<NodeReport, String> {
    run_node_on_with::<T>(reg, binary, a, || match a.epoch_ns {
        Some(e) => Ok(e),
        None => handshake(),
    })
}

/// Run one node on the host's transport, with `start` giving the epoch
/// once every port is open (a container's barrier).
pub fn run_node_with_start(
    reg: &Registry,
    binary: &str,
    a: &NodeArgs,
    start: impl FnOnce() -> Result<u64, String>,
) -> Result<NodeReport, String> {
    run_node_on_with::<Bus>(reg, binary, a, start)
}

/// The graph's spec of the node `a` names, checked against what the
/// process was started as (`binary`, `--model`, `--law`).
fn checked_spec(graph: &Graph, binary: &str, a: &NodeArgs) -> Result<NodeSpec, String> {
    let spec = graph
        .node(&a.node)
        .ok_or_else(|| format!("graph {} has no node {}", graph.name, a.node))?
        .clone();
    if binary_of(&spec.kind) != binary {
        return Err(format!(
            "node {} is a {}, not a {binary}",
            spec.name,
            binary_of(&spec.kind)
        ));
    }
    if let Some(m) = &a.model {
        let given = spec.kind.spec().model_name();
        if given != Some(m.as_str()) {
            return Err(format!(
                "--model {m}, but the graph gives node {} {}",
                spec.name,
                given.map_or_else(
                    || format!("kind {}", spec.kind.name()),
                    |g| format!("model {g}")
                )
            ));
        }
    }
    if let Some(l) = &a.law {
        let law = spec
            .kind
            .spec()
            .entry()
            .select
            .as_ref()
            .filter(|s| s.field == "law")
            .map(|s| s.value);
        if law != Some(l.as_str()) {
            return Err(format!(
                "--law {l}, but the graph gives node {} {}",
                spec.name,
                law.map_or_else(
                    || format!("kind {}", spec.kind.name()),
                    |g| format!("law {g}")
                )
            ));
        }
    }
    Ok(spec)
}

fn run_node_on_with<T: Transport>(
    reg: &Registry,
    binary: &str,
    a: &NodeArgs,
    start: impl FnOnce() -> Result<u64, String>,
) -> Result<NodeReport, String> {
    let graph = load_graph(reg, a)?;
    let spec = checked_spec(&graph, binary, a)?;
    // The loop's real-time options, before anything else starts: a program
    // this node starts (an external node's, in lockstep with the loop)
    // or becomes (a bus program) inherits the policy, priority and CPUs
    // across fork and exec; locked memory does not survive exec, so a bus
    // program locks its own (its plan says whether to).
    for line in crate::realtime::apply(graph.realtime_of(&spec)) {
        tracing::info!(node = %a.node, "{line}");
    }
    // a node whose program is its process: hand it the plan and become it
    // (returns only if the program cannot be started)
    if let Some(p) = spec.kind.spec().bus_program() {
        let plan = crate::own_process::plan(
            &graph, &spec, p.params, &a.run, &a.out, a.attempt, a.epoch_ns,
        )?;
        return Err(crate::own_process::exec(p.command, &plan, &a.out, &a.node));
    }
    let mut node = OpenNode::<T>::open(&graph, &spec, binary, a)?;
    let cpu_at_start = thread_cpu_ns();
    let epoch = start()?;
    node.start(epoch);
    tracing::info!(node = %a.node, run = %a.run, speed = graph.speed, duration = graph.duration, "started");
    let OpenNode {
        bus,
        mut logic,
        subs,
        mut ins,
        mut ports,
        mut status,
        timer,
        mut cx,
        ..
    } = node;
    let exit = bus
        .with_reactor(&subs, &timer, |r| {
            node_loop(
                r,
                &timer,
                &mut cx,
                logic.as_mut(),
                &subs,
                &mut ins,
                &mut ports,
                &mut status,
            )
        })
        .map_err(|e| e.to_string())??;
    cx.report.loop_cpu_s = (thread_cpu_ns() - cpu_at_start) as f64 * 1e-9;
    finish_node(cx, logic, ins, ports, exit, None)
}

/// Can these periodic nodes of one process tick from one timer? Their
/// loops line up when every period is a whole multiple of the shortest
/// and all tick at the same phase; they must also ask for the same
/// real-time options (one thread has one policy) and none may be a
/// program of its own or read keys from zenoh itself (a loop on another
/// thread's reactor would not hear those wake-ups).
pub fn loops_line_up(graph: &Graph, nodes: &[&NodeSpec]) -> bool {
    let Some(first) = nodes.first() else {
        return false;
    };
    if nodes.iter().any(|s| s.own_thread) {
        return false;
    }
    let timing = |s: &NodeSpec| {
        let e = s.kind.spec();
        (e.entry().periodic && e.bus_program().is_none())
            .then(|| s.period().map(|_| lagnet_graph::node::LoopTiming::of(s)))
            .flatten()
    };
    let Some(timings) = nodes.iter().map(|s| timing(s)).collect::<Option<Vec<_>>>() else {
        return false;
    };
    let shortest = timings
        .iter()
        .map(|t| t.period)
        .fold(f64::INFINITY, f64::min);
    let rt = graph.realtime_of(first);
    timings.iter().all(|t| {
        let m = t.period / shortest;
        (m - m.round()).abs() < 1e-9 && (t.phase - timings[0].phase).abs() < 1e-12
    }) && nodes.iter().all(|s| graph.realtime_of(s) == rt)
        && !crate::direct::configured()
}

/// Run the periodic nodes `args` (of one graph, whose loops line up:
/// [`loops_line_up`]) on this thread from one timer: every wake-up ticks
/// each node that is due, in the graph's order (the order `sim` ticks
/// them at equal times, so a node fed by another of the group reads the
/// sample that one just published). `ready` is called once per node
/// opened, `start` once all are and gives the epoch.
pub fn run_loop_group(
    reg: &Registry,
    args: &[(&'static str, NodeArgs)],
    mut ready: impl FnMut(),
    start: impl FnOnce() -> Result<u64, String>,
) -> Result<Vec<NodeReport>, String> {
    let Some((_, a0)) = args.first() else {
        return Ok(Vec::new());
    };
    let graph = load_graph(reg, a0)?;
    let mut members: Vec<Member<<Bus as Transport>::Pub, <Bus as Transport>::Sub>> = Vec::new();
    let mut buses = Vec::new();
    let mut group_rt = None;
    // in the graph's order: who ticks first at equal times
    let mut args: Vec<&(&'static str, NodeArgs)> = args.iter().collect();
    args.sort_by_key(|(_, a)| graph.nodes.iter().position(|s| s.name == a.node));
    for (binary, a) in args {
        let spec = checked_spec(&graph, binary, a)?;
        let c0 = thread_cpu_ns();
        let n = OpenNode::<Bus>::open(&graph, &spec, binary, a)?;
        let OpenNode {
            bus,
            logic,
            subs,
            ins,
            ports,
            status,
            timer,
            rt,
            mut cx,
        } = n;
        drop(timer); // the group's one timer ticks it
                     // one thread, one policy: the group's options (loops_line_up
                     // grouped only nodes that ask for the same)
        group_rt.get_or_insert(rt);
        cx.cpu_share_ns = Some(thread_cpu_ns() - c0);
        buses.push(bus);
        members.push(Member {
            logic,
            subs,
            ins,
            ports,
            status,
            cx,
            stepper: None,
        });
        ready();
    }
    let names: Vec<String> = members.iter().map(|m| m.cx.report.node.clone()).collect();
    let tid = unsafe { libc::gettid() } as u64;
    for m in &mut members {
        m.cx.report.loop_group = names.clone();
        m.cx.report.loop_thread = tid;
    }
    for line in crate::realtime::apply(&group_rt.unwrap_or_default()) {
        tracing::info!(nodes = ?names, "{line}");
    }
    let timer = DeadlineTimer::new().map_err(|e| format!("timerfd: {e}"))?;
    let epoch = start()?;
    for m in &mut members {
        m.cx.start(epoch, &mut m.status);
        m.stepper = Some(Stepper::new(&m.cx, m.logic.as_ref(), &m.ins));
    }
    tracing::info!(nodes = ?names, run = %a0.run, speed = graph.speed, duration = graph.duration, "started, one loop");
    let exits = buses[0]
        .with_reactor(&[], &timer, |r| group_loop(r, &timer, &mut members))
        .map_err(|e| e.to_string())??;
    let mut reports = Vec::new();
    for (m, exit) in members.into_iter().zip(exits) {
        let c0 = thread_cpu_ns();
        let mut cx = m.cx;
        cx.report.loop_cpu_s = cx.cpu_share_ns.unwrap_or(0) as f64 * 1e-9;
        reports.push(finish_node(cx, m.logic, m.ins, m.ports, exit, Some(c0))?);
    }
    drop(buses);
    Ok(reports)
}

/// One node of a loop group.
struct Member<P, S> {
    logic: Box<dyn NodeLogic>,
    subs: Vec<S>,
    ins: Vec<Input>,
    ports: Vec<Port<P>>,
    status: StatusPort<P>,
    cx: LoopCtx,
    stepper: Option<Stepper>,
}

/// CPU time of the calling thread, ns.
fn thread_cpu_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: valid pointer; the clock exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// A node with its ports open, not started yet.
struct OpenNode<T: Transport> {
    bus: T,
    logic: Box<dyn NodeLogic>,
    subs: Vec<T::Sub>,
    ins: Vec<Input>,
    ports: Vec<Port<T::Pub>>,
    status: StatusPort<T::Pub>,
    timer: DeadlineTimer,
    rt: crate::realtime::Realtime,
    cx: LoopCtx,
}

impl<T: Transport> OpenNode<T> {
    /// Build the logic and open every port of node `spec` (checked).
    fn open(graph: &Graph, spec: &NodeSpec, binary: &str, a: &NodeArgs) -> Result<Self, String> {
        let logic: Box<dyn NodeLogic> = build_logic(graph, &a.node)?;
        if logic.timing().is_some() != spec.kind.spec().entry().periodic {
            // The publishers ring the doorbells of the kinds registered as
            // event-driven; a logic that disagrees would sleep through arrivals.
            return Err(format!(
                "kind {}: its registry entry and its logic disagree on having a loop",
                spec.kind.name()
            ));
        }
        std::fs::create_dir_all(&a.out).map_err(|e| format!("{}: {e}", a.out.display()))?;

        let limits = Limits::for_fan_out(graph.max_fan_out());
        let bus = T::open_sized(&a.run, &a.node, limits).map_err(|e| e.to_string())?;
        // Keys this node exchanges with other hosts itself (a graph with
        // `crossing = "direct"`): its own zenoh session, attached before any
        // port is made, so that the ports of those keys use it.
        let (crossing_puts, crossing_reads) = crate::direct::attach(&bus, &a.run, &a.node)?;
        let mut ports = Vec::new();
        for (name, key) in spec.outputs() {
            let ring = Doorbell::of_readers(graph.event_readers_of(&key));
            let pubr = bus
                .publisher_ringing(&key, &ring)
                .map_err(|e| e.to_string())?;
            ports.push(Port {
                rec: PortLog::new(&a.out, &a.node, &name),
                name,
                pubr,
                seq: 0,
            });
        }
        let run_tag = lagnet_graph::msg::run_tag(&a.run);
        let status = StatusPort {
            pubr: bus
                .publisher(&lagnet_graph::msg::status_key(&a.node))
                .map_err(|e| e.to_string())?,
            seq: 0,
            next_ns: 0,
            epoch_ns: 0,
            period: logic.timing().map_or(0.0, |l| l.period),
            failed: false,
            run_tag,
        };
        let mut subs = Vec::new();
        // A periodic node reads its inputs at its ticks (every message due by
        // t is in its queue at t), so arrivals need not wake it. An
        // event-driven node (a channel) is woken by arrivals through its one
        // doorbell, which the publishers of its inputs ring; a burst on many
        // inputs wakes it once, and the wake-up names the inputs to read.
        let in_keys = spec.input_keys();
        // ... unless every arrival may wait a batching window: then it polls
        // its inputs at its own wake-ups and nobody rings it.
        let polls = lagnet_graph::node::polls_inputs(spec, graph.speed);
        if !spec.kind.spec().entry().periodic && !polls && !in_keys.is_empty() {
            bus.open_doorbell(in_keys.len())
                .map_err(|e| e.to_string())?;
        }
        for (_, key) in &in_keys {
            subs.push(bus.polled_subscriber(key).map_err(|e| e.to_string())?);
        }
        let timer = DeadlineTimer::new().map_err(|e| format!("timerfd: {e}"))?;
        await_crossing_writers(&a.run, &a.node, &subs, &crossing_reads)?;

        let deadlines = graph.input_deadlines(spec);
        let mut ins: Vec<Input> = in_keys
            .iter()
            .zip(deadlines)
            .map(|((name, key), d)| Input {
                name: name.clone(),
                report: InputReport {
                    key: key.clone(),
                    deadline_s: d,
                    ..Default::default()
                },
                ages: Vec::new(),
                warned: false,
                live: lagnet_graph::node::Liveliness::new(d),
                gave_up_at: None,
                publishers_seen: false,
                newest_due: None,
                run_tag,
                bytes: false,
                last: None,
            })
            .collect();
        if logic.timing().is_none() {
            for (i, inp) in ins.iter_mut().enumerate() {
                inp.bytes = logic.takes_bytes(i);
            }
        }
        let rt = graph.realtime_of(spec).clone();
        let report = NodeReport {
            node: a.node.clone(),
            binary: binary.into(),
            speed: graph.speed,
            crossing_puts,
            crossing_reads,
            process: spec.process.clone(),
            // SAFETY: plain syscall
            loop_thread: unsafe { libc::gettid() } as u64,
            ..Default::default()
        };
        if a.attempt > 0 {
            crate::recorder::append_to_existing_files();
        }
        let cx = LoopCtx {
            restarted: a.attempt > 0,
            clock: Clock::new(0, graph.speed),
            end: graph.duration,
            parent: 0,
            out_dir: a.out.clone(),
            report,
            delivery: BTreeMap::new(),
            packets: PacketLog::new(&a.out, &a.node),
            scratch: Vec::new(),
            lead: (DELIVERY_LEAD_NS as f64 * 1e-9 * graph.speed).min(logic.max_lead()),
            window: if polls {
                POLL_WINDOW_NS as f64 * 1e-9 * graph.speed
            } else {
                0.0
            },
            planned: 0.0,
            direct: if spec.kind.spec().entry().periodic {
                lagnet_graph::node::direct_sources(graph, spec)
            } else {
                Vec::new()
            },
            spin_ns: rt.spin_us * 1000,
            terminal: if logic.wants_terminal() {
                Some(crate::terminal::Terminal::open()?)
            } else {
                None
            },
            run_tag,
            cpu_share_ns: None,
        };
        Ok(OpenNode {
            bus,
            logic,
            subs,
            ins,
            ports,
            status,
            timer,
            rt,
            cx,
        })
    }

    fn start(&mut self, epoch: u64) {
        self.cx.start(epoch, &mut self.status);
    }
}

/// After the loop: the logic's end, its records, the CSVs, the report.
/// `cpu_from`: in a loop group, this thread's CPU clock when the node's
/// share of the end began (its CPU is then what was measured for it).
fn finish_node<P: Publisher>(
    mut cx: LoopCtx,
    mut logic: Box<dyn NodeLogic>,
    ins: Vec<Input>,
    mut ports: Vec<Port<P>>,
    exit: String,
    cpu_from: Option<u64>,
) -> Result<NodeReport, String> {
    let mut report = std::mem::take(&mut cx.report);
    report.exit = exit;
    logic.finish();
    let recs = logic.take_records();
    if let Err(e) = cx.packets.write(&recs).and_then(|_| cx.packets.finish()) {
        tracing::warn!("writing packet logs: {e}");
    }
    report.logic = logic.report();
    for p in &mut ports {
        match p.rec.finish() {
            Ok(c) if c.skipped > 0 => {
                report.csv_skipped.insert(p.name.clone(), c.skipped);
            }
            Ok(_) => {}
            Err(e) => tracing::warn!("writing {}: {e}", p.rec.path().display()),
        }
        report
            .outputs
            .insert(p.name.clone(), (p.pubr.key().to_string(), p.pubr.sent()));
    }
    for mut i in ins {
        i.live.finish(report.last_t);
        let mut rep = i.report;
        rep.stale_events = i.live.events;
        rep.stale_s = i.live.stale_s;
        rep.publisher_lost = i.live.publisher_lost;
        rep.age_beyond_due_us = Percentiles::of(&i.ages);
        report.inputs.insert(i.name, rep);
    }
    for (route, v) in std::mem::take(&mut cx.delivery) {
        report
            .delivery_error_us
            .insert(format!("route{route}"), Percentiles::of(&v));
    }
    report.cpu_s = match (cpu_from, cx.cpu_share_ns) {
        (Some(c0), Some(share)) => (share + (thread_cpu_ns() - c0)) as f64 * 1e-9,
        _ => cpu_seconds(&rusage(libc::RUSAGE_THREAD)),
    };
    report.max_rss_kb = rusage(libc::RUSAGE_SELF).ru_maxrss as u64;
    write_report(&cx.out_dir, &report)?;
    Ok(report)
}

/// How often a periodic node asks the transport whether its inputs'
/// publishers are alive (wall ns): iceoryx2's registry says which process
/// owns each publisher of a key, so a publisher whose process died is
/// found within this period, whatever the input's deadline (ROS 2's
/// liveliness QoS). A check costs a few us per input.
pub const LIVENESS_CHECK_NS: u64 = 100_000_000;

/// Not in the last this many wall seconds of a run: at the end publishers
/// exit on their own, and a reader a little behind must not call that a
/// death.
const LIVENESS_END_MARGIN_S: f64 = 0.5;

/// Inputs whose publisher is gone: the transport's registry of the key's
/// publishers says none of their processes is alive any more (iceoryx2
/// records with each port the node, and with the node the process, that
/// created it). Logged at once; the input goes stale (the logic's safe
/// action) until data sent after that arrives.
fn check_publishers<S: Subscriber>(
    t: f64,
    subs: &[S],
    ins: &mut [Input],
    logic: &mut dyn NodeLogic,
) {
    for (i, (s, inp)) in subs.iter().zip(ins.iter_mut()).enumerate() {
        let Ok(n) = s.live_publishers() else { continue };
        if n > 0 {
            inp.publishers_seen = true;
            continue;
        }
        if !inp.publishers_seen || inp.live.publisher_is_gone() {
            continue;
        }
        let change = inp.live.publisher_gone(t);
        tracing::warn!(input = %inp.name, key = %inp.report.key, "the publisher of this input is gone (no live process publishes it: iceoryx2 node liveness) at t = {t:.3} s; safe action");
        if matches!(
            change,
            lagnet_graph::node::LivelinessChange::WentStale { .. }
        ) {
            logic.on_stale(i, true);
        }
    }
}

/// Before a tick at `t`: inputs that went stale or came back, logged at
/// once and handed to the logic (its safe action).
fn check_liveliness(t: f64, ins: &mut [Input], logic: &mut dyn NodeLogic) {
    use lagnet_graph::node::LivelinessChange;
    for (i, inp) in ins.iter_mut().enumerate() {
        match inp.live.check(t) {
            LivelinessChange::Same => {}
            LivelinessChange::WentStale { silent_s } => {
                tracing::warn!(input = %inp.name, key = %inp.report.key, "stale input: nothing new for {silent_s:.3} s (deadline {:.3} s) at t = {t:.3} s; safe action", inp.live.deadline.unwrap_or(f64::NAN));
                logic.on_stale(i, true);
            }
            LivelinessChange::Recovered { stale_s } => {
                tracing::info!(input = %inp.name, "input back after {stale_s:.3} s stale at t = {t:.3} s");
                logic.on_stale(i, false);
            }
        }
    }
}

fn write_report(dir: &Path, r: &NodeReport) -> Result<(), String> {
    crate::stats_file::write_stats(dir, &r.node, r)
}

struct LoopCtx {
    /// A restarted process: start at the current tick.
    restarted: bool,
    clock: Clock,
    end: f64,
    parent: i32,
    out_dir: PathBuf,
    report: NodeReport,
    delivery: BTreeMap<usize, Vec<f64>>,
    packets: PacketLog,
    /// Where `publish` encodes (kept to reuse its buffer).
    scratch: Vec<u8>,
    /// [`DELIVERY_LEAD_NS`] in simulation seconds.
    lead: f64,
    /// The batching window of a node that polls its inputs
    /// ([`POLL_WINDOW_NS`], simulation s), 0 for one woken by arrivals.
    window: f64,
    /// When the current wake-up was planned (simulation s).
    planned: f64,
    /// Per input, its direct periodic source (see `direct_sources`).
    direct: Vec<Option<lagnet_graph::node::DirectSource>>,
    /// Wake this much (wall ns) before a tick's deadline and spin to it
    /// (`[realtime] spin_us`; 0: sleep to the deadline).
    spin_ns: u64,
    /// The operator's terminal, for a logic that reads it.
    terminal: Option<crate::terminal::Terminal>,
    /// This run's tag, on every message the node makes.
    run_tag: u32,
    /// In a loop group (several nodes on one thread): the thread CPU time
    /// measured for this node's work so far, ns. None: the node has the
    /// thread to itself and its CPU is the thread's.
    cpu_share_ns: Option<u64>,
}

impl LoopCtx {
    /// The horizon to serve at this wake-up: everything due by now plus
    /// the lead (and a polling node's window) goes out, or,
    /// when arrivals woke the node at most [`SERVE_EARLY_NS`] before the
    /// wake-up it had planned, that plan's: the senders' ticks and the
    /// deliveries fall on one grid, and what the plan was for then goes
    /// out before the arrivals are read instead of after (a few us ahead of
    /// the lead: nothing a reader computes changes, it holds every message
    /// until due).
    fn serve_horizon(&self) -> f64 {
        let now = self.clock.now();
        let early = SERVE_EARLY_NS as f64 * 1e-9 * self.clock.speed;
        let at = if self.planned > now && self.planned - now <= early {
            self.planned
        } else {
            now
        };
        at + self.lead + self.window
    }

    /// The run starts at `epoch`.
    fn start<P>(&mut self, epoch: u64, status: &mut StatusPort<P>) {
        self.clock = Clock::new(epoch, self.clock.speed);
        status.epoch_ns = epoch;
        // SAFETY: plain syscall
        self.parent = unsafe { libc::getppid() };
    }

    /// CPU seconds of this node so far.
    fn cpu_s(&self) -> f64 {
        match self.cpu_share_ns {
            Some(ns) => ns as f64 * 1e-9,
            None => cpu_seconds(&rusage(libc::RUSAGE_THREAD)),
        }
    }

    /// Why the loop ends now, if it does.
    fn stop_reason(&self) -> Option<&'static str> {
        if stop_requested() {
            Some("signal")
        } else if unsafe { libc::getppid() } != self.parent {
            Some("launcher-gone")
        } else if self.clock.now() >= self.end {
            Some("duration")
        } else {
            None
        }
    }
}

/// How much before its planned wake-up an event-driven node woken by
/// arrivals serves what the plan was for (wall ns; see
/// `LoopCtx::serve_horizon`).
pub const SERVE_EARLY_NS: u64 = 200_000;

/// How often (wall ns) a node publishes its status (`lagnet top`).
pub const STATUS_NS: u64 = 500_000_000;

/// A node's status port (`_status/<node>`, [`lagnet_graph::msg::STATUS_FIELDS`]).
struct StatusPort<P> {
    pubr: P,
    seq: u64,
    next_ns: u64,
    epoch_ns: u64,
    period: f64,
    failed: bool,
    run_tag: u32,
}

impl<P: Publisher> StatusPort<P> {
    /// Publish the status if it is due (after the wake-up's work: what
    /// readers wait for is out first). Costs a clock read when not due.
    fn maybe_publish(&mut self, cx: &LoopCtx, ins: &[Input], late: &[u64], ports: &[Port<P>]) {
        let wall = monotonic_ns();
        if wall < self.next_ns {
            return;
        }
        self.next_ns = wall + STATUS_NS;
        let now = cx.clock.sim_at(wall);
        let (oldest, which) = ins
            .iter()
            .enumerate()
            // a sample held until its due time (sent ahead) is fresh: age 0
            .map(|(i, inp)| {
                (
                    inp.newest_due.map_or(f64::INFINITY, |d| (now - d).max(0.0)),
                    i,
                )
            })
            .fold((f64::NEG_INFINITY, -1.0), |acc, (age, i)| {
                if age > acc.0 {
                    (age, i as f64)
                } else {
                    acc
                }
            });
        let r = &cx.report;
        let values = vec![
            std::process::id() as f64,
            wall.saturating_sub(self.epoch_ns) as f64 * 1e-9,
            r.last_t,
            r.ticks as f64,
            r.overruns as f64,
            self.period,
            cx.cpu_s(),
            ports.iter().map(|p| p.pubr.sent()).sum::<u64>() as f64,
            ins.len() as f64,
            ins.iter().filter(|i| i.live.is_stale()).count() as f64,
            // an input with nothing yet: age -1 (the wire refuses infinities)
            if oldest.is_finite() { oldest } else { -1.0 },
            which,
            ins.iter().map(|i| i.report.received).sum::<u64>() as f64,
            late.iter().sum::<u64>() as f64,
            ins.iter().map(|i| i.report.refused).sum::<u64>() as f64,
        ];
        debug_assert_eq!(values.len(), lagnet_graph::msg::STATUS_FIELDS.len());
        let mut env = Envelope::new(
            self.seq,
            &r.node,
            now,
            lagnet_graph::msg::Body::NodeStatus { values },
        );
        env.run = self.run_tag;
        self.seq += 1;
        if let Err(e) = self.pubr.send(&env) {
            if !self.failed {
                tracing::warn!("status: {e}");
                self.failed = true;
            }
        }
    }
}

/// What one node's loop keeps from one wake-up to the next.
struct Stepper {
    timing: Option<lagnet_graph::node::LoopTiming>,
    /// The next tick's index.
    k: u64,
    period_err: Vec<f64>,
    liveness_us: Vec<f64>,
    next_liveness_ns: u64,
    out: Vec<Emit>,
    pending: Vec<(usize, Envelope)>,
    seen: Seen,
    typed: Vec<u8>,
    /// Wake-ups of the loop (its thread's, in a loop group).
    wakeups: u64,
}

impl Stepper {
    fn new(cx: &LoopCtx, logic: &dyn NodeLogic, ins: &[Input]) -> Self {
        let timing = logic.timing();
        let mut k: u64 = 0;
        if let (Some(l), true) = (timing, cx.restarted) {
            // join at the first tick still ahead; the missed ones are gone
            let now = cx.clock.now();
            while l.tick(k) < now {
                k += ((now - l.tick(k)) / l.period).floor().max(1.0) as u64;
            }
        }
        Stepper {
            timing,
            k,
            period_err: Vec::new(),
            liveness_us: Vec::new(),
            next_liveness_ns: monotonic_ns() + LIVENESS_CHECK_NS,
            out: Vec::new(),
            pending: Vec::new(),
            seen: Seen {
                newest: vec![f64::NEG_INFINITY; ins.len()],
                late: vec![0; ins.len()],
                first_late: vec![None; ins.len()],
                last_tick: f64::NEG_INFINITY,
                at_ties: (0..ins.len())
                    .map(|i| {
                        cx.direct
                            .get(i)
                            .copied()
                            .flatten()
                            .is_some_and(|d| d.first_at_ties)
                    })
                    .collect(),
            },
            typed: Vec::new(),
            wakeups: 0,
        }
    }

    fn next_tick(&self) -> f64 {
        self.timing.map(|l| l.tick(self.k)).unwrap_or(f64::INFINITY)
    }

    /// When the loop should wake next (simulation s), now being `now`.
    /// A polling node wakes once per window: each wake-up reads what
    /// arrived and sends everything due before the next one plus the
    /// lead, so the next delivery is never due before then.
    fn target(&self, cx: &LoopCtx, logic: &dyn NodeLogic, now: f64) -> f64 {
        if cx.window > 0.0 {
            now + cx.window
        } else {
            self.next_tick()
                .min(logic.next_due().map_or(f64::INFINITY, |d| d - cx.lead))
        }
        .min(cx.end)
    }

    /// One wake-up's work: read what arrived, run every tick due by now,
    /// send what is due. `ready`: the inputs whose arrivals woke an
    /// event-driven node.
    #[allow(clippy::too_many_arguments)]
    fn wake<S: Subscriber, P: Publisher>(
        &mut self,
        ready: &[usize],
        cx: &mut LoopCtx,
        logic: &mut dyn NodeLogic,
        subs: &[S],
        ins: &mut [Input],
        ports: &mut [Port<P>],
        status: &mut StatusPort<P>,
    ) -> Result<(), String> {
        let clock = cx.clock;
        let end = cx.end;
        let (seen, pending, out) = (&mut self.seen, &mut self.pending, &mut self.out);
        // Everything that arrived, before anything is computed. A periodic
        // node's tick at t sees exactly the messages `sim` applies at t
        // (due before t, or at t from a periodic source that ticks first:
        // `lagnet_graph::node::applies_by`): when a tick runs late, samples that
        // arrived after its deadline wait for the next tick, as they would
        // have had the tick been on time. (This is causality of the
        // sampler, not a delay: nothing is held past the tick `sim`
        // applies it at.)
        if let Some(l) = self.timing {
            seen.last_tick = l.previous_tick(self.k);
            drain_inputs(subs, 0..subs.len(), ins, &clock, |_, i, m| {
                seen.take(i, &*m.decoded()?, pending);
                Ok(())
            });
        } else {
            // An event-driven node (a channel) first serves what is due: a
            // message arriving now cannot be due before now, and draining a
            // burst of arrivals first would make every delivery late.
            serve_due(logic, cx.serve_horizon(), out, ports, cx)?;
            let deliver = |t: f64, i: usize, m: Msg<'_>| match m {
                Msg::Env(env) => logic.on_message(t, i, env),
                Msg::Bytes(h, bytes) => logic.on_bytes(t, i, h, bytes),
            };
            if cx.window > 0.0 {
                drain_inputs(subs, 0..subs.len(), ins, &clock, deliver);
            } else {
                drain_inputs(subs, ready.iter().copied(), ins, &clock, deliver);
            }
        }
        let wake_ns = monotonic_ns();
        let now = clock.sim_at(wake_ns);
        if let Some(l) = self.timing {
            let p = l.period;
            let mut first = true;
            while l.tick(self.k) <= now && l.tick(self.k) < end {
                let k = self.k;
                let t = l.tick(k);
                if first {
                    self.period_err
                        .push((wake_ns as f64 - clock.deadline_ns(t) as f64) / 1e3);
                    first = false;
                }
                if now - t > p {
                    cx.report.overruns += 1;
                }
                seen.last_tick = l.previous_tick(k);
                await_direct(t, subs, ins, cx, seen, pending);
                let mut kept = Vec::new();
                // In due order, as `sim` delivers them: a channel sends
                // ahead of due, so a reordered message can arrive after
                // one due later than it.
                pending.sort_by(|a, b| a.1.due.total_cmp(&b.1.due));
                for (i, env) in pending.drain(..) {
                    if lagnet_graph::node::applies_by(env.due, t, seen.at_ties[i]) {
                        let due = env.due;
                        // one the previous tick should have applied: how late
                        if lagnet_graph::node::applies_by(due, l.previous_tick(k), seen.at_ties[i])
                        {
                            let late_by = t - l.applying_tick(due, seen.at_ties[i]);
                            let r = &mut ins[i].report;
                            if late_by > r.applied_late_max_s {
                                r.applied_late_max_s = late_by;
                                r.applied_late_max_due_s = Some(due);
                            }
                        }
                        match logic.on_message_owned(t, i, env) {
                            Ok(()) => ins[i].live.arrived(due),
                            Err(why) => ins[i].refused(&why),
                        }
                    } else {
                        kept.push((i, env));
                    }
                }
                *pending = kept;
                out.clear();
                check_liveliness(t, ins, logic);
                if let Some(term) = &cx.terminal {
                    term.read_available(&mut self.typed);
                    if !self.typed.is_empty() {
                        logic.on_terminal(&self.typed);
                    }
                }
                logic.on_tick(t, out);
                publish(out, ports, t, cx);
                if let Some(f) = logic.fault() {
                    return Err(format!("the node's logic failed at t = {t:.4} s: {f}"));
                }
                cx.report.ticks += 1;
                cx.report.last_t = t;
                self.k += 1;
                // after the tick's samples are out: listing the run's
                // nodes touches files, and must not delay what readers wait for
                let wall = monotonic_ns();
                if wall >= self.next_liveness_ns && t < end - LIVENESS_END_MARGIN_S * clock.speed {
                    check_publishers(t, subs, ins, logic);
                    let done = monotonic_ns();
                    self.liveness_us.push((done - wall) as f64 / 1e3);
                    self.next_liveness_ns = done + LIVENESS_CHECK_NS;
                }
            }
        }
        serve_due(logic, cx.serve_horizon(), out, ports, cx)?;
        status.maybe_publish(cx, ins, &seen.late, ports);
        Ok(())
    }

    /// The loop has ended: its timing into the report, the inputs' late counts.
    fn finish(self, cx: &mut LoopCtx, ins: &mut [Input]) {
        cx.report.period_error_us = Percentiles::of(&self.period_err);
        cx.report.liveness_check_us = Percentiles::of(&self.liveness_us);
        cx.report.wakeups = self.wakeups;
        for (i, n) in self.seen.late.into_iter().enumerate() {
            ins[i].report.late = n;
            ins[i].report.first_late_due_s = self.seen.first_late[i];
        }
    }
}

/// Arm `timer` for `deadline` (less the spin) and wait; spin to the
/// deadline when woken early for a tick. False: a signal interrupted it.
fn sleep_to(
    r: &mut dyn Reactor,
    timer: &DeadlineTimer,
    deadline: u64,
    spin_ns: u64,
    tick: bool,
) -> Result<bool, String> {
    timer.arm_at(deadline.saturating_sub(spin_ns));
    if r.wait(Duration::from_millis(50))
        .map_err(|e| e.to_string())?
        == Wake::Interrupted
    {
        return Ok(false);
    }
    if spin_ns > 0 && tick {
        // woken early for a tick: spin the last microseconds to it
        let mut t = monotonic_ns();
        if t + spin_ns >= deadline {
            while t < deadline {
                std::hint::spin_loop();
                t = monotonic_ns();
            }
        }
    }
    Ok(true)
}

/// Every node stops at the same simulated instant. Keep reading for a
/// moment so the samples sent just before the end are counted as
/// received, not lost: then `sent - received` per edge is a true drop
/// count. Nothing is computed or published any more.
fn drain_after_end(
    r: &mut dyn Reactor,
    timer: &DeadlineTimer,
    mut drain: impl FnMut(),
) -> Result<(), String> {
    let quiet_until = monotonic_ns() + DRAIN_NS;
    while monotonic_ns() < quiet_until && !stop_requested() {
        timer.arm_at(quiet_until);
        if r.wait(Duration::from_millis(20))
            .map_err(|e| e.to_string())?
            == Wake::Interrupted
        {
            continue;
        }
        drain();
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn node_loop<S: Subscriber, P: Publisher>(
    r: &mut dyn Reactor,
    timer: &DeadlineTimer,
    cx: &mut LoopCtx,
    logic: &mut dyn NodeLogic,
    subs: &[S],
    ins: &mut [Input],
    ports: &mut [Port<P>],
    status: &mut StatusPort<P>,
) -> Result<String, String> {
    let mut st = Stepper::new(cx, logic, ins);
    let exit = loop {
        if let Some(why) = cx.stop_reason() {
            break why.to_string();
        }
        let now = cx.clock.now();
        let target = st.target(cx, logic, now);
        cx.planned = target.max(now);
        let deadline = cx.clock.deadline_ns(target);
        st.wakeups += 1;
        if !sleep_to(r, timer, deadline, cx.spin_ns, target == st.next_tick())? {
            continue; // the flag decides
        }
        st.wake(r.ready(), cx, logic, subs, ins, ports, status)?;
    };
    st.finish(cx, ins);
    if exit == "duration" {
        let clock = cx.clock;
        drain_after_end(r, timer, || {
            drain_inputs(subs, 0..subs.len(), ins, &clock, |_, _, _| Ok(()))
        })?;
    }
    Ok(exit)
}

/// The loop of a loop group ([`run_loop_group`]): one timer, armed for the
/// earliest next tick of its nodes; at each wake-up every node in order
/// does its wake-up's work (a node with no tick due only reads). Each
/// node's CPU is measured around its own work. A node whose logic fails
/// stops the group (the container stops as a unit).
fn group_loop<P: Publisher, S: Subscriber>(
    r: &mut dyn Reactor,
    timer: &DeadlineTimer,
    members: &mut [Member<P, S>],
) -> Result<Vec<String>, String> {
    let spin_ns = members[0].cx.spin_ns;
    let mut wakeups = 0;
    let exit = loop {
        if let Some(why) = members[0].cx.stop_reason() {
            break why.to_string();
        }
        let now = members[0].cx.clock.now();
        let mut target = f64::INFINITY;
        let mut next_tick = f64::INFINITY;
        for m in members.iter() {
            let st = m.stepper.as_ref().expect("started");
            target = target.min(st.target(&m.cx, m.logic.as_ref(), now));
            next_tick = next_tick.min(st.next_tick());
        }
        for m in members.iter_mut() {
            m.cx.planned = target.max(now);
        }
        let deadline = members[0].cx.clock.deadline_ns(target);
        wakeups += 1;
        if !sleep_to(r, timer, deadline, spin_ns, target == next_tick)? {
            continue;
        }
        for m in members.iter_mut() {
            let c0 = thread_cpu_ns();
            let st = m.stepper.as_mut().expect("started");
            let res = st.wake(
                &[],
                &mut m.cx,
                m.logic.as_mut(),
                &m.subs,
                &mut m.ins,
                &mut m.ports,
                &mut m.status,
            );
            *m.cx.cpu_share_ns.get_or_insert(0) += thread_cpu_ns() - c0;
            res.map_err(|e| format!("node {}: {e}", m.cx.report.node))?;
        }
    };
    for m in members.iter_mut() {
        let mut st = m.stepper.take().expect("started");
        st.wakeups = wakeups;
        st.finish(&mut m.cx, &mut m.ins);
    }
    if exit == "duration" {
        drain_after_end(r, timer, || {
            for m in members.iter_mut() {
                let clock = m.cx.clock;
                drain_inputs(&m.subs, 0..m.subs.len(), &mut m.ins, &clock, |_, _, _| {
                    Ok(())
                });
            }
        })?;
    }
    Ok(vec![exit; members.len()])
}

/// What a periodic node tracks of its inputs as it drains them.
struct Seen {
    /// Newest stamp received per input (what a direct source has sent).
    newest: Vec<f64>,
    /// Per input, messages that came after the tick that should have used them.
    late: Vec<u64>,
    /// The previous tick (a message it should have applied is late).
    last_tick: f64,
    /// Per input: is a message due exactly at a tick applied by it
    /// (`lagnet_graph::node::applies_by`)?
    at_ties: Vec<bool>,
    /// Per input, the earliest due time of a late message.
    first_late: Vec<Option<f64>>,
}

impl Seen {
    /// A message drained from input `i`: counted late if the previous tick
    /// should have applied it, its stamp noted, queued for the tick that
    /// applies it.
    fn take(&mut self, i: usize, env: &Envelope, pending: &mut Vec<(usize, Envelope)>) {
        if lagnet_graph::node::applies_by(env.due, self.last_tick, self.at_ties[i]) {
            self.late[i] += 1;
            let first = &mut self.first_late[i];
            *first = Some(first.map_or(env.due, |d: f64| d.min(env.due)));
        }
        self.newest[i] = self.newest[i].max(env.stamp);
        pending.push((i, env.clone()));
    }
}

/// Before the tick at `t`: for every input fed directly by a periodic
/// source, wait (up to [`lagnet_graph::node::DIRECT_WAIT_NS`] past the tick's deadline,
/// [`lagnet_graph::node::DIRECT_WAIT_START_NS`] at start-up) until
/// the sample that source published for this tick has arrived.
fn await_direct<S: Subscriber>(
    t: f64,
    subs: &[S],
    ins: &mut [Input],
    cx: &mut LoopCtx,
    seen: &mut Seen,
    pending: &mut Vec<(usize, Envelope)>,
) {
    let clock = cx.clock;
    let deadline = clock.deadline_ns(t);
    let limit =
        deadline + lagnet_graph::node::direct_wait_ns(deadline.saturating_sub(clock.epoch_ns));
    for i in 0..ins.len() {
        let Some(want) = cx
            .direct
            .get(i)
            .copied()
            .flatten()
            .and_then(|d| d.expected_at(t))
        else {
            continue;
        };
        if seen.newest[i] >= want - 1e-9 {
            continue;
        }
        if ins[i].gave_up_at == Some(seen.newest[i]) {
            continue;
        }
        ins[i].report.waited += 1;
        loop {
            drain_inputs(subs, i..i + 1, ins, &clock, |_, i, m| {
                seen.take(i, &*m.decoded()?, pending);
                Ok(())
            });
            if seen.newest[i] >= want - 1e-9 {
                break;
            }
            if monotonic_ns() >= limit || stop_requested() {
                ins[i].report.wait_timeouts += 1;
                ins[i].gave_up_at = Some(seen.newest[i]);
                break;
            }
            std::thread::sleep(Duration::from_micros(20));
        }
    }
}

/// Publish what the logic has due by `horizon` (now plus the delivery
/// lead). Deliveries due at or after the end belong to no run (as in
/// `sim`, which stops before `end`), even when this wake-up came late.
fn serve_due<P: Publisher>(
    logic: &mut dyn NodeLogic,
    horizon: f64,
    out: &mut Vec<Emit>,
    ports: &mut [Port<P>],
    cx: &mut LoopCtx,
) -> Result<(), String> {
    let due_now = horizon.min(cx.end - 1e-9);
    if logic.next_due().is_some_and(|d| d <= due_now) {
        out.clear();
        logic.on_due(due_now, out);
        if let Some(f) = logic.fault() {
            return Err(format!(
                "the node's logic failed at t = {due_now:.4} s: {f}"
            ));
        }
        // the stamp of what it makes: now (a plan served a little early
        // stamps nothing in the future)
        let now = cx.clock.now().min(horizon - cx.lead - cx.window);
        publish(out, ports, now, cx);
        let mut recs = logic.take_records();
        // A message sent ahead is usable at its due time, one sent late
        // when it was sent: that is its delivery.
        let sent_at = cx.clock.now();
        for r in recs
            .iter_mut()
            .filter(|r| !r.dropped && r.delivered.is_finite())
        {
            r.delivered = r.due.max(sent_at);
        }
        if !recs.is_empty() {
            if let Err(e) = cx.packets.write(&recs) {
                tracing::warn!("writing packet logs: {e}");
            }
        }
        cx.report.last_t = now;
    }
    Ok(())
}

/// How long a node keeps reading after the end of the run (wall time).
pub const DRAIN_NS: u64 = 150_000_000;

pub use lagnet_graph::node::{DELIVERY_LEAD_NS, POLL_WINDOW_NS};

/// A message [`drain_inputs`] hands over: decoded, or, on an input the
/// logic takes as bytes, its checked header and its bytes.
enum Msg<'a> {
    Env(&'a Envelope),
    Bytes(&'a Header<'a>, &'a [u8]),
}

impl Msg<'_> {
    /// The message decoded (bytes are decoded here, once).
    fn decoded(&self) -> Result<std::borrow::Cow<'_, Envelope>, String> {
        match self {
            Msg::Env(e) => Ok(std::borrow::Cow::Borrowed(*e)),
            Msg::Bytes(_, b) => Envelope::decode(b)
                .map(std::borrow::Cow::Owned)
                .map_err(|e| e.to_string()),
        }
    }
}

/// Read everything queued on the inputs `which` (decoded, or for an input
/// taken as bytes only its header) and hand it to `deliver`.
fn drain_inputs<S: Subscriber>(
    subs: &[S],
    which: impl Iterator<Item = usize>,
    ins: &mut [Input],
    clock: &Clock,
    mut deliver: impl FnMut(f64, usize, Msg<'_>) -> Result<(), String>,
) {
    for i in which {
        let s = &subs[i];
        let inp = &mut ins[i];
        let res = s.drain(&mut |bytes| {
            let t = clock.now();
            let r = if inp.bytes {
                match Envelope::peek(bytes) {
                    Ok(h) if inp.admit(h.run, h.sender, h.due, t, clock) => {
                        deliver(t, i, Msg::Bytes(&h, bytes))
                    }
                    Ok(_) => Ok(()),
                    Err(e) => {
                        inp.undecodable(&e);
                        Ok(())
                    }
                }
            } else {
                let mut last = inp.last.take();
                let r = match Envelope::decode_reusing(bytes, &mut last) {
                    Ok(env) if inp.admit(env.run, &env.sender, env.due, t, clock) => {
                        deliver(t, i, Msg::Env(env))
                    }
                    Ok(_) => Ok(()),
                    Err(e) => {
                        inp.undecodable(&e);
                        Ok(())
                    }
                };
                inp.last = last;
                r
            };
            if let Err(why) = r {
                inp.refused(&why);
            }
        });
        if let Err(e) = res {
            tracing::warn!("{e}");
        }
    }
}

/// Send everything in `out`, each message logged as the bytes it went out
/// as (a copy: see `crate::recorder`).
fn publish<P: Publisher>(out: &mut Vec<Emit>, ports: &mut [Port<P>], now: f64, cx: &mut LoopCtx) {
    let clock = cx.clock;
    let report = &mut cx.report;
    let buf = &mut cx.scratch;
    // scheduling error of a forwarded message: sent minus when it was
    // meant to be sent (a polling node means to send it at the planned
    // wake-up of the window it falls in)
    let (window, lead, planned) = (cx.window, cx.lead, cx.planned);
    let delivery = &mut cx.delivery;
    let mut delivered = |port: usize, due: f64| {
        let meant = if window > 0.0 {
            (due - lead - window).max(planned)
        } else {
            due - lead
        };
        delivery
            .entry(port)
            .or_default()
            .push(clock.wall_us(clock.now() - meant));
    };
    for e in out.drain(..) {
        let (port, t, owned) = match e {
            Emit::Body { port, body } => {
                let p = &mut ports[port];
                let mut env = Envelope::new(p.seq, &report.node, now, body);
                env.run = cx.run_tag;
                p.seq += 1;
                env.encode_into(buf);
                (port, now, None)
            }
            Emit::Stamped { port, body, stamp } => {
                let p = &mut ports[port];
                let mut env = Envelope::new(p.seq, &report.node, stamp, body);
                env.run = cx.run_tag;
                p.seq += 1;
                env.encode_into(buf);
                (port, stamp, None)
            }
            Emit::Forward { port, env } => {
                delivered(port, env.due);
                env.encode_into(buf);
                (port, env.due, None)
            }
            Emit::Bytes { port, bytes, due } => {
                delivered(port, due);
                (port, due, Some(bytes))
            }
        };
        let bytes: &[u8] = owned.as_deref().unwrap_or(buf);
        let p = &mut ports[port];
        if let Err(e) = p.pubr.send_raw(bytes) {
            report.publish_errors += 1;
            tracing::warn!("{e}");
        }
        if let Err(e) = p.rec.record(t, bytes) {
            report.publish_errors += 1;
            tracing::warn!("recording {}: {e}", p.rec.path().display());
        }
    }
}
