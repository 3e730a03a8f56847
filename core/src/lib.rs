//! lagnet core: the pure, I/O-free part of lagnet.
//!
//! Everything in this crate is a plain type or function: Lagrangian plant
//! models and their integrator, the wave (scattering) transformation, the
//! control laws of the dissertation, the message envelope, the graph schema
//! with its validation, and the node logics that the node binaries (and the
//! one-process simulator) drive. No clock is read and no file or socket is
//! touched here: time comes in as an argument, messages come in as values.

pub mod clock_sync;
pub mod config;
pub mod design;
pub mod dynamics;
pub mod graph;
pub mod kinds;
pub mod laws;
pub mod metrics;
pub mod msg;
pub mod net;
pub mod node;
pub mod sim;
pub mod stats;

pub use nalgebra::{DMatrix, DVector};
