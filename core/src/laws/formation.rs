//! Multi-agent MRRC (Chapter 4): one linear reference model (4.4)-(4.5)
//! coupled to N agents through N scattering blocks (4.6)-(4.14), each with
//! its own diagonal wave impedance b_i and gain K_m_i; the reference model
//! is driven by the sum of the coupling forces, u_m = -Σ τ_m_i (4.15).
//!
//! Each block is the Chapter 3 scattering transformation per coordinate
//! (`laws/scattering.rs`): the controller decodes v_i(t - T1_i) from the
//! wave its agent echoes with its state ((4.12) with (3.41)), computes
//! τ_m_i, w_m_i and q̇_md_i, and integrates q_m, q̇_m and every q_md_i.
//! Formation: with q_md_i(0) = q_i(0) - γ_i, Corollary 4.3.1 gives
//! q_i → q_d + γ_i.

use crate::laws::scattering as wave;
use nalgebra::DVector;
use serde::{Deserialize, Serialize};

/// One agent's scattering block.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentBlock {
    /// Diagonal of b_i (> 0).
    pub b: Vec<f64>,
    /// Diagonal of K_m_i (> 0).
    pub k_m: Vec<f64>,
    /// q_md_i(0).
    pub q_md0: Vec<f64>,
}

/// Parameters of the multi-agent MRRC.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FormationParams {
    /// Diagonal of A_m (< 0: symmetric Hurwitz).
    pub a_m: Vec<f64>,
    /// Diagonal of K_d (> 0).
    pub k_d: Vec<f64>,
    /// q_m(0).
    pub q_m0: Vec<f64>,
    pub agents: Vec<AgentBlock>,
}

/// What the controller knows of agent i: its state measured at t - T1_i
/// and the wave it was applying then.
#[derive(Debug, Clone, PartialEq)]
pub struct AgentMeasurement {
    pub q: DVector<f64>,
    pub qd: DVector<f64>,
    pub w: DVector<f64>,
}

/// One step's outputs per agent.
#[derive(Debug, Clone, PartialEq)]
pub struct FormationOutput {
    /// w_m_i(t), (4.7).
    pub w_m: Vec<DVector<f64>>,
    /// τ_m_i(t), (4.6).
    pub tau_m: Vec<DVector<f64>>,
}

/// The controller's state: q_m, q̇_m and every q_md_i.
#[derive(Debug, Clone)]
pub struct FormationMrrc {
    p: FormationParams,
    pub q_m: DVector<f64>,
    pub qd_m: DVector<f64>,
    pub q_md: Vec<DVector<f64>>,
    /// RK4 sub-steps per `step`.
    pub substeps: usize,
}

impl FormationMrrc {
    pub fn new(p: FormationParams) -> Self {
        let n = p.a_m.len();
        Self {
            q_m: DVector::from_vec(p.q_m0.clone()),
            qd_m: DVector::zeros(n),
            q_md: p
                .agents
                .iter()
                .map(|a| DVector::from_vec(a.q_md0.clone()))
                .collect(),
            substeps: 1,
            p,
        }
    }

    pub fn params(&self) -> &FormationParams {
        &self.p
    }

    pub fn dof(&self) -> usize {
        self.p.a_m.len()
    }

    /// v_m_i(t) = v_i(t - T1_i), (4.12)-(4.13), from the echoed wave;
    /// zero before the first measurement (empty line).
    pub fn returning_wave(&self, i: usize, m: Option<&AgentMeasurement>) -> DVector<f64> {
        let b = &self.p.agents[i].b;
        match m {
            Some(m) => DVector::from_fn(self.dof(), |j, _| {
                wave::plant_return_wave(b[j], m.w[j], m.qd[j])
            }),
            None => DVector::zeros(self.dof()),
        }
    }

    /// τ_m_i of (4.6) with (4.8) substituted (the closed form of
    /// `scattering::controller_tau`).
    fn tau_i(
        &self,
        i: usize,
        q_m: &DVector<f64>,
        qd_m: &DVector<f64>,
        q_md: &DVector<f64>,
        v_m: &DVector<f64>,
    ) -> DVector<f64> {
        let a = &self.p.agents[i];
        DVector::from_fn(self.dof(), |j, _| {
            wave::controller_tau(a.b[j], qd_m[j], v_m[j], a.k_m[j] * (q_m[j] - q_md[j]))
        })
    }

