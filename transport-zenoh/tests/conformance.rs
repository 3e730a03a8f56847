//! The transport conformance suite (`transport/tests/suite/mod.rs`), on
//! the zenoh backend: the same tests as iceoryx2's, unchanged.

#[macro_use]
#[path = "../../transport/tests/suite/mod.rs"]
mod suite;
use suite::*;

conformance!(zenoh: lagnet_transport_zenoh::ZBus);
