//! Wave lines that stay passive whatever the network does: time-varying
//! delays, jitter, losses, duplicates and reordering (beyond the
//! dissertation: its Section 9.2 leaves this as future work).
//!
//! A wave line carries samples w_k of a wave variable from a sender to a
//! receiver. Its stored energy is what went in minus what came out,
//! E(t) = ½∫|w_in|² - ½∫|w_out|² ((3.15), (5.13) per direction); the line is
//! passive when E(t) ≥ 0 for all t. With a constant delay and a receiver
//! that holds each sample as long as the sender did, E is the energy in
//! flight, ≥ 0. A time-varying delay T(t) breaks this: the receiver sees
//! w(t - T(t)) and ∫|w(t - T(t))|² dt = ∫|w(σ)|²/(1 - Ṫ) dσ, so while the
//! delay grows (Ṫ > 0) it outputs more than was sent; a lost sample makes a
//! zero-order hold repeat the previous one, which can carry more energy than
//! the lost one did.
//!
//! Every sample carries the sender's cumulative energy e_k = ½Σ_{i≤k}|w_i|²h_i
//! (h_i: how long the sender held it), its send time (the envelope's stamp,
//! on the shared clock) and its sequence number. The receiver therefore
//! measures each sample's delay T_k = a_k - s_k (arrival minus stamp) and its
//! rate, counts the missing ones, and knows how much energy has been put
//! into the line up to the newest sample it holds, lost samples included
//! (the counter is cumulative, so a loss loses no accounting). Its own
//! output is ½Σ|y_j|²h over its ticks. The certificate is the receiver's
//! view of the stored energy, E_rx = e_received - e_output: it is never
//! above the line's true stored energy (energy still in flight is not yet
//! counted), so E_rx ≥ 0 proves the line passive.
//!
//! Remedies, chosen per receiving end:
//! - [`Remedy::None`]: today's receiver, a zero-order hold of the latest
//!   arrival; only observed.
//! - [`Remedy::TvGain`]: the time-varying-delay gain of Lozano, Chopra and
//!   Spong ("Passivation of force reflecting bilateral teleoperators with
//!   time varying delay", Mechatronics 2002; Chopra, Spong, Lozano, "Adaptive
//!   coordination control of bilateral teleoperators with time delay", CDC
//!   2004): the receiver scales the arriving wave by f with f² ≤ 1 - Ṫ, which
//!   makes ∫|f w(t - T)|² dt ≤ ∫|w|² dσ. Here 1 - Ṫ is measured between the
//!   samples the receiver applies, as Δstamp/Δarrival, and capped at 1 (no
//!   amplification while the delay shrinks). Sampling makes the continuous
//!   argument inexact (the applied sample stands for the skipped ones, and a
//!   sample may be held longer than the gain assumed), so each applied
//!   sample also gets an energy budget: what entered the line since the
//!   previously applied one (e_k - e_p, lost samples included). The output
//!   never exceeds the budget; a hold past it outputs zero (loss handling
//!   that cannot create energy), and what is left of a budget when the next
//!   sample takes over is dissipated.
//! - [`Remedy::EnergyLimit`]: a passivity observer/controller in the time
//!   domain passivity line of work (Hannaford and Ryu, "Time-domain
//!   passivity control of haptic interfaces", IEEE T-RA 2002; its networked
//!   form with the sent energy transmitted to the receiver: Ryu and
//!   Preusche, "Stable bilateral control of teleoperators under time-varying
//!   communication delay: time domain passivity approach", ICRA 2007;
//!   Artigas et al., IROS 2010). The receiver holds the newest sample and
//!   outputs it as long as its cumulative output stays below the cumulative
//!   energy received, scaling it down to what is left otherwise: energy not
//!   used (samples skipped while the delay shrinks) is kept for later, so a
//!   hold is energy-bounded rather than zeroed.
//!
//! Out-of-order samples (older than the one held) are discarded by both
//! remedies and counted; their energy is in the counters of the newer
//! samples already. A duplicate is discarded. A sender that restarted (its
//! sequence numbers start over while its stamps go on) is detected and its
//! counter rebased.

use serde::{Deserialize, Serialize};

/// How a receiving end treats the wave line it reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Remedy {
    /// Zero-order hold of the latest arrival (the dissertation's receiver).
    None,
    /// f² = min(1, 1 - Ṫ) with a per-sample energy budget (Lozano, Chopra, Spong).
    TvGain,
    /// Output ≤ energy received, cumulatively (time domain passivity).
    /// The default of every wave line: on a line whose delay is constant
    /// it outputs exactly, bit for bit, what the plain hold does, and a
    /// sample that a late tick applies late (a time-varying delay the
    /// network did not configure: a stalled process, a busy machine)
    /// cannot make the line generate energy. Measured (issue 27): every
    /// shipped graph's `sim` metrics and certificates are identical with
    /// it and with `none`; in `lagnet run` on a machine whose host steals
    /// time, the plain hold's two MRRC lines went active in runs with as
    /// few as 14 late samples. Where it acts it can cost performance (the
    /// Chapter 5 wall: docs/passivity.md), so a graph may say `"none"`.
    #[default]
    EnergyLimit,
}

