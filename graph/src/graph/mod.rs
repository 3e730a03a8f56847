//! The launch-file schema: a graph of nodes and the keys that connect them.
//!
//! A graph file is TOML with a `[scenario]` table, optional `[supervision]`,
//! `[metrics]`, `[vars]` and `[[figures]]` tables, and one `[nodes.<name>]`
//! table per node (or per template of nodes, see [`expand`]).
//! [`Graph::from_toml`] expands templates, applies `--set` overrides and
//! validates everything before anything is started — shapes, units, wiring,
//! dimensions and the stability conditions of the laws — and every error
//! names the file, line and field (and, inside a template, the index).
//!
//! What a node table may say beyond `kind`, `rate`, `phase`, `inputs` and `process`
//! is the business of its kind, found through the [`Registry`] the caller
//! hands over: this module names no kind. The network's routes are edges of
//! the graph ([`routes`]).
//!
//! Keys are written relative to the run (`plant/state`); on the transport
//! they become `lagnet/<run>/plant/state`.

pub mod expand;
pub mod figures;
pub mod hosts;
pub mod hosts_spec;
pub mod model;
pub mod names;
pub mod net_bounds;
pub mod network_ends;
pub mod networks;
pub mod policy;
pub mod realtime;
pub mod routes;

pub use crate::net::route::Route;
pub use figures::*;
pub use model::*;
pub use names::*;
pub use policy::*;
pub use routes::{exact_delay_to, is_network, message_on, routes_into, Edge, EdgePorts};

use crate::config::{apply_override_as, parse_toml, ConfigError, FileReader, Item, Reader, Val};
use crate::kind;
use crate::passivity::Remedy;
use crate::registry::Registry;
use policy::{exit_policy, restart_limits};
use std::collections::BTreeMap;
use std::sync::OnceLock;

/// The longest run a graph may ask for, simulated or wall-clock seconds
/// (about 116 days): beyond it the clock's nanosecond arithmetic would
/// overflow long before the run could end.
pub const MAX_DURATION_S: f64 = 1e7;
/// Speed factors (simulated seconds per wall second) a run may take.
pub const SPEED_RANGE: (f64, f64) = (1e-3, 1e3);
/// The fastest loop a node may run (simulated Hz).
pub const MAX_RATE_HZ: f64 = 1e5;

/// A number for an error message: plain, or in exponent form when huge or
/// tiny (1e300 rather than three hundred digits).
pub fn show(x: f64) -> String {
    if x != 0.0 && x.is_finite() && !(1e-3..1e7).contains(&x.abs()) {
        format!("{x:e}")
    } else {
        format!("{x}")
    }
}

/// A run's simulated duration: (0, MAX_DURATION_S] s.
pub fn check_duration(d: f64) -> Result<(), String> {
    if d.is_finite() && d > 0.0 && d <= MAX_DURATION_S {
        Ok(())
    } else {
        Err(format!("{} s: expected (0, {MAX_DURATION_S}] s", show(d)))
    }
}

/// A run's speed factor, and the wall time it makes of `duration`.
pub fn check_speed(speed: f64, duration: f64) -> Result<(), String> {
    let (lo, hi) = SPEED_RANGE;
    if !(speed.is_finite() && (lo..=hi).contains(&speed)) {
        return Err(format!(
            "{}: expected a speed factor in [{lo}, {hi}]",
            show(speed)
        ));
    }
    if duration / speed > MAX_DURATION_S {
        return Err(format!(
            "{} s at speed {} is {} s of wall time (at most {MAX_DURATION_S} s)",
            show(duration),
            show(speed),
            show(duration / speed)
        ));
    }
    Ok(())
}

/// The shortest default input deadline in wall seconds (see
/// [`Graph::input_deadlines`]).
pub const DEADLINE_WALL_FLOOR_S: f64 = 0.1;

/// Top-level tables of a graph file.
pub const TOP_LEVEL: &[&str] = &[
    "scenario",
    "supervision",
    "verdict",
    "metrics",
    "nodes",
    "figures",
    "vars",
    "passivity",
    "realtime",
    "networks",
];

impl Graph {
    pub fn node(&self, name: &str) -> Option<&NodeSpec> {
        self.nodes.iter().find(|n| n.name == name)
    }

    /// The deadline of each input of `node` (in input order; None: never
    /// stale). A port named in the node's `deadlines` takes that value (0:
    /// none). Otherwise: three times the slowest of the reader's period,
    /// the source's period and the route's hold period, plus twice the
    /// route's jitter margin (its bound for uniform jitter, 3 sigma for the
    /// others), and never less than 0.1 s of wall time at the run's speed
    /// (a loaded machine's scheduling hiccups are not a fault: at speed 10
    /// a 1 kHz loop would otherwise be stale after 0.3 ms of wall time);
    /// none for an event-driven reader or source, and none for a route
    /// configured to lose samples (losses are the experiment there; give
    /// the deadline explicitly to watch such a route).
    pub fn input_deadlines(&self, node: &NodeSpec) -> Vec<Option<f64>> {
        let reader = node.period();
        node.input_keys()
            .iter()
            .map(|(port, key)| {
                let base = port.split('[').next().unwrap_or(port);
                if let Some(d) = node.deadlines.get(base) {
                    return (*d > 0.0).then_some(*d);
                }
                let reader = reader?;
                let route = self.route_into(key).map(|e| e.route);
                let origin = self.origin_of(key)?;
                let src = self.publisher_of(&origin)?.0.period()?;
                let mut slowest = reader.max(src);
                let mut margin = 0.0;
                if let Some(r) = route {
                    if r.imp.loss != crate::net::LossModel::None {
                        return None;
                    }
                    if let Some(h) = r.imp.hold_rate {
                        slowest = slowest.max(1.0 / h);
                    }
                    margin = 2.0 * r.imp.jitter_margin();
                }
                Some((3.0 * slowest + margin).max(DEADLINE_WALL_FLOOR_S * self.speed))
            })
            .collect()
    }

