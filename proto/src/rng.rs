//! Counter-based random streams: the one source of randomness in curio.
//!
//! Every random draw of a run comes from a [`Stream`] opened with a
//! [`StreamKey`] `(seed, trial, iteration, purpose, index)`. A stream is a
//! pure function of its key and of how many words have been taken from it, so
//! the same key gives the same draws on any host, thread or process and in any
//! order. Nothing about a worker, a pid, the clock or arrival order can enter a
//! key, which is what makes re-dispatched episodes and resumed runs
//! bit-identical.
//!
//! The generator is Philox4x64 with 10 rounds (Salmon et al., "Parallel random
//! numbers: as easy as 1, 2, 3", SC 2011), checked against the known-answer
//! vectors of the Random123 distribution. The key words are
//! `(seed, purpose << 32 | trial)`; the counter words are
//! `(block, index, iteration, DOMAIN)`, so distinct keys never share a block.
//!
//! Only integer arithmetic, IEEE `sqrt` and the pure-Rust `libm` functions are
//! used to turn words into floats, so variates are the same bits everywhere.

/// Counter word 3: fixes the layout of the key, and changes if it ever does.
const DOMAIN: u64 = 0x6375_7269_6f00_0001; // "curio" + layout 1

const M0: u64 = 0xD2E7_470E_E14C_6C93;
const M1: u64 = 0xCA5A_8263_9512_1157;
const W0: u64 = 0x9E37_79B9_7F4A_7C15;
const W1: u64 = 0xBB67_AE85_84CA_A73B;

#[inline]
fn mulhilo(a: u64, b: u64) -> (u64, u64) {
    let p = u128::from(a) * u128::from(b);
    ((p >> 64) as u64, p as u64)
}

/// One Philox4x64-10 block: `counter` encrypted under `key`.
#[must_use]
pub fn philox4x64(counter: [u64; 4], key: [u64; 2]) -> [u64; 4] {
    let mut c = counter;
    let mut k = key;
    for round in 0..10 {
        if round > 0 {
            k[0] = k[0].wrapping_add(W0);
            k[1] = k[1].wrapping_add(W1);
        }
        let (hi0, lo0) = mulhilo(M0, c[0]);
        let (hi1, lo1) = mulhilo(M1, c[2]);
        c = [hi1 ^ c[1] ^ k[0], lo1, hi0 ^ c[3] ^ k[1], lo0];
    }
    c
}

/// What a stream is used for: part of its key, so that, say, the action noise
/// of episode 3 and the context draw of episode 3 are independent.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Purpose(pub u32);

impl Purpose {
    /// Exploration noise of an episode's action (index = episode index).
    pub const ACTION: Self = Self(1);
    /// The context of a training episode (index = episode index).
    pub const CONTEXT: Self = Self(2);
    /// The fixed evaluation contexts of a trial (index = evaluation context).
    pub const EVAL_CONTEXT: Self = Self(3);
    /// Initialisation of a Gaussian-mixture fit (index = restart).
    pub const GMM_INIT: Self = Self(4);
    /// Fold assignment of a cross-validation (index = which validation).
    pub const CROSS_VALIDATION: Self = Self(5);
    /// Decisions of the SAGG-RIAC context sampler (index = episode index).
    pub const SAGG_RIAC: Self = Self(6);
    /// Anything a test or a benchmark wants (index is the caller's).
    pub const TEST: Self = Self(0xFFFF_FFFF);
}

/// The full key of a stream. See the module docs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct StreamKey {
    /// The run's seed (from the experiment file or `--seed`).
    pub seed: u64,
    /// Trial number within the run, from 0.
    pub trial: u32,
    /// Learner iteration, from 0.
    pub iteration: u32,
    /// What the draws are for.
    pub purpose: Purpose,
    /// Episode index, evaluation-context index or another per-purpose index.
    pub index: u64,
}

impl StreamKey {
    /// A key from its parts.
    #[must_use]
    pub const fn new(seed: u64, trial: u32, iteration: u32, purpose: Purpose, index: u64) -> Self {
        Self { seed, trial, iteration, purpose, index }
    }

    /// Opens the stream of this key at its first draw.
    #[must_use]
    pub fn stream(self) -> Stream {
        Stream::new(self)
    }
}

/// A counter-based random stream; cheap to create, 48 bytes of state.
#[derive(Clone, Debug)]
pub struct Stream {
    key: [u64; 2],
    index: u64,
    iteration: u64,
    block: u64,
    buf: [u64; 4],
    used: usize,
}

