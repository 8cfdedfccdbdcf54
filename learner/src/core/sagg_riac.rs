//! SAGG-RIAC context sampler (Baranes & Oudeyer 2013; thesis §2, eq. 2.1;
//! design §2): the curiosity baseline ActiveREPS is compared with.
//!
//! The context box is split into hyper-rectangular regions, each keeping the
//! `(context, reward)` pairs that fell into it in chronological order.
//!
//! **Interest** of a region with rewards `R_1, …, R_n` (oldest first) and
//! window `ζ`: 0 while `n < ζ`; otherwise, of the last `ζ` rewards, the
//! newer `⌊ζ/2⌋` and the older `ζ − ⌊ζ/2⌋` give
//! `I = |mean(newer) − mean(older)|` (eq. 2.1 up to the absolute value and
//! the normalisation by half-window means, which also covers an odd `ζ`
//! such as the thesis' 15).
//!
//! **Splitting.** When a region holds more than `g_max` points (thesis: 150)
//! it is cut in two along one dimension. Candidate cuts are the `m` evenly
//! spaced interior positions `low + (high − low) k/(m + 1)`, `k = 1..=m`, of
//! every dimension. A cut is admissible when both halves are at least
//! `min_side` wide along the cut dimension (a fraction of the box width, so
//! splitting terminates) and both hold at least `ζ` points (so both
//! interests are defined). The chosen cut maximises `|I(lower) − I(upper)|`;
//! exact ties go to the more balanced cut (larger `min(|lower|, |upper|)`),
//! then to the lower dimension, then to the lower position. Points with
//! `x_j < cut` go to the lower half, which keeps the parent's index; the
//! upper half is appended to the region list. A region with no admissible
//! cut stays whole and is tried again at its next point.
//!
//! **Sampling** (one `uniform` picks the mode):
//! - with probability `p_region` (0.7): a region `∝` interest (uniformly
//!   over regions when every interest is 0), then a uniform draw in it;
//! - with probability `p_uniform` (0.2): uniform over the whole box;
//! - with probability `p_near` (0.1): a region `∝` interest as above, then
//!   "near" its lowest-reward point (the oldest one on ties): that point
//!   plus Gaussian noise with standard deviation `near_std` (0.1) times the
//!   region's width in each dimension, clipped to the region. A region
//!   without points is sampled uniformly instead.

use curio_proto::Stream;

use crate::core::context_box::ContextBox;

/// Why a SAGG-RIAC setting or sample was refused.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum SaggRiacError {
    /// A setting is out of range.
    #[error("invalid SAGG-RIAC {name}: {reason}")]
    Param {
        /// Setting.
        name: &'static str,
        /// What is allowed.
        reason: &'static str,
    },
    /// A recorded context has the wrong dimension.
    #[error("context has {got} entries, the SAGG-RIAC box has {expected}")]
    Dim {
        /// Box dimension.
        expected: usize,
        /// Given.
        got: usize,
    },
    /// A recorded context or reward is not finite or the context is outside
    /// the box.
    #[error("recorded contexts must be finite and inside the context box, rewards finite")]
    Sample,
}

/// Settings of SAGG-RIAC; see the module docs for their meaning.
#[derive(Clone, Debug, PartialEq)]
pub struct SaggRiacParams {
    max_points: usize,
    window: usize,
    mode_probabilities: [f64; 3],
    near_std: f64,
    min_side_fraction: f64,
    split_positions: usize,
}

impl Default for SaggRiacParams {
    fn default() -> Self {
        Self::new()
    }
}

impl SaggRiacParams {
    /// The thesis' settings (`g_max = 150`, `ζ = 15`) with modes
    /// 0.7 / 0.2 / 0.1, `near_std = 0.1`, minimum side 1/32 of the box and 15
    /// candidate cuts per dimension.
    #[must_use]
    pub fn new() -> Self {
        Self {
            max_points: 150,
            window: 15,
            mode_probabilities: [0.7, 0.2, 0.1],
            near_std: 0.1,
            min_side_fraction: 1.0 / 32.0,
            split_positions: 15,
        }
    }

    /// `g_max`: a region with more points is split (≥ 2 windows' worth is
    /// needed for both halves to be admissible, so `g_max ≥ 2ζ − 1`).
    ///
    /// # Errors
    /// If `g_max < 2`.
    pub fn max_points(mut self, g_max: usize) -> Result<Self, SaggRiacError> {
        if g_max < 2 {
            return Err(SaggRiacError::Param { name: "max_points", reason: "must be at least 2" });
        }
        self.max_points = g_max;
        Ok(self)
    }

