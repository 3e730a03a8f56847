//! One clock across hosts: the offset of a peer's monotonic clock from
//! ours, from four-timestamp exchanges (as NTP and PTP's delay
//! request-response do), with a bound on its error.
//!
//! An exchange: we send at t1 (our clock), the peer receives at t2 and
//! answers at t3 (its clock), we receive at t4 (ours). With the peer's
//! clock = ours + θ and one-way times d1 (there) and d2 (back):
//! t2 = t1 + θ + d1 and t4 = t3 - θ + d2, so
//! θ̂ = ((t2 - t1) + (t3 - t4)) / 2 = θ + (d1 - d2) / 2 and the round trip
//! δ = (t4 - t1) - (t3 - t2) = d1 + d2. Since d1, d2 >= 0, |d1 - d2| <= δ:
//! the true θ lies in [θ̂ - δ/2, θ̂ + δ/2] whatever the asymmetry of the
//! path. Over the short while the exchanges take the two clocks' rates are
//! equal (monotonic clocks drift by ppm), so every exchange's interval
//! holds the same θ, and their intersection bounds it more tightly than
//! the best single exchange (the one with the smallest round trip, NTP's
//! clock filter), which is the fallback if the intervals do not meet (a
//! clock stepped between exchanges).

use serde::{Deserialize, Serialize};

/// One request-response exchange (ns, each on its own clock).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Exchange {
    /// We sent (our clock).
    pub t1: i64,
    /// The peer received (its clock).
    pub t2: i64,
    /// The peer answered (its clock).
    pub t3: i64,
    /// We received (our clock).
    pub t4: i64,
}

impl Exchange {
    /// θ̂: the peer's clock minus ours, as this exchange sees it (ns).
    pub fn offset(&self) -> f64 {
        ((self.t2 - self.t1) as f64 + (self.t3 - self.t4) as f64) / 2.0
    }

    /// δ: the round trip without the peer's own time (ns); negative only
    /// for timestamps that cannot be (refused by [`estimate`]).
    pub fn round_trip(&self) -> i64 {
        (self.t4 - self.t1) - (self.t3 - self.t2)
    }

    /// The interval that holds the true offset.
    pub fn bounds(&self) -> (f64, f64) {
        let h = self.round_trip() as f64 / 2.0;
        (self.offset() - h, self.offset() + h)
    }
}

/// The peer's offset with its error bound.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct OffsetEstimate {
    /// Peer clock minus ours (ns): a time t on ours is t + offset on its.
    pub offset_ns: f64,
    /// The true offset is within ± this of `offset_ns` (ns).
    pub uncertainty_ns: f64,
    /// Exchanges used.
    pub exchanges: usize,
    /// The smallest round trip seen (ns).
    pub min_round_trip_ns: i64,
    /// Whether all exchanges' intervals met (false: the best one alone).
    pub consistent: bool,
}

/// The estimate from `xs`; `None` without a usable exchange (one whose
/// timestamps are in order: t1 <= t4, t2 <= t3, δ >= 0).
pub fn estimate(xs: &[Exchange]) -> Option<OffsetEstimate> {
    let ok: Vec<&Exchange> = xs
        .iter()
        .filter(|x| x.t1 <= x.t4 && x.t2 <= x.t3 && x.round_trip() >= 0)
        .collect();
    let best = ok.iter().min_by_key(|x| x.round_trip())?;
    let (lo, hi) = ok
        .iter()
        .map(|x| x.bounds())
        .fold((f64::NEG_INFINITY, f64::INFINITY), |(a, b), (l, h)| {
            (a.max(l), b.min(h))
        });
    let (offset_ns, uncertainty_ns, consistent) = if lo <= hi {
        ((lo + hi) / 2.0, (hi - lo) / 2.0, true)
    } else {
        (best.offset(), best.round_trip() as f64 / 2.0, false)
    };
    Some(OffsetEstimate {
        offset_ns,
        uncertainty_ns,
        exchanges: ok.len(),
        min_round_trip_ns: best.round_trip(),
        consistent,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An exchange with true offset `theta` and one-way times d1, d2,
    /// sent at `t1`, the peer taking `hold` ns to answer.
    fn x(theta: i64, t1: i64, d1: i64, hold: i64, d2: i64) -> Exchange {
        let t2 = t1 + theta + d1;
        let t3 = t2 + hold;
        Exchange {
            t1,
            t2,
            t3,
            t4: t3 - theta + d2,
        }
    }

    #[test]
    fn a_symmetric_path_gives_the_offset_exactly() {
        let e = x(5_000_000, 100, 40_000, 7_000, 40_000);
        assert_eq!(e.offset(), 5_000_000.0);
        assert_eq!(e.round_trip(), 80_000);
        let est = estimate(&[e]).unwrap();
        assert_eq!(est.offset_ns, 5_000_000.0);
        assert_eq!(est.uncertainty_ns, 40_000.0);
    }

    #[test]
    fn the_bound_holds_whatever_the_asymmetry_and_tightens_with_exchanges() {
        let theta = -123_456_789;
        // a path 10x slower one way than the other, in turns
        let xs: Vec<Exchange> = (0..40)
            .map(|k| {
                let (d1, d2) = if k % 2 == 0 {
                    (10_000, 100_000)
                } else {
                    (100_000, 10_000)
                };
                x(theta, k * 1_000_000, d1 + 37 * k, 5_000, d2 + 11 * k)
            })
            .collect();
        for e in &xs {
            let (lo, hi) = e.bounds();
            assert!(lo <= theta as f64 && theta as f64 <= hi, "{e:?}");
            // one exchange alone is off by half the asymmetry
            assert!((e.offset() - theta as f64).abs() > 40_000.0);
        }
        let est = estimate(&xs).unwrap();
        assert!(est.consistent);
        assert!((est.offset_ns - theta as f64).abs() <= est.uncertainty_ns);
        // an exchange's interval is [θ - d2, θ + d1]: together they are
        // bounded by the fastest leg each way (10 us), where one
        // exchange's bound is half its round trip (55 us)
        assert!((est.uncertainty_ns - 10_005.5).abs() < 1e-6, "{est:?}");
        assert_eq!(est.exchanges, 40);
    }

    #[test]
    fn a_stepped_clock_falls_back_to_the_best_exchange_and_nonsense_is_refused() {
        let a = x(0, 0, 50_000, 1_000, 50_000);
        let b = x(10_000_000, 5_000_000, 20_000, 1_000, 20_000); // peer stepped 10 ms
        let est = estimate(&[a, b]).unwrap();
        assert!(!est.consistent);
        assert_eq!(est.offset_ns, 10_000_000.0);
        assert_eq!(est.uncertainty_ns, 20_000.0);
        let bad = Exchange {
            t1: 10,
            t2: 0,
            t3: 0,
            t4: 5,
        };
        assert!(estimate(&[bad]).is_none());
        assert!(estimate(&[]).is_none());
    }
}
