//! Evidence: the one place beams meet the grid. Two streaming passes over a log:
//! 1. [`survey`]: bounds of poses and hit points, and the sensor's no-return value ([`sensor`]);
//! 2. [`accumulate`]: beams → [`kernels_ref::types::Beam`] records → per-cell `hits` / `misses`
//!    counts on the chosen backend (CPU reference or GPU; identical counts by construction).

pub mod sensor;
pub mod steps;

use std::path::Path;
use std::time::Instant;

use kernels_ref::beams::{BeamFrame, prepare_beam};
use kernels_ref::types::{Beam, EvidenceParams};
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::gpu::evidence::GpuEvidence;
use crate::grid::{GridGeometry, RowBand};
use crate::log::{ReadOptions, ReadStats, open_scans};
use crate::scan::Scan;
pub use sensor::{NoReturn, SensorConfig};

/// Which backend the user asked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum BackendChoice {
    /// The GPU when an adapter exists, else the CPU (and say so).
    Auto,
    /// The GPU or fail with a message naming the fix.
    Gpu,
    /// The CPU reference (`kernels_ref`, rayon).
    Cpu,
}

/// A resolved backend.
#[derive(Clone, Copy)]
pub enum Backend {
    /// CPU reference kernels.
    Cpu,
    /// The process's GPU.
    Gpu(&'static Gpu),
}

impl Backend {
    /// Resolve a choice. `auto` takes the GPU only when it is real hardware: without an adapter,
    /// or with only a software one (lavapipe / llvmpipe, device type `Cpu`, which runs every
    /// kernel slower than the CPU path: see benches/PERFORMANCE.md), it returns the CPU and the
    /// reason as a note. `gpu` takes whatever adapter there is.
    pub fn resolve(choice: BackendChoice) -> Result<(Backend, Option<String>)> {
        match choice {
            BackendChoice::Cpu => Ok((Backend::Cpu, None)),
            BackendChoice::Gpu => Ok((Backend::Gpu(Gpu::shared()?), None)),
            BackendChoice::Auto => match Gpu::shared() {
                Ok(g) if g.info.device_type == wgpu::DeviceType::Cpu => Ok((
                    Backend::Cpu,
                    Some(format!(
                        "--backend auto: the only GPU adapter, {}, is a software renderer, slower \
                         than the CPU path: using the CPU (--backend gpu forces it)",
                        g.describe()
                    )),
                )),
                Ok(g) => Ok((Backend::Gpu(g), None)),
                Err(e) => Ok((
                    Backend::Cpu,
                    Some(format!("--backend auto: falling back to the CPU ({e})")),
                )),
            },
        }
    }
    /// "cpu" or "gpu".
    pub fn name(&self) -> &'static str {
        match self {
            Backend::Cpu => "cpu",
            Backend::Gpu(_) => "gpu",
        }
    }
    /// The adapter (GPU) or the CPU description, for reports.
    pub fn device_name(&self) -> String {
        match self {
            Backend::Cpu => format!(
                "CPU reference (rayon, {} threads)",
                rayon::current_num_threads()
            ),
            Backend::Gpu(g) => g.describe(),
        }
    }
}

/// Per-cell evidence of a static map: how many beams ended in (hits) or passed through (misses) a cell.
#[derive(Debug, Clone, PartialEq)]
pub struct Counts {
    /// Geometry of both layers.
    pub geometry: GridGeometry,
    /// Beams whose inverse sensor model said "occupied" for the cell.
    pub hits: Vec<u32>,
    /// Beams whose inverse sensor model said "free" for the cell.
    pub misses: Vec<u32>,
    /// Evidence per count: 1, or `1/K` when every scan was split into `K` pose sigma points
    /// ([`SensorConfig::pose_uncertainty`]), so that `weight·hits` and `weight·misses` are the
    /// sigma-weighted beam counts of docs/methods.md I.6.
    pub weight: f64,
}

