//! `kernels/hmm_mrf/<kernel>/<cells>/<backend>`: the M-step kernels of `hmm-mrf`'s MAP-EM —
//! `hmm_mrf_grad` (gradient records), `hmm_mrf_objective` (one line-search evaluation, partial sums
//! read back) and `hmm_mrf_step` — and its E-step `hmm_stats`, CPU references (f64, rayon) vs GPU
//! (WGSL through `fieldmap::gpu::hmm_mrf::GpuMapEm`), on a square grid of random sequences
//! (`fieldmap::bench::random_sequences`). Throughput is in cells; `fieldmap bench --hmm-mrf` prints
//! bytes and flops and one whole MAP-EM iteration as well.

use criterion::{BenchmarkId, Criterion, Throughput};
use fieldmap::evidence::{Backend, BackendChoice};
use fieldmap::gpu::hmm_mrf::GpuMapEm;
use fieldmap::methods::dynamic::hmm_mrf::{CpuMapEm, MapEmOps};
use kernels_ref::types::{HmmMrfParams, HmmParams, HmmStats};

criterion::criterion_group!(benches, hmm_mrf);

fn hmm_mrf(c: &mut Criterion) {
    let gpu = match Backend::resolve(BackendChoice::Gpu) {
        Ok((Backend::Gpu(g), _)) => g,
        Ok(_) => unreachable!("BackendChoice::Gpu resolves to a GPU or fails"),
        Err(e) => panic!("the GPU bench needs an adapter ({e}); see README, Backends"),
    };
    let (side, steps) = if crate::smoke() {
        (40u32, 20u32)
    } else {
        (500, 200)
    };
    let n = side * side;
    let (codes, _) = fieldmap::bench::random_sequences(n, steps, 5);
    let p = HmmParams::new(n, steps, 0.5, 8.0, 0.0, 0.0);
    let logit = |p: f64| (p / (1.0 - p)).ln();
    let prior = HmmMrfParams {
        width: side,
        height: side,
        n_cells: n,
        beta: 1.0,
        lambda: 1e-4,
        mu_u: logit(0.05),
        mu_v: logit(0.05),
        w_diag: 1.0,
        ..HmmMrfParams::default()
    };
    let uv = vec![[logit(0.1); 2]; n as usize];
    let stats = vec![
        HmmStats {
            rho1: 0.5,
            ..HmmStats::default()
        };
        n as usize
    ];
    let mut cpu = CpuMapEm::new(&p, &codes, prior, uv.clone(), &stats);
    let mut gpu_ops = GpuMapEm::new(gpu, &p, &codes, prior, &uv, &stats).expect("gpu hmm-mrf");
    for ops in [&mut cpu as &mut dyn MapEmOps, &mut gpu_ops] {
        ops.e_step().expect("E-step");
        ops.gradient().expect("gradient");
    }
    let mut group = c.benchmark_group("kernels/hmm_mrf");
    crate::configure(&mut group);
    group.throughput(Throughput::Elements(n as u64));
    let wait = |g: &GpuMapEm| g.wait().expect("gpu wait");
    group.bench_function(BenchmarkId::new(format!("hmm_mrf_grad/{n}"), "cpu"), |b| {
        b.iter(|| cpu.gradient().expect("grad"))
    });
    group.bench_function(BenchmarkId::new(format!("hmm_mrf_grad/{n}"), "gpu"), |b| {
        b.iter(|| {
            gpu_ops.gradient().expect("grad");
            wait(&gpu_ops)
        })
    });
    group.bench_function(
        BenchmarkId::new(format!("hmm_mrf_objective/{n}"), "cpu"),
        |b| b.iter(|| std::hint::black_box(cpu.objective(0.5).expect("objective"))),
    );
    group.bench_function(
        BenchmarkId::new(format!("hmm_mrf_objective/{n}"), "gpu"),
        |b| b.iter(|| std::hint::black_box(gpu_ops.objective(0.5).expect("objective"))),
    );
    group.bench_function(BenchmarkId::new(format!("hmm_mrf_step/{n}"), "cpu"), |b| {
        b.iter(|| cpu.step(0.0).expect("step"))
    });
    group.bench_function(BenchmarkId::new(format!("hmm_mrf_step/{n}"), "gpu"), |b| {
        b.iter(|| {
            gpu_ops.step(0.0).expect("step");
            wait(&gpu_ops)
        })
    });
    group.bench_function(
        BenchmarkId::new(format!("hmm_stats/{n}x{steps}"), "cpu"),
        |b| b.iter(|| cpu.e_step().expect("E-step")),
    );
    group.bench_function(
        BenchmarkId::new(format!("hmm_stats/{n}x{steps}"), "gpu"),
        |b| {
            b.iter(|| {
                gpu_ops.e_step().expect("E-step");
                wait(&gpu_ops)
            })
        },
    );
    group.finish();
}
