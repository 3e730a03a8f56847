//! The omnidirectional vehicle of Section 4.4, (4.29)-(4.30): three
//! omni-wheels at 120°, q = [x, y, φ] (centre of mass and heading).
//!
//! M = diag(m_p + 3I_r/(2r²), m_p + 3I_r/(2r²), I_p + 3I_r L²/r²),
//! C = [[0, -3I_r/(2r²) φ̇, 0], [3I_r/(2r²) φ̇, 0, 0], [0, 0, 0]],
//! ∂F/∂q̇ = diag(m_p g μ1, m_p g μ1, m_p g μ2) q̇ (friction, [136]),
//! and the wheel forces û enter through B(φ) of (4.29).
//!
//! M is constant and C is skew-symmetric, so Ṁ = C + Cᵀ = 0 (Property
//! 2.2.1) holds exactly. The dissipation bound of (4.2) is
//! ρ = m_p g min(μ1, μ2).
//!
//! Decision (units): the print gives g = 9.81 "kg·m/s²"; it is the
//! acceleration of gravity, 9.81 m/s².

use super::{AccelWork, LagrangianModel, ModelEntry, Param, Range};
use nalgebra::{DMatrix, DVector};
use std::collections::BTreeMap;

/// The vehicle's parameters, as printed in Section 4.4.1.
#[derive(Debug, Clone, PartialEq)]
pub struct Omni3 {
    /// Wheel inertia I_r (kg·m²).
    pub i_r: f64,
    /// Platform inertia I_p (kg·m²).
    pub i_p: f64,
    /// Gravity g (m/s²).
    pub g: f64,
    /// Translational friction coefficient μ1.
    pub mu1: f64,
    /// Rotational friction coefficient μ2.
    pub mu2: f64,
    /// Wheel placement angle θ (rad).
    pub theta: f64,
    /// Platform mass m_p (kg).
    pub m_p: f64,
    /// Wheel radius r (m).
    pub r: f64,
    /// Distance L from the centre to the wheels (m).
    pub l: f64,
}

impl Omni3 {
    /// The vehicle of a registry parameter set (the names of [`OMNI3`]).
    pub fn from_params(p: &BTreeMap<String, f64>) -> Self {
        Omni3 {
            i_r: p["i_r"],
            i_p: p["i_p"],
            g: p["g"],
            mu1: p["mu1"],
            mu2: p["mu2"],
            theta: p["theta"],
            m_p: p["m_p"],
            r: p["r"],
            l: p["l"],
        }
    }

    /// 3 I_r / (2 r²), the wheels' share of the translational inertia.
    fn k(&self) -> f64 {
        3.0 * self.i_r / (2.0 * self.r * self.r)
    }

    /// The diagonal of M: m_p + 3I_r/(2r²) twice, I_p + 3I_r L²/r².
    fn inertia_diagonal(&self) -> [f64; 3] {
        let k = self.k();
        let j = self.i_p + 3.0 * self.i_r * self.l * self.l / (self.r * self.r);
        [self.m_p + k, self.m_p + k, j]
    }

    /// ∂F/∂q̇ = diag(m_p g μ1, m_p g μ1, m_p g μ2) q̇.
    fn friction(&self, qd: &[f64]) -> [f64; 3] {
        let (f1, f2) = (self.m_p * self.g * self.mu1, self.m_p * self.g * self.mu2);
        [f1 * qd[0], f1 * qd[1], f2 * qd[2]]
    }

    /// B(φ) of (4.29): generalized force = B(φ) û.
    pub fn input_matrix(&self, phi: f64) -> DMatrix<f64> {
        DMatrix::from_row_slice(3, 3, &self.input_rows(phi))
    }

    /// The entries of B(φ), row by row.
    fn input_rows(&self, phi: f64) -> [f64; 9] {
        let (t, l) = (self.theta, self.l);
        [
            -(t + phi).sin(),
            -(t - phi).sin(),
            phi.cos(),
            (t + phi).cos(),
            -(t - phi).cos(),
            phi.sin(),
            l,
            l,
            l,
        ]
    }

    /// (4.30): the wheel forces û = B(φ̂)⁻¹ u for a heading estimate φ̂
    /// (the text uses the delayed measurement φ(t - T_i)); `None` if B is
    /// singular there.
    pub fn wheel_forces(&self, phi_hat: f64, u: &DVector<f64>) -> Option<DVector<f64>> {
        self.input_matrix(phi_hat).lu().solve(u)
    }

