//! `lagnet sim`: the graph's node logics stepped in one process.

use crate::summary;
use crate::RunArgs;
use lagnet::msg::Envelope;
use lagnet::net::PacketRecord;
use lagnet::sim::{SimSink, Simulator};
use lagnet_runtime::{CsvRecorder, PacketLog};
use serde_json::json;
use std::collections::BTreeMap;
use std::path::PathBuf;

struct Recorders {
    dir: PathBuf,
    files: BTreeMap<(String, String), CsvRecorder>,
    counts: BTreeMap<String, u64>,
    refused: BTreeMap<String, u64>,
    packets: BTreeMap<String, PacketLog>,
    mcap: Option<lagnet_record::McapRecorder>,
    run_id: String,
    published: BTreeMap<String, u64>,
    error: Option<String>,
}

impl SimSink for Recorders {
    fn published(&mut self, node: &str, port: &str, key: &str, now: f64, env: &Envelope) {
        *self.published.entry(key.to_string()).or_default() += 1;
        if let Some(m) = self.mcap.as_mut() {
            if let Err(e) = m.record(&lagnet_transport::full_key(&self.run_id, key), env) {
                self.error.get_or_insert(e);
            }
        }
        let dir = self.dir.clone();
        let rec = self
            .files
            .entry((node.to_string(), port.to_string()))
            .or_insert_with(|| CsvRecorder::new(&dir, node, port));
        // forwarded envelopes are recorded at their due time, as in `run`
        let t = if env.hops > 0 { env.due } else { now };
        if let Err(e) = rec.record(t, env) {
            self.error
                .get_or_insert(format!("{}: {e}", rec.path().display()));
        }
        *self.counts.entry(format!("{node}.{port}")).or_default() += 1;
    }

    fn refused(&mut self, node: &str, port: &str, _why: &str) {
        *self.refused.entry(format!("{node}.{port}")).or_default() += 1;
    }

    fn packets(&mut self, node: &str, recs: &[PacketRecord]) {
        let dir = self.dir.clone();
        let log = self
            .packets
            .entry(node.to_string())
            .or_insert_with(|| PacketLog::new(&dir, node));
        if let Err(e) = log.write(recs) {
            self.error
                .get_or_insert(format!("packet log of {node}: {e}"));
        }
    }
}

pub fn sim(a: &RunArgs) -> Result<u8, String> {
    let g = crate::load(&a.check, a.speed, a.duration, a.seed)?;
    let run_id = summary::new_run_id();
    let dir = summary::out_dir(&a.out, &g, &run_id);
    std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    std::fs::write(
        dir.join("graph.resolved.json"),
        serde_json::to_string_pretty(&g).expect("json"),
    )
    .map_err(|e| e.to_string())?;
    let t0 = std::time::Instant::now();
    let mut simr = Simulator::new(&g)?;
    let mut rec = Recorders {
        dir: dir.clone(),
        files: BTreeMap::new(),
        counts: BTreeMap::new(),
        refused: BTreeMap::new(),
        packets: BTreeMap::new(),
        mcap: if a.no_record {
            None
        } else {
            Some(lagnet_record::McapRecorder::create(
                &dir.join(lagnet_record::RECORDING_FILE),
            )?)
        },
        run_id: run_id.clone(),
        published: BTreeMap::new(),
        error: None,
    };
    simr.run(g.duration, &mut rec);
    let logic: BTreeMap<String, serde_json::Value> = simr.finish(&mut rec).into_iter().collect();
    for r in rec.files.values_mut() {
        r.flush()
            .map_err(|e| format!("{}: {e}", r.path().display()))?;
    }
    for p in rec.packets.values_mut() {
        p.flush().map_err(|e| format!("packet log: {e}"))?;
    }
    if let Some(e) = rec.error.take() {
        return Err(e);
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
    let recording = summary::recording(&dir, &rec.published, recorded.as_ref());
    let timing =
        json!({ "messages": simr.messages, "published": rec.counts, "refused": rec.refused });
    let nodes = json!(g
        .nodes
        .iter()
        .map(|n| json!({ "name": n.name, "pid": null, "exit_status": null }))
        .collect::<Vec<_>>());
    let channel = summary::channel_routes(&g, &logic, None);
    let s = summary::write(
        &dir,
        &g,
        "sim",
        &run_id,
        timing,
        channel,
        nodes,
        recording,
        t0.elapsed().as_secs_f64(),
        "ok",
    )?;
    if a.quiet {
        println!("{}", dir.join("summary.json").display());
    } else {
        summary::print(&s, &dir);
    }
    Ok(0)
}
