//! `kernels/dot/<n>/{ordered,rayon}`: the solvers' dot product `Σ aᵢ bᵢ` over n f64 cells, as the
//! CPU path now sums it (`kernels_ref::ordered::dot`: fixed runs of 4096 summed in order, the same
//! bits on any thread count) against rayon's `par_iter().sum()` (the order follows the threads),
//! in the same run. Throughput in elements; 16 B read and 2 flops per element.

use criterion::{BenchmarkId, Criterion, Throughput};
use kernels_ref::ordered;
use kernels_ref::rng::SplitMix64;
use rayon::prelude::*;

criterion::criterion_group!(benches, dot);

fn dot(c: &mut Criterion) {
    // 1024² and 4096² cells: a CG iteration's two dot products at the mrf bench's sizes.
    let sizes: &[usize] = if crate::smoke() {
        &[10_007]
    } else {
        &[1 << 20, 1 << 24]
    };
    for &n in sizes {
        let mut rng = SplitMix64::new(n as u64);
        let a: Vec<f64> = (0..n).map(|_| rng.range(-1.0, 1.0)).collect();
        let b: Vec<f64> = (0..n).map(|_| rng.range(-1.0, 1.0)).collect();
        let mut group = c.benchmark_group("kernels/dot");
        crate::configure(&mut group);
        group.throughput(Throughput::Elements(n as u64));
        group.bench_function(BenchmarkId::new(n.to_string(), "ordered"), |bch| {
            bch.iter(|| std::hint::black_box(ordered::dot(&a, &b)));
        });
        group.bench_function(BenchmarkId::new(n.to_string(), "rayon"), |bch| {
            bch.iter(|| {
                std::hint::black_box(a.par_iter().zip(&b).map(|(x, y)| x * y).sum::<f64>())
            });
        });
        group.finish();
    }
}
