#!/usr/bin/env python3
"""A continuous-time reference for Chapter 4 (Section 4.4), written from the
dissertation's equations alone (no lagnet code): four omnidirectional
vehicles (4.29) with the delayed input map (4.30), the reference model
(4.4)-(4.5), the scattering blocks (4.6)-(4.14) and u_m = -sum tau_m_i
(4.15), every delay an exact delay of a continuous signal, integrated by
RK4 at a small step (default 1 ms) with the delayed signals read from
their histories (linear interpolation; everything is zero, or at rest,
for t < 0), and again at twice the step: the two trajectories
extrapolated (Richardson) remove the integration's own O(step) offset.

It prints what lagnet's formation metrics print, so the sampled graph
(`lagnet sim launch/graphs/formation_static.toml`) can be held against the
continuous loop it samples:

    scripts/formation_continuous.py                      # the graph's q0, 100 s
    scripts/formation_continuous.py --q0 "[[0,0,0],[8,1,1],[9,9,-1],[1,9,0.3]]"
    scripts/formation_continuous.py --moving --duration 80   # q_d = [t/20, 5, 0]

Needs numpy (python/.venv has it).
"""

import argparse
import json
import math

import numpy as np

# (4.29)'s parameters, Section 4.4.1
I_R, I_P, G, MU1, MU2, THETA = 0.52, 0.17, 9.81, 0.25, 0.1, 0.0
VEHICLES = [(9.58, 0.079, 0.205), (9.58, 0.079, 0.205), (11.58, 0.089, 0.305), (11.58, 0.089, 0.305)]
A_M = np.array([-10.0, -10.0, -10.0])
K_D = np.array([20.0, 20.0, 2.0])
B = np.array([[5.0, 5.0, 1.0], [5.0, 5.0, 1.0], [4.0, 4.0, 0.8], [4.0, 4.0, 0.8]])
K_M = np.array([[250.0, 250.0, 1.0], [250.0, 250.0, 1.0], [150.0, 150.0, 1.0], [150.0, 150.0, 1.0]])
GAMMA = np.array([[-0.5, 1.5, 0.0], [0.5, 0.65, 0.0], [0.5, -0.65, 0.0], [-0.5, -1.5, 0.0]])
T1 = np.array([0.6, 0.8, 0.5, 0.5])
T2 = np.array([0.4, 0.4, 0.5, 0.7])
Q0 = [[1.0, 3.0, 0.5], [2.0, 1.5, -0.4], [1.5, 0.0, 0.8], [0.0, -1.0, -0.6]]


def b_matrix(phi, L):
    return np.array([
        [-math.sin(THETA + phi), -math.sin(THETA - phi), math.cos(phi)],
        [math.cos(THETA + phi), -math.cos(THETA - phi), math.sin(phi)],
        [L, L, L],
    ])


class History:
    """Samples of a signal at t = k h, read back at any past time
    (linearly interpolated; `before` for t < 0)."""

    def __init__(self, h, shape, before):
        self.h = h
        self.data = []
        self.before = np.array(before, dtype=float) * np.ones(shape)

    def push(self, x):
        self.data.append(np.array(x, dtype=float))

    def at(self, t):
        if t < 0:
            return self.before
        k = t / self.h
        i = int(math.floor(k + 1e-9))
        if i >= len(self.data) - 1:
            return self.data[-1]
        s = k - i
        return self.data[i] * (1 - s) + self.data[i + 1] * s


