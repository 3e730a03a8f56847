//! Shared networks in a graph file (issue 29): their syntax and its
//! errors, and what the channel's emulation gives in `sim`.

use crate::graph::Graph;

const CAN: &str = include_str!("../../../launch/graphs/mrrc_manipulator_can.toml");

fn graph(src: &str) -> Result<Graph, String> {
    Graph::from_toml(&crate::kinds::builtin(), "can.toml", src, &[]).map_err(|e| e.to_string())
}

/// What a sink keeps of a simulated run: the channel's packet records.
#[derive(Default)]
struct Recs(Vec<crate::net::PacketRecord>);
impl crate::sim::SimSink for Recs {
    fn published(&mut self, _: &str, _: &str, _: &str, _: f64, _: &crate::msg::Envelope) {}
    fn refused(&mut self, _: &str, _: &str, _: &str) {}
    fn packets(&mut self, _: &str, r: &[crate::net::PacketRecord]) {
        self.0.extend_from_slice(r);
    }
}

fn with(old: &str, new: &str) -> String {
    assert!(CAN.contains(old), "{old}");
    CAN.replacen(old, new, 1)
}

#[test]
fn the_can_graph_declares_its_bus_and_the_routes_cross_it() {
    let g = graph(CAN).unwrap();
    let can = &g.networks["can"];
    assert_eq!(can.medium.name(), "can");
    assert_eq!(can.rate, 1e6);
    // the background period comes from [vars] load = 0.3
    match can.background[0].pattern {
        crate::net::medium::Pattern::Periodic { period, .. } => {
            assert!((period - 135.0 / 0.3e6).abs() < 1e-15)
        }
        ref p => panic!("{p:?}"),
    }
    // 2 ms of wall time at speed 10
    assert!((can.guard - 0.02).abs() < 1e-12);
    let net = g.node("net").unwrap();
    let routes = net.kind.spec().routes();
    assert_eq!(routes[0].net.as_ref().unwrap().priority, 5);
    assert_eq!(routes[1].net.as_ref().unwrap().network, "can");
    let ends: Vec<_> = routes
        .iter()
        .map(|r| crate::graph::network_ends::route_ends(&g.nodes, r))
        .collect();
    assert_eq!(ends[0], ("controller".into(), "plant".into()));
    assert_eq!(can.stations(&ends), vec!["controller", "ecu", "plant"]);
}

#[test]
fn bad_networks_are_named_with_file_line_and_field() {
    let cases = [
        (
            with("medium = \"can\"", "medium = \"token-ring\""),
            "networks.can.medium",
            "unknown medium",
        ),
        (
            with("network = \"can\"", "network = \"lin\""),
            "network",
            "no network \"lin\"",
        ),
        (
            with("rate = 1e6", "rate = 0.0"),
            "networks.can.rate",
            "must be > 0",
        ),
        (
            with("priority = 5", "priority = 5\nsplit = 2"),
            "split",
            "unknown field",
        ),
        (
            with("min_frame = 47", "min_frame = 47\nslot = 1e-3"),
            "networks.can.slot",
            "only a tdma or a wireless network",
        ),
        (
            with(
                "periodic = \"=135 / (1e6 * load)\"",
                "poisson = 10.0\nperiodic = 0.01",
            ),
            "background",
            "give one of",
        ),
        (
            with(
                "medium = \"can\"",
                "medium = \"tdma\"\nslot = 1e-3\nschedule = [\"plant\", \"nobody\"]",
            ),
            "networks.can.schedule",
            "no station nobody",
        ),
        (
            with(
                "[[nodes.net.routes]]\nfrom = \"plant/state\"",
                "[nodes.net2]\nkind = \"channel\"\n[[nodes.net2.routes]]\nfrom = \"plant/state\"",
            ),
            "networks.can",
            "one channel node must carry every route",
        ),
    ];
    for (src, field, words) in cases {
        let e = graph(&src).unwrap_err();
        assert!(e.contains("can.toml:"), "{e}");
        assert!(
            e.contains(field) && e.contains(words),
            "want {field} / {words}: {e}"
        );
    }
    // a route without a network has no frame fields
    let e = graph(&CAN.replacen("network = \"can\"\n", "", 1)).unwrap_err();
    assert!(e.contains("only a route that crosses a network"), "{e}");
}

