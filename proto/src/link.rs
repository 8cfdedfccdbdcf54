//! The link: how codec frames travel between a learner and its workers.
//!
//! A transport (iceoryx2 shared memory on one host, a network later)
//! implements the two halves of this module and nothing else. Everything a
//! protocol needs on top (hellos and welcomes, leases, results, heartbeats,
//! quarantine, shutdown) lives once, in the learner's pool driver and the
//! worker's session, which take a link from outside. A link moves frames
//! (the byte strings [`codec::encode`](crate::codec::encode) produces) and
//! never looks inside them.
//!
//! - [`LearnerLink`]: the learner's end. Frames arrive tagged with a
//!   [`LearnerLink::Peer`], the link's own idea of who sent them (for shared
//!   memory the sender's mailbox), and answers go back to that peer. Sending
//!   never blocks the learner: a frame a peer cannot take now is dropped and
//!   reported as [`Delivery::Dropped`] (leases come back at their deadline).
//! - [`WorkerLink`]: a worker's end. Only frames from the learner are handed
//!   over; a send waits a bounded time for room and is then dropped. Its
//!   [`WorkerLink::Sender`] is a cheap clone that episode threads use to send
//!   results the moment they are ready, so results never wait for the
//!   session thread's receive to time out.
//!
//! Both traits have capabilities with defaults that a link without them
//! (shared memory) never overrides: a learner link that reaches every
//! worker with one frame says so ([`LearnerLink::fans_out`]) and
//! [`LearnerLink::publish`]es the policies of an iteration once; a link
//! that can serve the run's status to `curio status` takes it with
//! [`LearnerLink::publish_status`]; a worker link whose learner can come
//! and go counts those changes ([`WorkerLink::epoch`]), so that the worker
//! says hello again. [`Pair`] drives two learner links (shared memory and a
//! network) as one.

use core::fmt::Debug;
use core::hash::Hash;
use core::time::Duration;

/// What became of a frame that was sent.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Delivery {
    /// The peer's buffer took it.
    Delivered,
    /// Nobody took it: no reader is connected, or its buffer is full.
    Dropped,
}

impl Delivery {
    /// Whether the frame was delivered.
    #[must_use]
    pub fn delivered(self) -> bool {
        self == Delivery::Delivered
    }
}

/// Why a link failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum LinkError {
    /// The transport below the link failed; its message says what to do.
    #[error(transparent)]
    Transport(Box<dyn std::error::Error + Send + Sync + 'static>),
}

impl LinkError {
    /// Wraps a transport's own error.
    pub fn transport(e: impl std::error::Error + Send + Sync + 'static) -> Self {
        Self::Transport(Box::new(e))
    }
}

/// The learner's end of a link (module docs).
pub trait LearnerLink {
    /// Who sent a frame: an opaque id that is only meaningful to this link.
    type Peer: Copy + Ord + Hash + Debug + core::fmt::Display;

    /// What a peer is called in log lines, e.g. `"mailbox"`.
    const PEER_KIND: &'static str;

