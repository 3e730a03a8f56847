//! Bounded collision avoidance under sensing uncertainty, Chapters 7 and 8.
//! Pure functions of positions and velocities (slices of length n = 2 or
//! 3); `q_hat` is where agent i senses agent j, q_j + d_ij with
//! ‖d_ij‖ <= Δ_i. Nothing here reads a clock or a topic.
//!
//! Chapter 7: the control input (7.4) with the avoidance input (7.6) (two
//! agents) or its N-agent sum with saturation (Section 7.4.2), the bounded
//! objective (7.20) and the velocity damping k_i = μ̄_i/η_i (Lemma 7.2.1).
//! Chapter 8: the input (8.2) = (8.3) + (8.4), the avoidance function (8.8)
//! and its gradient (8.9), the objective function (8.16) and its gradient
//! (8.17).

fn norm(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

fn diff(a: &[f64], b: &[f64]) -> Vec<f64> {
    a.iter().zip(b).map(|(x, y)| x - y).collect()
}

/// `v` scaled down to norm `max` if it is longer.
pub fn saturate(v: &[f64], max: f64) -> Vec<f64> {
    let n = norm(v);
    if n > max && n > 0.0 {
        v.iter().map(|x| x * max / n).collect()
    } else {
        v.to_vec()
    }
}

/// The radii of one agent's avoidance function of Chapter 7: the avoidance
/// radius r, the detection radius R_i, h_i = r̄_i + Δ_i (where the input
/// saturates), and μ̄_i = μ_i / 2, the bound of the avoidance input.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Avoidance7 {
    pub r: f64,
    pub big_r: f64,
    pub h: f64,
    pub mu_bar: f64,
}

impl Avoidance7 {
    /// Γ_i below (7.5): makes V^a continuous at ‖q_ij‖ = h_i and the input
    /// of (7.6) continuous there (its norm is μ̄_i on both sides).
    pub fn gamma(&self) -> f64 {
        let (r2, rr2, h2) = (self.r * self.r, self.big_r * self.big_r, self.h * self.h);
        self.mu_bar * (h2 - r2).powi(3) / (4.0 * self.h * (rr2 - h2) * (rr2 - r2))
    }
    /// K_i^a = 4 Γ_i (R_i² - r²), (7.6).
    pub fn k_a(&self) -> f64 {
        4.0 * self.gamma() * (self.big_r * self.big_r - self.r * self.r)
    }
    /// c_i below (7.5).
    pub fn c(&self) -> f64 {
        let (r2, rr2, h2) = (self.r * self.r, self.big_r * self.big_r, self.h * self.h);
        self.gamma() * (h2 - rr2).powi(2) / (h2 - r2).powi(2) + self.mu_bar * self.h
    }
    /// The avoidance function V_ij^a (7.5) at distance `d`.
    pub fn value(&self, d: f64) -> f64 {
        if d >= self.h {
            let s = ((d * d - self.big_r * self.big_r) / (d * d - self.r * self.r)).min(0.0);
            self.gamma() * s * s
        } else {
            -self.mu_bar * d + self.c()
        }
    }
    /// (7.6): u_i^a = -∂V^a/∂q_i at the sensed relative position
    /// q_i - q̂_j. Zero at zero distance (where (7.6) is not defined: no
    /// direction to flee in; the text excludes it).
    pub fn pair(&self, q_i: &[f64], q_hat_j: &[f64]) -> Vec<f64> {
        let e = diff(q_i, q_hat_j);
        let d = norm(&e);
        if d >= self.big_r || d == 0.0 {
            vec![0.0; e.len()]
        } else if d >= self.h {
            let (d2, r2) = (d * d, self.r * self.r);
            let g = self.k_a() * (self.big_r * self.big_r - d2) / (d2 - r2).powi(3);
            e.iter().map(|x| g * x).collect()
        } else {
            e.iter().map(|x| self.mu_bar * x / d).collect()
        }
    }
    /// One term u_ij^a of the N-agent extension of Section 7.4.2: the
    /// polynomial branch of (7.6) down to r (not h), μ̄_i along q_i - q̂_j
    /// inside r. Unbounded between r and h: the sum is saturated.
    pub fn term(&self, q_i: &[f64], q_hat_j: &[f64]) -> Vec<f64> {
        let e = diff(q_i, q_hat_j);
        let d = norm(&e);
        if d >= self.big_r || d == 0.0 {
            vec![0.0; e.len()]
        } else if d > self.r {
            let (d2, r2) = (d * d, self.r * self.r);
            let g = self.k_a() * (self.big_r * self.big_r - d2) / (d2 - r2).powi(3);
            e.iter().map(|x| g * x).collect()
        } else {
            e.iter().map(|x| self.mu_bar * x / d).collect()
        }
    }
    /// Section 7.4.2: u_i^a = Σ_j u_ij^a saturated at μ̄_i. With one agent
    /// in range it is (7.6): above h the terms agree, and between r and h
    /// the polynomial branch exceeds μ̄_i, so the saturation gives μ̄_i
    /// along q_i - q̂_j, as (7.6) does.
    pub fn sum(&self, q_i: &[f64], q_hats: &[&[f64]]) -> Vec<f64> {
        let mut s = vec![0.0; q_i.len()];
        for q in q_hats {
            for (a, b) in s.iter_mut().zip(self.term(q_i, q)) {
                *a += b;
            }
        }
        saturate(&s, self.mu_bar)
    }
}

