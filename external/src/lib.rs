//! Kind `external`: a node whose logic is a program of its own, in any
//! language (Python first: `python/` in lagnet), speaking the node
//! protocol of `docs/protocol.md` over its standard input and output.
//!
//! ```toml
//! [nodes.controller]
//! kind = "external"
//! command = ["python/.venv/bin/python", "python/examples/mrrc_controller.py"]
//! rate = 200.0
//! inputs = { reference = "master/reference", state = "plant/state/rx" }
//! outputs = { wave = "wave", monitor = { kind = "mrrc_py", fields = { q_m = 2, v_m = 2 } } }
//! params = { b = 0.3, a_m = [-10.0, -10.0] }
//! ```
//!
//! Two modes, two registry entries on the one word `external` (selected
//! by `mode`):
//! - `mode = "rate"` (the default, [`ENTRY`]): a periodic node (`rate`);
//!   at each tick the program gets the messages that arrived since the
//!   last one, in the order lagnet applies them, and answers with what to
//!   publish.
//! - `mode = "event"` ([`EVENT_ENTRY`]): no loop; the program gets each
//!   message at its due time, one at a time in due order, and answers
//!   with what to publish then, stamped with that due time.
//!
//! lagnet's shell (a process of the run, or `sim`) owns everything a node
//! does on the bus (ports, deadlines, liveness, statistics, supervision);
//! the program owns the law. In `sim` the same program runs in lockstep
//! with virtual time, so a graph with an external node stays
//! deterministic.
//!
//! This crate spawns processes and reads pipes: it is a shell, not part of
//! the pure graph layer; the launcher registers it
//! (`lagnet_launch::main_with`, [`with_external`]).

use lagnet_graph::config::{ConfigError, Reader};
use lagnet_graph::graph::{Graph, InputKeys, NodeSpec};
use lagnet_graph::kind::{
    from_json, BusProgram, CheckCtx, Kind, KindEntry, KindSpec, ParseCtx, PortDecl, Select,
};
use lagnet_graph::msg::{Body, Envelope, FieldDecl, MessageDecl};
use lagnet_graph::node::{Emit, LoopTiming, NodeLogic};
use lagnet_graph::Registry;
use serde::{Deserialize, Serialize};
use serde_json::{json, Map, Value};
use std::any::Any;
use std::io::{BufRead, BufReader, Write};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};

/// The version of the node protocol (`docs/protocol.md`) this shell speaks.
pub const PROTOCOL: u32 = 1;

/// `kind = "external"` with a loop (`mode = "rate"`, the default).
pub static ENTRY: KindEntry = KindEntry {
    name: "external",
    kind: "external",
    select: Some(Select {
        field: "mode",
        value: "rate",
        default: true,
    }),
    binary: "external-node",
    periodic: true,
    parse: parse_rate,
    from_json: from_json::<ExternalSpec>,
    doc: "a node whose logic is a program in any language, ticked at its rate (docs/protocol.md)",
};

/// `kind = "external"`, `mode = "event"`: answers each message at its due
/// time.
pub static EVENT_ENTRY: KindEntry = KindEntry {
    name: "external-event",
    kind: "external",
    select: Some(Select {
        field: "mode",
        value: "event",
        default: false,
    }),
    binary: "external-node",
    periodic: false,
    parse: parse_event,
    from_json: from_json::<ExternalSpec>,
    doc:
        "a node whose logic is a program in any language, asked at every message (docs/protocol.md)",
};

/// `reg` with both external kinds (those it lacks).
pub fn with_external(reg: Registry) -> Registry {
    [&ENTRY, &EVENT_ENTRY]
        .into_iter()
        .fold(reg, |r, e| match r.kind(e.name) {
            Some(_) => r,
            None => r.with(e),
        })
}

/// One output port: its name and the message it carries.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OutputDecl {
    pub port: String,
    pub message: MessageDecl,
}

