//! An absolute-deadline timer that a WaitSet can wait on.

use iceoryx2_bb_posix::file_descriptor::{FileDescriptor, FileDescriptorBased};
use iceoryx2_bb_posix::file_descriptor_set::SynchronousMultiplexing;

/// The variable that shifts this process's clock (ns, added to
/// CLOCK_MONOTONIC by [`monotonic_ns`] and taken off again when a timer is
/// armed). What another machine's clock looks like: the tests give a
/// host's agent an offset of seconds, and a run across hosts must then
/// still start every process at one instant (the agent translates the
/// launcher's epoch with the offset it measured). Unset: 0.
pub const CLOCK_OFFSET_ENV: &str = "LAGNET_CLOCK_OFFSET_NS";

/// This process's clock offset ([`CLOCK_OFFSET_ENV`]), read once.
pub fn clock_offset_ns() -> u64 {
    static OFFSET: std::sync::OnceLock<u64> = std::sync::OnceLock::new();
    *OFFSET.get_or_init(|| {
        std::env::var(CLOCK_OFFSET_ENV)
            .ok()
            .and_then(|v| v.trim().parse::<u64>().ok())
            .unwrap_or(0)
    })
}

/// CLOCK_MONOTONIC now, in nanoseconds (plus [`clock_offset_ns`]). The
/// same clock in every process of the machine, which is what lets all
/// nodes of a host share one epoch.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: valid pointer to a timespec; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64 + clock_offset_ns()
}

/// A non-blocking CLOCK_MONOTONIC timerfd, not armed.
fn timerfd() -> std::io::Result<FileDescriptor> {
    // SAFETY: plain syscall; the result is checked.
    let raw = unsafe {
        libc::timerfd_create(
            libc::CLOCK_MONOTONIC,
            libc::TFD_NONBLOCK | libc::TFD_CLOEXEC,
        )
    };
    if raw < 0 {
        return Err(std::io::Error::last_os_error());
    }
    FileDescriptor::new(raw)
        .ok_or_else(|| std::io::Error::other("timerfd is not a valid descriptor"))
}

/// Read a timerfd's count of expirations (non-blocking): true if it had
/// fired since the last read.
fn read_expirations(fd: &FileDescriptor) -> bool {
    let mut buf = [0u8; 8];
    // SAFETY: reading 8 bytes into a local buffer from a timerfd we own.
    unsafe { libc::read(fd.native_handle(), buf.as_mut_ptr().cast(), 8) == 8 }
}

/// A Linux timerfd armed at absolute CLOCK_MONOTONIC times.
///
/// It remembers the deadline it was last armed for until that fires: a
/// node woken by arrivals before its tick arms the same deadline again on
/// every wake-up, and that costs no syscall (a `timerfd_settime` is
/// ~0.27 us on this VM, one per arrival).
#[derive(Debug)]
pub struct DeadlineTimer {
    fd: FileDescriptor,
    /// The kernel deadline (ns, after the clock offset) the timer is armed
    /// for and has not been seen firing; 0: none.
    armed: std::sync::atomic::AtomicU64,
}

impl DeadlineTimer {
    pub fn new() -> std::io::Result<Self> {
        let fd = timerfd()?;
        // Timer slack of 1 ns: the kernel may otherwise defer the wake-up by 50 us.
        // SAFETY: prctl with integer arguments.
        unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1, 0, 0, 0) };
        Ok(Self {
            fd,
            armed: std::sync::atomic::AtomicU64::new(0),
        })
    }

    /// The timerfd, for a backend's own poll.
    pub fn raw_fd(&self) -> i32 {
        self.raw()
    }

    fn raw(&self) -> i32 {
        // SAFETY: the descriptor lives as long as self; it is never closed by hand.
        unsafe { self.fd.native_handle() }
    }

    /// Fire once at `deadline_ns` ([`monotonic_ns`]); a past deadline fires at once.
    /// The deadline it is already armed for (and has not fired, as far
    /// as [`DeadlineTimer::acknowledge`] knows) costs nothing: if it has
    /// fired meanwhile, the descriptor is still readable and the wait
    /// returns at once, as a fresh arming would make it.
    pub fn arm_at(&self, deadline_ns: u64) {
        use std::sync::atomic::Ordering::Relaxed;
        let deadline_ns = deadline_ns.saturating_sub(clock_offset_ns()).max(1);
        if self.armed.swap(deadline_ns, Relaxed) == deadline_ns {
            return;
        }
        let spec = libc::itimerspec {
            it_interval: libc::timespec {
                tv_sec: 0,
                tv_nsec: 0,
            },
            it_value: libc::timespec {
                tv_sec: (deadline_ns / 1_000_000_000) as i64,
                tv_nsec: (deadline_ns % 1_000_000_000) as i64,
            },
        };
        // SAFETY: valid fd and pointers.
        unsafe {
            libc::timerfd_settime(
                self.raw(),
                libc::TFD_TIMER_ABSTIME,
                &spec,
                std::ptr::null_mut(),
            )
        };
    }

    /// Consume an expiration, if any (non-blocking). True if the timer had fired.
    pub fn acknowledge(&self) -> bool {
        let fired = read_expirations(&self.fd);
        if fired {
            // one-shot: it is armed for nothing now
            self.armed.store(0, std::sync::atomic::Ordering::Relaxed);
        }
        fired
    }
}

