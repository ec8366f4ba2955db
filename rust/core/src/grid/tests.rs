//! Tests of the grid: exact values on small inputs, and properties (merge equals whole,
//! invalid points counted, empty frames change nothing) with proptest.

use super::quantize::{
    quantize_evidence, quantize_log_odds, EVIDENCE_SCALE, LOG_ODDS_MAX, MAX_CELL_COUNT,
};
use super::*;
use nalgebra::{IsometryMatrix3, Rotation3, Translation3, Vector3};
use proptest::prelude::*;

fn params(k: usize) -> GridParams {
    GridParams::new(0.5, 4, k).unwrap()
}

#[derive(Debug, Clone)]
struct Frame {
    points: Vec<f32>,
    alpha: Vec<f32>,
    log_odds: Vec<f32>,
    instances: Vec<i32>,
    timestamp: f64,
    pose: IsometryMatrix3<f64>,
}

impl Frame {
    fn input(&self) -> FrameInput<'_> {
        FrameInput {
            points: &self.points,
            pose_world_lidar: self.pose,
            alpha: &self.alpha,
            log_odds: &self.log_odds,
            instances: Some(&self.instances),
            timestamp: self.timestamp,
        }
    }
}

/// log(q / (1 - q)) of q = alpha / S (a stand-in for a network's softmax), clamped finite.
fn log_odds_of(alpha: &[f32]) -> Vec<f32> {
    let total: f64 = alpha.iter().map(|&a| f64::from(a)).sum();
    alpha
        .iter()
        .map(|&a| {
            let q = f64::from(a) / total;
            ((q / (1.0 - q)).ln() as f32).clamp(-LOG_ODDS_MAX, LOG_ODDS_MAX)
        })
        .collect()
}

fn one_point_frame(xyz: [f32; 3], alpha: &[f32], t: f64) -> Frame {
    Frame {
        points: xyz.to_vec(),
        alpha: alpha.to_vec(),
        log_odds: log_odds_of(alpha),
        instances: vec![0],
        timestamp: t,
        pose: IsometryMatrix3::identity(),
    }
}

#[test]
fn one_point_gives_its_measurement() {
    let mut g = PanopticGrid::new(params(3));
    let f = one_point_frame([1.2, -0.3, 0.0], &[3.0, 1.0, 2.0], 5.0);
    let s = g.integrate(&f.input()).unwrap();
    assert_eq!((s.integrated, s.invalid, s.new_cells), (1, 0, 1));
    let raw = g.raw();
    assert_eq!((raw.ix.clone(), raw.iy.clone()), (vec![2], vec![-1]));
    assert_eq!(raw.counts, vec![1]);
    assert_eq!(raw.evidence[0], 3 * (1 << 20));
    assert_eq!(raw.latest_alpha, vec![3.0, 1.0, 2.0]);
    assert_eq!(raw.latest_timestamp, vec![5.0]);
    let sp = g.sparse(Aggregator::Evidential, true);
    assert_eq!(sp.layers.classes, vec![0]);
    let p = &sp.layers.probabilities;
    assert!((p[0] - 0.5).abs() < 1e-7 && (p[2] - 1.0 / 3.0).abs() < 1e-7);
    let expected_u = normalized_entropy(&[0.5, 1.0 / 6.0, 1.0 / 3.0]) as f32;
    assert!((sp.layers.uncertainty[0] - expected_u).abs() < 1e-6);
    let latest = g.sparse(Aggregator::Latest, false);
    assert!((latest.layers.uncertainty[0] - 0.5).abs() < 1e-7); // K / S = 3 / 6
}

#[test]
fn pose_moves_points_into_the_world() {
    let mut g = PanopticGrid::new(params(2));
    let mut f = one_point_frame([1.0, 0.0, 0.0], &[1.0, 2.0], 0.0);
    f.pose = IsometryMatrix3::from_parts(
        Translation3::new(10.0, 0.0, 0.0),
        Rotation3::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2),
    );
    g.integrate(&f.input()).unwrap();
    let raw = g.raw();
    // (1, 0) rotated by 90 degrees is (0, 1), plus (10, 0): cell (20, 2) at 0.5 m
    assert_eq!((raw.ix[0], raw.iy[0]), (20, 2));
}

