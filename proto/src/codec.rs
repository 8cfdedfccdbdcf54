//! The one module that knows how [`Message`]s become bytes.
//!
//! A frame is
//!
//! | bytes  | field                                   |
//! |--------|-----------------------------------------|
//! | 0..4   | [`MAGIC`], `b"CRIO"`                    |
//! | 4..8   | protocol version, `u32` little endian   |
//! | 8..12  | payload length `n`, `u32` little endian |
//! | 12..   | payload: `n` bytes, the [`Message`]     |
//!
//! The payload is bincode 2 with its standard configuration (little endian,
//! variable-length integers) through serde. Nothing else in the workspace
//! calls bincode, so that the encoding can be replaced here alone.
//!
//! [`decode`] takes untrusted bytes. It tells [`DecodeError::Incomplete`]
//! ("read more and call again") from every other error ("drop the message
//! or the peer"), checks the header's length against [`MAX_PAYLOAD`] before
//! touching the payload, and decodes with a byte limit, so that no forged
//! length prefix can make it allocate more than [`MAX_PAYLOAD`] bytes.
//! [`validate`] then checks what the bytes mean: finite numbers, consistent
//! lengths, valid snapshots, bounded names and counts
//! ([`limits`]).

use std::ops::RangeInclusive;

use crate::bounds::BoxBounds;
use crate::episode::EpisodeFailure;
use crate::policy::{PolicySnapshot, SnapshotError};
use crate::wire::version::{MIN_SUPPORTED, PROTOCOL_VERSION};
use crate::wire::{LeasePolicy, Message, RefusalReason, ShutdownReason};

#[cfg(test)]
mod tests;

/// The first four bytes of every frame.
pub const MAGIC: [u8; 4] = *b"CRIO";

/// Bytes before the payload: magic, version, length.
pub const HEADER_LEN: usize = 12;

/// The largest payload accepted, 64 MiB.
///
/// The largest legitimate messages are leases and policy updates that carry
/// a snapshot per episode (LocalREPS): 1024 episodes with a 25-dimensional
/// Gaussian each (mean and Cholesky factor, 650 numbers) are about 5.3 MB, a
/// 100-component mixture on the reaching task about 0.6 MB. 64 MiB leaves
/// ten times that headroom while bounding what one message from an untrusted
/// peer can make a receiver buffer and allocate. It is also the byte limit
/// given to bincode: a `String` length prefix claims its bytes against it
/// before any allocation, so a forged prefix fails instead of aborting the
/// process on an impossible allocation.
pub const MAX_PAYLOAD: usize = 64 << 20;

const _: () = assert!(MAX_PAYLOAD <= u32::MAX as usize);

/// Semantic bounds that [`validate`] enforces.
pub mod limits {
    /// Longest name (worker, task, run), in bytes.
    pub const MAX_NAME_LEN: usize = 256;
    /// Longest free text (failure messages, refusal and quarantine
    /// details), in bytes.
    pub const MAX_TEXT_LEN: usize = 4096;
    /// Largest context or action dimension.
    pub const MAX_DIM: usize = 1024;
    /// Most episodes in one lease or results message, and the largest
    /// capacity a worker may announce.
    pub const MAX_EPISODES: usize = 1 << 16;
    /// Most snapshots in one lease or policy update.
    pub const MAX_POLICIES: usize = MAX_EPISODES;
    /// Most components of one mixture snapshot.
    pub const MAX_COMPONENTS: usize = 1024;
    /// Most diagnostics of one episode.
    pub const MAX_DIAGNOSTICS: usize = 256;
    /// Most reasons in one refusal.
    pub const MAX_REASONS: usize = 16;
    /// Most `(name, value)` facts in a [`Hello`](crate::Hello).
    pub const MAX_FACTS: usize = 32;
}

use limits::*;

