//! A sink on a thread of its own: the simulator steps on one core while
//! what it publishes is recorded on another.
//!
//! The simulator never reads back from its sink, so the sink's calls can
//! be queued and replayed elsewhere in the order they were made: the sink
//! sees exactly the calls, in exactly the order, the one-thread run makes
//! (the series, recordings and packet logs are the same bit for bit).
//! What crosses is a batch of calls whose bodies are in their flat form
//! ([`crate::msg::flatten_into`]) in one block of numbers, so the stepping
//! thread allocates nothing per message and the recording thread makes
//! each envelope again before handing it to the sink.
//!
//! Senders' names cross once: each message names its sender by number,
//! and the recording thread keeps names of its own (sharing the stepping
//! thread's would make both threads write the same reference counts at
//! every message).

use super::{NamedCall, SimSink};
use crate::msg::{flatten_into, unflatten, Envelope, Head};
use crate::net::PacketRecord;
use std::collections::HashMap;
use std::sync::mpsc::{channel, sync_channel, Receiver, Sender, SyncSender};
use std::sync::Arc;

/// Calls per batch.
const BATCH: usize = 2048;
/// Batches queued towards the sink before the stepping thread waits.
const DEPTH: usize = 8;

enum Call {
    /// Sender number `index` is `name`.
    Sender { index: u32, name: String },
    /// Publisher `slot` is (node, port, key).
    Slot {
        slot: usize,
        node: String,
        port: String,
        key: String,
    },
    /// A message whose body is flat in the batch's numbers from `at`.
    Flat {
        slot: usize,
        now: f64,
        /// The sender by number.
        head: Head<u32>,
        kind: u8,
        at: usize,
    },
    /// A message with no flat form, by publisher slot.
    Env {
        slot: usize,
        now: f64,
        env: Box<Envelope>,
    },
    /// A message given by names, a refusal, packet records.
    Named(NamedCall),
}

#[derive(Default)]
struct Batch {
    calls: Vec<Call>,
    data: Vec<f64>,
}

/// The sink the simulator is given: queues its calls.
struct Pipe {
    batch: Batch,
    to_sink: SyncSender<Batch>,
    spare: Receiver<Batch>,
    /// Publisher slots already named.
    slots: Vec<bool>,
    /// Per slot: the sender it saw last (its name's address) and number.
    last_sender: Vec<Option<(*const u8, u32)>>,
    senders: HashMap<Arc<str>, u32>,
    /// The recording thread has gone (it panicked): calls are dropped,
    /// and the panic is raised when the run ends.
    gone: bool,
}

impl Pipe {
    fn push(&mut self, c: Call) {
        self.batch.calls.push(c);
        if self.batch.calls.len() >= BATCH {
            self.flush();
        }
    }

    fn flush(&mut self) {
        if self.batch.calls.is_empty() || self.gone {
            self.batch.calls.clear();
            self.batch.data.clear();
            return;
        }
        let next = self.spare.try_recv().unwrap_or_default();
        let full = std::mem::replace(&mut self.batch, next);
        if self.to_sink.send(full).is_err() {
            self.gone = true;
        }
    }

    fn name_slot(&mut self, slot: usize, node: &str, port: &str, key: &str) {
        if self.slots.len() <= slot {
            self.slots.resize(slot + 1, false);
            self.last_sender.resize(slot + 1, None);
        }
        if !self.slots[slot] {
            self.slots[slot] = true;
            self.push(Call::Slot {
                slot,
                node: node.to_string(),
                port: port.to_string(),
                key: key.to_string(),
            });
        }
    }

    /// The number of `env`'s sender (introduced to the sink if new).
    fn sender(&mut self, slot: usize, sender: &Arc<str>) -> u32 {
        let ptr = sender.as_ptr();
        if let Some((p, i)) = self.last_sender[slot] {
            if p == ptr {
                return i;
            }
        }
        let i = match self.senders.get(sender) {
            Some(i) => *i,
            None => {
                let i = self.senders.len() as u32;
                self.senders.insert(sender.clone(), i);
                self.push(Call::Sender {
                    index: i,
                    name: sender.to_string(),
                });
                i
            }
        };
        self.last_sender[slot] = Some((ptr, i));
        i
    }
}

