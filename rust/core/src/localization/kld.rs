//! KLD-adaptive sample size (Fox 2003, "Adapting the sample size in particle filters through
//! KLD-sampling").
//!
//! Particles are drawn one at a time from the weighted set (multinomially); each draw falls in
//! a bin of `bin_xy x bin_xy x bin_yaw` (yaw wrapped into `[-pi, pi)`). With `k` occupied bins,
//! the number of samples that keeps the Kullback-Leibler distance between the sample-based and
//! the true (binned) posterior below `epsilon` with probability `1 - delta` is
//!
//! ```text
//! n(k) = (k - 1) / (2 epsilon) * (1 - 2 / (9 (k - 1)) + sqrt(2 / (9 (k - 1))) z)^3
//! ```
//!
//! where `z` is the upper `1 - delta` quantile of the standard normal (z = 3: delta ~ 0.0013).
//! Drawing stops once `n >= max(min_particles, n(k))`, or at `max_particles`.

use std::collections::HashSet;

use crate::error::{CoreError, Result};
use crate::localization::resampling::{cumulative, MAX_DRAWS};
use crate::localization::rng::Pcg64;

#[derive(Debug, Clone, Copy)]
pub struct KldOptions {
    pub bin_xy: f64,
    pub bin_yaw: f64,
    pub epsilon: f64,
    pub z: f64,
    pub min_particles: usize,
    pub max_particles: usize,
}

impl KldOptions {
    fn check(&self) -> Result<()> {
        for (name, v) in [("bin_xy", self.bin_xy), ("bin_yaw", self.bin_yaw)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(CoreError::invalid(name, format!("must be > 0, got {v}")));
            }
        }
        check_bound_parameters(self.epsilon, self.z)?;
        if self.max_particles > MAX_DRAWS {
            return Err(CoreError::invalid(
                "max_particles",
                format!("at most {MAX_DRAWS}, got {}", self.max_particles),
            ));
        }
        if self.min_particles == 0 || self.min_particles > self.max_particles {
            return Err(CoreError::invalid(
                "min_particles",
                format!(
                    "need 1 <= min_particles <= max_particles, got {} and {}",
                    self.min_particles, self.max_particles
                ),
            ));
        }
        Ok(())
    }
}

/// Checks the parameters of [`kld_required_particles`]: `epsilon > 0` and `z >= 0` (the upper
/// `1 - delta` quantile for `delta <= 0.5`), both finite.
pub fn check_bound_parameters(epsilon: f64, z: f64) -> Result<()> {
    if !(epsilon.is_finite() && epsilon > 0.0) {
        return Err(CoreError::invalid(
            "epsilon",
            format!("must be finite and > 0, got {epsilon}"),
        ));
    }
    if !(z.is_finite() && z >= 0.0) {
        return Err(CoreError::invalid(
            "z",
            format!("must be finite and >= 0 (a normal quantile for delta <= 0.5), got {z}"),
        ));
    }
    Ok(())
}

/// `n(k)` of Fox 2003 (1 for `k <= 1`), rounded up; see [`check_bound_parameters`].
pub fn kld_required_particles(k: usize, epsilon: f64, z: f64) -> f64 {
    if k <= 1 {
        return 1.0;
    }
    let km1 = (k - 1) as f64;
    let a = 2.0 / (9.0 * km1);
    let b = 1.0 - a + a.sqrt() * z;
    (km1 / (2.0 * epsilon) * b * b * b).ceil()
}