impl Stream {
    /// Opens the stream of `key` at its first draw.
    #[must_use]
    pub fn new(key: StreamKey) -> Self {
        Self {
            key: [key.seed, (u64::from(key.purpose.0) << 32) | u64::from(key.trial)],
            index: key.index,
            iteration: u64::from(key.iteration),
            block: 0,
            buf: [0; 4],
            used: 4,
        }
    }

    /// The next 64 random bits.
    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        if self.used == 4 {
            self.buf = philox4x64([self.block, self.index, self.iteration, DOMAIN], self.key);
            self.block = self.block.wrapping_add(1);
            self.used = 0;
        }
        let w = self.buf[self.used];
        self.used += 1;
        w
    }

    /// Uniform on `[0, 1)` with 53 random bits.
    #[inline]
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform on the open interval `(0, 1)`, safe to take the log of.
    #[inline]
    pub fn uniform_open(&mut self) -> f64 {
        ((self.next_u64() >> 12) as f64 + 0.5) * (1.0 / (1u64 << 52) as f64)
    }

    /// Uniform on `[low, high)`.
    #[inline]
    pub fn uniform_in(&mut self, low: f64, high: f64) -> f64 {
        low + (high - low) * self.uniform()
    }

    /// A uniform integer in `0..n` (unbiased, by Lemire's rejection method).
    ///
    /// # Panics
    /// If `n == 0`.
    pub fn below(&mut self, n: u64) -> u64 {
        assert!(n > 0, "Stream::below needs n > 0");
        let threshold = n.wrapping_neg() % n;
        loop {
            let (hi, lo) = mulhilo(self.next_u64(), n);
            if lo >= threshold {
                return hi;
            }
        }
    }

    /// A standard normal variate (Box–Muller with `libm`; one variate per
    /// two words so that the stream position never depends on parity).
    #[inline]
    pub fn standard_normal(&mut self) -> f64 {
        let u1 = self.uniform_open();
        let u2 = self.uniform();
        let r = (-2.0 * libm::log(u1)).sqrt();
        r * libm::cos(std::f64::consts::TAU * u2)
    }

    /// Fills `out` with independent standard normal variates.
    pub fn fill_standard_normal(&mut self, out: &mut [f64]) {
        for x in out {
            *x = self.standard_normal();
        }
    }

    /// An index drawn with probability proportional to `weights`.
    ///
    /// Weights must be finite and non-negative with a positive sum; returns
    /// `None` otherwise.
    pub fn categorical(&mut self, weights: &[f64]) -> Option<usize> {
        let total: f64 = weights.iter().sum();
        if !(total.is_finite() && total > 0.0) || weights.iter().any(|w| !(*w >= 0.0)) {
            return None;
        }
        let target = self.uniform() * total;
        let mut acc = 0.0;
        let mut last_positive = 0;
        for (i, &w) in weights.iter().enumerate() {
            if w > 0.0 {
                last_positive = i;
                acc += w;
                if target < acc {
                    return Some(i);
                }
            }
        }
        Some(last_positive)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Known-answer vectors of philox4x64 with 10 rounds from Random123's
    /// `examples/kat_vectors` (counter, key, expected block).
    #[test]
    fn philox_matches_random123_known_answers() {
        assert_eq!(
            philox4x64([0; 4], [0; 2]),
            [0x16554d9eca36314c, 0xdb20fe9d672d0fdc, 0xd7e772cee186176b, 0x7e68b68aec7ba23b]
        );
        assert_eq!(
            philox4x64([u64::MAX; 4], [u64::MAX; 2]),
            [0x87b092c3013fe90b, 0x438c3c67be8d0224, 0x9cc7d7c69cd777b6, 0xa09caebf594f0ba0]
        );
        assert_eq!(
            philox4x64(
                [0x243f6a8885a308d3, 0x13198a2e03707344, 0xa4093822299f31d0, 0x082efa98ec4e6c89],
                [0x452821e638d01377, 0xbe5466cf34e90c6c]
            ),
            [0xa528f45403e61d95, 0x38c72dbd566e9788, 0xa5a1610e72fd18b5, 0x57bd43b5e52b7fe6]
        );
    }

    fn key(i: u64) -> StreamKey {
        StreamKey::new(42, 1, 7, Purpose::ACTION, i)
    }

    #[test]
    fn same_key_same_draws_in_any_order_and_thread() {
        let reference: Vec<Vec<u64>> =
            (0..16).map(|i| (0..9).map(|_| key(i).stream().next_u64()).collect()).collect();
        let direct: Vec<Vec<u64>> = (0..16)
            .map(|i| {
                let mut s = key(i).stream();
                (0..9).map(|_| s.next_u64()).collect()
            })
            .collect();
        // Each key's first word is the same however often the stream is opened.
        assert!(reference.iter().all(|v| v.iter().all(|w| *w == v[0])));
        let threaded: Vec<Vec<u64>> = std::thread::scope(|scope| {
            let handles: Vec<_> = (0..16u64)
                .rev()
                .map(|i| {
                    scope.spawn(move || {
                        let mut s = key(i).stream();
                        (i, (0..9).map(|_| s.next_u64()).collect::<Vec<_>>())
                    })
                })
                .collect();
            let mut out: Vec<_> = handles.into_iter().map(|h| h.join().unwrap()).collect();
            out.sort_by_key(|(i, _)| *i);
            out.into_iter().map(|(_, v)| v).collect()
        });
        assert_eq!(direct, threaded);
    }

    #[test]
    fn every_key_field_changes_the_stream() {
        let base = StreamKey::new(1, 2, 3, Purpose::CONTEXT, 4);
        let first = |k: StreamKey| k.stream().next_u64();
        let variants = [
            StreamKey { seed: 9, ..base },
            StreamKey { trial: 9, ..base },
            StreamKey { iteration: 9, ..base },
            StreamKey { purpose: Purpose::ACTION, ..base },
            StreamKey { index: 9, ..base },
        ];
        let mut seen = vec![first(base)];
        for v in variants {
            let w = first(v);
            assert!(!seen.contains(&w), "{v:?} collides");
            seen.push(w);
        }
    }

    #[test]
    fn streams_of_neighbouring_keys_are_uncorrelated() {
        // Correlation of uniforms from adjacent indices: |r| should be about
        // 1/sqrt(n) = 0.0045 for n = 50_000; 0.03 is > 6 sigma.
        let n = 50_000;
        let (mut sxy, mut sx, mut sy, mut sxx, mut syy) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for j in 0..n {
            let x = key(2 * j).stream().uniform();
            let y = key(2 * j + 1).stream().uniform();
            sx += x;
            sy += y;
            sxy += x * y;
            sxx += x * x;
            syy += y * y;
        }
        let nf = n as f64;
        let cov = sxy / nf - sx * sy / nf / nf;
        let (mx, my) = (sx / nf, sy / nf);
        let r = cov / ((sxx / nf - mx * mx) * (syy / nf - my * my)).sqrt();
        assert!(r.abs() < 0.03, "r = {r}");
    }

    #[test]
    fn normal_moments_and_uniform_range() {
        let mut s = StreamKey::new(5, 0, 0, Purpose::TEST, 0).stream();
        let n = 200_000;
        let (mut m1, mut m2, mut m4) = (0.0, 0.0, 0.0);
        for _ in 0..n {
            let z = s.standard_normal();
            m1 += z;
            m2 += z * z;
            m4 += z * z * z * z;
        }
        let nf = n as f64;
        // Standard errors: mean 1/sqrt(n) = 0.0022, var sqrt(2/n) = 0.0032,
        // 4th moment sqrt(96/n) = 0.022; bounds are about 5 sigma.
        assert!((m1 / nf).abs() < 0.012);
        assert!((m2 / nf - 1.0).abs() < 0.016);
        assert!((m4 / nf - 3.0).abs() < 0.11);
        for _ in 0..10_000 {
            let u = s.uniform();
            assert!((0.0..1.0).contains(&u));
            let v = s.uniform_open();
            assert!(v > 0.0 && v < 1.0);
        }
    }

    #[test]
    fn below_and_categorical() {
        let mut s = StreamKey::new(8, 0, 0, Purpose::TEST, 1).stream();
        let mut counts = [0u32; 3];
        for _ in 0..30_000 {
            counts[s.below(3) as usize] += 1;
        }
        assert!(counts.iter().all(|&c| (9_500..10_500).contains(&c)), "{counts:?}");
        let mut counts = [0u32; 3];
        for _ in 0..30_000 {
            counts[s.categorical(&[1.0, 0.0, 3.0]).unwrap()] += 1;
        }
        assert_eq!(counts[1], 0);
        assert!((7_000..8_000).contains(&counts[0]), "{counts:?}");
        assert_eq!(s.categorical(&[0.0, 0.0]), None);
        assert_eq!(s.categorical(&[1.0, f64::NAN]), None);
        assert_eq!(s.categorical(&[]), None);
    }
}
