//! Worst-case delays across a shared network ([`super::medium`]), for the
//! theorems that need a delay bound (issue 29, item 5): Chapter 6's
//! K_d >= (T_mi + T_im)/2 K_p and the sensing Δ_i of Chapters 7-8.
//!
//! Pure: a [`NetworkSpec`] and the frames that cross it as sporadic flows
//! (a minimum gap between frames, a release jitter, a size, a priority)
//! give each flow's largest time from entering the network to its last
//! bit arriving, or the reason the medium gives none:
//!
//! - `fifo`: a work-conserving queue; a frame ends by the work that
//!   arrived up to it, over the synchronous busy window.
//! - `can`: response-time analysis of non-preemptive fixed priorities
//!   (Davis, Burns, Bril and Lukkien, "Controller Area Network (CAN)
//!   schedulability analysis: refuted, revisited and revised", Real-Time
//!   Systems 35, 2007): blocking by one lower-priority frame, every
//!   instance of the busy period checked. Frames of equal priority are
//!   counted as higher (the model breaks ties by enter time: conservative).
//! - `tdma`: the station's FIFO served only in its slots, from the worst
//!   phase of the cycle (a supply-bound function).
//! - `switched`: the sender's link as a FIFO, then the switch's output
//!   port as a FIFO fed with the jitter the first link gave; the switch's
//!   memory must hold the worst backlog of every port together.
//! - `csma-cd` with one sending station: its FIFO (nothing collides).
//!   With two or more: none (a collision's backoff is random, and after
//!   16 attempts the frame is lost).
//! - `wireless`: none (random backoff, retransmissions given up after the
//!   retry limit, reception that depends on distance and interference).
//!
//! A Poisson background source has no minimum gap: a medium whose frames
//! it can delay has no bound (CAN: a Poisson source of lower priority only
//! blocks, which is bounded). The bounds assume every flow sporadic with
//! the worst phasing, so they hold for any offsets of the periodic senders.

use super::medium::{Access, NetworkSpec, Pattern};

/// Relative slack of the floors and ceilings of a time ratio (a release
/// that lands on a multiple by rounding counts once).
const EPS: f64 = 1e-9;
/// More instants than this in one busy window: the analysis gives up
/// (a utilization within a hair of 1).
const MAX_POINTS: usize = 2_000_000;

/// Frames that cross a network: at most one every `gap` s, each entering
/// up to `jitter` s after its nominal instant.
#[derive(Debug, Clone, PartialEq)]
pub struct Flow {
    pub station: usize,
    pub to: usize,
    pub bits: u32,
    pub priority: u32,
    pub gap: f64,
    pub jitter: f64,
}

/// A flow's worst case, and how it was found.
#[derive(Debug, Clone, PartialEq)]
pub struct Bound {
    /// Largest time from entering the network to the last bit's arrival (s).
    pub worst: f64,
    /// The analysis that gave it (for the certificate's text).
    pub method: &'static str,
}

/// What interferes with the flows: each background source as a flow, or
/// why it is none (a Poisson source has no minimum gap).
pub fn background_flows(spec: &NetworkSpec) -> Vec<Result<Flow, String>> {
    spec.background
        .iter()
        .enumerate()
        .map(|(i, b)| {
            let gap = match b.pattern {
                Pattern::Periodic { period, .. } => period,
                // within its on time it sends every period, and its next
                // on time starts later than a period after its last frame
                Pattern::OnOff { period, .. } => period,
                // at most one frame per tick
                Pattern::Bernoulli { tick, .. } => tick,
                Pattern::Poisson { .. } => {
                    return Err(format!(
                        "background[{i}] is a Poisson source: its frames have no minimum gap"
                    ))
                }
            };
            Ok(Flow {
                station: b.station,
                to: b.to,
                bits: b.bits,
                priority: b.priority,
                gap,
                jitter: 0.0,
            })
        })
        .collect()
}