impl Remedy {
    pub const NAMES: &'static [&'static str] = &["none", "tv-gain", "energy-limit"];

    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "none" => Some(Self::None),
            "tv-gain" => Some(Self::TvGain),
            "energy-limit" => Some(Self::EnergyLimit),
            _ => None,
        }
    }

    pub fn as_str(&self) -> &'static str {
        match self {
            Self::None => "none",
            Self::TvGain => "tv-gain",
            Self::EnergyLimit => "energy-limit",
        }
    }
}

/// The sending end's account of a wave line: the cumulative energy it has
/// put in, which every sample carries.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LineSender {
    e: f64,
}

impl LineSender {
    /// A sample of squared norm `sq`, held `h` seconds by the sender (its
    /// loop period): returns the cumulative energy including it.
    pub fn send(&mut self, sq: f64, h: f64) -> f64 {
        self.e += 0.5 * sq * h;
        self.e
    }

    pub fn total(&self) -> f64 {
        self.e
    }
}

/// One arriving sample as the receiver sees it.
#[derive(Debug, Clone, Copy)]
pub struct Arrival<'a> {
    pub seq: u64,
    /// Send time (the envelope's stamp), shared clock, s.
    pub stamp: f64,
    /// Arrival time (when the network delivered it: the envelope's due
    /// time), shared clock, s.
    pub arrival: f64,
    /// The sender's cumulative energy including this sample (J).
    pub energy: f64,
    pub wave: &'a [f64],
}

/// What the receiver did with an arrival.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Accepted {
    /// It is the newest sample: it will be applied.
    Newest,
    /// Older than the sample held (reordered), or a duplicate: dropped
    /// (with [`Remedy::None`] it is applied anyway, as a plain hold would).
    Stale,
}

/// Statistics of the measured delay.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DelayStats {
    pub min: f64,
    pub max: f64,
    pub mean: f64,
    /// Extremes of the measured dT/dt between consecutive accepted samples.
    pub min_rate: f64,
    pub max_rate: f64,
}

/// The certificate of one wave line, from its receiving end.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LineCertificate {
    pub remedy: Remedy,
    /// Minimum of the line's stored energy E(t) = energy sent by t -
    /// energy output by t (J), at every receiver tick up to
    /// `resolved_until_s`, with the energy sent known from the samples
    /// that arrived later (a lower bound: a sample counts from the end of
    /// its hold, lost ones not at all). E ≥ -epsilon: the line is passive.
    pub min_stored: f64,
    /// The ticks are certified up to this time (s): the stamp of the newest
    /// sample received. The ticks after it (the last delay's worth of the
    /// run, its samples in flight when the run ended) are not: what was
    /// sent by then is unknown at the receiving end, and the bound from
    /// what was received (`min_stored_unresolved`) is negative as soon as
    /// the receiver's output ran ahead of the samples it knows, e.g. after
    /// one sample applied a tick late (OS scheduling), which the energy in
    /// flight covers (a remedy bounds that tail by E_rx ≥ 0).
    #[serde(default)]
    pub resolved_until_s: f64,
    #[serde(default)]
    pub unresolved_ticks: u64,
    /// The lower bound over those ticks, from what was received.
    #[serde(default)]
    pub min_stored_unresolved: Option<f64>,
    /// Minimum over the run of E_rx = energy received - energy output (J),
    /// after every tick: the receiver's own online view (energy in flight
    /// not counted), never above E; a remedy keeps it ≥ -epsilon.
    pub min_received_minus_output: f64,
    pub final_stored: f64,
    /// Energy the sender had put in up to the newest sample received (J).
    pub e_received: f64,
    /// Energy the receiver output (J).
    pub e_output: f64,
    /// What a plain zero-order hold would have output minus what was
    /// output (J): the energy the remedy took out.
    pub dissipated: f64,
    /// The tolerance of the verdict (J): floating-point rounding of the two
    /// cumulative sums and the remedies' rounding slack.
    pub epsilon: f64,
    /// min_stored ≥ -epsilon.
    pub passive: bool,
    pub received: u64,
    /// Samples never received (gaps in the sequence numbers).
    pub missing: u64,
    /// Samples older than the one held, or duplicates.
    pub out_of_order: u64,
    /// Times the sender started over (restarted process).
    pub sender_restarts: u64,
    /// Smallest gain applied (|y|/|held|) over the ticks that had a sample.
    pub min_gain: f64,
    pub delay: Option<DelayStats>,
}