def simulate(q0, duration, h, q_d_of, tol):
    n = len(VEHICLES)
    sq2b = np.sqrt(2 * B)
    q0 = np.array(q0, dtype=float)
    # coordinator state: q_m, qd_m, q_md (n x 3); vehicles: q, qd (n x 3)
    q_md = q0 - GAMMA
    x = {"q_m": q_md.mean(axis=0), "qd_m": np.zeros(3), "q_md": q_md,
         "q": q0.copy(), "qd": np.zeros((n, 3))}
    # the two waves of every line and the measured configuration, as sent
    hist_wm = History(h, (n, 3), 0.0)   # w_m_i(t), coordinator -> vehicle
    hist_v = History(h, (n, 3), 0.0)    # v_i(t), vehicle -> coordinator
    hist_q = History(h, (n, 3), 0.0)
    hist_q.before = q0.copy()           # at rest before t = 0
    masses = []
    for (m_p, r, L) in VEHICLES:
        a = m_p + 1.5 * I_R / r ** 2
        masses.append((np.diag([a, a, I_P + 3 * I_R * L ** 2 / r ** 2]), 1.5 * I_R / r ** 2,
                       np.diag([m_p * G * MU1, m_p * G * MU1, m_p * G * MU2]), L))

    def outputs(t, s):
        """The coordinator's w_m_i and the vehicles' v_i at t, given s."""
        v_m = np.array([hist_v.at(t - T1[i])[i] for i in range(n)])
        e_m = s["q_m"] - s["q_md"]
        tau_m = 0.5 * (B * s["qd_m"] + sq2b * v_m + K_M * e_m)          # (4.6) with (4.8)
        w_m = np.sqrt(2 / B) * tau_m - v_m                               # (4.7)
        w = np.array([hist_wm.at(t - T2[i])[i] for i in range(n)])      # (4.11)
        v = w - sq2b * s["qd"]                                           # (4.12)
        return v_m, tau_m, w_m, w, v

    def deriv(t, s):
        v_m, tau_m, w_m, w, v = outputs(t, s)
        d = {"q_m": s["qd_m"],
             "qd_m": A_M * s["qd_m"] - tau_m.sum(axis=0) + K_D * (q_d_of(t) - s["q_m"]),  # (4.4), (4.15)
             "q_md": (tau_m - sq2b * v_m) / B,                                              # (4.8)
             "q": s["qd"]}
        qdd = np.zeros((n, 3))
        for i, (M, c, D, L) in enumerate(masses):
            u = sq2b[i] * w[i]                                           # (4.11): the force commanded
            q_hat = hist_q.at(t - T1[i] - T2[i])[i]                     # echoed with the wave
            u_hat = np.linalg.solve(b_matrix(q_hat[2], L), u)          # (4.30)
            phid = s["qd"][i][2]
            C = np.array([[0, -c * phid, 0], [c * phid, 0, 0], [0, 0, 0]])
            f = b_matrix(s["q"][i][2], L) @ u_hat - D @ s["qd"][i] - C @ s["qd"][i]
            qdd[i] = np.linalg.solve(M, f)                               # (4.29)
        d["qd"] = qdd
        return d

    def add(s, d, k):
        return {key: s[key] + k * d[key] for key in s}

    steps = int(round(duration / h))
    every = max(1, int(round(0.01 / h)))  # the trajectory every 10 ms
    path = []
    for k in range(steps + 1):
        t = k * h
        v_m, tau_m, w_m, w, v = outputs(t, x)
        hist_wm.push(w_m)
        hist_v.push(v)
        hist_q.push(x["q"])
        if k % every == 0:
            path.append((t, x["q"].copy()))
        if k == steps:
            break
        k1 = deriv(t, x)
        k2 = deriv(t + h / 2, add(x, k1, h / 2))
        k3 = deriv(t + h / 2, add(x, k2, h / 2))
        k4 = deriv(t + h, add(x, k3, h))
        x = {key: x[key] + h / 6 * (k1[key] + 2 * k2[key] + 2 * k3[key] + k4[key]) for key in x}
    return path


def summarize(path, q_d_of, tol):
    """Final errors, the lag along x and when each vehicle last entered
    the settle band, from a trajectory [(t, q)]."""
    n = len(VEHICLES)
    settled = [None] * n
    for t, q in path:
        err = np.linalg.norm(q_d_of(t)[:2] + GAMMA[:, :2] - q[:, :2], axis=1)
        for i in range(n):
            if err[i] < tol:
                settled[i] = settled[i] if settled[i] is not None else round(t, 6)
            else:
                settled[i] = None
    t, q = path[-1]
    q_d = q_d_of(t)
    pos = np.linalg.norm(q_d[:2] + GAMMA[:, :2] - q[:, :2], axis=1)
    lag = q_d[0] + GAMMA[:, 0] - q[:, 0]
    return {"final_t": t, "final_q": q.tolist(), "final_position_error": pos.tolist(),
            "lag_x": lag.tolist(), "settle_time_s": settled}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--q0", help="initial configurations, JSON [[x, y, phi], ...] (4 rows)")
    ap.add_argument("--duration", type=float, default=100.0)
    ap.add_argument("--step", type=float, default=0.001)
    ap.add_argument("--moving", action="store_true", help="q_d(t) = [t/20, 5, 0] (Figs 4.7-4.9)")
    ap.add_argument("--settle", type=float, default=0.05)
    ap.add_argument("--no-extrapolate", action="store_true",
                    help="one integration at --step, without Richardson's extrapolation")
    a = ap.parse_args()
    q0 = json.loads(a.q0) if a.q0 else Q0
    if a.moving:
        q_d_of = lambda t: np.array([t / 20.0, 5.0, 0.0])  # noqa: E731
    else:
        q_d_of = lambda t: np.array([5.0, 5.0, 0.0])  # noqa: E731
    fine = simulate(q0, a.duration, a.step, q_d_of, a.settle)
    out = {"step": a.step, "at_step": summarize(fine, q_d_of, a.settle)}
    if not a.no_extrapolate:
        # The integration itself leaves an O(step) offset (the delayed
        # waves are read back interpolated, a quadrature error of the same
        # kind as a sampled loop's): Richardson's extrapolation of the
        # trajectories at step and 2 step removes its first order.
        coarse = simulate(q0, a.duration, 2 * a.step, q_d_of, a.settle)
        by_t = {round(t, 6): q for t, q in coarse}
        ext = [(t, 2 * q - by_t[round(t, 6)]) for t, q in fine if round(t, 6) in by_t]
        out["extrapolated"] = summarize(ext, q_d_of, a.settle)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
