//! Chapter 6: single-master-multi-slave teleoperation through a virtual
//! helicopter. The master, its slaves and their scenario metrics are one
//! design: they read each other's specs (the team, the offsets, the
//! obstacles); what they need of a plant they ask (`PlantFacts`).

pub mod errors;
pub mod master;
pub mod slave;