/// Unit round-off of f64.
const U: f64 = f64::EPSILON / 2.0;

/// A measured 1 - Ṫ this close to 1 is taken as 1 (a constant delay seen
/// through rounded times); the energy budget still bounds the output.
const GAIN_TOL: f64 = 1e-9;

/// The receiving end of one wave line (see the module doc).
#[derive(Debug, Clone)]
pub struct LineReceiver {
    remedy: Remedy,
    /// The sample a plain hold would apply (the latest arrival for `None`,
    /// the newest by stamp otherwise); empty before the first.
    held: Vec<f64>,
    held_stamp: f64,
    /// Highest sequence number seen (of the sender's current incarnation).
    max_seq: Option<u64>,
    /// A sample arrived since the last tick that is newer than the applied one.
    fresh: bool,
    /// Stamp, arrival and received energy of the newest sample (not yet applied).
    newest: Option<(f64, f64, f64)>,
    /// Stamp, arrival and received energy of the sample last applied.
    applied: Option<(f64, f64, f64)>,
    /// tv-gain: f of the applied sample and what is left of its budget.
    gain: f64,
    budget: f64,
    /// Counter offset after a sender restart.
    e_base: f64,
    e_recv: f64,
    e_out: f64,
    dissipated: f64,
    min_stored: f64,
    stale: bool,
    received: u64,
    missing: u64,
    out_of_order: u64,
    restarts: u64,
    ticks: u64,
    min_gain: f64,
    /// Last accepted (arrival, delay) for dT/dt.
    last_delay: Option<(f64, f64)>,
    delay_min: f64,
    delay_max: f64,
    delay_sum: f64,
    delay_n: u64,
    rate_min: f64,
    rate_max: f64,
    /// The line's stored energy, resolved as the samples arrive: the
    /// receiver's ticks (time, cumulative output after the tick) whose
    /// sent energy is not known yet; the newest sample's stamp, sequence
    /// number and the counter before it; the sender's period as the
    /// stamps show it; the minimum so far.
    pending: std::collections::VecDeque<(f64, f64)>,
    newest_stamp: f64,
    newest_seq: u64,
    e_before_newest: f64,
    period: f64,
    min_line: f64,
}

/// Ticks a receiver keeps waiting for the samples that tell the energy
/// sent by then (a dead sender must not make it grow without bound).
const MAX_PENDING: usize = 1 << 16;

/// One tick's output of a receiver.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickOut {
    /// Did the line give anything to apply (false before the first sample
    /// and while stale: the caller applies its own start-up or safe value)?
    pub some: bool,
    /// |y|/|held| this tick (1 when nothing was scaled).
    pub gain: f64,
}

impl LineReceiver {
    pub fn new(remedy: Remedy) -> Self {
        Self {
            remedy,
            held: Vec::new(),
            held_stamp: f64::NEG_INFINITY,
            max_seq: None,
            fresh: false,
            newest: None,
            applied: None,
            gain: 1.0,
            budget: 0.0,
            e_base: 0.0,
            e_recv: 0.0,
            e_out: 0.0,
            dissipated: 0.0,
            min_stored: 0.0,
            stale: false,
            received: 0,
            missing: 0,
            out_of_order: 0,
            restarts: 0,
            ticks: 0,
            min_gain: 1.0,
            last_delay: None,
            delay_min: f64::INFINITY,
            delay_max: f64::NEG_INFINITY,
            delay_sum: 0.0,
            delay_n: 0,
            rate_min: f64::INFINITY,
            rate_max: f64::NEG_INFINITY,
            pending: std::collections::VecDeque::new(),
            newest_stamp: f64::NEG_INFINITY,
            newest_seq: 0,
            e_before_newest: 0.0,
            period: f64::INFINITY,
            min_line: 0.0,
        }
    }

    pub fn remedy(&self) -> Remedy {
        self.remedy
    }

    /// Has any sample arrived?
    pub fn started(&self) -> bool {
        !self.held.is_empty()
    }

    /// E_rx = energy received - energy output (J).
    pub fn stored(&self) -> f64 {
        self.e_recv - self.e_out
    }

    pub fn dissipated(&self) -> f64 {
        self.dissipated
    }

    /// The delay of the newest sample accepted (s), if any.
    pub fn delay(&self) -> Option<f64> {
        self.last_delay.map(|(_, d)| d)
    }

    /// The input went stale (or came back): while stale the line gives
    /// nothing and the caller applies its kind's safe action.
    pub fn set_stale(&mut self, stale: bool) {
        self.stale = stale;
    }

