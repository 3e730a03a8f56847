//! Channel benchmark (prints figures; not a test): 16 routes × 1 kHz ×
//! 50 ms delay for 10 s through one `channel-node` process.
//!
//! Measured in the same run:
//! - a bare absolute-deadline wake-up loop at 1 kHz (timerfd + poll), alone:
//!   the machine's own timer jitter, the physical limit of any delivery;
//! - the channel's delivery error (publish time minus due time) over all
//!   16 routes, while this process publishes the 16 sources at 1 kHz;
//! - what a reader of the 16 delivered keys lives with: a periodic 1 kHz
//!   process (the bench re-executed with `--reader`) whose tick applies the
//!   messages due by it, as the runtime's plants and controllers do; its
//!   error is the wall time a message was taken minus its due time, and a
//!   message not there at the tick of its due time is counted late;
//! - the CPU time the channel process used (user + system, from wait4);
//! - the CPU time of a bare forwarder process (receive, send on at once:
//!   no logic, no logs) fed the same sources: the transport's own floor
//!   (with a consumer process taking what it sends, as the channel has its
//!   reader); and the same forwarder sending all it took in one wake-up as
//!   one sample, the lever of bundling deliveries per reader;
//! - the fair floor of the delivery error: that forwarder doing, per
//!   message, as much work as the channel's loop measurably did per message
//!   in the trial just run (a calibrated spin of the channel's CPU per
//!   message less the forwarder's own), its send minus planned wake-up
//!   measured as the channel's delivery error is. The ratio to it is
//!   lagnet's scheduling cost, not the machine's nor the work's.
//!
//! Run: `cargo bench -p lagnet-transport --bench channel` after
//! `cargo build --release --workspace`; `LAGNET_BENCH_CHANNEL=<path>`
//! measures another build's `channel-node` (before/after in one session).

use lagnet::msg::{Body, Envelope};
use lagnet::stats::Percentiles;
use lagnet_transport::{monotonic_ns, Bus, DeadlineTimer, Doorbell, Publisher, Transport};
use std::io::{BufRead, BufReader, Write};
use std::process::{Command, Stdio};

const ROUTES: usize = 16;
const RATE: f64 = 1000.0;
const SECONDS: f64 = 10.0;
const DELAY: f64 = 0.05;

fn poll_fd(timer: &DeadlineTimer) -> libc::pollfd {
    use iceoryx2_bb_posix::file_descriptor::FileDescriptorBased;
    libc::pollfd {
        fd: unsafe { timer.file_descriptor().native_handle() },
        events: libc::POLLIN,
        revents: 0,
    }
}

/// Sleep until `deadline` (monotonic ns) on the timerfd; returns the lateness in µs.
fn sleep_until(timer: &DeadlineTimer, fd: &mut libc::pollfd, deadline: u64) -> f64 {
    timer.arm_at(deadline);
    unsafe { libc::poll(fd, 1, 1000) };
    timer.acknowledge();
    (monotonic_ns() as f64 - deadline as f64) / 1e3
}

/// CPU time (user, system) of the calling thread, in seconds.
fn thread_cpu() -> (f64, f64) {
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    unsafe { libc::getrusage(libc::RUSAGE_THREAD, &mut ru) };
    let t = |v: libc::timeval| v.tv_sec as f64 + v.tv_usec as f64 * 1e-6;
    (t(ru.ru_utime), t(ru.ru_stime))
}

fn bare_loop(seconds: f64) -> Percentiles {
    let timer = DeadlineTimer::new().unwrap();
    let mut fd = poll_fd(&timer);
    let period = (1e9 / RATE) as u64;
    let start = monotonic_ns() + 10_000_000;
    let v: Vec<f64> = (0..(seconds * RATE) as u64)
        .map(|k| sleep_until(&timer, &mut fd, start + k * period))
        .collect();
    Percentiles::of(&v)
}

