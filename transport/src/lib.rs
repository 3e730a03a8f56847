//! lagnet's transport: typed publish/subscribe of [`Envelope`]s over
//! iceoryx2 shared memory.
//!
//! - Keys are zenoh-style, `lagnet/<run>/<node>/<signal>`; a pub/sub service
//!   and an event service share each key's name. The publisher notifies the
//!   event service after every send, so readers sleep in a WaitSet instead of
//!   polling (IPC-FACTS: 8-12 us round trip p50).
//! - Every run uses its own iceoryx2 file prefix and root directory, so
//!   concurrent runs (parallel tests) never see each other's services, and
//!   [`cleanup_run`] can remove everything a run left.
//! - iceoryx2's epoll wait rounds timeouts up to whole milliseconds; loop
//!   deadlines are therefore kept by a Linux `timerfd` armed at the absolute
//!   CLOCK_MONOTONIC deadline and attached to the same WaitSet.

mod timer;

pub use timer::{monotonic_ns, DeadlineTimer};

use iceoryx2::config::Config;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe};
use iceoryx2::waitset::WaitSetRunResult;
use iceoryx2_bb_system_types::file_name::FileName;
use iceoryx2_bb_system_types::path::Path;
use lagnet::msg::{Envelope, MAX_MESSAGE_BYTES};
use std::time::Duration;

type Ipc = ipc::Service;

/// Root of every run's iceoryx2 files.
pub const ROOT: &str = "/tmp/iceoryx2/lagnet";
/// Size of every subscriber's queue. A reader that falls this far behind
/// loses the oldest samples (safe overflow), which its `lost` count shows.
pub const SUBSCRIBER_BUFFER: usize = 512;

/// Transport failure, with the key it concerns.
#[derive(Debug)]
pub struct TransportError(pub String);

impl std::fmt::Display for TransportError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}
impl std::error::Error for TransportError {}

fn err(ctx: impl std::fmt::Display, e: impl std::fmt::Debug) -> TransportError {
    TransportError(format!("{ctx}: {e:?}"))
}

/// Full key of a run-relative key.
pub fn full_key(run: &str, rel: &str) -> String {
    format!("lagnet/{run}/{rel}")
}

/// iceoryx2 file prefix of a run.
pub fn run_prefix(run: &str) -> String {
    format!("lagnet_{run}_")
}

/// Root directory of a run's iceoryx2 files.
pub fn run_root(run: &str) -> String {
    format!("{ROOT}/{run}/")
}

/// Is `run` a usable run id (it becomes part of file names)?
pub fn valid_run_id(run: &str) -> bool {
    !run.is_empty() && run.len() <= 48 && run.chars().all(|c| c.is_ascii_alphanumeric() || c == '-')
}

/// The iceoryx2 configuration of a run.
pub fn run_config(run: &str) -> Result<Config, TransportError> {
    if !valid_run_id(run) {
        return Err(TransportError(format!(
            "bad run id \"{run}\": use 1-48 letters, digits or '-'"
        )));
    }
    let mut c = Config::default();
    c.global.prefix = FileName::new(run_prefix(run).as_bytes()).map_err(|e| err("prefix", e))?;
    c.global
        .set_root_path(&Path::new(run_root(run).as_bytes()).map_err(|e| err("root path", e))?);
    Ok(c)
}

/// The pub/sub and event services of one key.
type Services = (
    publish_subscribe::PortFactory<Ipc, [u8], ()>,
    event::PortFactory<Ipc>,
);

/// One process's attachment to a run's bus.
pub struct Bus {
    node: Node<Ipc>,
    run: String,
}

impl Bus {
    pub fn open(run: &str, node_name: &str) -> Result<Bus, TransportError> {
        let config = run_config(run)?;
        let name =
            NodeName::new(node_name).map_err(|e| err(format!("node name {node_name}"), e))?;
        let node = NodeBuilder::new()
            .name(&name)
            .config(&config)
            // lagnet installs its own SIGINT/SIGTERM handling (lagnet-runtime).
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Ipc>()
            .map_err(|e| {
                err(
                    format!("creating iceoryx2 node {node_name} for run {run}"),
                    e,
                )
            })?;
        Ok(Bus {
            node,
            run: run.to_string(),
        })
    }

