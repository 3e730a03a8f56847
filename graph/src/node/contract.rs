//! The node contract: what every node logic implements, what it emits and
//! its loop timing. Pure: time is an argument, messages are
//! values. The node binaries (real processes) and `lagnet sim` (one
//! process, virtual time) drive the very same objects.
//!
//! Nothing here knows any kind: this module sits below `kinds/`, which
//! depends on it, never the other way round.

use crate::msg::{Body, Envelope, Header};
pub use crate::net::packet::PacketRecord;

/// Something a node wants published on one of its output ports.
#[derive(Debug, Clone, PartialEq)]
pub enum Emit {
    /// A new sample; the shell wraps it in an envelope stamped with `now`.
    Body { port: usize, body: Body },
    /// A new sample stamped `stamp` rather than with the time the shell
    /// happens to publish it: an event-driven node's answer to a message
    /// due at `stamp`. `sim` calls [`NodeLogic::on_due`] at exactly that
    /// time, a process a little after it (it wakes late); stamped alike,
    /// the two publish the same messages.
    Stamped { port: usize, body: Body, stamp: f64 },
    /// A forwarded envelope (channels), published unchanged but for `due`.
    Forward { port: usize, env: Envelope },
    /// A forwarded envelope still in the bytes it arrived in, `due` and
    /// `hops` already rewritten ([`Envelope::patch`]): sent as they are,
    /// neither decoded nor encoded (see [`NodeLogic::takes_bytes`]).
    Bytes {
        port: usize,
        bytes: Vec<u8>,
        due: f64,
    },
}

/// The behaviour of a node.
pub trait NodeLogic: Send {
    /// The periodic loop, `None` if event-driven.
    fn timing(&self) -> Option<LoopTiming>;
    /// A message arrived on input port `input`. An `Err` means the message
    /// is well-formed but unusable here (wrong body, wrong dimension); the
    /// shell drops and counts it.
    fn on_message(&mut self, now: f64, input: usize, env: &Envelope) -> Result<(), String>;
    /// [`NodeLogic::on_message`] with the envelope handed over: the shell
    /// calls this when no one else reads the message after this node, so a
    /// logic that keeps what arrives (a channel queues it) takes it without
    /// a copy. Default: lend it to `on_message`.
    fn on_message_owned(&mut self, now: f64, input: usize, env: Envelope) -> Result<(), String> {
        self.on_message(now, input, &env)
    }
    /// Does the logic take the messages of input `input` as their bytes
    /// ([`NodeLogic::on_bytes`]) rather than decoded? Asked once, by the
    /// process shell of an event-driven node, before the first message; a
    /// logic that only schedules what it forwards (a channel route that
    /// reads no body) then never decodes or encodes it. `sim` hands over
    /// decoded messages whatever this says.
    fn takes_bytes(&self, _input: usize) -> bool {
        false
    }
    /// A message arrived on input `input` as `bytes`, whose header `h` is
    /// read and checked ([`Envelope::peek`]); the body is not. Default:
    /// decode and hand to [`NodeLogic::on_message`].
    fn on_bytes(
        &mut self,
        now: f64,
        input: usize,
        _h: &Header<'_>,
        bytes: &[u8],
    ) -> Result<(), String> {
        decode_for(self, now, input, bytes)
    }
    /// A tick of the periodic loop at exactly `now`.
    fn on_tick(&mut self, _now: f64, _out: &mut Vec<Emit>) {}
    /// Earliest time the node has something due (event-driven nodes).
    fn next_due(&self) -> Option<f64> {
        None
    }
    /// Emit whatever is due at `now`.
    fn on_due(&mut self, _now: f64, _out: &mut Vec<Emit>) {}
    /// About how many messages output `output` of an event-driven node
    /// sends in a run whose inputs receive `inputs[k]` messages each (the
    /// simulator sizes its series with it). Default: as many as the
    /// busiest input.
    fn expected_output(&self, _output: usize, inputs: &[usize]) -> usize {
        inputs.iter().copied().max().unwrap_or(0)
    }
    /// How far ahead of their due time (simulation s) this node may emit
    /// what [`NodeLogic::on_due`] gives, knowing that its inputs up to
    /// `now` may not all have arrived: a reader holds every message until
    /// its due time, so emitting ahead changes no result as long as what
    /// is emitted does not depend on messages still to come.
    fn max_lead(&self) -> f64 {
        f64::INFINITY
    }
    /// Move the ground-truth records accumulated since the last call
    /// (channels) to the end of `out`. Default: none.
    fn take_records_into(&mut self, _out: &mut Vec<PacketRecord>) {}
    /// [`NodeLogic::take_records_into`] into a new vector.
    fn take_records(&mut self) -> Vec<PacketRecord> {
        let mut out = Vec::new();
        self.take_records_into(&mut out);
        out
    }
    /// The run is over: account for what is still queued.
    fn finish(&mut self) {}
    /// Input `input` went stale (`true`: nothing new within its deadline)
    /// or came back (`false`); see [`Liveliness`]. The logic applies its
    /// kind's safe action while stale. Default: none (it keeps using the
    /// last sample, as a zero-order hold does).
    fn on_stale(&mut self, _input: usize, _stale: bool) {}
    /// Does the logic read the terminal (a live operator)? The process
    /// shell then opens the controlling terminal, unbuffered and without
    /// echo, and hands over what was typed before each tick; `sim` refuses
    /// such a node (virtual time has no one at the keyboard).
    fn wants_terminal(&self) -> bool {
        false
    }
    /// Bytes typed on the terminal since the last tick.
    fn on_terminal(&mut self, _bytes: &[u8]) {}
    /// The logic cannot go on (an external program it drives died or
    /// broke the protocol): why. Asked after every tick; the process shell
    /// then ends the node with that error (its exit policy applies) and
    /// `sim` stops the run with it. Default: never.
    fn fault(&self) -> Option<String> {
        None
    }
    /// The logic's own statistics for the summary (channels), or null.
    fn report(&self) -> serde_json::Value {
        serde_json::Value::Null
    }
}

