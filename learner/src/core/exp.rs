//! An exponential whose loops vectorise: the weights of the REPS dual and
//! the responsibilities of the mixture fit take one `exp` per sample and
//! pair, and `libm::exp` is a call per value.
//!
//! [`exp`] runs the same operations on every value, with no branch, so a
//! loop over it is compiled into vector instructions, and each lane gives
//! the scalar code's bits: the results do not depend on the vector width.

/// The range on which [`exp`] is defined (its `2^k` is a normal number).
pub(crate) const EXP_LOW: f64 = -708.0;
pub(crate) const EXP_HIGH: f64 = 709.0;

/// `1/n!` for `n = 13, 12, …, 0`: the Taylor polynomial of `exp` on
/// `|r| ≤ ln 2 / 2`, whose remainder `r¹⁴/14!` is below `5·10⁻¹⁸` relative.
const TAYLOR: [f64; 14] = [
    1.0 / 6_227_020_800.0,
    1.0 / 479_001_600.0,
    1.0 / 39_916_800.0,
    1.0 / 3_628_800.0,
    1.0 / 362_880.0,
    1.0 / 40_320.0,
    1.0 / 5_040.0,
    1.0 / 720.0,
    1.0 / 120.0,
    1.0 / 24.0,
    1.0 / 6.0,
    1.0 / 2.0,
    1.0,
    1.0,
];

/// `exp(x)` for `x` in `[EXP_LOW, EXP_HIGH]` (outside it the result is
/// meaningless: callers clamp or take `libm::exp`). `x = k ln 2 + r` with
/// `k` rounded to the nearest integer by adding and subtracting `1.5·2⁵²`,
/// `r` by Cody and Waite's two-part `ln 2` (`k ln2_hi` is exact for
/// `|k| < 2¹¹`), `exp(r)` by [`TAYLOR`] in Horner's form, and `2^k` by
/// writing `k + 1023` into the exponent bits (the low bits of the shifted
/// sum hold `k`; the shift by 52 drops the rest). Within 2 ulp of libm's
/// `exp` (`exp_is_within_two_ulp_of_libm`).
#[inline(always)]
pub(crate) fn exp(x: f64) -> f64 {
    const SHIFT: f64 = 6_755_399_441_055_744.0;
    const LN2_HI: f64 = 6.931_471_803_691_238e-1;
    const LN2_LO: f64 = 1.908_214_929_270_587_7e-10;
    let shifted = x * std::f64::consts::LOG2_E + SHIFT;
    let k = shifted - SHIFT;
    let r = (x - k * LN2_HI) - k * LN2_LO;
    let mut p = TAYLOR[0];
    for c in &TAYLOR[1..] {
        p = p * r + c;
    }
    p * f64::from_bits(shifted.to_bits().wrapping_add(1023) << 52)
}

/// `x ← exp(x)` elementwise: [`exp`] where every value is in its range (one
/// vectorised pass), else `libm::exp` for the values outside it
/// (underflow, `−∞`, overflow, NaN).
#[inline(always)]
pub(crate) fn exp_in_place(x: &mut [f64]) {
    let inside = |v: f64| (EXP_LOW..=EXP_HIGH).contains(&v);
    if x.iter().fold(true, |all, v| all & inside(*v)) {
        x.iter_mut().for_each(|v| *v = exp(*v));
    } else {
        x.iter_mut().for_each(|v| *v = if inside(*v) { exp(*v) } else { libm::exp(*v) });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ulps(ours: f64, reference: f64) -> f64 {
        let ulp = f64::from_bits(reference.to_bits() + 1) - reference;
        (ours - reference).abs() / ulp
    }

    /// On a fine grid of the mixture fit's range `[−40, 0]`, on a coarser
    /// one of the whole range, and at the ends.
    #[test]
    fn exp_is_within_two_ulp_of_libm() {
        let mut worst: f64 = 0.0;
        let n = 400_000;
        for i in 0..=n {
            let x = -40.0 * f64::from(i) / f64::from(n);
            worst = worst.max(ulps(exp(x), libm::exp(x)));
        }
        for i in 0..=n {
            let x = EXP_LOW + (EXP_HIGH - EXP_LOW) * f64::from(i) / f64::from(n);
            worst = worst.max(ulps(exp(x), libm::exp(x)));
        }
        for x in [0.0, -0.0, -f64::MIN_POSITIVE, 1e-300, EXP_LOW, EXP_HIGH, -std::f64::consts::LN_2 / 2.0] {
            worst = worst.max(ulps(exp(x), libm::exp(x)));
        }
        assert!(worst <= 2.0, "{worst} ulp");
        assert_eq!(exp(0.0), 1.0);
    }

    /// Outside the range, `exp_in_place` gives libm's bits (subnormals,
    /// 0, ∞, NaN), inside it [`exp`]'s.
    #[test]
    fn exp_in_place_takes_libm_outside_the_range() {
        let outside = [-709.5, -745.0, -800.0, f64::NEG_INFINITY, 710.0, f64::INFINITY];
        let mut x = outside.to_vec();
        x.extend([-1.0, -0.5]);
        exp_in_place(&mut x);
        for (y, v) in x.iter().zip(outside) {
            assert_eq!(y.to_bits(), libm::exp(v).to_bits(), "exp({v})");
        }
        assert_eq!((x[6].to_bits(), x[7].to_bits()), (exp(-1.0).to_bits(), exp(-0.5).to_bits()));
        let mut nan = vec![f64::NAN, 0.0];
        exp_in_place(&mut nan);
        assert!(nan[0].is_nan() && nan[1] == 1.0);
    }
}
