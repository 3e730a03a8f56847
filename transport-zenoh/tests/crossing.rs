//! A node's own zenoh session attached to its iceoryx2 bus
//! (`crossing = "direct"`): what the writer sends reaches its local
//! iceoryx2 readers and, over zenoh, the reader on the other host, in
//! order; the reader's reactor wakes for it (as a listener and as a
//! doorbell input); the reader does not also read the key from its own
//! host's bus; a writer that goes stops counting.

use lagnet::msg::{Body, Envelope};
use lagnet_transport::{Bus, DeadlineTimer, Publisher, Subscriber, Transport};
use lagnet_transport_zenoh::Direct;
use std::time::{Duration, Instant};

fn env(seq: u64) -> Envelope {
    Envelope::new(
        seq,
        "w",
        seq as f64 * 1e-3,
        Body::Wave {
            w: vec![seq as f64],
            b: vec![0.3],
            q_hat: vec![],
            e: 0.0,
        },
    )
}

fn endpoint() -> String {
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    format!("tcp/127.0.0.1:{}", l.local_addr().unwrap().port())
}

fn run_id(tag: &str) -> String {
    format!("x{tag}{}", std::process::id())
}

/// Seqs `sub` yields until `n` arrived (or 10 s), waking in `bus`'s reactor.
fn collect(bus: &Bus, subs: &[lagnet_transport::Sub], n: usize) -> (Vec<u64>, Vec<usize>) {
    let timer = DeadlineTimer::new().unwrap();
    let (mut got, mut named) = (Vec::new(), Vec::new());
    bus.with_reactor(subs, &timer, |r| {
        let t0 = Instant::now();
        while got.len() < n && t0.elapsed() < Duration::from_secs(10) {
            r.wait(Duration::from_secs(1)).unwrap();
            named.extend(r.ready().iter().copied());
            for &i in r.ready() {
                subs[i]
                    .drain(&mut |b| got.push(Envelope::decode(b).unwrap().seq))
                    .unwrap();
            }
        }
    })
    .unwrap();
    (got, named)
}

fn pair(run: &str, key: &str) -> (Bus, Bus) {
    let (ew, er) = (endpoint(), endpoint());
    let writer = Bus::open(run, "w").unwrap();
    writer
        .attach_crossing(Box::new(
            Direct::open(
                run,
                "w",
                &[key.into()],
                &[],
                None,
                std::slice::from_ref(&ew),
                std::slice::from_ref(&er),
            )
            .unwrap(),
        ))
        .unwrap();
    let reader = Bus::open(run, "r").unwrap();
    reader
        .attach_crossing(Box::new(
            Direct::open(run, "r", &[], &[key.into()], None, &[er], &[ew]).unwrap(),
        ))
        .unwrap();
    (writer, reader)
}

#[test]
fn a_direct_key_reaches_both_hosts_readers_in_order() {
    let run = run_id("order");
    {
        let (writer, reader) = pair(&run, "w/wave");
        let local = writer.polled_subscriber("w/wave").unwrap();
        assert!(!local.crosses());
        let mut p = writer.publisher("w/wave").unwrap();
        let far = [reader.subscriber("w/wave").unwrap()];
        assert!(far[0].crosses());
        // the writer's session is known to the reader before anything is sent
        let t0 = Instant::now();
        while far[0].publishers().unwrap() == 0 {
            assert!(t0.elapsed() < Duration::from_secs(10), "no writer seen");
            std::thread::sleep(Duration::from_millis(5));
        }
        // a publisher of the same key on the reader's own bus (a bridge
        // bringing it in for that host's recorder): not read twice
        let mut same_host = reader.publisher("w/wave").unwrap();
        same_host.send(&env(999)).unwrap();
        for k in 0..200 {
            p.send(&env(k)).unwrap();
        }
        let (got, named) = collect(&reader, &far, 200);
        assert_eq!(got, (0..200).collect::<Vec<_>>(), "over zenoh, in order");
        assert!(named.iter().all(|&i| i == 0) && !named.is_empty());
        let mut here = Vec::new();
        local
            .drain(&mut |b| here.push(Envelope::decode(b).unwrap().seq))
            .unwrap();
        // (one process: both "hosts" share an iceoryx2 domain here, so the
        // writer's local reader also has the same-host publisher's 999)
        here.retain(|&s| s != 999);
        assert_eq!(here, (0..200).collect::<Vec<_>>(), "on the writer's bus");
        assert_eq!(p.sent(), 200);
        // the writer gone, it stops counting
        drop(p);
        drop(writer);
        let t0 = Instant::now();
        while far[0].live_publishers().unwrap() > 0 {
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "a writer that closed still counts"
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    }
    let _ = <Bus as Transport>::cleanup(&run);
}

#[test]
fn a_direct_input_rings_an_event_driven_readers_doorbell() {
    let run = run_id("bell");
    {
        let (writer, reader) = pair(&run, "w/wave");
        // a channel: two polled inputs and a doorbell; input 1 crosses
        reader.open_doorbell(2).unwrap();
        let subs = [
            reader.polled_subscriber("x/local").unwrap(),
            reader.polled_subscriber("w/wave").unwrap(),
        ];
        assert!(!subs[0].crosses() && subs[1].crosses());
        let mut p = writer.publisher("w/wave").unwrap();
        let t0 = Instant::now();
        while subs[1].publishers().unwrap() == 0 {
            assert!(t0.elapsed() < Duration::from_secs(10), "no writer seen");
            std::thread::sleep(Duration::from_millis(5));
        }
        for k in 0..20 {
            p.send(&env(k)).unwrap();
        }
        let (got, named) = collect(&reader, &subs, 20);
        assert_eq!(got, (0..20).collect::<Vec<_>>());
        assert!(named.contains(&1) && !named.contains(&0), "{named:?}");
    }
    let _ = <Bus as Transport>::cleanup(&run);
}

#[test]
fn a_bus_takes_one_crossing_and_a_plain_zenoh_bus_none() {
    let run = run_id("once");
    {
        let b = Bus::open(&run, "n").unwrap();
        let d = || Direct::open(&run, "n", &[], &[], None, &[endpoint()], &[]).unwrap();
        b.attach_crossing(Box::new(d())).unwrap();
        let e = b.attach_crossing(Box::new(d())).unwrap_err();
        assert!(e.to_string().contains("attached already"), "{e}");
        let z = lagnet_transport_zenoh::ZBus::open(&run, "z").unwrap();
        let e = z.attach_crossing(Box::new(d())).unwrap_err();
        assert!(e.to_string().contains("no crossing"), "{e}");
    }
    let _ = <Bus as Transport>::cleanup(&run);
    let _ = <lagnet_transport_zenoh::ZBus as Transport>::cleanup(&run);
}