fn graph_toml(wake: &str) -> String {
    let mut s =
        format!("[scenario]\nname = \"bench_channel\"\nduration = {SECONDS}\nspeed = 1.0\n\n");
    for i in 0..ROUTES {
        s += &format!("[nodes.m{i}]\nkind = \"master\"\nrate = {RATE}\n[[nodes.m{i}.schedule]]\nat = 0.0\nq_d = [0.0, 0.0]\n\n");
    }
    s += &format!("[nodes.net]\nkind = \"channel\"\nwake = \"{wake}\"\n");
    for i in 0..ROUTES {
        s += &format!("[[nodes.net.routes]]\nfrom = \"m{i}/reference\"\ndelay = {DELAY}\n");
    }
    s
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.iter().any(|a| a == "--list" || a == "--test") {
        return;
    }
    if let Some(i) = args.iter().position(|a| a == "--forwarder") {
        let bundle = args.get(i + 3).is_some_and(|a| a == "bundle");
        let work_ns = args
            .get(i + 3)
            .and_then(|a| a.strip_prefix("work="))
            .map_or(0, |w| w.parse().unwrap());
        forwarder(&args[i + 1], args[i + 2].parse().unwrap(), bundle, work_ns);
        return;
    }
    if let Some(i) = args.iter().position(|a| a == "--reader") {
        match args[i + 3].as_str() {
            "due" => reader(&args[i + 1], args[i + 2].parse().unwrap()),
            mode => consumer(&args[i + 1], mode == "bundle"),
        }
        return;
    }
    let exe = std::env::current_exe().unwrap();
    // LAGNET_BENCH_CHANNEL: another build's channel-node (an A/B in one run)
    let node = std::env::var_os("LAGNET_BENCH_CHANNEL")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| exe.parent().unwrap().parent().unwrap().join("channel-node"));
    if !node.exists() {
        eprintln!(
            "{} missing: cargo build --release --workspace first",
            node.display()
        );
        std::process::exit(1);
    }
    println!("channel benchmark: {ROUTES} routes x {RATE} Hz x {} ms delay for {SECONDS} s (wall-clock microseconds)", DELAY * 1e3);
    let c0 = thread_cpu();
    let bare = bare_loop(5.0);
    let c1 = thread_cpu();
    let bare_wakes = 5.0 * RATE;
    let bare_cpu_per_wake = ((c1.0 - c0.0) + (c1.1 - c0.1)) / bare_wakes * 1e6;

    transport_floor();
    // the floor of a forwarding process, at the wake-up rates of the two
    // channel modes (arrival: about one per ms here; auto: one per window)
    let windows = [1_000u64, lagnet::node::POLL_WINDOW_NS / 1_000];
    let floors = windows.map(|w| (w, floor_trial(w, false, 0)));
    // what one sample per wake-up for all the messages to one reader
    // would cost (not what the channel does: a measure of that lever)
    for w in windows {
        floor_trial(w, true, 0);
    }
    for (wake, window_us) in [
        ("arrival", 1_000),
        ("auto", lagnet::node::POLL_WINDOW_NS / 1_000),
    ] {
        let floor = floors.iter().find(|f| f.0 == window_us).unwrap().1;
        let (p50, p99, loop_us) = trial(&node, wake, &bare, bare_cpu_per_wake, floor);
        // the fair floor: the forwarder doing the channel's work per message
        let work_ns = ((loop_us - floor.0).max(0.0) * 1e3) as u64;
        let fair = floor_trial(window_us, false, work_ns);
        println!(
            "{:<52} {:>9.1} {:>9.1}",
            format!(
                "fair floor: forwarder + {:.2} us work per message",
                work_ns as f64 / 1e3
            ),
            fair.1,
            fair.2
        );
        println!(
            "{:<52} {:>9.2} {:>9.2}",
            "ratio channel / fair floor (median route)",
            p50 / fair.1,
            p99 / fair.2
        );
    }
}