    /// The generalized force the wheels apply at heading φ when commanded
    /// for heading φ̂: B(φ) B(φ̂)⁻¹ u (= u when φ̂ = φ; the text assumes φ
    /// varies slowly enough for this to hold approximately).
    pub fn applied_force(&self, phi: f64, phi_hat: f64, u: &DVector<f64>) -> Option<DVector<f64>> {
        Some(self.input_matrix(phi) * self.wheel_forces(phi_hat, u)?)
    }
}

impl LagrangianModel for Omni3 {
    fn name(&self) -> &'static str {
        "omni3"
    }
    fn dof(&self) -> usize {
        3
    }
    fn inertia(&self, _q: &DVector<f64>) -> DMatrix<f64> {
        DMatrix::from_diagonal(&DVector::from_row_slice(&self.inertia_diagonal()))
    }
    fn coriolis(&self, _q: &DVector<f64>, qd: &DVector<f64>) -> DMatrix<f64> {
        let c = self.k() * qd[2];
        DMatrix::from_row_slice(3, 3, &[0.0, -c, 0.0, c, 0.0, 0.0, 0.0, 0.0, 0.0])
    }
    fn dissipation(&self, qd: &DVector<f64>) -> DVector<f64> {
        DVector::from_row_slice(&self.friction(qd.as_slice()))
    }
    fn rho(&self) -> f64 {
        self.m_p * self.g * self.mu1.min(self.mu2)
    }
    fn input_map(&self, q: &DVector<f64>) -> Option<DMatrix<f64>> {
        Some(self.input_matrix(q[2]))
    }
    /// B(φ) û without building B: the product's sums in its order.
    fn input_force(&self, q: &DVector<f64>, u: &DVector<f64>) -> DVector<f64> {
        let b = self.input_rows(q[2]);
        let u = u.as_slice();
        assert!(u.len() == 3);
        DVector::from_fn(3, |i, _| {
            let row = &b[3 * i..3 * i + 3];
            row[0] * u[0] + row[1] * u[1] + row[2] * u[2]
        })
    }
    /// The terms of `inertia`, `coriolis`, `dissipation` (and g = 0)
    /// written into the buffers without building a matrix or a vector per
    /// call. C q̇ = [-c q̇2, c q̇1, 0] with c = k φ̇: the zero entries of C
    /// add nothing to the product, so these are its values (up to the
    /// sign of a zero).
    fn accel_terms_into(
        &self,
        q: &DVector<f64>,
        qd: &DVector<f64>,
        tau: &DVector<f64>,
        f: &DVector<f64>,
        ws: &mut AccelWork,
        out: &mut DVector<f64>,
    ) {
        let (qd, tau, f) = (qd.as_slice(), tau.as_slice(), f.as_slice());
        assert!(q.len() == 3 && qd.len() == 3 && tau.len() == 3 && f.len() == 3 && out.len() == 3);
        let c = self.k() * qd[2];
        let cq = [-c * qd[1], c * qd[0], 0.0];
        let diss = self.friction(qd);
        let o = out.as_mut_slice();
        for i in 0..3 {
            o[i] = tau[i] + f[i] - cq[i] - diss[i] - 0.0;
        }
        ws.size_inertia(3);
        let m = ws.m.as_mut_slice();
        m.fill(0.0);
        for (i, d) in self.inertia_diagonal().into_iter().enumerate() {
            m[4 * i] = d; // column-major diagonal
        }
    }
}

