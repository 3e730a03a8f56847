//! Wave lines under time-varying delays and losses (`laws::passivity`), on
//! the Chapter 3 and Chapter 5 scenarios in `sim`: without a remedy (the
//! dissertation's plain hold, `remedy = "none"`) the stored energy goes
//! negative where the theory says it can (a growing delay, a hold that
//! replays a lost sample); with each remedy it never does; with a constant
//! delay a remedy changes nothing, which is why `energy-limit` is every
//! line's default.

use lagnet::graph::Graph;
use lagnet::sim::{KeepSeries, Simulator};
use serde_json::Value;
use std::collections::BTreeMap;

const SCENARIOS: &[(&str, &str)] = &[
    (
        "mrrc_manipulator",
        include_str!("../../launch/graphs/mrrc_manipulator.toml"),
    ),
    (
        "teleop_1dof_wall",
        include_str!("../../launch/graphs/teleop_1dof_wall.toml"),
    ),
    (
        "teleop_2dof_wall",
        include_str!("../../launch/graphs/teleop_2dof_wall.toml"),
    ),
];

const REMEDIES: &[&str] = &["tv-gain", "energy-limit"];

/// Metrics and the wave lines' certificates of one `sim` run.
fn run(src: &str, sets: &[String]) -> (Value, Value) {
    let g = Graph::from_toml(&lagnet::kinds::builtin(), "g.toml", src, sets)
        .unwrap_or_else(|e| panic!("{e}"));
    let mut s = Simulator::new(&g).unwrap();
    let mut k = KeepSeries::default();
    s.run(g.duration, &mut k);
    assert!(k.refused.is_empty(), "{:?}", k.refused);
    let reports: BTreeMap<String, Value> = s.finish(&mut k).into_iter().collect();
    let m = lagnet::kinds::builtin()
        .compute_metrics(g.metrics.as_ref().unwrap(), &g, &k.series)
        .unwrap();
    (m, g.wave_line_report(&reports))
}

/// The nominal delay of each route of the scenario's channel `net`.
fn delays(src: &str) -> Vec<f64> {
    let g = Graph::from_toml(&lagnet::kinds::builtin(), "g.toml", src, &[]).unwrap();
    let c = g
        .node("net")
        .and_then(|n| n.kind.get::<lagnet::kinds::channel::ChannelSpec>())
        .unwrap();
    c.routes.iter().map(|r| r.imp.delay.max_delay()).collect()
}

/// `--set`s putting `f(route index, nominal delay)` on every route.
fn on_every_route(src: &str, f: impl Fn(usize, f64) -> String) -> Vec<String> {
    delays(src)
        .iter()
        .enumerate()
        .map(|(i, d)| format!("net.routes.{i}.{}", f(i, *d)))
        .collect()
}

fn with_remedy(mut sets: Vec<String>, remedy: &str) -> Vec<String> {
    sets.push(format!("passivity.remedy=\"{remedy}\""));
    sets
}

fn lines(p: &Value) -> &Vec<Value> {
    p["lines"].as_array().unwrap()
}

fn min_stored(p: &Value) -> f64 {
    lines(p)
        .iter()
        .map(|l| l["min_stored"].as_f64().unwrap())
        .fold(f64::INFINITY, f64::min)
}

/// A sinusoidal delay T0 + 0.5 T0 sin(2 pi 0.1 t) on both lines of every
/// scenario: the plain hold replays samples while T grows and the lines go
/// active; both remedies keep every line passive, and they had to act.
#[test]
fn a_sinusoidal_delay_makes_the_lines_active_unless_a_remedy_runs() {
    for (name, src) in SCENARIOS {
        let sine = on_every_route(src, |i, d| {
            format!(
                "delay={{model=\"sine\",base={d},amplitude={},frequency={}}}",
                0.5 * d,
                [0.1, 0.07][i % 2]
            )
        });
        let (_, plain) = run(src, &with_remedy(sine.clone(), "none"));
        assert_eq!(plain["passive"], false, "{name}: {plain}");
        assert!(min_stored(&plain) < -1e-3, "{name}: {}", min_stored(&plain));
        for r in REMEDIES {
            let (_, p) = run(src, &with_remedy(sine.clone(), r));
            assert_eq!(p["passive"], true, "{name} {r}: {p}");
            for l in lines(&p) {
                assert!(l["min_stored"].as_f64().unwrap() >= -l["epsilon"].as_f64().unwrap());
                assert!(l["dissipated"].as_f64().unwrap() > 0.0, "{name} {r}: {l}");
                // the receiver measured the delay it was never told
                let d = &l["delay"];
                assert!(d["max"].as_f64().unwrap() > d["min"].as_f64().unwrap() * 2.5);
                assert!(d["max_rate"].as_f64().unwrap() > 0.01, "{name}: {d}");
            }
        }
    }
}

/// 20 % Bernoulli loss on both lines: every receiver counts the missing
/// samples from the sequence numbers, and with a remedy no replayed sample
/// returns energy that did not arrive.
#[test]
fn losses_are_counted_and_a_remedy_never_replays_energy() {
    for (name, src) in SCENARIOS {
        let lossy = on_every_route(src, |_, _| "loss={model=\"bernoulli\",p=0.2}".into());
        let (_, plain) = run(src, &with_remedy(lossy.clone(), "none"));
        for l in lines(&plain) {
            let (got, missing) = (
                l["received"].as_f64().unwrap(),
                l["missing"].as_f64().unwrap(),
            );
            let rate = missing / (got + missing);
            assert!((rate - 0.2).abs() < 0.02, "{name}: loss rate {rate}");
        }
        // the plain hold repeats a sample when the next is lost: in the
        // Chapter 3 lines that can return more than the lost one carried
        if *name == "mrrc_manipulator" {
            assert!(min_stored(&plain) < 0.0, "{plain}");
        }
        for r in REMEDIES {
            let (_, p) = run(src, &with_remedy(lossy.clone(), r));
            assert_eq!(p["passive"], true, "{name} {r}: {p}");
        }
    }
}

