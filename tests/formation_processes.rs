//! Chapter 4 end to end, as real processes: the four vehicles of Section
//! 4.4 (eight processes and the recorder), each with its own delays in the
//! channel, against the same graph in `sim`.

use lagnet_tests::*;

fn final_q(s: &serde_json::Value, i: usize) -> Vec<f64> {
    vec_of(&s["metrics"]["agents"][i]["final_q"])
}

fn distance(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).powi(2))
        .sum::<f64>()
        .sqrt()
}

/// Fig. 4.4 for 40 s: the run's vehicles end where the simulator's do,
/// every process exits cleanly and nothing of the run is left behind.
/// Speed 2: five 200 Hz loops at 400 Hz of wall time leave the two cores
/// room for the rest of the test suite.
///
/// A run applies each message at the tick `sim` applies it at unless the
/// message came too late for it (the channel's process descheduled past
/// its sending lead; late ticks alone change nothing, a late tick still
/// applies what was due by its time). With no message applied late the
/// run is `sim`, bit for bit. With some, the run is held to what the
/// proof allows it: (4.21) along the run within the tolerance widened by
/// the lateness the nodes measured (`laws::formation::identity_4_21`),
/// and the formation reached (final errors < 0.2 m; `sim` ends at 3-13
/// cm after 40 s). A fixed bound on the distance to `sim` is not one: a
/// single 15 ms stall while the first returning wave's step passes moves
/// a vehicle's end by ~0.1 m (seen on CI, `late` > 0).
#[test]
fn formation_runs_as_processes_like_in_sim() {
    let _l = graph_lock();
    let (dr, ds) = (scratch("formation-run"), scratch("formation-sim"));
    let g = graph("formation_static.toml");
    let common = ["--duration", "40", "--speed", "2"];
    let stalled = run_and_sim(&g, (&dr, &ds), &common);
    let r = summary(&dr);
    assert_eq!(r["status"], "ok");
    assert_graph_processes(&r);
    // eight nodes (the evaluator included) and the recorder, which missed nothing
    assert_eq!(r["nodes"].as_array().unwrap().len(), 9);
    assert_eq!(r["recording"]["missed"], 0, "{}", r["recording"]);
    assert_eq!(r["timing"]["dropped"], 0, "{}", r["timing"]);
    the_run_is_sim_or_within_its_lateness(&dr, &ds, stalled.as_deref());
    assert_clean(r["run_id"].as_str().unwrap());
    fig_4_4_has_heading_marks_and_the_trapezoid(&ds.join("plots/fig4_4_xy.svg"));
}

/// `lagnet run` of graph `g` into `dr`, then `lagnet sim` of it into `ds`,
/// both with `args`; each must succeed. The run is made again (at most
/// twice) while it measured the host rather than the law:
/// - a node missed more than 5 % of its deadlines (CI: the hypervisor
///   took 6.9 s of a 20 s run, every loop missed 21-23 % of its ticks,
///   and the vehicles ended 0.17-0.46 m from the formation);
/// - or a sample was held more than 3 periods of its reader. A wave
///   applied late is a wave the receiver did not have for its tick, and
///   the energy-limit remedy outputs what the line's energy allows
///   instead: nothing, on a line whose delay was constant until then
///   (docs/passivity.md, "what it costs where it acts"). The waves the
///   vehicle missed are not made up afterwards, so its end moves with how
///   long the host held the channel off its CPU (CI,
///   2026-12-25: every route's samples held 6-7 periods at t = 5.68 s
///   with no deadline missed beyond 5 %; the coordinator's line to vehicle
///   1 withheld 35.9 J, and vehicle 1 ended 0.237 m from its slot, `sim`
///   3.6 mm; earlier a 15 ms stall (3 periods) moved an end by ~0.1 m).
///
/// Late samples by the dozen, each held a period or two, are what the
/// checks below allow for and are not run again.
///
/// Returns why the last run still stalled, if it did: the host was
/// starved through three runs (CI's emulation, 2026-12-25: the hypervisor
/// took 2.6 s, then 12.7 s of the CPUs' time in 10 s runs; samples held
/// 11-42 periods). Such a run is still checked for what the law
/// guarantees whatever the timing (below), not for where it ends.
fn run_and_sim(
    g: &str,
    (dr, ds): (&std::path::Path, &std::path::Path),
    args: &[&str],
) -> Option<String> {
    let stalled = Stalled {
        late: u64::MAX,
        held: 3.0,
        missed: 0.05,
    };
    let s = run_ok_unless(g, dr, args, stalled);
    let out = run(&[&["sim", g, "--out", ds.to_str().unwrap()][..], args].concat());
    assert!(out.status.success(), "lagnet sim failed");
    stalled.why(&s)
}

