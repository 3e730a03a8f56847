//! The lagnet launcher as a library: run a launch graph as real processes
//! (`run`), simulate the same graph deterministically in one process
//! (`sim`), validate it (`check`), sweep it, design it, and the tools
//! around runs. [`main_with`] is the whole command line for the kinds of a
//! [`Registry`]: lagnet's own `lagnet` binary is
//! `main_with(lagnet::kinds::builtin())`, and a user's crate that defines
//! kinds of its own gets every command for graphs that mix them with
//! lagnet's from one line of its `main`.
//!
//! A node whose kind's binary (`KindEntry::binary`) is not beside the
//! launcher's executable runs inside the launcher's own executable
//! (`<launcher> node --as <binary> ...`, hidden subcommand), so a user's
//! launcher needs no node binaries of its own.

mod agent;
mod bridge;
#[cfg(feature = "zenoh")]
mod bridge_process;
mod certs;
mod design_cmd;
mod introspect;
mod live;
mod process;
mod recorder;
mod run;
mod simulate;
mod slurm;
mod summary;
/// The machine's stolen CPU time so far (tests wait out a spell of it).
pub use summary::steal_s;
mod sweep;
mod tls_link;
mod top;

use clap::{Args, Parser, Subcommand};
use lagnet::graph::Graph;
use lagnet::Registry;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::OnceLock;

/// The kinds this launcher knows, set once by [`main_with`]. The launcher
/// is one program with one registry; its commands read it here rather
/// than threading it through every function (the libraries below it,
/// `lagnet-graph` and `lagnet-runtime`, take it as an argument).
static REGISTRY: OnceLock<Registry> = OnceLock::new();

/// The registry [`main_with`] was given (lagnet's built-in kinds and
/// `external` when a test or bench calls into the launcher without it).
pub fn registry() -> &'static Registry {
    REGISTRY.get_or_init(|| lagnet_external::with_external(lagnet::kinds::builtin()))
}

/// Are all of `g`'s nodes of lagnet's own kinds? Only then may the
/// launcher start lagnet's node binaries, which know those kinds and no
/// others (each reads the whole graph).
pub(crate) fn only_builtin_kinds(g: &Graph) -> bool {
    let builtin = lagnet::kinds::builtin();
    g.nodes
        .iter()
        .all(|n| builtin.kind(n.kind.name()).is_some())
}

