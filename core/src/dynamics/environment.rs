//! Environments a plant can touch.

use nalgebra::DVector;
use serde::{Deserialize, Serialize};

/// A wall in joint space: the half-space n·(q - p) ≥ 0 with unit normal n,
/// pushing back as a spring-damper (Kelvin-Voigt) while penetrated:
/// f = -(k δ + c n·q̇) n with δ = n·(q - p) ≥ 0, and f = 0 outside.
///
/// For the 1-DOF wall of Section 5.5.1 (n = [1], p = [4], k = 500, c = 10)
/// this is exactly the printed f_s = -10 q̇_s - 500 (q_s - 4) for q_s ≥ 4
/// (the print does not clip the damping term, so neither do we).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Wall {
    pub point: Vec<f64>,
    pub normal: Vec<f64>,
    pub stiffness: f64,
    pub damping: f64,
}

impl Wall {
    /// Contact force on the plant at (q, q̇).
    pub fn force(&self, q: &DVector<f64>, qd: &DVector<f64>) -> DVector<f64> {
        let n = DVector::from_column_slice(&self.normal);
        let p = DVector::from_column_slice(&self.point);
        let depth = n.dot(&(q - p));
        if depth < 0.0 {
            return DVector::zeros(q.len());
        }
        -&n * (self.stiffness * depth + self.damping * n.dot(qd))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_dof_wall_is_the_printed_law() {
        let w = Wall {
            point: vec![4.0],
            normal: vec![1.0],
            stiffness: 500.0,
            damping: 10.0,
        };
        let f =
            |q: f64, v: f64| w.force(&DVector::from_vec(vec![q]), &DVector::from_vec(vec![v]))[0];
        assert_eq!(f(3.9, 1.0), 0.0);
        assert!((f(4.02, 0.3) - (-10.0 * 0.3 - 500.0 * 0.02)).abs() < 1e-12);
        assert!((f(4.0, -0.5) - 5.0).abs() < 1e-12);
    }
}
