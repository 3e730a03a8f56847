//! `lagnet`: the launcher for lagnet's own kinds (the dissertation's).
//! Everything is in the library (`lagnet_launch::main_with`); a crate with
//! kinds of its own writes this same file with its registry.

// `lagnet sim` steps models and laws written with heap-allocated nalgebra
// vectors; mimalloc's small-object path roughly halves what glibc malloc
// costs there (measured: README, performance).
#[global_allocator]
static ALLOC: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> std::process::ExitCode {
    lagnet_launch::main_with(lagnet::kinds::builtin())
}
