//! `fieldmap bench`: beam integration throughput (the `beam_evidence` kernel), CPU vs GPU, measured in
//! one run on one log, with the bytes each beam moves set against this machine's memory bandwidth.
//! The criterion benches in `benches/` measure the same kernel; this command is for users' own logs.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use kernels_ref::beams::BeamFrame;
use kernels_ref::types::Beam;

use crate::evidence::{self, Accumulator, Backend, SensorConfig};
use crate::grid::GridGeometry;
use crate::log::{ReadOptions, open_scans};
use crate::mapping::{StaticConfig, geometry_for};

/// The Intel lab log of `../shared/data` (the bench's default input).
pub fn default_log() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../shared/data/intel-lab-gfs-corrected/intel-corrected.log.gz")
}

/// All beams of a log prepared against its fitted grid (default sensor options), for benchmarking.
pub fn load_beams(path: &Path, resolution: f64) -> crate::Result<(GridGeometry, Vec<Beam>, u64)> {
    let mut cfg = StaticConfig::new(path);
    cfg.resolution = resolution;
    let sensor = SensorConfig::default();
    let read = ReadOptions::default();
    let survey = evidence::survey(&evidence::LogSource {
        path,
        read: &read,
        sensor: &sensor,
    })?;
    let geometry = geometry_for(&cfg, &survey)?;
    let frame = BeamFrame {
        origin_x: geometry.origin_x,
        origin_y: geometry.origin_y,
        resolution,
    };
    let mut beams = Vec::new();
    for scan in open_scans(path, &ReadOptions::default())? {
        evidence::scan_beams(&scan?, &frame, &sensor, &survey.no_return, &mut beams);
    }
    Ok((geometry, beams, survey.scans))
}

/// Median seconds of `repeat` runs of `f`.
fn median(repeat: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    let mut t = Vec::with_capacity(repeat);
    for _ in 0..repeat.max(1) {
        let s = Instant::now();
        f()?;
        t.push(s.elapsed().as_secs_f64());
    }
    t.sort_by(f64::total_cmp);
    Ok(t[t.len() / 2])
}

/// Memory bandwidth of this machine as a plain copy of 256 MiB (read + write bytes per second).
pub fn copy_bandwidth() -> f64 {
    let n = 32 << 20; // u64 words = 256 MiB
    let src = vec![1u64; n];
    let mut dst = vec![0u64; n];
    dst.copy_from_slice(&src); // fault the pages in first
    let best = (0..3)
        .map(|_| {
            let s = Instant::now();
            dst.copy_from_slice(std::hint::black_box(&src));
            std::hint::black_box(&dst);
            s.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min);
    2.0 * (n * 8) as f64 / best
}

/// Run the benchmark and print a table.
pub fn run(path: &Path, resolution: f64, repeat: usize) -> Result<()> {
    let (geometry, beams, scans) =
        load_beams(path, resolution).with_context(|| format!("loading {}", path.display()))?;
    let mut visits = 0u64;
    {
        let mut acc = Accumulator::new(Backend::Cpu, geometry, None)?;
        acc.add(&beams)?;
        let c = acc.finish()?;
        visits += c
            .hits
            .iter()
            .chain(&c.misses)
            .map(|&v| v as u64)
            .sum::<u64>();
    }
    let cpu_s = median(repeat, || {
        let mut acc = Accumulator::new(Backend::Cpu, geometry, None)?;
        acc.add(&beams)?;
        acc.finish()?;
        Ok(())
    })?;
    let bw = copy_bandwidth();
    let per_beam_cells = visits as f64 / beams.len() as f64;
    // Logical traffic: the 52-byte beam record, plus a 4-byte read and write per counter update.
    let bytes_per_beam = std::mem::size_of::<Beam>() as f64 + 8.0 * per_beam_cells;
    println!(
        "{}: {scans} scans, {} beams, {:.1} cells/beam, grid {}×{} at {resolution} m; copy bandwidth {:.1} GB/s",
        path.display(),
        beams.len(),
        per_beam_cells,
        geometry.width,
        geometry.height,
        bw / 1e9
    );
    println!(
        "{:<6} {:>12} {:>14} {:>16} {:>10} {:>10}",
        "backend", "time s", "beams/s", "cell visits/s", "GB/s", "of copy bw"
    );
    let row = |name: &str, s: f64| {
        let gbs = bytes_per_beam * beams.len() as f64 / s;
        println!(
            "{:<6} {:>12.4} {:>14.3e} {:>16.3e} {:>10.2} {:>9.1}%",
            name,
            s,
            beams.len() as f64 / s,
            visits as f64 / s,
            gbs / 1e9,
            100.0 * gbs / bw
        );
    };
    row("cpu", cpu_s);
    match Backend::resolve(crate::evidence::BackendChoice::Gpu) {
        Ok((gpu, _)) => {
            let gpu_s = median(repeat, || {
                let mut acc = Accumulator::new(gpu, geometry, None)?;
                acc.add(&beams)?;
                acc.finish()?;
                Ok(())
            })?;
            row("gpu", gpu_s);
            println!(
                "GPU/CPU throughput ratio: {:.2} (GPU: {})",
                cpu_s / gpu_s,
                gpu.device_name()
            );
        }
        Err(e) => println!("gpu: not measured ({e})"),
    }
    println!(
        "bytes per beam (logical): {bytes_per_beam:.0} = 52 B beam record + 8 B per counter update"
    );
    Ok(())
}