    /// One sample period: the outgoing waves at t, then the reference model
    /// and every q_md_i integrated over `dt` with q_d and v_m held.
    pub fn step(
        &mut self,
        q_d: &DVector<f64>,
        plants: &[Option<AgentMeasurement>],
        dt: f64,
    ) -> FormationOutput {
        let n_agents = self.p.agents.len();
        let v_m: Vec<DVector<f64>> = (0..n_agents)
            .map(|i| self.returning_wave(i, plants.get(i).and_then(Option::as_ref)))
            .collect();
        self.step_with_waves(q_d, &v_m, dt)
    }

    /// [`FormationMrrc::step`] with each agent's returning wave v_i given
    /// as the receiving end of its line delivers it (`laws::passivity`).
    pub fn step_with_waves(
        &mut self,
        q_d: &DVector<f64>,
        v_m: &[DVector<f64>],
        dt: f64,
    ) -> FormationOutput {
        let n_agents = self.p.agents.len();
        let tau_m: Vec<DVector<f64>> = (0..n_agents)
            .map(|i| self.tau_i(i, &self.q_m, &self.qd_m, &self.q_md[i], &v_m[i]))
            .collect();
        let w_m = (0..n_agents)
            .map(|i| {
                let b = &self.p.agents[i].b;
                DVector::from_fn(self.dof(), |j, _| {
                    wave::controller_wave(b[j], tau_m[i][j], v_m[i][j])
                })
            })
            .collect();
        self.integrate(q_d, v_m, dt);
        FormationOutput { w_m, tau_m }
    }

    /// d/dt of (q_m, q̇_m, q_md_1..N): (4.4)-(4.5) with u_m = -Σ τ_m_i
    /// (4.15), and (4.8) for each block.
    fn deriv(
        &self,
        x: &[DVector<f64>],
        q_d: &DVector<f64>,
        v_m: &[DVector<f64>],
    ) -> Vec<DVector<f64>> {
        let (q_m, qd_m) = (&x[0], &x[1]);
        let n = self.dof();
        let mut sum = DVector::zeros(n);
        let mut out = vec![qd_m.clone(), DVector::zeros(n)];
        for (i, a) in self.p.agents.iter().enumerate() {
            let tau = self.tau_i(i, q_m, qd_m, &x[2 + i], &v_m[i]);
            out.push(DVector::from_fn(n, |j, _| {
                wave::controller_qd_md(a.b[j], tau[j], v_m[i][j])
            }));
            sum += tau;
        }
        out[1] = DVector::from_fn(n, |j, _| {
            self.p.a_m[j] * qd_m[j] - sum[j] + self.p.k_d[j] * (q_d[j] - q_m[j])
        });
        out
    }

