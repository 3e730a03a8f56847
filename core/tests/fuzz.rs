//! Property tests on what arrives from outside (issue 12, item 7): the
//! envelope decoder on mutated and random bytes, the graph parser on
//! mutated graph files, and `--set` on random overrides. Each must answer
//! Ok or Err, never panic; a decoded envelope must be finite and re-encode
//! to what decodes to itself. A stable harness (no nightly, no new
//! dependency): a seeded ChaCha generator and catch_unwind, with the input
//! printed when something panics. `LAGNET_FUZZ_CASES` scales every count
//! (CI runs the defaults: 2e5 decoder cases, 3e3 graphs, 3e3 overrides; a
//! longer run is `LAGNET_FUZZ_CASES=50 cargo test --release -p lagnet
//! --test fuzz`: 1e7 + 1.5e5 + 1.5e5 inputs, 0 panics, 114 s here; it
//! found a detection radius of 2^32 m that made the avoidance design scan
//! 4e11 grid points, now refused, tests/graphs/invalid/
//! avoidance_design_grid_too_large.toml). `LAGNET_FUZZ_TRACE=<file>`
//! writes each mutated graph there before parsing it, so a run that hangs
//! leaves its culprit behind.

use lagnet::graph::Graph;
use lagnet::msg::{Body, Envelope};
use rand_chacha::rand_core::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::panic::{catch_unwind, AssertUnwindSafe};

