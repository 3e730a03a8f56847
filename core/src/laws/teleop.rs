//! Bilateral teleoperation with a time-varying wave impedance (Chapter 5).
//!
//! Both sides run the passivity-based law (5.4), which reduces each robot
//! to M ṙ + C r = f + τ with r = q̇ + Λ q (5.5)-(5.6); the coordination
//! torques τ come from the scattering transformation (5.7)-(5.12), solved
//! here in closed form per joint (b is diagonal):
//!
//! master: τ_m = (√(2b) v_m - b r_m)/2, r_md = r_m + τ_m/b,
//!         u_m = (2b)^(-1/2)(b r_md - τ_m) = √(b/2) r_m;
//! slave:  τ_s = (√(2b) u_s - b r_s)/2, r_sd = r_s + τ_s/b,
//!         v_s = (2b)^(-1/2)(b r_sd - τ_s) = √(b/2) r_s.
//!
//! Misprint decided: (5.14)-(5.15) print r_md and r_sd where the algebra of
//! (5.7)-(5.12) gives r_md - r_m = ½(Γ r_s(t-T_s) - r_m) and
//! r_sd - r_s = ½(r_m(t-T_m) - r_s), i.e. τ_m/b_m and τ_s/b_s. The code
//! follows (5.7)-(5.12); the tests check the corrected forms.

use crate::dynamics::LagrangianModel;
use crate::laws::scattering;
#[cfg(test)]
use crate::laws::scattering::teleop_side as scatter;
use nalgebra::DVector;
use serde::{Deserialize, Serialize};

/// (5.4): τ̄ = -M(q) Λ q̇ - C(q, q̇) Λ q + g(q) + τ.
pub fn pbc_torque(
    model: &dyn LagrangianModel,
    q: &DVector<f64>,
    qd: &DVector<f64>,
    lambda: &[f64],
    tau: &DVector<f64>,
) -> DVector<f64> {
    let lq = DVector::from_fn(q.len(), |i, _| lambda[i] * q[i]);
    let lqd = DVector::from_fn(q.len(), |i, _| lambda[i] * qd[i]);
    -(model.inertia(q) * lqd) - model.coriolis(q, qd) * lq + model.gravity(q) + tau
}

/// (5.6): r = q̇ + Λ q.
pub fn r_of(q: &[f64], qd: &[f64], lambda: &[f64]) -> Vec<f64> {
    q.iter()
        .zip(qd)
        .zip(lambda)
        .map(|((q, v), l)| v + l * q)
        .collect()
}

/// The wave a side would receive if the other side mirrored it exactly,
/// √(b/2) r: it makes the coordination torque zero.
///
/// Decision (start-up): until the first wave arrives from the other side,
/// each side behaves as if the lines held the waves of a teleoperator at
/// rest in the same configuration (filled, not empty). Empty lines (zero
/// waves) with r = q̇ + Λq ≠ 0 at q0 ≠ 0 would pull both robots towards
/// q = 0 for a round trip, a start-up kick the experiment of 5.5.2 (which
/// starts at q0 = [0, -π]) does not have. For q0 = 0 both choices agree.
pub fn mirror(b: f64, r: f64) -> f64 {
    (b / 2.0).sqrt() * r
}

/// The waves a side receives from a partner at rest where it is, √(b/2) Λq
/// per joint: the safe action when the other side's waves stop coming
/// (stale). With (5.7) the coordination torque is then τ = -b q̇ / 2, a
/// pure brake that dissipates and pulls the robot nowhere (a zero wave
/// would give τ = -b (q̇ + Λq)/2, dragging it towards q = 0; the mirror
/// of the whole r gives τ = 0, letting it coast).
pub fn at_rest_waves(b: &[f64], q: &[f64], lambda: &[f64]) -> Vec<f64> {
    (0..q.len())
        .map(|j| mirror(b[j], lambda[j] * q[j]))
        .collect()
}

