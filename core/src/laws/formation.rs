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

use crate::dynamics::integrator::{rk4_weighted, stage_value};
use crate::laws::scattering as wave;
use nalgebra::DVector;
use serde::{Deserialize, Serialize};

/// How the coordinator samples the continuous blocks (4.6)-(4.14).
///
/// The text's blocks are continuous; lagnet's coordinator and vehicles run
/// at ticks and hold what they receive. Evaluating the equations at each
/// tick (`Held`) breaks the identity (4.21) by the quadrature error of the
/// held waves, O(h) while the waves change (the first returning wave is a
/// step), and nothing in (4.4)-(4.15) pulls the offset back: the vehicles
/// settle off the formation by millimetres to centimetres, halving with h.
///
/// `Exact` keeps the position each line carries exact at the samples. By
/// (4.8) q̇_md_i = (w_m_i - v_m_i)/√(2b_i), and at the vehicle √(2b_i) q̇_i =
/// w_i - v_i: both ends turn the difference of the two waves into motion.
/// So the coordinator sends, for its step [t_k, t_k + h), the mean of its
/// continuous w_m_i over the step, w̄ = v + √(2b) (q_md_i(t_k + h) -
/// q_md_i(t_k))/h (it integrates the step first, with v and q_d held: what
/// it does anyway), and each vehicle returns the mean of its velocity over
/// the period that ended with the wave it applied then
/// (`plant::ReturnVelocity::PeriodMean`, which the vehicles ask the
/// coordinator for). Held for one period at the other end, each sample then
/// moves that end by exactly what it moved the sender: the sampled sums
/// of (4.19) telescope, (4.21) holds at the samples, and Corollary 4.3.1's
/// q_i → q_d + γ_i holds for the sampled loop (with the rates of a graph
/// equal, or one a multiple of the other, and a constant delay; jitter
/// and losses reopen an error of their size).
///
/// Passivity is kept: the mean has no more energy than the continuous wave
/// it replaces over the step (½ w̄² h ≤ ½ ∫ w_m² dt, Jensen), and the
/// vehicle's period-mean return wave leaves the vehicle's dissipation the
/// same bound as in continuous time (`plant::ReturnVelocity`).
///
/// Where else the held samples could drift (measured in `sim`, 120 s):
/// Chapter 3's MRRC without its compensator ends off q_d by the initial
/// mismatch the text predicts (0.5, 0.785 rad) plus 1.3e-5 rad at 200 Hz,
/// 5e-7 at 1 kHz (second order: its gains are small, b = 0.3, K_m = b²),
/// and with the compensator the rate changes nothing; Chapter 6's
/// coordination exchanges positions, not waves, and its q_v ends within
/// 2e-9 m of the command. Neither needs this.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum Sampling {
    #[default]
    Exact,
    Held,
}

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
    /// How the outgoing waves are sampled ([`Sampling`]).
    pub sampling: Sampling,
    /// The spectral radius of the blocks' Jacobian ([`stiffness`]): a
    /// step of RK4 is stable while it times the step stays within
    /// [`RK4_REACH`].
    rho: f64,
    /// The state, slope and scratch buffers of `integrate`, kept from
    /// call to call (a tick allocates nothing).
    work: Work,
    /// Per agent i and coordinate j (at i·dof + j): b_ij and K_m,ij side
    /// by side, which every stage of every sub-step reads (at N = 1024
    /// the square roots and the walk through every agent's parameter
    /// vectors were most of it).
    blocks: Vec<[f64; 2]>,
    /// √(2 b_ij), likewise: once a tick, for √(2b)·v.
    roots: Vec<f64>,
}

/// [`FormationMrrc::integrate`]'s buffers.
#[derive(Debug, Clone, Default)]
struct Work {
    /// The state end to end: q_m, q̇_m, then each q_md_i.
    x: Vec<f64>,
    /// k1, k2, k3 of a sub-step (k4 is used as it is made).
    k: [Vec<f64>; 3],
    /// √(2 b_ij)·v_ij, held over the step (v_i the agent's returning wave).
    rv: Vec<f64>,
    /// A stage's q_m and q̇_m.
    head: Vec<f64>,
    /// Σ τ_m_i per coordinate.
    total: Vec<f64>,
}

