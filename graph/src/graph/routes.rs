//! The network's routes as edges of the graph. A route takes what is
//! published on one key and delivers it, delayed and impaired, on another;
//! the node that carries it is a network node (a kind whose spec has
//! routes, [`crate::kind::KindSpec::routes`]). Everything that needs a
//! route's delay, jitter, loss or hold (deadlines, staleness bounds, the
//! design rules, metrics, the summary, the bridges between hosts) asks the
//! graph here, by the key the route delivers on, and never looks into the
//! carrying kind's spec.

use super::model::{Graph, NodeSpec, RouteIndex};
use crate::net::route::Route;
use crate::net::Impairments;
use std::collections::BTreeMap;
use std::sync::OnceLock;

/// A route in its graph: the node that carries it and its index there.
#[derive(Debug, Clone, Copy)]
pub struct Edge<'a> {
    pub node: &'a NodeSpec,
    /// The route's index among its node's routes (`routes[i]`, output
    /// port `route<i>`).
    pub index: usize,
    pub route: &'a Route,
}

impl<'a> Edge<'a> {
    pub fn from(&self) -> &'a str {
        &self.route.from
    }
    pub fn to(&self) -> &'a str {
        &self.route.to
    }
    pub fn imp(&self) -> &'a Impairments {
        &self.route.imp
    }
    /// The carrying node's input port that reads the route's `from` key.
    pub fn input_port(&self) -> Option<String> {
        self.node
            .input_keys()
            .into_iter()
            .find(|(_, k)| *k == self.route.from)
            .map(|(p, _)| p)
    }
    /// The carrying node's output port that publishes on the route's `to`.
    pub fn output_port(&self) -> Option<String> {
        self.node
            .outputs()
            .into_iter()
            .find(|(_, k)| *k == self.route.to)
            .map(|(p, _)| p)
    }
    /// Where the graph file configures it: `<node>.routes[<i>]`.
    pub fn path(&self) -> String {
        format!("{}.routes[{}]", self.node.name, self.index)
    }
}

/// The ports of every route's carrying node, by the keys its routes read
/// and deliver: [`Edge::input_port`] and [`Edge::output_port`] for all
/// routes at once. Each of those lists its node's ports per call, so
/// asking them for every route of a channel of R routes lists R ports R
/// times (at N = 1024 a summary spent 4 M string formats on it).
pub struct EdgePorts {
    /// (node, key) -> port, the first port on that key as the edge's own
    /// lookups find it.
    inputs: std::collections::HashMap<(String, String), String>,
    outputs: std::collections::HashMap<(String, String), String>,
}

impl EdgePorts {
    pub fn of(g: &Graph) -> Self {
        let (mut inputs, mut outputs) = (
            std::collections::HashMap::new(),
            std::collections::HashMap::new(),
        );
        for node in g
            .nodes
            .iter()
            .filter(|n| !n.kind.spec().routes().is_empty())
        {
            for (p, k) in node.input_keys() {
                inputs.entry((node.name.clone(), k)).or_insert(p);
            }
            for (p, k) in node.outputs() {
                outputs.entry((node.name.clone(), k)).or_insert(p);
            }
        }
        EdgePorts { inputs, outputs }
    }
    /// [`Edge::input_port`].
    pub fn input_port(&self, e: &Edge<'_>) -> Option<String> {
        self.inputs
            .get(&(e.node.name.clone(), e.route.from.clone()))
            .cloned()
    }
    /// [`Edge::output_port`].
    pub fn output_port(&self, e: &Edge<'_>) -> Option<String> {
        self.outputs
            .get(&(e.node.name.clone(), e.route.to.clone()))
            .cloned()
    }
}

impl RouteIndex {
    pub fn of(nodes: &[NodeSpec]) -> Self {
        let mut into = BTreeMap::new();
        for (n, node) in nodes.iter().enumerate() {
            for (i, r) in node.kind.spec().routes().iter().enumerate() {
                // wiring refuses a key published twice; the first wins here
                into.entry(r.to.clone()).or_insert((n, i));
            }
        }
        Self {
            into,
            published: OnceLock::new(),
        }
    }

    /// Who publishes each key outside the networks: (node index, port).
    fn published<'s>(&'s self, nodes: &[NodeSpec]) -> &'s BTreeMap<String, (usize, String)> {
        self.published.get_or_init(|| {
            let mut m = BTreeMap::new();
            for (i, n) in nodes.iter().enumerate().filter(|(_, n)| !is_network(n)) {
                for (port, key) in n.outputs() {
                    // wiring refuses a key published twice; the first wins here
                    m.entry(key).or_insert((i, port));
                }
            }
            m
        })
    }

    /// The node (index among `nodes`) and port that publish `key`, if a
    /// node outside the networks does.
    pub fn publisher<'s>(&'s self, nodes: &[NodeSpec], key: &str) -> Option<(usize, &'s str)> {
        self.published(nodes)
            .get(key)
            .map(|(i, port)| (*i, port.as_str()))
    }

    /// The route delivering on `key` among `nodes` (those it was built of).
    pub fn into_key<'a>(&self, nodes: &'a [NodeSpec], key: &str) -> Option<Edge<'a>> {
        let &(n, i) = self.into.get(key)?;
        let node = &nodes[n];
        Some(Edge {
            node,
            index: i,
            route: &node.kind.spec().routes()[i],
        })
    }

    /// The routes crossed on the way to `key`, last hop first.
    pub fn chain<'a>(&self, nodes: &'a [NodeSpec], key: &str) -> Result<Vec<&'a Route>, String> {
        let mut key = key;
        let mut hops = Vec::new();
        for _ in 0..=self.into.len() {
            let Some(e) = self.into_key(nodes, key) else {
                return Ok(hops);
            };
            hops.push(e.route);
            key = e.from();
        }
        Err(format!("the routes into {key} form a loop"))
    }

    /// Follow routes back from `key` to the key a node that is not a
    /// network node publishes. `None` when no such node publishes where the
    /// routes lead, or for a loop of routes.
    pub fn origin(&self, nodes: &[NodeSpec], key: &str) -> Option<String> {
        let mut key = key;
        for _ in 0..=self.into.len() {
            match self.into_key(nodes, key) {
                Some(e) => key = e.from(),
                None => {
                    return self
                        .publisher(nodes, key)
                        .is_some()
                        .then(|| key.to_string());
                }
            }
        }
        None
    }
}

