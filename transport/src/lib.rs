//! lagnet's transport: typed publish/subscribe of [`Envelope`]s behind the
//! [`Transport`] trait, with iceoryx2 shared memory as the backend on one
//! host ([`iox`]). `tests/conformance.rs` holds the behaviour every backend
//! must show, written once, generic over the trait.
//!
//! - Keys are zenoh-style, `lagnet/<run>/<node>/<signal>`; a pub/sub service
//!   and an event service share each key's name. The publisher notifies the
//!   event service after every send, so event-driven readers (channels)
//!   sleep in a WaitSet instead of polling (IPC-FACTS: 8-12 us round trip
//!   p50). Periodic readers use polled subscribers, which have no listener:
//!   they drain at their own ticks and no message wakes them for nothing.
//! - Every run uses its own iceoryx2 file prefix and root directory, so
//!   concurrent runs (parallel tests) never see each other's services, and
//!   [`cleanup_run`] can remove everything a run left.
//! - iceoryx2's epoll wait rounds timeouts up to whole milliseconds; loop
//!   deadlines are therefore kept by a Linux `timerfd` armed at the absolute
//!   CLOCK_MONOTONIC deadline and attached to the same WaitSet.

pub mod capacity;
mod claim;
pub mod crossing;
pub mod hosts;
mod iox;
mod timer;

pub use claim::{claim_run, run_claim_path, run_is_claimed, ClaimError, FileLock};
pub use crossing::{Crossing, CrossingPub, CrossingSub, WakeFd};
pub use iox::{
    domain, doorbell_key, run_config, run_prefix, run_root, Bus, IoxReactor, Pub, Sub, DOMAIN_ENV,
    ROOT, SUBSCRIBER_BUFFER,
};
pub use timer::{clock_offset_ns, monotonic_ns, DeadlineTimer, WatchdogTimer, CLOCK_OFFSET_ENV};

use lagnet_graph::msg::Envelope;
use std::time::Duration;

/// Transport failure, with the key it concerns.
#[derive(Debug)]
pub struct TransportError(pub String);

impl std::fmt::Display for TransportError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}
impl std::error::Error for TransportError {}

/// Is `run` a usable run id (it becomes part of file names and keys)?
pub fn valid_run_id(run: &str) -> bool {
    !run.is_empty() && run.len() <= 48 && run.chars().all(|c| c.is_ascii_alphanumeric() || c == '-')
}

/// Full key of a run-relative key.
pub fn full_key(run: &str, rel: &str) -> String {
    format!("lagnet/{run}/{rel}")
}

