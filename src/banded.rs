//! Static maps too large to hold: the grid is processed in row bands, north to south, and every
//! output is streamed band by band (`map static --band-rows`, automatic above
//! [`BANDED_ABOVE_CELLS`]). Memory is O(band + log), not O(grid): a 32768 × 32768 `mrf-filter`
//! run needs a few GiB (measured peak in `report.json`, `banded.peak_rss_bytes`).
//!
//! Per band: count the evidence of the band's rows plus a halo above and below (beams are prepared
//! once against the whole grid, so a window's counts are exactly the whole grid's counts there),
//! run the method on the window, keep the band's own rows, and hand them to the writers: `map.exr`
//! ([`ExrBandWriter`], the same file the whole-grid run writes), `map.pgm` + `map.yaml`
//! ([`RosMapWriter`]) and a downsampled `probability.png` preview.
//!
//! Which methods band: `ogm` is per cell (no halo). `mrf-filter`'s system `I/σ² + 2β L_w` is a
//! screened Laplacian, whose response decays geometrically: a unit change `k` rows away reaches a
//! cell at most `ρ^k`, with `ρ` the decay rate of the slowest (row-constant) mode,
//! `ρ + 1/ρ = 2 + a`, `a = (1/σ²) / (2β (1 + 2w_d))` ([`filter_halo`]). The halo is the `k` with
//! `ρ^k ≤` [`HALO_EPSILON`], so a banded filter equals the whole-grid one to far below f32
//! precision (18 rows at the defaults; tested against the whole-grid solve in `tests/methods.rs`).
//! `mrf-predict` couples every cell to every other through the unobserved regions (that is its
//! point), so it cannot be banded and is refused with a message.

use std::path::Path;
use std::time::Instant;

use crate::error::{Error, Result};
use crate::evidence::{self, Accumulator, Backend, Counts, Survey};
use crate::grid::{GridGeometry, LayerSet, RowBand};
use crate::mapping::{StaticConfig, geometry_for};
use crate::methods::static_map::beam_model::{BeamCounts, EvidenceModel, prior_moments};
use crate::methods::static_map::mrf::{self, FitMode, MrfConfig};
use crate::methods::static_map::{StaticMethod, ogm};
use crate::output;
use crate::output::exr::{EXR_BLOCK_LINES, ExrBandWriter};
use crate::output::ros::RosMapWriter;
use crate::solver;

/// Grids above this many cells (64 Mi = 8192²) are banded when `--band-rows` is not given.
pub const BANDED_ABOVE_CELLS: usize = 64 << 20;

/// Cells per band when banding automatically (32 Mi: about 2 GiB of f64 solver state).
pub const AUTO_BAND_CELLS: usize = 32 << 20;

/// Influence bound at the edge of the halo (relative), see the module docs.
pub const HALO_EPSILON: f64 = 1e-9;

/// Longest preview side, pixels.
pub const PREVIEW_MAX_SIDE: u32 = 4096;

/// Rows of halo above and below each band that make the banded `mrf-filter` equal to the
/// whole-grid one within [`HALO_EPSILON`] (module docs). 0 without coupling.
pub fn filter_halo(cfg: &MrfConfig, resolution: f64) -> Result<u32> {
    let c = 2.0 * cfg.j;
    if c == 0.0 {
        return Ok(0);
    }
    let w_d = if cfg.order == 2 { cfg.w_diag } else { 0.0 };
    // The smallest data precision of the filter: 1/σ² (unobserved cells, and every cell with
    // `summed`; observed cells with `averaged` have n/σ² ≥ 1/σ²). A smaller precision means slower
    // decay, so 1/σ² bounds every cell's.
    let d_min = if cfg.evidence == EvidenceModel::Bernoulli {
        // The calibrated filter's Hessian has d = n σ(1−σ) + λ ≥ λ; its registration spread
        // reaches 3σ_reg cells and its variance windows DEFAULT_LOCAL_RADIUS cells further.
        cfg.lambda
    } else {
        1.0 / cfg.sigma2
    };
    let a = d_min / (c * (1.0 + 2.0 * w_d));
    let rho = (2.0 + a - (a * a + 4.0 * a).sqrt()) / 2.0;
    let rows = (HALO_EPSILON.ln() / rho.ln()).ceil();
    if !(rows.is_finite() && rows <= 65536.0) {
        return Err(Error::Param(format!(
            "--j {} with --sigma2 {} couples cells over {rows} rows: too far to process in bands; \
             use a coarser --resolution or smaller --bounds so the grid fits whole",
            cfg.j, cfg.sigma2
        )));
    }
    let extra = if cfg.evidence == EvidenceModel::Bernoulli {
        // Counts outside the window are not spread in, and variance windows are clipped to it.
        (3.0 * cfg.reg_sigma / resolution).ceil() as u32
            + solver::variance::DEFAULT_LOCAL_RADIUS as u32
    } else {
        0
    };
    Ok((rows as u32).max(1) + extra)
}

