//! `RunFilesGuard`: a run opened by a bench or a tool leaves no file
//! behind, also when the code holding it panics.

use lagnet_transport::{Bus, Publisher, RunFilesGuard, Transport};

fn open_and_send(run: &str) -> Bus {
    let bus = Bus::open(run, "guarded").unwrap();
    let mut p = bus.publisher("guarded/state").unwrap();
    let _s = bus.subscriber("guarded/state").unwrap();
    let e = lagnet::msg::Envelope::new(
        0,
        "guarded",
        0.0,
        lagnet::msg::Body::Torque { tau: vec![1.0] },
    );
    p.send(&e).unwrap();
    bus
}

#[test]
fn a_panic_with_the_guard_held_leaves_no_file_of_the_run() {
    let run = format!("guardtest{}", std::process::id());
    let unguarded = format!("{run}u");
    // the two panics below are the test's own: keep them out of its output
    std::panic::set_hook(Box::new(|_| {}));
    // without the guard, unwinding drops the bus but the run's files stay
    let r = std::panic::catch_unwind(|| {
        let _bus = open_and_send(&unguarded);
        panic!("an assertion of a bench fails");
    });
    assert!(r.is_err());
    let left = lagnet_transport::leftovers(&unguarded);
    lagnet_transport::cleanup_run(&unguarded).unwrap();
    // with it, nothing
    let r = std::panic::catch_unwind(|| {
        let _files = RunFilesGuard::new(&run);
        let _bus = open_and_send(&run);
        assert!(
            !lagnet_transport::leftovers(&run).is_empty(),
            "the run has files while open"
        );
        panic!("an assertion of a bench fails");
    });
    assert!(r.is_err());
    let _ = std::panic::take_hook();
    assert_eq!(lagnet_transport::leftovers(&run), Vec::<String>::new());
    eprintln!("without the guard {} paths were left: {left:?}", left.len());
    assert!(
        !left.is_empty(),
        "the control run left nothing: the test shows nothing"
    );
}