/// A publish/subscribe backend: one process's attachment to a run's bus.
///
/// Contract (checked by `tests/conformance.rs` for every backend):
/// - messages of one publisher reach every subscriber of the key in the
///   order sent, none lost while the reader keeps within its buffer;
/// - runs are isolated: the same key in another run is another topic;
/// - a subscriber that joins late receives what is sent after it joined;
/// - a reactor wakes when a message arrives on any of its (non-polled)
///   subscribers and at the deadline of its timer, and reports signals as
///   `Interrupted`; a message on a polled subscriber wakes no one, but is
///   there at the next drain;
/// - [`Subscriber::publishers`] counts live publishers: a publisher whose
///   process died stops counting.
pub trait Transport: Sized {
    type Pub: Publisher;
    type Sub: Subscriber;
    /// Backend name, for reports.
    const NAME: &'static str;
    /// Attach process-local node `node` to run `run`, with the default limits.
    fn open(run: &str, node: &str) -> Result<Self, TransportError> {
        Self::open_sized(run, node, Limits::default())
    }
    /// Attach with the run's per-key limits (the same in every process).
    fn open_sized(run: &str, node: &str, limits: Limits) -> Result<Self, TransportError>;
    fn run_id(&self) -> &str;
    /// A publisher of the run-relative key `rel`.
    fn publisher(&self, rel: &str) -> Result<Self::Pub, TransportError> {
        self.publisher_ringing(rel, &[])
    }
    /// A publisher of `rel` that, after each send, also rings the doorbell
    /// of each reader in `ring` with that reader's input index of `rel`.
    fn publisher_ringing(&self, rel: &str, ring: &[Doorbell]) -> Result<Self::Pub, TransportError>;
    /// Open this node's doorbell (`inputs` = its number of inputs): from
    /// now on its reactors also wake when a publisher rings it, and
    /// [`Reactor::ready`] names the rung inputs. An event-driven node with
    /// many inputs reads them all through polled subscribers and its one
    /// doorbell: a burst of arrivals on any number of keys costs it one
    /// wake-up, where a listener per key cost one system call per key.
    fn open_doorbell(&self, inputs: usize) -> Result<(), TransportError>;
    /// A subscriber of the run-relative key `rel`: a message on it wakes a
    /// reactor that holds it (event-driven readers: channels, tools).
    fn subscriber(&self, rel: &str) -> Result<Self::Sub, TransportError>;
    /// A subscriber that wakes no one: its owner drains it on its own
    /// schedule (periodic nodes at their ticks, the recorder). Messages
    /// queue in it as in any subscriber; publishers of a key that only
    /// polled subscribers read skip the wake-up altogether.
    fn polled_subscriber(&self, rel: &str) -> Result<Self::Sub, TransportError>;
    /// Run `body` with a reactor over `subs` and `timer`.
    fn with_reactor<R>(
        &self,
        subs: &[Self::Sub],
        timer: &DeadlineTimer,
        body: impl FnOnce(&mut dyn Reactor) -> R,
    ) -> Result<R, TransportError>;
    /// Attach another transport's session for the keys this node
    /// exchanges with other hosts itself ([`crossing`]): publishers and
    /// subscribers made afterwards on its keys use it. Backends that are
    /// not a host's local bus refuse.
    fn attach_crossing(&self, _crossing: Box<dyn Crossing>) -> Result<(), TransportError> {
        Err(TransportError(format!(
            "the {} backend takes no crossing session",
            Self::NAME
        )))
    }
    /// Remove what run `run` left on this host once it is over; returns
    /// the number of resources removed.
    fn cleanup(run: &str) -> std::io::Result<usize>;
    /// Resources of run `run` still present (must be none after cleanup).
    fn leftovers(run: &str) -> Vec<String>;
}

/// Publisher of envelopes on one key.
pub trait Publisher {
    fn key(&self) -> &str;
    /// Encode, send, and wake the readers.
    fn send(&mut self, env: &Envelope) -> Result<(), TransportError>;
    /// Send bytes as they are: an encoded envelope (a node that forwards
    /// what it received, or encoded once for sending and logging), or
    /// anything at all (tests and fault injection: a node must survive it).
    fn send_raw(&mut self, bytes: &[u8]) -> Result<(), TransportError>;
    /// Messages sent so far.
    fn sent(&self) -> u64;
}

/// Subscriber of envelopes on one key.
pub trait Subscriber {
    fn key(&self) -> &str;
    /// Hand every queued message to `f`; returns how many there were.
    fn drain(&self, f: &mut dyn FnMut(&[u8])) -> Result<usize, TransportError>;
    /// Live publishers of the key (after reaping those of dead processes).
    fn publishers(&self) -> Result<usize, TransportError>;
    /// Publishers of the key whose process is alive, from the registry
    /// alone: no reaping, no listing of the run's nodes (a shared-memory
    /// read and one liveness probe per publisher), so a control loop can
    /// afford it. Default: [`Subscriber::publishers`].
    fn live_publishers(&self) -> Result<usize, TransportError> {
        self.publishers()
    }
}

