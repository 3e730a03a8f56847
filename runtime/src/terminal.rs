//! The controlling terminal of a live operator (`operator = "keyboard"`):
//! opened without line buffering and without echo, non-blocking, and
//! restored as it was when dropped (also when the node stops on a signal:
//! the loop returns and the shell drops it).
//!
//! The launcher puts every node in its own process group, so a node is a
//! background job of the terminal, and the kernel stops a background job
//! that reads it or changes its settings (SIGTTIN, SIGTTOU). The node
//! therefore makes its group the terminal's foreground group while it
//! reads (SIGTTOU ignored to do so) and gives the terminal back to the
//! group that had it when it is dropped. Meanwhile Ctrl-C at the terminal
//! reaches this node: it stops on the signal, and the launcher, seeing a
//! node end before the run did, stops the graph.

use std::io;

pub struct Terminal {
    fd: libc::c_int,
    saved: libc::termios,
    /// The foreground process group before ours.
    foreground: libc::pid_t,
}

impl Terminal {
    /// Open `/dev/tty`, the controlling terminal of the session the
    /// launcher runs in.
    pub fn open() -> Result<Self, String> {
        let why = |e: io::Error| {
            format!("the keyboard operator needs a terminal: /dev/tty: {e} (run `lagnet run` from a terminal)")
        };
        // SAFETY: a NUL-terminated path; the descriptor is ours to close.
        let fd = unsafe {
            libc::open(
                c"/dev/tty".as_ptr(),
                libc::O_RDWR | libc::O_NONBLOCK | libc::O_NOCTTY | libc::O_CLOEXEC,
            )
        };
        if fd < 0 {
            return Err(why(io::Error::last_os_error()));
        }
        // SAFETY: termios is plain data; tcgetattr fills it.
        let mut t: libc::termios = unsafe { std::mem::zeroed() };
        if unsafe { libc::tcgetattr(fd, &mut t) } != 0 {
            let e = io::Error::last_os_error();
            unsafe { libc::close(fd) };
            return Err(why(e));
        }
        let saved = t;
        // SAFETY: ignoring SIGTTOU (so that a background job may take the
        // terminal) and moving the foreground group to ours.
        let foreground = unsafe {
            libc::signal(libc::SIGTTOU, libc::SIG_IGN);
            let f = libc::tcgetpgrp(fd);
            if libc::tcsetpgrp(fd, libc::getpgrp()) != 0 {
                let e = io::Error::last_os_error();
                libc::close(fd);
                return Err(why(e));
            }
            f
        };
        t.c_lflag &= !(libc::ICANON | libc::ECHO);
        t.c_cc[libc::VMIN] = 0;
        t.c_cc[libc::VTIME] = 0;
        if unsafe { libc::tcsetattr(fd, libc::TCSANOW, &t) } != 0 {
            let e = io::Error::last_os_error();
            unsafe { libc::close(fd) };
            return Err(why(e));
        }
        Ok(Self {
            fd,
            saved,
            foreground,
        })
    }

    /// Everything typed since the last call (never blocks).
    pub fn read_available(&self, out: &mut Vec<u8>) {
        out.clear();
        let mut buf = [0u8; 256];
        loop {
            // SAFETY: reading into a local buffer from our own descriptor.
            let n = unsafe { libc::read(self.fd, buf.as_mut_ptr().cast(), buf.len()) };
            if n <= 0 {
                return;
            }
            out.extend_from_slice(&buf[..n as usize]);
        }
    }
}

impl Drop for Terminal {
    fn drop(&mut self) {
        // SAFETY: restoring the settings read at open, on our descriptor.
        unsafe {
            libc::tcsetattr(self.fd, libc::TCSANOW, &self.saved);
            if self.foreground > 0 {
                libc::tcsetpgrp(self.fd, self.foreground);
            }
            libc::close(self.fd);
        }
    }
}
