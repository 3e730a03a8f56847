//! Wave energy stored in a channel route, (3.15)/(5.13).

use crate::laws::scattering;
use crate::msg::Body;

/// Wave energy accounting of one route: ½∫|in|² - ½∫|out|² (3.15), with
/// each sample held (ZOH) until the next one, at the sender's sample times
/// on the way in and at the due times on the way out.
#[derive(Debug, Clone, Default)]
pub struct Energy {
    pub e_in: f64,
    pub e_out: f64,
    last_in: Option<(f64, f64)>,
    last_out: Option<(f64, f64)>,
    pub min: f64,
}

impl Energy {
    pub fn stored(&self) -> f64 {
        self.e_in - self.e_out
    }
    pub fn add_in(&mut self, t: f64, sq: f64) {
        if let Some((t0, s0)) = self.last_in {
            self.e_in += 0.5 * s0 * (t - t0);
        }
        self.last_in = Some((t, sq));
        self.min = self.min.min(self.stored());
    }
    pub fn add_out(&mut self, t: f64, sq: f64) {
        if let Some((t0, s0)) = self.last_out {
            self.e_out += 0.5 * s0 * (t - t0);
        }
        self.last_out = Some((t, sq));
        self.min = self.min.min(self.stored());
    }
}

/// |wave|² carried by a body: w for a wave, the returning wave
/// v = w - √(2b) q̇ (3.11) for a plant state; None for other bodies.
pub fn wave_power(body: &Body) -> Option<f64> {
    match body {
        Body::Wave { w, .. } => Some(w.iter().map(|x| x * x).sum()),
        Body::TeleopWave { wave, .. } => Some(wave.iter().map(|x| x * x).sum()),
        Body::State { w, qd, b, .. } if b.iter().all(|x| *x > 0.0) && !b.is_empty() => {
            Some(scattering::return_wave_power(b, w, qd))
        }
        _ => None,
    }
}
