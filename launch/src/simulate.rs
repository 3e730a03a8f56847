//! `lagnet sim`: the graph's node logics stepped in one process.
//!
//! Every published sample goes into a typed, in-memory series; metrics and
//! figures read those. The CSVs (the same files `lagnet run`'s nodes write)
//! and the MCAP recording are exports written from memory, skipped with
//! `--no-record`.

use crate::summary;
use crate::RunArgs;
use lagnet::metrics::{Keep, SeriesStore};
use lagnet::msg::Envelope;
use lagnet::net::PacketRecord;
use lagnet::sim::{SimSink, Simulator};
use lagnet_runtime::write_packet_csvs;
use serde_json::json;
use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;

struct Recorders {
    series: SeriesStore,
    counts: BTreeMap<String, u64>,
    refused: BTreeMap<String, u64>,
    /// Ground-truth packet records per channel node (kept only when recording).
    packets: Option<BTreeMap<String, Vec<PacketRecord>>>,
    mcap: Option<lagnet_record::McapRecorder>,
    run_id: String,
    published: BTreeMap<String, u64>,
    /// Messages per publisher slot, folded into `published` by key at the end.
    per_slot: Vec<(String, u64)>,
    error: Option<String>,
}

impl SimSink for Recorders {
    fn published(&mut self, node: &str, port: &str, key: &str, now: f64, env: &Envelope) {
        *self.published.entry(key.to_string()).or_default() += 1;
        self.record(None, node, port, key, now, env);
    }

    fn published_slot(
        &mut self,
        slot: usize,
        node: &str,
        port: &str,
        key: &str,
        now: f64,
        env: &Envelope,
    ) {
        if self.per_slot.len() <= slot {
            self.per_slot.resize(slot + 1, (String::new(), 0));
        }
        let c = &mut self.per_slot[slot];
        if c.1 == 0 {
            c.0 = key.to_string();
        }
        c.1 += 1;
        self.record(Some(slot), node, port, key, now, env);
    }

    fn refused(&mut self, node: &str, port: &str, _why: &str) {
        *self.refused.entry(format!("{node}.{port}")).or_default() += 1;
    }

    fn packets(&mut self, node: &str, recs: &[PacketRecord]) {
        if let Some(p) = self.packets.as_mut() {
            p.entry(node.to_string())
                .or_default()
                .extend_from_slice(recs);
        }
    }

    /// Without a recording, nothing here depends on how publishers'
    /// calls interleave: each partition keeps its own series and counts.
    fn fork(&self) -> Option<Box<dyn lagnet::sim::PartSink>> {
        if self.mcap.is_some() {
            return None;
        }
        Some(Box::new(Recorders {
            series: self.series.fork(),
            counts: BTreeMap::new(),
            refused: BTreeMap::new(),
            packets: self.packets.as_ref().map(|_| BTreeMap::new()),
            mcap: None,
            run_id: self.run_id.clone(),
            published: BTreeMap::new(),
            per_slot: Vec::new(),
            error: None,
        }))
    }

    fn join(&mut self, part: Box<dyn std::any::Any>) {
        let Ok(p) = part.downcast::<Recorders>() else {
            return;
        };
        let p = *p;
        self.series.absorb(p.series);
        for (k, n) in p.refused {
            *self.refused.entry(k).or_default() += n;
        }
        if let (Some(mine), Some(theirs)) = (self.packets.as_mut(), p.packets) {
            // (a channel stepped in parts: each route's records are one
            // part's, in order, and the logs are written per route)
            for (node, recs) in theirs {
                mine.entry(node).or_default().extend(recs);
            }
        }
        for (k, n) in p.published {
            *self.published.entry(k).or_default() += n;
        }
        if self.per_slot.len() < p.per_slot.len() {
            self.per_slot.resize(p.per_slot.len(), (String::new(), 0));
        }
        for (slot, (key, n)) in p.per_slot.into_iter().enumerate() {
            if n > 0 {
                let c = &mut self.per_slot[slot];
                if c.1 == 0 {
                    c.0 = key;
                }
                c.1 += n;
            }
        }
        if self.error.is_none() {
            self.error = p.error;
        }
    }
}

