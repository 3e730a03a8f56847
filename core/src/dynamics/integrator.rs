//! Fixed-step RK4 integration of a Lagrangian model under a held input.

use super::{acceleration_into, energy, AccelWork, LagrangianModel};
use nalgebra::DVector;

// The RK4 stage arithmetic on plain slices, element by element, with the
// operations and their order of nalgebra's `copy_from` + `axpy(c, z, 1.0)`
// (which computes c·z·1 + 1·y): the same numbers, without its generic
// loops, which cost more than the arithmetic at n = 2. Shared by the
// plants' and the MRRC reference model's integrators.

/// y = x + c·z.
pub(crate) fn x_plus_cz(y: &mut DVector<f64>, x: &DVector<f64>, c: f64, z: &DVector<f64>) {
    x_plus_cz_slices(y.as_mut_slice(), x.as_slice(), c, z.as_slice());
}

/// [`x_plus_cz`] on slices.
fn x_plus_cz_slices(y: &mut [f64], x: &[f64], c: f64, z: &[f64]) {
    assert!(x.len() == y.len() && z.len() == y.len());
    for i in 0..y.len() {
        y[i] = stage_value(x[i], c, z[i]);
    }
}

/// One element of an RK4 stage, x + c·k, as [`x_plus_cz`] computes it
/// (for an integrator that makes its stages as it reads them).
#[inline(always)]
pub(crate) fn stage_value(x: f64, c: f64, k: f64) -> f64 {
    c * k + x
}

/// a + 2b + 2c + d, summed left to right (one element of [`rk4_sum`]).
#[inline(always)]
pub(crate) fn rk4_weighted(a: f64, b: f64, c: f64, d: f64) -> f64 {
    (2.0 * c + (2.0 * b + a)) + d
}

/// y += c·z.
pub(crate) fn add_cz(y: &mut DVector<f64>, c: f64, z: &DVector<f64>) {
    let (y, z) = (y.as_mut_slice(), z.as_slice());
    assert!(z.len() == y.len());
    for i in 0..y.len() {
        y[i] += c * z[i];
    }
}

/// s = a + 2b + 2c + d, summed left to right.
pub(crate) fn rk4_sum(
    s: &mut DVector<f64>,
    a: &DVector<f64>,
    b: &DVector<f64>,
    c: &DVector<f64>,
    d: &DVector<f64>,
) {
    let s = s.as_mut_slice();
    let (a, b, c, d) = (a.as_slice(), b.as_slice(), c.as_slice(), d.as_slice());
    assert!(a.len() == s.len() && b.len() == s.len() && c.len() == s.len() && d.len() == s.len());
    for i in 0..s.len() {
        s[i] = rk4_weighted(a[i], b[i], c[i], d[i]);
    }
}

/// RK4 of a state made of several vectors of one length (a controller's
/// reference model: q_m, q̇_m and one q_md per agent), laid end to end in
/// one block (part p at p·n..(p + 1)·n), the stage and slope blocks kept
/// from call to call so that a step allocates nothing.
///
/// One block rather than a vector per part: the formation coordinator's
/// state at N = 1024 is 1 026 parts of 3 numbers, swept four times a
/// sub-step, and as 6 156 separate heap vectors its sweeps missed the
/// first-level cache some 60 times per message of the run (cachegrind;
/// 1 at N = 8). The arithmetic is element by element, as it was. The
/// MRRC reference model steps with it; the formation coordinator now
/// makes its stages as it reads them (`laws/formation.rs` `integrate`),
/// and its test holds it to this one, bit for bit.
#[derive(Debug, Clone, Default)]
pub(crate) struct Rk4Parts {
    x: Vec<f64>,
    stage: Vec<f64>,
    k: [Vec<f64>; 4],
}

impl Rk4Parts {
    /// The state, `parts` parts of length `n` end to end (the blocks are
    /// rebuilt only when that size changes): write the state here, then
    /// `step`.
    pub(crate) fn state(&mut self, parts: usize, n: usize) -> &mut [f64] {
        let len = parts * n;
        if self.x.len() != len {
            *self = Rk4Parts {
                x: vec![0.0; len],
                stage: vec![0.0; len],
                k: [(); 4].map(|_| vec![0.0; len]),
            };
        }
        &mut self.x
    }

