//! Recorded series, typed: what metrics and figures read. `lagnet sim`
//! keeps them in memory ([`SeriesStore`]); `lagnet run` reads the CSVs its
//! nodes wrote. Both give the same rows, and CSV is an export of them.

use crate::msg::Envelope;
use std::borrow::Cow;
use std::collections::{BTreeMap, BTreeSet};
use std::sync::{Arc, Mutex};

/// Where metrics get a node port's recorded series from: the CSVs of a run
/// directory, or the simulator's memory.
pub trait SeriesSource {
    fn series(&self, node: &str, port: &str) -> Result<Cow<'_, Series>, String>;

    /// How late, at most, `node` applied a message of its input key `key`
    /// (simulation seconds past the first tick at or after its due time;
    /// see the runtime's `InputReport::applied_late_max_s`). A process run
    /// measures it; `sim` applies every message at that tick: 0.
    fn applied_late_s(&self, _node: &str, _key: &str) -> f64 {
        0.0
    }
}

/// The series of a run in memory, one per (node, output port), with the
/// rows its CSV would have: `t, seq, stamp, due, <body columns>`.
#[derive(Debug, Default)]
pub struct SeriesStore {
    /// node -> port -> index into `series`.
    map: BTreeMap<String, BTreeMap<String, usize>>,
    series: Vec<Series>,
    /// Per publisher slot (see [`SeriesStore::push_slot`]): its series.
    slots: Vec<Option<usize>>,
    /// Expected rows per (node, port), see [`SeriesStore::expect`].
    hints: BTreeMap<(String, String), usize>,
    /// Values reserved on hints so far (at most [`RESERVE_BUDGET`]).
    reserved: usize,
    /// Messages whose body had another shape than the first on their port.
    pub skipped: u64,
    /// Which series, and which of their fields, are kept; the rest are
    /// counted ([`SeriesStore::keep`]).
    keep: Keep,
    /// Per series: rows counted but not kept (`None`: kept).
    counted: Vec<Option<u64>>,
    /// Per series: which fields of its messages (in [`crate::msg::Body::fields`]'s
    /// order) it keeps (`None`: all).
    masks: Vec<Option<Vec<bool>>>,
    /// What a reader asked for that was counted and not kept: `node.port`
    /// of a series, `node.port field` of a field
    /// ([`SeriesStore::missed`]). Shared with the store's forks and the
    /// series it made, which record a miss themselves.
    missed: Arc<Mutex<BTreeSet<String>>>,
}

/// What a [`SeriesStore`] keeps of what is published.
#[derive(Debug, Clone, Default, PartialEq)]
pub enum Keep {
    /// Every row of every series (the default).
    #[default]
    All,
    /// Every series but those whose first message was forwarded by a
    /// channel (`hops > 0`), which are counted: a channel's deliveries
    /// repeat their senders' numbers, and are about half of a networked
    /// graph's rows.
    Published,
    /// Only these (node, port) series, and of each only these fields of
    /// its messages (the columns every series starts with always): what
    /// a run's readers say they read.
    Only(BTreeMap<(String, String), BTreeSet<String>>),
}

/// Append `x` to a CSV line: the shortest text that reads back as the
/// same f64 (zmij; std's formatter was the largest cost of recording).
/// Every CSV lagnet writes goes through here, so `run` and `sim` files
/// agree to the character.
pub fn push_f64(line: &mut String, buf: &mut zmij::Buffer, x: f64) {
    line.push_str(buf.format(x));
}

impl SeriesStore {
    /// Record `env`, published by `node` on `port`, at time `t`.
    pub fn push(&mut self, node: &str, port: &str, t: f64, env: &Envelope) {
        let i = self.index_of(node, port, env);
        self.append(i, t, env);
    }

    /// [`SeriesStore::push`] for a caller that numbers its publishers
    /// (node, port) 0, 1, ...: after the first message of a slot, no name
    /// is looked up (the lookups were most of the simulator's recording
    /// cost).
    pub fn push_slot(&mut self, slot: usize, node: &str, port: &str, t: f64, env: &Envelope) {
        let i = match self.slots.get(slot).copied().flatten() {
            Some(i) => i,
            None => {
                let i = self.index_of(node, port, env);
                if self.slots.len() <= slot {
                    self.slots.resize(slot + 1, None);
                }
                self.slots[slot] = Some(i);
                i
            }
        };
        self.append(i, t, env);
    }

