//! Shared networks: a medium that frames queue for, contend for and
//! cross, so that a route's delay emerges from the traffic instead of
//! being configured (issue 29; the media follow TrueTime's network blocks,
//! Lund University, whose manual describes each one).
//!
//! A [`Network`] is a discrete-event model of one medium and its stations
//! (the nodes that send on it). Pure: no clock, no I/O. Its owner
//!
//! 1. [`offer`](Network::offer)s each frame with the time it entered the
//!    network (its sample time) in any order, as long as no frame enters
//!    before the horizon already committed (a late one is entered at the
//!    horizon and counted in [`Network::late`]);
//! 2. [`advance`](Network::advance)s the model to a time `until`: every
//!    frame that entered before `until` must have been offered by then.
//!    Frames whose transmission ended before `until` come back as
//!    [`Outcome`]s, in the order they ended.
//!
//! Every decision (arbitration, collisions, backoff, loss, background
//! traffic) depends only on the frames offered and the network's seed, so
//! the same frames give the same outcomes in `run` and in `sim` whatever
//! order they were offered in: frames entering at one instant are admitted
//! by (enter time, station, receiver, priority), and every random draw
//! comes from the frame it decides for ([`Network::draw`]), not from a
//! stream that one frame more or less would shift.
//!
//! Transmit time of a frame: max(bits, minimum frame) / rate. A lost frame
//! (probability `loss`) still used the medium for its transmit time.

use super::impair::RouteRng;
use serde::{Deserialize, Serialize};
use std::cmp::Ordering;
use std::collections::{BinaryHeap, VecDeque};

/// Propagation window of a shared bus: a station that starts within this
/// long of another has not heard it yet, and the two collide (TrueTime's
/// 1 us).
pub const COLLISION_WINDOW: f64 = 1e-6;
/// Ethernet's binary exponential backoff: the exponent stops growing here.
pub const BACKOFF_CAP: u32 = 10;
/// Ethernet gives a frame up after this many attempts.
pub const MAX_ATTEMPTS: u32 = 16;

/// Salts of [`Network::draw`]: one per decision a frame's draw is for.
const SALT_LOSS: u64 = 1;
const SALT_BACKOFF: u64 = 2;
const SALT_RETRY: u64 = 3;
const SALT_POST_BACKOFF: u64 = 4;

/// SplitMix64's finalizer: a well-mixed 64-bit hash of `x`.
fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// How stations share the medium.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Access {
    /// One link, one FIFO queue for every frame that crosses it, in the
    /// order they entered (a point-to-point link, or a router's output
    /// port). `queue`: frames that may wait besides the one on the wire;
    /// one more is dropped (tail drop).
    Fifo { queue: usize },
    /// A shared bus, CSMA/CD (classic Ethernet): a station with a frame
    /// senses the bus and sends when idle (1-persistent); two sends within
    /// [`COLLISION_WINDOW`] collide, abort, and each station backs off a
    /// random whole number of minimum-frame times in [0, 2^n - 1], n the
    /// attempts so far capped at [`BACKOFF_CAP`]; a frame is given up
    /// after [`MAX_ATTEMPTS`].
    CsmaCd,
    /// CAN (CSMA/AMP): when the bus falls idle, the pending frame with the
    /// lowest priority number wins arbitration; nothing is preempted.
    Can,
    /// TDMA: the cycle is `schedule.len()` slots of `slot` s, slot k
    /// belonging to station `schedule[k]`; a station sends its frames in
    /// its own slots only, and a frame that does not fit in what is left
    /// of the slot goes on in the station's next slot.
    Tdma { slot: f64, schedule: Vec<usize> },
    /// Switched Ethernet: each station has a full-duplex link to one
    /// store-and-forward switch; a frame crosses its sender's link, waits
    /// in the switch's output queue to its receiver, and crosses that
    /// link. The switch's `memory` (bytes) is shared by its queues; a
    /// frame that does not fit is dropped.
    Switched { memory: usize },
    /// A radio channel, 802.11-style CSMA/CA ([`Radio`]): a station
    /// sends once it has heard the channel idle for `difs` plus its
    /// backoff, counted in slots that freeze while the channel is busy;
    /// a frame arrives if the receiver hears it above the threshold,
    /// itself not sending, with every other transmission overlapping it
    /// at least `sir_db` below; otherwise no acknowledgement comes, and
    /// after `ack_timeout` the sender doubles its contention window and
    /// tries again, up to `retry_limit` retransmissions.
    Wireless(Radio),
}

/// The numbers of a radio channel ([`Access::Wireless`]). Received power
/// P_r = P_t - 10 a log10(d / 1 m) dBm (1/d^a, flat inside 1 m).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Radio {
    /// Transmit power (dBm).
    pub power_dbm: f64,
    /// Below this a frame is not received, and a transmission not heard
    /// as a busy channel (dBm).
    pub threshold_dbm: f64,
    /// Path loss exponent a.
    pub exponent: f64,
    /// Signal over the sum of the interfering transmissions' power that a
    /// frame needs to arrive (dB).
    pub sir_db: f64,
    pub difs: f64,
    pub slot: f64,
    pub cw_min: u32,
    pub cw_max: u32,
    pub retry_limit: u32,
    pub ack_timeout: f64,
    /// Each station's position (m), until the owner sets one.
    pub positions: Vec<[f64; 2]>,
}

