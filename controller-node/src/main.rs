//! A controller as a process: any controller or evaluator kind of the
//! registry (MRRC of Chapter 3, the formation coordinator of Chapter 4, the
//! teleoperation slave of Chapter 5, the avoidance agents of Chapters 7-8).
//!
//! A thin shell: the behaviour is the kind's `NodeLogic` (`lagnet::kinds`), the loop is
//! `lagnet_runtime`. Usage: `controller-node --graph <graph> --node <name> --run <id> --out <dir>`.

fn main() {
    lagnet_runtime::node_main("controller-node", &lagnet::kinds::builtin())
}