    /// A sample arrived (in due order within a tick).
    pub fn accept(&mut self, a: Arrival) -> Accepted {
        self.received += 1;
        let restarted = self.max_seq.is_some_and(|m| a.seq < m) && a.stamp > self.held_stamp;
        if restarted {
            // a new incarnation of the sender: its counter starts over
            self.restarts += 1;
            self.e_base = self.e_recv;
            self.max_seq = None;
        }
        let newer = match self.max_seq {
            None => true,
            Some(m) => a.seq > m,
        };
        if !newer {
            self.out_of_order += 1;
            if self.remedy == Remedy::None {
                // a plain hold applies whatever arrived last
                self.set_held(a.wave, a.stamp.max(self.held_stamp));
            }
            return Accepted::Stale;
        }
        if let Some(m) = self.max_seq {
            self.missing += a.seq - m - 1;
        }
        self.max_seq = Some(a.seq);
        let e = self.e_base + a.energy;
        let d = a.arrival - a.stamp;
        if a.stamp > self.newest_stamp {
            // the sender's period: stamps advance by it per sequence number
            if self.newest_stamp.is_finite() && a.seq > self.newest_seq {
                self.period = (a.stamp - self.newest_stamp) / (a.seq - self.newest_seq) as f64;
            }
            // every tick before this stamp is now resolved: the energy sent
            // by then is known (see `sent_by`)
            while self.pending.front().is_some_and(|p| p.0 < a.stamp) {
                let (t, out) = self.pending.pop_front().expect("front checked");
                self.min_line = self.min_line.min(self.sent_by(t) - out);
            }
            self.e_before_newest = self.e_recv;
            self.newest_stamp = a.stamp;
            self.newest_seq = a.seq;
        }
        self.e_recv = self.e_recv.max(e);
        // delay and its rate
        self.delay_min = self.delay_min.min(d);
        self.delay_max = self.delay_max.max(d);
        self.delay_sum += d;
        self.delay_n += 1;
        if let Some((a0, d0)) = self.last_delay {
            if a.arrival > a0 {
                let rate = (d - d0) / (a.arrival - a0);
                self.rate_min = self.rate_min.min(rate);
                self.rate_max = self.rate_max.max(rate);
            }
        }
        self.last_delay = Some((a.arrival, d));
        self.set_held(a.wave, a.stamp);
        self.newest = Some((a.stamp, a.arrival, self.e_recv));
        self.fresh = true;
        Accepted::Newest
    }

    /// [`LineReceiver::accept`], answering whether the sample is the one
    /// applied, so that what travels with it (a measurement, an impedance,
    /// a force reading) is taken too: the newest, or with [`Remedy::None`]
    /// whatever arrived last, as a plain hold does.
    pub fn take(&mut self, a: Arrival) -> bool {
        self.accept(a) == Accepted::Newest || self.remedy == Remedy::None
    }

    fn set_held(&mut self, w: &[f64], stamp: f64) {
        if self.held.len() == w.len() {
            self.held.copy_from_slice(w);
        } else {
            self.held = w.to_vec();
        }
        self.held_stamp = stamp;
    }

    /// Energy the sender had surely put in by `t`, for t at or after the
    /// newest stamp received (before any sample stamped after t): the
    /// counter before the newest sample, plus that sample's energy as its
    /// hold goes by (linear over one sender period, the hold (3.15)
    /// integrates), all of it once a period has passed. Samples lost after
    /// it are not counted: a lower bound.
    fn sent_by(&self, t: f64) -> f64 {
        if t < self.newest_stamp || self.newest_stamp.is_nan() {
            return self.e_before_newest;
        }
        let frac = ((t - self.newest_stamp) / self.period).clamp(0.0, 1.0);
        self.e_before_newest + (self.e_recv - self.e_before_newest) * frac
    }

    /// A tick at `now` output what `e_out` says: its stored energy is
    /// known once a sample stamped after `now` arrives.
    fn note_tick(&mut self, now: f64) {
        if self.pending.len() >= MAX_PENDING {
            let (t, out) = self.pending.pop_front().expect("full");
            self.min_line = self.min_line.min(self.sent_by(t) - out);
        }
        self.pending.push_back((now, self.e_out));
    }

    /// The minimum of the line's stored energy over the ticks resolved so
    /// far (those before the newest stamp received).
    pub fn min_line_energy(&self) -> f64 {
        self.min_line
    }

    /// The lower bound over the ticks still waiting for later samples,
    /// counted with what was surely sent (None: no such tick).
    pub fn min_unresolved_energy(&self) -> Option<f64> {
        self.pending
            .iter()
            .map(|(t, out)| self.sent_by(*t) - out)
            .reduce(f64::min)
    }