/// Every joint's scattering (one side): the coordination torques τ and the
/// outgoing waves, from the arriving waves (or the mirror, before any).
pub fn scatter_joints(b: &[f64], incoming: Option<&[f64]>, r: &[f64]) -> (Vec<f64>, Vec<f64>) {
    (0..r.len())
        .map(|j| {
            let arriving = incoming.map_or_else(|| mirror(b[j], r[j]), |w| w[j]);
            let (tau, _, out) = scattering::teleop_side(b[j], arriving, r[j]);
            (tau, out)
        })
        .unzip()
}

/// Which impedance update law (5.16) runs at the master.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ImpedanceLaw {
    /// b_m = b_free throughout (Figs 5.2, 5.6).
    Constant,
    /// Section 5.5.1: β̄ = 2 while b < b_cont; β̲ = 2(5 - 4 (b - b_free)/b_cont) while b > b_free.
    Ramp,
    /// Section 5.5.2: β̄ = ‖f(t - T_s)‖ (b_cont - b)/10; β̲ = 1.65 (b - b_free).
    Proportional,
}

/// Parameters of the impedance update, per joint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Impedance {
    pub law: ImpedanceLaw,
    pub b_free: Vec<f64>,
    pub b_cont: Vec<f64>,
    /// Λ̂ < Λ bounds the growth rate: ḃ ≤ Λ̂ b (needed by (5.20)).
    pub lambda_hat: Vec<f64>,
}

impl Impedance {
    /// ḃ_m^jj of (5.16) for joint j, given b and the delayed contact force
    /// f_s(t - T_s) (its j-th component and its norm).
    pub fn rate(&self, j: usize, b: f64, f_j: f64, f_norm: f64) -> f64 {
        let (bf, bc, lh) = (self.b_free[j], self.b_cont[j], self.lambda_hat[j]);
        let in_contact = f_j.abs() > 0.0;
        let (up, down) = match self.law {
            ImpedanceLaw::Constant => return 0.0,
            ImpedanceLaw::Ramp => (
                if b < bc { 2.0 } else { 0.0 },
                if b > bf {
                    2.0 * (5.0 - 4.0 * (b - bf) / bc)
                } else {
                    0.0
                },
            ),
            ImpedanceLaw::Proportional => {
                (f_norm * (bc - b).max(0.0) / 10.0, 1.65 * (b - bf).max(0.0))
            }
        };
        if in_contact {
            up.min(lh * b)
        } else {
            -down
        }
    }

    /// Euler step of every joint's impedance over `dt`, kept in [b_free, b_cont].
    pub fn step(&self, b: &mut [f64], f: &[f64], dt: f64) {
        let norm = f.iter().map(|x| x * x).sum::<f64>().sqrt();
        for (j, bj) in b.iter_mut().enumerate() {
            let rate = self.rate(j, *bj, f.get(j).copied().unwrap_or(0.0), norm);
            *bj = (*bj + rate * dt).clamp(self.b_free[j], self.b_cont[j]);
        }
    }
}

/// The human operator at the master.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Operator {
    /// Section 5.5.1: a constant force until `switch_time`, then a PD
    /// spring to the origin, f = -kd q̇ - kp q.
    ForceThenPd {
        force: Vec<f64>,
        switch_time: f64,
        kp: Vec<f64>,
        kd: Vec<f64>,
    },
    /// Section 5.5.2's task as a hand: a PD spring-damper towards a smooth
    /// reference, saturated at `f_max` per joint (a bounded human force,
    /// as Theorem 5.4.2 assumes). The reference rests at q0, moves to q_c
    /// during [t_go, t_go + t_move] (cosine blend), holds for `t_hold`, and
    /// returns to q0 in another t_move.
    PdHand {
        q0: Vec<f64>,
        q_c: Vec<f64>,
        t_go: f64,
        t_move: f64,
        t_hold: f64,
        kp: Vec<f64>,
        kd: Vec<f64>,
        f_max: Vec<f64>,
    },
}

fn blend(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    0.5 - 0.5 * (std::f64::consts::PI * s).cos()
}

