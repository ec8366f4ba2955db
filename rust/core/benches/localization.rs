//! Scoring and resampling kernels of the particle filter.
//!
//! The scoring case mirrors `benches/bench_localization.py` (see `scene`): a local map of
//! 30,000 cells, particles within 1 m / 0.05 rad of the true pose. Throughput is in cell
//! matches (particles x local cells).

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use std::hint::black_box;
use uplam_core::localization::{
    pack_labels, resample_indices, score_particles, ClassMetric, GlobalRaster, LocalCells, Pcg64,
    ResamplingMethod, ScoringOptions,
};

struct Scene {
    classes: Vec<u8>,
    instances: Vec<i32>,
    nx: usize,
    ny: usize,
    xy: Vec<f64>,
    lc: Vec<u8>,
    lu: Vec<f32>,
    li: Vec<i32>,
}

/// The scene of `benches/bench_localization.py`: 1 m blobs (10 x 10 cells) over 80 m x 80 m,
/// 55 % drivable, 30 % marking, 12 % void, 2 % sign, 1 % light (each sign / light blob an
/// instance); the local map is a square of `cells` cells around (40 m, 40 m) with the map's
/// classes (void -> drivable), 5 % flipped, and local instance ids.
fn scene(cells: usize) -> Scene {
    let mut rng = Pcg64::new(0);
    let (nx, ny) = (800usize, 800usize);
    let blob_class = |r: u64| match r {
        0..=54 => 0u8,
        55..=84 => 1,
        85..=96 => 255,
        97..=98 => 2,
        _ => 3,
    };
    let blobs: Vec<u8> = (0..80 * 80)
        .map(|_| blob_class(rng.next_below(100)))
        .collect();
    let mut classes = vec![0u8; nx * ny];
    let mut instances = vec![0i32; nx * ny];
    for iy in 0..ny {
        for ix in 0..nx {
            let b = (iy / 10) * 80 + ix / 10;
            classes[iy * nx + ix] = blobs[b];
            if blobs[b] == 2 || blobs[b] == 3 {
                instances[iy * nx + ix] = b as i32 + 1;
            }
        }
    }
    let side = (cells as f64).sqrt().ceil() as usize;
    let (mut xy, mut lc, mut lu, mut li) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for i in 0..cells {
        let x = ((i % side) as f64 - (side / 2) as f64 + 0.5) * 0.1;
        let y = ((i / side) as f64 - (side / 2) as f64 + 0.5) * 0.1;
        let flat = ((40.0 + y) / 0.1).floor() as usize * nx + ((40.0 + x) / 0.1).floor() as usize;
        let mut c = if classes[flat] == 255 {
            0
        } else {
            classes[flat]
        };
        let flip = rng.next_below(20) == 0;
        if flip {
            c = (c + 1) % 4;
        }
        xy.push(x);
        xy.push(y);
        lc.push(c);
        lu.push(if flip {
            0.8
        } else {
            0.1 + 0.2 * rng.next_f64() as f32
        });
        li.push(if c >= 2 && instances[flat] > 0 {
            instances[flat] % 97 + 1
        } else {
            0
        });
    }
    Scene {
        classes,
        instances,
        nx,
        ny,
        xy,
        lc,
        lu,
        li,
    }
}

fn particles(p: usize) -> Vec<f64> {
    let mut rng = Pcg64::new(1);
    (0..p)
        .flat_map(|_| {
            [
                40.0 + 2.0 * rng.next_f64() - 1.0,
                40.0 + 2.0 * rng.next_f64() - 1.0,
                0.1 * (rng.next_f64() - 0.5),
            ]
        })
        .collect()
}

fn bench_scoring(c: &mut Criterion) {
    let mut group = c.benchmark_group("scoring");
    group.sample_size(10);
    let s = scene(30_000);
    let mut packed = vec![0u8; s.nx * s.ny];
    pack_labels(&s.classes, &s.instances, 4, &mut packed).unwrap();
    let global =
        GlobalRaster::new(&packed, Some(&s.instances), true, 0, 0, s.nx, s.ny, 0.1).unwrap();
    let local = LocalCells {
        xy: &s.xy,
        classes: &s.lc,
        uncertainty: &s.lu,
        instances: &s.li,
    };
    for (name, unc, inst) in [("miou", false, false), ("full", true, true)] {
        let opts = ScoringOptions {
            num_classes: 4,
            metric: ClassMetric::MeanIoU,
            regularizer: Some(10.0),
            use_uncertainty: unc,
            uncertainty_eps: 1e-3,
            use_instances: inst,
            instance_mean: uplam_core::localization::InstanceMean::Matched,
        };
        for &p in &[100usize, 1000] {
            let parts = particles(p);
            group.throughput(Throughput::Elements((p * 30_000) as u64));
            group.bench_with_input(BenchmarkId::new(name, p), &p, |b, _| {
                b.iter(|| score_particles(&global, &local, black_box(&parts), &opts).unwrap())
            });
        }
    }
    group.finish();
}

fn bench_resampling(c: &mut Criterion) {
    let mut group = c.benchmark_group("resampling");
    for &n in &[100usize, 10_000] {
        let mut rng = Pcg64::new(2);
        let w: Vec<f64> = (0..n).map(|_| rng.next_f64()).collect();
        group.throughput(Throughput::Elements(n as u64));
        for (name, m) in [
            ("systematic", ResamplingMethod::Systematic),
            ("multinomial", ResamplingMethod::Multinomial),
            ("residual", ResamplingMethod::Residual),
        ] {
            group.bench_with_input(BenchmarkId::new(name, n), &n, |b, _| {
                b.iter(|| resample_indices(black_box(&w), n, m, &mut rng).unwrap())
            });
        }
    }
    group.finish();
}

criterion_group!(benches, bench_scoring, bench_resampling);
criterion_main!(benches);
