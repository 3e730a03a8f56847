use crate::graph::realtime;
use crate::graph::*;
use crate::kinds::channel::ChannelSpec;

pub(crate) const MANIP: &str = r#"
[scenario]
name = "t"
duration = 10.0
speed = 10.0

[nodes.master]
kind = "master"
rate = 50.0
[[nodes.master.schedule]]
at = 0.0
q_d = [3.14, 3.14]

[nodes.controller]
kind = "controller"
law = "mrrc"
plant = "plant"
rate = 200.0
phase = 0.5
inputs = { reference = "master/reference", state = "plant/state/rx" }
b = 0.3
a_m = [-10.0, -10.0]
k_d = [4.0, 4.0]
k_m = [0.09, 0.09]
gamma = [2.0, 10.0]
delta = [2.0, 10.0]
sigma = [0.01, 0.0001]
alpha = [6.0, 25.0]

[nodes.plant]
kind = "plant"
model = "manipulator2"
rate = 200.0
inputs = { command = "controller/wave/rx" }
q0 = [-0.5, -0.785]

[nodes.net]
kind = "channel"
[[nodes.net.routes]]
from = "controller/wave"
delay = 0.5
[[nodes.net.routes]]
from = "plant/state"
delay = 1.0
"#;

fn err(src: &str, sets: &[&str]) -> String {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    Graph::from_toml(&crate::kinds::builtin(), "g.toml", src, &sets)
        .unwrap_err()
        .to_string()
}

#[test]
fn parses_the_manipulator_graph() {
    let g = Graph::from_toml(&crate::kinds::builtin(), "g.toml", MANIP, &[]).unwrap();
    assert_eq!(g.nodes.len(), 4);
    let net = g.node("net").unwrap();
    assert_eq!(net.outputs()[1].1, "plant/state/rx");
    assert_eq!(
        trace_origin(&g.nodes, "plant/state/rx").as_deref(),
        Some("plant/state")
    );
}

#[test]
fn stability_condition_is_checked_with_location() {
    let e = err(MANIP, &["controller.b=0.6"]);
    assert!(
        e.starts_with("--set controller.b=0.6: field `nodes.controller.b`"),
        "{e}"
    );
    assert!(e.contains("Theorem 3.3.1"), "{e}");
    let e2 = err(MANIP, &["nodes.controller.b=0.6"]);
    assert!(e2.contains("ρ = 0.5") && e2.contains("b = 0.6"), "{e2}");
    let src = MANIP.replace("b = 0.3", "b = 0.5");
    let e = err(&src, &[]);
    let line = src.lines().position(|l| l == "b = 0.5").unwrap() + 1;
    assert!(e.starts_with(&format!("g.toml:{line}:")), "{e}");
}

#[test]
fn unknown_model_and_fields_are_refused() {
    let e = err(&MANIP.replace("manipulator2", "quadrotor"), &[]);
    assert!(
        e.contains("field `nodes.plant.model`") && e.contains("unknown model \"quadrotor\""),
        "{e}"
    );
    let e = err(&MANIP.replace("q0 =", "qzero ="), &[]);
    assert!(
        e.contains("field `nodes.plant.qzero`: unknown field"),
        "{e}"
    );
    let e = err(&MANIP.replace("delay = 0.5", "delay = -0.5"), &[]);
    assert!(
        e.contains("routes[0].delay") && e.contains("negative"),
        "{e}"
    );
    let e = err(
        &MANIP.replace("\"plant/state/rx\"", "\"plant/stat/rx\""),
        &[],
    );
    assert!(
        e.contains("nodes.controller.inputs.state") && e.contains("no node or route publishes"),
        "{e}"
    );
    let e = err(&MANIP.replace("k_d = [4.0, 4.0]", "k_d = [4.0]"), &[]);
    assert!(
        e.contains("nodes.controller.k_d") && e.contains("1 entries"),
        "{e}"
    );
    let e = err(
        &MANIP.replace("a_m = [-10.0, -10.0]", "a_m = [-10.0, 1.0]"),
        &[],
    );
    assert!(e.contains("Hurwitz"), "{e}");
}