impl Radio {
    /// 802.11b-like numbers (TrueTime's defaults where it has them: 20
    /// dBm, -48 dBm, a = 3.5, 50 us idle before sending; 20 us slots,
    /// windows of 31 to 1023 slots, 7 retransmissions, 10 dB capture).
    pub fn new(stations: usize) -> Self {
        Radio {
            power_dbm: 20.0,
            threshold_dbm: -48.0,
            exponent: 3.5,
            sir_db: 10.0,
            difs: 50e-6,
            slot: 20e-6,
            cw_min: 31,
            cw_max: 1023,
            retry_limit: 7,
            ack_timeout: 40e-6,
            positions: vec![[0.0, 0.0]; stations],
        }
    }

    /// Received power (dBm) at distance `d` (m).
    pub fn received_dbm(&self, d: f64) -> f64 {
        self.power_dbm - 10.0 * self.exponent * d.max(1.0).log10()
    }

    /// The distance beyond which nothing is heard (m).
    pub fn range(&self) -> f64 {
        10f64.powf((self.power_dbm - self.threshold_dbm) / (10.0 * self.exponent))
    }
}

impl Access {
    pub fn name(&self) -> &'static str {
        match self {
            Access::Fifo { .. } => "fifo",
            Access::CsmaCd => "csma-cd",
            Access::Can => "can",
            Access::Tdma { .. } => "tdma",
            Access::Switched { .. } => "switched",
            Access::Wireless(_) => "wireless",
        }
    }
}

/// A background source: traffic that loads the network without carrying
/// anything the graph reads.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Background {
    /// The station it sends from, and to (switched networks).
    pub station: usize,
    pub to: usize,
    pub bits: u32,
    pub priority: u32,
    pub pattern: Pattern,
}

/// When a background source sends.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Pattern {
    /// Every `period` s from `offset`.
    Periodic { period: f64, offset: f64 },
    /// Exponential gaps of mean 1/`rate`.
    Poisson { rate: f64 },
    /// Every `period` s during `on` s, then silent for `off` s.
    OnOff { on: f64, off: f64, period: f64 },
    /// At each multiple of `tick`, with probability `p` (TrueTime's
    /// "networked" interferer: 0.3 each ms).
    Bernoulli { tick: f64, p: f64 },
}

/// One network: its medium and numbers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NetworkSpec {
    pub access: Access,
    /// Data rate (bit/s).
    pub rate: f64,
    /// Minimum frame (bits): a shorter frame takes this long to send.
    pub min_frame: u32,
    /// Probability that a transmitted frame is lost anyway.
    pub loss: f64,
    pub seed: u64,
    /// Stations (the nodes that send or receive on it), by name.
    pub stations: Vec<String>,
    pub background: Vec<Background>,
}

impl NetworkSpec {
    /// Time on the wire of a frame of `bits`.
    pub fn tx_time(&self, bits: u32) -> f64 {
        bits.max(self.min_frame) as f64 / self.rate
    }

    /// The share of the medium the background sources take on average.
    pub fn background_load(&self) -> f64 {
        self.background
            .iter()
            .map(|b| {
                let per_s = match b.pattern {
                    Pattern::Periodic { period, .. } => 1.0 / period,
                    Pattern::Poisson { rate } => rate,
                    Pattern::OnOff { on, off, period } => on / (on + off) / period,
                    Pattern::Bernoulli { tick, p } => p / tick,
                };
                per_s * self.tx_time(b.bits)
            })
            .sum()
    }

    /// Check the numbers; `Err` names the field.
    pub fn validate(&self) -> Result<(), String> {
        let n = self.stations.len();
        if !(self.rate.is_finite() && self.rate > 0.0) {
            return Err(format!("rate must be > 0 bit/s, got {}", self.rate));
        }
        if self.min_frame == 0 {
            return Err("min_frame must be at least 1 bit".into());
        }
        if !(0.0..1.0).contains(&self.loss) {
            return Err(format!("loss must be in [0, 1), got {}", self.loss));
        }
        match &self.access {
            Access::Tdma { slot, schedule } => {
                if !(slot.is_finite() && *slot > 0.0) {
                    return Err(format!("slot must be > 0 s, got {slot}"));
                }
                if schedule.is_empty() {
                    return Err("schedule must name at least one station".into());
                }
                if let Some(s) = schedule.iter().find(|&&s| s >= n) {
                    return Err(format!("schedule names station {s} of {n}"));
                }
            }
            Access::Wireless(r) => {
                if r.positions.len() != n {
                    return Err(format!("{} positions for {n} stations", r.positions.len()));
                }
                let ok = [r.exponent, r.difs, r.slot, r.ack_timeout]
                    .iter()
                    .all(|x| x.is_finite() && *x > 0.0)
                    && r.power_dbm.is_finite()
                    && r.threshold_dbm.is_finite()
                    && r.sir_db.is_finite()
                    && r.cw_min <= r.cw_max
                    && r.cw_max < (1 << 20);
                if !ok {
                    return Err("radio: exponent, difs, slot, ack_timeout must be > 0, cw_min <= cw_max < 2^20".into());
                }
            }
            Access::Fifo { .. } | Access::Switched { .. } | Access::CsmaCd | Access::Can => {}
        }
        for (i, b) in self.background.iter().enumerate() {
            let at = format!("background[{i}]");
            if b.station >= n || b.to >= n {
                return Err(format!("{at}: station {} or to {} of {n}", b.station, b.to));
            }
            let ok = match b.pattern {
                Pattern::Periodic { period, offset } => period > 0.0 && offset >= 0.0,
                Pattern::Poisson { rate } => rate > 0.0,
                Pattern::OnOff { on, off, period } => on > 0.0 && off >= 0.0 && period > 0.0,
                Pattern::Bernoulli { tick, p } => tick > 0.0 && (0.0..=1.0).contains(&p),
            };
            if !ok {
                return Err(format!("{at}: its pattern's numbers must be positive"));
            }
        }
        Ok(())
    }
}