/// One block coordinate's slope at a stage: q̇_md (4.8) and τ_m (4.6),
/// the arithmetic of `scattering::controller_tau_rooted` and
/// `controller_qd_md_rooted` with √(2b)·v given (`rv`; 1·rv is rv
/// exactly, so the numbers are those of √(2b) and v passed apart).
#[inline(always)]
fn block_slope(b: f64, k_m: f64, rv: f64, q_m: f64, qd_m: f64, q_md: f64) -> (f64, f64) {
    let tau = wave::controller_tau_rooted(b, 1.0, qd_m, rv, k_m * (q_m - q_md));
    (wave::controller_qd_md_rooted(b, 1.0, tau, rv), tau)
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
            // the text's form unless told (the node kind sets its spec's)
            sampling: Sampling::Held,
            rho: stiffness(&p),
            work: Work::default(),
            blocks: p
                .agents
                .iter()
                .flat_map(|a| (0..n).map(|j| [a.b[j], a.k_m[j]]))
                .collect(),
            roots: p
                .agents
                .iter()
                .flat_map(|a| a.b.iter().map(|&b| wave::root_2b(b)))
                .collect(),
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
        if self.sampling == Sampling::Exact {
            // the step first; then per block the mean of w_m over it,
            // from (4.8): ∫ w_m = v h + √(2b) Δq_md
            let before = self.q_md.clone();
            self.integrate(q_d, v_m, dt);
            let w_m = (0..n_agents)
                .map(|i| {
                    let b = &self.p.agents[i].b;
                    DVector::from_fn(self.dof(), |j, _| {
                        v_m[i][j] + (2.0 * b[j]).sqrt() * (self.q_md[i][j] - before[i][j]) / dt
                    })
                })
                .collect();
            return FormationOutput { w_m, tau_m };
        }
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

    /// A stage's slope, d/dt of (q_m, q̇_m, q_md_1..N): (4.4)-(4.5) with
    /// u_m = -Σ τ_m_i (4.15), and (4.8) for each block, into `out` (laid
    /// out as `x`). The stage is x itself (`AHEAD` false) or x + c·k,
    /// made element by element as it is read (`stage_value`, the
    /// arithmetic of a stage vector made first).
    #[allow(clippy::too_many_arguments)]
    fn slope<const AHEAD: bool>(
        &self,
        x: &[f64],
        c: f64,
        k: &[f64],
        q_d: &DVector<f64>,
        w: (&[f64], &mut [f64], &mut [f64]),
        out: &mut [f64],
    ) {
        let (rv, head, total) = w;
        let n = self.dof();
        let at = |x: f64, k: f64| if AHEAD { stage_value(x, c, k) } else { x };
        for i in 0..2 * n {
            head[i] = at(x[i], k[i]);
        }
        let (q_m, qd_m) = head.split_at(n);
        total.fill(0.0);
        let (o_head, o_blocks) = out.split_at_mut(2 * n);
        let parts = self
            .blocks
            .chunks_exact(n.max(1))
            .zip(x[2 * n..].chunks_exact(n.max(1)))
            .zip(k[2 * n..].chunks_exact(n.max(1)))
            .zip(rv.chunks_exact(n.max(1)))
            .zip(o_blocks.chunks_exact_mut(n.max(1)));
        for ((((blocks, x), k), rv), o) in parts {
            // (zipped, not indexed: no bounds checks in the sweep)
            let each = blocks.iter().zip(x).zip(k).zip(rv).zip(o.iter_mut());
            let heads = q_m.iter().zip(qd_m.iter()).zip(total.iter_mut());
            for (((((&[b, k_m], &x), &k), &rv), o), ((&q_m, &qd_m), total)) in each.zip(heads) {
                let (qd_md, tau) = block_slope(b, k_m, rv, q_m, qd_m, at(x, k));
                *o = qd_md;
                *total += tau;
            }
        }
        for j in 0..n {
            o_head[j] = qd_m[j];
            o_head[n + j] = self.head_slope(j, q_d, q_m[j], qd_m[j], total[j]);
        }
    }

    /// q̈_m, coordinate j: (4.4)-(4.5) with u_m = -Σ τ_m_i (4.15).
    #[inline(always)]
    fn head_slope(&self, j: usize, q_d: &DVector<f64>, q_m: f64, qd_m: f64, total: f64) -> f64 {
        self.p.a_m[j] * qd_m - total + self.p.k_d[j] * (q_d[j] - q_m)
    }

    /// The sub-step's last stage, x + c·k3: its slope k4 is used as each
    /// element is made, x += (k1 + 2k2 + 2k3 + k4)·c6 (`rk4_weighted`),
    /// a block's element once its own stage has been read, q_m and q̇_m
    /// once every block's τ is summed.
    fn last_slope(
        &self,
        x: &mut [f64],
        c: f64,
        k: [&[f64]; 3],
        c6: f64,
        q_d: &DVector<f64>,
        w: (&[f64], &mut [f64], &mut [f64]),
    ) {
        let (rv, head, total) = w;
        let n = self.dof();
        let [k1, k2, k3] = k;
        for i in 0..2 * n {
            head[i] = stage_value(x[i], c, k3[i]);
        }
        let (q_m, qd_m) = head.split_at(n);
        total.fill(0.0);
        let (x_head, x_blocks) = x.split_at_mut(2 * n);
        fn chunks(k: &[f64], n: usize) -> std::slice::ChunksExact<'_, f64> {
            k[2 * n..].chunks_exact(n.max(1))
        }
        let parts = self
            .blocks
            .chunks_exact(n.max(1))
            .zip(x_blocks.chunks_exact_mut(n.max(1)))
            .zip(chunks(k1, n).zip(chunks(k2, n)).zip(chunks(k3, n)))
            .zip(rv.chunks_exact(n.max(1)));
        for (((blocks, x), ((k1, k2), k3)), rv) in parts {
            let ks = k1.iter().zip(k2).zip(k3);
            let each = blocks.iter().zip(x.iter_mut()).zip(ks).zip(rv);
            let heads = q_m.iter().zip(qd_m.iter()).zip(total.iter_mut());
            for ((((&[b, k_m], x), ((&k1, &k2), &k3)), &rv), ((&q_m, &qd_m), total)) in
                each.zip(heads)
            {
                let q_md = stage_value(*x, c, k3);
                let (k4, tau) = block_slope(b, k_m, rv, q_m, qd_m, q_md);
                *total += tau;
                *x += c6 * rk4_weighted(k1, k2, k3, k4);
            }
        }
        for j in 0..n {
            let k4 = [qd_m[j], self.head_slope(j, q_d, q_m[j], qd_m[j], total[j])];
            for (p, k4) in [j, n + j].into_iter().zip(k4) {
                x_head[p] += c6 * rk4_weighted(k1[p], k2[p], k3[p], k4);
            }
        }
    }

    /// The RK4 sub-steps a step of `dt` takes: [`FormationMrrc::substeps`],
    /// or more where the blocks are too stiff for it ([`stiffness`]).
    pub fn substeps_for(&self, dt: f64) -> usize {
        let stable = (dt * self.rho / RK4_REACH).ceil();
        if !stable.is_finite() {
            return self.substeps.max(1);
        }
        self.substeps.max(1).max(stable.min(MAX_SUBSTEPS) as usize)
    }

    /// Classical RK4 over `dt` in `substeps_for(dt)` sub-steps, with q_d
    /// and the waves held. Each stage is made as its slope reads it and
    /// the last slope is added to the state as it is made, rather than
    /// written out as vectors and read back: at N = 1024 the sweeps over
    /// the 3 078 numbers of the state were most of the coordinator's
    /// first-level cache misses (cachegrind). Per element the arithmetic
    /// of plain RK4 (`x_plus_cz`, `rk4_sum`): the numbers are the same.
    fn integrate(&mut self, q_d: &DVector<f64>, v_m: &[DVector<f64>], dt: f64) {
        let substeps = self.substeps_for(dt);
        let h = dt / substeps as f64;
        let n = self.dof();
        let mut w = std::mem::take(&mut self.work);
        // (a wave of another length would shift every block after it)
        assert!(
            v_m.len() == self.q_md.len() && v_m.iter().all(|v| v.len() == n),
            "one wave of {n} per agent"
        );
        w.rv.clear();
        for (v, roots) in v_m.iter().zip(self.roots.chunks_exact(n.max(1))) {
            w.rv.extend(roots.iter().zip(v.iter()).map(|(r, v)| r * v));
        }
        let len = (2 + self.q_md.len()) * n;
        w.x.clear();
        w.x.extend_from_slice(self.q_m.as_slice());
        w.x.extend_from_slice(self.qd_m.as_slice());
        for q_md in &self.q_md {
            w.x.extend_from_slice(q_md.as_slice());
        }
        for k in &mut w.k {
            k.resize(len, 0.0);
        }
        w.head.resize(2 * n, 0.0);
        w.total.resize(n, 0.0);
        let Work {
            x,
            k: [k1, k2, k3],
            rv,
            head,
            total,
        } = &mut w;
        for _ in 0..substeps.max(1) {
            self.slope::<false>(x, 0.0, x, q_d, (rv, head, total), k1);
            self.slope::<true>(x, h / 2.0, k1, q_d, (rv, head, total), k2);
            self.slope::<true>(x, h / 2.0, k2, q_d, (rv, head, total), k3);
            self.last_slope(x, h, [k1, k2, k3], h / 6.0, q_d, (rv, head, total));
        }
        self.q_m.as_mut_slice().copy_from_slice(&x[..n]);
        self.qd_m.as_mut_slice().copy_from_slice(&x[n..2 * n]);
        for (q_md, xi) in self.q_md.iter_mut().zip(x[2 * n..].chunks_exact(n.max(1))) {
            q_md.as_mut_slice().copy_from_slice(xi);
        }
        self.work = w;
    }
}

