//! Where a process of a run sits in the machine's scheduler.
//!
//! - The taps (recorder, live view, bridges' readers) run *below* the node
//!   loops: `SCHED_BATCH` at nice 10, which any process may ask for itself.
//!   They may fall behind and catch up (their queues hold 512 samples per
//!   key); the loops may not miss their deadlines for them.
//! - The loops may ask for more (`[realtime]` in the graph, `lagnet run
//!   --rt`): a real-time policy (`SCHED_FIFO`/`SCHED_RR`) at a priority,
//!   locked memory, a set of CPUs, and a spin for the last microseconds
//!   before each deadline. Whatever the process may not have (no root, no
//!   CAP_SYS_NICE, RLIMIT_RTPRIO too low) is refused by the kernel: the
//!   node logs one line saying so and runs as it would have without.
//!
//! The options are graph data (`lagnet_graph::graph::realtime`: the
//! graph's `[realtime]`, a node's own `realtime`, `lagnet run --rt` on
//! top); every node process reads them from the resolved graph.

pub use lagnet_graph::graph::realtime::{Realtime, RtPolicy};

/// What [`apply`] gives for `rt`, kept so the caller can report it.
pub type Applied = Vec<String>;

/// Apply `rt` to the calling thread (and, for locked memory, the
/// process). Returns one line per option asked: what was done, or why the
/// kernel said no (the run then goes on without it).
pub fn apply(rt: &Realtime) -> Applied {
    let mut said = Vec::new();
    if rt.policy != RtPolicy::Other {
        let (p, name) = match rt.policy {
            RtPolicy::Fifo => (libc::SCHED_FIFO, "SCHED_FIFO"),
            _ => (libc::SCHED_RR, "SCHED_RR"),
        };
        let param = libc::sched_param {
            sched_priority: rt.priority,
        };
        // SAFETY: plain syscall on this thread with a valid parameter.
        let r = unsafe { libc::sched_setscheduler(0, p, &param) };
        said.push(if r == 0 {
                format!("realtime: {name} priority {}", rt.priority)
            } else {
                format!(
                    "realtime: {name} priority {} refused ({}): running on the default scheduler (needs root, CAP_SYS_NICE or RLIMIT_RTPRIO >= {})",
                    rt.priority,
                    std::io::Error::last_os_error(),
                    rt.priority
                )
            });
    }
    if rt.lock_memory {
        // SAFETY: plain syscall with flag arguments.
        let r = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
        said.push(if r == 0 {
                "realtime: memory locked".to_string()
            } else {
                format!(
                    "realtime: mlockall refused ({}): memory not locked (needs CAP_IPC_LOCK or a large RLIMIT_MEMLOCK)",
                    std::io::Error::last_os_error()
                )
            });
    }
    if !rt.cpus.is_empty() {
        // SAFETY: a zeroed cpu_set_t is empty; CPU_SET stays in bounds
        // for ids below CPU_SETSIZE, which are the only ones set.
        let r = unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            for &c in rt.cpus.iter().filter(|c| **c < libc::CPU_SETSIZE as usize) {
                libc::CPU_SET(c, &mut set);
            }
            libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set)
        };
        said.push(if r == 0 {
            format!("realtime: on CPUs {:?}", rt.cpus)
        } else {
            format!(
                "realtime: CPUs {:?} refused ({}): any CPU",
                rt.cpus,
                std::io::Error::last_os_error()
            )
        });
    }
    if rt.spin_us > 0 {
        said.push(format!(
            "realtime: spinning the last {} us before each deadline",
            rt.spin_us
        ));
    }
    said
}

/// Put the calling process below the node loops (a tap): `SCHED_BATCH`
/// at nice 10. Lowering one's own priority needs no permission. Returns
/// what was done.
pub fn run_as_tap() -> String {
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: plain syscalls on this process with valid arguments.
    let batch = unsafe { libc::sched_setscheduler(0, libc::SCHED_BATCH, &param) } == 0;
    let nice = unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, 10) } == 0;
    format!(
        "tap: below the node loops (SCHED_BATCH {}, nice 10 {})",
        if batch { "set" } else { "refused" },
        if nice { "set" } else { "refused" }
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nothing_asked_is_nothing_done() {
        assert!(apply(&Realtime::default()).is_empty());
        // spinning is the loop's: applying it says so and changes nothing
        let rt = Realtime {
            spin_us: 20,
            ..Default::default()
        };
        assert_eq!(apply(&rt).len(), 1);
    }

    #[test]
    fn a_tap_lowers_itself_without_permission() {
        // in a thread of its own: the policy is per thread
        let said = std::thread::spawn(run_as_tap).join().unwrap();
        assert!(said.contains("SCHED_BATCH set"), "{said}");
    }
}
