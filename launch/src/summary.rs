//! The run directory's summary: scenario, parameters, metrics, timing and
//! node statuses, computed the same way for `run` and `sim`.

use lagnet::graph::{EdgePorts, Graph};
use lagnet::metrics::{Series, SeriesSource};
use lagnet_runtime::NodeReport;
use serde_json::{json, Map, Value};
use std::borrow::Cow;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// A unique run id: short, file-name safe.
pub fn new_run_id() -> String {
    let ns = lagnet_transport::monotonic_ns();
    format!("r{:x}{:x}", std::process::id(), ns % 0xffff_ffff)
}

/// UTC timestamp `YYYYmmdd-HHMMSS` without a date library.
pub fn timestamp() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0) as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // civil-from-days (proleptic Gregorian)
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}{m:02}{d:02}-{:02}{:02}{:02}",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

pub fn out_dir(requested: &Option<PathBuf>, g: &Graph, run_id: &str) -> PathBuf {
    requested
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("runs/{}-{}-{run_id}", timestamp(), g.name)))
}

/// The lock file a run holds in its directory while it writes there.
pub const OUT_LOCK: &str = ".lagnet.lock";

/// Take the run directory `dir` for this run: created if absent, locked
/// for as long as the returned lock lives (a second run into it is
/// refused), and new or empty, so that nothing of an earlier run mixes in.
/// `force` replaces an earlier run's files, and only in a lagnet run
/// directory (one with a `graph.resolved.json` or `summary.json`).
pub fn claim_out_dir(dir: &Path, force: bool) -> Result<lagnet_transport::FileLock, String> {
    use lagnet_transport::{ClaimError, FileLock};
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let lock = FileLock::try_claim(&dir.join(OUT_LOCK)).map_err(|e| match e {
        ClaimError::Held(pid) => format!(
            "{}: another run{} is writing into this directory",
            dir.display(),
            pid.map_or(String::new(), |p| format!(" (pid {p})"))
        ),
        ClaimError::Io(e) => e,
    })?;
    let others: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| format!("{}: {e}", dir.display()))?
        .flatten()
        .filter(|e| e.file_name() != OUT_LOCK)
        .map(|e| e.path())
        .collect();
    if others.is_empty() {
        return Ok(lock);
    }
    let is_run_dir = ["graph.resolved.json", "summary.json"]
        .iter()
        .any(|f| dir.join(f).exists());
    if !force {
        return Err(format!(
            "{}: the directory is not empty{}: choose a new --out, or add --force to replace {}",
            dir.display(),
            if is_run_dir {
                " (an earlier run's files)"
            } else {
                ""
            },
            if is_run_dir {
                "that run"
            } else {
                "its contents (refused: not a lagnet run directory)"
            }
        ));
    }
    if !is_run_dir {
        return Err(format!(
            "{}: --force replaces only a lagnet run directory, and this one has no graph.resolved.json or summary.json",
            dir.display()
        ));
    }
    for p in others {
        let r = if p.is_dir() {
            std::fs::remove_dir_all(&p)
        } else {
            std::fs::remove_file(&p)
        };
        r.map_err(|e| format!("{}: {e}", p.display()))?;
    }
    Ok(lock)
}

fn read_series(dir: &Path, node: &str, port: &str) -> Result<Series, String> {
    let p = dir.join(format!("{node}.{port}.csv"));
    let text = std::fs::read_to_string(&p).map_err(|e| format!("{}: {e}", p.display()))?;
    Series::parse_csv(&text).map_err(|e| format!("{}: {e}", p.display()))
}

/// A run directory's CSVs as the source of metrics, with what its nodes
/// measured of how late they applied their inputs.
pub struct CsvDir<'a> {
    dir: &'a Path,
    /// (node, input key) -> the largest lateness of an applied message.
    late: BTreeMap<(String, String), f64>,
}

impl<'a> CsvDir<'a> {
    /// The CSVs alone (figures; metrics then see no lateness).
    pub fn new(dir: &'a Path) -> Self {
        Self {
            dir,
            late: BTreeMap::new(),
        }
    }

    /// The CSVs and the nodes' reports of the run that wrote them.
    pub fn of_run(dir: &'a Path, reports: &BTreeMap<String, NodeReport>) -> Self {
        let late = reports
            .iter()
            .flat_map(|(node, r)| {
                r.inputs
                    .values()
                    .map(move |i| ((node.clone(), i.key.clone()), i.applied_late_max_s))
            })
            .collect();
        Self { dir, late }
    }
}

impl SeriesSource for CsvDir<'_> {
    fn series(&self, node: &str, port: &str) -> Result<Cow<'_, Series>, String> {
        read_series(self.dir, node, port).map(Cow::Owned)
    }

    fn applied_late_s(&self, node: &str, key: &str) -> f64 {
        self.late
            .get(&(node.to_string(), key.to_string()))
            .copied()
            .unwrap_or(0.0)
    }
}

/// Scenario metrics from the recorded series.
pub fn metrics(g: &Graph, src: &dyn SeriesSource) -> Value {
    let Some(m) = &g.metrics else {
        return Value::Null;
    };
    crate::registry()
        .compute_metrics(m, g, src)
        .unwrap_or_else(|e| json!({ "error": e }))
}

/// Percentiles as JSON; with no samples (a node that died before its
/// first tick, a route into a dead node) every figure is null, printed
/// "unknown": never a 0 that reads as measured.
fn pct(p: &lagnet::stats::Percentiles) -> Value {
    if p.n == 0 {
        return json!({ "p50": null, "p99": null, "max": null, "n": 0 });
    }
    json!({ "p50": p.p50, "p99": p.p99, "max": p.max, "n": p.n })
}

