//! Impairment models of a channel route: delay (constant, sinusoidal,
//! bounded random walk, trace replay), jitter (uniform, normal, pareto,
//! paretonormal, with correlation), ordering policy, loss (Bernoulli,
//! Gilbert-Elliott), duplication, sample-and-hold, quantization and bounded
//! noise. Pure: every random decision comes from the route's seeded RNG in
//! the order messages arrive, so `run` and `sim` take the same decisions.

use rand_chacha::rand_core::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Nominal (jitter-free) delay as a function of the sample time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum DelayModel {
    Constant(f64),
    /// T0 + A sin(2π f t)
    Sine {
        base: f64,
        amplitude: f64,
        frequency: f64,
    },
    /// Bounded random walk in [min, max] with |dT/dt| ≤ max_rate, started at `start`.
    Walk {
        min: f64,
        max: f64,
        max_rate: f64,
        start: f64,
    },
    /// Replay of (time, delay) points, linear interpolation, held at both ends.
    Trace {
        file: String,
        points: Vec<(f64, f64)>,
    },
    /// `delay = "network"`: nothing injected; the route's delay is what the
    /// real network (between hosts, `graph::hosts`) takes, measured by the
    /// readers (the route's `age_beyond_delay_us` is that latency). In `sim`
    /// there is no network: zero. The laws whose stability does not depend
    /// on the delay's size (MRRC, wave teleoperation) must work with it.
    Network,
}

impl DelayModel {
    /// The model's name in a graph file.
    pub fn name(&self) -> &'static str {
        match self {
            DelayModel::Constant(_) => "constant",
            DelayModel::Sine { .. } => "sine",
            DelayModel::Walk { .. } => "walk",
            DelayModel::Trace { .. } => "trace",
            DelayModel::Network => "network",
        }
    }

    /// The smallest base delay the model can give (s).
    pub fn min_delay(&self) -> f64 {
        match self {
            DelayModel::Constant(d) => *d,
            DelayModel::Sine {
                base, amplitude, ..
            } => base - amplitude.abs(),
            DelayModel::Walk { min, .. } => *min,
            DelayModel::Trace { points, .. } => {
                points.iter().map(|p| p.1).fold(f64::INFINITY, f64::min)
            }
            DelayModel::Network => 0.0,
        }
        .max(0.0)
    }

    /// The largest base delay the model can give (s).
    pub fn max_delay(&self) -> f64 {
        match self {
            DelayModel::Constant(d) => *d,
            DelayModel::Sine {
                base, amplitude, ..
            } => base + amplitude.abs(),
            DelayModel::Walk { max, .. } => *max,
            DelayModel::Trace { points, .. } => points.iter().map(|p| p.1).fold(0.0, f64::max),
            DelayModel::Network => 0.0,
        }
    }

    /// A short description for titles and listings ("0.5 s", "0.5±0.3 s").
    pub fn short(&self) -> String {
        match self {
            DelayModel::Constant(d) => format!("{d} s"),
            DelayModel::Sine {
                base, amplitude, ..
            } => format!("{base}±{amplitude} s"),
            DelayModel::Walk { min, max, .. } => format!("{min}-{max} s"),
            DelayModel::Trace { file, .. } => format!("trace {file}"),
            DelayModel::Network => "network".to_string(),
        }
    }
}

/// Jitter distributions (netem's four). `sigma` is always the standard
/// deviation (netem's uniform `delay 100ms 10ms` means ±10 ms, a std of
/// 5.8 ms; here uniform with sigma spans ±√3·sigma).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum JitterDist {
    Uniform,
    Normal,
    /// Pareto with shape α = 5, shifted and scaled to mean 0, std 1. α = 5
    /// keeps the fourth moment finite, so the sample std has a known
    /// standard error (the tests rely on it).
    Pareto,
    /// (0.25·normal + 0.75·pareto) / √0.625: mean 0, std 1.
    ParetoNormal,
}

pub const JITTER_DISTS: &[&str] = &["uniform", "normal", "pareto", "paretonormal"];

