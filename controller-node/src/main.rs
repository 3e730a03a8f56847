//! A controller as a process: MRRC (Chapter 3) with its reference model, scattering transformation and full-state compensator.
//!
//! A thin shell: the behaviour is `lagnet::logic`, the loop is
//! `lagnet_runtime`. Usage: `controller-node --graph <graph> --node <name> --run <id> --out <dir>`.

fn main() {
    lagnet_runtime::node_main("controller-node")
}