/// The bench run as a bare forwarder (`--forwarder <run> <window_us>
/// [bundle]`): every `window_us` it takes what arrived on the 16 source
/// keys and sends each message's bytes on at once on `<key>/rx`. No logic,
/// no queue, no logs: what a forwarding process costs with iceoryx2
/// between two processes on this machine, cold caches and all. With
/// `bundle`, everything taken in one wake-up leaves as one sample on one
/// key, each message framed as (key index u16, length u32, bytes): what
/// a channel would pay if it sent one sample per reader and instant.
fn forwarder(run: &str, window_us: u64, bundle: bool, work_ns: u64) {
    use lagnet_transport::Subscriber;
    let bus = Bus::open(run, "floor-forwarder").unwrap();
    let subs: Vec<_> = (0..ROUTES)
        .map(|i| bus.polled_subscriber(&format!("m{i}/reference")).unwrap())
        .collect();
    let mut pubs: Vec<_> = (0..ROUTES)
        .map(|i| bus.publisher(&format!("m{i}/reference/rx")).unwrap())
        .collect();
    let mut one = bus.publisher("floor/bundle").unwrap();
    let mut packed: Vec<u8> = Vec::with_capacity(1 << 16);
    println!("READY");
    std::io::stdout().flush().unwrap();
    let mut line = String::new();
    std::io::stdin().read_line(&mut line).unwrap();
    let epoch: u64 = line.trim().strip_prefix("START ").unwrap().parse().unwrap();
    let timer = DeadlineTimer::new().unwrap();
    let mut fd = poll_fd(&timer);
    let end = epoch + (SECONDS * 1e9) as u64 + 100_000_000;
    let mut next = epoch;
    let mut err = Vec::with_capacity(200_000);
    while monotonic_ns() < end {
        next += window_us * 1_000;
        sleep_until(&timer, &mut fd, next);
        if bundle {
            // a sample holds at most MAX_MESSAGE_BYTES: a full one leaves
            // and the next is started; every message of a sample leaves
            // when the sample does
            let mut flush = |packed: &mut Vec<u8>, count: &mut usize| {
                if *count > 0 {
                    one.send_raw(packed).unwrap();
                    let sent = (monotonic_ns() - next) as f64 / 1e3;
                    err.extend(std::iter::repeat_n(sent, *count));
                }
                packed.clear();
                *count = 0;
            };
            let mut count = 0;
            packed.clear();
            for (i, s) in subs.iter().enumerate() {
                s.drain(&mut |b| {
                    if packed.len() + 6 + b.len() > lagnet::msg::MAX_MESSAGE_BYTES {
                        flush(&mut packed, &mut count);
                    }
                    packed.extend_from_slice(&(i as u16).to_le_bytes());
                    packed.extend_from_slice(&(b.len() as u32).to_le_bytes());
                    packed.extend_from_slice(b);
                    count += 1;
                })
                .unwrap();
            }
            flush(&mut packed, &mut count);
            continue;
        }
        for (s, p) in subs.iter().zip(pubs.iter_mut()) {
            s.drain(&mut |b| {
                if work_ns > 0 {
                    // the work a channel does per message, as a spin
                    let until = monotonic_ns() + work_ns;
                    while monotonic_ns() < until {
                        std::hint::spin_loop();
                    }
                }
                p.send_raw(b).unwrap();
                // the channel's metric: sent minus the planned wake-up
                err.push((monotonic_ns() - next) as f64 / 1e3);
            })
            .unwrap();
        }
    }
    let e = Percentiles::of(&err);
    println!("{} {} {}", err.len(), e.p50, e.p99);
}

