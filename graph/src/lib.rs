//! lagnet-graph: the bottom of lagnet, and the API a kind of node is
//! written against.
//!
//! - [`graph`]: the graph file's schema, template expansion, `--set`
//!   overrides, validation with located errors, hosts, and the network's
//!   routes as edges of the graph ([`graph::Graph::route_into`]).
//! - [`kind`]: what a kind of node is ([`kind::KindSpec`], [`kind::KindEntry`]),
//!   its ports, its parser's and cross-checks' view of the graph, scenario
//!   metrics ([`kind::MetricEntry`]).
//! - [`registry`]: the kinds a program knows, as a value its `main` builds.
//! - [`node`]: the logic a node runs ([`node::NodeLogic`], [`node::Emit`],
//!   [`node::LoopTiming`]) and the timing rules both ends of an edge derive
//!   from the graph.
//! - [`msg`]: the envelope every topic carries; [`net`]: impairment models
//!   of a route; [`passivity`]: wave lines under time-varying delay and
//!   loss; [`metrics`]: recorded series; [`sim`]: the deterministic
//!   simulator that drives the same logics in virtual time.
//!
//! Architecture invariant: this crate names no concrete kind, model or
//! control law. It reads no clock and touches no file, socket or shared
//! memory (time is an argument, messages are values).

#[cfg(feature = "mimalloc")]
pub mod allocator;
pub mod clock_sync;
pub mod config;
pub mod graph;
pub mod kind;
pub mod metrics;
pub mod msg;
pub mod net;
pub mod node;
pub mod passivity;
pub mod registry;
pub mod sim;
pub mod stats;

pub use graph::{Graph, NodeSpec};
pub use kind::{Kind, KindEntry, KindSpec};
pub use registry::Registry;
