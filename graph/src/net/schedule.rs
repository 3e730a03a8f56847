//! A network's activity as a schedule plot's data (issue 29, item 4, as
//! TrueTime draws its networks): per station, idle (0), sending (1) or
//! colliding (2), changing at the instants a stretch of activity starts or
//! ends. Pure: stretches ([`Busy`]) go in, in any order, with the time up
//! to which they are whole ([`super::medium::Network::trace_settled`]);
//! the changes up to it come out in time order.

use super::medium::{Activity, Busy};

/// One change: at `t` the stations' levels go from `before` to `after`
/// (a step: a plot draws both rows at t).
#[derive(Debug, Clone, PartialEq)]
pub struct Change {
    pub t: f64,
    pub before: Vec<f64>,
    pub after: Vec<f64>,
}

/// The sweep over a network's activity.
#[derive(Debug, Clone)]
pub struct Schedule {
    /// Stretches not yet ended by the settled time, and whether their
    /// start has been counted.
    open: Vec<(Busy, bool)>,
    /// Per station: stretches sending, stretches colliding, now.
    sending: Vec<u32>,
    colliding: Vec<u32>,
    /// Everything up to here has come out.
    done: f64,
}

impl Schedule {
    pub fn new(stations: usize) -> Self {
        Schedule {
            open: Vec::new(),
            sending: vec![0; stations],
            colliding: vec![0; stations],
            done: f64::NEG_INFINITY,
        }
    }

    fn levels(&self) -> Vec<f64> {
        self.sending
            .iter()
            .zip(&self.colliding)
            .map(|(&s, &c)| {
                if c > 0 {
                    2.0
                } else if s > 0 {
                    1.0
                } else {
                    0.0
                }
            })
            .collect()
    }

    /// Take stretches of activity (a station outside the network's is
    /// ignored; a stretch that started before what already came out is
    /// counted from then).
    pub fn push(&mut self, stretches: impl IntoIterator<Item = Busy>) {
        let n = self.sending.len();
        self.open.extend(
            stretches
                .into_iter()
                .filter(|b| b.station < n && b.to > b.from)
                .map(|mut b| {
                    b.from = b.from.max(self.done);
                    (b, false)
                })
                .filter(|(b, _)| b.to > b.from),
        );
    }

    /// The changes at instants before `settled`, in time order, appended
    /// to `out`.
    pub fn drain(&mut self, settled: f64, out: &mut Vec<Change>) {
        if settled <= self.done {
            return;
        }
        // (time, ends before starts, station, +1/-1, colliding)
        let mut events: Vec<(f64, u8, usize, i32, bool)> = Vec::new();
        for (b, started) in &mut self.open {
            let coll = b.what == Activity::Collision;
            // an instant at `settled` itself may still get a stretch
            // that starts there: it comes out with the next drain
            if !*started && b.from < settled {
                events.push((b.from, 1, b.station, 1, coll));
                *started = true;
            }
            if b.to < settled {
                events.push((b.to, 0, b.station, -1, coll));
            }
        }
        self.open.retain(|(b, _)| b.to >= settled);
        events.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let mut i = 0;
        while i < events.len() {
            let t = events[i].0;
            let before = self.levels();
            while i < events.len() && events[i].0 == t {
                let (_, _, s, d, coll) = events[i];
                let c = if coll {
                    &mut self.colliding[s]
                } else {
                    &mut self.sending[s]
                };
                *c = c.saturating_add_signed(d);
                i += 1;
            }
            let after = self.levels();
            if after != before {
                out.push(Change { t, before, after });
            }
        }
        self.done = settled;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn busy(from: f64, to: f64, station: usize, what: Activity) -> Busy {
        Busy {
            from,
            to,
            station,
            what,
        }
    }

    #[test]
    fn changes_come_out_in_time_order_up_to_the_settled_time() {
        let mut s = Schedule::new(2);
        // pushed out of order, one of them still going at the first drain
        s.push([
            busy(2.0, 3.0, 1, Activity::Sending),
            busy(0.5, 1.0, 0, Activity::Collision),
            busy(0.5, 1.0, 1, Activity::Collision),
        ]);
        let mut out = Vec::new();
        s.drain(2.5, &mut out);
        let at: Vec<(f64, Vec<f64>)> = out.iter().map(|c| (c.t, c.after.clone())).collect();
        assert_eq!(
            at,
            vec![
                (0.5, vec![2.0, 2.0]),
                (1.0, vec![0.0, 0.0]),
                (2.0, vec![0.0, 1.0]),
            ]
        );
        assert_eq!(out[2].before, vec![0.0, 0.0]);
        // back to back on one station: no change at the seam
        s.push([busy(3.0, 4.0, 1, Activity::Sending)]);
        out.clear();
        s.drain(10.0, &mut out);
        assert!(out.iter().all(|c| c.t < 10.0));
        let at: Vec<(f64, Vec<f64>)> = out.iter().map(|c| (c.t, c.after.clone())).collect();
        assert_eq!(at, vec![(4.0, vec![0.0, 0.0])]);
    }

    /// What the model traces, swept: every change is a real start or end,
    /// in order, and the levels return to idle.
    #[test]
    fn a_csma_cd_bus_swept_in_pieces_gives_the_same_changes_as_at_once() {
        use crate::net::medium::{Access, Background, Frame, Network, NetworkSpec, Pattern};
        let spec = NetworkSpec {
            access: Access::CsmaCd,
            rate: 80e3,
            min_frame: 80,
            loss: 0.0,
            seed: 5,
            stations: vec!["a".into(), "b".into()],
            background: vec![Background {
                station: 1,
                to: 0,
                bits: 80,
                priority: 0,
                pattern: Pattern::Bernoulli { tick: 1e-3, p: 0.5 },
            }],
        };
        let run = |step: f64| {
            let mut net = Network::new(spec.clone());
            let mut sched = Schedule::new(2);
            let mut changes = Vec::new();
            let mut outs = Vec::new();
            for k in 0..100 {
                net.offer(Frame {
                    tag: k,
                    station: 0,
                    to: 1,
                    enter: k as f64 * 0.01,
                    bits: 80,
                    priority: 0,
                });
            }
            let mut t: f64 = 0.0;
            while t < 1.2 {
                t = (t + step).min(1.2);
                net.advance(t, &mut outs);
                sched.push(net.take_trace());
                sched.drain(net.trace_settled(), &mut changes);
            }
            changes
        };
        let whole = run(2.0);
        let pieces = run(0.37e-3);
        assert_eq!(whole, pieces);
        assert!(whole.iter().any(|c| c.after.contains(&2.0)), "some collide");
        assert!(whole.windows(2).all(|w| w[0].t < w[1].t));
        assert_eq!(whole.last().unwrap().after, vec![0.0, 0.0]);
    }
}