/// Registry line of the omnidirectional vehicle; the defaults are the
/// printed values of vehicles 1 and 2 (vehicles 3 and 4: m_p = 11.58,
/// r = 0.089, L = 0.305).
pub const OMNI3: ModelEntry = ModelEntry {
    name: "omni3",
    params: &[
        Param {
            name: "i_r",
            default: 0.52,
            range: Range::Positive,
            doc: "wheel inertia I_r (kg·m²)",
        },
        Param {
            name: "i_p",
            default: 0.17,
            range: Range::Positive,
            doc: "platform inertia I_p (kg·m²)",
        },
        Param {
            name: "g",
            default: 9.81,
            range: Range::Positive,
            doc: "gravity (m/s²)",
        },
        Param {
            name: "mu1",
            default: 0.25,
            range: Range::Positive,
            doc: "translational friction μ1",
        },
        Param {
            name: "mu2",
            default: 0.1,
            range: Range::Positive,
            doc: "rotational friction μ2",
        },
        Param {
            name: "theta",
            default: 0.0,
            range: Range::NonNegative,
            doc: "wheel placement angle θ (rad)",
        },
        Param {
            name: "m_p",
            default: 9.58,
            range: Range::Positive,
            doc: "platform mass m_p (kg)",
        },
        Param {
            name: "r",
            default: 0.079,
            range: Range::Positive,
            doc: "wheel radius r (m)",
        },
        Param {
            name: "l",
            default: 0.205,
            range: Range::Positive,
            doc: "centre-to-wheel distance L (m)",
        },
    ],
    build: |p| Box::new(Omni3::from_params(p)),
};

#[cfg(test)]
mod tests {
    /// `input_force` is `input_map(q) * u`, bit for bit.
    #[test]
    fn input_force_is_the_input_map_product_exactly() {
        let v = vehicle(false);
        let mut rnd = crate::dynamics::tests::uniform(5, -10.0, 10.0);
        for _ in 0..20_000 {
            let q = DVector::from_fn(3, |_, _| rnd());
            let u = DVector::from_fn(3, |_, _| rnd());
            let want = v.input_map(&q).unwrap() * &u;
            let got = v.input_force(&q, &u);
            for i in 0..3 {
                assert_eq!(got[i].to_bits(), want[i].to_bits(), "q = {q:?}, u = {u:?}");
            }
        }
    }
    use super::*;
    use crate::dynamics::ModelSpec;

    fn vehicle(third: bool) -> Omni3 {
        let given: &[(&str, f64)] = if third {
            &[("m_p", 11.58), ("r", 0.089), ("l", 0.305)]
        } else {
            &[]
        };
        Omni3::from_params(&ModelSpec::new("omni3", given).unwrap().params)
    }

    /// (4.29) with the printed parameters of vehicles 1-2 and 3-4.
    #[test]
    fn matrices_match_4_29() {
        for (third, m_p, r, l) in [(false, 9.58, 0.079, 0.205), (true, 11.58, 0.089, 0.305)] {
            let v = vehicle(third);
            let q = DVector::from_vec(vec![1.0, 2.0, 0.3]);
            let qd = DVector::from_vec(vec![0.4, -0.2, 0.7]);
            let k = 3.0 * 0.52 / (2.0 * r * r);
            let m = v.inertia(&q);
            assert!((m[(0, 0)] - (m_p + k)).abs() < 1e-12 && (m[(1, 1)] - (m_p + k)).abs() < 1e-12);
            assert!((m[(2, 2)] - (0.17 + 3.0 * 0.52 * l * l / (r * r))).abs() < 1e-12);
            assert_eq!(m[(0, 1)], 0.0);
            let c = v.coriolis(&q, &qd);
            assert!((c[(0, 1)] + k * 0.7).abs() < 1e-12 && (c[(1, 0)] - k * 0.7).abs() < 1e-12);
            let d = v.dissipation(&qd);
            assert!((d[0] - m_p * 9.81 * 0.25 * 0.4).abs() < 1e-12);
            assert!((d[2] - m_p * 9.81 * 0.1 * 0.7).abs() < 1e-12);
            assert!((v.rho() - m_p * 9.81 * 0.1).abs() < 1e-12);
        }
    }

    /// B(φ) of (4.29) is invertible for every heading (det = 2L at θ = 0),
    /// (4.30) inverts it, and B(φ)B(φ̂)⁻¹u = u exactly only when φ̂ = φ.
    #[test]
    fn input_map_4_29_and_its_inverse_4_30() {
        let v = vehicle(false);
        let u = DVector::from_vec(vec![3.0, -1.0, 0.5]);
        for k in 0..24 {
            let phi = -3.0 + k as f64 * 0.25;
            let b = v.input_matrix(phi);
            assert!((b.determinant() - 2.0 * v.l).abs() < 1e-12, "det at {phi}");
            let back = v.applied_force(phi, phi, &u).unwrap();
            assert!((back - &u).norm() < 1e-12);
        }
        let off = v.applied_force(0.5, 0.3, &u).unwrap();
        assert!((off - &u).norm() > 0.1, "a stale heading rotates the force");
    }
}
