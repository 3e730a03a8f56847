//! A route of the network, as a graph file configures it.

use super::impair::Impairments;
use serde::{Deserialize, Serialize};

/// One route: messages published on `from` are delivered on `to`, with
/// what `imp` does to each (delay, jitter, loss, hold, ...).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Route {
    pub from: String,
    pub to: String,
    /// What the route does to each message (delay, loss, ...).
    pub imp: Impairments,
}
