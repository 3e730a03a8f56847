//! `lagnet sim`: the graph's node logics stepped in one process.
//!
//! Every published sample goes into a typed, in-memory series; metrics and
//! figures read those. The CSVs (the same files `lagnet run`'s nodes write)
//! and the MCAP recording are exports written from memory, skipped with
//! `--no-record`.

use crate::summary;
use crate::RunArgs;
use lagnet::metrics::SeriesStore;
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

/// `lagnet sim`'s threads when `--threads` is not given and the run is
/// recorded: two (stepping, recording) where the process may use two cores
/// or more. Measured on this 2-core VM (formation_n, medians of 3-5 runs
/// in turn): recorded, the second thread takes 14-25 % off the stepping
/// time per message at N = 8 and 256; with `--no-record` it costs 33 % at
/// N = 8 (flattening and the hand-over cost more than keeping the series)
/// and gains nothing at N = 1024, so an unrecorded run steps on one.
pub fn default_threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get().min(2))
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
    let mut simr = Simulator::new(&g)?;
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
        run_id: run_id.clone(),
        published: BTreeMap::new(),
        per_slot: Vec::new(),
        error: None,
    };
    for (node, port, rows) in simr.expected_rows(g.duration) {
        rec.series.expect(&node, &port, rows);
    }
    let threads = a
        .threads
        .unwrap_or_else(|| if a.no_record { 1 } else { default_threads() })
        .max(1);
    // the whole run, then every node's account of it; None: a node failed
    let step = |simr: &mut Simulator, sink: &mut dyn SimSink| {
        simr.run(g.duration, sink);
        if simr.fault.is_some() {
            return None;
        }
        Some(simr.finish(sink))
    };
    let logic = if threads >= 2 {
        // the recorders on a thread of their own: the same calls in the
        // same order (lagnet_graph::sim::run_piped)
        lagnet::sim::run_piped(&mut rec, |sink| step(&mut simr, sink))
    } else {
        step(&mut simr, &mut rec)
    };
    let Some(logic) = logic else {
        return Err(simr.fault.take().unwrap_or_default());
    };
    let logic: BTreeMap<String, serde_json::Value> = logic.into_iter().collect();
    let stepped_s = t0.elapsed().as_secs_f64();
    if let Some(e) = rec.error.take() {
        return Err(e);
    }
    if let Some(p) = &rec.packets {
        write_csvs(&dir, &rec.series, p)?;
    }
    for (node, port, s) in rec.series.iter() {
        rec.counts.insert(format!("{node}.{port}"), s.len() as u64);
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
    let recording = summary::recording(&dir, &rec.published_per_key(), recorded.as_ref());
    let stale: Vec<serde_json::Value> = simr
        .stale_inputs(g.duration)
        .into_iter()
        .map(|(node, input, events, secs)| json!({ "node": node, "input": input, "events": events, "stale_s": secs }))
        .collect();
    let timing = json!({
        "stale": stale,
        "messages": simr.messages,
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
    let channel = summary::channel_routes(&g, &logic, None);
    let passivity = summary::wave_lines(&g, &logic);
    let s = summary::write(
        &dir,
        &g,
        "sim",
        &run_id,
        timing,
        channel,
        passivity,
        nodes,
        recording,
        t0.elapsed().as_secs_f64(),
        "ok",
        &rec.series,
    )?;
    if a.quiet {
        println!("{}", dir.join("summary.json").display());
    } else {
        summary::print(&s, &dir);
    }
    Ok(summary::exit_code(&s, &g, 0))
}
