//! MCAP writing and reading.

use lagnet::msg::{Body, Envelope};
use mcap::records::MessageHeader;
use serde_json::{json, Map, Value};
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// File name of a run's recording inside the run directory.
pub const RECORDING_FILE: &str = "recording.mcap";

/// Log time of a recorded envelope: when it was sampled, or, once a channel
/// forwarded it, when it was due.
pub fn log_time_ns(env: &Envelope) -> u64 {
    let t = if env.hops > 0 { env.due } else { env.stamp };
    (t.max(0.0) * 1e9).round() as u64
}

/// The JSON form of an envelope: header fields, the body's kind, and every
/// numeric field of the body as an array.
pub fn envelope_json(env: &Envelope) -> Value {
    let mut m = Map::new();
    m.insert("seq".into(), json!(env.seq));
    m.insert("sender".into(), json!(env.sender));
    m.insert("stamp".into(), json!(env.stamp));
    m.insert("due".into(), json!(env.due));
    m.insert("hops".into(), json!(env.hops));
    m.insert("kind".into(), json!(env.body.kind()));
    for (name, v) in env.body.fields() {
        m.insert(name.into(), json!(v));
    }
    Value::Object(m)
}

fn schema_of(body: &Body) -> Value {
    let mut props = Map::new();
    props.insert(
        "seq".into(),
        json!({ "type": "integer", "description": "sequence number per sender and port" }),
    );
    props.insert("sender".into(), json!({ "type": "string" }));
    props.insert(
        "stamp".into(),
        json!({ "type": "number", "description": "sample time, simulated s" }),
    );
    props.insert(
        "due".into(),
        json!({ "type": "number", "description": "scheduled delivery time, simulated s" }),
    );
    props.insert("hops".into(), json!({ "type": "integer" }));
    props.insert(
        "kind".into(),
        json!({ "type": "string", "const": body.kind() }),
    );
    for (name, _) in body.fields() {
        props.insert(
            name.into(),
            json!({ "type": "array", "items": { "type": "number" } }),
        );
    }
    json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": format!("lagnet.{}", body.kind()),
        "type": "object",
        "properties": props,
        "required": props.keys().collect::<Vec<_>>(),
    })
}

/// Writes envelopes of many topics into one MCAP file.
pub struct McapRecorder {
    path: PathBuf,
    writer: mcap::Writer<BufWriter<File>>,
    schemas: BTreeMap<&'static str, u16>,
    channels: BTreeMap<String, u16>,
    seq: BTreeMap<u16, u32>,
    pub counts: BTreeMap<String, u64>,
}