/// Start the bench again as a child (`--forwarder ...` or `--reader
/// ...`); returns it once it has opened its keys (its READY line), with
/// its output. Its stdin is a pipe (the forwarder waits there for START).
fn spawn_self(args: &[&str]) -> (std::process::Child, BufReader<std::process::ChildStdout>) {
    let mut child = Command::new(std::env::current_exe().unwrap())
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut out = BufReader::new(child.stdout.take().unwrap());
    let mut line = String::new();
    out.read_line(&mut line).unwrap();
    assert_eq!(line.trim(), "READY", "{args:?} did not start");
    (child, out)
}

/// The bench as a reader process (`--reader <run> <epoch> <mode>`: `due`
/// for [`reader`], `rx` or `bundle` for [`consumer`]).
fn spawn_reader(
    run: &str,
    epoch: u64,
    mode: &str,
) -> (std::process::Child, BufReader<std::process::ChildStdout>) {
    spawn_self(&["--reader", run, &epoch.to_string(), mode])
}

/// The least limits, as a tool joining the run: a reader opens the keys
/// its writer created (with that writer's limits) and creates nothing.
fn reader_bus(run: &str) -> Bus {
    Bus::open_sized(run, "bench-reader", lagnet_transport::Limits::minimal()).unwrap()
}

/// The bare forwarder's consumer (`--reader <run> <epoch> rx|bundle`): it
/// takes, once per millisecond until the run's end, what the forwarder
/// sent on the 16 keys (or in its bundles, counting the messages packed in
/// them), so the forwarder's sends reach a reader as the channel's do.
/// Prints how many messages it took.
fn consumer(run: &str, bundle: bool) {
    use lagnet_transport::Subscriber;
    let bus = reader_bus(run);
    let keys: Vec<String> = if bundle {
        vec!["floor/bundle".into()]
    } else {
        (0..ROUTES).map(|i| format!("m{i}/reference/rx")).collect()
    };
    let subs: Vec<_> = keys
        .iter()
        .map(|k| bus.polled_subscriber(k).unwrap())
        .collect();
    println!("READY");
    std::io::stdout().flush().unwrap();
    let timer = DeadlineTimer::new().unwrap();
    let mut fd = poll_fd(&timer);
    // the forwarder runs from its START (100 ms ahead) for the run and 100 ms
    let end = monotonic_ns() + ((SECONDS + 0.5) * 1e9) as u64;
    let mut taken = 0u64;
    while monotonic_ns() < end {
        sleep_until(&timer, &mut fd, monotonic_ns() + 1_000_000);
        for s in &subs {
            s.drain(&mut |b| {
                if !bundle {
                    taken += 1;
                    return;
                }
                // frames of (key index u16, length u32, bytes)
                let mut at = 0;
                while at + 6 <= b.len() {
                    let len = u32::from_le_bytes(b[at + 2..at + 6].try_into().unwrap()) as usize;
                    at += 6 + len;
                    taken += 1;
                }
            })
            .unwrap();
        }
    }
    println!("{taken}");
}

