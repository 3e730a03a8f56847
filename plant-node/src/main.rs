//! A Lagrangian plant (manipulator2, helicopter4) as a process: applies the latest wave or torque (zero-order hold), publishes its state with the applied wave echoed.
//!
//! A thin shell: the behaviour is `lagnet::logic`, the loop is
//! `lagnet_runtime`. Usage: `plant-node --graph <graph> --node <name> --run <id> --out <dir>`.

fn main() {
    lagnet_runtime::node_main("plant-node", &lagnet::kinds::builtin())
}