impl lagnet::sim::PartSink for Recorders {
    fn into_any(self: Box<Self>) -> Box<dyn std::any::Any> {
        self
    }
}

impl Recorders {
    fn record(
        &mut self,
        slot: Option<usize>,
        node: &str,
        port: &str,
        key: &str,
        now: f64,
        env: &Envelope,
    ) {
        if let Some(m) = self.mcap.as_mut() {
            if let Err(e) = m.record(&lagnet_transport::full_key(&self.run_id, key), env) {
                self.error.get_or_insert(e);
            }
        }
        // forwarded envelopes are recorded at their due time, as in `run`
        let t = if env.hops > 0 { env.due } else { now };
        match slot {
            Some(s) => self.series.push_slot(s, node, port, t, env),
            None => self.series.push(node, port, t, env),
        }
    }

    /// Messages per key, the slots' counts included.
    fn published_per_key(&self) -> BTreeMap<String, u64> {
        let mut out = self.published.clone();
        for (key, n) in &self.per_slot {
            if *n > 0 {
                *out.entry(key.clone()).or_default() += n;
            }
        }
        out
    }
}

/// The CSV exports of a simulated run: one file per node port, one packet
/// log per channel route, buffered.
fn write_csvs(
    dir: &Path,
    series: &SeriesStore,
    packets: &BTreeMap<String, Vec<PacketRecord>>,
) -> Result<(), String> {
    for (node, port, s) in series.iter() {
        let p = dir.join(format!("{node}.{port}.csv"));
        let f = std::fs::File::create(&p).map_err(|e| format!("{}: {e}", p.display()))?;
        let mut w = std::io::BufWriter::with_capacity(1 << 16, f);
        s.write_csv(&mut w)
            .and_then(|_| w.flush())
            .map_err(|e| format!("{}: {e}", p.display()))?;
    }
    for (node, recs) in packets {
        write_packet_csvs(dir, node, recs.iter().cloned())
            .map_err(|e| format!("packet log of {node}: {e}"))?;
    }
    Ok(())
}

/// The graph stepped on one thread, or in partitions on several
/// ([`lagnet::sim::Partitioned`]: `--threads N` with a graph that splits).
enum Stepper {
    One(Simulator),
    Parts(lagnet::sim::Partitioned),
}

impl Stepper {
    /// In partitions on `threads` threads, if the graph splits.
    fn new(g: &lagnet::graph::Graph, threads: usize) -> Result<Self, String> {
        if threads >= 2 {
            if let Some(p) = lagnet::sim::Partitioned::new(g, threads)? {
                return Ok(Stepper::Parts(p));
            }
        }
        Simulator::new(g).map(Stepper::One)
    }
    fn expected_rows(&self, until: f64) -> Vec<(String, String, usize)> {
        match self {
            Stepper::One(s) => s.expected_rows(until),
            Stepper::Parts(p) => p.expected_rows(until),
        }
    }
    fn run(&mut self, until: f64, sink: &mut dyn SimSink) {
        match self {
            Stepper::One(s) => s.run(until, sink),
            Stepper::Parts(p) => p.run(until, sink),
        }
    }
    fn fault(&self) -> Option<String> {
        match self {
            Stepper::One(s) => s.fault.clone(),
            Stepper::Parts(p) => p.fault.clone(),
        }
    }
    fn finish(&mut self, sink: &mut dyn SimSink) -> Vec<(String, serde_json::Value)> {
        match self {
            Stepper::One(s) => s.finish(sink),
            Stepper::Parts(p) => p.finish(sink),
        }
    }
    fn stale_inputs(&mut self, end: f64) -> Vec<(String, String, u64, f64)> {
        match self {
            Stepper::One(s) => s.stale_inputs(end),
            Stepper::Parts(p) => p.stale_inputs(end),
        }
    }
    fn messages(&self) -> u64 {
        match self {
            Stepper::One(s) => s.messages,
            Stepper::Parts(p) => p.messages,
        }
    }
    /// What `timing.partitions` says: null for one thread, else the
    /// nodes per partition (the trailing ones last), the window, the
    /// windows stepped, each partition's thread's time stepping them
    /// (wall s; the rest of the stepping it waited) and the calling
    /// thread's time handing messages over and replaying calls.
    fn partitions(&self) -> serde_json::Value {
        match self {
            Stepper::One(_) => serde_json::Value::Null,
            Stepper::Parts(p) => json!({
                "nodes": p.sizes(),
                "trailing": p.has_trailing(),
                "window_s": p.lookahead,
                "windows": p.windows,
                "busy_s": p.busy_s,
                "main_busy_s": p.main_busy_s,
            }),
        }
    }
}