impl SimSink for Pipe {
    fn published(&mut self, node: &str, port: &str, key: &str, now: f64, env: &Envelope) {
        self.push(Call::Named(NamedCall::published(node, port, key, now, env)));
    }

    fn published_slot(
        &mut self,
        slot: usize,
        node: &str,
        port: &str,
        key: &str,
        now: f64,
        env: &Envelope,
    ) {
        // both may push a call, and a push may send the batch away: the
        // body goes in last, into the batch its call goes to
        self.name_slot(slot, node, port, key);
        let sender = self.sender(slot, &env.sender);
        let at = self.batch.data.len();
        let Some(kind) = flatten_into(&env.body, &mut self.batch.data) else {
            self.push(Call::Env {
                slot,
                now,
                env: Box::new(env.clone()),
            });
            return;
        };
        self.push(Call::Flat {
            slot,
            now,
            head: Head {
                magic: env.magic,
                version: env.version,
                run: env.run,
                seq: env.seq,
                sender,
                stamp: env.stamp,
                due: env.due,
                hops: env.hops,
            },
            kind,
            at,
        });
    }

    fn refused(&mut self, node: &str, port: &str, why: &str) {
        self.push(Call::Named(NamedCall::refused(node, port, why)));
    }

    fn packets(&mut self, node: &str, recs: &[PacketRecord]) {
        self.push(Call::Named(NamedCall::packets(node, recs)));
    }
}

/// The recording thread: replays every batch into `sink`, in order.
fn replay(sink: &mut dyn SimSink, from_sim: Receiver<Batch>, spare: Sender<Batch>) {
    let mut senders: Vec<Arc<str>> = Vec::new();
    let mut slots: Vec<Option<(String, String, String)>> = Vec::new();
    for mut b in from_sim {
        for c in b.calls.drain(..) {
            match c {
                Call::Sender { index, name } => {
                    debug_assert_eq!(index as usize, senders.len());
                    senders.push(name.into());
                }
                Call::Slot {
                    slot,
                    node,
                    port,
                    key,
                } => {
                    if slots.len() <= slot {
                        slots.resize(slot + 1, None);
                    }
                    slots[slot] = Some((node, port, key));
                }
                Call::Flat {
                    slot,
                    now,
                    head: h,
                    kind,
                    at,
                } => {
                    let body = unflatten(kind, &b.data[at..]);
                    let env = h.naming(|i| senders[i as usize].clone()).with(body);
                    let (node, port, key) = slots[slot].as_ref().expect("a slot is named first");
                    sink.published_slot(slot, node, port, key, now, &env);
                }
                Call::Env { slot, now, env } => {
                    let (node, port, key) = slots[slot].as_ref().expect("a slot is named first");
                    sink.published_slot(slot, node, port, key, now, &env);
                }
                Call::Named(c) => c.replay(sink),
            }
        }
        b.data.clear();
        // the stepping thread may have finished: then nothing is reused
        let _ = spare.send(b);
    }
}

/// Run `step` with a sink that hands every call on to `sink` on a thread
/// of its own. `sink` has seen every call when this returns. A panic of
/// the sink is raised here, once `step` is done.
pub fn run_piped<S: SimSink + Send, R>(
    sink: &mut S,
    step: impl FnOnce(&mut dyn SimSink) -> R,
) -> R {
    let (to_sink, from_sim) = sync_channel::<Batch>(DEPTH);
    let (to_sim, spare) = channel::<Batch>();
    std::thread::scope(|sc| {
        let recorder = std::thread::Builder::new()
            .name("sim-sink".into())
            .spawn_scoped(sc, move || replay(sink, from_sim, to_sim))
            .expect("a thread for the sink");
        let mut pipe = Pipe {
            batch: Batch::default(),
            to_sink,
            spare,
            slots: Vec::new(),
            last_sender: Vec::new(),
            senders: HashMap::new(),
            gone: false,
        };
        let r = step(&mut pipe);
        pipe.flush();
        drop(pipe);
        if let Err(p) = recorder.join() {
            std::panic::resume_unwind(p);
        }
        r
    })
}
