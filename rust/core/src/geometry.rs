//! Batch geometry kernels: SE(2) point transforms and floor-to-cell indexing.
//!
//! Points are flat row-major buffers `[x0, y0, x1, y1, ...]` so that numpy arrays of shape
//! `(N, 2)` cross the binding layer without copies.

use nalgebra::{Isometry2, Point2};
use rayon::prelude::*;

use crate::error::{CoreError, Result};

/// Below this many points the rayon split overhead outweighs the work.
const PARALLEL_MIN_POINTS: usize = 16_384;

fn check_pairs(name: &'static str, len: usize) -> Result<usize> {
    if !len.is_multiple_of(2) {
        return Err(CoreError::shape(
            name,
            "(N, 2) as a flat buffer of even length",
            format!("flat length {len}"),
        ));
    }
    Ok(len / 2)
}

/// Transform 2D points by `pose` (target <- source), writing into `out`.
///
/// `points` and `out`: flat `(N, 2)` float64 buffers of equal length.
pub fn transform_points_se2(points: &[f64], pose: &Isometry2<f64>, out: &mut [f64]) -> Result<()> {
    let n = check_pairs("points", points.len())?;
    if out.len() != points.len() {
        return Err(CoreError::shape(
            "out",
            format!("({n}, 2)"),
            format!("flat length {}", out.len()),
        ));
    }
    let apply = |(src, dst): (&[f64], &mut [f64])| {
        let p = pose * Point2::new(src[0], src[1]);
        dst[0] = p.x;
        dst[1] = p.y;
    };
    if n >= PARALLEL_MIN_POINTS {
        points
            .par_chunks_exact(2)
            .zip(out.par_chunks_exact_mut(2))
            .for_each(apply);
    } else {
        points
            .chunks_exact(2)
            .zip(out.chunks_exact_mut(2))
            .for_each(apply);
    }
    Ok(())
}

/// 2^63: `i64::MAX as f64` rounds up to it, so ranges against it are half-open.
const I64_LIMIT: f64 = 9.223_372_036_854_776e18;

/// The cell index of one coordinate: `floor(coordinate / resolution)`.
///
/// Returns `None` for non-finite input or a result outside `i64`.
#[inline]
pub fn cell_index(coordinate: f64, resolution: f64) -> Option<i64> {
    let c = (coordinate / resolution).floor();
    if (-I64_LIMIT..I64_LIMIT).contains(&c) {
        Some(c as i64)
    } else {
        None
    }
}

/// `floor(s / resolution)` of every value into `dst`; true if some value is not finite or its
/// index not in `i64` (those entries are then meaningless).
#[inline(always)]
fn floor_chunk_with(src: &[f64], dst: &mut [i64], resolution: f64) -> bool {
    let mut bad = false;
    for (s, d) in src.iter().zip(dst.iter_mut()) {
        let c = (s / resolution).floor();
        bad |= !(-I64_LIMIT..I64_LIMIT).contains(&c);
        *d = c as i64;
    }
    bad
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn floor_chunk_avx2(src: &[f64], dst: &mut [i64], resolution: f64) -> bool {
    floor_chunk_with(src, dst, resolution)
}

/// [`floor_chunk_with`], with AVX2 where the CPU has it: `floor` is then one vector
/// instruction instead of a libm call per value (the x86_64 baseline has no rounding
/// instruction). The same IEEE division and an exact floor, so the same integers either way.
fn floor_chunk(src: &[f64], dst: &mut [i64], resolution: f64) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the running CPU supports AVX2, checked just above.
            return unsafe { floor_chunk_avx2(src, dst, resolution) };
        }
    }
    floor_chunk_with(src, dst, resolution)
}

/// Check that a grid resolution is a finite positive number of meters.
pub fn check_resolution(resolution: f64) -> Result<()> {
    if resolution.is_finite() && resolution > 0.0 {
        Ok(())
    } else {
        Err(CoreError::invalid(
            "resolution",
            format!("must be a finite number > 0 (meters per cell), got {resolution}"),
        ))
    }
}

