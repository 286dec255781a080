//! Per-step evidence of the dynamic maps: the log cut into time steps, and for every cell and step
//! its hit and miss counts — from the same survey, beam traversal and backends as the static maps'
//! [`Counts`](super::Counts), one accumulation per step.
//!
//! Memory: one `u16` per cell-step, a saturating `u8` pair (hits in the low byte, misses in the
//! high one): 2 B per cell-step, time-major. Why a saturating `u8`: the dynamic emission
//! (`methods::dynamic::emission`) is overdispersed — a step's evidence grows with the logarithm of
//! its beam count, not linearly — so 255 beams of one kind in one step already say all a step can
//! say; a cell swept by more (a wall beside a parked robot) loses nothing that matters. The method
//! turns the pairs into 1-byte log-likelihood codes (`kernels_ref::types::hmm_code`) for EM.

use kernels_ref::beams::BeamFrame;
use kernels_ref::types::Beam;

use crate::error::{Error, Result};
use crate::evidence::{self, Accumulator, Backend, SensorConfig, Survey};
use crate::grid::{GridGeometry, RowBand};
use crate::log::{ReadOptions, open_scans};

/// The length of a time step.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub enum Step {
    /// Seconds of log time (from the first scan's timestamp).
    Seconds(f64),
    /// Scans (in log order).
    Scans(u64),
}

impl std::str::FromStr for Step {
    type Err = String;
    /// `38.4s` (seconds) or `384scans` / `384` (scans).
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let s = s.trim();
        let bad = || format!("--step takes seconds like `30s` or scans like `400scans`, got `{s}`");
        if let Some(v) = s.strip_suffix("scans").or_else(|| s.strip_suffix("scan")) {
            let n: u64 = v.trim().parse().map_err(|_| bad())?;
            return (n > 0).then_some(Step::Scans(n)).ok_or_else(bad);
        }
        if let Some(v) = s.strip_suffix('s') {
            let x: f64 = v.trim().parse().map_err(|_| bad())?;
            return (x.is_finite() && x > 0.0)
                .then_some(Step::Seconds(x))
                .ok_or_else(bad);
        }
        let n: u64 = s.parse().map_err(|_| bad())?;
        (n > 0).then_some(Step::Scans(n)).ok_or_else(bad)
    }
}

impl Step {
    /// The step of scan number `index` (0-based) with `timestamp`; `t0` is the first scan's
    /// timestamp, set by the first call. `None` for a timestamp before `t0` or not finite.
    pub fn index_of(&self, index: u64, timestamp: f64, t0: &mut Option<f64>) -> Option<u64> {
        match *self {
            Step::Scans(n) => Some(index / n),
            Step::Seconds(dt) => {
                let t0 = *t0.get_or_insert(timestamp);
                let s = ((timestamp - t0) / dt).floor();
                (s.is_finite() && s >= 0.0).then_some(s as u64)
            }
        }
    }
}

/// Hit and miss counts of every cell at every step.
#[derive(Debug, Clone)]
pub struct StepCounts {
    /// The cells (a window of the map's grid in banded runs).
    pub geometry: GridGeometry,
    /// Time steps.
    pub n_steps: u32,
    /// `n_steps × cells` pairs, time-major: hits in the low byte, misses in the high one, each
    /// saturating at 255.
    pub pairs: Vec<u16>,
    /// Evidence per count (1, or 1/6 under pose sigma points: [`super::Counts::weight`]).
    pub weight: f64,
    /// Per step: scans in it.
    pub scans_per_step: Vec<u32>,
    /// Scans whose timestamp went backwards (counted into the current step).
    pub scans_out_of_order: u64,
    /// Beams traversed.
    pub beams: u64,
}

/// `(hits, misses)` of a pair.
pub fn unpack(pair: u16) -> (u32, u32) {
    ((pair & 0xff) as u32, (pair >> 8) as u32)
}

/// The pair of `(hits, misses)`, each saturated at 255.
pub fn pack(hits: u32, misses: u32) -> u16 {
    (hits.min(255) as u16) | ((misses.min(255) as u16) << 8)
}

impl StepCounts {
    /// The pairs of step `t`.
    pub fn step(&self, t: u32) -> &[u16] {
        let n = self.geometry.len();
        &self.pairs[t as usize * n..(t as usize + 1) * n]
    }

    fn push_step(&mut self, hits: &[u32], misses: &[u32], scans: u32) {
        let n = self.geometry.len();
        if hits.is_empty() {
            self.pairs.resize(self.pairs.len() + n, 0);
        } else {
            self.pairs
                .extend(hits.iter().zip(misses).map(|(&h, &m)| pack(h, m)));
        }
        self.scans_per_step.push(scans);
        self.n_steps += 1;
    }
}

/// Most time steps a run may have (the codes of one cell must fit a GPU loop and memory).
pub const MAX_STEPS: u64 = 1 << 20;

/// Beams per hand-over to the counters.
const BEAM_BATCH: usize = 1 << 16;

