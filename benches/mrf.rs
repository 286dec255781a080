//! `kernels/mrf_sweep/<n>²/<backend>`, `kernels/mrf_cg/<n>²/<backend>` and
//! `kernels/mrf_mg/<n>²/<backend>`: the MRF solvers' iterations over an n × n prediction-like
//! system (observed blobs, the rest λ = 1e-4), CPU (f64, `src/cpu/` kernels) vs GPU (f32).
//! Throughput is in cell updates (cells × iterations). A multigrid-preconditioned CG iteration is a
//! V-cycle (about 4 fine-grid passes) plus a matrix-vector product, and each call includes building
//! the hierarchy and factoring the coarsest level (the GPU: its dense inverse).
//!
//! The GPU numbers come from `solve_gpu` with a fixed pass budget, so they include uploading the
//! system, one convergence check and the read-back of `x` — what one solve call costs beyond its passes.

use std::time::Instant;

use criterion::{BenchmarkId, Criterion, Throughput};
use fieldmap::evidence::{Backend, BackendChoice};
use fieldmap::solver::{SolveOptions, SolverKind, cpu, solve_on};

criterion::criterion_group!(benches, mrf);

fn mrf(c: &mut Criterion) {
    let gpu = match Backend::resolve(BackendChoice::Gpu) {
        Ok((b, _)) => b,
        Err(e) => panic!("the GPU bench needs an adapter ({e}); see README, Backends"),
    };
    let sizes: &[u32] = if crate::smoke() { &[67] } else { &[1024, 4096] };
    for &n in sizes {
        let sys = fieldmap::bench::prediction_system(n, 7);
        let cells = sys.len() as u64;
        // Fewer passes per measurement at 4096² keeps a sample under a few seconds here.
        let passes = if n >= 4096 { 2 } else { 10 };
        for (name, kind) in [
            ("mrf_sweep", SolverKind::Sor),
            ("mrf_cg", SolverKind::Cg),
            ("mrf_mg", SolverKind::Mg),
        ] {
            let mut group = c.benchmark_group(format!("kernels/{name}"));
            crate::configure(&mut group);
            group.throughput(Throughput::Elements(cells * passes as u64));
            // tol 0: never converges, so exactly `passes` passes run.
            let opts = SolveOptions {
                kind,
                omega: 1.0,
                tol: 0.0,
                max_iters: passes,
                check_every: passes,
            };
            let id = format!("{n}x{n}");
            group.bench_function(BenchmarkId::new(&id, "cpu"), |bch| {
                bch.iter(|| {
                    std::hint::black_box(cpu::solve(&sys, None, &opts).expect("cpu solve"))
                });
            });
            group.bench_function(BenchmarkId::new(&id, "gpu"), |bch| {
                bch.iter_custom(|iters| {
                    let t = Instant::now();
                    for _ in 0..iters {
                        std::hint::black_box(
                            solve_on(gpu, &sys, None, &opts, None).expect("gpu solve"),
                        );
                    }
                    t.elapsed()
                })
            });
            group.finish();
        }
    }
}