/// A Linux timerfd that fires once, `after` ns from its last arming: a
/// watchdog that a reactor pushes forward each time it does some work
/// anyway (the listener sweep of `iox::SWEEP_NS`), so that it fires only
/// when nothing else woke the reactor for that long. Pushed forward at
/// each sweep (a syscall per sweep), not at each wait, and never firing
/// while the reactor is busy. The two ways it replaces, measured with the
/// round-trip bench on this VM, both processes on one CPU: a 1 ms timeout
/// on every wait (programmed at every wait) cost 11-13 us of a 15 us
/// round trip at p50; a timer firing every 1-4 ms put its interrupts in
/// the round trips' tail (p99 27 -> 44-53 us).
#[derive(Debug)]
pub struct WatchdogTimer {
    fd: FileDescriptor,
    after_ns: u64,
}

impl WatchdogTimer {
    /// A watchdog of `after_ns`, armed now.
    pub fn new(after_ns: u64) -> std::io::Result<Self> {
        let t = Self {
            fd: timerfd()?,
            after_ns,
        };
        t.push()?;
        Ok(t)
    }

    /// Fire `after` ns from now (and not before).
    pub fn push(&self) -> std::io::Result<()> {
        let zero = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        let spec = libc::itimerspec {
            it_interval: zero,
            it_value: libc::timespec {
                tv_sec: (self.after_ns / 1_000_000_000) as i64,
                tv_nsec: (self.after_ns % 1_000_000_000) as i64,
            },
        };
        // SAFETY: valid fd and pointers.
        let r = unsafe {
            libc::timerfd_settime(self.fd.native_handle(), 0, &spec, std::ptr::null_mut())
        };
        if r < 0 {
            return Err(std::io::Error::last_os_error());
        }
        Ok(())
    }

    /// Consume an expiration, if any (non-blocking). True if it had fired.
    pub fn acknowledge(&self) -> bool {
        read_expirations(&self.fd)
    }
}

impl FileDescriptorBased for WatchdogTimer {
    fn file_descriptor(&self) -> &FileDescriptor {
        &self.fd
    }
}

impl SynchronousMultiplexing for WatchdogTimer {}

impl FileDescriptorBased for DeadlineTimer {
    fn file_descriptor(&self) -> &FileDescriptor {
        &self.fd
    }
}

impl SynchronousMultiplexing for DeadlineTimer {}

#[cfg(test)]
mod tests {
    use super::*;

    fn readable(t: &impl FileDescriptorBased, wait_ms: i32) -> bool {
        let mut p = libc::pollfd {
            // SAFETY: the descriptor outlives the poll.
            fd: unsafe { t.file_descriptor().native_handle() },
            events: libc::POLLIN,
            revents: 0,
        };
        // SAFETY: one pollfd on the stack.
        unsafe { libc::poll(&mut p, 1, wait_ms) == 1 }
    }

    #[test]
    fn arming_the_same_deadline_again_keeps_it_and_a_fired_one_can_be_armed_anew() {
        let t = DeadlineTimer::new().unwrap();
        let d = monotonic_ns() + 20_000_000;
        t.arm_at(d);
        t.arm_at(d); // skipped: still armed for d
        assert!(!readable(&t, 0), "not before its deadline");
        assert!(readable(&t, 200), "fires at its deadline");
        // fired but not yet read: arming the same deadline leaves it readable
        t.arm_at(d);
        assert!(readable(&t, 0));
        assert!(t.acknowledge(), "one expiration to read");
        assert!(!t.acknowledge(), "and only one");
        // read: the same deadline (now past) arms it again, so it fires at once
        t.arm_at(d);
        assert!(readable(&t, 200), "a past deadline armed anew fires");
        assert!(t.acknowledge());
        // another deadline replaces the armed one
        let far = monotonic_ns() + 10_000_000_000;
        t.arm_at(far);
        t.arm_at(monotonic_ns() + 5_000_000);
        assert!(readable(&t, 200), "the later arming wins");
        assert!(t.acknowledge());
        t.arm_at(far);
        assert!(!readable(&t, 20));
    }

    #[test]
    fn a_watchdog_pushed_forward_in_time_never_fires_and_fires_once_left_alone() {
        // (100 ms: a machine stalled for 90 ms between two pushes would
        // fire it; CI has seen stalls of tens of ms)
        let w = WatchdogTimer::new(100_000_000).unwrap();
        // pushed forward every 10 ms for 150 ms, longer than its period:
        // no expiry
        for _ in 0..15 {
            assert!(!readable(&w, 10), "fired though pushed forward");
            w.push().unwrap();
        }
        assert!(!w.acknowledge());
        // left alone, it fires once, 100 ms after the last push
        assert!(!readable(&w, 20));
        assert!(readable(&w, 1000), "fires when not pushed");
        assert!(w.acknowledge(), "one expiration to read");
        assert!(!readable(&w, 150), "and no more until pushed again");
        w.push().unwrap();
        assert!(readable(&w, 1000));
    }
}