    pub fn run_id(&self) -> &str {
        &self.run
    }

    fn services(&self, rel: &str) -> Result<Services, TransportError> {
        let key = full_key(&self.run, rel);
        let name: ServiceName = key
            .as_str()
            .try_into()
            .map_err(|e| err(format!("service name {key}"), e))?;
        let ps = self
            .node
            .service_builder(&name)
            .publish_subscribe::<[u8]>()
            .max_publishers(2)
            .max_subscribers(8)
            .max_nodes(16)
            .subscriber_max_buffer_size(SUBSCRIBER_BUFFER)
            .history_size(0)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(|e| err(format!("pub/sub service {key}"), e))?;
        let ev = self
            .node
            .service_builder(&name)
            .event()
            .max_notifiers(4)
            .max_listeners(8)
            .max_nodes(16)
            .open_or_create()
            .map_err(|e| err(format!("event service {key}"), e))?;
        Ok((ps, ev))
    }

    pub fn publisher(&self, rel: &str) -> Result<Pub, TransportError> {
        let (ps, ev) = self.services(rel)?;
        let key = full_key(&self.run, rel);
        let publisher = ps
            .publisher_builder()
            .initial_max_slice_len(MAX_MESSAGE_BYTES)
            .create()
            .map_err(|e| err(format!("publisher {key}"), e))?;
        let notifier = ev
            .notifier_builder()
            .create()
            .map_err(|e| err(format!("notifier {key}"), e))?;
        Ok(Pub {
            publisher,
            notifier,
            buf: Vec::with_capacity(256),
            key,
            sent: 0,
        })
    }

    pub fn subscriber(&self, rel: &str) -> Result<Sub, TransportError> {
        let (ps, ev) = self.services(rel)?;
        let key = full_key(&self.run, rel);
        let subscriber = ps
            .subscriber_builder()
            .buffer_size(SUBSCRIBER_BUFFER)
            .create()
            .map_err(|e| err(format!("subscriber {key}"), e))?;
        let listener = ev
            .listener_builder()
            .create()
            .map_err(|e| err(format!("listener {key}"), e))?;
        Ok(Sub {
            subscriber,
            listener,
            key,
        })
    }
}

/// Publisher of envelopes on one key.
pub struct Pub {
    publisher: iceoryx2::port::publisher::Publisher<Ipc, [u8], ()>,
    notifier: iceoryx2::port::notifier::Notifier<Ipc>,
    buf: Vec<u8>,
    key: String,
    pub sent: u64,
}

impl Pub {
    pub fn key(&self) -> &str {
        &self.key
    }

    /// Encode, send, and wake the readers.
    pub fn send(&mut self, env: &Envelope) -> Result<(), TransportError> {
        env.encode_into(&mut self.buf);
        self.send_bytes_inner()
    }

    /// Send raw bytes (tests and fault injection: a node must survive them).
    pub fn send_raw(&mut self, bytes: &[u8]) -> Result<(), TransportError> {
        self.buf.clear();
        self.buf.extend_from_slice(bytes);
        self.send_bytes_inner()
    }

    fn send_bytes_inner(&mut self) -> Result<(), TransportError> {
        let sample = self
            .publisher
            .loan_slice_uninit(self.buf.len())
            .map_err(|e| err(format!("loan on {}", self.key), e))?;
        let sample = sample.write_from_slice(&self.buf);
        sample
            .send()
            .map_err(|e| err(format!("send on {}", self.key), e))?;
        self.notifier
            .notify()
            .map_err(|e| err(format!("notify on {}", self.key), e))?;
        self.sent += 1;
        Ok(())
    }
}

/// Subscriber of envelopes on one key.
pub struct Sub {
    subscriber: iceoryx2::port::subscriber::Subscriber<Ipc, [u8], ()>,
    listener: iceoryx2::port::listener::Listener<Ipc>,
    key: String,
}

impl Sub {
    pub fn key(&self) -> &str {
        &self.key
    }

