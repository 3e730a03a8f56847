//! lagnet: the dissertation's kinds of node, models and control laws, on
//! the graph layer (`lagnet-graph`).
//!
//! Everything in this crate is a plain type or function: Lagrangian plant
//! models and their integrator, the wave (scattering) transformation, the
//! control laws of the dissertation, the design rules of Chapters 7-8, and
//! the node kinds whose logics the node binaries (and the one-process
//! simulator) drive. [`kinds::builtin`] is the registry of them all. No
//! clock is read and no file or socket is touched here.
//!
//! The graph layer's modules are re-exported under their own names
//! (`lagnet::graph`, `lagnet::node`, ...), so a user's crate needs only
//! this one dependency.

pub mod design;
pub mod dynamics;
pub mod kinds;
pub mod laws;

pub use lagnet_graph::{
    clock_sync, config, graph, kind, metrics, msg, net, node, passivity, registry, sim, stats,
    Registry,
};
pub use nalgebra::{DMatrix, DVector};

#[cfg(test)]
mod graph_tests;
