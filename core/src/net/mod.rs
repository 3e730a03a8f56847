//! The network: impairment models and their syntax, the seeded route RNG,
//! ground-truth packet records and the wave-energy accounting of a route.
//! The channel node kind (`kinds/channel.rs`) drives them.

pub mod energy;
pub mod impair;
pub mod packet;
pub mod parse;
pub mod staleness;

pub use energy::{wave_power, Energy};
pub use impair::*;
pub use packet::PacketRecord;
pub use parse::parse_impairments;
