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

/// Fig. 4.4 for 40 s: the run's vehicles end where the simulator's do (the
/// same logics; timing differences only), every process exits cleanly and
/// nothing of the run is left behind. Speed 2: five 200 Hz loops at 400 Hz
/// of wall time leave the two cores room for the rest of the test suite.
/// Tolerance 0.1 m (2 % of the ~5 m each vehicle travels): late ticks
/// (overruns) change the sampled loop's O(dt) residual by a few cm.
#[test]
fn formation_runs_as_processes_like_in_sim() {
    let _l = graph_lock();
    let (dr, ds) = (scratch("formation-run"), scratch("formation-sim"));
    let g = graph("formation_static.toml");
    let common = ["--duration", "40", "--speed", "2"];
    let out = run(&[&["run", &g, "--out", dr.to_str().unwrap()][..], &common[..]].concat());
    assert!(out.status.success(), "lagnet run failed");
    let out = run(&[&["sim", &g, "--out", ds.to_str().unwrap()][..], &common[..]].concat());
    assert!(out.status.success(), "lagnet sim failed");
    let (r, s) = (summary(&dr), summary(&ds));
    assert_eq!(r["status"], "ok");
    assert_graph_processes(&r);
    // eight nodes (the evaluator included) and the recorder, which missed nothing
    assert_eq!(r["nodes"].as_array().unwrap().len(), 9);
    assert_eq!(r["recording"]["missed"], 0, "{}", r["recording"]);
    assert_eq!(r["timing"]["dropped"], 0, "{}", r["timing"]);
    for i in 0..4 {
        let (a, b) = (final_q(&r, i), final_q(&s, i));
        let d = distance(&a, &b);
        assert!(d < 0.1, "vehicle {}: run {a:?} vs sim {b:?}", i + 1);
        assert!(
            r["metrics"]["agents"][i]["final_position_error"]
                .as_f64()
                .unwrap()
                < 0.2,
            "{}",
            r["metrics"]["agents"][i]
        );
        // the proof's identity (4.21) along the real run, with real
        // sampling phases and late ticks, within the sampled loop's
        // tolerance (the records' largest spacing enters it)
        let a = &r["metrics"]["agents"][i];
        let (v, tol) = (
            a["identity_4_21_max_violation"].as_f64(),
            a["identity_4_21_tolerance"].as_f64(),
        );
        assert!(v.zip(tol).is_some_and(|(v, t)| v <= t), "{a}");
    }
    assert_clean(r["run_id"].as_str().unwrap());
    fig_4_4_has_heading_marks_and_the_trapezoid(&ds.join("plots/fig4_4_xy.svg"));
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
/// where `sim`'s do, the container exits cleanly as a unit, and the run
/// leaves nothing behind.
#[test]
fn composed_vehicles_and_a_split_channel_match_sim() {
    let _l = graph_lock();
    let (dr, ds) = (scratch("formation-comp"), scratch("formation-comp-sim"));
    let g = graph("formation_static.toml");
    // 40 s: compared once the formation has settled, as above. At 20 s,
    // mid-transient, 7 samples of 4000 per route that came too late for
    // their tick on a loaded CI host moved a vehicle 0.2 m from sim's.
    let common = ["--duration", "40", "--speed", "4"];
    let place = ["--set", "vehicle{i}.process=fleet", "--set", "net.split=2"];
    // A freeze of the whole shared host (every process late by tens of
    // ms at once, as seen here: 73-110 ms in all nodes) makes the samples
    // of that instant late for their ticks and moves the vehicles off
    // sim's path; the verdict says so (degraded). Such a run is retried
    // once: what this test checks is composition, not the host.
    let stalled = |r: &serde_json::Value| {
        r["timing"]["nodes"].as_object().is_some_and(|m| {
            m.values()
                .filter(|n| n["period_error_us"]["max"].as_f64().unwrap_or(0.0) > 50_000.0)
                .count()
                >= 3
        })
    };
    for attempt in 0..2 {
        let out = run(&[
            &["run", &g, "--force", "--out", dr.to_str().unwrap()][..],
            &common[..],
            &place[..],
        ]
        .concat());
        assert!(out.status.success(), "lagnet run failed");
        if !stalled(&summary(&dr)) {
            break;
        }
        eprintln!("attempt {attempt}: the host stalled every node for > 50 ms; running again");
    }
    let out = run(&[
        &["sim", &g, "--out", ds.to_str().unwrap()][..],
        &common[..],
        &place[..],
    ]
    .concat());
    assert!(out.status.success(), "lagnet sim failed");
    let (r, s) = (summary(&dr), summary(&ds));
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
    assert_eq!(r["timing"]["dropped"], 0, "{}", r["timing"]);
    for i in 0..4 {
        let (a, b) = (final_q(&r, i), final_q(&s, i));
        let d = distance(&a, &b);
        assert!(d < 0.1, "vehicle {}: run {a:?} vs sim {b:?}", i + 1);
    }
    assert_clean(r["run_id"].as_str().unwrap());
}
