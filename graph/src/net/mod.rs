//! The network: impairment models and their syntax, the seeded route RNG,
//! ground-truth packet records, and how stale a held sample can be. A
//! route (`graph::Route`) carries them; the kind that runs routes (lagnet's
//! channel) drives them.

pub mod bound;
pub mod impair;
pub mod medium;
pub mod packet;
pub mod parse;
pub mod route;
pub mod schedule;
pub mod staleness;

pub use impair::*;
pub use packet::{NetRecord, PacketRecord};
pub use parse::parse_impairments;
pub use route::Route;