#[test]
fn compensator_can_be_switched_off() {
    let g = Graph::from_toml(
        &crate::kinds::builtin(),
        "g.toml",
        MANIP,
        &["controller.compensator=false".into()],
    )
    .unwrap();
    let m = g
        .node("controller")
        .unwrap()
        .kind
        .get::<crate::kinds::mrrc::MrrcSpec>();
    assert!(m.unwrap().params.compensator.is_none());
}

#[test]
fn teleop_graphs_parse_and_bad_impedance_designs_are_refused() {
    let src = include_str!("../../../launch/graphs/teleop_2dof_wall.toml");
    let g = Graph::from_toml(&crate::kinds::builtin(), "t2.toml", src, &[]).unwrap();
    // before any wave arrives the slave encodes with the master's b_free
    let mut slave = crate::node::build_logic(&g, "slave").unwrap();
    let state = crate::msg::Body::State {
        q: vec![0.0, -1.5],
        qd: vec![0.0, 0.0],
        w: vec![0.0, 0.0],
        b: vec![0.0, 0.0],
        f: vec![0.0, 0.0],
        e: 0.0,
        line: vec![],
    };
    slave
        .on_message(0.0, 1, &crate::msg::Envelope::new(0, "plant", 0.0, state))
        .unwrap();
    let mut out = Vec::new();
    slave.on_tick(0.0, &mut out);
    let b = out.iter().find_map(|e| match e {
        crate::node::Emit::Body {
            body: crate::msg::Body::TeleopWave { b, .. },
            ..
        } => Some(b.clone()),
        _ => None,
    });
    assert_eq!(
        b,
        Some(vec![0.8, 0.6]),
        "the slave starts from the master's b_free"
    );
    Graph::from_toml(
        &crate::kinds::builtin(),
        "t1.toml",
        include_str!("../../../launch/graphs/teleop_1dof_wall.toml"),
        &[],
    )
    .unwrap();
    let e = |set: &str| {
        Graph::from_toml(&crate::kinds::builtin(), "t2.toml", src, &[set.to_string()])
            .unwrap_err()
            .to_string()
    };
    let m = e("master.lambda_hat=[10.0, 7.0]");
    assert!(
        m.contains("nodes.master.lambda_hat") && m.contains("Λ̂ < Λ") && m.contains("5.20"),
        "{m}"
    );
    let m = e("master.b_free=[0.0, 0.6]");
    assert!(
        m.contains("nodes.master.b_free") && m.contains("must be > 0"),
        "{m}"
    );
    let m = e("master.b_cont=[12.0, 0.5]");
    assert!(
        m.contains("nodes.master.b_cont") && m.contains("b_cont[1] = 0.5 < b_free[1] = 0.6"),
        "{m}"
    );
    let m = e("master.impedance=wobbly");
    assert!(m.contains("unknown impedance mode"), "{m}");
    let m = e("slave.lambda=[10.0, 7.0]");
    assert!(m.contains("differs from the master's Λ"), "{m}");
    // a line of the file is named for errors written in it
    let bad = src.replace("b_free = [0.8, 0.6]", "b_free = [-0.8, 0.6]");
    let line = bad
        .lines()
        .position(|l| l.starts_with("b_free = [-0.8"))
        .unwrap()
        + 1;
    let m = Graph::from_toml(&crate::kinds::builtin(), "t2.toml", &bad, &[])
        .unwrap_err()
        .to_string();
    assert!(m.starts_with(&format!("t2.toml:{line}:")), "{m}");
}

