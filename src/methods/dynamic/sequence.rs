//! Per-cell observation sequences (ALGORITHMS.md F.1): the log cut into time steps of `--step`
//! (seconds or scans), one code per cell and step — free, occupied or none — packed 2 bits each,
//! time-major (`kernels_ref::types::hmm_code`), so a GPU invocation per cell reads coalesced words.
//!
//! Rule for several beams in one step: the step's evidence of a cell is summed as in the static map
//! (`Δy = hits·(l_occ − l₀) + misses·(l_free − l₀)`); `Δy > δ_o` is occupied, `Δy < −δ_o` free,
//! and no beam or `|Δy| ≤ δ_o` (as many hits as misses weigh) is "none" (`δ_o = 0`, F.1).
//! Each step's counts come from the same beam traversal as the static maps (either backend).
//! Memory: 2 bits × cells × steps (1 M cells × 1000 steps = 250 MB); the GPU EM streams ranges of
//! cells that fit a binding (`crate::gpu::hmm`).

use kernels_ref::beams::BeamFrame;
use kernels_ref::types::{Beam, hmm_code};

use crate::error::{Error, Result};
use crate::evidence::{self, Accumulator, Backend, Survey};
use crate::grid::{GridGeometry, RowBand};
use crate::log::open_scans;
use crate::mapping::{StaticConfig, geometry_for, survey_for};
use crate::methods::static_map::ogm::{OgmParams, logit};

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

/// Observation sequences of every cell.
#[derive(Debug, Clone)]
pub struct Sequences {
    /// The grid.
    pub geometry: GridGeometry,
    /// Time steps.
    pub n_steps: u32,
    /// Code words per step (`cells.div_ceil(16)`).
    pub words_per_step: u32,
    /// `n_steps × words_per_step` words, time-major.
    pub codes: Vec<u32>,
    /// Per cell: steps with a code other than none ("total observed times", Fig. 5.4).
    pub observed: Vec<u32>,
    /// Per step: scans in it.
    pub scans_per_step: Vec<u32>,
    /// Scans whose timestamp went backwards (counted into the current step).
    pub scans_out_of_order: u64,
    /// Beams traversed.
    pub beams: u64,
}

impl Sequences {
    /// All-"none" sequences of `cells` cells × `n_steps` steps (tests, simulators).
    pub fn empty(geometry: GridGeometry, n_steps: u32) -> Self {
        let wps = (geometry.len() as u32).div_ceil(hmm_code::PER_WORD);
        Sequences {
            geometry,
            n_steps,
            words_per_step: wps,
            codes: vec![none_word(); (n_steps * wps) as usize],
            observed: vec![0; geometry.len()],
            scans_per_step: vec![0; n_steps as usize],
            scans_out_of_order: 0,
            beams: 0,
        }
    }

    /// The code of `cell` at step `t`.
    pub fn code(&self, cell: u32, t: u32) -> u32 {
        kernels_ref::hmm_em::code_at(&self.codes, self.words_per_step, cell, t)
    }

    /// Set the code of `cell` at step `t` (the word must hold "none" there before).
    pub fn set(&mut self, cell: u32, t: u32, code: u32) {
        let ix = (t * self.words_per_step + cell / hmm_code::PER_WORD) as usize;
        let sh = 2 * (cell % hmm_code::PER_WORD);
        let old = (self.codes[ix] >> sh) & 3;
        self.codes[ix] = (self.codes[ix] & !(3 << sh)) | (code << sh);
        self.observed[cell as usize] += (code != hmm_code::NONE) as u32;
        self.observed[cell as usize] -= (old != hmm_code::NONE) as u32;
    }

    /// Append one step from its counts.
    fn push_step(&mut self, hits: &[u32], misses: &[u32], ogm: &OgmParams, scans: u32) {
        let (l0, lo, lf) = (logit(ogm.p0), logit(ogm.p_occ), logit(ogm.p_free));
        let base = self.codes.len();
        self.codes
            .resize(base + self.words_per_step as usize, none_word());
        for (i, (&h, &m)) in hits.iter().zip(misses).enumerate() {
            if h == 0 && m == 0 {
                continue;
            }
            let dy = h as f64 * (lo - l0) + m as f64 * (lf - l0);
            let code = if dy > DELTA_O {
                hmm_code::OCCUPIED
            } else if dy < -DELTA_O {
                hmm_code::FREE
            } else {
                continue;
            };
            let (w, sh) = (i / 16, 2 * (i % 16));
            self.codes[base + w] = (self.codes[base + w] & !(3 << sh)) | (code << sh);
            self.observed[i] += 1;
        }
        self.scans_per_step.push(scans);
        self.n_steps += 1;
    }
}

/// F.1's `δ_o`.
const DELTA_O: f64 = 0.0;

/// A word of 16 "none" codes.
fn none_word() -> u32 {
    (0..16).fold(0u32, |w, i| w | (hmm_code::NONE << (2 * i)))
}

