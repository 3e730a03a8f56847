//! The processes of a run, as the launcher and a host's agent both start
//! them: what a process is ([`Launch`]), the program that runs a node, the
//! command with its pipes, log, process group, network namespace and
//! parent-death signal, and what supervision hears of it ([`Ev`]).

use lagnet::graph::{ExitPolicy, RestartLimits};
use serde::{Deserialize, Serialize};
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{ExitStatus, Stdio};
use tokio::io::{AsyncBufReadExt, BufReader};
use tokio::process::{ChildStdin, Command};
use tokio::sync::mpsc;

/// What the supervision hears, per process (by its index in the run's
/// table): from its own pipes, or from the agent of its host.
pub(crate) enum Ev {
    Line(usize, String),
    Exit(usize, ExitDesc),
    /// Started by its host's agent, with that pid (on the agent's machine).
    Spawned(usize, u32),
    SpawnFailed(usize, String),
    /// The link to agent `link` ended: its cleanup (files removed, what
    /// could not be), or why it broke.
    AgentEnded(usize, Result<(i64, Vec<String>), String>),
}

/// How a process ended.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(crate) enum ExitDesc {
    Code(i32),
    Signal(i32),
    WaitFailed(String),
    /// Its host's agent is gone, and with it the news of the process.
    Lost(String),
}

impl ExitDesc {
    pub(crate) fn of(s: std::io::Result<ExitStatus>) -> ExitDesc {
        match s {
            Ok(s) => match (s.code(), s.signal()) {
                (Some(c), _) => ExitDesc::Code(c),
                (None, Some(sig)) => ExitDesc::Signal(sig),
                _ => ExitDesc::WaitFailed("no code and no signal".into()),
            },
            Err(e) => ExitDesc::WaitFailed(e.to_string()),
        }
    }
}

/// One process of a run: a node, or the recorder.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(crate) struct Launch {
    pub name: String,
    /// What it is: a node binary's file name, or `lagnet ...` (the
    /// launcher's own executable).
    pub binary: String,
    pub path: PathBuf,
    pub args: Vec<std::ffi::OsString>,
    /// Environment of its own (a run across hosts: the host's iceoryx2
    /// domain, a bridge's zenoh endpoints).
    pub env: Vec<(String, String)>,
    /// The network namespace it is started in (its host's `netns`).
    pub netns: Option<String>,
    pub policy: ExitPolicy,
    pub restart: RestartLimits,
    /// The host it runs on, when that is not the launcher's: its agent
    /// starts it.
    #[serde(default)]
    pub host: Option<String>,
}

/// Where the namespace `ns` made by `ip netns add` is.
pub(crate) fn netns_path(ns: &str) -> PathBuf {
    Path::new("/var/run/netns").join(ns)
}

/// The program that runs a node of binary `binary`, and the arguments
/// before the node's own: the binary beside the launcher's executable
/// (`bin_dir`) when there is one and the graph has only lagnet's kinds
/// (`own_binaries`: lagnet's node binaries know those and no others, and
/// each reads the whole graph), else the launcher's executable `me`
/// standing in for it (`node --as <binary>`), which knows every kind of
/// its registry (external nodes, a user's kinds).
pub(crate) fn node_program(
    bin_dir: &Path,
    me: &Path,
    binary: &str,
    own_binaries: bool,
) -> (PathBuf, Vec<std::ffi::OsString>) {
    if !own_binaries {
        return (
            me.to_path_buf(),
            vec!["node".into(), "--as".into(), binary.into()],
        );
    }
    let own = bin_dir.join(binary);
    if !binary.contains('/') && own.is_file() {
        (own, Vec::new())
    } else {
        (
            me.to_path_buf(),
            vec!["node".into(), "--as".into(), binary.into()],
        )
    }
}

/// The command that starts `n` (`attempt` > 0: a restart, told so with
/// `--attempt`, its log appended to): stdin and stdout piped, stderr to
/// `<dir>/<name>.log`, in its own process group, in its network
/// namespace, SIGTERM when its parent dies.
pub(crate) fn command(n: &Launch, dir: &Path, attempt: u32) -> Result<Command, String> {
    let log_path = dir.join(format!("{}.log", n.name));
    let log = if attempt == 0 {
        std::fs::File::create(&log_path)
    } else {
        std::fs::OpenOptions::new()
            .append(true)
            .create(true)
            .open(&log_path)
            .and_then(|mut f| {
                use std::io::Write;
                writeln!(f, "--- lagnet: restart {attempt} of this process ---")?;
                Ok(f)
            })
    }
    .map_err(|e| format!("{}: {e}", log_path.display()))?;
    let mut cmd = Command::new(&n.path);
    cmd.args(&n.args);
    cmd.envs(n.env.iter().map(|(k, v)| (k, v)));
    if attempt > 0 {
        cmd.arg("--attempt").arg(attempt.to_string());
    }
    cmd.stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::from(log))
        .kill_on_drop(true);
    let parent = std::process::id() as i32;
    // The host's network namespace, opened here (no allocation after fork)
    // and entered in the child before exec.
    let ns = match &n.netns {
        None => None,
        Some(ns) => Some(
            std::fs::File::open(netns_path(ns))
                .map_err(|e| format!("node {}: network namespace {ns}: {e}", n.name))?,
        ),
    };
    // SAFETY: only async-signal-safe calls between fork and exec (the
    // namespace file moves into the closure: open until the command is
    // spawned and dropped).
    unsafe {
        cmd.pre_exec(move || {
            if let Some(f) = &ns {
                if libc::setns(std::os::fd::AsRawFd::as_raw_fd(f), libc::CLONE_NEWNET) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
            }
            libc::setpgid(0, 0);
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            if libc::getppid() != parent {
                libc::_exit(3); // the launcher died before prctl took effect
            }
            Ok(())
        });
    }
    Ok(cmd)
}

/// Start process `i` of the run (see [`command`]): its stdout lines and
/// its exit go to `tx`. Returns its pid and stdin.
pub(crate) fn spawn_one(
    i: usize,
    n: &Launch,
    dir: &Path,
    attempt: u32,
    tx: &mpsc::UnboundedSender<Ev>,
) -> Result<(u32, Option<ChildStdin>), String> {
    let mut child = command(n, dir, attempt)?
        .spawn()
        .map_err(|e| format!("node {}: cannot start {}: {e}", n.name, n.binary))?;
    let pid = child.id().unwrap_or(0);
    let stdin = child.stdin.take();
    if let Some(out) = child.stdout.take() {
        let tx = tx.clone();
        tokio::spawn(async move {
            let mut lines = BufReader::new(out).lines();
            while let Ok(Some(l)) = lines.next_line().await {
                let _ = tx.send(Ev::Line(i, l));
            }
        });
    }
    let txe = tx.clone();
    tokio::spawn(async move {
        let s = child.wait().await;
        let _ = txe.send(Ev::Exit(i, ExitDesc::of(s)));
    });
    Ok((pid, stdin))
}