/// A figure of microseconds, or "unknown".
fn us(v: &Value) -> String {
    v.as_f64()
        .map_or_else(|| "unknown".to_string(), |x| format!("{x:.1} us"))
}

/// Timing and loss figures from the nodes' reports (`run` mode).
pub fn timing(g: &Graph, reports: &BTreeMap<String, NodeReport>) -> Value {
    let mut nodes = Map::new();
    for (name, r) in reports {
        // the configured loop rate (simulation Hz), beside the ticks it ran
        let rate = g.node(name).and_then(|n| n.period()).map(|p| 1.0 / p);
        nodes.insert(
            name.clone(),
            json!({
                "period_error_us": pct(&r.period_error_us),
                "rate_hz": rate,
                "ticks": r.ticks,
                "overruns": r.overruns,
                "cpu_s": r.cpu_s,
                "max_rss_kb": r.max_rss_kb,
                "wakeups": r.wakeups,
                "loop_thread": r.loop_thread,
                "loop_group": r.loop_group,
            }),
        );
    }
    // who receives each key
    let mut readers: BTreeMap<String, Vec<(String, &lagnet_runtime::NodeReport, String)>> =
        BTreeMap::new();
    for n in &g.nodes {
        if let Some(r) = reports.get(&n.name) {
            for (port, key) in n.input_keys() {
                readers
                    .entry(key)
                    .or_default()
                    .push((n.name.clone(), r, port));
            }
        }
    }
    let mut edges = Vec::new();
    let (mut dropped, mut malformed, mut refused, mut foreign) = (0u64, 0u64, 0u64, 0u64);
    for n in &g.nodes {
        let Some(r) = reports.get(&n.name) else {
            continue;
        };
        for (port, key) in n.outputs() {
            let sent = r.outputs.get(&port).map(|x| x.1).unwrap_or(0);
            for (reader, rr, rport) in readers.get(&key).map(Vec::as_slice).unwrap_or(&[]) {
                let inp = &rr.inputs[rport];
                let lost = sent.saturating_sub(inp.received);
                dropped += lost;
                malformed += inp.malformed + inp.version_mismatch;
                refused += inp.refused;
                foreign += inp.foreign;
                edges.push(json!({ "key": key, "from": n.name, "to": reader, "sent": sent, "received": inp.received, "dropped": lost,
                    "malformed": inp.malformed, "version_mismatch": inp.version_mismatch, "refused": inp.refused, "foreign_run": inp.foreign,
                    "age_beyond_due_us": pct(&inp.age_beyond_due_us), "late": inp.late, "applied_late_max_s": inp.applied_late_max_s, "first_late_due_s": inp.first_late_due_s }));
            }
        }
    }
    let mut routes = Vec::new();
    let ports = EdgePorts::of(g);
    for e in g.routes() {
        let (n, route) = (e.node, e.route);
        let Some(r) = reports.get(&n.name) else {
            continue;
        };
        let port = ports.output_port(&e).unwrap_or_default();
        // a channel reads each source key once and fans it out
        let received = ports
            .input_port(&e)
            .and_then(|p| r.inputs.get(&p))
            .map(|x| x.received)
            .unwrap_or(0);
        let delivered = r.outputs.get(&port).map(|x| x.1).unwrap_or(0);
        let d = r.delivery_error_us.get(&port).cloned().unwrap_or_default();
        let reader = readers.get(&route.to).and_then(|v| v.first());
        let age = reader
            .map(|(_, rr, p)| rr.inputs[p].age_beyond_due_us)
            .unwrap_or_default();
        let late = reader.map(|(_, rr, p)| rr.inputs[p].late).unwrap_or(0);
        let applied_late = reader.map(|(_, rr, p)| rr.inputs[p].applied_late_max_s);
        let applied_late_due = reader.and_then(|(_, rr, p)| rr.inputs[p].applied_late_max_due_s);
        routes.push(json!({
            "channel": n.name, "from": route.from, "to": route.to, "delay_s": delay_json(&route.imp.delay),
            "received": received, "delivered": delivered, "in_flight_at_end": received.saturating_sub(delivered),
            "delivery_error_us": pct(&d),
            // negative: sent ahead of due by the channel, held by the reader
            "age_beyond_delay_us": pct(&age),
            "late": late,
            // the largest lateness of an applied message (simulation s)
            "applied_late_max_s": applied_late,
            "applied_late_max_due_s": applied_late_due,
        }));
    }
    // inputs that went stale (nothing new within their deadline)
    let mut stale = Vec::new();
    for (name, r) in reports {
        for (port, inp) in &r.inputs {
            if inp.stale_events > 0 {
                stale.push(json!({ "node": name, "input": port, "events": inp.stale_events, "stale_s": inp.stale_s, "deadline_s": inp.deadline_s }));
            }
        }
    }
    let csv_skipped: Vec<Value> = reports
        .iter()
        .flat_map(|(name, r)| {
            r.csv_skipped
                .iter()
                .map(move |(port, n)| json!({ "node": name, "port": port, "rows": n }))
        })
        .collect();
    // The earliest due time of a message any node applied late: before it
    // the run applied exactly what `sim` applies (null: nothing was late).
    let first_late = reports
        .values()
        .flat_map(|r| r.inputs.values().filter_map(|i| i.first_late_due_s))
        .reduce(f64::min);
    json!({ "nodes": nodes, "routes": routes, "edges": edges, "dropped": dropped, "malformed": malformed, "refused": refused, "foreign_run": foreign, "stale": stale, "csv_skipped": csv_skipped, "first_late_s": first_late })
}

