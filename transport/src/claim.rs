//! Exclusive claims that cannot collide: a run id held by one launcher,
//! a run directory written by one run. A claim is an advisory `flock` on a
//! file: the kernel drops it when its holder dies, however it dies, so a
//! claim is never stale, and two claimants racing for it cannot both win
//! (the lock is taken, then checked to still be on the file the path names,
//! since a holder that finishes unlinks it).

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::os::fd::AsRawFd;
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};

/// A held claim; released (and its file removed) when dropped.
#[derive(Debug)]
pub struct FileLock {
    path: PathBuf,
    /// Held, never read: closing it releases the lock.
    _file: File,
}

/// Why a claim was not granted.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ClaimError {
    /// Another live process holds it; its pid as it wrote it, if readable.
    Held(Option<u32>),
    Io(String),
}

impl FileLock {
    /// Take the claim on `path` (created if absent) without waiting.
    pub fn try_claim(path: &Path) -> Result<Self, ClaimError> {
        let io = |e: std::io::Error| ClaimError::Io(format!("{}: {e}", path.display()));
        for _ in 0..8 {
            let file = OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(false)
                .open(path)
                .map_err(io)?;
            // SAFETY: flock on a descriptor we own.
            let r = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
            if r != 0 {
                let e = std::io::Error::last_os_error();
                if e.raw_os_error() == Some(libc::EWOULDBLOCK) {
                    let pid = std::fs::read_to_string(path)
                        .ok()
                        .and_then(|s| s.trim().parse().ok());
                    return Err(ClaimError::Held(pid));
                }
                return Err(io(e));
            }
            // the holder before us may have unlinked the file between our
            // open and our lock: then we hold a lock on nothing; try again
            let same = match (file.metadata(), std::fs::metadata(path)) {
                (Ok(a), Ok(b)) => a.ino() == b.ino() && a.dev() == b.dev(),
                _ => false,
            };
            if !same {
                continue;
            }
            let mut f = &file;
            f.set_len(0).map_err(io)?;
            write!(f, "{}", std::process::id()).map_err(io)?;
            return Ok(FileLock {
                path: path.to_path_buf(),
                _file: file,
            });
        }
        Err(ClaimError::Io(format!(
            "{}: the claim file kept being replaced",
            path.display()
        )))
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for FileLock {
    fn drop(&mut self) {
        // unlink while still holding the lock, then release it by closing
        let _ = std::fs::remove_file(&self.path);
    }
}

/// The claim file of run `run`.
pub fn run_claim_path(run: &str) -> PathBuf {
    PathBuf::from(format!("{}/{run}.claim", crate::ROOT))
}

/// Claim run id `run` for this process (the launcher), for as long as the
/// returned lock lives.
pub fn claim_run(run: &str) -> Result<FileLock, String> {
    std::fs::create_dir_all(crate::ROOT).map_err(|e| format!("{}: {e}", crate::ROOT))?;
    FileLock::try_claim(&run_claim_path(run)).map_err(|e| match e {
        ClaimError::Held(pid) => format!(
            "run id {run} is held by another launcher{}",
            pid.map_or(String::new(), |p| format!(" (pid {p})"))
        ),
        ClaimError::Io(e) => e,
    })
}

/// Is run `run` claimed by a live launcher?
pub fn run_is_claimed(run: &str) -> bool {
    let p = run_claim_path(run);
    if !p.exists() {
        return false;
    }
    match FileLock::try_claim(&p) {
        Ok(probe) => {
            drop(probe); // free: no one held it (the probe removes the file)
            false
        }
        Err(ClaimError::Held(_)) => true,
        Err(ClaimError::Io(_)) => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_holder_at_a_time_and_released_on_drop() {
        let dir = std::env::temp_dir().join(format!("lagnet-claim-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("x.claim");
        let a = FileLock::try_claim(&p).unwrap();
        // flock locks belong to the open file description: a second open in
        // the same process is refused as another process would be
        assert_eq!(
            FileLock::try_claim(&p).unwrap_err(),
            ClaimError::Held(Some(std::process::id()))
        );
        drop(a);
        assert!(!p.exists(), "the holder removes its file");
        let b = FileLock::try_claim(&p).unwrap();
        drop(b);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn many_threads_racing_one_winner_at_a_time() {
        let dir = std::env::temp_dir().join(format!("lagnet-claim-race-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("r.claim");
        let holders = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let worst = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let threads: Vec<_> = (0..4)
            .map(|_| {
                let (p, holders, worst) = (p.clone(), holders.clone(), worst.clone());
                std::thread::spawn(move || {
                    use std::sync::atomic::Ordering::SeqCst;
                    for _ in 0..500 {
                        if let Ok(l) = FileLock::try_claim(&p) {
                            let n = holders.fetch_add(1, SeqCst) + 1;
                            worst.fetch_max(n, SeqCst);
                            std::hint::spin_loop();
                            holders.fetch_sub(1, SeqCst);
                            drop(l);
                        }
                    }
                })
            })
            .collect();
        for t in threads {
            t.join().unwrap();
        }
        assert_eq!(worst.load(std::sync::atomic::Ordering::SeqCst), 1);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