/// Floor-to-cell indexing of a flat `(N, 2)` buffer of coordinates (meters).
///
/// Writes `floor(coordinate / resolution)` into `out` (flat `(N, 2)` int64). Non-finite
/// coordinates or indices beyond int64 are an error naming the first bad point.
pub fn cell_indices(points: &[f64], resolution: f64, out: &mut [i64]) -> Result<()> {
    check_resolution(resolution)?;
    let n = check_pairs("points", points.len())?;
    if out.len() != points.len() {
        return Err(CoreError::shape(
            "out",
            format!("({n}, 2)"),
            format!("flat length {}", out.len()),
        ));
    }
    // Work in chunks so the per-element loop stays branch-light and vectorizable; a chunk
    // reports the offset of its first bad coordinate, if any.
    const CHUNK: usize = 8192;
    let convert = |(chunk_no, (src, dst)): (usize, (&[f64], &mut [i64]))| -> Option<usize> {
        if floor_chunk(src, dst, resolution) {
            src.iter()
                .position(|s| cell_index(*s, resolution).is_none())
                .map(|off| chunk_no * CHUNK + off)
        } else {
            None
        }
    };
    let first_bad = if n >= PARALLEL_MIN_POINTS {
        points
            .par_chunks(CHUNK)
            .zip(out.par_chunks_mut(CHUNK))
            .enumerate()
            .filter_map(convert)
            .min()
    } else {
        points
            .chunks(CHUNK)
            .zip(out.chunks_mut(CHUNK))
            .enumerate()
            .filter_map(convert)
            .min()
    };
    match first_bad {
        Some(i) => Err(CoreError::OutOfRange {
            name: "points",
            value: points[i],
        }),
        None => Ok(()),
    }
}