    /// `substeps` classical RK4 steps of `h` on the state, ẋ written by
    /// `deriv(x, out)`: stages x + s·k and x += (k1 + 2k2 + 2k3 + k4)·h/6,
    /// per element the arithmetic of nalgebra's `&x + &k * s` and of the
    /// vector sum ([`x_plus_cz`], [`rk4_sum`], [`add_cz`]). Returns the
    /// state reached.
    pub(crate) fn step(
        &mut self,
        h: f64,
        substeps: usize,
        mut deriv: impl FnMut(&[f64], &mut [f64]),
    ) -> &[f64] {
        let Rk4Parts { x, stage, k } = self;
        let add =
            |stage: &mut [f64], x: &[f64], k: &[f64], c: f64| x_plus_cz_slices(stage, x, c, k);
        for _ in 0..substeps.max(1) {
            let [k1, k2, k3, k4] = k;
            deriv(x, k1);
            add(stage, x, k1, h / 2.0);
            deriv(stage, k2);
            add(stage, x, k2, h / 2.0);
            deriv(stage, k3);
            add(stage, x, k3, h);
            deriv(stage, k4);
            let c = h / 6.0;
            // (rk4_sum then add_cz, element by element)
            for i in 0..x.len() {
                x[i] += c * rk4_weighted(k1[i], k2[i], k3[i], k4[i]);
            }
        }
        &self.x
    }
}

/// Generalized position and velocity.
#[derive(Debug, Clone, PartialEq)]
pub struct PlantState {
    pub q: DVector<f64>,
    pub qd: DVector<f64>,
}

/// A model plus its state, stepped with classical RK4 and `substeps`
/// sub-steps per call; the input torque and the environment force law are
/// held (zero-order hold) over the call, as a sampled actuator would.
#[derive(Debug)]
pub struct Rk4Plant {
    pub model: Box<dyn LagrangianModel>,
    pub state: PlantState,
    pub substeps: usize,
    work: Rk4Work,
}

/// The stage vectors of [`Rk4Plant::integrate`], kept from call to call so
/// that a step allocates nothing.
#[derive(Debug)]
struct Rk4Work {
    zero: DVector<f64>,
    accel: AccelWork,
    stages: [DVector<f64>; 7],
    slopes: [DVector<f64>; 4],
}

impl Rk4Work {
    fn new(n: usize) -> Self {
        let z = DVector::zeros(n);
        Self {
            accel: AccelWork::new(n),
            stages: [(); 7].map(|_| z.clone()),
            slopes: [(); 4].map(|_| z.clone()),
            zero: z,
        }
    }
}

impl Rk4Plant {
    pub fn new(
        model: Box<dyn LagrangianModel>,
        q0: DVector<f64>,
        qd0: DVector<f64>,
        substeps: usize,
    ) -> Self {
        Self {
            model,
            work: Rk4Work::new(q0.len()),
            state: PlantState { q: q0, qd: qd0 },
            substeps: substeps.max(1),
        }
    }

    /// Advance by `dt` with torque `tau` and environment force `env(q, q̇)`.
    pub fn step_with<F>(&mut self, tau: &DVector<f64>, dt: f64, env: F)
    where
        F: Fn(&DVector<f64>, &DVector<f64>) -> DVector<f64>,
    {
        self.integrate(tau, dt, Some(&env));
    }

    /// Advance by `dt` with torque `tau` and no environment force.
    pub fn step(&mut self, tau: &DVector<f64>, dt: f64) {
        self.integrate(tau, dt, None);
    }

