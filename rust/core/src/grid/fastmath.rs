//! Portable, branch-light replacements for `round`, `trunc` and `floor` on the hot path.
//!
//! The grid quantizes every measurement with these functions. They use only IEEE-754 basic
//! operations, so they give the same bits on every platform; that makes fixed-point sums
//! reproducible across machines, not only across partitions. They are also several times
//! faster than the libm calls that `f64::round` and `f64::floor` become without SSE4.1.

/// `x` rounded half away from zero to an integer, for |x| < 2^62.
#[inline]
pub fn round_to_i64(x: f64) -> i64 {
    (x + 0.5f64.copysign(x)) as i64
}

/// 1.5 * 2^52: added to an integer-valued float64 of magnitude below 2^51 it puts the integer
/// in the low mantissa bits; added to any such float it rounds to the nearest integer (every
/// float64 of that binade is an integer).
const MAGIC: f64 = 6_755_399_441_055_744.0;

/// `|x| < 2^51`: the range of [`trunc_to_i64_small`] and [`floor_to_i64_small`].
pub const SMALL_FLOOR_LIMIT: f64 = 2_251_799_813_685_248.0;

/// `x` truncated toward zero as an integer (`x as i64`) for finite `|x| < 2^51`, written
/// with operations that vectorize: `trunc`, then adding [`MAGIC`] (exact).
#[inline(always)]
pub fn trunc_to_i64_small(x: f64) -> i64 {
    ((x.trunc() + MAGIC).to_bits() as i64).wrapping_sub(MAGIC.to_bits() as i64)
}

/// `floor(x)` as an integer for `|x| < 2^51` (any bits otherwise), with float adds only, so
/// it vectorizes without SSE4.1: [`MAGIC`] rounds `x` to the nearest integer, which is then
/// corrected down.
#[inline(always)]
pub fn floor_to_i64_small(x: f64) -> i64 {
    let nearest = (x + MAGIC) - MAGIC;
    let floor = nearest - if nearest > x { 1.0 } else { 0.0 };
    ((floor + MAGIC).to_bits() as i64).wrapping_sub(MAGIC.to_bits() as i64)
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

    }
}