/// What a graph says about an external node.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExternalSpec {
    /// The program and its arguments (relative paths from the launcher's
    /// working directory).
    pub command: Vec<String>,
    /// Input ports in the order of the graph's `inputs` table, each a key
    /// or a list of keys.
    pub inputs: Vec<(String, bool)>,
    pub outputs: Vec<OutputDecl>,
    /// Handed to the program as they are (`start.params`).
    pub params: Value,
    /// `mode = "event"`: no loop, a request per message.
    #[serde(default)]
    pub event: bool,
    /// `transport = "bus"`: in `run` the program is the node's process and
    /// opens its ports itself (docs/protocol.md, "On the bus"); `sim`
    /// still drives it over the pipe. Default `"pipe"`: lagnet's shell is
    /// the process and speaks to the program over its standard streams.
    #[serde(default)]
    pub bus: bool,
}

fn parse_rate(r: &Reader, cx: &ParseCtx) -> Result<Kind, ConfigError> {
    parse(r, cx, false)
}

fn parse_event(r: &Reader, cx: &ParseCtx) -> Result<Kind, ConfigError> {
    if r.opt_f64("rate")?.is_some() {
        return Err(r.error(
            "rate",
            "an event-driven external node (mode = \"event\") has no loop: it answers each message at its due time (leave `rate` out, or use mode = \"rate\")",
        ));
    }
    if r.opt_f64("phase")?.is_some_and(|p| p != 0.0) {
        return Err(r.error("phase", "an event-driven node has no loop to shift"));
    }
    parse(r, cx, true)
}

fn parse(r: &Reader, _cx: &ParseCtx, event: bool) -> Result<Kind, ConfigError> {
    let command = r
        .opt_strings("command")?
        .ok_or_else(|| r.error("command", "missing (expected [\"program\", \"arg\", ...])"))?;
    if command.is_empty() || command[0].is_empty() {
        return Err(r.error("command", "needs the program to run"));
    }
    let mut inputs = Vec::new();
    if let Some(t) = r.opt_table("inputs")? {
        for k in t.keys() {
            inputs.push((k.clone(), t.is_array(&k)));
        }
    }
    let out = r.table("outputs")?;
    let mut outputs = Vec::new();
    for port in out.keys() {
        if !lagnet_graph::graph::valid_name(&port) {
            return Err(out.error(&port, "a port name: lowercase letters, digits, '_' or '-'"));
        }
        let message = if out.is_str(&port) {
            let kind = out.str(&port)?;
            MessageDecl::of_body(&kind).ok_or_else(|| {
                out.error(
                    &port,
                    format!("\"{kind}\" is not one of lagnet's messages (state, wave, torque, reference, ...); a message of your own is a table: {{ kind = \"...\", fields = {{ name = length, ... }} }}"),
                )
            })?
        } else {
            let m = out.table(&port)?;
            let kind = m.str("kind")?;
            if !lagnet_graph::msg::valid_field_name(&kind) {
                return Err(m.error(
                    "kind",
                    "a message type: 1-64 of a-z, 0-9, '_', from a letter",
                ));
            }
            if MessageDecl::of_body(&kind).is_some() {
                return Err(m.error(
                    "kind",
                    format!("\"{kind}\" is one of lagnet's messages: write `{port} = \"{kind}\"`"),
                ));
            }
            let f = m.table("fields")?;
            let mut fields = Vec::new();
            for name in f.keys() {
                if !lagnet_graph::msg::valid_field_name(&name) {
                    return Err(
                        f.error(&name, "a field name: 1-64 of a-z, 0-9, '_', from a letter")
                    );
                }
                let len = f.opt_u64(&name)?.unwrap_or(0) as usize;
                if len == 0 || len > 4096 {
                    return Err(f.error(&name, "the field's length: 1..=4096 numbers"));
                }
                fields.push(FieldDecl::vector(&name, Some(len)));
            }
            if fields.is_empty() || fields.len() > lagnet_graph::msg::MAX_FIELDS {
                return Err(m.error(
                    "fields",
                    format!("1 to {} fields", lagnet_graph::msg::MAX_FIELDS),
                ));
            }
            m.finish()?;
            MessageDecl { kind, fields }
        };
        outputs.push(OutputDecl { port, message });
    }
    out.finish()?;
    if outputs.is_empty() {
        return Err(r.error("outputs", "an external node publishes at least one port"));
    }
    if event && inputs.is_empty() {
        return Err(r.error(
            "inputs",
            "an event-driven external node answers messages: it needs at least one input",
        ));
    }
    let bus = match r.opt_str("transport")?.as_deref() {
        None | Some("pipe") => false,
        Some("bus") if event => {
            return Err(r.error(
                "transport",
                "\"bus\" is for nodes with a loop (mode = \"rate\"); an event-driven node speaks over the pipe",
            ))
        }
        Some("bus") => true,
        Some(other) => {
            return Err(r.error(
                "transport",
                format!("\"{other}\": expected \"pipe\" (lagnet's shell is the process, the default) or \"bus\" (the program opens its own ports)"),
            ))
        }
    };
    let params = r.opt_json("params")?.unwrap_or_else(|| json!({}));
    if !params.is_object() {
        return Err(r.error("params", "a table"));
    }
    Ok(Kind::new(ExternalSpec {
        command,
        inputs,
        outputs,
        params,
        event,
        bus,
    }))
}

