//! A route's messages in flight, side by side in one block.
//!
//! A route carries one sender's messages on one key, and from one tick to
//! the next they have the same shape: the same head but for the sequence
//! number, the stamps and the hops, and a body of the same kind whose flat
//! form (`msg::flatten_into`) has the same length. A slab keeps what they
//! share once, and each message's flat body in a row of one growing block
//! of numbers; the queue keeps a [`Slot`] of a few words per message.
//!
//! Why (issue 33): at 1024 agents some 200 000 messages wait in the
//! channel, 0.2-0.8 s each, more than the last-level cache holds. Each
//! was a queue entry of about 130 bytes (the whole head, sender name
//! included) and a block of its own for its flat body (`msg::FlatBody`).
//! With the shared part kept once, a queue entry is 56 bytes, the rows
//! of a route sit side by side, and nothing is allocated per message
//! once the slab has grown to the route's messages in flight.
//! cachegrind, formation_n at N = 1024: 16 % fewer last-level misses
//! (8.9 per message instead of 10.6), 2.6 % fewer instructions; every
//! graph's results as before (docs/internals/performance.md).
//!
//! A message of another shape is not put in (the caller keeps it as it
//! is). A slab with no message in it takes the shape of the next one put
//! in: a sender's first messages may differ from its later ones (a state
//! carries no wave before the first wave arrived).

use crate::msg::{flatten_into, unflatten, Envelope};
use std::sync::Arc;

/// What every message in a slab has in common.
#[derive(Debug, Clone, PartialEq)]
struct Shape {
    magic: [u8; 4],
    version: u16,
    run: u32,
    sender: Arc<str>,
    /// The body's kind (`msg::BODY_KINDS`) and the length of its flat form.
    kind: u8,
    len: usize,
}

impl Shape {
    fn fits(&self, e: &Envelope, kind: u8, len: usize) -> bool {
        self.kind == kind
            && self.len == len
            && self.magic == e.magic
            && self.version == e.version
            && self.run == e.run
            && (Arc::ptr_eq(&self.sender, &e.sender) || self.sender == e.sender)
    }
}

/// A message held in a slab: what its head has of its own, and its row.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Slot {
    pub seq: u64,
    pub stamp: f64,
    pub due: f64,
    pub hops: u8,
    row: u32,
}

#[derive(Debug, Clone, Default)]
pub(super) struct Slab {
    shape: Option<Shape>,
    /// Row r is `data[r * len..(r + 1) * len]`.
    data: Vec<f64>,
    /// Rows made so far, and those of them free (the last freed on top).
    rows: u32,
    free: Vec<u32>,
    /// The flat form of the message being put in.
    scratch: Vec<f64>,
}

impl Slab {
    /// Messages held.
    pub fn held(&self) -> usize {
        self.rows as usize - self.free.len()
    }

    /// Hold `e`, if it has the slab's shape (or the slab holds nothing);
    /// `e` back otherwise.
    pub fn put(&mut self, e: Envelope) -> Result<Slot, Envelope> {
        self.scratch.clear();
        let Some(kind) = flatten_into(&e.body, &mut self.scratch) else {
            return Err(e);
        };
        let len = self.scratch.len();
        let fits = self.shape.as_ref().is_some_and(|s| s.fits(&e, kind, len));
        if !fits {
            if self.held() > 0 {
                return Err(e);
            }
            self.shape = Some(Shape {
                magic: e.magic,
                version: e.version,
                run: e.run,
                sender: e.sender.clone(),
                kind,
                len,
            });
            self.data.clear();
            self.rows = 0;
            self.free.clear();
        }
        let row = match self.free.pop() {
            Some(r) => {
                let at = r as usize * len;
                self.data[at..at + len].copy_from_slice(&self.scratch);
                r
            }
            None => {
                let Ok(next) = u32::try_from(self.rows as u64 + 1) else {
                    return Err(e);
                };
                self.data.extend_from_slice(&self.scratch);
                std::mem::replace(&mut self.rows, next)
            }
        };
        Ok(Slot {
            seq: e.seq,
            stamp: e.stamp,
            due: e.due,
            hops: e.hops,
            row,
        })
    }

