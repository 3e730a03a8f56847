//! Control laws. Each is a plain struct stepped with explicit time and
//! inputs; none reads a clock or touches I/O.

pub mod mrrc;
pub mod teleop;
