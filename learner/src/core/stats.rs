//! Mean and standard deviation that do not overflow.
//!
//! The naive `Σx/n` and `Σ(x − m)²/n` overflow to infinity for finite values
//! beyond about 1e154 (the squares) or 1e308/n (the sum), although the mean
//! and the standard deviation of finite values are always finite: `|m| ≤
//! max |x|` and the population standard deviation is at most half the
//! range. [`mean_std`] divides every value by a power of two `2ᵏ ≤ max |x|`
//! first, so every intermediate stays below `4n`, and multiplies back at the
//! end. Division and multiplication by a power of two are exact, so the
//! result has the same bits as the naive formula whenever none of its
//! intermediates overflows or underflows.

/// `2ᵏ` for the exponent `k` of `a` (finite, > 0): `2ᵏ ≤ a < 2ᵏ⁺¹`, at
/// least `2⁻¹⁰²²` (the smallest normal power, for subnormal `a`).
fn power_of_two_below(a: f64) -> f64 {
    let exponent = (a.to_bits() >> 52) & 0x7ff;
    // A subnormal `a` has exponent field 0: use the smallest normal power.
    f64::from_bits(exponent.max(1) << 52)
}

/// Population mean and standard deviation of `values`.
///
/// Finite values give a finite mean and standard deviation, whatever their
/// magnitude. Any NaN gives NaN for both (a failed episode stays visible),
/// an infinite value gives a non-finite result, and an empty slice gives
/// `(NaN, NaN)`.
#[must_use]
pub fn mean_std(values: &[f64]) -> (f64, f64) {
    if values.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let n = values.len() as f64;
    let largest = values.iter().map(|x| x.abs()).fold(0.0, f64::max);
    let scale = if largest.is_finite() && largest > 0.0 { power_of_two_below(largest) } else { 1.0 };
    let m = values.iter().map(|x| x / scale).sum::<f64>() / n;
    let var = values.iter().map(|x| (x / scale - m) * (x / scale - m)).sum::<f64>() / n;
    // `|m| ≤ max |x|` and `std ≤ max |x|`; only a rounding of the last bit
    // next to `f64::MAX` could carry them over, so they are clamped there.
    // An infinite value makes `m` infinite and `var` NaN, as it should.
    let clamp = |v: f64| if v.is_nan() { v } else { v.clamp(-f64::MAX, f64::MAX) };
    if !largest.is_finite() {
        return (m, var.sqrt());
    }
    (clamp(m * scale), clamp(var.sqrt() * scale))
}

/// Mean of `values` (see [`mean_std`]).
#[must_use]
pub fn mean(values: &[f64]) -> f64 {
    mean_std(values).0
}

#[cfg(test)]
mod tests {
    use proptest::prelude::*;

    use super::*;

    fn naive(values: &[f64]) -> (f64, f64) {
        let n = values.len() as f64;
        let m = values.iter().sum::<f64>() / n;
        let var = values.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / n;
        (m, var.sqrt())
    }

    #[test]
    fn huge_finite_values_give_finite_results() {
        let (m, s) = mean_std(&[1e300, -1e300]);
        assert_eq!(m, 0.0);
        assert_eq!(s, 1e300);
        let (m, s) = mean_std(&[f64::MAX, f64::MAX, f64::MAX]);
        assert_eq!((m, s), (f64::MAX, 0.0));
        let (m, s) = mean_std(&[f64::MAX, -f64::MAX]);
        assert!(m == 0.0 && s.is_finite() && s > 1e308, "{m} {s}");
        assert!(naive(&[1e300, -1e300]).1.is_infinite(), "the naive formula overflows here");
    }

    #[test]
    fn tiny_values_do_not_underflow() {
        let (m, s) = mean_std(&[1e-200, 3e-200]);
        assert!((m - 2e-200).abs() < 1e-214, "{m}");
        assert!((s - 1e-200).abs() < 1e-214, "{s}");
        let (m, s) = mean_std(&[5e-324, 5e-324]);
        assert_eq!((m, s), (5e-324, 0.0));
    }

    #[test]
    fn odd_inputs() {
        assert!(mean_std(&[]).0.is_nan());
        assert!(mean_std(&[1.0, f64::NAN]).0.is_nan());
        assert!(mean_std(&[1.0, f64::NAN]).1.is_nan());
        assert!(!mean_std(&[1.0, f64::INFINITY]).0.is_finite());
        assert_eq!(mean_std(&[0.0, 0.0]), (0.0, 0.0));
        assert_eq!(mean_std(&[7.0]), (7.0, 0.0));
    }

    proptest! {
        /// Where the naive formula neither overflows nor underflows, the
        /// scaled one gives its bits exactly.
        #[test]
        fn same_bits_as_the_naive_formula_in_range(
            values in proptest::collection::vec(-1e100..1e100f64, 1..40),
        ) {
            let (m, s) = mean_std(&values);
            let (nm, ns) = naive(&values);
            prop_assert_eq!(m.to_bits(), nm.to_bits());
            prop_assert_eq!(s.to_bits(), ns.to_bits());
        }

        /// Any finite values give a finite mean within their range and a
        /// finite standard deviation at most half the range (plus rounding).
        #[test]
        fn finite_in_finite_out(
            values in proptest::collection::vec(
                proptest::num::f64::NORMAL | proptest::num::f64::SUBNORMAL | proptest::num::f64::ZERO,
                1..40,
            ),
        ) {
            let (m, s) = mean_std(&values);
            let lo = values.iter().copied().fold(f64::INFINITY, f64::min);
            let hi = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            prop_assert!(m.is_finite() && s.is_finite(), "{} {}", m, s);
            prop_assert!(m >= lo - lo.abs() * 1e-12 && m <= hi + hi.abs() * 1e-12);
            prop_assert!(s >= 0.0);
            let largest = lo.abs().max(hi.abs());
            prop_assert!(s <= (hi / 2.0 - lo / 2.0) * (1.0 + 1e-12) + largest * 1e-14);
        }
    }
}