    /// Hand every queued message to `f`; returns how many there were.
    pub fn drain(&self, mut f: impl FnMut(&[u8])) -> Result<usize, TransportError> {
        // reset the wake-up first, so a message that arrives meanwhile wakes us again
        let _ = self.listener.try_wait(|_| {});
        let mut n = 0;
        while let Some(s) = self
            .subscriber
            .receive()
            .map_err(|e| err(format!("receive on {}", self.key), e))?
        {
            f(s.payload());
            n += 1;
        }
        Ok(n)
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

/// A WaitSet with every subscriber's listener and one deadline timer.
/// The readers drain every subscriber after each wake-up ([`Sub::drain`]
/// also resets its listener), so the WaitSet's callback has nothing to do
/// but let the wait return.
pub struct Reactor<'a> {
    ws: &'a WaitSet<Ipc>,
    timer: &'a DeadlineTimer,
}

impl Reactor<'_> {
    /// Sleep until a message arrives, the timer fires, or `timeout` passes.
    pub fn wait(&mut self, timeout: Duration) -> Result<Wake, TransportError> {
        let r = self
            .ws
            .wait_and_process_once_with_timeout(|_id| CallbackProgression::Continue, timeout);
        self.timer.acknowledge();
        match r {
            Ok(WaitSetRunResult::Interrupt) | Ok(WaitSetRunResult::TerminationRequest) => {
                Ok(Wake::Interrupted)
            }
            Ok(_) => Ok(Wake::Ready),
            Err(e) => Err(err("waitset", e)),
        }
    }
}

/// Build a WaitSet over `subs` and `timer`, and run `body` with it.
pub fn with_reactor<R>(
    subs: &[Sub],
    timer: &DeadlineTimer,
    body: impl FnOnce(&mut Reactor) -> R,
) -> Result<R, TransportError> {
    let ws = WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .map_err(|e| err("waitset", e))?;
    let mut guards = Vec::new();
    for s in subs {
        guards.push(
            ws.attach_notification(&s.listener)
                .map_err(|e| err(format!("attach {}", s.key), e))?,
        );
    }
    guards.push(
        ws.attach_notification(timer)
            .map_err(|e| err("attach timer", e))?,
    );
    let mut r = Reactor { ws: &ws, timer };
    let out = body(&mut r);
    drop(guards);
    Ok(out)
}

/// The shared-memory segments of a run in /dev/shm.
fn shm_files(run: &str) -> Vec<std::path::PathBuf> {
    let prefix = run_prefix(run);
    std::fs::read_dir("/dev/shm")
        .map(|rd| {
            rd.flatten()
                .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
                .map(|e| e.path())
                .collect()
        })
        .unwrap_or_default()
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

/// Remove every file a run left: its root directory and its shared-memory
/// segments in /dev/shm. Returns the number of paths removed.
pub fn cleanup_run(run: &str) -> std::io::Result<usize> {
    let mut removed = 0;
    let root = run_root(run);
    if std::path::Path::new(&root).exists() {
        removed += count_files(std::path::Path::new(&root));
        std::fs::remove_dir_all(&root)?;
    }
    for f in shm_files(run) {
        std::fs::remove_file(f)?;
        removed += 1;
    }
    Ok(removed)
}

/// Paths of a run still present (for tests: must be empty after a run).
pub fn leftovers(run: &str) -> Vec<String> {
    let root = run_root(run);
    let mut out: Vec<String> = if std::path::Path::new(&root).exists() {
        vec![root]
    } else {
        vec![]
    };
    out.extend(shm_files(run).iter().map(|p| p.display().to_string()));
    out
}

/// Run ids that still have files under [`ROOT`].
pub fn runs_on_disk() -> Vec<String> {
    std::fs::read_dir(ROOT)
        .map(|rd| {
            rd.flatten()
                .filter(|e| e.path().is_dir())
                .map(|e| e.file_name().to_string_lossy().to_string())
                .collect()
        })
        .unwrap_or_default()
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
        if valid_run_id(&run) && processes_of_run(&run).is_empty() && cleanup_run(&run).is_ok() {
            swept.push(run);
        }
    }
    swept
}
