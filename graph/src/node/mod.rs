//! What a node is to the runtime and to `sim`: the contract every logic
//! implements ([`contract`]: `NodeLogic`, `Emit`, `LoopTiming`, liveliness;
//! pure, time an argument, messages values), and the timing rules and the
//! logic factory that read the graph ([`timing`]). The node binaries (real
//! processes) and `lagnet sim` (one process, virtual time) drive the very
//! same objects.
//!
//! Nothing here knows any kind. Modules of this crate below the graph
//! (`net::staleness`, the graph's model) import [`contract`] itself.

pub mod contract;
pub mod timing;

pub use contract::*;
pub use timing::*;