/// A frame offered to the network.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Frame {
    /// The owner's tag (for a channel: route and sequence number).
    pub tag: u64,
    pub station: usize,
    /// Receiving station (switched networks route by it).
    pub to: usize,
    /// When the frame entered the network (s).
    pub enter: f64,
    pub bits: u32,
    /// Lower wins (CAN).
    pub priority: u32,
}

/// Why a frame did not arrive.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Lost {
    /// Transmitted, and lost anyway (`loss`).
    Medium,
    /// No room in a queue (FIFO link, switch memory).
    QueueFull,
    /// Given up after [`MAX_ATTEMPTS`] collisions (CSMA/CD), or after
    /// `retry_limit` retransmissions without an acknowledgement (radio).
    Collisions,
}

/// What the network did with one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Outcome {
    pub tag: u64,
    pub station: usize,
    pub enter: f64,
    /// When its last bit arrived (or, if dropped, when it was dropped).
    pub finish: f64,
    /// Time on the wire, all attempts and hops included.
    pub tx: f64,
    pub collisions: u32,
    pub lost: Option<Lost>,
    /// A background source's frame.
    pub background: bool,
}

impl Outcome {
    /// Time spent waiting: in queues, in arbitration, backing off.
    pub fn queued(&self) -> f64 {
        (self.finish - self.enter - self.tx).max(0.0)
    }
}

/// What the medium was doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Activity {
    /// A frame on the wire (a switch's link: `station` is the link's).
    Sending,
    /// Two or more sends colliding.
    Collision,
}

/// One stretch of activity on the medium; idle is what lies between.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Busy {
    pub from: f64,
    pub to: f64,
    pub station: usize,
    pub what: Activity,
}

#[derive(Debug, Clone, Copy)]
struct Queued {
    f: Frame,
    background: bool,
    tx_so_far: f64,
    collisions: u32,
}

/// Admission order: enter time, station, the graph's frames before the
/// background's, receiver, priority, then the owner's tag (which may
/// differ between `run` and `sim`: it orders only frames alike in all
/// else).
#[derive(Debug, Clone, Copy)]
struct Pending(Queued);
impl PartialEq for Pending {
    fn eq(&self, o: &Self) -> bool {
        self.cmp(o) == Ordering::Equal
    }
}
impl Eq for Pending {}
impl PartialOrd for Pending {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Pending {
    // reversed: BinaryHeap pops the earliest
    fn cmp(&self, o: &Self) -> Ordering {
        let (a, b) = (&self.0.f, &o.0.f);
        b.enter
            .total_cmp(&a.enter)
            .then(b.station.cmp(&a.station))
            .then(o.0.background.cmp(&self.0.background))
            .then(b.to.cmp(&a.to))
            .then(b.priority.cmp(&a.priority))
            .then(b.tag.cmp(&a.tag))
    }
}

/// A frame on a wire.
#[derive(Debug, Clone, Copy)]
struct OnWire {
    q: Queued,
    start: f64,
    end: f64,
}

/// A station's send on a CSMA/CD bus (its frame stays at the head of its
/// queue until the send ends).
#[derive(Debug, Clone, Copy)]
struct Attempt {
    station: usize,
    start: f64,
    end: f64,
    collided: bool,
}

#[derive(Debug, Default)]
struct Station {
    queue: VecDeque<Queued>,
    /// When it next senses the bus (CSMA/CD), with a frame at the head.
    ready: f64,
    /// TDMA: what is left to send of the head frame.
    left: f64,
}

/// Where a radio station is in 802.11's procedure.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    /// Nothing to send.
    Idle,
    /// The channel is idle since `since`: it sends at since + difs + k slots.
    Defer { since: f64 },
    /// Waiting for the channel to fall idle (its backoff frozen).
    WaitIdle,
    /// Its frame is on the air until `next`.
    Sending,
    /// No acknowledgement: it tries again at `next`.
    WaitAck,
}

#[derive(Debug, Clone, Copy)]
struct RadioState {
    phase: Phase,
    next: f64,
    /// Backoff slots still to wait.
    k: u32,
    cw: u32,
    retries: u32,
}

/// A frame on the air.
#[derive(Debug, Clone, Copy)]
struct AirTx {
    station: usize,
    to: usize,
    start: f64,
    end: f64,
    done: bool,
}

/// A background source's state.
struct Source {
    spec: Background,
    rng: RouteRng,
    next: f64,
    count: u64,
}