impl KindSpec for ExternalSpec {
    fn entry(&self) -> &'static KindEntry {
        if self.event {
            &EVENT_ENTRY
        } else {
            &ENTRY
        }
    }
    fn outputs(&self, node: &str) -> Vec<(String, String)> {
        self.outputs
            .iter()
            .map(|o| (o.port.clone(), format!("{node}/{}", o.port)))
            .collect()
    }
    fn input_ports(&self) -> Vec<PortDecl> {
        self.inputs
            .iter()
            .map(|(p, many)| PortDecl::named(p.clone(), *many))
            .collect()
    }
    fn output_message(&self, port: &str) -> Option<MessageDecl> {
        self.outputs
            .iter()
            .find(|o| o.port == port)
            .map(|o| o.message.clone())
    }
    /// An output carrying lagnet's wave is the sending end of a wave line.
    fn wave_outputs(&self) -> Vec<String> {
        self.outputs
            .iter()
            .filter(|o| matches!(o.message.kind.as_str(), "wave" | "teleop_wave"))
            .map(|o| o.port.clone())
            .collect()
    }
    fn bus_program(&self) -> Option<BusProgram<'_>> {
        self.bus.then_some(BusProgram {
            command: &self.command,
            params: &self.params,
        })
    }
    fn check(&self, me: &NodeSpec, cx: &CheckCtx) -> Result<(), ConfigError> {
        if self.bus && me.process.is_some() {
            return Err(cx.table.error(
                "process",
                "a node with transport = \"bus\" is its program's own process; it cannot share one",
            ));
        }
        for (p, keys) in &me.inputs {
            if let InputKeys::Many(ks) = keys {
                if ks.is_empty() {
                    return Err(cx.table.error("inputs", format!("{p}: an empty list")));
                }
            }
        }
        Ok(())
    }
    fn build(&self, me: &NodeSpec, _g: &Graph) -> Result<Box<dyn NodeLogic>, String> {
        ExternalLogic::start(me, self).map(|l| Box::new(l) as Box<dyn NodeLogic>)
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
}

/// The running program and the protocol's state.
pub struct ExternalLogic {
    node: String,
    /// The loop, `None` for an event-driven node.
    timing: Option<LoopTiming>,
    outputs: Vec<OutputDecl>,
    /// Input index -> port name (`p` or `p[i]`).
    input_names: Vec<String>,
    child: Child,
    to: ChildStdin,
    from: BufReader<ChildStdout>,
    /// Messages applied since the last tick, as the protocol writes them.
    pending: Vec<Value>,
    /// Event-driven: the messages still to answer, by (due, input,
    /// arrival).
    queued: std::collections::BTreeMap<(OrdF64, usize, u64), Value>,
    arrivals: u64,
    /// Inputs that went stale or came back since the last tick.
    stale: Map<String, Value>,
    line: String,
    fault: Option<String>,
    ticks: u64,
}

