//! How the `lagnet` binary's allocator (mimalloc) treats freed memory.
//!
//! By default mimalloc (v3) gives memory that has stayed free for 1 s back
//! to the kernel ("purging"); the next allocation there faults fresh pages in,
//! which the kernel zeroes. A simulated run frees and reallocates
//! message bodies at the rate it steps (every message in flight in a
//! channel is freed when it is delivered), so it kept paying for those
//! faults: on this 2-core VM zeroing a page costs about 2 ns per byte, and
//! `lagnet sim formation_n` at N = 1024 (4 s, 3.1 M messages) spent 1438
//! ns per message with purging and 1022 without (medians of runs in
//! turn); at N = 8 the difference is within this machine's noise.
//!
//! A `lagnet` process keeps what it freed for its own reuse instead: its
//! memory is the peak it reached, returned at exit. Node processes (their
//! own binaries, on the system allocator) are not affected. Only for a
//! program whose global allocator is mimalloc (feature `mimalloc`): the
//! `lagnet` binary calls it first thing, the simulator's benchmark too.

/// mimalloc's `mi_option_purge_delay` (milliseconds; -1: never purge).
/// libmimalloc-sys names no constant for it in mimalloc v3, so this is its
/// place in v3's `mi_option_e` (include/mimalloc.h); the test below reads
/// the option's default there (1000 ms, src/options.c; the header's
/// comment says 10, v2's value) to catch a shift.
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Keep freed memory in the process (see the module's text).
pub fn keep_freed_memory() {
    // SAFETY: setting an option is allowed at any time; mimalloc reads
    // this one whenever it considers purging.
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_purge_delay_option_is_where_mimalloc_v3_has_it() {
        // Nothing in the test binary set it: the default is 1000 (ms). The
        // neighbouring options have other defaults (use_numa_nodes 0,
        // deprecated_eager_commit_delay 1).
        let before = unsafe { libmimalloc_sys::mi_option_get(MI_OPTION_PURGE_DELAY) };
        assert_eq!(before, 1000);
        keep_freed_memory();
        assert_eq!(
            unsafe { libmimalloc_sys::mi_option_get(MI_OPTION_PURGE_DELAY) },
            -1
        );
        unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, before) };
    }
}