    /// What to keep from the next series on (set it before the first
    /// message). A reader that asks for a series only counted gets an
    /// error, and one that asks a kept series for a field it did not keep
    /// finds no such column; the store remembers both
    /// ([`SeriesStore::missed`]), so the caller can step the run again
    /// keeping everything.
    pub fn keep(&mut self, keep: Keep) {
        self.keep = keep;
    }

    /// Every series ([`SeriesSource::series`]) and field asked for that
    /// was only counted: `node.port`, `node.port field`.
    pub fn missed(&self) -> Vec<String> {
        self.missed
            .lock()
            .map(|m| m.iter().cloned().collect())
            .unwrap_or_default()
    }

    /// (node, port, rows) of every series, kept or only counted, in the
    /// order of [`SeriesStore::iter`].
    pub fn rows(&self) -> impl Iterator<Item = (&str, &str, u64)> {
        self.map.iter().flat_map(move |(n, m)| {
            m.iter().map(move |(p, i)| {
                let rows = self.counted[*i].unwrap_or(self.series[*i].len() as u64);
                (n.as_str(), p.as_str(), rows)
            })
        })
    }

    /// The series of (`node`, `port`), created with the columns of `env`'s
    /// body if it is the first message.
    fn index_of(&mut self, node: &str, port: &str, env: &Envelope) -> usize {
        if let Some(i) = self.map.get(node).and_then(|m| m.get(port)) {
            return *i;
        }
        let fields = match &self.keep {
            Keep::All => None,
            Keep::Published if env.hops == 0 => None,
            Keep::Published => return self.add_counted(node, port),
            Keep::Only(read) => match read.get(&(node.to_string(), port.to_string())) {
                Some(f) => Some(f),
                None => return self.add_counted(node, port),
            },
        };
        let mut columns: Vec<String> = BASE_COLUMNS.iter().map(|c| c.to_string()).collect();
        let (mut mask, mut dropped) = (None, BTreeSet::new());
        match fields {
            None => columns.extend(env.body.columns()),
            Some(keep) => {
                let mut m = Vec::new();
                for (name, cols) in env.body.field_columns() {
                    m.push(keep.contains(name));
                    if keep.contains(name) {
                        columns.extend(cols);
                    } else {
                        dropped.insert(name.to_string());
                    }
                }
                mask = Some(m);
            }
        }
        // reserve what the hint says, within a budget for the whole store
        // (a graph of thousands of topics must not reserve terabytes)
        let hint = self.hints.get(&(node.to_string(), port.to_string()));
        let width = columns.len();
        let rows = hint
            .copied()
            .unwrap_or(0)
            .min(RESERVE_BUDGET.saturating_sub(self.reserved) / width);
        self.reserved += rows * width;
        let mut s = Series::with_capacity(columns, rows);
        if !dropped.is_empty() {
            s.pruned = Some(Arc::new(Pruned {
                name: format!("{node}.{port}"),
                fields: dropped,
                missed: self.missed.clone(),
            }));
        }
        let i = self.add(node, port, s, None);
        self.masks[i] = mask;
        i
    }

    /// A series only counted.
    fn add_counted(&mut self, node: &str, port: &str) -> usize {
        let columns = BASE_COLUMNS.iter().map(|c| c.to_string()).collect();
        self.add(node, port, Series::with_capacity(columns, 0), Some(0))
    }

    fn add(&mut self, node: &str, port: &str, s: Series, counted: Option<u64>) -> usize {
        self.series.push(s);
        self.counted.push(counted);
        self.masks.push(None);
        let i = self.series.len() - 1;
        self.map
            .entry(node.to_string())
            .or_default()
            .insert(port.to_string(), i);
        i
    }