/// The run in `dr` against `sim`'s run of the same graph in `ds`, as the
/// test above says: every series as `sim`'s, row for row, until the first
/// sample that came late (bit for bit to the end when none did); then
/// (4.21) within the tolerance its measured lateness widens; and the
/// formation reached, unless the host `stalled` the run (why, if it did).
fn the_run_is_sim_or_within_its_lateness(
    dr: &std::path::Path,
    ds: &std::path::Path,
    stalled: Option<&str>,
) {
    let (r, s) = (summary(dr), summary(ds));
    let files = [
        "coord.monitor.csv",
        "errors.errors.csv",
        "vehicle1.state.csv",
        "vehicle2.state.csv",
        "vehicle3.state.csv",
        "vehicle4.state.csv",
    ];
    let (until, rows) = assert_same_as_sim_until_late(dr, ds, &files);
    eprintln!("{rows} rows as in sim, until t = {until} s");
    for i in 0..4 {
        let (a, b) = (final_q(&r, i), final_q(&s, i));
        if until.is_infinite() {
            assert_eq!(a, b, "vehicle {}: nothing was late", i + 1);
        }
        eprintln!("vehicle {}: {:.2e} m from sim", i + 1, distance(&a, &b));
        let m = &r["metrics"]["agents"][i];
        let end = m["final_position_error"].as_f64().unwrap();
        match stalled {
            None => assert!(end < 0.2, "{m}"),
            Some(why) => eprintln!(
                "vehicle {}: {end:.3} m from its slot, not held to 0.2 m: the host stalled all three runs ({why})",
                i + 1
            ),
        }
        // the proof's identity (4.21) along the real run, with real
        // sampling phases and late ticks, within the sampled loop's
        // tolerance (the records' largest spacing enters it, and the
        // lateness of any message applied late)
        if until.is_infinite() {
            assert_eq!(m["identity_4_21_lateness_s"], 0.0, "{m}");
        }
        let (v, tol) = (
            m["identity_4_21_max_violation"].as_f64(),
            m["identity_4_21_tolerance"].as_f64(),
        );
        assert!(v.zip(tol).is_some_and(|(v, t)| v <= t), "{m}");
    }
}

/// Fig. 4.4 as printed: a triangle per vehicle every 0.5 s pointing along
/// its heading, and the desired trapezoid in grey. Read back from the SVG:
/// 40 s give 80 marks per vehicle; vehicle 1's first mark (q0 = [1, 3,
/// 0.5]) points at 0.5 rad (the axes are equal, so the drawn angle is the
/// heading, to the pixel rounding); the grey outline has the 4 vertices
/// and the closing one.
fn fig_4_4_has_heading_marks_and_the_trapezoid(svg: &std::path::Path) {
    let text = std::fs::read_to_string(svg).unwrap();
    let attr = |el: &str, name: &str| -> String {
        let at = el.find(&format!(" {name}=\"")).unwrap() + name.len() + 3;
        el[at..at + el[at..].find('"').unwrap()].to_string()
    };
    let points = |el: &str| -> Vec<(f64, f64)> {
        attr(el, "points")
            .split_whitespace()
            .map(|p| {
                let (x, y) = p.split_once(',').unwrap();
                (x.parse().unwrap(), y.parse().unwrap())
            })
            .collect()
    };
    let polygons: Vec<&str> = text.split("<polygon").skip(1).collect();
    let blue: Vec<&&str> = polygons
        .iter()
        .filter(|p| attr(p, "fill") == "#1F77B4")
        .collect();
    assert_eq!(polygons.len(), 4 * 80, "marks in {}", svg.display());
    assert_eq!(blue.len(), 80);
    let tri = points(blue[0]);
    let c = (
        tri.iter().map(|p| p.0).sum::<f64>() / 3.0,
        tri.iter().map(|p| p.1).sum::<f64>() / 3.0,
    );
    let tip = tri
        .iter()
        .max_by(|a, b| {
            let d = |p: &&(f64, f64)| (p.0 - c.0).hypot(p.1 - c.1);
            d(a).total_cmp(&d(b))
        })
        .unwrap();
    let angle = (-(tip.1 - c.1)).atan2(tip.0 - c.0);
    assert!(
        (angle - 0.5).abs() < 0.15,
        "first mark points at {angle} rad, heading 0.5"
    );
    let grey: Vec<&str> = text
        .split("<polyline")
        .skip(1)
        .filter(|p| attr(p, "stroke") == "#969696")
        .collect();
    assert!(
        grey.iter().any(|p| points(p).len() == 5),
        "no closed grey outline of 4 vertices in {}",
        svg.display()
    );
}

