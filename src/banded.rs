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
//! point), so it cannot be banded in one pass and is refused with a message; tile jobs iterate it
//! instead (`crate::jobs::schwarz`), as they do `grf`.

use std::path::Path;
use std::time::Instant;

use crate::error::{Error, Result};
use crate::eval::DigestBuilder;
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
use kernels_ref::types::Beam;

/// Grids above this many cells (64 Mi = 8192²) are banded when `--band-rows` is not given.
pub const BANDED_ABOVE_CELLS: usize = 64 << 20;

/// Cells per band when banding automatically (32 Mi: about 2 GiB of f64 solver state).
pub const AUTO_BAND_CELLS: usize = 32 << 20;

/// Rows per band when banding automatically: bands of about [`AUTO_BAND_CELLS`] cells.
pub fn auto_band_rows(geometry: &GridGeometry) -> u32 {
    (AUTO_BAND_CELLS / geometry.width.max(1) as usize).max(1) as u32
}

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
#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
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

/// Halo rows `cfg`'s method needs around each band ([`filter_halo`]), or why it cannot band.
pub fn halo_rows(cfg: &StaticConfig) -> Result<u32> {
    cfg.ogm.validate()?;
    match cfg.method {
        StaticMethod::Ogm => Ok(0),
        StaticMethod::MrfFilter => {
            cfg.mrf.validate()?;
            filter_halo(&cfg.mrf, cfg.source.resolution)
        }
        StaticMethod::MrfPredict => Err(Error::Param(
            "mrf-predict couples every cell of the grid through its unobserved regions, so it \
             cannot run in bands (--band-rows, or grids over 64 Mi cells); use a coarser \
             --resolution or smaller --bounds"
                .into(),
        )),
        StaticMethod::Grf => Err(Error::Param(
            "grf does not run in bands yet (--band-rows, or grids over 64 Mi cells); it \
             already works in local maps: use --query-resolution for a fine map from a \
             coarser evidence grid"
                .into(),
        )),
    }
}

/// The bands of `geometry` for `band_rows` (rounded up to a multiple of the EXR block height),
/// north to south, so every writer receives rows in image order: the first band's north edge is
/// the image's top, and band edges fall on EXR block boundaries. Returns the rounded rows too.
pub fn bands_of(geometry: &GridGeometry, band_rows: u32) -> (u32, Vec<RowBand>) {
    let rows = band_rows
        .max(1)
        .div_ceil(EXR_BLOCK_LINES)
        .saturating_mul(EXR_BLOCK_LINES)
        .min(geometry.height.div_ceil(EXR_BLOCK_LINES) * EXR_BLOCK_LINES);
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
    (rows, bands)
}

/// What every band of a banded run shares: the configuration, the grid, the halo and the beams,
/// prepared once against the whole grid (52 B each), so a window's counts are exactly the whole
/// grid's counts there. A tile job (`crate::jobs`) builds the same context for its one band.
pub struct BandContext<'a> {
    pub cfg: &'a StaticConfig,
    pub backend: Backend,
    pub geometry: GridGeometry,
    pub halo: u32,
    pub beams: Vec<Beam>,
    pub accumulate: evidence::AccumulateReport,
    /// μ₀ of the calibrated filter, one value for every band so that bands meet without a seam:
    /// as given, or the moment rule of the first band's window ([`BandContext::first_mu0`]).
    pub mu0: Option<f64>,
}

impl<'a> BandContext<'a> {
    /// Prepare the beams of `cfg`'s log against `geometry` (after the survey).
    pub fn new(
        cfg: &'a StaticConfig,
        backend: Backend,
        geometry: GridGeometry,
        survey: &Survey,
        progress: &indicatif::ProgressBar,
    ) -> Result<Self> {
        Self::with_halo(cfg, backend, geometry, survey, progress, halo_rows(cfg)?)
    }

