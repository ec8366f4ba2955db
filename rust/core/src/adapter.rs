//! Per-pixel kernels of the logits adapter (`uplam.perception.adapter`): a network's C output
//! channels summed into K class groups (plus void), for every pixel of an image.
//!
//! `group[c]` is the class of channel `c` (`-1`: void). Outputs are row-major `(pixels, K + 1)`
//! float64, the void group last. Sums run over the channels in increasing order.

use rayon::prelude::*;

use crate::error::{CoreError, Result};

/// Pixels per parallel task.
const PIXELS_PER_TASK: usize = 4096;

fn check(values: usize, group: &[i32], classes: usize, out: usize) -> Result<usize> {
    let c = group.len();
    if c == 0 || !values.is_multiple_of(c) {
        return Err(CoreError::shape(
            "logits",
            "(H, W, C) with C = len(group) >= 1",
            format!("{values} values for {c} channels"),
        ));
    }
    if let Some(&g) = group.iter().find(|&&g| g < -1 || g >= classes as i32) {
        return Err(CoreError::invalid(
            "group",
            format!("class ids must be -1 (void) or 0..{classes}, got {g}"),
        ));
    }
    let pixels = values / c;
    if out != pixels * (classes + 1) {
        return Err(CoreError::shape(
            "out",
            format!("({pixels}, {})", classes + 1),
            format!("{out} values"),
        ));
    }
    Ok(pixels)
}

/// `pixel(logits, sums, scratch)` for every pixel, in parallel (one `scratch` per task), after
/// the shapes and `group` are checked.
fn for_each_pixel<T, S, F>(
    logits: &[T],
    group: &[i32],
    classes: usize,
    out: &mut [f64],
    scratch: impl Fn() -> S + Sync + Send,
    pixel: F,
) -> Result<()>
where
    T: Sync,
    F: Fn(&[T], &mut [f64], &mut S) + Sync + Send,
{
    check(logits.len(), group, classes, out.len())?;
    let (c, k1) = (group.len(), classes + 1);
    logits
        .par_chunks(PIXELS_PER_TASK * c)
        .zip(out.par_chunks_mut(PIXELS_PER_TASK * k1))
        .for_each_init(scratch, |s, (o, p)| {
            for (o, p) in o.chunks_exact(c).zip(p.chunks_exact_mut(k1)) {
                pixel(o, p, s);
            }
        });
    Ok(())
}

/// Softmax probabilities summed per group: `q_c = exp(o_c - max_c o) / sum exp(..)`, group k
/// the sum of its channels' `q`, void `clamp(1 - sum_k P_k, 0, 1)` (unlisted channels are
/// void). Logits must be finite (the caller checks).
pub fn group_probabilities<T: Copy + Into<f64> + Sync>(
    logits: &[T],
    group: &[i32],
    classes: usize,
    out: &mut [f64],
) -> Result<()> {
    let scratch = || Vec::with_capacity(group.len());
    for_each_pixel(
        logits,
        group,
        classes,
        out,
        scratch,
        |o, p, e: &mut Vec<f64>| {
            let m = o.iter().fold(f64::NEG_INFINITY, |m, &v| m.max(v.into()));
            e.clear();
            e.extend(o.iter().map(|&v| (v.into() - m).exp()));
            let total: f64 = e.iter().sum();
            p.fill(0.0);
            for (&g, &ev) in group.iter().zip(e.iter()) {
                if g >= 0 {
                    p[g as usize] += ev / total;
                }
            }
            let classed: f64 = p[..classes].iter().sum();
            p[classes] = (1.0 - classed).clamp(0.0, 1.0);
        },
    )
}

/// Evidence `softplus(o) = max(o, 0) + log1p(exp(-|o|))` summed per group, void (the sum over
/// the unlisted channels) last.
pub fn group_evidence<T: Copy + Into<f64> + Sync>(
    logits: &[T],
    group: &[i32],
    classes: usize,
    out: &mut [f64],
) -> Result<()> {
    for_each_pixel(
        logits,
        group,
        classes,
        out,
        || (),
        |o, p, _| {
            p.fill(0.0);
            for (&g, &v) in group.iter().zip(o.iter()) {
                let x: f64 = v.into();
                let evidence = x.max(0.0) + (-x.abs()).exp().ln_1p();
                let slot = if g >= 0 { g as usize } else { classes };
                p[slot] += evidence;
            }
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn probabilities_sum_groups_and_leave_void_the_rest() {
        let logits = [0.0f32, 0.0, 0.0, 0.0, 10.0, -10.0, 0.0, 0.0];
        let mut out = [0.0; 6];
        group_probabilities(&logits, &[0, 0, 1, -1], 2, &mut out).unwrap();
        assert!((out[0] - 0.5).abs() < 1e-15 && (out[1] - 0.25).abs() < 1e-15);
        assert!((out[2] - 0.25).abs() < 1e-15);
        let (big, small, one) = (1.0f64, (-20f64).exp(), (-10f64).exp());
        let total = big + small + 2.0 * one;
        assert!((out[3] - (big + small) / total).abs() < 1e-15);
        assert!((out[4] - one / total).abs() < 1e-18);
        assert!((out[5] - (1.0 - out[3] - out[4])).abs() < 1e-15);
    }

    #[test]
    fn evidence_is_softplus_summed() {
        let logits = [0.0f64, 50.0, -50.0, 1.0];
        let mut out = [0.0; 3];
        group_evidence(&logits, &[0, 0, -1, 1], 2, &mut out).unwrap();
        assert!((out[0] - (2f64.ln() + 50.0)).abs() < 1e-12);
        assert!((out[1] - (1.0 + (-1f64).exp().ln_1p())).abs() < 1e-15);
        assert!(out[2] > 0.0 && out[2] < 1e-21);
    }

    #[test]
    fn shapes_and_groups_are_checked() {
        let mut out = [0.0; 3];
        assert!(group_evidence(&[0.0f32; 5], &[0, 1], 2, &mut out).is_err());
        assert!(group_evidence(&[0.0f32; 2], &[0, 2], 2, &mut out).is_err());
        assert!(group_evidence(&[0.0f32; 2], &[0, -2], 2, &mut out).is_err());
        assert!(group_probabilities(&[0.0f32; 4], &[0, 1], 2, &mut out).is_err());
    }
}
