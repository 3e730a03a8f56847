//! The iceoryx2 backend: one pub/sub service and one event service per
//! key (the publisher notifies after every send, so readers sleep in a
//! WaitSet), a per-run file prefix and root directory, and a WaitSet with
//! the subscribers' listeners and a `timerfd` deadline.

use crate::crossing::{Crossing, CrossingPub, CrossingSub, WakeFd};
use crate::{
    full_key, valid_run_id, DeadlineTimer, Doorbell, Limits, Publisher, Reactor, Subscriber,
    Transport, TransportError, Wake, WatchdogTimer,
};
use iceoryx2::config::Config;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe};
use iceoryx2::waitset::WaitSetRunResult;
use iceoryx2_bb_system_types::file_name::FileName;
use iceoryx2_bb_system_types::path::Path;
use lagnet_graph::msg::{Envelope, MAX_MESSAGE_BYTES};
use std::cell::RefCell;
use std::collections::HashMap;
use std::rc::Rc;
use std::time::Duration;

type Ipc = ipc::Service;

fn err(ctx: impl std::fmt::Display, e: impl std::fmt::Debug) -> TransportError {
    TransportError(format!("{ctx}: {e:?}"))
}

/// Root of every run's iceoryx2 files.
pub const ROOT: &str = "/tmp/iceoryx2/lagnet";
/// Size of every subscriber's queue. A reader that falls this far behind
/// loses the oldest samples (safe overflow), which its `lost` count shows.
pub const SUBSCRIBER_BUFFER: usize = 512;

/// The environment variable naming this process's iceoryx2 domain within
/// its run: the host it runs on, when a run spans hosts and this is not
/// the launcher's host. The hosts of one machine (tests, one machine
/// standing in for several) then share nothing through shared memory: each
/// has its own root directory and file prefix, and only their bridges
/// connect them (over zenoh).
pub const DOMAIN_ENV: &str = "LAGNET_IOX_DOMAIN";

/// This process's domain ([`DOMAIN_ENV`]), if it is set to a usable name.
pub fn domain() -> Option<String> {
    std::env::var(DOMAIN_ENV).ok().filter(|d| {
        !d.is_empty()
            && d.len() <= 64
            && d.chars()
                .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_' || c == '-')
    })
}

/// The iceoryx2 file prefix every domain of a run starts with.
pub(crate) fn base_prefix(run: &str) -> String {
    format!("lagnet_{run}_")
}

/// iceoryx2 file prefix of a run (in this process's domain).
pub fn run_prefix(run: &str) -> String {
    match domain() {
        None => base_prefix(run),
        // '.' is in no run id, domain or iceoryx2 name: no other run's or
        // domain's prefix starts with this one
        Some(d) => format!("lagnet_{run}_{d}."),
    }
}