impl McapRecorder {
    pub fn create(path: &Path) -> Result<Self, String> {
        let f = File::create(path).map_err(|e| format!("{}: {e}", path.display()))?;
        // zstd chunk compression (standard MCAP, read by Foxglove): JSON
        // messages of a run compress ~15x. Single-threaded on purpose: the
        // recorder shares the machine with control loops and must not spawn
        // a compression pool that competes with them for cores.
        let writer = mcap::WriteOptions::new()
            .profile("lagnet")
            .compression(Some(mcap::Compression::Zstd))
            .compression_threads(0)
            .create(BufWriter::with_capacity(1 << 16, f))
            .map_err(|e| format!("{}: {e}", path.display()))?;
        Ok(Self {
            path: path.to_path_buf(),
            writer,
            schemas: BTreeMap::new(),
            channels: BTreeMap::new(),
            seq: BTreeMap::new(),
            counts: BTreeMap::new(),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Record `env` published on the full key `topic`.
    pub fn record(&mut self, topic: &str, env: &Envelope) -> Result<(), String> {
        let kind = env.body.kind();
        let schema = match self.schemas.get(kind) {
            Some(id) => *id,
            None => {
                let data = serde_json::to_vec(&schema_of(&env.body)).expect("schema serializes");
                let id = self
                    .writer
                    .add_schema(&format!("lagnet.{kind}"), "jsonschema", &data)
                    .map_err(|e| e.to_string())?;
                self.schemas.insert(kind, id);
                id
            }
        };
        let channel = match self.channels.get(topic) {
            Some(id) => *id,
            None => {
                let meta = BTreeMap::from([("lagnet.kind".to_string(), kind.to_string())]);
                let id = self
                    .writer
                    .add_channel(schema, topic, "json", &meta)
                    .map_err(|e| e.to_string())?;
                self.channels.insert(topic.to_string(), id);
                id
            }
        };
        let seq = self.seq.entry(channel).or_insert(0);
        *seq += 1;
        let data = serde_json::to_vec(&envelope_json(env)).expect("json");
        let header = MessageHeader {
            channel_id: channel,
            sequence: *seq,
            log_time: log_time_ns(env),
            publish_time: (env.stamp.max(0.0) * 1e9).round() as u64,
        };
        self.writer
            .write_to_known_channel(&header, &data)
            .map_err(|e| e.to_string())?;
        *self.counts.entry(topic.to_string()).or_default() += 1;
        Ok(())
    }

    pub fn finish(mut self) -> Result<BTreeMap<String, u64>, String> {
        self.writer
            .finish()
            .map_err(|e| format!("{}: {e}", self.path.display()))?;
        Ok(self.counts)
    }
}

/// One message read back from a recording.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedMessage {
    pub topic: String,
    pub schema: Option<(String, String)>,
    pub log_time: u64,
    pub json: Value,
}

/// Every message of a recording, in file order.
pub fn read_recording(path: &Path) -> Result<Vec<RecordedMessage>, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut out = Vec::new();
    for m in mcap::MessageStream::new(&bytes).map_err(|e| format!("{}: {e}", path.display()))? {
        let m = m.map_err(|e| format!("{}: {e}", path.display()))?;
        let json: Value = serde_json::from_slice(&m.data)
            .map_err(|e| format!("{}: message on {}: {e}", path.display(), m.channel.topic))?;
        out.push(RecordedMessage {
            topic: m.channel.topic.clone(),
            schema: m
                .channel
                .schema
                .as_ref()
                .map(|s| (s.name.clone(), s.encoding.clone())),
            log_time: m.log_time,
            json,
        });
    }
    Ok(out)
}

/// CSV of every topic of a recording in `out_dir`, one file per topic
/// (`lagnet_r1_plant_state.csv` for `lagnet/r1/plant/state`):
/// `t,seq,stamp,due,<fields flattened>`, t = log time in simulated s.
/// Returns the files written.
pub fn export_csv(recording: &Path, out_dir: &Path) -> Result<Vec<PathBuf>, String> {
    use std::io::Write;
    let msgs = read_recording(recording)?;
    std::fs::create_dir_all(out_dir).map_err(|e| format!("{}: {e}", out_dir.display()))?;
    let mut files: BTreeMap<String, (PathBuf, BufWriter<File>, Vec<String>)> = BTreeMap::new();
    for m in &msgs {
        let obj = m
            .json
            .as_object()
            .ok_or_else(|| format!("message on {} is not an object", m.topic))?;
        // the body's fields are the arrays, in the order they were written
        let fields: Vec<String> = obj
            .iter()
            .filter(|(_, v)| v.is_array())
            .map(|(k, _)| k.clone())
            .collect();
        if !files.contains_key(&m.topic) {
            let p = out_dir.join(format!("{}.csv", m.topic.replace('/', "_")));
            let mut w =
                BufWriter::new(File::create(&p).map_err(|e| format!("{}: {e}", p.display()))?);
            let mut header = vec!["t".to_string(), "seq".into(), "stamp".into(), "due".into()];
            let lens: Vec<(&str, usize)> = fields
                .iter()
                .map(|f| (f.as_str(), obj[f].as_array().map(Vec::len).unwrap_or(0)))
                .collect();
            header.extend(lagnet::msg::column_names(
                obj["kind"].as_str().unwrap_or(""),
                &lens,
            ));
            writeln!(w, "{}", header.join(",")).map_err(|e| e.to_string())?;
            files.insert(m.topic.clone(), (p, w, fields.clone()));
        }
        let (_, w, cols) = files.get_mut(&m.topic).expect("inserted above");
        let mut row = vec![
            format!("{}", m.log_time as f64 / 1e9),
            obj["seq"].to_string(),
            obj["stamp"].to_string(),
            obj["due"].to_string(),
        ];
        for f in cols.iter() {
            for x in obj[f].as_array().into_iter().flatten() {
                row.push(x.to_string());
            }
        }
        writeln!(w, "{}", row.join(",")).map_err(|e| e.to_string())?;
    }
    let mut out = Vec::new();
    for (_, (p, mut w, _)) in files {
        w.flush().map_err(|e| e.to_string())?;
        out.push(p);
    }
    Ok(out)
}