/// Why bytes are not (yet) a message.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum DecodeError {
    /// The frame is not complete: read at least `needed` more bytes and
    /// decode again. The only error that is not the peer's fault.
    #[error("incomplete frame: {needed} more bytes needed")]
    Incomplete {
        /// At least this many more bytes.
        needed: usize,
    },
    /// The bytes do not start with [`MAGIC`].
    #[error("not a curio frame: it starts with {found:02x?} instead of {MAGIC:02x?}")]
    BadMagic {
        /// The first bytes (up to four).
        found: Vec<u8>,
    },
    /// The peer speaks a protocol version this build cannot decode.
    #[error(
        "protocol version {found} is not supported, this build decodes {}..={}; upgrade the older side",
        supported.start(),
        supported.end()
    )]
    UnsupportedVersion {
        /// The frame's version.
        found: u32,
        /// The versions this build decodes.
        supported: RangeInclusive<u32>,
    },
    /// The header announces a payload above [`MAX_PAYLOAD`].
    #[error("the frame announces a {len}-byte payload, at most {max} are accepted")]
    TooLarge {
        /// The announced length.
        len: usize,
        /// [`MAX_PAYLOAD`].
        max: usize,
    },
    /// The payload is not a message.
    #[error("malformed payload: {0}")]
    Malformed(String),
}

/// Why a message cannot be encoded.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum EncodeError {
    /// The payload would exceed [`MAX_PAYLOAD`]; split the lease or update.
    #[error(
        "the message encodes to {len} bytes, at most {max} fit in a frame; send fewer episodes or snapshots per message"
    )]
    TooLarge {
        /// The payload length.
        len: usize,
        /// [`MAX_PAYLOAD`].
        max: usize,
    },
    /// The serialiser failed.
    #[error("cannot encode the message: {0}")]
    Serialize(String),
}

fn config() -> impl bincode::config::Config {
    bincode::config::standard().with_limit::<MAX_PAYLOAD>()
}

/// Encodes a message into one frame.
pub fn try_encode(msg: &Message) -> Result<Vec<u8>, EncodeError> {
    let mut frame = Vec::with_capacity(256);
    frame.extend_from_slice(&MAGIC);
    frame.extend_from_slice(&PROTOCOL_VERSION.to_le_bytes());
    frame.extend_from_slice(&[0; 4]);
    bincode::serde::encode_into_std_write(msg, &mut frame, config())
        .map_err(|e| EncodeError::Serialize(e.to_string()))?;
    let len = frame.len() - HEADER_LEN;
    if len > MAX_PAYLOAD {
        return Err(EncodeError::TooLarge { len, max: MAX_PAYLOAD });
    }
    // Lossless: len <= MAX_PAYLOAD <= u32::MAX.
    frame[8..HEADER_LEN].copy_from_slice(&(len as u32).to_le_bytes());
    Ok(frame)
}

/// Encodes a message into one frame.
///
/// # Panics
///
/// If the payload exceeds [`MAX_PAYLOAD`]; a sender that may build messages
/// that large (many inline snapshots) uses [`try_encode`].
#[must_use]
pub fn encode(msg: &Message) -> Vec<u8> {
    match try_encode(msg) {
        Ok(frame) => frame,
        Err(e) => panic!("{e}"),
    }
}

