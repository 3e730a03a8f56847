//! Known answers for the delay bounds (Davis et al.'s CAN example, TDMA
//! and FIFO by hand), the media that give none, and every bound against
//! the medium's own model: periodic senders at random offsets never wait
//! longer than the bound, and the synchronous release reaches it.

use super::*;
use crate::net::medium::{Background, Frame, Network, Outcome};
use crate::net::RouteRng;

fn spec(access: Access, rate: f64, stations: usize) -> NetworkSpec {
    NetworkSpec {
        access,
        rate,
        min_frame: 1,
        loss: 0.0,
        seed: 3,
        stations: (0..stations).map(|i| format!("s{i}")).collect(),
        background: vec![],
    }
}

fn flow(station: usize, to: usize, bits: u32, priority: u32, gap: f64) -> Flow {
    Flow {
        station,
        to,
        bits,
        priority,
        gap,
        jitter: 0.0,
    }
}

fn worst(sp: &NetworkSpec, flows: &[Flow]) -> Vec<f64> {
    worst_delays(sp, flows)
        .into_iter()
        .map(|b| b.expect("a bound").worst)
        .collect()
}

/// Each flow's frames offered every `gap` s from `offsets[i]` for
/// `horizon` s through the medium's model: the largest time from entering
/// to the last bit, per flow.
fn model_worst(sp: &NetworkSpec, flows: &[Flow], offsets: &[f64], horizon: f64) -> Vec<f64> {
    let mut net = Network::new(sp.clone()).without_trace();
    let mut times = Vec::new();
    for (i, f) in flows.iter().enumerate() {
        let mut k = 0u64;
        loop {
            let t = offsets[i] + k as f64 * f.gap;
            if t > horizon {
                break;
            }
            times.push((t, i, k));
            k += 1;
        }
    }
    times.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut out: Vec<Outcome> = Vec::new();
    for (t, i, k) in times {
        let f = &flows[i];
        net.offer(Frame {
            tag: (i as u64) << 32 | k,
            station: f.station,
            to: f.to,
            enter: t,
            bits: f.bits,
            priority: f.priority,
        });
    }
    net.advance(horizon + 10.0, &mut out);
    let mut w = vec![0.0f64; flows.len()];
    for o in out.iter().filter(|o| !o.background) {
        assert!(o.lost.is_none(), "{o:?}");
        let i = (o.tag >> 32) as usize;
        w[i] = w[i].max(o.finish - o.enter);
    }
    w
}

/// Davis, Burns, Bril and Lukkien (2007), Section 3: three messages of
/// 125 bits at 125 kbit/s (1 ms each), periods 2.5, 3.5 and 3.5 ms. The
/// original analysis gave the lowest one 3 ms; its second instance in the
/// busy period takes 3.5 ms. The model, released together, shows it.
#[test]
fn can_response_times_are_those_of_davis_et_al() {
    let sp = spec(Access::Can, 125e3, 3);
    let flows = [
        flow(0, 1, 125, 1, 2.5e-3),
        flow(1, 2, 125, 2, 3.5e-3),
        flow(2, 0, 125, 3, 3.5e-3),
    ];
    let w = worst(&sp, &flows);
    for (got, want) in w.iter().zip([2e-3, 3e-3, 3.5e-3]) {
        assert!((got - want).abs() < 1e-12, "{w:?}");
    }
    let m = model_worst(&sp, &flows, &[0.0; 3], 1.0);
    assert!((m[2] - 3.5e-3).abs() < 1e-12, "{m:?}");
    assert!(
        m.iter().zip(&w).all(|(m, w)| m <= &(w + 1e-12)),
        "{m:?} {w:?}"
    );
}

#[test]
fn can_blocking_by_a_lower_poisson_source_is_bounded_a_higher_one_is_not() {
    let mut sp = spec(Access::Can, 1e6, 2);
    sp.background = vec![Background {
        station: 1,
        to: 0,
        bits: 100,
        priority: 9,
        pattern: Pattern::Poisson { rate: 100.0 },
    }];
    let flows = [flow(0, 1, 200, 5, 1e-2)];
    // one 100 us frame may block, then its own 200 us
    let w = worst(&sp, &flows);
    assert!((w[0] - 300e-6).abs() < 1e-12, "{w:?}");
    sp.background[0].priority = 1;
    let e = worst_delays(&sp, &flows)[0].clone().unwrap_err();
    assert!(e.contains("Poisson") && e.contains("background[0]"), "{e}");
}

/// A station owning slot 0 of four 1 ms slots: released just after its
/// slot it waits 3 ms; a 1.5 ms frame needs two slots, 7.5 ms.
#[test]
fn a_tdma_station_waits_for_its_slot_from_the_worst_phase() {
    let sp = spec(
        Access::Tdma {
            slot: 1e-3,
            schedule: vec![0, 1, 2, 3],
        },
        1e6,
        4,
    );
    let w = worst(&sp, &[flow(0, 1, 500, 0, 1e-2)]);
    assert!((w[0] - 3.5e-3).abs() < 1e-12, "{w:?}");
    let w = worst(&sp, &[flow(0, 1, 1500, 0, 1e-2)]);
    assert!((w[0] - 7.5e-3).abs() < 1e-12, "{w:?}");
    // the model: released at the end of its slot, 1 ms into the cycle
    let m = model_worst(&sp, &[flow(0, 1, 1500, 0, 1e-2)], &[1e-3], 0.5);
    assert!((m[0] - 7.5e-3).abs() < 1e-9, "{m:?}");
    // more than its slots carry
    let e = worst_delays(&sp, &[flow(0, 1, 3000, 0, 1e-2)])[0]
        .clone()
        .unwrap_err();
    assert!(e.contains("grows without bound"), "{e}");
}

