//! Point-mass models: the E-Flite μ-CX coaxial helicopter of Section 3.5,
//! (3.36)-(3.38), the CX2 of Section 6.4.2, the 1-DOF teleoperators of
//! Section 5.5.1, and the double integrators of Chapters 7-8, (7.1).

use super::{LagrangianModel, ModelEntry, Param, Range};
use nalgebra::{DMatrix, DVector};

/// The allocation-free forms of a model with M = m I and C = 0, term by
/// term what the matrix forms compute (signed zeros included).
fn diagonal_inertia_into(mass: f64, m: &mut DMatrix<f64>) {
    m.fill(0.0 * mass);
    m.fill_diagonal(mass);
}

fn zero_coriolis_qd_into(qd: &DVector<f64>, out: &mut DVector<f64>) {
    // (0 · q̇) summed column by column, as the product with a zero matrix
    let mut y = 0.0 * qd[0];
    for j in 1..qd.len() {
        y += 0.0 * qd[j];
    }
    out.fill(y);
}

/// Registry line of the Section 3.5 helicopter.
pub const HELICOPTER4: ModelEntry = ModelEntry {
    name: "helicopter4",
    params: &[
        Param {
            name: "mass",
            default: 0.028,
            range: Range::Positive,
            doc: "m (kg), (3.36)",
        },
        Param {
            name: "rho",
            default: 0.60,
            range: Range::Positive,
            doc: "linear damping, the bound ρ of (3.37)",
        },
        Param {
            name: "drag_quadratic",
            default: 0.05,
            range: Range::NonNegative,
            doc: "quadratic air drag c_q",
        },
    ],
    build: |p| {
        Box::new(DraggedMass {
            name: "helicopter4",
            dim: 4,
            mass: p["mass"],
            rho: p["rho"],
            drag_quadratic: p["drag_quadratic"],
        })
    },
};

/// Registry line of the Section 5.5.1 unit masses.
pub const MASS1: ModelEntry = ModelEntry {
    name: "mass1",
    params: &[Param {
        name: "mass",
        default: 1.0,
        range: Range::Positive,
        doc: "M (kg)",
    }],
    build: |p| Box::new(Mass1 { mass: p["mass"] }),
};

/// A point mass with linear and quadratic drag in `dim` coordinates:
/// `m q̈ = -f̃(q̇) + u + f`, f̃(q̇) = ρ q̇ + c_q |q̇| ∘ q̇ per coordinate,
/// gravity cancelled by trim. Two registered models are this system:
///
/// - `helicopter4`, the μ-CX of Section 3.5, q = [x, y, z, ψ], (3.36).
///   Decision: the text gives m = 0.028 kg but no dissipation law beyond
///   (3.37) `q̇ᵀ f̃(q̇) ≥ ρ‖q̇‖²` with an unknown ρ. We take ρ = 0.60 and
///   c_q = 0.05 (linear rotor/servo damping plus quadratic air drag). It
///   satisfies (3.37) with the advertised bound ρ = 0.60, larger than the
///   printed wave impedance b = 0.5, as Theorem 3.3.1 requires. The same m
///   multiplies the yaw coordinate, as (3.36) is written for the whole q.
/// - `cx2`, the E-Flite Blade CX2 of Section 6.4.2, q = [x, y, z], yaw held
///   at zero by its own loop and not modelled (footnote 2 of Chapter 6).
///   Decision: the text prints only m = 0.22 kg; ρ = 0.10 N·s/m and c_q =
///   0.05 N·s²/m² (a larger airframe than the μ-CX's, moving at the
///   experiments' 0.1-0.3 m/s, where drag is a small part of the damping;
///   the coordination law's K_v + K_di does the rest).
#[derive(Debug, Clone, PartialEq)]
pub struct DraggedMass {
    pub name: &'static str,
    pub dim: usize,
    pub mass: f64,
    pub rho: f64,
    pub drag_quadratic: f64,
}

impl LagrangianModel for DraggedMass {
    fn name(&self) -> &'static str {
        self.name
    }
    fn dof(&self) -> usize {
        self.dim
    }
    fn inertia(&self, _q: &DVector<f64>) -> DMatrix<f64> {
        DMatrix::identity(self.dim, self.dim) * self.mass
    }
    fn coriolis(&self, _q: &DVector<f64>, _qd: &DVector<f64>) -> DMatrix<f64> {
        DMatrix::zeros(self.dim, self.dim)
    }
    fn dissipation(&self, qd: &DVector<f64>) -> DVector<f64> {
        qd.map(|v| self.rho * v + self.drag_quadratic * v.abs() * v)
    }
    fn rho(&self) -> f64 {
        self.rho
    }
    fn inertia_into(&self, _q: &DVector<f64>, m: &mut DMatrix<f64>) {
        diagonal_inertia_into(self.mass, m);
    }
    fn coriolis_qd_into(&self, _q: &DVector<f64>, qd: &DVector<f64>, out: &mut DVector<f64>) {
        zero_coriolis_qd_into(qd, out);
    }
    fn dissipation_into(&self, qd: &DVector<f64>, out: &mut DVector<f64>) {
        for (o, v) in out.iter_mut().zip(qd.iter()) {
            *o = self.rho * v + self.drag_quadratic * v.abs() * v;
        }
    }
    fn gravity_into(&self, _q: &DVector<f64>, out: &mut DVector<f64>) {
        out.fill(0.0);
    }
}