impl Counts {
    /// The sum of two count sets of one grid and weight (e.g. a fit's training and validation
    /// parts: their sum is exactly the counts of all their scans).
    pub fn plus(&self, other: &Counts) -> Result<Counts> {
        if self.geometry != other.geometry || self.weight != other.weight {
            return Err(Error::Param(
                "counts of different grids or weights cannot be added".into(),
            ));
        }
        let add =
            |a: &[u32], b: &[u32]| a.iter().zip(b).map(|(x, y)| x.saturating_add(*y)).collect();
        Ok(Counts {
            geometry: self.geometry,
            hits: add(&self.hits, &other.hits),
            misses: add(&self.misses, &other.misses),
            weight: self.weight,
        })
    }
}

/// Accumulates beams into counts on a backend.
pub enum Accumulator {
    /// CPU counters (plain: `crate::cpu::beam_evidence` counts without atomics).
    Cpu {
        /// Geometry of the whole grid (beams are prepared against it).
        geometry: GridGeometry,
        /// The rows counted.
        window: RowBand,
        /// Hit counters.
        hits: Vec<u32>,
        /// Miss counters.
        misses: Vec<u32>,
    },
    /// GPU counters.
    Gpu(GpuEvidence),
}

impl Accumulator {
    /// Zeroed counters for `geometry`. `max_tile_cells` forces smaller GPU tiles (tests of tiling).
    pub fn new(
        backend: Backend,
        geometry: GridGeometry,
        max_tile_cells: Option<u64>,
    ) -> Result<Self> {
        let all = RowBand {
            row0: 0,
            rows: geometry.height,
        };
        Self::window(backend, geometry, all, max_tile_cells)
    }

    /// Zeroed counters for the rows `window` of `geometry` only: beams prepared against the whole
    /// grid count exactly the cells they would count there (the traversal is the same; cells outside
    /// the window are skipped), so a grid processed window by window gets the whole grid's counts.
    pub fn window(
        backend: Backend,
        geometry: GridGeometry,
        window: RowBand,
        max_tile_cells: Option<u64>,
    ) -> Result<Self> {
        if window.rows == 0 || window.row0 + window.rows > geometry.height {
            return Err(Error::Grid(format!(
                "row window {}..{} outside a grid of {} rows",
                window.row0,
                window.row0 + window.rows,
                geometry.height
            )));
        }
        Ok(match backend {
            Backend::Cpu => {
                let n = geometry.rows(window).len();
                Accumulator::Cpu {
                    geometry,
                    window,
                    hits: vec![0; n],
                    misses: vec![0; n],
                }
            }
            Backend::Gpu(g) => {
                Accumulator::Gpu(GpuEvidence::new(g, geometry, window, max_tile_cells)?)
            }
        })
    }

    /// Count a batch of beams.
    pub fn add(&mut self, beams: &[Beam]) -> Result<()> {
        match self {
            Accumulator::Cpu {
                geometry,
                window,
                hits,
                misses,
            } => {
                let p = EvidenceParams {
                    width: geometry.width,
                    row0: window.row0,
                    rows: window.rows,
                    n_beams: beams.len() as u32,
                };
                crate::cpu::beam_evidence(&p, beams, hits, misses);
                Ok(())
            }
            Accumulator::Gpu(g) => g.add(beams),
        }
    }

    /// Tiles used (1 on the CPU).
    pub fn tiles(&self) -> usize {
        match self {
            Accumulator::Cpu { .. } => 1,
            Accumulator::Gpu(g) => g.tiles(),
        }
    }

    /// The counts (of the window's rows, with the window's geometry).
    pub fn finish(self) -> Result<Counts> {
        match self {
            Accumulator::Cpu {
                geometry,
                window,
                hits,
                misses,
            } => Ok(Counts {
                geometry: geometry.rows(window),
                hits,
                misses,
                weight: 1.0,
            }),
            Accumulator::Gpu(g) => {
                let geometry = g.geometry();
                let (hits, misses) = g.finish()?;
                Ok(Counts {
                    geometry,
                    hits,
                    misses,
                    weight: 1.0,
                })
            }
        }
    }
}

