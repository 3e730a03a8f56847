//! The iceoryx2 backend: one pub/sub service and one event service per
//! key (the publisher notifies after every send, so readers sleep in a
//! WaitSet), a per-run file prefix and root directory, and a WaitSet with
//! the subscribers' listeners and a `timerfd` deadline.

use crate::{
    full_key, valid_run_id, DeadlineTimer, Publisher, Reactor, Subscriber, Transport,
    TransportError, Wake,
};
use iceoryx2::config::Config;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe};
use iceoryx2::waitset::WaitSetRunResult;
use iceoryx2_bb_system_types::file_name::FileName;
use iceoryx2_bb_system_types::path::Path;
use lagnet::msg::{Envelope, MAX_MESSAGE_BYTES};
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

/// iceoryx2 file prefix of a run.
pub fn run_prefix(run: &str) -> String {
    format!("lagnet_{run}_")
}

/// Root directory of a run's iceoryx2 files.
pub fn run_root(run: &str) -> String {
    format!("{ROOT}/{run}/")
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
    config: Config,
}

impl Bus {
    fn attach(run: &str, node_name: &str) -> Result<Bus, TransportError> {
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
            config,
        })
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

    fn make_publisher(&self, rel: &str) -> Result<Pub, TransportError> {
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

    fn make_subscriber(&self, rel: &str) -> Result<Sub, TransportError> {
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
            service: ps,
            config: self.config.clone(),
            key,
        })
    }
}

impl Transport for Bus {
    type Pub = Pub;
    type Sub = Sub;
    const NAME: &'static str = "iceoryx2";

    fn open(run: &str, node: &str) -> Result<Self, TransportError> {
        Bus::attach(run, node)
    }
    fn run_id(&self) -> &str {
        &self.run
    }
    fn publisher(&self, rel: &str) -> Result<Pub, TransportError> {
        self.make_publisher(rel)
    }
    fn subscriber(&self, rel: &str) -> Result<Sub, TransportError> {
        self.make_subscriber(rel)
    }
    fn with_reactor<R>(
        &self,
        subs: &[Sub],
        timer: &DeadlineTimer,
        body: impl FnOnce(&mut dyn Reactor) -> R,
    ) -> Result<R, TransportError> {
        with_waitset(subs, timer, |r| body(r))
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
    notifier: iceoryx2::port::notifier::Notifier<Ipc>,
    buf: Vec<u8>,
    key: String,
    sent: u64,
}

impl Publisher for Pub {
    fn key(&self) -> &str {
        &self.key
    }
    fn send(&mut self, env: &Envelope) -> Result<(), TransportError> {
        env.encode_into(&mut self.buf);
        self.send_bytes_inner()
    }
    fn send_raw(&mut self, bytes: &[u8]) -> Result<(), TransportError> {
        self.buf.clear();
        self.buf.extend_from_slice(bytes);
        self.send_bytes_inner()
    }
    fn sent(&self) -> u64 {
        self.sent
    }
}

impl Pub {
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
    service: publish_subscribe::PortFactory<Ipc, [u8], ()>,
    config: Config,
    key: String,
}

impl Subscriber for Sub {
    fn key(&self) -> &str {
        &self.key
    }

    fn publishers(&self) -> Result<usize, TransportError> {
        // A process killed with SIGKILL leaves its node registered: reap
        // the dead nodes of the run first, so their ports stop counting.
        Node::<Ipc>::list(&self.config, |state| {
            if let NodeState::Dead(view) = state {
                let _ = view.try_remove_stale_resources();
            }
            CallbackProgression::Continue
        })
        .map_err(|e| err(format!("listing the nodes of {}", self.key), e))?;
        Ok(self.service.dynamic_config().number_of_publishers())
    }

    fn drain(&self, f: &mut dyn FnMut(&[u8])) -> Result<usize, TransportError> {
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

/// A WaitSet with every subscriber's listener and one deadline timer.
/// The readers drain every subscriber after each wake-up ([`Sub::drain`]
/// also resets its listener), so the WaitSet's callback has nothing to do
/// but let the wait return.
pub struct IoxReactor<'a> {
    ws: &'a WaitSet<Ipc>,
    timer: &'a DeadlineTimer,
}

impl Reactor for IoxReactor<'_> {
    fn wait(&mut self, timeout: Duration) -> Result<Wake, TransportError> {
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
fn with_waitset<R>(
    subs: &[Sub],
    timer: &DeadlineTimer,
    body: impl FnOnce(&mut IoxReactor) -> R,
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
    let mut r = IoxReactor { ws: &ws, timer };
    let out = body(&mut r);
    drop(guards);
    Ok(out)
}