    /// What `peer` is called in log lines; [`PEER_KIND`](Self::PEER_KIND)
    /// unless the link has peers of several kinds ([`Pair`]).
    fn peer_kind(&self, _peer: Self::Peer) -> &'static str {
        Self::PEER_KIND
    }

    /// Waits up to `timeout` for frames and hands each to `on_frame` with
    /// its sender; returns how many were handed over.
    ///
    /// # Errors
    /// [`LinkError`] if the transport fails.
    fn recv(
        &mut self,
        timeout: Duration,
        on_frame: &mut dyn FnMut(Self::Peer, &[u8]),
    ) -> Result<usize, LinkError>;

    /// Sends `frame` to `peer` without waiting for room.
    ///
    /// # Errors
    /// [`LinkError`] if the peer cannot be reached at all (for shared
    /// memory: its mailbox cannot be opened).
    fn send(&mut self, peer: Self::Peer, frame: &[u8]) -> Result<Delivery, LinkError>;

    /// Which of `peers` are gone (their process died or left); also lets
    /// the link clean up what dead peers left behind.
    ///
    /// # Errors
    /// [`LinkError`] if the transport cannot tell.
    fn departed(&mut self, peers: &[Self::Peer]) -> Result<Vec<Self::Peer>, LinkError>;

    /// Forgets what the link keeps for `peer` (its outbox): it is retired,
    /// or its refusal has been delivered or lingered long enough.
    fn release(&mut self, peer: Self::Peer);

    /// Whether [`publish`](Self::publish) reaches every worker of the run
    /// with one frame. Default false: the learner then sends each worker
    /// what it needs with [`send`](Self::send).
    fn fans_out(&self) -> bool {
        false
    }

    /// Sends `frame` to every worker of the run at once, without waiting
    /// for room. Default: [`Delivery::Dropped`] (the link cannot).
    ///
    /// # Errors
    /// [`LinkError`] if the transport fails.
    fn publish(&mut self, _frame: &[u8]) -> Result<Delivery, LinkError> {
        Ok(Delivery::Dropped)
    }

    /// Takes the run's status (a JSON document), which the learner hands
    /// over about once a second, to serve it to whoever asks (`curio
    /// status`). Default: dropped.
    fn publish_status(&mut self, _status: &[u8]) {}
}

/// A cloneable handle that sends frames to the learner (module docs).
pub trait FrameSender: Send + 'static {
    /// Sends `frame` to the learner, waiting a bounded time for room.
    ///
    /// # Errors
    /// [`LinkError`] if the transport fails.
    fn send(&self, frame: &[u8]) -> Result<Delivery, LinkError>;
}

/// A worker's end of a link (module docs).
pub trait WorkerLink {
    /// What episode threads send their results with.
    type Sender: FrameSender + Clone;

    /// Waits up to `timeout` for frames from the learner and hands each to
    /// `on_frame`; frames from anyone else are dropped. Returns how many
    /// were handed over.
    ///
    /// # Errors
    /// [`LinkError`] if the transport fails.
    fn recv(&mut self, timeout: Duration, on_frame: &mut dyn FnMut(&[u8])) -> Result<usize, LinkError>;

    /// A sender to the learner for another thread.
    fn sender(&self) -> Self::Sender;

    /// Sends `frame` to the learner, waiting a bounded time for room.
    ///
    /// # Errors
    /// [`LinkError`] if the transport fails.
    fn send(&mut self, frame: &[u8]) -> Result<Delivery, LinkError> {
        self.sender().send(frame)
    }

    /// Whether the learner's process lives.
    ///
    /// # Errors
    /// [`LinkError`] if the transport cannot tell.
    fn learner_alive(&mut self) -> Result<bool, LinkError>;

    /// A number that increases whenever the link (re)gained its learner or
    /// reopened its session (after a network cut, a learner restart): the
    /// learner may have forgotten the worker, which then says hello again.
    /// Default 0, for ever: the link's learner never comes back.
    fn epoch(&self) -> u64 {
        0
    }
}

/// A peer of a [`Pair`]: of its first link or of its second.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum PairPeer<PA, PB> {
    /// A peer of the first link.
    First(PA),
    /// A peer of the second link.
    Second(PB),
}

impl<PA: core::fmt::Display, PB: core::fmt::Display> core::fmt::Display for PairPeer<PA, PB> {
    /// The inner peer's own name; [`LearnerLink::peer_kind`] says which
    /// link's it is.
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::First(p) => p.fmt(f),
            Self::Second(p) => p.fmt(f),
        }
    }
}

/// Two learner links driven as one (the workers of one run reached over
/// shared memory and over a network at once).
///
/// [`recv`](LearnerLink::recv) waits on both without starving either: it
/// waits on the first for at most [`Pair::FIRST_WAIT`] at a time, then
/// drains the second without waiting, until a frame arrived or the timeout
/// is spent. Sends, departures and releases go to the peer's own link;
/// [`publish`](LearnerLink::publish) goes to each link that fans out, the
/// status to both. A pair fans out if either link does; the workers of the
/// other then ask for each published update, which the learner sends them
/// one by one.
#[derive(Debug)]
pub struct Pair<A, B> {
    /// The first link.
    pub first: A,
    /// The second link.
    pub second: B,
}