    /// Readers of the busiest key: what the transport sizes every key's
    /// subscriber slots (and shared memory) for.
    pub fn max_fan_out(&self) -> usize {
        let mut readers: BTreeMap<String, usize> = BTreeMap::new();
        for n in &self.nodes {
            for (_, k) in n.input_keys() {
                *readers.entry(k).or_default() += 1;
            }
        }
        readers.into_values().max().unwrap_or(0)
    }

    /// The event-driven readers of `key` (nodes of a kind with no loop,
    /// which act on each arrival): `(node, input index of key, number of
    /// inputs)`, one entry per input that reads the key (a channel with
    /// several routes from one key, as when every agent senses one agent
    /// through its own route, has several). Periodic readers are absent:
    /// they read at their ticks, and so are event-driven nodes that poll
    /// their inputs ([`crate::node::polls_inputs`]).
    pub fn event_readers_of(&self, key: &str) -> Vec<(String, usize, usize)> {
        let mut out = Vec::new();
        for n in self.nodes.iter().filter(|n| {
            !n.kind.spec().entry().periodic && !crate::node::polls_inputs(n, self.speed)
        }) {
            let ins = n.input_keys();
            for (i, (_, k)) in ins.iter().enumerate() {
                if k == key {
                    out.push((n.name.clone(), i, ins.len()));
                }
            }
        }
        out
    }

    /// Parse, apply `--set` overrides, and validate a graph file that
    /// references no other file, with the kinds `reg` knows.
    pub fn from_toml(
        reg: &Registry,
        path: &str,
        src: &str,
        overrides: &[String],
    ) -> Result<Graph, ConfigError> {
        Self::from_toml_with_files(reg, path, src, overrides, &|f: &str| {
            Err(format!("cannot read {f}: no file access here"))
        })
    }

    /// As [`Graph::from_toml`], with `read` giving the text of files the
    /// graph references (delay traces), by the path written in the graph.
    pub fn from_toml_with_files(
        reg: &Registry,
        path: &str,
        src: &str,
        overrides: &[String],
        read: &FileReader,
    ) -> Result<Graph, ConfigError> {
        let root = expanded_tree(path, src, overrides)?;
        let mut g = build(&root, read, reg)?;
        g.source_file = path.to_string();
        g.overrides = overrides.to_vec();
        Ok(g)
    }

    /// A graph as validated and written to `graph.resolved.json`, its
    /// nodes' kinds looked up in `reg`.
    pub fn from_json(reg: &Registry, text: &str) -> Result<Graph, String> {
        reg.scope(|| serde_json::from_str::<Graph>(text))
            .map_err(|e| e.to_string())
    }

    /// [`Graph::from_json`] of a JSON value.
    pub fn from_json_value(reg: &Registry, v: serde_json::Value) -> Result<Graph, String> {
        reg.scope(|| serde_json::from_value::<Graph>(v))
            .map_err(|e| e.to_string())
    }
}

/// The located tree of a graph file after template expansion, with every
/// `--set` applied: an override that names a table of the file as written
/// (a template, `vars`, `scenario`) is applied before expansion, one that
/// names an expanded node (`vehicle3.q0=[...]`) after it.
pub fn expanded_tree(path: &str, src: &str, overrides: &[String]) -> Result<Item, ConfigError> {
    let mut root = parse_toml(path, src)?;
    let resolve = |o: &str| {
        // `--set controller.b=0.3` is short for `--set nodes.controller.b=0.3`.
        let first = o.split(['.', '=']).next().unwrap_or_default();
        if TOP_LEVEL.contains(&first) {
            o.to_string()
        } else {
            format!("nodes.{o}")
        }
    };
    let names_existing = |root: &Item, resolved: &str| -> bool {
        let mut parts = resolved.split(['.', '=']);
        let (top, node) = (parts.next(), parts.next());
        if top != Some("nodes") {
            return true;
        }
        let Val::Table(t) = &root.val else {
            return true;
        };
        match (t.get("nodes"), node) {
            (
                Some(Item {
                    val: Val::Table(nodes),
                    ..
                }),
                Some(n),
            ) => nodes.contains_key(n),
            _ => true,
        }
    };
    let mut late = Vec::new();
    for o in overrides {
        let r = resolve(o);
        if names_existing(&root, &r) {
            apply_override_as(&mut root, &r, o)?;
        } else {
            late.push((r, o.clone()));
        }
    }
    expand::expand(&mut root)?;
    for (r, o) in late {
        if !names_existing(&root, &r) {
            let node = r.split(['.', '=']).nth(1).unwrap_or_default().to_string();
            return Err(ConfigError {
                origin: crate::config::Origin::Override(o),
                field: String::new(),
                message: format!(
                    "no node named `{node}` in the graph, even after expanding its templates"
                ),
            });
        }
        apply_override_as(&mut root, &r, &o)?;
    }
    Ok(root)
}

