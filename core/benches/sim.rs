//! Simulation speed of every graph in launch/graphs/: simulated seconds per
//! wall second and wall nanoseconds per published message, in the
//! deterministic simulator with the typed in-memory series `lagnet sim`
//! keeps, against the same run with a sink that keeps nothing (the cost of
//! the node logics alone), measured in the same process. Medians and the
//! spread of 7 repetitions; the machine is shared, so read the ratios.
//!
//!   cargo bench -p lagnet --bench sim
//!   cargo bench -p lagnet --bench sim -- mrrc_manipulator    (one graph)

use lagnet::graph::Graph;
use lagnet::msg::Envelope;
use lagnet::sim::{KeepSeries, SimSink, Simulator};
use std::path::Path;
use std::time::Instant;

/// mimalloc (as the `lagnet` binary uses), counting allocations, so the
/// table can say what a message costs in heap traffic.
struct Counting;
static ALLOCS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
unsafe impl std::alloc::GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: std::alloc::Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        unsafe { mimalloc::MiMalloc.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: std::alloc::Layout) {
        unsafe { mimalloc::MiMalloc.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: std::alloc::Layout, n: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        unsafe { mimalloc::MiMalloc.realloc(p, l, n) }
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

fn allocs() -> u64 {
    ALLOCS.load(std::sync::atomic::Ordering::Relaxed)
}

struct Discard;
impl SimSink for Discard {
    fn published(&mut self, _: &str, _: &str, _: &str, _: f64, _: &Envelope) {}
    fn refused(&mut self, _: &str, _: &str, _: &str) {}
}

fn once(g: &Graph, keep: bool) -> (f64, u64, u64) {
    let mut s = Simulator::new(g).expect("graph builds");
    let a0 = allocs();
    let t0 = Instant::now();
    if keep {
        // what `lagnet sim` keeps in memory (the series at due time)
        let mut k = KeepSeries::default();
        for (node, port, rows) in s.expected_rows(g.duration) {
            k.series.expect(&node, &port, rows);
        }
        s.run(g.duration, &mut k);
        s.finish(&mut k);
        std::hint::black_box(&k.series);
    } else {
        s.run(g.duration, &mut Discard);
        s.finish(&mut Discard);
    }
    (t0.elapsed().as_secs_f64(), s.messages, allocs() - a0)
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    // as `lagnet sim` does (its first step): freed memory stays in the process
    lagnet_graph::allocator::keep_freed_memory();
    let filter: Option<String> = std::env::args().skip(1).find(|a| !a.starts_with('-'));
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../launch/graphs");
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .expect("launch/graphs")
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        // a graph with an external node drives a program of its own (the
        // launcher knows that kind, this bench only lagnet's)
        .filter(|p| !std::fs::read_to_string(p).is_ok_and(|t| t.contains("kind = \"external\"")))
        .collect();
    files.sort();
    println!(
        "{:<22} {:>8} {:>9} {:>12} {:>12} {:>10} {:>10} {:>7} {:>16}",
        "graph",
        "sim s",
        "messages",
        "x real (p50)",
        "x real (min-max)",
        "ns/msg",
        "ns/msg bare",
        "ratio",
        "allocs/msg bare"
    );
    for p in files {
        let name = p.file_stem().unwrap().to_string_lossy().to_string();
        if filter.as_ref().is_some_and(|f| !name.contains(f.as_str())) {
            continue;
        }
        let src = std::fs::read_to_string(&p).unwrap();
        let base = p.parent().unwrap().to_path_buf();
        let read = move |f: &str| std::fs::read_to_string(base.join(f)).map_err(|e| e.to_string());
        let g = match Graph::from_toml_with_files(
            &lagnet::kinds::builtin(),
            &p.to_string_lossy(),
            &src,
            &[],
            &read,
        ) {
            Ok(g) => g,
            Err(e) => {
                println!("{name}: {e}");
                continue;
            }
        };
        let reps = 7;
        let (mut keep, mut bare) = (Vec::new(), Vec::new());
        let (mut msgs, mut heap) = (0, 0);
        for _ in 0..reps {
            let (w, m, _) = once(&g, true);
            keep.push(w);
            msgs = m;
            let (w, _, a) = once(&g, false);
            bare.push(w);
            heap = a;
        }
        let (lo, hi) = (
            g.duration / keep.iter().cloned().fold(f64::MIN, f64::max),
            g.duration / keep.iter().cloned().fold(f64::MAX, f64::min),
        );
        let (k, b) = (median(&mut keep), median(&mut bare));
        println!(
            "{:<22} {:>8.0} {:>9} {:>12.0} {:>7.0}-{:<6.0} {:>10.0} {:>10.0} {:>7.2} {:>16.1}",
            name,
            g.duration,
            msgs,
            g.duration / k,
            lo,
            hi,
            k * 1e9 / msgs as f64,
            b * 1e9 / msgs as f64,
            k / b,
            heap as f64 / msgs.max(1) as f64
        );
    }
}