/// What a banded run did (`report.json`, key `banded`).
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct BandedReport {
    /// Rows per band (the last, southernmost band may be shorter).
    pub band_rows: u32,
    /// Halo rows above and below each band.
    pub halo_rows: u32,
    /// Bands processed.
    pub bands: usize,
    /// Beams held in memory (prepared once, traversed once per window they touch).
    pub beams: u64,
    /// Cell visits counted in the bands' own rows (equal to a whole-grid run's).
    pub cell_visits: u64,
    /// Observed cells.
    pub observed_cells: u64,
    /// Most solver iterations of any band (MRF).
    pub solver_iterations_max: usize,
    /// Stencil passes over all bands, in units of the band window (MRF).
    pub solver_passes_total: usize,
    /// Largest final relative residual of any band (MRF).
    pub solver_rel_residual_max: f64,
    /// Whether every band's solve converged (MRF).
    pub solver_converged: bool,
    /// Peak resident memory of the process (`VmHWM`), bytes; `None` where /proc is unavailable.
    pub peak_rss_bytes: Option<u64>,
    /// Seconds: survey, beam preparation, evidence, method, writing (the writers overlap the rest).
    pub timings_s: [f64; 5],
}

/// Peak resident set size of this process (Linux `VmHWM`), bytes.
pub fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Box-averaged probability preview, filled band by band.
struct Preview {
    geometry: GridGeometry,
    factor: u32,
    sum: Vec<f64>,
    count: Vec<u32>,
}

impl Preview {
    fn new(g: &GridGeometry) -> Self {
        let factor = g.width.max(g.height).div_ceil(PREVIEW_MAX_SIDE).max(1);
        let geometry = GridGeometry {
            width: g.width.div_ceil(factor),
            height: g.height.div_ceil(factor),
            resolution: g.resolution * factor as f64,
            ..*g
        };
        Preview {
            geometry,
            factor,
            sum: vec![0.0; geometry.len()],
            count: vec![0; geometry.len()],
        }
    }

    /// Add the band's rows `row0 ..` (grid rows) where `shown`.
    fn add(&mut self, row0: u32, prob: &[f32], shown: Option<&[f32]>, width: u32) {
        let (w, pw) = (width as usize, self.geometry.width as usize);
        for (k, row) in prob.chunks_exact(w).enumerate() {
            let pk = (row0 as usize + k) / self.factor as usize;
            for (c, &p) in row.iter().enumerate() {
                let seen = shown.is_none_or(|s| s[k * w + c] > 0.0);
                if seen && !p.is_nan() {
                    let i = pk * pw + c / self.factor as usize;
                    self.sum[i] += p as f64;
                    self.count[i] += 1;
                }
            }
        }
    }

    fn write(&self, path: &Path) -> Result<()> {
        let prob: Vec<f32> = self
            .sum
            .iter()
            .zip(&self.count)
            .map(|(&s, &n)| if n > 0 { (s / n as f64) as f32 } else { 0.5 })
            .collect();
        let shown: Vec<f32> = self.count.iter().map(|&n| (n > 0) as u8 as f32).collect();
        output::png::write_probability_png(path, &self.geometry, &prob, &shown)
    }
}

/// The band's own rows of a window's counts.
fn interior(counts: &Counts, geometry: &GridGeometry, band: RowBand, window: RowBand) -> Counts {
    let w = geometry.width as usize;
    let k0 = (band.row0 - window.row0) as usize * w;
    let k1 = k0 + band.rows as usize * w;
    Counts {
        geometry: geometry.rows(band),
        hits: counts.hits[k0..k1].to_vec(),
        misses: counts.misses[k0..k1].to_vec(),
        weight: counts.weight,
    }
}