/// Root directory of a run's iceoryx2 files (in this process's domain).
pub fn run_root(run: &str) -> String {
    match domain() {
        None => format!("{ROOT}/{run}/"),
        // '+' is in no run id: the run's other domains sit beside its root
        Some(d) => format!("{ROOT}/{run}+{d}/"),
    }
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

type Listener = iceoryx2::port::listener::Listener<Ipc>;
type Notifier = iceoryx2::port::notifier::Notifier<Ipc>;

/// One process's attachment to a run's bus.
pub struct Bus {
    node: Node<Ipc>,
    name: String,
    limits: Limits,
    run: String,
    config: Config,
    /// This node's own doorbell, once opened ([`Transport::open_doorbell`]).
    doorbell: RefCell<Option<Rc<Listener>>>,
    /// Notifiers of the doorbells this node rings, one per reader node,
    /// shared by all of this node's publishers that ring it.
    bells: RefCell<HashMap<String, Rc<Notifier>>>,
    /// The session for the keys this node exchanges with other hosts
    /// itself, once attached ([`Transport::attach_crossing`]).
    crossing: RefCell<Option<Box<dyn Crossing>>>,
}

/// Name of a node's doorbell event service. Keys are `<node>/<port>`; a
/// leading `_` is not a node name the graph accepts, so none collides.
pub fn doorbell_key(run: &str, node: &str) -> String {
    full_key(run, &format!("_doorbell/{node}"))
}

impl Bus {
    fn attach(run: &str, node_name: &str, limits: Limits) -> Result<Bus, TransportError> {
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
        // A process of this run killed earlier (a node restarted after a
        // crash) left its iceoryx2 node registered: remove its ports before
        // ours are counted against the services' limits. Another process
        // may be removing them at this moment (every periodic node reaps
        // when it checks its publishers' liveness), and then our removal
        // returns at once with the ports still there: list again until no
        // dead node is left (at most 1 s; then go on and let the port
        // creation say what is wrong).
        let until = std::time::Instant::now() + Duration::from_secs(1);
        loop {
            let mut dead = 0usize;
            let _ = Node::<Ipc>::list(&config, |state| {
                if let NodeState::Dead(view) = state {
                    dead += 1;
                    let _ = view.try_remove_stale_resources();
                }
                CallbackProgression::Continue
            });
            if dead == 0 || std::time::Instant::now() >= until {
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        Ok(Bus {
            node,
            name: node_name.to_string(),
            limits,
            run: run.to_string(),
            config,
            doorbell: RefCell::new(None),
            bells: RefCell::new(HashMap::new()),
            crossing: RefCell::new(None),
        })
    }

    /// The event service of `node`'s doorbell: event id i is input i of a
    /// node with `inputs` inputs. Reader and ringers derive `inputs` from
    /// the same graph, so whichever creates the service creates it alike.
    fn doorbell_service(
        &self,
        node: &str,
        inputs: usize,
    ) -> Result<event::PortFactory<Ipc>, TransportError> {
        let key = doorbell_key(&self.run, node);
        let name: ServiceName = key
            .as_str()
            .try_into()
            .map_err(|e| err(format!("service name {key}"), e))?;
        self.node
            .service_builder(&name)
            .event()
            .event_id_max_value(inputs.max(1) - 1)
            .max_notifiers(inputs + 4)
            .max_listeners(2)
            .max_nodes(inputs + 6)
            .open_or_create()
            .map_err(|e| err(format!("doorbell {key}"), e))
    }

    fn bell(&self, d: &Doorbell) -> Result<Rc<Notifier>, TransportError> {
        if let Some(n) = self.bells.borrow().get(&d.node) {
            return Ok(n.clone());
        }
        let n = Rc::new(
            self.doorbell_service(&d.node, d.inputs)?
                .notifier_builder()
                .create()
                .map_err(|e| err(format!("doorbell notifier of {}", d.node), e))?,
        );
        self.bells.borrow_mut().insert(d.node.clone(), n.clone());
        Ok(n)
    }

    fn services(&self, rel: &str) -> Result<Services, TransportError> {
        let key = full_key(&self.run, rel);
        let name: ServiceName = key
            .as_str()
            .try_into()
            .map_err(|e| err(format!("service name {key}"), e))?;
        // A tool that joins a live run (the least limits) opens what the
        // run's processes created and creates nothing: a service it
        // created would have its limits, too small for the nodes that
        // open it later.
        let tool = self.limits == Limits::minimal();
        let not_yet = |what: &str, e: &dyn std::fmt::Debug| {
            TransportError(format!(
                "{what} {key}: not (yet) created by the run's processes ({e:?})"
            ))
        };
        let ps = self
            .node
            .service_builder(&name)
            .publish_subscribe::<[u8]>()
            .max_publishers(self.limits.publishers)
            .max_subscribers(self.limits.subscribers)
            .max_nodes(self.limits.nodes)
            .subscriber_max_buffer_size(SUBSCRIBER_BUFFER)
            .history_size(0)
            .enable_safe_overflow(true);
        let ps = if tool {
            ps.open().map_err(|e| not_yet("pub/sub service", &e))?
        } else {
            ps.open_or_create()
                .map_err(|e| err(format!("pub/sub service {key}"), e))?
        };
        let ev = self
            .node
            .service_builder(&name)
            .event()
            // lagnet notifies with the default id 0 only; the listener resets
            // one counter per possible id on every read, so the default range
            // (0..=255) cost ~2 us per wake-up (a quarter of a channel's CPU).
            .event_id_max_value(0)
            .max_notifiers(self.limits.publishers)
            .max_listeners(self.limits.subscribers)
            .max_nodes(self.limits.nodes);
        let ev = if tool {
            ev.open().map_err(|e| not_yet("event service", &e))?
        } else {
            ev.open_or_create()
                .map_err(|e| err(format!("event service {key}"), e))?
        };
        Ok((ps, ev))
    }

    fn make_publisher(&self, rel: &str, ring: &[Doorbell]) -> Result<Pub, TransportError> {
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
        let events = ev;
        let mut rings = Vec::new();
        for d in ring {
            if d.input >= d.inputs {
                return Err(TransportError(format!(
                    "publisher {key}: doorbell of {} names input {} of {}",
                    d.node, d.input, d.inputs
                )));
            }
            rings.push((self.bell(d)?, EventId::new(d.input)));
        }
        let mirror = match &*self.crossing.borrow() {
            Some(c) => c.mirror(rel)?,
            None => None,
        };
        Ok(Pub {
            publisher,
            notifier,
            events,
            rings,
            mirror,
            buf: Vec::with_capacity(256),
            key,
            sent: 0,
        })
    }

    fn make_subscriber(&self, rel: &str, wakes: bool) -> Result<Sub, TransportError> {
        let key = full_key(&self.run, rel);
        if let Some(c) = &*self.crossing.borrow() {
            // read from the other host's writer itself: no iceoryx2 port
            // (the bridge may bring the same key into this host's bus for
            // the recorder; this node must not read it twice)
            if let Some(x) = c.subscriber(rel, wakes)? {
                return Ok(Sub {
                    port: SubPort::Crossing(x),
                    key,
                });
            }
        }
        let (ps, ev) = self.services(rel)?;
        let subscriber = ps
            .subscriber_builder()
            .buffer_size(SUBSCRIBER_BUFFER)
            .create()
            .map_err(|e| err(format!("subscriber {key}"), e))?;
        let listener = if wakes {
            Some(
                ev.listener_builder()
                    .create()
                    .map_err(|e| err(format!("listener {key}"), e))?,
            )
        } else {
            None
        };
        Ok(Sub {
            port: SubPort::Iox {
                subscriber,
                listener,
                service: ps,
                config: self.config.clone(),
            },
            key,
        })
    }
}

impl Transport for Bus {
    type Pub = Pub;
    type Sub = Sub;
    const NAME: &'static str = "iceoryx2";

    fn open_sized(run: &str, node: &str, limits: Limits) -> Result<Self, TransportError> {
        Bus::attach(run, node, limits)
    }
    fn run_id(&self) -> &str {
        &self.run
    }
    fn publisher_ringing(&self, rel: &str, ring: &[Doorbell]) -> Result<Pub, TransportError> {
        self.make_publisher(rel, ring)
    }
    fn open_doorbell(&self, inputs: usize) -> Result<(), TransportError> {
        let l = self
            .doorbell_service(&self.name, inputs)?
            .listener_builder()
            .create()
            .map_err(|e| err(format!("doorbell listener of {}", self.name), e))?;
        *self.doorbell.borrow_mut() = Some(Rc::new(l));
        Ok(())
    }
    fn subscriber(&self, rel: &str) -> Result<Sub, TransportError> {
        self.make_subscriber(rel, true)
    }
    fn polled_subscriber(&self, rel: &str) -> Result<Sub, TransportError> {
        if self.doorbell.borrow().is_some()
            && self
                .crossing
                .borrow()
                .as_ref()
                .is_some_and(|c| c.reads().iter().any(|k| k == rel))
        {
            // an input of an event-driven reader that no local publisher
            // rings: its arrivals from the other host wake the reactor
            return self.make_subscriber(rel, true);
        }
        self.make_subscriber(rel, false)
    }
    fn attach_crossing(&self, crossing: Box<dyn Crossing>) -> Result<(), TransportError> {
        let mut c = self.crossing.borrow_mut();
        if c.is_some() {
            return Err(TransportError(format!(
                "node {}: a crossing session is attached already",
                self.name
            )));
        }
        *c = Some(crossing);
        Ok(())
    }
    fn with_reactor<R>(
        &self,
        subs: &[Sub],
        timer: &DeadlineTimer,
        body: impl FnOnce(&mut dyn Reactor) -> R,
    ) -> Result<R, TransportError> {
        let bell = self.doorbell.borrow().clone();
        let crossing = self.crossing.borrow();
        let wake = crossing.as_ref().map(|c| c.wake());
        with_waitset(subs, bell.as_deref(), wake, timer, |r| body(r))
    }
    fn cleanup(run: &str) -> std::io::Result<usize> {
        crate::remove_run_files(run)
    }
    fn leftovers(run: &str) -> Vec<String> {
        crate::run_files(run)
    }
}

/// Publisher of envelopes on one key.
pub struct Pub {
    publisher: iceoryx2::port::publisher::Publisher<Ipc, [u8], ()>,
    notifier: Notifier,
    /// The key's event service: whether anyone listens on it.
    events: event::PortFactory<Ipc>,
    /// The doorbells of the event-driven readers, with this key's input id.
    rings: Vec<(Rc<Notifier>, EventId)>,
    /// The other host's readers of this key, reached directly.
    mirror: Option<Box<dyn CrossingPub>>,
    buf: Vec<u8>,
    key: String,
    sent: u64,
}

impl Publisher for Pub {
    fn key(&self) -> &str {
        &self.key
    }
    fn send(&mut self, env: &Envelope) -> Result<(), TransportError> {
        let mut buf = std::mem::take(&mut self.buf);
        env.encode_into(&mut buf);
        let r = self.send_bytes(&buf);
        self.buf = buf;
        r
    }
    fn send_raw(&mut self, bytes: &[u8]) -> Result<(), TransportError> {
        self.send_bytes(bytes)
    }
    fn sent(&self) -> u64 {
        self.sent
    }
}

impl Pub {
    fn send_bytes(&mut self, bytes: &[u8]) -> Result<(), TransportError> {
        // the other host's readers first: their path is the long one
        if let Some(m) = &mut self.mirror {
            m.put(bytes)?;
        }
        let sample = self
            .publisher
            .loan_slice_uninit(bytes.len())
            .map_err(|e| err(format!("loan on {}", self.key), e))?;
        let sample = sample.write_from_slice(bytes);
        sample
            .send()
            .map_err(|e| err(format!("send on {}", self.key), e))?;
        // Listeners of the key itself (tools). None, as in most runs: not
        // even the notifier's walk over its listener slots (one counter in
        // shared memory says so; a tool attaching meanwhile is woken by
        // the next message).
        if self.events.dynamic_config().number_of_listeners() > 0 {
            self.notifier
                .notify()
                .map_err(|e| err(format!("notify on {}", self.key), e))?;
        }
        // A doorbell already rung and not yet read costs no syscall either:
        // a burst to one reader wakes it once.
        for (n, id) in &self.rings {
            n.notify_with_custom_event_id(*id)
                .map_err(|e| err(format!("doorbell on {}", self.key), e))?;
        }
        self.sent += 1;
        Ok(())
    }
}

/// Subscriber of envelopes on one key.
pub struct Sub {
    port: SubPort,
    key: String,
}

// One per subscription, read on every receive: the iceoryx2 variant stays
// inline (boxing it would add a pointer chase to the hot path for no
// memory that matters).
#[allow(clippy::large_enum_variant)]
enum SubPort {
    Iox {
        subscriber: iceoryx2::port::subscriber::Subscriber<Ipc, [u8], ()>,
        /// `None` for a polled subscriber: nothing wakes for it, and a
        /// publisher whose key has no listener notifies no one (no syscall).
        listener: Option<Listener>,
        service: publish_subscribe::PortFactory<Ipc, [u8], ()>,
        config: Config,
    },
    /// Read from the other host's writer through the node's crossing.
    Crossing(Box<dyn CrossingSub>),
}

impl Sub {
    fn listener(&self) -> Option<&Listener> {
        match &self.port {
            SubPort::Iox { listener, .. } => listener.as_ref(),
            SubPort::Crossing(_) => None,
        }
    }

    /// Does this subscriber read from another host through the node's
    /// crossing session?
    pub fn crosses(&self) -> bool {
        matches!(self.port, SubPort::Crossing(_))
    }
}

impl Subscriber for Sub {
    fn key(&self) -> &str {
        &self.key
    }

    fn publishers(&self) -> Result<usize, TransportError> {
        let (service, config) = match &self.port {
            SubPort::Iox {
                service, config, ..
            } => (service, config),
            SubPort::Crossing(x) => return x.publishers(),
        };
        // A process killed with SIGKILL leaves its node registered: reap
        // the dead nodes of the run first, so their ports stop counting.
        Node::<Ipc>::list(config, |state| {
            if let NodeState::Dead(view) = state {
                let _ = view.try_remove_stale_resources();
            }
            CallbackProgression::Continue
        })
        .map_err(|e| err(format!("listing the nodes of {}", self.key), e))?;
        Ok(service.dynamic_config().number_of_publishers())
    }

    fn live_publishers(&self) -> Result<usize, TransportError> {
        // Each publisher port records the node that created it, and the
        // node id the process that created the node: probe that process
        // (signal 0). A process killed with SIGKILL leaves its port
        // registered until someone reaps it; this sees it dead at once.
        let service = match &self.port {
            SubPort::Iox { service, .. } => service,
            SubPort::Crossing(x) => return x.live_publishers(),
        };
        let mut n = 0;
        service.dynamic_config().list_publishers(|d| {
            let alive = match d.node_id.pid::<Ipc>() {
                // SAFETY: kill with signal 0 only checks that the process exists.
                Ok(pid) => {
                    let r = unsafe { libc::kill(pid.value(), 0) };
                    r == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
                }
                Err(_) => true, // unknown: do not call it dead
            };
            n += usize::from(alive);
            CallbackProgression::Continue
        });
        Ok(n)
    }

    fn drain(&self, f: &mut dyn FnMut(&[u8])) -> Result<usize, TransportError> {
        // The reactor resets the wake-up of the listeners that fired (before
        // this runs), so a message that arrives meanwhile wakes it again.
        let subscriber = match &self.port {
            SubPort::Iox { subscriber, .. } => subscriber,
            SubPort::Crossing(x) => return x.drain(f),
        };
        let mut n = 0;
        while let Some(s) = subscriber
            .receive()
            .map_err(|e| err(format!("receive on {}", self.key), e))?
        {
            f(s.payload());
            n += 1;
        }
        Ok(n)
    }
}

/// A WaitSet with every subscriber's listener and one deadline timer.
/// The WaitSet's callback consumes the events of exactly the listeners
/// that fired (one read each; resetting all of them after every wake-up
/// was a quarter of a 16-route channel's CPU); the readers then drain
/// every subscriber, which costs a few atomic loads when one is empty.
pub struct IoxReactor<'a, 'g> {
    ws: &'a WaitSet<Ipc>,
    timer: &'a DeadlineTimer,
    /// The timer's guard: a wake-up from it is acknowledged (read), one
    /// from anything else leaves the timer armed and costs no read.
    timer_guard: &'g WaitSetGuard<'a, 'a, Ipc>,
    /// The listeners attached, in the order of `guards`, with the index
    /// of their subscriber.
    listeners: &'g [(usize, &'a Listener)],
    guards: &'g [WaitSetGuard<'a, 'a, Ipc>],
    /// The node's doorbell and its guard: its event ids are input indices.
    bell: Option<(&'a Listener, &'g WaitSetGuard<'a, 'a, Ipc>)>,
    /// The crossing's wake-up and its guard, and the subscribers it feeds
    /// with their index.
    wake: Option<(&'a WakeFd, &'g WaitSetGuard<'a, 'a, Ipc>)>,
    crossers: &'g [(usize, &'a dyn CrossingSub)],
    ready: Vec<usize>,
    /// The sweep's watchdog and its guard (a reactor with listeners): it
    /// wakes a wait that nothing else woke for [`IDLE_SWEEP_NS`].
    sweep: Option<(&'a WatchdogTimer, &'g WaitSetGuard<'a, 'a, Ipc>)>,
    /// When the listeners were last read whether or not they fired (ns).
    last_sweep: u64,
}