/// Camera projection of LiDAR points: `pix = K (R p + t)`, `depth = pix_z`, pixel
/// `(pix_x / depth, pix_y / depth)`; NaN pixels where `depth <= 0`.
///
/// `points`: flat `(N, C)` row-major, `C >= 3` (columns past z ignored), any float type;
/// `rotation` / `translation`: camera <- lidar (row-major 3 x 3, meters); `intrinsics`: K
/// row-major. Sums run left to right without fused multiply-adds (the same bits on every
/// CPU). Writes `uv` (N, 2) and `depth` (N,).
pub fn project_points<T: Copy + Into<f64> + Sync>(
    points: &[T],
    columns: usize,
    rotation: &[f64; 9],
    translation: &[f64; 3],
    intrinsics: &[f64; 9],
    uv: &mut [f64],
    depth: &mut [f64],
) -> Result<()> {
    if columns < 3 || !points.len().is_multiple_of(columns) {
        return Err(CoreError::shape(
            "points",
            "(N, C) with C >= 3",
            format!("flat length {} with {columns} columns", points.len()),
        ));
    }
    let n = points.len() / columns;
    if uv.len() != 2 * n || depth.len() != n {
        return Err(CoreError::shape(
            "uv / depth",
            format!("({n}, 2) and ({n},)"),
            format!("flat lengths {} and {}", uv.len(), depth.len()),
        ));
    }
    let (r, t, k) = (rotation, translation, intrinsics);
    let apply = |((p, px), d): ((&[T], &mut [f64]), &mut f64)| {
        let (x, y, z) = (p[0].into(), p[1].into(), p[2].into());
        let c0 = r[0] * x + r[1] * y + r[2] * z + t[0];
        let c1 = r[3] * x + r[4] * y + r[5] * z + t[1];
        let c2 = r[6] * x + r[7] * y + r[8] * z + t[2];
        let u = k[0] * c0 + k[1] * c1 + k[2] * c2;
        let v = k[3] * c0 + k[4] * c1 + k[5] * c2;
        let w = k[6] * c0 + k[7] * c1 + k[8] * c2;
        *d = w;
        if w <= 0.0 {
            px[0] = f64::NAN;
            px[1] = f64::NAN;
        } else {
            px[0] = u / w;
            px[1] = v / w;
        }
    };
    if n >= PARALLEL_MIN_POINTS {
        points
            .par_chunks_exact(columns)
            .zip(uv.par_chunks_exact_mut(2))
            .zip(depth.par_iter_mut())
            .for_each(apply);
    } else {
        points
            .chunks_exact(columns)
            .zip(uv.chunks_exact_mut(2))
            .zip(depth.iter_mut())
            .for_each(apply);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector2;
    use proptest::prelude::*;

    #[test]
    fn se2_rotates_then_translates() {
        let pose = Isometry2::new(Vector2::new(1.0, 2.0), std::f64::consts::FRAC_PI_2);
        let mut out = [0.0; 2];
        transform_points_se2(&[1.0, 0.0], &pose, &mut out).unwrap();
        assert!((out[0] - 1.0).abs() < 1e-12 && (out[1] - 3.0).abs() < 1e-12);
    }

    #[test]
    fn odd_length_is_a_shape_error() {
        let pose = Isometry2::identity();
        let mut out = [0.0; 3];
        assert!(matches!(
            transform_points_se2(&[1.0, 2.0, 3.0], &pose, &mut out),
            Err(CoreError::Shape { name: "points", .. })
        ));
    }

    #[test]
    fn floor_not_truncation() {
        let mut out = [0_i64; 4];
        cell_indices(&[-0.05, 0.05, 0.1, -0.1], 0.1, &mut out).unwrap();
        assert_eq!(out, [-1, 0, 1, -1]);
    }

    #[test]
    fn bad_resolution_and_nan_are_errors() {
        let mut out = [0_i64; 2];
        assert!(cell_indices(&[0.0, 0.0], 0.0, &mut out).is_err());
        assert!(cell_indices(&[f64::NAN, 0.0], 0.1, &mut out).is_err());
        assert!(cell_indices(&[1e300, 0.0], 0.1, &mut out).is_err());
    }

    proptest! {
        #[test]
        fn inverse_pose_round_trips(x in -1e3..1e3f64, y in -1e3..1e3f64, yaw in -10.0..10.0f64,
                                    px in -1e3..1e3f64, py in -1e3..1e3f64) {
            let pose = Isometry2::new(Vector2::new(x, y), yaw);
            let mut there = [0.0; 2];
            let mut back = [0.0; 2];
            transform_points_se2(&[px, py], &pose, &mut there).unwrap();
            transform_points_se2(&there, &pose.inverse(), &mut back).unwrap();
            prop_assert!((back[0] - px).abs() < 1e-9 && (back[1] - py).abs() < 1e-9);
        }

        #[test]
        fn cell_contains_its_point(c in -1e4..1e4f64, res in 0.01..5.0f64) {
            let i = cell_index(c, res).unwrap() as f64;
            prop_assert!(i * res <= c + 1e-9 * c.abs().max(1.0));
            prop_assert!(c < (i + 1.0) * res + 1e-9 * c.abs().max(1.0));
        }
    }

    #[test]
    fn projection_divides_by_depth_and_marks_points_behind() {
        let r = [0.0, -1.0, 0.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0]; // lidar x forward -> camera z
        let k = [100.0, 0.0, 50.0, 0.0, 100.0, 20.0, 0.0, 0.0, 1.0];
        let pts = [5.0f32, 1.0, 0.5, 9.0, -5.0, 0.0, 0.0, 0.0];
        let (mut uv, mut depth) = ([0.0; 4], [0.0; 2]);
        project_points(&pts, 4, &r, &[0.0, 0.0, 0.0], &k, &mut uv, &mut depth).unwrap();
        assert_eq!(depth, [5.0, -5.0]);
        assert!((uv[0] - (50.0 - 100.0 * 1.0 / 5.0)).abs() < 1e-12);
        assert!((uv[1] - (20.0 - 100.0 * 0.5 / 5.0)).abs() < 1e-12);
        assert!(uv[2].is_nan() && uv[3].is_nan());
        assert!(project_points(&pts, 2, &r, &[0.0; 3], &k, &mut uv, &mut depth).is_err());
        assert!(project_points(&pts[..7], 4, &r, &[0.0; 3], &k, &mut uv, &mut depth).is_err());
    }
}
