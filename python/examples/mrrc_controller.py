"""The Chapter 3 controller (MRRC: reference model, scattering transformation,
full-state compensator) as a Python node, for
``launch/graphs/mrrc_manipulator_python.toml``.

The same equations as lagnet's built-in controller (``core/src/laws/mrrc.rs``,
``core/src/laws/scattering.rs``), written with numpy in the same order of
operations, so that the plant ends where the built-in graph's does.

Inputs: ``reference`` (q_d) and ``state`` (the plant's state T1 late, with
the wave it applied echoed, (3.41)). Outputs: ``wave`` (w_m to the plant,
lagnet's wave message) and ``monitor`` (lagnet's mrrc_monitor, so the
scenario's metrics and figures are the built-in graph's).
"""

import math
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
import lagnet_node as ln  # noqa: E402


def controller_tau(b, qd_m, v_m, km_e_m):
    """(3.5) with (3.7) substituted, solved for tau_m."""
    return 0.5 * (b * qd_m + math.sqrt(2.0 * b) * v_m + km_e_m)


def controller_wave(b, tau_m, v_m):
    """(3.6): the wave towards the plant."""
    return math.sqrt(2.0 / b) * tau_m - v_m


def controller_qd_md(b, tau_m, v_m):
    """(3.7)."""
    return (tau_m - math.sqrt(2.0 * b) * v_m) / b


def plant_return_wave(b, w, qd):
    """(3.11), evaluated from the echoed wave (3.41)."""
    return w - math.sqrt(2.0 * b) * qd


def compensate(e, v, err, speed, gamma, delta, sigma, alpha, dt):
    """(3.28)-(3.30) for one coordinate, with the discrete-time guard of
    lagnet's controller (a step of the energy branch that would overdraw
    E_i is taken with the first branch)."""
    denom = alpha * speed + 1.0
    v_bar = v + gamma * (1.0 - math.exp(-delta * sigma)) / denom * err  # (3.30)
    limited = math.copysign(min(abs(v_bar), abs(v)), v_bar)
    if e <= sigma:
        return limited, False
    phi = gamma * (1.0 - math.exp(-delta * e)) / denom  # (3.29)
    v_m = v + phi * err
    if e + (v * v - v_m * v_m) * dt < 0.0:
        return limited, False
    return v_m, True


class Mrrc(ln.Node):
    def on_start(self, start):
        p = start.params
        self.a_m = list(p["a_m"])
        self.k_d = list(p["k_d"])
        self.k_m = list(p["k_m"])
        self.b = float(p["b"])
        self.comp = p.get("compensator")
        if self.comp:
            self.gamma, self.delta = p["gamma"], p["delta"]
            self.sigma, self.alpha = p["sigma"], p["alpha"]
        self.substeps = int(p.get("substeps", 1))
        self.n = len(self.a_m)
        self.q_m = list(map(float, p["q_m0"]))
        self.qd_m = [0.0] * self.n
        self.q_md = list(self.q_m)  # q_md(0) = q_m(0)
        self.energy = [0.0] * self.n
        self.h = start.period
        self.sent = 0.0  # the outgoing line's energy, 1/2 sum |w_m|^2 h
        self.v = [0.0] * self.n
        self.plant = None  # (q, qd) of the newest state

    def on_message(self, t, msg):
        super().on_message(t, msg)
        if msg.input == "state":
            q, qd, w = msg["q"], msg["qd"], msg["w"]
            # v(t - T1) from the echoed wave, (3.11) with (3.41)
            self.v = [plant_return_wave(self.b, float(w[i]), float(qd[i])) for i in range(self.n)]
            self.plant = ([float(x) for x in q], [float(x) for x in qd])

    def tau_m(self, q_m, qd_m, q_md, v_m):
        return [
            controller_tau(self.b, qd_m[i], v_m[i], self.k_m[i] * (q_m[i] - q_md[i]))
            for i in range(self.n)
        ]

    def deriv(self, x, q_d, v_m):
        """(3.3)-(3.4) with u_m = -tau_m, and (3.7)."""
        q_m, qd_m, q_md = x
        o0, o1, o2 = [], [], []
        for i in range(self.n):
            tau = controller_tau(self.b, qd_m[i], v_m[i], self.k_m[i] * (q_m[i] - q_md[i]))
            o0.append(qd_m[i])
            o1.append(self.a_m[i] * qd_m[i] - tau + self.k_d[i] * (q_d[i] - q_m[i]))
            o2.append(controller_qd_md(self.b, tau, v_m[i]))
        return [o0, o1, o2]

    def integrate(self, q_d, v_m, dt):
        """Classical RK4 in `substeps` steps, each stage x + s k and
        x += (k1 + 2 k2 + 2 k3 + k4) h / 6 summed as lagnet sums them."""
        h = dt / max(self.substeps, 1)
        x = [list(self.q_m), list(self.qd_m), list(self.q_md)]

        def add(x, k, s):
            return [[s * kj[i] + xj[i] for i in range(self.n)] for xj, kj in zip(x, k)]

        for _ in range(max(self.substeps, 1)):
            k1 = self.deriv(x, q_d, v_m)
            k2 = self.deriv(add(x, k1, h / 2.0), q_d, v_m)
            k3 = self.deriv(add(x, k2, h / 2.0), q_d, v_m)
            k4 = self.deriv(add(x, k3, h), q_d, v_m)
            for j in range(3):
                for i in range(self.n):
                    s = (2.0 * k3[j][i] + (2.0 * k2[j][i] + k1[j][i])) + k4[j][i]
                    x[j][i] += h / 6.0 * s
        self.q_m, self.qd_m, self.q_md = x

    def on_tick(self, t, inputs):
        n, dt = self.n, self.h
        ref = inputs.get("reference")
        q_d = [float(x) for x in ref["q_d"]] if ref is not None else list(self.q_m)
        # the monitor records the state the step starts from
        mon = {
            "q_m": list(self.q_m),
            "qd_m": list(self.qd_m),
            "q_md": list(self.q_md),
            "q_d": list(q_d),
            "energy": list(self.energy),
        }
        # nothing from the plant yet, or its state stale: an empty line
        has_plant = "state" in inputs and self.plant is not None
        v = list(self.v) if has_plant else [0.0] * n
        if self.comp and has_plant:
            q, qd = self.plant
            speed = math.sqrt(sum(x * x for x in self.qd_m)) + math.sqrt(sum(x * x for x in qd))
            v_m = [
                compensate(
                    self.energy[i], v[i], self.q_m[i] - q[i], speed,
                    self.gamma[i], self.delta[i], self.sigma[i], self.alpha[i], dt,
                )[0]
                for i in range(n)
            ]
        else:
            v_m = list(v)  # (3.12)
        for i in range(n):  # (3.27)
            self.energy[i] += (v[i] * v[i] - v_m[i] * v_m[i]) * dt
        tau_m = self.tau_m(self.q_m, self.qd_m, self.q_md, v_m)
        w_m = [controller_wave(self.b, tau_m[i], v_m[i]) for i in range(n)]
        self.integrate(q_d, v_m, dt)
        sq = 0.0
        for x in w_m:
            sq += x * x
        self.sent += 0.5 * sq * dt
        mon.update({"v": v, "v_m": v_m, "line": []})
        return {
            "wave": {"w": w_m, "b": [self.b], "q_hat": [], "e": self.sent},
            "monitor": mon,
        }


if __name__ == "__main__":
    ln.run(Mrrc)