    fn append(&mut self, i: usize, t: f64, env: &Envelope) {
        if let Some(n) = self.counted[i].as_mut() {
            *n += 1;
            return;
        }
        let s = &mut self.series[i];
        let fields = env.body.fields();
        let mask = self.masks[i].as_deref();
        let kept = |k: usize| mask.is_none_or(|m| m.get(k).copied().unwrap_or(false));
        // keep the series rectangular, as the CSV recorder does
        let width: usize = BASE_COLUMNS.len()
            + fields
                .iter()
                .enumerate()
                .filter(|(k, _)| kept(*k))
                .map(|(_, (_, v))| v.len())
                .sum::<usize>();
        if width != s.columns.len() || mask.is_some_and(|m| m.len() != fields.len()) {
            self.skipped += 1;
            return;
        }
        s.data
            .extend_from_slice(&[t, env.seq as f64, env.stamp, env.due]);
        for (k, (_, v)) in fields.iter().enumerate() {
            if kept(k) {
                s.data.extend_from_slice(v);
            }
        }
    }

    /// Expect about `rows` messages on (`node`, `port`): its series is
    /// allocated once at that size (a run's length and a port's rate give
    /// it), instead of growing by copies.
    pub fn expect(&mut self, node: &str, port: &str, rows: usize) {
        self.hints
            .insert((node.to_string(), port.to_string()), rows);
    }

    /// The series of (`node`, `port`), if it was published and kept.
    pub fn get(&self, node: &str, port: &str) -> Option<&Series> {
        let i = *self.map.get(node)?.get(port)?;
        self.counted[i].is_none().then(|| &self.series[i])
    }

    /// An empty store with this one's expectations and what it keeps,
    /// for the publishers of one partition of a run
    /// ([`crate::sim::SimSink::fork`]).
    pub fn fork(&self) -> SeriesStore {
        SeriesStore {
            hints: self.hints.clone(),
            keep: self.keep.clone(),
            missed: self.missed.clone(),
            ..SeriesStore::default()
        }
    }

    /// Take the series of `other` (a [`SeriesStore::fork`] of this one):
    /// each (node, port) is one publisher's, kept by one of them; rows of
    /// a series both hold are appended.
    pub fn absorb(&mut self, mut other: SeriesStore) {
        for (node, ports) in std::mem::take(&mut other.map) {
            for (port, i) in ports {
                let s =
                    std::mem::replace(&mut other.series[i], Series::with_capacity(Vec::new(), 0));
                let counted = other.counted[i];
                match self.map.get(&node).and_then(|m| m.get(&port)).copied() {
                    Some(j) => match (self.counted[j].as_mut(), counted) {
                        (Some(mine), Some(theirs)) => *mine += theirs,
                        (None, None) if self.series[j].columns == s.columns => {
                            self.series[j].data.extend_from_slice(&s.data)
                        }
                        _ => self.skipped += counted.unwrap_or(s.len() as u64),
                    },
                    None => {
                        let j = self.add(&node, &port, s, counted);
                        self.masks[j] = other.masks[i].take();
                    }
                }
            }
        }
        self.skipped += other.skipped;
        // (slot numbers index the series of this store only)
        self.slots.clear();
    }

    /// (node, port, series) of every kept series, in a stable order.
    pub fn iter(&self) -> impl Iterator<Item = (&str, &str, &Series)> {
        self.map.iter().flat_map(move |(n, m)| {
            m.iter()
                .filter(move |(_, i)| self.counted[**i].is_none())
                .map(move |(p, i)| (n.as_str(), p.as_str(), &self.series[*i]))
        })
    }
}

impl SeriesSource for SeriesStore {
    fn series(&self, node: &str, port: &str) -> Result<Cow<'_, Series>, String> {
        let Some(&i) = self.map.get(node).and_then(|m| m.get(port)) else {
            return Err(format!("{node}.{port}: nothing was published"));
        };
        if self.counted[i].is_some() {
            if let Ok(mut m) = self.missed.lock() {
                m.insert(format!("{node}.{port}"));
            }
            return Err(format!(
                "{node}.{port}: counted and not kept (SeriesStore::keep): no reader said it reads it"
            ));
        }
        Ok(Cow::Borrowed(&self.series[i]))
    }
}

/// Most values (f64) a store reserves ahead on hints, over all its series
/// (1 GiB); beyond it series grow as they fill.
pub const RESERVE_BUDGET: usize = 1 << 27;

