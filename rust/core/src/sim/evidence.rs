//! Per-pixel kernels of the simulated evidential perception (`uplam.simulation.perception`).
//!
//! - [`gaussian_blur`]: separable Gaussian blur of an `(H, W, C)` image, edge-clamped.
//! - [`evidential_logits`]: class scores + smooth noise + confidence gain -> the `K + 1`
//!   logits (void last), their argmax, and the evidence `alpha = softplus(o) + 1` of the K
//!   classes. The noise and gain fields arrive on coarse grids and are upsampled bilinearly
//!   here: output pixel `i` sits at coarse coordinate `i / factor`.
//!
//! Buffers are flat row-major; work is split over image rows with rayon.

use rayon::prelude::*;

use crate::error::{CoreError, Result};

fn check_len(name: &'static str, len: usize, expected: usize, shape: String) -> Result<()> {
    if len == expected {
        Ok(())
    } else {
        Err(CoreError::shape(name, shape, format!("{len} values")))
    }
}

/// Blur an `(h, w, c)` image with a Gaussian of `sigma` pixels, truncated at
/// `truncate * sigma` (as `scipy.ndimage.gaussian_filter` with `mode="nearest"`).
pub fn gaussian_blur(
    image: &[f32],
    h: usize,
    w: usize,
    c: usize,
    sigma: f64,
    truncate: f64,
) -> Result<Vec<f32>> {
    check_len("image", image.len(), h * w * c, format!("({h}, {w}, {c})"))?;
    if !(sigma.is_finite() && sigma >= 0.0 && truncate.is_finite() && truncate > 0.0) {
        return Err(CoreError::invalid(
            "sigma",
            format!("need finite sigma >= 0 and truncate > 0, got {sigma}, {truncate}"),
        ));
    }
    // a kernel far wider than any image only costs memory (8 bytes per tap and pixel row)
    const MAX_RADIUS: f64 = 65_536.0;
    if truncate * sigma + 0.5 > MAX_RADIUS {
        return Err(CoreError::invalid(
            "sigma",
            format!(
                "kernel radius truncate * sigma = {} exceeds {MAX_RADIUS} pixels",
                truncate * sigma
            ),
        ));
    }
    if sigma == 0.0 || image.is_empty() {
        return Ok(image.to_vec());
    }
    let radius = (truncate * sigma + 0.5) as usize;
    let mut kernel: Vec<f64> = (0..=2 * radius)
        .map(|k| (-0.5 * ((k as f64 - radius as f64) / sigma).powi(2)).exp())
        .collect();
    let total: f64 = kernel.iter().sum();
    let kernel: Vec<f32> = kernel.iter_mut().map(|v| (*v / total) as f32).collect();
    let row_len = w * c;
    // along rows (x): each row edge-padded by `radius` pixels, then one contiguous
    // multiply-add per tap, which the compiler vectorizes
    let mut tmp = vec![0.0_f32; image.len()];
    tmp.par_chunks_mut(row_len)
        .enumerate()
        .for_each(|(y, out)| {
            let row = &image[y * row_len..(y + 1) * row_len];
            let mut padded = Vec::with_capacity(row_len + 2 * radius * c);
            for _ in 0..radius {
                padded.extend_from_slice(&row[..c]);
            }
            padded.extend_from_slice(row);
            for _ in 0..radius {
                padded.extend_from_slice(&row[row_len - c..]);
            }
            for (k, wk) in kernel.iter().enumerate() {
                for (d, s) in out.iter_mut().zip(&padded[k * c..k * c + row_len]) {
                    *d += wk * s;
                }
            }
        });
    // along columns (y): whole rows, edge-clamped
    let mut out = vec![0.0_f32; image.len()];
    out.par_chunks_mut(row_len)
        .enumerate()
        .for_each(|(y, dst)| {
            for (k, wk) in kernel.iter().enumerate() {
                let yy = (y + k).saturating_sub(radius).min(h - 1);
                for (d, s) in dst.iter_mut().zip(&tmp[yy * row_len..(yy + 1) * row_len]) {
                    *d += wk * s;
                }
            }
        });
    Ok(out)
}