/// The worst case of every flow of `flows` across `spec` with its
/// background sources, in order; `Err` says why there is none.
pub fn worst_delays(spec: &NetworkSpec, flows: &[Flow]) -> Vec<Result<Bound, String>> {
    if let Some(bad) = flows
        .iter()
        .position(|f| !(f.gap.is_finite() && f.gap > 0.0 && f.jitter >= 0.0))
    {
        return vec![Err(format!("flow {bad} has no minimum gap > 0")); flows.len()];
    }
    let bg = background_flows(spec);
    let mine = flows.len();
    // the route flows first, then the background's; a background source
    // without a gap is kept by its index to say which one it is
    let mut all: Vec<Flow> = flows.to_vec();
    let mut unbounded: Vec<(usize, String)> = Vec::new();
    for (i, b) in bg.into_iter().enumerate() {
        match b {
            Ok(f) => all.push(f),
            Err(e) => unbounded.push((spec.background[i].station, e)),
        }
    }
    let c = |f: &Flow| spec.tx_time(f.bits);
    match &spec.access {
        Access::Fifo { queue } => {
            if let Some((_, e)) = unbounded.first() {
                return vec![Err(e.clone()); mine];
            }
            let jobs: Vec<Job> = all.iter().map(|f| Job::of(f, c(f))).collect();
            let r = fifo(&jobs).and_then(|(d, n)| {
                if n > queue + 1 {
                    Err(format!("up to {n} frames may be on the link at once and its queue holds {queue} besides the one on the wire: frames would be dropped"))
                } else {
                    Ok(d)
                }
            });
            vec![r.map(|worst| Bound { worst, method: "FIFO busy window" }); mine]
        }
        Access::CsmaCd => {
            let mut senders: Vec<usize> = all.iter().map(|f| f.station).collect();
            senders.extend(unbounded.iter().map(|u| u.0));
            senders.sort_unstable();
            senders.dedup();
            if senders.len() > 1 {
                return vec![Err(format!("csma-cd with {} sending stations: a collision's backoff is random, and a frame is lost after {} attempts", senders.len(), super::medium::MAX_ATTEMPTS)); mine];
            }
            if let Some((_, e)) = unbounded.first() {
                return vec![Err(e.clone()); mine];
            }
            let jobs: Vec<Job> = all.iter().map(|f| Job::of(f, c(f))).collect();
            let r = fifo(&jobs).map(|(d, _)| d);
            vec![
                r.map(|worst| Bound {
                    worst,
                    method: "one sender on csma-cd: its FIFO"
                });
                mine
            ]
        }
        Access::Can => {
            let tau = 1.0 / spec.rate;
            (0..mine)
                .map(|m| {
                    let p = all[m].priority;
                    let poisson = |b: &&super::medium::Background| {
                        matches!(b.pattern, Pattern::Poisson { .. })
                    };
                    if let Some(i) = spec
                        .background
                        .iter()
                        .position(|b| poisson(&b) && b.priority <= p)
                    {
                        return Err(format!("background[{i}] is a Poisson source of priority {} <= {p}: its frames have no minimum gap", spec.background[i].priority));
                    }
                    // a lower-priority Poisson frame blocks at most once
                    let lp_poisson = spec
                        .background
                        .iter()
                        .filter(|b| poisson(b) && b.priority > p)
                        .map(|b| spec.tx_time(b.bits))
                        .fold(0.0, f64::max);
                    can_response(&all, m, tau, lp_poisson, &c).map(|worst| Bound {
                        worst,
                        method: "CAN response-time analysis",
                    })
                })
                .collect()
        }
        Access::Tdma { slot, schedule } => (0..mine)
            .map(|m| {
                let s = all[m].station;
                if let Some((_, e)) = unbounded.iter().find(|u| u.0 == s) {
                    return Err(e.clone());
                }
                let jobs: Vec<Job> = all
                    .iter()
                    .filter(|f| f.station == s)
                    .map(|f| Job::of(f, c(f)))
                    .collect();
                let supply = Supply::new(*slot, schedule, s)?;
                tdma(&jobs, &supply).map(|worst| Bound {
                    worst,
                    method: "TDMA supply bound",
                })
            })
            .collect(),
        Access::Switched { memory } => {
            if let Some((_, e)) = unbounded.first() {
                return vec![Err(format!("{e}: the switch's memory may overflow")); mine];
            }
            switched(&all, *memory, &c)
                .into_iter()
                .take(mine)
                .map(|r| {
                    r.map(|worst| Bound {
                        worst,
                        method: "switched: sender's link, then the output port (FIFO each)",
                    })
                })
                .collect()
        }
        Access::Wireless(r) => vec![
            Err(format!(
                "the backoff is random, a frame is given up after {} retransmissions, and reception depends on distance and interference",
                r.retry_limit
            ));
            mine
        ],
    }
}