/// Decode `bytes` and hand them to `logic`'s [`NodeLogic::on_message`]:
/// what [`NodeLogic::on_bytes`] does for a logic (or an input) that does
/// not take bytes.
pub fn decode_for<L: NodeLogic + ?Sized>(
    logic: &mut L,
    now: f64,
    input: usize,
    bytes: &[u8],
) -> Result<(), String> {
    let env = Envelope::decode(bytes).map_err(|e| e.to_string())?;
    logic.on_message_owned(now, input, env)
}

/// How far ahead of its due time an event-driven node (a channel)
/// publishes a message, wall-clock ns. Every reader holds a message until
/// its due time (a tick at t applies exactly those due by t), so sending
/// ahead changes nothing a reader computes; it only removes the race
/// between a delivery due at t and a reader's tick at t, which the reader
/// used to lose whenever the channel woke later than it did (the run then
/// differed from `sim` by a sample). 2 ms is above this machine's p99
/// wake-up latency under load.
pub const DELIVERY_LEAD_NS: u64 = 2_000_000;

/// How long (wall ns past its deadline) a tick waits for a sample its
/// direct periodic source published for it: the source ticked before this
/// tick (in `sim` its sample is applied), but its process ran later than
/// this one, as at start-up when its first publication touches fresh
/// shared memory. Beyond it the tick runs without (the sample then counts
/// as late).
pub const DIRECT_WAIT_NS: u64 = 1_000_000;

/// The wait of [`DIRECT_WAIT_NS`] for ticks due within the run's first
/// [`START_WINDOW_NS`] of wall time. At start-up a source's process may
/// still be paging in its binary and touching its ports' shared memory for
/// the first time: on a clean clone's first run (cold page cache) the
/// master's first sample reached the controller 7.9 ms after its deadline,
/// so the controller's first tick ran without q_d and the whole run left
/// `sim` at t = 0. A later tick that waits this long is a fault of the
/// machine, not of start-up, and keeps the 1 ms.
pub const DIRECT_WAIT_START_NS: u64 = 25_000_000;

/// How long after the epoch (wall ns) ticks get [`DIRECT_WAIT_START_NS`].
pub const START_WINDOW_NS: u64 = 250_000_000;

/// How long past its deadline a tick whose deadline is `since_epoch_ns`
/// after the run's epoch waits for a direct source's sample.
pub fn direct_wait_ns(since_epoch_ns: u64) -> u64 {
    if since_epoch_ns < START_WINDOW_NS {
        DIRECT_WAIT_START_NS
    } else {
        DIRECT_WAIT_NS
    }
}

