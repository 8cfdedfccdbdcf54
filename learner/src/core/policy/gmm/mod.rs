//! Joint Gaussian mixture over `(s, a)`, fitted by weighted EM, and the
//! conditional policy `p(a|s)` by Gaussian mixture regression (design §2).
//!
//! - [`mixture`]: the mixture type, its parameters and densities.
//! - [`em`]: the thesis' weighted EM ([`GmmParams::fit`]).
//! - [`batched`]: the batched EM kernels, the shared fit and the
//!   warm-started refit ([`GmmParams::fit_shared`], [`GmmParams::refit`]).
//! - [`conditional`]: the conditional policy by Gaussian mixture regression
//!   ([`ConditionalGmm`]).

mod batched;
mod conditional;
mod em;
mod mixture;

pub use batched::SharedFit;
pub use conditional::{ConditionalGmm, MixtureAt};
pub use em::{GmmFit, GmmParams};
pub use mixture::Gmm;

/// The test stream `i` shared by the tests of every part.
#[cfg(test)]
fn stream(i: u64) -> curio_proto::Stream {
    use curio_proto::{Purpose, StreamKey};
    StreamKey::new(11, 0, 0, Purpose::TEST, i).stream()
}
