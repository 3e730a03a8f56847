//! Passivity-based model reference robust control (Chapter 3).
//!
//! The controller holds the linear reference model (3.3)-(3.4) and computes
//! every scattering variable (3.5)-(3.9) itself (Remark 3.2.1). The plant
//! only applies τ = √(2b) w (3.10) and echoes the w it applied, so the
//! returning wave v(t-T1) = w_m(t-T) - √(2b) q̇(t-T1) (3.41) is decoded here
//! without knowing T1 or T2 (Section 3.6). The full-state tracking
//! compensator (3.27)-(3.30) then modifies v_m.

use crate::dynamics::integrator::Rk4Parts;
use crate::laws::scattering as wave;
use nalgebra::DVector;

/// Parameters of the full-state compensator (3.28)-(3.30), one entry per
/// coordinate.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CompensatorParams {
    pub gamma: Vec<f64>,
    pub delta: Vec<f64>,
    pub sigma: Vec<f64>,
    pub alpha: Vec<f64>,
}

/// Parameters of the MRRC controller.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MrrcParams {
    /// Diagonal of A_m (symmetric Hurwitz, (3.3)).
    pub a_m: Vec<f64>,
    /// Diagonal of K_d (positive definite, (3.4)).
    pub k_d: Vec<f64>,
    /// Wave impedance b > 0.
    pub b: f64,
    /// Diagonal of K_m (positive definite, (3.5)).
    pub k_m: Vec<f64>,
    /// `None` runs the plain scattering coupling (3.12), as in Fig. 3.4.
    pub compensator: Option<CompensatorParams>,
    /// Initial reference-model state q_m(0); q_md(0) is set equal to it.
    pub q_m0: Vec<f64>,
}

/// Why a parameter set is refused.
#[derive(Debug, Clone, PartialEq)]
pub struct ParamError {
    pub field: &'static str,
    pub message: String,
}

impl std::fmt::Display for ParamError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.field, self.message)
    }
}

fn check_len(field: &'static str, v: &[f64], n: usize) -> Result<(), ParamError> {
    if v.len() != n {
        return Err(ParamError {
            field,
            message: format!("has {} entries, the plant has {n} coordinates", v.len()),
        });
    }
    if let Some(x) = v.iter().find(|x| !x.is_finite()) {
        return Err(ParamError {
            field,
            message: format!("entry {x} is not finite"),
        });
    }
    Ok(())
}

fn check_positive(field: &'static str, v: &[f64], what: &str) -> Result<(), ParamError> {
    if let Some((i, x)) = v.iter().enumerate().find(|(_, x)| **x <= 0.0) {
        return Err(ParamError {
            field,
            message: format!("entry {i} = {x}: {what}"),
        });
    }
    Ok(())
}

impl MrrcParams {
    /// Check the structural conditions the chapter imposes on the design
    /// (A_m Hurwitz, K_d and K_m positive definite, b > 0, compensator
    /// constants positive) for an n-coordinate plant.
    pub fn validate(&self, n: usize) -> Result<(), ParamError> {
        check_len("a_m", &self.a_m, n)?;
        check_len("k_d", &self.k_d, n)?;
        check_len("k_m", &self.k_m, n)?;
        check_len("q_m0", &self.q_m0, n)?;
        if let Some((i, x)) = self.a_m.iter().enumerate().find(|(_, x)| **x >= 0.0) {
            return Err(ParamError {
                field: "a_m",
                message: format!(
                    "entry {i} = {x}: A_m must be Hurwitz (3.3), every diagonal entry < 0"
                ),
            });
        }
        check_positive("k_d", &self.k_d, "K_d must be positive definite (3.4)")?;
        check_positive("k_m", &self.k_m, "K_m must be positive definite (3.5)")?;
        if !(self.b.is_finite() && self.b > 0.0) {
            return Err(ParamError {
                field: "b",
                message: format!("{}: the wave impedance must be > 0", self.b),
            });
        }
        if let Some(c) = &self.compensator {
            for (field, v) in [
                ("gamma", &c.gamma),
                ("delta", &c.delta),
                ("sigma", &c.sigma),
                ("alpha", &c.alpha),
            ] {
                check_len(field, v, n)?;
                check_positive(
                    field,
                    v,
                    "the compensator constants of (3.28)-(3.30) must be positive",
                )?;
            }
        }
        Ok(())
    }
}