/// `lagnet sim`'s threads when `--threads` is not given, on this
/// machine ([`threads_for`]).
pub fn default_threads(recorded: bool) -> usize {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    threads_for(cores, recorded)
}

/// `lagnet sim`'s threads on `cores` cores. Unrecorded: one per core,
/// the graph stepped in partitions on them where it splits
/// ([`lagnet::sim::Partitioned`]; measured on this 2-core VM,
/// formation_n, the scale bench's whole runs, medians of 3: 0.77x at
/// N = 8, a few ms lost, 0.90x at N = 64, 1.0x at 256, 2.0x at N = 1024;
/// docs/internals/performance.md). Recorded: two, stepping
/// and recording (`sim::run_piped`): the recording wants every call in
/// order, and on two cores a partitioned run that also records was no
/// faster than one stepping thread (N = 8, 20 s: 0.50 against 0.39 s;
/// N = 64: 2.9-4.6 against 2.3-4.7 s).
pub fn threads_for(cores: usize, recorded: bool) -> usize {
    if recorded {
        cores.min(2)
    } else {
        cores
    }
}

pub fn sim(a: &RunArgs) -> Result<u8, String> {
    if a.live.is_some() {
        // before anything is loaded or written
        return Err("--live serves the topics of a running graph (`lagnet run`); `lagnet sim` steps it in virtual time, thousands of times faster than a viewer could follow: open its recording in Foxglove instead".into());
    }
    let g = crate::load(&a.check, a.speed, a.duration, a.seed)?;
    let run_id = summary::new_run_id();
    let dir = summary::out_dir(&a.out, &g, &run_id);
    // held until the summary is written: no other run writes here meanwhile,
    // and nothing of an earlier one is left (see `claim_out_dir`)
    let _out = summary::claim_out_dir(&dir, a.force)?;
    std::fs::write(
        dir.join("graph.resolved.json"),
        serde_json::to_string_pretty(&g).expect("json"),
    )
    .map_err(|e| e.to_string())?;
    let t0 = std::time::Instant::now();
    // Unrecorded, only what the metrics and figures say they read is
    // kept, and the rest counted: formation_n at N = 1024 keeps q and q̇
    // of the vehicles' states and three fields of the coordinator's
    // monitor, not its N waves or a channel's deliveries. Where a reader
    // says nothing, a channel's deliveries are counted, not kept (about
    // half of a networked graph's rows). Should a reader take something
    // not kept after all, the run is stepped again keeping everything:
    // the same results either way.
    let mut keep = match (a.no_record, summary::reads(&g)) {
        (false, _) => Keep::All,
        (true, Some(read)) => Keep::Only(read),
        (true, None) => Keep::Published,
    };
    let s = loop {
        match step_and_summarize(a, &g, &dir, &run_id, t0, keep.clone())? {
            Ok(s) => break s,
            Err(missed) => {
                eprintln!(
                    "lagnet: the metrics or figures read {}, which an unrecorded sim keeps only when a reader says it reads it: stepping the run again keeping every series",
                    missed.join(", ")
                );
                keep = Keep::All;
            }
        }
    };
    if a.quiet {
        println!("{}", dir.join("summary.json").display());
    } else {
        summary::print(&s, &dir);
    }
    Ok(summary::exit_code(&s, &g, 0))
}