/// A constant delay as its number of seconds, any other model as itself.
pub fn delay_json(d: &lagnet::net::DelayModel) -> Value {
    match d {
        lagnet::net::DelayModel::Constant(v) => json!(v),
        lagnet::net::DelayModel::Trace { file, points } => {
            json!({ "trace": file, "points": points.len() })
        }
        lagnet::net::DelayModel::Network => json!("network"),
        other => serde_json::to_value(other).unwrap_or(Value::Null),
    }
}

/// Per-route channel statistics from the channel logics' own reports
/// (both modes), with the wall-clock delivery error added in `run` mode.
pub fn channel_routes(
    g: &Graph,
    logic: &BTreeMap<String, Value>,
    nodes: Option<&BTreeMap<String, NodeReport>>,
) -> Value {
    let mut out = Vec::new();
    let mut energy_min: Option<f64> = None;
    let ports = EdgePorts::of(g);
    for e in g.routes() {
        let (n, i, route) = (e.node, e.index, e.route);
        let mut r = logic
            .get(&n.name)
            .and_then(|v| v["routes"].get(i))
            .cloned()
            .unwrap_or_else(|| json!({}));
        r["channel"] = json!(n.name);
        let port = ports.output_port(&e);
        r["route"] = json!(port);
        r["delay_model"] = serde_json::to_value(&route.imp.delay).unwrap_or(Value::Null);
        r["order"] = json!(format!("{:?}", route.imp.order).to_lowercase());
        if let Some(rep) = nodes.and_then(|m| m.get(&n.name)) {
            let d = rep
                .delivery_error_us
                .get(&port.clone().unwrap_or_default())
                .cloned()
                .unwrap_or_default();
            r["delivery_error_us"] = pct(&d);
        }
        if let Some(m) = r["energy"]["min"].as_f64() {
            energy_min = Some(energy_min.map_or(m, |e: f64| e.min(m)));
        }
        out.push(r);
    }
    json!({ "routes": out, "energy_min": energy_min })
}

/// The certificate of every wave line (see `lagnet::graph::wave_line_report`).
pub fn wave_lines(g: &Graph, logic: &BTreeMap<String, Value>) -> Value {
    g.wave_line_report(logic)
}

#[allow(clippy::too_many_arguments)]
pub fn write(
    dir: &Path,
    g: &Graph,
    mode: &str,
    run_id: &str,
    timing: Value,
    channel: Value,
    passivity: Value,
    nodes: Value,
    recording: Value,
    wall_s: f64,
    status: &str,
    src: &dyn SeriesSource,
) -> Result<Value, String> {
    let parameters = serde_json::to_value(&g.nodes).map_err(|e| e.to_string())?;
    let plots = match draw_figures(dir, g, src) {
        Ok(files) => json!(files
            .iter()
            .map(|f| f.display().to_string())
            .collect::<Vec<_>>()),
        Err(e) => json!({ "error": e }),
    };
    let s = json!({
        "scenario": g.name,
        "title": g.title,
        "graph": g.source_file,
        "overrides": g.overrides,
        "mode": mode,
        "status": status,
        "run_id": run_id,
        "speed": g.speed,
        "duration_s": g.duration,
        "seed": g.seed,
        "wall_time_s": wall_s,
        "parameters": parameters,
        "metrics": metrics(g, src),
        "timing": timing,
        "channel": channel,
        "passivity": passivity,
        "nodes": nodes,
        "recording": recording,
        "plots": plots,
    });
    let mut s = s;
    if !g.hosts.is_empty() {
        // how the hosts' links are protected (docs/guide/hosts.md)
        s["links"] = json!({
            "transport": g.hosts.first().and_then(|h| h.endpoint.split_once('/')).map_or("tcp", |x| x.0),
            "agents": g.hosts.iter().filter_map(|h| h.agent.clone()).collect::<Vec<_>>(),
            "insecure": g.insecure,
            "warning": g.insecure_links(),
        });
    }
    let (v, reasons) = verdict(&s, g);
    s["verdict"] = json!({ "verdict": v, "reasons": reasons });
    let p = dir.join("summary.json");
    std::fs::write(&p, serde_json::to_string_pretty(&s).expect("json"))
        .map_err(|e| format!("{}: {e}", p.display()))?;
    Ok(s)
}

/// Steal time (s, all CPUs) below which the verdict does not mention it:
/// a few scheduler ticks of a quiet virtual machine.
pub const STEAL_WORTH_SAYING_S: f64 = 0.05;

/// CPU time (s, summed over the machine's CPUs) that the hypervisor ran
/// something else while this machine wanted to run (`steal` of the `cpu`
/// line of /proc/stat, in USER_HZ ticks). None where there is no such
/// line (not Linux, or a kernel without it).
pub fn steal_s() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/stat").ok()?;
    let ticks = steal_ticks(&stat)?;
    // SAFETY: sysconf with a constant argument
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    (hz > 0).then(|| ticks as f64 / hz as f64)
}

/// The steal ticks of the `cpu` line of a /proc/stat text (its 8th number).
fn steal_ticks(stat: &str) -> Option<u64> {
    let line = stat.lines().find(|l| l.starts_with("cpu "))?;
    line.split_whitespace().nth(8)?.parse().ok()
}