/// The batching window of an event-driven node that polls its inputs
/// (wall-clock ns): it wakes at most once per window, reads everything that
/// arrived and publishes everything due within the delivery lead plus one
/// window. A wake-up costs ~37 us of CPU on this VM (a bare timerfd loop),
/// more than all the work of a message; 16 routes at 1 kHz woken by every
/// arrival made it 2.5 us per message before any work was done.
pub const POLL_WINDOW_NS: u64 = 4_000_000;

/// Margin for a late wake-up of a polling node (wall ns), on top of the
/// lead: a message arriving just after a wake waits a window, and the wake
/// that reads it may itself be this late.
pub const POLL_MARGIN_NS: u64 = 2_000_000;

/// The periodic loop of a node, in simulation seconds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopTiming {
    pub period: f64,
    /// Offset of the ticks within a period.
    pub phase: f64,
}

impl LoopTiming {
    /// t_k = phase + k·period, computed from k so that no rounding error
    /// accumulates.
    pub fn tick(&self, k: u64) -> f64 {
        self.phase + k as f64 * self.period
    }

    /// The tick before tick `k` (-inf before the first).
    pub fn previous_tick(&self, k: u64) -> f64 {
        k.checked_sub(1).map_or(f64::NEG_INFINITY, |j| self.tick(j))
    }

    /// The tick that applies, in `sim`, a message due at `due` (see
    /// [`applies_by`]): the first tick at or after it when it is applied
    /// at ties, else the first one after it; the first tick for anything
    /// due before the loop starts.
    pub fn applying_tick(&self, due: f64, at_ties: bool) -> f64 {
        let by = |k: u64| applies_by(due, self.tick(k), at_ties);
        if by(0) {
            return self.tick(0);
        }
        let mut k = ((due - self.phase) / self.period).ceil().max(0.0) as u64;
        // rounding of the division: step to the exact neighbour
        while k > 0 && by(k - 1) {
            k -= 1;
        }
        while !by(k) {
            k += 1;
        }
        self.tick(k)
    }

    /// The last tick before `t` (at `t` too when `inclusive`), if the loop
    /// has ticked by then: the sample of this publisher that a reader
    /// ticking at `t` uses in `sim`.
    pub fn latest_tick_before(&self, t: f64, inclusive: bool) -> Option<f64> {
        if t < self.phase || (!inclusive && t <= self.phase) {
            return None;
        }
        let mut k = ((t - self.phase) / self.period).floor() as u64;
        // rounding of the division: step to the exact neighbour
        while self.tick(k) > t || (!inclusive && self.tick(k) >= t) {
            k = k.checked_sub(1)?;
        }
        while self.tick(k + 1) < t || (inclusive && self.tick(k + 1) <= t) {
            k += 1;
        }
        Some(self.tick(k))
    }
}

/// Does a periodic reader's tick at `t` apply a message due at `due`? As
/// `sim` orders what happens at one instant: the ticks of the instant run
/// in node order, then the deliveries due at it. So a message due exactly
/// at the tick's time is applied by it only when `at_ties`: its producer
/// is a periodic node that ticks before the reader (listed before it in
/// the graph, [`DirectSource::first_at_ties`]). A delivery (a channel's,
/// or any event-driven node's) due at t reaches the reader's tick after
/// t, as does the sample of a periodic producer listed after the reader.
/// The runtime applies the same rule to what arrived early, so a process
/// run applies what `sim` applies even when instants coincide.
pub fn applies_by(due: f64, t: f64, at_ties: bool) -> bool {
    if at_ties {
        due <= t
    } else {
        due < t
    }
}

/// A periodic publisher feeding an input directly (no channel between):
/// its loop and whether it ticks first when both tick at the same instant
/// (in `sim`, the node listed first in the graph).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DirectSource {
    pub timing: LoopTiming,
    pub first_at_ties: bool,
}

impl DirectSource {
    /// Stamp of the newest sample of this source a reader's tick at `t`
    /// applies in `sim` (None before the source's first tick).
    pub fn expected_at(&self, t: f64) -> Option<f64> {
        self.timing.latest_tick_before(t, self.first_at_ties)
    }
}

