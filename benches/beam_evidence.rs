//! `kernels/beam_evidence/<input>/<backend>`: beam integration (exact traversal + counting), CPU
//! reference vs GPU, in beams/s (criterion's throughput) on the Intel lab log and a large simulated log.
//! Each iteration builds zeroed counters, integrates every beam and reads the counts back, which is
//! what a map run does.

use std::time::{Duration, Instant};

use criterion::{BenchmarkId, Criterion, Throughput};
use fieldmap::evidence::{Accumulator, Backend, BackendChoice, SensorConfig};
use fieldmap::grid::GridGeometry;
use kernels_ref::beams::BeamFrame;
use kernels_ref::types::Beam;

fn inputs() -> Vec<(&'static str, GridGeometry, Vec<Beam>)> {
    let mut out = Vec::new();
    let intel = fieldmap::bench::default_log();
    let (g, mut beams, _) =
        fieldmap::bench::load_beams(&intel, 0.05).expect("the Intel log of data");
    if crate::smoke() {
        beams.truncate(5000);
    }
    out.push(("intel_0.05m", g, beams));
    // A large simulated log: the static scene driven around many times with a 181-beam lidar.
    let cfg = fieldmap::sim::SimConfig {
        beams: 181,
        laps: if crate::smoke() { 1 } else { 40 },
        ..fieldmap::sim::SimConfig::default()
    };
    let (scene, scans) = fieldmap::sim::simulate_static(&cfg).expect("simulate");
    let g = scene.geometry;
    let frame = BeamFrame {
        origin_x: g.origin_x,
        origin_y: g.origin_y,
        resolution: g.resolution,
    };
    let sensor = SensorConfig {
        max_range_is_free: true,
        ..SensorConfig::default()
    };
    let nr = fieldmap::evidence::NoReturn {
        threshold: None,
        source: String::new(),
    };
    let mut beams = Vec::new();
    for s in &scans {
        fieldmap::evidence::scan_beams(s, &frame, &sensor, &nr, &mut beams);
    }
    out.push(("sim_181beams", g, beams));
    out
}

fn run_once(backend: Backend, g: GridGeometry, beams: &[Beam]) {
    let mut acc = Accumulator::new(backend, g, None).expect("counters");
    acc.add(beams).expect("integrate");
    std::hint::black_box(acc.finish().expect("read back"));
}

criterion::criterion_group!(benches, beam_evidence);

fn beam_evidence(c: &mut Criterion) {
    let gpu = match Backend::resolve(BackendChoice::Gpu) {
        Ok((b, _)) => Some(b),
        Err(e) => panic!("the GPU bench needs an adapter ({e}); see README, Backends"),
    };
    let mut group = c.benchmark_group("kernels/beam_evidence");
    if crate::smoke() {
        group
            .sample_size(10)
            .warm_up_time(Duration::from_millis(10))
            .measurement_time(Duration::from_millis(50));
    } else {
        group
            .sample_size(10)
            .measurement_time(Duration::from_secs(8));
    }
    for (name, g, beams) in inputs() {
        // Cell visits per beam turn criterion's beams/s into cell-visits/s (PERFORMANCE.md).
        let mut acc = Accumulator::new(Backend::Cpu, g, None).expect("counters");
        acc.add(&beams).expect("integrate");
        let c = acc.finish().expect("counts");
        let visits: u64 = c.hits.iter().chain(&c.misses).map(|&v| v as u64).sum();
        eprintln!(
            "{name}: {} beams, {:.1} cell visits per beam, grid {}x{}",
            beams.len(),
            visits as f64 / beams.len() as f64,
            g.width,
            g.height
        );
        group.throughput(Throughput::Elements(beams.len() as u64));
        group.bench_function(BenchmarkId::new(name, "cpu"), |b| {
            b.iter(|| run_once(Backend::Cpu, g, &beams))
        });
        if let Some(gpu) = gpu {
            group.bench_function(BenchmarkId::new(name, "gpu"), |b| {
                b.iter_custom(|iters| {
                    let t = Instant::now();
                    for _ in 0..iters {
                        run_once(gpu, g, &beams);
                    }
                    t.elapsed()
                })
            });
        }
    }
    group.finish();
}
