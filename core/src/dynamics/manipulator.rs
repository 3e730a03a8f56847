//! The 2-DOF planar manipulator of Section 3.4 (Fig. 3.3).

use super::LagrangianModel;
use nalgebra::{DMatrix, DVector};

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
#[derive(Debug, Clone, PartialEq)]
pub struct Manipulator2 {
    pub rho: f64,
}

impl Manipulator2 {
    pub const RHO: f64 = 0.50;
    const A1: f64 = 52.72e-2;
    const C1: f64 = 5.85e-2 / 2.0; // M11 = A1 + 2 C1 cos q2
    const A2: f64 = 3.27e-2;
    const C2: f64 = 2.92e-2; // M12 = A2 + C2 cos q2
    const A3: f64 = 3.27e-2;
}

impl Default for Manipulator2 {
    fn default() -> Self {
        Self { rho: Self::RHO }
    }
}

impl LagrangianModel for Manipulator2 {
    fn name(&self) -> &'static str {
        "manipulator2"
    }
    fn dof(&self) -> usize {
        2
    }
    fn inertia(&self, q: &DVector<f64>) -> DMatrix<f64> {
        let c = q[1].cos();
        let m1 = Self::A1 + 2.0 * Self::C1 * c;
        let m2 = Self::A2 + Self::C2 * c;
        DMatrix::from_row_slice(2, 2, &[m1, m2, m2, Self::A3])
    }
    fn coriolis(&self, q: &DVector<f64>, qd: &DVector<f64>) -> DMatrix<f64> {
        let s = q[1].sin();
        let (d1, d2) = (qd[0], qd[1]);
        DMatrix::from_row_slice(
            2,
            2,
            &[
                -Self::C1 * s * d2,
                -(Self::C1 * d1 + Self::C2 * d2) * s,
                Self::C1 * s * d1,
                0.0,
            ],
        )
    }
    fn dissipation(&self, qd: &DVector<f64>) -> DVector<f64> {
        qd * self.rho
    }
    fn rho(&self) -> f64 {
        self.rho
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inertia_matches_print_at_zero_and_quarter_turn() {
        let m = Manipulator2::default();
        let m0 = m.inertia(&DVector::from_vec(vec![0.3, 0.0]));
        assert!((m0[(0, 0)] - 58.57e-2).abs() < 1e-12);
        assert!((m0[(0, 1)] - 6.19e-2).abs() < 1e-12);
        assert!((m0[(1, 1)] - 3.27e-2).abs() < 1e-12);
        let mq = m.inertia(&DVector::from_vec(vec![0.0, std::f64::consts::FRAC_PI_2]));
        assert!((mq[(0, 0)] - 52.72e-2).abs() < 1e-12);
        assert!((mq[(1, 0)] - 3.27e-2).abs() < 1e-12);
    }

    #[test]
    fn coriolis_has_printed_form_up_to_rounding() {
        // printed: C = [[h q̇2, h(q̇1+q̇2)], [-h q̇1, 0]], h = -2.92e-2 sin q2
        let m = Manipulator2::default();
        let q = DVector::from_vec(vec![0.0, 0.7]);
        let qd = DVector::from_vec(vec![1.3, -0.4]);
        let h = -2.92e-2 * 0.7f64.sin();
        let printed = DMatrix::from_row_slice(2, 2, &[h * -0.4, h * (1.3 - 0.4), -h * 1.3, 0.0]);
        let diff = (m.coriolis(&q, &qd) - printed).abs().max();
        assert!(diff < 1e-4, "{diff}");
    }
}