/// How far along the negative real axis (|λ h|) classical RK4 stays
/// stable is 2.785; its region reaches ±2.83 on the imaginary axis and
/// less in between. 2.0 keeps every eigenvalue of the blocks well inside.
pub const RK4_REACH: f64 = 2.0;

/// The most sub-steps a step is given for stiffness (a block this stiff
/// wants a faster loop, not a slower simulation).
const MAX_SUBSTEPS: f64 = 64.0;

/// The spectral radius of the Jacobian of (4.4)-(4.8) with u_m = -Σ τ_m_i
/// (4.15), per coordinate (the blocks are diagonal: each coordinate is a
/// linear system of its own), the largest over the coordinates. With
/// x = (q_m, q̇_m, q_md_1..N) and τ_m_i = ½(b_i q̇_m + k_i (q_m - q_md_i))
/// plus terms of the waves (held over a step):
///
/// ```text
/// q̈_m = -(½Σk_i + K_d) q_m + (A_m - ½Σb_i) q̇_m + ½ Σ k_i q_md_i,
/// q̇_md_i = k_i/(2b_i) (q_m - q_md_i) + ½ q̇_m.
/// ```
///
/// The reference model carries the damping of every block, ½Σb_i: with
/// N agents it grows like N, and at 200 Hz one RK4 step per tick stops
/// being stable near N = 200 for the scale graph's gains (b = 5: -½Σb_i h
/// = -3.2 at N = 256), where the run diverged (1e149 m at 4 s). Power
/// iteration on the arrow-shaped Jacobian (O(N) per product), the growth
/// of the last products; 1.25x of it, as the estimate may approach ρ from
/// below.
pub fn stiffness(p: &FormationParams) -> f64 {
    let dof = p.a_m.len();
    let n = p.agents.len();
    let mut rho: f64 = 0.0;
    for j in 0..dof {
        let k: Vec<f64> = p.agents.iter().map(|a| a.k_m[j]).collect();
        let b: Vec<f64> = p.agents.iter().map(|a| a.b[j]).collect();
        let (sk, sb): (f64, f64) = (k.iter().sum(), b.iter().sum());
        let jx = |x: &[f64], out: &mut [f64]| {
            out[0] = x[1];
            let coupling: f64 = (0..n).map(|i| 0.5 * k[i] * x[2 + i]).sum();
            out[1] = -(0.5 * sk + p.k_d[j]) * x[0] + (p.a_m[j] - 0.5 * sb) * x[1] + coupling;
            for i in 0..n {
                let c = k[i] / (2.0 * b[i]);
                out[2 + i] = c * (x[0] - x[2 + i]) + 0.5 * x[1];
            }
        };
        // a start with a part along every eigenvector, deterministically
        let mut x: Vec<f64> = (0..n + 2).map(|i| 1.0 + 0.37 * (i as f64).sin()).collect();
        let mut y = vec![0.0; n + 2];
        let norm = |v: &[f64]| v.iter().map(|a| a * a).sum::<f64>().sqrt();
        let (mut log_growth, mut counted) = (0.0, 0);
        for it in 0..300 {
            jx(&x, &mut y);
            let g = norm(&y) / norm(&x);
            if !g.is_finite() || g == 0.0 {
                break;
            }
            if it >= 200 {
                log_growth += g.ln();
                counted += 1;
            }
            let s = norm(&y);
            x.iter_mut().zip(&y).for_each(|(a, b)| *a = b / s);
        }
        if counted > 0 {
            rho = rho.max((log_growth / counted as f64).exp());
        }
    }
    1.25 * rho
}