/// Sort key that orders the digit runs of a name by value.
fn natural_key(s: &str) -> Vec<(String, u64)> {
    let mut out = Vec::new();
    let mut text = String::new();
    let mut num: Option<u64> = None;
    for c in s.chars() {
        match (c.to_digit(10), num) {
            (Some(d), Some(n)) => num = Some(n.saturating_mul(10).saturating_add(d as u64)),
            (Some(d), None) => num = Some(d as u64),
            (None, Some(n)) => {
                out.push((std::mem::take(&mut text), n.saturating_add(1)));
                num = None;
                text.push(c);
            }
            (None, None) => text.push(c),
        }
    }
    out.push((text, num.map_or(0, |n| n.saturating_add(1))));
    out
}

/// The `inputs` table of a node: port -> key or list of keys.
fn read_inputs(r: &Reader) -> Result<BTreeMap<String, InputKeys>, ConfigError> {
    let mut out = BTreeMap::new();
    if let Some(t) = r.opt_table("inputs")? {
        for k in t.keys() {
            let v = if t.is_array(&k) {
                InputKeys::Many(t.opt_strings(&k)?.unwrap_or_default())
            } else {
                InputKeys::One(t.str(&k)?)
            };
            out.insert(k, v);
        }
    }
    Ok(out)
}

/// Why a figure cannot draw `key`.
fn unpublished(key: &str) -> String {
    let mut m = format!("no node or route publishes key {key}");
    if key.ends_with("/energy") {
        m.push_str(" (a channel split over processes publishes its energy per part: <channel>-1/energy, <channel>-2/energy, ...)");
    }
    m
}

