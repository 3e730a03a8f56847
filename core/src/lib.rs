//! lagnet core: the pure, I/O-free part of lagnet.
//!
//! Everything in this crate is a plain type or function: Lagrangian plant
//! models and their integrator, the wave (scattering) transformation, the
//! control laws of the dissertation, the message envelope, the graph schema
//! with its validation, and the node logics that the node binaries (and the
//! one-process simulator) drive. No clock is read and no file or socket is
//! touched here: time comes in as an argument, messages come in as values.

pub mod channel;
pub mod config;
pub mod control;
pub mod dynamics;
pub mod graph;
pub mod logic;
pub mod metrics;
pub mod msg;
pub mod netem;
pub mod sim;
pub mod stats;
pub mod teleop_logic;
pub mod wave;

pub use nalgebra::{DMatrix, DVector};
