//! The conformance suite (`suite/mod.rs`) on the iceoryx2 backend.

#[macro_use]
mod suite;
use suite::*;

conformance!(iceoryx2: lagnet_transport::Bus);
