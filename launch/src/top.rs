//! `lagnet top`: the running graphs and their nodes, live. Each node
//! publishes its status twice a wall second on `_status/<node>`
//! ([`lagnet::msg::STATUS_FIELDS`]); this tool reads those, takes the
//! differences between two statuses for rates (loop rate, messages out,
//! CPU of the node's thread) and reads each process's resident memory
//! from /proc. In a terminal the table is redrawn in place; otherwise (or
//! with `--plain`) each refresh is printed as lines.

use crate::introspect::running;
use lagnet::msg::{status_key, Body, Envelope, STATUS_FIELDS};
use lagnet_transport::{Bus, Limits, Subscriber, Transport};
use std::collections::BTreeMap;
use std::io::IsTerminal;
use std::time::{Duration, Instant};

/// Index of a field in a status' values.
fn at(name: &str) -> usize {
    STATUS_FIELDS
        .iter()
        .position(|f| *f == name)
        .expect("a status field")
}

/// One node's row: from its newest status and the one before.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    pub run: String,
    pub node: String,
    pub pid: u32,
    pub cpu_pct: Option<f64>,
    pub rss_mib: Option<f64>,
    /// Ticks per wall second (periodic nodes).
    pub loop_hz: Option<f64>,
    /// Messages sent per wall second, all outputs.
    pub out_per_s: Option<f64>,
    pub period_s: f64,
    pub ticks: u64,
    pub missed: u64,
    pub inputs: u64,
    pub stale: u64,
    /// Age (simulated s) of the oldest newest sample over its inputs, and
    /// that input's name.
    pub oldest: Option<(f64, String)>,
    pub late: u64,
    pub refused: u64,
    pub t: f64,
}

/// A row from the newest status `cur` (and `prev`, an earlier one).
pub fn row(
    run: &str,
    node: &str,
    inputs: &[String],
    cur: &[f64],
    prev: Option<&[f64]>,
) -> Option<Row> {
    if cur.len() != STATUS_FIELDS.len() {
        return None;
    }
    let v = |n: &str| cur[at(n)];
    let rate = |n: &str| {
        let p = prev?;
        let dt = v("wall_s") - p[at("wall_s")];
        (dt > 0.0).then(|| (v(n) - p[at(n)]) / dt)
    };
    let which = v("oldest_input");
    // age -1: that input has received nothing yet
    let oldest = (which >= 0.0).then(|| {
        (
            v("oldest_input_age_s"),
            inputs
                .get(which as usize)
                .cloned()
                .unwrap_or_else(|| format!("#{which}")),
        )
    });
    let pid = v("pid") as u32;
    Some(Row {
        run: run.to_string(),
        node: node.to_string(),
        pid,
        cpu_pct: rate("cpu_s").map(|r| 100.0 * r),
        rss_mib: rss_kib(pid).map(|k| k as f64 / 1024.0),
        loop_hz: if v("period_s") > 0.0 {
            rate("ticks")
        } else {
            None
        },
        out_per_s: rate("sent"),
        period_s: v("period_s"),
        ticks: v("ticks") as u64,
        missed: v("overruns") as u64,
        inputs: v("inputs") as u64,
        stale: v("inputs_stale") as u64,
        oldest,
        late: v("late") as u64,
        refused: v("refused") as u64,
        t: v("t"),
    })
}

/// Resident memory of a process (KiB), from /proc/<pid>/status.
fn rss_kib(pid: u32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    s.lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|r| r.split_whitespace().next()?.parse().ok())
}

const HEADER: [&str; 12] = [
    "RUN",
    "NODE",
    "PID",
    "CPU%",
    "RSS MiB",
    "LOOP Hz",
    "OUT/s",
    "TICKS",
    "MISSED",
    "STALE",
    "OLDEST INPUT",
    "t",
];

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "-".into(), |x| format!("{x:.digits$}"))
}

/// The table of `rows`, one line each, columns aligned.
pub fn table(rows: &[Row]) -> Vec<String> {
    let cells: Vec<Vec<String>> = std::iter::once(HEADER.iter().map(|h| h.to_string()).collect())
        .chain(rows.iter().map(|r| {
            vec![
                r.run.clone(),
                r.node.clone(),
                r.pid.to_string(),
                opt(r.cpu_pct, 1),
                opt(r.rss_mib, 1),
                opt(r.loop_hz, 0),
                opt(r.out_per_s, 0),
                r.ticks.to_string(),
                r.missed.to_string(),
                format!("{}/{}", r.stale, r.inputs),
                r.oldest.as_ref().map_or_else(
                    || "-".into(),
                    |(a, n)| {
                        if *a < 0.0 {
                            format!("never {n}")
                        } else {
                            format!("{a:.3}s {n}")
                        }
                    },
                ),
                format!("{:.2}", r.t),
            ]
        }))
        .collect();
    let widths: Vec<usize> = (0..HEADER.len())
        .map(|c| {
            cells
                .iter()
                .map(|r| r[c].chars().count())
                .max()
                .unwrap_or(0)
        })
        .collect();
    cells
        .iter()
        .map(|r| {
            r.iter()
                .enumerate()
                .map(|(c, s)| {
                    // names left, numbers right
                    if c < 2 || c == 10 {
                        format!("{s:<w$}", w = widths[c])
                    } else {
                        format!("{s:>w$}", w = widths[c])
                    }
                })
                .collect::<Vec<_>>()
                .join("  ")
                .trim_end()
                .to_string()
        })
        .collect()
}