/// The bench run as the channel's reader (`--reader <run> <epoch_ns> due`):
/// a periodic 1 kHz process that takes the 16 delivered keys as a plant or
/// a controller of the runtime does. Its tick at t applies every message
/// due by t (a message sent ahead waits for the tick of its due time), so
/// what it measures is the delay a reader lives with: a message's error is
/// the wall time its tick took it minus its due time. The ticks are the
/// due times of the sources' samples (their 1 kHz grid plus the delay). A
/// message that was not there at the tick of its due time is late: it is
/// applied at the next tick that finds it, and its error says so. Prints
/// `messages late p50 p99 max tick_p50 tick_p99` (us) at the end.
fn reader(run: &str, epoch: u64) {
    use lagnet_transport::Subscriber;
    let bus = reader_bus(run);
    let subs: Vec<_> = (0..ROUTES)
        .map(|i| {
            bus.polled_subscriber(&format!("m{i}/reference/rx"))
                .unwrap()
        })
        .collect();
    println!("READY");
    std::io::stdout().flush().unwrap();
    let timer = DeadlineTimer::new().unwrap();
    let mut fd = poll_fd(&timer);
    let wall_of = |t: f64| epoch as f64 + t * 1e9;
    // the deliveries due before the channel's end: ticks at DELAY + j/RATE
    let ticks = ((SECONDS - DELAY) * RATE).round() as u64;
    let (mut pending, mut err, mut tick_late) = (Vec::new(), Vec::new(), Vec::new());
    let mut late = 0u64;
    for j in 0..ticks {
        let t = DELAY + j as f64 / RATE;
        tick_late.push(sleep_until(&timer, &mut fd, wall_of(t) as u64));
        for s in &subs {
            s.drain(&mut |b| {
                if let Ok(h) = Envelope::peek(b) {
                    pending.push(h.due);
                }
            })
            .unwrap();
        }
        let now = monotonic_ns() as f64;
        pending.retain(|&due| {
            // due on the grid of the ticks (to rounding): the tick of its
            // due time is j0; applied now, at tick j
            if due > t + 1e-9 {
                return true;
            }
            let j0 = ((due - DELAY) * RATE).round() as u64;
            if j0 < j {
                late += 1;
            }
            err.push((now - wall_of(due)) / 1e3);
            false
        });
    }
    let (e, k) = (Percentiles::of(&err), Percentiles::of(&tick_late));
    println!(
        "{} {late} {} {} {} {} {}",
        err.len(),
        e.p50,
        e.p99,
        e.max,
        k.p50,
        k.p99
    );
}

/// CPU per message of the bare forwarder between two processes, waking
/// every `window_us`, fed the same 16 x 1 kHz sources as the channel,
/// doing `work_ns` of work per message; with its send minus planned
/// wake-up, p50 and p99 (us).
fn floor_trial(window_us: u64, bundle: bool, work_ns: u64) -> (f64, f64, f64) {
    let run = format!(
        "benchfl{}w{window_us}{}",
        std::process::id(),
        if bundle { "b" } else { "" }
    );
    let _files = lagnet_transport::RunFilesGuard::new(&run);
    let bus = Bus::open(&run, "bench-sources").unwrap();
    let mut pubs: Vec<_> = (0..ROUTES)
        .map(|i| bus.publisher(&format!("m{i}/reference")).unwrap())
        .collect();
    let window = window_us.to_string();
    let work = format!("work={work_ns}");
    let mut args = vec!["--forwarder", &run, &window];
    args.extend(bundle.then_some("bundle"));
    if work_ns > 0 {
        args.push(&work);
    }
    let (mut child, mut out) = spawn_self(&args);
    let mut line = String::new();
    let epoch = monotonic_ns() + 100_000_000;
    // a consumer of what the forwarder sends, as the channel's trial has
    let (mut reader, mut reader_out) =
        spawn_reader(&run, epoch, if bundle { "bundle" } else { "rx" });
    let mut stdin = child.stdin.take().unwrap();
    writeln!(stdin, "START {epoch}").unwrap();
    let sent = publish_sources(
        &mut pubs,
        epoch,
        lagnet::msg::run_tag(&run),
        &mut Vec::new(),
    );
    let cpu = reap(&mut child).cpu;
    drop(stdin);
    let mut taken = String::new();
    reader_out.read_line(&mut taken).unwrap();
    reap(&mut reader);
    drop(pubs);
    drop(bus);
    line.clear();
    out.read_line(&mut line).unwrap();
    let f: Vec<f64> = line
        .split_whitespace()
        .map(|x| x.parse().unwrap())
        .collect();
    assert!(
        f[0] >= 0.99 * sent as f64,
        "the forwarder sent {} of {sent}",
        f[0]
    );
    let taken: f64 = taken.trim().parse().unwrap_or(0.0);
    assert!(
        taken >= 0.99 * f[0],
        "its consumer took {taken} of the {} messages the forwarder sent",
        f[0]
    );
    let us = cpu / sent as f64 * 1e6;
    println!(
        "floor: a bare forwarder process (receive, {}send on{}; waking every {window_us} us; a consumer took {taken:.0}): {us:.2} us CPU per message; send minus planned wake-up p50 {:.1} p99 {:.1} us",
        if work_ns > 0 { format!("{:.2} us of work, ", work_ns as f64 / 1e3) } else { String::new() },
        if bundle { " as one sample per wake-up" } else { "" },
        f[1], f[2]
    );
    (us, f[1], f[2])
}

