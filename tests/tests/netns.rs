//! Tests of the network-namespace harness (`util/netns.rs`): hosts reach
//! each other through the hub's bridge, a cut host is unreachable until it
//! is restored, and no namespace outlives its cluster. They need root and
//! iproute2 (and `ping`, from iputils-ping); without them they fail.

mod util;

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use util::netns::{NetCluster, namespaces, remove_leftovers};

/// One ping from host `from` to host `to`, given up after one second.
fn ping(cluster: &NetCluster, from: usize, to: usize) -> bool {
    let out = cluster
        .command(from, "ping")
        .args(["-c1", "-W1", "-n", "-q", &cluster.addr(to)])
        .stdin(Stdio::null())
        .output()
        .expect("run ping through `ip netns exec`");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !stderr.contains("No such file") && !stderr.contains("not found"),
        "`ping` is missing (apt-get install iputils-ping): {stderr}"
    );
    out.status.success()
}

/// Pings until one answers, for at most `patience`.
fn ping_within(cluster: &NetCluster, from: usize, to: usize, patience: Duration) -> bool {
    let deadline = Instant::now() + patience;
    loop {
        if ping(cluster, from, to) {
            return true;
        }
        if Instant::now() >= deadline {
            return false;
        }
    }
}

fn cluster_namespaces(all: &[String], cluster_host0: &str) -> Vec<String> {
    let base = cluster_host0.strip_suffix("-0").expect("host 0's name ends in -0");
    all.iter().filter(|n| n.starts_with(&format!("{base}-"))).cloned().collect()
}

#[test]
fn hosts_reach_each_other_through_the_bridge_and_clusters_do_not_clash() {
    let a = NetCluster::new("reach", 3);
    let b = NetCluster::new("reach", 2);
    assert_eq!((a.hosts(), b.hosts()), (3, 2));
    assert_eq!(a.addr(0), "10.77.0.1");
    assert_eq!(a.addr(2), "10.77.0.3");
    for (from, to) in [(0, 1), (1, 2), (2, 0)] {
        assert!(ping_within(&a, from, to, Duration::from_secs(10)), "host {from} cannot reach host {to}");
    }
    // The second cluster uses the same addresses on its own bridge.
    assert!(
        ping_within(&b, 1, 0, Duration::from_secs(10)),
        "the second cluster's hosts cannot reach each other"
    );
    // A namespace holds only its own address and lo.
    let out = a.command(1, "ip").args(["-o", "-4", "addr", "show"]).output().unwrap();
    let addrs = String::from_utf8_lossy(&out.stdout);
    assert!(addrs.contains("10.77.0.2/24") && addrs.contains("127.0.0.1/8"), "{addrs}");
    assert!(!addrs.contains("10.77.0.1/"), "{addrs}");
}

#[test]
fn a_cut_host_is_unreachable_until_it_is_restored() {
    let c = NetCluster::new("cut", 2);
    assert!(ping_within(&c, 0, 1, Duration::from_secs(10)), "no link before the cut");
    c.cut(1);
    assert!(!ping(&c, 0, 1), "host 1 answers while cut");
    assert!(!ping(&c, 1, 0), "host 1 reaches host 0 while cut");
    c.restore(1);
    assert!(ping_within(&c, 0, 1, Duration::from_secs(10)), "host 1 unreachable after the restore");
    assert!(ping_within(&c, 1, 0, Duration::from_secs(10)), "host 1 cannot reach host 0 after the restore");
}

#[test]
fn a_command_runs_inside_its_host_with_the_programs_own_pid() {
    let c = NetCluster::new("pid", 1);
    let child = c
        .command(0, "sh")
        .args(["-c", "echo $$; ip -o -4 addr show dev eth0"])
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let pid = child.id();
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some(pid.to_string().as_str()), "the child is not the program itself");
    assert!(lines.next().is_some_and(|l| l.contains("10.77.0.1/24")), "{text}");
}

#[test]
fn killing_the_child_kills_the_program() {
    let c = NetCluster::new("kill", 1);
    let mut child = c.command(0, "sleep").arg("60").spawn().unwrap();
    let started = Instant::now();
    child.kill().unwrap();
    let status = child.wait().unwrap();
    assert!(!status.success());
    assert!(started.elapsed() < Duration::from_secs(30));
    // Nothing of it is left in the namespace.
    let out = Command::new("ip").args(["netns", "pids", c.netns(0)]).output().unwrap();
    assert_eq!(String::from_utf8_lossy(&out.stdout).trim(), "", "processes left in the namespace");
}

#[test]
fn no_namespace_outlives_its_cluster_even_on_panic() {
    let c = NetCluster::new("drop", 2);
    let host0 = c.netns(0).to_owned();
    let mine = cluster_namespaces(&namespaces(), &host0);
    assert_eq!(mine.len(), 3, "hub and two hosts: {mine:?}");
    drop(c);
    assert_eq!(cluster_namespaces(&namespaces(), &host0), Vec::<String>::new());

    let (tx, rx) = std::sync::mpsc::channel();
    let panicked = std::thread::spawn(move || {
        let c = NetCluster::new("drop", 1);
        tx.send(c.netns(0).to_owned()).unwrap();
        panic!("a test fails with its cluster up");
    })
    .join();
    assert!(panicked.is_err());
    let host0 = rx.recv().unwrap();
    assert_eq!(cluster_namespaces(&namespaces(), &host0), Vec::<String>::new());
}

#[test]
fn namespaces_of_dead_test_processes_are_removed() {
    // A pid that certainly ended: a child that has been waited for.
    let mut gone = Command::new("true").spawn().unwrap();
    let pid = gone.id();
    gone.wait().unwrap();
    let stale = format!("curio-nt-{pid}-0-stale-hub");
    let alive = format!("curio-nt-{}-9999-stale-hub", std::process::id());
    for name in [&stale, &alive] {
        assert!(Command::new("ip").args(["netns", "add", name]).status().unwrap().success());
    }
    remove_leftovers();
    let left = namespaces();
    let _ = Command::new("ip").args(["netns", "delete", &alive]).status();
    assert!(!left.contains(&stale), "the namespace of a dead process is left");
    assert!(left.contains(&alive), "the namespace of a live process was removed");
}

/// Without the privileges, a cluster is not silently skipped: `new`
/// panics naming what it needs. Runs one of the tests above again as user
/// `nobody` (uid 65534, through util-linux's `setpriv`).
#[test]
fn without_privileges_a_cluster_panics_saying_what_it_needs() {
    let exe = std::env::current_exe().unwrap();
    let out = Command::new("setpriv")
        .args(["--reuid=65534", "--regid=65534", "--clear-groups", "--inh-caps=-all", "--bounding-set=-all"])
        .arg(&exe)
        .args(["--exact", "a_command_runs_inside_its_host_with_the_programs_own_pid", "--test-threads=1"])
        .env("RUST_BACKTRACE", "0")
        .output()
        .expect("run setpriv (util-linux)");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(!out.status.success(), "the test passed without privileges: {text}");
    assert!(text.contains("1 failed"), "{text}");
    assert!(text.contains("need root (CAP_SYS_ADMIN and CAP_NET_ADMIN)"), "{text}");
}