impl JitterDist {
    pub fn parse(s: &str) -> Option<JitterDist> {
        Some(match s {
            "uniform" => JitterDist::Uniform,
            "normal" => JitterDist::Normal,
            "pareto" => JitterDist::Pareto,
            "paretonormal" => JitterDist::ParetoNormal,
            _ => return None,
        })
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Jitter {
    pub dist: JitterDist,
    pub sigma: f64,
    /// Correlation ρ in [0, 1) of successive draws: z_k = ρ z_{k-1} +
    /// √(1-ρ²) e_k. Decision: netem mixes as (1-ρ)e + ρz, which shrinks the
    /// variance; the AR(1) form keeps the configured std.
    pub correlation: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum LossModel {
    None,
    Bernoulli {
        p: f64,
    },
    /// netem's four parameters: p (good→bad), r (bad→good), 1-h (loss
    /// probability in bad), 1-k (loss probability in good).
    GilbertElliott {
        p: f64,
        r: f64,
        loss_bad: f64,
        loss_good: f64,
    },
}

impl LossModel {
    /// Stationary loss probability.
    pub fn stationary_loss(&self) -> f64 {
        match *self {
            LossModel::None => 0.0,
            LossModel::Bernoulli { p } => p,
            LossModel::GilbertElliott {
                p,
                r,
                loss_bad,
                loss_good,
            } => {
                if p + r == 0.0 {
                    return loss_good;
                }
                let pi_b = p / (p + r);
                (1.0 - pi_b) * loss_good + pi_b * loss_bad
            }
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Order {
    /// A sample is never delivered before an earlier one (due times are
    /// made non-decreasing), so jitter cannot reorder. Default for control.
    Fifo,
    /// Each sample at its own due time, as netem does.
    Reorder,
}

/// Uniform quantization of named numeric fields.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Quantize {
    pub step: f64,
    pub fields: Vec<String>,
}

/// Additive noise, uniform in a ball of radius `radius`, on named fields.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Noise {
    pub radius: f64,
    pub fields: Vec<String>,
}

/// Everything a route does to the messages it carries.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Impairments {
    pub delay: DelayModel,
    pub jitter: Option<Jitter>,
    pub order: Order,
    pub loss: LossModel,
    pub duplicate: f64,
    /// Sample-and-hold rate f_s (Hz): deliver the latest arrived sample every 1/f_s.
    pub hold_rate: Option<f64>,
    pub quantize: Option<Quantize>,
    pub noise: Option<Noise>,
    /// Account the wave energy stored in this route, (3.15)/(5.13).
    pub energy: bool,
}

impl Impairments {
    pub fn constant(delay: f64) -> Self {
        Impairments {
            delay: DelayModel::Constant(delay),
            jitter: None,
            order: Order::Fifo,
            loss: LossModel::None,
            duplicate: 0.0,
            hold_rate: None,
            quantize: None,
            noise: None,
            energy: false,
        }
    }

    /// The delay every message gets, if the route is an exact delay line
    /// (a constant delay, and no jitter, loss, duplication, hold, payload
    /// change); otherwise what makes it something else.
    pub fn exact_delay(&self) -> Result<f64, &'static str> {
        let DelayModel::Constant(d) = self.delay else {
            return Err("its delay varies");
        };
        if self.jitter.is_some() {
            Err("it has jitter")
        } else if !matches!(self.loss, LossModel::None) {
            Err("it loses messages")
        } else if self.duplicate > 0.0 {
            Err("it duplicates messages")
        } else if self.hold_rate.is_some() {
            Err("it samples and holds")
        } else if self.quantize.is_some() || self.noise.is_some() {
            Err("it changes the payload")
        } else {
            Ok(d)
        }
    }

    /// Bounds of the error the route induces on the payload, for the laws
    /// that take such a bound (Δ of Chapters 7-8) as a parameter.
    pub fn error_bounds(&self) -> serde_json::Value {
        serde_json::json!({
            "quantization_per_component": self.quantize.as_ref().map(|q| q.step / 2.0),
            "noise_norm": self.noise.as_ref().map(|n| n.radius),
            "hold_staleness_s": self.hold_rate.map(|f| 1.0 / f),
        })
    }
}

/// Linear interpolation in sorted (t, value) points, held at both ends.
pub fn interpolate(points: &[(f64, f64)], t: f64) -> f64 {
    match points.iter().position(|(x, _)| *x > t) {
        None => points.last().map(|p| p.1).unwrap_or(0.0),
        Some(0) => points[0].1,
        Some(i) => {
            let (t0, v0) = points[i - 1];
            let (t1, v1) = points[i];
            v0 + (v1 - v0) * (t - t0) / (t1 - t0)
        }
    }
}

/// Parse a delay trace: CSV lines `time,delay` (s), optional header line,
/// `#` comments; times strictly increasing, delays ≥ 0. Errors name the line.
pub fn parse_trace(text: &str) -> Result<Vec<(f64, f64)>, (usize, String)> {
    let mut pts: Vec<(f64, f64)> = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line = raw.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let cols: Vec<&str> = line.split(',').map(str::trim).collect();
        if cols.len() != 2 {
            return Err((
                i + 1,
                format!("expected `time,delay`, found {} fields", cols.len()),
            ));
        }
        let (t, d) = match (cols[0].parse::<f64>(), cols[1].parse::<f64>()) {
            (Ok(t), Ok(d)) if t.is_finite() && d.is_finite() => (t, d),
            _ if pts.is_empty() && cols[0].parse::<f64>().is_err() => continue, // header
            _ => return Err((i + 1, format!("non-numeric value in `{line}`"))),
        };
        if d < 0.0 {
            return Err((i + 1, format!("negative delay {d}")));
        }
        if let Some((tp, _)) = pts.last() {
            if t <= *tp {
                return Err((
                    i + 1,
                    format!("time {t} is not after {tp}: the trace must be sorted"),
                ));
            }
        }
        pts.push((t, d));
    }
    if pts.is_empty() {
        return Err((1, "no data lines".into()));
    }
    Ok(pts)
}

/// The random state of one route.
#[derive(Debug, Clone)]
pub struct RouteRng {
    rng: ChaCha8Rng,
    jitter_z: f64,
    ge_bad: bool,
    walk: Option<(f64, f64)>, // (time, value)
}

impl RouteRng {
    pub fn new(seed: u64, route: usize, salt: &str) -> Self {
        let mut h: u64 = 0xcbf29ce484222325;
        for b in salt.bytes().chain(route.to_le_bytes()) {
            h = (h ^ b as u64).wrapping_mul(0x100000001b3);
        }
        RouteRng {
            rng: ChaCha8Rng::seed_from_u64(seed ^ h),
            jitter_z: 0.0,
            ge_bad: false,
            walk: None,
        }
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Standard normal (Box-Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = 1.0 - self.uniform(); // (0, 1]
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }

    fn pareto_std(&mut self) -> f64 {
        const A: f64 = 5.0;
        let mean = A / (A - 1.0);
        let std = (A / ((A - 1.0) * (A - 1.0) * (A - 2.0))).sqrt();
        let x = (1.0 - self.uniform()).powf(-1.0 / A);
        (x - mean) / std
    }

    /// A standardized (mean 0, std 1) draw of `dist`.
    pub fn standard(&mut self, dist: JitterDist) -> f64 {
        match dist {
            JitterDist::Uniform => (2.0 * self.uniform() - 1.0) * 3f64.sqrt(),
            JitterDist::Normal => self.normal(),
            JitterDist::Pareto => self.pareto_std(),
            JitterDist::ParetoNormal => {
                (0.25 * self.normal() + 0.75 * self.pareto_std()) / 0.625f64.sqrt()
            }
        }
    }

    /// Next jitter value (seconds).
    pub fn jitter(&mut self, j: &Jitter) -> f64 {
        let e = self.standard(j.dist);
        let r = j.correlation;
        self.jitter_z = r * self.jitter_z + (1.0 - r * r).sqrt() * e;
        j.sigma * self.jitter_z
    }

    /// Is the next message lost?
    pub fn lost(&mut self, m: &LossModel) -> bool {
        match *m {
            LossModel::None => false,
            LossModel::Bernoulli { p } => self.uniform() < p,
            LossModel::GilbertElliott {
                p,
                r,
                loss_bad,
                loss_good,
            } => {
                let lost = self.uniform() < if self.ge_bad { loss_bad } else { loss_good };
                let flip = self.uniform() < if self.ge_bad { r } else { p };
                if flip {
                    self.ge_bad = !self.ge_bad;
                }
                lost
            }
        }
    }

    /// Nominal delay at sample time `t`.
    pub fn base_delay(&mut self, m: &DelayModel, t: f64) -> f64 {
        match m {
            DelayModel::Constant(d) => *d,
            DelayModel::Sine {
                base,
                amplitude,
                frequency,
            } => base + amplitude * (std::f64::consts::TAU * frequency * t).sin(),
            DelayModel::Trace { points, .. } => interpolate(points, t),
            DelayModel::Network => 0.0,
            DelayModel::Walk {
                min,
                max,
                max_rate,
                start,
            } => {
                let (t0, v0) = self.walk.unwrap_or((t, *start));
                let dt = (t - t0).max(0.0);
                let step = (2.0 * self.uniform() - 1.0) * max_rate * dt;
                let mut v = v0 + step;
                // reflect at the bounds, so |dT/dt| ≤ max_rate holds
                if v > *max {
                    v = 2.0 * max - v;
                }
                if v < *min {
                    v = 2.0 * min - v;
                }
                let v = v.clamp(*min, *max);
                self.walk = Some((t, v));
                v
            }
        }
    }

    /// A point uniform in the n-ball of radius `r`.
    pub fn in_ball(&mut self, n: usize, r: f64) -> Vec<f64> {
        let g: Vec<f64> = (0..n).map(|_| self.normal()).collect();
        let norm = g.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-300);
        let rad = r * self.uniform().powf(1.0 / n.max(1) as f64);
        g.iter().map(|x| x / norm * rad).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn moments(v: &[f64]) -> (f64, f64) {
        let n = v.len() as f64;
        let m = v.iter().sum::<f64>() / n;
        let var = v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (n - 1.0);
        (m, var.sqrt())
    }

    #[test]
    fn standardized_draws_have_mean_0_std_1() {
        for d in [
            JitterDist::Uniform,
            JitterDist::Normal,
            JitterDist::Pareto,
            JitterDist::ParetoNormal,
        ] {
            let mut r = RouteRng::new(3, 0, "t");
            let v: Vec<f64> = (0..200_000).map(|_| r.standard(d)).collect();
            let (m, s) = moments(&v);
            assert!(
                m.abs() < 0.02 && (s - 1.0).abs() < 0.03,
                "{d:?}: mean {m} std {s}"
            );
        }
    }

    #[test]
    fn trace_errors_name_the_line() {
        assert_eq!(
            parse_trace("t,delay\n0,0.1\n1,0.2\n").unwrap(),
            vec![(0.0, 0.1), (1.0, 0.2)]
        );
        assert_eq!(parse_trace("0,0.1\n2,0.2\n1,0.3\n").unwrap_err().0, 3);
        assert_eq!(parse_trace("0,0.1\n1,abc\n").unwrap_err().0, 2);
        assert_eq!(parse_trace("0,0.1\n1,-2\n").unwrap_err().0, 2);
        assert!((interpolate(&[(0.0, 0.1), (1.0, 0.3)], 0.5) - 0.2).abs() < 1e-12);
        assert_eq!(interpolate(&[(0.0, 0.1), (1.0, 0.3)], 5.0), 0.3);
    }

    #[test]
    fn walk_stays_in_bounds_with_bounded_rate() {
        let m = DelayModel::Walk {
            min: 0.2,
            max: 0.4,
            max_rate: 0.05,
            start: 0.3,
        };
        let mut r = RouteRng::new(1, 0, "w");
        let mut prev = r.base_delay(&m, 0.0);
        for k in 1..100_000 {
            let t = k as f64 * 0.01;
            let v = r.base_delay(&m, t);
            assert!((0.2..=0.4).contains(&v));
            assert!((v - prev).abs() <= 0.05 * 0.01 + 1e-15);
            prev = v;
        }
    }

    #[test]
    fn ball_noise_is_bounded() {
        let mut r = RouteRng::new(1, 0, "b");
        for _ in 0..10_000 {
            let v = r.in_ball(2, 0.05);
            assert!(v.iter().map(|x| x * x).sum::<f64>().sqrt() <= 0.05 + 1e-15);
        }
    }
}
