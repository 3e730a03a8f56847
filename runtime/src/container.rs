//! Composition: several nodes of a graph in one OS process (the graph puts
//! them there with `process = "<name>"`), as a component container does.
//! Each node runs the very same loop as in its own process, on its own
//! thread, with its own iceoryx2 node and the same topics; the container
//! takes part in the launcher's start barrier once for all of them and is
//! supervised as one process. Nothing about a node's logic changes.

use crate::node::{handshake, run_node_with_start, NodeArgs};
use crate::signals::{install_signal_handlers, request_stop};
use lagnet_graph::graph::{binary_of, Graph};
use lagnet_graph::Registry;
use std::path::Path;

/// Run `nodes` of the resolved graph `graph` in this process until the
/// run ends; an error names every node that failed.
pub fn container_main(
    reg: &Registry,
    graph: &Path,
    run: &str,
    out: &Path,
    nodes: &[String],
    attempt: u32,
) -> Result<(), String> {
    install_signal_handlers();
    lagnet_transport::capacity::raise_fd_limit();
    let text = std::fs::read_to_string(graph).map_err(|e| format!("{}: {e}", graph.display()))?;
    let g = Graph::from_json(reg, &text).map_err(|e| format!("{}: {e}", graph.display()))?;
    if nodes.is_empty() {
        return Err("a container needs at least one node (--node)".into());
    }
    let mut binaries = Vec::new();
    for n in nodes {
        let spec = g
            .node(n)
            .ok_or_else(|| format!("graph {} has no node {n}", g.name))?;
        binaries.push(binary_of(&spec.kind));
    }
    // Every node opens its ports on its thread; the container says READY
    // when all have, and hands each the one epoch the launcher sends.
    let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<(), String>>();
    let mut starts = Vec::new();
    let mut threads = Vec::new();
    for (n, bin) in nodes.iter().zip(binaries) {
        let (start_tx, start_rx) = std::sync::mpsc::channel::<Option<u64>>();
        starts.push(start_tx);
        let args = NodeArgs {
            graph: graph.to_path_buf(),
            node: n.clone(),
            run: run.to_string(),
            out: out.to_path_buf(),
            set: Vec::new(),
            epoch_ns: None,
            attempt,
            model: None,
            law: None,
        };
        let ready = ready_tx.clone();
        let name = n.clone();
        let reg = reg.clone();
        let t = std::thread::Builder::new()
            .name(n.clone())
            .spawn(move || {
                let mut said_ready = false;
                let start = || -> Result<u64, String> {
                    said_ready = true;
                    let _ = ready.send(Ok(()));
                    start_rx
                        .recv()
                        .ok()
                        .flatten()
                        .ok_or_else(|| "the container stopped before START".to_string())
                };
                let r = run_node_with_start(&reg, bin, &args, start);
                if let Err(e) = &r {
                    if !said_ready {
                        let _ = ready.send(Err(format!("node {name}: {e}")));
                    }
                    request_stop(); // one node failed: the container stops as a unit
                }
                r.map(|_| ())
            })
            .map_err(|e| format!("thread for {n}: {e}"))?;
        threads.push((n.clone(), t));
    }
    drop(ready_tx);
    let mut opened = 0;
    let mut failure = None;
    while opened < nodes.len() {
        match ready_rx.recv() {
            Ok(Ok(())) => opened += 1,
            Ok(Err(e)) => {
                failure = Some(e);
                break;
            }
            // a thread ended before it was ready: its error comes from join
            Err(_) => break,
        }
    }
    let epoch = if opened == nodes.len() {
        match handshake() {
            Ok(e) => Some(e),
            Err(e) => {
                failure.get_or_insert(e);
                None
            }
        }
    } else {
        None
    };
    for s in &starts {
        let _ = s.send(epoch);
    }
    drop(starts);
    let mut errors: Vec<String> = failure.take().into_iter().collect();
    for (n, t) in threads {
        match t.join() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => errors.push(format!("node {n}: {e}")),
            Err(_) => errors.push(format!("node {n}: its thread panicked")),
        }
    }
    if errors.is_empty() {
        Ok(())
    } else {
        Err(errors.join("; "))
    }
}