/// In `sim` each delay is the configured one plus the bus's: the guard,
/// the frame's transmit time at 1 Mbit/s, and its wait behind the
/// background (priority 1) and the other route.
#[test]
fn in_sim_a_delay_is_the_configured_one_plus_the_bus() {
    use crate::sim::Simulator;
    let g = graph(&CAN.replace("duration = 120.0", "duration = 5.0")).unwrap();
    let mut sink = Recs::default();
    Simulator::new(&g).unwrap().run(5.0, &mut sink);
    let recs: Vec<_> = sink.0.iter().filter(|r| r.delivered.is_finite()).collect();
    assert!(recs.len() > 1500);
    let guard = g.networks["can"].guard;
    for r in &recs {
        let n = r.net.expect("a route on the bus");
        let configured = if r.route == 0 { 0.5 } else { 1.0 };
        let d = r.due - r.stamp;
        assert!(
            (d - (configured + guard + n.tx + n.queued)).abs() < 1e-9,
            "{r:?}"
        );
        // a wait is at most one background frame plus the other route's
        assert!(n.queued < 135e-6 + 1.6e-3, "{r:?}");
    }
    // and some frames did wait
    assert!(recs.iter().any(|r| r.net.unwrap().queued > 0.0));
}

const RADIO: &str = include_str!("../../../launch/graphs/avoid_four_coop_wireless.toml");

/// Over the radio, no frame arrives from farther than the radio's range,
/// and in range only collisions lose one (under 5 %): loss follows the
/// agents as they move (their states are the radios' positions).
#[test]
fn over_the_radio_loss_follows_the_distance_between_the_agents() {
    use crate::sim::{SimSink, Simulator};
    use std::collections::BTreeMap;
    let g = Graph::from_toml(
        &crate::kinds::builtin(),
        "radio.toml",
        &RADIO.replace("duration = 25.0", "duration = 12.0"),
        &[],
    )
    .unwrap();
    let range = match g.networks["radio"].radio() {
        Some(r) => r.radio.range(),
        None => panic!("a radio"),
    };
    assert!((range - 10f64.powf(42.0 / 35.0)).abs() < 1e-9);
    #[derive(Default)]
    struct Tap {
        pos: BTreeMap<String, Vec<(f64, f64, f64)>>,
        recs: Vec<crate::net::PacketRecord>,
    }
    impl SimSink for Tap {
        fn published(&mut self, _: &str, _: &str, key: &str, _: f64, e: &crate::msg::Envelope) {
            if let crate::msg::Body::State { q, .. } = &e.body {
                if key.ends_with("/state") && key.starts_with("agent") {
                    self.pos
                        .entry(key.trim_end_matches("/state").to_string())
                        .or_default()
                        .push((e.stamp, q[0], q[1]));
                }
            }
        }
        fn refused(&mut self, _: &str, _: &str, _: &str) {}
        fn packets(&mut self, _: &str, r: &[crate::net::PacketRecord]) {
            self.recs.extend_from_slice(r);
        }
    }
    let mut tap = Tap::default();
    Simulator::new(&g).unwrap().run(12.0, &mut tap);
    let routes = g.node("net").unwrap().kind.spec().routes();
    let at = |agent: &str, t: f64| {
        let v = &tap.pos[agent];
        let k = v.partition_point(|p| p.0 <= t).max(1) - 1;
        (v[k].1, v[k].2)
    };
    let (mut lost, mut arrived, mut in_range, mut collided) = (0, 0, 0, 0);
    let mut seen = std::collections::BTreeSet::new();
    // each frame once (a hold repeats the record of the sample it holds)
    for r in tap
        .recs
        .iter()
        .filter(|r| r.net.is_some() && seen.insert((r.route, r.seq)))
    {
        let route = &routes[r.route];
        let from = route.from.trim_end_matches("/state");
        let to = route.net.as_ref().unwrap().to_station.clone().unwrap();
        // where they were when it was sent
        let n = r.net.unwrap();
        let t = r.stamp + n.queued;
        assert!(n.queued < 0.1, "{r:?}");
        let (a, b) = (at(from, t), at(&to, t));
        let d = (a.0 - b.0).hypot(a.1 - b.1);
        let gone = n.lost.is_some();
        if gone {
            lost += 1;
        } else {
            arrived += 1;
            assert!(d < range + 0.5, "arrived from {d:.2} m: {r:?}");
        }
        // in range, a frame is lost only to a collision
        if d < range - 0.5 {
            in_range += 1;
            collided += usize::from(gone);
        }
    }
    assert!(
        collided * 20 < in_range,
        "{collided} of {in_range} frames in range lost"
    );
    assert!(
        lost > 100 && arrived > 1000,
        "{lost} lost, {arrived} arrived"
    );
}

