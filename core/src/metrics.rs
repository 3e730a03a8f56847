//! Recorded series and the scenario metrics computed from them. The same
//! functions serve `lagnet run` and `lagnet sim`: both write the same CSVs.

use crate::graph::MetricsSpec;
use serde_json::{json, Value};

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

/// Metrics of an MRRC scenario (Chapter 3) as a JSON object.
pub fn mrrc_metrics(
    spec: &MetricsSpec,
    plant: &Series,
    monitor: &Series,
    reference: &Series,
) -> Value {
    let q = plant.last_vector("q");
    let qm = monitor.last_vector("q_m");
    let err = match (&q, &qm) {
        (Some(q), Some(qm)) => Some(qm.iter().zip(q).map(|(a, b)| a - b).collect::<Vec<f64>>()),
        _ => None,
    };
    let q_d = reference.last_vector("q_d");
    let final_error_to_qd = match (&q, &q_d) {
        (Some(q), Some(qd)) => Some(q.iter().zip(qd).map(|(a, b)| a - b).collect::<Vec<f64>>()),
        _ => None,
    };
    json!({
        "final_t": plant.times().last(),
        "final_q": q,
        "final_qm": qm,
        "final_q_d": q_d,
        "final_tracking_error": err,
        "final_error_to_q_d": final_error_to_qd,
        "settle_tolerance": spec.settle_tolerance,
        "settle_time_s": settle_times(plant, reference, spec.settle_tolerance),
        "compensator_energy_final": monitor.last_vector("energy"),
        "compensator_energy_min": monitor.vector_cols("energy").iter().map(|&c| {
            monitor.rows.iter().map(|r| r[c]).fold(f64::INFINITY, f64::min)
        }).collect::<Vec<f64>>(),
        "samples": { "plant": plant.rows.len(), "monitor": monitor.rows.len(), "reference": reference.rows.len() },
    })
}

fn norm(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

fn diff(a: &[f64], b: &[f64]) -> Vec<f64> {
    a.iter().zip(b).map(|(x, y)| x - y).collect()
}

/// Metrics of a teleoperation scenario (Chapter 5), from the master's
/// monitor (q_m, q̇_m, f_m = operator force, b_m) and the slave robot's state
/// (q_s, q̇_s, f_s = contact force). `t_m` is the master-to-slave delay,
/// `lambda` the master's Λ.
///
/// - contact interval: from the first to the last slave sample with f_s ≠ 0;
///   a sample of it is *static* when ‖q̇_m‖ and ‖q̇_s‖ are below 1e-2 then
///   and 0.1 s later;
/// - `contact_error`: ‖q_m - q_s‖ over the contact: its mean, its value at
///   the end of contact, and its value at the last static sample (the
///   position drift at rest against the wall, what Section 5.5 reports);
/// - `free_motion_error`: max ‖q_m - q_s‖ after the contact ended;
/// - `rms_tracking_error`: RMS of ‖q_m(t - T_m) - q_s(t)‖ over the run;
/// - `force_reflection_error`: ‖f_m + f_s‖ at the last static sample, (5.3);
/// - `quasi_static_error_prediction`: 2‖(b_m Λ)⁻¹ f_m‖ at that sample, the
///   steady-state error of Section 5.4.4 (exact only once b_m is constant).
pub fn teleop_metrics(master: &Series, slave: &Series, t_m: f64, lambda: &[f64]) -> Value {
    let st = slave.times();
    let sq = slave.vector_cols("q");
    let sqd = slave.vector_cols("qd");
    let sf = slave.vector_cols("f");
    let row = |r: &Vec<f64>, cols: &[usize]| cols.iter().map(|&c| r[c]).collect::<Vec<f64>>();
    let contact: Vec<usize> = (0..slave.rows.len())
        .filter(|&i| norm(&row(&slave.rows[i], &sf)) > 0.0)
        .collect();
    let err_at = |i: usize| -> Option<f64> {
        let qm = master.vector_at("q", st[i])?;
        Some(norm(&diff(&qm, &row(&slave.rows[i], &sq))))
    };
    let is_static = |i: usize| -> bool {
        let r = &slave.rows[i];
        norm(&row(r, &sf)) > 0.0
            && norm(&row(r, &sqd)) < 1e-2
            && master
                .vector_at("qd", st[i])
                .is_some_and(|v| norm(&v) < 1e-2)
    };
    let mut out = json!({
        "contact_interval_s": null,
        "contact_error": null,
        "free_motion_error": null,
        "force_reflection_error": null,
        "quasi_static_error_prediction": null,
    });
    if let (Some(&a), Some(&b)) = (contact.first(), contact.last()) {
        let errs: Vec<f64> = (a..=b).filter_map(err_at).collect();
        let mean = errs.iter().sum::<f64>() / errs.len().max(1) as f64;
        let free = (b + 1..slave.rows.len())
            .filter_map(err_at)
            .fold(None, |m: Option<f64>, e| Some(m.map_or(e, |m| m.max(e))));
        // static: at rest now and still 0.1 s later (so the instant an input
        // jumps, before the robots have had time to move, does not count)
        let later = |i: usize| st.partition_point(|t| *t < st[i] + 0.1).min(st.len() - 1);
        let last_static = (a..=b).rev().find(|&i| is_static(i) && is_static(later(i)));
        let mut stat = json!(null);
        if let Some(i) = last_static {
            let t = st[i];
            let f_s = row(&slave.rows[i], &sf);
            let fm = master.vector_at("f", t).unwrap_or_default();
            let bm = master.vector_at("b", t).unwrap_or_default();
            let refl = norm(&fm.iter().zip(&f_s).map(|(x, y)| x + y).collect::<Vec<_>>());
            let pred = 2.0
                * norm(
                    &fm.iter()
                        .zip(&bm)
                        .zip(lambda)
                        .map(|((f, b), l)| f / (b * l))
                        .collect::<Vec<_>>(),
                );
            out["force_reflection_error"] = json!(refl);
            out["quasi_static_error_prediction"] = json!(pred);
            stat = json!({ "t": t, "error": err_at(i), "f_m": fm, "f_s": f_s, "b_m": bm });
        }
        out["contact_interval_s"] = json!([st[a], st[b]]);
        out["contact_error"] =
            json!({ "mean": mean, "at_end_of_contact": err_at(b), "static": stat["error"] });
        out["last_static_contact"] = stat;
        out["free_motion_error"] = json!(free);
    }
    let mut sq_sum = 0.0;
    let mut count = 0usize;
    for (i, &t) in st.iter().enumerate() {
        if t < t_m {
            continue;
        }
        if let Some(qm) = master.vector_at("q", t - t_m) {
            let e = norm(&diff(&qm, &row(&slave.rows[i], &sq)));
            sq_sum += e * e;
            count += 1;
        }
    }
    out["rms_tracking_error"] = json!((count > 0).then(|| (sq_sum / count as f64).sqrt()));
    out["b_m_final"] = json!(master.last_vector("b"));
    out["final_q_m"] = json!(master.last_vector("q"));
    out["final_q_s"] = json!(slave.last_vector("q"));
    out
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