/// Normal jitter with reordering: the older samples that arrive after a
/// newer one are counted and dropped by a remedy, and the line stays
/// passive.
#[test]
fn reordered_samples_are_counted_and_the_line_stays_passive() {
    let (_, src) = SCENARIOS[0];
    let sets = on_every_route(src, |_, _| {
        "jitter={dist=\"normal\",sigma=0.01}".to_string()
    });
    let mut sets = sets;
    sets.extend(on_every_route(src, |_, _| "order=\"reorder\"".to_string()));
    for r in REMEDIES {
        let (_, p) = run(src, &with_remedy(sets.clone(), r));
        assert_eq!(p["passive"], true, "{r}: {p}");
        for l in lines(&p) {
            assert!(l["out_of_order"].as_u64().unwrap() > 100, "{l}");
        }
    }
}

/// A remedy must not act when nothing is wrong: with the scenarios' own
/// constant delays every metric is the same with and without it (and with
/// what the graph file says).
#[test]
fn with_constant_delays_a_remedy_changes_no_result() {
    fn numbers(v: &Value, out: &mut Vec<f64>) {
        match v {
            Value::Number(n) => out.push(n.as_f64().unwrap()),
            Value::Array(a) => a.iter().for_each(|x| numbers(x, out)),
            Value::Object(m) => m.values().for_each(|x| numbers(x, out)),
            _ => {}
        }
    }
    for (name, src) in SCENARIOS {
        let (m0, p0) = run(src, &with_remedy(vec![], "none"));
        assert_eq!(p0["passive"], true, "{name}: {p0}");
        let mut a = Vec::new();
        numbers(&m0, &mut a);
        // what the file says (its [passivity]: energy-limit, the default,
        // or the plain hold the teleoperation graphs keep) reaches every line
        let said = Graph::from_toml(&lagnet::kinds::builtin(), "g.toml", src, &[])
            .unwrap()
            .passivity;
        let (_, pd) = run(src, &[]);
        assert!(
            lines(&pd).iter().all(|l| l["remedy"] == said.as_str()),
            "{name}: the graph's remedy {}: {pd}",
            said.as_str()
        );
        for r in REMEDIES.iter().chain(&[""]) {
            let sets = if r.is_empty() {
                vec![]
            } else {
                with_remedy(vec![], r)
            };
            let (m, p) = run(src, &sets);
            let mut b = Vec::new();
            numbers(&m, &mut b);
            assert_eq!(a, b, "{name} {r}: the metrics changed");
            for l in lines(&p) {
                assert_eq!(l["dissipated"].as_f64(), Some(0.0), "{name} {r}: {l}");
            }
        }
    }
}

/// The graph-level default and a per-node override: `[passivity] remedy`
/// reaches every wave line; `passivity = ...` on a node wins for its lines.
#[test]
fn the_graph_default_and_a_node_override_pick_the_remedy() {
    let (_, src) = SCENARIOS[0];
    let g = Graph::from_toml(
        &lagnet::kinds::builtin(),
        "g.toml",
        src,
        &[
            "passivity.remedy=\"tv-gain\"".into(),
            "plant.passivity=\"energy-limit\"".into(),
        ],
    )
    .unwrap();
    let got: Vec<(String, &str)> = g
        .wave_lines()
        .iter()
        .map(|l| (l.receiver.clone(), l.remedy.as_str()))
        .collect();
    assert_eq!(
        got,
        [
            ("controller".to_string(), "tv-gain"),
            ("plant".to_string(), "energy-limit")
        ]
    );
    let err = Graph::from_toml(
        &lagnet::kinds::builtin(),
        "g.toml",
        src,
        &["plant.passivity=\"zero\"".into()],
    )
    .unwrap_err();
    assert!(err.to_string().contains("unknown remedy \"zero\""), "{err}");
    // a time-varying delay without a remedy is warned about, with one it is not
    let sine = "net.routes.0.delay={model=\"sine\",base=0.5,amplitude=0.2,frequency=0.1}";
    let g = Graph::from_toml(
        &lagnet::kinds::builtin(),
        "g.toml",
        src,
        &[sine.into(), "passivity.remedy=\"none\"".into()],
    )
    .unwrap();
    let w = g.warnings();
    assert_eq!(w.len(), 1, "{w:?}");
    assert!(w[0].contains("routes[0]") && w[0].contains("sine"), "{w:?}");
    let g = Graph::from_toml(
        &lagnet::kinds::builtin(),
        "g.toml",
        src,
        &[sine.into(), "passivity.remedy=\"energy-limit\"".into()],
    )
    .unwrap();
    assert!(g.warnings().is_empty());
    // nothing said (the file without its [passivity]): every line has
    // energy-limit, and nothing is warned about
    let silent = src.replace("[passivity]\nremedy = \"energy-limit\"\n", "");
    assert_ne!(silent, src, "the file says its remedy");
    let g = Graph::from_toml(&lagnet::kinds::builtin(), "g.toml", &silent, &[sine.into()]).unwrap();
    assert!(g
        .wave_lines()
        .iter()
        .all(|l| l.remedy.as_str() == "energy-limit"));
    assert!(g.warnings().is_empty());
}