/// (7.20): ũ = K_p (q^d - q), saturated at μ̄_i. The print's "otherwise"
/// branch reads ũ/‖ũ‖ (a unit vector); the constraint ‖u^o‖ <= μ̄_i that
/// (7.4) needs, and continuity at ‖ũ‖ = μ̄_i, make it μ̄_i ũ/‖ũ‖: that is
/// what is implemented. `kp` is diagonal (one entry per axis; Section 7.5
/// prints a diagonal K_p).
pub fn objective7(kp: &[f64], q_d: &[f64], q: &[f64], mu_bar: f64) -> Vec<f64> {
    let u: Vec<f64> = kp
        .iter()
        .zip(q_d.iter().zip(q))
        .map(|(k, (d, x))| k * (d - x))
        .collect();
    saturate(&u, mu_bar)
}

/// (7.4): u_i = (1 - ‖u^a‖/μ̄_i) u^o + u^a - k_i q̇_i. With ‖u^o‖, ‖u^a‖
/// <= μ̄_i and ‖q̇_i‖ <= η_i = μ̄_i/k_i (Lemma 7.2.1), ‖u_i‖ <= 2μ̄_i = μ_i.
pub fn control7(u_o: &[f64], u_a: &[f64], qd: &[f64], mu_bar: f64, k: f64) -> Vec<f64> {
    let w = 1.0 - norm(u_a) / mu_bar;
    u_o.iter()
        .zip(u_a.iter().zip(qd))
        .map(|(o, (a, v))| w * o + a - k * v)
        .collect()
}

/// The avoidance function of Chapter 8, (8.8): radii r̄ + Δ = h < R_Δ =
/// R - Δ.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Avoidance8 {
    /// h = r̄ + Δ.
    pub h: f64,
    /// R_Δ = R - Δ.
    pub r_delta: f64,
}

impl Avoidance8 {
    /// V_ij^a (8.8) at distance `d`.
    pub fn value(&self, d: f64) -> f64 {
        if d <= self.h {
            (self.r_delta + self.h) / 2.0 - d
        } else if d <= self.r_delta {
            (d - self.r_delta).powi(2) / (2.0 * (self.r_delta - self.h))
        } else {
            0.0
        }
    }
    /// ∂V_ij^a/∂q_i (8.9) at q_i - q_j = `e`; zero at zero distance (not
    /// defined there).
    pub fn gradient(&self, e: &[f64]) -> Vec<f64> {
        let d = norm(e);
        if d > self.r_delta || d == 0.0 {
            vec![0.0; e.len()]
        } else if d > self.h {
            let g = (1.0 - self.r_delta / d) / (self.r_delta - self.h);
            e.iter().map(|x| g * x).collect()
        } else {
            e.iter().map(|x| -x / d).collect()
        }
    }
}