    /// The wave to apply over the next `h` seconds from `now`, written into `out`
    /// (which must have the wave's length); accounts its energy.
    pub fn tick(&mut self, now: f64, h: f64, out: &mut [f64]) -> TickOut {
        self.ticks += 1;
        if self.held.is_empty() || self.stale {
            out.iter_mut().for_each(|x| *x = 0.0);
            self.note_tick(now);
            return TickOut {
                some: false,
                gain: 1.0,
            };
        }
        let sq: f64 = self.held.iter().map(|x| x * x).sum();
        let plain = 0.5 * sq * h;
        // Rounding: the budget is a difference of cumulative counters (each
        // off by up to half an ulp), so a sample that carries exactly what
        // the tick asks for can look a few ulps short. Within this slack the
        // remedy does not act; its excess, summed over the run, stays
        // within the certificate's epsilon.
        let slack = 4.0 * U * self.e_recv;
        let mut f = 1.0;
        match self.remedy {
            Remedy::None => {}
            Remedy::TvGain => {
                if self.fresh {
                    let (s, a, e) = self.newest.expect("fresh has a newest");
                    match self.applied {
                        Some((s0, a0, e0)) => {
                            // 1 - Ṫ measured between the applied samples
                            let (ds, da) = (s - s0, a - a0);
                            // (stamps and arrivals are rounded sums: a
                            // constant delay gives 1 - Ṫ = 1 up to ~1e-15,
                            // which is not a growing delay)
                            let ratio = if da > 0.0 { ds / da } else { 1.0 };
                            self.gain = if ratio >= 1.0 - GAIN_TOL {
                                1.0
                            } else {
                                ratio.max(0.0).sqrt()
                            };
                            // what is left of the previous budget is not carried over
                            self.budget = e - e0;
                        }
                        None => {
                            self.gain = 1.0;
                            self.budget = e;
                        }
                    }
                    self.applied = self.newest;
                }
                f = self.gain;
                let want = f * f * plain;
                if plain > 0.0 && want > self.budget + slack {
                    f = (self.budget.max(0.0) / plain).sqrt();
                }
            }
            Remedy::EnergyLimit => {
                let avail = self.e_recv - self.e_out;
                if plain > 0.0 && plain > avail + slack {
                    f = (avail.max(0.0) / plain).sqrt();
                }
            }
        }
        self.fresh = false;
        for (o, w) in out.iter_mut().zip(&self.held) {
            *o = f * w;
        }
        let y: f64 = out.iter().map(|x| x * x).sum();
        let e_y = 0.5 * y * h;
        if self.remedy == Remedy::TvGain {
            self.budget -= e_y;
        }
        self.e_out += e_y;
        self.dissipated += plain - e_y;
        self.min_stored = self.min_stored.min(self.stored());
        self.note_tick(now);
        if sq > 0.0 {
            self.min_gain = self.min_gain.min(f);
        }
        TickOut {
            some: true,
            gain: f,
        }
    }

    /// What a receiving end publishes of this line after a tick, in the
    /// order of `msg::LINE_FIELDS`: E_rx, dissipated, the newest sample's
    /// delay (0 before the first: a message carries no NaN) and the gain
    /// of the tick.
    pub fn line_values(&self, tick: &TickOut) -> [f64; 4] {
        [
            self.stored(),
            self.dissipated,
            self.delay().unwrap_or(0.0),
            tick.gain,
        ]
    }

    /// The verdict tolerance (see [`LineCertificate::epsilon`]), with
    /// u = 2⁻⁵³ and E the larger of the two totals: the sender's sum of its
    /// n_s samples is off by at most n_s·u·E and the receiver's sum of its
    /// n_r ticks by n_r·u·E; each scaled output by a few u of itself; the
    /// rounding slack the remedies allow themselves is 4u·E per tick. Hence
    /// (2 n_s + 6 n_r + 16)·u·E.
    pub fn epsilon(&self) -> f64 {
        let (ns, nr) = ((self.received + self.missing) as f64, self.ticks as f64);
        (2.0 * ns + 6.0 * nr + 16.0) * U * self.e_recv.max(self.e_out)
    }

    pub fn certificate(&self) -> LineCertificate {
        let eps = self.epsilon();
        let min_line = self.min_line_energy();
        LineCertificate {
            remedy: self.remedy,
            min_stored: min_line,
            resolved_until_s: if self.newest_stamp.is_finite() {
                self.newest_stamp
            } else {
                0.0
            },
            unresolved_ticks: self.pending.len() as u64,
            min_stored_unresolved: self.min_unresolved_energy(),
            min_received_minus_output: self.min_stored,
            final_stored: self.stored(),
            e_received: self.e_recv,
            e_output: self.e_out,
            dissipated: self.dissipated,
            epsilon: eps,
            passive: min_line >= -eps,
            received: self.received,
            missing: self.missing,
            out_of_order: self.out_of_order,
            sender_restarts: self.restarts,
            min_gain: self.min_gain,
            delay: (self.delay_n > 0).then(|| DelayStats {
                min: self.delay_min,
                max: self.delay_max,
                mean: self.delay_sum / self.delay_n as f64,
                min_rate: if self.rate_min.is_finite() {
                    self.rate_min
                } else {
                    0.0
                },
                max_rate: if self.rate_max.is_finite() {
                    self.rate_max
                } else {
                    0.0
                },
            }),
        }
    }
}

