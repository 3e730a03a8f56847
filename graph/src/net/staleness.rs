//! How old the sample a periodic reader holds can be: the part of a
//! sensing uncertainty bound (Δ of Chapters 7-8) that delay, jitter,
//! sample-and-hold and the two loops' sampling make. Pure arithmetic on the
//! configured impairments and loop timings, no run needed.

use super::impair::{Impairments, JitterDist, LossModel};
use crate::node::contract::LoopTiming;

/// Tolerance of the time comparisons, as the channel's sample-and-hold
/// uses it (a sample due within 1 ns of a hold instant is taken there).
pub const TIME_EPS: f64 = 1e-9;

/// The largest extra delay jitter can add (s), or why it is unbounded.
pub fn jitter_bound(imp: &Impairments) -> Result<f64, String> {
    match &imp.jitter {
        None => Ok(0.0),
        Some(j) if j.dist == JitterDist::Uniform => {
            // uniform in ±√3σ; an AR(1) mix z = ρ z' + √(1-ρ²) e stays
            // within √3σ √(1-ρ²)/(1-ρ)
            let r = j.correlation;
            Ok(3f64.sqrt() * j.sigma * (1.0 - r * r).sqrt() / (1.0 - r))
        }
        Some(j) => Err(format!(
            "{:?} jitter is unbounded: no finite delay bound (use uniform jitter, or state the bound)",
            j.dist
        )),
    }
}

impl Impairments {
    /// The margin a bound on this route's delay adds for its jitter: the
    /// exact bound of uniform jitter ([`jitter_bound`]), 3 sigma for the
    /// unbounded distributions (exceeded by about one sample in 740 for
    /// normal jitter), 0 without jitter.
    pub fn jitter_margin(&self) -> f64 {
        match &self.jitter {
            None => 0.0,
            Some(j) => jitter_bound(self).unwrap_or(3.0 * j.sigma),
        }
    }
}

/// The largest age `t - s` (simulation s) over the reader's ticks t of the
/// sample stamped s that the reader holds, when a source ticking at `src`
/// publishes through a route with `imp` (None: a direct edge) and the
/// reader ticks at `reader`. Evaluated tick by tick over `horizon` seconds
/// after the start-up transient, with the delay at its largest (a sample
/// with a shorter delay is only fresher) and the channel's own rules:
/// without sample-and-hold a sample is usable from its due time; with it,
/// from the first hold instant k/f_s at or after its due time, until the
/// next hold instant brings a newer one. Exact when the rates and the
/// delay line up (as in Section 7.4.2: 0.2 s + 0.1 s), conservative
/// otherwise. `net`: the most a shared network the route crosses adds to
/// its delay ([`crate::graph::net_bounds`]; 0 on none).
pub fn max_age(
    imp: Option<&Impairments>,
    net: f64,
    src: LoopTiming,
    reader: LoopTiming,
    horizon: f64,
) -> Result<f64, String> {
    let (delay, hold) = match imp {
        None => (0.0, None),
        Some(i) => {
            if i.loss != LossModel::None {
                return Err(
                    "the route loses samples: the age of the held sample is unbounded".into(),
                );
            }
            (i.delay.max_delay() + jitter_bound(i)? + net, i.hold_rate)
        }
    };
    let start = delay + hold.map_or(0.0, |f| 1.0 / f) + src.period + reader.period + src.phase;
    let first = ((start - reader.phase) / reader.period).ceil().max(0.0) as u64;
    let ticks = (horizon / reader.period).ceil() as u64;
    let mut worst: f64 = 0.0;
    for n in first..first + ticks {
        let t = reader.tick(n);
        // the instant by which the sample must be due
        let by = match hold {
            None => t,
            Some(f) => (t * f + TIME_EPS).floor() / f,
        };
        // the newest source tick s with s + delay <= by
        let m = ((by - delay - src.phase) / src.period + TIME_EPS).floor();
        if m < 0.0 {
            continue;
        }
        worst = worst.max(t - src.tick(m as u64));
    }
    Ok(worst)
}

