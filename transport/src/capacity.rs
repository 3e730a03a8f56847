//! Can this host hold a graph's run? Checked by the launcher before any
//! process starts, from the graph's size and the iceoryx2 limits it gets
//! ([`Limits`]): shared memory for every key's data segment, file
//! descriptors per process, and processes.

use crate::{Limits, SUBSCRIBER_BUFFER};
use lagnet_graph::msg::MAX_MESSAGE_BYTES;

/// Bytes of one publisher's iceoryx2 data segment: one slot per sample
/// each subscriber may hold, each slot a message plus its header. Measured
/// on iceoryx2 0.10: 10 668 806 B for 5 subscribers and 17 065 022 B for 8
/// (512 slots of 4 KiB each); this formula gives both within 0.1 %.
pub fn segment_bytes(l: Limits) -> u64 {
    const SLOT_OVERHEAD: u64 = 68;
    const BASE: u64 = 8_500;
    BASE + (l.subscribers * SUBSCRIBER_BUFFER) as u64 * (MAX_MESSAGE_BYTES as u64 + SLOT_OVERHEAD)
}

/// File descriptors a process with `ports` publishers and subscribers
/// opens (measured: a channel with 256 ports held 990, a controller with
/// 130 held 345), plus what every process has.
pub fn fds_for(ports: usize) -> u64 {
    4 * ports as u64 + 64
}

/// What a run asks of the host.
#[derive(Debug, Clone)]
pub struct Demand {
    /// Keys published (one data segment each).
    pub topics: usize,
    pub limits: Limits,
    /// Processes, each with its number of ports.
    pub processes: Vec<(String, usize)>,
}

fn rlimit(res: libc::__rlimit_resource_t) -> Option<(u64, u64)> {
    let mut r = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit writes into the struct we own.
    (unsafe { libc::getrlimit(res, &mut r) } == 0).then_some((r.rlim_cur, r.rlim_max))
}

/// Free bytes of the file system holding `path`.
fn free_bytes(path: &str) -> Option<u64> {
    let c = std::ffi::CString::new(path).ok()?;
    let mut s: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: statvfs fills the struct we own from a NUL-terminated path.
    (unsafe { libc::statvfs(c.as_ptr(), &mut s) } == 0).then(|| s.f_bavail * s.f_frsize)
}

/// Raise this process's soft limit on open files to its hard limit (a
/// node with many ports needs more than the common default of 1024).
pub fn raise_fd_limit() {
    if let Some((cur, max)) = rlimit(libc::RLIMIT_NOFILE) {
        if cur < max {
            let r = libc::rlimit {
                rlim_cur: max,
                rlim_max: max,
            };
            // SAFETY: setrlimit reads the struct; failure leaves the limit as it was.
            unsafe { libc::setrlimit(libc::RLIMIT_NOFILE, &r) };
        }
    }
}

const GIB: f64 = (1u64 << 30) as f64;

/// Refuse, with what and how much, a run this host cannot hold.
pub fn check(d: &Demand) -> Result<(), String> {
    let seg = segment_bytes(d.limits);
    let shm = seg * d.topics as u64;
    if let Some(free) = free_bytes("/dev/shm") {
        if shm > free {
            return Err(format!(
                "the graph needs up to {:.1} GiB of shared memory: {} topics x {:.1} MiB per topic \
                 (iceoryx2 data segment: {} subscribers x {SUBSCRIBER_BUFFER} samples x {} KiB, \
                 subscribers = readers of the busiest key + {}); /dev/shm has {:.1} GiB free. \
                 Run fewer agents per host, or fewer readers per key",
                shm as f64 / GIB,
                d.topics,
                seg as f64 / (1u64 << 20) as f64,
                d.limits.subscribers,
                MAX_MESSAGE_BYTES / 1024,
                Limits::EXTRA_READERS,
                free as f64 / GIB
            ));
        }
    }
    if let Some((_, hard)) = rlimit(libc::RLIMIT_NOFILE) {
        if let Some((name, ports)) = d.processes.iter().max_by_key(|p| p.1) {
            let need = fds_for(*ports);
            if need > hard {
                return Err(format!(
                    "process {name} has {ports} ports and needs about {need} file descriptors; \
                     the hard limit of open files is {hard} (ulimit -Hn). Split it (a channel's \
                     routes over several channel nodes) or raise the limit"
                ));
            }
        }
    }
    if let Some((soft, _)) = rlimit(libc::RLIMIT_NPROC) {
        let running = std::fs::read_dir("/proc")
            .map(|r| {
                r.filter(|e| {
                    e.as_ref().is_ok_and(|e| {
                        e.file_name()
                            .to_string_lossy()
                            .bytes()
                            .all(|b| b.is_ascii_digit())
                    })
                })
                .count() as u64
            })
            .unwrap_or(0);
        let want = d.processes.len() as u64;
        if soft != libc::RLIM_INFINITY && running + want > soft {
            return Err(format!(
                "the graph runs {want} processes; with the {running} running, that exceeds the \
                 limit of {soft} processes (ulimit -u). Compose nodes into fewer processes \
                 (`process = \"...\"` on nodes)"
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segment_formula_matches_the_measured_segments() {
        for (subs, measured) in [(5usize, 10_668_806f64), (8, 17_065_022f64)] {
            let l = Limits {
                subscribers: subs,
                publishers: 2,
                nodes: subs + 2,
            };
            let e = segment_bytes(l) as f64;
            assert!(
                (e - measured).abs() / measured < 1e-3,
                "{subs}: {e} vs {measured}"
            );
        }
    }

    #[test]
    fn a_graph_beyond_shared_memory_is_refused_with_the_sizes() {
        let d = Demand {
            topics: 10_000_000,
            limits: Limits::for_fan_out(2),
            processes: vec![("a".into(), 2)],
        };
        let e = check(&d).unwrap_err();
        assert!(
            e.contains("GiB of shared memory") && e.contains("10000000 topics"),
            "{e}"
        );
        let ok = Demand {
            topics: 4,
            limits: Limits::for_fan_out(2),
            processes: vec![("a".into(), 2)],
        };
        assert!(check(&ok).is_ok());
    }

    #[test]
    fn a_process_beyond_the_fd_limit_is_refused() {
        let hard = rlimit(libc::RLIMIT_NOFILE).unwrap().1;
        if hard == libc::RLIM_INFINITY || hard > 1 << 40 {
            return; // nothing to exceed on this host
        }
        let d = Demand {
            topics: 1,
            limits: Limits::for_fan_out(1),
            processes: vec![("net".into(), hard as usize)],
        };
        let e = check(&d).unwrap_err();
        assert!(
            e.contains("process net") && e.contains("file descriptors"),
            "{e}"
        );
    }
}