/// How often a reactor with listeners reads all of them whether or not
/// they fired, and so the longest it sleeps. iceoryx2 0.10's event loses
/// its wake-up when a notification lands between the listener's reset of
/// its state and its drain: the state stays "notified" with nothing in
/// the socket, every later notifier sees "notified" and sends nothing,
/// and the listener never fires again, though its event bits keep being
/// set (a 40 s formation run on CI: the channel stopped receiving at
/// 19 s; `doorbell_wakes_under_contention` loses a third of its messages
/// without this). Reading the listener resets that state and returns the
/// bits, so a sweep turns a lost wake-up into one at most this late.
///
/// A reactor sweeps at the first wake-up this long after its last sweep,
/// whatever woke it (a tick, another input: a vDSO clock read per
/// wake-up), and a watchdog of its own ([`WatchdogTimer`], pushed forward
/// at each sweep) wakes it when nothing else did for [`IDLE_SWEEP_NS`].
/// Neither a wait timeout nor a periodic timer: see the watchdog for what
/// each cost.
pub const SWEEP_NS: u64 = 1_000_000;

/// How long a reactor that nothing wakes sleeps at most before it sweeps
/// ([`SWEEP_NS`]): the longest a lost wake-up waits on a node that has
/// nothing else to do.
pub const IDLE_SWEEP_NS: u64 = 4_000_000;