/// A sporadic stream of work: `c` s each, at least `gap` apart, `jitter`.
#[derive(Debug, Clone, Copy)]
struct Job {
    c: f64,
    gap: f64,
    jitter: f64,
}

impl Job {
    fn of(f: &Flow, c: f64) -> Self {
        Job {
            c,
            gap: f.gap,
            jitter: f.jitter,
        }
    }
    /// Releases in the closed window [0, t] of the synchronous worst case
    /// (every stream's first frame at 0, the next ones as early as their
    /// jitter lets them).
    fn count_closed(&self, t: f64) -> f64 {
        (((t + self.jitter) / self.gap) * (1.0 + EPS) + EPS).floor() + 1.0
    }
    /// Releases in [0, t).
    fn count_open(&self, t: f64) -> f64 {
        (((t + self.jitter) / self.gap) * (1.0 - EPS) - EPS)
            .ceil()
            .max(0.0)
    }
}

fn utilization(jobs: &[Job]) -> f64 {
    jobs.iter().map(|j| j.c / j.gap).sum()
}

/// The instants in [0, until) at which some stream releases, sorted.
fn release_points(jobs: &[Job], until: f64) -> Result<Vec<f64>, String> {
    let mut pts = vec![0.0];
    for j in jobs {
        let mut k = (j.jitter / j.gap).ceil();
        loop {
            let t = k * j.gap - j.jitter;
            if t >= until {
                break;
            }
            if t > 0.0 {
                pts.push(t);
            }
            if pts.len() > MAX_POINTS {
                return Err(format!(
                    "the busy window ({until:.6} s) holds more than {MAX_POINTS} releases: too close to a full medium to analyse"
                ));
            }
            k += 1.0;
        }
    }
    pts.sort_by(f64::total_cmp);
    pts.dedup();
    Ok(pts)
}

fn full(u: f64, what: &str) -> String {
    format!(
        "the frames {what} take {:.1} % of the medium: queues grow without bound",
        100.0 * u
    )
}

/// The worst time from release to the end of service of a FIFO server
/// that needs `time_for(w)` s, from its worst phase, to serve `w` s of
/// work: over the synchronous busy window (every stream released at 0,
/// then as early as its jitter lets it; the window lasts until all that
/// was released before its end is served), a frame released at t ends by
/// the time the work released up to t takes.
fn busy_window_worst(jobs: &[Job], time_for: impl Fn(f64) -> f64) -> Result<f64, String> {
    let mut l = time_for(jobs.iter().map(|j| j.c).sum());
    for _ in 0..MAX_POINTS {
        let work: f64 = jobs.iter().map(|j| j.count_open(l).max(1.0) * j.c).sum();
        let next = time_for(work);
        if next <= l * (1.0 + EPS) {
            break;
        }
        l = next;
    }
    let mut worst: f64 = 0.0;
    for t in release_points(jobs, l)? {
        let work: f64 = jobs.iter().map(|j| j.count_closed(t) * j.c).sum();
        worst = worst.max(time_for(work) - t);
    }
    Ok(worst)
}