/// Count the beams of `input` per step of `step` in the rows `window` of `geometry` (beams are
/// traversed on the whole grid and counted in the window). `progress` advances per scan.
#[expect(
    clippy::too_many_arguments,
    reason = "the static count pass takes the same inputs; a struct would only be built to be unpacked here"
)]
pub fn step_counts(
    input: &std::path::Path,
    read: &ReadOptions,
    sensor: &SensorConfig,
    max_tile_cells: Option<u64>,
    step: Step,
    backend: Backend,
    progress: &indicatif::ProgressBar,
    survey: &Survey,
    geometry: GridGeometry,
    window: RowBand,
) -> Result<StepCounts> {
    let frame = BeamFrame {
        origin_x: geometry.origin_x,
        origin_y: geometry.origin_y,
        resolution: geometry.resolution,
    };
    // I.6 for the dynamic methods: under a pose covariance every count is worth 1/6 of a beam
    // (kept as `weight`); without one in the log the sigma points would only repeat every beam.
    let sensor = SensorConfig {
        pose_uncertainty: sensor.pose_uncertainty && survey.scans_with_pose_cov > 0,
        ..sensor.clone()
    };
    let weight = if sensor.pose_uncertainty {
        1.0 / evidence::POSE_SIGMA_POINTS as f64
    } else {
        1.0
    };
    let mut out = StepCounts {
        geometry: geometry.rows(window),
        n_steps: 0,
        pairs: Vec::new(),
        weight,
        scans_per_step: Vec::new(),
        scans_out_of_order: 0,
        beams: 0,
    };
    progress.set_length(survey.scans);
    let mut reader = open_scans(input, read)?;
    let mut current: Option<u64> = None;
    let mut acc: Option<Accumulator> = None;
    let mut scans_in_step = 0u32;
    let mut beams: Vec<Beam> = Vec::new();
    let (mut t0, mut index) = (None::<f64>, 0u64);
    // Beams are handed to the counters in batches (one GPU submission each), flushed at step ends.
    let flush = |out: &mut StepCounts, mut acc: Accumulator, beams: &mut Vec<Beam>, scans: u32| {
        acc.add(beams)?;
        beams.clear();
        let counts = acc.finish()?;
        out.push_step(&counts.hits, &counts.misses, scans);
        Ok::<(), Error>(())
    };
    for scan in reader.by_ref() {
        let scan = scan?;
        let s = step
            .index_of(index, scan.timestamp, &mut t0)
            .unwrap_or_else(|| {
                out.scans_out_of_order += 1;
                current.unwrap_or(0)
            });
        let s = within_max_steps(input, &scan, s, step)?;
        index += 1;
        progress.inc(1);
        let s = match current {
            Some(c) if s < c => {
                out.scans_out_of_order += 1;
                c
            }
            _ => s,
        };
        if current != Some(s) {
            if let Some(a) = acc.take() {
                flush(&mut out, a, &mut beams, scans_in_step)?;
            }
            // Steps with no scan at all have no counts.
            let next = out.n_steps as u64;
            let missing = s - current.map_or(0, |c| c + 1);
            if next + missing + 1 > MAX_STEPS {
                return Err(Error::Param(format!(
                    "{}: more than {MAX_STEPS} time steps of {step:?}; use a longer --step",
                    input.display()
                )));
            }
            for _ in 0..missing {
                out.push_step(&[], &[], 0);
            }
            current = Some(s);
            acc = Some(Accumulator::window(
                backend,
                geometry,
                window,
                max_tile_cells,
            )?);
            scans_in_step = 0;
        }
        let before = beams.len();
        evidence::scan_beams(&scan, &frame, &sensor, &survey.no_return, &mut beams);
        out.beams += (beams.len() - before) as u64;
        scans_in_step += 1;
        if beams.len() >= BEAM_BATCH
            && let Some(a) = acc.as_mut()
        {
            a.add(&beams)?;
            beams.clear();
        }
    }
    if let Some(a) = acc.take() {
        flush(&mut out, a, &mut beams, scans_in_step)?;
    }
    if out.n_steps < 2 {
        return Err(Error::Param(format!(
            "{}: the log spans {} time step(s) of {step:?}; a dynamic map needs at least 2",
            input.display(),
            out.n_steps
        )));
    }
    Ok(out)
}

/// `s`, the step of `scan`, if it is below [`MAX_STEPS`]; else an error naming the scan: a
/// timestamp far from the others (1e308 in a corrupt log) would otherwise make a run of billions of
/// empty steps.
fn within_max_steps(
    input: &std::path::Path,
    scan: &crate::scan::Scan,
    s: u64,
    step: Step,
) -> Result<u64> {
    if s < MAX_STEPS {
        return Ok(s);
    }
    let what = match step {
        Step::Seconds(dt) => format!("--step {dt}s"),
        Step::Scans(n) => format!("--step {n}scans"),
    };
    let location = if input.extension().is_some_and(|e| e == "fmlog") {
        crate::error::Location::File
    } else {
        crate::error::Location::Line(scan.source_line)
    };
    Err(Error::parse(
        input,
        location,
        format!(
            "scan {} (timestamp {:e} s) falls in time step {s} at {what}, beyond the {MAX_STEPS} \
             steps a run may have: a timestamp far from the others, or a step too short",
            scan.source_line, scan.timestamp
        ),
    ))
}

/// Time steps of `input` at `step` (a pass over the log's timestamps): to size a run before
/// counting.
pub fn count_steps(input: &std::path::Path, read: &ReadOptions, step: Step) -> Result<u64> {
    let mut reader = open_scans(input, read)?;
    let (mut t0, mut last, mut index) = (None::<f64>, 0u64, 0u64);
    for scan in reader.by_ref() {
        let scan = scan?;
        let s = step
            .index_of(index, scan.timestamp, &mut t0)
            .unwrap_or(last);
        let s = within_max_steps(input, &scan, s, step)?;
        last = last.max(s);
        index += 1;
    }
    Ok(last + 1)
}