fn build(root: &Item, read: &FileReader, reg: &Registry) -> Result<Graph, ConfigError> {
    let top = Reader::new("", root)?;
    // template variables were used by the expansion
    top.opt_table("vars")?;
    let sc = top.table("scenario")?;
    let name = sc.str("name")?;
    if !valid_name(&name) {
        return Err(sc.error(
            "name",
            "use at most 64 lowercase letters, digits, '_' or '-'",
        ));
    }
    let title = sc.opt_str("title")?.unwrap_or_default();
    let duration = sc.f64("duration")?;
    if let Err(m) = check_duration(duration) {
        return Err(sc.error("duration", m));
    }
    let speed = sc.f64_or("speed", 1.0)?;
    if let Err(m) = check_speed(speed, duration) {
        return Err(sc.error("speed", m));
    }
    let seed = sc.opt_u64("seed")?.unwrap_or(1);
    sc.opt_str("source")?; // free text: the dissertation section reproduced
    sc.finish()?;

    let verdict = match top.opt_table("verdict")? {
        None => VerdictPolicy::default(),
        Some(v) => {
            let max_missed = v.f64_or("max_missed", 0.01)?;
            if !(0.0..=1.0).contains(&max_missed) {
                return Err(v.error(
                    "max_missed",
                    format!("{max_missed}: a fraction of a node's deadlines, 0..=1"),
                ));
            }
            let degraded_exit = v.opt_u64("degraded_exit")?.unwrap_or(0);
            if degraded_exit == 1 || degraded_exit > 125 {
                return Err(v.error(
                    "degraded_exit",
                    format!("{degraded_exit}: 0 (a degraded run exits like an ok one) or 2..=125 (1 is a failed run's)"),
                ));
            }
            v.finish()?;
            VerdictPolicy {
                max_missed,
                degraded_exit: degraded_exit as u8,
            }
        }
    };
    let (on_node_exit, recorder_exit, restart) = match top.opt_table("supervision")? {
        None => (
            ExitPolicy::StopAll,
            ExitPolicy::StopAll,
            RestartLimits::default(),
        ),
        Some(s) => {
            let all = exit_policy(&s, "on_node_exit")?.unwrap_or(ExitPolicy::StopAll);
            let rec = match exit_policy(&s, "recorder")? {
                Some(ExitPolicy::Restart) => return Err(s.error(
                    "recorder",
                    "stop-all or keep-safe: a restarted recorder would start its recording over",
                )),
                Some(p) => p,
                None if all == ExitPolicy::Restart => ExitPolicy::StopAll,
                None => all,
            };
            let limits = restart_limits(&s)?.unwrap_or_default();
            s.finish()?;
            (all, rec, limits)
        }
    };

    let passivity = match top.opt_table("passivity")? {
        None => Remedy::default(),
        Some(p) => {
            let remedy = kind::read_remedy(&p, "remedy", Remedy::default())?;
            p.finish()?;
            remedy
        }
    };

    let realtime_all =
        realtime::parse_realtime(&top, &realtime::Realtime::default())?.unwrap_or_default();

    let (host_list, crossing, insecure) = hosts::parse_hosts(&top)?;
    let networks = networks::parse_networks(&top, speed)?;
    let nodes_r = top.table("nodes")?;
    let mut names = nodes_r.keys();
    // natural order: heli2 before heli10 (templates number their nodes)
    names.sort_by_cached_key(|n| natural_key(n));
    if names.is_empty() {
        return Err(nodes_r.error("", "a graph needs at least one node"));
    }
    let mut readers = Vec::new();
    for n in &names {
        let r = nodes_r.table(n)?;
        // A leading '_' is kept for the transport's own services (a node's
        // doorbell is `_doorbell/<node>`).
        if !valid_name(n) || n.starts_with('_') {
            return Err(r.error(
                "",
                format!("node name \"{n}\": use at most {MAX_NAME} lowercase letters, digits, '_' or '-', starting with a letter or digit"),
            ));
        }
        readers.push((n.clone(), r));
    }
    // Each node through its kind's parser.
    let mut nodes = Vec::new();
    for (n, r) in &readers {
        let entry = reg.select(r)?;
        let rate = r.opt_f64("rate")?;
        if let Some(x) = rate {
            if !(x > 0.0 && x <= MAX_RATE_HZ) {
                return Err(r.error(
                    "rate",
                    format!("{} Hz: expected (0, {MAX_RATE_HZ}] Hz", show(x)),
                ));
            }
        }
        if entry.periodic && rate.is_none() {
            return Err(r.error("rate", "missing (expected the loop rate in Hz)"));
        }
        let phase = r.f64_or("phase", 0.0)?;
        if !(0.0..1.0).contains(&phase) {
            return Err(r.error("phase", "a fraction of the period, in [0, 1)"));
        }
        let inputs = read_inputs(r)?;
        let process = r.opt_str("process")?;
        if let Some(p) = &process {
            if !valid_name(p) {
                return Err(r.error(
                    "process",
                    format!("process name \"{p}\": use at most {MAX_NAME} lowercase letters, digits, '_' or '-'"),
                ));
            }
        }
        let own_thread = match r.opt_str("thread")?.as_deref() {
            None | Some("shared") => false,
            Some("own") => true,
            Some(x) => {
                return Err(r.error(
                    "thread",
                    format!("\"{x}\": expected \"shared\" (tick from the container's one timer where loops line up, the default) or \"own\""),
                ))
            }
        };
        if own_thread && process.is_none() {
            return Err(r.error(
                "thread",
                "only for a node in a shared process (`process = ...`): a node of its own has its own thread",
            ));
        }
        let mut deadlines = BTreeMap::new();
        if let Some(t) = r.opt_table("deadlines")? {
            for port in t.keys() {
                if !inputs.contains_key(&port) {
                    return Err(t.error(
                        &port,
                        format!(
                            "not an input of {n} (its inputs: {})",
                            inputs.keys().cloned().collect::<Vec<_>>().join(", ")
                        ),
                    ));
                }
                let d = t.f64(&port)?;
                if !(0.0..=1e7).contains(&d) {
                    return Err(t.error(
                        &port,
                        format!(
                            "{} s: a deadline is in [0, 1e7] s (0: never stale)",
                            show(d)
                        ),
                    ));
                }
                deadlines.insert(port, d);
            }
        }
        let on_exit = exit_policy(r, "on_exit")?;
        let restart = restart_limits(r)?;
        let node_realtime = realtime::parse_realtime(r, &realtime_all)?;
        let host = hosts::read_node_host(r, &host_list)?;
        let kind = (entry.parse)(
            r,
            &ParseCtx {
                node: n,
                read,
                passivity,
                networks: &networks,
            },
        )?;
        r.finish()?;
        nodes.push(NodeSpec {
            name: n.clone(),
            rate,
            phase,
            inputs,
            kind,
            process,
            own_thread,
            host,
            on_exit,
            restart,
            deadlines,
            realtime: node_realtime,
        });
    }
    // A process name is not also a node's own process.
    for n in &nodes {
        if let Some(p) = &n.process {
            if let Some(other) = nodes
                .iter()
                .find(|m| &m.name == p && m.process.as_ref() != Some(p))
            {
                let (_, r) = readers
                    .iter()
                    .find(|(x, _)| x == &n.name)
                    .expect("read above");
                return Err(r.error(
                    "process",
                    format!("\"{p}\" is the name of node {} (which runs in its own process); name the shared process otherwise", other.name),
                ));
            }
        }
    }

    wire(&nodes, &readers)?;
    hosts::check_placement(&nodes, &host_list, &readers)?;
    hosts::check_direct_ports(&nodes, &host_list, crossing, &top)?;

    network_ends::check_networks(&top, &nodes, &networks, seed)?;

    // Cross-checks of each kind against the rest of the graph.
    let index = RouteIndex::of(&nodes);
    let bounds = network_ends::net_bounds(&nodes, &networks);
    for (n, (_, r)) in nodes.iter().zip(&readers) {
        n.kind.spec().check(
            n,
            &CheckCtx {
                nodes: &nodes,
                table: r,
                index: &index,
                bounds: &bounds,
            },
        )?;
    }

    let metrics = match top.opt_table("metrics")? {
        None => None,
        Some(m) => Some(reg.parse_metrics(&m, &nodes)?),
    };
    // A node that runs as several (a channel with `split = K`: K
    // processes, checked as one above) becomes its parts here.
    let nodes = split_into_parts(nodes, &readers)?;
    let producers = crate::graph::producers(&nodes);
    // a recorded field of a figure is one the key's message has
    let has = |t: &Reader, field: &str, key: &str, col: &str| -> Result<(), ConfigError> {
        match message_on(&nodes, key) {
            Some(m) => m
                .check_column(col)
                .map_err(|e| t.error(field, format!("key {key}: {e}"))),
            None => Ok(()),
        }
    };

    let mut figures = Vec::new();
    for f in top.tables("figures")? {
        let file = f.str("file")?;
        if !valid_name(&file) {
            return Err(f.error(
                "file",
                "use at most 64 lowercase letters, digits, '_' or '-'",
            ));
        }
        let mut series = Vec::new();
        for s in f.tables("series")? {
            let key = s.str("key")?;
            if !producers.contains_key(&key) {
                return Err(s.error("key", unpublished(&key)));
            }
            let field = s.str("field")?;
            has(&s, "field", &key, &field)?;
            let marks_every = s.opt_f64("marks_every")?;
            if let Some(m) = marks_every {
                if !(m.is_finite() && m > 0.0) {
                    return Err(s.error("marks_every", "expected a positive number of seconds"));
                }
            }
            let heading = s.opt_str("heading")?;
            if let Some(h) = &heading {
                has(&s, "heading", &key, h)?;
            }
            let x_field = s.opt_str("x_field")?;
            if let Some(x) = &x_field {
                has(&s, "x_field", &key, x)?;
            }
            if heading.is_some() && marks_every.is_none() {
                return Err(s.error(
                    "heading",
                    "a heading is drawn as marks: give `marks_every` (seconds) too",
                ));
            }
            let offset = s.f64_or("offset", 0.0)?;
            if !offset.is_finite() {
                return Err(s.error("offset", "expected a finite number"));
            }
            series.push(SeriesSpec {
                marks_every,
                heading,
                offset,
                label: s
                    .opt_str("label")?
                    .unwrap_or_else(|| format!("{key} {field}")),
                key,
                field,
                x_field,
                dashed: s.opt_bool("dashed")?.unwrap_or(false),
            });
            s.finish()?;
        }
        if series.is_empty() {
            return Err(f.error("series", "a figure needs at least one series"));
        }
        let mut polygons = Vec::new();
        for p in f.tables("polygons")? {
            let key = p.str("key")?;
            if !producers.contains_key(&key) {
                return Err(p.error("key", unpublished(&key)));
            }
            let x = p.opt_strings("x")?.unwrap_or_default();
            let y = p.opt_strings("y")?.unwrap_or_default();
            for (name, cols) in [("x", &x), ("y", &y)] {
                for (i, col) in cols.iter().enumerate() {
                    has(&p, name, &key, col).map_err(|mut e| {
                        e.message = format!("entry {i}: {}", e.message);
                        e
                    })?;
                }
            }
            if x.len() < 2 || x.len() != y.len() {
                return Err(p.error(
                    "x",
                    format!(
                        "a polygon needs the same number (>= 2) of x and y fields (got {} and {})",
                        x.len(),
                        y.len()
                    ),
                ));
            }
            let at = p.opt_f64("at")?;
            if let Some(a) = at {
                if !(a.is_finite() && a >= 0.0) {
                    return Err(p.error("at", "expected a simulated time >= 0 (s)"));
                }
            }
            polygons.push(PolygonSpec {
                label: p.opt_str("label")?.unwrap_or_default(),
                key,
                x,
                y,
                at,
            });
            p.finish()?;
        }
        let mut circles = Vec::new();
        for c in f.tables("circles")? {
            let source = match c.opt_str("key")? {
                None => {
                    let radius = c.f64("radius")?;
                    if !(radius.is_finite() && radius > 0.0) {
                        return Err(c.error("radius", "expected a radius > 0 (m)"));
                    }
                    CircleSource::Fixed {
                        x: c.f64("x")?,
                        y: c.f64("y")?,
                        radius,
                    }
                }
                Some(key) => {
                    if !producers.contains_key(&key) {
                        return Err(c.error("key", unpublished(&key)));
                    }
                    let at = c.opt_f64("at")?;
                    if let Some(a) = at {
                        if !(a.is_finite() && a >= 0.0) {
                            return Err(c.error("at", "expected a simulated time >= 0 (s)"));
                        }
                    }
                    let (x, y, radius) = (c.str("x")?, c.str("y")?, c.str("radius")?);
                    has(&c, "x", &key, &x)?;
                    has(&c, "y", &key, &y)?;
                    has(&c, "radius", &key, &radius)?;
                    CircleSource::Recorded {
                        x,
                        y,
                        radius,
                        key,
                        at,
                    }
                }
            };
            circles.push(CircleSpec {
                source,
                label: c.opt_str("label")?.unwrap_or_default(),
                dashed: c.opt_bool("dashed")?.unwrap_or(false),
            });
            c.finish()?;
        }
        let t_range = match f.opt_vec_f64("t_range")? {
            None => None,
            Some(v) if v.len() == 2 && v[0].is_finite() && v[1].is_finite() && v[0] < v[1] => {
                Some((v[0], v[1]))
            }
            Some(v) => {
                return Err(f.error(
                    "t_range",
                    format!("{v:?}: expected [from, to] with from < to (s)"),
                ))
            }
        };
        let equal_axes = match f.opt_str("aspect")?.as_deref() {
            None | Some("auto") => false,
            Some("equal") => true,
            Some(a) => {
                return Err(f.error(
                    "aspect",
                    format!("unknown aspect \"{a}\" (known: auto, equal)"),
                ))
            }
        };
        figures.push(FigureSpec {
            title: f.opt_str("title")?.unwrap_or_else(|| file.clone()),
            x_label: f.opt_str("x_label")?.unwrap_or_else(|| "time (s)".into()),
            y_label: f.opt_str("y_label")?.unwrap_or_default(),
            legend: match f.opt_str("legend")?.as_deref() {
                None => "upper-right".into(),
                Some(l @ ("upper-right" | "upper-left" | "lower-right" | "lower-left")) => l.to_string(),
                Some(l) => return Err(f.error("legend", format!("unknown position \"{l}\" (known: upper-right, upper-left, lower-right, lower-left)"))),
            },
            file,
            series,
            polygons,
            circles,
            t_range,
            equal_axes,
        });
        f.finish()?;
    }
    top.finish()?;
    Ok(Graph {
        figures,
        name,
        title,
        source_file: String::new(),
        duration,
        speed,
        seed,
        on_node_exit,
        recorder_exit,
        restart,
        verdict,
        passivity,
        metrics,
        nodes,
        overrides: vec![],
        hosts: host_list,
        crossing,
        insecure,
        realtime: realtime_all,
        networks,
        routes: OnceLock::new(),
        net_bounds: OnceLock::from(bounds),
        wave_outputs: OnceLock::new(),
    })
}

