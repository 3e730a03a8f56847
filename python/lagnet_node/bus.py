"""A node that is its own process on the run's iceoryx2 bus
(``transport = "bus"``; docs/protocol.md, "On the bus").

lagnet's node shell writes the node's plan (``LAGNET_NODE_PLAN`` names the
file) and replaces itself with this program. From then on the program
does what lagnet's shell does for a node, with the PyPI ``iceoryx2``
bindings:

1. open the run's iceoryx2 node and every port: per key a publish-subscribe
   service of byte slices and an event service of the same name (the
   plan's limits), and a notifier on the doorbell of every event-driven
   reader of its outputs;
2. print ``READY``, read ``START <epoch_ns>``; stop when the launcher's end
   of standard input closes or says ``STOP``;
3. tick at ``t_k = phase + k period`` (absolute deadlines on
   CLOCK_MONOTONIC, ``epoch + t / speed``): read everything that arrived,
   hand the node the messages due by ``t`` (those from a directly wired
   periodic source due exactly at ``t`` too when that source ticks first,
   after waiting up to 1 ms for its sample, 25 ms at start-up), in due
   order; publish what ``on_tick`` returns, stamped ``t``; the plan's
   ``realtime`` options hold for the loop (the shell set the policy,
   priority and CPUs before exec; this program locks its memory and spins
   the last ``spin_us`` before each deadline);
4. at the end write ``<node>.<port>.frames`` (what it sent) and
   ``<node>.stats.json`` (what the summary reads), and exit 0.

The node class is the same as over the pipe: ``lagnet sim`` still drives
the program over its standard streams, so the same file runs in both.
"""

import ctypes
import json
import math
import os
import struct
import sys
import threading
import time

from . import wire

_stop = threading.Event()

_MCL_CURRENT, _MCL_FUTURE = 1, 2
_PR_SET_TIMERSLACK = 29


def _apply_realtime(rt):
    """What the plan's real-time options need of this process itself:
    the shell applied the policy, priority and CPUs before exec (they
    survive it); locked memory does not, and the timer slack is set here
    as lagnet's loops set theirs. Returns one line per option asked."""
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(_PR_SET_TIMERSLACK, 1, 0, 0, 0)
    said = []
    if rt.get("policy", "other") != "other":
        said.append(f"realtime: {_policy_name()} priority {os.sched_getparam(0).sched_priority} (set by the shell before exec)")
    if rt.get("lock_memory"):
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
            said.append("realtime: memory locked")
        else:
            said.append(f"realtime: mlockall refused ({os.strerror(ctypes.get_errno())}): memory not locked")
    if rt.get("spin_us", 0) > 0:
        said.append(f"realtime: spinning the last {rt['spin_us']} us before each deadline")
    return said


def _policy_name():
    p = os.sched_getscheduler(0)
    return {os.SCHED_OTHER: "other", os.SCHED_FIFO: "fifo", os.SCHED_RR: "rr",
            getattr(os, "SCHED_BATCH", -1): "batch", getattr(os, "SCHED_IDLE", -2): "idle"}.get(p, str(p))


def _realtime_report():
    """Where this process sits in the scheduler, for its stats."""
    locked_kb = 0
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmLck:"):
                locked_kb = int(line.split()[1])
    return {"policy": _policy_name(), "priority": os.sched_getparam(0).sched_priority,
            "locked_kb": locked_kb, "cpus": sorted(os.sched_getaffinity(0))}


def _watch_stdin():
    for line in sys.stdin:
        if line.strip() == "STOP":
            break
    _stop.set()


def _percentiles(xs):
    if not xs:
        return {"n": 0, "p50": 0.0, "p99": 0.0, "max": 0.0, "mean": 0.0}
    s = sorted(xs)

    def rank(q):
        return s[min(max(math.ceil(q * len(s)), 1), len(s)) - 1]

    return {"n": len(s), "p50": rank(0.5), "p99": rank(0.99), "max": s[-1],
            "mean": sum(s) / len(s)}


def _applies_by(due, t, at_ties):
    return due <= t if at_ties else due < t


def _latest_tick_before(period, phase, t, inclusive):
    """The stamp of the newest sample of a periodic source a reader's tick
    at ``t`` applies (as lagnet's LoopTiming::latest_tick_before)."""
    if t < phase or (not inclusive and t <= phase):
        return None
    k = math.floor((t - phase) / period)
    tick = lambda j: phase + j * period  # noqa: E731
    while tick(k) > t or (not inclusive and tick(k) >= t):
        k -= 1
        if k < 0:
            return None
    while tick(k + 1) < t or (inclusive and tick(k + 1) <= t):
        k += 1
    return tick(k)


