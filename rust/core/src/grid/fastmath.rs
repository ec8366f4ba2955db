//! Portable, branch-light replacements for `ln`, `round` and `floor` on the hot path.
//!
//! The grid quantizes every measurement with these functions. They use only IEEE-754 basic
//! operations (Rust never fuses multiply-adds on its own), so they give the same bits on
//! every platform, unlike the C library's `log`; that makes fixed-point sums reproducible
//! across machines, not only across partitions. They are also several times faster than the
//! libm calls that `f64::ln`, `f64::round` and `f64::floor` become without SSE4.1.

const SQRT2: f64 = std::f64::consts::SQRT_2;
// ln(2) split so that `e * LN2_HI` is exact for |e| < 2^11 (high part has 32 zero bits)
const LN2_HI: f64 = f64::from_bits(0x3fe6_2e42_fee0_0000);
const LN2_LO: f64 = f64::from_bits(0x3dea_39ef_3579_3c76);

/// Natural logarithm of a positive, finite, normal `x` (relative error below 1e-15).
///
/// `x = m * 2^e` with `m` in (sqrt(2)/2, sqrt(2)]; `ln(m) = 2 atanh(s)`, `s = (m-1)/(m+1)`,
/// `|s| <= 0.1716`, summed as a Taylor series to `s^17` (truncation error < 2e-17).
/// Written without branches so that loops over it vectorize.
#[inline(always)]
pub fn ln_positive(x: f64) -> f64 {
    let bits = x.to_bits();
    let biased = (bits >> 52) & 0x7ff;
    let mant = f64::from_bits((bits & 0x000f_ffff_ffff_ffff) | 0x3ff0_0000_0000_0000);
    let big = mant > SQRT2;
    let m = if big { mant * 0.5 } else { mant };
    // e as a float without an int -> float conversion: 2^52 + n is exact for n < 2^52
    let ef = f64::from_bits((biased + u64::from(big)) | TWO_52_BITS) - (TWO_52 + 1023.0);
    let f = m - 1.0;
    let s = f / (2.0 + f);
    let z = s * s;
    let series = 1.0
        + z * (1.0 / 3.0
            + z * (1.0 / 5.0
                + z * (1.0 / 7.0
                    + z * (1.0 / 9.0
                        + z * (1.0 / 11.0 + z * (1.0 / 13.0 + z * (1.0 / 15.0 + z / 17.0)))))));
    ef * LN2_HI + (2.0 * s * series + ef * LN2_LO)
}

const TWO_52: f64 = 4_503_599_627_370_496.0;
const TWO_52_BITS: u64 = 0x4330_0000_0000_0000;

/// `log(q / (1 - q))` with `q` clamped to `[q_min, 1 - q_min]` (q finite, in [0, 1]).
#[inline(always)]
pub fn logit(q: f64, q_min: f64) -> f64 {
    let q = q.max(q_min).min(1.0 - q_min);
    ln_positive(q / (1.0 - q))
}

#[inline(always)]
fn logit_slice(values: &mut [f64], q_min: f64) {
    for v in values.iter_mut() {
        *v = logit(*v, q_min);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn logit_slice_avx2(values: &mut [f64], q_min: f64) {
    logit_slice(values, q_min);
}

/// [`logit`] of every value in place. Uses AVX2 when the CPU has it; the results are the
/// same bits either way (the same IEEE operations, no fused multiply-add).
pub fn logit_in_place(values: &mut [f64], q_min: f64) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the running CPU supports AVX2, checked just above.
            unsafe { logit_slice_avx2(values, q_min) };
            return;
        }
    }
    logit_slice(values, q_min);
}

/// `x` rounded half away from zero to an integer, for |x| < 2^62.
#[inline]
pub fn round_to_i64(x: f64) -> i64 {
    (x + 0.5f64.copysign(x)) as i64
}

/// `x` truncated toward zero as an integer (`x as i64`) for finite `|x| < 2^51`, written
/// with operations that vectorize: `trunc`, then adding `1.5 * 2^52` puts the integer in the
/// low mantissa bits (exact, as every integer of that binade is a float64).
#[inline(always)]
pub fn trunc_to_i64_small(x: f64) -> i64 {
    const MAGIC: f64 = 6_755_399_441_055_744.0; // 1.5 * 2^52
    ((x.trunc() + MAGIC).to_bits() as i64).wrapping_sub(MAGIC.to_bits() as i64)
}

/// `floor(x)` as an integer for finite |x| < 2^62, else None.
#[inline]
pub fn floor_to_i64(x: f64) -> Option<i64> {
    const LIMIT: f64 = 4_611_686_018_427_387_904.0; // 2^62
    if x.is_nan() || x.abs() >= LIMIT {
        return None;
    }
    let t = x as i64; // truncates towards zero
    Some(if (t as f64) > x { t - 1 } else { t })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn ln_matches_std_on_a_sweep() {
        let mut x = 1e-12f64;
        while x < 1e12 {
            let want = x.ln();
            let got = ln_positive(x);
            assert!(
                (got - want).abs() <= 2e-15 * want.abs().max(1.0),
                "{x}: {got} vs {want}"
            );
            x *= 1.013;
        }
        assert_eq!(ln_positive(1.0), 0.0);
    }

    #[test]
    fn rounding_and_floor() {
        assert_eq!(round_to_i64(2.5), 3);
        assert_eq!(round_to_i64(-2.5), -3);
        assert_eq!(round_to_i64(-0.4), 0);
        assert_eq!(floor_to_i64(-0.5), Some(-1));
        assert_eq!(floor_to_i64(-1.0), Some(-1));
        assert_eq!(floor_to_i64(3.999), Some(3));
        assert_eq!(floor_to_i64(f64::NAN), None);
        assert_eq!(floor_to_i64(1e300), None);
    }

    #[test]
    fn batch_equals_scalar_bit_for_bit() {
        let q: Vec<f64> = (0..1000).map(|i| f64::from(i) / 999.0).collect();
        let mut batch = q.clone();
        logit_in_place(&mut batch, 1e-7);
        for (a, b) in q.iter().zip(&batch) {
            assert_eq!(logit(*a, 1e-7).to_bits(), b.to_bits());
        }
        logit_slice(&mut batch.clone(), 1e-7);
    }

    #[test]
    fn small_truncation_equals_the_cast() {
        let edges = [
            0.0,
            -0.0,
            0.5,
            -0.5,
            1.0,
            -1.0,
            2.5,
            -2.5,
            1e15 + 0.5,
            -1e15 - 0.5,
        ];
        for x in edges
            .into_iter()
            .chain([2f64.powi(51) - 1.0, -(2f64.powi(51) - 1.0)])
        {
            assert_eq!(trunc_to_i64_small(x), x as i64, "{x}");
        }
    }

    proptest! {
        #[test]
        fn small_truncation_equals_cast(x in -2.2e15f64..2.2e15) {
            prop_assert_eq!(trunc_to_i64_small(x), x as i64);
        }

        #[test]
        fn floor_equals_std(x in -1e15f64..1e15) {
            prop_assert_eq!(floor_to_i64(x), Some(x.floor() as i64));
        }

        #[test]
        fn ln_is_accurate(x in 1e-9f64..1e9) {
            prop_assert!((ln_positive(x) - x.ln()).abs() <= 2e-15 * x.ln().abs().max(1.0));
        }
    }
}
