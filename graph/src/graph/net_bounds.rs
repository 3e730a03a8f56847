//! Delay bounds of the routes that cross a shared network (issue 29,
//! item 5), for the checks whose theorems need one: each network route's
//! largest delay beyond its own configured delay and jitter, derived from
//! the medium and every frame on it ([`crate::net::bound`]), or why the
//! medium gives none, naming the route.
//!
//! The types: what a check reads. They are found from the graph's nodes
//! by [`super::network_ends::net_bounds`].

use crate::net::route::Route;
use std::collections::BTreeMap;

/// One network route's bound.
#[derive(Debug, Clone, PartialEq)]
pub struct RouteBound {
    /// The key the route reads.
    pub from: String,
    pub network: String,
    pub medium: String,
    /// Largest time from the frame's sample time to its last bit's
    /// arrival (s), and the analysis that gave it; or why there is none.
    pub net: Result<(f64, &'static str), String>,
    /// The guard every frame waits besides (simulation s).
    pub guard: f64,
    /// The medium loses frames (`loss > 0`): the bound holds for the
    /// ones that arrive.
    pub loses: bool,
}

impl RouteBound {
    /// What the network adds to the route's own delay at most: its worst
    /// case plus the guard.
    pub fn extra(&self) -> Result<f64, &str> {
        match &self.net {
            Ok((w, _)) => Ok(w + self.guard),
            Err(e) => Err(e),
        }
    }
}

/// The bounds of every network route of a graph, by the key it delivers
/// on (a key is delivered by one route).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct NetBounds {
    by_to: BTreeMap<String, RouteBound>,
    /// Each network's stations, in the medium's order (sorted by name:
    /// the order of a traced network's activity levels).
    stations: BTreeMap<String, Vec<String>>,
}

impl NetBounds {
    /// The bounds found for the network routes (by the key each
    /// delivers on) and each network's stations
    /// ([`super::network_ends::net_bounds`] finds them).
    pub(crate) fn from_parts(
        by_to: BTreeMap<String, RouteBound>,
        stations: BTreeMap<String, Vec<String>>,
    ) -> Self {
        NetBounds { by_to, stations }
    }

    /// The stations of network `name` in the medium's order, if any route
    /// crosses it.
    pub fn stations(&self, name: &str) -> Option<&[String]> {
        self.stations.get(name).map(Vec::as_slice)
    }

    /// The bound of the route that delivers on `key`, if it crosses a
    /// network.
    pub fn get(&self, key: &str) -> Option<&RouteBound> {
        self.by_to.get(key)
    }

    /// What `route` may take beyond its configured delay and jitter: 0 on
    /// no network; `Err` names the route, its network and why there is no
    /// bound.
    pub fn extra(&self, route: &Route) -> Result<f64, String> {
        match self.by_to.get(&route.to) {
            None => Ok(0.0),
            Some(b) => b.extra().map_err(|why| {
                format!(
                    "route {} -> {} crosses network {} ({}), which gives its delay no bound: {why}",
                    route.from, route.to, b.network, b.medium
                )
            }),
        }
    }

    /// Every network route's bound, by the key it delivers on.
    pub fn iter(&self) -> impl Iterator<Item = (&str, &RouteBound)> {
        self.by_to.iter().map(|(k, b)| (k.as_str(), b))
    }

    /// Lines for `lagnet check`: per network, its routes' bounds (one
    /// line for a network whose routes all have none for one reason).
    pub fn describe(&self) -> Vec<String> {
        let mut nets: BTreeMap<&str, Vec<(&str, &RouteBound)>> = BTreeMap::new();
        for (to, b) in self.iter() {
            nets.entry(b.network.as_str()).or_default().push((to, b));
        }
        let mut out = Vec::new();
        for (name, routes) in nets {
            let (_, first) = routes[0];
            let stations = self.stations(name).unwrap_or_default().join(", ");
            let head = format!(
                "network {name} ({}, {} routes; stations {stations})",
                first.medium,
                routes.len()
            );
            if let Err(why) = &first.net {
                if routes
                    .iter()
                    .all(|(_, b)| b.net.as_ref().err() == Some(why))
                {
                    out.push(format!("{head}: no delay bound: {why}"));
                    continue;
                }
            }
            out.push(format!("{head}:"));
            // a large network's first routes, then the worst of the rest
            const SHOWN: usize = 12;
            let rest = &routes[routes.len().min(SHOWN)..];
            let mut more = None;
            if !rest.is_empty() {
                let unbounded = rest.iter().filter(|(_, b)| b.net.is_err()).count();
                let worst = rest
                    .iter()
                    .filter_map(|(_, b)| b.extra().ok())
                    .fold(f64::NEG_INFINITY, f64::max);
                more = Some(format!(
                    "  ... and {} more routes: {unbounded} without a bound{}",
                    rest.len(),
                    if worst.is_finite() {
                        format!(", the others at most {worst:.6} s beyond their own delay")
                    } else {
                        String::new()
                    }
                ));
            }
            for (to, b) in routes.iter().take(SHOWN) {
                let what = match &b.net {
                    Ok((w, how)) => format!(
                        "at most {:.6} s beyond its own delay ({how}: {w:.6} s, and the guard {:.6} s){}",
                        w + b.guard,
                        b.guard,
                        if b.loses { "; the medium loses frames" } else { "" }
                    ),
                    Err(why) => format!("no delay bound: {why}"),
                };
                out.push(format!("  {} -> {to}: {what}", b.from));
            }
            out.extend(more);
        }
        out
    }
}