/// What the controller knows of the plant at time t: the state measured at
/// t - T1 and the wave the plant was applying then, w(t-T1) = w_m(t-T).
#[derive(Debug, Clone, PartialEq)]
pub struct DelayedPlant {
    pub q: DVector<f64>,
    pub qd: DVector<f64>,
    pub w: DVector<f64>,
}

/// One controller step's outputs.
#[derive(Debug, Clone, PartialEq)]
pub struct MrrcOutput {
    /// Wave to send to the plant, (3.6).
    pub w_m: DVector<f64>,
    /// Returning wave as it arrived, v(t - T1).
    pub v: DVector<f64>,
    /// Returning wave after the compensator, v_m(t), (3.28).
    pub v_m: DVector<f64>,
    /// Coupling force on the reference model, (3.5).
    pub tau_m: DVector<f64>,
    /// Which branch of (3.28) each coordinate took: true = the energy branch.
    pub compensating: Vec<bool>,
}

/// The MRRC controller state: reference model (q_m, q̇_m), q_md (3.8) and the
/// per-coordinate compensation energy E_i (3.27).
#[derive(Debug, Clone)]
pub struct Mrrc {
    p: MrrcParams,
    pub q_m: DVector<f64>,
    pub qd_m: DVector<f64>,
    pub q_md: DVector<f64>,
    pub energy: DVector<f64>,
    /// RK4 sub-steps per `step` call (internal model integration).
    pub substeps: usize,
    work: Rk4Parts,
}

/// Branch choice of (3.28) for one coordinate, with the discrete-time guard.
///
/// Returns (v_m, took_energy_branch). `e` is E_i(t), `v` is v_i(t - T1),
/// `err` is q_mi(t) - q_i(t - T1), `speed` is ‖q̇_m(t)‖ + ‖q̇(t - T1)‖.
///
/// Decision (discretization): (3.28) keeps E_i ≥ 0 in continuous time
/// because the second branch only runs while E_i > σ_i. With a sample time dt
/// one step of that branch could remove more than E_i; the step is then taken
/// with the first branch instead, so E_i(t + dt) ≥ 0 holds exactly.
#[allow(clippy::too_many_arguments)]
pub fn compensate(
    e: f64,
    v: f64,
    err: f64,
    speed: f64,
    gamma: f64,
    delta: f64,
    sigma: f64,
    alpha: f64,
    dt: f64,
) -> (f64, bool) {
    let denom = alpha * speed + 1.0;
    // (3.30)
    let v_bar = v + gamma * (1.0 - (-delta * sigma).exp()) / denom * err;
    let limited = v_bar.signum() * v_bar.abs().min(v.abs());
    if e <= sigma {
        return (limited, false);
    }
    // (3.29)
    let phi = gamma * (1.0 - (-delta * e).exp()) / denom;
    let v_m = v + phi * err;
    if e + (v * v - v_m * v_m) * dt < 0.0 {
        (limited, false)
    } else {
        (v_m, true)
    }
}

impl Mrrc {
    pub fn new(p: MrrcParams) -> Result<Self, ParamError> {
        let n = p.a_m.len();
        p.validate(n)?;
        let q_m = DVector::from_vec(p.q_m0.clone());
        Ok(Self {
            qd_m: DVector::zeros(n),
            q_md: q_m.clone(),
            q_m,
            energy: DVector::zeros(n),
            substeps: 1,
            work: Rk4Parts::default(),
            p,
        })
    }

    pub fn params(&self) -> &MrrcParams {
        &self.p
    }

    pub fn dof(&self) -> usize {
        self.p.a_m.len()
    }

    /// Decode v(t - T1) from the echoed wave, (3.11) with (3.41).
    pub fn returning_wave(&self, plant: &DelayedPlant) -> DVector<f64> {
        let b = self.p.b;
        DVector::from_fn(self.dof(), |i, _| {
            wave::plant_return_wave(b, plant.w[i], plant.qd[i])
        })
    }