/// Run `cfg` band by band on `backend` and write `map.exr`, `map.pgm` + `map.yaml`,
/// `probability.png` (a preview of at most [`PREVIEW_MAX_SIDE`] pixels a side) and `report.json`
/// into `dir`, after the survey ([`crate::mapping::survey_for`]). `band_rows` is rounded up to a
/// multiple of the EXR block height.
pub fn run_banded(
    cfg: &StaticConfig,
    backend: Backend,
    band_rows: u32,
    dir: &Path,
    progress: &indicatif::ProgressBar,
    survey: Survey,
    survey_s: f64,
) -> Result<BandedReport> {
    cfg.ogm.validate()?;
    let halo = match cfg.method {
        StaticMethod::Ogm => 0,
        StaticMethod::MrfFilter => {
            cfg.mrf.validate()?;
            filter_halo(&cfg.mrf, cfg.resolution)?
        }
        StaticMethod::MrfPredict => {
            return Err(Error::Param(
                "mrf-predict couples every cell of the grid through its unobserved regions, so it \
                 cannot run in bands (--band-rows, or grids over 64 Mi cells); use a coarser \
                 --resolution or smaller --bounds"
                    .into(),
            ));
        }
        StaticMethod::Grf => {
            return Err(Error::Param(
                "grf does not run in bands yet (--band-rows, or grids over 64 Mi cells); it \
                 already works in local maps: use --query-resolution for a fine map from a \
                 coarser evidence grid"
                    .into(),
            ));
        }
    };
    let mut rep = BandedReport {
        halo_rows: halo,
        solver_converged: true,
        ..BandedReport::default()
    };
    // Banded runs integrate at the mean poses: the sigma-point weighting of `run_static` is not
    // carried through the bands (README, "The robot side").
    let sensor = evidence::SensorConfig {
        pose_uncertainty: false,
        ..cfg.sensor.clone()
    };
    let source = evidence::LogSource {
        path: &cfg.input,
        read: &cfg.read,
        sensor: &sensor,
    };
    let geometry = geometry_for(cfg, &survey)?;
    rep.timings_s[0] = survey_s;
    let rows = band_rows
        .max(1)
        .div_ceil(EXR_BLOCK_LINES)
        .saturating_mul(EXR_BLOCK_LINES)
        .min(geometry.height.div_ceil(EXR_BLOCK_LINES) * EXR_BLOCK_LINES);
    rep.band_rows = rows;

    // The beams, prepared once against the whole grid (52 B each).
    let t = Instant::now();
    progress.set_length(survey.scans);
    progress.set_message("preparing beams");
    let mut beams = Vec::new();
    let acc_rep = evidence::stream_beams(
        &source,
        &survey.no_return,
        &geometry,
        cfg.holdout_every,
        progress,
        |b| {
            beams.extend_from_slice(b);
            Ok(())
        },
    )?;
    rep.beams = beams.len() as u64;
    rep.timings_s[1] = t.elapsed().as_secs_f64();

    // Bands from the north edge down, so every writer receives rows in image order. The first
    // band's north edge is the image's top: band edges fall on EXR block boundaries.
    let mut bands = Vec::new();
    let mut top = geometry.height;
    while top > 0 {
        let n = rows.min(top);
        bands.push(RowBand {
            row0: top - n,
            rows: n,
        });
        top -= n;
    }
    rep.bands = bands.len();
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let mut exr: Option<ExrBandWriter> = None;
    let (ros_occupied, ros_free) = cfg.ros_thresholds();
    let mut ros = RosMapWriter::create(dir, "map", &geometry, ros_occupied, ros_free)?;
    let mut preview = Preview::new(&geometry);
    progress.set_position(0);
    progress.set_length(bands.len() as u64);
    progress.set_message("bands");
    let mut band_mu0: Option<f64> = None;
    for band in &bands {
        let lo = band.row0.saturating_sub(halo);
        let hi = (band.row0 + band.rows + halo).min(geometry.height);
        let window = RowBand {
            row0: lo,
            rows: hi - lo,
        };
        let t = Instant::now();
        let mut acc = Accumulator::window(backend, geometry, window, cfg.max_tile_cells)?;
        acc.add(&beams)?;
        let counts = acc.finish()?;
        rep.timings_s[2] += t.elapsed().as_secs_f64();

        let t = Instant::now();
        let own = interior(&counts, &geometry, *band, window);
        let layers: LayerSet = match cfg.method {
            StaticMethod::Ogm => ogm::ogm(&own, &cfg.ogm)?,
            _ if cfg.mrf.evidence == EvidenceModel::Bernoulli => {
                // The calibrated filter on the window (Newton, Laplace variance, predictive
                // probability), its own rows kept; hyperparameters as given (no fit in bands).
                // μ₀ when not given: the moment rule (as whole runs), of the first band's window
                // — one value for every band, so bands meet without a seam.
                let mu0 = *band_mu0.get_or_insert_with(|| {
                    if cfg.mrf.fixed.mu0 {
                        cfg.mrf.mu0
                    } else {
                        prior_moments(&BeamCounts::from_counts(&counts), 0.0).0
                    }
                });
                let fixed = MrfConfig {
                    fit: FitMode::Off,
                    mu0,
                    ..cfg.mrf
                };
                let (l, crep) = mrf::calibrated_map(
                    &counts,
                    &fixed,
                    cfg.ogm.break_even(),
                    backend,
                    cfg.max_tile_cells,
                )?;
                rep.solver_iterations_max = rep.solver_iterations_max.max(
                    crep.newton
                        .solver_iterations
                        .iter()
                        .copied()
                        .max()
                        .unwrap_or(0),
                );
                rep.solver_passes_total += crep.newton.stencil_passes;
                rep.solver_converged &= crep.newton.converged;
                let w = geometry.width as usize;
                let k0 = (band.row0 - window.row0) as usize * w;
                let take = |name: &str| -> Vec<f64> {
                    l.get(name).map_or_else(Vec::new, |v| {
                        v[k0..k0 + own.hits.len()]
                            .iter()
                            .map(|&x| x as f64)
                            .collect()
                    })
                };
                let (x, var) = (take("logodds"), take("variance"));
                let f32s = |v: Vec<f64>| -> Vec<f32> { v.into_iter().map(|p| p as f32).collect() };
                let mut set = mrf::layers_with(&own, f32s(take("probability")), &x, Some(&var));
                set.push("beam_probability", f32s(take("beam_probability")));
                set
            }
            _ => {
                let sys = mrf::filter_system(&counts, &cfg.ogm, &cfg.mrf);
                let (x, solve) =
                    solver::solve_on(backend, &sys, None, &cfg.mrf.solve, cfg.max_tile_cells)?;
                rep.solver_iterations_max = rep.solver_iterations_max.max(solve.iterations);
                rep.solver_passes_total += solve.stencil_passes;
                rep.solver_rel_residual_max = rep.solver_rel_residual_max.max(solve.rel_residual);
                rep.solver_converged &= solve.converged;
                let w = geometry.width as usize;
                let k0 = (band.row0 - window.row0) as usize * w;
                mrf::layers(&own, &x[k0..k0 + own.hits.len()], None)
            }
        };
        rep.timings_s[3] += t.elapsed().as_secs_f64();

        let t = Instant::now();
        rep.cell_visits += own
            .hits
            .iter()
            .chain(&own.misses)
            .map(|&v| v as u64)
            .sum::<u64>();
        let missing = |name: &str| Error::Param(format!("method produced no {name} layer"));
        let prob = layers
            .get("probability")
            .ok_or_else(|| missing("probability"))?;
        let observed = layers.get("observed").ok_or_else(|| missing("observed"))?;
        rep.observed_cells += observed.iter().filter(|&&o| o > 0.0).count() as u64;
        let w = geometry.width as usize;
        for k in (0..band.rows as usize).rev() {
            ros.push_row(&prob[k * w..(k + 1) * w], &observed[k * w..(k + 1) * w])?;
        }
        let shown = (!cfg.method.estimates_every_cell()).then_some(observed);
        preview.add(band.row0, prob, shown, geometry.width);
        let writer = match exr.as_mut() {
            Some(x) => x,
            None => {
                let names: Vec<&str> = layers.layers.iter().map(|l| l.name.as_str()).collect();
                exr.insert(ExrBandWriter::create(
                    &dir.join("map.exr"),
                    &geometry,
                    &names,
                )?)
            }
        };
        writer.push_band(band.row0, &layers)?;
        rep.timings_s[4] += t.elapsed().as_secs_f64();
        progress.inc(1);
    }
    let t = Instant::now();
    if let Some(x) = exr {
        x.finish()?;
    }
    ros.finish()?;
    preview.write(&dir.join("probability.png"))?;
    rep.timings_s[4] += t.elapsed().as_secs_f64();
    rep.peak_rss_bytes = peak_rss_bytes();

    let input_size = std::fs::metadata(&cfg.input).map(|m| m.len()).ok();
    let report = serde_json::json!({
        "fieldmap_version": env!("CARGO_PKG_VERSION"),
        "command": std::env::args().collect::<Vec<_>>(),
        "inputs": [{ "path": cfg.input, "bytes": input_size, "format": survey.stats.format }],
        "method": cfg.method,
        "parameters": cfg.report_parameters(),
        "geometry": geometry,
        "cells": { "total": geometry.len(), "observed": rep.observed_cells },
        "ros": { "occupied_thresh": ros_occupied, "free_thresh": ros_free },
        "sensor": { "no_return": survey.no_return, "config": cfg.sensor },
        "read_stats": survey.stats,
        "scans_read": survey.scans,
        "scans_used": acc_rep.scans_used,
        "scans_held_out": acc_rep.scans_held_out,
        "beams_used": acc_rep.beams_used,
        "readings_dropped": acc_rep.readings_dropped,
        "cell_visits": rep.cell_visits,
        "backend": { "used": backend.name(), "device": backend.device_name() },
        "preview": { "file": "probability.png", "cells_per_pixel_side": preview.factor },
        "banded": rep,
    });
    output::report::write_json(&dir.join("report.json"), &report)?;
    Ok(rep)
}