/// A coarse `(hc, wc, c)` field read bilinearly at full-resolution pixel (y, x).
#[derive(Clone, Copy, Debug)]
pub struct CoarseField<'a> {
    pub data: &'a [f32],
    pub hc: usize,
    pub wc: usize,
    pub channels: usize,
    pub factor: usize,
}

impl CoarseField<'_> {
    fn check(&self, name: &'static str, h: usize, w: usize) -> Result<()> {
        check_len(
            name,
            self.data.len(),
            self.hc * self.wc * self.channels,
            format!("({}, {}, {})", self.hc, self.wc, self.channels),
        )?;
        if self.factor == 0
            || self.hc < 2
            || self.wc < 2
            || (self.hc - 1) * self.factor < h
            || (self.wc - 1) * self.factor < w
        {
            return Err(CoreError::invalid(
                name,
                format!(
                    "a coarse grid of {} x {} at factor {} does not cover {h} x {w} pixels",
                    self.hc, self.wc, self.factor
                ),
            ));
        }
        Ok(())
    }

    /// Interpolation corners and weights for row y / column x.
    #[inline]
    fn weights(&self, y: usize, x: usize) -> (usize, usize, f32, f32) {
        let f = self.factor;
        let (y0, x0) = (y / f, x / f);
        let (ay, ax) = ((y % f) as f32 / f as f32, (x % f) as f32 / f as f32);
        (y0, x0, ay, ax)
    }

    #[inline]
    fn at(&self, y0: usize, x0: usize, ay: f32, ax: f32, ch: usize) -> f32 {
        let idx = |yy: usize, xx: usize| (yy * self.wc + xx) * self.channels + ch;
        let top = self.data[idx(y0, x0)] * (1.0 - ax) + self.data[idx(y0, x0 + 1)] * ax;
        let bottom = self.data[idx(y0 + 1, x0)] * (1.0 - ax) + self.data[idx(y0 + 1, x0 + 1)] * ax;
        top * (1.0 - ay) + bottom * ay
    }
}

/// Parameters of [`evidential_logits`] (see `PerceptionSimConfig`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LogitModel {
    /// Channels: K classes + void (last).
    pub channels: usize,
    /// 1-sigma of the score noise at the camera; grows by itself every `noise_distance` m.
    pub score_noise: f32,
    pub noise_distance: f32,
    /// Uncertainty u = K / S of the most confident pixels.
    pub min_uncertainty: f32,
    /// Uncertainty of pixels without any evidence (below 1: u = 1 needs S = K).
    pub max_uncertainty: f32,
    /// beta of the evidence split `softmax(beta x)` among the channels.
    pub sharpness: f32,
}

/// Output of [`evidential_logits`] for an `(h, w)` image with `c = K + 1` channels.
#[derive(Clone, Debug, PartialEq)]
pub struct Evidence {
    /// `(h, w, K)` class logits.
    pub logits: Vec<f32>,
    /// `(h, w, K)` Dirichlet parameters `softplus(logit) + 1`.
    pub alpha: Vec<f32>,
    /// `(h, w)` argmax over all `K + 1` channels (`K` = void).
    pub winner: Vec<u8>,
}

/// log(1 + e^x) in f32 as `1 + softplus(x)` can tell: below -17, e^x < 4.2e-8 vanishes
/// against the 1 that alpha adds; below -9, log(1 + e^x) = e^x - e^(2x) / 2 differs from e^x
/// by less than 8e-9.
#[inline]
fn softplus32(x: f32) -> f32 {
    if x < -17.0 {
        0.0
    } else if x < -9.0 {
        x.exp()
    } else {
        x.max(0.0) + (-x.abs()).exp().ln_1p()
    }
}

