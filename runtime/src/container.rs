//! Composition: several nodes of a graph in one OS process (the graph puts
//! them there with `process = "<name>"`), as a component container does.
//! Each node keeps its own iceoryx2 node and the same topics; the
//! container takes part in the launcher's start barrier once for all of
//! them and is supervised as one process. Nothing about a node's logic
//! changes.
//!
//! Threads: the periodic nodes whose loops line up (periods whole
//! multiples of the shortest, one phase, the same real-time options:
//! `node::loops_line_up`) tick from one timer on one thread, in the
//! graph's order: one wake-up per tick for all of them instead of one per
//! node. Every other node (an event-driven one, a loop that does not line
//! up) runs the very same loop as in its own process, on a thread of its
//! own.

use crate::node::{handshake, loops_line_up, run_loop_group, run_node_with_start, NodeArgs};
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
    // when all have, and hands each thread the one epoch the launcher sends.
    let groups = loop_groups(&g, nodes);
    let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<(), String>>();
    let mut starts = Vec::new();
    let mut threads = Vec::new();
    for group in groups {
        let (start_tx, start_rx) = std::sync::mpsc::channel::<Option<u64>>();
        starts.push(start_tx);
        let members: Vec<(&'static str, NodeArgs)> = group
            .iter()
            .map(|&i| {
                let n = &nodes[i];
                (
                    binaries[i],
                    NodeArgs {
                        graph: graph.to_path_buf(),
                        node: n.clone(),
                        run: run.to_string(),
                        out: out.to_path_buf(),
                        set: Vec::new(),
                        epoch_ns: None,
                        attempt,
                        model: None,
                        law: None,
                    },
                )
            })
            .collect();
        let names: Vec<String> = members.iter().map(|(_, a)| a.node.clone()).collect();
        let ready = ready_tx.clone();
        let reg = reg.clone();
        let label = names.join(", ");
        let in_thread = label.clone();
        let t = std::thread::Builder::new()
            .name(names[0].clone())
            .spawn(move || {
                let said = std::cell::Cell::new(0usize);
                let start = || -> Result<u64, String> {
                    start_rx
                        .recv()
                        .ok()
                        .flatten()
                        .ok_or_else(|| "the container stopped before START".to_string())
                };
                let r = if members.len() == 1 {
                    let (bin, a) = &members[0];
                    run_node_with_start(&reg, bin, a, || {
                        said.set(1);
                        let _ = ready.send(Ok(()));
                        start()
                    })
                    .map(|_| ())
                } else {
                    run_loop_group(
                        &reg,
                        &members,
                        || {
                            said.set(said.get() + 1);
                            let _ = ready.send(Ok(()));
                        },
                        start,
                    )
                    .map(|_| ())
                };
                if let Err(e) = &r {
                    if said.get() < members.len() {
                        let _ = ready.send(Err(format!("node {in_thread}: {e}")));
                    }
                    request_stop(); // one node failed: the container stops as a unit
                }
                r
            })
            .map_err(|e| format!("thread for {label}: {e}"))?;
        threads.push((label, t));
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

/// The container's threads: indices into `nodes`, one group per thread.
/// Each periodic node joins the first group it lines up with
/// ([`loops_line_up`]); the rest get a thread each.
fn loop_groups(g: &Graph, nodes: &[String]) -> Vec<Vec<usize>> {
    let mut groups: Vec<Vec<usize>> = Vec::new();
    for (i, n) in nodes.iter().enumerate() {
        let Some(spec) = g.node(n) else {
            groups.push(vec![i]);
            continue;
        };
        let joins = groups.iter().position(|grp| {
            let mut with: Vec<&lagnet_graph::NodeSpec> =
                grp.iter().filter_map(|&j| g.node(&nodes[j])).collect();
            with.push(spec);
            loops_line_up(g, &with)
        });
        match joins {
            Some(k) => groups[k].push(i),
            None => groups.push(vec![i]),
        }
    }
    groups
}
