//! Control laws of the dissertation, pure functions and plain structs, with
//! the equation numbers in their comments.

pub mod avoidance;
pub mod formation;
pub mod mrrc;
pub mod passivity;
pub mod scattering;
pub mod smms;
pub mod teleop;