/// The run's verdict from its summary (see [`lagnet::graph::VerdictPolicy`]):
/// `ok`, `degraded` or `failed`, with every reason found.
pub fn verdict(s: &Value, g: &Graph) -> (&'static str, Vec<String>) {
    let mut failed = Vec::new();
    let mut degraded = Vec::new();
    if let Some(st) = s["status"].as_str().filter(|st| *st != "ok") {
        failed.push(format!("status: {st}"));
    }
    if let Some(e) = s["metrics"]["error"].as_str() {
        degraded.push(format!("the metrics could not be computed: {e}"));
    }
    if let Some(e) = s["plots"]["error"].as_str() {
        degraded.push(format!("the figures could not be drawn: {e}"));
    }
    for n in s["nodes"].as_array().into_iter().flatten() {
        if let Some(r) = n["restarts"].as_u64().filter(|r| *r > 0) {
            degraded.push(format!(
                "node {} was started again {r} time{} after exiting early (policy restart)",
                n["name"].as_str().unwrap_or(""),
                if r == 1 { "" } else { "s" }
            ));
        }
        if n["kept_out"] == true {
            degraded.push(format!(
                "node {} exited at t = {:.3} s with {} and the run went on without it (policy keep-safe)",
                n["name"].as_str().unwrap_or(""),
                n["exited_at_s"].as_f64().unwrap_or(f64::NAN),
                n["exit_status"].as_str().unwrap_or("?")
            ));
        }
    }
    let t = &s["timing"];
    let count = |v: &Value| v.as_u64().unwrap_or(0);
    if count(&t["dropped"]) > 0 {
        degraded.push(format!(
            "{} messages lost between nodes (outside the configured impairments)",
            t["dropped"]
        ));
    }
    if count(&t["malformed"]) > 0 {
        degraded.push(format!("{} malformed messages", t["malformed"]));
    }
    if count(&t["foreign_run"]) > 0 {
        degraded.push(format!(
            "{} messages of another run dropped (their run tag is not this run's)",
            t["foreign_run"]
        ));
    }
    // a virtual machine whose host took its CPUs away meanwhile: said
    // with the missed deadlines (the loops cannot run on a CPU they lack)
    let stolen = t["machine"]["steal_s"]
        .as_f64()
        .filter(|s| *s >= STEAL_WORTH_SAYING_S)
        .map(|s| {
            format!(
                "; the machine's hypervisor took {s:.2} s of its CPUs during the run (steal time, /proc/stat)"
            )
        })
        .unwrap_or_default();
    for (name, n) in t["nodes"].as_object().into_iter().flatten() {
        let (ticks, over) = (count(&n["ticks"]), count(&n["overruns"]));
        if ticks > 0 && over as f64 > g.verdict.max_missed * ticks as f64 {
            degraded.push(format!(
                "node {name} missed {over} of {ticks} deadlines ({:.2} %, more than {} %){stolen}",
                100.0 * over as f64 / ticks as f64,
                100.0 * g.verdict.max_missed
            ));
        }
    }
    for st in t["stale"].as_array().into_iter().flatten() {
        degraded.push(format!(
            "input {} of {} went stale {} times ({:.3} s in all): its safe action ran",
            st["input"].as_str().unwrap_or(""),
            st["node"].as_str().unwrap_or(""),
            st["events"],
            st["stale_s"].as_f64().unwrap_or(f64::NAN)
        ));
    }
    for c in t["csv_skipped"].as_array().into_iter().flatten() {
        degraded.push(format!(
            "{} rows of {}.{}.csv not written: the body changed shape on the port",
            c["rows"],
            c["node"].as_str().unwrap_or(""),
            c["port"].as_str().unwrap_or("")
        ));
    }
    for l in s["passivity"]["lines"].as_array().into_iter().flatten() {
        if l["passive"] == false {
            degraded.push(format!(
                "wave line {} -> {}.{} generated energy: its stored energy fell to {:.3e} J (below -{:.1e}) with remedy {}; with a time-varying delay or losses the line is active (the dissertation's Section 9.2): set [passivity] remedy = \"tv-gain\" or \"energy-limit\"",
                l["from"].as_str().unwrap_or(""),
                l["receiver"].as_str().unwrap_or(""),
                l["input"].as_str().unwrap_or(""),
                l["min_stored"].as_f64().unwrap_or(f64::NAN),
                l["epsilon"].as_f64().unwrap_or(f64::NAN),
                l["remedy"].as_str().unwrap_or("")
            ));
        }
    }
    if count(&s["recording"]["missed"]) > 0 {
        degraded.push(format!(
            "the recorder missed {} messages",
            s["recording"]["missed"]
        ));
    }
    if !failed.is_empty() {
        failed.extend(degraded);
        ("failed", failed)
    } else if !degraded.is_empty() {
        ("degraded", degraded)
    } else {
        ("ok", Vec::new())
    }
}

/// The exit code of a finished run: the launcher's own (a failure, 1)
/// unless 0; else the verdict's (`degraded_exit` for a degraded run).
pub fn exit_code(s: &Value, g: &Graph, launcher: u8) -> u8 {
    if launcher != 0 {
        return launcher;
    }
    match s["verdict"]["verdict"].as_str() {
        Some("failed") => 1,
        Some("degraded") => g.verdict.degraded_exit,
        _ => 0,
    }
}

/// The recorded series of a run-relative key: the CSV of the node port
/// that publishes it.
pub fn series_of<'a>(
    src: &'a dyn SeriesSource,
    g: &Graph,
    key: &str,
) -> Result<Cow<'a, Series>, String> {
    match publisher(g, key) {
        Some((node, port)) => src.series(&node, &port),
        None => Err(format!("no node publishes {key}")),
    }
}