    fn integrate(&mut self, q_d: &DVector<f64>, v_m: &[DVector<f64>], dt: f64) {
        let h = dt / self.substeps.max(1) as f64;
        let mut x: Vec<DVector<f64>> = vec![self.q_m.clone(), self.qd_m.clone()];
        x.extend(self.q_md.iter().cloned());
        let add = |x: &[DVector<f64>], k: &[DVector<f64>], s: f64| -> Vec<DVector<f64>> {
            x.iter().zip(k).map(|(a, b)| a + b * s).collect()
        };
        for _ in 0..self.substeps.max(1) {
            let k1 = self.deriv(&x, q_d, v_m);
            let k2 = self.deriv(&add(&x, &k1, h / 2.0), q_d, v_m);
            let k3 = self.deriv(&add(&x, &k2, h / 2.0), q_d, v_m);
            let k4 = self.deriv(&add(&x, &k3, h), q_d, v_m);
            for j in 0..x.len() {
                x[j] += (&k1[j] + &k2[j] * 2.0 + &k3[j] * 2.0 + &k4[j]) * (h / 6.0);
            }
        }
        let mut it = x.into_iter();
        self.q_m = it.next().expect("q_m");
        self.qd_m = it.next().expect("qd_m");
        self.q_md = it.collect();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(n_agents: usize) -> FormationParams {
        FormationParams {
            a_m: vec![-10.0, -10.0],
            k_d: vec![20.0, 20.0],
            q_m0: vec![0.0, 0.0],
            agents: (0..n_agents)
                .map(|i| AgentBlock {
                    b: vec![5.0 - i as f64, 1.0],
                    k_m: vec![250.0, 25.0],
                    q_md0: vec![0.1 * i as f64, -0.2],
                })
                .collect(),
        }
    }

    /// With one agent, a scalar b and the compensator off, the multi-agent
    /// law is the Chapter 3 law: same waves, same reference model.
    #[test]
    fn one_agent_is_chapter_3() {
        use crate::laws::mrrc::{DelayedPlant, Mrrc, MrrcParams};
        let mut f = FormationMrrc::new(FormationParams {
            a_m: vec![-10.0, -7.0],
            k_d: vec![4.0, 3.0],
            q_m0: vec![0.2, -0.1],
            agents: vec![AgentBlock {
                b: vec![0.3, 0.3],
                k_m: vec![0.09, 0.5],
                q_md0: vec![0.2, -0.1],
            }],
        });
        let mut m = Mrrc::new(MrrcParams {
            a_m: vec![-10.0, -7.0],
            k_d: vec![4.0, 3.0],
            b: 0.3,
            k_m: vec![0.09, 0.5],
            compensator: None,
            q_m0: vec![0.2, -0.1],
        })
        .unwrap();
        let q_d = DVector::from_vec(vec![1.0, 2.0]);
        for k in 0..200 {
            let meas = (k > 20).then(|| AgentMeasurement {
                q: DVector::from_vec(vec![0.01 * k as f64, 0.3]),
                qd: DVector::from_vec(vec![0.5, -0.25]),
                w: DVector::from_vec(vec![0.1, (k as f64 * 0.1).sin()]),
            });
            let dp = meas.as_ref().map(|a| DelayedPlant {
                q: a.q.clone(),
                qd: a.qd.clone(),
                w: a.w.clone(),
            });
            let of = f.step(&q_d, &[meas], 0.005);
            let om = m.step(&q_d, dp.as_ref(), 0.005);
            assert!((&of.w_m[0] - &om.w_m).norm() < 1e-12, "step {k}");
            assert!((&f.q_m - &m.q_m).norm() < 1e-12);
            assert!((&f.q_md[0] - &m.q_md).norm() < 1e-12);
        }
    }

    /// Undelayed closed loop with point-mass agents (b_i < ρ_i): the
    /// reference model settles at q_d and each agent at q_d + γ_i when
    /// q_md_i(0) = q_i(0) - γ_i (Theorem 4.3.1, Corollary 4.3.1).
    #[test]
    fn formation_converges_without_delay() {
        let gamma = [[-0.5, 1.5], [0.5, -1.5]];
        let q0 = [[0.3, 0.1], [-0.4, 0.2]];
        let mut p = params(2);
        for (i, a) in p.agents.iter_mut().enumerate() {
            a.q_md0 = vec![q0[i][0] - gamma[i][0], q0[i][1] - gamma[i][1]];
        }
        let rho = 8.0; // point masses with damping 8 > max b
        let mut f = FormationMrrc::new(p);
        f.substeps = 2;
        let (mut q, mut qd): (Vec<DVector<f64>>, Vec<DVector<f64>>) = (
            q0.iter().map(|v| DVector::from_row_slice(v)).collect(),
            vec![DVector::zeros(2); 2],
        );
        let mut w = vec![DVector::zeros(2); 2];
        let q_d = DVector::from_vec(vec![5.0, 5.0]);
        let dt = 0.0005;
        for _ in 0..200_000 {
            let meas: Vec<Option<AgentMeasurement>> = (0..2)
                .map(|i| {
                    Some(AgentMeasurement {
                        q: q[i].clone(),
                        qd: qd[i].clone(),
                        w: w[i].clone(),
                    })
                })
                .collect();
            let o = f.step(&q_d, &meas, dt);
            w.clone_from_slice(&o.w_m);
            for i in 0..2 {
                let b = &f.params().agents[i].b;
                let tau = DVector::from_fn(2, |j, _| wave::plant_tau(b[j], w[i][j]));
                // unit mass, damping rho, explicit Euler at 1 kHz
                let acc = &tau - &qd[i] * rho;
                qd[i] += acc * dt;
                q[i] += &qd[i] * dt;
            }
        }
        assert!((&f.q_m - &q_d).norm() < 1e-3, "q_m = {}", f.q_m);
        for i in 0..2 {
            let target = &q_d + DVector::from_row_slice(&gamma[i]);
            assert!(
                (&q[i] - &target).norm() < 1e-2,
                "agent {i}: {} vs {target}",
                q[i]
            );
        }
    }
}