impl<A, B> Pair<A, B> {
    /// The longest the first link is waited on before the second is
    /// looked at.
    pub const FIRST_WAIT: Duration = Duration::from_millis(2);

    /// Both links as one.
    pub fn new(first: A, second: B) -> Self {
        Self { first, second }
    }
}

impl<A: LearnerLink, B: LearnerLink> LearnerLink for Pair<A, B> {
    type Peer = PairPeer<A::Peer, B::Peer>;

    const PEER_KIND: &'static str = "peer";

    fn peer_kind(&self, peer: Self::Peer) -> &'static str {
        match peer {
            PairPeer::First(p) => self.first.peer_kind(p),
            PairPeer::Second(p) => self.second.peer_kind(p),
        }
    }

    fn recv(
        &mut self,
        timeout: Duration,
        on_frame: &mut dyn FnMut(Self::Peer, &[u8]),
    ) -> Result<usize, LinkError> {
        let start = std::time::Instant::now();
        loop {
            let left = timeout.saturating_sub(start.elapsed());
            let mut n =
                self.first.recv(left.min(Self::FIRST_WAIT), &mut |p, f| on_frame(PairPeer::First(p), f))?;
            n += self.second.recv(Duration::ZERO, &mut |p, f| on_frame(PairPeer::Second(p), f))?;
            if n > 0 || start.elapsed() >= timeout {
                return Ok(n);
            }
        }
    }

    fn send(&mut self, peer: Self::Peer, frame: &[u8]) -> Result<Delivery, LinkError> {
        match peer {
            PairPeer::First(p) => self.first.send(p, frame),
            PairPeer::Second(p) => self.second.send(p, frame),
        }
    }

    fn departed(&mut self, peers: &[Self::Peer]) -> Result<Vec<Self::Peer>, LinkError> {
        let (mut a, mut b) = (Vec::new(), Vec::new());
        for peer in peers {
            match *peer {
                PairPeer::First(p) => a.push(p),
                PairPeer::Second(p) => b.push(p),
            }
        }
        let mut gone = Vec::new();
        if !a.is_empty() {
            gone.extend(self.first.departed(&a)?.into_iter().map(PairPeer::First));
        }
        if !b.is_empty() {
            gone.extend(self.second.departed(&b)?.into_iter().map(PairPeer::Second));
        }
        Ok(gone)
    }

    fn release(&mut self, peer: Self::Peer) {
        match peer {
            PairPeer::First(p) => self.first.release(p),
            PairPeer::Second(p) => self.second.release(p),
        }
    }

    fn fans_out(&self) -> bool {
        self.first.fans_out() || self.second.fans_out()
    }

    fn publish(&mut self, frame: &[u8]) -> Result<Delivery, LinkError> {
        let mut delivery = Delivery::Dropped;
        if self.first.fans_out() && self.first.publish(frame)?.delivered() {
            delivery = Delivery::Delivered;
        }
        if self.second.fans_out() && self.second.publish(frame)?.delivered() {
            delivery = Delivery::Delivered;
        }
        Ok(delivery)
    }

    fn publish_status(&mut self, status: &[u8]) {
        self.first.publish_status(status);
        self.second.publish_status(status);
    }
}

#[cfg(test)]
mod tests {
    use std::collections::VecDeque;
    use std::time::Instant;

    use super::*;

    /// A learner link over a queue of frames; `endless` always has one more.
    #[derive(Default)]
    struct Queue {
        frames: VecDeque<(u8, Vec<u8>)>,
        endless: bool,
        fans_out: bool,
        sent: Vec<(u8, Vec<u8>)>,
        published: usize,
        statuses: usize,
        released: Vec<u8>,
    }