/// A channel reads a key once, however many routes it feeds (the
/// N-agent sensing pattern: one agent's state to N - 1 routes), and
/// the key's publisher rings that one input. (With one input per route
/// only the first was rung and the others starved at 512 samples.)
#[test]
fn a_channel_reads_each_key_once() {
    let src = r#"
[scenario]
name = "t"
duration = 1.0
[nodes.a]
kind = "plant"
model = "mass1"
rate = 10.0
inputs = { command = "a/state/x" }
[nodes.net]
kind = "channel"
wake = "arrival"
[[nodes.net.routes]]
from = "a/state"
to = "a/state/x"
delay = 0.1
[[nodes.net.routes]]
from = "a/state"
to = "a/state/y"
delay = 0.2
"#;
    let g = Graph::from_toml(&crate::kinds::builtin(), "t.toml", src, &[]).unwrap();
    let r = g.event_readers_of("a/state");
    assert_eq!(r, vec![("net".to_string(), 0, 1)]);
    assert_eq!(g.max_fan_out(), 1);
}

/// A channel polls its inputs (and nobody rings it) exactly when every
/// route's delay leaves room for the lead, a batching window and the
/// margin at the run's speed, and no route has jitter or a hold.
#[test]
fn a_channel_polls_only_when_every_arrival_may_wait() {
    let g = |route: &str, speed: f64| {
        let src = format!(
            "[scenario]\nname = \"t\"\nduration = 1.0\nspeed = {speed}\n[nodes.a]\nkind = \"plant\"\nmodel = \"mass1\"\nrate = 10.0\ninputs = {{ command = \"a/state/rx\" }}\n[nodes.net]\nkind = \"channel\"\n[[nodes.net.routes]]\nfrom = \"a/state\"\n{route}\n"
        );
        Graph::from_toml(&crate::kinds::builtin(), "t.toml", &src, &[]).unwrap()
    };
    let polls = |g: &Graph| crate::node::polls_inputs(g.node("net").unwrap(), g.speed);
    // 8 ms of wall time are needed (2 lead + 4 window + 2 margin)
    assert!(polls(&g("delay = 0.1", 1.0)));
    assert!(
        polls(&g("delay = 0.1", 12.0)),
        "0.1 s at speed 12 is 8.3 ms of wall time"
    );
    assert!(!polls(&g("delay = 0.1", 13.0)));
    assert!(!polls(&g("delay = 0.005", 1.0)));
    assert!(!polls(&g(
        "delay = 0.1\njitter = { dist = \"normal\", sigma = 0.01 }",
        1.0
    )));
    assert!(!polls(&g("delay = 0.1\nhold_rate = 100.0", 1.0)));
    assert!(g("delay = 0.1", 1.0).event_readers_of("a/state").is_empty());
    assert_eq!(g("delay = 0.005", 1.0).event_readers_of("a/state").len(), 1);
    assert!(crate::node::polls_inputs(
        g("delay = 0.1", 1.0).node("net").unwrap(),
        1.0
    ));
    assert!(
        !crate::node::polls_inputs(g("delay = 0.1", 1.0).node("a").unwrap(), 1.0),
        "a periodic node never polls this way"
    );
}

/// Invalid graphs as data: every file of `tests/graphs/invalid/` must be
/// refused with the messages its `# expect:` lines give (and, with
/// `# expect-line: <prefix>`, located at the first line starting with
/// that prefix); `# set:` lines are `--set` overrides.
#[test]
fn invalid_graph_files_give_their_errors() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/graphs/invalid");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_none_or(|x| x != "toml") {
            continue;
        }
        let src = std::fs::read_to_string(&p).unwrap();
        let name = p.file_name().unwrap().to_string_lossy().to_string();
        let tag = |t: &str| -> Vec<String> {
            src.lines()
                .filter_map(|l| l.strip_prefix(t))
                .map(|x| x.trim().to_string())
                .collect()
        };
        let expects = tag("# expect:");
        assert!(!expects.is_empty(), "{name}: no `# expect:` line");
        let e = match Graph::from_toml(&crate::kinds::builtin(), &name, &src, &tag("# set:")) {
            Ok(_) => panic!("{name}: accepted"),
            Err(e) => e.to_string(),
        };
        for x in &expects {
            assert!(
                e.contains(x.as_str()),
                "{name}: error does not contain `{x}`:\n{e}"
            );
        }
        for prefix in tag("# expect-line:") {
            let line = src
                .lines()
                .position(|l| l.starts_with(&prefix))
                .unwrap_or_else(|| panic!("{name}: no line starts with {prefix}"))
                + 1;
            assert!(
                e.starts_with(&format!("{name}:{line}:")),
                "{name}: not at line {line}: {e}"
            );
        }
        n += 1;
    }
    assert!(n >= 10, "only {n} invalid graph files");
}