/// Two flows on one FIFO link, 1 ms every 4 ms and 2 ms every 6 ms:
/// released together, the last one ends at 3 ms.
#[test]
fn a_fifo_link_bound_is_the_synchronous_backlog() {
    let sp = spec(Access::Fifo { queue: 8 }, 1e6, 2);
    let flows = [flow(0, 1, 1000, 0, 4e-3), flow(1, 0, 2000, 0, 6e-3)];
    let w = worst(&sp, &flows);
    assert!(w.iter().all(|w| (w - 3e-3).abs() < 1e-12), "{w:?}");
    let m = model_worst(&sp, &flows, &[0.0, 0.0], 1.0);
    assert!((m[1] - 3e-3).abs() < 1e-12, "{m:?}");
    // a queue of one frame overflows when both arrive at once with a third
    let sp = spec(Access::Fifo { queue: 0 }, 1e6, 2);
    let e = worst_delays(&sp, &flows)[0].clone().unwrap_err();
    assert!(e.contains("dropped"), "{e}");
}

#[test]
fn contention_media_and_poisson_sources_give_no_bound() {
    let two = [flow(0, 1, 100, 0, 1e-2), flow(1, 0, 100, 0, 1e-2)];
    let e = worst_delays(&spec(Access::CsmaCd, 1e6, 2), &two)[0]
        .clone()
        .unwrap_err();
    assert!(e.contains("csma-cd with 2 sending stations"), "{e}");
    // one sender: nothing collides, its FIFO
    let one = [flow(0, 1, 100, 0, 1e-2), flow(0, 1, 100, 0, 1e-2)];
    assert_eq!(worst(&spec(Access::CsmaCd, 1e6, 2), &one), vec![2e-4; 2]);
    let sp = spec(Access::Wireless(crate::net::medium::Radio::new(2)), 1e6, 2);
    let e = worst_delays(&sp, &two)[0].clone().unwrap_err();
    assert!(e.contains("backoff is random"), "{e}");
    let mut sp = spec(Access::Fifo { queue: 100 }, 1e6, 2);
    sp.background = vec![Background {
        station: 1,
        to: 0,
        bits: 100,
        priority: 0,
        pattern: Pattern::Poisson { rate: 10.0 },
    }];
    let e = worst_delays(&sp, &two)[0].clone().unwrap_err();
    assert!(e.contains("no minimum gap"), "{e}");
    // overfull
    let e = worst_delays(
        &spec(Access::Fifo { queue: 100 }, 1e6, 2),
        &[flow(0, 1, 9000, 0, 1e-2), flow(1, 0, 200, 0, 1e-3)],
    )[0]
    .clone()
    .unwrap_err();
    assert!(e.contains("110.0 %"), "{e}");
}

/// Two senders to one receiver through a switch: each crosses its own
/// link (C), then waits for the other's frame at the output port.
#[test]
fn a_switch_bound_is_its_two_links_and_the_port() {
    let sp = spec(Access::Switched { memory: 10_000 }, 1e6, 3);
    let flows = [flow(0, 2, 1000, 0, 1e-2), flow(1, 2, 1000, 0, 1e-2)];
    let w = worst(&sp, &flows);
    // 1 ms on the link, then up to 2 ms at the port (itself included)
    assert!(w.iter().all(|w| (w - 3e-3).abs() < 1e-12), "{w:?}");
    let m = model_worst(&sp, &flows, &[0.0, 0.0], 1.0);
    assert!((m[1] - 3e-3).abs() < 1e-12, "{m:?}");
    let small = spec(Access::Switched { memory: 150 }, 1e6, 3);
    let e = worst_delays(&small, &flows)[0].clone().unwrap_err();
    assert!(e.contains("switch may hold"), "{e}");
}

/// Random sets of periodic flows (utilization below 0.9) at random
/// offsets over every medium with a bound: the model never exceeds it.
#[test]
fn no_frame_of_the_model_waits_longer_than_its_bound() {
    let mut rng = RouteRng::new(11, 0, "bounds");
    let mut checked = 0;
    for case in 0..60 {
        let stations = 2 + case % 3;
        let access = match case % 4 {
            0 => Access::Fifo { queue: 1000 },
            1 => Access::Can,
            2 => Access::Tdma {
                slot: 1e-3,
                schedule: (0..stations).chain([0]).collect(),
            },
            _ => Access::Switched { memory: 1 << 20 },
        };
        let sp = spec(access, 1e6, stations);
        let n = 2 + (rng.uniform() * 4.0) as usize;
        let flows: Vec<Flow> = (0..n)
            .map(|i| {
                let gap = [2e-3, 5e-3, 1e-2, 2.5e-2][(rng.uniform() * 4.0) as usize];
                let station = (rng.uniform() * stations as f64) as usize;
                let to = (station + 1) % stations;
                let bits = 50 + (rng.uniform() * 400.0) as u32;
                flow(station, to, bits, i as u32, gap)
            })
            .collect();
        let bounds = worst_delays(&sp, &flows);
        if bounds.iter().any(|b| b.is_err()) {
            continue;
        }
        let offsets: Vec<f64> = flows.iter().map(|f| rng.uniform() * f.gap).collect();
        let m = model_worst(&sp, &flows, &offsets, 2.0);
        for (i, b) in bounds.iter().enumerate() {
            let b = b.as_ref().unwrap().worst;
            assert!(
                m[i] <= b + 1e-9,
                "case {case}, flow {i}: model {} > bound {b} ({sp:?}, {flows:?})",
                m[i]
            );
        }
        checked += 1;
    }
    assert!(checked >= 40, "only {checked} cases had bounds");
}