#[derive(Parser)]
#[command(
    name = "lagnet",
    version,
    about = "Networked Lagrangian systems with delays: launch, simulate, check"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run the graph: every node a process, topics over iceoryx2.
    Run(RunArgs),
    /// Step the same graph in one process in virtual time (deterministic).
    Sim(RunArgs),
    /// Run the graph over the cartesian product of parameter values (and
    /// seeds), each point a run directory; resumable; one table of every
    /// point's verdict and metrics, and plots of a metric against a
    /// parameter.
    Sweep(sweep::SweepArgs),
    /// Validate the graph (schema, wiring, stability conditions) and exit.
    Check {
        #[command(flatten)]
        check: CheckArgs,
        /// Print the expanded graph: every node, input, output and route.
        #[arg(long)]
        expand: bool,
        /// Print the expanded graph as JSON (what the nodes receive).
        #[arg(long)]
        json: bool,
    },
    /// Design the avoidance parameters of Chapters 7-8 and print their
    /// certificate (each condition, its two sides, pass or fail), for a
    /// graph's agents or for bounds given with --agent.
    Design(design_cmd::DesignArgs),
    /// A lab's certificates for runs across machines: a CA, one identity
    /// per machine (copy its directory there as ~/.lagnet/tls), and a
    /// check of an identity.
    #[command(subcommand)]
    Certs(certs::CertsCmd),
    /// Remove the shared-memory files of runs whose processes are all gone.
    Clean,
    /// Draw a finished run's figures again (into <run-dir>/plots); for a
    /// run whose launcher was killed (no summary.json), write the summary
    /// the nodes' files allow (verdict failed), figures included.
    Report { run_dir: PathBuf },
    /// Export a run's recording: one CSV per topic.
    Export {
        run_dir: PathBuf,
        /// CSV output (the only format for now).
        #[arg(long)]
        csv: bool,
        /// Directory for the CSVs; default <run-dir>/export.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// List the keys of running graphs, with their rates.
    Topics {
        /// Seconds spent measuring each key's rate.
        #[arg(long, default_value_t = 0.5)]
        window: f64,
    },
    /// Print the messages of a key as JSON lines.
    Echo {
        /// Full key, lagnet/<run>/<node>/<signal>.
        key: String,
        /// Exit after this many messages.
        #[arg(long)]
        count: Option<u64>,
        /// Give up after this many seconds.
        #[arg(long, default_value_t = 3600.0)]
        timeout: f64,
    },
    /// Print the rate of a key.
    Hz {
        key: String,
        /// Measuring window, seconds of wall time.
        #[arg(long, default_value_t = 1.0)]
        window: f64,
        /// Exit after this many windows.
        #[arg(long)]
        count: Option<u64>,
        #[arg(long, default_value_t = 3600.0)]
        timeout: f64,
    },
    /// The running graphs and their nodes, live: pid, CPU %, memory, loop
    /// rate, messages out, missed deadlines, stale inputs and the oldest
    /// input's age (redrawn in a terminal, plain lines otherwise).
    Top {
        /// Only this run.
        #[arg(long)]
        run: Option<String>,
        /// Refresh every this many wall seconds.
        #[arg(long, default_value_t = 1.0)]
        interval: f64,
        /// Exit after this many refreshes.
        #[arg(long)]
        count: Option<u64>,
        /// Plain lines even in a terminal.
        #[arg(long)]
        plain: bool,
    },
    /// (internal) a process of `lagnet run` holding several nodes of the
    /// graph (`process = "<name>"` on them), one thread each.
    #[command(hide = true)]
    Node {
        /// The node binary this process stands in for (`KindEntry::binary`).
        #[arg(long = "as")]
        binary: String,
        #[command(flatten)]
        args: lagnet_runtime::NodeArgs,
    },
    /// (internal) a process of `lagnet run` holding several nodes of the
    /// graph (`process = "<name>"` on them), one thread each.
    #[command(hide = true)]
    Container {
        #[command(flatten)]
        of: RunProcess,
        #[arg(long = "node", required = true)]
        nodes: Vec<String>,
        #[arg(long, default_value_t = 0)]
        attempt: u32,
    },
    /// (internal) the recorder process of `lagnet run`.
    #[command(hide = true)]
    RecordNode {
        #[command(flatten)]
        of: RunProcess,
    },
    /// (internal) the bridge of one host of a run across hosts.
    #[command(hide = true)]
    BridgeNode {
        #[command(flatten)]
        of: RunProcess,
        #[arg(long)]
        host: String,
    },
    /// The agent of one host of runs across machines: started on that
    /// machine, it starts and supervises the host's processes for the
    /// launcher that connects (one run at a time). The graph names it in
    /// `[hosts.<h>] agent = "tls/<ip>:<port>"`.
    Agent {
        /// Listen for launchers here: tls/<ip>:<port> (the launcher must
        /// show a certificate of this machine's lab CA), or
        /// tcp/<ip>:<port> (loopback, or with --insecure).
        #[arg(long, required_unless_present = "stdio")]
        listen: Option<String>,
        /// The secret a launcher must prove (a file of mode 0600, at
        /// least 16 characters; the launcher's --agent-secret). Required
        /// over tcp/; over tls/ checked too where given.
        #[arg(long, value_name = "FILE")]
        secret_file: Option<PathBuf>,
        /// This machine's TLS identity (ca.pem, host.pem, host.key; see
        /// `lagnet certs`), for tls/; its processes' quic/ links use it
        /// too. Default $LAGNET_TLS_DIR, else ~/.lagnet/tls.
        #[arg(long, value_name = "DIR")]
        tls_dir: Option<PathBuf>,
        /// Listen on plain TCP at an address other machines reach (anyone
        /// on the path can then read the runs and the zenoh secret).
        #[arg(long)]
        insecure: bool,
        /// Where the runs' directories are made (each sent back to the
        /// launcher and removed at the end of its run).
        #[arg(long, default_value = "/tmp/lagnet-agent")]
        work_dir: PathBuf,
        /// (internal) started by the launcher: the link is stdin/stdout
        /// and the run directory --out.
        #[arg(long, hide = true, conflicts_with = "listen")]
        stdio: bool,
        #[arg(long, hide = true, requires = "stdio")]
        out: Option<PathBuf>,
    },
    /// (internal) the live view process of `lagnet run --live`.
    #[command(hide = true)]
    LiveNode {
        #[command(flatten)]
        of: RunProcess,
        #[arg(long)]
        addr: String,
    },
    /// Connect to a live view (`lagnet run --live`) as Foxglove would:
    /// list its channels, subscribe to all, and print what arrived per
    /// topic (messages, rate, sequence gaps = messages dropped on the way).
    LiveProbe {
        /// ws://HOST:PORT (default: the address `--live` uses by default).
        #[arg(default_value = "ws://127.0.0.1:8765")]
        url: String,
        /// Listen this many wall seconds at most.
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
}

/// What every internal process of a run is told (see `run::internal_args`).
#[derive(Args, Clone)]
pub struct RunProcess {
    /// The run's resolved graph (JSON).
    #[arg(long)]
    pub graph: PathBuf,
    #[arg(long)]
    pub run: String,
    /// The run directory.
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Args, Clone)]
pub struct CheckArgs {
    /// Launch graph (TOML).
    pub graph: PathBuf,
    /// Override a parameter: `node.param=value` or `scenario.duration=10`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}

#[derive(Args, Clone)]
pub struct RunArgs {
    #[command(flatten)]
    pub check: CheckArgs,
    /// Speed factor (simulated seconds per wall second); default from the graph.
    #[arg(long, allow_negative_numbers = true)]
    pub speed: Option<f64>,
    /// Duration in simulated seconds; default from the graph.
    #[arg(long, allow_negative_numbers = true)]
    pub duration: Option<f64>,
    /// Run directory; default runs/<timestamp>-<scenario>.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Seed for every random decision of the run.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Print only the summary's path, no progress lines.
    #[arg(long)]
    pub quiet: bool,
    /// Do not record the run to MCAP (recording is on by default).
    #[arg(long)]
    pub no_record: bool,
    /// The node loops at a real-time priority with their memory locked:
    /// `--set realtime.policy="fifo" --set realtime.lock_memory=true` over
    /// the graph's `[realtime]` (a process the kernel refuses says so in
    /// its log and runs as without). `run` only.
    #[arg(long)]
    pub rt: bool,
    /// Serve the run's topics live over the Foxglove WebSocket protocol
    /// (open ws://127.0.0.1:8765 in Foxglove); ADDR: HOST:PORT, :PORT or
    /// PORT (0: any free port, written to <run-dir>/live.json). `run` only.
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = lagnet_live::DEFAULT_ADDR)]
    pub live: Option<String>,
    /// `sim` only: threads to use. With N >= 2 a graph whose agents talk
    /// through delaying channel routes is stepped in partitions (up to
    /// 16 a thread, so the threads' loads even out) that N threads take
    /// in turn (a recorded run: N - 1, and one
    /// records); a graph
    /// that does not split steps on one and, recorded, records on
    /// another. Series, recording and metrics are the same as on one
    /// thread, bit for bit. Default: the cores for a run with
    /// --no-record, else 2 where the process may use two cores (a sweep
    /// gives its points their share of the cores).
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
    /// Use this run id instead of a fresh one (tools and tests that attach
    /// to the run's topics need to know it).
    #[arg(long)]
    pub run_id: Option<String>,
    /// Replace the files of an earlier run in `--out` (only a lagnet run
    /// directory; without it a non-empty directory is refused).
    #[arg(long)]
    pub force: bool,
    /// The secret shared with the agents already running on other
    /// machines (hosts with `agent = ...`; a file of mode 0600, the same
    /// as their `--secret-file`); default $LAGNET_AGENT_SECRET_FILE.
    #[arg(long, value_name = "FILE")]
    pub agent_secret: Option<PathBuf>,
    /// This machine's TLS identity (a directory with ca.pem, host.pem and
    /// host.key, made by `lagnet certs`), for graphs whose hosts' links
    /// are encrypted (quic/ endpoints, tls/ agents); default
    /// $LAGNET_TLS_DIR, else ~/.lagnet/tls.
    #[arg(long, value_name = "DIR")]
    pub tls_dir: Option<PathBuf>,
}