    /// Slot `s`'s numbers, its message's flat body.
    pub fn values(&self, s: &Slot) -> &[f64] {
        let len = self.shape.as_ref().map_or(0, |sh| sh.len);
        let at = s.row as usize * len;
        &self.data[at..at + len]
    }

    /// A second slot holding what `s` holds (a duplicate of its message).
    pub fn copy(&mut self, s: &Slot) -> Slot {
        let len = self.shape.as_ref().map_or(0, |sh| sh.len);
        let from = s.row as usize * len;
        let row = match self.free.pop() {
            Some(r) => {
                self.data.copy_within(from..from + len, r as usize * len);
                r
            }
            None => {
                self.data.extend_from_within(from..from + len);
                self.rows += 1;
                self.rows - 1
            }
        };
        Slot { row, ..*s }
    }

    /// The message of slot `s`, equal to the one put in but for what its
    /// slot says now (due, hops), and its row freed.
    pub fn take(&mut self, s: &Slot) -> Envelope {
        let shape = self
            .shape
            .as_ref()
            .expect("a slot is only made by a slab with a shape");
        let body = unflatten(shape.kind, self.values(s));
        let e = Envelope {
            magic: shape.magic,
            version: shape.version,
            run: shape.run,
            seq: s.seq,
            sender: shape.sender.clone(),
            stamp: s.stamp,
            due: s.due,
            hops: s.hops,
            body,
        };
        self.free.push(s.row);
        e
    }

    /// Every message let go (the run's end).
    pub fn clear(&mut self) {
        self.free.clear();
        self.rows = 0;
        self.data.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msg::Body;

    fn state(k: u64, w: usize) -> Envelope {
        let t = k as f64 * 0.005;
        let mut e = Envelope::new(
            k,
            "vehicle1",
            t,
            Body::State {
                q: vec![t.sin(), t.cos(), -t],
                qd: vec![1.0 / (1.0 + t), t * t, 0.0],
                w: vec![t; w],
                b: vec![0.5; w],
                f: vec![-0.0; 3],
                e: t / 3.0,
                line: vec![k as f64; 4],
            },
        );
        e.due = t + 0.4;
        e.hops = 1;
        e
    }

    /// What goes in comes out equal, rows are used again in turn, and a
    /// message of another shape is refused while the slab holds any (and
    /// taken, as the new shape, once it holds none).
    #[test]
    fn messages_come_out_as_they_went_in_and_rows_are_reused() {
        let mut s = Slab::default();
        let mut slots = std::collections::VecDeque::new();
        for k in 0..10 {
            slots.push_back((k, s.put(state(k, 3)).unwrap()));
        }
        assert_eq!(s.held(), 10);
        // one out, one in: the row just freed is the one written
        for k in 10..50 {
            let (j, slot) = slots.pop_front().unwrap();
            assert_eq!(s.take(&slot), state(j, 3));
            let next = s.put(state(k, 3)).unwrap();
            assert_eq!(next.row, slot.row);
            slots.push_back((k, next));
        }
        assert_eq!(s.rows, 10, "no row made once grown");
        // another shape: refused while held, both by length and by sender
        let other = state(50, 0);
        assert_eq!(s.put(other.clone()), Err(other.clone()));
        let mut renamed = state(50, 3);
        renamed.sender = "vehicle2".into();
        assert_eq!(s.put(renamed.clone()), Err(renamed));
        // a duplicate holds its own row
        let (j, first) = *slots.front().unwrap();
        let dup = s.copy(&first);
        assert_ne!(dup.row, first.row);
        assert_eq!(s.take(&dup), state(j, 3));
        for (j, slot) in slots.drain(..) {
            assert_eq!(s.take(&slot), state(j, 3));
        }
        assert_eq!(s.held(), 0);
        // empty: the new shape is taken
        let slot = s.put(other.clone()).unwrap();
        assert_eq!(s.take(&slot), other);
        // an open body has no flat form
        let open = Envelope::new(
            1,
            "x",
            0.0,
            Body::Fields {
                kind: "mine".into(),
                fields: vec![crate::msg::Field {
                    name: "a".into(),
                    values: vec![1.0],
                }],
            },
        );
        assert!(s.put(open).is_err());
    }
}