impl Source {
    fn new(spec: Background, seed: u64, i: usize) -> Self {
        let mut s = Source {
            rng: RouteRng::new(seed, i, "network-background"),
            spec,
            next: 0.0,
            count: 0,
        };
        s.next = s.first();
        s
    }
    fn first(&mut self) -> f64 {
        match self.spec.pattern {
            Pattern::Periodic { offset, .. } => offset,
            Pattern::Poisson { rate } => self.exp(rate),
            Pattern::OnOff { .. } => 0.0,
            Pattern::Bernoulli { tick, p } => self.bernoulli_from(0, tick, p),
        }
    }
    fn exp(&mut self, rate: f64) -> f64 {
        -(1.0 - self.rng.uniform()).ln() / rate
    }
    /// The first multiple k·tick, k ≥ `k0`, at which the coin comes up.
    fn bernoulli_from(&mut self, k0: u64, tick: f64, p: f64) -> f64 {
        let mut k = k0;
        loop {
            if self.rng.uniform() < p {
                return k as f64 * tick;
            }
            k += 1;
            if p <= 0.0 || k > k0 + 1_000_000_000 {
                return f64::INFINITY;
            }
        }
    }
    fn advance(&mut self) {
        self.count += 1;
        let t = self.next;
        self.next = match self.spec.pattern {
            Pattern::Periodic { period, offset } => offset + self.count as f64 * period,
            Pattern::Poisson { rate } => t + self.exp(rate),
            Pattern::OnOff { on, off, period } => {
                let cycle = on + off;
                let n = t + period;
                let start = (n / cycle).floor() * cycle;
                if n - start < on {
                    n
                } else {
                    start + cycle
                }
            }
            Pattern::Bernoulli { tick, p } => {
                let k = (t / tick).round() as u64 + 1;
                self.bernoulli_from(k, tick, p)
            }
        };
    }
}

/// One network's state (see the module's documentation).
pub struct Network {
    pub spec: NetworkSpec,
    now: f64,
    pending: BinaryHeap<Pending>,
    stations: Vec<Station>,
    sources: Vec<Source>,
    /// FIFO link, CAN, TDMA: the one frame on the wire.
    wire: Vec<OnWire>,
    /// CSMA/CD: the sends on the bus.
    csma: Vec<Attempt>,
    /// FIFO: its one queue.
    fifo: VecDeque<Queued>,
    /// Switched: per station, its uplink queue and what is on it; per
    /// station, the switch's output queue to it and what is on it.
    up: Vec<VecDeque<Queued>>,
    up_wire: Vec<Option<OnWire>>,
    down: Vec<VecDeque<Queued>>,
    down_wire: Vec<Option<OnWire>>,
    switch_bytes: usize,
    /// TDMA: the slot now running and when it ends.
    slot_k: u64,
    /// Radio: each station's state, what is on the air, and the
    /// positions the owner set (time, [x, y]) per station.
    radio: Vec<RadioState>,
    air: Vec<AirTx>,
    tracks: Vec<VecDeque<(f64, [f64; 2])>>,
    late: u64,
    /// Everything up to here is decided: a frame offered now with an
    /// earlier enter time is late.
    committed: f64,
    trace: Vec<Busy>,
    keep_trace: bool,
}

impl Network {
    pub fn new(spec: NetworkSpec) -> Self {
        let n = spec.stations.len();
        let sources = spec
            .background
            .iter()
            .enumerate()
            .map(|(i, b)| Source::new(b.clone(), spec.seed, i))
            .collect();
        Network {
            now: 0.0,
            pending: BinaryHeap::new(),
            stations: (0..n).map(|_| Station::default()).collect(),
            sources,
            wire: Vec::new(),
            csma: Vec::new(),
            fifo: VecDeque::new(),
            up: (0..n).map(|_| VecDeque::new()).collect(),
            up_wire: vec![None; n],
            down: (0..n).map(|_| VecDeque::new()).collect(),
            down_wire: vec![None; n],
            switch_bytes: 0,
            slot_k: 0,
            radio: vec![
                RadioState {
                    phase: Phase::Idle,
                    next: f64::INFINITY,
                    k: 0,
                    cw: match &spec.access {
                        Access::Wireless(r) => r.cw_min,
                        _ => 0,
                    },
                    retries: 0,
                };
                n
            ],
            air: Vec::new(),
            tracks: (0..n).map(|_| VecDeque::new()).collect(),
            late: 0,
            committed: f64::NEG_INFINITY,
            trace: Vec::new(),
            keep_trace: true,
            spec,
        }
    }

    /// Keep no activity trace (long runs that draw none).
    pub fn without_trace(mut self) -> Self {
        self.keep_trace = false;
        self
    }

    /// Frames offered after the horizon had passed their enter time.
    pub fn late(&self) -> u64 {
        self.late
    }

    /// The activity so far, taken (the trace restarts empty).
    pub fn take_trace(&mut self) -> Vec<Busy> {
        std::mem::take(&mut self.trace)
    }

    /// Keep an activity trace (the default), or not, from now on.
    pub fn set_trace(&mut self, keep: bool) {
        self.keep_trace = keep;
    }

    /// The time up to which the trace is whole: every stretch of activity
    /// that started before it has been traced. A stretch is traced when it
    /// starts, except a CSMA/CD send or a radio transmission, traced when
    /// it ends (only then is it known whether it collided).
    pub fn trace_settled(&self) -> f64 {
        let sending = self
            .csma
            .iter()
            .map(|a| a.start)
            .chain(self.air.iter().filter(|a| !a.done).map(|a| a.start))
            .fold(f64::INFINITY, f64::min);
        self.committed.max(self.now).min(sending)
    }

    /// Offer a frame (see the module's documentation).
    pub fn offer(&mut self, mut f: Frame) {
        if f.enter.is_nan() || f.enter <= self.committed {
            f.enter = self.committed.max(self.now);
            self.late += 1;
        }
        self.pending.push(Pending(Queued {
            f,
            background: false,
            tx_so_far: 0.0,
            collisions: 0,
        }));
    }

    /// The earliest time at which something happens next, frames not yet
    /// offered aside: when a wake-up to [`advance`](Self::advance) past it
    /// is due.
    pub fn next_event(&self) -> f64 {
        let p = self.pending.peek().map_or(f64::INFINITY, |p| p.0.f.enter);
        let s = self
            .sources
            .iter()
            .map(|s| s.next)
            .fold(f64::INFINITY, f64::min);
        p.min(s).min(self.internal_next())
    }