/// Load and validate a graph with the command-line overrides applied.
pub fn load(
    check: &CheckArgs,
    speed: Option<f64>,
    duration: Option<f64>,
    seed: Option<u64>,
) -> Result<Graph, String> {
    let path = check.graph.to_string_lossy().to_string();
    let text = std::fs::read_to_string(&check.graph).map_err(|e| format!("{path}: {e}"))?;
    // Files a graph refers to (delay traces) are relative to the graph file.
    let base = check
        .graph
        .parent()
        .map(std::path::Path::to_path_buf)
        .unwrap_or_default();
    let read = move |f: &str| -> Result<String, String> {
        let p = base.join(f);
        std::fs::read_to_string(&p).map_err(|e| format!("cannot read {}: {e}", p.display()))
    };
    let mut g = Graph::from_toml_with_files(registry(), &path, &text, &check.set, &read)
        .map_err(|e| e.to_string())?;
    if let Some(d) = duration {
        lagnet::graph::check_duration(d).map_err(|m| format!("--duration {m}"))?;
        g.duration = d;
    }
    if let Some(s) = speed {
        g.speed = s;
    }
    if speed.is_some() || duration.is_some() {
        lagnet::graph::check_speed(g.speed, g.duration).map_err(|m| {
            format!(
                "--speed/--duration: {m}{}",
                if speed.is_some() {
                    ""
                } else {
                    " (the graph's speed)"
                }
            )
        })?;
    }
    if let Some(s) = seed {
        g.seed = s;
    }
    for w in g.warnings() {
        eprintln!("warning: {w}");
    }
    Ok(g)
}