/// What is watched of one run.
struct Watched {
    bus: Bus,
    /// node -> (its input names, its status subscriber once it exists)
    nodes: Vec<(String, Vec<String>, Option<<Bus as Transport>::Sub>)>,
    /// node -> (newest status, the one before)
    seen: BTreeMap<String, (Vec<f64>, Option<Vec<f64>>)>,
}

impl Watched {
    /// Read every status that arrived; open the subscribers of nodes
    /// whose status port did not exist yet.
    fn poll(&mut self) {
        for (node, _, sub) in &mut self.nodes {
            if sub.is_none() {
                *sub = self.bus.polled_subscriber(&status_key(node)).ok();
            }
            let Some(s) = sub else { continue };
            let seen = &mut self.seen;
            let _ = s.drain(&mut |bytes| {
                if let Ok(Envelope {
                    body: Body::NodeStatus { values },
                    ..
                }) = Envelope::decode(bytes)
                {
                    let e = seen.entry(node.clone()).or_insert((Vec::new(), None));
                    let old = std::mem::replace(&mut e.0, values);
                    // the previous status is kept from at least a refresh
                    // ago: rates over ~the refresh interval
                    if !old.is_empty() && e.1.is_none() {
                        e.1 = Some(old);
                    }
                }
            });
        }
    }

    /// Every node has sent two statuses (its rates can be shown).
    fn all_rated(&self) -> bool {
        self.nodes
            .iter()
            .all(|(n, _, _)| self.seen.get(n).is_some_and(|(_, p)| p.is_some()))
    }

    fn rows(&mut self, run: &str) -> Vec<Row> {
        let mut out = Vec::new();
        for (node, inputs, _) in &self.nodes {
            if let Some((cur, prev)) = self.seen.get_mut(node) {
                if let Some(r) = row(run, node, inputs, cur, prev.as_deref()) {
                    out.push(r);
                }
                // the next rates start from this status
                *prev = Some(cur.clone());
            }
        }
        out
    }
}

