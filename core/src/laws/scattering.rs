//! The wave-based scattering transformation of Section 3.2.2, (3.5)-(3.13),
//! written for one coordinate so that the vector forms are plain maps.
//!
//! Controller side (all computed at the controller, Remark 3.2.1):
//! τ_m = b ė_m + K_m e_m (3.5), w_m = √(2/b) τ_m - v_m (3.6),
//! q̇_md = (τ_m - √(2b) v_m)/b (3.7), e_m = q_m - q_md (3.9).
//! Plant side: τ = √(2b) w (3.10), v = w - √(2b) q̇ (3.11).
//!
//! Teleoperation (Chapter 5) uses the same transformation on r = q̇ + Λq,
//! one side at a time: [`teleop_side`] solves (5.7)-(5.12) for one joint.
//! This file is the only place these equations are written; the plant, the
//! controllers and the channel's energy accounting all call it.

/// τ_m from (3.5) with ė_m = q̇_m - q̇_md and q̇_md from (3.7) substituted:
/// τ_m = b(q̇_m - (τ_m - √(2b) v_m)/b) + K_m e_m, solved for τ_m:
/// τ_m = (b q̇_m + √(2b) v_m + K_m e_m) / 2.
pub fn controller_tau(b: f64, qd_m: f64, v_m: f64, km_e_m: f64) -> f64 {
    controller_tau_rooted(b, root_2b(b), qd_m, v_m, km_e_m)
}

/// √(2b), the factor of the transformation (3.7), (3.10), (3.11).
pub fn root_2b(b: f64) -> f64 {
    (2.0 * b).sqrt()
}

/// [`controller_tau`] with √(2b) given (`root` = [`root_2b`]`(b)`), the
/// same arithmetic: for a loop that evaluates it many times per `b`.
pub fn controller_tau_rooted(b: f64, root: f64, qd_m: f64, v_m: f64, km_e_m: f64) -> f64 {
    0.5 * (b * qd_m + root * v_m + km_e_m)
}

/// (3.6): the wave sent from the controller towards the plant.
pub fn controller_wave(b: f64, tau_m: f64, v_m: f64) -> f64 {
    (2.0 / b).sqrt() * tau_m - v_m
}

/// (3.7): velocity of the reference model's "desired" coordinate.
pub fn controller_qd_md(b: f64, tau_m: f64, v_m: f64) -> f64 {
    controller_qd_md_rooted(b, root_2b(b), tau_m, v_m)
}

/// [`controller_qd_md`] with √(2b) given, the same arithmetic.
pub fn controller_qd_md_rooted(b: f64, root: f64, tau_m: f64, v_m: f64) -> f64 {
    (tau_m - root * v_m) / b
}

/// (3.10): torque applied at the plant from the arriving wave.
pub fn plant_tau(b: f64, w: f64) -> f64 {
    (2.0 * b).sqrt() * w
}

/// (3.11): returning wave, computed from what the plant applied and its
/// velocity. Evaluated at the controller from the echoed w (3.41).
pub fn plant_return_wave(b: f64, w: f64, qd: f64) -> f64 {
    w - (2.0 * b).sqrt() * qd
}

/// The impedance of coordinate `j` of a wave impedance given as one entry
/// (a scalar b, Chapter 3) or one per coordinate (a diagonal b_i, Chapter 4).
pub fn impedance(b: &[f64], j: usize) -> f64 {
    if b.len() == 1 {
        b[0]
    } else {
        b[j]
    }
}

/// |v|² of the returning wave (3.11)/(4.12) for a whole vector: what the
/// channel's energy accounting integrates for a plant state message.
pub fn return_wave_power(b: &[f64], w: &[f64], qd: &[f64]) -> f64 {
    w.iter()
        .zip(qd)
        .enumerate()
        .map(|(j, (w, v))| {
            let r = plant_return_wave(impedance(b, j), *w, *v);
            r * r
        })
        .sum()
}

/// One side of the teleoperation scattering (5.7)-(5.12) for one joint:
/// given the arriving wave `incoming` and the local r, returns (τ, r_d,
/// outgoing wave).
pub fn teleop_side(b: f64, incoming: f64, r: f64) -> (f64, f64, f64) {
    let tau = ((2.0 * b).sqrt() * incoming - b * r) / 2.0;
    let r_d = r + tau / b;
    let outgoing = (b * r_d - tau) / (2.0 * b).sqrt();
    (tau, r_d, outgoing)
}

/// Left side of the power balance (3.14) for one coordinate:
/// q̇_md τ_m - q̇ (τ - b q̇).
pub fn channel_power_lhs(b: f64, qd_md: f64, tau_m: f64, qd: f64, tau: f64) -> f64 {
    qd_md * tau_m - qd * (tau - b * qd)
}

/// Right side of (3.14): ½(w_m² - w² + v² - v_m²).
pub fn channel_power_rhs(w_m: f64, w: f64, v: f64, v_m: f64) -> f64 {
    0.5 * (w_m * w_m - w * w + v * v - v_m * v_m)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn controller_tau_solves_3_5_with_3_7() {
        for &(b, qdm, vm, kme) in &[
            (0.3, 1.0, -0.4, 0.2),
            (0.5, -2.0, 3.0, -1.0),
            (2.0, 0.0, 0.7, 0.0),
        ] {
            let tau = controller_tau(b, qdm, vm, kme);
            let qd_md = controller_qd_md(b, tau, vm);
            // (3.5): τ_m = b (q̇_m - q̇_md) + K_m e_m
            assert!((tau - (b * (qdm - qd_md) + kme)).abs() < 1e-12);
        }
    }

    /// (3.14) holds pointwise for any values at the two ends once the
    /// transforms are applied; this is what passifies the channel.
    #[test]
    fn power_balance_3_14_pointwise() {
        let mut s = 7u64;
        let mut r = || {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1);
            (s >> 11) as f64 / (1u64 << 53) as f64 * 6.0 - 3.0
        };
        for _ in 0..1000 {
            let b = r().abs() + 0.05;
            let (qdm, vm, kme, w, qd) = (r(), r(), r(), r(), r());
            let tau_m = controller_tau(b, qdm, vm, kme);
            let w_m = controller_wave(b, tau_m, vm);
            let qd_md = controller_qd_md(b, tau_m, vm);
            let tau = plant_tau(b, w);
            let v = plant_return_wave(b, w, qd);
            let lhs = channel_power_lhs(b, qd_md, tau_m, qd, tau);
            let rhs = channel_power_rhs(w_m, w, v, vm);
            assert!(
                (lhs - rhs).abs() < 1e-9 * (1.0 + lhs.abs()),
                "{lhs} vs {rhs}"
            );
        }
    }
}
