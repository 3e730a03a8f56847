//! One clock model for every process (DESIGN.md, principle 3): an epoch on
//! CLOCK_MONOTONIC and a speed factor s; simulation time is
//! t = (now - epoch) · s, and a deadline at t is epoch + t / s.

use lagnet_transport::monotonic_ns;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Clock {
    pub epoch_ns: u64,
    pub speed: f64,
}

impl Clock {
    pub fn new(epoch_ns: u64, speed: f64) -> Self {
        Self { epoch_ns, speed }
    }

    /// Simulation seconds at monotonic time `ns` (negative before the epoch).
    pub fn sim_at(&self, ns: u64) -> f64 {
        (ns as f64 - self.epoch_ns as f64) * 1e-9 * self.speed
    }

    pub fn now(&self) -> f64 {
        self.sim_at(monotonic_ns())
    }

    /// Monotonic nanoseconds of simulation time `t`.
    pub fn deadline_ns(&self, t: f64) -> u64 {
        let ns = self.epoch_ns as f64 + t / self.speed * 1e9;
        ns.max(0.0).round() as u64
    }

    /// A simulation-time interval as wall-clock microseconds.
    pub fn wall_us(&self, sim_s: f64) -> f64 {
        sim_s / self.speed * 1e6
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deadlines_invert_sim_time() {
        let c = Clock::new(5_000_000_000, 10.0);
        for t in [0.0, 0.005, 1.0, 119.995] {
            assert!((c.sim_at(c.deadline_ns(t)) - t).abs() < 1e-8);
        }
        assert!((c.wall_us(0.01) - 1000.0).abs() < 1e-9);
    }
}