/// Wait, looking every 5 ms, until each of `subs` in turn counts a
/// publisher, all within `within` (a reader that must not start before
/// its writers on other hosts are known to it). `None` when every one
/// has; else the key of the first that had none when the time was up or
/// `stop()` said so.
pub fn wait_for_publishers<'a, S: Subscriber + ?Sized + 'a>(
    subs: impl IntoIterator<Item = &'a S>,
    within: Duration,
    stop: impl Fn() -> bool,
) -> Result<Option<String>, TransportError> {
    let until = std::time::Instant::now() + within;
    for sub in subs {
        while sub.publishers()? == 0 {
            if std::time::Instant::now() > until || stop() {
                return Ok(Some(sub.key().to_string()));
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    Ok(None)
}

/// Per-key limits of a run's services. Every process of a run opens its
/// services with the same limits (the launcher derives them from the
/// graph, [`Limits::for_fan_out`]); the backend sizes its shared memory
/// from them, so they are kept as small as the graph allows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Subscribers of one key.
    pub subscribers: usize,
    /// Publishers of one key.
    pub publishers: usize,
    /// Processes (nodes) attached to one key.
    pub nodes: usize,
}

impl Default for Limits {
    /// What a run without a graph (tests, benchmarks) gets.
    fn default() -> Self {
        Limits::for_fan_out(6)
    }
}

impl Limits {
    /// Readers a run adds to every key besides the graph's own: the
    /// recorder and two live tools (`lagnet topic echo`, a bridge).
    pub const EXTRA_READERS: usize = 3;

    /// Limits for a graph whose busiest key has `readers` readers: those,
    /// plus [`Limits::EXTRA_READERS`]; two publishers (the node, and a
    /// fault injector in tests).
    pub fn for_fan_out(readers: usize) -> Limits {
        let subscribers = readers + Self::EXTRA_READERS;
        Limits {
            subscribers,
            publishers: 2,
            nodes: subscribers + 2,
        }
    }

    /// What a tool that joins a live run asks for: the least, so that it
    /// opens services of any size.
    pub const fn minimal() -> Limits {
        Limits {
            subscribers: 1,
            publishers: 1,
            nodes: 1,
        }
    }
}

/// A reader to wake: event-driven node `node`, for which the key is input
/// `input` of its `inputs` inputs.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Doorbell {
    pub node: String,
    pub input: usize,
    pub inputs: usize,
}

impl Doorbell {
    /// The doorbells of a key's event-driven readers, as
    /// `Graph::event_readers_of` lists them: what its publisher rings.
    pub fn of_readers(readers: Vec<(String, usize, usize)>) -> Vec<Doorbell> {
        readers
            .into_iter()
            .map(|(node, input, inputs)| Doorbell {
                node,
                input,
                inputs,
            })
            .collect()
    }
}

/// Why [`Reactor::wait`] returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wake {
    /// Something may be ready (a message, the timer, or the timeout).
    Ready,
    /// A signal interrupted the wait.
    Interrupted,
}

/// Sleeps until a message arrives, the timer fires, or a timeout passes.
pub trait Reactor {
    fn wait(&mut self, timeout: Duration) -> Result<Wake, TransportError>;
    /// Indices (into the reactor's subscribers) of those whose arrivals
    /// woke the last [`Reactor::wait`], each once, their wake-up consumed:
    /// an event-driven reader drains just these. Polled subscribers never
    /// appear; a subscriber may appear with nothing left to read.
    fn ready(&self) -> &[usize];
}

/// Run-relative helpers on the iceoryx2 backend that the launcher uses.
pub fn cleanup_run(run: &str) -> std::io::Result<usize> {
    <Bus as Transport>::cleanup(run)
}

/// Removes a run's files ([`cleanup_run`]) when dropped, and so also when
/// the code holding it panics: a bench or a tool that opens a run of its
/// own holds one from the run's first file on (declared before its `Bus`,
/// so the bus is dropped first), and a failed assertion leaves nothing in
/// /dev/shm.
pub struct RunFilesGuard(String);

impl RunFilesGuard {
    pub fn new(run: &str) -> Self {
        RunFilesGuard(run.to_string())
    }
}

impl Drop for RunFilesGuard {
    fn drop(&mut self) {
        let _ = cleanup_run(&self.0);
    }
}

/// Paths of a run still present (for tests: must be empty after a run).
pub fn leftovers(run: &str) -> Vec<String> {
    <Bus as Transport>::leftovers(run)
}

