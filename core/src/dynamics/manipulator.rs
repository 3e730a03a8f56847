//! Planar two-link arms: the manipulator of Section 3.4 (Fig. 3.3) and the
//! teleoperation robots of Section 5.5.2 (5.23).

use super::{AccelWork, LagrangianModel, ModelEntry, Param, Range};
use nalgebra::{DMatrix, DVector};

/// Registry line of the Section 3.4 manipulator: ρ is its only parameter.
pub const MANIPULATOR2: ModelEntry = ModelEntry {
    name: "manipulator2",
    params: &[Param {
        name: "rho",
        default: Manipulator2::RHO,
        range: Range::Positive,
        doc: "linear joint damping ρ (N·m·s/rad), the bound of (2.2)",
    }],
    build: |p| Box::new(Manipulator2::with_rho(p["rho"])),
};

/// Registry line of the Section 5.5.2 robots (5.23): no parameters.
pub const PLANAR2: ModelEntry = ModelEntry {
    name: "planar2",
    params: &[],
    build: |_| Box::new(Planar2::arm()),
};

/// 2-DOF revolute planar arm, parameters as printed in Section 3.4:
/// m1 = (52.72 + 5.85 cos q2)·10⁻², m2 = (3.27 + 2.92 cos q2)·10⁻²,
/// m3 = 3.27·10⁻² kg·m², h = -2.92 sin(q2)·10⁻², ∂F/∂q̇ = ρ q̇, ρ = 0.50.
///
/// Decision (ambiguity in the print): the printed C uses one coefficient h
/// (2.92) while the printed M11 uses 5.85 ≈ 2·2.925, so the printed C
/// satisfies Ṁ = C + Cᵀ (Property 2.2.1) only up to 0.005·10⁻². We take M
/// exactly as printed and compute C from its Christoffel symbols (2.4), which
/// has the printed form [[h q̇2, h(q̇1+q̇2)], [-h q̇1, 0]] with the two
/// coefficients kept apart. The energy identity (2.6) then holds exactly.
/// (The print also writes the joint angle of m1, m2, h as x2; it is q2.)
pub struct Manipulator2;

impl Manipulator2 {
    pub const RHO: f64 = 0.50;
    /// M11 = a1 + 2 c1 cos q2, M12 = a2 + c2 cos q2, M22 = a3.
    pub const LINKS: TwoLink = TwoLink {
        a1: 52.72e-2,
        c1: 5.85e-2 / 2.0,
        a2: 3.27e-2,
        c2: 2.92e-2,
        a3: 3.27e-2,
    };

    /// The arm with the printed ρ.
    pub fn arm() -> TwoLinkArm {
        Self::with_rho(Self::RHO)
    }

    pub fn with_rho(rho: f64) -> TwoLinkArm {
        TwoLinkArm {
            name: "manipulator2",
            links: Self::LINKS,
            rho,
        }
    }
}

/// The 2-DOF planar robots of the teleoperation experiment, (5.23):
/// α = 0.834 + 0.150 cos q2, β = 0.111 + 0.075 cos q2, γ = 0.111,
/// δ = -0.075 sin q2 (kg·m²). The print is self-consistent (0.150 = 2·0.075),
/// so C from (2.4) is exactly the printed C. No dissipation: Chapter 5
/// "ignores previous restrictions regarding dissipative forces", and the
/// bearing friction of the real testbed is not modelled.
pub struct Planar2;

impl Planar2 {
    pub const LINKS: TwoLink = TwoLink {
        a1: 0.834,
        c1: 0.075,
        a2: 0.111,
        c2: 0.075,
        a3: 0.111,
    };

    pub fn arm() -> TwoLinkArm {
        TwoLinkArm {
            name: "planar2",
            links: Self::LINKS,
            rho: 0.0,
        }
    }
}

/// Inertia constants of a planar two-link revolute arm:
/// M = [[a1 + 2 c1 cos q2, a2 + c2 cos q2], [a2 + c2 cos q2, a3]], and C
/// from the Christoffel symbols of M (2.4).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TwoLink {
    pub a1: f64,
    pub c1: f64,
    pub a2: f64,
    pub c2: f64,
    pub a3: f64,
}

impl TwoLink {
    /// M11 and M12 = M21 from cos q2.
    fn inertia_entries(&self, cos_q2: f64) -> (f64, f64) {
        (self.a1 + 2.0 * self.c1 * cos_q2, self.a2 + self.c2 * cos_q2)
    }

    /// C(q, q̇) q̇ from sin q2, its entries (those of [`TwoLink::coriolis`])
    /// times q̇ term by term.
    fn coriolis_qd(&self, sin_q2: f64, d1: f64, d2: f64) -> [f64; 2] {
        let s = sin_q2;
        let c00 = -self.c1 * s * d2;
        let c01 = -(self.c1 * d1 + self.c2 * d2) * s;
        let c10 = self.c1 * s * d1;
        [c00 * d1 + c01 * d2, c10 * d1 + 0.0 * d2]
    }

    pub fn inertia(&self, q: &DVector<f64>) -> DMatrix<f64> {
        let (m1, m2) = self.inertia_entries(q[1].cos());
        DMatrix::from_row_slice(2, 2, &[m1, m2, m2, self.a3])
    }