/// `lagnet top`.
pub fn top(
    run: Option<&str>,
    interval: f64,
    count: Option<u64>,
    plain: bool,
) -> Result<u8, String> {
    if !(interval.is_finite() && interval >= 0.2) {
        return Err(format!(
            "--interval {interval}: at least 0.2 s (nodes publish their status every {} s)",
            lagnet_runtime::STATUS_NS as f64 / 1e9
        ));
    }
    lagnet_runtime::install_signal_handlers();
    let tty = std::io::stdout().is_terminal() && !plain;
    let mut watched: BTreeMap<String, Watched> = BTreeMap::new();
    let mut shown = 0u64;
    let mut ever = false;
    while !lagnet_runtime::stop_requested() {
        // runs come and go: look again at every refresh
        let runs: Vec<_> = running()
            .into_iter()
            .filter(|(r, _)| run.is_none_or(|want| want == r))
            .collect();
        watched.retain(|r, _| runs.iter().any(|(x, _)| x == r));
        for (r, g) in &runs {
            if watched.contains_key(r) {
                continue;
            }
            let Some(g) = g else { continue };
            let Ok(bus) =
                Bus::open_sized(r, &format!("top{}", std::process::id()), Limits::minimal())
            else {
                continue;
            };
            let nodes = g
                .nodes
                .iter()
                .map(|n| {
                    let inputs = n.input_keys().into_iter().map(|(name, _)| name).collect();
                    (n.name.clone(), inputs, None)
                })
                .collect();
            watched.insert(
                r.clone(),
                Watched {
                    bus,
                    nodes,
                    seen: BTreeMap::new(),
                },
            );
        }
        if watched.is_empty() {
            if let Some(r) = run {
                if ever {
                    println!("run {r} has ended");
                    return Ok(0);
                }
                return Err(format!("no running run {r} (see `lagnet topics`)"));
            }
            println!("no running lagnet graph");
            return Ok(0);
        }
        ever = true;
        // statuses over one interval; the first time, until every node
        // sent two (rates need a difference), a little over two status
        // periods at most
        let start = Instant::now();
        let until = start + Duration::from_secs_f64(interval);
        let patience = start + Duration::from_nanos(2 * lagnet_runtime::STATUS_NS + 200_000_000);
        while !lagnet_runtime::stop_requested() {
            for w in watched.values_mut() {
                w.poll();
            }
            let now = Instant::now();
            let rated = shown > 0 || watched.values().all(Watched::all_rated);
            if now >= until && (rated || now >= patience) {
                break;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let mut rows = Vec::new();
        for (r, w) in &mut watched {
            rows.extend(w.rows(r));
        }
        let lines = table(&rows);
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs_f64())
            .unwrap_or(0.0);
        let head = format!(
            "lagnet top: {} run(s), {} node(s) reporting, every {interval} s (unix time {now:.1})",
            watched.len(),
            rows.len()
        );
        if tty {
            // home, clear, redraw
            print!("\x1b[H\x1b[2J{head}\n{}\n", lines.join("\n"));
        } else {
            println!("# {head}\n{}\n", lines.join("\n"));
        }
        use std::io::Write;
        let _ = std::io::stdout().flush();
        shown += 1;
        if count.is_some_and(|c| shown >= c) {
            break;
        }
    }
    Ok(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn status(wall: f64, ticks: f64, cpu: f64, sent: f64) -> Vec<f64> {
        let mut v = vec![0.0; STATUS_FIELDS.len()];
        v[at("pid")] = 1.0;
        v[at("wall_s")] = wall;
        v[at("t")] = wall * 10.0;
        v[at("ticks")] = ticks;
        v[at("overruns")] = 3.0;
        v[at("period_s")] = 0.005;
        v[at("cpu_s")] = cpu;
        v[at("sent")] = sent;
        v[at("inputs")] = 2.0;
        v[at("inputs_stale")] = 1.0;
        v[at("oldest_input_age_s")] = 0.25;
        v[at("oldest_input")] = 1.0;
        v
    }

    #[test]
    fn rates_are_differences_over_the_node_wall_clock() {
        let prev = status(1.0, 2000.0, 0.10, 4000.0);
        let cur = status(1.5, 3000.0, 0.15, 6000.0);
        let ins = vec!["command".to_string(), "reference".to_string()];
        let r = row("r1", "plant", &ins, &cur, Some(&prev)).unwrap();
        assert!((r.loop_hz.unwrap() - 2000.0).abs() < 1e-9);
        assert!((r.out_per_s.unwrap() - 4000.0).abs() < 1e-9);
        assert!((r.cpu_pct.unwrap() - 10.0).abs() < 1e-9);
        assert_eq!(r.missed, 3);
        assert_eq!((r.stale, r.inputs), (1, 2));
        assert_eq!(r.oldest, Some((0.25, "reference".to_string())));
        // an input that never received anything is named as such
        let mut never = cur.clone();
        never[at("oldest_input_age_s")] = -1.0;
        let r = row("r1", "plant", &ins, &never, Some(&prev)).unwrap();
        assert_eq!(r.oldest, Some((-1.0, "reference".to_string())));
        assert!(table(&[r])[1].contains("never reference"));
        // one status only: no rates yet
        let r = row("r1", "plant", &ins, &cur, None).unwrap();
        assert_eq!((r.loop_hz, r.cpu_pct), (None, None));
        // an event-driven node has no loop rate, only messages out
        let mut ev = cur.clone();
        ev[at("period_s")] = 0.0;
        let r = row("r1", "net", &ins, &ev, Some(&prev)).unwrap();
        assert_eq!(r.loop_hz, None);
        assert!(r.out_per_s.is_some());
        // a status of another layout is not shown
        assert!(row("r1", "x", &ins, &cur[..5], None).is_none());
    }

    #[test]
    fn the_table_aligns_its_columns() {
        let ins = vec!["a".to_string(), "b".to_string()];
        let rows = vec![
            row(
                "r1",
                "plant",
                &ins,
                &status(1.5, 3000.0, 0.15, 6000.0),
                Some(&status(1.0, 2000.0, 0.1, 4000.0)),
            )
            .unwrap(),
            row(
                "r1",
                "controller-long-name",
                &ins,
                &status(1.5, 3.0, 0.15, 6.0),
                None,
            )
            .unwrap(),
        ];
        let t = table(&rows);
        assert_eq!(t.len(), 3);
        assert!(t[0].starts_with("RUN"));
        assert!(t[1].contains("plant") && t[2].contains("controller-long-name"));
        assert!(t[1].contains("0.250s b"));
        // columns line up: MISSED ends where each row's missed count ends
        let end = t[0].find("MISSED").unwrap() + "MISSED".len();
        for l in &t[1..] {
            assert_eq!(&l[end - 1..end], "3", "{l}");
        }
        // every line has as many fields as the header
        for l in &t[1..] {
            assert_eq!(l.split_whitespace().count(), HEADER.len() + 1, "{l}"); // "OLDEST INPUT" is two words
        }
    }
}