/// The o with softplus(o) = y (y > 0, clamped below at 1e-12). Outside [1e-8, 40] the
/// series ln(y) and y are exact to double precision's relative 1e-16 of the result.
#[inline]
fn inverse_softplus(y: f64) -> f64 {
    let y = y.max(1e-12);
    if y < 1e-8 {
        y.ln()
    } else if y > 40.0 {
        y
    } else {
        y + (-(-y).exp_m1()).ln()
    }
}

/// Standard normal CDF (erfc of Numerical Recipes, relative error < 1.2e-7).
#[inline]
fn normal_cdf(x: f64) -> f64 {
    let z = (x / std::f64::consts::SQRT_2).abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let poly = -z * z - 1.265_512_23
        + t * (1.000_023_68
            + t * (0.374_091_96
                + t * (0.096_784_18
                    + t * (-0.186_288_06
                        + t * (0.278_868_07
                            + t * (-1.135_203_98
                                + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77))))))));
    let erfc = t * poly.exp();
    if x >= 0.0 {
        1.0 - 0.5 * erfc
    } else {
        0.5 * erfc
    }
}

/// Logits of a calibrated evidential network under the simulated noise.
///
/// Per pixel and channel c (K classes + void): the noisy score
/// `x_c = 2 (s_c + sigma(d) P_c n_c) - 1` with `sigma(d) = score_noise (1 + d / noise_distance)`,
/// s the (blurred, perturbed) scores, n unit noise and P the class presence (coarse fields).
/// The predicted class is w = argmax x. Its probability of being wrong under this noise,
/// `p_err = sum_{c != w} Phi((s_c - s_w) / (sigma sqrt(P_w^2 + P_c^2)))`, times the
/// miscalibration factor m (coarse field), clamped to [min_uncertainty, max_uncertainty],
/// is the uncertainty u* of the pixel. The class evidence `E = K / u* - K` (so that
/// u = K / S = u*) is split among the channels as `pi = softmax(sharpness x)`: channel c gets
/// `E pi_c / (1 - pi_void)` (for a void winner `E pi_c`, so its class evidence stays small),
/// and its logit is the inverse softplus of that. The argmax of the logits is w. The network is
/// calibrated, except where the labels were perturbed (confusions, leaks, missed and false
/// detections), which it cannot know.
#[allow(clippy::too_many_arguments)]
pub fn evidential_logits(
    scores: &[f32],
    distance: &[f32],
    h: usize,
    w: usize,
    noise: &CoarseField<'_>,
    presence: &CoarseField<'_>,
    miscalibration: &CoarseField<'_>,
    model: &LogitModel,
) -> Result<Evidence> {
    let c = model.channels;
    if !(2..=u8::MAX as usize).contains(&c) {
        return Err(CoreError::invalid(
            "channels",
            format!("need 2..=255 channels (K classes + void), got {c}"),
        ));
    }
    check_len(
        "scores",
        scores.len(),
        h * w * c,
        format!("({h}, {w}, {c})"),
    )?;
    check_len("distance", distance.len(), h * w, format!("({h}, {w})"))?;
    for (name, field, want) in [
        ("noise", noise, c),
        ("presence", presence, c),
        ("miscalibration", miscalibration, 1),
    ] {
        if field.channels != want {
            return Err(CoreError::invalid(
                name,
                format!("need {want} channels, got {}", field.channels),
            ));
        }
        field.check(name, h, w)?;
    }
    if noise.factor != presence.factor || noise.hc != presence.hc || noise.wc != presence.wc {
        return Err(CoreError::invalid(
            "presence",
            "must share the noise's coarse grid",
        ));
    }
    let ok = model.score_noise.is_finite()
        && model.score_noise >= 0.0
        && model.noise_distance.is_finite()
        && model.noise_distance > 0.0
        && 0.0 < model.min_uncertainty
        && model.min_uncertainty < model.max_uncertainty
        && model.max_uncertainty < 1.0
        && model.sharpness.is_finite()
        && model.sharpness > 0.0;
    if !ok {
        return Err(CoreError::invalid(
            "model",
            "need score_noise >= 0, noise_distance > 0, \
             0 < min_uncertainty < max_uncertainty < 1, sharpness > 0",
        ));
    }
    let k = c - 1;
    let mut logits = vec![0.0_f32; h * w * k];
    let mut alpha = vec![0.0_f32; h * w * k];
    let mut winner = vec![0_u8; h * w];
    if h == 0 || w == 0 {
        return Ok(Evidence {
            logits,
            alpha,
            winner,
        });
    }
    const MIN_SIGMA: f64 = 1e-6;
    const MIN_EVIDENCE: f64 = 1e-12;
    const MIN_LOGIT: f64 = -27.631_021_115_928_547; // ln(MIN_EVIDENCE)
    const FAR: f64 = 12.0;
    let beta = model.sharpness as f64;
    logits
        .par_chunks_mut(w * k)
        .zip(alpha.par_chunks_mut(w * k))
        .zip(winner.par_chunks_mut(w))
        .enumerate()
        .for_each(|(y, ((lrow, arow), wrow))| {
            let mut xs = vec![0.0_f64; c];
            let mut pres = vec![0.0_f64; c];
            let row_stride = noise.wc * c;
            for x in 0..w {
                let p = y * w + x;
                let sc = &scores[p * c..(p + 1) * c];
                let sigma = (model.score_noise * (1.0 + distance[p] / model.noise_distance)) as f64;
                // bilinear weights and corner offsets, shared by noise and presence
                let (y0, x0, ay, ax) = noise.weights(y, x);
                let (ay, ax) = (ay as f64, ax as f64);
                let wts = [
                    (1.0 - ay) * (1.0 - ax),
                    (1.0 - ay) * ax,
                    ay * (1.0 - ax),
                    ay * ax,
                ];
                let b00 = (y0 * noise.wc + x0) * c;
                let corners = [b00, b00 + c, b00 + row_stride, b00 + row_stride + c];
                let (my0, mx0, may, max) = miscalibration.weights(y, x);
                let mut best = 0;
                for ch in 0..c {
                    let (mut n, mut pr) = (0.0, 0.0);
                    for (wt, corner) in wts.iter().zip(corners) {
                        n += wt * noise.data[corner + ch] as f64;
                        pr += wt * presence.data[corner + ch] as f64;
                    }
                    pres[ch] = pr;
                    xs[ch] = 2.0 * (sc[ch] as f64 + sigma * pr * n) - 1.0;
                    if xs[ch] > xs[best] {
                        best = ch;
                    }
                }
                wrow[x] = best as u8;
                let s_best = sc[best] as f64;
                let p_best2 = pres[best] * pres[best];
                let mut p_err = 0.0;
                for ch in (0..c).filter(|&ch| ch != best) {
                    let diff = sc[ch] as f64 - s_best;
                    let var = (sigma * sigma * (p_best2 + pres[ch] * pres[ch]))
                        .max(MIN_SIGMA * MIN_SIGMA);
                    // Phi(-5) < 3e-7: far below the min_uncertainty the sum is clamped to
                    if diff >= 0.0 || diff * diff < 25.0 * var {
                        p_err += normal_cdf(diff / var.sqrt());
                    }
                }
                let m = miscalibration.at(my0, mx0, may, max, 0) as f64;
                let u =
                    (p_err * m).clamp(model.min_uncertainty as f64, model.max_uncertainty as f64);
                let evidence = k as f64 / u - k as f64;
                // pi = softmax(beta x), relative to the winner (weight 1). Channels more than
                // FAR below the winner add < 4 e^-12 to the total of at least 1; their logit is
                // ln(share) (for a share y < 0.01 the exact inverse softplus is ln(y) + y / 2:
                // their evidence softplus(logit) is then y (1 - y / 2 + ...), within 0.5 %).
                // from here on xs holds exp(t) (> 0) or, for far channels, t itself (< 0)
                let x_best = xs[best];
                let mut total = 0.0;
                for v in xs.iter_mut() {
                    let t = beta * (*v - x_best);
                    if t < -FAR {
                        *v = t;
                    } else {
                        *v = t.exp();
                        total += *v;
                    }
                }
                let void_share = if xs[k] < 0.0 { 0.0 } else { xs[k] / total };
                let norm = if best < k {
                    evidence / (total * (1.0 - void_share).max(1e-12))
                } else {
                    evidence / total
                };
                let ln_norm = norm.ln();
                for ch in 0..k {
                    let (o, a) = if xs[ch] <= 0.0 {
                        // a far channel: xs holds t = beta (x - x_best) < -FAR
                        let o = (ln_norm + xs[ch]).max(MIN_LOGIT) as f32;
                        (o, softplus32(o) + 1.0)
                    } else {
                        let e = (xs[ch] * norm).max(MIN_EVIDENCE);
                        (inverse_softplus(e) as f32, (e + 1.0) as f32)
                    };
                    lrow[x * k + ch] = o;
                    arow[x * k + ch] = a;
                }
            }
        });
    Ok(Evidence {
        logits,
        alpha,
        winner,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blur_keeps_constants_and_mass() {
        let img = vec![2.0_f32; 6 * 7 * 2];
        let out = gaussian_blur(&img, 6, 7, 2, 1.5, 3.0).unwrap();
        assert!(out.iter().all(|v| (v - 2.0).abs() < 1e-5));
        let mut spike = vec![0.0_f32; 21 * 21];
        spike[10 * 21 + 10] = 1.0;
        let out = gaussian_blur(&spike, 21, 21, 1, 1.2, 4.0).unwrap();
        let total: f32 = out.iter().sum();
        assert!((total - 1.0).abs() < 1e-5);
        assert!(gaussian_blur(&img, 5, 7, 2, 1.0, 3.0).is_err());
        // a kernel wider than 65,536 pixels is refused, not allocated
        assert!(gaussian_blur(&img, 6, 7, 2, 1e12, 4.0).is_err());
        assert!(gaussian_blur(&img, 6, 7, 2, 1e4, 4.0).is_ok());
    }

    #[test]
    fn calibrated_evidence() {
        // 1 x 2 image, 3 channels (K = 2 + void): a clear class-0 pixel and a void pixel
        let scores = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0];
        let zeros = [0.0_f32; 2 * 3 * 3];
        let ones = [1.0_f32; 2 * 3 * 3];
        let noise = CoarseField {
            data: &zeros,
            hc: 2,
            wc: 3,
            channels: 3,
            factor: 1,
        };
        let presence = CoarseField {
            data: &ones,
            hc: 2,
            wc: 3,
            channels: 3,
            factor: 1,
        };
        let calib = CoarseField {
            data: &ones[..6],
            hc: 2,
            wc: 3,
            channels: 1,
            factor: 1,
        };
        let model = LogitModel {
            channels: 3,
            score_noise: 0.1,
            noise_distance: 20.0,
            min_uncertainty: 0.01,
            max_uncertainty: 0.95,
            sharpness: 8.0,
        };
        let dist = [0.0, 0.0];
        let ev =
            evidential_logits(&scores, &dist, 1, 2, &noise, &presence, &calib, &model).unwrap();
        assert_eq!(ev.winner, vec![0, 2]);
        // the clear pixel is as certain as allowed: u = K / S = 0.01
        let s: f32 = ev.alpha[..2].iter().sum();
        assert!((2.0 / s - 0.01).abs() < 2e-4, "u = {}", 2.0 / s);
        assert!((normal_cdf(1.0) - 0.841_344_746).abs() < 1e-7);
        let o = inverse_softplus(0.3);
        assert!((o.max(0.0) + (-o.abs()).exp().ln_1p() - 0.3).abs() < 1e-12);
        let short = CoarseField {
            data: &ones[..3],
            hc: 1,
            wc: 3,
            channels: 1,
            factor: 1,
        };
        assert!(
            evidential_logits(&scores, &dist, 1, 2, &noise, &presence, &short, &model).is_err()
        );
    }
}
