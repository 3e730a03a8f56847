//! Chapter 5: bilateral teleoperation of one master and one slave with a
//! time-varying wave impedance. The two ends are one design: each reads
//! the other's spec (its partner's λ and impedance schedule).

pub mod master;
pub mod slave;
