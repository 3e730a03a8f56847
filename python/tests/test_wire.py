"""lagnet_node.wire: the envelope bytes (docs/protocol.md, "Envelope bytes")."""

import os
import sys
import unittest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from lagnet_node import wire  # noqa: E402

# the shape of a plan's "envelope" (lagnet writes the real one)
ENVELOPE = {
    "magic": "LGNT", "version": 9, "fields_variant": 17,
    "bodies": [
        {"kind": "torque", "variant": 2, "fields": [{"name": "tau", "scalar": False}]},
        {"kind": "wave", "variant": 1, "fields": [
            {"name": "w", "scalar": False}, {"name": "b", "scalar": False},
            {"name": "q_hat", "scalar": False}, {"name": "e", "scalar": True}]},
    ],
}


class Varints(unittest.TestCase):
    def test_every_width_reads_back(self):
        for n in [0, 1, 250, 251, 255, 65535, 65536, 2**32 - 1, 2**32, 2**64 - 1]:
            out = bytearray()
            wire.put_varint(out, n)
            width = 1 if n < 251 else 3 if n < 2**16 else 5 if n < 2**32 else 9
            self.assertEqual(len(out), width, n)
            self.assertEqual(wire.get_varint(bytes(out), 0), (n, width))

    def test_too_wide_is_refused(self):
        with self.assertRaises(ValueError):
            wire.put_varint(bytearray(), 2**64)
        with self.assertRaises(ValueError):
            wire.get_varint(bytes([254, 0]), 0)


class Envelopes(unittest.TestCase):
    def setUp(self):
        self.c = wire.Codec(ENVELOPE)

    def test_a_body_of_lagnets_reads_back_with_its_header(self):
        raw = self.c.encode(7, 300, "controller", 1.25, 1.75, 0, "wave",
                            {"w": [0.5, -2.0], "b": [0.3], "q_hat": [], "e": 0.125})
        # magic, version 9, run 7, seq 300 (251 + u16), sender, two floats, hops
        self.assertEqual(raw[:4], b"LGNT")
        self.assertEqual(raw[4:8], bytes([9, 7, 251, 44]))
        env = self.c.decode(raw)
        self.assertEqual((env["run"], env["seq"], env["sender"]), (7, 300, "controller"))
        self.assertEqual((env["stamp"], env["due"], env["hops"]), (1.25, 1.75, 0))
        self.assertEqual(env["kind"], "wave")
        self.assertEqual(env["fields"], {"w": [0.5, -2.0], "b": [0.3], "q_hat": [], "e": [0.125]})

    def test_an_open_message_travels_by_its_names(self):
        raw = self.c.encode(1, 0, "pd", 0.0, 0.0, 0, "pd_monitor", {"e": [1.0, 2.0], "u": [3.0]})
        env = self.c.decode(raw)
        self.assertEqual(env["kind"], "pd_monitor")
        self.assertEqual(env["fields"], {"e": [1.0, 2.0], "u": [3.0]})

    def test_what_is_not_an_envelope_of_this_run_is_refused(self):
        good = self.c.encode(1, 0, "p", 0.0, 0.0, 0, "torque", {"tau": [1.0]})
        for bad, why in [
            (b"XXXX" + good[4:], "magic"),
            (good[:4] + bytes([8]) + good[5:], "version"),
            (good[:-3], "cut short"),
            (good + b"\x00", "after the body"),
        ]:
            with self.assertRaises(ValueError) as e:
                self.c.decode(bad)
            self.assertIn(why, str(e.exception))


if __name__ == "__main__":
    unittest.main()
