//! `kernels/hmm_em/<cells>x<steps>/<backend>`: one EM iteration of every cell's HMM over random
//! observation sequences (`fieldmap::bench::random_sequences`: 35 % of cell-steps observed): the
//! production CPU kernel (`fieldmap::cpu::hmm_em`, f64, over observation lists built once outside
//! the timing, as `map dynamic` builds them once per run), its reference (`kernels_ref::hmm_em`)
//! and the GPU (f32 WGSL, one invocation per cell). Throughput is in observations; `fieldmap bench
//! --hmm` prints cell-steps/s, bytes moved and the lists' build as well. The GPU numbers include
//! uploading the codes and reading the cells back (one iteration per call).

use std::time::Instant;

use criterion::{BenchmarkId, Criterion, Throughput};
use fieldmap::evidence::{Backend, BackendChoice};
use fieldmap::gpu::hmm::hmm_em_gpu;
use kernels_ref::types::{HmmCell, HmmParams};

criterion::criterion_group!(benches, hmm_em);

fn hmm_em(c: &mut Criterion) {
    let gpu = match Backend::resolve(BackendChoice::Gpu) {
        Ok((Backend::Gpu(g), _)) => g,
        Ok(_) => unreachable!("BackendChoice::Gpu resolves to a GPU or fails"),
        Err(e) => panic!("the GPU bench needs an adapter ({e}); see README, Backends"),
    };
    let (cells, steps) = if crate::smoke() {
        (1000, 50)
    } else {
        (100_000, 1000)
    };
    let (codes, observations) = fieldmap::bench::random_sequences(cells, steps, 5);
    let p = HmmParams::new(cells, steps, 0.5, 8.0, 0.0, 0.0);
    let init = vec![HmmCell::start(0.1, 0.1); cells as usize];
    let mut group = c.benchmark_group("kernels/hmm_em");
    crate::configure(&mut group);
    group.throughput(Throughput::Elements(observations));
    let id = format!("{cells}x{steps}");
    let obs = fieldmap::cpu::hmm_em::Observations::new(&p, &codes);
    group.bench_function(BenchmarkId::new(&id, "cpu"), |b| {
        let mut cs = init.clone();
        b.iter(|| std::hint::black_box(fieldmap::cpu::hmm_em(&p, &obs, &mut cs)))
    });
    group.bench_function(BenchmarkId::new(&id, "ref"), |b| {
        let mut cs = init.clone();
        b.iter(|| std::hint::black_box(kernels_ref::hmm_em(&p, &codes, &mut cs)))
    });
    group.bench_function(BenchmarkId::new(&id, "gpu"), |b| {
        b.iter_custom(|iters| {
            let t = Instant::now();
            for _ in 0..iters {
                let mut cs = init.clone();
                hmm_em_gpu(gpu, &p, &codes, &mut cs, 1, 1).expect("gpu hmm_em");
                std::hint::black_box(&cs);
            }
            t.elapsed()
        })
    });
    group.finish();
}
