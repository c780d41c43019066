//! Criterion benches of the GPIS core: fit, blocked mean+variance, grid mean, entropy subsets.
//! Run: `cargo bench -p gpis_core` (set RAYON_NUM_THREADS to the cores you want to use).

use criterion::{criterion_group, criterion_main, Criterion};
use gpis_core::{EntropyContext, Gp, Kernel, PriorMean};
use std::hint::black_box;

/// Deterministic points on a box-like closed surface (0.16 x 0.21 x 0.06 m).
fn surface_points(n: usize) -> Vec<[f64; 3]> {
    let ext = [0.16, 0.21, 0.06];
    let mut s = 0x2545_f491_4f6c_dd1du64;
    let mut rnd = || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    (0..n)
        .map(|_| {
            let face = (rnd() * 6.0) as usize;
            let mut p = [rnd() * ext[0], rnd() * ext[1], rnd() * ext[2]];
            p[face % 3] = if face < 3 { 0.0 } else { ext[face % 3] };
            p
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let x = surface_points(2000);
    let y = vec![0.0; x.len()];
    let k = Kernel::se(0.1, 2.0).unwrap();
    let mut g = c.benchmark_group("gpis");
    g.sample_size(10);
    g.bench_function("fit_n2000", |b| {
        b.iter(|| Gp::fit(k, 0.1, PriorMean::Zero, x.clone(), y.clone()).unwrap())
    });
    let gp = Gp::fit(k, 0.1, PriorMean::Zero, x.clone(), y.clone()).unwrap();
    let q = surface_points(4096);
    g.bench_function("predict_mean_var_4096_n2000", |b| {
        b.iter(|| black_box(gp.predict(&q, true).unwrap()))
    });
    let ax: Vec<f64> = (0..41).map(|i| -0.02 + 0.005 * i as f64).collect();
    let ay: Vec<f64> = (0..51).map(|i| -0.02 + 0.005 * i as f64).collect();
    let az: Vec<f64> = (0..21).map(|i| -0.02 + 0.005 * i as f64).collect();
    g.bench_function("mean_on_grid_41x51x21_n2000", |b| {
        b.iter(|| black_box(gp.mean_on_grid([&ax, &ay, &az]).unwrap()))
    });
    let e = surface_points(1000);
    let ctx = EntropyContext::new(&gp, &e).unwrap();
    let subsets: Vec<Vec<i64>> = (0..64)
        .map(|t| (0..300).map(|i| ((i * 3 + t * 7) % 1000) as i64).collect())
        .collect();
    g.bench_function("entropy_many_64x300_of_1000", |b| {
        b.iter(|| black_box(ctx.entropy_many(&subsets).unwrap()))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