/// Every node as the parts its kind runs it as ([`kind::KindSpec::parts`]).
fn split_into_parts(
    nodes: Vec<NodeSpec>,
    readers: &[(String, Reader)],
) -> Result<Vec<NodeSpec>, ConfigError> {
    let taken: std::collections::BTreeSet<String> = nodes.iter().map(|n| n.name.clone()).collect();
    let mut out = Vec::with_capacity(nodes.len());
    for n in nodes {
        match n.kind.spec().parts(&n, &taken) {
            Ok(None) => out.push(n),
            Ok(Some(parts)) => out.extend(parts),
            Err((field, m)) => {
                let (_, r) = readers
                    .iter()
                    .find(|(x, _)| *x == n.name)
                    .expect("a node read above");
                return Err(r.error(field, m));
            }
        }
    }
    Ok(out)
}

impl Graph {
    /// The launcher's host, if the graph names hosts.
    pub fn home_host(&self) -> Option<&str> {
        self.hosts.iter().find(|h| h.home).map(|h| h.name.as_str())
    }

    /// The host node `n` runs on (`""` for a graph on one host).
    pub fn host_of<'a>(&'a self, n: &'a NodeSpec) -> &'a str {
        hosts::host_of(n, &self.hosts)
    }

    /// What the bridge of `host` carries.
    pub fn bridge_plan(&self, host: &str) -> hosts::BridgePlan {
        hosts::bridge_plan(&self.nodes, &self.hosts, self.crossing, host)
    }