/// Issue 29, item 5: a CAN bus with every frame's size declared gives each
/// route its worst case by response-time analysis, and no frame of the
/// simulated bus exceeds it; with the bus overfull the lower route has
/// none, and says why.
#[test]
fn a_can_route_never_waits_longer_than_its_response_time_bound() {
    use crate::sim::Simulator;
    let sized = CAN
        .replace("duration = 120.0", "duration = 5.0")
        .replacen("priority = 5", "priority = 5\nbits = 600", 1)
        .replacen("priority = 6", "priority = 6\nbits = 900", 1);
    for load in [0.3, 0.5] {
        let src = sized.replace("load = 0.3 ", &format!("load = {load} "));
        let g = graph(&src).unwrap();
        let b = g.net_bounds();
        let worst: Vec<f64> = ["controller/wave/rx", "plant/state/rx"]
            .iter()
            .map(|k| b.get(k).unwrap().net.as_ref().unwrap().0)
            .collect();
        // by hand at 0.3: the wave frame (600 us) waits for the state
        // frame (900 us) and three background frames (135 us each); the
        // state frame for two background frames and the wave frame
        if load == 0.3 {
            assert!((worst[0] - 1905e-6).abs() < 1e-12, "{worst:?}");
            assert!((worst[1] - 1770e-6).abs() < 1e-12, "{worst:?}");
        }
        let mut sink = Recs::default();
        Simulator::new(&g).unwrap().run(5.0, &mut sink);
        let mut seen = [0.0f64; 2];
        for r in sink.0.iter().filter(|r| r.delivered.is_finite()) {
            let n = r.net.unwrap();
            seen[r.route] = seen[r.route].max(n.queued + n.tx);
        }
        for i in 0..2 {
            assert!(
                seen[i] > 0.0 && seen[i] <= worst[i] + 1e-9,
                "load {load}: {seen:?} {worst:?}"
            );
        }
    }
    let g = graph(&sized.replace("load = 0.3 ", "load = 0.8 ")).unwrap();
    let state = g.net_bounds().get("plant/state/rx").unwrap();
    let e = state.net.as_ref().unwrap_err();
    assert!(e.contains("110.0 %"), "{e}");
    let lines = g.net_bounds().describe().join("\n");
    assert!(
        lines.contains("plant/state -> plant/state/rx: no delay bound"),
        "{lines}"
    );
    // without declared sizes there is none, and the route is named
    let g = graph(CAN).unwrap();
    let e = g
        .net_bounds()
        .extra(&g.node("net").unwrap().kind.spec().routes()[0])
        .unwrap_err();
    assert!(
        e.contains("declares no `bits`") && e.contains("network can"),
        "{e}"
    );
}

const SMMS: &str = include_str!("../../../launch/graphs/smms_free.toml");

/// Chapter 6's (6.3), K_d >= (T_mi + T_im)/2 K_p, with the uplinks on a
/// shared bus: the check adds the bus's worst case to the round trip and
/// refuses a K_d that only the configured delays would allow, naming the
/// condition; a bus that gives no bound refuses the graph naming the route.
#[test]
fn the_smms_round_trip_includes_what_the_bus_adds_at_most() {
    let uplink = "from = \"pd{i}/uplink\"                    # T_im\nper_index = { delay = [0.0465, 0.062] }";
    assert!(SMMS.contains(uplink));
    let on_bus = |medium: &str, kd: f64| {
        SMMS.replace(
            uplink,
            &format!("{uplink}\nnetwork = \"bus\"\nbits = 1000\npriority = 1"),
        )
        .replace(
            "[nodes.master]",
            &format!("[networks.bus]\nmedium = \"{medium}\"\nrate = 125e3\n\n[nodes.master]"),
        )
        .replace("kd = [0.3, 0.3, 0.3]", &format!("kd = [{kd}, {kd}, {kd}]"))
    };
    let g = graph(&on_bus("can", 0.3)).unwrap();
    // two 8 ms frames every 25 ms of equal priority: each may wait for the
    // other; the guard is 2 ms of wall time at speed 1
    let b = g.net_bounds().get("pd1/uplink/rx").unwrap();
    assert!((b.net.as_ref().unwrap().0 - 16e-3).abs() < 1e-12, "{b:?}");
    assert!((b.extra().unwrap() - 18e-3).abs() < 1e-12);
    // configured round trip of heli2: 0.124 s plus 3 sigma twice; K_p = 1
    let spec = g
        .node("master")
        .unwrap()
        .kind
        .get::<crate::kinds::smms::master::SmmsMasterSpec>()
        .unwrap();
    let trips = crate::kinds::smms::master::round_trips(spec, &g).unwrap();
    assert!(
        (trips[1] - (0.124 + 6.0 * 0.0007 + 0.018)).abs() < 1e-9,
        "{trips:?}"
    );
    // K_d = 0.07 holds without the bus (0.0641 needed), not with it (0.0731)
    graph(&SMMS.replace("kd = [0.3, 0.3, 0.3]", "kd = [0.07, 0.07, 0.07]")).unwrap();
    let e = graph(&on_bus("can", 0.07)).unwrap_err();
    assert!(e.contains("(6.3) heli2") && e.contains("kd"), "{e}");
    let e = graph(&on_bus("csma-cd", 0.3)).unwrap_err();
    assert!(
        e.contains("(6.3) needs a bound of slave heli1's round trip")
            && e.contains("route pd1/uplink -> pd1/uplink/rx crosses network bus (csma-cd)")
            && e.contains("2 sending stations"),
        "{e}"
    );
}