/// Columns every recorded CSV starts with.
pub const BASE_COLUMNS: [&str; 4] = ["t", "seq", "stamp", "due"];

/// The field a column holds a value of: `q` of `q[0]`, `e` of `e`.
pub fn field_of(column: &str) -> &str {
    column.split('[').next().unwrap_or(column)
}

/// A recorded signal: named columns, one row per message, stored row after
/// row in one buffer (a row per allocation made the simulator's memory and
/// page faults its largest cost).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Series {
    columns: Vec<String>,
    /// The columns of each vector `name` (`name[0]`, `name[1]`, ...),
    /// found once: metrics ask for a vector per row, and looking its
    /// columns up by formatted name every time was most of their cost.
    vectors: BTreeMap<String, Vec<usize>>,
    data: Vec<f64>,
    /// The fields of its messages it did not keep ([`Keep::Only`]).
    pruned: Option<Arc<Pruned>>,
}

/// The fields a series did not keep, and where a reader asking for one
/// is noted.
#[derive(Debug)]
struct Pruned {
    /// `node.port`.
    name: String,
    fields: BTreeSet<String>,
    missed: Arc<Mutex<BTreeSet<String>>>,
}

impl PartialEq for Pruned {
    fn eq(&self, o: &Self) -> bool {
        self.name == o.name && self.fields == o.fields
    }
}

impl Series {
    /// An empty series with room for `rows` rows.
    pub fn with_capacity(columns: Vec<String>, rows: usize) -> Series {
        let data = Vec::with_capacity(rows.saturating_mul(columns.len()).min(RESERVE_BUDGET));
        Series::of(columns, data)
    }

    fn of(columns: Vec<String>, data: Vec<f64>) -> Series {
        // each name's first column, looked up by hash: a scan per name was
        // quadratic in the columns (the coordinator's monitor at N = 1024
        // has ten thousand)
        let mut first: std::collections::HashMap<&str, usize> =
            std::collections::HashMap::with_capacity(columns.len());
        for (i, c) in columns.iter().enumerate() {
            first.entry(c.as_str()).or_insert(i);
        }
        let position = |name: &str| first.get(name).copied();
        let mut vectors = BTreeMap::new();
        for c in &columns {
            if let Some((name, _)) = c.split_once('[') {
                if !vectors.contains_key(name) {
                    // name[0], name[1], ... up to the first one missing
                    let cols: Vec<usize> = (0..)
                        .map_while(|i| position(&format!("{name}[{i}]")))
                        .collect();
                    vectors.insert(name.to_string(), cols);
                }
            }
        }
        Series {
            columns,
            vectors,
            data,
            pruned: None,
        }
    }

    /// The column names, in order.
    pub fn columns(&self) -> &[String] {
        &self.columns
    }

    /// A series of the given rows; every row must have one value per column.
    pub fn from_rows(columns: Vec<String>, rows: &[Vec<f64>]) -> Result<Series, String> {
        let mut s = Series::with_capacity(columns, rows.len());
        for (i, r) in rows.iter().enumerate() {
            if r.len() != s.columns.len() {
                return Err(format!(
                    "row {i}: {} values, {} columns",
                    r.len(),
                    s.columns.len()
                ));
            }
            s.data.extend_from_slice(r);
        }
        Ok(s)
    }

    fn width(&self) -> usize {
        self.columns.len().max(1)
    }

    /// Number of rows.
    pub fn len(&self) -> usize {
        self.data.len() / self.width()
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// Row `i` (panics past the end, as slice indexing does).
    pub fn row(&self, i: usize) -> &[f64] {
        let w = self.width();
        &self.data[i * w..(i + 1) * w]
    }

    /// Row `i`, if there is one.
    pub fn get(&self, i: usize) -> Option<&[f64]> {
        (i < self.len()).then(|| self.row(i))
    }

    pub fn last_row(&self) -> Option<&[f64]> {
        self.len().checked_sub(1).map(|i| self.row(i))
    }

    /// The rows, in order.
    pub fn rows(&self) -> std::slice::ChunksExact<'_, f64> {
        self.data.chunks_exact(self.width())
    }

