//! Recorded series and the scenario metrics computed from them. The same
//! functions serve `lagnet run` and `lagnet sim`: both write the same CSVs.

/// Where metrics get a node port's recorded series from: the CSVs of a run
/// directory, or the simulator's memory.
pub trait SeriesSource {
    fn series(&self, node: &str, port: &str) -> Result<Series, String>;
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