fn scale(sets: &[&str]) -> Graph {
    let src = include_str!("../../../launch/graphs/scale_helicopters.toml");
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    Graph::from_toml(&crate::kinds::builtin(), "scale.toml", src, &sets)
        .unwrap_or_else(|e| panic!("{e}"))
}

fn q0(g: &Graph, node: &str) -> Vec<f64> {
    g.node(node)
        .unwrap()
        .kind
        .get::<crate::kinds::plant::PlantSpec>()
        .unwrap()
        .q0
        .clone()
}

/// `split = 3` on the 64 helicopters' channel (128 routes, 128 source
/// keys): three channel nodes in its place, every route in exactly one
/// of them with its RNG identity (channel and index) and its delay,
/// the keys dealt out evenly, inputs renumbered, every reader still
/// fed; bad splits refused with their field.
#[test]
fn a_split_channel_becomes_parts_that_cover_its_routes_once() {
    let whole = scale(&[]);
    let g = scale(&["nodes.net.split=3"]);
    let net = whole
        .node("net")
        .unwrap()
        .kind
        .get::<ChannelSpec>()
        .unwrap();
    assert!(g.node("net").is_none());
    let mut seen = vec![0usize; net.routes.len()];
    let mut sizes = Vec::new();
    for j in 1..=3 {
        let n = g
            .node(&format!("net-{j}"))
            .unwrap_or_else(|| panic!("net-{j}"));
        let c = n.kind.get::<ChannelSpec>().unwrap();
        let p = c.part_of.as_ref().unwrap();
        assert_eq!((p.channel.as_str(), c.split), ("net", 1));
        assert_eq!(p.routes.len(), c.routes.len());
        for (r, &i) in c.routes.iter().zip(&p.routes) {
            assert_eq!(r, &net.routes[i], "route {i} changed in the part");
            seen[i] += 1;
        }
        // each of its keys read once, under its own input numbering
        let keys: Vec<String> = n.input_keys().into_iter().map(|(_, k)| k).collect();
        assert_eq!(keys, c.sources());
        sizes.push(c.routes.len());
    }
    assert!(seen.iter().all(|&k| k == 1), "{seen:?}");
    assert!(
        sizes.iter().max().unwrap() - sizes.iter().min().unwrap() <= 1,
        "{sizes:?}"
    );
    // the graph's producers are the same keys as before the split
    let keys = |g: &Graph| {
        producers(&g.nodes)
            .into_keys()
            .filter(|k| !k.ends_with("/energy"))
            .collect::<Vec<_>>()
    };
    assert_eq!(keys(&g), keys(&whole));
    for bad in [
        "nodes.net.split=0",
        "nodes.net.split=65",
        "nodes.net.split=129",
    ] {
        let e = Graph::from_toml(
            &crate::kinds::builtin(),
            "scale.toml",
            include_str!("../../../launch/graphs/scale_helicopters.toml"),
            &[bad.to_string()],
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("nodes.net.split"), "{bad}: {e}");
    }
}