    pub fn coriolis(&self, q: &DVector<f64>, qd: &DVector<f64>) -> DMatrix<f64> {
        let s = q[1].sin();
        let (d1, d2) = (qd[0], qd[1]);
        DMatrix::from_row_slice(
            2,
            2,
            &[
                -self.c1 * s * d2,
                -(self.c1 * d1 + self.c2 * d2) * s,
                self.c1 * s * d1,
                0.0,
            ],
        )
    }
}

/// A planar two-link arm with linear joint damping ∂F/∂q̇ = ρ q̇ (ρ ≥ 0).
#[derive(Debug, Clone, PartialEq)]
pub struct TwoLinkArm {
    pub name: &'static str,
    pub links: TwoLink,
    pub rho: f64,
}

impl LagrangianModel for TwoLinkArm {
    fn name(&self) -> &'static str {
        self.name
    }
    fn dof(&self) -> usize {
        2
    }
    fn inertia(&self, q: &DVector<f64>) -> DMatrix<f64> {
        self.links.inertia(q)
    }
    fn coriolis(&self, q: &DVector<f64>, qd: &DVector<f64>) -> DMatrix<f64> {
        self.links.coriolis(q, qd)
    }
    fn dissipation(&self, qd: &DVector<f64>) -> DVector<f64> {
        qd * self.rho
    }
    fn rho(&self) -> f64 {
        self.rho
    }
    /// M and C q̇ (the entries of `inertia` and `coriolis`, C times q̇ term
    /// by term) with q2's sine and cosine taken once, and
    /// rhs = ((τ + f - C q̇) - ρ q̇) - 0 in that order. (The one-term
    /// `_into` forms are not overridden: nothing else asks for them.)
    fn accel_terms_into(
        &self,
        q: &DVector<f64>,
        qd: &DVector<f64>,
        tau: &DVector<f64>,
        f: &DVector<f64>,
        ws: &mut AccelWork,
        out: &mut DVector<f64>,
    ) {
        let (q, qd, tau, f) = (q.as_slice(), qd.as_slice(), tau.as_slice(), f.as_slice());
        assert!(q.len() == 2 && qd.len() == 2 && tau.len() == 2 && f.len() == 2 && out.len() == 2);
        let (s, c) = (q[1].sin(), q[1].cos());
        let cq = self.links.coriolis_qd(s, qd[0], qd[1]);
        let o = out.as_mut_slice();
        for i in 0..2 {
            // g = 0: subtracting it changes no bit, and is kept for the order
            o[i] = tau[i] + f[i] - cq[i] - qd[i] * self.rho - 0.0;
        }
        ws.size_inertia(2);
        let (m1, m2) = self.links.inertia_entries(c);
        let m = ws.m.as_mut_slice(); // column-major
        m[0] = m1;
        m[1] = m2;
        m[2] = m2;
        m[3] = self.links.a3;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inertia_matches_print_at_zero_and_quarter_turn() {
        let m = Manipulator2::arm();
        let m0 = m.inertia(&DVector::from_vec(vec![0.3, 0.0]));
        assert!((m0[(0, 0)] - 58.57e-2).abs() < 1e-12);
        assert!((m0[(0, 1)] - 6.19e-2).abs() < 1e-12);
        assert!((m0[(1, 1)] - 3.27e-2).abs() < 1e-12);
        let mq = m.inertia(&DVector::from_vec(vec![0.0, std::f64::consts::FRAC_PI_2]));
        assert!((mq[(0, 0)] - 52.72e-2).abs() < 1e-12);
        assert!((mq[(1, 0)] - 3.27e-2).abs() < 1e-12);
    }

    #[test]
    fn planar2_matches_5_23() {
        let q = DVector::from_vec(vec![0.3, 0.9]);
        let qd = DVector::from_vec(vec![-0.7, 1.1]);
        let m = Planar2::arm().inertia(&q);
        assert!((m[(0, 0)] - (0.834 + 0.150 * 0.9f64.cos())).abs() < 1e-12);
        assert!((m[(0, 1)] - (0.111 + 0.075 * 0.9f64.cos())).abs() < 1e-12);
        let d = -0.075 * 0.9f64.sin();
        let printed = DMatrix::from_row_slice(2, 2, &[d * 1.1, d * (-0.7 + 1.1), -d * -0.7, 0.0]);
        assert!((Planar2::arm().coriolis(&q, &qd) - printed).abs().max() < 1e-12);
    }

    #[test]
    fn coriolis_has_printed_form_up_to_rounding() {
        // printed: C = [[h q̇2, h(q̇1+q̇2)], [-h q̇1, 0]], h = -2.92e-2 sin q2
        let m = Manipulator2::arm();
        let q = DVector::from_vec(vec![0.0, 0.7]);
        let qd = DVector::from_vec(vec![1.3, -0.4]);
        let h = -2.92e-2 * 0.7f64.sin();
        let printed = DMatrix::from_row_slice(2, 2, &[h * -0.4, h * (1.3 - 0.4), -h * 1.3, 0.0]);
        let diff = (m.coriolis(&q, &qd) - printed).abs().max();
        assert!(diff < 1e-4, "{diff}");
    }
}