    /// Classical RK4 with the stage vectors kept in place (the same
    /// arithmetic, term by term, as the textbook expressions
    /// q + h/2·q̇ and q + h/6·(k1 + 2k2 + 2k3 + k4), without a heap
    /// allocation per term).
    #[allow(clippy::type_complexity)]
    fn integrate(
        &mut self,
        tau: &DVector<f64>,
        dt: f64,
        env: Option<&dyn Fn(&DVector<f64>, &DVector<f64>) -> DVector<f64>>,
    ) {
        let h = dt / self.substeps as f64;
        let m = self.model.as_ref();
        if self.work.zero.len() != self.state.q.len() {
            self.work = Rk4Work::new(self.state.q.len());
        }
        let Rk4Work {
            zero,
            accel,
            stages,
            slopes,
        } = &mut self.work;
        let zero = &*zero;
        let mut f = |q: &DVector<f64>, qd: &DVector<f64>, out: &mut DVector<f64>| match env {
            Some(e) => acceleration_into(m, q, qd, tau, &e(q, qd), accel, out),
            None => acceleration_into(m, q, qd, tau, zero, accel, out),
        };
        let PlantState { q, qd } = &mut self.state;
        for _ in 0..self.substeps {
            let [q2, v2, q3, v3, q4, v4, sum] = &mut *stages;
            let [a1, a2, a3, a4] = &mut *slopes;
            f(q, qd, a1);
            x_plus_cz(q2, q, h / 2.0, qd);
            x_plus_cz(v2, qd, h / 2.0, a1);
            f(q2, v2, a2);
            x_plus_cz(q3, q, h / 2.0, v2);
            x_plus_cz(v3, qd, h / 2.0, a2);
            f(q3, v3, a3);
            x_plus_cz(q4, q, h, v3);
            x_plus_cz(v4, qd, h, a3);
            f(q4, v4, a4);
            rk4_sum(sum, qd, v2, v3, v4);
            add_cz(q, h / 6.0, sum);
            rk4_sum(sum, a1, a2, a3, a4);
            add_cz(qd, h / 6.0, sum);
        }
    }

    pub fn energy(&self) -> f64 {
        energy(self.model.as_ref(), &self.state.q, &self.state.qd)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dynamics::{known_models, ModelSpec};

    /// Energy identity (2.6): dH/dt = q̇ᵀu - q̇ᵀ ∂F/∂q̇. Integrated over a
    /// trajectory driven by a smooth torque, H(t) - H(0) must equal the
    /// injected minus the dissipated work, for every model.
    #[test]
    fn energy_identity_2_6_along_trajectory() {
        for name in known_models() {
            let model = ModelSpec::new(name, &[]).unwrap().build().unwrap();
            let n = model.dof();
            let mut p = Rk4Plant::new(
                model,
                DVector::from_fn(n, |i, _| 0.3 * i as f64 - 0.5),
                DVector::from_fn(n, |i, _| 0.2 - 0.1 * i as f64),
                4,
            );
            let dt = 1e-4;
            let h0 = p.energy();
            let mut work = 0.0;
            let mut dissipated = 0.0;
            let power = |p: &Rk4Plant, tau: &DVector<f64>| {
                let qd = &p.state.qd;
                (qd.dot(tau), qd.dot(&p.model.dissipation(qd)))
            };
            for k in 0..20_000 {
                let t = k as f64 * dt;
                let tau = DVector::from_fn(n, |i, _| 0.2 * (1.7 * t + i as f64).sin());
                let (w0, d0) = power(&p, &tau);
                p.step(&tau, dt);
                let (w1, d1) = power(&p, &tau);
                work += 0.5 * (w0 + w1) * dt;
                dissipated += 0.5 * (d0 + d1) * dt;
            }
            let lhs = p.energy() - h0;
            let rhs = work - dissipated;
            let scale = work.abs() + dissipated.abs() + 1e-9;
            assert!(
                (lhs - rhs).abs() / scale < 1e-5,
                "{name}: ΔH = {lhs}, ∫(q̇ᵀu - q̇ᵀD) = {rhs}"
            );
            // dissipative models lose energy; the undamped teleoperators none
            if p.model.rho() > 0.0 {
                assert!(dissipated > 0.0);
            } else {
                assert_eq!(dissipated, 0.0);
            }
        }
    }

    #[test]
    fn unforced_plant_loses_energy() {
        // Remark 2.3.1: H is non-increasing for u ≡ 0.
        let model = ModelSpec::new("manipulator2", &[])
            .unwrap()
            .build()
            .unwrap();
        let mut p = Rk4Plant::new(
            model,
            DVector::from_vec(vec![0.1, 0.2]),
            DVector::from_vec(vec![2.0, -3.0]),
            2,
        );
        let mut h = p.energy();
        for _ in 0..1000 {
            p.step(&DVector::zeros(2), 1e-3);
            let h1 = p.energy();
            assert!(h1 <= h + 1e-12);
            h = h1;
        }
    }
}