    /// [`BandContext::new`] with windows of `halo` rows around each band (the Schwarz tiles of a
    /// `mrf-predict` job, whose halo is not the filter's).
    pub fn with_halo(
        cfg: &'a StaticConfig,
        backend: Backend,
        geometry: GridGeometry,
        survey: &Survey,
        progress: &indicatif::ProgressBar,
        halo: u32,
    ) -> Result<Self> {
        // Banded runs integrate at the mean poses: the sigma-point weighting of `run_static` is
        // not carried through the bands (README, "The robot side").
        let sensor = evidence::SensorConfig {
            pose_uncertainty: false,
            ..cfg.source.sensor.clone()
        };
        let source = evidence::LogSource {
            path: &cfg.source.input,
            read: &cfg.source.read,
            sensor: &sensor,
        };
        progress.set_length(survey.scans);
        progress.set_message("preparing beams");
        let mut beams = Vec::new();
        let accumulate = evidence::stream_beams(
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
        Ok(BandContext {
            cfg,
            backend,
            geometry,
            halo,
            beams,
            accumulate,
            mu0: None,
        })
    }

    /// The window of `band`: its rows and the halo above and below, within the grid.
    pub fn window(&self, band: RowBand) -> RowBand {
        let lo = band.row0.saturating_sub(self.halo);
        let hi = (band.row0 + band.rows + self.halo).min(self.geometry.height);
        RowBand {
            row0: lo,
            rows: hi - lo,
        }
    }

    /// The counts of `window`.
    pub fn window_counts(&self, window: RowBand) -> Result<Counts> {
        let mut acc = Accumulator::window(
            self.backend,
            self.geometry,
            window,
            self.cfg.source.max_tile_cells,
        )?;
        acc.add(&self.beams)?;
        acc.finish()
    }

    /// μ₀ as a whole run would use it (module docs of [`BandContext`]): given, the moment rule of
    /// the first band's window for the calibrated filter, `None` where the method has none.
    pub fn first_mu0(&self, first: RowBand) -> Result<Option<f64>> {
        if self.cfg.method != StaticMethod::MrfFilter
            || self.cfg.mrf.evidence != EvidenceModel::Bernoulli
        {
            return Ok(None);
        }
        if self.cfg.mrf.fixed.mu0 {
            return Ok(Some(self.cfg.mrf.mu0));
        }
        let counts = self.window_counts(self.window(first))?;
        Ok(Some(
            prior_moments(&BeamCounts::from_counts(&counts), 0.0).0,
        ))
    }

    /// `band`'s layers (its own rows): the evidence of its window, the method on it. Adds the
    /// band's solver figures and evidence/method seconds to `rep`.
    pub fn band_layers(&self, band: RowBand, rep: &mut BandedReport) -> Result<LayerSet> {
        let cfg = self.cfg;
        let window = self.window(band);
        let t = Instant::now();
        let counts = self.window_counts(window)?;
        rep.timings_s[2] += t.elapsed().as_secs_f64();

        let t = Instant::now();
        let own = interior(&counts, &self.geometry, band, window);
        let w = self.geometry.width as usize;
        let k0 = (band.row0 - window.row0) as usize * w;
        let layers: LayerSet = match cfg.method {
            StaticMethod::Ogm => ogm::ogm(&own, &cfg.ogm)?,
            _ if cfg.mrf.evidence == EvidenceModel::Bernoulli => {
                // The calibrated filter on the window (Newton, Laplace variance, predictive
                // probability), its own rows kept; hyperparameters as given (no fit in bands).
                let mu0 = self
                    .mu0
                    .ok_or_else(|| Error::Param("banded filter without its μ₀".into()))?;
                let fixed = MrfConfig {
                    fit: FitMode::Off,
                    mu0,
                    ..cfg.mrf
                };
                let (l, crep) = mrf::calibrated_map(
                    &counts,
                    &fixed,
                    cfg.ogm.break_even(),
                    self.backend,
                    cfg.source.max_tile_cells,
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
                let (x, solve) = solver::solve_on(
                    self.backend,
                    &sys,
                    None,
                    &cfg.mrf.solve,
                    cfg.source.max_tile_cells,
                )?;
                rep.solver_iterations_max = rep.solver_iterations_max.max(solve.iterations);
                rep.solver_passes_total += solve.stencil_passes;
                rep.solver_rel_residual_max = rep.solver_rel_residual_max.max(solve.rel_residual);
                rep.solver_converged &= solve.converged;
                mrf::layers(&own, &x[k0..k0 + own.hits.len()], None)
            }
        };
        rep.timings_s[3] += t.elapsed().as_secs_f64();
        Ok(layers)
    }
}

/// The streaming writers of a banded run: `map.exr` ([`ExrBandWriter`]), `map.pgm` + `map.yaml`
/// ([`RosMapWriter`]) and the `probability.png` preview, fed band by band, north to south.
pub struct BandSink {
    dir: std::path::PathBuf,
    geometry: GridGeometry,
    estimates_every_cell: bool,
    exr: Option<ExrBandWriter>,
    /// `digest.json`'s fingerprint of `map.exr`, built from the bands as they are written.
    digest: Option<DigestBuilder>,
    ros: RosMapWriter,
    preview: Preview,
}

/// Rows per band of the `digest.json` a banded run writes (`fieldmap digest`'s default).
pub const DIGEST_BAND_ROWS: u32 = 512;

/// Add a band's beam-cell visits and observed cells (from its `hits`, `misses` and `observed`
/// layers) to the run's totals in `rep`.
pub fn count_band(hits: &[f32], misses: &[f32], observed: &[f32], rep: &mut BandedReport) {
    rep.cell_visits += hits.iter().chain(misses).map(|&v| v as u64).sum::<u64>();
    rep.observed_cells += observed.iter().filter(|&&o| o > 0.0).count() as u64;
}

impl BandSink {
    pub fn create(dir: &Path, cfg: &StaticConfig, geometry: &GridGeometry) -> Result<Self> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        let (ros_occupied, ros_free) = cfg.ros_thresholds();
        Ok(BandSink {
            dir: dir.to_path_buf(),
            geometry: *geometry,
            estimates_every_cell: cfg.method.estimates_every_cell(),
            exr: None,
            digest: None,
            ros: RosMapWriter::create(dir, "map", geometry, ros_occupied, ros_free)?,
            preview: Preview::new(geometry),
        })
    }

    /// Write `band`'s layers (the next band south); counts its visits and observed cells in `rep`.
    pub fn push(&mut self, band: RowBand, layers: &LayerSet, rep: &mut BandedReport) -> Result<()> {
        let missing = |name: &str| Error::Param(format!("method produced no {name} layer"));
        let prob = layers
            .get("probability")
            .ok_or_else(|| missing("probability"))?;
        let observed = layers.get("observed").ok_or_else(|| missing("observed"))?;
        let hits = layers.get("hits").ok_or_else(|| missing("hits"))?;
        let misses = layers.get("misses").ok_or_else(|| missing("misses"))?;
        count_band(hits, misses, observed, rep);
        let w = self.geometry.width as usize;
        for k in (0..band.rows as usize).rev() {
            self.ros
                .push_row(&prob[k * w..(k + 1) * w], &observed[k * w..(k + 1) * w])?;
        }
        let shown = (!self.estimates_every_cell).then_some(observed);
        self.preview
            .add(band.row0, prob, shown, self.geometry.width);
        if self.exr.is_none() {
            let names: Vec<&str> = layers.layers.iter().map(|l| l.name.as_str()).collect();
            self.exr = Some(ExrBandWriter::create(
                &self.dir.join("map.exr"),
                &self.geometry,
                &names,
            )?);
            self.digest = Some(DigestBuilder::new(self.geometry, &names, DIGEST_BAND_ROWS)?);
        }
        if let Some(d) = self.digest.as_mut() {
            d.push_band(band.row0, layers)?;
        }
        self.exr
            .as_mut()
            .expect("created above")
            .push_band(band.row0, layers)
    }

    /// Finish every file; returns the preview's cells per pixel side.
    pub fn finish(self) -> Result<u32> {
        if let Some(x) = self.exr {
            x.finish()?;
        }
        if let Some(d) = self.digest {
            // The map beside it: the digest stays true when the folder moves.
            let digest = d.finish("map.exr".into())?;
            output::report::write_json(&self.dir.join("digest.json"), &digest)?;
        }
        self.ros.finish()?;
        self.preview.write(&self.dir.join("probability.png"))?;
        Ok(self.preview.factor)
    }
}

/// `report.json` of a banded (or tiled, merged) run; `extra` goes under `tiled` unless null.
#[expect(
    clippy::too_many_arguments,
    reason = "what the report shows, from the run and from the merge alike"
)]
pub fn write_banded_report(
    dir: &Path,
    cfg: &StaticConfig,
    backend: Backend,
    geometry: &GridGeometry,
    survey: &Survey,
    acc_rep: &evidence::AccumulateReport,
    preview_factor: u32,
    rep: &BandedReport,
    extra: serde_json::Value,
) -> Result<()> {
    let body = crate::mapping::StaticReport::new(
        cfg,
        survey,
        acc_rep,
        geometry,
        rep.observed_cells,
        rep.cell_visits,
        crate::mapping::StaticDetail::Banded {
            preview: crate::mapping::Preview {
                file: "probability.png",
                cells_per_pixel_side: preview_factor,
            },
            banded: rep,
            tiled: (!extra.is_null()).then_some(extra),
        },
    );
    let backend = output::report::BackendRecord {
        used: backend.name(),
        device: backend.device_name(),
        tiles: None,
    };
    body.into_run_report(cfg, survey, *geometry, backend)
        .write(dir)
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
    let halo = halo_rows(cfg)?;
    let mut rep = BandedReport {
        halo_rows: halo,
        solver_converged: true,
        ..BandedReport::default()
    };
    let geometry = geometry_for(cfg, &survey)?;
    rep.timings_s[0] = survey_s;
    let (rows, bands) = bands_of(&geometry, band_rows);
    rep.band_rows = rows;

    let t = Instant::now();
    let mut ctx = BandContext::new(cfg, backend, geometry, &survey, progress)?;
    rep.beams = ctx.beams.len() as u64;
    rep.timings_s[1] = t.elapsed().as_secs_f64();
    ctx.mu0 = ctx.first_mu0(bands[0])?;

    rep.bands = bands.len();
    let mut sink = BandSink::create(dir, cfg, &geometry)?;
    progress.set_position(0);
    progress.set_length(bands.len() as u64);
    progress.set_message("bands");
    for band in &bands {
        let layers = ctx.band_layers(*band, &mut rep)?;
        let t = Instant::now();
        sink.push(*band, &layers, &mut rep)?;
        rep.timings_s[4] += t.elapsed().as_secs_f64();
        progress.inc(1);
    }
    let t = Instant::now();
    let factor = sink.finish()?;
    rep.timings_s[4] += t.elapsed().as_secs_f64();
    rep.peak_rss_bytes = peak_rss_bytes();
    write_banded_report(
        dir,
        cfg,
        backend,
        &geometry,
        &survey,
        &ctx.accumulate,
        factor,
        &rep,
        serde_json::Value::Null,
    )?;
    Ok(rep)
}
