//! What a run across hosts needs that is not zenoh itself, so that a
//! lagnet built without the `zenoh` feature still sweeps and cleans what
//! one built with it left, and the launcher prepares a run's sessions
//! without linking zenoh: the environment that configures a node's or a
//! bridge's session, the run's credentials (zenoh's user/password
//! dictionary), and the rendezvous directories (`/tmp/lagnet-zenoh/<run>/`)
//! in which a run's sessions on one host find each other.
//! `lagnet-transport-zenoh` re-exports all of it.

use crate::{valid_run_id, TransportError};
use std::path::{Path, PathBuf};

fn err(ctx: impl std::fmt::Display, e: impl std::fmt::Display) -> TransportError {
    TransportError(format!("{ctx}: {e}"))
}

/// Root of the runs' rendezvous directories.
pub const ROOT: &str = "/tmp/lagnet-zenoh";

/// Remove the rendezvous directories of runs that have no live process
/// (a test or launcher killed before its cleanup); returns their run ids.
pub fn sweep_stale_runs() -> Vec<String> {
    let mut swept = Vec::new();
    for e in std::fs::read_dir(ROOT).into_iter().flatten().flatten() {
        let run = e.file_name().to_string_lossy().to_string();
        if valid_run_id(&run)
            && !crate::run_is_claimed(&run)
            && crate::processes_of_run(&run).is_empty()
            && std::fs::remove_dir_all(e.path()).is_ok()
        {
            swept.push(run);
        }
    }
    swept
}

/// The rendezvous directory of a run.
pub fn run_dir(run: &str) -> PathBuf {
    Path::new(ROOT).join(run)
}

/// Remove run `run`'s rendezvous directory; returns how many session
/// files it held.
pub fn cleanup(run: &str) -> std::io::Result<usize> {
    let dir = run_dir(run);
    if !dir.exists() {
        return Ok(0);
    }
    let n = std::fs::read_dir(&dir)?.count();
    std::fs::remove_dir_all(&dir)?;
    Ok(n)
}

/// Run `run`'s rendezvous directory, if it is still there.
pub fn leftovers(run: &str) -> Vec<String> {
    let dir = run_dir(run);
    if dir.exists() {
        vec![dir.display().to_string()]
    } else {
        Vec::new()
    }
}

/// The endpoints a session listens on (comma-separated; default: a free
/// loopback port).
pub const LISTEN_ENV: &str = "LAGNET_ZENOH_LISTEN";
/// The endpoints a session connects to (comma-separated).
pub const CONNECT_ENV: &str = "LAGNET_ZENOH_CONNECT";

/// The keys a node exchanges with other hosts itself
/// (`crossing = "direct"` in the graph's `[hosts]`), from its environment:
/// comma-separated run-relative keys.
pub const DIRECT_PUTS_ENV: &str = "LAGNET_DIRECT_PUTS";
/// See [`DIRECT_PUTS_ENV`]: the keys it reads from another host's writer.
pub const DIRECT_READS_ENV: &str = "LAGNET_DIRECT_READS";

/// The credentials of a run's sessions (zenoh's user/password
/// authentication, checked when a link opens): a session proves `user` and
/// `password` to the peers it connects to, and accepts only the peers that
/// prove one of the pairs in `dictionary` (a file of `user:password`
/// lines). The launcher makes one secret per run and gives it to the run's
/// bridges, so a session that was not told it (a stranger on the network,
/// another run) cannot open a link, publish or subscribe.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Auth {
    pub user: String,
    pub password: String,
    pub dictionary: PathBuf,
}

impl Auth {
    /// From `LAGNET_ZENOH_USER`, `LAGNET_ZENOH_PASSWORD` and
    /// `LAGNET_ZENOH_PEERS` (the dictionary), when all three are set.
    pub fn from_env() -> Option<Auth> {
        let get = |k: &str| std::env::var(k).ok().filter(|v| !v.is_empty());
        Some(Auth {
            user: get("LAGNET_ZENOH_USER")?,
            password: get("LAGNET_ZENOH_PASSWORD")?,
            dictionary: get("LAGNET_ZENOH_PEERS")?.into(),
        })
    }

    /// A fresh secret for run `run`, its dictionary written to `dictionary`
    /// (readable by its owner only).
    pub fn generate(run: &str, dictionary: &Path) -> Result<Auth, TransportError> {
        let mut bytes = [0u8; 16];
        use std::io::Read;
        std::fs::File::open("/dev/urandom")
            .and_then(|mut f| f.read_exact(&mut bytes))
            .map_err(|e| err("/dev/urandom", e))?;
        let password: String = bytes.iter().map(|b| format!("{b:02x}")).collect();
        let user = format!("lagnet-{run}");
        use std::os::unix::fs::OpenOptionsExt;
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .truncate(true)
            .write(true)
            .mode(0o600)
            .open(dictionary)
            .map_err(|e| err(dictionary.display(), e))?;
        use std::io::Write;
        writeln!(f, "{user}:{password}").map_err(|e| err(dictionary.display(), e))?;
        Ok(Auth {
            user,
            password,
            dictionary: dictionary.to_path_buf(),
        })
    }

    /// The environment that hands these credentials to a process.
    pub fn env(&self) -> Vec<(String, String)> {
        vec![
            ("LAGNET_ZENOH_USER".into(), self.user.clone()),
            ("LAGNET_ZENOH_PASSWORD".into(), self.password.clone()),
            (
                "LAGNET_ZENOH_PEERS".into(),
                self.dictionary.display().to_string(),
            ),
        ]
    }
}