fn bin_of(pose: &[f64], opts: &KldOptions) -> (i64, i64, i64) {
    let yaw =
        (pose[2] + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
    // `as` saturates, so far-away or non-finite poses still land in some (extreme) bin.
    (
        (pose[0] / opts.bin_xy).floor() as i64,
        (pose[1] / opts.bin_xy).floor() as i64,
        (yaw / opts.bin_yaw).floor() as i64,
    )
}

/// The KLD sample size for the weighted set `particles` (flat `(P, 3)`) with `weights` (P,).
///
/// Returns `(n, k)`: the number of particles to draw and the number of occupied bins.
pub fn kld_sample_size(
    particles: &[f64],
    weights: &[f64],
    opts: &KldOptions,
    rng: &mut Pcg64,
) -> Result<(usize, usize)> {
    opts.check()?;
    if particles.len() != 3 * weights.len() {
        return Err(CoreError::shape(
            "particles",
            format!("({}, 3)", weights.len()),
            format!("flat length {}", particles.len()),
        ));
    }
    if let Some(bad) = particles.iter().find(|v| !v.is_finite()) {
        return Err(CoreError::invalid(
            "particles",
            format!("poses must be finite, got {bad}"),
        ));
    }
    let cdf = cumulative(weights)?;
    let mut bins: HashSet<(i64, i64, i64)> = HashSet::new();
    let mut n = 0usize;
    let mut required = opts.min_particles as f64;
    while n < opts.max_particles {
        let p = rng.next_f64();
        let i = cdf.partition_point(|c| *c <= p).min(cdf.len() - 1);
        n += 1;
        if bins.insert(bin_of(&particles[3 * i..3 * i + 3], opts)) {
            required = kld_required_particles(bins.len(), opts.epsilon, opts.z)
                .max(opts.min_particles as f64);
        }
        if (n as f64) >= required {
            break;
        }
    }
    Ok((n, bins.len()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn opts() -> KldOptions {
        KldOptions {
            bin_xy: 0.5,
            bin_yaw: 0.1745,
            epsilon: 0.05,
            z: 3.0,
            min_particles: 20,
            max_particles: 5000,
        }
    }

    #[test]
    fn required_grows_with_bins() {
        let a = kld_required_particles(2, 0.05, 3.0);
        let b = kld_required_particles(50, 0.05, 3.0);
        let c = kld_required_particles(500, 0.05, 3.0);
        assert!(a < b && b < c);
        // k = 50, epsilon = 0.05, z = 3: ~ 49/0.1 * (1 - 0.004535 + 0.2020)^3 ~ 841
        assert!((b - 841.0).abs() <= 2.0, "{b}");
    }

    #[test]
    fn concentrated_set_needs_few_spread_set_many() {
        let mut rng = Pcg64::new(1);
        let p = 400;
        let tight: Vec<f64> = (0..p)
            .flat_map(|i| [0.01 * (i % 3) as f64, 0.0, 0.0])
            .collect();
        let spread: Vec<f64> = (0..p)
            .flat_map(|i| [(i % 20) as f64 * 2.0, (i / 20) as f64 * 2.0, 0.0])
            .collect();
        let w = vec![1.0; p];
        let (n_tight, k_tight) = kld_sample_size(&tight, &w, &opts(), &mut rng).unwrap();
        let (n_spread, k_spread) = kld_sample_size(&spread, &w, &opts(), &mut rng).unwrap();
        assert_eq!(n_tight, 20);
        assert_eq!(k_tight, 1);
        assert!(
            k_spread > 100 && n_spread > 1000 && n_spread <= 5000,
            "{n_spread} {k_spread}"
        );
    }

    #[test]
    fn bounds_are_respected_and_checked() {
        let mut rng = Pcg64::new(2);
        let spread: Vec<f64> = (0..1000).flat_map(|i| [i as f64, 0.0, 0.0]).collect();
        let w = vec![1.0; 1000];
        let mut o = opts();
        o.max_particles = 300;
        let (n, _) = kld_sample_size(&spread, &w, &o, &mut rng).unwrap();
        assert_eq!(n, 300);
        o.min_particles = 400;
        assert!(kld_sample_size(&spread, &w, &o, &mut rng).is_err());
        assert!(kld_sample_size(&spread[..5], &w, &opts(), &mut rng).is_err());
    }
}