/// The objective function (8.16), V^o = α (1 - sech(‖q - q^d‖/σ))^δ.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Objective8 {
    pub alpha: f64,
    pub sigma: f64,
    pub delta: f64,
}

fn sech(x: f64) -> f64 {
    1.0 / x.cosh()
}

impl Objective8 {
    pub fn value(&self, d: f64) -> f64 {
        self.alpha * (1.0 - sech(d / self.sigma)).powf(self.delta)
    }
    /// ‖∂V^o/∂q‖ at distance `d` from the goal.
    pub fn slope(&self, d: f64) -> f64 {
        let x = d / self.sigma;
        self.alpha * self.delta / self.sigma
            * (1.0 - sech(x)).powf(self.delta - 1.0)
            * sech(x)
            * x.tanh()
    }
    /// ∂V^o/∂q (8.17 without the -μ̄); zero at the goal.
    pub fn gradient(&self, q: &[f64], q_d: &[f64]) -> Vec<f64> {
        let e = diff(q, q_d);
        let d = norm(&e);
        if d == 0.0 {
            return vec![0.0; e.len()];
        }
        let s = self.slope(d) / d;
        e.iter().map(|x| s * x).collect()
    }
    /// β of Property 8.3.2: the largest slope, max over d >= 0 of
    /// [`Objective8::slope`]. The slope is zero at 0 and at infinity with
    /// one maximum between; found by a scan and a golden-section search.
    pub fn beta(&self) -> f64 {
        let f = |x: f64| self.slope(x * self.sigma);
        // scan x = d/σ in (0, 20] (sech(20) ~ 4e-9)
        let (mut best, mut at) = (0.0, 0.0);
        for k in 1..=4000 {
            let x = k as f64 * 0.005;
            if f(x) > best {
                best = f(x);
                at = x;
            }
        }
        let (mut a, mut b) = ((at - 0.005).max(0.0), at + 0.005);
        let g = (5f64.sqrt() - 1.0) / 2.0;
        for _ in 0..100 {
            let (c, d) = (b - g * (b - a), a + g * (b - a));
            if f(c) > f(d) {
                b = d;
            } else {
                a = c;
            }
        }
        f((a + b) / 2.0).max(best)
    }
}

/// The Chapter 8 law for agent i, (8.2)-(8.7), with its gains:
/// μ̄_i = μ_i/(N - 1 + ε + β_i) (8.5), γ_i = ε μ̄_i (8.6).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Law8 {
    pub avoid: Avoidance8,
    pub objective: Objective8,
    pub mu_bar: f64,
    pub gamma: f64,
    /// The number of agents N (θ_ij = 1/(N-1), (8.7)).
    pub agents: usize,
    /// The detection radius R of (8.7).
    pub big_r: f64,
}