    /// The rows as owned vectors (tests and tools).
    pub fn to_rows(&self) -> Vec<Vec<f64>> {
        self.rows().map(<[f64]>::to_vec).collect()
    }

    /// Index of the first row for which `pred` is false, the rows being
    /// partitioned by it (true first), as `slice::partition_point`.
    pub fn partition_point(&self, pred: impl Fn(&[f64]) -> bool) -> usize {
        let (mut lo, mut hi) = (0, self.len());
        while lo < hi {
            let mid = lo + (hi - lo) / 2;
            if pred(self.row(mid)) {
                lo = mid + 1;
            } else {
                hi = mid;
            }
        }
        lo
    }

    pub fn parse_csv(text: &str) -> Result<Series, String> {
        let mut lines = text.lines();
        let header = lines.next().ok_or("empty CSV")?;
        let columns: Vec<String> = header.split(',').map(str::to_string).collect();
        let mut data = Vec::new();
        for (i, l) in lines.enumerate() {
            if l.is_empty() {
                continue;
            }
            let start = data.len();
            for x in l.split(',') {
                data.push(
                    x.parse::<f64>()
                        .map_err(|e| format!("line {}: {x}: {e}", i + 2))?,
                );
            }
            if data.len() - start != columns.len() {
                return Err(format!(
                    "line {}: {} fields, header has {}",
                    i + 2,
                    data.len() - start,
                    columns.len()
                ));
            }
        }
        Ok(Series::of(columns, data))
    }

    /// The CSV text of the series (the format `lagnet run`'s nodes write),
    /// into any writer.
    pub fn write_csv(&self, w: &mut dyn std::io::Write) -> std::io::Result<()> {
        writeln!(w, "{}", self.columns.join(","))?;
        let mut line = String::new();
        let mut num = zmij::Buffer::new();
        for r in self.rows() {
            line.clear();
            for (i, x) in r.iter().enumerate() {
                if i > 0 {
                    line.push(',');
                }
                push_f64(&mut line, &mut num, *x);
            }
            line.push('\n');
            w.write_all(line.as_bytes())?;
        }
        Ok(())
    }

    pub fn col(&self, name: &str) -> Option<usize> {
        let c = self.columns.iter().position(|c| c == name);
        if c.is_none() {
            self.asked_for(field_of(name));
        }
        c
    }

    /// A reader looked for a column of field `field` and found none: if
    /// the series did not keep that field, say so to its store.
    fn asked_for(&self, field: &str) {
        if let Some(p) = &self.pruned {
            if p.fields.contains(field) {
                if let Ok(mut m) = p.missed.lock() {
                    m.insert(format!("{} field {field}", p.name));
                }
            }
        }
    }

    /// Indices of `name[0]`, `name[1]`, ...
    pub fn vector_cols(&self, name: &str) -> Vec<usize> {
        self.vector_cols_ref(name).to_vec()
    }

    /// [`Series::vector_cols`] without a copy.
    pub fn vector_cols_ref(&self, name: &str) -> &[usize] {
        match self.vectors.get(name) {
            Some(v) => v,
            None => {
                self.asked_for(name);
                &[]
            }
        }
    }

    pub fn times(&self) -> Vec<f64> {
        let c = self.col("t").unwrap_or(0);
        self.rows().map(|r| r[c]).collect()
    }

    /// Value of vector `name` in the last row.
    pub fn last_vector(&self, name: &str) -> Option<Vec<f64>> {
        let cols = self.vector_cols_ref(name);
        let row = self.last_row()?;
        (!cols.is_empty()).then(|| cols.iter().map(|&c| row[c]).collect())
    }

    /// Vector `name` of the last row with t ≤ `t`.
    pub fn vector_at(&self, name: &str, t: f64) -> Option<Vec<f64>> {
        let tc = self.col("t")?;
        let cols = self.vector_cols_ref(name);
        let i = self.partition_point(|r| r[tc] <= t);
        let row = self.get(i.checked_sub(1)?)?;
        Some(cols.iter().map(|&c| row[c]).collect())
    }
}

