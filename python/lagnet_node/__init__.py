"""Write a lagnet node in Python.

A node is a class::

    import lagnet_node as ln

    class Gain(ln.Node):
        def on_start(self, start):
            self.k = start.params["k"]

        def on_tick(self, t, inputs):
            u = inputs.get("u")                  # the newest message on port `u`
            if u is None:
                return {}                        # nothing to publish yet
            return {"y": {"tau": self.k * u["q"]}}   # port -> {field: numbers}

    ln.run(Gain)

and a graph names it::

    [nodes.gain]
    kind = "external"
    command = ["python/.venv/bin/python", "gain.py"]
    rate = 100.0
    inputs = { u = "plant/state" }
    outputs = { y = "torque" }           # one of lagnet's messages, or your own
    params = { k = 2.0 }

lagnet starts the program, and at every tick of the node's loop writes
one line to its standard input (the messages that arrived since the last
tick, in the order lagnet applies them) and reads one line back (what to
publish). The protocol is in ``docs/protocol.md``; this module is one
implementation of it. Write logs to standard error: standard output is
the protocol's.

With ``transport = "bus"`` in the graph, ``lagnet run`` makes the program
the node's own process on the run's iceoryx2 bus (``lagnet_node.bus``,
needs ``pip install ./python[bus]``); the class stays the same.

An event-driven node (``mode = "event"`` in the graph, no ``rate``) has no
ticks: lagnet hands it every message at its due time, in due order, and
what ``on_message`` returns is published then, stamped with that time::

    class Error(ln.Node):
        def on_message(self, t, msg):
            super().on_message(t, msg)           # keep it in self.inputs
            r, s = self.inputs.get("reference"), self.inputs.get("state")
            if msg.input != "state" or r is None:
                return {}
            return {"error": {"e": r["q_d"] - s["q"]}}
"""

import json
import os
import sys

import numpy as np

__all__ = ["Message", "Start", "Node", "run", "serve", "PROTOCOL"]

#: The protocol version this module speaks.
PROTOCOL = 1


class Message:
    """One message as it arrived: its input port, sequence number, sender,
    sample time ``stamp`` and delivery time ``due`` (simulated seconds),
    its type (``kind``: ``"state"``, ``"wave"``, ... or a node's own), and
    its fields as numpy arrays: ``msg["q"]``."""

    __slots__ = ("input", "seq", "sender", "stamp", "due", "kind", "fields")

    def __init__(self, d):
        self.input = d["input"]
        self.seq = d["seq"]
        self.sender = d["sender"]
        self.stamp = d["stamp"]
        self.due = d["due"]
        self.kind = d["kind"]
        self.fields = {k: np.asarray(v, dtype=float) for k, v in d["fields"].items()}

    def __getitem__(self, name):
        return self.fields[name]

    def __contains__(self, name):
        return name in self.fields

    def __repr__(self):
        return f"Message({self.input}: {self.kind} #{self.seq} stamp={self.stamp} due={self.due})"


class Start:
    """What lagnet says when it starts the node: its name, its ``mode``
    (``"rate"`` or ``"event"``), loop period and phase (simulated s;
    ``None`` for an event-driven node), the ``params`` table of the graph,
    its input ports and its output ports with the message each carries."""

    def __init__(self, d):
        self.node = d["node"]
        self.mode = d.get("mode", "rate")
        self.period = d.get("period")
        self.phase = d.get("phase")
        self.params = d.get("params", {})
        self.inputs = d.get("inputs", [])
        self.outputs = {o["port"]: o for o in d.get("outputs", [])}


class Node:
    """Override ``on_tick`` (and, where useful, ``on_start``,
    ``on_message``, ``on_stale``, ``on_stop``).

    ``self.inputs`` holds the newest message of every input port (a port
    whose deadline passed is left out until data returns); ``on_tick``
    receives it."""

    def __init__(self):
        self.inputs = {}
        self.stale = set()

    def on_start(self, start):
        """The node starts: read ``start.params``."""

    def on_message(self, t, msg):
        """A message arrived: in a periodic node, called in lagnet's order
        before the tick at ``t`` (what it returns is ignored); in an
        event-driven node, at its due time ``t``, and what it returns
        (``{port: {field: numbers}}``, as ``on_tick``) is published at
        ``t``. Default: keep it as the port's newest, publish nothing."""
        self.inputs[msg.input] = msg

    def on_stale(self, port, stale):
        """Input ``port`` had nothing new within its deadline (``stale``) or
        came back. Default: leave it out of the inputs while stale."""
        if stale:
            self.stale.add(port)
        else:
            self.stale.discard(port)

    def on_tick(self, t, inputs):
        """The tick at ``t``: return ``{port: {field: numbers}}`` for what to
        publish (ports left out publish nothing this tick)."""
        return {}

    def on_stop(self):
        """The run ended."""


def _numbers(x):
    """A field's value as JSON: a float or a list of floats."""
    a = np.asarray(x, dtype=float)
    if a.ndim == 0:
        return float(a)
    return [float(v) for v in a.ravel()]


def _outputs(out):
    return {
        port: {name: _numbers(v) for name, v in fields.items()}
        for port, fields in (out or {}).items()
    }


def serve(node, lines, write):
    """Speak the protocol: read request lines from ``lines``, answer with
    ``write(str)``; returns when told to stop or when input ends."""
    # a subclass whose __init__ did not call Node.__init__ still has them
    if not hasattr(node, "inputs"):
        node.inputs = {}
    if not hasattr(node, "stale"):
        node.stale = set()
    for line in lines:
        req = json.loads(line)
        op = req["op"]
        if op == "start":
            if req.get("protocol", PROTOCOL) != PROTOCOL:
                raise RuntimeError(f"lagnet speaks protocol {req.get('protocol')}, this is {PROTOCOL}")
            node.on_start(Start(req))
            write(json.dumps({"op": "ready"}))
        elif op == "tick":
            t = req["t"]
            for port, stale in req.get("stale", {}).items():
                node.on_stale(port, stale)
            for m in req["messages"]:
                node.on_message(t, Message(m))
            live = {p: m for p, m in node.inputs.items() if p not in node.stale}
            out = node.on_tick(t, live)
            write(json.dumps({"op": "emit", "outputs": _outputs(out)}))
        elif op == "message":
            out = node.on_message(req["t"], Message(req["message"]))
            write(json.dumps({"op": "emit", "outputs": _outputs(out)}))
        elif op == "stop":
            node.on_stop()
            return
        else:
            raise RuntimeError(f"unknown request {op!r}")


def run(node_class, *args, **kwargs):
    """Run ``node_class(*args, **kwargs)`` as the program lagnet starts:
    over this process's standard input and output, or, when lagnet hands
    it a plan (``transport = "bus"`` in ``lagnet run``), as its own process
    on the run's iceoryx2 bus (``lagnet_node.bus``)."""
    node = node_class(*args, **kwargs)
    if not hasattr(node, "inputs"):
        node.inputs = {}
    if not hasattr(node, "stale"):
        node.stale = set()
    plan = os.environ.get("LAGNET_NODE_PLAN")
    if plan:
        from .bus import serve_on_bus

        serve_on_bus(node, plan)
        return
    out = sys.stdout

    def write(s):
        out.write(s)
        out.write("\n")
        out.flush()

    serve(node, sys.stdin, write)
