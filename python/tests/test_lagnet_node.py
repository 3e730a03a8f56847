"""The lagnet_node package speaks the node protocol (docs/protocol.md)."""

import json
import os
import sys
import unittest

import numpy as np

HERE = os.path.dirname(__file__)
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, os.path.join(HERE, "..", "examples"))

import lagnet_node as ln  # noqa: E402
import mrrc_controller as mrrc  # noqa: E402


class Gain(ln.Node):
    def on_start(self, start):
        self.k = start.params["k"]
        self.started = start

    def on_tick(self, t, inputs):
        u = inputs.get("u")
        if u is None:
            return {}
        return {"y": {"tau": self.k * u["q"], "t": t}}


def talk(node, requests):
    out = []
    ln.serve(node, [json.dumps(r) for r in requests], out.append)
    return [json.loads(x) for x in out]


def state(seq, q):
    return {"input": "u", "seq": seq, "sender": "plant", "stamp": 0.1 * seq,
            "due": 0.1 * seq + 0.5, "kind": "state", "fields": {"q": q, "qd": [0.0] * len(q)}}


class Protocol(unittest.TestCase):
    def test_start_ticks_and_stop(self):
        g = Gain()
        replies = talk(g, [
            {"op": "start", "protocol": 1, "node": "gain", "period": 0.01, "phase": 0.0,
             "params": {"k": 2.0}, "inputs": ["u"], "outputs": [{"port": "y", "kind": "torque", "fields": []}]},
            {"op": "tick", "t": 0.0, "messages": []},
            {"op": "tick", "t": 0.01, "messages": [state(0, [1.0, -0.5]), state(1, [3.0, 0.25])]},
            {"op": "tick", "t": 0.02, "messages": [], "stale": {"u": True}},
            {"op": "tick", "t": 0.03, "messages": [], "stale": {"u": False}},
            {"op": "stop"},
            {"op": "tick", "t": 9.0, "messages": []},
        ])
        self.assertEqual(g.started.node, "gain")
        self.assertEqual(replies[0], {"op": "ready"})
        self.assertEqual(replies[1], {"op": "emit", "outputs": {}})
        # the newest message of the port, numbers as plain floats
        self.assertEqual(replies[2]["outputs"]["y"], {"tau": [6.0, 0.5], "t": 0.01})
        # a stale port is left out of the inputs, and back when it returns
        self.assertEqual(replies[3]["outputs"], {})
        self.assertEqual(replies[4]["outputs"]["y"]["tau"], [6.0, 0.5])
        # nothing is read after stop
        self.assertEqual(len(replies), 5)

    def test_numbers_survive_the_line_exactly(self):
        x = np.array([0.1, 1e-300, 2.0 / 3.0, -1e300])
        line = json.dumps(ln._outputs({"p": {"f": x}}))
        back = np.array(json.loads(line)["p"]["f"])
        self.assertTrue(np.array_equal(back, x))

    def test_a_protocol_from_the_future_is_refused(self):
        with self.assertRaises(RuntimeError):
            talk(Gain(), [{"op": "start", "protocol": 99, "node": "g", "period": 0.1,
                           "phase": 0.0, "params": {"k": 1.0}}])


class Relay(ln.Node):
    """Event-driven: answers each message on `u` with twice its q."""

    def on_message(self, t, msg):
        super().on_message(t, msg)
        return {"y": {"tau": 2.0 * msg["q"], "t": t}}


class EventMode(unittest.TestCase):
    def test_each_message_is_answered_at_its_due_time(self):
        r = Relay()
        replies = talk(r, [
            {"op": "start", "protocol": 1, "node": "relay", "mode": "event",
             "period": None, "phase": None, "params": {}, "inputs": ["u"],
             "outputs": [{"port": "y", "kind": "torque", "fields": []}]},
            {"op": "message", "t": 0.5, "message": state(0, [1.0, -0.5])},
            {"op": "message", "t": 0.6, "message": state(1, [3.0, 0.25])},
            {"op": "stop"},
        ])
        self.assertEqual(replies[0], {"op": "ready"})
        self.assertEqual(replies[1]["outputs"]["y"], {"tau": [2.0, -1.0], "t": 0.5})
        self.assertEqual(replies[2]["outputs"]["y"], {"tau": [6.0, 0.5], "t": 0.6})
        # the messages are kept as the ports' newest, as in a periodic node
        self.assertEqual(r.inputs["u"].seq, 1)

    def test_the_default_on_message_publishes_nothing(self):
        replies = talk(ln.Node(), [
            {"op": "start", "protocol": 1, "node": "n", "mode": "event", "params": {}},
            {"op": "message", "t": 0.5, "message": state(0, [1.0])},
        ])
        self.assertEqual(replies[1], {"op": "emit", "outputs": {}})


class MrrcLaw(unittest.TestCase):
    """The Python controller's pieces against the dissertation's equations."""

    def test_the_compensators_first_branch_never_amplifies(self):
        for v, err in [(1.0, 0.5), (1.0, -5.0), (-0.3, 0.2), (0.0, 1.0), (2.0, -0.01)]:
            vm, on = mrrc.compensate(0.0, v, err, 0.1, 2.0, 2.0, 0.01, 6.0, 1e-3)
            self.assertFalse(on)
            self.assertLessEqual(abs(vm), abs(v) + 1e-15)

    def test_scattering_at_both_ends_conserves_power(self):
        # (3.14): tau_m qd_md - tau qd = (|w_m|^2 - |v_m|^2)/2 - (|w|^2 - |v|^2)/2
        b, qd_m, v_m, e = 0.3, 0.7, -0.2, 0.05
        tau_m = mrrc.controller_tau(b, qd_m, v_m, e)
        w_m = mrrc.controller_wave(b, tau_m, v_m)
        qd_md = mrrc.controller_qd_md(b, tau_m, v_m)
        self.assertAlmostEqual(tau_m * qd_md, 0.5 * (w_m ** 2 - v_m ** 2), places=12)


if __name__ == "__main__":
    unittest.main()