/// Issue 29, item 4: the bus's activity as a schedule plot's data. On a
/// CAN bus one station at most sends at a time, the background takes its
/// share `load` of the window, and every frame of a route shows as a
/// stretch of its station, from its last bit back by its transmit time.
#[test]
fn the_traced_bus_shows_who_sends_when() {
    use crate::msg::Body;
    use crate::sim::{SimSink, Simulator};
    #[derive(Default)]
    struct Sink {
        rows: Vec<(f64, Vec<f64>)>,
        recs: Vec<crate::net::PacketRecord>,
    }
    impl SimSink for Sink {
        fn published(&mut self, _: &str, _: &str, key: &str, _: f64, e: &crate::msg::Envelope) {
            if key != "net/can/activity" {
                return;
            }
            let Body::Fields { kind, fields } = &e.body else {
                panic!("{:?}", e.body)
            };
            assert_eq!(kind, "network_activity");
            self.rows
                .push((fields[0].values[0], fields[1].values.clone()));
        }
        fn refused(&mut self, _: &str, _: &str, _: &str) {}
        fn packets(&mut self, _: &str, r: &[crate::net::PacketRecord]) {
            self.recs.extend_from_slice(r);
        }
    }
    let g = graph(&CAN.replace("trace = [0.0, 0.03]", "trace = [0.0, 0.2]")).unwrap();
    let mut sink = Sink::default();
    // (the frames of the window are delivered after their routes' delays)
    Simulator::new(&g).unwrap().run(1.4, &mut sink);
    let rows = &sink.rows;
    assert!(rows.len() > 400, "{} rows", rows.len());
    assert!(rows.windows(2).all(|w| w[0].0 <= w[1].0));
    assert!(rows.iter().all(|r| r.0 <= 0.2 && r.1.len() == 3));
    // a bus: one sender at a time, and no collisions on CAN
    assert!(rows
        .iter()
        .all(|r| r.1.iter().all(|&l| l == 0.0 || l == 1.0) && r.1.iter().sum::<f64>() <= 1.0));
    // each station's stretches (two rows per change: before, after)
    let stretches = |s: usize| -> Vec<(f64, f64)> {
        let mut out = Vec::new();
        let mut from = None;
        for w in rows.chunks(2) {
            let (t, before, after) = (w[1].0, w[0].1[s], w[1].1[s]);
            if before == 0.0 && after == 1.0 {
                from = Some(t);
            } else if before == 1.0 && after == 0.0 {
                out.push((from.take().unwrap_or(0.0), t));
            }
        }
        out
    };
    // stations sorted by name: controller, ecu, plant; ecu at load 0.3
    let busy: f64 = stretches(1).iter().map(|(a, b)| b - a).sum();
    assert!(
        (busy / 0.2 - 0.3).abs() < 0.02,
        "ecu busy {busy} s in 0.2 s"
    );
    for (route, station) in [(0, 0), (1, 2)] {
        let mine = stretches(station);
        let frames: Vec<(f64, f64)> = sink
            .recs
            .iter()
            .filter(|r| r.route == route && r.delivered.is_finite())
            .map(|r| {
                let n = r.net.unwrap();
                // the network's finish is due minus the guard and the route's delay
                let finish = r.stamp + n.queued + n.tx;
                (finish - n.tx, finish)
            })
            .filter(|f| f.1 < 0.2 - 1e-9)
            .collect();
        assert!(frames.len() >= 30, "route {route}: {} frames", frames.len());
        for f in &frames {
            assert!(
                mine.iter()
                    .any(|m| (m.0 - f.0).abs() < 1e-9 && (m.1 - f.1).abs() < 1e-9),
                "route {route}: frame {f:?} not in the trace"
            );
        }
        assert_eq!(mine.len(), frames.len(), "route {route}");
    }
}
