//! Control laws of the dissertation, pure functions and plain structs, with
//! the equation numbers in their comments.

pub mod avoidance;
pub mod formation;
pub mod mrrc;
/// Wave lines under time-varying delay and loss: part of the graph layer
/// (the graph's `[passivity] remedy` names its remedies), re-exported here.
pub use lagnet_graph::passivity;
pub mod scattering;
pub mod smms;
pub mod teleop;