/// Composition: the four vehicles in one OS process (`process = "fleet"`
/// on their template, set from the command line), the other nodes in their
/// own; and the other way round, the channel's eight routes split over two
/// processes (`split = 2`). Same topics, same logics: the vehicles end
/// where `sim`'s do (as above: exactly, unless messages came late), the
/// container exits cleanly as a unit, and the run leaves nothing behind.
#[test]
fn composed_vehicles_and_a_split_channel_match_sim() {
    let _l = graph_lock();
    let (dr, ds) = (scratch("formation-comp"), scratch("formation-comp-sim"));
    let g = graph("formation_static.toml");
    // 40 s: compared once the formation has settled, as above. A freeze
    // of the whole shared host (every process late by tens of ms at once:
    // 73-110 ms in all nodes was seen here) makes the samples of that
    // instant late for their ticks; the comparison then allows for the
    // lateness the nodes measured.
    // Speed 2, as above: at speed 4 a 15 ms stall of the host held the
    // samples 12 periods (CI's emulation, 2026-12-25, three runs in a
    // row stalled).
    let common = ["--duration", "40", "--speed", "2"];
    let place = ["--set", "vehicle{i}.process=fleet", "--set", "net.split=2"];
    let stalled = run_and_sim(&g, (&dr, &ds), &[&common[..], &place[..]].concat());
    let r = summary(&dr);
    assert_eq!(r["status"], "ok");
    assert_graph_processes(&r);
    let nodes = r["nodes"].as_array().unwrap();
    let pid = |name: &str| {
        nodes
            .iter()
            .find(|n| n["name"] == name)
            .unwrap_or_else(|| panic!("{name} missing"))["pid"]
            .as_u64()
            .unwrap()
    };
    let fleet = pid("vehicle1");
    for v in ["vehicle2", "vehicle3", "vehicle4"] {
        assert_eq!(pid(v), fleet, "{v} not in the container");
    }
    for other in ["coord", "net-1", "net-2", "master", "errors", "recorder"] {
        assert_ne!(pid(other), fleet, "{other} was composed");
    }
    assert_ne!(
        pid("net-1"),
        pid("net-2"),
        "the channel's parts share a process"
    );
    let mut pids: Vec<u64> = nodes.iter().map(|n| n["pid"].as_u64().unwrap()).collect();
    pids.sort();
    pids.dedup();
    assert_eq!(
        pids.len(),
        7,
        "coord, errors, master, net-1, net-2, fleet, recorder"
    );
    // each part carried its share of the routes (four each: the keys are
    // dealt out in turn)
    let routes = r["timing"]["routes"].as_array().unwrap();
    assert_eq!(routes.len(), 8);
    for part in ["net-1", "net-2"] {
        let mine: Vec<&serde_json::Value> =
            routes.iter().filter(|x| x["channel"] == part).collect();
        assert_eq!(mine.len(), 4, "{part}: {mine:?}");
        assert!(mine.iter().all(|x| x["delivered"].as_u64().unwrap() > 0));
    }
    for n in nodes.iter().filter(|n| n["pid"].as_u64() == Some(fleet)) {
        assert_eq!(n["process"], "fleet", "{n}");
        assert_eq!(n["exit_reason"], "duration", "{n}");
    }
    // The four vehicles' loops line up (one rate): one thread ticks them
    // all from one timer, in the graph's order, one wake-up per tick.
    let t = &r["timing"]["nodes"];
    let group = ["vehicle1", "vehicle2", "vehicle3", "vehicle4"];
    for v in group {
        assert_eq!(
            t[v]["loop_group"],
            serde_json::json!(group),
            "{v}: {}",
            t[v]
        );
        assert_eq!(t[v]["loop_thread"], t["vehicle1"]["loop_thread"], "{v}");
        let (ticks, wakeups) = (
            t[v]["ticks"].as_u64().unwrap(),
            t[v]["wakeups"].as_u64().unwrap(),
        );
        assert!(
            ticks > 1000 && wakeups <= ticks + ticks / 20,
            "{v}: {wakeups} wake-ups for {ticks} ticks"
        );
        assert!(t[v]["cpu_s"].as_f64().unwrap() > 0.0, "{v}: {}", t[v]);
    }
    // a node with a process of its own has a loop of its own
    assert!(t["coord"]["loop_group"]
        .as_array()
        .is_none_or(|a| a.is_empty()));
    assert_eq!(r["timing"]["dropped"], 0, "{}", r["timing"]);
    the_run_is_sim_or_within_its_lateness(&dr, &ds, stalled.as_deref());
    assert_clean(r["run_id"].as_str().unwrap());
}