    /// The interest window `ζ`.
    ///
    /// # Errors
    /// If `ζ < 2`.
    pub fn window(mut self, zeta: usize) -> Result<Self, SaggRiacError> {
        if zeta < 2 {
            return Err(SaggRiacError::Param { name: "window", reason: "must be at least 2" });
        }
        self.window = zeta;
        Ok(self)
    }

    /// Probabilities of the three modes (region, uniform, near lowest).
    ///
    /// # Errors
    /// Negative or non-finite entries, or a sum other than 1 (±1e-9).
    pub fn mode_probabilities(mut self, region: f64, uniform: f64, near: f64) -> Result<Self, SaggRiacError> {
        let p = [region, uniform, near];
        if p.iter().any(|x| !(x.is_finite() && *x >= 0.0)) || (p.iter().sum::<f64>() - 1.0).abs() > 1e-9 {
            return Err(SaggRiacError::Param {
                name: "mode_probabilities",
                reason: "must be three non-negative numbers that sum to 1",
            });
        }
        self.mode_probabilities = p;
        Ok(self)
    }

    /// Standard deviation of the "near lowest" noise as a fraction of the
    /// region width.
    ///
    /// # Errors
    /// If not finite and > 0.
    pub fn near_std(mut self, fraction: f64) -> Result<Self, SaggRiacError> {
        if !(fraction.is_finite() && fraction > 0.0) {
            return Err(SaggRiacError::Param { name: "near_std", reason: "must be finite and > 0" });
        }
        self.near_std = fraction;
        Ok(self)
    }

    /// Minimum region width as a fraction of the box width.
    ///
    /// # Errors
    /// If not in `(0, 0.5]`.
    pub fn min_side_fraction(mut self, fraction: f64) -> Result<Self, SaggRiacError> {
        if !(fraction > 0.0 && fraction <= 0.5) {
            return Err(SaggRiacError::Param { name: "min_side_fraction", reason: "must be in (0, 0.5]" });
        }
        self.min_side_fraction = fraction;
        Ok(self)
    }

    /// Number of evenly spaced candidate cuts per dimension.
    ///
    /// # Errors
    /// If 0.
    pub fn split_positions(mut self, m: usize) -> Result<Self, SaggRiacError> {
        if m == 0 {
            return Err(SaggRiacError::Param { name: "split_positions", reason: "must be at least 1" });
        }
        self.split_positions = m;
        Ok(self)
    }
}

/// A hyper-rectangular region and its history.
#[derive(Clone, Debug, PartialEq)]
pub struct Region {
    low: Vec<f64>,
    high: Vec<f64>,
    /// Contexts, row-major, oldest first.
    contexts: Vec<f64>,
    rewards: Vec<f64>,
}

impl Region {
    /// Lower corner.
    #[must_use]
    pub fn low(&self) -> &[f64] {
        &self.low
    }

    /// Upper corner.
    #[must_use]
    pub fn high(&self) -> &[f64] {
        &self.high
    }

    /// Number of recorded points.
    #[must_use]
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    /// Whether no point was recorded.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    /// Rewards, oldest first.
    #[must_use]
    pub fn rewards(&self) -> &[f64] {
        &self.rewards
    }

    /// Context `k` (oldest = 0).
    #[must_use]
    pub fn context(&self, k: usize) -> &[f64] {
        let d = self.low.len();
        &self.contexts[k * d..(k + 1) * d]
    }
}

/// Interest of a reward history (oldest first) with window `ζ` (module docs).
#[must_use]
pub fn interest(rewards: &[f64], window: usize) -> f64 {
    let n = rewards.len();
    if window < 2 || n < window {
        return 0.0;
    }
    let newer = window / 2;
    let last = &rewards[n - window..];
    let (old, new) = last.split_at(window - newer);
    let mean = |x: &[f64]| x.iter().sum::<f64>() / x.len() as f64;
    (mean(new) - mean(old)).abs()
}

/// How a context was drawn.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SamplingMode {
    /// Uniform in a region picked by interest.
    Region,
    /// Uniform over the whole box.
    Uniform,
    /// Near the lowest-reward point of a region picked by interest.
    NearLowest,
}