    /// Run the model up to `until`, inclusive: every frame that entered
    /// at or before `until` must have been offered (see the module's
    /// documentation). Outcomes of frames that ended by `until` are
    /// appended to `out`, in the order they ended.
    pub fn advance(&mut self, until: f64, out: &mut Vec<Outcome>) {
        self.advance_lagged(until, 0.0, out)
    }

    /// [`advance`](Self::advance) through every event at t with
    /// t + `lag` <= `now`: what an owner that waits `lag` for frames
    /// (a channel's guard) may decide at `now`, compared the way its
    /// wake-up time, [`next_event`](Self::next_event) + `lag`, was
    /// computed (no rounding of `now - lag` can skip that event).
    pub fn advance_lagged(&mut self, now: f64, lag: f64, out: &mut Vec<Outcome>) {
        loop {
            let t = self.next_event();
            if !t.is_finite() || t + lag > now {
                break;
            }
            self.now = t;
            self.finish(t, out);
            self.generate(t);
            while self.pending.peek().is_some_and(|p| p.0.f.enter <= t) {
                let q = self.pending.pop().expect("peeked").0;
                self.enqueue(q, out);
            }
            self.start(t);
        }
        self.committed = self.committed.max(now - lag);
    }

    fn generate(&mut self, t: f64) {
        for (i, s) in self.sources.iter_mut().enumerate() {
            while s.next <= t {
                let b = &s.spec;
                self.pending.push(Pending(Queued {
                    f: Frame {
                        tag: (i as u64) << 40 | s.count,
                        station: b.station,
                        to: b.to,
                        enter: s.next,
                        bits: b.bits,
                        priority: b.priority,
                    },
                    background: true,
                    tx_so_far: 0.0,
                    collisions: 0,
                }));
                s.advance();
            }
        }
    }

    fn done(q: &Queued, finish: f64, lost: Option<Lost>) -> Outcome {
        Outcome {
            tag: q.f.tag,
            station: q.f.station,
            enter: q.f.enter,
            finish,
            tx: q.tx_so_far,
            collisions: q.collisions,
            lost,
            background: q.background,
        }
    }

    /// A uniform draw in [0, 1) for frame `q`'s decision `salt`, from the
    /// frame's identity (station, receiver, enter time, priority; a
    /// background frame's tag), its attempts so far and the seed: never
    /// from how many draws came before. A frame that entered late in `run`
    /// then perturbs only the frames it met, and once the queues drain
    /// the network takes `sim`'s decisions again (with one stream of
    /// draws, one draw more or less would shift every later one).
    fn draw(&self, q: &Queued, salt: u64) -> f64 {
        let tag = if q.background { q.f.tag } else { u64::MAX };
        let mut h = self.spec.seed ^ 0x6a09_e667_f3bc_c908;
        for v in [
            q.f.station as u64,
            q.f.to as u64,
            q.f.enter.to_bits(),
            q.f.priority as u64,
            tag,
            q.collisions as u64,
            salt,
        ] {
            h = splitmix64(h ^ v);
        }
        (h >> 11) as f64 / (1u64 << 53) as f64
    }

    /// A frame's last bit has arrived at `t`: lost on the way or not.
    fn arrived(&mut self, q: &Queued, t: f64, out: &mut Vec<Outcome>) {
        let lost = (self.spec.loss > 0.0 && self.draw(q, SALT_LOSS) < self.spec.loss)
            .then_some(Lost::Medium);
        out.push(Self::done(q, t, lost));
    }

    fn busy(&mut self, from: f64, to: f64, station: usize, what: Activity) {
        if self.keep_trace && to > from {
            self.trace.push(Busy {
                from,
                to,
                station,
                what,
            });
        }
    }

    fn enqueue(&mut self, q: Queued, out: &mut Vec<Outcome>) {
        let t = q.f.enter;
        match self.spec.access {
            Access::Fifo { queue } => {
                if self.fifo.len() + self.wire.len() > queue {
                    out.push(Self::done(&q, t, Some(Lost::QueueFull)));
                } else {
                    self.fifo.push_back(q);
                }
            }
            Access::CsmaCd => {
                let s = &mut self.stations[q.f.station];
                if s.queue.is_empty() {
                    s.ready = t;
                }
                s.queue.push_back(q);
            }
            Access::Can => self.stations[q.f.station].queue.push_back(q),
            Access::Tdma { .. } => {
                let tx = self.spec.tx_time(q.f.bits);
                let s = &mut self.stations[q.f.station];
                if s.queue.is_empty() {
                    s.left = tx;
                }
                s.queue.push_back(q);
            }
            Access::Switched { .. } => self.up[q.f.station].push_back(q),
            Access::Wireless(_) => {
                let si = q.f.station;
                self.stations[si].queue.push_back(q);
                let st = &mut self.radio[si];
                if st.phase == Phase::Idle {
                    // a channel idle for difs from now: it sends without
                    // a backoff
                    st.k = 0;
                    st.phase = Phase::WaitIdle;
                    st.next = t;
                }
            }
        }
    }