/// Publish the 16 sources at 1 kHz for the run (paced on a timerfd from
/// `epoch`): returns the messages sent; the sources' own lateness per tick
/// goes to `late`.
fn publish_sources<P: Publisher>(pubs: &mut [P], epoch: u64, tag: u32, late: &mut Vec<f64>) -> u64 {
    let timer = DeadlineTimer::new().unwrap();
    let mut fd = poll_fd(&timer);
    let period = 1.0 / RATE;
    let n = (SECONDS * RATE) as u64;
    for k in 0..n {
        let t = k as f64 * period;
        late.push(sleep_until(&timer, &mut fd, epoch + (t * 1e9) as u64));
        for (i, p) in pubs.iter_mut().enumerate() {
            // tagged as the run's, as a node of the run would
            let mut e = Envelope::new(k, &format!("m{i}"), t, Body::Reference { q_d: vec![t, -t] });
            e.run = tag;
            p.send(&e).unwrap();
        }
    }
    n * pubs.len() as u64
}

/// What a reaped child used.
struct Used {
    /// CPU time, user + system (s).
    cpu: f64,
    /// User time (s).
    user: f64,
    /// Voluntary context switches (its wake-ups).
    wakes: i64,
}

/// Wait for `child` to end and say what it used.
fn reap(child: &mut std::process::Child) -> Used {
    let mut status = 0;
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    // wait4 reaps the child and gives its CPU time (Child::wait would not)
    unsafe { libc::wait4(child.id() as i32, &mut status, 0, &mut ru) };
    let _ = child.try_wait();
    let t = |v: libc::timeval| v.tv_sec as f64 + v.tv_usec as f64 * 1e-6;
    Used {
        cpu: t(ru.ru_utime) + t(ru.ru_stime),
        user: t(ru.ru_utime),
        wakes: ru.ru_nvcsw,
    }
}

/// The transport's own cost per forwarded message, measured here in one
/// thread: send a channel-sized envelope's bytes on one key and take them
/// from a subscriber, in batches of 16 (no wake-ups, no logic, no logs):
/// iceoryx2's cost with every cache warm (a forwarder between processes
/// pays more: [`floor_trial`]).
fn transport_floor() -> f64 {
    let run = format!("benchfloor{}", std::process::id());
    let _files = lagnet_transport::RunFilesGuard::new(&run);
    let bus = Bus::open(&run, "floor").unwrap();
    let mut p = bus.publisher("floor/reference").unwrap();
    let sub = bus.polled_subscriber("floor/reference").unwrap();
    let mut e = Envelope::new(
        0,
        "m0",
        0.0,
        Body::Reference {
            q_d: vec![0.5, -0.5],
        },
    );
    e.run = 7;
    let bytes = e.encode();
    let mut got = 0usize;
    let mut held = Vec::with_capacity(16);
    let mut round = |n: usize| {
        for _ in 0..n {
            for _ in 0..16 {
                p.send_raw(&bytes).unwrap();
            }
            lagnet_transport::Subscriber::drain(&sub, &mut |b| {
                held.clear();
                held.extend_from_slice(b);
                got += 1;
            })
            .unwrap();
        }
    };
    round(1000); // warm
    let c0 = thread_cpu();
    let n = 20_000;
    round(n);
    let c1 = thread_cpu();
    drop(p);
    drop(sub);
    drop(bus);
    let us = ((c1.0 - c0.0) + (c1.1 - c0.1)) / (n * 16) as f64 * 1e6;
    println!(
        "transport floor: iceoryx2 send + receive of the same {}-byte envelope, one thread: {us:.2} us of CPU per message",
        bytes.len()
    );
    us
}

