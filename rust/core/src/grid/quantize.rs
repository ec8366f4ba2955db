//! Fixed-point quantization of per-measurement contributions.
//!
//! Every contribution is turned into an integer by a deterministic function of the measurement
//! alone, and cells add integers. Integer addition is associative, so a map built from any
//! partition of the frames, merged in any order, holds bit-identical sums and counts to the map
//! built from all frames at once. The constants below are part of the map file format
//! (`docs/map-format.md`).

use super::fastmath::{round_to_i64, trunc_to_i64_small};

/// Fractional bits of the evidence sums: one unit of alpha is `2^20` quanta.
pub const EVIDENCE_FRAC_BITS: u32 = 20;
/// Quanta per unit of alpha.
pub const EVIDENCE_SCALE: f64 = (1u64 << EVIDENCE_FRAC_BITS) as f64;
/// alpha above this is clamped (u = K / S below `K / 2^20` carries no extra information).
pub const ALPHA_MAX: f32 = 1_048_576.0;

/// Fractional bits of the log-odds sums.
pub const LOG_ODDS_FRAC_BITS: u32 = 24;
/// Quanta per unit of log-odds.
pub const LOG_ODDS_SCALE: f64 = (1u64 << LOG_ODDS_FRAC_BITS) as f64;
/// A measurement's log-odds `log(q / (1 - q))` are clamped to `[-LOG_ODDS_MAX, LOG_ODDS_MAX]`
/// (q within e^-16384 of 0 or 1, far beyond any network's confidence), so that sums cannot
/// overflow. The log-odds come in as float32 values computed from the logits in float64
/// (`o_k - logsumexp_{j != k} o_j`): a float32 softmax probability rounds to 1 once
/// `1 - q < 2^-25`, which would cap every confident measurement at |log-odds| = 16.6.
pub const LOG_ODDS_MAX: f32 = 16_384.0;

/// A cell accepts at most this many measurements (2^24 - 1); further ones are dropped and
/// counted as saturated. With the clamps above, sums can then never overflow:
/// evidence <= (2^24 - 1) * 2^40 < 2^64, |log-odds| <= (2^24 - 1) * 2^38 < 2^63.
pub const MAX_CELL_COUNT: u32 = (1 << 24) - 1;

/// alpha (>= 1, finite) clamped to `ALPHA_MAX`.
#[inline]
pub fn clamp_alpha(alpha: f32) -> f32 {
    alpha.min(ALPHA_MAX)
}

/// Evidence quanta of one clamped alpha: `round(alpha * 2^20)`, at most `2^40`.
///
/// `alpha * 2^20` is exact in float64 (a float32 times a power of two).
#[inline]
pub fn quantize_evidence(alpha: f32) -> u64 {
    // positive: rounding half away from zero is adding one half and truncating
    (f64::from(alpha) * EVIDENCE_SCALE + 0.5) as u64
}

/// A finite log-odds value clamped to `[-LOG_ODDS_MAX, LOG_ODDS_MAX]`.
#[inline]
pub fn clamp_log_odds(l: f32) -> f32 {
    l.clamp(-LOG_ODDS_MAX, LOG_ODDS_MAX)
}

/// Log-odds quanta of one finite value: `round(clamp_log_odds(l) * 2^24)` (half away from
/// zero), at most `2^38` in magnitude.
///
/// `l * 2^24` is exact in float64 (a float32 times a power of two), and so is adding one half
/// to it, so the quanta do not depend on the platform's floating-point library.
#[inline]
pub fn quantize_log_odds(l: f32) -> i64 {
    round_to_i64(f64::from(clamp_log_odds(l)) * LOG_ODDS_SCALE)
}

/// The quanta of a batch of measurements, value by value: `clamped = clamp_alpha(alpha)`,
/// `evidence = quantize_evidence(clamped)`, `log_odds = quantize_log_odds(log_odds_in)`
/// (`alpha` finite >= 1, `log_odds_in` finite; the outputs as long as the inputs).
///
/// Uses AVX2 when the CPU has it, with the same bits either way: the same IEEE operations
/// (no fused multiply-add), and a truncation that is exact for these magnitudes
/// (evidence <= 2^40 + 1/2, |log-odds| <= 2^38 + 1/2 quanta).
pub fn quantize_batch(
    alpha: &[f32],
    log_odds_in: &[f32],
    clamped: &mut [f32],
    evidence: &mut [u64],
    log_odds: &mut [i64],
) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the running CPU supports AVX2, checked just above.
            unsafe { quantize_batch_avx2(alpha, log_odds_in, clamped, evidence, log_odds) };
            return;
        }
    }
    quantize_batch_with::<false>(alpha, log_odds_in, clamped, evidence, log_odds);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn quantize_batch_avx2(
    alpha: &[f32],
    log_odds_in: &[f32],
    clamped: &mut [f32],
    evidence: &mut [u64],
    log_odds: &mut [i64],
) {
    quantize_batch_with::<true>(alpha, log_odds_in, clamped, evidence, log_odds);
}

