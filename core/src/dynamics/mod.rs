//! Lagrangian plant models, eq. (2.3) of the dissertation:
//! `M(q) q̈ + C(q, q̇) q̇ + ∂F/∂q̇ + g(q) = u + f`.

mod environment;
mod helicopter;
mod integrator;
mod manipulator;

pub use environment::Wall;
pub use helicopter::{Helicopter4, Mass1};
pub use integrator::{PlantState, Rk4Plant};
pub use manipulator::{Manipulator2, Planar2, TwoLink, TwoLinkArm};

use nalgebra::{DMatrix, DVector};

/// A fully actuated Lagrangian system (2.3).
///
/// `rho()` is the model's advertised lower bound of the dissipation
/// inequality (2.2)/(3.2): `q̇ᵀ ∂F/∂q̇ ≥ ρ ‖q̇‖²`. Theorem 3.3.1 needs only
/// this bound (Remark 3.3.1), so it is what the launcher checks `b < ρ`
/// against before a run.
pub trait LagrangianModel: Send + Sync + std::fmt::Debug {
    /// Registry name, e.g. `manipulator2`.
    fn name(&self) -> &'static str;
    /// Number of generalized coordinates n.
    fn dof(&self) -> usize;
    /// Inertia matrix M(q), symmetric positive definite.
    fn inertia(&self, q: &DVector<f64>) -> DMatrix<f64>;
    /// Centrifugal/Coriolis matrix C(q, q̇) satisfying Ṁ = C + Cᵀ.
    fn coriolis(&self, q: &DVector<f64>, qd: &DVector<f64>) -> DMatrix<f64>;
    /// Dissipative force ∂F/∂q̇.
    fn dissipation(&self, qd: &DVector<f64>) -> DVector<f64>;
    /// Lower bound ρ of (2.2).
    fn rho(&self) -> f64;
    /// Gravity vector g(q) = ∂P/∂q. Zero for the models of Chapter 3, where
    /// gravity is neglected or cancelled by a constant trim (3.1), (3.36).
    fn gravity(&self, q: &DVector<f64>) -> DVector<f64> {
        DVector::zeros(q.len())
    }
    /// Potential energy P(q) (bounded below).
    fn potential(&self, _q: &DVector<f64>) -> f64 {
        0.0
    }
}

/// Names accepted by [`model_by_name`].
pub const KNOWN_MODELS: &[&str] = &["manipulator2", "helicopter4", "mass1", "planar2"];

/// Optional overrides of a model's physical parameters.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ModelOverrides {
    /// Linear damping coefficient (the ρ of the model).
    pub rho: Option<f64>,
    /// Mass (helicopter4 only).
    pub mass: Option<f64>,
    /// Quadratic drag coefficient (helicopter4 only).
    pub drag_quadratic: Option<f64>,
}

/// Error of [`model_by_name`].
#[derive(Debug, Clone, PartialEq)]
pub enum ModelError {
    Unknown(String),
    BadParameter {
        name: &'static str,
        value: f64,
        why: &'static str,
    },
}

impl std::fmt::Display for ModelError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ModelError::Unknown(m) => {
                write!(
                    f,
                    "unknown model \"{m}\" (known: {})",
                    KNOWN_MODELS.join(", ")
                )
            }
            ModelError::BadParameter { name, value, why } => {
                write!(f, "model parameter {name} = {value} is invalid: {why}")
            }
        }
    }
}

impl std::error::Error for ModelError {}

fn positive(name: &'static str, v: f64) -> Result<f64, ModelError> {
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        Err(ModelError::BadParameter {
            name,
            value: v,
            why: "must be finite and > 0",
        })
    }
}

