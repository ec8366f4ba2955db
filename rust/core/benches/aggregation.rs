//! Aggregation throughput: one frame of 130,000 augmented points (points within 40 m of a
//! vehicle, in scan order: 64 rings with ranges 2.5..40 m) integrated into a grid that
//! already holds 40 frames of a drive along a curve (1 m per frame), or into an empty grid;
//! plus merging two halves of a drive and a dense export of the drive's window.

use criterion::{criterion_group, criterion_main, BatchSize, BenchmarkId, Criterion, Throughput};
use nalgebra::{IsometryMatrix3, Rotation3, Translation3, Vector3};
use std::hint::black_box;
use uplam_core::grid::{Aggregator, FrameInput, GridParams, PanopticGrid, Window};

/// A small deterministic generator (SplitMix64), so the bench needs no extra crates.
struct SplitMix(u64);

impl SplitMix {
    fn next_f64(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }
}

struct Scan {
    points: Vec<f32>,
    alpha: Vec<f32>,
    log_odds: Vec<f32>,
}

/// One scan in the order a spinning LiDAR delivers it: 64 rings (ranges 2.5..40 m), each
/// ring by azimuth; alpha random, log-odds those of q = alpha / S.
fn scan(n: usize, k: usize, seed: u64) -> Scan {
    let mut rng = SplitMix(seed);
    let rings = 64;
    let per_ring = n / rings;
    let mut s = Scan {
        points: Vec::with_capacity(3 * n),
        alpha: Vec::with_capacity(k * n),
        log_odds: Vec::with_capacity(k * n),
    };
    for ring in 0..rings {
        for j in 0..per_ring {
            let r = 2.5 + 37.5 * ring as f64 / (rings - 1) as f64 + 0.03 * rng.next_f64();
            let a = (j as f64 + 0.3 * rng.next_f64()) / per_ring as f64 * std::f64::consts::TAU;
            s.points
                .extend_from_slice(&[(r * a.cos()) as f32, (r * a.sin()) as f32, -1.7]);
            let alpha: Vec<f32> = (0..k)
                .map(|_| (1.0 + 8.0 * rng.next_f64()) as f32)
                .collect();
            let total: f32 = alpha.iter().sum();
            s.log_odds
                .extend(alpha.iter().map(|x| (x / total / (1.0 - x / total)).ln()));
            s.alpha.extend(alpha);
        }
    }
    s
}

fn pose(step: usize) -> IsometryMatrix3<f64> {
    // a vehicle on a 150 m radius arc, 1 m per frame
    let th = step as f64 / 150.0;
    IsometryMatrix3::from_parts(
        Translation3::new(150.0 * th.sin(), 150.0 * (1.0 - th.cos()), 0.0),
        Rotation3::from_axis_angle(&Vector3::z_axis(), th),
    )
}

fn input<'a>(s: &'a Scan, step: usize) -> FrameInput<'a> {
    FrameInput {
        points: &s.points,
        pose_world_lidar: pose(step),
        alpha: &s.alpha,
        log_odds: &s.log_odds,
        instances: None,
        timestamp: step as f64 * 0.1,
    }
}

fn bench_aggregation(c: &mut Criterion) {
    let n = 130_048; // 64 rings x 2032 azimuths
    let k = 4;
    let scans: Vec<Scan> = (0..4).map(|i| scan(n, k, i)).collect();
    let params = GridParams::new(0.1, 64, k).unwrap();
    let mut drive = PanopticGrid::new(params);
    for step in 0..40 {
        drive.integrate(&input(&scans[step % 4], step)).unwrap();
    }
    let mut group = c.benchmark_group("aggregation");
    group.sample_size(20);
    group.throughput(Throughput::Elements(n as u64));
    group.bench_function(BenchmarkId::new("integrate_frame", n), |b| {
        b.iter_batched_ref(
            || drive.clone(),
            |g| g.integrate(black_box(&input(&scans[0], 40))).unwrap(),
            BatchSize::LargeInput,
        )
    });
    group.bench_function(BenchmarkId::new("integrate_frame_new_area", n), |b| {
        b.iter_batched_ref(
            || PanopticGrid::new(params),
            |g| g.integrate(black_box(&input(&scans[1], 0))).unwrap(),
            BatchSize::LargeInput,
        )
    });
    group.throughput(Throughput::Elements(drive.num_cells() as u64));
    let mut half = PanopticGrid::new(params);
    for step in 0..20 {
        half.integrate(&input(&scans[step % 4], step)).unwrap();
    }
    group.bench_function("merge_drive", |b| {
        b.iter_batched_ref(
            || half.clone(),
            |g| g.merge_from(black_box(&drive), &[]).unwrap(),
            BatchSize::LargeInput,
        )
    });
    let (x0, y0, x1, y1) = drive.bounds().unwrap();
    let window = Window {
        ix0: x0,
        iy0: y0,
        nx: (x1 - x0 + 1) as usize,
        ny: (y1 - y0 + 1) as usize,
    };
    group.throughput(Throughput::Elements((window.nx * window.ny) as u64));
    group.bench_function("dense_export_evidential", |b| {
        b.iter(|| drive.dense(Aggregator::Evidential, window, true).unwrap())
    });
    group.finish();
}

criterion_group!(benches, bench_aggregation);
criterion_main!(benches);
