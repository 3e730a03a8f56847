//! MCAP writing and reading.

use lagnet_graph::msg::{Body, Envelope};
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

/// The ROS 2 message type of a body kind (`mrrc_monitor` ->
/// `lagnet_msgs/msg/MrrcMonitor`): what Foxglove shows as the schema.
pub fn schema_name(kind: &str) -> String {
    let camel: String = kind
        .split('_')
        .map(|w| {
            let mut c = w.chars();
            c.next()
                .map(|f| f.to_ascii_uppercase().to_string() + c.as_str())
                .unwrap_or_default()
        })
        .collect();
    format!("lagnet_msgs/msg/{camel}")
}

/// The `ros2msg` schema of a body: the envelope's header fields, then every
/// numeric field of the body as a float64 sequence.
pub fn schema_text(body: &Body) -> String {
    let mut s = String::from(
        "# lagnet envelope: sequence number per sender and port, sample and due\n\
         # times in simulated seconds, channel hops; then the body's fields\n\
         uint64 seq\nstring sender\nfloat64 stamp\nfloat64 due\nuint8 hops\n",
    );
    for (name, _) in body.fields() {
        s.push_str(&format!("float64[] {name}\n"));
    }
    s
}

/// CDR (XCDR1, little endian) as ROS 2 and Foxglove read it: a 4-byte
/// encapsulation header, then each field aligned to its size counted from
/// the end of the header.
struct Cdr(Vec<u8>);

impl Cdr {
    fn new() -> Self {
        Cdr(vec![0x00, 0x01, 0x00, 0x00])
    }
    fn align(&mut self, n: usize) {
        while !(self.0.len() - 4).is_multiple_of(n) {
            self.0.push(0);
        }
    }
    fn u32(&mut self, v: u32) {
        self.align(4);
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn u64(&mut self, v: u64) {
        self.align(8);
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn f64(&mut self, v: f64) {
        self.align(8);
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn string(&mut self, v: &str) {
        self.u32(v.len() as u32 + 1);
        self.0.extend_from_slice(v.as_bytes());
        self.0.push(0);
    }
    fn f64s(&mut self, v: &[f64]) {
        self.u32(v.len() as u32);
        for x in v {
            self.f64(*x);
        }
    }
}

/// The CDR bytes of an envelope, in the field order of [`schema_text`].
pub fn envelope_cdr(env: &Envelope) -> Vec<u8> {
    let mut c = Cdr::new();
    c.u64(env.seq);
    c.string(&env.sender);
    c.f64(env.stamp);
    c.f64(env.due);
    c.0.push(env.hops);
    for (_, v) in env.body.fields() {
        c.f64s(v);
    }
    c.0
}

/// Reads CDR written by [`envelope_cdr`] back, by its schema text.
struct CdrReader<'a> {
    b: &'a [u8],
    at: usize,
}

impl CdrReader<'_> {
    fn align(&mut self, n: usize) {
        while !(self.at - 4).is_multiple_of(n) {
            self.at += 1;
        }
    }
    fn take(&mut self, n: usize) -> Result<&[u8], String> {
        let s = self
            .b
            .get(self.at..self.at + n)
            .ok_or_else(|| format!("CDR message ends at byte {} (needs {n} more)", self.at))?;
        self.at += n;
        Ok(s)
    }
    fn u32(&mut self) -> Result<u32, String> {
        self.align(4);
        Ok(u32::from_le_bytes(
            self.take(4)?.try_into().expect("4 bytes"),
        ))
    }
    fn u64(&mut self) -> Result<u64, String> {
        self.align(8);
        Ok(u64::from_le_bytes(
            self.take(8)?.try_into().expect("8 bytes"),
        ))
    }
    fn f64(&mut self) -> Result<f64, String> {
        self.align(8);
        Ok(f64::from_le_bytes(
            self.take(8)?.try_into().expect("8 bytes"),
        ))
    }
}

/// Decode a CDR message into the JSON form of [`envelope_json`], with the
/// field list of its `ros2msg` schema.
pub fn cdr_to_json(schema: &str, kind: &str, data: &[u8]) -> Result<Value, String> {
    if data.len() < 4 || data[..2] != [0x00, 0x01] {
        return Err("not little-endian plain CDR".into());
    }
    let mut r = CdrReader { b: data, at: 4 };
    let mut m = Map::new();
    for line in schema.lines() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let (ty, name) = line
            .split_once(' ')
            .ok_or_else(|| format!("schema line `{line}`"))?;
        let v = match ty {
            "uint64" => json!(r.u64()?),
            "uint8" => json!(r.take(1)?[0]),
            "float64" => json!(r.f64()?),
            "string" => {
                let n = r.u32()? as usize;
                let s = r.take(n)?;
                json!(String::from_utf8_lossy(&s[..n.saturating_sub(1)]))
            }
            "float64[]" => {
                let n = r.u32()? as usize;
                let mut v = Vec::with_capacity(n.min(1 << 16));
                for _ in 0..n {
                    v.push(r.f64()?);
                }
                json!(v)
            }
            other => return Err(format!("unknown schema type {other}")),
        };
        m.insert(name.to_string(), v);
        if name == "hops" {
            m.insert("kind".into(), json!(kind));
        }
    }
    Ok(Value::Object(m))
}

