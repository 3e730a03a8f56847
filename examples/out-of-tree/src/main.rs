//! `pendulum-lab`: lagnet's whole command line (`run`, `sim`, `check`,
//! `sweep`, `design`, `report`, `echo`, ...) for graphs that mix lagnet's
//! kinds with this crate's.

fn main() -> std::process::ExitCode {
    lagnet_launch::main_with(pendulum_lab::registry())
}
