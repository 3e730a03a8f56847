//! `lagnet sweep`: a graph over the cartesian product of parameter values
//! (and seeds), each point a full run directory made by `lagnet sim` or
//! `lagnet run` as a child process (a point that crashes or is refused
//! does not stop the others), up to `--jobs` at a time here or as Slurm
//! job arrays (`--engine slurm`, `crate::slurm`); resumable (a point
//! whose run finished is not run again); one table of every point's
//! verdict and scalar metrics; plots of a metric against a parameter.
//!
//! Layout of `--out DIR`: `sweep.json` (what was asked), per point
//! `<name>/` (its run directory), `<name>.point.json` (its overrides and
//! seed) and `<name>.log` (its stderr); the table as `sweep.csv` and
//! `table.json`; figures `<metric>.png/.svg`. A point's name is a hash of
//! its overrides and seed, so a changed sweep reuses the points it shares
//! with an earlier one.

use crate::CheckArgs;
use clap::{Args, ValueEnum};
use serde_json::{json, Map, Value};
use std::collections::BTreeMap;
use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

#[derive(Clone, Copy, Debug, PartialEq, ValueEnum)]
pub enum Mode {
    Sim,
    Run,
}

/// Where a sweep's points run.
#[derive(Clone, Copy, Debug, PartialEq, ValueEnum)]
pub enum Engine {
    // child processes on this machine, `--jobs` at a time
    Local,
    // Slurm job arrays (up to 1000 tasks each), submitted with sbatch
    Slurm,
}

#[derive(Args, Clone)]
pub struct SweepArgs {
    #[command(flatten)]
    pub check: CheckArgs,
    /// A parameter and its values: `key=v1,v2,...` or `key=start:stop:count`
    /// (count values, evenly spaced, both ends included). Repeatable; the
    /// points are the cartesian product, the first --vary varying slowest.
    #[arg(long = "vary", value_name = "KEY=VALUES", required = true)]
    pub vary: Vec<String>,
    /// Seeds per point: the graph's seed, +1, ..., +N-1.
    #[arg(long, default_value_t = 1)]
    pub seeds: u64,
    /// `sim` (deterministic, parallel) or `run` (processes in real time).
    #[arg(long, value_enum, default_value_t = Mode::Sim)]
    pub mode: Mode,
    /// Points run at once; default: the cores in `sim`, 1 in `run` (real
    /// time runs compete for the CPU, which changes their results). With
    /// `--engine slurm`: the array's throttle (`%N`), default none.
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Where the points run: `local` (processes on this machine) or
    /// `slurm` (job arrays through sbatch; the sweep directory, the graph
    /// and the lagnet executable must be at the same paths on the compute
    /// nodes).
    #[arg(long, value_enum, default_value_t = Engine::Local)]
    pub engine: Engine,
    /// With `--engine slurm`: an option for sbatch, as it is
    /// (`--sbatch=--partition=batch`, `--sbatch=--time=10`); repeatable.
    #[arg(long = "sbatch", value_name = "OPTION", allow_hyphen_values = true)]
    pub sbatch: Vec<String>,
    /// With `--engine slurm`: points per array task, run one after the
    /// other. A scheduler spends about a second starting each task; pack
    /// points that take less.
    #[arg(long, default_value_t = 1)]
    pub per_task: usize,
    /// Sweep directory.
    #[arg(long)]
    pub out: PathBuf,
    /// Duration of every point (simulated s); default from the graph.
    #[arg(long)]
    pub duration: Option<f64>,
    /// Keep each point's MCAP recording (off: sweeps are about metrics).
    #[arg(long)]
    pub record: bool,
    /// Plot this metric (a column of the table, e.g. `final_error_to_q_d[0]`)
    /// against `--against`; repeatable.
    #[arg(long = "plot", value_name = "METRIC")]
    pub plot: Vec<String>,
    /// A dashed reference line on every plot: `x=VALUE[:LABEL]` (a bound
    /// on the varied key, e.g. a crowd bound) or `y=VALUE[:LABEL]` (one on
    /// the metric); repeatable.
    #[arg(long = "mark", value_name = "AXIS=VALUE[:LABEL]")]
    pub mark: Vec<String>,
    /// The varied key the plots put on x; default the first --vary.
    #[arg(long)]
    pub against: Option<String>,
}

/// One --vary: the override key and its values as text.
#[derive(Debug, Clone, PartialEq)]
pub struct Vary {
    pub key: String,
    pub values: Vec<String>,
}

/// Split `s` at the commas outside brackets and braces.
fn split_top(s: &str) -> Vec<String> {
    let (mut out, mut cur, mut depth) = (Vec::new(), String::new(), 0i32);
    for c in s.chars() {
        match c {
            '[' | '{' => depth += 1,
            ']' | '}' => depth -= 1,
            _ => {}
        }
        if c == ',' && depth == 0 {
            out.push(cur.trim().to_string());
            cur.clear();
        } else {
            cur.push(c);
        }
    }
    out.push(cur.trim().to_string());
    out
}