    fn internal_next(&self) -> f64 {
        let inf = f64::INFINITY;
        let wire = self.wire.iter().map(|w| w.end).fold(inf, f64::min);
        let idle_with_work = |busy: bool, work: bool| if !busy && work { self.now } else { inf };
        match &self.spec.access {
            Access::Fifo { .. } => {
                wire.min(idle_with_work(!self.wire.is_empty(), !self.fifo.is_empty()))
            }
            Access::Can => wire.min(idle_with_work(
                !self.wire.is_empty(),
                self.stations.iter().any(|s| !s.queue.is_empty()),
            )),
            Access::CsmaCd => self
                .stations
                .iter()
                .enumerate()
                .filter(|(i, s)| !s.queue.is_empty() && !self.csma.iter().any(|a| a.station == *i))
                .map(|(_, s)| s.ready)
                .fold(
                    self.csma.iter().map(|a| a.end).fold(inf, f64::min),
                    f64::min,
                ),
            Access::Tdma { slot, .. } => {
                if self.stations.iter().all(|s| s.queue.is_empty()) && self.wire.is_empty() {
                    inf
                } else {
                    wire.min((self.slot_k + 1) as f64 * slot)
                }
            }
            Access::Wireless(_) => self
                .radio
                .iter()
                .filter(|r| r.phase != Phase::Idle)
                .map(|r| r.next)
                .fold(inf, f64::min),
            Access::Switched { .. } => {
                let ends = self
                    .up_wire
                    .iter()
                    .chain(&self.down_wire)
                    .flatten()
                    .map(|w| w.end)
                    .fold(inf, f64::min);
                let work = self
                    .up
                    .iter()
                    .zip(&self.up_wire)
                    .chain(self.down.iter().zip(&self.down_wire))
                    .any(|(q, w)| !q.is_empty() && w.is_none());
                ends.min(idle_with_work(false, work))
            }
        }
    }

    /// What ends at `t` (transmissions, slots), before the frames entering
    /// at `t` are admitted.
    fn finish(&mut self, t: f64, out: &mut Vec<Outcome>) {
        match self.spec.access.clone() {
            Access::Fifo { .. } | Access::Can => {
                if let Some(w) = self.wire.first().copied().filter(|w| w.end <= t) {
                    self.wire.clear();
                    self.arrived(&w.q, w.end, out);
                }
            }
            Access::CsmaCd => self.finish_csma(t, out),
            Access::Tdma { slot, .. } => self.finish_tdma(t, slot, out),
            Access::Switched { memory } => self.finish_switched(t, memory, out),
            Access::Wireless(r) => self.finish_radio(t, &r, out),
        }
    }

    /// What starts at `t`, the frames entering at `t` admitted.
    fn start(&mut self, t: f64) {
        match self.spec.access.clone() {
            Access::Fifo { .. } => {
                if self.wire.is_empty() {
                    if let Some(q) = self.fifo.pop_front() {
                        self.put_on_wire(q, t);
                    }
                }
            }
            Access::Can => self.start_can(t),
            Access::CsmaCd => self.start_csma(t),
            Access::Tdma { slot, schedule } => self.start_tdma(t, slot, &schedule),
            Access::Switched { .. } => self.start_switched(t),
            Access::Wireless(r) => self.start_radio(t, &r),
        }
    }

    /// Set where `station` is from time `t` on (a wireless network's
    /// positions follow the nodes; each station's times in order).
    pub fn set_position(&mut self, station: usize, t: f64, xy: [f64; 2]) {
        let Some(track) = self.tracks.get_mut(station) else {
            return;
        };
        if track.back().is_some_and(|b| t < b.0) || !(xy[0].is_finite() && xy[1].is_finite()) {
            return;
        }
        track.push_back((t, xy));
        // keep the last position before what is still to decide
        let keep_from = self.committed.min(self.now) - 1.0;
        while track.len() > 2 && track[1].0 <= keep_from {
            track.pop_front();
        }
    }

    fn position(&self, r: &Radio, station: usize, t: f64) -> [f64; 2] {
        let track = &self.tracks[station];
        match track.iter().rev().find(|p| p.0 <= t).or(track.front()) {
            Some(p) => p.1,
            None => r.positions[station],
        }
    }

    /// Received power (dBm) at `to` of a transmission `from` starting at t.
    fn heard_dbm(&self, r: &Radio, from: usize, to: usize, t: f64) -> f64 {
        let (a, b) = (self.position(r, from, t), self.position(r, to, t));
        r.received_dbm((a[0] - b[0]).hypot(a[1] - b[1]))
    }

    fn audible(&self, r: &Radio, tx: &AirTx, at: usize) -> bool {
        tx.station != at && self.heard_dbm(r, tx.station, at, tx.start) >= r.threshold_dbm
    }