impl Operator {
    /// The hand's reference at time t (PdHand), or None.
    pub fn reference(&self, t: f64) -> Option<Vec<f64>> {
        match self {
            Operator::ForceThenPd { .. } => None,
            Operator::PdHand {
                q0,
                q_c,
                t_go,
                t_move,
                t_hold,
                ..
            } => {
                let back = t_go + t_move + t_hold;
                let s = if t < back {
                    blend((t - t_go) / t_move)
                } else {
                    1.0 - blend((t - back) / t_move)
                };
                Some(q0.iter().zip(q_c).map(|(a, c)| a + s * (c - a)).collect())
            }
        }
    }

    /// Force (torque) the operator applies at time t.
    pub fn force(&self, t: f64, q: &DVector<f64>, qd: &DVector<f64>) -> DVector<f64> {
        match self {
            Operator::ForceThenPd {
                force,
                switch_time,
                kp,
                kd,
            } => {
                if t <= *switch_time {
                    DVector::from_column_slice(force)
                } else {
                    DVector::from_fn(q.len(), |i, _| -kd[i] * qd[i] - kp[i] * q[i])
                }
            }
            Operator::PdHand { kp, kd, f_max, .. } => {
                let r = self.reference(t).expect("hand has a reference");
                DVector::from_fn(q.len(), |i, _| {
                    (kp[i] * (r[i] - q[i]) - kd[i] * qd[i]).clamp(-f_max[i], f_max[i])
                })
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rnd(seed: &mut u64) -> f64 {
        *seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (*seed >> 11) as f64 / (1u64 << 53) as f64 * 4.0 - 2.0
    }

    /// (5.7)-(5.9) and (5.10)-(5.12) hold for the closed-form solution, and
    /// each side's power identity τ r_d = -½(out² - in²) holds for any b,
    /// so the sum (5.13) is passive for any time-varying b.
    #[test]
    fn scattering_solves_5_7_to_5_12_and_is_lossless_for_any_b() {
        let mut s = 5;
        for _ in 0..1000 {
            let b = rnd(&mut s).abs() * 20.0 + 0.05;
            let (incoming, r) = (rnd(&mut s), rnd(&mut s));
            let (tau, r_d, out) = scatter(b, incoming, r);
            // (5.7): out = (2b)^(-1/2) (b r_d - τ)
            assert!((out - (b * r_d - tau) / (2.0 * b).sqrt()).abs() < 1e-12);
            // (5.8): r_d = (2/b)^(1/2) in - τ/b
            assert!((r_d - ((2.0 / b).sqrt() * incoming - tau / b)).abs() < 1e-12);
            // (5.9): τ = b (r_d - r)
            assert!((tau - b * (r_d - r)).abs() < 1e-12);
            // power: τ r_d = -½(out² - in²)
            assert!((tau * r_d + 0.5 * (out * out - incoming * incoming)).abs() < 1e-9);
        }
    }

    /// The corrected (5.14)-(5.15): with u_s = u_m(t-T_m), b_s = b_m(t-T_m),
    /// τ_s/b_s = ½(r_m(t-T_m) - r_s); with v_m = v_s(t-T_s),
    /// τ_m/b_m = ½(Γ r_s(t-T_s) - r_m), Γ = (b_m(t-T_m-T_s)/b_m(t))^½.
    #[test]
    fn coordination_torques_5_14_5_15() {
        let mut s = 9;
        for _ in 0..1000 {
            let (b_old, b_mid, b_now) = (
                rnd(&mut s).abs() + 0.1,
                rnd(&mut s).abs() + 0.1,
                rnd(&mut s).abs() + 0.1,
            );
            let (r_m_old, r_s_mid, r_s_now, r_m_now) =
                (rnd(&mut s), rnd(&mut s), rnd(&mut s), rnd(&mut s));
            // master at t - T_m - T_s sent u_m with b_old; the slave reads it at t - T_s
            let (_, _, u_m) = scatter(b_old, rnd(&mut s), r_m_old);
            let (tau_s, _, v_s) = scatter(b_old, u_m, r_s_mid);
            assert!((tau_s / b_old - 0.5 * (r_m_old - r_s_mid)).abs() < 1e-12);
            // the master reads v_s at t with its present b_now
            let (tau_m, _, _) = scatter(b_now, v_s, r_m_now);
            let gamma = (b_old / b_now).sqrt();
            assert!((tau_m / b_now - 0.5 * (gamma * r_s_mid - r_m_now)).abs() < 1e-12);
            let _ = (b_mid, r_s_now);
        }
    }

    #[test]
    fn ramp_law_of_5_5_1() {
        let imp = Impedance {
            law: ImpedanceLaw::Ramp,
            b_free: vec![1.0],
            b_cont: vec![50.0],
            lambda_hat: vec![5.0 / 1.01],
        };
        // in contact: min(2, Λ̂ b)
        assert!((imp.rate(0, 1.0, -3.0, 3.0) - 2.0).abs() < 1e-12);
        assert!((imp.rate(0, 0.2, -3.0, 3.0) - 0.2 * 5.0 / 1.01).abs() < 1e-12);
        assert_eq!(imp.rate(0, 50.0, -3.0, 3.0), 0.0);
        // free: -2(5 - 4 (b - b_free)/b_cont)
        assert!((imp.rate(0, 26.0, 0.0, 0.0) + 2.0 * (5.0 - 4.0 * 25.0 / 50.0)).abs() < 1e-12);
        assert_eq!(imp.rate(0, 1.0, 0.0, 0.0), 0.0);
        let mut b = vec![49.99];
        imp.step(&mut b, &[-1.0], 1.0);
        assert_eq!(b[0], 50.0, "clamped at b_cont");
    }

    #[test]
    fn proportional_law_of_5_5_2() {
        let imp = Impedance {
            law: ImpedanceLaw::Proportional,
            b_free: vec![0.8, 0.6],
            b_cont: vec![12.0, 9.0],
            lambda_hat: vec![10.0 / 1.01, 8.0 / 1.01],
        };
        assert!(
            (imp.rate(1, 3.0, 2.0, 5.0) - (5.0 * (9.0 - 3.0) / 10.0f64).min(8.0 / 1.01 * 3.0))
                .abs()
                < 1e-12
        );
        assert!((imp.rate(0, 5.0, 0.0, 0.0) + 1.65 * (5.0 - 0.8)).abs() < 1e-12);
        let c = Impedance {
            law: ImpedanceLaw::Constant,
            ..imp
        };
        assert_eq!(c.rate(0, 5.0, 3.0, 3.0), 0.0);
    }

    #[test]
    fn operators() {
        let op = Operator::ForceThenPd {
            force: vec![12.0],
            switch_time: 30.0,
            kp: vec![25.0],
            kd: vec![20.0],
        };
        let q = DVector::from_vec(vec![2.0]);
        let v = DVector::from_vec(vec![0.5]);
        assert_eq!(op.force(30.0, &q, &v)[0], 12.0);
        assert_eq!(op.force(30.1, &q, &v)[0], -20.0 * 0.5 - 25.0 * 2.0);
        let hand = Operator::PdHand {
            q0: vec![0.0, -3.0],
            q_c: vec![-1.0, 0.0],
            t_go: 1.0,
            t_move: 2.0,
            t_hold: 10.0,
            kp: vec![10.0, 10.0],
            kd: vec![1.0, 1.0],
            f_max: vec![2.0, 2.0],
        };
        assert_eq!(hand.reference(0.0).unwrap(), vec![0.0, -3.0]);
        assert_eq!(hand.reference(5.0).unwrap(), vec![-1.0, 0.0]);
        assert_eq!(hand.reference(20.0).unwrap(), vec![0.0, -3.0]);
        let f = hand.force(5.0, &DVector::from_vec(vec![0.0, -3.0]), &DVector::zeros(2));
        assert_eq!((f[0], f[1]), (-2.0, 2.0), "saturated at f_max");
    }
}