fn scale() -> u64 {
    std::env::var("LAGNET_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1)
}

fn below(rng: &mut ChaCha8Rng, n: usize) -> usize {
    (rng.next_u64() % n.max(1) as u64) as usize
}

/// One envelope of every body kind, with vectors of a few lengths.
fn samples() -> Vec<Envelope> {
    let v = |n: usize| (0..n).map(|i| i as f64 * 0.5 - 1.0).collect::<Vec<f64>>();
    let bodies = vec![
        Body::State {
            q: v(2),
            qd: v(2),
            w: v(2),
            b: v(1),
            f: v(2),
            e: 0.25,
            line: v(4),
        },
        Body::Wave {
            w: v(3),
            b: v(3),
            q_hat: v(0),
            e: 1.5,
        },
        Body::Torque { tau: v(4) },
        Body::Reference { q_d: v(2) },
        Body::MrrcMonitor {
            q_m: v(2),
            qd_m: v(2),
            q_md: v(2),
            q_d: v(2),
            v: v(2),
            v_m: v(2),
            energy: v(3),
            line: v(4),
        },
        Body::FormationMonitor {
            q_m: v(3),
            qd_m: v(3),
            q_d: v(3),
            q_md: v(12),
            tau_m: v(12),
            line: v(16),
        },
        Body::FormationErrors {
            position: v(4),
            heading: v(4),
            desired_x: v(4),
            desired_y: v(4),
        },
        Body::ChannelEnergy { stored: v(8) },
        Body::TeleopWave {
            wave: v(2),
            b: v(2),
            force: v(2),
            e: 2.0,
        },
        Body::TeleopMonitor {
            q: v(2),
            qd: v(2),
            f: v(2),
            tau: v(2),
            b: v(2),
            f_remote: v(2),
            line: v(4),
        },
        Body::AvoidanceMonitor {
            u: v(2),
            u_o: v(2),
            u_a: v(2),
            own: v(2),
            sensed: v(6),
            radii: v(3),
            goal_error: v(1),
        },
        Body::Distances { d: v(6), r: v(1) },
        Body::Coordination {
            q: v(3),
            qd: v(3),
            gamma: v(3),
        },
        Body::SmmsMaster {
            q_m: v(3),
            qd_m: v(3),
            q_v: v(3),
            qd_v: v(3),
            f_h: v(3),
            f_c: v(3),
            reference: v(3),
            gamma: v(6),
        },
        Body::SmmsSlave {
            tau: v(3),
            u_a: v(3),
            own: v(3),
            qd: v(3),
            q_v: v(3),
            gamma: v(3),
            radii: v(2),
        },
        Body::SmmsErrors {
            e_cf: v(1),
            centre: v(3),
            e_gamma: v(2),
            d_agents: v(1),
            d_obstacles: v(2),
        },
        Body::NodeStatus { values: v(15) },
    ];
    bodies
        .into_iter()
        .enumerate()
        .map(|(i, b)| Envelope::new(i as u64, "fuzz-node", 1.25, b))
        .collect()
}

/// A random edit of `bytes`: flips, truncation, insertion, splices of
/// extreme values (lengths, NaN patterns).
fn mutate_bytes(rng: &mut ChaCha8Rng, bytes: &mut Vec<u8>) {
    for _ in 0..1 + below(rng, 4) {
        let n = bytes.len();
        match below(rng, 6) {
            0 if n > 0 => {
                let i = below(rng, n);
                bytes[i] ^= 1 << below(rng, 8);
            }
            1 if n > 0 => bytes.truncate(below(rng, n)),
            2 => {
                let i = below(rng, n + 1);
                bytes.insert(i, rng.next_u64() as u8);
            }
            3 if n > 0 => {
                let i = below(rng, n);
                bytes[i] = [0x00, 0xff, 0xfb, 0xfc, 0xfd, 0x7f][below(rng, 6)];
            }
            4 if n >= 8 => {
                // an f64 NaN or infinity over 8 bytes
                let i = below(rng, n - 7);
                let x = [f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 1e308, -0.0][below(rng, 5)];
                bytes[i..i + 8].copy_from_slice(&x.to_le_bytes());
            }
            _ => {
                let i = below(rng, n + 1);
                let extra: Vec<u8> = (0..below(rng, 16)).map(|_| rng.next_u64() as u8).collect();
                bytes.splice(i..i, extra);
            }
        }
    }
}

#[test]
fn the_decoder_never_panics_and_what_it_accepts_is_sound() {
    let mut rng = ChaCha8Rng::seed_from_u64(0x1a9e7);
    let valid: Vec<Vec<u8>> = samples().iter().map(|e| e.encode()).collect();
    for bytes in &valid {
        assert!(Envelope::decode(bytes).is_ok());
    }
    let cases = 200_000 * scale();
    let (mut accepted, mut refused) = (0u64, 0u64);
    for k in 0..cases {
        let mut b = if k % 10 == 0 {
            // pure noise of a random length
            (0..below(&mut rng, 300))
                .map(|_| rng.next_u64() as u8)
                .collect()
        } else {
            valid[below(&mut rng, valid.len())].clone()
        };
        mutate_bytes(&mut rng, &mut b);
        let r = catch_unwind(AssertUnwindSafe(|| Envelope::decode(&b)));
        match r {
            Err(_) => panic!("Envelope::decode panicked on {b:?}"),
            Ok(Ok(env)) => {
                accepted += 1;
                assert!(
                    env.body.check_finite().is_ok(),
                    "accepted a non-finite body: {b:?}"
                );
                let again = env.encode();
                assert_eq!(Envelope::decode(&again).ok().as_ref(), Some(&env), "{b:?}");
            }
            Ok(Err(_)) => refused += 1,
        }
    }
    assert_eq!(accepted + refused, cases);
    assert!(refused > cases / 2, "the mutations mostly break the bytes");
}

/// Every graph of the repository (valid and invalid), mutated: characters
/// deleted or duplicated, numbers replaced by extremes, lines swapped.
fn graph_texts() -> Vec<(String, String)> {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut out = Vec::new();
    for dir in ["launch/graphs", "tests/graphs/invalid"] {
        for e in std::fs::read_dir(root.join(dir)).unwrap().flatten() {
            let p = e.path();
            if p.extension().is_some_and(|x| x == "toml") {
                out.push((
                    p.display().to_string(),
                    std::fs::read_to_string(&p).unwrap(),
                ));
            }
        }
    }
    out.sort();
    out
}

const EXTREMES: &[&str] = &[
    "0",
    "-1",
    "1e308",
    "-1e308",
    "1e-320",
    "nan",
    "inf",
    "-inf",
    "1e12",
    "4294967296",
    "18446744073709551616",
    "\"\"",
    "[]",
    "{}",
    "[[]]",
    "true",
    "\"{i}\"",
    "\"{j + 1}\"",
    "0.0",
];

fn mutate_text(rng: &mut ChaCha8Rng, text: &str) -> String {
    let mut t: Vec<char> = text.chars().collect();
    for _ in 0..1 + below(rng, 3) {
        let n = t.len();
        match below(rng, 4) {
            0 if n > 0 => {
                let i = below(rng, n);
                t.remove(i);
            }
            1 if n > 0 => {
                // a number (or any token after '=') replaced by an extreme
                let eq: Vec<usize> = (0..n).filter(|&i| t[i] == '=').collect();
                if let Some(&i) = eq.get(below(rng, eq.len().max(1))) {
                    let end = (i + 1..n)
                        .find(|&j| t[j] == '\n' || t[j] == ',' || t[j] == '}')
                        .unwrap_or(n);
                    let x: Vec<char> = format!(" {}", EXTREMES[below(rng, EXTREMES.len())])
                        .chars()
                        .collect();
                    t.splice(i + 1..end, x);
                }
            }
            2 if n > 0 => {
                let i = below(rng, n);
                let c = t[i];
                t.insert(i, c);
            }
            _ => {
                let lines: Vec<String> = t
                    .iter()
                    .collect::<String>()
                    .lines()
                    .map(String::from)
                    .collect();
                if lines.len() > 2 {
                    let (a, b) = (below(rng, lines.len()), below(rng, lines.len()));
                    let mut l = lines.clone();
                    l.swap(a, b);
                    t = l.join("\n").chars().collect();
                }
            }
        }
    }
    t.into_iter().collect()
}

#[test]
fn the_graph_parser_never_panics_on_mutated_files() {
    let mut rng = ChaCha8Rng::seed_from_u64(0x6a4f);
    let texts = graph_texts();
    assert!(texts.len() > 30);
    let cases = 3_000 * scale();
    let mut refused = 0u64;
    for _ in 0..cases {
        let (path, text) = &texts[below(&mut rng, texts.len())];
        let m = mutate_text(&mut rng, text);
        // LAGNET_FUZZ_TRACE=<file>: each input is written there before it
        // is parsed, so a run that hangs leaves the culprit behind
        if let Ok(f) = std::env::var("LAGNET_FUZZ_TRACE") {
            let _ = std::fs::write(f, &m);
        }
        let r = catch_unwind(AssertUnwindSafe(|| {
            Graph::from_toml(&lagnet::kinds::builtin(), path, &m, &[])
        }));
        match r {
            Err(_) => panic!("the graph parser panicked on a mutation of {path}:\n{m}"),
            Ok(Err(e)) => {
                refused += 1;
                assert!(!e.to_string().is_empty());
            }
            Ok(Ok(_)) => {}
        }
    }
    assert!(refused > 0);
}

#[test]
fn set_overrides_never_panic() {
    let mut rng = ChaCha8Rng::seed_from_u64(0x5e7);
    let texts = graph_texts();
    let keys = [
        "scenario.duration",
        "scenario.speed",
        "vars.n",
        "plant.q0",
        "net.routes.0.delay",
        "net.routes.9.delay",
        "controller.b",
        "master.operator",
        "nodes",
        "scenario",
        "figures.0.series.0.field",
        "pd{i}.gain",
        "vehicle{i}.q0",
        "x..y",
        ".",
        "",
        "a.b.c.d.e.f",
        "net.routes.-1.delay",
    ];
    let cases = 3_000 * scale();
    for _ in 0..cases {
        let (path, text) = &texts[below(&mut rng, texts.len())];
        let k = keys[below(&mut rng, keys.len())];
        let v = EXTREMES[below(&mut rng, EXTREMES.len())];
        let over = match below(&mut rng, 4) {
            0 => format!("{k}={v}"),
            1 => k.to_string(),
            2 => format!("={v}"),
            _ => format!("{k}={v}={v}"),
        };
        let r = catch_unwind(AssertUnwindSafe(|| {
            Graph::from_toml(
                &lagnet::kinds::builtin(),
                path,
                text,
                std::slice::from_ref(&over),
            )
        }));
        assert!(r.is_ok(), "--set {over} on {path} panicked");
    }
}
