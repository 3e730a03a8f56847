//! CSV recording of every message a node publishes: one file per output
//! port, `t,seq,stamp,due,<body columns>`, time in simulation seconds.

use lagnet::metrics::{push_f64, BASE_COLUMNS};
use lagnet::msg::Envelope;
use lagnet::net::PacketRecord;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

static APPEND: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// This process is a node restarted after a crash: its CSVs and packet
/// logs continue the files its first process wrote (no second header)
/// instead of starting them over.
pub fn append_to_existing_files() {
    APPEND.store(true, std::sync::atomic::Ordering::SeqCst);
}

/// Open `path` for a recorder: created (header wanted) or, in a restarted
/// process with a non-empty file there, appended to (no header).
fn open_log(path: &Path) -> std::io::Result<(File, bool)> {
    let append = APPEND.load(std::sync::atomic::Ordering::SeqCst)
        && std::fs::metadata(path).is_ok_and(|m| m.len() > 0);
    if append {
        Ok((std::fs::OpenOptions::new().append(true).open(path)?, false))
    } else {
        Ok((File::create(path)?, true))
    }
}

pub struct CsvRecorder {
    path: PathBuf,
    out: Option<BufWriter<File>>,
    columns: usize,
    pub rows: u64,
    pub skipped: u64,
    line: String,
    num: zmij::Buffer,
}

impl CsvRecorder {
    /// `<dir>/<node>.<port>.csv`, created on the first row.
    pub fn new(dir: &Path, node: &str, port: &str) -> Self {
        Self {
            path: dir.join(format!("{node}.{port}.csv")),
            out: None,
            columns: 0,
            rows: 0,
            skipped: 0,
            line: String::new(),
            num: zmij::Buffer::new(),
        }
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn record(&mut self, t: f64, env: &Envelope) -> std::io::Result<()> {
        use std::fmt::Write as _;
        if self.out.is_none() {
            let (f, header) = open_log(&self.path)?;
            let mut w = BufWriter::with_capacity(1 << 16, f);
            let cols = env.body.columns();
            self.columns = cols.len();
            if header {
                writeln!(w, "{},{}", BASE_COLUMNS.join(","), cols.join(","))?;
            }
            self.out = Some(w);
        }
        let fields = env.body.fields();
        let n: usize = fields.iter().map(|(_, v)| v.len()).sum();
        if n != self.columns {
            // A body of another shape on the same port: keep the file
            // rectangular, and say so (the first time here, the count in
            // the node's report, the verdict from there).
            if self.skipped == 0 {
                tracing::warn!(
                    "{}: a {} of {n} numbers after rows of {}: not written (the CSV keeps its columns)",
                    self.path.display(),
                    env.body.kind(),
                    self.columns
                );
            }
            self.skipped += 1;
            return Ok(());
        }
        self.line.clear();
        push_f64(&mut self.line, &mut self.num, t);
        let _ = write!(self.line, ",{},", env.seq);
        push_f64(&mut self.line, &mut self.num, env.stamp);
        self.line.push(',');
        push_f64(&mut self.line, &mut self.num, env.due);
        for (_, v) in fields {
            for x in v {
                self.line.push(',');
                push_f64(&mut self.line, &mut self.num, *x);
            }
        }
        self.line.push('\n');
        self.out
            .as_mut()
            .expect("opened above")
            .write_all(self.line.as_bytes())?;
        self.rows += 1;
        Ok(())
    }

    pub fn flush(&mut self) -> std::io::Result<()> {
        if let Some(w) = self.out.as_mut() {
            w.flush()?;
        }
        Ok(())
    }
}

/// Ground-truth packet logs of a channel: `<node>.<route>.packets.csv`,
/// one per route, created on the first record.
pub struct PacketLog {
    dir: PathBuf,
    node: String,
    files: Vec<Option<BufWriter<File>>>,
    line: String,
    num: zmij::Buffer,
}

impl PacketLog {
    pub fn new(dir: &Path, node: &str) -> Self {
        Self {
            dir: dir.to_path_buf(),
            node: node.to_string(),
            files: Vec::new(),
            line: String::new(),
            num: zmij::Buffer::new(),
        }
    }

    pub fn write(&mut self, recs: &[PacketRecord]) -> std::io::Result<()> {
        for r in recs {
            if self.files.len() <= r.route {
                self.files.resize_with(r.route + 1, || None);
            }
            if self.files[r.route].is_none() {
                let p = self
                    .dir
                    .join(format!("{}.route{}.packets.csv", self.node, r.route));
                let (f, header) = open_log(&p)?;
                let mut w = BufWriter::with_capacity(1 << 16, f);
                if header {
                    writeln!(w, "{}", PacketRecord::CSV_HEADER)?;
                }
                self.files[r.route] = Some(w);
            }
            self.line.clear();
            r.push_csv_row(&mut self.line, &mut self.num);
            self.line.push('\n');
            let w = self.files[r.route].as_mut().expect("created above");
            w.write_all(self.line.as_bytes())?;
        }
        Ok(())
    }

    pub fn flush(&mut self) -> std::io::Result<()> {
        for w in self.files.iter_mut().flatten() {
            w.flush()?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use lagnet::msg::Body;

    #[test]
    fn a_body_of_another_shape_is_counted_not_written() {
        let dir = std::env::temp_dir().join(format!("lagnet-csvrec-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut r = CsvRecorder::new(&dir, "n", "p");
        let e =
            |seq, n: usize| Envelope::new(seq, "n", seq as f64, Body::Torque { tau: vec![1.0; n] });
        r.record(0.0, &e(0, 2)).unwrap();
        r.record(1.0, &e(1, 3)).unwrap();
        r.record(2.0, &e(2, 2)).unwrap();
        r.flush().unwrap();
        assert_eq!((r.rows, r.skipped), (2, 1));
        let text = std::fs::read_to_string(r.path()).unwrap();
        assert_eq!(text.lines().count(), 3, "header and two rows: {text}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