/// One draw of the sampler.
#[derive(Clone, Debug, PartialEq)]
pub struct SaggRiacDraw {
    /// The context.
    pub context: Vec<f64>,
    /// The mode that produced it.
    pub mode: SamplingMode,
    /// The region it was drawn in (`None` for [`SamplingMode::Uniform`]).
    pub region: Option<usize>,
}

/// A split that happened while recording.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Split {
    /// Index of the split region (now its lower half).
    pub region: usize,
    /// Index of the new upper half.
    pub upper: usize,
    /// Cut dimension.
    pub dim: usize,
    /// Cut position.
    pub position: f64,
}

/// The SAGG-RIAC sampler state. See the module docs.
#[derive(Clone, Debug, PartialEq)]
pub struct SaggRiac {
    params: SaggRiacParams,
    bounds: ContextBox,
    regions: Vec<Region>,
}

impl SaggRiac {
    /// One region covering `bounds`, no history.
    #[must_use]
    pub fn new(params: SaggRiacParams, bounds: ContextBox) -> Self {
        let root = Region {
            low: bounds.low().to_vec(),
            high: bounds.high().to_vec(),
            contexts: Vec::new(),
            rewards: Vec::new(),
        };
        Self { params, bounds, regions: vec![root] }
    }

    /// The regions.
    #[must_use]
    pub fn regions(&self) -> &[Region] {
        &self.regions
    }

    /// The settings.
    #[must_use]
    pub fn params(&self) -> &SaggRiacParams {
        &self.params
    }

    /// Interest of every region.
    #[must_use]
    pub fn interests(&self) -> Vec<f64> {
        self.regions.iter().map(|r| interest(&r.rewards, self.params.window)).collect()
    }

    /// Picks a region `∝` interest, uniformly when all are 0.
    fn pick_region(&self, stream: &mut Stream) -> usize {
        let interests = self.interests();
        stream.categorical(&interests).unwrap_or_else(|| stream.below(self.regions.len() as u64) as usize)
    }

    /// Draws one context (module docs).
    pub fn sample(&self, stream: &mut Stream) -> SaggRiacDraw {
        let u = stream.uniform();
        let [p_region, p_uniform, _] = self.params.mode_probabilities;
        if u < p_region {
            let r = self.pick_region(stream);
            let reg = &self.regions[r];
            let context = (0..reg.low.len()).map(|j| stream.uniform_in(reg.low[j], reg.high[j])).collect();
            SaggRiacDraw { context, mode: SamplingMode::Region, region: Some(r) }
        } else if u < p_region + p_uniform {
            SaggRiacDraw {
                context: self.bounds.sample_uniform(stream),
                mode: SamplingMode::Uniform,
                region: None,
            }
        } else {
            let r = self.pick_region(stream);
            let reg = &self.regions[r];
            let d = reg.low.len();
            let context = if reg.is_empty() {
                (0..d).map(|j| stream.uniform_in(reg.low[j], reg.high[j])).collect()
            } else {
                let mut lowest = 0;
                for (k, v) in reg.rewards.iter().enumerate() {
                    if *v < reg.rewards[lowest] {
                        lowest = k;
                    }
                }
                let centre = reg.context(lowest);
                (0..d)
                    .map(|j| {
                        let std = self.params.near_std * (reg.high[j] - reg.low[j]);
                        (centre[j] + std * stream.standard_normal()).clamp(reg.low[j], reg.high[j])
                    })
                    .collect()
            };
            SaggRiacDraw { context, mode: SamplingMode::NearLowest, region: Some(r) }
        }
    }

    /// Index of the region holding `x` (half-open `[low, high)` boxes,
    /// closed at the box's upper edge).
    fn locate(&self, x: &[f64]) -> usize {
        let top = self.bounds.high();
        self.regions
            .iter()
            .position(|r| (0..x.len()).all(|j| r.low[j] <= x[j] && (x[j] < r.high[j] || r.high[j] == top[j])))
            .unwrap_or(0)
    }