/// The (node, port) that publishes a run-relative key, a channel's
/// deliveries included.
fn publisher(g: &Graph, key: &str) -> Option<(String, String)> {
    g.nodes.iter().find_map(|n| {
        n.outputs()
            .into_iter()
            .find(|(_, k)| k == key)
            .map(|(port, _)| (n.name.clone(), port))
    })
}

/// What the summary's readers (the metrics and the figures) read of a
/// run's series: (node, port) -> fields; `None` when one of them does not
/// say (a metrics kind that declares no reads,
/// [`lagnet::graph::MetricEntry::series_read`]). An unrecorded `sim`
/// keeps only these ([`lagnet::metrics::Keep::Only`]).
pub fn reads(g: &Graph) -> Option<BTreeMap<(String, String), BTreeSet<String>>> {
    let mut out: BTreeMap<(String, String), BTreeSet<String>> = BTreeMap::new();
    if let Some(m) = &g.metrics {
        let entry = crate::registry()
            .metric_kinds()
            .iter()
            .find(|e| e.name == m.kind)?;
        for r in entry.series_read(m, g)? {
            out.entry((r.node, r.port)).or_default().extend(r.fields);
        }
    }
    // a figure names columns (`q[0]`, `e`): their fields are read
    let mut read = |key: &str, cols: &[&str]| {
        if let Some(at) = publisher(g, key) {
            let fields = out.entry(at).or_default();
            for c in cols {
                let f = lagnet::metrics::field_of(c);
                if !lagnet::metrics::BASE_COLUMNS.contains(&f) {
                    fields.insert(f.to_string());
                }
            }
        }
    };
    for f in &g.figures {
        for sp in &f.series {
            let x = sp.x_field.as_deref().unwrap_or("t");
            let mut cols = vec![sp.field.as_str(), x];
            cols.extend(sp.heading.as_deref());
            read(&sp.key, &cols);
        }
        for p in &f.polygons {
            let cols: Vec<&str> = p.x.iter().chain(&p.y).map(String::as_str).collect();
            read(&p.key, &cols);
        }
        for c in &f.circles {
            if let lagnet::graph::CircleSource::Recorded {
                key, x, y, radius, ..
            } = &c.source
            {
                read(key, &[x, y, radius]);
            }
        }
    }
    Some(out)
}

/// `x` to four significant digits, as `{}` prints that (1/30 s is
/// "0.03333", not "0.03333333333333333").
fn four_digits(x: f64) -> f64 {
    if x == 0.0 || !x.is_finite() {
        return x;
    }
    let scale = 10f64.powi(3 - x.abs().log10().floor() as i32);
    (x * scale).round() / scale
}

/// "delays T: key 0.5 s, ..." for plot titles.
pub fn delays_subtitle(g: &Graph) -> String {
    let mut parts = Vec::new();
    for e in g.routes() {
        parts.push(format!("{} {}", e.from(), e.imp().delay.short()));
    }
    if parts.is_empty() {
        String::new()
    } else if parts.len() > 4 {
        // many routes do not fit a title: their number and range
        let d: Vec<f64> = g
            .routes()
            .map(|e| match &e.imp().delay {
                lagnet::net::DelayModel::Constant(v) => *v,
                lagnet::net::DelayModel::Sine { base, .. } => *base,
                lagnet::net::DelayModel::Walk { min, .. } => *min,
                lagnet::net::DelayModel::Network => f64::NAN,
                lagnet::net::DelayModel::Trace { .. } => f64::NAN,
            })
            .filter(|x| x.is_finite())
            .collect();
        let (lo, hi) = d
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
                (a.min(*x), b.max(*x))
            });
        let (lo, hi) = (four_digits(lo), four_digits(hi));
        format!("{} routes, delays {lo}-{hi} s", parts.len())
    } else {
        format!("delays: {}", parts.join(", "))
    }
}

/// Draw the graph's figures into `<dir>/plots/`.
pub fn draw_figures(dir: &Path, g: &Graph, src: &dyn SeriesSource) -> Result<Vec<PathBuf>, String> {
    let sub = delays_subtitle(g);
    let mut out = Vec::new();
    for f in &g.figures {
        out.extend(lagnet_record::plots::draw(
            f,
            &|k: &str| series_of(src, g, k),
            &sub,
            &dir.join("plots"),
        )?);
    }
    Ok(out)
}

/// The recording section: per topic, messages published and recorded;
/// what the recorder missed is said, not hidden.
pub fn recording(
    dir: &Path,
    published: &BTreeMap<String, u64>,
    recorded: Option<&BTreeMap<String, u64>>,
) -> Value {
    let Some(recorded) = recorded else {
        return json!({ "enabled": false });
    };
    let mut topics = Map::new();
    let mut missed = 0u64;
    for (k, p) in published {
        let r = recorded.get(k).copied().unwrap_or(0);
        missed += p.saturating_sub(r);
        topics.insert(k.clone(), json!({ "published": p, "recorded": r }));
    }
    if missed > 0 {
        eprintln!("lagnet: the recorder fell behind: {missed} published messages are missing from the recording (see summary.json recording.topics)");
    }
    json!({ "enabled": true, "file": dir.join(lagnet_record::RECORDING_FILE).display().to_string(), "topics": topics, "missed": missed })
}