/// FIFO: the worst time from release to the end of service, and the most
/// frames in the system at once.
fn fifo(jobs: &[Job]) -> Result<(f64, usize), String> {
    let u = utilization(jobs);
    if u >= 1.0 {
        return Err(full(u, "sharing it"));
    }
    // a link serves work as it comes: `work` s of it take `work` s
    let worst = busy_window_worst(jobs, |work| work)?;
    // every frame in the system arrived within the last `worst` s
    let n: f64 = jobs.iter().map(|j| j.count_closed(worst)).sum();
    Ok((worst, n as usize))
}

/// CAN: the worst response of flow `m` among `all` (Davis et al. 2007,
/// eq. 9-15), `tau` one bit time, `extra_block` a lower-priority frame
/// that is not among `all` (a Poisson background's).
fn can_response(
    all: &[Flow],
    m: usize,
    tau: f64,
    extra_block: f64,
    c: &dyn Fn(&Flow) -> f64,
) -> Result<f64, String> {
    let me = &all[m];
    let p = me.priority;
    let hp: Vec<Job> = all
        .iter()
        .enumerate()
        .filter(|&(k, f)| k != m && f.priority <= p)
        .map(|(_, f)| Job::of(f, c(f)))
        .collect();
    let block = all
        .iter()
        .filter(|f| f.priority > p)
        .map(c)
        .fold(extra_block, f64::max);
    let own = Job::of(me, c(me));
    let u: f64 = utilization(&hp) + own.c / own.gap;
    if u >= 1.0 {
        return Err(full(u, &format!("of priority <= {p}")));
    }
    // the level-m busy period: t = B + sum over hep(m) of ceil((t + J) / T) C
    let hep: Vec<Job> = hp.iter().copied().chain([own]).collect();
    let mut t = block + hep.iter().map(|j| j.c).sum::<f64>();
    for _ in 0..MAX_POINTS {
        let next = block
            + hep
                .iter()
                .map(|j| j.count_open(t).max(1.0) * j.c)
                .sum::<f64>();
        if next <= t * (1.0 + EPS) {
            break;
        }
        t = next;
    }
    let instances = own.count_open(t).max(1.0) as usize;
    if instances > MAX_POINTS {
        return Err(format!(
            "{instances} instances in one busy period: too close to a full bus to analyse"
        ));
    }
    let mut worst: f64 = 0.0;
    for q in 0..instances {
        // queueing delay of instance q: w = B + q C + sum over hp of
        // ceil((w + J + tau) / T) C
        let base = block + q as f64 * own.c;
        let mut w = base + hp.iter().map(|j| j.c).sum::<f64>();
        for _ in 0..MAX_POINTS {
            let next = base
                + hp.iter()
                    .map(|j| j.count_open(w + tau).max(1.0) * j.c)
                    .sum::<f64>();
            if next <= w * (1.0 + EPS) {
                break;
            }
            w = next;
        }
        worst = worst.max(own.jitter + w - q as f64 * own.gap + own.c);
    }
    Ok(worst)
}

/// What one TDMA station is served: its slots in the cycle, from the
/// worst phase (the end of one of them).
struct Supply {
    cycle: f64,
    /// Start offsets of its slots in the cycle, sorted.
    starts: Vec<f64>,
    slot: f64,
}

impl Supply {
    fn new(slot: f64, schedule: &[usize], s: usize) -> Result<Self, String> {
        let starts: Vec<f64> = schedule
            .iter()
            .enumerate()
            .filter(|&(_, &o)| o == s)
            .map(|(k, _)| k as f64 * slot)
            .collect();
        if starts.is_empty() {
            return Err("its station owns no slot of the schedule".into());
        }
        Ok(Supply {
            cycle: slot * schedule.len() as f64,
            starts,
            slot,
        })
    }

    fn share(&self) -> f64 {
        self.starts.len() as f64 * self.slot / self.cycle
    }