/// Is scan number `index` (0-based, in log order) held out for evaluation?
/// Convention shared by `map static --holdout N` and `eval --heldout LOG --holdout N`.
pub fn is_heldout(index: u64, every: Option<u32>) -> bool {
    every.is_some_and(|n| n > 0 && index.is_multiple_of(n as u64))
}

/// Every this many-th scan of those a map is built from (not held out for `eval`) is held out
/// once more, for the hyperparameter fit ([`FitPart`]).
pub const FIT_EVERY: u64 = 10;

/// The two parts of a map's scans when its hyperparameters are fitted: the `k`-th scan that is
/// not held out for evaluation (0-based, in log order) validates the fit when
/// `k % FIT_EVERY == FIT_EVERY / 2`, and trains it otherwise. The map itself is then made from
/// both parts (their counts add).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FitPart {
    /// The scans the fit's candidate maps are built from.
    Train,
    /// The scans that score them.
    Valid,
}

impl FitPart {
    /// The part of the `k`-th non-held-out scan.
    pub fn of(k: u64) -> FitPart {
        if k % FIT_EVERY == FIT_EVERY / 2 {
            FitPart::Valid
        } else {
            FitPart::Train
        }
    }
}

/// Sigma points per scan under [`SensorConfig::pose_uncertainty`]: `2L` for the pose's `L = 3`.
pub const POSE_SIGMA_POINTS: usize = 6;

/// The `2L = 6` sigma points of a pose `N(m, P)` with α = 1, κ = 0 (λ = 0): `m ± columns of
/// chol(3P)`, each of weight 1/6 (the centre's weight is 0). These are docs/methods.md I.6's
/// non-negative weights: the map is an average over poses, which negative weights would break. A
/// covariance that is not positive definite (e.g. zero) gives the mean six times.
pub fn pose_sigma_points(m: [f64; 3], cov: &[f64; 9]) -> [[f64; 3]; POSE_SIGMA_POINTS] {
    let p = nalgebra::Matrix3::from_row_slice(cov) * 3.0;
    let mut out = [m; POSE_SIGMA_POINTS];
    if let Some(c) = nalgebra::Cholesky::new(p) {
        let l = c.l();
        for j in 0..3 {
            for d in 0..3 {
                out[j][d] = m[d] + l[(d, j)];
                out[j + 3][d] = m[d] - l[(d, j)];
            }
        }
    }
    out
}

/// Turn one scan into beam records against `frame`, appending to `out`. Under
/// [`SensorConfig::pose_uncertainty`] every scan becomes [`POSE_SIGMA_POINTS`] scans at the sigma
/// points of its pose covariance (at its pose, repeated, when it has none), so that each count is
/// worth `1/6` of a beam ([`Counts::weight`]): the "mean log-odds" variant of docs/methods.md I.6,
/// `Δy = Σ_j ω_j (logit p^j − l₀)`, `Δn = Σ_j ω_j 1[touched by X^j]`. Why that variant and not the
/// expected inverse model `logit(Σ_j ω_j p^j)`: it is linear in the per-sigma-point beams, so it
/// runs through the same integer counters, the same traversal kernel and both backends unchanged.
pub fn scan_beams(
    scan: &Scan,
    frame: &BeamFrame,
    sensor: &SensorConfig,
    no_return: &NoReturn,
    out: &mut Vec<Beam>,
) {
    let model = sensor.model_for(scan, no_return, frame.resolution);
    let pose = &scan.sensor_pose;
    let mut one = |sx: f64, sy: f64, dtheta: f64| {
        for (i, &z) in scan.ranges.iter().enumerate() {
            let a = scan.beam_angle(i) + dtheta;
            if let Some(b) = prepare_beam(frame, &model, sx, sy, a, z as f64) {
                out.push(b);
            }
        }
    };
    if !sensor.pose_uncertainty {
        one(pose.x, pose.y, 0.0);
        return;
    }
    let m = [pose.x, pose.y, pose.theta];
    let points = match &scan.pose_cov {
        Some(cov) => pose_sigma_points(m, cov),
        None => [m; POSE_SIGMA_POINTS],
    };
    for x in points {
        one(x[0], x[1], x[2] - pose.theta);
    }
}