/// Why a datagram (a transport unit that holds exactly one frame) was
/// refused.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum DatagramError {
    /// The bytes are not a frame.
    #[error(transparent)]
    Decode(#[from] DecodeError),
    /// Bytes follow the frame.
    #[error("{extra} bytes follow the frame")]
    Trailing {
        /// How many.
        extra: usize,
    },
    /// The message breaks a rule of [`validate`].
    #[error(transparent)]
    Invalid(#[from] ValidationError),
}

/// Decodes a datagram that must hold exactly one frame (a shared-memory
/// sample, a zenoh payload) and [`validate`]s the message: what a transport
/// does with every untrusted input before acting on it.
pub fn decode_datagram(buf: &[u8]) -> Result<Message, DatagramError> {
    let (msg, used) = decode(buf)?;
    if used != buf.len() {
        return Err(DatagramError::Trailing { extra: buf.len() - used });
    }
    validate(&msg)?;
    Ok(msg)
}

/// Decodes the frame at the start of `buf`, returning the message and the
/// number of bytes it took; bytes after the frame are left for the next call.
///
/// Garbage is rejected as early as possible: a wrong first byte is
/// [`DecodeError::BadMagic`] at once, an unsupported version or an oversized
/// length as soon as the header holds them.
pub fn decode(buf: &[u8]) -> Result<(Message, usize), DecodeError> {
    let seen = buf.len().min(MAGIC.len());
    if buf[..seen] != MAGIC[..seen] {
        return Err(DecodeError::BadMagic { found: buf[..seen].to_vec() });
    }
    if buf.len() >= 8 {
        let found = u32::from_le_bytes([buf[4], buf[5], buf[6], buf[7]]);
        if !(MIN_SUPPORTED..=PROTOCOL_VERSION).contains(&found) {
            return Err(DecodeError::UnsupportedVersion {
                found,
                supported: MIN_SUPPORTED..=PROTOCOL_VERSION,
            });
        }
    }
    if buf.len() < HEADER_LEN {
        return Err(DecodeError::Incomplete { needed: HEADER_LEN - buf.len() });
    }
    let len = u32::from_le_bytes([buf[8], buf[9], buf[10], buf[11]]) as usize;
    if len > MAX_PAYLOAD {
        return Err(DecodeError::TooLarge { len, max: MAX_PAYLOAD });
    }
    let total = HEADER_LEN + len;
    if buf.len() < total {
        return Err(DecodeError::Incomplete { needed: total - buf.len() });
    }
    // Only one payload schema exists so far (MIN_SUPPORTED == PROTOCOL_VERSION);
    // older versions would be decoded into their own types and converted here.
    let (msg, used) = bincode::serde::decode_from_slice::<Message, _>(&buf[HEADER_LEN..total], config())
        .map_err(|e| match e {
            bincode::error::DecodeError::LimitExceeded => DecodeError::Malformed(format!(
                "a length prefix claims more than the {MAX_PAYLOAD}-byte limit"
            )),
            e => DecodeError::Malformed(e.to_string()),
        })?;
    if used != len {
        return Err(DecodeError::Malformed(format!("{} trailing bytes after the message", len - used)));
    }
    Ok((msg, total))
}

/// Why a decoded message is unacceptable. `item` is a position in the
/// message's list (episodes, policies, snapshots, results).
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ValidationError {
    /// A box has a corner below its other corner.
    #[error("{field} has an entry whose low corner is above its high corner")]
    EmptyBox {
        /// Which box.
        field: &'static str,
    },
    /// A name is empty.
    #[error("{field} is empty; give it a name")]
    EmptyName {
        /// Which name.
        field: &'static str,
    },
    /// A name or text is too long.
    #[error("{field} is {len} bytes long, at most {max} are accepted")]
    TooLong {
        /// Which field.
        field: &'static str,
        /// Its length in bytes.
        len: usize,
        /// The bound.
        max: usize,
    },
    /// A list has too few or too many entries.
    #[error("{field} has {len} entries, between {min} and {max} are accepted")]
    Count {
        /// Which list.
        field: &'static str,
        /// Its length.
        len: usize,
        /// Fewest accepted.
        min: usize,
        /// Most accepted.
        max: usize,
    },
    /// A number is out of its range.
    #[error("{field} is {value}, it must lie in {min}..={max}")]
    OutOfRange {
        /// Which field.
        field: &'static str,
        /// Its value.
        value: u64,
        /// Smallest accepted.
        min: u64,
        /// Largest accepted.
        max: u64,
    },
    /// A number is NaN or infinite.
    #[error("{field} of entry {item} is not a finite number")]
    NonFinite {
        /// Which field.
        field: &'static str,
        /// Position of the entry.
        item: usize,
    },
    /// A vector has a length that disagrees with the rest of the message.
    #[error("{field} of entry {item} has {got} entries, expected {expected}")]
    Length {
        /// Which field.
        field: &'static str,
        /// Position of the entry.
        item: usize,
        /// Length the rest of the message implies.
        expected: usize,
        /// Actual length.
        got: usize,
    },
    /// An episode names a policy that the lease does not carry.
    #[error("episode entry {item} refers to policy {policy}, the lease has {n_policies}")]
    UnknownPolicy {
        /// Position of the episode.
        item: usize,
        /// The policy it names.
        policy: u32,
        /// How many the lease has.
        n_policies: usize,
    },
    /// A snapshot is unusable.
    #[error("policy snapshot {item} is invalid: {cause}")]
    Snapshot {
        /// Position of the snapshot.
        item: usize,
        /// What is wrong with it.
        cause: SnapshotError,
    },
}

type VResult = Result<(), ValidationError>;

fn name(field: &'static str, s: &str) -> VResult {
    if s.is_empty() {
        return Err(ValidationError::EmptyName { field });
    }
    text(field, s, MAX_NAME_LEN)
}

fn text(field: &'static str, s: &str, max: usize) -> VResult {
    if s.len() > max {
        return Err(ValidationError::TooLong { field, len: s.len(), max });
    }
    Ok(())
}

fn count(field: &'static str, len: usize, min: usize, max: usize) -> VResult {
    if len < min || len > max {
        return Err(ValidationError::Count { field, len, min, max });
    }
    Ok(())
}

fn range(field: &'static str, value: u64, min: u64, max: u64) -> VResult {
    if value < min || value > max {
        return Err(ValidationError::OutOfRange { field, value, min, max });
    }
    Ok(())
}

fn finite(field: &'static str, item: usize, v: &[f64]) -> VResult {
    if v.iter().any(|x| !x.is_finite()) {
        return Err(ValidationError::NonFinite { field, item });
    }
    Ok(())
}

/// A box of dimension `dim` with finite corners and `low <= high`: a
/// decoded box has not been through its checked constructor.
fn bounds(field: &'static str, b: &BoxBounds, dim: usize) -> VResult {
    if b.low().len() != dim || b.high().len() != dim {
        return Err(ValidationError::Length {
            field,
            item: 0,
            expected: dim,
            got: b.low().len().max(b.high().len()),
        });
    }
    finite(field, 0, b.low())?;
    finite(field, 0, b.high())?;
    if b.low().iter().zip(b.high()).any(|(l, h)| l > h) {
        return Err(ValidationError::EmptyBox { field });
    }
    Ok(())
}

/// Checks that `len` agrees with the first length seen for this field.
fn same_len(field: &'static str, item: usize, seen: &mut Option<usize>, len: usize) -> VResult {
    match *seen {
        Some(expected) if expected != len => Err(ValidationError::Length { field, item, expected, got: len }),
        _ => {
            *seen = Some(len);
            Ok(())
        }
    }
}

/// Validates a snapshot whose context dimension (if it has one) is `context_dim`
/// and whose action dimension must agree with `action_dim`'s first value.
/// Dimensions are bounded first, so that the snapshot's own shape arithmetic
/// cannot overflow on forged values.
fn snapshot(
    item: usize,
    s: &PolicySnapshot,
    context_dim: Option<usize>,
    action_dim: &mut Option<usize>,
) -> VResult {
    let (pc, pa) = s.dims();
    range("policy action dimension", pa as u64, 1, MAX_DIM as u64)?;
    if let Some(pc) = pc {
        range("policy context dimension", pc as u64, 1, MAX_DIM as u64)?;
    }
    if let PolicySnapshot::ConditionalGmm(g) = s {
        count("mixture components", g.components.len(), 1, MAX_COMPONENTS)?;
    }
    same_len("policy action dimension", item, action_dim, pa)?;
    let ds = context_dim.or(pc).unwrap_or(0);
    s.validate(ds, pa).map_err(|cause| ValidationError::Snapshot { item, cause })
}

/// Checks what a decoded message means, so that a receiver can reject bad
/// input with a reason before acting on it.
///
/// It checks the message on its own: names are non-empty and at most
/// [`MAX_NAME_LEN`] bytes, counts and dimensions within [`limits`], every
/// context, action, reward and diagnostic finite, contexts of a lease of one
/// length, snapshots valid (with the lease's context dimension), episodes
/// naming policies that exist. Whether the dimensions fit the receiver's task
/// is for the receiver to check (a learner refuses, a worker validates each
/// snapshot against its task).
pub fn validate(msg: &Message) -> VResult {
    match msg {
        Message::Hello(h) => {
            name("worker name", &h.worker_name)?;
            name("host", &h.host)?;
            name("task id", &h.task_id)?;
            range("context dimension", h.context_dim.into(), 1, MAX_DIM as u64)?;
            range("action dimension", h.action_dim.into(), 1, MAX_DIM as u64)?;
            range("capacity", h.capacity.into(), 1, MAX_EPISODES as u64)?;
            bounds("context box", &h.context_box, h.context_dim as usize)?;
            if let Some(b) = &h.action_bounds {
                bounds("action bounds", b, h.action_dim as usize)?;
            }
            count("facts", h.facts.len(), 0, MAX_FACTS)?;
            for (k, v) in &h.facts {
                name("fact name", k)?;
                text("fact value", v, MAX_NAME_LEN)?;
            }
            Ok(())
        }
        Message::Welcome(w) => {
            name("run id", &w.run_id)?;
            range("accepted capacity", w.accepted_capacity.into(), 1, MAX_EPISODES as u64)
        }
        Message::Refusal(r) => {
            name("run id", &r.run_id)?;
            count("refusal reasons", r.reasons.len(), 1, MAX_REASONS)?;
            for reason in &r.reasons {
                match reason {
                    RefusalReason::TaskId { expected, actual } => {
                        text("expected task id", expected, MAX_NAME_LEN)?;
                        text("actual task id", actual, MAX_NAME_LEN)?;
                    }
                    RefusalReason::ContextBox { expected, actual }
                    | RefusalReason::ActionBounds { expected, actual } => {
                        text("expected box", expected, MAX_TEXT_LEN)?;
                        text("actual box", actual, MAX_TEXT_LEN)?;
                    }
                    RefusalReason::Other(detail) => text("refusal detail", detail, MAX_TEXT_LEN)?,
                    RefusalReason::ProtocolVersion { .. }
                    | RefusalReason::ContextDim { .. }
                    | RefusalReason::ActionDim { .. } => {}
                }
            }
            Ok(())
        }
        Message::WorkRequest(w) => range("max episodes", w.max_episodes.into(), 0, MAX_EPISODES as u64),
        Message::Lease(l) => {
            name("run id", &l.run_id)?;
            range("deadline_ms", l.deadline_ms, 1, u64::MAX)?;
            count("lease policies", l.policies.len(), 1, MAX_POLICIES)?;
            count("lease episodes", l.episodes.len(), 1, MAX_EPISODES)?;
            let mut context_dim = None;
            for (i, e) in l.episodes.iter().enumerate() {
                if e.policy as usize >= l.policies.len() {
                    return Err(ValidationError::UnknownPolicy {
                        item: i,
                        policy: e.policy,
                        n_policies: l.policies.len(),
                    });
                }
                range("context length", e.context.len() as u64, 1, MAX_DIM as u64)?;
                same_len("context", i, &mut context_dim, e.context.len())?;
                finite("context", i, &e.context)?;
            }
            let mut action_dim = None;
            for (i, p) in l.policies.iter().enumerate() {
                if let LeasePolicy::Inline(s) = p {
                    snapshot(i, s, context_dim, &mut action_dim)?;
                }
            }
            Ok(())
        }
        Message::PolicyUpdate(u) => {
            name("run id", &u.run_id)?;
            count("snapshots", u.snapshots.len(), 1, MAX_POLICIES)?;
            let (mut context_dim, mut action_dim) = (None, None);
            for (i, s) in u.snapshots.iter().enumerate() {
                if let Some(pc) = s.dims().0 {
                    same_len("policy context dimension", i, &mut context_dim, pc)?;
                }
                snapshot(i, s, None, &mut action_dim)?;
            }
            Ok(())
        }
        Message::Results(r) => {
            count("results", r.results.len(), 1, MAX_EPISODES)?;
            let mut action_dim = None;
            for (i, res) in r.results.iter().enumerate() {
                if res.outcome.is_ok() || !res.action.is_empty() {
                    range("action length", res.action.len() as u64, 1, MAX_DIM as u64)?;
                    same_len("action", i, &mut action_dim, res.action.len())?;
                }
                finite("action", i, &res.action)?;
                match &res.outcome {
                    Ok(o) => {
                        finite("reward", i, &[o.reward])?;
                        count("diagnostics", o.diagnostics.len(), 0, MAX_DIAGNOSTICS)?;
                        finite("diagnostics", i, &o.diagnostics)?;
                    }
                    Err(
                        EpisodeFailure::Sampling(s)
                        | EpisodeFailure::Environment(s)
                        | EpisodeFailure::NonFinite(s),
                    ) => {
                        text("failure message", s, MAX_TEXT_LEN)?;
                    }
                    Err(EpisodeFailure::UnknownPolicy(_)) => {}
                }
            }
            Ok(())
        }
        Message::Heartbeat(h) => match &h.paused {
            Some(reason) => text("pause reason", reason, MAX_TEXT_LEN),
            None => Ok(()),
        },
        Message::PolicyRequest(_) => Ok(()),
        Message::Shutdown(s) => match &s.reason {
            ShutdownReason::Quarantined(detail) => text("quarantine detail", detail, MAX_TEXT_LEN),
            ShutdownReason::RunFinished | ShutdownReason::LearnerStopping | ShutdownReason::WorkerLeaving => {
                Ok(())
            }
        },
    }
}