/// Liveliness of one input of a periodic node (the deadline QoS of ROS 2):
/// the input is *stale* when nothing new has been due on it for longer
/// than its deadline (simulation s). Counted from its first message (an
/// input that has not started yet is not stale), checked before each tick.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Liveliness {
    pub deadline: Option<f64>,
    last: Option<f64>,
    stale_since: Option<f64>,
    /// Times the input went stale, and for how long in all (s).
    pub events: u64,
    pub stale_s: f64,
    /// When its publisher was found gone (its process died), if it was and
    /// nothing newer has arrived since.
    gone_at: Option<f64>,
    /// Times the publisher was found gone.
    pub publisher_lost: u64,
}

/// What [`Liveliness::check`] found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LivelinessChange {
    Same,
    /// Nothing new for `silent_s` seconds, more than the deadline.
    WentStale {
        silent_s: f64,
    },
    /// New data again after `stale_s` seconds stale.
    Recovered {
        stale_s: f64,
    },
}

impl Liveliness {
    pub fn new(deadline: Option<f64>) -> Self {
        Self {
            deadline,
            ..Default::default()
        }
    }
    /// A message due at `due` was applied.
    pub fn arrived(&mut self, due: f64) {
        if self.last.is_none_or(|l| due > l) {
            self.last = Some(due);
        }
    }
    pub fn is_stale(&self) -> bool {
        self.stale_since.is_some()
    }
    /// The input's publisher is gone (its process died, as the transport's
    /// node liveness shows) at `now`: the input is stale at once, whatever
    /// its deadline, until something newer than `now` arrives. Returns the
    /// change (`Same` if it was stale already).
    pub fn publisher_gone(&mut self, now: f64) -> LivelinessChange {
        if self.gone_at.is_some() {
            return LivelinessChange::Same;
        }
        self.gone_at = Some(now);
        self.publisher_lost += 1;
        if self.stale_since.is_some() {
            return LivelinessChange::Same;
        }
        self.stale_since = Some(now);
        self.events += 1;
        LivelinessChange::WentStale {
            silent_s: self.last.map_or(0.0, |l| now - l),
        }
    }

    /// Is the input's publisher known to be gone?
    pub fn publisher_is_gone(&self) -> bool {
        self.gone_at.is_some()
    }

    /// The state at the tick at `now`.
    pub fn check(&mut self, now: f64) -> LivelinessChange {
        if let Some(g) = self.gone_at {
            // a gone publisher's input recovers only with data sent after
            // it was found gone (a restarted process)
            if !self.last.is_some_and(|l| l > g) {
                return LivelinessChange::Same;
            }
            self.gone_at = None;
            if let Some(since) = self.stale_since.take() {
                self.stale_s += now - since;
                return LivelinessChange::Recovered {
                    stale_s: now - since,
                };
            }
        }
        let (Some(d), Some(l)) = (self.deadline, self.last) else {
            return LivelinessChange::Same;
        };
        let silent = now - l;
        match self.stale_since {
            None if silent > d => {
                self.stale_since = Some(now);
                self.events += 1;
                LivelinessChange::WentStale { silent_s: silent }
            }
            Some(since) if silent <= d => {
                self.stale_since = None;
                self.stale_s += now - since;
                LivelinessChange::Recovered {
                    stale_s: now - since,
                }
            }
            _ => LivelinessChange::Same,
        }
    }
    /// The run ended at `end`: a stale spell still open counts to there.
    pub fn finish(&mut self, end: f64) {
        if let Some(since) = self.stale_since.take() {
            self.stale_s += (end - since).max(0.0);
        }
    }
}

#[cfg(test)]
mod liveliness_tests {
    use super::*;

    /// A publisher found gone makes its input stale at once, even one with
    /// no deadline, and only data sent after that brings it back.
    #[test]
    fn a_gone_publisher_is_stale_until_it_sends_again() {
        for deadline in [None, Some(10.0)] {
            let mut l = Liveliness::new(deadline);
            l.arrived(1.0);
            assert_eq!(l.check(1.1), LivelinessChange::Same);
            assert!(matches!(
                l.publisher_gone(1.2),
                LivelinessChange::WentStale { .. }
            ));
            assert_eq!(l.publisher_gone(1.3), LivelinessChange::Same, "once");
            // still within the deadline of the last sample: stays stale
            assert_eq!(l.check(1.4), LivelinessChange::Same);
            assert!(l.is_stale() && l.publisher_is_gone());
            l.arrived(1.1); // an old sample still in a queue
            assert_eq!(l.check(1.5), LivelinessChange::Same);
            l.arrived(2.0); // the restarted publisher
            assert!(matches!(l.check(2.0), LivelinessChange::Recovered { .. }));
            assert!(!l.is_stale() && !l.publisher_is_gone());
            assert_eq!((l.events, l.publisher_lost), (1, 1));
            assert!((l.stale_s - 0.8).abs() < 1e-12);
        }
    }