    /// Records the reward of an episode at `context` and splits its region
    /// if it now holds more than `g_max` points.
    ///
    /// # Errors
    /// A context of the wrong dimension, non-finite or outside the box, or a
    /// non-finite reward.
    pub fn record(&mut self, context: &[f64], reward: f64) -> Result<Option<Split>, SaggRiacError> {
        let d = self.bounds.dim();
        if context.len() != d {
            return Err(SaggRiacError::Dim { expected: d, got: context.len() });
        }
        if !reward.is_finite() || !self.bounds.contains(context) {
            return Err(SaggRiacError::Sample);
        }
        let r = self.locate(context);
        self.regions[r].contexts.extend_from_slice(context);
        self.regions[r].rewards.push(reward);
        if self.regions[r].len() <= self.params.max_points {
            return Ok(None);
        }
        let Some((dim, position)) = self.best_cut(r) else { return Ok(None) };
        let parent = &self.regions[r];
        let (mut lower, mut upper) = (parent.clone(), parent.clone());
        lower.high[dim] = position;
        upper.low[dim] = position;
        for reg in [&mut lower, &mut upper] {
            reg.contexts.clear();
            reg.rewards.clear();
        }
        for k in 0..parent.len() {
            let target = if parent.context(k)[dim] < position { &mut lower } else { &mut upper };
            target.contexts.extend_from_slice(parent.context(k));
            target.rewards.push(parent.rewards[k]);
        }
        self.regions[r] = lower;
        self.regions.push(upper);
        Ok(Some(Split { region: r, upper: self.regions.len() - 1, dim, position }))
    }

    /// The best admissible cut of region `r` (module docs), if any.
    fn best_cut(&self, r: usize) -> Option<(usize, f64)> {
        let reg = &self.regions[r];
        let zeta = self.params.window;
        let m = self.params.split_positions;
        // (quality, balance, dim, position)
        let mut best: Option<(f64, usize, usize, f64)> = None;
        let mut lower_rewards = Vec::with_capacity(reg.len());
        let mut upper_rewards = Vec::with_capacity(reg.len());
        for j in 0..reg.low.len() {
            let width = reg.high[j] - reg.low[j];
            let min_side = self.params.min_side_fraction * self.bounds.width(j);
            for k in 1..=m {
                let c = reg.low[j] + width * k as f64 / (m + 1) as f64;
                if c - reg.low[j] < min_side || reg.high[j] - c < min_side {
                    continue;
                }
                lower_rewards.clear();
                upper_rewards.clear();
                for i in 0..reg.len() {
                    if reg.context(i)[j] < c {
                        lower_rewards.push(reg.rewards[i]);
                    } else {
                        upper_rewards.push(reg.rewards[i]);
                    }
                }
                if lower_rewards.len() < zeta || upper_rewards.len() < zeta {
                    continue;
                }
                let quality = (interest(&lower_rewards, zeta) - interest(&upper_rewards, zeta)).abs();
                let balance = lower_rewards.len().min(upper_rewards.len());
                let better = match best {
                    None => true,
                    Some((q, b, _, _)) => quality > q || (quality == q && balance > b),
                };
                if better {
                    best = Some((quality, balance, j, c));
                }
            }
        }
        best.map(|(_, _, j, c)| (j, c))
    }
}

#[cfg(test)]
mod tests {
    use curio_proto::{Purpose, StreamKey};

    use super::*;

    fn stream(index: u64) -> Stream {
        StreamKey::new(13, 0, 0, Purpose::SAGG_RIAC, index).stream()
    }

    fn unit_square() -> ContextBox {
        ContextBox::new(vec![0.0, 0.0], vec![1.0, 1.0]).unwrap()
    }

    #[test]
    fn interest_by_hand() {
        let r = [5.0, 1.0, 2.0, 3.0, 4.0];
        // Last 4 = [1, 2, 3, 4]: older [1, 2], newer [3, 4].
        assert_eq!(interest(&r, 4), 2.0);
        // Odd window: last 3 = [2, 3, 4], older [2, 3], newer [4].
        assert_eq!(interest(&r, 3), 1.5);
        // A decrease counts as much as an increase.
        assert_eq!(interest(&[4.0, 3.0, 2.0, 1.0], 4), 2.0);
        assert_eq!(interest(&r, 6), 0.0);
    }