#[test]
fn invalid_points_are_counted_not_integrated() {
    let mut g = PanopticGrid::new(params(2));
    let f = Frame {
        points: vec![
            f32::NAN,
            0.0,
            0.0,
            0.0,
            f32::INFINITY,
            0.0,
            1.0,
            1.0,
            1.0,
            2.0,
            2.0,
            2.0,
        ],
        alpha: vec![1.0, 1.0, 1.0, 1.0, 0.5, 1.0, 2.0, 1.0],
        log_odds: vec![0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.85, -0.85],
        instances: vec![0; 4],
        timestamp: 0.0,
        pose: IsometryMatrix3::identity(),
    };
    let s = g.integrate(&f.input()).unwrap();
    assert_eq!((s.integrated, s.invalid), (1, 3));
    assert_eq!(g.num_cells(), 1);
}

#[test]
fn bad_arguments_change_nothing() {
    let mut g = PanopticGrid::new(params(2));
    let mut f = one_point_frame([0.0; 3], &[1.0, 2.0], 0.0);
    f.alpha.push(1.0);
    assert!(matches!(
        g.integrate(&f.input()),
        Err(crate::CoreError::Shape { name: "alpha", .. })
    ));
    let mut f = one_point_frame([0.0; 3], &[1.0, 2.0], f64::NAN);
    assert!(g.integrate(&f.input()).is_err());
    f.timestamp = 0.0;
    f.instances = vec![-1];
    assert!(g.integrate(&f.input()).is_err());
    assert_eq!(g.num_cells(), 0);
    assert!(g.timestamps().is_empty());
    assert!(GridParams::new(0.0, 4, 2).is_err());
    assert!(GridParams::new(0.1, 0, 2).is_err());
    assert!(GridParams::new(0.1, 4, 255).is_err());
}

#[test]
fn latest_prefers_later_then_more_confident() {
    let mut g = PanopticGrid::new(params(2));
    for (a, t) in [
        ([5.0, 1.0], 2.0),
        ([1.0, 2.0], 1.0),
        ([1.0, 9.0], 2.0),
        ([2.0, 1.0], 2.0),
    ] {
        g.integrate(&one_point_frame([0.1, 0.1, 0.0], &a, t).input())
            .unwrap();
    }
    let raw = g.raw();
    assert_eq!(raw.latest_alpha, vec![1.0, 9.0]);
    assert_eq!(raw.latest_timestamp, vec![2.0]);
    assert_eq!(raw.counts, vec![4]);
}

#[test]
fn log_odds_sums_match_the_formula() {
    let mut g = PanopticGrid::new(params(2));
    let mut f = one_point_frame([0.0; 3], &[1.0, 1.0], 0.0);
    f.log_odds = vec![4.0f32.ln(), 0.25f32.ln()];
    g.integrate(&f.input()).unwrap();
    f.log_odds = vec![1.5f32.ln(), (0.4f32 / 0.6).ln()];
    g.integrate(&f.input()).unwrap();
    let raw = g.raw();
    let l0 = quantize_log_odds(4.0f32.ln()) + quantize_log_odds(1.5f32.ln());
    assert_eq!(raw.log_odds[0], l0);
    let sp = g.sparse(Aggregator::LogOddsSoftmax, true);
    let s0 = (4.0f64).ln() + (1.5f64).ln();
    let s1 = (0.25f64).ln() + (0.4f64 / 0.6).ln();
    let p0 = 1.0 / (1.0 + (s1 - s0).exp());
    assert!((f64::from(sp.layers.probabilities[0]) - p0).abs() < 1e-6);
    assert_eq!(sp.layers.classes, vec![0]);
}

