//! The command source as a process: publishes q_d(t) from a schedule.
//!
//! A thin shell: the behaviour is `lagnet::logic`, the loop is
//! `lagnet_runtime`. Usage: `master-node --graph <graph> --node <name> --run <id> --out <dir>`.

fn main() {
    lagnet_runtime::node_main("master-node", &lagnet::kinds::builtin())
}
