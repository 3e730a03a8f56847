//! A node's own zenoh session for the keys it exchanges with other hosts
//! (`crossing = "direct"`): with the `zenoh` feature, lagnet's zenoh
//! backend; without it, a node asked for one (its environment names keys,
//! as a launcher built with zenoh sets it) refuses to start, saying how to
//! build it, instead of running without the keys.

use lagnet_transport::hosts::{DIRECT_PUTS_ENV, DIRECT_READS_ENV};

/// Does this node's environment ask for a session of its own?
pub fn configured() -> bool {
    [DIRECT_PUTS_ENV, DIRECT_READS_ENV]
        .iter()
        .any(|k| std::env::var(k).is_ok_and(|v| !v.trim().is_empty()))
}

/// Attach the node's own session to `bus` if its environment asks for
/// one; returns the keys it puts and reads itself.
#[cfg(feature = "zenoh")]
pub fn attach<T: lagnet_transport::Transport>(
    bus: &T,
    run: &str,
    node: &str,
) -> Result<(Vec<String>, Vec<String>), String> {
    match lagnet_transport_zenoh::Direct::from_env(run, node)
        .map_err(|e| format!("node {node}: its zenoh session: {e}"))?
    {
        Some(d) => {
            use lagnet_transport::Crossing;
            let keys = (d.puts(), d.reads());
            bus.attach_crossing(Box::new(d))
                .map_err(|e| e.to_string())?;
            Ok(keys)
        }
        None => Ok((Vec::new(), Vec::new())),
    }
}

/// Without zenoh: nothing to attach, or a clear refusal.
#[cfg(not(feature = "zenoh"))]
pub fn attach<T: lagnet_transport::Transport>(
    _bus: &T,
    _run: &str,
    node: &str,
) -> Result<(Vec<String>, Vec<String>), String> {
    if configured() {
        return Err(format!(
            "node {node}: asked to exchange keys with other hosts itself ({DIRECT_PUTS_ENV}/{DIRECT_READS_ENV}), but this binary was built without zenoh (build with `cargo build --release --features lagnet-launch/zenoh`)"
        ));
    }
    Ok((Vec::new(), Vec::new()))
}