/// The 1-DOF teleoperators of Section 5.5.1: M = 1 kg, C = 0, g = 0, no
/// dissipation.
#[derive(Debug, Clone, PartialEq)]
pub struct Mass1 {
    pub mass: f64,
}

impl Default for Mass1 {
    fn default() -> Self {
        Self { mass: 1.0 }
    }
}

impl LagrangianModel for Mass1 {
    fn name(&self) -> &'static str {
        "mass1"
    }
    fn dof(&self) -> usize {
        1
    }
    fn inertia(&self, _q: &DVector<f64>) -> DMatrix<f64> {
        DMatrix::identity(1, 1) * self.mass
    }
    fn coriolis(&self, _q: &DVector<f64>, _qd: &DVector<f64>) -> DMatrix<f64> {
        DMatrix::zeros(1, 1)
    }
    fn dissipation(&self, qd: &DVector<f64>) -> DVector<f64> {
        DVector::zeros(qd.len())
    }
    fn rho(&self) -> f64 {
        0.0
    }
}

/// Point masses in the plane and in space, `m q̈ = u - c q̇` (c >= 0): the
/// double-integrator agents of Chapters 7-8, (7.1), with an optional linear
/// damping (zero by default, as printed).
#[derive(Debug, Clone, PartialEq)]
pub struct PointMass {
    pub dim: usize,
    pub mass: f64,
    pub damping: f64,
}

impl LagrangianModel for PointMass {
    fn name(&self) -> &'static str {
        match self.dim {
            2 => "double_integrator2",
            _ => "double_integrator3",
        }
    }
    fn dof(&self) -> usize {
        self.dim
    }
    fn inertia(&self, _q: &DVector<f64>) -> DMatrix<f64> {
        DMatrix::identity(self.dim, self.dim) * self.mass
    }
    fn coriolis(&self, _q: &DVector<f64>, _qd: &DVector<f64>) -> DMatrix<f64> {
        DMatrix::zeros(self.dim, self.dim)
    }
    fn dissipation(&self, qd: &DVector<f64>) -> DVector<f64> {
        qd * self.damping
    }
    fn rho(&self) -> f64 {
        self.damping
    }
}

const POINT_MASS_PARAMS: &[Param] = &[
    Param {
        name: "mass",
        default: 1.0,
        range: Range::Positive,
        doc: "m_i (kg), (7.1)",
    },
    Param {
        name: "damping",
        default: 0.0,
        range: Range::NonNegative,
        doc: "linear damping c (N·s/m); 0 is the printed double integrator",
    },
];

/// Registry line of the planar double integrator (Chapter 7).
pub const DOUBLE_INTEGRATOR2: ModelEntry = ModelEntry {
    name: "double_integrator2",
    params: POINT_MASS_PARAMS,
    build: |p| {
        Box::new(PointMass {
            dim: 2,
            mass: p["mass"],
            damping: p["damping"],
        })
    },
};

/// Registry line of the spatial double integrator (Chapter 8).
pub const DOUBLE_INTEGRATOR3: ModelEntry = ModelEntry {
    name: "double_integrator3",
    params: POINT_MASS_PARAMS,
    build: |p| {
        Box::new(PointMass {
            dim: 3,
            mass: p["mass"],
            damping: p["damping"],
        })
    },
};

/// Registry line of the Section 6.4.2 helicopter.
pub const CX2: ModelEntry = ModelEntry {
    name: "cx2",
    params: &[
        Param {
            name: "mass",
            default: 0.22,
            range: Range::Positive,
            doc: "m (kg), the CX2's 220 g (Section 6.4.2)",
        },
        Param {
            name: "rho",
            default: 0.10,
            range: Range::NonNegative,
            doc: "linear damping (N·s/m)",
        },
        Param {
            name: "drag_quadratic",
            default: 0.05,
            range: Range::NonNegative,
            doc: "quadratic air drag c_q (N·s²/m²)",
        },
    ],
    build: |p| {
        Box::new(DraggedMass {
            name: "cx2",
            dim: 3,
            mass: p["mass"],
            rho: p["rho"],
            drag_quadratic: p["drag_quadratic"],
        })
    },
};