    /// One sample period: compute v_m with the compensator, the outgoing wave
    /// w_m(t), update E_i and integrate the reference model over `dt` with
    /// v_m and q_d held.
    pub fn step(
        &mut self,
        q_d: &DVector<f64>,
        plant: Option<&DelayedPlant>,
        dt: f64,
    ) -> MrrcOutput {
        // Before the first measurement arrives the line from the plant is
        // still empty: v(t - T1) = 0 (zero initial channel state).
        let v = plant
            .map(|p| self.returning_wave(p))
            .unwrap_or_else(|| DVector::zeros(self.dof()));
        self.step_with_wave(q_d, plant, v, dt)
    }

    /// [`Mrrc::step`] with the returning wave given: v as the receiving
    /// end of the line delivers it (`laws::passivity`: a remedy may have
    /// scaled it), the plant's measurement for the compensator.
    pub fn step_with_wave(
        &mut self,
        q_d: &DVector<f64>,
        plant: Option<&DelayedPlant>,
        v: DVector<f64>,
        dt: f64,
    ) -> MrrcOutput {
        let n = self.dof();
        let b = self.p.b;
        let mut compensating = vec![false; n];
        let v_m = match (&self.p.compensator, plant) {
            (Some(c), Some(p)) => {
                let speed = self.qd_m.norm() + p.qd.norm();
                DVector::from_fn(n, |i, _| {
                    let err = self.q_m[i] - p.q[i];
                    let (vm, on) = compensate(
                        self.energy[i],
                        v[i],
                        err,
                        speed,
                        c.gamma[i],
                        c.delta[i],
                        c.sigma[i],
                        c.alpha[i],
                        dt,
                    );
                    compensating[i] = on;
                    vm
                })
            }
            _ => v.clone(), // (3.12)
        };
        // (3.27): E_i(t + dt) = E_i(t) + (v_i² - v_mi²) dt
        for i in 0..n {
            self.energy[i] += (v[i] * v[i] - v_m[i] * v_m[i]) * dt;
        }
        let tau_m = self.tau_m(&self.q_m, &self.qd_m, &self.q_md, &v_m);
        let w_m = DVector::from_fn(n, |i, _| wave::controller_wave(b, tau_m[i], v_m[i]));
        self.integrate(q_d, &v_m, dt);
        MrrcOutput {
            w_m,
            v,
            v_m,
            tau_m,
            compensating,
        }
    }

    fn tau_m(
        &self,
        q_m: &DVector<f64>,
        qd_m: &DVector<f64>,
        q_md: &DVector<f64>,
        v_m: &DVector<f64>,
    ) -> DVector<f64> {
        let b = self.p.b;
        DVector::from_fn(self.dof(), |i, _| {
            wave::controller_tau(b, qd_m[i], v_m[i], self.p.k_m[i] * (q_m[i] - q_md[i]))
        })
    }

    /// Derivative of (q_m, q̇_m, q_md): (3.3)-(3.4) with u_m = -τ_m, and
    /// (3.7), written into `out`.
    fn deriv_into(&self, x: &[f64], q_d: &DVector<f64>, v_m: &DVector<f64>, out: &mut [f64]) {
        let n = self.dof();
        let (q_m, rest) = x.split_at(n);
        let (qd_m, q_md) = rest.split_at(n);
        let (q_d, v_m) = (q_d.as_slice(), v_m.as_slice());
        let (k_m, a_m, k_d) = (&self.p.k_m[..], &self.p.a_m[..], &self.p.k_d[..]);
        let b = self.p.b;
        let (o0, rest) = out.split_at_mut(n);
        let (o1, o2) = rest.split_at_mut(n);
        // one length check up front instead of one per index
        for l in [q_m, qd_m, q_md, q_d, v_m, k_m, a_m, k_d, &*o0, &*o1, &*o2].map(<[f64]>::len) {
            assert_eq!(l, n);
        }
        for i in 0..n {
            // τ_m,i as `tau_m` computes it
            let tau = wave::controller_tau(b, qd_m[i], v_m[i], k_m[i] * (q_m[i] - q_md[i]));
            o0[i] = qd_m[i];
            o1[i] = a_m[i] * qd_m[i] - tau + k_d[i] * (q_d[i] - q_m[i]);
            o2[i] = wave::controller_qd_md(b, tau, v_m[i]);
        }
    }

