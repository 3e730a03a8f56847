//! Chapter 4 end to end, as real processes: the four vehicles of Section
//! 4.4 (eight processes and the recorder), each with its own delays in the
//! channel, against the same graph in `sim`.

use lagnet_tests::*;

fn final_q(s: &serde_json::Value, i: usize) -> Vec<f64> {
    vec_of(&s["metrics"]["agents"][i]["final_q"])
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
        let d = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).powi(2))
            .sum::<f64>()
            .sqrt();
        assert!(d < 0.1, "vehicle {}: run {a:?} vs sim {b:?}", i + 1);
        assert!(
            r["metrics"]["agents"][i]["final_position_error"]
                .as_f64()
                .unwrap()
                < 0.2,
            "{}",
            r["metrics"]["agents"][i]
        );
    }
    assert_clean(r["run_id"].as_str().unwrap());
}