/// Build the sequences of `cfg.input` on the grid `cfg` describes (bounds, resolution, sensor and
/// inverse-sensor parameters as for static maps), steps of `step`. `progress` advances per scan.
pub fn build_sequences(
    cfg: &StaticConfig,
    step: Step,
    backend: Backend,
    progress: &indicatif::ProgressBar,
) -> Result<Sequences> {
    let (survey, _) = survey_for(cfg)?;
    let geometry = geometry_for(cfg, &survey)?;
    let all = RowBand {
        row0: 0,
        rows: geometry.height,
    };
    build_sequences_window(cfg, step, backend, progress, &survey, geometry, all)
}

/// [`build_sequences`] for the rows `window` of `geometry` only (the log is read whole; beams are
/// traversed on the whole grid and counted in the window): the sequences of a band of cells, for
/// runs whose `cells × steps` codes do not fit in memory. The result's geometry is the window's.
pub fn build_sequences_window(
    cfg: &StaticConfig,
    step: Step,
    backend: Backend,
    progress: &indicatif::ProgressBar,
    survey: &Survey,
    geometry: GridGeometry,
    window: RowBand,
) -> Result<Sequences> {
    let frame = BeamFrame {
        origin_x: geometry.origin_x,
        origin_y: geometry.origin_y,
        resolution: geometry.resolution,
    };
    // I.6 for the dynamic methods: a step's symbol is the sign of its summed evidence over the
    // sigma-point beams, so their common 1/6 weight needs no carrying (it does not change a sign);
    // without a pose covariance in the log they would only repeat every beam.
    let sensor = evidence::SensorConfig {
        pose_uncertainty: cfg.sensor.pose_uncertainty && survey.scans_with_pose_cov > 0,
        ..cfg.sensor.clone()
    };
    let mut seqs = Sequences::empty(geometry.rows(window), 0);
    progress.set_length(survey.scans);
    let mut reader = open_scans(&cfg.input, &cfg.read)?;
    let mut current: Option<u64> = None;
    let mut acc: Option<Accumulator> = None;
    let mut scans_in_step = 0u32;
    let mut beams: Vec<Beam> = Vec::new();
    let (mut t0, mut index) = (None::<f64>, 0u64);
    // Beams are handed to the counters in batches (one GPU submission each), flushed at step ends.
    let flush = |seqs: &mut Sequences, mut acc: Accumulator, beams: &mut Vec<Beam>, scans: u32| {
        acc.add(beams)?;
        beams.clear();
        let counts = acc.finish()?;
        seqs.push_step(&counts.hits, &counts.misses, &cfg.ogm, scans);
        Ok::<(), Error>(())
    };
    for scan in reader.by_ref() {
        let scan = scan?;
        let s = step
            .index_of(index, scan.timestamp, &mut t0)
            .unwrap_or_else(|| {
                seqs.scans_out_of_order += 1;
                current.unwrap_or(0)
            });
        index += 1;
        progress.inc(1);
        let s = match current {
            Some(c) if s < c => {
                seqs.scans_out_of_order += 1;
                c
            }
            _ => s,
        };
        if current != Some(s) {
            if let Some(a) = acc.take() {
                flush(&mut seqs, a, &mut beams, scans_in_step)?;
            }
            // Steps with no scan at all are all-"none".
            let next = seqs.n_steps as u64;
            let missing = s - current.map_or(0, |c| c + 1);
            if next + missing + 1 > MAX_STEPS {
                return Err(Error::Param(format!(
                    "{}: more than {MAX_STEPS} time steps of {step:?}; use a longer --step",
                    cfg.input.display()
                )));
            }
            for _ in 0..missing {
                seqs.push_step(&[], &[], &cfg.ogm, 0);
            }
            current = Some(s);
            acc = Some(Accumulator::window(
                backend,
                geometry,
                window,
                cfg.max_tile_cells,
            )?);
            scans_in_step = 0;
        }
        let before = beams.len();
        evidence::scan_beams(&scan, &frame, &sensor, &survey.no_return, &mut beams);
        seqs.beams += (beams.len() - before) as u64;
        scans_in_step += 1;
        if beams.len() >= BEAM_BATCH
            && let Some(a) = acc.as_mut()
        {
            a.add(&beams)?;
            beams.clear();
        }
    }
    if let Some(a) = acc.take() {
        flush(&mut seqs, a, &mut beams, scans_in_step)?;
    }
    if seqs.n_steps < 2 {
        return Err(Error::Param(format!(
            "{}: the log spans {} time step(s) of {step:?}; a dynamic map needs at least 2",
            cfg.input.display(),
            seqs.n_steps
        )));
    }
    Ok(seqs)
}

/// Most time steps a run may have (the codes of one cell must fit a GPU loop and memory).
pub const MAX_STEPS: u64 = 1 << 20;

/// Time steps of `cfg.input` at `step` (a pass over the log's timestamps): to size a run before
/// building its sequences.
pub fn count_steps(cfg: &StaticConfig, step: Step) -> Result<u64> {
    let mut reader = open_scans(&cfg.input, &cfg.read)?;
    let (mut t0, mut last, mut index) = (None::<f64>, 0u64, 0u64);
    for scan in reader.by_ref() {
        let scan = scan?;
        let s = step
            .index_of(index, scan.timestamp, &mut t0)
            .unwrap_or(last);
        last = last.max(s);
        index += 1;
    }
    Ok(last + 1)
}

/// Beams per hand-over to the counters.
const BEAM_BATCH: usize = 1 << 16;