impl ExternalLogic {
    fn start(me: &NodeSpec, spec: &ExternalSpec) -> Result<Self, String> {
        let timing = (!spec.event).then(|| LoopTiming::of(me));
        let mut cmd = Command::new(&spec.command[0]);
        cmd.args(&spec.command[1..])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit());
        // the program dies with the process that drives it
        // SAFETY: prctl is async-signal-safe; nothing else runs between
        // fork and exec.
        unsafe {
            use std::os::unix::process::CommandExt;
            cmd.pre_exec(|| {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
                Ok(())
            });
        }
        let mut child = cmd.spawn().map_err(|e| {
            format!(
                "node {}: cannot start {:?}: {e} (command = {:?})",
                me.name, spec.command[0], spec.command
            )
        })?;
        let to = child.stdin.take().ok_or("no stdin of the program")?;
        let from = BufReader::new(child.stdout.take().ok_or("no stdout of the program")?);
        let input_names = me.input_keys().into_iter().map(|(p, _)| p).collect();
        let mut l = Self {
            node: me.name.clone(),
            timing,
            outputs: spec.outputs.clone(),
            input_names,
            child,
            to,
            from,
            pending: Vec::new(),
            queued: std::collections::BTreeMap::new(),
            arrivals: 0,
            stale: Map::new(),
            line: String::new(),
            fault: None,
            ticks: 0,
        };
        let start = json!({
            "op": "start",
            "protocol": PROTOCOL,
            "node": me.name,
            "mode": if spec.event { "event" } else { "rate" },
            "period": timing.map(|t| t.period),
            "phase": timing.map(|t| t.phase),
            "params": spec.params,
            "inputs": l.input_names,
            "outputs": spec.outputs.iter().map(|o| json!({
                "port": o.port,
                "kind": o.message.kind,
                "fields": o.message.fields.iter().map(|f| json!({"name": f.name, "len": f.len})).collect::<Vec<_>>(),
            })).collect::<Vec<_>>(),
        });
        let reply = l
            .ask(&start)
            .map_err(|e| format!("node {}: at the start: {e}", me.name))?;
        if reply["op"] != "ready" {
            let _ = l.child.kill();
            return Err(format!(
                "node {}: the program answered the start with {reply} (expected {{\"op\": \"ready\"}})",
                me.name
            ));
        }
        Ok(l)
    }

    /// Write one line, read one line back.
    fn ask(&mut self, v: &Value) -> Result<Value, String> {
        let mut text = v.to_string();
        text.push('\n');
        self.to
            .write_all(text.as_bytes())
            .and_then(|()| self.to.flush())
            .map_err(|e| format!("writing to the program: {e}"))?;
        self.line.clear();
        let n = self
            .from
            .read_line(&mut self.line)
            .map_err(|e| format!("reading from the program: {e}"))?;
        if n == 0 {
            let status = self.child.try_wait().ok().flatten();
            return Err(match status {
                Some(s) => format!("the program ended ({s}) without answering"),
                None => "the program closed its output without answering".into(),
            });
        }
        serde_json::from_str(&self.line).map_err(|e| {
            format!(
                "the program wrote a line that is not JSON ({e}): {}",
                self.line.trim_end()
            )
        })
    }

    /// The bodies of a reply's `outputs` (`{port: {field: [numbers]}}`).
    fn bodies(&self, reply: &Value) -> Result<Vec<(usize, Body)>, String> {
        if reply["op"] != "emit" {
            return Err(format!("expected {{\"op\": \"emit\", ...}}, got {reply}"));
        }
        let Some(outs) = reply.get("outputs") else {
            return Ok(Vec::new());
        };
        let outs = outs.as_object().ok_or("`outputs` is not an object")?;
        let mut v = Vec::with_capacity(outs.len());
        for (port, fields) in outs {
            let i = self
                .outputs
                .iter()
                .position(|o| o.port == *port)
                .ok_or_else(|| format!("no output port `{port}` on this node"))?;
            let decl = &self.outputs[i].message;
            let fields = fields
                .as_object()
                .ok_or_else(|| format!("output {port}: not an object of fields"))?;
            let mut named = Vec::with_capacity(fields.len());
            for (name, x) in fields {
                let nums = match x {
                    Value::Number(n) => vec![n.as_f64().unwrap_or(f64::NAN)],
                    Value::Array(a) => a
                        .iter()
                        .map(|e| {
                            e.as_f64()
                                .ok_or_else(|| format!("output {port}.{name}: {e} is not a number"))
                        })
                        .collect::<Result<Vec<f64>, String>>()?,
                    other => {
                        return Err(format!(
                            "output {port}.{name}: {other} is not a number or a list of numbers"
                        ))
                    }
                };
                if let Some(bad) = nums.iter().find(|x| !x.is_finite()) {
                    return Err(format!("output {port}.{name}: {bad} is not finite"));
                }
                if let Some(f) = decl.fields.iter().find(|f| f.name == *name) {
                    if let Some(len) = f.len.filter(|_| !f.scalar) {
                        if nums.len() != len {
                            return Err(format!(
                                "output {port}.{name}: {} numbers, declared {len}",
                                nums.len()
                            ));
                        }
                    }
                }
                named.push((name.clone(), nums));
            }
            let body =
                Body::from_named(&decl.kind, named).map_err(|e| format!("output {port}: {e}"))?;
            if let Body::Fields { fields, .. } = &body {
                for d in &decl.fields {
                    if !fields.iter().any(|f| f.name == d.name) {
                        return Err(format!("output {port}: field {} missing", d.name));
                    }
                }
                if fields.len() != decl.fields.len() {
                    return Err(format!(
                        "output {port}: fields {:?}, declared {:?}",
                        fields.iter().map(|f| &f.name).collect::<Vec<_>>(),
                        decl.fields.iter().map(|f| &f.name).collect::<Vec<_>>()
                    ));
                }
            }
            v.push((i, body));
        }
        Ok(v)
    }

    fn fail(&mut self, why: String) {
        if self.fault.is_none() {
            self.fault = Some(why);
            let _ = self.child.kill();
        }
    }
}