/// One agent's recorded signals for the identity of Corollary 4.3.1's
/// proof: the coordinator's samples (q_m, q_md_i at times `t_c`) and the
/// agent's own (its true q_i at times `t_p`), both in increasing time.
pub struct IdentityRecord<'a> {
    pub t_c: &'a [f64],
    pub q_m: &'a [Vec<f64>],
    pub qd_m: &'a [Vec<f64>],
    pub q_md: &'a [Vec<f64>],
    pub t_p: &'a [f64],
    pub q: &'a [Vec<f64>],
    pub qd: &'a [Vec<f64>],
}

/// How far a run is from the identity: the largest ‖residual‖ over the
/// samples checked, when it happened, and the largest |residual| per
/// coordinate; and the tolerance a sampled loop is held to (see
/// [`identity_4_21`]).
#[derive(Debug, Clone, PartialEq)]
pub struct IdentityViolation {
    pub max: f64,
    pub at: f64,
    pub per_coordinate: Vec<f64>,
    pub checked: usize,
    pub tolerance: f64,
    /// The lateness of applied samples the tolerance allows for.
    pub late: f64,
}

/// The residual of the integrated (4.19), the identity (4.21)-(4.22) that
/// the proof of Corollary 4.3.1 rests on, along a recorded run:
///
///   r_i(t) = q_md_i(t) - q_md_i(0) - (q_i(t - T1_i) - q_i(0))
///            - ½ (q_m(t) - q_m(t - T_i)) - (K_m_i / 2b_i) ∫_{t-T_i}^t e_m_i,
///
/// per coordinate, with T_i = T1_i + T2_i and e_m_i = q_m - q_md_i.
///
/// Derivation (the print has two slips, corrected here): (4.6)-(4.8)
/// give w_m_i = (b_i q̇_m + K_m_i e_m_i)/√(2b_i); with (4.11)-(4.14),
/// √(2b_i) v_m_i(t) = b_i q̇_m(t-T_i) + K_m_i e_m_i(t-T_i) - 2b_i q̇_i(t-T1_i),
/// so 2b_i q̇_md_i = b_i q̇_m + K_m_i e_m_i + 2b_i q̇_i(t-T1_i) - ... (the
/// printed (4.19) has 2q̇_i without b_i). Integrating from 0 to t ≥ T_i
/// with the lines empty before their first sample (w = 0 and the agent at
/// rest for t < 0, as lagnet starts them) gives the expression above; the
/// printed (4.21) has q_i(t) where the delayed q_i(t - T1_i) belongs (the
/// two agree at rest, which is all (4.26) uses).
///
/// It holds exactly for the continuous-time loop, whatever the agent's
/// dynamics (only its velocity and position enter). A sampled coordinator
/// that holds each returning wave for a period, and an agent that holds
/// each command, satisfy it to O(h): the residual is the quadrature error
/// of the held samples, made mostly where the waves change fastest (the
/// first returning wave at t = T_i carries K_m_i e_m_i(0), a step), and
/// it halves when the rates double. The residual at the end of a run is
/// the formation's own offset, since every other term of (4.22) vanishes
/// at rest.
///
/// The tolerance: a sampled wave reaches the other end up to one agent
/// period h_p plus one coordinator period h_c after the continuous loop
/// would feel it (each side acts at its next tick), so each of the two
/// transmitted terms, ½ q̇_m + (K_m_i/2b_i) e_m_i going out and q̇_i coming
/// back, is integrated over a window off by up to h_p + h_c:
/// tolerance = (h_p + h_c) (sup ‖½ q̇_m + (K_m_i/2b_i) e_m_i‖ + sup ‖q̇_i‖),
/// with h the largest spacing of each record's samples. The first term is
/// at its largest at t = 0, K_m_i e_m_i(0)/2b_i: the step the first wave
/// carries, which is where the residual is made.
///
/// `late`: how much later than that either end applied a sample of the
/// agent's two lines, at most (simulation seconds; the runtime measures
/// it per input, `sim` has none). A process run can apply a message a
/// tick or more late, when the channel's process was descheduled past
/// its sending lead; the window is then off by up to h_p + h_c + late,
/// and the tolerance widens by that much. The residual it allows is the
/// run's timing, not the law: the law's own share is (h_p + h_c).
///
/// q_i(t - T1_i) is the agent's last sample at or before t - T1_i (what
/// an exact delay delivers to the coordinator); q_m(t - T_i) and the
/// integral are interpolated linearly in the coordinator's samples
/// (trapezoids). Checked at every coordinator sample with t - T_i inside
/// the record. `None`: nothing to check (a run shorter than T_i).
pub fn identity_4_21(
    r: &IdentityRecord,
    blk: &AgentBlock,
    t1: f64,
    t_round: f64,
    late: f64,
) -> Option<IdentityViolation> {
    let n = blk.b.len();
    let (Some(&tc0), Some(q0)) = (r.t_c.first(), r.q.first()) else {
        return None;
    };
    let len = r.t_c.len().min(r.q_m.len()).min(r.q_md.len());
    // ∫ e_m from the first coordinator sample, by trapezoids
    let e_m = |i: usize, j: usize| r.q_m[i][j] - r.q_md[i][j];
    let mut cum = vec![vec![0.0; n]; len];
    for k in 1..len {
        let dt = r.t_c[k] - r.t_c[k - 1];
        cum[k] = (0..n)
            .map(|j| cum[k - 1][j] + 0.5 * (e_m(k, j) + e_m(k - 1, j)) * dt)
            .collect();
    }
    let spacing = |t: &[f64]| t.windows(2).map(|w| w[1] - w[0]).fold(0.0f64, f64::max);
    let sup = |f: &dyn Fn(usize) -> f64, len: usize| (0..len).map(f).fold(0.0f64, f64::max);
    let out_term = sup(
        &|k| {
            (0..n)
                .map(|j| {
                    let x = 0.5 * r.qd_m[k][j] + blk.k_m[j] / (2.0 * blk.b[j]) * e_m(k, j);
                    x * x
                })
                .sum::<f64>()
                .sqrt()
        },
        len.min(r.qd_m.len()),
    );
    let back_term = sup(
        &|k| r.qd[k].iter().map(|x| x * x).sum::<f64>().sqrt(),
        r.qd.len(),
    );
    let mut worst = IdentityViolation {
        max: 0.0,
        at: f64::NAN,
        per_coordinate: vec![0.0; n],
        checked: 0,
        tolerance: (spacing(&r.t_c[..len]) + spacing(r.t_p) + late) * (out_term + back_term),
        late,
    };
    let n_p = r.t_p.len().min(r.q.len());
    // cursors that only move forward (the times asked increase): `c` the
    // coordinator's sample at or before t - T_i, `p` the agent's at or
    // before t - T1_i. Sample instants are stamps: one at exactly t - T1
    // counts (eps).
    let (mut c, mut p) = (0usize, 0usize);
    let eps = 1e-9;
    for k in 0..len {
        let t = r.t_c[k];
        let past = t - t_round;
        if past < tc0 - eps {
            continue;
        }
        while p + 1 < n_p && r.t_p[p + 1] <= t - t1 + eps {
            p += 1;
        }
        if r.t_p[p] > t - t1 + eps {
            continue; // no sample of the agent old enough yet
        }
        while c + 1 < len && r.t_c[c + 1] <= past {
            c += 1;
        }
        let c1 = (c + 1).min(k);
        let s = if r.t_c[c1] > r.t_c[c] {
            ((past - r.t_c[c]) / (r.t_c[c1] - r.t_c[c])).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let mut sq = 0.0f64;
        for j in 0..n {
            let q_m_past = r.q_m[c][j] * (1.0 - s) + r.q_m[c1][j] * s;
            let cum_past = cum[c][j] * (1.0 - s) + cum[c1][j] * s;
            let res = (r.q_md[k][j] - blk.q_md0[j])
                - (r.q[p][j] - q0[j])
                - 0.5 * (r.q_m[k][j] - q_m_past)
                - blk.k_m[j] / (2.0 * blk.b[j]) * (cum[k][j] - cum_past);
            worst.per_coordinate[j] = worst.per_coordinate[j].max(res.abs());
            sq += res * res;
        }
        worst.checked += 1;
        if sq.is_nan() {
            // a NaN in the record is a violation, not a maximum to skip
            worst.max = f64::NAN;
            worst.at = t;
            break;
        }
        if worst.at.is_nan() || sq.sqrt() > worst.max {
            worst.max = sq.sqrt();
            worst.at = t;
        }
    }
    (worst.checked > 0).then_some(worst)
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

    /// q_m, q̇_m and every q_md_i, end to end.
    fn state_of(f: &FormationMrrc) -> Vec<f64> {
        f.q_m
            .iter()
            .chain(f.qd_m.iter())
            .chain(f.q_md.iter().flat_map(|q| q.iter()))
            .copied()
            .collect()
    }

    /// The reference model stepped by plain RK4 (`Rk4Parts`: stage
    /// vectors made, then read) with the derivative of (4.4)-(4.8)
    /// written out term by term from the parameters: what `integrate`,
    /// which makes its stages as it reads them, must give bit for bit.
    fn plain_rk4(f: &FormationMrrc, q_d: &DVector<f64>, v: &[DVector<f64>], dt: f64) -> Vec<f64> {
        let (n, p) = (f.dof(), f.params());
        let substeps = f.substeps_for(dt);
        let mut w = crate::dynamics::integrator::Rk4Parts::default();
        let x = w.state(2 + p.agents.len(), n);
        x.copy_from_slice(&state_of(f));
        let v: Vec<f64> = v.iter().flat_map(|v| v.iter().copied()).collect();
        w.step(dt / substeps as f64, substeps, |x, out| {
            let (q_m, rest) = x.split_at(n);
            let (qd_m, q_md) = rest.split_at(n);
            let mut total = vec![0.0; n];
            for (i, a) in p.agents.iter().enumerate() {
                for j in 0..n {
                    let (b, at) = (a.b[j], i * n + j);
                    let root = wave::root_2b(b);
                    let km_e = a.k_m[j] * (q_m[j] - q_md[at]);
                    let tau = wave::controller_tau_rooted(b, root, qd_m[j], v[at], km_e);
                    out[2 * n + at] = wave::controller_qd_md_rooted(b, root, tau, v[at]);
                    total[j] += tau;
                }
            }
            for j in 0..n {
                out[j] = qd_m[j];
                out[n + j] = p.a_m[j] * qd_m[j] - total[j] + p.k_d[j] * (q_d[j] - q_m[j]);
            }
        })
        .to_vec()
    }

    /// The fused integrator gives plain RK4's numbers, bit for bit: three
    /// agents of unequal blocks, two coordinates, changing waves, one and
    /// several sub-steps, both samplings; and the scale graph's stiff
    /// blocks (N = 256, where the sub-steps come from the stiffness).
    #[test]
    fn the_fused_rk4_is_plain_rk4_bit_for_bit() {
        let cases = [
            (params(3), 1usize, Sampling::Held),
            (params(3), 3, Sampling::Exact),
        ];
        let stiff = (scale(256), 1usize, Sampling::Exact);
        for (p, substeps, sampling) in cases.into_iter().chain([stiff]) {
            let mut f = FormationMrrc::new(p);
            f.substeps = substeps;
            f.sampling = sampling;
            let (na, n) = (f.params().agents.len(), f.dof());
            let q_d = DVector::from_fn(n, |j, _| 1.0 - 0.5 * j as f64);
            for step in 0..120 {
                let v: Vec<DVector<f64>> = (0..na)
                    .map(|i| DVector::from_fn(n, |j, _| ((step * 7 + i * 3 + j) as f64).sin()))
                    .collect();
                let want = plain_rk4(&f, &q_d, &v, 0.005);
                f.step_with_waves(&q_d, &v, 0.005);
                let got = state_of(&f);
                let same = got
                    .iter()
                    .zip(&want)
                    .all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(same, "N = {na}, step {step}: {got:?} vs {want:?}");
            }
        }
    }

    /// The scale graph's blocks (b = 5, K_m = 250, A_m = -10, K_d = 5N)
    /// for N agents, one coordinate.
    fn scale(n: usize) -> FormationParams {
        FormationParams {
            a_m: vec![-10.0],
            k_d: vec![5.0 * n as f64],
            q_m0: vec![0.0],
            agents: (0..n)
                .map(|i| AgentBlock {
                    b: vec![5.0],
                    k_m: vec![250.0],
                    q_md0: vec![(i as f64 * 0.7).sin()],
                })
                .collect(),
        }
    }

    /// The Jacobian's spectral radius against a dense eigen-solve, and one
    /// RK4 step per tick where it is stable: the section 4.4 gains at
    /// 200 Hz need no more, N = 256 of the scale graph does.
    #[test]
    fn stiff_blocks_get_the_substeps_rk4_needs() {
        for n in [1usize, 4, 32] {
            let p = scale(n);
            // the dense Jacobian of `stiffness`'s doc, per coordinate
            let m = n + 2;
            let mut jac = nalgebra::DMatrix::<f64>::zeros(m, m);
            let (sk, sb) = (250.0 * n as f64, 5.0 * n as f64);
            jac[(0, 1)] = 1.0;
            jac[(1, 0)] = -(0.5 * sk + p.k_d[0]);
            jac[(1, 1)] = p.a_m[0] - 0.5 * sb;
            for i in 0..n {
                jac[(1, 2 + i)] = 125.0;
                jac[(2 + i, 0)] = 25.0;
                jac[(2 + i, 1)] = 0.5;
                jac[(2 + i, 2 + i)] = -25.0;
            }
            let rho = nalgebra::linalg::Schur::try_new(jac, 1e-12, 100_000)
                .expect("the Schur form converges")
                .complex_eigenvalues()
                .iter()
                .map(|z| z.norm())
                .fold(0.0, f64::max);
            let est = stiffness(&p) / 1.25;
            assert!((est - rho).abs() < 0.02 * rho, "N = {n}: {est} vs {rho}");
        }
        let f = |n| FormationMrrc::new(scale(n)).substeps_for(0.005);
        assert_eq!(f(4), 1);
        assert_eq!(f(64), 1);
        assert!(f(256) >= 2, "{}", f(256));
        // the substeps keep the blocks bounded; one step per tick diverges
        for (auto, bounded) in [(true, true), (false, false)] {
            let mut m = FormationMrrc::new(scale(256));
            m.sampling = Sampling::Exact;
            if !auto {
                m.rho = 0.0;
            }
            let q_d = DVector::from_vec(vec![1.0]);
            let v = vec![DVector::zeros(1); 256];
            for _ in 0..800 {
                m.step_with_waves(&q_d, &v, 0.005);
            }
            let q = m.q_m[0];
            assert_eq!(
                q.is_finite() && q.abs() < 10.0,
                bounded,
                "auto {auto}: q_m = {q}"
            );
        }
    }

    /// `Sampling::Exact`: each block's outgoing sample is the mean of its
    /// continuous w_m over the step, so by (4.8) the step moved q_md_i by
    /// exactly (w̄ - v) h / √(2b), whatever v and q_d were; `Held` sends the
    /// value at the start of the step, off by the quadrature error.
    #[test]
    fn exact_sampling_sends_the_mean_wave_of_the_step() {
        let v = [
            DVector::from_vec(vec![0.7, -0.2]),
            DVector::from_vec(vec![-1.1, 0.4]),
        ];
        let q_d = DVector::from_vec(vec![1.0, -0.5]);
        let h = 0.005;
        for (sampling, exact) in [(Sampling::Exact, true), (Sampling::Held, false)] {
            let mut f = FormationMrrc::new(params(2));
            f.substeps = 2;
            f.sampling = sampling;
            let mut worst = 0.0f64;
            for _ in 0..200 {
                let before = f.q_md.clone();
                let o = f.step_with_waves(&q_d, &v, h);
                for i in 0..2 {
                    let b = &f.params().agents[i].b;
                    for j in 0..2 {
                        let moved = (f.q_md[i][j] - before[i][j]) * (2.0 * b[j]).sqrt();
                        let carried = (o.w_m[i][j] - v[i][j]) * h;
                        worst = worst.max((moved - carried).abs());
                    }
                }
            }
            if exact {
                assert!(worst < 1e-13, "{worst}");
            } else {
                assert!(worst > 1e-6, "held: {worst}");
            }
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

    /// A sampled loop with exact delays (one point-mass agent, both ends
    /// at 200 Hz, T1 = 0.3 s, T2 = 0.2 s) holds (4.21) within the sampled
    /// tolerance. The same loop whose coordinator applies the agent's
    /// samples 20 ticks late for 100 ms (holding the last one it had, as a
    /// process run does while the channel's process is descheduled) breaks
    /// that tolerance, and stays within the one the lateness widens.
    #[test]
    fn identity_4_21_tolerance_widens_by_the_lateness_of_applied_samples() {
        let (h, d1, d2) = (0.005, 60usize, 40usize);
        let (t1, t_round) = (d1 as f64 * h, (d1 + d2) as f64 * h);
        let run = |stall: Option<(usize, usize)>, late: f64| -> IdentityViolation {
            let mut p = params(1);
            p.agents[0].q_md0 = vec![0.3 - 0.5, 0.1 + 0.5];
            let blk = p.agents[0].clone();
            let mut f = FormationMrrc::new(p);
            let q_d = DVector::from_vec(vec![1.0, 2.0]);
            let (mut q, mut qd) = (DVector::from_vec(vec![0.3, 0.1]), DVector::zeros(2));
            let mut sent: Vec<AgentMeasurement> = Vec::new();
            let mut waves: Vec<DVector<f64>> = Vec::new();
            let (mut t_c, mut q_m, mut qd_m, mut q_md) = (vec![], vec![], vec![], vec![]);
            let (mut t_p, mut qs, mut qds) = (vec![], vec![], vec![]);
            for k in 0..2000usize {
                let t = k as f64 * h;
                // the agent: the command T2 old, its state sent at t
                let w = if k >= d2 {
                    waves[k - d2].clone()
                } else {
                    DVector::zeros(2)
                };
                sent.push(AgentMeasurement {
                    q: q.clone(),
                    qd: qd.clone(),
                    w: w.clone(),
                });
                t_p.push(t);
                qs.push(q.as_slice().to_vec());
                qds.push(qd.as_slice().to_vec());
                let tau = DVector::from_fn(2, |j, _| wave::plant_tau(blk.b[j], w[j]));
                for _ in 0..5 {
                    let acc = &tau - &qd * 8.0;
                    qd += acc * (h / 5.0);
                    q += &qd * (h / 5.0);
                }
                // the coordinator: the state T1 old, or held through a stall
                let j = match stall {
                    Some((s, m)) if (s..s + m).contains(&k) => s.checked_sub(1 + d1),
                    _ => k.checked_sub(d1),
                };
                t_c.push(t);
                q_m.push(f.q_m.as_slice().to_vec());
                qd_m.push(f.qd_m.as_slice().to_vec());
                q_md.push(f.q_md[0].as_slice().to_vec());
                let o = f.step(&q_d, &[j.map(|j| sent[j].clone())], h);
                waves.push(o.w_m[0].clone());
            }
            let rec = IdentityRecord {
                t_c: &t_c,
                q_m: &q_m,
                qd_m: &qd_m,
                q_md: &q_md,
                t_p: &t_p,
                q: &qs,
                qd: &qds,
            };
            identity_4_21(&rec, &blk, t1, t_round, late).unwrap()
        };
        let on_time = run(None, 0.0);
        eprintln!("{on_time:?}");
        assert!(on_time.max <= on_time.tolerance, "{on_time:?}");
        // the stall while the first returning wave (the step) arrives
        let (s, m) = (d1 + d2, 20);
        let stalled = run(Some((s, m)), 0.0);
        eprintln!("{stalled:?}");
        assert!(stalled.max > on_time.tolerance, "{stalled:?}");
        let allowed = run(Some((s, m)), m as f64 * h);
        eprintln!("{allowed:?}");
        assert_eq!(allowed.max, stalled.max);
        assert!(allowed.max <= allowed.tolerance, "{allowed:?}");
    }

    /// Signals built to satisfy (4.21) exactly (e_m_i and q_i chosen, q_m
    /// then solved from the identity on [T, ∞), q_md_i = q_m - e_m_i): the
    /// check finds nothing but the trapezoids' O(h²); an agent record that
    /// drifts by δ is found as δ; a NaN is a violation.
    #[test]
    fn identity_4_21_finds_what_breaks_it_and_nothing_else() {
        let blk = AgentBlock {
            b: vec![5.0, 2.0],
            k_m: vec![250.0, 4.0],
            q_md0: vec![0.4, -0.3],
        };
        let (t1, t_round, h) = (0.3, 0.5, 1e-3);
        let steps = 4000;
        let lag = (t_round / h) as usize;
        let e = |t: f64, j: usize| 0.2 * (2.0 * t + j as f64).cos();
        let e_int = |a: f64, b: f64, j: usize| {
            0.1 * ((2.0 * b + j as f64).sin() - (2.0 * a + j as f64).sin())
        };
        let q_i = |t: f64, j: usize| 0.1 * t * t.max(0.0) + 0.3 * j as f64;
        let t: Vec<f64> = (0..steps).map(|k| k as f64 * h).collect();
        let mut q_m: Vec<Vec<f64>> = Vec::with_capacity(steps);
        for (k, &tk) in t.iter().enumerate() {
            let row = (0..2)
                .map(|j| {
                    if k < lag {
                        blk.q_md0[j] + e(tk, j) + 0.05 * tk
                    } else {
                        let kb = blk.k_m[j] / (2.0 * blk.b[j]);
                        let r = e(tk, j) + blk.q_md0[j] + q_i(tk - t1, j) - q_i(0.0, j)
                            + kb * e_int(tk - t_round, tk, j);
                        2.0 * r - q_m[k - lag][j]
                    }
                })
                .collect();
            q_m.push(row);
        }
        let q_md: Vec<Vec<f64>> = (0..steps)
            .map(|k| (0..2).map(|j| q_m[k][j] - e(t[k], j)).collect())
            .collect();
        let q: Vec<Vec<f64>> = t
            .iter()
            .map(|&t| (0..2).map(|j| q_i(t, j)).collect())
            .collect();
        let zeros = vec![vec![0.0; 2]; steps];
        let check = |q: &[Vec<f64>], q_md: &[Vec<f64>]| {
            identity_4_21(
                &IdentityRecord {
                    t_c: &t,
                    q_m: &q_m,
                    qd_m: &zeros,
                    q_md,
                    t_p: &t,
                    q,
                    qd: &zeros,
                },
                &blk,
                t1,
                t_round,
                0.0,
            )
            .unwrap()
        };
        let v = check(&q, &q_md);
        assert_eq!(v.checked, steps - lag);
        assert!(v.max < 1e-5, "{v:?}");
        // the agent's record drifts by δ from t = 2 s on: seen from t = 2 + T1
        let delta = 0.01;
        let drifted: Vec<Vec<f64>> = t
            .iter()
            .zip(&q)
            .map(|(&t, q)| {
                q.iter()
                    .map(|x| x + if t >= 2.0 { delta } else { 0.0 })
                    .collect()
            })
            .collect();
        let v = check(&drifted, &q_md);
        assert!((v.max - delta * 2f64.sqrt()).abs() < 1e-5, "{v:?}");
        assert!(
            v.at >= 2.0 + t1 - 1e-9 && v.at < 2.0 + t1 + 2.0 * h,
            "{v:?}"
        );
        assert!(v.per_coordinate.iter().all(|x| (x - delta).abs() < 1e-5));
        // the same record read with the wrong delay is far off
        let wrong = identity_4_21(
            &IdentityRecord {
                t_c: &t,
                q_m: &q_m,
                qd_m: &zeros,
                q_md: &q_md,
                t_p: &t,
                q: &q,
                qd: &zeros,
            },
            &blk,
            t1 + 0.05,
            t_round + 0.05,
            0.0,
        )
        .unwrap();
        assert!(wrong.max > 100.0 * 1e-5, "{wrong:?}");
        let mut bad = q_md.clone();
        bad[steps / 2][1] = f64::NAN;
        assert!(check(&q, &bad).max.is_nan());
        // a run shorter than the round trip checks nothing
        let short = identity_4_21(
            &IdentityRecord {
                t_c: &t[..lag],
                q_m: &q_m[..lag],
                qd_m: &zeros[..lag],
                q_md: &q_md[..lag],
                t_p: &t[..lag],
                q: &q[..lag],
                qd: &zeros[..lag],
            },
            &blk,
            t1,
            t_round,
            0.0,
        );
        assert!(short.is_none());
    }
}