    /// What node `node` puts on and reads from zenoh itself.
    pub fn direct_plan(&self, node: &str) -> hosts::DirectPlan {
        hosts::direct_plan(&self.nodes, &self.hosts, self.crossing, node)
    }

    /// The nodes of `host` with a zenoh session of their own, in the
    /// order of their listening ports.
    pub fn direct_nodes(&self, host: &str) -> Vec<String> {
        hosts::direct_nodes(&self.nodes, &self.hosts, self.crossing, host)
    }

    /// The graph as it will run, templates expanded: every node with its
    /// kind, binary, loop, inputs and outputs, and every channel route with
    /// its delay (`lagnet check --expand`).
    pub fn describe(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let routes = self.routes().count();
        let _ = writeln!(
            s,
            "graph {}: {} nodes, {} channel routes",
            self.name,
            self.nodes.len(),
            routes
        );
        let mut count: BTreeMap<&str, usize> = BTreeMap::new();
        for n in &self.nodes {
            *count.entry(n.kind.name()).or_default() += 1;
        }
        let _ = writeln!(
            s,
            "kinds: {}",
            count
                .iter()
                .map(|(k, c)| format!("{c} {k}"))
                .collect::<Vec<_>>()
                .join(", ")
        );
        for h in &self.hosts {
            let plan = self.bridge_plan(&h.name);
            let _ = writeln!(
                s,
                "host {}{} at {}: bridge exports {}, imports {}{}",
                h.name,
                if h.home { " (home)" } else { "" },
                h.endpoint,
                plan.exports.len(),
                plan.imports.len(),
                match self.direct_nodes(&h.name).len() {
                    0 => String::new(),
                    n => format!(
                        "; {n} nodes put or read keys on zenoh themselves (crossing = \"direct\")"
                    ),
                }
            );
        }
        for n in &self.nodes {
            let timing = match n.rate {
                Some(r) if n.phase > 0.0 => format!("{r} Hz, phase {}", n.phase),
                Some(r) => format!("{r} Hz"),
                None => "event-driven".into(),
            };
            let on = match &self.hosts[..] {
                [] => String::new(),
                h => format!(", host {}", hosts::host_of(n, h)),
            };
            let _ = writeln!(
                s,
                "node {} ({}, {}, {timing}{on})",
                n.name,
                n.kind.name(),
                n.kind.binary()
            );
            for line in n.kind.spec().describe() {
                let _ = writeln!(s, "  {line}");
            }
            let routes = n.kind.spec().routes();
            if routes.is_empty() {
                for (p, k) in n.input_keys() {
                    let _ = writeln!(s, "  in  {p} <- {k}");
                }
            }
            for (i, r) in routes.iter().enumerate() {
                let _ = writeln!(
                    s,
                    "  route{i}: {} -> {}  delay {}",
                    r.from,
                    r.to,
                    r.imp.delay.short()
                );
            }
            // a route's output port is shown as the route above
            for (p, k) in n.outputs() {
                if !routes.iter().any(|r| r.to == k) {
                    let _ = writeln!(s, "  out {p} -> {k}");
                }
            }
        }
        s
    }
}