    /// Rewards are 0 for the first 131 points; the last 20 get 1 on one
    /// side of `x₁ = b` (the improving part, the larger side) and 0 on the
    /// other. With ζ = 40 every
    /// admissible half holds ≥ 40 points, so its newer 20 contain all its
    /// post-step points and its older 20 none: its interest is its number of
    /// improving points / 20. The interest difference is therefore largest
    /// exactly when one half holds every improving point, i.e. for cuts
    /// along `x₁` on the static side of all improving points. Ties go to the
    /// most balanced of these, which, with the static part the smaller side,
    /// is the candidate next to `b` (or the one after it when no improving
    /// point falls between them): within one candidate spacing (1/8). The
    /// boundaries are kept within [0.4, 0.6] because a half needs 40 of the
    /// 151 points, which makes cuts below about 0.27 or above 0.73
    /// inadmissible.
    #[test]
    fn first_split_is_at_the_boundary_of_the_improving_part() {
        for (b, upper_improves, index) in [(0.5, true, 1), (0.4, true, 2), (0.6, false, 3)] {
            let params = SaggRiacParams::new().window(40).unwrap().split_positions(7).unwrap();
            let mut sampler = SaggRiac::new(params, unit_square());
            let mut s = stream(index);
            let mut split = None;
            for t in 0..151 {
                let x = unit_square().sample_uniform(&mut s);
                let reward = if t >= 131 && (x[1] >= b) == upper_improves { 1.0 } else { 0.0 };
                if let Some(sp) = sampler.record(&x, reward).unwrap() {
                    assert_eq!(t, 150);
                    split = Some(sp);
                }
            }
            let split = split.expect("a region with 151 > 150 points splits");
            assert_eq!(split.dim, 1, "b = {b}: {split:?}");
            assert!((split.position - b).abs() < 0.125, "b = {b}: {split:?}");
            let regions = sampler.regions();
            assert_eq!(regions.len(), 2);
            assert_eq!(regions[0].len() + regions[1].len(), 151);
            assert!(regions[0].high()[1] == split.position && regions[1].low()[1] == split.position);
            assert!((0..regions[1].len()).all(|k| regions[1].context(k)[1] >= split.position));
            let (improving, static_half) = if upper_improves { (1, 0) } else { (0, 1) };
            assert!(
                sampler.interests()[improving] > 0.0 && sampler.interests()[static_half] == 0.0,
                "b = {b}: {split:?} {:?}",
                sampler.interests()
            );
        }
    }

    #[test]
    fn splitting_stops_at_the_minimum_side() {
        let params = SaggRiacParams::new().max_points(40).unwrap().window(10).unwrap();
        let bounds = unit_square();
        let mut sampler = SaggRiac::new(params, bounds.clone());
        let mut s = stream(3);
        // Everything in the corner [0, 0.1]², noisy rewards: regions there
        // split down to the minimum side and no further.
        for _ in 0..3_000 {
            let x = [s.uniform_in(0.0, 0.1), s.uniform_in(0.0, 0.1)];
            sampler.record(&x, s.standard_normal()).unwrap();
        }
        let min_side = 1.0 / 32.0;
        let mut area = 0.0;
        for r in sampler.regions() {
            let w0 = r.high()[0] - r.low()[0];
            let w1 = r.high()[1] - r.low()[1];
            assert!(w0 >= min_side - 1e-12 && w1 >= min_side - 1e-12, "{r:?}");
            area += w0 * w1;
        }
        assert!((area - 1.0).abs() < 1e-12);
        assert!(sampler.regions().len() < 40, "{} regions", sampler.regions().len());
        let unsplittable = sampler
            .regions()
            .iter()
            .any(|r| (0..2).all(|j| r.high()[j] - r.low()[j] < 2.0 * min_side) && r.len() > 40);
        assert!(unsplittable, "no region reached the minimum side");
        // Identical contexts can never be split.
        let mut same = SaggRiac::new(SaggRiacParams::new(), bounds);
        for k in 0..500 {
            assert!(same.record(&[0.2, 0.7], f64::from(k)).unwrap().is_none());
        }
        assert_eq!(same.regions().len(), 1);
    }

    /// A sampler with two regions of positive interest and one without.
    fn trained() -> SaggRiac {
        let params = SaggRiacParams::new().max_points(60).unwrap().window(10).unwrap();
        let mut sampler = SaggRiac::new(params, unit_square());
        let mut s = stream(4);
        for t in 0..400 {
            let x = unit_square().sample_uniform(&mut s);
            let reward = if x[0] < 0.5 { f64::from(t) * 0.01 * x[1] } else { 0.0 };
            sampler.record(&x, reward).unwrap();
        }
        sampler
    }