/// The 64-agent template: 64 plants, 64 controllers, 128 routes with
/// the per-agent delays of their formulas, per-index overrides, and
/// `--set` on the variables and on one expanded node.
#[test]
fn sixty_four_agents_expand_with_their_own_parameters() {
    let g = scale(&[]);
    let count = |k: &str| g.nodes.iter().filter(|n| n.kind.name() == k).count();
    assert_eq!(
        (count("plant"), count("mrrc"), count("channel")),
        (64, 64, 1)
    );
    let net = g.node("net").unwrap().kind.get::<ChannelSpec>().unwrap();
    assert_eq!(net.routes.len(), 128);
    let r = net
        .routes
        .iter()
        .find(|r| r.from == "heli64/state")
        .unwrap();
    assert_eq!(r.to, "heli64/state/rx");
    assert_eq!(
        r.imp.delay,
        crate::net::DelayModel::Constant(0.50 + 0.005 * 63.0)
    );
    let w = net.routes.iter().find(|r| r.from == "ctl7/wave").unwrap();
    assert_eq!(
        w.imp.delay,
        crate::net::DelayModel::Constant(0.03 + 0.001 * 6.0)
    );
    let pi = std::f64::consts::PI;
    let q = q0(&g, "heli16");
    assert!((q[0] - (1.0 + (2.0 * pi * 16.0 / 64.0).cos())).abs() < 1e-15 && q[2] == 0.2);
    assert_eq!(q0(&g, "heli3"), vec![1.0, 0.9, 0.7, 0.0], "at.3 override");
    assert_eq!(
        g.node("ctl5").unwrap().input_key("state").as_deref(),
        Some("heli5/state/rx")
    );
    // natural order of the expanded nodes
    let names: Vec<&str> = g.nodes.iter().map(|n| n.name.as_str()).take(3).collect();
    assert_eq!(names, ["ctl1", "ctl2", "ctl3"]);
    assert!(g
        .describe()
        .contains("graph scale_helicopters: 130 nodes, 128 channel routes"));

    let g8 = scale(&["vars.n=8", "heli5.q0=[0.6, 0.9, -0.5, 0.0]"]);
    assert_eq!(g8.nodes.len(), 8 * 2 + 2);
    assert_eq!(q0(&g8, "heli5"), vec![0.6, 0.9, -0.5, 0.0]);
    assert_ne!(
        q0(&g8, "heli4"),
        vec![0.6, 0.9, -0.5, 0.0],
        "only heli5 changed"
    );
    // an override of a template changes every instance
    let gt = scale(&["vars.n=4", "nodes.ctl{i}.b=0.4"]);
    let b = |n: &str| {
        gt.node(n)
            .unwrap()
            .kind
            .get::<crate::kinds::mrrc::MrrcSpec>()
            .unwrap()
            .params
            .b
    };
    assert_eq!((b("ctl1"), b("ctl4")), (0.4, 0.4));
}

/// `[realtime]` is graph data: a node without its own gets the graph's,
/// a node's own table overrides field by field over the graph's, and the
/// resolved JSON carries both (every node process reads them from it).
#[test]
fn realtime_options_are_the_graphs_then_the_nodes() {
    let src = format!(
        "{MANIP}\n[realtime]\npolicy = \"fifo\"\nlock_memory = true\n"
    )
    .replace(
        "[nodes.master]\nkind = \"master\"\nrate = 50.0\n",
        "[nodes.master]\nkind = \"master\"\nrate = 50.0\nrealtime = { priority = 5, cpus = [1], spin_us = 30 }\n",
    );
    let reg = crate::kinds::builtin();
    let g = Graph::from_toml(&reg, "rt.toml", &src, &[]).unwrap();
    let ctl = g.realtime_of(g.node("controller").unwrap());
    assert_eq!(ctl.policy, realtime::RtPolicy::Fifo);
    assert_eq!(ctl.priority, 50, "fifo without a priority: 50");
    assert!(ctl.lock_memory);
    let m = g.realtime_of(g.node("master").unwrap());
    assert_eq!(
        (m.policy, m.priority, m.cpus.clone(), m.spin_us),
        (realtime::RtPolicy::Fifo, 5, vec![1], 30)
    );
    assert!(m.lock_memory, "the graph's, under the node's own");
    let back = Graph::from_json(&reg, &serde_json::to_string(&g).unwrap()).unwrap();
    assert_eq!(back.realtime_of(back.node("master").unwrap()), m);
    assert_eq!(back.realtime_of(back.node("controller").unwrap()), ctl);
    // nothing asked: the default scheduler, and nothing in the JSON
    let plain = Graph::from_toml(&reg, "p.toml", MANIP, &[]).unwrap();
    assert!(plain.realtime_of(plain.node("plant").unwrap()).is_default());
    assert!(!serde_json::to_string(&plain).unwrap().contains("realtime"));
}