/// Parse one `--vary key=v1,v2` or `--vary key=start:stop:count`.
pub fn parse_vary(arg: &str) -> Result<Vary, String> {
    let bad = |m: &str| format!("--vary {arg}: {m}");
    let (key, vals) = arg
        .split_once('=')
        .ok_or_else(|| bad("expected KEY=VALUES (v1,v2,... or start:stop:count)"))?;
    let key = key.trim();
    if key.is_empty() || key.contains(char::is_whitespace) {
        return Err(bad("the key is empty or has spaces"));
    }
    let vals = vals.trim();
    let range: Vec<&str> = vals.split(':').collect();
    let values = if range.len() == 3 && !vals.contains(',') && !vals.starts_with('[') {
        let num = |s: &str, what: &str| {
            s.trim()
                .parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .ok_or_else(|| bad(&format!("{what} `{s}` is not a finite number")))
        };
        let (a, b) = (num(range[0], "start")?, num(range[1], "stop")?);
        let n: usize = range[2]
            .trim()
            .parse()
            .ok()
            .filter(|n| (1..=10_000).contains(n))
            .ok_or_else(|| bad("count must be an integer from 1 to 10000"))?;
        (0..n)
            .map(|i| {
                let x = if n == 1 {
                    a
                } else {
                    a + (b - a) * i as f64 / (n - 1) as f64
                };
                // the shortest text that reads back as x
                format!("{x:?}")
            })
            .collect()
    } else {
        split_top(vals)
    };
    if values.iter().any(String::is_empty) {
        return Err(bad("an empty value"));
    }
    Ok(Vary {
        key: key.to_string(),
        values,
    })
}

/// One point of the sweep: its overrides (in --vary order) and seed.
#[derive(Debug, Clone, PartialEq)]
pub struct Point {
    pub values: Vec<(String, String)>,
    pub seed: u64,
}

impl Point {
    /// The `--set` arguments of the point.
    pub fn sets(&self) -> Vec<String> {
        self.values
            .iter()
            .map(|(k, v)| format!("{k}={v}"))
            .collect()
    }