/// One run of the channel with `wake` ("arrival": woken by every arrival;
/// "auto": polling once per batching window, as these delays allow).
fn trial(
    node: &std::path::Path,
    wake: &str,
    bare: &Percentiles,
    bare_cpu_per_wake: f64,
    floor: (f64, f64, f64),
) -> (f64, f64, f64) {
    let floor = floor.0;
    let run = format!("benchch{}{wake}", std::process::id());
    let _files = lagnet_transport::RunFilesGuard::new(&run);
    let dir = std::env::temp_dir().join(format!("lagnet-bench-{run}"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let graph = dir.join("bench_channel.toml");
    std::fs::write(&graph, graph_toml(wake)).unwrap();

    let g = lagnet::graph::Graph::from_toml(
        &lagnet::kinds::builtin(),
        "bench_channel.toml",
        &graph_toml(wake),
        &[],
    )
    .unwrap();
    println!(
        "\nchannel with wake = \"{wake}\" (polls its inputs: {})",
        lagnet::node::polls_inputs(g.node("net").unwrap(), g.speed)
    );
    let bus = Bus::open(&run, "bench-sources").unwrap();
    let mut pubs: Vec<_> = (0..ROUTES)
        .map(|i| {
            // as the runtime does: ring the doorbells the graph names
            let ring = Doorbell::of_readers(g.event_readers_of(&format!("m{i}/reference")));
            bus.publisher_ringing(&format!("m{i}/reference"), &ring)
                .unwrap()
        })
        .collect();
    let mut child = Command::new(node)
        .args([
            "--graph",
            graph.to_str().unwrap(),
            "--node",
            "net",
            "--run",
            &run,
            "--out",
            dir.to_str().unwrap(),
        ])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::from(
            std::fs::File::create(dir.join("net.log")).unwrap(),
        ))
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    assert_eq!(
        line.trim(),
        "READY",
        "channel-node did not start: see {}",
        dir.join("net.log").display()
    );
    let epoch = monotonic_ns() + 100_000_000;
    // the reader of the 16 delivered keys, a process of its own
    let (mut reader, mut reader_out) = spawn_reader(&run, epoch, "due");
    let mut stdin = child.stdin.take().unwrap();
    writeln!(stdin, "START {epoch}").unwrap();

    let mut late = Vec::new();
    let n = (SECONDS * RATE) as u64;
    publish_sources(&mut pubs, epoch, lagnet::msg::run_tag(&run), &mut late);
    let sources = Percentiles::of(&late);
    // the channel stops by itself at the end of the duration
    let used = reap(&mut child);
    drop(stdin);
    line.clear();
    reader_out.read_line(&mut line).unwrap();
    reap(&mut reader);
    let got: Vec<f64> = line
        .split_whitespace()
        .map(|v| v.parse().unwrap())
        .collect();
    assert_eq!(got.len(), 7, "the reader's figures: {line}");
    assert!(
        got[0] >= 0.99 * ((SECONDS - DELAY) * RATE) * ROUTES as f64,
        "the reader took {} messages: these figures are not a measurement",
        got[0]
    );
    let cpu = used.cpu;
    drop(pubs);
    drop(bus);

    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("net.stats.json")).unwrap())
            .unwrap();
    let d = stats["delivery_error_us"].as_object().unwrap();
    let get = |k: &str| {
        d.values()
            .map(|v| v[k].as_f64().unwrap())
            .collect::<Vec<f64>>()
    };
    let (p50s, p99s, maxs, ns) = (get("p50"), get("p99"), get("max"), get("n"));
    let med = |v: &[f64]| Percentiles::of(v).p50;
    println!("{:<52} {:>9} {:>9} {:>9}", "", "p50", "p99", "max");
    println!(
        "{:<52} {:>9.1} {:>9.1} {:>9.1}",
        "bare timerfd deadline loop, 1 kHz, alone (5 s)", bare.p50, bare.p99, bare.max
    );
    println!(
        "{:<52} {:>9.1} {:>9.1} {:>9.1}",
        "source loop in this process (16 sends per tick)", sources.p50, sources.p99, sources.max
    );
    println!(
        "{:<52} {:>9.1} {:>9.1} {:>9.1}",
        "channel delivery error (median route; worst route)",
        med(&p50s),
        med(&p99s),
        maxs.iter().cloned().fold(0.0, f64::max)
    );
    println!(
        "{:<52} {:>9.1} {:>9.1}",
        "  worst route p50 / p99",
        p50s.iter().cloned().fold(0.0, f64::max),
        p99s.iter().cloned().fold(0.0, f64::max)
    );
    println!(
        "{:<52} {:>9.2} {:>9.2}",
        "ratio channel / bare loop (median route)",
        med(&p50s) / bare.p50,
        med(&p99s) / bare.p99
    );
    println!(
        "{:<52} {:>9.1} {:>9.1} {:>9.1}",
        "reader: taken at its tick minus due (all routes)", got[2], got[3], got[4]
    );
    println!(
        "{:<52} {:>9.1} {:>9.1}",
        "  the reader's own tick lateness", got[5], got[6]
    );
    println!(
        "{:<52} {:>9.2} {:>9.2}",
        "ratio reader / bare loop",
        got[2] / bare.p50,
        got[3] / bare.p99
    );
    println!(
        "reader: {:.0} messages taken, {:.0} late (not there at the tick of their due time)",
        got[0], got[1]
    );
    let delivered: f64 = ns.iter().sum();
    println!(
        "messages delivered: {delivered:.0} of {} sent ({} in flight at the end expected)",
        n * ROUTES as u64,
        (DELAY * RATE) as usize * ROUTES
    );
    // figures of a channel that delivered (almost) nothing mean nothing
    // (it happened: sources the channel refused as another run's)
    let expected = (n * ROUTES as u64) as f64 - ((DELAY * RATE) as usize * ROUTES) as f64;
    assert!(
        delivered >= 0.99 * expected,
        "the channel delivered {delivered} of the {expected} messages expected: these figures are not a measurement"
    );
    println!("channel process CPU time: {cpu:.2} s over {SECONDS} s ({:.1} % of one core), {:.2} us per message", cpu / SECONDS * 100.0, cpu / delivered * 1e6);
    let looped = stats["loop_cpu_s"].as_f64().unwrap_or(f64::NAN);
    println!(
        "  of which the loop (start to end of run) {looped:.2} s, {:.2} us per message ({:.2}x the bare forwarder's); the rest (start-up, logs into CSVs at the end) {:.2} us per message",
        looped / delivered * 1e6,
        looped / delivered * 1e6 / floor,
        (cpu - looped) / delivered * 1e6
    );
    let user = used.user;
    println!(
        "  user {:.2} us, system {:.2} us per message; {} wake-ups (voluntary switches), {:.1} messages per wake-up",
        user / delivered * 1e6,
        (cpu - user) / delivered * 1e6,
        used.wakes,
        delivered / (used.wakes.max(1) as f64)
    );
    println!(
        "  a bare timerfd wake-up costs {bare_cpu_per_wake:.1} us of CPU here: {:.2} us per message at the channel's wake-ups",
        bare_cpu_per_wake * used.wakes as f64 / delivered
    );
    let _ = std::fs::remove_dir_all(&dir);
    (med(&p50s), med(&p99s), looped / delivered * 1e6)
}