    /// The sample of a periodic source a reader's tick uses: its last tick
    /// strictly before, or at the same instant when it ticks first.
    #[test]
    fn latest_tick_before_picks_the_sample_sim_applies() {
        let l = LoopTiming {
            period: 0.02,
            phase: 0.0,
        };
        assert_eq!(l.latest_tick_before(0.0, false), None);
        assert_eq!(l.latest_tick_before(0.0, true), Some(0.0));
        assert_eq!(l.latest_tick_before(0.0025, false), Some(0.0));
        assert_eq!(l.latest_tick_before(0.04, false), Some(l.tick(1)));
        assert_eq!(l.latest_tick_before(0.04, true), Some(l.tick(2)));
        assert_eq!(l.latest_tick_before(1.0001, false), Some(l.tick(50)));
        let shifted = LoopTiming {
            period: 0.005,
            phase: 0.0025,
        };
        assert_eq!(shifted.latest_tick_before(0.002, true), None);
        for k in 1..2000u64 {
            let t = shifted.tick(k);
            assert_eq!(
                shifted.latest_tick_before(t, false),
                Some(shifted.tick(k - 1))
            );
            assert_eq!(shifted.latest_tick_before(t, true), Some(t));
        }
    }

    /// The tick that applies a message due at t: t itself when it is a
    /// tick and ties apply, else the next one; the first tick for anything
    /// due before it.
    #[test]
    fn applying_tick_is_the_tick_sim_applies_at() {
        let l = LoopTiming {
            period: 0.005,
            phase: 0.0025,
        };
        for at_ties in [true, false] {
            assert_eq!(l.applying_tick(-1.0, at_ties), l.tick(0));
            assert_eq!(l.applying_tick(0.0026, at_ties), l.tick(1));
        }
        assert_eq!(l.applying_tick(0.0025, true), l.tick(0));
        assert_eq!(l.applying_tick(0.0025, false), l.tick(1));
        for k in 1..4000u64 {
            let t = l.tick(k);
            assert_eq!(l.applying_tick(t, true), t, "tick {k}");
            assert_eq!(l.applying_tick(t, false), l.tick(k + 1), "tick {k}");
            for at_ties in [true, false] {
                assert_eq!(l.applying_tick(t - 1e-7, at_ties), t, "before tick {k}");
                assert_eq!(l.applying_tick(t + 1e-7, at_ties), l.tick(k + 1));
            }
        }
    }

    /// Direct sources: the master feeds the controller directly, the
    /// plant's state reaches it through the channel.
    #[test]
    fn stale_after_the_deadline_and_recovered_when_data_returns() {
        let mut l = Liveliness::new(Some(0.03));
        assert_eq!(l.check(1.0), LivelinessChange::Same, "not started yet");
        for k in 0..10 {
            l.arrived(k as f64 * 0.01);
            assert_eq!(l.check(k as f64 * 0.01), LivelinessChange::Same);
        }
        assert_eq!(
            l.check(0.12),
            LivelinessChange::Same,
            "0.03 s silent: at the deadline"
        );
        assert!(matches!(l.check(0.125), LivelinessChange::WentStale { .. }));
        assert_eq!(l.check(0.2), LivelinessChange::Same);
        assert!(l.is_stale());
        l.arrived(0.3);
        match l.check(0.3) {
            LivelinessChange::Recovered { stale_s } => assert!((stale_s - 0.175).abs() < 1e-12),
            c => panic!("{c:?}"),
        }
        assert_eq!((l.events, l.is_stale()), (1, false));
        // an old message (reordered) does not make it fresh
        l.arrived(0.1);
        assert!(matches!(l.check(0.5), LivelinessChange::WentStale { .. }));
        l.finish(0.6);
        assert!((l.stale_s - 0.275).abs() < 1e-12);
        // no deadline: never stale
        let mut n = Liveliness::new(None);
        n.arrived(0.0);
        assert_eq!(n.check(100.0), LivelinessChange::Same);
    }
}
