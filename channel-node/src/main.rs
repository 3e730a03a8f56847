//! The network as a process: routes that delay every message by a configured amount.
//!
//! A thin shell: the behaviour is `lagnet::logic`, the loop is
//! `lagnet_runtime`. Usage: `channel-node --graph <graph> --node <name> --run <id> --out <dir>`.

fn main() {
    lagnet_runtime::node_main("channel-node", &lagnet::kinds::builtin())
}