/// A log and how to read and interpret it: the input of both passes.
#[derive(Debug, Clone, Copy)]
pub struct LogSource<'a> {
    /// The log file.
    pub path: &'a Path,
    /// Reader options.
    pub read: &'a ReadOptions,
    /// Sensor interpretation.
    pub sensor: &'a SensorConfig,
}

/// What pass 1 learned about a log.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Survey {
    /// Scans read (all, including held-out ones).
    pub scans: u64,
    /// Readings read.
    pub readings: u64,
    /// Scans that carry a pose covariance.
    pub scans_with_pose_cov: u64,
    /// The no-return rule in force.
    pub no_return: NoReturn,
    /// `[min_x, min_y, max_x, max_y]` of sensor positions and hit points (before the margin),
    /// outlier poses left out.
    pub bounds: [f64; 4],
    /// Source lines (records of a `.fmlog`) of the scans whose pose lies far outside all the others'
    /// and was left out of `bounds` ([`sensor::OUTLIER_POSE_MARGIN`]); their beams are still
    /// traversed, on the part of the grid they cross.
    pub outlier_poses: Vec<u64>,
    /// Reader statistics of this pass.
    pub stats: ReadStats,
}

/// Pass 1: read the log once for bounds and the no-return value.
pub fn survey(source: &LogSource<'_>) -> Result<Survey> {
    let LogSource { path, read, sensor } = *source;
    let mut reader = open_scans(path, read)?;
    let mut det = sensor::Detector::new(sensor);
    let mut scans = 0u64;
    let mut readings = 0u64;
    let mut with_cov = 0u64;
    for scan in reader.by_ref() {
        let scan = scan?;
        det.add(&scan);
        scans += 1;
        with_cov += scan.pose_cov.is_some() as u64;
        readings += scan.ranges.len() as u64;
    }
    let stats = reader.stats().clone();
    if scans == 0 {
        return Err(Error::parse(
            path,
            crate::error::Location::File,
            "the log holds no range scans (FLASER, RLASER or ROBOTLASER1)",
        ));
    }
    let (no_return, bounds, outlier_poses) = det.finish(sensor);
    Ok(Survey {
        scans,
        readings,
        scans_with_pose_cov: with_cov,
        no_return,
        bounds,
        outlier_poses,
        stats,
    })
}

/// What pass 2 did.
#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
pub struct AccumulateReport {
    /// Scans integrated (not held out).
    pub scans_used: u64,
    /// Scans held out for evaluation.
    pub scans_held_out: u64,
    /// Beams traversed.
    pub beams_used: u64,
    /// Readings that contributed nothing (no return with max-range-not-free, zero range).
    pub readings_dropped: u64,
    /// Seconds spent reading and preparing beams.
    pub prepare_s: f64,
    /// Seconds spent in the traversal kernel (including uploads and waits).
    pub traverse_s: f64,
    /// Tiles (row bands) used.
    pub tiles: usize,
}

/// Pass 2: stream the log again and count evidence on `acc`. `progress` is advanced per scan.
pub fn accumulate(
    source: &LogSource<'_>,
    no_return: &NoReturn,
    geometry: &GridGeometry,
    holdout_every: Option<u32>,
    acc: &mut Accumulator,
    progress: &indicatif::ProgressBar,
) -> Result<AccumulateReport> {
    accumulate_part(
        source,
        no_return,
        geometry,
        holdout_every,
        None,
        acc,
        progress,
    )
}

/// [`accumulate`] of one [`FitPart`] of the scans only (`None`: both).
pub fn accumulate_part(
    source: &LogSource<'_>,
    no_return: &NoReturn,
    geometry: &GridGeometry,
    holdout_every: Option<u32>,
    part: Option<FitPart>,
    acc: &mut Accumulator,
    progress: &indicatif::ProgressBar,
) -> Result<AccumulateReport> {
    let mut rep = stream_part(
        source,
        no_return,
        geometry,
        holdout_every,
        part,
        progress,
        |b| acc.add(b),
    )?;
    rep.tiles = acc.tiles();
    Ok(rep)
}