/// Build a model from its registry name.
pub fn model_by_name(
    name: &str,
    o: &ModelOverrides,
) -> Result<Box<dyn LagrangianModel>, ModelError> {
    match name {
        "manipulator2" => {
            if o.mass.is_some() || o.drag_quadratic.is_some() {
                return Err(ModelError::BadParameter {
                    name: "mass/drag_quadratic",
                    value: f64::NAN,
                    why: "manipulator2 has no such parameter",
                });
            }
            let rho = positive("rho", o.rho.unwrap_or(Manipulator2::RHO))?;
            Ok(Box::new(Manipulator2::with_rho(rho)))
        }
        "helicopter4" => {
            let d = Helicopter4::default();
            let drag = o.drag_quadratic.unwrap_or(d.drag_quadratic);
            if !(drag.is_finite() && drag >= 0.0) {
                return Err(ModelError::BadParameter {
                    name: "drag_quadratic",
                    value: drag,
                    why: "must be finite and >= 0",
                });
            }
            Ok(Box::new(Helicopter4 {
                mass: positive("mass", o.mass.unwrap_or(d.mass))?,
                rho: positive("rho", o.rho.unwrap_or(d.rho))?,
                drag_quadratic: drag,
            }))
        }
        "mass1" | "planar2" => {
            if o.rho.is_some()
                || o.drag_quadratic.is_some()
                || (name == "planar2" && o.mass.is_some())
            {
                return Err(ModelError::BadParameter {
                    name: "rho/mass/drag_quadratic",
                    value: f64::NAN,
                    why: "this teleoperation model has no such parameter",
                });
            }
            if name == "mass1" {
                Ok(Box::new(Mass1 {
                    mass: positive("mass", o.mass.unwrap_or(1.0))?,
                }))
            } else {
                Ok(Box::new(Planar2::arm()))
            }
        }
        other => Err(ModelError::Unknown(other.to_string())),
    }
}

/// Total energy H = ½ q̇ᵀ M(q) q̇ + P(q) of Theorem 2.3.1.
pub fn energy(model: &dyn LagrangianModel, q: &DVector<f64>, qd: &DVector<f64>) -> f64 {
    0.5 * qd.dot(&(model.inertia(q) * qd)) + model.potential(q)
}

/// q̈ from (2.3) for input torque `tau` and environment force `f`.
pub fn acceleration(
    model: &dyn LagrangianModel,
    q: &DVector<f64>,
    qd: &DVector<f64>,
    tau: &DVector<f64>,
    f: &DVector<f64>,
) -> DVector<f64> {
    let m = model.inertia(q);
    let rhs = tau + f - model.coriolis(q, qd) * qd - model.dissipation(qd) - model.gravity(q);
    // M is SPD (Property 2.2.2); Cholesky is the cheapest safe solve.
    match m.clone().cholesky() {
        Some(ch) => ch.solve(&rhs),
        None => m
            .lu()
            .solve(&rhs)
            .unwrap_or_else(|| DVector::zeros(q.len())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Property 2.2.1: Ṁ = C + Cᵀ, checked with a central difference of M
    /// along q̇ at random states, for every model in the registry.
    #[test]
    fn skew_symmetry_holds_for_all_models() {
        let mut seed = 12345u64;
        let mut rnd = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 11) as f64 / (1u64 << 53) as f64) * 4.0 - 2.0
        };
        for name in KNOWN_MODELS {
            let m = model_by_name(name, &ModelOverrides::default()).unwrap();
            let n = m.dof();
            for _ in 0..50 {
                let q = DVector::from_fn(n, |_, _| rnd());
                let qd = DVector::from_fn(n, |_, _| rnd());
                let h = 1e-6;
                let mdot = (m.inertia(&(&q + &qd * h)) - m.inertia(&(&q - &qd * h))) / (2.0 * h);
                let c = m.coriolis(&q, &qd);
                let err = (mdot - (&c + c.transpose())).abs().max();
                assert!(err < 1e-7, "{name}: |Ṁ - C - Cᵀ| = {err}");
            }
        }
    }

    #[test]
    fn unknown_model_is_named() {
        let e = model_by_name("quadrotor", &ModelOverrides::default()).unwrap_err();
        let s = e.to_string();
        assert!(s.contains("quadrotor") && s.contains("manipulator2") && s.contains("helicopter4"));
    }

    #[test]
    fn dissipation_respects_advertised_rho() {
        for name in KNOWN_MODELS {
            let m = model_by_name(name, &ModelOverrides::default()).unwrap();
            for k in 0..100 {
                let x = k as f64 * 0.37 - 18.0;
                let qd = DVector::from_fn(m.dof(), |i, _| x * (i as f64 + 1.0).sin());
                let p = qd.dot(&m.dissipation(&qd));
                assert!(
                    p >= m.rho() * qd.norm_squared() - 1e-12,
                    "{name} violates (2.2)"
                );
            }
        }
    }
}