impl Reactor for IoxReactor<'_, '_> {
    fn wait(&mut self, timeout: Duration) -> Result<Wake, TransportError> {
        let (listeners, guards, bell) = (self.listeners, self.guards, self.bell);
        let (wake, crossers) = (self.wake, self.crossers);
        let ready = &mut self.ready;
        ready.clear();
        let timer_guard = self.timer_guard;
        let mut timer_fired = false;
        let sweep = self.sweep;
        let mut sweep_due = false;
        let r = self.ws.wait_and_process_once_with_timeout(
            |id| {
                if id.has_event_from(timer_guard) {
                    timer_fired = true;
                } else if sweep.is_some_and(|(_, g)| id.has_event_from(g)) {
                    sweep_due = true;
                } else if let Some((w, _)) = wake.filter(|(_, g)| id.has_event_from(g)) {
                    // reset before reading the marks: an arrival after
                    // its mark was read signals again
                    w.reset();
                    for &(i, x) in crossers {
                        if x.take_rung() && !ready.contains(&i) {
                            ready.push(i);
                        }
                    }
                } else if let Some((l, _)) = bell.filter(|(_, g)| id.has_event_from(g)) {
                    let _ = l.try_wait(|a| {
                        let i = a.id.as_value();
                        if !ready.contains(&i) {
                            ready.push(i);
                        }
                    });
                } else if let Some(k) = guards.iter().position(|g| id.has_event_from(g)) {
                    let (sub, l) = listeners[k];
                    let _ = l.try_wait(|_| {});
                    if !ready.contains(&sub) {
                        ready.push(sub);
                    }
                }
                CallbackProgression::Continue
            },
            timeout,
        );
        if timer_fired {
            self.timer.acknowledge();
        }
        if let Some((t, _)) = sweep {
            if sweep_due {
                t.acknowledge();
            }
            let now = crate::monotonic_ns();
            if now.saturating_sub(self.last_sweep) >= SWEEP_NS {
                self.last_sweep = now;
                t.push().map_err(|e| err("sweep watchdog", e))?;
                if let Some((l, _)) = bell {
                    let _ = l.try_wait(|a| {
                        let i = a.id.as_value();
                        if !ready.contains(&i) {
                            ready.push(i);
                        }
                    });
                }
                for &(sub, l) in listeners {
                    if !ready.contains(&sub) && l.try_wait(|_| {}).unwrap_or(0) > 0 {
                        ready.push(sub);
                    }
                }
            }
        }
        match r {
            Ok(WaitSetRunResult::Interrupt) | Ok(WaitSetRunResult::TerminationRequest) => {
                Ok(Wake::Interrupted)
            }
            Ok(_) => Ok(Wake::Ready),
            Err(e) => Err(err("waitset", e)),
        }
    }