/// Pass 2 without counters: read the log, prepare the beams of every scan that is not held out
/// against `geometry`, and hand them to `sink` in batches, in log order. The report's `traverse_s`
/// is the time spent in `sink`; `tiles` is left at 1.
pub fn stream_beams(
    source: &LogSource<'_>,
    no_return: &NoReturn,
    geometry: &GridGeometry,
    holdout_every: Option<u32>,
    progress: &indicatif::ProgressBar,
    sink: impl FnMut(&[Beam]) -> Result<()>,
) -> Result<AccumulateReport> {
    stream_part(
        source,
        no_return,
        geometry,
        holdout_every,
        None,
        progress,
        sink,
    )
}

/// [`stream_beams`] of one [`FitPart`] of the scans (`None`: both); the other part's scans are
/// skipped (and not counted as used or held out).
pub fn stream_part(
    source: &LogSource<'_>,
    no_return: &NoReturn,
    geometry: &GridGeometry,
    holdout_every: Option<u32>,
    part: Option<FitPart>,
    progress: &indicatif::ProgressBar,
    mut sink: impl FnMut(&[Beam]) -> Result<()>,
) -> Result<AccumulateReport> {
    let frame = BeamFrame {
        origin_x: geometry.origin_x,
        origin_y: geometry.origin_y,
        resolution: geometry.resolution,
    };
    let LogSource { path, read, sensor } = *source;
    let mut reader = open_scans(path, read)?;
    let mut rep = AccumulateReport {
        scans_used: 0,
        scans_held_out: 0,
        beams_used: 0,
        readings_dropped: 0,
        prepare_s: 0.0,
        traverse_s: 0.0,
        tiles: 1,
    };
    let mut batch: Vec<Scan> = Vec::with_capacity(SCAN_BATCH);
    let mut beams: Vec<Beam> = Vec::new();
    let mut index = 0u64;
    let mut rank = 0u64;
    let mut t0 = Instant::now();
    loop {
        let next = reader.next().transpose()?;
        let done = next.is_none();
        if let Some(scan) = next {
            if is_heldout(index, holdout_every) {
                rep.scans_held_out += 1;
            } else {
                if part.is_none_or(|p| FitPart::of(rank) == p) {
                    batch.push(scan);
                } else {
                    progress.inc(1);
                }
                rank += 1;
            }
            index += 1;
        }
        if batch.len() == SCAN_BATCH || (done && !batch.is_empty()) {
            // Prepare beams in parallel, keeping log order so batches are reproducible.
            let per_scan: Vec<Vec<Beam>> = batch
                .par_iter()
                .map(|s| {
                    let mut v = Vec::with_capacity(s.ranges.len());
                    scan_beams(s, &frame, sensor, no_return, &mut v);
                    v
                })
                .collect();
            beams.clear();
            for (s, v) in batch.iter().zip(&per_scan) {
                let k = if sensor.pose_uncertainty {
                    POSE_SIGMA_POINTS
                } else {
                    1
                };
                rep.readings_dropped +=
                    (s.ranges.len() * k).saturating_sub(v.len()).div_ceil(k) as u64;
                beams.extend_from_slice(v);
            }
            rep.scans_used += batch.len() as u64;
            rep.beams_used += beams.len() as u64;
            progress.inc(batch.len() as u64);
            batch.clear();
            rep.prepare_s += t0.elapsed().as_secs_f64();
            let t1 = Instant::now();
            sink(&beams)?;
            rep.traverse_s += t1.elapsed().as_secs_f64();
            t0 = Instant::now();
        }
        if done {
            break;
        }
    }
    rep.prepare_s += t0.elapsed().as_secs_f64();
    Ok(rep)
}

/// Scans per batch of pass 2: large enough to amortise a GPU submission, small enough to stream.
const SCAN_BATCH: usize = 2048;