/// The bound a payload impairment adds to a position error (m): the noise
/// radius and the quantization (step/2 per component, √n of it in norm).
pub fn payload_bound(imp: &Impairments, field: &str, dim: usize) -> f64 {
    let noise = imp
        .noise
        .as_ref()
        .filter(|n| n.fields.iter().any(|f| f == field))
        .map_or(0.0, |n| n.radius);
    let quant = imp
        .quantize
        .as_ref()
        .filter(|q| q.fields.iter().any(|f| f == field))
        .map_or(0.0, |q| q.step / 2.0 * (dim as f64).sqrt());
    noise + quant
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::net::impair::Impairments;

    fn lt(rate: f64, phase: f64) -> LoopTiming {
        LoopTiming {
            period: 1.0 / rate,
            phase: phase / rate,
        }
    }

    /// Section 7.4.2's sensing: f_s = 10 Hz after a 0.2 s delay, sources at
    /// 100 Hz, reader at 100 Hz half a period later: the held sample is at
    /// most T_s + 1/f_s - P/2 old (the reader's last tick before the next
    /// hold instant is P/2 before it).
    #[test]
    fn aligned_hold_is_exact() {
        let mut imp = Impairments::constant(0.2);
        imp.hold_rate = Some(10.0);
        let a = max_age(Some(&imp), 0.0, lt(100.0, 0.0), lt(100.0, 0.5), 5.0).unwrap();
        assert!((a - (0.2 + 0.1 - 0.005)).abs() < 1e-9, "{a}");
    }

    /// Without a hold: the delay plus the reader's offset from the source
    /// grid; a direct edge: the offset alone.
    #[test]
    fn delay_and_direct_edges() {
        let imp = Impairments::constant(0.4);
        let a = max_age(Some(&imp), 0.0, lt(1000.0, 0.0), lt(1000.0, 0.5), 2.0).unwrap();
        assert!((a - 0.4005).abs() < 1e-9, "{a}");
        let d = max_age(None, 0.0, lt(1000.0, 0.0), lt(1000.0, 0.5), 2.0).unwrap();
        assert!((d - 0.0005).abs() < 1e-9, "{d}");
        // a slower source: up to a whole source period more
        let s = max_age(Some(&imp), 0.0, lt(100.0, 0.0), lt(1000.0, 0.5), 2.0).unwrap();
        assert!((s - (0.4 + 0.01 - 0.0005)).abs() < 1e-9, "{s}");
    }

    /// Noise adds its radius; quantization step/2 per component, √n in
    /// norm; only on the fields they act on.
    #[test]
    fn payload_bounds() {
        let mut imp = Impairments::constant(0.1);
        imp.noise = Some(crate::net::impair::Noise {
            radius: 0.3,
            fields: vec!["q".into()],
        });
        imp.quantize = Some(crate::net::impair::Quantize {
            step: 0.02,
            fields: vec!["q".into()],
        });
        assert!((payload_bound(&imp, "q", 2) - (0.3 + 0.01 * 2f64.sqrt())).abs() < 1e-12);
        assert_eq!(payload_bound(&imp, "qd", 2), 0.0);
        // uniform jitter: ±√3σ
        imp.jitter = Some(crate::net::impair::Jitter {
            dist: JitterDist::Uniform,
            sigma: 0.01,
            correlation: 0.0,
        });
        assert!((jitter_bound(&imp).unwrap() - 0.01 * 3f64.sqrt()).abs() < 1e-12);
        imp.jitter.as_mut().unwrap().dist = JitterDist::Normal;
        assert!(jitter_bound(&imp).is_err());
    }

    #[test]
    fn losses_and_unbounded_jitter_have_no_bound() {
        let mut imp = Impairments::constant(0.1);
        imp.loss = LossModel::Bernoulli { p: 0.01 };
        assert!(max_age(Some(&imp), 0.0, lt(100.0, 0.0), lt(100.0, 0.5), 1.0).is_err());
    }
}
