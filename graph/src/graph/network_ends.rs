//! Where a network's routes end and who carries them: the checks of
//! `[networks]` against the graph's nodes, and the routes' delay bounds
//! (`super::networks` holds the declarations, which the graph model keeps;
//! `super::net_bounds` the bounds' types, which the checks read).

use super::model::NodeSpec;
use super::net_bounds::{NetBounds, RouteBound};
use super::networks::NetworkDecl;
use crate::config::{ConfigError, Reader};
use crate::net::bound::{worst_delays, Flow};
use crate::net::route::Route;
use std::collections::{BTreeMap, BTreeSet};

/// Who sends and who reads one route on a network: the stations the route
/// names, else its sender's node and the first node reading what it
/// delivers (by name).
pub fn route_ends(nodes: &[NodeSpec], route: &Route) -> (String, String) {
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

/// The delay bounds of every network route of `nodes` on `networks`
/// (after both were checked: a network whose model cannot be built gives
/// its reason to each of its routes).
///
/// A route's frames are one per message of its sender: a periodic node
/// publishes at most one message per tick on a port, so its frames are at
/// least one period apart. The bound needs each frame's size: a route
/// without `bits` sends the envelope's encoded size, known only as it
/// runs, and gives no bound.
pub fn net_bounds(nodes: &[NodeSpec], networks: &BTreeMap<String, NetworkDecl>) -> NetBounds {
    let mut by_to = BTreeMap::new();
    let mut stations = BTreeMap::new();
    for (name, decl) in networks {
        let routes: Vec<&Route> = nodes
            .iter()
            .flat_map(|n| n.kind.spec().routes())
            .filter(|r| r.net.as_ref().is_some_and(|x| &x.network == name))
            .collect();
        if routes.is_empty() {
            continue;
        }
        let ends: Vec<(String, String)> = routes.iter().map(|r| route_ends(nodes, r)).collect();
        stations.insert(name.clone(), decl.stations(&ends));
        let results = bounds_of(nodes, decl, &routes, &ends);
        for (r, net) in routes.iter().zip(results) {
            by_to.insert(
                r.to.clone(),
                RouteBound {
                    from: r.from.clone(),
                    network: name.clone(),
                    medium: decl.medium.name().to_string(),
                    net,
                    guard: decl.guard,
                    loses: decl.loss > 0.0,
                },
            );
        }
    }
    NetBounds::from_parts(by_to, stations)
}

/// Each route's worst case on one network, in order.
fn bounds_of(
    nodes: &[NodeSpec],
    decl: &NetworkDecl,
    routes: &[&Route],
    ends: &[(String, String)],
) -> Vec<Result<(f64, &'static str), String>> {
    let stations = decl.stations(ends);
    let spec = match decl.spec(&stations, 0) {
        Ok(s) => s,
        Err(e) => return vec![Err(e); routes.len()],
    };
    let at = |s: &str| stations.iter().position(|x| x == s).unwrap_or(0);
    let mut flows = Vec::with_capacity(routes.len());
    // a route without a declared size: the first one, to name it
    let mut unsized_route: Option<String> = None;
    for (r, (from, to)) in routes.iter().zip(ends) {
        let net = r.net.as_ref().expect("a route on this network");
        if net.bits.is_none() && unsized_route.is_none() {
            unsized_route = Some(format!("route {} -> {} declares no `bits` (its frames are the envelope's encoded size, known only as it runs), and every frame's size is needed", r.from, r.to));
        }
        let period = nodes
            .iter()
            .filter(|n| n.kind.spec().routes().is_empty())
            .find(|n| n.outputs().iter().any(|(_, k)| *k == r.from))
            .and_then(NodeSpec::period);
        let Some(gap) = period else {
            let e = format!(
                "route {} -> {}: its sender has no period, so its frames have no minimum gap",
                r.from, r.to
            );
            return vec![Err(e); routes.len()];
        };
        flows.push(Flow {
            station: at(from),
            to: at(to),
            bits: net.bits.unwrap_or(spec.min_frame),
            priority: net.priority,
            gap,
            jitter: 0.0,
        });
    }
    // the medium's own reason first (a radio gives no bound at any size),
    // then the missing size
    worst_delays(&spec, &flows)
        .into_iter()
        .map(|b| match (b, &unsized_route) {
            (Err(e), _) => Err(e),
            (Ok(_), Some(e)) => Err(e.clone()),
            (Ok(b), None) => Ok((b.worst, b.method)),
        })
        .collect()
}