    /// RK4 over `dt` in `substeps` sub-steps, the stage and slope
    /// vectors kept in `self.work` (a controller tick allocates nothing).
    fn integrate(&mut self, q_d: &DVector<f64>, v_m: &DVector<f64>, dt: f64) {
        let h = dt / self.substeps.max(1) as f64;
        let n = self.dof();
        let mut w = std::mem::take(&mut self.work);
        let x = w.state(3, n);
        x[..n].copy_from_slice(self.q_m.as_slice());
        x[n..2 * n].copy_from_slice(self.qd_m.as_slice());
        x[2 * n..].copy_from_slice(self.q_md.as_slice());
        let x = w.step(h, self.substeps, |x, out| self.deriv_into(x, q_d, v_m, out));
        self.q_m.as_mut_slice().copy_from_slice(&x[..n]);
        self.qd_m.as_mut_slice().copy_from_slice(&x[n..2 * n]);
        self.q_md.as_mut_slice().copy_from_slice(&x[2 * n..]);
        self.work = w;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn compensator_first_branch_never_amplifies() {
        // E ≤ σ: |v_m| ≤ |v| so E cannot decrease, and the sign follows v̄.
        for &(v, err) in &[
            (1.0, 0.5),
            (1.0, -5.0),
            (-0.3, 0.2),
            (0.0, 1.0),
            (2.0, -0.01),
        ] {
            let (vm, on) = compensate(0.0, v, err, 0.1, 2.0, 2.0, 0.01, 6.0, 1e-3);
            assert!(!on);
            assert!(vm.abs() <= v.abs() + 1e-15);
            let v_bar = v + 2.0 * (1.0 - (-2.0f64 * 0.01).exp()) / (6.0 * 0.1 + 1.0) * err;
            if vm != 0.0 {
                assert_eq!(vm.signum(), v_bar.signum());
            }
        }
    }

    #[test]
    fn compensator_switches_at_sigma_3_28() {
        let (gamma, delta, sigma, alpha) = (2.0, 2.0, 0.01, 6.0);
        let (v, err, speed) = (0.2, 0.5, 0.3);
        // just below σ: first branch (limited to |v|)
        let (vm_lo, on_lo) = compensate(
            sigma * 0.999,
            v,
            err,
            speed,
            gamma,
            delta,
            sigma,
            alpha,
            1e-3,
        );
        assert!(!on_lo);
        assert!((vm_lo - v).abs() < 1e-15, "v̄ > v so the min picks |v|");
        // above σ: second branch, v + φ(E) err with φ from (3.29)
        let e = 0.5;
        let (vm_hi, on_hi) = compensate(e, v, err, speed, gamma, delta, sigma, alpha, 1e-3);
        assert!(on_hi);
        let phi = gamma * (1.0 - (-delta * e).exp()) / (alpha * speed + 1.0);
        assert!((vm_hi - (v + phi * err)).abs() < 1e-15);
    }

    #[test]
    fn compensator_discrete_guard_keeps_energy_nonnegative() {
        // E barely above σ and a large correction: one step would overdraw E.
        let (vm, on) = compensate(0.0101, 0.0, 100.0, 0.0, 2.0, 2.0, 0.01, 6.0, 0.01);
        assert!(!on);
        assert_eq!(vm, 0.0);
    }

    fn manip_params(comp: bool) -> MrrcParams {
        MrrcParams {
            a_m: vec![-10.0, -10.0],
            k_d: vec![4.0, 4.0],
            b: 0.3,
            k_m: vec![0.09, 0.09],
            compensator: comp.then(|| CompensatorParams {
                gamma: vec![2.0, 10.0],
                delta: vec![2.0, 10.0],
                sigma: vec![0.01, 1e-4],
                alpha: vec![6.0, 25.0],
            }),
            q_m0: vec![0.0, 0.0],
        }
    }

    #[test]
    fn refuses_non_hurwitz_and_bad_lengths() {
        let mut p = manip_params(true);
        p.a_m[1] = 1.0;
        assert_eq!(Mrrc::new(p).unwrap_err().field, "a_m");
        let mut p = manip_params(true);
        p.k_d = vec![4.0];
        assert_eq!(Mrrc::new(p).unwrap_err().field, "k_d");
        let mut p = manip_params(true);
        p.compensator.as_mut().unwrap().sigma[0] = 0.0;
        assert_eq!(Mrrc::new(p).unwrap_err().field, "sigma");
    }

    #[test]
    fn reference_model_alone_converges_to_q_d() {
        // Theorem 3.3.1 ii for the reference model with no plant attached.
        let mut c = Mrrc::new(manip_params(false)).unwrap();
        c.substeps = 2;
        let qd = DVector::from_vec(vec![1.0, -2.0]);
        for _ in 0..20_000 {
            c.step(&qd, None, 0.005);
        }
        assert!((&c.q_m - &qd).abs().max() < 1e-3, "{}", c.q_m);
    }

    /// (3.14)-(3.15) along a closed-loop trajectory with the manipulator and
    /// delay lines of N2 and N1 samples: the energy put into the channel,
    /// Σ (q̇_mdᵀτ_m - q̇ᵀ(τ - b q̇)) dt, equals the energy of the waves in
    /// flight plus ½ Σ E_i, and so stays ≥ 0 — with and without the
    /// compensator (whose E_i ≥ 0 is exactly what keeps the channel passive).
    #[test]
    fn channel_energy_3_15_is_stored_never_created() {
        use crate::dynamics::{Manipulator2, Rk4Plant};
        use std::collections::VecDeque;
        for comp in [false, true] {
            let mut c = Mrrc::new(manip_params(comp)).unwrap();
            let b = c.params().b;
            let s2b = (2.0 * b).sqrt();
            let mut plant = Rk4Plant::new(
                Box::new(Manipulator2::arm()),
                DVector::from_vec(vec![-0.5, -0.785]),
                DVector::zeros(2),
                4,
            );
            let dt = 0.005;
            let (n2, n1) = (100usize, 200usize); // T2 = 0.5 s, T1 = 1.0 s
            let mut down: VecDeque<DVector<f64>> = (0..n2).map(|_| DVector::zeros(2)).collect();
            let mut up: VecDeque<Option<DelayedPlant>> = (0..n1).map(|_| None).collect();
            let q_d = DVector::from_vec(vec![std::f64::consts::PI; 2]);
            let mut injected = 0.0;
            let mut min_injected = f64::INFINITY;
            for _ in 0..16_000 {
                // plant side at t_k: w_k = w_m(t_k - T2)
                let w = down.pop_front().unwrap();
                let tau = &w * s2b;
                let qd = plant.state.qd.clone();
                up.push_back(Some(DelayedPlant {
                    q: plant.state.q.clone(),
                    qd: qd.clone(),
                    w: w.clone(),
                }));
                // controller side at t_k with the state of t_k - T1
                let arrived = up.pop_front().unwrap();
                let o = c.step(&q_d, arrived.as_ref(), dt);
                let qd_md = (&o.tau_m - &o.v_m * s2b) / b;
                down.push_back(o.w_m.clone());
                injected += (qd_md.dot(&o.tau_m) - qd.dot(&(&tau - &qd * b))) * dt;
                min_injected = min_injected.min(injected);
                plant.step(&tau, dt);
                // stored: ½∫w_m² over the down line + ½∫v² over the up line + ½ΣE
                let in_down: f64 = down.iter().map(|w| 0.5 * w.norm_squared() * dt).sum();
                let in_up: f64 = up
                    .iter()
                    .flatten()
                    .map(|p| 0.5 * c.returning_wave(p).norm_squared() * dt)
                    .sum();
                let stored = in_down + in_up + 0.5 * c.energy.sum();
                assert!(
                    (injected - stored).abs() <= 1e-9 * (1.0 + stored.abs()),
                    "comp={comp}: {injected} vs {stored}"
                );
            }
            assert!(
                min_injected >= -1e-12,
                "comp={comp}: channel generated energy ({min_injected})"
            );
            assert!(c.energy.min() >= 0.0);
            if comp {
                assert!(
                    c.energy.max() > 0.01,
                    "the compensator never built energy: {}",
                    c.energy
                );
            } else {
                assert_eq!(c.energy.max(), 0.0);
            }
        }
    }
}
