//! Resampling of a weighted particle set: systematic (low-variance, the default), stratified,
//! multinomial and residual.
//!
//! Every method takes non-negative weights (normalized internally), the number of particles to
//! draw, and a seeded [`Pcg64`]; it returns the drawn parent indices in ascending order (the
//! caller copies those particles and resets the weights to `1 / n`).
//!
//! - systematic: one uniform `u0 in [0, 1)`, points `(i + u0) / n`; each copy count is
//!   `floor(n w_i)` or `ceil(n w_i)`;
//! - stratified: one uniform per stratum, points `(i + u_i) / n`;
//! - multinomial: `n` independent draws;
//! - residual: `floor(n w_i)` deterministic copies, the remaining `n - sum floor(n w_i)` drawn
//!   multinomially from the residuals `n w_i - floor(n w_i)`.

use crate::error::{CoreError, Result};
use crate::localization::rng::Pcg64;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ResamplingMethod {
    Systematic,
    Stratified,
    Multinomial,
    Residual,
}

impl ResamplingMethod {
    pub fn parse(name: &str) -> Result<Self> {
        match name {
            "systematic" => Ok(Self::Systematic),
            "stratified" => Ok(Self::Stratified),
            "multinomial" => Ok(Self::Multinomial),
            "residual" => Ok(Self::Residual),
            other => Err(CoreError::invalid(
                "method",
                format!(
                    "expected 'systematic', 'stratified', 'multinomial' or 'residual', got {other:?}"
                ),
            )),
        }
    }
}

/// Normalized cumulative weights; the last entry is exactly 1.
pub(crate) fn cumulative(weights: &[f64]) -> Result<Vec<f64>> {
    if weights.is_empty() {
        return Err(CoreError::invalid(
            "weights",
            "no particles to resample from",
        ));
    }
    if let Some(bad) = weights.iter().find(|w| !(w.is_finite() && **w >= 0.0)) {
        return Err(CoreError::invalid(
            "weights",
            format!("must be finite and >= 0, got {bad}"),
        ));
    }
    let total: f64 = weights.iter().sum();
    if !(total > 0.0 && total.is_finite()) {
        return Err(CoreError::invalid(
            "weights",
            format!("must have a finite positive sum, got {total}"),
        ));
    }
    let mut acc = 0.0;
    let mut cdf: Vec<f64> = weights
        .iter()
        .map(|w| {
            acc += w / total;
            acc
        })
        .collect();
    // Pin the end so that no point in [0, 1) can fall past the last particle; trailing
    // zero-weight particles keep a cumulative value of 1 and so are never drawn.
    let last_positive = weights.iter().rposition(|w| *w > 0.0).unwrap_or(0);
    for c in cdf.iter_mut().skip(last_positive) {
        *c = 1.0;
    }
    Ok(cdf)
}

/// Indices for sorted points in `[0, 1)`: point `p` goes to the first `i` with `p < cdf[i]`.
fn sweep(cdf: &[f64], points: impl Iterator<Item = f64>, out: &mut Vec<usize>) {
    let last = cdf.len() - 1;
    let mut i = 0usize;
    for p in points {
        while i < last && p >= cdf[i] {
            i += 1;
        }
        out.push(i);
    }
}

/// Index of the first `i` with `p < cdf[i]` (binary search).
fn draw(cdf: &[f64], p: f64) -> usize {
    cdf.partition_point(|c| *c <= p).min(cdf.len() - 1)
}

/// Draw `n` parent indices (ascending) from `weights` with `method`.
/// Most indices one resampling draws (2^31): far beyond any particle filter, and small enough
/// that the output's allocation cannot overflow.
pub const MAX_DRAWS: usize = 1 << 31;

pub fn resample_indices(
    weights: &[f64],
    n: usize,
    method: ResamplingMethod,
    rng: &mut Pcg64,
) -> Result<Vec<usize>> {
    if n > MAX_DRAWS {
        return Err(CoreError::invalid(
            "n",
            format!("at most {MAX_DRAWS} particles per resampling, got {n}"),
        ));
    }
    let cdf = cumulative(weights)?;
    let mut out = Vec::with_capacity(n);
    if n == 0 {
        return Ok(out);
    }
    let nf = n as f64;
    match method {
        ResamplingMethod::Systematic => {
            let u0 = rng.next_f64();
            sweep(&cdf, (0..n).map(|i| (i as f64 + u0) / nf), &mut out);
        }
        ResamplingMethod::Stratified => {
            let points: Vec<f64> = (0..n).map(|i| (i as f64 + rng.next_f64()) / nf).collect();
            sweep(&cdf, points.into_iter(), &mut out);
        }
        ResamplingMethod::Multinomial => {
            out.extend((0..n).map(|_| draw(&cdf, rng.next_f64())));
            out.sort_unstable();
        }
        ResamplingMethod::Residual => {
            let total: f64 = weights.iter().sum();
            let mut residual = Vec::with_capacity(weights.len());
            for (i, w) in weights.iter().enumerate() {
                let expected = nf * w / total;
                // n w_i that should be an integer may come out a hair below it
                let copies = (expected + 1e-9).floor();
                out.extend(std::iter::repeat_n(i, copies as usize));
                residual.push((expected - copies).max(0.0));
            }
            // Rounding can leave one copy too many when n w_i sums slightly above n.
            out.truncate(n);
            let rest = n - out.len();
            if rest > 0 {
                let rcdf = if residual.iter().any(|r| *r > 0.0) {
                    cumulative(&residual)?
                } else {
                    cdf.clone()
                };
                out.extend((0..rest).map(|_| draw(&rcdf, rng.next_f64())));
            }
            out.sort_unstable();
        }
    }
    Ok(out)
}