    /// A stable directory name: a hash (FNV-1a, 64 bits) of the overrides
    /// and the seed.
    pub fn name(&self) -> String {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        let text = format!("{}|seed={}", self.sets().join("|"), self.seed);
        for b in text.bytes() {
            h ^= b as u64;
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
        format!("p-{h:016x}")
    }

    fn json(&self) -> Value {
        json!({ "set": self.sets(), "seed": self.seed })
    }
}

/// The cartesian product of `vary` (first varying slowest) times the seeds
/// `base .. base + seeds`.
pub fn points(vary: &[Vary], base_seed: u64, seeds: u64) -> Vec<Point> {
    let mut out = vec![Vec::new()];
    for v in vary {
        let mut next = Vec::new();
        for prefix in &out {
            for val in &v.values {
                let mut p: Vec<(String, String)> = prefix.clone();
                p.push((v.key.clone(), val.clone()));
                next.push(p);
            }
        }
        out = next;
    }
    out.into_iter()
        .flat_map(|values| {
            (0..seeds.max(1)).map(move |k| Point {
                values: values.clone(),
                seed: base_seed.wrapping_add(k),
            })
        })
        .collect()
}

/// Every leaf of a summary's metrics with its flattened name (`a.b`,
/// `a[3]`, `a[0].b`), in order; tables and arrays are walked into.
fn metric_leaves<'a>(v: &'a Value, f: &mut dyn FnMut(String, &'a Value)) {
    fn walk<'a>(prefix: &str, v: &'a Value, f: &mut dyn FnMut(String, &'a Value)) {
        match v {
            Value::Array(a) => {
                for (i, x) in a.iter().enumerate() {
                    walk(&format!("{prefix}[{i}]"), x, f);
                }
            }
            Value::Object(m) => {
                for (k, x) in m {
                    let p = if prefix.is_empty() {
                        k.clone()
                    } else {
                        format!("{prefix}.{k}")
                    };
                    walk(&p, x, f);
                }
            }
            leaf => f(prefix.to_string(), leaf),
        }
    }
    walk("", v, f);
}

/// The scalar metrics of a summary, flattened: `a.b`, `a[3]`, `a[0].b`;
/// numbers and booleans (as 0/1) only.
pub fn flatten_metrics(v: &Value) -> Vec<(String, f64)> {
    let mut out = Vec::new();
    metric_leaves(v, &mut |name, x| match x {
        Value::Number(n) => out.extend(n.as_f64().map(|x| (name, x))),
        Value::Bool(b) => out.push((name, if *b { 1.0 } else { 0.0 })),
        _ => {}
    });
    out
}

/// The names [`flatten_metrics`] gives a summary's metrics, with the
/// ones whose value is null (not computable in a short run) as well.
pub fn metric_names(v: &Value) -> Vec<String> {
    let mut out = Vec::new();
    if !v.is_null() {
        metric_leaves(v, &mut |name, x| {
            if !x.is_string() {
                out.push(name);
            }
        });
    }
    out
}

/// Is every `--plot` metric a column the points will have? Asked of a
/// short `sim` of the sweep's first point (its metrics have the names a
/// full run's have), before any point runs; `Ok` with a warning when the
/// probe itself cannot tell (the graph does not simulate, its metrics
/// fail on so short a run).
fn check_plots(exe: &Path, a: &SweepArgs, first: &[String], seed: u64) -> Result<(), String> {
    let dir = std::env::temp_dir().join(format!("lagnet-plot-check-{}", std::process::id()));
    let mut cmd = Command::new(exe);
    cmd.arg("sim").arg(&a.check.graph);
    for s in a.check.set.iter().chain(first) {
        cmd.arg("--set").arg(s);
    }
    let probe_s = a.duration.unwrap_or(f64::INFINITY).min(PLOT_CHECK_S);
    cmd.args([
        "--seed",
        &seed.to_string(),
        "--duration",
        &probe_s.to_string(),
    ])
    .args(["--no-record", "--quiet", "--force", "--out"])
    .arg(&dir)
    .stdin(Stdio::null())
    .stdout(Stdio::null())
    .stderr(Stdio::null());
    let summary = cmd
        .status()
        .ok()
        .filter(|st| st.success())
        .and_then(|_| std::fs::read_to_string(dir.join("summary.json")).ok())
        .and_then(|t| serde_json::from_str::<Value>(&t).ok());
    let _ = std::fs::remove_dir_all(&dir);
    let Some(s) = summary.filter(|s| s["metrics"]["error"].is_null()) else {
        eprintln!(
            "lagnet sweep: could not check --plot before the points ({probe_s} s of `sim` of the first point gave no metrics); a metric no point has is reported at the end"
        );
        return Ok(());
    };
    let mut names = metric_names(&s["metrics"]);
    names.extend(
        passivity_columns(&s["passivity"])
            .into_iter()
            .map(|(k, _)| k),
    );
    names.push("wall_s".into());
    // a metric a short run leaves null may become a table or an array in
    // a full one (`contact_error` before any contact): its parts pass
    let open: Vec<String> = names
        .iter()
        .filter(|n| {
            s["metrics"]
                .pointer(&json_pointer(n))
                .is_some_and(Value::is_null)
        })
        .cloned()
        .collect();
    for m in &a.plot {
        let inside_open = open.iter().any(|n| {
            m.strip_prefix(n.as_str())
                .is_some_and(|r| r.starts_with(['.', '[']))
        });
        if names.contains(m) || inside_open {
            continue;
        }
        // the names that share the metric's stem, else the first few
        let stem = m.split(['[', '.']).next().unwrap_or(m);
        let near: Vec<&str> = names
            .iter()
            .filter(|n| n.split(['[', '.']).next() == Some(stem))
            .map(String::as_str)
            .collect();
        let shown: Vec<&str> = if near.is_empty() {
            names.iter().take(12).map(String::as_str).collect()
        } else {
            near.iter().take(12).copied().collect()
        };
        return Err(format!(
            "--plot {m}: the graph's summary has no such metric (nothing was run); {} of its {} metrics: {}",
            if near.is_empty() { "the first" } else { "the nearest" },
            names.len(),
            shown.join(", ")
        ));
    }
    Ok(())
}

/// The JSON pointer of a flattened metric name (`a.b[2]` -> `/a/b/2`).
fn json_pointer(name: &str) -> String {
    let mut p = String::new();
    for part in name.split('.') {
        let (key, idx) = match part.split_once('[') {
            Some((k, rest)) => (k, Some(rest)),
            None => (part, None),
        };
        p.push('/');
        p += &key.replace('~', "~0").replace('/', "~1");
        if let Some(rest) = idx {
            for i in rest.split('[') {
                p.push('/');
                p += i.trim_end_matches(']');
            }
        }
    }
    p
}

/// Simulated seconds of the probe that checks `--plot` (`check_plots`).
const PLOT_CHECK_S: f64 = 0.5;

/// What became of a point.
#[derive(Debug, Clone)]
struct Outcome {
    status: String,
    verdict: Value,
    wall_s: Option<f64>,
    metrics: Vec<(String, f64)>,
    reason: Option<String>,
}

/// Read a finished point's run directory: `None` if it did not finish.
fn finished(dir: &Path) -> Option<Outcome> {
    let text = std::fs::read_to_string(dir.join("summary.json")).ok()?;
    let s: Value = serde_json::from_str(&text).ok()?;
    let verdict = s["verdict"].clone();
    Some(Outcome {
        status: verdict["verdict"].as_str().unwrap_or("unknown").to_string(),
        verdict,
        wall_s: s["wall_time_s"].as_f64(),
        metrics: {
            let mut m = flatten_metrics(&s["metrics"]);
            m.extend(passivity_columns(&s["passivity"]));
            m
        },
        reason: None,
    })
}

/// The wave lines' certificate as table columns: over all lines
/// `passivity.passive` (0/1), `passivity.min_stored` (J) and
/// `passivity.dissipated` (J, summed), then per line (in the summary's
/// order) `passivity.line<i>.min_stored` and `.dissipated`.
fn passivity_columns(p: &Value) -> Vec<(String, f64)> {
    let lines = p["lines"].as_array().cloned().unwrap_or_default();
    if lines.is_empty() {
        return Vec::new();
    }
    let mut out = Vec::new();
    if let Some(b) = p["passive"].as_bool() {
        out.push(("passivity.passive".to_string(), f64::from(u8::from(b))));
    }
    let num = |l: &Value, k: &str| l[k].as_f64();
    if let Some(m) = lines
        .iter()
        .map(|l| num(l, "min_stored"))
        .collect::<Option<Vec<f64>>>()
    {
        out.push((
            "passivity.min_stored".to_string(),
            m.iter().copied().fold(f64::INFINITY, f64::min),
        ));
    }
    if let Some(d) = lines
        .iter()
        .map(|l| num(l, "dissipated"))
        .collect::<Option<Vec<f64>>>()
    {
        out.push(("passivity.dissipated".to_string(), d.iter().sum()));
    }
    for (i, l) in lines.iter().enumerate() {
        for k in ["min_stored", "dissipated"] {
            if let Some(x) = num(l, k) {
                out.push((format!("passivity.line{i}.{k}"), x));
            }
        }
    }
    out
}

fn point_matches(file: &Path, p: &Point) -> bool {
    std::fs::read_to_string(file)
        .ok()
        .and_then(|t| serde_json::from_str::<Value>(&t).ok())
        .is_some_and(|v| v == p.json())
}

pub fn sweep(a: &SweepArgs) -> Result<u8, String> {
    let t0 = Instant::now();
    lagnet_runtime::install_signal_handlers();
    let vary: Vec<Vary> = a
        .vary
        .iter()
        .map(|s| parse_vary(s))
        .collect::<Result<_, _>>()?;
    for (i, v) in vary.iter().enumerate() {
        if vary[..i].iter().any(|w| w.key == v.key) {
            return Err(format!("--vary {}: the key is varied twice", v.key));
        }
    }
    if a.engine == Engine::Local && (!a.sbatch.is_empty() || a.per_task != 1) {
        return Err("--sbatch and --per-task are options of --engine slurm".into());
    }
    if a.per_task == 0 {
        return Err("--per-task: at least 1".into());
    }
    if a.seeds == 0 || a.seeds > 100_000 {
        return Err("--seeds: from 1 to 100000".into());
    }
    let against = a.against.clone().unwrap_or_else(|| vary[0].key.clone());
    if !vary.iter().any(|v| v.key == against) {
        return Err(format!("--against {against}: not a varied key"));
    }
    // The graph and every key must be right before anything starts: the
    // first value of every --vary applied together.
    let first: Vec<String> = vary
        .iter()
        .map(|v| format!("{}={}", v.key, v.values[0]))
        .collect();
    let with = |sets: &[String]| {
        let mut c = a.check.clone();
        c.set.extend_from_slice(sets);
        c
    };
    let g = crate::load(&with(&first), None, a.duration, None).map_err(|e| {
        format!(
            "the sweep's first point ({}) does not load: {e}",
            first.join(" ")
        )
    })?;
    let exe = std::env::current_exe().map_err(|e| format!("lagnet executable: {e}"))?;
    let pts = points(&vary, g.seed, a.seeds);
    let jobs = a
        .jobs
        .unwrap_or(match a.mode {
            Mode::Sim => std::thread::available_parallelism().map_or(1, |n| n.get()),
            Mode::Run => 1,
        })
        .max(1);
    let marks = a
        .mark
        .iter()
        .map(|m| lagnet_record::plots::Mark::parse(m))
        .collect::<Result<Vec<_>, _>>()?;
    if !a.plot.is_empty() {
        check_plots(&exe, a, &first, g.seed)?;
    }
    std::fs::create_dir_all(&a.out).map_err(|e| format!("{}: {e}", a.out.display()))?;
    let spec = json!({
        "graph": a.check.graph.display().to_string(),
        "set": a.check.set,
        "vary": vary.iter().map(|v| json!({ "key": v.key, "values": v.values })).collect::<Vec<_>>(),
        "seeds": a.seeds,
        "mode": format!("{:?}", a.mode).to_lowercase(),
        "engine": format!("{:?}", a.engine).to_lowercase(),
        "duration": a.duration,
        "points": pts.len(),
    });
    std::fs::write(
        a.out.join("sweep.json"),
        serde_json::to_string_pretty(&spec).expect("json"),
    )
    .map_err(|e| format!("{}: {e}", a.out.display()))?;

    let mut outcomes: Vec<Option<Outcome>> = vec![None; pts.len()];
    let mut todo = Vec::new();
    let mut reused = 0usize;
    for (i, p) in pts.iter().enumerate() {
        let dir = a.out.join(p.name());
        let pfile = a.out.join(format!("{}.point.json", p.name()));
        if point_matches(&pfile, p) {
            if let Some(o) = finished(&dir) {
                outcomes[i] = Some(o);
                reused += 1;
                continue;
            }
        }
        // refused before it starts (a stability certificate, a bad value):
        // an outcome of the sweep, not a failure of it
        if let Err(e) = crate::load(&with(&p.sets()), None, a.duration, Some(p.seed)) {
            outcomes[i] = Some(Outcome {
                status: "refused".into(),
                verdict: Value::Null,
                wall_s: None,
                metrics: Vec::new(),
                reason: Some(e),
            });
            continue;
        }
        std::fs::write(
            &pfile,
            serde_json::to_string_pretty(&p.json()).expect("json"),
        )
        .map_err(|e| format!("{}: {e}", pfile.display()))?;
        todo.push(i);
    }
    let how = match (a.engine, a.jobs) {
        (Engine::Local, _) => format!("{jobs} at a time"),
        (Engine::Slurm, Some(j)) => format!("as Slurm job arrays, {j} at a time"),
        (Engine::Slurm, None) => "as Slurm job arrays".to_string(),
    };
    eprintln!(
        "lagnet sweep: {} points ({} finished earlier, {} refused, {} to run, {how})",
        pts.len(),
        reused,
        outcomes
            .iter()
            .flatten()
            .filter(|o| o.status == "refused")
            .count(),
        todo.len()
    );

    let mut progress = Progress::new(todo.len());
    match a.engine {
        Engine::Local => run_local(a, &exe, &pts, todo, jobs, &mut outcomes, &mut progress)?,
        Engine::Slurm => run_slurm(a, &exe, &pts, todo, &mut outcomes, &mut progress)?,
    }

    let outcomes: Vec<Outcome> = outcomes
        .into_iter()
        .map(|o| o.expect("every point ran"))
        .collect();
    let table = write_table(&a.out, &vary, &pts, &outcomes)?;
    for m in &a.plot {
        let files = plot(&a.out, &vary, &against, m, &table, &marks)?;
        for f in files {
            eprintln!("lagnet sweep: {}", f.display());
        }
    }
    let failed = outcomes.iter().filter(|o| o.status == "failed").count();
    let count = |s: &str| outcomes.iter().filter(|o| o.status == s).count();
    println!(
        "{}: {} points in {:.1} s: {} ok, {} degraded, {} failed, {} refused ({} from an earlier sweep)",
        a.out.join("sweep.csv").display(),
        pts.len(),
        t0.elapsed().as_secs_f64(),
        count("ok"),
        count("degraded"),
        failed,
        count("refused"),
        reused
    );
    Ok(if failed > 0 { 1 } else { 0 })
}

/// The command line that runs point `p` into `out/<name>`, the lagnet
/// executable first: what a local sweep starts and a Slurm task runs.
/// The command line of point `p`; `threads`: the `--threads` of a
/// simulated point (None: `lagnet sim`'s default where it runs).
fn point_argv(
    exe: &Path,
    a: &SweepArgs,
    graph: &Path,
    out: &Path,
    p: &Point,
    threads: Option<usize>,
) -> Vec<OsString> {
    let mut v: Vec<OsString> = vec![exe.into()];
    v.push(
        match a.mode {
            Mode::Sim => "sim",
            Mode::Run => "run",
        }
        .into(),
    );
    v.push(graph.into());
    for s in a.check.set.iter().chain(p.sets().iter()) {
        v.push("--set".into());
        v.push(s.into());
    }
    v.push("--seed".into());
    v.push(p.seed.to_string().into());
    v.push("--out".into());
    v.push(out.join(p.name()).into());
    v.push("--force".into());
    v.push("--quiet".into());
    if let Some(d) = a.duration {
        v.push("--duration".into());
        v.push(d.to_string().into());
    }
    if !a.record {
        v.push("--no-record".into());
    }
    if let (Mode::Sim, Some(t)) = (a.mode, threads) {
        v.push("--threads".into());
        v.push(t.to_string().into());
    }
    v
}

/// The threads each of `running` simulated points may use so that they
/// share `cores` without oversubscribing them: points in parallel first,
/// threads within a point with the cores left over, at most what `lagnet
/// sim` takes by itself on that many cores (`simulate::threads_for`).
fn threads_per_point(cores: usize, running: usize, recorded: bool) -> usize {
    (cores / running.max(1)).clamp(1, crate::simulate::threads_for(cores, recorded).max(1))
}

/// A point that ran and left no summary: failed, with `why` and the last
/// line of its log.
fn failed(out: &Path, p: &Point, why: &str, wall_s: Option<f64>) -> Outcome {
    let log = std::fs::read_to_string(out.join(format!("{}.log", p.name()))).unwrap_or_default();
    Outcome {
        status: "failed".into(),
        verdict: Value::Null,
        wall_s,
        metrics: Vec::new(),
        reason: Some(format!(
            "{why}: {}",
            log.lines().last().unwrap_or("no output")
        )),
    }
}

/// The progress of the points that run: a bar redrawn in place in a
/// terminal (a point that is not `ok` gets its own line above it), one
/// line per point otherwise.
struct Progress {
    total: usize,
    done: usize,
    started: Instant,
    tty: bool,
}

impl Progress {
    fn new(total: usize) -> Self {
        Self {
            total,
            done: 0,
            started: Instant::now(),
            tty: std::io::IsTerminal::is_terminal(&std::io::stderr()),
        }
    }

