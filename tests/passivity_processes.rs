//! Passivity of the wave lines with real processes (`lagnet run`): the
//! Chapter 3 manipulator under sinusoidal delays, once per remedy. Without a
//! remedy the lines generate energy and the verdict says so; with each
//! remedy both lines stay passive, and the certificate is the one `sim`
//! computes for the same graph.

use lagnet_tests::*;

const SINE: [&str; 6] = [
    "--set",
    "net.routes.0.delay={model=\"sine\",base=0.5,amplitude=0.3,frequency=0.1}",
    "--set",
    "net.routes.1.delay={model=\"sine\",base=1.0,amplitude=0.5,frequency=0.07}",
    "--duration",
    "30",
];

fn certificate(mode: &str, remedy: &str) -> serde_json::Value {
    let dir = scratch(&format!("passivity-{mode}-{remedy}"));
    let g = graph("mrrc_manipulator.toml");
    let set = format!("passivity.remedy=\"{remedy}\"");
    let args = [
        &[
            mode,
            g.as_str(),
            "--no-record",
            "--out",
            dir.to_str().unwrap(),
            "--set",
            &set,
        ][..],
        &SINE[..],
    ]
    .concat();
    let out = run(&args);
    assert!(
        out.status.success(),
        "{mode} {remedy}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let s = summary(&dir);
    if mode == "run" {
        // every node was its own process (no recorder: --no-record)
        assert_processes(
            &s,
            &[
                "channel-node",
                "controller-node",
                "master-node",
                "plant-node",
            ],
        );
        assert_clean(s["run_id"].as_str().unwrap());
    }
    let _ = std::fs::remove_dir_all(&dir);
    s
}

#[test]
fn each_remedy_keeps_the_lines_passive_in_a_real_run() {
    let _l = graph_lock();
    let plain = certificate("run", "none");
    assert_eq!(
        plain["passivity"]["passive"], false,
        "{}",
        plain["passivity"]
    );
    let reasons = plain["verdict"]["reasons"].to_string();
    assert!(reasons.contains("generated energy"), "{reasons}");
    for remedy in ["tv-gain", "energy-limit"] {
        let r = certificate("run", remedy);
        let p = &r["passivity"];
        assert_eq!(p["passive"], true, "{remedy}: {p}");
        assert!(
            !r["verdict"]["reasons"]
                .to_string()
                .contains("generated energy"),
            "{remedy}: {}",
            r["verdict"]
        );
        // the processes compute what sim computes: same samples, same
        // decisions, as long as the samples were applied on time (a late
        // one is a delay the channel did not inject, and the remedy's
        // decisions follow the delays it measures)
        let late: u64 = r["timing"]["routes"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x["late"].as_u64().unwrap_or(0))
            .sum();
        if late > 10 {
            eprintln!(
                "{remedy}: {late} samples applied late (a loaded machine): run vs sim not compared"
            );
            continue;
        }
        // A late sample is a delay the channel did not inject; tv-gain's
        // gain follows the measured delay rate, so each late sample moves
        // the dissipated energy (9 late samples moved it 4 % on a loaded CI
        // machine). Exact agreement (2 %) only when none was late; up to
        // 10 late, 10 % (a run without the remedy dissipates nothing).
        let tol = if late == 0 { 0.02 } else { 0.10 };
        let s = certificate("sim", remedy);
        for (a, b) in p["lines"]
            .as_array()
            .unwrap()
            .iter()
            .zip(s["passivity"]["lines"].as_array().unwrap())
        {
            assert_eq!(a["from"], b["from"]);
            assert!(a["dissipated"].as_f64().unwrap() > 0.0, "{remedy}: {a}");
            let (da, db) = (
                a["dissipated"].as_f64().unwrap(),
                b["dissipated"].as_f64().unwrap(),
            );
            assert!(
                (da - db).abs() <= tol * db.abs() + 1e-9,
                "{remedy} {}: dissipated {da} in run, {db} in sim",
                a["from"]
            );
        }
    }
}
