//! `kernels/grf_update/<input>/<backend>`: the recursive GP update (docs/methods.md E.3) over real
//! local maps of the Intel lab log at 0.05 m with the default `grf` parameters (Wendland, ℓ = 3r,
//! margin 3ℓ), at ρ = 1 and ρ = 5 (the 0.01 m map), CPU reference (f64, rayon) vs GPU (f64 WGSL,
//! one workgroup per local map). Throughput is in observations conditioned on (each one a rank-1
//! update of the local map); `fieldmap bench --grf` prints the element updates and flops.

use std::time::Instant;

use criterion::{BenchmarkId, Criterion, Throughput};
use fieldmap::evidence::{Backend, BackendChoice, Counts};
use fieldmap::gpu::KernelId;
use fieldmap::mapping::{StaticConfig, run_static};
use fieldmap::methods::static_map::grf::{GrfConfig, local_maps};

criterion::criterion_group!(benches, grf_update);

fn grf_update(c: &mut Criterion) {
    let gpu = match Backend::resolve(BackendChoice::Gpu) {
        Ok((Backend::Gpu(g), _)) => g,
        Ok(_) => unreachable!("BackendChoice::Gpu resolves to a GPU or fails"),
        Err(e) => panic!("the GPU bench needs an adapter ({e}); see README, Backends"),
    };
    if let Err(e) = gpu.try_kernel(KernelId::GrfUpdate) {
        panic!("grf_update needs SHADER_F64 on the adapter: {e}");
    }
    let cfg = StaticConfig::new(fieldmap::bench::default_log());
    let counts: Counts = run_static(&cfg, Backend::Cpu, &indicatif::ProgressBar::hidden())
        .expect("the Intel log of data")
        .counts;
    let tiles = if crate::smoke() { 3 } else { 32 };
    let mut group = c.benchmark_group("kernels/grf_update");
    crate::configure(&mut group);
    for refine in [1u32, 5] {
        let grf_cfg = GrfConfig {
            refine,
            ..GrfConfig::default()
        };
        let lm = local_maps(&counts, &cfg.ogm, &grf_cfg, tiles).expect("local maps");
        let n = lm.points.len();
        group.throughput(Throughput::Elements(lm.report.observations));
        let id = format!("intel_0.05m_rho{refine}");
        group.bench_function(BenchmarkId::new(&id, "cpu"), |b| {
            let (mut m, mut v) = (vec![0.0f32; n], vec![0.0f32; n]);
            b.iter(|| {
                kernels_ref::grf_update(&lm.params, &lm.tiles, &lm.points, &lm.obs, &mut m, &mut v);
                std::hint::black_box(&m);
            })
        });
        group.bench_function(BenchmarkId::new(&id, "gpu"), |b| {
            let (mut m, mut v) = (vec![0.0f32; n], vec![0.0f32; n]);
            b.iter_custom(|iters| {
                let t = Instant::now();
                for _ in 0..iters {
                    fieldmap::gpu::grf::grf_update_gpu(
                        gpu, &lm.params, &lm.tiles, &lm.points, &lm.obs, &mut m, &mut v,
                    )
                    .expect("gpu grf_update");
                }
                t.elapsed()
            })
        });
    }
    group.finish();
}