/// The routes a message crosses on its way to `key`, from the last hop
/// back to the first (through any number of network nodes); none for a key
/// that no route delivers. Err: routes that feed each other in a loop.
/// For checks that run before the graph is whole; a [`Graph`] answers
/// [`Graph::routes_into`].
pub fn routes_into<'a>(nodes: &'a [NodeSpec], key: &str) -> Result<Vec<&'a Route>, String> {
    RouteIndex::of(nodes).chain(nodes, key)
}

/// The delay from a key's producer to `key` when every route on the way
/// is an exact delay line ([`Impairments::exact_delay`]), summed; 0 for a
/// key no route delivers. Err: which route is not exact, and why.
pub fn exact_delay_to(nodes: &[NodeSpec], key: &str) -> Result<f64, String> {
    exact_delay_of(&routes_into(nodes, key)?)
}

fn exact_delay_of(hops: &[&Route]) -> Result<f64, String> {
    hops.iter().try_fold(0.0, |total, r| {
        if let Some(net) = &r.net {
            return Err(format!(
                "route {} -> {}: it crosses network {}, whose delay emerges from the traffic",
                r.from, r.to, net.network
            ));
        }
        r.imp
            .exact_delay()
            .map(|d| total + d)
            .map_err(|why| format!("route {} -> {}: {why}", r.from, r.to))
    })
}

/// The message declared for what arrives on `key` ([`KindSpec::output_message`]
/// of its publisher's port, followed back through the routes that deliver
/// it); `None` when its publisher declares nothing.
///
/// [`KindSpec::output_message`]: crate::kind::KindSpec::output_message
pub fn message_on(nodes: &[NodeSpec], key: &str) -> Option<crate::msg::MessageDecl> {
    let index = RouteIndex::of(nodes);
    let mut key = key.to_string();
    for _ in 0..=nodes.len() {
        if let Some(e) = index.into_key(nodes, &key) {
            key = e.from().to_string();
            continue;
        }
        return nodes.iter().find_map(|n| {
            let (port, _) = n.outputs().into_iter().find(|(_, k)| *k == key)?;
            n.kind.spec().output_message(&port)
        });
    }
    None
}

/// Is `n` a network node (does it carry routes)?
pub fn is_network(n: &NodeSpec) -> bool {
    !n.kind.spec().routes().is_empty()
}

impl Graph {
    fn route_index(&self) -> &RouteIndex {
        self.routes.get_or_init(|| RouteIndex::of(&self.nodes))
    }

    /// The route that delivers on `key`, if one does.
    pub fn route_into(&self, key: &str) -> Option<Edge<'_>> {
        self.route_index().into_key(&self.nodes, key)
    }

    /// Every route of the graph, node by node, each node's in order.
    pub fn routes(&self) -> impl Iterator<Item = Edge<'_>> {
        self.nodes.iter().flat_map(|node| {
            node.kind
                .spec()
                .routes()
                .iter()
                .enumerate()
                .map(move |(index, route)| Edge { node, index, route })
        })
    }

    /// The routes a message crosses on its way to `key`, last hop first
    /// (see [`routes_into`]).
    pub fn routes_into(&self, key: &str) -> Result<Vec<&Route>, String> {
        self.route_index().chain(&self.nodes, key)
    }

    /// The delay bounds of the routes that cross a shared network
    /// ([`super::net_bounds`]).
    pub fn net_bounds(&self) -> &super::net_bounds::NetBounds {
        self.net_bounds
            .get_or_init(|| super::network_ends::net_bounds(&self.nodes, &self.networks))
    }

    /// The routes that read `key`, in graph order.
    pub fn routes_from<'a>(&'a self, key: &'a str) -> impl Iterator<Item = Edge<'a>> {
        self.routes().filter(move |e| e.from() == key)
    }

    /// The summed delay of the routes into `key` when every one is an
    /// exact delay line (see [`exact_delay_to`]).
    pub fn exact_delay_to(&self, key: &str) -> Result<f64, String> {
        exact_delay_of(&self.routes_into(key)?)
    }

    /// The key whose publisher made what arrives on `key`, followed back
    /// through every route on the way (itself when no route delivers it);
    /// `None` if no node but a network node publishes it.
    pub fn origin_of(&self, key: &str) -> Option<String> {
        self.route_index().origin(&self.nodes, key)
    }

    /// [`Graph::publisher_of`], the node by its index.
    pub fn publisher_index_of(&self, key: &str) -> Option<(usize, &str)> {
        self.route_index().publisher(&self.nodes, key)
    }

    /// The node and port that publish `key`, if a node outside the
    /// networks does.
    pub fn publisher_of(&self, key: &str) -> Option<(&NodeSpec, &str)> {
        self.route_index()
            .publisher(&self.nodes, key)
            .map(|(i, port)| (&self.nodes[i], port))
    }
}