fn report(dir: &std::path::Path) -> Result<u8, String> {
    let p = dir.join("graph.resolved.json");
    let text = std::fs::read_to_string(&p)
        .map_err(|e| format!("{}: {e} (is this a run directory?)", p.display()))?;
    let g = Graph::from_json(registry(), &text).map_err(|e| format!("{}: {e}", p.display()))?;
    if !dir.join("summary.json").exists() {
        return run::report_unfinished(dir, &g);
    }
    let files = summary::draw_figures(dir, &g, &summary::CsvDir::new(dir))?;
    for f in &files {
        println!("{}", f.display());
    }
    Ok(0)
}

/// The `lagnet` command line for the kinds `reg` knows: parses the
/// process's arguments, runs the command, returns its exit code. Call it
/// once, from `main`.
pub fn main_with(reg: Registry) -> ExitCode {
    lagnet_graph::allocator::keep_freed_memory();
    // every launcher runs external nodes (programs in any language)
    let reg = lagnet_external::with_external(reg);
    if REGISTRY.set(reg).is_err() {
        eprintln!("lagnet: main_with was called twice; the first registry stays");
    }
    let cli = Cli::parse();
    let r = match cli.cmd {
        Cmd::Check {
            check: c,
            expand,
            json,
        } => load(&c, None, None, None).map(|g| {
            if json {
                println!("{}", serde_json::to_string_pretty(&g).expect("json"));
                return 0;
            }
            if expand {
                print!("{}", g.describe());
                return 0;
            }
            // the first names only: a 1024-agent graph's would fill pages
            const SHOWN: usize = 12;
            let mut names: Vec<&str> = g
                .nodes
                .iter()
                .take(SHOWN)
                .map(|n| n.name.as_str())
                .collect();
            let more = g.nodes.len().saturating_sub(SHOWN);
            let tail = format!("... and {more} more (`--expand` lists them)");
            if more > 0 {
                names.push(&tail);
            }
            println!(
                "{}: ok ({} nodes: {})",
                c.graph.display(),
                g.nodes.len(),
                names.join(", ")
            );
            // what the shared networks give the routes that cross them
            for line in g.net_bounds().describe() {
                println!("  {line}");
            }
            0
        }),
        Cmd::Design(a) => design_cmd::design(&a),
        Cmd::Clean => {
            let mut swept = lagnet_transport::sweep_stale_runs();
            swept.extend(lagnet_transport::hosts::sweep_stale_runs());
            swept.sort();
            swept.dedup();
            println!(
                "removed the files of {} stale run(s){}",
                swept.len(),
                if swept.is_empty() {
                    String::new()
                } else {
                    format!(": {}", swept.join(", "))
                }
            );
            Ok(0)
        }
        Cmd::Report { run_dir } => report(&run_dir),
        Cmd::Export { run_dir, csv, out } => {
            if !csv {
                Err("lagnet export: say the format (--csv)".to_string())
            } else {
                let out = out.unwrap_or_else(|| run_dir.join("export"));
                lagnet_record::export_csv(&run_dir.join(lagnet_record::RECORDING_FILE), &out).map(
                    |(files, note)| {
                        if let Some(n) = note {
                            eprintln!("lagnet export: {n}");
                        }
                        println!("{} topics exported to {}", files.len(), out.display());
                        0
                    },
                )
            }
        }
        Cmd::Topics { window } => introspect::topics(window),
        Cmd::Echo {
            key,
            count,
            timeout,
        } => introspect::echo(&key, count, timeout),
        Cmd::Hz {
            key,
            window,
            count,
            timeout,
        } => introspect::hz(&key, window, count, timeout),
        Cmd::Node { binary, args } => lagnet_runtime::node_main_with(registry(), &binary, args),
        Cmd::Container { of, nodes, attempt } => {
            lagnet_runtime::init_logging();
            lagnet_runtime::container_main(registry(), &of.graph, &of.run, &of.out, &nodes, attempt)
                .map(|()| 0)
        }
        Cmd::RecordNode { of } => {
            lagnet_runtime::init_logging();
            recorder::record_node(&of.graph, &of.run, &of.out)
        }
        Cmd::BridgeNode { of, host } => {
            lagnet_runtime::init_logging();
            bridge::bridge_node(&of.graph, &of.run, &of.out, &host)
        }
        Cmd::LiveNode { of, addr } => {
            lagnet_runtime::init_logging();
            live::live_node(&of.graph, &of.run, &of.out, &addr)
        }
        Cmd::Top {
            run,
            interval,
            count,
            plain,
        } => top::top(run.as_deref(), interval, count, plain),
        Cmd::LiveProbe { url, seconds, json } => live::probe_cmd(&url, seconds, json),
        Cmd::Agent {
            listen,
            secret_file,
            tls_dir,
            insecure,
            work_dir,
            stdio,
            out,
        } => {
            lagnet_runtime::init_logging();
            let mode = if stdio {
                out.ok_or_else(|| "--stdio needs --out".to_string())
                    .map(|out| agent::Mode::Stdio { out })
            } else {
                agent::listen_mode(
                    listen.unwrap_or_default(),
                    secret_file.as_deref(),
                    tls_dir.as_deref(),
                    insecure,
                    work_dir,
                )
            };
            mode.and_then(agent::agent_main)
        }
        Cmd::Certs(c) => certs::certs(c),
        Cmd::Run(a) => run::run(&a),
        Cmd::Sim(a) => simulate::sim(&a),
        Cmd::Sweep(a) => sweep::sweep(&a),
    };
    match r {
        Ok(code) => ExitCode::from(code),
        Err(e) => {
            eprintln!("lagnet: {e}");
            ExitCode::from(2)
        }
    }
}

#[cfg(test)]
mod tests {
    use lagnet::graph::Graph;

    /// Every shipped graph is valid, its figures' fields included: each
    /// series, heading, polygon vertex and circle names a field the message
    /// on its key has (`lagnet check` refuses one that does not).
    #[test]
    fn every_shipped_graph_and_its_figures_validate() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("graphs");
        let reg = crate::registry();
        let mut n = 0;
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_none_or(|x| x != "toml") {
                continue;
            }
            let src = std::fs::read_to_string(&p).unwrap();
            let at = dir.clone();
            let read =
                move |f: &str| std::fs::read_to_string(at.join(f)).map_err(|e| format!("{f}: {e}"));
            let g = Graph::from_toml_with_files(reg, &p.display().to_string(), &src, &[], &read)
                .unwrap_or_else(|e| panic!("{e}"));
            for f in &g.figures {
                for s in &f.series {
                    let m = lagnet::graph::message_on(&g.nodes, &s.key)
                        .unwrap_or_else(|| panic!("{}: {} declares no message", f.file, s.key));
                    assert!(m.check_column(&s.field).is_ok(), "{}: {}", f.file, s.field);
                }
            }
            n += 1;
        }
        assert!(n >= 20, "{n} graphs");
    }
}
