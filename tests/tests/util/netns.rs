//! Hosts in network namespaces, for process tests of the network transport:
//! a hub namespace holds a bridge, and every host namespace is joined to it
//! by a veth pair, like machines on one switch.
//!
//! ```text
//!   hub:           br0 (a bridge)
//!                 /   \
//!               h0     h1     …   the hub's ends of the veth pairs
//!               |      |
//!   hosts:      eth0   eth0   …   host i: 10.77.0.(i+1)/24, and lo
//! ```
//!
//! Each cluster has its own hub, so every cluster uses the same addresses
//! without clashing, and the interfaces are created inside the namespaces
//! (never in the test machine's own), so their names are short and fixed.
//! The namespaces are named `curio-nt-<pid>-<n>-<tag>-hub` and
//! `curio-nt-<pid>-<n>-<tag>-<i>` (pid of the test process, `n` counts the
//! clusters of the process). [`NetCluster::new`] removes the namespaces of
//! test processes that no longer live, and dropping a cluster (also while
//! a test panics) removes its own.
//!
//! A program with its log collected, killed when dropped:
//! `Proc::start("ip", &["netns", "exec", cluster.netns(i), WORKER, …])`,
//! the same command [`NetCluster::command`] builds. Stop the programs
//! before the cluster is dropped (declare the cluster first, so that it is
//! dropped last).
//!
//! This needs root (CAP_SYS_ADMIN and CAP_NET_ADMIN) and iproute2's `ip`;
//! without them [`NetCluster::new`] panics saying so. A test that uses it
//! never passes without having run.

use std::process::{Command, Output};
use std::sync::atomic::{AtomicU32, Ordering};
use std::thread;
use std::time::{Duration, Instant};

/// The prefix of every namespace this harness creates.
const PREFIX: &str = "curio-nt-";

/// How long a link may take to come up or go down.
const LINK_PATIENCE: Duration = Duration::from_secs(10);

/// A hub namespace with a bridge and `hosts` namespaces on it.
#[derive(Debug)]
pub struct NetCluster {
    /// The hub namespace's name, once created.
    hub: Option<String>,
    /// The host namespaces' names, in order, as far as created.
    hosts: Vec<String>,
}