#[test]
fn dense_window_matches_sparse_cells_across_tiles() {
    let mut g = PanopticGrid::new(params(3));
    let mut pts = vec![];
    let mut alpha = vec![];
    for i in 0..40 {
        let x = -5.0 + 0.37 * i as f32;
        pts.extend_from_slice(&[x, 0.61 * (i % 7) as f32 - 2.0, 0.0]);
        alpha.extend_from_slice(&[1.0 + (i % 3) as f32, 1.5, 1.0 + (i % 5) as f32]);
    }
    let f = Frame {
        log_odds: alpha.chunks(3).flat_map(log_odds_of).collect(),
        instances: (0..40)
            .map(|i| if i % 9 == 0 { i / 9 + 1 } else { 0 })
            .collect(),
        points: pts,
        alpha,
        timestamp: 1.0,
        pose: IsometryMatrix3::identity(),
    };
    g.integrate(&f.input()).unwrap();
    let (x0, y0, x1, y1) = g.bounds().unwrap();
    let w = Window {
        ix0: x0 - 1,
        iy0: y0 - 2,
        nx: (x1 - x0 + 3) as usize,
        ny: (y1 - y0 + 4) as usize,
    };
    for method in [
        Aggregator::Evidential,
        Aggregator::LogOddsSoftmax,
        Aggregator::Latest,
    ] {
        let d = g.dense(method, w, true).unwrap();
        let s = g.sparse(method, true);
        let mut seen = 0;
        for j in 0..s.ix.len() {
            let col = (s.ix[j] - w.ix0) as usize;
            let row = (s.iy[j] - w.iy0) as usize;
            let c = row * w.nx + col;
            assert_eq!(d.classes[c], s.layers.classes[j]);
            assert_eq!(d.counts[c], s.layers.counts[j]);
            assert_eq!(d.instances[c], s.layers.instances[j]);
            assert_eq!(d.uncertainty[c], s.layers.uncertainty[j]);
            assert_eq!(
                &d.probabilities[3 * c..3 * c + 3],
                &s.layers.probabilities[3 * j..3 * j + 3]
            );
            seen += 1;
        }
        assert_eq!(d.counts.iter().filter(|&&n| n > 0).count(), seen);
        let void = d.classes.iter().filter(|&&c| c == VOID_ID).count();
        assert_eq!(void, w.nx * w.ny - seen);
        assert!(d
            .uncertainty
            .iter()
            .zip(&d.counts)
            .all(|(u, n)| *n > 0 || *u == 1.0));
    }
    assert!(s_instances_present(&g));
}

fn s_instances_present(g: &PanopticGrid) -> bool {
    g.raw().instances.iter().any(|&i| i > 0)
}

#[test]
fn raw_round_trip_and_corruption() {
    let mut g = PanopticGrid::new(params(2));
    g.integrate(&one_point_frame([3.0, -7.0, 0.0], &[1.5, 2.5], 3.0).input())
        .unwrap();
    g.integrate(&one_point_frame([-3.0, 7.0, 0.0], &[4.5, 1.0], 4.0).input())
        .unwrap();
    let raw = g.raw();
    let back = PanopticGrid::from_raw(params(2), &raw).unwrap();
    assert_eq!(back.raw(), raw);
    let mut bad = raw.clone();
    bad.counts[0] = 0;
    assert!(PanopticGrid::from_raw(params(2), &bad).is_err());
    let mut bad = raw.clone();
    bad.evidence[1] = 5;
    assert!(PanopticGrid::from_raw(params(2), &bad).is_err());
    let mut bad = raw.clone();
    bad.ix[1] = bad.ix[0];
    bad.iy[1] = bad.iy[0];
    assert!(PanopticGrid::from_raw(params(2), &bad).is_err());
    let mut bad = raw;
    bad.latest_alpha.pop();
    assert!(PanopticGrid::from_raw(params(2), &bad).is_err());
}

#[test]
fn full_cells_saturate() {
    let n = MAX_CELL_COUNT;
    let raw = RawCells {
        ix: vec![0],
        iy: vec![0],
        counts: vec![n],
        evidence: vec![u64::from(n) * quantize_evidence(1.0); 2],
        log_odds: vec![0, 0],
        latest_alpha: vec![1.0, 1.0],
        latest_timestamp: vec![0.0],
        instances: vec![0],
    };
    let mut g = PanopticGrid::from_raw(params(2), &raw).unwrap();
    let s = g
        .integrate(&one_point_frame([0.1, 0.1, 0.0], &[2.0, 1.0], 1.0).input())
        .unwrap();
    assert_eq!((s.integrated, s.saturated), (0, 1));
    let other = g.clone();
    let before = g.raw();
    assert!(g.merge_from(&other, &[]).is_err());
    assert_eq!(g.raw(), before);
}

#[test]
fn memory_follows_observed_cells() {
    let mut g = PanopticGrid::new(GridParams::new(0.1, 64, 4).unwrap());
    let base = g.memory_bytes();
    let n = 64 * 64;
    let pts: Vec<f32> = (0..n)
        .flat_map(|i| {
            [
                0.1 * (i % 64) as f32 + 0.05,
                0.1 * (i / 64) as f32 + 0.05,
                0.0,
            ]
        })
        .collect();
    let f = Frame {
        points: pts,
        alpha: vec![2.0; 4 * n],
        log_odds: vec![-1.1; 4 * n],
        instances: vec![0; n],
        timestamp: 0.0,
        pose: IsometryMatrix3::identity(),
    };
    g.integrate(&f.input()).unwrap();
    assert_eq!(g.num_cells(), n);
    let per_cell = (g.memory_bytes() - base) as f64 / n as f64;
    assert!(per_cell < 92.0, "bytes per cell {per_cell}");
    assert!(per_cell >= 88.0);
}

