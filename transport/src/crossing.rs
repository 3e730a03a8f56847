//! Keys that a node exchanges with another host itself, in the same
//! process as its iceoryx2 ports (a graph with `crossing = "direct"`).
//!
//! A [`Crossing`] is another transport's session attached to a [`crate::Bus`]
//! ([`crate::Transport::attach_crossing`]): a publisher of one of its keys
//! also hands every message to the crossing (a zenoh put from the node's
//! own thread: no bridge process, no shared-memory hop before the
//! network), and a subscriber of one of its keys reads from the crossing
//! instead of iceoryx2 (what the other host's writer put, queued by the
//! crossing's receiving thread). Those subscribers wake the node's reactor
//! through one [`WakeFd`] attached to the same WaitSet as its listeners
//! and its deadline timer, so the node sleeps in one place whatever its
//! inputs come over.

use crate::TransportError;
use iceoryx2::prelude::*;
use iceoryx2_bb_posix::file_descriptor::{FileDescriptor, FileDescriptorBased};

/// An eventfd that a thread of another transport signals and a reactor
/// waits on (with its WaitSet or a `poll`).
#[derive(Debug)]
pub struct WakeFd {
    fd: FileDescriptor,
}

impl WakeFd {
    pub fn new() -> Result<Self, TransportError> {
        // SAFETY: plain syscall, result checked.
        let raw = unsafe { libc::eventfd(0, libc::EFD_NONBLOCK | libc::EFD_CLOEXEC) };
        if raw < 0 {
            return Err(TransportError(format!(
                "eventfd: {}",
                std::io::Error::last_os_error()
            )));
        }
        let fd = FileDescriptor::new(raw)
            .ok_or_else(|| TransportError("eventfd is not a valid descriptor".into()))?;
        Ok(WakeFd { fd })
    }

    /// The descriptor, for a backend's own poll.
    pub fn raw_fd(&self) -> i32 {
        // SAFETY: the descriptor lives as long as self and is closed by
        // FileDescriptor's drop only.
        unsafe { self.fd.native_handle() }
    }

    /// Make the descriptor readable (any thread).
    pub fn signal(&self) {
        let one: u64 = 1;
        // SAFETY: writing 8 bytes from a local to our own fd.
        unsafe { libc::write(self.raw_fd(), (&one as *const u64).cast(), 8) };
    }

    /// Consume the signals so far (non-blocking).
    pub fn reset(&self) {
        let mut v: u64 = 0;
        // SAFETY: reading 8 bytes into a local from our own fd.
        unsafe { libc::read(self.raw_fd(), (&mut v as *mut u64).cast(), 8) };
    }
}

impl FileDescriptorBased for WakeFd {
    fn file_descriptor(&self) -> &FileDescriptor {
        &self.fd
    }
}

impl SynchronousMultiplexing for WakeFd {}

/// Another transport's session in a node's process, for the keys the node
/// exchanges with other hosts itself.
pub trait Crossing {
    /// What a publisher of `rel` also sends through, if `rel` is one of
    /// the keys this node puts on the other transport.
    fn mirror(&self, rel: &str) -> Result<Option<Box<dyn CrossingPub>>, TransportError>;
    /// The subscriber of `rel`, if the node reads it from the other
    /// transport (then it has no iceoryx2 subscriber for it); `wakes`: its
    /// arrivals ring [`Crossing::wake`].
    fn subscriber(
        &self,
        rel: &str,
        wakes: bool,
    ) -> Result<Option<Box<dyn CrossingSub>>, TransportError>;
    /// What the waking subscribers signal.
    fn wake(&self) -> &WakeFd;
    /// The keys this node reads from the other transport.
    fn reads(&self) -> Vec<String>;
    /// The keys this node also puts on the other transport.
    fn puts(&self) -> Vec<String>;
}

/// The other transport's publisher behind an iceoryx2 one.
pub trait CrossingPub {
    /// Send the encoded envelope.
    fn put(&mut self, bytes: &[u8]) -> Result<(), TransportError>;
}

/// A subscriber fed by the other transport.
pub trait CrossingSub {
    /// Hand every queued message to `f`; returns how many there were.
    fn drain(&self, f: &mut dyn FnMut(&[u8])) -> Result<usize, TransportError>;
    /// Has something arrived since the last call (clears the mark)?
    fn take_rung(&self) -> bool;
    fn publishers(&self) -> Result<usize, TransportError>;
    fn live_publishers(&self) -> Result<usize, TransportError>;
}