    #[test]
    fn modes_hit_their_proportions_and_respect_interest() {
        let sampler = trained();
        let interests = sampler.interests();
        assert!(interests.iter().any(|i| *i > 0.0) && interests.contains(&0.0), "{interests:?}");
        let mut s = stream(5);
        let n = 20_000;
        let mut counts = [0usize; 3];
        for _ in 0..n {
            let draw = sampler.sample(&mut s);
            assert!(unit_square().contains(&draw.context));
            match draw.mode {
                SamplingMode::Region | SamplingMode::NearLowest => {
                    let r = &sampler.regions()[draw.region.unwrap()];
                    assert!(interests[draw.region.unwrap()] > 0.0);
                    assert!((0..2).all(|j| r.low()[j] <= draw.context[j] && draw.context[j] <= r.high()[j]));
                    counts[if draw.mode == SamplingMode::Region { 0 } else { 2 }] += 1;
                }
                SamplingMode::Uniform => {
                    assert!(draw.region.is_none());
                    counts[1] += 1;
                }
            }
        }
        // Binomial standard deviations are ≤ sqrt(0.25/n) = 0.0035; 5 sd.
        for (c, p) in counts.iter().zip([0.7, 0.2, 0.1]) {
            let f = *c as f64 / n as f64;
            assert!((f - p).abs() < 0.018, "{counts:?}");
        }
    }

    #[test]
    fn near_lowest_draws_cluster_around_the_lowest_reward() {
        let params = SaggRiacParams::new().mode_probabilities(0.0, 0.0, 1.0).unwrap().near_std(0.05).unwrap();
        let mut sampler = SaggRiac::new(params, unit_square());
        sampler.record(&[0.5, 0.5], 1.0).unwrap();
        sampler.record(&[0.9, 0.1], -3.0).unwrap();
        sampler.record(&[0.2, 0.2], -3.0).unwrap();
        let mut s = stream(6);
        let n = 4_000;
        let (mut m0, mut m1) = (0.0, 0.0);
        for _ in 0..n {
            let d = sampler.sample(&mut s);
            assert_eq!(d.mode, SamplingMode::NearLowest);
            m0 += d.context[0];
            m1 += d.context[1];
        }
        // The oldest of the two lowest is (0.9, 0.1); clipping at 1 and 0,
        // two standard deviations away, moves the mean by 0.0085·0.05 <
        // 0.001, and its standard error is 0.05/sqrt(n) < 0.001.
        let (m0, m1) = (m0 / n as f64, m1 / n as f64);
        assert!((m0 - 0.9).abs() < 0.005 && (m1 - 0.1).abs() < 0.005, "{m0} {m1}");
    }

    #[test]
    fn same_stream_same_samples() {
        let sampler = trained();
        let draws = |index| {
            let mut s = stream(index);
            (0..200).map(|_| sampler.sample(&mut s)).collect::<Vec<_>>()
        };
        assert_eq!(draws(7), draws(7));
        assert_ne!(draws(7), draws(8));
    }

    #[test]
    fn bad_settings_and_samples_are_errors() {
        assert!(SaggRiacParams::new().max_points(1).is_err());
        assert!(SaggRiacParams::new().window(1).is_err());
        assert!(SaggRiacParams::new().mode_probabilities(0.5, 0.5, 0.5).is_err());
        assert!(SaggRiacParams::new().mode_probabilities(1.1, -0.1, 0.0).is_err());
        assert!(SaggRiacParams::new().near_std(0.0).is_err());
        assert!(SaggRiacParams::new().min_side_fraction(0.6).is_err());
        assert!(SaggRiacParams::new().split_positions(0).is_err());
        let mut sampler = SaggRiac::new(SaggRiacParams::new(), unit_square());
        assert_eq!(sampler.record(&[0.5], 0.0), Err(SaggRiacError::Dim { expected: 2, got: 1 }));
        assert_eq!(sampler.record(&[0.5, 1.5], 0.0), Err(SaggRiacError::Sample));
        assert_eq!(sampler.record(&[0.5, 0.5], f64::NAN), Err(SaggRiacError::Sample));
        // The box's upper edge belongs to the box.
        assert_eq!(sampler.record(&[1.0, 1.0], 0.0), Ok(None));
        assert_eq!(sampler.regions()[0].len(), 1);
    }
}