/// `thread` places a node of a shared process: `"shared"` (the default:
/// ticked from the container's one timer where loops line up) or `"own"`;
/// anything else, or `thread` on a node with a process of its own, is
/// refused naming the field.
#[test]
fn a_composed_node_may_keep_a_thread_of_its_own() {
    let reg = crate::kinds::builtin();
    let with = |extra: &str| {
        MANIP.replace(
            "[nodes.master]\nkind = \"master\"\nrate = 50.0\n",
            &format!("[nodes.master]\nkind = \"master\"\nrate = 50.0\n{extra}\n"),
        )
    };
    let g = Graph::from_toml(
        &reg,
        "t.toml",
        &with("process = \"p\"\nthread = \"own\""),
        &[],
    )
    .unwrap();
    assert!(g.node("master").unwrap().own_thread);
    let back = Graph::from_json(&reg, &serde_json::to_string(&g).unwrap()).unwrap();
    assert!(back.node("master").unwrap().own_thread);
    let g = Graph::from_toml(&reg, "t.toml", &with("process = \"p\""), &[]).unwrap();
    assert!(!g.node("master").unwrap().own_thread);
    let e = Graph::from_toml(
        &reg,
        "t.toml",
        &with("process = \"p\"\nthread = \"mine\""),
        &[],
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("t.toml") && e.contains("thread") && e.contains("\"mine\""),
        "{e}"
    );
    let e = Graph::from_toml(&reg, "t.toml", &with("thread = \"own\""), &[])
        .unwrap_err()
        .to_string();
    assert!(e.contains("thread") && e.contains("shared process"), "{e}");
}

/// The graph-wide lookups made once per graph ([`crate::graph::EdgePorts`],
/// [`Graph::is_wave_output`]) answer as the per-route and per-node ones
/// they replace, for every route and node of every graph of
/// launch/graphs (and of formation_n at N = 64).
#[test]
fn graph_wide_port_lookups_answer_as_the_per_route_ones() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../launch/graphs");
    let mut graphs = Vec::new();
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "toml") {
            let src = std::fs::read_to_string(&p).unwrap();
            let name = p.file_name().unwrap().to_string_lossy().to_string();
            graphs.push((name, src, Vec::new()));
        }
    }
    let n64 = std::fs::read_to_string(dir.join("formation_n.toml")).unwrap();
    graphs.push(("formation_n 64".into(), n64, vec!["vars.n=64".to_string()]));
    let (mut routes, mut waves) = (0, 0);
    for (name, src, sets) in &graphs {
        let g = match Graph::from_toml(&crate::kinds::builtin(), name, src, sets) {
            Ok(g) => g,
            // (a graph of another crate's kinds: the Python node's)
            Err(e) if e.to_string().contains("unknown kind \"external\"") => continue,
            Err(e) => panic!("{name}: {e}"),
        };
        let ports = crate::graph::EdgePorts::of(&g);
        for e in g.routes() {
            assert_eq!(ports.input_port(&e), e.input_port(), "{name}: {}", e.path());
            assert_eq!(
                ports.output_port(&e),
                e.output_port(),
                "{name}: {}",
                e.path()
            );
            routes += 1;
        }
        for (i, n) in g.nodes.iter().enumerate() {
            let listed = n.kind.spec().wave_outputs();
            for (port, _) in n.outputs() {
                assert_eq!(
                    g.is_wave_output(i, &port),
                    listed.contains(&port),
                    "{name}: {}.{port}",
                    n.name
                );
                waves += usize::from(listed.contains(&port));
            }
        }
    }
    assert!(
        routes > 400 && waves > 100,
        "{routes} routes, {waves} wave outputs"
    );
}
