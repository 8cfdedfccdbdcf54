//! The zenoh link over loopback: frames both ways, fan-out, membership.
#![cfg(feature = "zenoh")]
#![allow(clippy::disallowed_methods)] // the clock, for deadlines

use std::time::{Duration, Instant};

use curio_proto::net::{NetLearnerLink, NetSettings, NetWorkerLink, list_runs, query_status};
use curio_proto::{LearnerLink, RunId, WorkerLink};

/// A loopback port nobody listens on now.
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// Receives on the learner until `n` frames arrived or 10 s passed.
fn learner_frames(link: &mut NetLearnerLink, n: usize) -> Vec<(curio_proto::net::NetPeer, Vec<u8>)> {
    let deadline = Instant::now() + Duration::from_secs(10);
    let mut got = Vec::new();
    while got.len() < n && Instant::now() < deadline {
        link.recv(Duration::from_millis(50), &mut |p, f| got.push((p, f.to_vec()))).unwrap();
    }
    got
}

fn worker_frames(link: &mut NetWorkerLink, n: usize) -> Vec<Vec<u8>> {
    let deadline = Instant::now() + Duration::from_secs(10);
    let mut got = Vec::new();
    while got.len() < n && Instant::now() < deadline {
        link.recv(Duration::from_millis(50), &mut |f| got.push(f.to_vec())).unwrap();
    }
    got
}

fn until(what: &str, mut f: impl FnMut() -> bool) {
    let deadline = Instant::now() + Duration::from_secs(10);
    while !f() {
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn frames_travel_both_ways_fan_out_and_departures_are_seen() {
    let port = free_port();
    let run = RunId::new(&format!("net-test-{}", std::process::id())).unwrap();
    let mut learner =
        NetLearnerLink::open(&run, &NetSettings::with_endpoints(&[&format!("tcp/127.0.0.1:{port}")]))
            .unwrap();
    let connect = NetSettings::with_endpoints(&[&format!("tcp/127.0.0.1:{port}")]);
    let mut a = NetWorkerLink::open(&run, &connect).unwrap();
    let mut b = NetWorkerLink::open(&run, &connect).unwrap();
    until("the learner's token at both workers", || a.learner_alive().unwrap() && b.learner_alive().unwrap());
    assert!(a.epoch() >= 1, "the learner appeared once");

    // Up: each worker's frame arrives tagged with its own peer.
    until("the inboxes", || {
        a.send(b"from a").unwrap();
        b.send(b"from b").unwrap();
        let got = learner_frames(&mut learner, 2);
        got.iter().any(|(_, f)| f == b"from a") && got.iter().any(|(_, f)| f == b"from b")
    });
    a.send(b"again a").unwrap();
    let got = learner_frames(&mut learner, 1);
    let (peer_a, _) = got.iter().find(|(_, f)| f == b"again a").cloned().unwrap();
    b.send(b"again b").unwrap();
    let got = learner_frames(&mut learner, 1);
    let (peer_b, _) = got.iter().find(|(_, f)| f == b"again b").cloned().unwrap();
    assert_ne!(peer_a, peer_b);

    // Down: a frame to one peer reaches only that worker.
    learner.send(peer_a, b"to a").unwrap();
    assert_eq!(worker_frames(&mut a, 1), [b"to a".to_vec()]);
    assert!(worker_frames(&mut b, 0).is_empty());

    // Fan-out: one publication reaches both.
    assert!(learner.fans_out());
    learner.publish(b"everyone").unwrap();
    assert_eq!(worker_frames(&mut a, 1), [b"everyone".to_vec()]);
    assert_eq!(worker_frames(&mut b, 1), [b"everyone".to_vec()]);

    // Status is served to a probe.
    learner.publish_status(br#"{"ok":true}"#);
    let status = query_status(&connect, Some(&run), Duration::from_secs(3)).unwrap();
    assert_eq!(status, [(run.as_str().to_owned(), br#"{"ok":true}"#.to_vec())]);
    assert!(list_runs(&connect, Duration::from_secs(3)).unwrap().contains(&run.as_str().to_owned()));

    // A worker that goes is departed; the other is not.
    assert!(learner.departed(&[peer_a, peer_b]).unwrap().is_empty());
    drop(b);
    until("b's departure", || {
        learner.recv(Duration::from_millis(20), &mut |_, _| {}).unwrap();
        learner.departed(&[peer_a, peer_b]).unwrap() == [peer_b]
    });

    // The learner goes: the worker sees it.
    drop(learner);
    until("the learner's departure", || !a.learner_alive().unwrap());
}

#[test]
fn a_worker_started_before_its_learner_connects_when_it_comes() {
    let port = free_port();
    let run = RunId::new(&format!("net-late-{}", std::process::id())).unwrap();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let settings = NetSettings::with_endpoints(&[&endpoint]);
    assert!(NetWorkerLink::open(&run, &settings).is_err(), "nobody listens yet");
    let stop = std::sync::atomic::AtomicBool::new(false);
    let worker = std::thread::spawn(move || {
        NetWorkerLink::open_patiently(&run, &settings, Some(Duration::from_secs(20)), &stop).unwrap().unwrap()
    });
    std::thread::sleep(Duration::from_millis(600));
    let run = RunId::new(&format!("net-late-{}", std::process::id())).unwrap();
    let mut learner = NetLearnerLink::open(&run, &NetSettings::with_endpoints(&[&endpoint])).unwrap();
    let mut w = worker.join().unwrap();
    until("the connection", || w.learner_alive().unwrap());
    until("a frame", || {
        w.send(b"hi").unwrap();
        !learner_frames(&mut learner, 1).is_empty()
    });
}

#[test]
fn probes_of_an_endpoint_without_a_learner_fail_with_a_clear_message() {
    let port = free_port();
    let e = list_runs(
        &NetSettings::with_endpoints(&[&format!("tcp/127.0.0.1:{port}")]),
        Duration::from_millis(300),
    )
    .unwrap_err();
    assert!(e.to_string().contains("check the endpoint"), "{e}");
}
