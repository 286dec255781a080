//! Real CARMEN logs of `data/` end to end: both backends give identical `hits`/`misses`, and
//! the Intel map scores well on held-out scans.

use fieldmap::evidence::Backend;
use fieldmap::mapping::{StaticConfig, run_static};

use crate::common::{data, gpu};

fn parity_on(rel: &str, resolution: f64) {
    let mut cfg = StaticConfig::new(data(rel));
    cfg.source.resolution = resolution;
    let hidden = indicatif::ProgressBar::hidden();
    let cpu = run_static(&cfg, Backend::Cpu, &hidden).expect("cpu run");
    // Force several tiles on the GPU, so the tiled path is the one compared.
    cfg.source.max_tile_cells = Some(cpu.layers.geometry.len() as u64 / 3);
    let gpu = run_static(&cfg, Backend::Gpu(gpu()), &hidden).expect("gpu run");
    assert!(
        gpu.accumulate.tiles >= 3,
        "{rel}: expected a tiled GPU run, got {} tile(s)",
        gpu.accumulate.tiles
    );
    assert_eq!(cpu.layers.geometry, gpu.layers.geometry, "{rel}: geometry");
    assert!(
        cpu.accumulate.beams_used > 20_000,
        "{rel}: only {} beams",
        cpu.accumulate.beams_used
    );
    for (name, a, b) in [
        ("hits", &cpu.counts.hits, &gpu.counts.hits),
        ("misses", &cpu.counts.misses, &gpu.counts.misses),
    ] {
        let differ = a.iter().zip(b.iter()).filter(|(x, y)| x != y).count();
        assert_eq!(
            differ, 0,
            "{rel}: {differ} cells of {name} differ between CPU and GPU"
        );
    }
    let visits: u64 = cpu
        .counts
        .hits
        .iter()
        .chain(&cpu.counts.misses)
        .map(|&v| v as u64)
        .sum();
    assert!(visits > 200_000, "{rel}: only {visits} cell visits");
}

#[test]
fn intel_lab_counts_identical_on_cpu_and_gpu() {
    parity_on("intel-lab-gfs-corrected/intel-corrected.log.gz", 0.05);
}

#[test]
fn csail_robotlaser_counts_identical_on_cpu_and_gpu() {
    parity_on("mit-csail-course-robotlaser/csail.log", 0.05);
}

/// Every CARMEN log of `data/` (FLASER, ROBOTLASER1; plain, .clf and .gz).
pub(crate) const CARMEN_LOGS: &[&str] = &[
    "aces-gfs-corrected/aces-corrected.log.gz",
    "fhw-museum-gfs-corrected/fhw-corrected.log.gz",
    "fr079-gfs-corrected/freiburg-079-corrected.log.gz",
    "fr101-gfs-corrected/freiburg-101-corrected.log.gz",
    "freiburg-campus-gfs-corrected/freiburg-campus-corrected.log.gz",
    "mit-csail-gfs-corrected/csail-corrected.log.gz",
    "mit-csail-raw-benchmark/mit-csail.clf",
    "mit-infinite-corridor-gfs-corrected/infinite-corridor-corrected.log.gz",
    "orebro-gfs-corrected/orebro-corrected.log.gz",
];

#[test]
fn every_other_carmen_log_counts_identical_on_cpu_and_gpu() {
    // Intel and the ROBOTLASER1 csail log have their own tests above; 0.1 m keeps the outdoor
    // campus log (310 × 300 m) small enough for CI while still exercising every reader path.
    for rel in CARMEN_LOGS {
        let t = std::time::Instant::now();
        parity_on(rel, 0.1);
        eprintln!("{rel}: CPU = GPU in {:.1} s", t.elapsed().as_secs_f64());
    }
}
