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

    /// Whether [`LearnerLink::publish`] reaches every worker at once.
    fn fans_out(&self) -> bool {
        false
    }

    /// Sends `frame` to every worker of the run at once.
    ///
    /// # Errors
    /// [`LinkError`] if the transport fails.
    fn publish(&mut self, frame: &[u8]) -> Result<Delivery, LinkError> {
        let _ = frame;
        Ok(Delivery::Dropped)
    }

    /// The learner's status (JSON), about once a second, for a link that
    /// serves it to `curio status`.
    fn publish_status(&mut self, status: &[u8]) {
        let _ = status;
    }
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

    /// Increases whenever the link (re)gained its learner or opened its
    /// session anew: the learner may have forgotten the worker.
    fn epoch(&self) -> u64 {
        0
    }
}
