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

/// A Linux timerfd armed at absolute CLOCK_MONOTONIC times.
#[derive(Debug)]
pub struct DeadlineTimer {
    fd: FileDescriptor,
}

impl DeadlineTimer {
    pub fn new() -> std::io::Result<Self> {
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
        let fd = FileDescriptor::new(raw)
            .ok_or_else(|| std::io::Error::other("timerfd is not a valid descriptor"))?;
        // Timer slack of 1 ns: the kernel may otherwise defer the wake-up by 50 us.
        // SAFETY: prctl with integer arguments.
        unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1, 0, 0, 0) };
        Ok(Self { fd })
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
    pub fn arm_at(&self, deadline_ns: u64) {
        let deadline_ns = deadline_ns.saturating_sub(clock_offset_ns()).max(1);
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

    /// Consume an expiration, if any (non-blocking).
    pub fn acknowledge(&self) {
        let mut buf = [0u8; 8];
        // SAFETY: reading 8 bytes into a local buffer from our own fd.
        unsafe { libc::read(self.raw(), buf.as_mut_ptr().cast(), 8) };
    }
}

impl FileDescriptorBased for DeadlineTimer {
    fn file_descriptor(&self) -> &FileDescriptor {
        &self.fd
    }
}

impl SynchronousMultiplexing for DeadlineTimer {}