/// Wiring: every output key is published by one node; every declared input
/// port is wired, to keys that some node or route publishes.
fn wire(nodes: &[NodeSpec], readers: &[(String, Reader)]) -> Result<(), ConfigError> {
    let mut producers: BTreeMap<String, String> = BTreeMap::new();
    for (n, (_, r)) in nodes.iter().zip(readers) {
        for (_, key) in n.outputs() {
            if let Some(other) = producers.insert(key.clone(), n.name.clone()) {
                return Err(r.error(
                    "",
                    format!("key {key} is published by both {other} and {}", n.name),
                ));
            }
        }
    }
    for (n, (_, r)) in nodes.iter().zip(readers) {
        let decls = n.kind.spec().input_ports();
        let names = || {
            decls
                .iter()
                .map(|d| d.name.as_ref())
                .collect::<Vec<_>>()
                .join(", ")
        };
        for d in &decls {
            match n.inputs.get(d.name.as_ref()) {
                None => {
                    return Err(r.error(
                        "inputs",
                        format!("input port `{}` is not wired (ports: {})", d.name, names()),
                    ))
                }
                Some(InputKeys::Many(_)) if !d.many => {
                    return Err(r
                        .table("inputs")?
                        .error(&d.name, "this port takes one key, not a list"))
                }
                Some(_) => {}
            }
        }
        let Some(ir) = r.opt_table("inputs")? else {
            continue;
        };
        for (p, keys) in &n.inputs {
            if !decls.iter().any(|d| d.name.as_ref() == p.as_str()) {
                return Err(ir.error(
                    p,
                    format!("no input port `{p}` on this node (ports: {})", names()),
                ));
            }
            let keys: Vec<&String> = match keys {
                InputKeys::One(k) => vec![k],
                InputKeys::Many(ks) => ks.iter().collect(),
            };
            for (i, key) in keys.into_iter().enumerate() {
                if !producers.contains_key(key) {
                    let which = match &n.inputs[p] {
                        InputKeys::Many(_) => format!(" (entry {i})"),
                        InputKeys::One(_) => String::new(),
                    };
                    return Err(ir.error(
                        p,
                        format!(
                            "no node or route publishes key {key}{which} (published: {})",
                            published_list(&producers)
                        ),
                    ));
                }
            }
        }
    }
    Ok(())
}

/// One wave line of a graph: a wave output of `sender` read by input
/// `input` (the logic's input index; `port` its name) of `receiver`, on
/// `key`, through channel route `route` (node, index) if any.
#[derive(Debug, Clone, PartialEq)]
pub struct WaveLine {
    pub sender: String,
    pub origin: String,
    pub receiver: String,
    pub input: usize,
    pub port: String,
    pub key: String,
    pub route: Option<(String, usize)>,
    pub remedy: Remedy,
}