    impl LearnerLink for Queue {
        type Peer = u8;
        const PEER_KIND: &'static str = "queue peer";

        fn recv(
            &mut self,
            timeout: Duration,
            on_frame: &mut dyn FnMut(u8, &[u8]),
        ) -> Result<usize, LinkError> {
            if self.endless {
                on_frame(0, b"more");
                return Ok(1);
            }
            if self.frames.is_empty() {
                std::thread::sleep(timeout);
            }
            let n = self.frames.len();
            for (peer, frame) in self.frames.drain(..) {
                on_frame(peer, &frame);
            }
            Ok(n)
        }

        fn send(&mut self, peer: u8, frame: &[u8]) -> Result<Delivery, LinkError> {
            self.sent.push((peer, frame.to_vec()));
            Ok(Delivery::Delivered)
        }

        fn departed(&mut self, peers: &[u8]) -> Result<Vec<u8>, LinkError> {
            Ok(peers.iter().copied().filter(|p| *p >= 100).collect())
        }

        fn release(&mut self, peer: u8) {
            self.released.push(peer);
        }

        fn fans_out(&self) -> bool {
            self.fans_out
        }

        fn publish(&mut self, _frame: &[u8]) -> Result<Delivery, LinkError> {
            self.published += 1;
            Ok(Delivery::Delivered)
        }

        fn publish_status(&mut self, _status: &[u8]) {
            self.statuses += 1;
        }
    }

    #[test]
    fn a_pair_receives_from_both_without_starving_either_and_routes_by_peer() {
        // A first link that never runs dry does not keep the second's
        // frames waiting.
        let first = Queue { endless: true, ..Queue::default() };
        let second = Queue { frames: VecDeque::from([(7, b"net".to_vec())]), ..Queue::default() };
        let mut pair = Pair::new(first, second);
        let mut got = Vec::new();
        pair.recv(Duration::from_secs(5), &mut |p, f| got.push((p, f.to_vec()))).unwrap();
        assert_eq!(got, [(PairPeer::First(0), b"more".to_vec()), (PairPeer::Second(7), b"net".to_vec())]);

        // Two empty links: the receive waits for its timeout, no longer
        // than a little over it.
        let mut pair = Pair::new(Queue::default(), Queue::default());
        let start = Instant::now();
        let n = pair.recv(Duration::from_millis(30), &mut |_, _| panic!("no frames")).unwrap();
        assert_eq!(n, 0);
        assert!(start.elapsed() >= Duration::from_millis(30) && start.elapsed() < Duration::from_secs(5));

        // Sends, departures and releases go to the peer's own link.
        pair.send(PairPeer::First(3), b"a").unwrap();
        pair.send(PairPeer::Second(3), b"b").unwrap();
        assert_eq!(
            (pair.first.sent.as_slice(), pair.second.sent.as_slice()),
            (&[(3, b"a".to_vec())][..], &[(3, b"b".to_vec())][..])
        );
        let gone = pair.departed(&[PairPeer::First(1), PairPeer::First(100), PairPeer::Second(101)]).unwrap();
        assert_eq!(gone, [PairPeer::First(100), PairPeer::Second(101)]);
        pair.release(PairPeer::Second(9));
        assert_eq!((pair.first.released.len(), pair.second.released.as_slice()), (0, &[9][..]));
        assert_eq!(pair.peer_kind(PairPeer::Second(9)), "queue peer");
        assert_eq!(PairPeer::<u8, u8>::Second(9).to_string(), "9");

        // Publishing goes where a link fans out; the status to both.
        assert!(!pair.fans_out());
        assert_eq!(pair.publish(b"u").unwrap(), Delivery::Dropped);
        pair.second.fans_out = true;
        assert!(pair.fans_out());
        assert_eq!(pair.publish(b"u").unwrap(), Delivery::Delivered);
        assert_eq!((pair.first.published, pair.second.published), (0, 1));
        pair.publish_status(b"{}");
        assert_eq!((pair.first.statuses, pair.second.statuses), (1, 1));
    }
}