/// A due time as a key of the event queue (due times are finite: the
/// shell refuses non-finite stamps before a logic sees them).
#[derive(Debug, Clone, Copy, PartialEq)]
struct OrdF64(f64);
impl Eq for OrdF64 {}
impl PartialOrd for OrdF64 {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for OrdF64 {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        self.0.total_cmp(&o.0)
    }
}

/// A message as the protocol writes it to the program.
pub fn message_json(input: &str, env: &Envelope) -> Value {
    let mut fields = Map::new();
    for (name, v) in env.body.fields() {
        fields.insert(name.to_string(), json!(v));
    }
    json!({
        "input": input,
        "seq": env.seq,
        "sender": &*env.sender,
        "stamp": env.stamp,
        "due": env.due,
        "kind": env.body.kind(),
        "fields": fields,
    })
}

impl NodeLogic for ExternalLogic {
    fn timing(&self) -> Option<LoopTiming> {
        self.timing
    }
    fn on_message(&mut self, _now: f64, input: usize, env: &Envelope) -> Result<(), String> {
        let name = self
            .input_names
            .get(input)
            .ok_or_else(|| format!("no input {input}"))?;
        let m = message_json(name, env);
        if self.timing.is_some() {
            self.pending.push(m);
        } else {
            // answered at its due time, after everything due before it
            // (from any input); at equal dues in input order, then in the
            // order of arrival, which `sim` and a process share
            self.arrivals += 1;
            self.queued
                .insert((OrdF64(env.due), input, self.arrivals), m);
        }
        Ok(())
    }
    fn next_due(&self) -> Option<f64> {
        self.queued.keys().next().map(|(d, _, _)| d.0)
    }
    /// Answer every message due by `now`, one request each, in due order;
    /// what the program publishes in answer to a message due at d is
    /// stamped d (in `sim` this runs at exactly d).
    fn on_due(&mut self, now: f64, out: &mut Vec<Emit>) {
        while let Some(entry) = self.queued.first_entry() {
            if self.fault.is_some() || entry.key().0 .0 > now {
                return;
            }
            let ((due, _, _), m) = entry.remove_entry();
            let req = json!({"op": "message", "t": due.0, "message": m});
            match self.ask(&req).and_then(|r| self.bodies(&r)) {
                Ok(v) => {
                    self.ticks += 1;
                    out.extend(v.into_iter().map(|(port, body)| Emit::Stamped {
                        port,
                        body,
                        stamp: due.0,
                    }));
                }
                Err(e) => self.fail(format!("message due at t = {}: {e}", due.0)),
            }
        }
    }
    /// Nothing ahead of due: a message from another input, due earlier,
    /// may still be on its way, and the program must see them in order.
    fn max_lead(&self) -> f64 {
        0.0
    }
    fn on_stale(&mut self, input: usize, stale: bool) {
        if let Some(name) = self.input_names.get(input) {
            self.stale.insert(name.clone(), Value::Bool(stale));
        }
    }
    fn on_tick(&mut self, now: f64, out: &mut Vec<Emit>) {
        if self.fault.is_some() {
            return;
        }
        let mut tick = json!({
            "op": "tick",
            "t": now,
            "messages": std::mem::take(&mut self.pending),
        });
        if !self.stale.is_empty() {
            tick["stale"] = Value::Object(std::mem::take(&mut self.stale));
        }
        let bodies = self.ask(&tick).and_then(|r| self.bodies(&r));
        match bodies {
            Ok(v) => {
                self.ticks += 1;
                out.extend(v.into_iter().map(|(port, body)| Emit::Body { port, body }));
            }
            Err(e) => self.fail(format!("tick at t = {now}: {e}")),
        }
    }
    fn fault(&self) -> Option<String> {
        self.fault
            .as_ref()
            .map(|f| format!("external node {}: {f}", self.node))
    }
    fn finish(&mut self) {
        if self.fault.is_none() {
            let _ = writeln!(self.to, "{}", json!({"op": "stop"}));
            let _ = self.to.flush();
        }
        // a program that does not end within 2 s of `stop` is killed
        for _ in 0..200 {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
    fn report(&self) -> Value {
        let answered = if self.timing.is_some() {
            "ticks_answered"
        } else {
            "messages_answered"
        };
        let mut m = Map::new();
        m.insert(answered.into(), json!(self.ticks));
        m.insert("fault".into(), json!(self.fault));
        Value::Object(m)
    }
}

impl Drop for ExternalLogic {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
        }
        let _ = self.child.wait();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use lagnet_graph::sim::{SimSink, Simulator};
    use lagnet_graph::Registry;

    fn reg() -> Registry {
        with_external(lagnet::kinds::builtin())
    }

    /// A reference source and an external node that answers with a shell
    /// script (no Python needed), written to a file (a graph's strings
    /// take `{...}` as expressions).
    fn graph(script: &str, outputs: &str) -> Result<Scripted, String> {
        graph_with(script, outputs, "rate = 100.0\nphase = 0.5")
    }

    /// A test's graph and the script file its external node runs, removed
    /// with it (nothing of a test is left in the temporary directory).
    #[derive(Debug)]
    struct Scripted {
        graph: Graph,
        file: std::path::PathBuf,
    }

    impl std::ops::Deref for Scripted {
        type Target = Graph;
        fn deref(&self) -> &Graph {
            &self.graph
        }
    }

    impl Drop for Scripted {
        fn drop(&mut self) {
            let _ = std::fs::remove_file(&self.file);
        }
    }

    /// [`graph`] with the external node's loop lines (`rate`, `mode`, ...).
    fn graph_with(script: &str, outputs: &str, lines: &str) -> Result<Scripted, String> {
        use std::sync::atomic::{AtomicUsize, Ordering};
        static N: AtomicUsize = AtomicUsize::new(0);
        let file = std::env::temp_dir().join(format!(
            "lagnet-external-test-{}-{}.sh",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        ));
        std::fs::write(&file, script).unwrap();
        let script = file.display();
        let src = format!(
            r#"
[scenario]
name = "t"
duration = 0.05

[nodes.master]
kind = "master"
rate = 100.0
[[nodes.master.schedule]]
at = 0.0
q_d = [1.0, 2.0]

[nodes.ext]
kind = "external"
command = ["sh", "{script}"]
{lines}
inputs = {{ r = "master/reference" }}
outputs = {outputs}
params = {{ gain = 2.0, name = "x", list = [1, 2] }}
"#
        );
        match Graph::from_toml(&reg(), "t.toml", &src, &[]) {
            Ok(graph) => Ok(Scripted { graph, file }),
            Err(e) => {
                let _ = std::fs::remove_file(&file);
                Err(e.to_string())
            }
        }
    }

    const ANSWER: &str = r#"while read l; do case "$l" in *start*) echo "{\"op\":\"ready\"}";; *tick*) echo "{\"op\":\"emit\",\"outputs\":{\"y\":{\"tau\":[1.5, -2]}}}";; *) exit 0;; esac; done"#;

    #[derive(Default)]
    struct Sink(Vec<(String, Envelope)>);
    impl SimSink for Sink {
        fn published(&mut self, node: &str, _p: &str, _k: &str, _now: f64, env: &Envelope) {
            self.0.push((node.to_string(), env.clone()));
        }
        fn refused(&mut self, _n: &str, _p: &str, _w: &str) {}
    }

    #[test]
    fn sim_drives_the_program_in_lockstep_and_publishes_what_it_answers() {
        let g = graph(ANSWER, r#"{ y = "torque" }"#).unwrap();
        let spec = g.node("ext").unwrap().kind.get::<ExternalSpec>().unwrap();
        assert_eq!(spec.params["gain"], 2.0);
        assert_eq!(spec.inputs, vec![("r".to_string(), false)]);
        let mut sim = Simulator::new(&g).unwrap();
        let mut sink = Sink::default();
        sim.run(g.duration, &mut sink);
        assert!(sim.fault.is_none(), "{:?}", sim.fault);
        let ext: Vec<&Envelope> = sink
            .0
            .iter()
            .filter(|(n, _)| n == "ext")
            .map(|(_, e)| e)
            .collect();
        // ticks at 5, 15, 25, 35, 45 ms
        assert_eq!(ext.len(), 5);
        assert_eq!(
            ext[0].body,
            Body::Torque {
                tau: vec![1.5, -2.0]
            }
        );
        assert!((ext[0].stamp - 0.005).abs() < 1e-12);
        // the script file goes with the graph
        let file = g.file.clone();
        assert!(file.exists());
        drop(g);
        assert!(!file.exists(), "{} left behind", file.display());
    }

    #[test]
    fn a_program_that_breaks_the_protocol_is_a_fault_that_stops_sim() {
        let garbage = r#"while read l; do case "$l" in *start*) echo "{\"op\":\"ready\"}";; *) echo nonsense;; esac; done"#;
        let g = graph(garbage, r#"{ y = "torque" }"#).unwrap();
        let mut sim = Simulator::new(&g).unwrap();
        sim.run(g.duration, &mut Sink::default());
        let f = sim.fault.expect("a fault");
        assert!(f.contains("ext") && f.contains("not JSON"), "{f}");
        // a program that is not there: refused when the logic is built
        let g = graph("exit 0", r#"{ y = "torque" }"#).unwrap();
        let e = Simulator::new(&g).err().expect("refused");
        assert!(e.contains("start"), "{e}");
        // an answer on a port the node does not have, or missing a field
        for (answer, why) in [
            (
                r#"{\"op\":\"emit\",\"outputs\":{\"z\":{}}}"#,
                "no output port `z`",
            ),
            (
                r#"{\"op\":\"emit\",\"outputs\":{\"y\":{}}}"#,
                "needs field tau",
            ),
        ] {
            let s = format!(
                r#"while read l; do case "$l" in *start*) echo "{{\"op\":\"ready\"}}";; *) echo "{answer}";; esac; done"#
            );
            let g = graph(&s, r#"{ y = "torque" }"#).unwrap();
            let mut sim = Simulator::new(&g).unwrap();
            sim.run(g.duration, &mut Sink::default());
            let f = sim.fault.expect("a fault");
            assert!(f.contains(why), "{f}");
        }
    }

    /// Answers every `message` request with a torque whose tau is its `t`.
    const ECHO_T: &str = r#"while read l; do case "$l" in *start*) echo "{\"op\":\"ready\"}";; *\"op\":\"message\"*) t=${l#*\"t\":}; t=${t%%,*}; echo "{\"op\":\"emit\",\"outputs\":{\"y\":{\"tau\":[$t]}}}";; *) exit 0;; esac; done"#;

    #[test]
    fn an_event_driven_program_answers_each_message_at_its_due_time() {
        let g = graph_with(ECHO_T, r#"{ y = "torque" }"#, r#"mode = "event""#).unwrap();
        let n = g.node("ext").unwrap();
        assert_eq!(n.kind.spec().entry().name, "external-event");
        assert!(!n.kind.spec().entry().periodic);
        let mut sim = Simulator::new(&g).unwrap();
        let mut sink = Sink::default();
        sim.run(g.duration, &mut sink);
        assert!(sim.fault.is_none(), "{:?}", sim.fault);
        let from = |who: &str| -> Vec<Envelope> {
            sink.0
                .iter()
                .filter(|(n, _)| n == who)
                .map(|(_, e)| e.clone())
                .collect()
        };
        let (refs, ext) = (from("master"), from("ext"));
        // one answer per reference (ticks at 0, 10, ..., 40 ms), stamped
        // with the reference's due time, which the program was told as `t`
        assert_eq!(refs.len(), 5);
        assert_eq!(ext.len(), refs.len());
        for (r, e) in refs.iter().zip(&ext) {
            assert_eq!(e.stamp, r.due);
            assert_eq!(e.body, Body::Torque { tau: vec![r.due] });
        }
        // a program that breaks the protocol in event mode stops sim too
        let g = graph_with(
            r#"while read l; do case "$l" in *start*) echo "{\"op\":\"ready\"}";; *) echo nonsense;; esac; done"#,
            r#"{ y = "torque" }"#,
            r#"mode = "event""#,
        )
        .unwrap();
        let mut sim = Simulator::new(&g).unwrap();
        sim.run(g.duration, &mut Sink::default());
        let f = sim.fault.expect("a fault");
        assert!(
            f.contains("not JSON") && f.contains("message due at"),
            "{f}"
        );
    }

    #[test]
    fn the_mode_is_checked_with_its_field() {
        for (lines, why) in [
            ("mode = \"event\"\nrate = 10.0", "has no loop"),
            ("mode = \"events\"", "unknown external mode \"events\""),
            ("mode = \"rate\"", "rate`: missing"),
            ("rate = 10.0\ntransport = \"tcp\"", "expected \"pipe\""),
            (
                "mode = \"event\"\ntransport = \"bus\"",
                "for nodes with a loop",
            ),
            (
                "rate = 10.0\ntransport = \"bus\"\nprocess = \"shared\"",
                "cannot share one",
            ),
        ] {
            let e = graph_with(ECHO_T, r#"{ y = "torque" }"#, lines).unwrap_err();
            assert!(e.contains(why) && e.starts_with("t.toml:"), "{lines}: {e}");
        }
    }

    #[test]
    fn a_bus_node_names_its_program_and_sim_still_drives_it_over_the_pipe() {
        let g = graph_with(
            ANSWER,
            r#"{ y = "torque" }"#,
            "rate = 100.0\ntransport = \"bus\"",
        )
        .unwrap();
        let spec = g.node("ext").unwrap().kind.spec();
        assert_eq!(spec.bus_program().unwrap().command[0], "sh");
        let mut sim = Simulator::new(&g).unwrap();
        let mut sink = Sink::default();
        sim.run(g.duration, &mut sink);
        assert!(sim.fault.is_none(), "{:?}", sim.fault);
        assert_eq!(sink.0.iter().filter(|(n, _)| n == "ext").count(), 5);
        // the default is the pipe: no program of its own in `run`
        let g = graph(ANSWER, r#"{ y = "torque" }"#).unwrap();
        assert!(g.node("ext").unwrap().kind.spec().bus_program().is_none());
    }

    #[test]
    fn an_external_node_is_refused_with_its_field_when_misdeclared() {
        for (outputs, why) in [
            (r#"{ y = "torcque" }"#, "not one of lagnet's messages"),
            (
                r#"{ y = { kind = "wave", fields = { w = 1 } } }"#,
                "is one of lagnet's messages",
            ),
            (
                r#"{ y = { kind = "mine", fields = { w = 0 } } }"#,
                "the field's length",
            ),
            (
                r#"{ y = { kind = "Mine", fields = { w = 1 } } }"#,
                "a message type",
            ),
            ("{}", "at least one port"),
        ] {
            let e = graph(ANSWER, outputs).unwrap_err();
            assert!(
                e.contains(why) && e.starts_with("t.toml:"),
                "{outputs}: {e}"
            );
        }
        // its own message, declared, is what `check` validates figures by
        let g = graph(ANSWER, r#"{ y = { kind = "mine", fields = { u = 2 } } }"#).unwrap();
        let m = lagnet_graph::graph::message_on(&g.nodes, "ext/y").unwrap();
        assert!(m.check_column("u[1]").is_ok());
        assert!(m.check_column("u[2]").is_err());
    }
}