    fn finish_radio(&mut self, t: f64, r: &Radio, out: &mut Vec<Outcome>) {
        let sir = 10f64.powf(r.sir_db / 10.0);
        for i in 0..self.air.len() {
            let x = self.air[i];
            if x.done || x.end > t {
                continue;
            }
            self.air[i].done = true;
            // heard, not sending itself, and above every interferer
            let signal = self.heard_dbm(r, x.station, x.to, x.start);
            let mut ok = signal >= r.threshold_dbm;
            let mut interference = 0.0;
            for y in &self.air {
                let overlaps = y.start < x.end && y.end > x.start;
                if std::ptr::eq(y, &self.air[i]) || !overlaps {
                    continue;
                }
                if y.station == x.to {
                    ok = false;
                }
                interference += 10f64.powf(self.heard_dbm(r, y.station, x.to, y.start) / 10.0);
            }
            if interference > 0.0 && 10f64.powf(signal / 10.0) / interference < sir {
                ok = false;
            }
            let what = if ok {
                Activity::Sending
            } else {
                Activity::Collision
            };
            self.busy(x.start, x.end, x.station, what);
            let si = x.station;
            let mut q = self.stations[si]
                .queue
                .pop_front()
                .expect("a frame on the air");
            q.tx_so_far += x.end - x.start;
            let st = &mut self.radio[si];
            if ok || st.retries >= r.retry_limit {
                if ok {
                    self.arrived(&q, x.end, out);
                } else {
                    q.collisions += 1;
                    out.push(Self::done(&q, x.end, Some(Lost::Collisions)));
                }
                let st = &mut self.radio[si];
                st.retries = 0;
                st.cw = r.cw_min;
                if self.stations[si].queue.is_empty() {
                    st.phase = Phase::Idle;
                    st.next = f64::INFINITY;
                } else {
                    // the next frame waits a backoff (802.11's post-backoff)
                    let head = self.stations[si].queue[0];
                    let u = self.draw(&head, SALT_POST_BACKOFF);
                    let st = &mut self.radio[si];
                    st.k = (u * (st.cw as f64 + 1.0)).floor() as u32;
                    st.phase = Phase::WaitIdle;
                    st.next = x.end;
                }
            } else {
                q.collisions += 1;
                let u = self.draw(&q, SALT_RETRY);
                self.stations[si].queue.push_front(q);
                let st = &mut self.radio[si];
                st.retries += 1;
                st.cw = (2 * st.cw + 1).min(r.cw_max);
                st.k = (u * (st.cw as f64 + 1.0)).floor() as u32;
                st.phase = Phase::WaitAck;
                st.next = x.end + r.ack_timeout;
            }
        }
        // what no frame still on the air overlaps is forgotten
        let first = self
            .air
            .iter()
            .filter(|a| !a.done)
            .map(|a| a.start)
            .fold(f64::INFINITY, f64::min);
        self.air.retain(|a| !a.done || a.end > first);
    }

    fn start_radio(&mut self, t: f64, r: &Radio) {
        for si in 0..self.radio.len() {
            let st = self.radio[si];
            if st.next > t {
                continue;
            }
            match st.phase {
                Phase::Idle | Phase::Sending => {}
                Phase::WaitIdle | Phase::WaitAck => {
                    let busy = self
                        .air
                        .iter()
                        .filter(|a| a.start <= t && a.end > t && self.audible(r, a, si))
                        .map(|a| a.end)
                        .reduce(f64::max);
                    let st = &mut self.radio[si];
                    match busy {
                        Some(end) => {
                            st.phase = Phase::WaitIdle;
                            st.next = end;
                        }
                        None => {
                            st.phase = Phase::Defer { since: t };
                            st.next = t + r.difs + st.k as f64 * r.slot;
                        }
                    }
                }
                Phase::Defer { .. } => {
                    // idle all along (a heard start freezes the backoff
                    // at once, below): send
                    let head = self.stations[si]
                        .queue
                        .front()
                        .expect("a station deferring has a frame");
                    let tx = self.spec.tx_time(head.f.bits);
                    let to = head.f.to;
                    self.air.push(AirTx {
                        station: si,
                        to,
                        start: t,
                        end: t + tx,
                        done: false,
                    });
                    let st = &mut self.radio[si];
                    st.phase = Phase::Sending;
                    st.next = t + tx;
                    // every station that hears it and was counting down
                    // (not to send at this same instant) freezes
                    let new = *self.air.last().expect("pushed");
                    for o in 0..self.radio.len() {
                        if let Phase::Defer { since } = self.radio[o].phase {
                            if self.radio[o].next > t && self.audible(r, &new, o) {
                                let counted = t - since - r.difs;
                                let done = if counted > 0.0 {
                                    (counted / r.slot).floor() as u32
                                } else {
                                    0
                                };
                                let so = &mut self.radio[o];
                                so.k -= done.min(so.k);
                                so.phase = Phase::WaitIdle;
                                so.next = new.end;
                            }
                        }
                    }
                }
            }
        }
    }

    fn put_on_wire(&mut self, mut q: Queued, t: f64) {
        let tx = self.spec.tx_time(q.f.bits);
        q.tx_so_far += tx;
        self.busy(t, t + tx, q.f.station, Activity::Sending);
        self.wire.push(OnWire {
            q,
            start: t,
            end: t + tx,
        });
    }

    fn start_can(&mut self, t: f64) {
        if !self.wire.is_empty() {
            return;
        }
        // arbitration among every pending frame: the lowest priority
        // number; ties by enter time, then station (the lower
        // identifier), then tag
        let key = |si: usize, q: &Queued| (q.f.priority, q.f.enter, si, q.f.tag);
        let best = self
            .stations
            .iter()
            .enumerate()
            .flat_map(|(si, s)| s.queue.iter().enumerate().map(move |(qi, q)| (si, qi, q)))
            .min_by(|a, b| {
                key(a.0, a.2)
                    .partial_cmp(&key(b.0, b.2))
                    .unwrap_or(Ordering::Equal)
            })
            .map(|(si, qi, _)| (si, qi));
        if let Some((si, qi)) = best {
            let q = self.stations[si].queue.remove(qi).expect("found above");
            self.put_on_wire(q, t);
        }
    }

