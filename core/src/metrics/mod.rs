//! Recorded series, typed: what metrics and figures read. `lagnet sim`
//! keeps them in memory ([`SeriesStore`]); `lagnet run` reads the CSVs its
//! nodes wrote. Both give the same rows, and CSV is an export of them.

use crate::msg::Envelope;
use std::borrow::Cow;
use std::collections::BTreeMap;

/// Where metrics get a node port's recorded series from: the CSVs of a run
/// directory, or the simulator's memory.
pub trait SeriesSource {
    fn series(&self, node: &str, port: &str) -> Result<Cow<'_, Series>, String>;
}

/// The series of a run in memory, one per (node, output port), with the
/// rows its CSV would have: `t, seq, stamp, due, <body columns>`.
#[derive(Debug, Default)]
pub struct SeriesStore {
    map: BTreeMap<String, BTreeMap<String, Series>>,
    /// Messages whose body had another shape than the first on their port.
    pub skipped: u64,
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
        if !self.map.get(node).is_some_and(|m| m.contains_key(port)) {
            let mut columns: Vec<String> = BASE_COLUMNS.iter().map(|c| c.to_string()).collect();
            columns.extend(env.body.columns());
            self.map.entry(node.to_string()).or_default().insert(
                port.to_string(),
                Series {
                    columns,
                    rows: Vec::new(),
                },
            );
        }
        let s = self
            .map
            .get_mut(node)
            .and_then(|m| m.get_mut(port))
            .expect("inserted above");
        let mut row = Vec::with_capacity(s.columns.len());
        row.extend_from_slice(&[t, env.seq as f64, env.stamp, env.due]);
        for (_, v) in env.body.fields() {
            row.extend_from_slice(v);
        }
        if row.len() != s.columns.len() {
            // keep the series rectangular, as the CSV recorder does
            self.skipped += 1;
            return;
        }
        s.rows.push(row);
    }

    pub fn get(&self, node: &str, port: &str) -> Option<&Series> {
        self.map.get(node)?.get(port)
    }

    /// (node, port, series) in a stable order.
    pub fn iter(&self) -> impl Iterator<Item = (&str, &str, &Series)> {
        self.map
            .iter()
            .flat_map(|(n, m)| m.iter().map(move |(p, s)| (n.as_str(), p.as_str(), s)))
    }
}

impl SeriesSource for SeriesStore {
    fn series(&self, node: &str, port: &str) -> Result<Cow<'_, Series>, String> {
        self.get(node, port)
            .map(Cow::Borrowed)
            .ok_or_else(|| format!("{node}.{port}: nothing was published"))
    }
}

/// Columns every recorded CSV starts with.
pub const BASE_COLUMNS: [&str; 4] = ["t", "seq", "stamp", "due"];

/// A recorded signal: named columns, one row per message.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Series {
    pub columns: Vec<String>,
    pub rows: Vec<Vec<f64>>,
}

impl Series {
    pub fn parse_csv(text: &str) -> Result<Series, String> {
        let mut lines = text.lines();
        let header = lines.next().ok_or("empty CSV")?;
        let columns: Vec<String> = header.split(',').map(str::to_string).collect();
        let mut rows = Vec::new();
        for (i, l) in lines.enumerate() {
            if l.is_empty() {
                continue;
            }
            let row: Vec<f64> = l
                .split(',')
                .map(|x| {
                    x.parse::<f64>()
                        .map_err(|e| format!("line {}: {x}: {e}", i + 2))
                })
                .collect::<Result<_, _>>()?;
            if row.len() != columns.len() {
                return Err(format!(
                    "line {}: {} fields, header has {}",
                    i + 2,
                    row.len(),
                    columns.len()
                ));
            }
            rows.push(row);
        }
        Ok(Series { columns, rows })
    }

    /// The CSV text of the series (the format `lagnet run`'s nodes write),
    /// into any writer.
    pub fn write_csv(&self, w: &mut dyn std::io::Write) -> std::io::Result<()> {
        writeln!(w, "{}", self.columns.join(","))?;
        let mut line = String::new();
        let mut num = zmij::Buffer::new();
        for r in &self.rows {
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
        self.columns.iter().position(|c| c == name)
    }

    /// Indices of `name[0]`, `name[1]`, ...
    pub fn vector_cols(&self, name: &str) -> Vec<usize> {
        (0..)
            .map_while(|i| self.col(&format!("{name}[{i}]")))
            .collect()
    }

    pub fn times(&self) -> Vec<f64> {
        let c = self.col("t").unwrap_or(0);
        self.rows.iter().map(|r| r[c]).collect()
    }

    /// Value of vector `name` in the last row.
    pub fn last_vector(&self, name: &str) -> Option<Vec<f64>> {
        let cols = self.vector_cols(name);
        let row = self.rows.last()?;
        (!cols.is_empty()).then(|| cols.iter().map(|&c| row[c]).collect())
    }

    /// Vector `name` of the last row with t ≤ `t`.
    pub fn vector_at(&self, name: &str, t: f64) -> Option<Vec<f64>> {
        let tc = self.col("t")?;
        let cols = self.vector_cols(name);
        let i = self.rows.partition_point(|r| r[tc] <= t);
        let row = self.rows.get(i.checked_sub(1)?)?;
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
        for row in &plant.rows {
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

    #[test]
    fn vector_at_uses_last_sample_before() {
        let s = Series::parse_csv("t,seq,stamp,due,q_d[0],q_d[1]\n0,0,0,0,1,2\n40,1,40,40,3,4\n")
            .unwrap();
        assert_eq!(s.vector_at("q_d", 39.9), Some(vec![1.0, 2.0]));
        assert_eq!(s.vector_at("q_d", 40.0), Some(vec![3.0, 4.0]));
        assert_eq!(s.vector_at("q_d", -1.0), None);
    }
}