impl Law8 {
    /// u_i^o (8.3)/(8.17).
    pub fn objective(&self, q: &[f64], q_d: &[f64]) -> Vec<f64> {
        self.objective
            .gradient(q, q_d)
            .iter()
            .map(|g| -self.mu_bar * g)
            .collect()
    }
    /// u_i^a (8.4): repulsion from each sensed agent plus, while any is in
    /// detection range, damping of γ_i/(N-1) per such agent along -q̇/‖q̇‖.
    pub fn avoidance(&self, q: &[f64], qd: &[f64], q_hats: &[&[f64]]) -> Vec<f64> {
        let mut u = vec![0.0; q.len()];
        let speed = norm(qd);
        let theta = 1.0 / (self.agents.max(2) - 1) as f64;
        for qh in q_hats {
            let e = diff(q, qh);
            for (a, g) in u.iter_mut().zip(self.avoid.gradient(&e)) {
                *a -= self.mu_bar * g;
            }
            if speed > 0.0 && norm(&e) <= self.big_r {
                for (a, v) in u.iter_mut().zip(qd) {
                    *a -= self.gamma * theta * v / speed;
                }
            }
        }
        u
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p7() -> Avoidance7 {
        // Section 7.4.1: r = 1.93, R_1 = 6, r̄_1 = 3.51, Δ_1 = 0.8, μ̄_1 = 30
        Avoidance7 {
            r: 1.93,
            big_r: 6.0,
            h: 3.51 + 0.8,
            mu_bar: 30.0,
        }
    }

    /// (7.6) is -∂V^a/∂q_i of (7.5): a central difference of V^a(‖q_i -
    /// q_j‖) matches it in each branch.
    #[test]
    fn avoidance_input_is_minus_the_gradient_of_the_avoidance_function() {
        let p = p7();
        let qj = [0.3, -0.2];
        for d in [2.2, 3.0, 4.0, 4.5, 5.5, 5.99, 6.5] {
            let dir = [0.6, 0.8];
            let qi = [qj[0] + d * dir[0], qj[1] + d * dir[1]];
            let u = p.pair(&qi, &qj);
            for k in 0..2 {
                let eps = 1e-6;
                let (mut a, mut b) = (qi, qi);
                a[k] += eps;
                b[k] -= eps;
                let g =
                    (p.value(norm(&diff(&a, &qj))) - p.value(norm(&diff(&b, &qj)))) / (2.0 * eps);
                assert!(
                    (u[k] + g).abs() < 1e-5 * (1.0 + g.abs()),
                    "d {d}: u {u:?}, -dV {}",
                    -g
                );
            }
        }
    }

    /// V^a and u^a are continuous at h, bounded by c_i and μ̄_i, and zero
    /// beyond R_i.
    #[test]
    fn avoidance_function_is_bounded_and_continuous() {
        let p = p7();
        let at = |d: f64| p.pair(&[d, 0.0], &[0.0, 0.0]);
        assert!((norm(&at(p.h)) - p.mu_bar).abs() < 1e-9);
        assert!((norm(&at(p.h - 1e-9)) - p.mu_bar).abs() < 1e-6);
        assert!((p.value(p.h + 1e-9) - p.value(p.h - 1e-9)).abs() < 1e-6);
        assert!((p.value(0.0) - p.c()).abs() < 1e-12);
        assert_eq!(at(6.0), vec![0.0, 0.0]);
        for k in 1..600 {
            let d = k as f64 * 0.01;
            assert!(norm(&at(d)) <= p.mu_bar + 1e-9, "d {d}");
            assert!(p.value(d) <= p.c() + 1e-9 && p.value(d) >= 0.0);
        }
        // repulsive: along q_i - q̂_j
        assert!(at(3.0)[0] > 0.0);
    }

    /// The N-agent sum reduces to (7.6) with one agent in range.
    #[test]
    fn saturated_sum_with_one_agent_is_the_pair_law() {
        let p = p7();
        let far = [100.0, 100.0];
        for d in [2.0, 2.5, 3.0, 4.0, 4.3, 5.0, 5.9] {
            let qi = [d * 0.8, d * 0.6];
            let a = p.sum(&qi, &[&[0.0, 0.0], &far]);
            let b = p.pair(&qi, &[0.0, 0.0]);
            for k in 0..2 {
                assert!((a[k] - b[k]).abs() < 1e-9, "d {d}: {a:?} vs {b:?}");
            }
        }
    }

    /// (7.4) stays within μ_i = 2μ̄_i for ‖q̇‖ <= η_i, and (7.20) within μ̄_i.
    #[test]
    fn control_input_is_bounded_by_mu() {
        let (mu_bar, k) = (30.0, 7.5);
        let eta = mu_bar / k;
        let p = p7();
        for (i, d) in [2.0, 3.0, 4.5, 5.5].iter().enumerate() {
            let qi = [*d, 0.0];
            let u_o = objective7(&[6.0, 6.0], &[-50.0, 3.0], &qi, mu_bar);
            assert!((norm(&u_o) - mu_bar).abs() < 1e-9);
            let u_a = p.pair(&qi, &[0.0, 0.0]);
            let angle = i as f64;
            let qd = [eta * angle.cos(), eta * angle.sin()];
            let u = control7(&u_o, &u_a, &qd, mu_bar, k);
            assert!(norm(&u) <= 2.0 * mu_bar + 1e-9, "{u:?}");
        }
        // near the goal (7.20) is the linear K_p (q^d - q)
        assert_eq!(
            objective7(&[6.0, 6.0], &[1.0, 1.0], &[0.5, 1.0], 30.0),
            vec![3.0, 0.0]
        );
    }

    /// (8.9) is the gradient of (8.8); ‖(8.9)‖ <= 1; and the objective's
    /// gradient is that of (8.16).
    #[test]
    fn chapter_8_functions_and_their_gradients() {
        let a = Avoidance8 {
            h: 10.19,
            r_delta: 19.85,
        };
        for d in [1.0, 5.0, 10.0, 10.5, 15.0, 19.8, 21.0] {
            let e = [d * 0.6, d * 0.8];
            let g = a.gradient(&e);
            assert!(norm(&g) <= 1.0 + 1e-12);
            for k in 0..2 {
                let eps = 1e-6;
                let (mut p, mut m) = (e, e);
                p[k] += eps;
                m[k] -= eps;
                let num = (a.value(norm(&p)) - a.value(norm(&m))) / (2.0 * eps);
                assert!((g[k] - num).abs() < 1e-5, "d {d}");
            }
        }
        assert!(
            (a.value(a.h) - (a.r_delta - a.h) / 2.0).abs() < 1e-12,
            "continuous at h"
        );
        let o = Objective8 {
            alpha: 3.0,
            sigma: 5.0,
            delta: 7.0,
        };
        let qd = [-8.0, -18.0];
        for q in [[0.0, 0.0], [-7.0, -15.0], [10.0, 4.0]] {
            let g = o.gradient(&q, &qd);
            for k in 0..2 {
                let eps = 1e-6;
                let (mut p, mut m) = (q, q);
                p[k] += eps;
                m[k] -= eps;
                let num =
                    (o.value(norm(&diff(&p, &qd))) - o.value(norm(&diff(&m, &qd)))) / (2.0 * eps);
                assert!((g[k] - num).abs() < 1e-6, "{q:?}");
            }
        }
    }

    /// Table 8.1's β_i (σ = 5, δ = 7): 0.196 for α = 2.5, as printed. For
    /// α = 3 the table prints 0.234, which does not follow: the slope of
    /// (8.16) is proportional to α, so β_1 = β_3 · 3/2.5 = 0.2355 (the
    /// computed maximum: 0.23554 at ‖q - q^d‖ = 6.69 m). μ̄_1 = 29.46 N in
    /// the table follows from the misprinted 0.234 (0.2355 gives 29.45 N).
    #[test]
    fn objective_slope_bound_matches_table_8_1() {
        let b = |alpha| {
            Objective8 {
                alpha,
                sigma: 5.0,
                delta: 7.0,
            }
            .beta()
        };
        assert!((b(2.5) - 0.196).abs() < 5e-4, "{}", b(2.5));
        assert!((b(3.0) - 0.23554).abs() < 1e-5, "{}", b(3.0));
        assert!((b(3.0) / b(2.5) - 1.2).abs() < 1e-9);
    }

    /// (8.2)-(8.7) stay within μ_i = μ̄_i (N - 1 + ε + β_i).
    #[test]
    fn chapter_8_input_is_bounded_by_mu() {
        let o = Objective8 {
            alpha: 3.0,
            sigma: 5.0,
            delta: 7.0,
        };
        let (mu, n, eps) = (100.0, 4, 0.16);
        let mu_bar = mu / (n as f64 - 1.0 + eps + o.beta());
        let law = Law8 {
            avoid: Avoidance8 {
                h: 10.19,
                r_delta: 19.85,
            },
            objective: o,
            mu_bar,
            gamma: eps * mu_bar,
            agents: n,
            big_r: 20.0,
        };
        let q = [0.0, 0.0];
        let others: [&[f64]; 3] = [&[1.0, 0.5], &[-2.0, 1.0], &[0.5, -3.0]];
        for qd in [[1.0, 1.0], [0.0, 0.0], [-2.0, 0.1]] {
            let mut u = law.objective(&q, &[-8.0, -18.0]);
            for (a, b) in u.iter_mut().zip(law.avoidance(&q, &qd, &others)) {
                *a += b;
            }
            assert!(norm(&u) <= mu + 1e-9, "{}", norm(&u));
        }
    }
}