/// Writes envelopes of many topics into one MCAP file.
pub struct McapRecorder {
    path: PathBuf,
    writer: mcap::Writer<BufWriter<File>>,
    /// Schema ids by body kind (by kind and field names for a message of
    /// a kind defined outside lagnet, whose layout the kind chose).
    schemas: BTreeMap<String, u16>,
    channels: BTreeMap<String, u16>,
    seq: BTreeMap<u16, u32>,
    pub counts: BTreeMap<String, u64>,
}

impl McapRecorder {
    pub fn create(path: &Path) -> Result<Self, String> {
        let f = File::create(path).map_err(|e| format!("{}: {e}", path.display()))?;
        // Messages are CDR with `ros2msg` schemas (what ROS 2 bags carry;
        // Foxglove decodes them without ROS): 8 bytes per number instead
        // of ~19 characters of JSON. Chunks are zstd-compressed in 4 MB
        // chunks, at level 4: compressing was a third of a recorded `lagnet
        // sim` at level 6, and level 4 makes a recorded sim 26-28 % faster
        // per message for 0-7.5 % more bytes (2026-12-24: the 120 s
        // manipulator run 6.31 -> 6.78 MB, 1420 -> 1046 ns per message;
        // formation_n at N = 8 for 100 s 37.25 -> 37.24 MB, 2080 -> 1490
        // ns; level 3: 6.84 and 38.0 MB, 4 % faster than 4; plain JSON was
        // 46 MB for the manipulator). Single-threaded on purpose: the recorder shares
        // the machine with control loops and must not spawn a compression
        // pool that competes with them for cores.
        let writer = mcap::WriteOptions::new()
            .profile("lagnet")
            .compression(Some(mcap::Compression::Zstd))
            .compression_level(4)
            .chunk_size(Some(4 << 20))
            // Message indexes (16 uncompressed bytes per message after each
            // chunk) would be a third of the file; readers, Foxglove
            // included, find messages through the chunk indexes and the
            // chunks' own contents without them.
            .emit_message_indexes(false)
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
        let key: std::borrow::Cow<str> = match &env.body {
            lagnet_graph::msg::Body::Fields { fields, .. } => std::borrow::Cow::Owned(format!(
                "{kind}|{}",
                fields
                    .iter()
                    .map(|f| f.name.as_str())
                    .collect::<Vec<_>>()
                    .join(",")
            )),
            _ => std::borrow::Cow::Borrowed(kind),
        };
        let schema = match self.schemas.get(key.as_ref()) {
            Some(id) => *id,
            None => {
                let id = self
                    .writer
                    .add_schema(
                        &schema_name(kind),
                        "ros2msg",
                        schema_text(&env.body).as_bytes(),
                    )
                    .map_err(|e| e.to_string())?;
                self.schemas.insert(key.into_owned(), id);
                id
            }
        };
        let channel = match self.channels.get(topic) {
            Some(id) => *id,
            None => {
                let meta = BTreeMap::from([("lagnet.kind".to_string(), kind.to_string())]);
                let id = self
                    .writer
                    .add_channel(schema, topic, "cdr", &meta)
                    .map_err(|e| e.to_string())?;
                self.channels.insert(topic.to_string(), id);
                id
            }
        };
        let seq = self.seq.entry(channel).or_insert(0);
        *seq += 1;
        let data = envelope_cdr(env);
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

    /// Close the current chunk and push everything to the file: what was
    /// recorded so far survives the recorder being killed (a reader
    /// recovers the file up to its last complete chunk).
    pub fn flush(&mut self) -> Result<(), String> {
        self.writer
            .flush()
            .map_err(|e| format!("{}: {e}", self.path.display()))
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
    match read_recording_recovering(path)? {
        (msgs, None) => Ok(msgs),
        (_, Some(why)) => Err(why),
    }
}

/// Every message of a recording up to its last complete chunk, and, if
/// the file does not end as a finished recording does (its writer was
/// killed), why and after how many messages it stops. An error only when
/// not even the file's start is readable.
pub fn read_recording_recovering(
    path: &Path,
) -> Result<(Vec<RecordedMessage>, Option<String>), String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut out = Vec::new();
    let stream =
        mcap::MessageStream::new_with_options(&bytes, mcap::read::Options::IgnoreEndMagic.into())
            .map_err(|e| format!("{}: {e}", path.display()))?;
    let complete = bytes.len() >= 8 && bytes[bytes.len() - 8..] == mcap::MAGIC[..];
    for m in stream {
        let m = match m {
            Ok(m) => m,
            Err(e) => {
                return Ok((
                    out.clone(),
                    Some(format!(
                        "{}: truncated after {} messages ({e}): recovered up to the last complete chunk",
                        path.display(),
                        out.len()
                    )),
                ))
            }
        };
        let bad = |e: String| format!("{}: message on {}: {e}", path.display(), m.channel.topic);
        let json: Value = match (m.channel.message_encoding.as_str(), &m.channel.schema) {
            ("json", _) => serde_json::from_slice(&m.data).map_err(|e| bad(e.to_string()))?,
            ("cdr", Some(s)) if s.encoding == "ros2msg" => {
                let kind = m
                    .channel
                    .metadata
                    .get("lagnet.kind")
                    .cloned()
                    .unwrap_or_default();
                cdr_to_json(&String::from_utf8_lossy(&s.data), &kind, &m.data).map_err(bad)?
            }
            (enc, _) => return Err(bad(format!("unknown message encoding {enc}"))),
        };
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
    let note = (!complete).then(|| {
        format!(
            "{}: the recording was not finished (no end marker); {} messages recovered up to the last complete chunk",
            path.display(),
            out.len()
        )
    });
    Ok((out, note))
}

/// CSV of every topic of a recording in `out_dir`, one file per topic
/// (`lagnet_r1_plant_state.csv` for `lagnet/r1/plant/state`):
/// `t,seq,stamp,due,<fields flattened>`, t = log time in simulated s.
/// Returns the files written and, for a recording whose writer was killed,
/// what was recovered (everything up to its last complete chunk).
pub fn export_csv(
    recording: &Path,
    out_dir: &Path,
) -> Result<(Vec<PathBuf>, Option<String>), String> {
    use std::io::Write;
    let (msgs, note) = read_recording_recovering(recording)?;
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
            header.extend(lagnet_graph::msg::column_names(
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
    Ok((out, note))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The CDR layout of XCDR1 little endian, byte by byte: alignment is
    /// counted from the end of the 4-byte encapsulation header.
    #[test]
    fn cdr_layout_is_plain_little_endian_cdr() {
        let env = Envelope {
            seq: 2,
            stamp: 0.5,
            due: 0.5,
            hops: 0,
            ..Envelope::new(2, "m", 0.5, Body::Reference { q_d: vec![1.0] })
        };
        let b = envelope_cdr(&env);
        let mut want = vec![0x00, 0x01, 0x00, 0x00];
        want.extend_from_slice(&2u64.to_le_bytes()); // seq @0
        want.extend_from_slice(&2u32.to_le_bytes()); // string length incl. NUL @8
        want.extend_from_slice(b"m\0"); // @12
        want.extend_from_slice(&[0, 0]); // pad to 16
        want.extend_from_slice(&0.5f64.to_le_bytes()); // stamp @16
        want.extend_from_slice(&0.5f64.to_le_bytes()); // due @24
        want.push(0); // hops @32
        want.extend_from_slice(&[0, 0, 0]); // pad to 36
        want.extend_from_slice(&1u32.to_le_bytes()); // q_d count @36
        want.extend_from_slice(&1.0f64.to_le_bytes()); // q_d[0] @40
        assert_eq!(b, want);
    }

    /// Every body kind survives CDR and its schema exactly.
    #[test]
    fn cdr_round_trips_every_body() {
        let bodies = vec![
            Body::State {
                q: vec![0.1, -0.2],
                qd: vec![1e-300, 3.0],
                w: vec![0.0, -0.0],
                b: vec![0.3],
                f: vec![5.0, 6.0],
                e: 0.0,
                line: vec![],
            },
            Body::Wave {
                w: vec![1.5; 3],
                b: vec![5.0, 5.0, 1.0],
                q_hat: vec![0.1, 0.2, 0.3],
                e: 0.0,
            },
            Body::Torque { tau: vec![2.0] },
            Body::Reference { q_d: vec![] },
            Body::MrrcMonitor {
                q_m: vec![1.0],
                qd_m: vec![2.0],
                q_md: vec![3.0],
                q_d: vec![4.0],
                v: vec![5.0],
                v_m: vec![6.0],
                energy: vec![7.0],
                line: vec![],
            },
            Body::ChannelEnergy {
                stored: vec![0.25, 0.5, 0.75],
            },
            Body::TeleopWave {
                wave: vec![1.0, 2.0],
                b: vec![0.8, 0.6],
                force: vec![0.0, 9.0],
                e: 0.0,
            },
            Body::TeleopMonitor {
                q: vec![1.0],
                qd: vec![2.0],
                f: vec![3.0],
                tau: vec![4.0],
                b: vec![5.0],
                f_remote: vec![6.0],
                line: vec![],
            },
            Body::fields_message(
                "pd_monitor",
                vec![
                    ("q_d".into(), vec![1.0]),
                    ("tau_m".into(), vec![-2.5, 0.125]),
                ],
            )
            .unwrap(),
            Body::AvoidanceMonitor {
                u: vec![1.0, 2.0],
                u_o: vec![3.0, 4.0],
                u_a: vec![0.0, -1.0],
                own: vec![5.0, 6.0],
                sensed: vec![7.0, 8.0, 9.0, 10.0],
                radii: vec![2.0, 3.5, 6.0],
                goal_error: vec![0.5],
            },
        ];
        for (i, body) in bodies.into_iter().enumerate() {
            let mut env = Envelope::new(i as u64 * 1000 + 7, "a-node", 1.0 / 3.0, body);
            env.due = 2.0 / 3.0;
            env.hops = 3;
            let kind = env.body.kind();
            let back = cdr_to_json(&schema_text(&env.body), kind, &envelope_cdr(&env)).unwrap();
            assert_eq!(back, envelope_json(&env), "{kind}");
        }
        // a truncated message is an error, not a panic
        let env = Envelope::new(0, "x", 0.0, Body::Torque { tau: vec![1.0] });
        let b = envelope_cdr(&env);
        assert!(cdr_to_json(&schema_text(&env.body), "torque", &b[..b.len() - 3]).is_err());
    }

    /// A message of a kind defined outside lagnet is recorded with a
    /// `ros2msg` schema of its own fields, and the official `mcap` reader
    /// reads it back: its schema, its channel, its message.
    #[test]
    fn a_message_of_its_own_kind_is_recorded_with_its_own_schema() {
        let dir = std::env::temp_dir().join(format!("lagnet-mcap-fields-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("r.mcap");
        let mut rec = McapRecorder::create(&path).unwrap();
        for k in 0..3u64 {
            let body = Body::fields_message(
                "pd_monitor",
                vec![
                    ("q_d".into(), vec![1.0]),
                    ("tau_m".into(), vec![k as f64, 0.5]),
                ],
            )
            .unwrap();
            let env = Envelope::new(k, "pd", 0.01 * k as f64, body);
            rec.record("lagnet/r1/pd/monitor", &env).unwrap();
        }
        rec.finish().unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let msgs: Vec<_> = mcap::MessageStream::new(&bytes)
            .unwrap()
            .collect::<Result<_, _>>()
            .unwrap();
        assert_eq!(msgs.len(), 3);
        let schema = msgs[0].channel.schema.as_ref().unwrap();
        assert_eq!(schema.name, "lagnet_msgs/msg/PdMonitor");
        assert_eq!(schema.encoding, "ros2msg");
        let text = String::from_utf8(schema.data.to_vec()).unwrap();
        assert!(text.contains("float64[] q_d\nfloat64[] tau_m\n"), "{text}");
        // and lagnet's own reader gives the fields back
        let back = read_recording(&path).unwrap();
        assert_eq!(back.len(), 3);
        std::fs::remove_dir_all(&dir).ok();
    }
}