/// A few lines for the terminal.
pub fn print(s: &Value, dir: &Path) {
    print_body(s, dir);
    let r = &s["recording"];
    if r["enabled"] == true {
        let n: u64 = r["topics"]
            .as_object()
            .map(|t| t.values().filter_map(|v| v["recorded"].as_u64()).sum())
            .unwrap_or(0);
        println!(
            "  recording {} ({n} messages, {} missed)",
            r["file"].as_str().unwrap_or(""),
            r["missed"]
        );
    }
    match s["plots"].as_array() {
        Some(p) if !p.is_empty() => println!(
            "  plots {} ({} files)",
            dir.join("plots").display(),
            p.len()
        ),
        _ if s["plots"]["error"].is_string() => println!("  plots failed: {}", s["plots"]["error"]),
        _ => {}
    }
}

fn print_body(s: &Value, dir: &Path) {
    println!("run directory: {}", dir.display());
    println!(
        "scenario {} ({}), mode {}, status {}",
        s["scenario"].as_str().unwrap_or(""),
        s["title"].as_str().unwrap_or(""),
        s["mode"].as_str().unwrap_or(""),
        s["status"].as_str().unwrap_or("")
    );
    match s["verdict"]["verdict"].as_str() {
        Some("ok") | None => {}
        Some(v) => {
            println!("  verdict {v}:");
            for r in s["verdict"]["reasons"].as_array().into_iter().flatten() {
                println!("    - {}", r.as_str().unwrap_or(""));
            }
        }
    }
    let m = &s["metrics"];
    if !m.is_null() {
        for k in [
            "final_q",
            "final_qm",
            "final_q_d",
            "final_tracking_error",
            "settle_time_s",
            "compensator_energy_final",
            "contact_interval_s",
            "contact_error",
            "free_motion_error",
            "rms_tracking_error",
            "force_reflection_error",
            "quasi_static_error_prediction",
            "b_m_final",
            "max_final_position_error",
            "max_final_heading_error",
            "final_centroid_error",
            "min_distance",
            "min_distance_pair",
            "min_distance_time_s",
            "avoidance_radius",
            "entered_avoidance_region",
            "certificate_holds",
            "coordination_error_max",
            "formation_error_max_all_slaves",
            "min_agent_distance",
            "min_obstacle_distance",
            "force_reflection",
            "final_q_v",
        ] {
            if !m[k].is_null() {
                println!("  {k:30} {}", fmt_val(&m[k]));
            }
        }
        for a in m["agents"].as_array().into_iter().flatten() {
            let mut line = format!("  {:30}", a["agent"].as_str().unwrap_or(""));
            for k in [
                "final_position_error",
                "final_heading_error",
                "final_goal_error",
                "max_speed",
                "eta",
                "delta_bound",
                "realized_sensing_error",
            ] {
                if !a[k].is_null() {
                    line += &format!(" {k} {}", fmt_val(&a[k]));
                }
            }
            println!("{line}");
        }
        for c in m["certificate"].as_array().into_iter().flatten() {
            if c["holds"] == false {
                println!(
                    "  certificate FAILS: {} (lhs {}, rhs {})",
                    c["name"].as_str().unwrap_or(""),
                    fmt_val(&c["lhs"]),
                    fmt_val(&c["rhs"])
                );
            }
        }
    }
    let t = &s["timing"];
    if let Some(nodes) = t["nodes"].as_object() {
        for (n, v) in nodes {
            if v["rate_hz"].is_null() {
                continue; // event-driven (a channel): no loop to time
            }
            println!(
                "  loop {n:10} period error p50 {:>10}  p99 {:>10}  overruns {}",
                us(&v["period_error_us"]["p50"]),
                us(&v["period_error_us"]["p99"]),
                v["overruns"]
            );
        }
        for r in t["routes"].as_array().into_iter().flatten() {
            println!(
                "  route {} -> {} ({}): age beyond delay p50 {} p99 {}, {} late{}",
                r["from"].as_str().unwrap_or(""),
                r["to"].as_str().unwrap_or(""),
                match &r["delay_s"] {
                    Value::Number(n) => format!("{n} s"),
                    Value::String(m) => m.clone(),
                    other => format!("{other}"),
                },
                us(&r["age_beyond_delay_us"]["p50"]),
                us(&r["age_beyond_delay_us"]["p99"]),
                r["late"],
                match r["applied_late_max_s"].as_f64() {
                    Some(l) if l > 0.0 => format!(
                        " (applied up to {:.0} ms late, due at {:.3} s)",
                        l * 1e3,
                        r["applied_late_max_due_s"].as_f64().unwrap_or(f64::NAN)
                    ),
                    _ => String::new(),
                }
            );
        }
        println!(
            "  dropped {}  malformed {}  refused {}  of another run {}",
            t["dropped"], t["malformed"], t["refused"], t["foreign_run"]
        );
        match t["first_late_s"].as_f64() {
            Some(d) => println!(
                "  inputs as in sim until t = {d:.3} s (the first sample that came too late for its tick was due then)"
            ),
            None => println!("  inputs as in sim: no sample came too late for its tick"),
        }
        for h in t["hosts"].as_array().into_iter().flatten() {
            let clock = match h["clock_offset_us"].as_f64() {
                Some(o) => format!(", clock {o:+.1} us ± {}", us(&h["clock_uncertainty_us"])),
                None => String::new(),
            };
            println!(
                "  host {:6} {}: bridge out {} in {} messages, crossing latency p50 {} p99 {}, cpu {:.2} s{clock}",
                h["host"].as_str().unwrap_or(""),
                h["endpoint"].as_str().unwrap_or(""),
                h["exported"],
                h["imported"],
                us(&h["crossing_latency_us"]["p50"]),
                us(&h["crossing_latency_us"]["p99"]),
                h["cpu_s"].as_f64().unwrap_or(f64::NAN)
            );
        }
    }
    for r in s["channel"]["routes"].as_array().into_iter().flatten() {
        let lossy = r["loss_rate_configured"].as_f64().unwrap_or(0.0) > 0.0;
        if lossy || r["energy"].is_object() {
            println!(
                "  channel {} {}: in {} out {} dropped {} (loss rate {:.4}, configured {:.4}), stored wave energy min {} (as delivered, held until the next delivery)",
                r["channel"].as_str().unwrap_or(""),
                r["route"].as_str().unwrap_or(""),
                r["in"],
                r["out"],
                r["dropped"],
                r["loss_rate"].as_f64().unwrap_or(f64::NAN),
                r["loss_rate_configured"].as_f64().unwrap_or(f64::NAN),
                r["energy"]["min"]
            );
        }
    }
    for l in s["passivity"]["lines"].as_array().into_iter().flatten() {
        let num = |k: &str| {
            l[k].as_f64()
                .map_or("unknown".to_string(), |x| format!("{x:.3e}"))
        };
        println!(
            "  wave line {} -> {}.{} (remedy {}): min stored {} J to t = {} s, dissipated {} J, {}{}",
            l["from"].as_str().unwrap_or(""),
            l["receiver"].as_str().unwrap_or(""),
            l["input"].as_str().unwrap_or(""),
            l["remedy"].as_str().unwrap_or(""),
            num("min_stored"),
            l["resolved_until_s"]
                .as_f64()
                .map_or("?".to_string(), |t| format!("{t:.2}")),
            num("dissipated"),
            match l["passive"].as_bool() {
                Some(true) => "passive",
                Some(false) => "NOT passive",
                None => "unknown",
            },
            match l["missing"].as_u64() {
                Some(m) if m > 0 => format!(", {m} samples missing"),
                _ => String::new(),
            }
        );
    }
}

