//! The dissertation's node kinds. Each kind lives in its own file (or
//! folder) and owns its spec (what a graph says about such a node), its
//! parsing and validation, its ports, its cross-checks against the rest of
//! the graph, its logic and, where it has them, its scenario metrics; it
//! implements the contract of `lagnet_graph::kind`, re-exported here.
//! [`builtin`] below is the only place that lists them: adding a kind is
//! its own file plus one line there.

pub mod avoidance;
pub mod avoidance_distances;
pub mod avoidance_n;
pub mod channel;
pub mod formation;
pub mod formation_errors;
pub mod mrrc;
pub mod plant;
pub mod reference;
pub mod smms_errors;
pub mod smms_master;
pub mod smms_slave;
pub mod teleop_master;
pub mod teleop_slave;

pub use lagnet_graph::kind::*;
use lagnet_graph::Registry;

/// The registry of lagnet's own kinds and scenario metrics: one line per
/// kind. A program that knows more kinds adds them:
/// `lagnet::kinds::builtin().with(&my_kind::ENTRY)`.
pub fn builtin() -> Registry {
    Registry::new()
        .with(&plant::ENTRY)
        .with(&reference::ENTRY)
        .with(&channel::ENTRY)
        .with(&mrrc::ENTRY)
        .with(&teleop_master::ENTRY)
        .with(&teleop_slave::ENTRY)
        .with(&formation::ENTRY)
        .with(&formation_errors::ENTRY)
        .with(&avoidance::ENTRY)
        .with(&avoidance_n::ENTRY)
        .with(&avoidance_distances::ENTRY)
        .with(&smms_master::ENTRY)
        .with(&smms_slave::ENTRY)
        .with(&smms_errors::ENTRY)
        .with_metrics(&mrrc::METRICS)
        .with_metrics(&teleop_master::METRICS)
        .with_metrics(&formation::METRICS)
        .with_metrics(&avoidance_distances::METRICS)
        .with_metrics(&smms_errors::METRICS)
}