impl NetCluster {
    /// Creates the hub and `hosts` hosts (at most 253), every link up.
    /// `tag` (lower-case letters, digits and `-`) names the test in the
    /// namespaces' names.
    ///
    /// # Panics
    /// If a namespace or link cannot be created, with `ip`'s message and
    /// what is needed (root, iproute2); namespaces created so far are
    /// removed.
    pub fn new(tag: &str, hosts: usize) -> NetCluster {
        assert!(
            !tag.is_empty() && tag.chars().all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '-'),
            "a cluster tag is lower-case letters, digits and `-`, not {tag:?}"
        );
        assert!((1..=253).contains(&hosts), "a cluster has 1 to 253 hosts, not {hosts}");
        remove_leftovers();
        static NEXT: AtomicU32 = AtomicU32::new(0);
        let n = NEXT.fetch_add(1, Ordering::Relaxed);
        let base = format!("{PREFIX}{}-{n}-{tag}", std::process::id());
        // Built step by step so that a failure half-way drops (and removes)
        // what exists.
        let mut cluster = NetCluster { hub: None, hosts: Vec::with_capacity(hosts) };
        let hub = format!("{base}-hub");
        ip(&["netns", "add", &hub]);
        cluster.hub = Some(hub.clone());
        ip(&["-n", &hub, "link", "set", "lo", "up"]);
        ip(&["-n", &hub, "link", "add", "br0", "type", "bridge"]);
        ip(&["-n", &hub, "link", "set", "br0", "up"]);
        for i in 0..hosts {
            let host = format!("{base}-{i}");
            ip(&["netns", "add", &host]);
            cluster.hosts.push(host.clone());
            let port = hub_port(i);
            ip(&["-n", &host, "link", "set", "lo", "up"]);
            ip(&["-n", &hub, "link", "add", &port, "type", "veth", "peer", "name", "eth0", "netns", &host]);
            ip(&["-n", &hub, "link", "set", &port, "master", "br0"]);
            ip(&["-n", &hub, "link", "set", &port, "up"]);
            ip(&["-n", &host, "addr", "add", &format!("{}/24", cluster.addr(i)), "dev", "eth0"]);
            ip(&["-n", &host, "link", "set", "eth0", "up"]);
        }
        for i in 0..hosts {
            cluster.wait_link(i, true);
        }
        cluster
    }

    /// The number of hosts.
    pub fn hosts(&self) -> usize {
        self.hosts.len()
    }

    /// Host `i`'s address, `10.77.0.(i+1)`.
    pub fn addr(&self, i: usize) -> String {
        self.check(i);
        format!("10.77.0.{}", i + 1)
    }

    /// Host `i`'s namespace name, for `ip netns exec` and `ip -n`.
    pub fn netns(&self, i: usize) -> &str {
        self.check(i);
        &self.hosts[i]
    }

    /// A command that runs `program` inside host `i`'s namespace; add its
    /// arguments with `.arg`/`.args`. `ip netns exec` enters the namespace
    /// and then executes the program in its own place, so the child's pid
    /// is the program's: killing the child kills the program.
    pub fn command(&self, i: usize, program: &str) -> Command {
        let mut cmd = Command::new("ip");
        cmd.args(["netns", "exec", self.netns(i), program]);
        cmd
    }

    /// Cuts host `i` off: its link goes down on the hub's side, as if its
    /// cable were pulled. Returns once the host sees no carrier.
    pub fn cut(&self, i: usize) {
        self.check(i);
        ip(&["-n", self.hub(), "link", "set", &hub_port(i), "down"]);
        self.wait_link(i, false);
    }

    /// Undoes [`NetCluster::cut`]: returns once the host's link is up again.
    pub fn restore(&self, i: usize) {
        self.check(i);
        ip(&["-n", self.hub(), "link", "set", &hub_port(i), "up"]);
        self.wait_link(i, true);
    }

    fn hub(&self) -> &str {
        self.hub.as_deref().expect("the hub exists once the cluster is built")
    }

    fn check(&self, i: usize) {
        assert!(i < self.hosts.len(), "host {i} of a cluster of {}", self.hosts.len());
    }

    /// Waits until host `i`'s `eth0` has (or has lost) its carrier.
    fn wait_link(&self, i: usize, up: bool) {
        let deadline = Instant::now() + LINK_PATIENCE;
        loop {
            let out = ip(&["-n", &self.hosts[i], "-o", "link", "show", "dev", "eth0"]);
            let text = String::from_utf8_lossy(&out.stdout);
            let has_carrier = text.contains("LOWER_UP") && !text.contains("NO-CARRIER");
            if has_carrier == up {
                return;
            }
            assert!(
                Instant::now() < deadline,
                "host {i}'s link is still {} after {LINK_PATIENCE:?}: {text}",
                if up { "down" } else { "up" }
            );
            thread::sleep(Duration::from_millis(10));
        }
    }
}

impl Drop for NetCluster {
    /// Removes the namespaces. Processes still running in one keep it
    /// alive, without a name, until they end: stop them first.
    fn drop(&mut self) {
        for name in self.hosts.iter().chain(self.hub.iter()) {
            let _ = Command::new("ip").args(["netns", "delete", name]).output();
        }
    }
}

/// The name of host `i`'s end of its veth pair, inside the hub.
fn hub_port(i: usize) -> String {
    format!("h{i}")
}

/// Runs `ip ARGS`, panicking with its message and what it needs if it fails.
fn ip(args: &[&str]) -> Output {
    let out = Command::new("ip").args(args).output().unwrap_or_else(|e| {
        panic!("cannot run `ip` ({e}): the network-namespace tests need iproute2 (apt-get install iproute2)")
    });
    if !out.status.success() {
        panic!(
            "`ip {}` failed ({}): {}\nthe network-namespace tests need root (CAP_SYS_ADMIN and CAP_NET_ADMIN), \
             iproute2 and a kernel with network namespaces, veth and bridge",
            args.join(" "),
            out.status,
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    out
}

/// The namespaces of this harness, by name.
pub fn namespaces() -> Vec<String> {
    let out = ip(&["netns", "list"]);
    String::from_utf8_lossy(&out.stdout)
        .lines()
        // `ip netns list` prints `name (id: 3)` for namespaces with an id.
        .filter_map(|line| line.split_whitespace().next())
        .filter(|name| name.starts_with(PREFIX))
        .map(str::to_owned)
        .collect()
}

/// Removes the namespaces of test processes that died without dropping
/// their clusters (a `kill -9`, an abort). A pid that was taken again by
/// another process keeps its namespaces until that one ends too.
pub fn remove_leftovers() {
    for name in namespaces() {
        let Some(pid) = name[PREFIX.len()..].split('-').next().and_then(|p| p.parse::<u32>().ok()) else {
            continue;
        };
        if !std::path::Path::new(&format!("/proc/{pid}")).exists() {
            let _ = Command::new("ip").args(["netns", "delete", &name]).output();
        }
    }
}