/// How many copies of each of `num_particles` parents `indices` holds.
pub fn copy_counts(indices: &[usize], num_particles: usize) -> Vec<usize> {
    let mut counts = vec![0usize; num_particles];
    for &i in indices {
        if let Some(c) = counts.get_mut(i) {
            *c += 1;
        }
    }
    counts
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const ALL: [ResamplingMethod; 4] = [
        ResamplingMethod::Systematic,
        ResamplingMethod::Stratified,
        ResamplingMethod::Multinomial,
        ResamplingMethod::Residual,
    ];

    #[test]
    fn bad_weights_are_errors() {
        let mut rng = Pcg64::new(0);
        for w in [
            &[][..],
            &[0.0, 0.0][..],
            &[1.0, f64::NAN][..],
            &[1.0, -0.5][..],
            &[f64::INFINITY][..],
        ] {
            for m in ALL {
                assert!(resample_indices(w, 3, m, &mut rng).is_err(), "{w:?} {m:?}");
            }
        }
        assert!(ResamplingMethod::parse("bogus").is_err());
    }

    #[test]
    fn zero_weight_particles_are_never_drawn() {
        let w = [0.0, 1.0, 0.0, 3.0, 0.0];
        for m in ALL {
            for seed in 0..20 {
                let idx = resample_indices(&w, 50, m, &mut Pcg64::new(seed)).unwrap();
                assert!(idx.iter().all(|&i| i == 1 || i == 3), "{m:?}");
            }
        }
    }

    #[test]
    fn same_seed_same_draws() {
        let w = [0.1, 0.2, 0.3, 0.4];
        for m in ALL {
            let a = resample_indices(&w, 100, m, &mut Pcg64::new(5)).unwrap();
            let b = resample_indices(&w, 100, m, &mut Pcg64::new(5)).unwrap();
            assert_eq!(a, b);
        }
    }

    #[test]
    fn multinomial_frequencies_follow_weights() {
        let w = [0.1, 0.2, 0.7];
        let idx = resample_indices(
            &w,
            100_000,
            ResamplingMethod::Multinomial,
            &mut Pcg64::new(3),
        )
        .unwrap();
        let c = copy_counts(&idx, 3);
        for (ci, wi) in c.iter().zip(w) {
            assert!(((*ci as f64) / 1e5 - wi).abs() < 0.01);
        }
    }

    proptest! {
        #[test]
        fn systematic_counts_are_floor_or_ceil(w in proptest::collection::vec(0.0..1.0f64, 1..60),
                                               n in 1usize..300, seed in any::<u64>()) {
            prop_assume!(w.iter().sum::<f64>() > 1e-6);
            let total: f64 = w.iter().sum();
            let idx = resample_indices(&w, n, ResamplingMethod::Systematic, &mut Pcg64::new(seed)).unwrap();
            prop_assert_eq!(idx.len(), n);
            for (i, c) in copy_counts(&idx, w.len()).iter().enumerate() {
                let e = n as f64 * w[i] / total;
                prop_assert!((*c as f64) >= (e - 1e-9).floor() && (*c as f64) <= (e + 1e-9).ceil(),
                             "particle {} count {} expected {}", i, c, e);
            }
        }

        #[test]
        fn residual_keeps_the_integer_parts(w in proptest::collection::vec(0.0..1.0f64, 1..60),
                                            n in 1usize..300, seed in any::<u64>()) {
            prop_assume!(w.iter().sum::<f64>() > 1e-6);
            let total: f64 = w.iter().sum();
            let idx = resample_indices(&w, n, ResamplingMethod::Residual, &mut Pcg64::new(seed)).unwrap();
            prop_assert_eq!(idx.len(), n);
            for (i, c) in copy_counts(&idx, w.len()).iter().enumerate() {
                let e = n as f64 * w[i] / total;
                prop_assert!((*c as f64) >= (e - 1e-9).floor());
                prop_assert!((*c as f64) <= e.floor() + (n - (0..w.len()).map(|j| (n as f64 * w[j] / total).floor() as usize).sum::<usize>().min(n)) as f64);
            }
        }

        #[test]
        fn every_method_draws_n_sorted_valid_indices(w in proptest::collection::vec(0.0..1.0f64, 1..40),
                                                     n in 0usize..200, seed in any::<u64>()) {
            prop_assume!(w.iter().sum::<f64>() > 1e-6);
            for m in ALL {
                let idx = resample_indices(&w, n, m, &mut Pcg64::new(seed)).unwrap();
                prop_assert_eq!(idx.len(), n);
                prop_assert!(idx.windows(2).all(|p| p[0] <= p[1]));
                prop_assert!(idx.iter().all(|&i| i < w.len() && w[i] > 0.0));
            }
        }
    }
}