/// Per coordinate: the first time after which |q - q_d| stays below `tol`
/// until the end of the record; `None` if it is outside at the end.
pub fn settle_times(plant: &Series, reference: &Series, tol: f64) -> Vec<Option<f64>> {
    let qc = plant.vector_cols("q");
    let tc = plant.col("t").unwrap_or(0);
    let mut out = Vec::new();
    for (i, &c) in qc.iter().enumerate() {
        let mut settled: Option<f64> = None;
        for row in plant.rows() {
            let t = row[tc];
            let Some(qd) = reference.vector_at("q_d", t) else {
                continue;
            };
            let inside = (row[c] - qd[i]).abs() < tol;
            match (inside, settled) {
                (true, None) => settled = Some(t),
                (false, _) => settled = None,
                _ => {}
            }
        }
        out.push(settled);
    }
    out
}

pub fn norm(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

pub fn diff(a: &[f64], b: &[f64]) -> Vec<f64> {
    a.iter().zip(b).map(|(x, y)| x - y).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn settle_time_is_last_entry_into_band() {
        let plant = Series::parse_csv("t,seq,stamp,due,q[0]\n0,0,0,0,0\n1,1,1,1,0.99\n2,2,2,2,0.5\n3,3,3,3,0.98\n4,4,4,4,1.01\n").unwrap();
        let reference = Series::parse_csv("t,seq,stamp,due,q_d[0]\n0,0,0,0,1\n").unwrap();
        assert_eq!(settle_times(&plant, &reference, 0.05), vec![Some(3.0)]);
        assert_eq!(settle_times(&plant, &reference, 0.001), vec![None]);
    }

    /// The store keeps one rectangular series per (node, port) whether a
    /// message comes by name or by slot, refuses (and counts) a body of
    /// another shape, and lists its series in name order.
    #[test]
    fn store_rows_by_name_and_by_slot() {
        use crate::msg::Body;
        let env =
            |seq: u64, tau: Vec<f64>| Envelope::new(seq, "c", seq as f64, Body::Torque { tau });
        let mut st = SeriesStore::default();
        st.expect("c", "torque", 10);
        st.push_slot(3, "c", "torque", 0.0, &env(0, vec![1.0, 2.0]));
        st.push("c", "torque", 1.0, &env(1, vec![3.0, 4.0]));
        st.push_slot(3, "c", "torque", 2.0, &env(2, vec![5.0, 6.0]));
        st.push_slot(3, "c", "torque", 3.0, &env(3, vec![7.0]));
        st.push("a", "torque", 0.5, &env(0, vec![9.0]));
        assert_eq!(st.skipped, 1);
        let s = st.get("c", "torque").unwrap();
        assert_eq!(
            s.columns(),
            ["t", "seq", "stamp", "due", "tau[0]", "tau[1]"]
        );
        assert_eq!(s.len(), 3);
        assert_eq!(s.row(1), &[1.0, 1.0, 1.0, 1.0, 3.0, 4.0]);
        assert_eq!(s.last_row().unwrap()[5], 6.0);
        assert_eq!(s.times(), vec![0.0, 1.0, 2.0]);
        assert_eq!(s.partition_point(|r| r[0] < 1.5), 2);
        let names: Vec<(&str, &str)> = st.iter().map(|(n, p, _)| (n, p)).collect();
        assert_eq!(names, [("a", "torque"), ("c", "torque")]);
        let back = Series::from_rows(s.columns().to_vec(), &s.to_rows()).unwrap();
        assert_eq!(&back, s);
    }

    /// Without forwarded envelopes kept, a channel's deliveries are
    /// counted (also across a fork and its absorption), not listed nor
    /// lent, and asking for one is an error the store remembers; what
    /// nodes publish is kept as before.
    #[test]
    fn forwarded_rows_counted_not_kept() {
        use crate::msg::Body;
        let env = |seq: u64, hops: u8| {
            let mut e = Envelope::new(seq, "p", seq as f64, Body::Torque { tau: vec![1.0] });
            e.hops = hops;
            e
        };
        let mut st = SeriesStore::default();
        st.keep(Keep::Published);
        let mut part = st.fork();
        for k in 0..3 {
            st.push_slot(0, "p", "torque", k as f64, &env(k, 0));
            st.push_slot(1, "net", "route0", k as f64, &env(k, 1));
            part.push("net", "route0", 9.0 + k as f64, &env(3 + k, 1));
        }
        st.absorb(part);
        let rows: Vec<(&str, &str, u64)> = st.rows().collect();
        assert_eq!(rows, [("net", "route0", 6), ("p", "torque", 3)]);
        let kept: Vec<(&str, &str)> = st.iter().map(|(n, p, _)| (n, p)).collect();
        assert_eq!(kept, [("p", "torque")]);
        assert!(st.get("net", "route0").is_none());
        assert_eq!(st.series("p", "torque").unwrap().len(), 3);
        assert!(st.missed().is_empty());
        let e = st.series("net", "route0").unwrap_err();
        assert!(e.contains("not kept"), "{e}");
        assert!(st
            .series("x", "y")
            .unwrap_err()
            .contains("nothing was published"));
        assert_eq!(st.missed(), ["net.route0"]);
        // kept by default
        let mut all = SeriesStore::default();
        all.push("net", "route0", 0.0, &env(0, 1));
        assert_eq!(all.series("net", "route0").unwrap().len(), 1);
    }

    /// Keeping only what readers say they read: a series not listed is
    /// counted; a listed one keeps the base columns and its listed fields,
    /// in the body's order, also when a fork made it; asking for a field
    /// it dropped finds none, and the store remembers the field (and one
    /// it never had is not a miss).
    #[test]
    fn only_the_series_and_fields_read_are_kept() {
        use crate::msg::Body;
        let state = |k: u64| {
            Envelope::new(
                k,
                "v",
                k as f64,
                Body::State {
                    q: vec![k as f64, 1.0],
                    qd: vec![2.0, 3.0],
                    w: vec![4.0, 5.0],
                    b: vec![6.0],
                    f: vec![],
                    e: 7.0 + k as f64,
                    line: vec![8.0],
                },
            )
        };
        let wave = |k: u64| {
            Envelope::new(
                k,
                "c",
                k as f64,
                Body::Wave {
                    w: vec![1.0],
                    b: vec![1.0],
                    q_hat: vec![],
                    e: 0.0,
                },
            )
        };
        let read = BTreeMap::from([(
            ("v".to_string(), "state".to_string()),
            BTreeSet::from(["e".to_string(), "q".to_string()]),
        )]);
        let mut st = SeriesStore::default();
        st.keep(Keep::Only(read));
        let mut part = st.fork();
        for k in 0..3 {
            st.push("v", "state", k as f64, &state(k));
            st.push_slot(1, "c", "wave", k as f64, &wave(k));
            part.push("u", "state", k as f64, &state(k));
        }
        st.absorb(part);
        let rows: Vec<(&str, &str, u64)> = st.rows().collect();
        assert_eq!(
            rows,
            [("c", "wave", 3), ("u", "state", 3), ("v", "state", 3)]
        );
        let s = st.series("v", "state").unwrap();
        assert_eq!(
            s.columns(),
            ["t", "seq", "stamp", "due", "q[0]", "q[1]", "e"]
        );
        assert_eq!(s.row(2), &[2.0, 2.0, 2.0, 2.0, 2.0, 1.0, 9.0]);
        assert_eq!(s.last_vector("q"), Some(vec![2.0, 1.0]));
        assert!(st.missed().is_empty());
        assert!(s.vector_cols("nothing").is_empty() && s.col("z").is_none());
        assert!(st.missed().is_empty(), "a field no message had is no miss");
        assert!(s.vector_cols("qd").is_empty());
        assert_eq!(s.col("b"), None);
        assert!(st.series("c", "wave").is_err());
        assert_eq!(
            st.missed(),
            ["c.wave", "v.state field b", "v.state field qd"]
        );
    }

    #[test]
    fn vector_at_uses_last_sample_before() {
        let s = Series::parse_csv("t,seq,stamp,due,q_d[0],q_d[1]\n0,0,0,0,1,2\n40,1,40,40,3,4\n")
            .unwrap();
        assert_eq!(s.vector_at("q_d", 39.9), Some(vec![1.0, 2.0]));
        assert_eq!(s.vector_at("q_d", 40.0), Some(vec![3.0, 4.0]));
        assert_eq!(s.vector_at("q_d", -1.0), None);
    }
}