/// `VECTOR`: truncate with [`trunc_to_i64_small`] (vectorizes where `trunc` is an
/// instruction) instead of a cast; both give the same integers here.
#[inline(always)]
fn quantize_batch_with<const VECTOR: bool>(
    alpha: &[f32],
    log_odds_in: &[f32],
    clamped: &mut [f32],
    evidence: &mut [u64],
    log_odds_out: &mut [i64],
) {
    for ((a, c), e) in alpha
        .iter()
        .zip(clamped.iter_mut())
        .zip(evidence.iter_mut())
    {
        *c = clamp_alpha(*a);
        let x = f64::from(*c) * EVIDENCE_SCALE + 0.5;
        *e = if VECTOR {
            trunc_to_i64_small(x) as u64
        } else {
            x as u64
        };
    }
    for (v, l) in log_odds_in.iter().zip(log_odds_out.iter_mut()) {
        let x = f64::from(clamp_log_odds(*v)) * LOG_ODDS_SCALE;
        *l = if VECTOR {
            trunc_to_i64_small(x + 0.5f64.copysign(x))
        } else {
            round_to_i64(x)
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bounds_leave_no_room_for_overflow() {
        let max_ev = quantize_evidence(ALPHA_MAX);
        assert_eq!(max_ev, 1u64 << 40);
        assert!(u64::from(MAX_CELL_COUNT).checked_mul(max_ev).is_some());
        let max_lo = quantize_log_odds(f32::MAX).unsigned_abs();
        assert_eq!(max_lo, 1u64 << 38);
        assert_eq!(max_lo, quantize_log_odds(-f32::MAX).unsigned_abs());
        assert!(i64::try_from(u64::from(MAX_CELL_COUNT) * max_lo).is_ok());
    }

    #[test]
    fn batch_equals_value_by_value() {
        // ties (alpha * 2^20 and l * 2^24 ending in .5), the clamps, and a sweep of log-odds
        let mut alpha = vec![
            1.0f32,
            1.0 + 2f32.powi(-21),
            3.0 + 2f32.powi(-19),
            ALPHA_MAX,
        ];
        alpha.extend([2.0 * ALPHA_MAX, f32::MAX, 7.25, 1.000_001]);
        alpha.extend((0..2000).map(|i| 1.0 + i as f32 * 0.731));
        let mut lo = vec![
            0.0f32,
            -0.0,
            2f32.powi(-25),
            -3.0 * 2f32.powi(-25),
            1e-30,
            -1e-30,
        ];
        lo.extend([
            LOG_ODDS_MAX,
            -LOG_ODDS_MAX,
            2.0 * LOG_ODDS_MAX,
            -f32::MAX,
            816.5,
            -16.63,
        ]);
        lo.extend((0..2000).map(|i| (i as f32 - 1000.0) * 0.917));
        lo.resize(alpha.len(), 0.25);
        let n = alpha.len();
        let (mut c, mut e, mut l) = (vec![0.0f32; n], vec![0u64; n], vec![0i64; n]);
        quantize_batch(&alpha, &lo, &mut c, &mut e, &mut l);
        let (mut c2, mut e2, mut l2) = (vec![0.0f32; n], vec![0u64; n], vec![0i64; n]);
        quantize_batch_with::<false>(&alpha, &lo, &mut c2, &mut e2, &mut l2);
        for i in 0..n {
            assert_eq!(c[i], clamp_alpha(alpha[i]));
            assert_eq!(e[i], quantize_evidence(c[i]), "alpha {}", alpha[i]);
            assert_eq!(l[i], quantize_log_odds(lo[i]), "log-odds {}", lo[i]);
        }
        assert_eq!((c, e, l), (c2, e2, l2));
    }

    #[test]
    fn quantization_error_is_half_a_quantum() {
        for a in [1.0f32, 1.3, 2.718_281_7, 77.7, 12_345.678] {
            let back = quantize_evidence(a) as f64 / EVIDENCE_SCALE;
            assert!((back - f64::from(a)).abs() <= 0.5 / EVIDENCE_SCALE);
        }
        for l in [0.0f32, 1e-3, -0.731, 16.64, -816.5, 12_345.678] {
            let back = quantize_log_odds(l) as f64 / LOG_ODDS_SCALE;
            assert!((back - f64::from(l)).abs() <= 0.5 / LOG_ODDS_SCALE);
        }
        assert_eq!(quantize_log_odds(2f32.powi(-25)), 1); // a tie, away from zero
        assert_eq!(quantize_log_odds(-3.0 * 2f32.powi(-25)), -2);
    }
}