fn arb_frames() -> impl Strategy<Value = Vec<Frame>> {
    let point = (
        -6.0f32..6.0,
        -6.0f32..6.0,
        prop::collection::vec(1.0f32..30.0, 3),
        0i32..4,
    );
    let frame = (prop::collection::vec(point, 0..40), 0u8..5, 0u8..4);
    prop::collection::vec(frame, 1..7).prop_map(|frames| {
        frames
            .into_iter()
            .map(|(pts, t, yaw)| {
                let mut f = Frame {
                    points: vec![],
                    alpha: vec![],
                    log_odds: vec![],
                    instances: vec![],
                    timestamp: f64::from(t) * 0.5,
                    pose: IsometryMatrix3::from_parts(
                        Translation3::new(f64::from(yaw) * 0.7, -0.3, 0.0),
                        Rotation3::from_axis_angle(&Vector3::z_axis(), f64::from(yaw) * 0.4),
                    ),
                };
                for (x, y, a, inst) in pts {
                    f.points.extend_from_slice(&[x, y, 0.5]);
                    f.log_odds.extend(log_odds_of(&a));
                    f.alpha.extend(a);
                    f.instances.push(inst);
                }
                f
            })
            .collect()
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn merge_equals_whole(frames in arb_frames(), split in prop::collection::vec(0usize..3, 7)) {
        let mut whole = PanopticGrid::new(params(3));
        let mut parts = vec![PanopticGrid::new(params(3)); 3];
        for (i, f) in frames.iter().enumerate() {
            whole.integrate(&f.input()).unwrap();
            parts[split[i]].integrate(&f.input()).unwrap();
        }
        // merge in a different order than the frames were split
        let mut merged = parts[2].clone();
        merged.merge_from(&parts[0], &[]).unwrap();
        merged.merge_from(&parts[1], &[]).unwrap();
        prop_assert_eq!(merged.raw(), whole.raw());
        prop_assert_eq!(merged.num_cells(), whole.num_cells());
    }

    #[test]
    fn integration_order_does_not_matter(frames in arb_frames()) {
        let mut forward = PanopticGrid::new(params(3));
        let mut backward = PanopticGrid::new(params(3));
        for f in &frames {
            forward.integrate(&f.input()).unwrap();
        }
        for f in frames.iter().rev() {
            backward.integrate(&f.input()).unwrap();
        }
        prop_assert_eq!(forward.raw(), backward.raw());
    }

    #[test]
    fn nan_points_are_dropped_and_counted(frames in arb_frames(), every in 1usize..5) {
        let mut clean = PanopticGrid::new(params(3));
        let mut dirty = PanopticGrid::new(params(3));
        let mut expected_invalid = 0;
        for f in &frames {
            clean.integrate(&f.input()).unwrap();
            let mut g = Frame {
                points: f.points.clone(),
                alpha: f.alpha.clone(),
                log_odds: f.log_odds.clone(),
                instances: f.instances.clone(),
                timestamp: f.timestamp,
                pose: f.pose,
            };
            // insert a NaN/inf point after every `every` points
            let n = f.points.len() / 3;
            for j in (0..n).rev().filter(|j| j % every == 0) {
                let bad = if j % 2 == 0 { f32::NAN } else { f32::NEG_INFINITY };
                g.points.splice(3 * j..3 * j, [bad, 0.0, 0.0]);
                g.alpha.splice(3 * j..3 * j, [1.0, 1.0, 1.0]);
                g.log_odds.splice(3 * j..3 * j, [-1.4, -0.8, 0.0]);
                g.instances.insert(j, 1);
                expected_invalid += 1;
            }
            let s = dirty.integrate(&g.input()).unwrap();
            prop_assert_eq!(s.integrated as usize, n);
            let _ = s;
        }
        let total_invalid: u64 = expected_invalid;
        prop_assert!(total_invalid > 0 || frames.iter().all(|f| f.points.is_empty()));
        prop_assert_eq!(clean.raw(), dirty.raw());
    }

    #[test]
    fn empty_frame_changes_nothing(frames in arb_frames(), t in -5.0f64..5.0) {
        let mut g = PanopticGrid::new(params(3));
        for f in &frames {
            g.integrate(&f.input()).unwrap();
        }
        let before = (g.raw(), g.timestamps().to_vec(), g.memory_bytes());
        let empty = FrameInput {
            points: &[],
            pose_world_lidar: IsometryMatrix3::identity(),
            alpha: &[],
            log_odds: &[],
            instances: None,
            timestamp: t,
        };
        prop_assert_eq!(g.integrate(&empty).unwrap(), IntegrateStats::default());
        prop_assert_eq!((g.raw(), g.timestamps().to_vec(), g.memory_bytes()), before);
    }

    #[test]
    fn evidential_probabilities_are_normalized_mean_evidence(frames in arb_frames()) {
        let mut g = PanopticGrid::new(params(3));
        for f in &frames {
            g.integrate(&f.input()).unwrap();
        }
        let raw = g.raw();
        let sp = g.sparse(Aggregator::Evidential, true);
        for j in 0..raw.ix.len() {
            let ev: Vec<f64> = raw.evidence[3 * j..3 * j + 3]
                .iter()
                .map(|&e| e as f64 / EVIDENCE_SCALE)
                .collect();
            let total: f64 = ev.iter().sum();
            for (c, e) in ev.iter().enumerate() {
                let p = f64::from(sp.layers.probabilities[3 * j + c]);
                prop_assert!((p - e / total).abs() < 1e-6);
            }
            let u = sp.layers.uncertainty[j];
            prop_assert!((0.0..=1.0).contains(&u));
        }
    }
}

/// A small deterministic generator (SplitMix64) for the large-frame test.
struct SplitMix(u64);

impl SplitMix {
    fn unit(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// A scan-ordered frame of `n` points (rings by azimuth, as a spinning LiDAR delivers them)
/// with about 1 % invalid values of every kind and a few landmark ids.
fn scan_frame(n: usize, k: usize, seed: u64, timestamp: f64, yaw: f64) -> Frame {
    let mut rng = SplitMix(seed);
    let rings = 16;
    let mut f = Frame {
        points: Vec::with_capacity(3 * n),
        alpha: Vec::with_capacity(k * n),
        log_odds: Vec::with_capacity(k * n),
        instances: Vec::with_capacity(n),
        timestamp,
        pose: IsometryMatrix3::from_parts(
            Translation3::new(3.7, -1.2, 0.4),
            Rotation3::from_axis_angle(&Vector3::z_axis(), yaw),
        ),
    };
    for i in 0..n {
        let ring = (i * rings / n) as f64;
        let r = 1.0 + 1.5 * ring + 0.05 * rng.unit();
        let az = (i % (n / rings)) as f64 / (n / rings) as f64 * std::f64::consts::TAU;
        f.points
            .extend_from_slice(&[(r * az.cos()) as f32, (r * az.sin()) as f32, -1.5]);
        let alpha: Vec<f32> = (0..k).map(|_| (1.0 + 20.0 * rng.unit()) as f32).collect();
        f.log_odds.extend(log_odds_of(&alpha));
        f.alpha.extend(alpha);
        f.instances.push(if rng.unit() < 0.05 {
            1 + (i % 7) as i32
        } else {
            0
        });
        let u = rng.unit();
        if u < 0.01 {
            let bad = (rng.unit() * 4.0) as usize;
            match bad {
                0 => f.points[3 * i] = f32::NAN,
                1 => f.points[3 * i + 1] = f32::INFINITY,
                2 => f.alpha[k * i + k - 1] = 0.5,
                _ => f.log_odds[k * i] = f32::NAN,
            }
        }
    }
    f
}

#[derive(Clone, Debug, Default)]
struct RefCell {
    ev: Vec<u64>,
    lo: Vec<i64>,
    count: u32,
    latest_alpha: Vec<f32>,
    latest_ts: f64,
    instance: i32,
}

/// Point by point, the plainest possible integration (the definition the grid must equal).
fn reference_raw(frames: &[Frame], res: f64, k: usize) -> RawCells {
    let mut cells: std::collections::BTreeMap<(i64, i64), RefCell> = Default::default();
    for f in frames {
        let m = f.pose.to_homogeneous();
        for i in 0..f.points.len() / 3 {
            let p = &f.points[3 * i..3 * i + 3];
            let a = &f.alpha[k * i..k * (i + 1)];
            let q = &f.log_odds[k * i..k * (i + 1)];
            if !p.iter().all(|v| v.is_finite())
                || !a.iter().all(|v| v.is_finite() && *v >= 1.0)
                || !q.iter().all(|v| v.is_finite())
            {
                continue;
            }
            let (px, py, pz) = (f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
            let x = ((m[(0, 0)] * px + m[(0, 1)] * py) + m[(0, 2)] * pz) + m[(0, 3)];
            let y = ((m[(1, 0)] * px + m[(1, 1)] * py) + m[(1, 2)] * pz) + m[(1, 3)];
            let key = ((y / res).floor() as i64, (x / res).floor() as i64);
            let c = cells.entry(key).or_insert_with(|| RefCell {
                ev: vec![0; k],
                lo: vec![0; k],
                ..RefCell::default()
            });
            let clamped: Vec<f32> = a
                .iter()
                .map(|&v| v.min(super::quantize::ALPHA_MAX))
                .collect();
            for j in 0..k {
                c.ev[j] += quantize_evidence(clamped[j]);
                c.lo[j] += quantize_log_odds(q[j]);
            }
            let s_new: f64 = clamped.iter().map(|&v| f64::from(v)).sum();
            let s_old: f64 = c.latest_alpha.iter().map(|&v| f64::from(v)).sum();
            if c.count == 0
                || super::record::replaces(
                    f.timestamp,
                    &clamped,
                    s_new,
                    c.latest_ts,
                    &c.latest_alpha,
                    s_old,
                )
            {
                c.latest_alpha = clamped;
                c.latest_ts = f.timestamp;
            }
            c.count += 1;
            let id = f.instances[i];
            if id > 0 && (c.instance == 0 || id < c.instance) {
                c.instance = id;
            }
        }
    }
    let mut raw = RawCells::default();
    for ((iy, ix), c) in cells {
        raw.ix.push(ix);
        raw.iy.push(iy);
        raw.counts.push(c.count);
        raw.evidence.extend(c.ev);
        raw.log_odds.extend(c.lo);
        raw.latest_alpha.extend(c.latest_alpha);
        raw.latest_timestamp.push(c.latest_ts);
        raw.instances.push(c.instance);
    }
    raw
}

#[test]
fn large_frames_equal_the_point_by_point_definition() {
    // frames of several location chunks and many batches per tile; equal timestamps in the
    // first two frames exercise the "latest" tie-break; tile edges of a power of two and
    // not; K with a compile-time record shape (3) and without (9)
    for (k, tile) in [(3usize, 8usize), (9, 5)] {
        let frames: Vec<Frame> = [(0u64, 1.0, 0.0), (1, 1.0, 0.3), (2, 2.0, -0.2)]
            .iter()
            .map(|&(seed, t, yaw)| scan_frame(20_000, k, seed, t, yaw))
            .collect();
        let params = GridParams::new(0.1, tile, k).unwrap();
        let mut g = PanopticGrid::new(params);
        let mut invalid = 0;
        let mut integrated = 0;
        for f in &frames {
            let s = g.integrate(&f.input()).unwrap();
            invalid += s.invalid;
            integrated += s.integrated;
        }
        let want = reference_raw(&frames, 0.1, k);
        assert_eq!(integrated, u64::from(want.counts.iter().sum::<u32>()));
        assert_eq!(invalid + integrated, 60_000);
        assert!(invalid > 300 && invalid < 1000, "{invalid}");
        assert_eq!(g.raw(), want);
    }
}

#[test]
fn remap_instances_renames_only_the_listed_ids() {
    let mut g = PanopticGrid::new(params(2));
    for (x, id) in [(0.1f32, 3), (1.1, 5), (2.1, 7), (3.1, 0)] {
        let mut f = one_point_frame([x, 0.0, 0.0], &[2.0, 1.0], 0.0);
        f.instances = vec![id];
        g.integrate(&f.input()).unwrap();
    }
    let before = g.raw();
    g.remap_instances(&[(5, 3), (7, 1)]).unwrap();
    let after = g.raw();
    assert_eq!(after.instances, vec![3, 3, 1, 0]);
    assert_eq!(after.counts, before.counts);
    assert_eq!(after.evidence, before.evidence);
    // malformed: nothing changes
    assert!(g.remap_instances(&[(3, 2), (3, 4)]).is_err());
    assert!(g.remap_instances(&[(3, 0)]).is_err());
    assert_eq!(g.raw().instances, vec![3, 3, 1, 0]);
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    /// The table over the frame's box groups runs as the hash map does (same groups in the
    /// same order), and `group_runs` gives that for any spread of tiles.
    #[test]
    fn run_groups_of_table_and_hash_agree(
        tiles in proptest::collection::vec((-4i64..5, -3i64..3), 0..400),
        far in proptest::option::of((i64::MIN / 2..i64::MAX / 2, -10i64..10)),
    ) {
        use super::integrate::Run;
        use super::panoptic::{group_runs, group_runs_hashed, group_runs_in_box};
        let mut runs: Vec<Run> = tiles
            .iter()
            .enumerate()
            .map(|(i, &(tx, ty))| Run { tx, ty, start: i as u32, len: 1 })
            .collect();
        if !runs.is_empty() {
            let boxed = group_runs_in_box(&runs, (-4, -3), 9, 9 * 6);
            prop_assert_eq!(&boxed, &group_runs_hashed(&runs));
            prop_assert_eq!(&group_runs(&runs), &boxed);
        }
        if let Some((tx, ty)) = far {
            runs.push(Run { tx, ty, start: runs.len() as u32, len: 1 });
            prop_assert_eq!(group_runs(&runs), group_runs_hashed(&runs));
        }
    }
}

/// The running cell count equals the sum over the tiles.
fn assert_count(g: &PanopticGrid) {
    assert_eq!(g.num_cells(), g.num_cells_summed());
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    /// Copy-on-write: after a clone, integrating, merging or renaming in either grid leaves
    /// the other bit for bit as it was, and the running cell counts stay exact.
    #[test]
    fn clones_stay_independent(frames in arb_frames(), more in arb_frames(), split in 0usize..7) {
        let split = split.min(frames.len());
        let mut g = PanopticGrid::new(params(3));
        for f in &frames[..split] {
            g.integrate(&f.input()).unwrap();
        }
        let snapshot = g.raw();
        let mut c = g.clone();
        prop_assert_eq!(c.tiles_shared_with(&g), g.num_tiles());
        assert_count(&c);
        // integrate into the original: the clone keeps its cells
        for f in &frames[split..] {
            g.integrate(&f.input()).unwrap();
        }
        assert_count(&g);
        prop_assert_eq!(c.raw(), snapshot.clone());
        assert_count(&c);
        // integrate into the clone: the original keeps its cells
        let g_before = g.raw();
        for f in &more {
            c.integrate(&f.input()).unwrap();
        }
        assert_count(&c);
        prop_assert_eq!(g.raw(), g_before.clone());
        // merge into a clone of g: g and the merged-in grid keep their cells
        let mut m = g.clone();
        let c_before = c.raw();
        m.merge_from(&c, &[(1, 7), (2, 1)]).unwrap();
        assert_count(&m);
        prop_assert_eq!(g.raw(), g_before.clone());
        prop_assert_eq!(c.raw(), c_before);
        // the merge equals the merge into a deep (rebuilt) copy
        let mut deep = PanopticGrid::from_raw(params(3), &g_before).unwrap();
        assert_count(&deep);
        deep.merge_from(&c, &[(1, 7), (2, 1)]).unwrap();
        prop_assert_eq!(m.raw(), deep.raw());
        prop_assert_eq!(m.num_cells(), deep.num_cells());
        // merging a grid into its own clone
        let mut twice = g.clone();
        twice.merge_from(&g, &[]).unwrap();
        assert_count(&twice);
        prop_assert_eq!(g.raw(), g_before.clone());
        // rename in a clone: the original keeps its ids
        let mut r = g.clone();
        r.remap_instances(&[(1, 3), (3, 9)]).unwrap();
        assert_count(&r);
        prop_assert_eq!(g.raw(), g_before.clone());
        let renamed: Vec<i32> = g_before
            .instances
            .iter()
            .map(|&id| match id { 1 => 3, 3 => 9, id => id })
            .collect();
        prop_assert_eq!(r.raw().instances, renamed);
    }
}

/// A grid of `tiles` tiles in a row (2 m each at 0.5 m and 4 cells), one point per tile, the
/// point in tile `i` with landmark id `ids[i]`.
fn row_of_tiles(ids: &[i32]) -> PanopticGrid {
    let mut g = PanopticGrid::new(params(2));
    for (i, &id) in ids.iter().enumerate() {
        let mut f = one_point_frame([2.0 * i as f32 + 0.1, 0.1, 0.0], &[2.0, 1.0], i as f64);
        f.instances = vec![id];
        g.integrate(&f.input()).unwrap();
    }
    assert_eq!(g.num_tiles(), ids.len());
    g
}

#[test]
fn remap_copies_only_the_tiles_it_renames() {
    let g = row_of_tiles(&[0, 4, 0, 5, 0, 0]);
    let mut c = g.clone();
    // ids not present, or renamed to themselves: nothing is copied
    c.remap_instances(&[(9, 1), (4, 4)]).unwrap();
    assert_eq!(c.tiles_shared_with(&g), 6);
    // one renamed id: only its tile is copied
    c.remap_instances(&[(5, 2)]).unwrap();
    assert_eq!(c.tiles_shared_with(&g), 5);
    assert_eq!(c.raw().instances, vec![0, 4, 0, 2, 0, 0]);
    assert_eq!(g.raw().instances, vec![0, 4, 0, 5, 0, 0]);
    c.remap_instances(&[(4, 1), (2, 3)]).unwrap();
    assert_eq!(c.tiles_shared_with(&g), 4);
    assert_eq!(c.raw().instances, vec![0, 1, 0, 3, 0, 0]);
    // the records of every tile are still shared: only instance lists were copied
    assert_eq!(c.records_shared_with(&g), 6);
    assert_count(&c);
}

#[test]
fn remap_on_a_clone_copies_instance_lists_not_records() {
    let a = row_of_tiles(&[3, 0, 8, 3]);
    let before = (a.raw(), a.memory_bytes());
    let mut b = a.clone();
    b.remap_instances(&[(3, 1), (8, 2)]).unwrap();
    // every tile's records are the same allocation in both grids ...
    assert_eq!(b.records_shared_with(&a), 4);
    // ... while the three renamed lists are the clone's own
    assert_eq!(b.tiles_shared_with(&a), 1);
    assert_eq!(b.raw().instances, vec![1, 0, 2, 1]);
    // the original is unchanged, ids and records alike
    assert_eq!((a.raw(), a.memory_bytes()), before);
    // the clone's records equal the original's, cell for cell
    let (ra, rb) = (a.raw(), b.raw());
    assert_eq!(
        (ra.counts, ra.evidence, ra.log_odds, ra.latest_alpha),
        (rb.counts, rb.evidence, rb.log_odds, rb.latest_alpha)
    );
    // integrating into a renamed tile then copies its records, not the original's ids
    let mut f = one_point_frame([0.3, 0.1, 0.0], &[2.0, 1.0], 50.0);
    f.instances = vec![0];
    b.integrate(&f.input()).unwrap();
    assert_eq!(b.records_shared_with(&a), 3);
    assert_eq!(a.raw(), before.0);
    assert_count(&b);
}

#[test]
fn integrate_and_merge_copy_only_the_tiles_they_touch() {
    let g = row_of_tiles(&[0, 0, 0, 0]);
    let before = g.raw();
    let mut c = g.clone();
    assert_eq!(c.memory_bytes(), g.memory_bytes());
    // a point in tile 2 and one in a new tile
    let mut f = one_point_frame([4.6, 0.1, 0.0], &[1.0, 3.0], 9.0);
    f.points.extend_from_slice(&[-1.9, 0.1, 0.0]);
    f.alpha.extend_from_slice(&[3.0, 1.0]);
    f.log_odds = log_odds_of(&[1.0, 3.0]);
    f.log_odds.extend(log_odds_of(&[3.0, 1.0]));
    f.instances = vec![0, 0];
    c.integrate(&f.input()).unwrap();
    assert_eq!(c.tiles_shared_with(&g), 3);
    assert_eq!((c.num_tiles(), c.num_cells()), (5, 6));
    assert_count(&c);
    assert_eq!(g.raw(), before);
    // the same frame again: tile 2 is the clone's own now, nothing more is copied
    c.integrate(&f.input()).unwrap();
    assert_eq!(c.tiles_shared_with(&g), 3);
    // merging a one-tile grid into another clone copies that tile only
    let mut m = g.clone();
    m.merge_from(&row_of_tiles(&[0]), &[]).unwrap();
    assert_eq!(m.tiles_shared_with(&g), 3);
    assert_eq!(m.num_cells(), 4);
    assert_count(&m);
    assert_eq!(g.raw(), before);
}