    fn finish_csma(&mut self, t: f64, out: &mut Vec<Outcome>) {
        let slot = self.spec.tx_time(self.spec.min_frame);
        let mut i = 0;
        while i < self.csma.len() {
            if self.csma[i].end > t {
                i += 1;
                continue;
            }
            let a = self.csma.remove(i);
            let st = &mut self.stations[a.station];
            let mut q = st
                .queue
                .pop_front()
                .expect("a station on the wire has a frame");
            q.tx_so_far += a.end - a.start;
            let what = if a.collided {
                Activity::Collision
            } else {
                Activity::Sending
            };
            self.busy(a.start, a.end, a.station, what);
            if !a.collided {
                self.arrived(&q, a.end, out);
            } else if q.collisions + 1 >= MAX_ATTEMPTS {
                q.collisions += 1;
                out.push(Self::done(&q, a.end, Some(Lost::Collisions)));
            } else {
                q.collisions += 1;
                let n = q.collisions.min(BACKOFF_CAP);
                let k = (self.draw(&q, SALT_BACKOFF) * (1u64 << n) as f64).floor();
                let st = &mut self.stations[a.station];
                st.queue.push_front(q);
                st.ready = a.end + k * slot;
                continue;
            }
            let st = &mut self.stations[a.station];
            if let Some(h) = st.queue.front() {
                st.ready = h.f.enter.max(t);
            }
        }
    }

    fn start_csma(&mut self, t: f64) {
        for si in 0..self.stations.len() {
            let st = &self.stations[si];
            if st.queue.is_empty() || st.ready > t || self.csma.iter().any(|a| a.station == si) {
                continue;
            }
            // a send that started at least a window ago is heard: wait
            // for its end (1-persistent)
            let heard = self
                .csma
                .iter()
                .filter(|a| a.start + COLLISION_WINDOW <= t)
                .map(|a| a.end)
                .reduce(f64::max);
            if let Some(end) = heard {
                self.stations[si].ready = end;
                continue;
            }
            let tx = self.spec.tx_time(st.queue[0].f.bits);
            if self.csma.is_empty() {
                self.csma.push(Attempt {
                    station: si,
                    start: t,
                    end: t + tx,
                    collided: false,
                });
            } else {
                // sends not heard yet: all collide, and abort when the
                // last of them (this one) is heard
                let abort = t + COLLISION_WINDOW;
                for a in self.csma.iter_mut() {
                    a.collided = true;
                    a.end = abort;
                }
                self.csma.push(Attempt {
                    station: si,
                    start: t,
                    end: abort,
                    collided: true,
                });
            }
        }
    }

    fn finish_tdma(&mut self, t: f64, slot: f64, out: &mut Vec<Outcome>) {
        let k = (t / slot).floor() as u64;
        let k = if (k + 1) as f64 * slot <= t { k + 1 } else { k };
        self.slot_k = self.slot_k.max(k);
        // the piece on the wire ends: the frame is done, or waits for the
        // station's next slot
        if let Some(w) = self.wire.first().copied().filter(|w| w.end <= t) {
            self.wire.clear();
            let st = &mut self.stations[w.q.f.station];
            st.left -= w.end - w.start;
            // done, up to rounding: a remainder too small to move the
            // clock at this time would never be sent
            if st.left <= 1e-9 * slot || w.end + st.left <= w.end {
                let mut q = st.queue.pop_front().expect("on the wire");
                if let Some(h) = st.queue.front() {
                    st.left = self.spec.tx_time(h.f.bits);
                }
                q.tx_so_far = self.spec.tx_time(q.f.bits);
                self.arrived(&q, w.end, out);
            }
        }
    }

    fn start_tdma(&mut self, t: f64, slot: f64, schedule: &[usize]) {
        if !self.wire.is_empty() {
            return;
        }
        let owner = schedule[(self.slot_k % schedule.len() as u64) as usize];
        let slot_end = (self.slot_k + 1) as f64 * slot;
        let st = &self.stations[owner];
        if let Some(q) = st.queue.front().copied() {
            let end = (t + st.left).min(slot_end);
            if end > t {
                self.busy(t, end, owner, Activity::Sending);
                self.wire.push(OnWire { q, start: t, end });
            }
        }
    }

    fn finish_switched(&mut self, t: f64, memory: usize, out: &mut Vec<Outcome>) {
        for s in 0..self.stations.len() {
            // into the switch's output queue, or dropped for want of room
            if let Some(w) = self.up_wire[s].filter(|w| w.end <= t) {
                self.up_wire[s] = None;
                let bytes = (w.q.f.bits as usize).div_ceil(8);
                if self.switch_bytes + bytes > memory {
                    out.push(Self::done(&w.q, w.end, Some(Lost::QueueFull)));
                } else {
                    self.switch_bytes += bytes;
                    self.down[w.q.f.to].push_back(w.q);
                }
            }
            if let Some(w) = self.down_wire[s].filter(|w| w.end <= t) {
                self.down_wire[s] = None;
                self.arrived(&w.q, w.end, out);
            }
        }
    }

    fn start_switched(&mut self, t: f64) {
        for s in 0..self.stations.len() {
            if self.up_wire[s].is_none() {
                if let Some(mut q) = self.up[s].pop_front() {
                    let tx = self.spec.tx_time(q.f.bits);
                    q.tx_so_far += tx;
                    self.busy(t, t + tx, s, Activity::Sending);
                    self.up_wire[s] = Some(OnWire {
                        q,
                        start: t,
                        end: t + tx,
                    });
                }
            }
            if self.down_wire[s].is_none() {
                if let Some(mut q) = self.down[s].pop_front() {
                    self.switch_bytes -= (q.f.bits as usize).div_ceil(8);
                    let tx = self.spec.tx_time(q.f.bits);
                    q.tx_so_far += tx;
                    self.busy(t, t + tx, s, Activity::Sending);
                    self.down_wire[s] = Some(OnWire {
                        q,
                        start: t,
                        end: t + tx,
                    });
                }
            }
        }
    }
}

#[cfg(test)]
#[path = "medium_tests.rs"]
mod tests;
