//! Where a network's routes end and who carries them: the checks of
//! `[networks]` against the graph's nodes (`super::networks` holds the
//! declarations, which the graph model keeps).

use super::model::NodeSpec;
use super::networks::NetworkDecl;
use crate::config::{ConfigError, Reader};
use std::collections::{BTreeMap, BTreeSet};

/// Who sends and who reads one route on a network: the stations the route
/// names, else its sender's node and the first node reading what it
/// delivers (by name).
pub fn route_ends(nodes: &[NodeSpec], route: &crate::net::route::Route) -> (String, String) {
    let (a, b) = default_ends(nodes, &route.from, &route.to);
    let net = route.net.as_ref();
    (
        net.and_then(|n| n.from_station.clone()).unwrap_or(a),
        net.and_then(|n| n.to_station.clone()).unwrap_or(b),
    )
}

fn default_ends(nodes: &[NodeSpec], from: &str, to: &str) -> (String, String) {
    let producer = nodes
        .iter()
        .filter(|n| n.kind.spec().routes().is_empty())
        .find(|n| n.outputs().iter().any(|(_, k)| k == from))
        .map(|n| n.name.clone())
        .unwrap_or_else(|| from.to_string());
    let reader = nodes
        .iter()
        .find(|n| n.input_keys().iter().any(|(_, k)| k == to))
        .map(|n| n.name.clone())
        .unwrap_or_else(|| to.to_string());
    (producer, reader)
}

/// The stations of a wireless network that follow a key: the senders of
/// its routes (a node publishes its keys under its own name) that
/// publish the network's `track` key.
pub fn tracked_stations(
    decl: &NetworkDecl,
    ends: &[(String, String)],
    nodes: &[NodeSpec],
) -> Vec<String> {
    let Some(track) = decl.radio().and_then(|r| r.track.as_ref()) else {
        return vec![];
    };
    let mut out: Vec<String> = Vec::new();
    for (sender, _) in ends {
        let key = track.key_of(sender);
        let published = nodes
            .iter()
            .any(|n| n.outputs().iter().any(|(_, k)| *k == key));
        if published && !out.contains(sender) {
            out.push(sender.clone());
        }
    }
    out
}

/// Every network's routes are carried by one node, and each network's
/// stations resolve: checked once the nodes are read (errors located at
/// the network's table or the route's).
pub fn check_networks(
    top: &Reader,
    nodes: &[NodeSpec],
    networks: &BTreeMap<String, NetworkDecl>,
    seed: u64,
) -> Result<(), ConfigError> {
    for (name, decl) in networks {
        let r = top.table("networks")?.table(name)?;
        let mut carriers: BTreeSet<&str> = BTreeSet::new();
        let mut ends = Vec::new();
        for n in nodes {
            for route in n.kind.spec().routes() {
                if route.net.as_ref().is_some_and(|x| &x.network == name) {
                    carriers.insert(&n.name);
                    ends.push(route_ends(nodes, route));
                }
            }
        }
        if carriers.len() > 1 {
            let list: Vec<&str> = carriers.into_iter().collect();
            return Err(r.error(
                "",
                format!(
                    "its routes are carried by {}: one channel node must carry every route of a network (its emulation is one model)",
                    list.join(", ")
                ),
            ));
        }
        let stations = decl.stations(&ends);
        if let Some(rd) = decl.radio() {
            for p in rd.positions.keys() {
                if !stations.contains(p) {
                    return Err(r.table("positions")?.error(
                        p,
                        format!(
                            "no station {p} on network {name} (stations: {})",
                            stations.join(", ")
                        ),
                    ));
                }
            }
            let tracked = tracked_stations(decl, &ends, nodes);
            if let Some(s) = stations
                .iter()
                .find(|s| !rd.positions.contains_key(*s) && !tracked.contains(*s))
            {
                return Err(r.error(
                    "positions",
                    format!("station {s} has no position: give positions.{s} = [x, y], or a `track` key it publishes"),
                ));
            }
        }
        decl.spec_at(&stations, seed)
            .map_err(|(field, e)| r.error(field, e))?;
    }
    Ok(())
}