    /// The longest time, over the phases the service can start at, until
    /// `work` s of it have been given: from the end of each of its slots.
    fn time_for(&self, work: f64) -> f64 {
        let per_cycle = self.starts.len() as f64 * self.slot;
        let n = self.starts.len();
        let mut worst: f64 = 0.0;
        for i in 0..n {
            let from = self.starts[i] + self.slot;
            // whole cycles first, then slot by slot from the next one
            let cycles = ((work / per_cycle) * (1.0 - EPS)).floor().max(0.0);
            let mut left = work - cycles * per_cycle;
            let mut at = from + cycles * self.cycle;
            let mut k = i + 1;
            let mut wrap = 0.0;
            while left > 1e-15 {
                if k == n {
                    k = 0;
                    wrap += self.cycle;
                }
                let start = self.starts[k] + wrap + cycles * self.cycle;
                let take = left.min(self.slot);
                at = start + take;
                left -= take;
                k += 1;
            }
            worst = worst.max(at - from);
        }
        worst
    }
}

/// TDMA: the worst time from release to the end of service of a station's
/// FIFO, over its busy window from the worst phase.
fn tdma(jobs: &[Job], supply: &Supply) -> Result<f64, String> {
    let u = utilization(jobs);
    if u >= supply.share() {
        return Err(format!(
            "the station's frames take {:.1} % of the medium and its slots give it {:.1} %: its queue grows without bound",
            100.0 * u,
            100.0 * supply.share()
        ));
    }
    busy_window_worst(jobs, |work| supply.time_for(work))
}

/// Switched Ethernet: each flow's sender link (a FIFO of the station's
/// frames) and its receiver's output port (a FIFO of the frames to it,
/// released with the first link's jitter); the switch's memory holds
/// every port's worst backlog at once.
fn switched(all: &[Flow], memory: usize, c: &dyn Fn(&Flow) -> f64) -> Vec<Result<f64, String>> {
    let n = all
        .iter()
        .map(|f| f.station.max(f.to) + 1)
        .max()
        .unwrap_or(0);
    let mut up: Vec<Result<f64, String>> = Vec::with_capacity(n);
    for s in 0..n {
        let jobs: Vec<Job> = all
            .iter()
            .filter(|f| f.station == s)
            .map(|f| Job::of(f, c(f)))
            .collect();
        up.push(if jobs.is_empty() {
            Ok(0.0)
        } else {
            fifo(&jobs)
                .map(|(d, _)| d)
                .map_err(|e| format!("station {s}'s link: {e}"))
        });
    }
    let mut bytes_worst = 0.0;
    let mut port = |r: usize| -> Result<f64, String> {
        let mut jobs = Vec::new();
        let mut bytes = Vec::new();
        for f in all.iter().filter(|f| f.to == r) {
            let first = up[f.station].clone()?;
            let cf = c(f);
            // it reaches the switch between C and its link's worst after
            // its release
            jobs.push(Job {
                c: cf,
                gap: f.gap,
                jitter: f.jitter + (first - cf).max(0.0),
            });
            bytes.push(f.bits.div_ceil(8) as f64);
        }
        if jobs.is_empty() {
            return Ok(0.0);
        }
        let (d, _) = fifo(&jobs).map_err(|e| format!("the port to station {r}: {e}"))?;
        bytes_worst += jobs
            .iter()
            .zip(&bytes)
            .map(|(j, b)| j.count_closed(d) * b)
            .sum::<f64>();
        Ok(d)
    };
    let down: Vec<Result<f64, String>> = (0..n).map(&mut port).collect();
    if bytes_worst > memory as f64 {
        let e = format!(
            "the switch may hold up to {bytes_worst:.0} bytes at once and has {memory}: frames would be dropped"
        );
        return vec![Err(e); all.len()];
    }
    all.iter()
        .map(|f| {
            let a = up[f.station].clone()?;
            let b = down[f.to].clone()?;
            Ok(a + b)
        })
        .collect()
}

#[cfg(test)]
#[path = "bound_tests.rs"]
mod tests;