    fn ready(&self) -> &[usize] {
        &self.ready
    }
}

/// Build a WaitSet over `subs` and `timer`, and run `body` with it.
fn with_waitset<R>(
    subs: &[Sub],
    bell: Option<&Listener>,
    wake: Option<&WakeFd>,
    timer: &DeadlineTimer,
    body: impl FnOnce(&mut IoxReactor) -> R,
) -> Result<R, TransportError> {
    // (made before the WaitSet, which borrows it)
    let sweep_timer = if bell.is_some() || subs.iter().any(|s| s.listener().is_some()) {
        Some(WatchdogTimer::new(IDLE_SWEEP_NS).map_err(|e| err("sweep timer", e))?)
    } else {
        None
    };
    let ws = WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .map_err(|e| err("waitset", e))?;
    let mut guards = Vec::new();
    let mut listeners = Vec::new();
    let mut crossers: Vec<(usize, &dyn CrossingSub)> = Vec::new();
    for (i, s) in subs.iter().enumerate() {
        if let SubPort::Crossing(x) = &s.port {
            crossers.push((i, x.as_ref()));
        }
        if let Some(l) = s.listener() {
            guards.push(
                ws.attach_notification(l)
                    .map_err(|e| err(format!("attach {}", s.key), e))?,
            );
            listeners.push((i, l));
        }
    }
    let timer_guard = ws
        .attach_notification(timer)
        .map_err(|e| err("attach timer", e))?;
    let wake = wake.filter(|_| !crossers.is_empty());
    let wake_guard = match wake {
        Some(w) => Some(
            ws.attach_notification(w)
                .map_err(|e| err("attach crossing wake-up", e))?,
        ),
        None => None,
    };
    let bell_guard = match bell {
        Some(l) => Some(
            ws.attach_notification(l)
                .map_err(|e| err("attach doorbell", e))?,
        ),
        None => None,
    };
    let sweep_guard = match &sweep_timer {
        Some(t) => Some(
            ws.attach_notification(t)
                .map_err(|e| err("attach sweep timer", e))?,
        ),
        None => None,
    };
    let mut r = IoxReactor {
        ws: &ws,
        timer,
        timer_guard: &timer_guard,
        listeners: &listeners,
        guards: &guards,
        bell: bell.zip(bell_guard.as_ref()),
        wake: wake.zip(wake_guard.as_ref()),
        crossers: &crossers,
        ready: Vec::with_capacity(subs.len()),
        sweep: sweep_timer.as_ref().zip(sweep_guard.as_ref()),
        last_sweep: crate::monotonic_ns(),
    };
    let out = body(&mut r);
    drop(r);
    drop(sweep_guard);
    drop(wake_guard);
    drop(bell_guard);
    drop(timer_guard);
    drop(guards);
    Ok(out)
}