    fn point(&mut self, p: &Point, o: &Outcome, took_s: f64) {
        self.done += 1;
        let (done, total) = (self.done, self.total);
        let eta = self.started.elapsed().as_secs_f64() / done as f64 * (total - done) as f64;
        let line = format!(
            "[{done}/{total}] {} seed={}: {}{} ({took_s:.1} s), ETA {eta:.0} s",
            p.sets().join(" "),
            p.seed,
            o.status,
            o.reason
                .as_ref()
                .map(|r| format!(": {r}"))
                .unwrap_or_default(),
        );
        if self.tty {
            if o.status != "ok" {
                eprintln!("\r\x1b[2K{line}");
            }
            eprint!("\r\x1b[2K{}", bar(done, total, eta, 30));
            if done == total {
                eprintln!();
            }
        } else {
            eprintln!("{line}");
        }
    }
}

/// The local engine: `jobs` child processes at a time.
fn run_local(
    a: &SweepArgs,
    exe: &Path,
    pts: &[Point],
    todo: Vec<usize>,
    jobs: usize,
    outcomes: &mut [Option<Outcome>],
    progress: &mut Progress,
) -> Result<(), String> {
    let mut running: Vec<(usize, Child, Instant)> = Vec::new();
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let threads = threads_per_point(cores, jobs.min(todo.len()), a.record);
    let mut queue = todo.into_iter();
    loop {
        while running.len() < jobs {
            let Some(i) = queue.next() else { break };
            let p = &pts[i];
            let log = std::fs::File::create(a.out.join(format!("{}.log", p.name())))
                .map_err(|e| format!("{}: {e}", a.out.display()))?;
            let argv = point_argv(exe, a, &a.check.graph, &a.out, p, Some(threads));
            let child = Command::new(&argv[0])
                .args(&argv[1..])
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(Stdio::from(log))
                .spawn()
                .map_err(|e| format!("{}: {e}", exe.display()))?;
            running.push((i, child, Instant::now()));
        }
        if running.is_empty() {
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(10));
        if lagnet_runtime::stop_requested() {
            for (_, c, _) in &mut running {
                let _ = c.kill();
                let _ = c.wait();
            }
            return Err(
                "interrupted: the finished points are kept; run the same sweep again to resume"
                    .into(),
            );
        }
        let mut k = 0;
        while k < running.len() {
            let Some(st) = running[k].1.try_wait().map_err(|e| e.to_string())? else {
                k += 1;
                continue;
            };
            let (i, _, t) = running.swap_remove(k);
            let p = &pts[i];
            let took = t.elapsed().as_secs_f64();
            let o = finished(&a.out.join(p.name()))
                .unwrap_or_else(|| failed(&a.out, p, &st.to_string(), Some(took)));
            progress.point(p, &o, took);
            outcomes[i] = Some(o);
        }
    }
}

/// The Slurm engine: the points as job arrays (`crate::slurm`), every
/// path absolute (the tasks start in whatever directory a node gives).
fn run_slurm(
    a: &SweepArgs,
    exe: &Path,
    pts: &[Point],
    todo: Vec<usize>,
    outcomes: &mut [Option<Outcome>],
    progress: &mut Progress,
) -> Result<(), String> {
    use crate::slurm::{self, TaskEnd};
    if todo.is_empty() {
        return Ok(());
    }
    let abs = |p: &Path| std::fs::canonicalize(p).map_err(|e| format!("{}: {e}", p.display()));
    let (graph, out) = (abs(&a.check.graph)?, abs(&a.out)?);
    let tasks: Vec<slurm::Task> = todo
        .iter()
        .map(|&i| slurm::Task {
            name: pts[i].name(),
            argv: point_argv(exe, a, &graph, &out, &pts[i], None),
        })
        .collect();
    let opt = slurm::Options {
        throttle: a.jobs,
        per_task: a.per_task,
        sbatch: a.sbatch.clone(),
    };
    let sub = slurm::submit(&out, &tasks, &opt)?;
    eprintln!(
        "lagnet sweep: submitted Slurm job{} {} ({})",
        if sub.job_ids().len() > 1 { "s" } else { "" },
        sub.job_ids()
            .iter()
            .map(u64::to_string)
            .collect::<Vec<_>>()
            .join(", "),
        out.join("slurm").display()
    );
    let started = Instant::now();
    slurm::follow(
        &out,
        &tasks,
        &sub,
        &lagnet_runtime::stop_requested,
        &mut |k, end| {
            let (i, p) = (todo[k], &pts[todo[k]]);
            let o = match finished(&out.join(p.name())) {
                Some(o) => o,
                None => match end {
                    TaskEnd::Exited(c) => failed(&out, p, &format!("exit code {c}"), None),
                    TaskEnd::Lost(state) => failed(
                        &out,
                        p,
                        &format!("its Slurm task ended without an exit code ({state})"),
                        None,
                    ),
                },
            };
            let took = o.wall_s.unwrap_or_else(|| started.elapsed().as_secs_f64());
            progress.point(p, &o, took);
            outcomes[i] = Some(o);
        },
    )
}

/// The table: one row per point (varied values, seed, status, verdict
/// reasons, wall time, every scalar metric), as CSV and JSON.
fn write_table(
    out: &Path,
    vary: &[Vary],
    pts: &[Point],
    outcomes: &[Outcome],
) -> Result<Vec<Map<String, Value>>, String> {
    let mut metric_cols: Vec<String> = Vec::new();
    for o in outcomes {
        for (k, _) in &o.metrics {
            if !metric_cols.contains(k) {
                metric_cols.push(k.clone());
            }
        }
    }
    let mut rows = Vec::new();
    for (p, o) in pts.iter().zip(outcomes) {
        let mut r = Map::new();
        r.insert("point".into(), json!(p.name()));
        for (k, v) in &p.values {
            r.insert(k.clone(), cell_value(v));
        }
        r.insert("seed".into(), json!(p.seed));
        r.insert("status".into(), json!(o.status));
        r.insert(
            "reasons".into(),
            json!(o
                .reason
                .clone()
                .map(|x| vec![Value::String(x)])
                .or_else(|| o.verdict["reasons"].as_array().cloned())
                .unwrap_or_default()),
        );
        r.insert("wall_s".into(), json!(o.wall_s));
        let m: BTreeMap<&str, f64> = o.metrics.iter().map(|(k, v)| (k.as_str(), *v)).collect();
        for c in &metric_cols {
            r.insert(c.clone(), json!(m.get(c.as_str())));
        }
        rows.push(r);
    }
    let mut cols: Vec<String> = vec!["point".into()];
    cols.extend(vary.iter().map(|v| v.key.clone()));
    cols.extend(["seed", "status", "reasons", "wall_s"].map(String::from));
    cols.extend(metric_cols);
    let cell = |v: &Value| -> String {
        match v {
            Value::Null => String::new(),
            Value::String(s) => csv_quote(s),
            Value::Array(a) => csv_quote(
                &a.iter()
                    .map(|x| x.as_str().map_or_else(|| x.to_string(), str::to_string))
                    .collect::<Vec<_>>()
                    .join("; "),
            ),
            other => other.to_string(),
        }
    };
    let mut text = cols
        .iter()
        .map(|c| csv_quote(c))
        .collect::<Vec<_>>()
        .join(",")
        + "\n";
    for r in &rows {
        let line: Vec<String> = cols
            .iter()
            .map(|c| r.get(c).map(cell).unwrap_or_default())
            .collect();
        text += &line.join(",");
        text.push('\n');
    }
    let csv = out.join("sweep.csv");
    std::fs::write(&csv, text).map_err(|e| format!("{}: {e}", csv.display()))?;
    let js = out.join("table.json");
    std::fs::write(&js, serde_json::to_string_pretty(&rows).expect("json"))
        .map_err(|e| format!("{}: {e}", js.display()))?;
    Ok(rows)
}

fn csv_quote(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// How a table cell holds a varied value: numbers as numbers (so the JSON
/// plots and sorts), anything else (a table, an array, a word) as its text.
fn cell_value(v: &str) -> Value {
    v.parse::<f64>().map_or_else(|_| json!(v), |x| json!(x))
}

/// The x axis of a sweep's plots: numbers, or the varied values as
/// categories in `--vary` order when any of them is not a number (a
/// table such as a Gilbert-Elliott loss setting, a word, an array).
#[derive(Debug, Clone, PartialEq)]
pub enum Axis {
    Numbers,
    Categories(Vec<String>),
}

impl Axis {
    pub fn of(v: &Vary) -> Axis {
        if v.values.iter().all(|x| cell_value(x).is_number()) {
            Axis::Numbers
        } else {
            Axis::Categories(v.values.clone())
        }
    }

    /// Where a row's value falls on the axis: the number itself, or the
    /// index of its category.
    fn x(&self, cell: &Value) -> Option<f64> {
        match self {
            Axis::Numbers => cell.as_f64(),
            Axis::Categories(c) => c
                .iter()
                .position(|v| cell_value(v) == *cell)
                .map(|i| i as f64),
        }
    }
}

/// Lines of `metric` against the varied key `against`: one per value of
/// the other varied keys, each x with the mean and the min-max over seeds.
/// On a category axis ([`Axis::of`]) x is the category's index.
pub fn plot_lines(
    vary: &[Vary],
    against: &str,
    metric: &str,
    rows: &[Map<String, Value>],
) -> Result<Vec<lagnet_record::plots::SweepLine>, String> {
    let axis = vary
        .iter()
        .find(|v| v.key == against)
        .map(Axis::of)
        .ok_or_else(|| format!("--against {against}: not a varied key"))?;
    let others: Vec<&Vary> = vary.iter().filter(|v| v.key != against).collect();
    let mut groups: BTreeMap<String, BTreeMap<u64, (f64, Vec<f64>)>> = BTreeMap::new();
    let mut order: Vec<String> = Vec::new();
    let mut any_metric = false;
    for r in rows {
        let Some(x) = r.get(against).and_then(|c| axis.x(c)) else {
            // a row of another sweep's table, or edited by hand
            continue;
        };
        let label = others
            .iter()
            .map(|o| {
                // the value as the --vary wrote it
                let cell = r.get(&o.key).cloned().unwrap_or(Value::Null);
                let v = o
                    .values
                    .iter()
                    .find(|v| cell_value(v) == cell)
                    .cloned()
                    .unwrap_or_else(|| {
                        cell.as_str()
                            .map_or_else(|| cell.to_string(), str::to_string)
                    });
                format!("{} = {v}", o.key)
            })
            .collect::<Vec<_>>()
            .join(", ");
        if !order.contains(&label) {
            order.push(label.clone());
        }
        let e = groups
            .entry(label)
            .or_default()
            .entry(x.to_bits())
            .or_insert((x, Vec::new()));
        if let Some(y) = r.get(metric).and_then(Value::as_f64) {
            any_metric = true;
            e.1.push(y);
        }
    }
    if !any_metric {
        return Err(format!(
            "--plot {metric}: no point has this metric (the columns of sweep.csv are the metric names)"
        ));
    }
    Ok(order
        .into_iter()
        .map(|label| {
            let mut pts: Vec<(f64, f64, f64, f64)> = groups[&label]
                .values()
                .filter(|(_, ys)| !ys.is_empty())
                .map(|(x, ys)| {
                    let mean = ys.iter().sum::<f64>() / ys.len() as f64;
                    let lo = ys.iter().copied().fold(f64::INFINITY, f64::min);
                    let hi = ys.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                    (*x, mean, lo, hi)
                })
                .collect();
            pts.sort_by(|a, b| a.0.total_cmp(&b.0));
            lagnet_record::plots::SweepLine {
                label: if label.is_empty() {
                    metric.to_string()
                } else {
                    label
                },
                points: pts,
            }
        })
        .collect())
}

fn plot(
    out: &Path,
    vary: &[Vary],
    against: &str,
    metric: &str,
    rows: &[Map<String, Value>],
    marks: &[lagnet_record::plots::Mark],
) -> Result<Vec<PathBuf>, String> {
    let lines = plot_lines(vary, against, metric, rows)?;
    let file: String = metric
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
        .collect();
    let categories = match vary.iter().find(|v| v.key == against).map(Axis::of) {
        Some(Axis::Categories(c)) => Some(c),
        _ => None,
    };
    let title = if categories.is_some() {
        format!("{metric} for each {against} (mean, box: min-max over seeds)")
    } else {
        format!("{metric} against {against} (mean, min-max over seeds)")
    };
    lagnet_record::plots::draw_sweep(
        &title,
        against,
        metric,
        &lines,
        categories.as_deref(),
        marks,
        &out.join(file),
    )
}

/// A progress bar: `[#####-----] 12/40 (30 %), ETA 8 s`.
fn bar(done: usize, total: usize, eta_s: f64, width: usize) -> String {
    let frac = if total == 0 {
        1.0
    } else {
        done as f64 / total as f64
    };
    let full = ((frac * width as f64).round() as usize).min(width);
    format!(
        "[{}{}] {done}/{total} ({:.0} %), ETA {:.0} s",
        "#".repeat(full),
        "-".repeat(width - full),
        frac * 100.0,
        eta_s
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn simulated_points_share_the_cores_without_oversubscribing_them() {
        // as many points as cores: one thread each
        assert_eq!(threads_per_point(2, 2, true), 1);
        assert_eq!(threads_per_point(8, 8, true), 1);
        assert_eq!(threads_per_point(8, 12, true), 1);
        assert_eq!(threads_per_point(2, 2, false), 1);
        // fewer points than cores: the rest go to threads within a point,
        // at most what `lagnet sim` uses by itself (recorded: stepping and
        // recording; unrecorded: a partition per core)
        assert_eq!(threads_per_point(2, 1, true), 2);
        assert_eq!(threads_per_point(8, 3, true), 2);
        assert_eq!(threads_per_point(1, 1, true), 1);
        assert_eq!(threads_per_point(4, 0, true), 2);
        assert_eq!(threads_per_point(8, 1, false), 8);
        assert_eq!(threads_per_point(8, 3, false), 2);
        assert_eq!(threads_per_point(1, 1, false), 1);
    }

    #[test]
    fn the_bar_fills_with_the_points_done() {
        assert_eq!(bar(0, 4, 9.0, 8), "[--------] 0/4 (0 %), ETA 9 s");
        assert_eq!(bar(1, 4, 3.0, 8), "[##------] 1/4 (25 %), ETA 3 s");
        assert_eq!(bar(4, 4, 0.0, 8), "[########] 4/4 (100 %), ETA 0 s");
        assert_eq!(bar(0, 0, 0.0, 4), "[####] 0/0 (100 %), ETA 0 s");
    }

    #[test]
    fn vary_lists_ranges_and_arrays() {
        let v = parse_vary("controller.b=0.1,0.2, 0.3").unwrap();
        assert_eq!(v.key, "controller.b");
        assert_eq!(v.values, ["0.1", "0.2", "0.3"]);
        let r = parse_vary("net.routes.1.delay=0.5:1.5:3").unwrap();
        assert_eq!(r.values, ["0.5", "1.0", "1.5"]);
        let a = parse_vary("vehicle3.q0=[0,1,2],[3,4,5]").unwrap();
        assert_eq!(a.values, ["[0,1,2]", "[3,4,5]"]);
        for bad in ["b", "=1,2", "b=0:1:0", "b=0:x:3", "b=1,,2", "b=0:1:1e9"] {
            assert!(parse_vary(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn points_are_the_product_first_slowest_then_seeds() {
        let v = [parse_vary("a=1,2").unwrap(), parse_vary("b=x,y,z").unwrap()];
        let p = points(&v, 10, 2);
        assert_eq!(p.len(), 12);
        assert_eq!(p[0].sets(), ["a=1", "b=x"]);
        assert_eq!((p[0].seed, p[1].seed), (10, 11));
        assert_eq!(p[2].sets(), ["a=1", "b=y"]);
        assert_eq!(p[6].sets(), ["a=2", "b=x"]);
        // names: stable, distinct
        let mut names: Vec<String> = p.iter().map(Point::name).collect();
        assert_eq!(names[0], points(&v, 10, 2)[0].name());
        names.sort();
        names.dedup();
        assert_eq!(names.len(), 12);
    }

    #[test]
    fn metrics_flatten_to_scalars() {
        let m = json!({ "a": 1.5, "b": [1, 2], "c": { "d": true, "e": "text" }, "f": [{ "g": 3 }], "h": null });
        let f = flatten_metrics(&m);
        assert_eq!(
            f,
            [
                ("a".to_string(), 1.5),
                ("b[0]".to_string(), 1.0),
                ("b[1]".to_string(), 2.0),
                ("c.d".to_string(), 1.0),
                ("f[0].g".to_string(), 3.0)
            ]
        );
    }

    #[test]
    fn plot_lines_group_by_the_other_keys_and_band_over_seeds() {
        let v = [parse_vary("a=1,2").unwrap(), parse_vary("b=x,y").unwrap()];
        let row = |a: f64, b: &str, seed: u64, m: f64| {
            let mut r = Map::new();
            r.insert("a".into(), json!(a));
            r.insert("b".into(), json!(b));
            r.insert("seed".into(), json!(seed));
            r.insert("m".into(), json!(m));
            r
        };
        let rows = vec![
            row(1.0, "x", 0, 1.0),
            row(1.0, "x", 1, 3.0),
            row(2.0, "x", 0, 5.0),
            row(1.0, "y", 0, 7.0),
        ];
        let l = plot_lines(&v, "a", "m", &rows).unwrap();
        assert_eq!(l.len(), 2);
        assert_eq!(l[0].label, "b = x");
        assert_eq!(
            l[0].points,
            vec![(1.0, 2.0, 1.0, 3.0), (2.0, 5.0, 5.0, 5.0)]
        );
        assert_eq!(l[1].points, vec![(1.0, 7.0, 7.0, 7.0)]);
        assert!(plot_lines(&v, "a", "nope", &rows).is_err());
        // b's values are words: categories in --vary order, x their index
        let by_b = plot_lines(&v, "b", "m", &rows).unwrap();
        assert_eq!(by_b[0].label, "a = 1");
        assert_eq!(
            by_b[0].points,
            vec![(0.0, 2.0, 1.0, 3.0), (1.0, 7.0, 7.0, 7.0)]
        );
        assert_eq!(by_b[1].label, "a = 2");
        assert_eq!(by_b[1].points, vec![(0.0, 5.0, 5.0, 5.0)]);
    }

    #[test]
    fn metric_names_point_into_the_metrics() {
        assert_eq!(json_pointer("a.b[2]"), "/a/b/2");
        assert_eq!(json_pointer("final_q[1]"), "/final_q/1");
        let m = json!({ "contact_error": null, "q": [1.0, 2.0] });
        assert_eq!(metric_names(&m), ["contact_error", "q[0]", "q[1]"]);
        assert!(m.pointer(&json_pointer("contact_error")).unwrap().is_null());
        assert_eq!(m.pointer(&json_pointer("q[1]")), Some(&json!(2.0)));
    }

    #[test]
    fn tables_and_words_make_a_category_axis_numbers_a_number_axis() {
        let ge = parse_vary(
            "net.routes.1.loss={good=0.01,bad=0.5,p=0.05,r=0.5},{good=0.0,bad=0.9,p=0.1,r=0.3}",
        )
        .unwrap();
        assert_eq!(ge.values.len(), 2);
        assert_eq!(Axis::of(&ge), Axis::Categories(ge.values.clone()));
        assert_eq!(
            Axis::of(&parse_vary("x=0.1,2,3e-2").unwrap()),
            Axis::Numbers
        );
        assert!(matches!(
            Axis::of(&parse_vary("x=1,off").unwrap()),
            Axis::Categories(_)
        ));
        // a number among categories is found by its value, as the table holds it
        let axis = Axis::of(&parse_vary("x=1.0,off").unwrap());
        assert_eq!(axis.x(&json!(1.0)), Some(0.0));
        assert_eq!(axis.x(&json!("off")), Some(1.0));
        assert_eq!(axis.x(&json!("on")), None);
    }
}