fn fmt_val(v: &Value) -> String {
    match v {
        Value::Object(o) => o
            .iter()
            .map(|(k, v)| format!("{k} {}", fmt_val(v)))
            .collect::<Vec<_>>()
            .join(", "),
        Value::Array(a) => format!("[{}]", a.iter().map(fmt_val).collect::<Vec<_>>().join(", ")),
        Value::Number(n) => format!("{:.4}", n.as_f64().unwrap_or(f64::NAN)),
        other => other.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every series published, into two stores: one keeping all, one
    /// what the readers say.
    struct Both(lagnet::metrics::SeriesStore, lagnet::metrics::SeriesStore);

    impl lagnet::sim::SimSink for Both {
        fn published(
            &mut self,
            node: &str,
            port: &str,
            _: &str,
            now: f64,
            env: &lagnet::msg::Envelope,
        ) {
            let t = if env.hops > 0 { env.due } else { now };
            self.0.push(node, port, t, env);
            self.1.push(node, port, t, env);
        }
        fn refused(&mut self, _: &str, _: &str, _: &str) {}
    }

    /// For every graph of launch/graphs (their first 10 s) whose readers
    /// say what they read: the metrics and figures of a store that keeps
    /// only that are those of one that keeps everything, and no reader
    /// asked for anything not kept (an unrecorded `sim` steps such a
    /// graph once). formation_n keeps about a fifth of the values.
    #[test]
    fn what_the_readers_say_they_read_is_all_they_read() {
        use lagnet::metrics::{Keep, SeriesStore};
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let mut files: Vec<_> = std::fs::read_dir(root.join("launch/graphs"))
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|x| x == "toml"))
            .collect();
        files.sort();
        let (mut declared, mut not) = (Vec::new(), Vec::new());
        let tmp = std::env::temp_dir().join(format!("lagnet-reads-{}", std::process::id()));
        for p in files {
            let src = std::fs::read_to_string(&p).unwrap();
            let name = p.file_stem().unwrap().to_string_lossy().to_string();
            if src.contains("kind = \"external\"") {
                continue;
            }
            let mut g = Graph::from_toml(crate::registry(), &name, &src, &[]).unwrap();
            g.duration = g.duration.min(10.0);
            let Some(read) = reads(&g) else {
                not.push(name);
                continue;
            };
            let mut only = SeriesStore::default();
            only.keep(Keep::Only(read));
            let mut both = Both(SeriesStore::default(), only);
            let mut sim = lagnet::sim::Simulator::new(&g).unwrap();
            sim.run(g.duration, &mut both);
            sim.finish(&mut both);
            let Both(all, only) = both;
            assert_eq!(metrics(&g, &only), metrics(&g, &all), "{name}");
            let figs = |store: &SeriesStore, tag: &str| {
                let d = tmp.join(format!("{name}-{tag}"));
                draw_figures(&d, &g, store)
                    .unwrap()
                    .iter()
                    .map(|f| std::fs::read(f).unwrap())
                    .collect::<Vec<_>>()
            };
            assert_eq!(figs(&only, "only"), figs(&all, "all"), "{name}");
            assert_eq!(only.missed(), Vec::<String>::new(), "{name}");
            let values = |st: &SeriesStore| {
                st.iter()
                    .map(|(_, _, s)| s.len() * s.columns().len())
                    .sum::<usize>()
            };
            if name == "formation_n" {
                let (a, o) = (values(&all), values(&only));
                assert!(o * 4 < a, "formation_n keeps {o} of {a} values");
            }
            declared.push(name);
        }
        let _ = std::fs::remove_dir_all(&tmp);
        assert!(declared.len() >= 16, "declared {declared:?}, not {not:?}");
        for g in ["formation_n", "avoid_n_ring", "mrrc_manipulator"] {
            assert!(declared.iter().any(|n| n == g), "{g}: {declared:?}");
        }
    }

    /// The subtitle's delay range prints four significant digits.
    #[test]
    fn a_subtitle_delay_has_four_significant_digits() {
        assert_eq!(format!("{}", four_digits(1.0 / 30.0)), "0.03333");
        assert_eq!(format!("{}", four_digits(0.3)), "0.3");
        assert_eq!(format!("{}", four_digits(0.0465)), "0.0465");
        assert_eq!(format!("{}", four_digits(12.34567)), "12.35");
        assert_eq!(four_digits(0.0), 0.0);
    }

    /// A run's metrics see how late each node applied each of its inputs,
    /// by (node, key), from the nodes' reports; what no report names was
    /// on time; the figures' source sees none.
    #[test]
    fn a_run_directory_gives_its_nodes_measured_lateness() {
        let mut reports = BTreeMap::new();
        let mut r = NodeReport::default();
        for (port, key, late) in [
            ("states[0]", "a/state/rx", 0.01),
            ("reference", "m/ref", 0.0),
        ] {
            r.inputs.insert(
                port.to_string(),
                lagnet_runtime::InputReport {
                    key: key.to_string(),
                    applied_late_max_s: late,
                    ..Default::default()
                },
            );
        }
        reports.insert("coord".to_string(), r);
        let dir = Path::new("/nonexistent");
        let src = CsvDir::of_run(dir, &reports);
        assert_eq!(src.applied_late_s("coord", "a/state/rx"), 0.01);
        assert_eq!(src.applied_late_s("coord", "m/ref"), 0.0);
        assert_eq!(src.applied_late_s("other", "a/state/rx"), 0.0);
        assert_eq!(CsvDir::new(dir).applied_late_s("coord", "a/state/rx"), 0.0);
    }

    fn graph() -> Graph {
        let text = std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/graphs/mrrc_helicopter.toml"
        ))
        .unwrap();
        Graph::from_toml(
            &lagnet::kinds::builtin(),
            "mrrc_helicopter.toml",
            &text,
            &[],
        )
        .unwrap()
    }

    #[test]
    fn steal_is_the_eighth_number_of_the_cpu_line() {
        let stat =
            "cpu  2456772 110375 160722 1710474 9489 0 5913 21669 0 0\ncpu0 1 2 3 4 5 6 7 8 0 0\n";
        assert_eq!(steal_ticks(stat), Some(21669));
        assert_eq!(steal_ticks("cpu0 1 2 3\n"), None);
        assert!(
            steal_s().is_some(),
            "this is Linux: /proc/stat has a cpu line"
        );
    }

    #[test]
    fn verdicts_name_every_reason() {
        let g = graph();
        let ok = json!({ "status": "ok", "timing": { "dropped": 0, "nodes": { "plant": { "ticks": 1000, "overruns": 5 } } } });
        assert_eq!(verdict(&ok, &g), ("ok", vec![]));
        let bad = json!({
            "status": "ok",
            "timing": {
                "dropped": 3,
                "nodes": { "plant": { "ticks": 1000, "overruns": 50 } },
                "csv_skipped": [{ "node": "pd1", "port": "monitor", "rows": 7 }],
                "stale": [{ "node": "plant", "input": "command", "events": 2, "stale_s": 0.5 }],
            },
            "recording": { "missed": 4 },
            "plots": { "error": "no field q[9]" },
        });
        let (v, reasons) = verdict(&bad, &g);
        assert_eq!(v, "degraded");
        for want in [
            "figures",
            "3 messages lost",
            "node plant missed 50 of 1000",
            "7 rows of pd1.monitor.csv",
            "input command of plant",
            "recorder missed 4",
        ] {
            assert!(
                reasons.iter().any(|r| r.contains(want)),
                "{want}: {reasons:?}"
            );
        }
        // a busy hypervisor is named with the missed deadlines, a quiet one not
        let mut stolen = bad.clone();
        stolen["timing"]["machine"] = json!({ "steal_s": 1.25 });
        let (_, r) = verdict(&stolen, &g);
        assert!(
            r.iter()
                .any(|x| x.contains("missed 50 of 1000") && x.contains("hypervisor took 1.25 s")),
            "{r:?}"
        );
        stolen["timing"]["machine"] = json!({ "steal_s": 0.01 });
        let (_, r) = verdict(&stolen, &g);
        assert!(!r.iter().any(|x| x.contains("hypervisor")), "{r:?}");
        let failed = json!({ "status": "failed: node plant killed by signal 9", "timing": { "dropped": 3 } });
        let (v, reasons) = verdict(&failed, &g);
        assert_eq!(v, "failed");
        assert_eq!(reasons.len(), 2, "{reasons:?}");
        let mut s = failed.clone();
        s["verdict"] = json!({ "verdict": v });
        assert_eq!(exit_code(&s, &g, 0), 1);
        s["verdict"] = json!({ "verdict": "degraded" });
        assert_eq!(exit_code(&s, &g, 0), g.verdict.degraded_exit);
        assert_eq!(exit_code(&s, &g, 130), 130, "the launcher's own code first");
    }
}