impl Graph {
    /// What `[hosts] insecure = true` lets cross machines in clear: one
    /// sentence, or none (no such link, or no such setting).
    pub fn insecure_links(&self) -> Option<String> {
        let plain = hosts::plain_links_across_machines(&self.hosts);
        (self.insecure && !plain.is_empty()).then(|| {
            format!(
                "[hosts] insecure = true: {} cross machines in plain TCP (anyone on the path can read the run, and with its secret publish into it)",
                plain
                    .iter()
                    .map(|(h, f, a)| format!("host {h}'s {f} {a}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        })
    }

    /// What `lagnet check` warns about (the graph is valid, but): every
    /// wave line whose route has a time-varying delay, jitter, losses or
    /// duplicates while its receiving end has no passivity remedy; such a
    /// line can generate energy (the dissertation's Section 9.2), and the
    /// stability argument of its chapter no longer holds.
    pub fn warnings(&self) -> Vec<String> {
        let mut out = hosts::direct_crossings(&self.nodes, &self.hosts);
        out.extend(self.insecure_links());
        for l in self.wave_lines() {
            let Some((chan, i)) = &l.route else { continue };
            if l.remedy != Remedy::None {
                continue;
            }
            let Some(r) = self.route_into(&l.key).map(|e| e.route) else {
                continue;
            };
            let imp = &r.imp;
            let mut why = Vec::new();
            match &imp.delay {
                crate::net::DelayModel::Constant(_) => {}
                crate::net::DelayModel::Network => {
                    why.push("the real network's delay (it varies)".to_string())
                }
                d => why.push(format!("a time-varying delay ({})", d.name())),
            }
            if imp.jitter.is_some() {
                why.push("jitter".to_string());
            }
            if imp.loss != crate::net::LossModel::None {
                why.push("losses".to_string());
            }
            if imp.duplicate > 0.0 {
                why.push("duplicates".to_string());
            }
            if why.is_empty() {
                continue;
            }
            out.push(format!(
                "{}: nodes.{chan}.routes[{i}] ({} -> {}) has {} and carries a wave line that {} reads with passivity = \"none\": the line can generate energy (Section 9.2) and the stability argument of the chapter does not hold; set [passivity] remedy = \"tv-gain\" or \"energy-limit\" (or passivity = ... on node {})",
                if self.source_file.is_empty() { "<graph>" } else { &self.source_file },
                r.from,
                r.to,
                why.join(", "),
                l.receiver,
                l.receiver,
            ));
        }
        out
    }
}

/// Follow routes back from a key to the key a node that is not a network
/// node published (for checks that run before the graph is whole; a
/// [`Graph`] answers [`Graph::origin_of`] from its index).
pub fn trace_origin(nodes: &[NodeSpec], key: &str) -> Option<String> {
    RouteIndex::of(nodes).origin(nodes, key)
}

impl Graph {
    /// The certificate of every wave line (`passivity`), from the
    /// receiving ends' own reports (`NodeLogic::report`, keyed by node; the
    /// same in `run` and `sim`): per line its sender, the input that reads
    /// it, the route, the remedy, the minimum stored energy E_rx and
    /// whether the line stayed passive (>= -epsilon); `passive` over all
    /// lines.
    pub fn wave_line_report(
        &self,
        logic: &BTreeMap<String, serde_json::Value>,
    ) -> serde_json::Value {
        use serde_json::{json, Value};
        let mut lines = Vec::new();
        for l in self.wave_lines() {
            let cert = logic
                .get(&l.receiver)
                .and_then(|v| v["wave_lines"].as_array())
                .and_then(|a| {
                    a.iter()
                        .find(|c| c["input"].as_u64() == Some(l.input as u64))
                })
                .cloned();
            let mut e = json!({
                "from": l.origin,
                "sender": l.sender,
                "receiver": l.receiver,
                "input": l.port,
                "key": l.key,
                "route": l.route.as_ref().map(|(c, i)| format!("{c}.routes[{i}]")),
                "remedy": l.remedy.as_str(),
            });
            match cert {
                Some(Value::Object(c)) => {
                    for (k, v) in c {
                        if k != "input" && k != "remedy" {
                            e[k] = v;
                        }
                    }
                }
                // the receiver never reported (it did not finish): unknown, not passive
                _ => e["passive"] = Value::Null,
            }
            lines.push(e);
        }
        let passive = if lines.is_empty() {
            Value::Null
        } else if lines.iter().all(|l| l["passive"] == true) {
            json!(true)
        } else if lines.iter().any(|l| l["passive"] == false) {
            json!(false)
        } else {
            Value::Null
        };
        json!({ "lines": lines, "passive": passive })
    }

    /// Every wave line of the graph, receiver by receiver in node order.
    pub fn wave_lines(&self) -> Vec<WaveLine> {
        self.nodes
            .iter()
            .flat_map(|r| self.wave_lines_into(r))
            .collect()
    }

    /// Is `port` one of node `i`'s wave outputs
    /// ([`crate::kind::KindSpec::wave_outputs`])? The lists are made once
    /// per graph.
    pub fn is_wave_output(&self, i: usize, port: &str) -> bool {
        let lists = self.wave_outputs.get_or_init(|| {
            self.nodes
                .iter()
                .map(|n| n.kind.spec().wave_outputs().into_iter().collect())
                .collect()
        });
        lists.get(i).is_some_and(|l| l.contains(port))
    }

    /// The wave lines whose receiving end is `r`, in its inputs' order. A
    /// node that only asks about itself calls this, not
    /// [`Graph::wave_lines`]: with N receivers asking about the whole graph,
    /// building a graph's logics cost O(N^3) (N = 1024 vehicles took 23
    /// minutes before the first step).
    pub fn wave_lines_into(&self, r: &NodeSpec) -> Vec<WaveLine> {
        let mut out = Vec::new();
        let spec = r.kind.spec();
        let ports = spec.wave_inputs();
        if ports.is_empty() {
            return out;
        }
        for (input, (port, key)) in r.input_keys().into_iter().enumerate() {
            let base = port.split('[').next().unwrap_or(&port);
            if !ports.contains(&base) {
                continue;
            }
            let Some(origin) = self.origin_of(&key) else {
                continue;
            };
            let Some((si, sender_port)) = self.publisher_index_of(&origin) else {
                continue;
            };
            if !self.is_wave_output(si, sender_port) {
                continue;
            }
            let sender = &self.nodes[si];
            let route = self
                .route_into(&key)
                .map(|e| (e.node.name.clone(), e.index));
            out.push(WaveLine {
                sender: sender.name.clone(),
                origin,
                receiver: r.name.clone(),
                input,
                port,
                key,
                route,
                remedy: spec.remedy(),
            });
        }
        out
    }
}