/// The shared-memory segments of a run in /dev/shm (every domain's).
fn shm_files(run: &str) -> Vec<std::path::PathBuf> {
    let prefix = iox::base_prefix(run);
    std::fs::read_dir("/dev/shm")
        .map(|rd| {
            rd.flatten()
                .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
                .map(|e| e.path())
                .collect()
        })
        .unwrap_or_default()
}

/// The root directories of a run's domains: `<ROOT>/<run>/` and, for the
/// other hosts of a run across hosts, `<ROOT>/<run>+<host>/`.
fn run_roots(run: &str) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    let own = std::path::Path::new(ROOT).join(run);
    if own.exists() {
        out.push(own);
    }
    let domains = format!("{run}+");
    if let Ok(rd) = std::fs::read_dir(ROOT) {
        for e in rd.flatten() {
            if e.file_name().to_string_lossy().starts_with(&domains) && e.path().is_dir() {
                out.push(e.path());
            }
        }
    }
    out
}

fn count_files(p: &std::path::Path) -> usize {
    std::fs::read_dir(p)
        .map(|rd| {
            rd.flatten()
                .map(|e| {
                    if e.path().is_dir() {
                        count_files(&e.path())
                    } else {
                        1
                    }
                })
                .sum()
        })
        .unwrap_or(0)
}

/// Remove every file a run left, in all its domains: the root directories
/// and the shared-memory segments in /dev/shm. Returns the number of paths
/// removed.
pub(crate) fn remove_run_files(run: &str) -> std::io::Result<usize> {
    let mut removed = 0;
    for root in run_roots(run) {
        removed += count_files(&root);
        std::fs::remove_dir_all(&root)?;
    }
    for f in shm_files(run) {
        std::fs::remove_file(f)?;
        removed += 1;
    }
    Ok(removed)
}

pub(crate) fn run_files(run: &str) -> Vec<String> {
    let mut out: Vec<String> = run_roots(run)
        .iter()
        .map(|p| p.display().to_string())
        .collect();
    out.extend(shm_files(run).iter().map(|p| p.display().to_string()));
    out
}

/// Run ids that still have files under [`ROOT`] (in any domain).
pub fn runs_on_disk() -> Vec<String> {
    let mut runs: Vec<String> = std::fs::read_dir(ROOT)
        .map(|rd| {
            rd.flatten()
                .filter(|e| e.path().is_dir())
                .map(|e| {
                    let n = e.file_name().to_string_lossy().to_string();
                    n.split('+').next().unwrap_or_default().to_string()
                })
                .collect()
        })
        .unwrap_or_default();
    runs.sort();
    runs.dedup();
    runs
}

/// The command line of a live process, argument by argument.
pub fn cmdline_of(pid: u32) -> Option<Vec<String>> {
    let cmd = std::fs::read(format!("/proc/{pid}/cmdline")).ok()?;
    Some(
        cmd.split(|b| *b == 0)
            .filter(|a| !a.is_empty())
            .map(|a| String::from_utf8_lossy(a).to_string())
            .collect(),
    )
}

/// Pids of live processes whose command line carries `--run <run>`.
pub fn processes_of_run(run: &str) -> Vec<u32> {
    let Ok(rd) = std::fs::read_dir("/proc") else {
        return Vec::new();
    };
    rd.flatten()
        .filter_map(|e| e.file_name().to_string_lossy().parse::<u32>().ok())
        .filter(|pid| {
            cmdline_of(*pid)
                .is_some_and(|args| args.windows(2).any(|w| w[0] == "--run" && w[1] == run))
        })
        .collect()
}

/// Remove the files of every run that has no live process any more (a
/// launcher killed with SIGKILL cannot clean up after itself; the next one
/// does). Returns the run ids swept.
pub fn sweep_stale_runs() -> Vec<String> {
    let mut swept = Vec::new();
    for run in runs_on_disk() {
        // a run claimed by a live launcher may not have started its nodes yet
        if valid_run_id(&run)
            && !run_is_claimed(&run)
            && processes_of_run(&run).is_empty()
            && cleanup_run(&run).is_ok()
        {
            swept.push(run);
        }
    }
    swept
}