/// Step the graph and write its summary, keeping `keep` of the series;
/// `Err` (inside `Ok`): the series and fields the metrics or figures
/// asked for that were only counted, and the summary must be made again
/// (the one written, and its figures, are then overwritten by the second
/// pass).
fn step_and_summarize(
    a: &RunArgs,
    g: &lagnet::graph::Graph,
    dir: &Path,
    run_id: &str,
    t0: std::time::Instant,
    keep: Keep,
) -> Result<Result<serde_json::Value, Vec<String>>, String> {
    let t1 = std::time::Instant::now();
    let threads = a
        .threads
        .unwrap_or_else(|| default_threads(!a.no_record))
        .max(1);
    // recorded, one of the threads records
    let parts = if a.no_record { threads } else { threads - 1 };
    let mut simr = Stepper::new(g, parts)?;
    let mut rec = Recorders {
        series: SeriesStore::default(),
        counts: BTreeMap::new(),
        refused: BTreeMap::new(),
        packets: (!a.no_record).then(BTreeMap::new),
        mcap: if a.no_record {
            None
        } else {
            Some(lagnet_record::McapRecorder::create(
                &dir.join(lagnet_record::RECORDING_FILE),
            )?)
        },
        run_id: run_id.to_string(),
        published: BTreeMap::new(),
        per_slot: Vec::new(),
        error: None,
    };
    let keeps_all = keep == Keep::All;
    rec.series.keep(keep);
    for (node, port, rows) in simr.expected_rows(g.duration) {
        rec.series.expect(&node, &port, rows);
    }
    // the whole run, then every node's account of it; None: a node failed
    let step = |simr: &mut Stepper, sink: &mut dyn SimSink| {
        simr.run(g.duration, sink);
        if simr.fault().is_some() {
            return None;
        }
        Some(simr.finish(sink))
    };
    let logic = if threads >= 2 && (matches!(simr, Stepper::One(_)) || !a.no_record) {
        // the recorders on a thread of their own: the same calls in the
        // same order (lagnet_graph::sim::run_piped)
        lagnet::sim::run_piped(&mut rec, |sink| step(&mut simr, sink))
    } else {
        step(&mut simr, &mut rec)
    };
    let Some(logic) = logic else {
        return Err(simr.fault().unwrap_or_default());
    };
    let logic: BTreeMap<String, serde_json::Value> = logic.into_iter().collect();
    let stepped_s = t1.elapsed().as_secs_f64();
    if let Some(e) = rec.error.take() {
        return Err(e);
    }
    if let Some(p) = &rec.packets {
        write_csvs(dir, &rec.series, p)?;
    }
    for (node, port, rows) in rec.series.rows() {
        rec.counts.insert(format!("{node}.{port}"), rows);
    }
    let recorded: Option<BTreeMap<String, u64>> = match rec.mcap.take() {
        None => None,
        Some(m) => Some(
            m.finish()?
                .into_iter()
                .map(|(k, v)| (k.splitn(3, '/').nth(2).unwrap_or_default().to_string(), v))
                .collect(),
        ),
    };
    let recording = summary::recording(dir, &rec.published_per_key(), recorded.as_ref());
    let stale: Vec<serde_json::Value> = simr
        .stale_inputs(g.duration)
        .into_iter()
        .map(|(node, input, events, secs)| json!({ "node": node, "input": input, "events": events, "stale_s": secs }))
        .collect();
    let timing = json!({
        "stale": stale,
        "messages": simr.messages(),
        "partitions": simr.partitions(),
        "published": rec.counts,
        "refused": rec.refused,
        "stepping_wall_s": stepped_s,
        "threads": threads,
        "sim_seconds_per_wall_second": g.duration / stepped_s.max(1e-9),
        // the series a run keeps grow with its messages (~175 bytes each)
        "max_rss_kb": lagnet_runtime::process_usage().1,
    });
    let nodes = json!(g
        .nodes
        .iter()
        .map(|n| json!({ "name": n.name, "pid": null, "exit_status": null }))
        .collect::<Vec<_>>());
    let channel = summary::channel_routes(g, &logic, None);
    let passivity = summary::wave_lines(g, &logic);
    let s = summary::write(
        dir,
        g,
        "sim",
        run_id,
        timing,
        channel,
        passivity,
        nodes,
        recording,
        t0.elapsed().as_secs_f64(),
        "ok",
        &rec.series,
    )?;
    let missed = rec.series.missed();
    if !keeps_all && !missed.is_empty() {
        return Ok(Err(missed));
    }
    Ok(Ok(s))
}