class _Input:
    def __init__(self, spec, sub):
        self.port = spec["port"]
        self.key = spec["key"]
        self.sub = sub
        self.deadline = spec["deadline"]
        self.direct = spec["direct"]
        self.at_ties = bool(self.direct and self.direct["first_at_ties"])
        self.newest_stamp = -math.inf
        self.last_due = None
        self.stale = False
        self.stale_since = None
        self.stats = {"key": self.key, "received": 0, "malformed": 0, "version_mismatch": 0,
                      "refused": 0, "foreign": 0, "late": 0, "first_late_due_s": None, "stale_events": 0, "stale_s": 0.0,
                      "deadline_s": self.deadline, "waited": 0, "wait_timeouts": 0}
        self.ages = []


class _Output:
    def __init__(self, spec, pub, notifier, bells):
        self.port = spec["port"]
        self.key = spec["key"]
        self.message = spec["message"]
        self.pub = pub
        self.notifier = notifier
        self.bells = bells
        self.frames = open(spec["frames"], "ab")
        self.seq = 0
        self.sent = 0


class BusNode:
    """The process side of one node: its ports, clock and files."""

    def __init__(self, plan, node):
        import iceoryx2 as iox

        self.iox = iox
        self.plan = plan
        self.node = node
        self.codec = wire.Codec(plan["envelope"])
        self.name = plan["node"]
        self.run_tag = plan["run_tag"]
        self.speed = plan["speed"]
        self.duration = plan["duration"]
        self.period = plan["period"]
        self.phase = plan["phase"]
        lim = plan["iceoryx2"]
        cfg = iox.config.default()
        cfg.global_cfg.prefix = iox.FileName.new(lim["prefix"])
        cfg.global_cfg.root_path = iox.Path.new(lim["root"])
        iox.set_log_level_from_env_or(iox.LogLevel.Warn)
        self.iox_node = (iox.NodeBuilder.new().name(iox.NodeName.new(self.name)).config(cfg)
                         .signal_handling_mode(iox.SignalHandlingMode.Disabled)
                         .create(iox.ServiceType.Ipc))
        self.lim = lim
        self.inputs = []
        for spec in plan["inputs"]:
            ps, _ = self._services(spec["service"])
            sub = ps.subscriber_builder().buffer_size(lim["subscriber_buffer"]).create()
            self.inputs.append(_Input(spec, sub))
        self.outputs = []
        bells = {}
        for spec in plan["outputs"]:
            ps, ev = self._services(spec["service"])
            pub = ps.publisher_builder().initial_max_slice_len(lim["max_message_bytes"]).create()
            notifier = ev.notifier_builder().create()
            rings = []
            for d in spec["doorbells"]:
                if d["service"] not in bells:
                    bell = (self.iox_node.service_builder(iox.ServiceName.new(d["service"])).event()
                            .event_id_max_value(max(d["inputs"], 1) - 1)
                            .max_notifiers(d["inputs"] + 4).max_listeners(2)
                            .max_nodes(d["inputs"] + 6).open_or_create())
                    bells[d["service"]] = bell.notifier_builder().create()
                rings.append((bells[d["service"]], iox.EventId.new(d["event_id"])))
            self.outputs.append(_Output(spec, pub, notifier, rings))
        self.period_err_us = []
        self.ticks = 0
        self.overruns = 0
        self.last_t = 0.0
        self.publish_errors = 0

    def _services(self, name):
        iox = self.iox
        lim = self.lim
        sname = iox.ServiceName.new(name)
        ps = (self.iox_node.service_builder(sname).publish_subscribe(iox.Slice[ctypes.c_uint8])
              .max_publishers(lim["max_publishers"]).max_subscribers(lim["max_subscribers"])
              .max_nodes(lim["max_nodes"]).subscriber_max_buffer_size(lim["subscriber_buffer"])
              .history_size(0).enable_safe_overflow(True).open_or_create())
        ev = (self.iox_node.service_builder(sname).event().event_id_max_value(0)
              .max_notifiers(lim["max_publishers"]).max_listeners(lim["max_subscribers"])
              .max_nodes(lim["max_nodes"]).open_or_create())
        return ps, ev

    # the clock -----------------------------------------------------------
    def deadline_ns(self, t):
        return max(round(self.epoch_ns + t / self.speed * 1e9), 0)

    def sim_now(self):
        return (time.monotonic_ns() - self.epoch_ns) * 1e-9 * self.speed

    # inputs --------------------------------------------------------------
    def _drain(self, inp, pending, last_tick):
        while True:
            s = inp.sub.receive()
            if s is None:
                return
            n = s.payload().number_of_elements
            raw = ctypes.string_at(s.payload_ptr, n)
            s.delete()
            try:
                env = self.codec.decode(raw)
            except ValueError as e:
                key = "version_mismatch" if "version" in str(e) else "malformed"
                inp.stats[key] += 1
                continue
            if env["run"] != self.run_tag:
                inp.stats["foreign"] += 1
                continue
            inp.stats["received"] += 1
            inp.ages.append((self.sim_now() - env["due"]) / self.speed * 1e6)
            if _applies_by(env["due"], last_tick, inp.at_ties):
                # the tick that should have applied it has run: from here
                # on this input may differ from sim (the summary says when)
                inp.stats["late"] += 1
                first = inp.stats["first_late_due_s"]
                inp.stats["first_late_due_s"] = env["due"] if first is None else min(first, env["due"])
            inp.newest_stamp = max(inp.newest_stamp, env["stamp"])
            pending.append((inp, env))

    def _await_direct(self, t, pending, last_tick):
        deadline = self.deadline_ns(t)
        # start-up gets a longer wait (a source may still be paging in)
        start = deadline - self.epoch_ns < self.plan["start_window_ns"]
        limit = deadline + self.plan["direct_wait_start_ns" if start else "direct_wait_ns"]
        for inp in self.inputs:
            d = inp.direct
            if not d:
                continue
            want = _latest_tick_before(d["period"], d["phase"], t, d["first_at_ties"])
            if want is None or inp.newest_stamp >= want - 1e-9:
                continue
            inp.stats["waited"] += 1
            while True:
                self._drain(inp, pending, last_tick)
                if inp.newest_stamp >= want - 1e-9:
                    break
                if time.monotonic_ns() >= limit or _stop.is_set():
                    inp.stats["wait_timeouts"] += 1
                    break
                time.sleep(20e-6)

    def _liveliness(self, t):
        for inp in self.inputs:
            if inp.deadline is None or inp.last_due is None:
                continue
            silent = t - inp.last_due
            if not inp.stale and silent > inp.deadline:
                inp.stale, inp.stale_since = True, t
                inp.stats["stale_events"] += 1
                self.node.on_stale(inp.port, True)
            elif inp.stale and silent <= inp.deadline:
                inp.stale = False
                inp.stats["stale_s"] += t - inp.stale_since
                self.node.on_stale(inp.port, False)

    # outputs -------------------------------------------------------------
    def _publish(self, t, outs):
        by_port = {o.port: o for o in self.outputs}
        for port, fields in (outs or {}).items():
            o = by_port.get(port)
            if o is None:
                raise RuntimeError(f"no output port `{port}` on this node")
            nums = {}
            for name, x in fields.items():
                xs = [float(v) for v in (x if isinstance(x, (list, tuple)) else
                      (x.ravel().tolist() if hasattr(x, "ravel") else [x]))]
                if not all(math.isfinite(v) for v in xs):
                    raise RuntimeError(f"output {port}.{name}: not finite")
                nums[name] = xs
            want = [f["name"] for f in o.message["fields"]]
            if sorted(nums) != sorted(want):
                raise RuntimeError(f"output {port}: fields {sorted(nums)}, declared {sorted(want)}")
            if o.message["kind"] not in self.codec.by_kind:
                nums = {n: nums[n] for n in want}  # in declared order
            raw = self.codec.encode(self.run_tag, o.seq, self.name, t, t, 0, o.message["kind"], nums)
            o.seq += 1
            try:
                sample = o.pub.loan_slice_uninit(len(raw))
                ctypes.memmove(sample.payload_ptr, raw, len(raw))
                sample.assume_init().send()
                o.notifier.notify()
                for bell, eid in o.bells:
                    bell.notify_with_custom_event_id(eid)
                o.sent += 1
            except Exception as e:  # noqa: BLE001  (counted, logged once)
                if self.publish_errors == 0:
                    print(f"publishing on {o.key}: {e}", file=sys.stderr)
                self.publish_errors += 1
            o.frames.write(struct.pack("<Id", len(raw), t) + raw)

    # the loop ------------------------------------------------------------
    def run(self):
        from . import Message, Start

        start = dict(self.plan)
        start["inputs"] = [i["port"] for i in self.plan["inputs"]]
        start["outputs"] = [{"port": o["port"], "kind": o["message"]["kind"],
                             "fields": o["message"]["fields"]} for o in self.plan["outputs"]]
        self.node.on_start(Start(start))
        for said in _apply_realtime(self.plan["realtime"]):
            print(f"{self.name}: {said}", file=sys.stderr, flush=True)
        spin_ns = int(self.plan["realtime"].get("spin_us", 0)) * 1000
        print("READY", flush=True)
        line = sys.stdin.readline().strip()
        if not line.startswith("START "):
            raise RuntimeError(f"expected `START <epoch_ns>`, got `{line}`")
        self.epoch_ns = int(line.split()[1])
        threading.Thread(target=_watch_stdin, daemon=True).start()
        cpu0 = time.thread_time()
        k = 0
        if self.plan["attempt"] > 0:  # a restarted node joins at the next tick
            k = max(0, math.ceil((self.sim_now() - self.phase) / self.period))
        pending = []
        exit_why = "duration"
        while True:
            t = self.phase + k * self.period
            if t >= self.duration:
                break
            if _stop.is_set() or os.getppid() == 1:
                exit_why = "signal" if _stop.is_set() else "launcher-gone"
                break
            deadline = self.deadline_ns(t)
            wait = (deadline - spin_ns - time.monotonic_ns()) * 1e-9
            if wait > 0:
                _stop.wait(wait)
                if _stop.is_set():
                    exit_why = "signal"
                    break
            while spin_ns and time.monotonic_ns() < deadline:
                pass
            woke = time.monotonic_ns()
            self.period_err_us.append((woke - self.deadline_ns(t)) / 1e3)
            if self.sim_now() - t > self.period:
                self.overruns += 1
            last_tick = t - self.period if k > 0 else -math.inf
            for inp in self.inputs:
                self._drain(inp, pending, last_tick)
            self._await_direct(t, pending, last_tick)
            pending.sort(key=lambda p: p[1]["due"])
            kept = []
            for inp, env in pending:
                if _applies_by(env["due"], t, inp.at_ties):
                    inp.last_due = env["due"] if inp.last_due is None else max(inp.last_due, env["due"])
                    env["input"] = inp.port
                    self.node.on_message(t, Message(env))
                else:
                    kept.append((inp, env))
            pending = kept
            self._liveliness(t)
            live = {p: m for p, m in self.node.inputs.items() if p not in self.node.stale}
            self._publish(t, self.node.on_tick(t, live))
            self.ticks += 1
            self.last_t = t
            k += 1
        self.loop_cpu = time.thread_time() - cpu0
        self.node.on_stop()
        self.finish(exit_why)

    def finish(self, exit_why):
        for inp in self.inputs:
            if inp.stale:
                inp.stats["stale_s"] += self.last_t - inp.stale_since
            inp.stats["age_beyond_due_us"] = _percentiles(inp.ages)
        for o in self.outputs:
            o.frames.close()
            if os.path.getsize(o.frames.name) == 0:
                os.remove(o.frames.name)  # nothing sent: no CSV, as lagnet's shell
        import resource

        report = {
            "node": self.name, "binary": "external-node", "exit": exit_why, "speed": self.speed,
            "ticks": self.ticks, "overruns": self.overruns,
            "period_error_us": _percentiles(self.period_err_us),
            "inputs": {i.port: i.stats for i in self.inputs},
            "outputs": {o.port: [o.key, o.sent] for o in self.outputs},
            "delivery_error_us": {}, "publish_errors": self.publish_errors,
            "last_t": self.last_t,
            "logic": {"transport": "bus", "ticks_answered": self.ticks},
            "cpu_s": time.process_time(), "loop_cpu_s": self.loop_cpu,
            "max_rss_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
            "realtime": _realtime_report(),
        }
        with open(self.plan["stats"], "w") as f:
            json.dump(report, f, indent=1)


def serve_on_bus(node, plan_path):
    """Run ``node`` as its own process of the run its plan describes."""
    with open(plan_path) as f:
        plan = json.load(f)
    if plan.get("protocol") != 1 or plan.get("op") != "bus":
        raise RuntimeError(f"{plan_path}: not a protocol-1 bus plan")
    BusNode(plan, node).run()
