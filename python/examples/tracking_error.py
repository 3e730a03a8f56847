"""An event-driven Python node (``mode = "event"``): the tracking error
as the Chapter 3 controller sees it, for
``launch/graphs/mrrc_manipulator_python.toml``.

At every state that reaches the controller's side of the network (the
plant's state T1 = 1 s late, ``plant/state/rx``) it publishes, stamped with
that state's due time,

- ``e = q_d - q``: the error of the measured position against the newest
  reference (Section 3.4's q_d; the plant's own error is T1 older), and
- ``age = t - stamp``: how old the measurement is when it arrives (the
  measurement delay T1 plus whatever the channel added).

It has no loop: lagnet asks it once per message, at the message's due
time, in due order (docs/protocol.md, "mode = event").
"""

import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
import lagnet_node as ln  # noqa: E402


class TrackingError(ln.Node):
    def on_message(self, t, msg):
        super().on_message(t, msg)  # the newest of each port, in self.inputs
        ref = self.inputs.get("reference")
        if msg.input != "state" or ref is None:
            return {}  # a reference only updates q_d
        e = np.asarray(ref["q_d"]) - msg["q"]
        return {"error": {"e": e, "age": t - msg.stamp}}


if __name__ == "__main__":
    ln.run(TrackingError)