/// A node's report of the wave lines it receives: `{"wave_lines": [...]}`,
/// each certificate with the logic's input index it arrives on.
pub fn report(lines: &[(usize, &LineReceiver)]) -> serde_json::Value {
    let v: Vec<serde_json::Value> = lines
        .iter()
        .map(|(input, l)| {
            let mut c = serde_json::to_value(l.certificate()).expect("a certificate serializes");
            c["input"] = serde_json::json!(input);
            c
        })
        .collect();
    serde_json::json!({ "wave_lines": v })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small deterministic generator for the property tests.
    struct Lcg(u64);
    impl Lcg {
        fn next(&mut self) -> f64 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (self.0 >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    /// What the network does to the samples of a line.
    #[derive(Clone, Copy)]
    struct Net {
        base: f64,
        amp: f64,
        freq: f64,
        jitter: f64,
        loss: f64,
        dup: f64,
        /// keep arrival order = send order (a fifo channel)
        fifo: bool,
    }

    struct Run {
        cert: LineCertificate,
        /// (tick time, E_rx, true stored energy of the line)
        trace: Vec<(f64, f64, f64)>,
        outputs: Vec<Vec<f64>>,
        inputs: Vec<Vec<f64>>,
    }

    /// A sender at period hs sends a 2-D wave with a DC part; the network
    /// delays, jitters, loses and duplicates; a receiver at period hr
    /// (ticking at phase hr/2) applies each tick what arrived by then.
    fn run(remedy: Remedy, hs: f64, hr: f64, net: Net, seed: u64, dur: f64) -> Run {
        let mut g = Lcg(seed);
        let mut snd = LineSender::default();
        let mut msgs = Vec::new(); // (arrival, seq, stamp, energy, wave)
        let mut inputs = Vec::new();
        let mut last_arrival = 0.0f64;
        let n = (dur / hs) as u64;
        let mut cum = vec![(0.0, 0.0)]; // sender's E_in at its sample times
        for k in 0..n {
            let s = k as f64 * hs;
            let w = vec![
                0.8 + (1.3 * s).sin() + 0.3 * (g.next() - 0.5),
                (0.4 * s).cos() * 1.5,
            ];
            let sq: f64 = w.iter().map(|x| x * x).sum();
            let e = snd.send(sq, hs);
            cum.push((s + hs, e));
            inputs.push(w.clone());
            if g.next() < net.loss {
                continue;
            }
            let mut d = net.base + net.amp * (2.0 * std::f64::consts::PI * net.freq * s).sin();
            d += net.jitter * (g.next() - 0.5);
            let mut a = s + d.max(0.0);
            if net.fifo {
                a = a.max(last_arrival);
                last_arrival = a;
            }
            msgs.push((a, k, s, e, w.clone()));
            if g.next() < net.dup {
                msgs.push((a + 0.3 * hs, k, s, e, w));
            }
        }
        msgs.sort_by(|x, y| x.0.partial_cmp(&y.0).unwrap());
        let mut rx = LineReceiver::new(remedy);
        let mut out = vec![0.0; 2];
        let mut outputs = Vec::new();
        let mut trace = Vec::new();
        let mut next = 0;
        let mut j = 0u64;
        loop {
            let t = hr * 0.5 + j as f64 * hr;
            if t > dur {
                break;
            }
            while next < msgs.len() && msgs[next].0 <= t {
                let (a, seq, stamp, energy, ref w) = msgs[next];
                rx.accept(Arrival {
                    seq,
                    stamp,
                    arrival: a,
                    energy,
                    wave: w,
                });
                next += 1;
            }
            let e_out_before = rx.e_out;
            rx.tick(t, hr, &mut out);
            outputs.push(out.clone());
            // the line's true stored energy at t + hr (end of this output):
            // the sender's E_in there (linear within a hold) minus the output
            let te = t + hr;
            let i = cum.partition_point(|c| c.0 <= te);
            let e_in = if i == 0 {
                0.0
            } else if i >= cum.len() {
                cum[cum.len() - 1].1
            } else {
                let (t0, e0) = cum[i - 1];
                let (t1, e1) = cum[i];
                e0 + (e1 - e0) * (te - t0) / (t1 - t0)
            };
            let _ = e_out_before;
            trace.push((t, rx.stored(), e_in - rx.e_out));
            j += 1;
        }
        Run {
            cert: rx.certificate(),
            trace,
            outputs,
            inputs,
        }
    }

    const CONSTANT: Net = Net {
        base: 0.5,
        amp: 0.0,
        freq: 0.0,
        jitter: 0.0,
        loss: 0.0,
        dup: 0.0,
        fifo: true,
    };

    #[test]
    fn a_sinusoidal_delay_makes_a_plain_hold_active_and_each_remedy_keeps_it_passive() {
        let net = Net {
            amp: 0.3,
            freq: 0.2,
            ..CONSTANT
        };
        let plain = run(Remedy::None, 0.005, 0.005, net, 3, 30.0);
        assert!(
            plain.cert.min_stored < -0.01,
            "a growing delay replays samples: {}",
            plain.cert.min_stored
        );
        // the line's true stored energy goes negative too, not only E_rx
        let true_min = plain
            .trace
            .iter()
            .map(|x| x.2)
            .fold(f64::INFINITY, f64::min);
        assert!(true_min < -0.01, "{true_min}");
        assert!(!plain.cert.passive);
        for r in [Remedy::TvGain, Remedy::EnergyLimit] {
            let c = run(r, 0.005, 0.005, net, 3, 30.0).cert;
            assert!(c.passive, "{r:?}: {c:?}");
            assert!(c.min_stored >= -c.epsilon);
            assert!(c.dissipated > 0.0);
            let d = c.delay.unwrap();
            // T(s) = 0.5 + 0.3 sin(0.4 pi s) at the send time s has
            // dT/ds up to 0.377; against the arrival time t = s + T(s),
            // dT/dt = T'/(1 + T') spans -0.605 ..= 0.274
            assert!((d.max_rate - 0.274).abs() < 0.005, "{d:?}");
            assert!((d.min_rate + 0.605).abs() < 0.005, "{d:?}");
            assert!(
                (d.min - 0.2).abs() < 0.01 && (d.max - 0.8).abs() < 0.01,
                "{d:?}"
            );
        }
    }

    /// The claim behind the certificate: E_rx never exceeds the line's true
    /// stored energy, so E_rx ≥ 0 proves the line passive.
    #[test]
    fn the_receivers_view_is_a_lower_bound_of_the_stored_energy() {
        for (i, r) in [Remedy::None, Remedy::TvGain, Remedy::EnergyLimit]
            .into_iter()
            .enumerate()
        {
            let net = Net {
                amp: 0.2,
                freq: 0.3,
                loss: 0.1,
                jitter: 0.02,
                ..CONSTANT
            };
            let res = run(r, 0.004, 0.005, net, 11 + i as u64, 20.0);
            for &(t, rx, line) in &res.trace {
                assert!(rx <= line + 1e-12, "{r:?} t = {t}: {rx} > {line}");
            }
            // the certificate's stored energy is a lower bound too (it
            // takes the energy sent by the tick's start against the output
            // of the whole tick), and never below the online view
            let c = &res.cert;
            // (over the ticks it certifies: those before the newest stamp)
            let truth = res
                .trace
                .iter()
                .filter(|x| x.0 < c.resolved_until_s)
                .map(|x| x.2)
                .fold(f64::INFINITY, f64::min);
            assert!(c.unresolved_ticks > 0 && c.resolved_until_s > 15.0, "{c:?}");
            assert!(
                c.min_stored_unresolved.unwrap() <= c.final_stored + 1e-12,
                "{c:?}"
            );
            assert!(
                c.min_stored <= truth + 1e-12,
                "{r:?}: {} > {truth}",
                c.min_stored
            );
            assert!(
                c.min_stored >= c.min_received_minus_output - 1e-12,
                "{r:?}: {c:?}"
            );
        }
    }

    /// Property: whatever the network does (time-varying delay, jitter with
    /// or without reordering, loss, duplicates) and whatever the two loop
    /// rates, both remedies keep E_rx ≥ -epsilon at every tick.
    #[test]
    fn both_remedies_are_passive_under_random_networks() {
        let mut g = Lcg(99);
        for case in 0..60 {
            let net = Net {
                base: 0.05 + 0.6 * g.next(),
                amp: 0.0,
                freq: 0.05 + 0.5 * g.next(),
                jitter: 0.05 * g.next(),
                loss: 0.3 * g.next(),
                dup: 0.1 * g.next(),
                fifo: g.next() < 0.5,
            };
            let net = Net {
                amp: net.base * g.next(),
                ..net
            };
            let hs = [0.001, 0.004, 0.005, 0.025][case % 4];
            let hr = [0.004, 0.001, 0.005, 0.004, 0.025][case % 5];
            for r in [Remedy::TvGain, Remedy::EnergyLimit] {
                let res = run(r, hs, hr, net, case as u64, 8.0);
                let c = &res.cert;
                assert!(c.passive, "case {case} {r:?} hs {hs} hr {hr}: {c:?}");
                for &(t, rx, _) in &res.trace {
                    assert!(rx >= -c.epsilon, "case {case} {r:?} t {t}: {rx}");
                }
            }
        }
    }

    /// A remedy must not act when nothing is wrong: with a constant delay and
    /// equal loop rates both output exactly what a plain hold does.
    #[test]
    fn with_a_constant_delay_the_remedies_change_nothing() {
        let plain = run(Remedy::None, 0.005, 0.005, CONSTANT, 5, 10.0);
        assert!(plain.cert.passive);
        assert_eq!(plain.cert.missing, 0);
        for r in [Remedy::TvGain, Remedy::EnergyLimit] {
            let res = run(r, 0.005, 0.005, CONSTANT, 5, 10.0);
            let worst = res
                .outputs
                .iter()
                .zip(&plain.outputs)
                .flat_map(|(a, b)| a.iter().zip(b).map(|(x, y)| (x - y).abs()))
                .fold(0.0, f64::max);
            assert_eq!(worst, 0.0, "{r:?}: the output changed");
            assert_eq!(res.cert.dissipated, 0.0, "{:?}", res.cert);
            assert_eq!(res.cert.min_gain, 1.0);
            assert!(res.cert.passive);
        }
        // and the plain hold delivers the sender's samples one for one
        let shifted = &plain.outputs[100..200];
        let first = plain.inputs.iter().position(|w| w == &shifted[0]).unwrap();
        for (k, o) in shifted.iter().enumerate() {
            assert_eq!(o, &plain.inputs[first + k]);
        }
    }

    #[test]
    fn losses_gaps_and_reordering_are_counted_and_the_hold_bounded() {
        // a lost sample: the plain hold repeats the previous one
        let mut rx = LineReceiver::new(Remedy::EnergyLimit);
        let mut out = [0.0];
        let mut e = LineSender::default();
        let mut now = 0.0;
        let mut tick = |rx: &mut LineReceiver, out: &mut [f64]| {
            now += 1.0;
            rx.tick(now, 1.0, out)
        };
        let send = |rx: &mut LineReceiver, e: &mut LineSender, seq: u64, w: f64, deliver: bool| {
            let en = e.send(w * w, 1.0);
            if deliver {
                rx.accept(Arrival {
                    seq,
                    stamp: seq as f64,
                    arrival: seq as f64 + 0.5,
                    energy: en,
                    wave: &[w],
                });
            }
        };
        send(&mut rx, &mut e, 0, 1.0, true);
        tick(&mut rx, &mut out);
        assert_eq!(out[0], 1.0);
        send(&mut rx, &mut e, 1, 0.5, false); // lost
        tick(&mut rx, &mut out);
        assert_eq!(
            out[0], 0.0,
            "no energy banked: an energy-limited hold outputs nothing"
        );
        send(&mut rx, &mut e, 2, 2.0, true);
        tick(&mut rx, &mut out);
        // received 0.5 + 0.125 + 2 = 2.625, output 0.5 before: 2.125 left, the
        // sample asks for 2: applied in full
        assert_eq!(out[0], 2.0);
        let c = rx.certificate();
        assert_eq!((c.missing, c.received), (1, 2));
        assert!((c.final_stored - 0.125).abs() < 1e-15);
        // an older sample arriving late is discarded
        assert_eq!(
            rx.accept(Arrival {
                seq: 1,
                stamp: 1.0,
                arrival: 3.0,
                energy: 0.625,
                wave: &[0.5]
            }),
            Accepted::Stale
        );
        tick(&mut rx, &mut out);
        assert_eq!(rx.certificate().out_of_order, 1);
        // the held 2.0 scaled to the 0.125 J left: ½ y² = 0.125
        assert!((out[0] - 0.5).abs() < 1e-12, "{}", out[0]);
    }

    #[test]
    fn a_restarted_sender_is_rebased_not_starved() {
        let mut rx = LineReceiver::new(Remedy::EnergyLimit);
        let mut out = [0.0];
        for k in 0..5u64 {
            rx.accept(Arrival {
                seq: k,
                stamp: k as f64,
                arrival: k as f64 + 1.0,
                energy: 0.5 * (k + 1) as f64,
                wave: &[1.0],
            });
            rx.tick(k as f64 + 1.25, 1.0, &mut out);
        }
        // the sender restarts: seq and its counter from 0, stamps go on
        rx.accept(Arrival {
            seq: 0,
            stamp: 7.0,
            arrival: 8.0,
            energy: 0.5,
            wave: &[1.0],
        });
        rx.tick(8.25, 1.0, &mut out);
        assert_eq!(out[0], 1.0);
        let c = rx.certificate();
        assert_eq!(c.sender_restarts, 1);
        assert!(c.passive);
    }

    #[test]
    fn remedy_names_round_trip() {
        for n in Remedy::NAMES {
            assert_eq!(Remedy::parse(n).unwrap().as_str(), *n);
        }
        assert_eq!(Remedy::parse("tv"), None);
    }
}
