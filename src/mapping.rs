//! The static mapping job end to end: survey the log, fit the grid, accumulate evidence on a backend,
//! run the method, and write every output atomically. `map static`, `demo` and the benches all call
//! [`run_static`], so they measure and produce the same thing.

use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::error::{Error, Result};
use crate::evidence::{
    self, AccumulateReport, Accumulator, Backend, Counts, FitPart, SensorConfig, Survey,
};
use crate::grid::{GridGeometry, LayerSet};
use crate::log::ReadOptions;
use crate::methods::static_map::beam_model::{BeamCounts, EvidenceModel, prior_moments};
use crate::methods::static_map::fit;
use crate::methods::static_map::grf::{self, GrfConfig, GrfReport};
use crate::methods::static_map::mrf::{self, FitMode, MrfConfig};
use crate::methods::static_map::{StaticMethod, ogm};
use crate::output;
use crate::solver::{self, SolveReport};

/// What every run reads and maps onto (static and dynamic alike): the log, how it is read and
/// its sensor interpreted, and the grid.
#[derive(Debug, Clone, serde::Serialize)]
pub struct SourceConfig {
    /// The log (CARMEN text, `.gz`, `.fmlog` or a ROS bag).
    pub input: PathBuf,
    /// Cell side in metres.
    pub resolution: f64,
    /// `[min_x, min_y, max_x, max_y]` in metres, or `None` to fit the data.
    pub bounds: Option<[f64; 4]>,
    /// Margin added around fitted bounds, metres.
    pub margin: f64,
    /// Sensor interpretation.
    pub sensor: SensorConfig,
    /// Reader options (recorded: `eval --heldout` reads the log as the map did).
    pub read: ReadOptions,
    /// Force GPU tiles of at most this many cells (testing the tiling); `None`: the device's binding size.
    pub max_tile_cells: Option<u64>,
}

impl SourceConfig {
    /// For a simulated log: exactly the grid of its truth `g` (bounds shrunk by a hair so float
    /// rounding cannot add a row or column), and no-return beams clear their ray (the simulator's
    /// lidar-like sensor, docs/methods.md A.3).
    pub fn on_grid(input: impl Into<PathBuf>, g: &GridGeometry) -> Self {
        let (mx, my) = g.max_corner();
        let eps = g.resolution * 1e-3;
        let mut cfg = SourceConfig::new(input);
        cfg.resolution = g.resolution;
        cfg.bounds = Some([g.origin_x + eps, g.origin_y + eps, mx - eps, my - eps]);
        cfg.sensor.max_range_is_free = true;
        cfg
    }

    /// Defaults for `input`: 0.05 m, fitted bounds with a 1 m margin.
    pub fn new(input: impl Into<PathBuf>) -> Self {
        SourceConfig {
            input: input.into(),
            resolution: 0.05,
            bounds: None,
            margin: 1.0,
            sensor: SensorConfig::default(),
            read: ReadOptions::default(),
            max_tile_cells: None,
        }
    }
}

impl AsRef<SourceConfig> for SourceConfig {
    fn as_ref(&self) -> &SourceConfig {
        self
    }
}

impl AsRef<SourceConfig> for StaticConfig {
    fn as_ref(&self) -> &SourceConfig {
        &self.source
    }
}

/// Everything a static mapping run needs (the validated form of the CLI flags).
#[derive(Debug, Clone, serde::Serialize)]
pub struct StaticConfig {
    /// The log, its reading and sensor, the grid (flattened in `report.json`'s parameters).
    #[serde(flatten)]
    pub source: SourceConfig,
    /// Method.
    pub method: StaticMethod,
    /// Hold out every N-th scan (index % N == 0) for `eval --heldout`.
    pub holdout_every: Option<u32>,
    /// Inverse-sensor-model parameters (all methods: they define the log-odds observation).
    pub ogm: ogm::OgmParams,
    /// Parameters of `mrf-filter` and `mrf-predict`.
    pub mrf: MrfConfig,
    /// Parameters of `grf`.
    pub grf: GrfConfig,
    /// Count the fit's two scan parts ([`FitSplit`]) even when this run's method does not fit
    /// (the demo maps one run's counts with every method).
    #[serde(skip)]
    pub count_fit_parts: bool,
    /// `occupied_thresh` and `free_thresh` of the ROS export; `None`: [`Self::ros_thresholds`]'s
    /// defaults for the method.
    pub ros_occupied: Option<f64>,
    /// See `ros_occupied`.
    pub ros_free: Option<f64>,
}

impl StaticConfig {
    /// The parameters as `report.json` records them: the blocks of the method that ran (`mrf`
    /// for mrf-filter/mrf-predict, `grf` for grf, neither for ogm), not every method's.
    pub fn report_parameters(&self) -> serde_json::Value {
        let mut v = serde_json::to_value(self).unwrap_or_default();
        if let Some(o) = v.as_object_mut() {
            match self.method {
                StaticMethod::Ogm => {
                    o.remove("mrf");
                    o.remove("grf");
                }
                StaticMethod::MrfFilter | StaticMethod::MrfPredict => {
                    o.remove("grf");
                }
                StaticMethod::Grf => {
                    o.remove("mrf");
                }
            }
        }
        v
    }

    /// Does the run fit its method's hyperparameters (and so count its scans in two parts)?
    pub fn fits(&self) -> bool {
        self.count_fit_parts
            || match self.method {
                StaticMethod::Ogm => false,
                StaticMethod::MrfFilter | StaticMethod::MrfPredict => {
                    self.mrf.evidence == EvidenceModel::Bernoulli && self.mrf.fit == FitMode::Auto
                }
                StaticMethod::Grf => {
                    self.grf.evidence == EvidenceModel::Bernoulli && self.grf.fit == FitMode::Auto
                }
            }
    }

    /// Is the map calibrated (bernoulli evidence: `probability` is a posterior occupancy)?
    pub fn calibrated(&self) -> bool {
        match self.method {
            StaticMethod::Ogm => false,
            StaticMethod::MrfFilter | StaticMethod::MrfPredict => {
                self.mrf.evidence == EvidenceModel::Bernoulli
            }
            StaticMethod::Grf => self.grf.evidence == EvidenceModel::Bernoulli,
        }
    }

    /// The ROS export's `(occupied_thresh, free_thresh)`: those given, else map_saver's 0.65 and
    /// 0.196 for the classical maps and 0.5 and 0.196 for the calibrated ones
    /// ([`output::ros::ROS_OCCUPIED_THRESH_CALIBRATED`] says why).
    pub fn ros_thresholds(&self) -> (f64, f64) {
        (
            self.ros_occupied
                .unwrap_or_else(|| output::ros::default_occupied_thresh(self.calibrated())),
            self.ros_free.unwrap_or(output::ros::ROS_FREE_THRESH),
        )
    }

    /// Defaults for `input`: `ogm`, 0.05 m, fitted bounds with a 1 m margin.
    pub fn new(input: impl Into<PathBuf>) -> Self {
        StaticConfig {
            source: SourceConfig::new(input),
            method: StaticMethod::Ogm,
            holdout_every: None,
            ogm: ogm::OgmParams::default(),
            mrf: MrfConfig::default(),
            grf: GrfConfig::default(),
            count_fit_parts: false,
            ros_occupied: None,
            ros_free: None,
        }
    }

    /// For a simulated log: exactly the grid of its truth `g` (bounds shrunk by a hair so float
    /// rounding cannot add a row or column), and no-return beams clear their ray (the simulator's
    /// lidar-like sensor, docs/methods.md A.3).
    pub fn on_grid(input: impl Into<PathBuf>, g: &GridGeometry) -> Self {
        StaticConfig {
            source: SourceConfig::on_grid(input, g),
            ..StaticConfig::new(PathBuf::new())
        }
    }
}

/// Seconds per stage.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct Timings {
    /// Pass 1 (bounds and no-return detection).
    pub survey_s: f64,
    /// Allocating counters (and the GPU device, the first time).
    pub setup_s: f64,
    /// Pass 2: reading and preparing beams.
    pub prepare_s: f64,
    /// Pass 2: traversal kernel.
    pub traverse_s: f64,
    /// The method.
    pub method_s: f64,
    /// Writing outputs.
    pub write_s: f64,
}

/// The result of a static run.
#[derive(Clone)]
pub struct StaticRun {
    /// Output layers.
    pub layers: LayerSet,
    /// Evidence counts.
    pub counts: Counts,
    /// Pass-1 facts.
    pub survey: Survey,
    /// Pass-2 facts.
    pub accumulate: AccumulateReport,
    /// Stage timings.
    pub timings: Timings,
    /// "cpu" / "gpu".
    pub backend: &'static str,
    /// Adapter or CPU description.
    pub device: String,
    /// What the method did (solver report of the MRF methods, the GRF's counts).
    pub method_report: MethodReport,
    /// The counts of the fit's two parts (when the method fits its hyperparameters).
    pub fit_split: Option<FitSplit>,
}

pub use crate::methods::static_map::fit::FitSplit;

/// Fit a grid to survey bounds (plus margin) or use explicit bounds.
pub fn geometry_for(cfg: &impl AsRef<SourceConfig>, survey: &Survey) -> Result<GridGeometry> {
    let cfg = cfg.as_ref();
    let [x0, y0, x1, y1] = match cfg.bounds {
        Some(b) => b,
        None => {
            let b = survey.bounds;
            [
                b[0] - cfg.margin,
                b[1] - cfg.margin,
                b[2] + cfg.margin,
                b[3] + cfg.margin,
            ]
        }
    };
    GridGeometry::covering(x0, y0, x1, y1, cfg.resolution)
}

/// Validate the run-wide parameters and survey the log (pass 1); returns the survey and its seconds.
pub fn survey_for(cfg: &StaticConfig) -> Result<(Survey, f64)> {
    cfg.ogm.validate()?;
    survey_source(&cfg.source)
}

/// [`survey_for`] of any run (the dynamic ones have no inverse sensor model to validate).
pub fn survey_source(cfg: &SourceConfig) -> Result<(Survey, f64)> {
    if !(cfg.margin.is_finite() && cfg.margin >= 0.0) {
        return Err(Error::Param(format!(
            "--margin must be a non-negative number of metres, got {}",
            cfg.margin
        )));
    }
    let t = Instant::now();
    let source = evidence::LogSource {
        path: &cfg.input,
        read: &cfg.read,
        sensor: &cfg.sensor,
    };
    let survey = evidence::survey(&source)?;
    if cfg.bounds.is_none() && !survey.outlier_poses.is_empty() {
        let o = &survey.outlier_poses;
        let shown: Vec<String> = o.iter().take(5).map(|l| l.to_string()).collect();
        eprintln!(
            "warning: {}: {} scan(s) with a pose far outside all the others (line/record {}{}) \
             left out of the default bounds; pass --bounds to choose them",
            cfg.input.display(),
            o.len(),
            shown.join(", "),
            if o.len() > 5 { ", …" } else { "" }
        );
    }
    for w in &survey.stats.warnings {
        eprintln!("warning: {}: {w}", cfg.input.display());
    }
    if survey.stats.scans_without_pose > 0 {
        eprintln!(
            "warning: {}: {} scan(s) skipped: their stamps lie outside the poses' time span (no \
             transform to interpolate)",
            cfg.input.display(),
            survey.stats.scans_without_pose
        );
    }
    Ok((survey, t.elapsed().as_secs_f64()))
}

/// Bytes per cell a whole-grid static run holds at its peak, by method: measured with
/// `/usr/bin/time -v` on the Örebro log at 0.05 m (2.0 M cells; `--fit off`): `ogm` 110 MB,
/// `grf` 226 MB, `mrf-predict` 293 MB, i.e. ≈ 45, 105 and 140 B per cell above the binary's own
/// ≈ 20 MB — rounded up, and up again for the fit's two extra count layers.
fn bytes_per_cell(method: StaticMethod) -> u64 {
    match method {
        StaticMethod::Ogm => 64,
        StaticMethod::Grf => 160,
        StaticMethod::MrfFilter | StaticMethod::MrfPredict => 200,
    }
}

/// Refuse, before allocating, a whole-grid run that needs more memory than the machine has
/// available (`MemAvailable`; no check where it cannot be read), naming the bytes and the flags
/// that help — instead of dying in the allocator.
fn check_memory(cfg: &StaticConfig, geometry: &GridGeometry) -> Result<()> {
    let Some(avail) = crate::grid::available_memory() else {
        return Ok(());
    };
    let cells = geometry.len() as u64;
    let need = cells.saturating_mul(bytes_per_cell(cfg.method));
    if need <= avail {
        return Ok(());
    }
    let gib = |b: u64| b as f64 / (1u64 << 30) as f64;
    Err(Error::Grid(format!(
        "a {} × {} grid at {} m ({cells} cells) needs about {:.1} GiB for {}, {:.1} GiB are \
         available: choose --bounds or a coarser --resolution{}{}",
        geometry.width,
        geometry.height,
        geometry.resolution,
        gib(need),
        cfg.method.name(),
        gib(avail),
        if cfg.method.bands() {
            ", or --band-rows N (this method runs in row bands)"
        } else {
            ""
        },
        if cfg.source.bounds.is_none() {
            " (the default bounds cover every pose and return of the log)"
        } else {
            ""
        }
    )))
}

/// The evidence of a static run: the counts (and the fit's two parts when the run fits), the
/// pass-2 report and the timings so far.
pub struct Counted {
    /// The grid.
    pub geometry: GridGeometry,
    /// Counts of every scan used.
    pub counts: Counts,
    /// The fit's two parts (when the method fits).
    pub fit_split: Option<FitSplit>,
    /// Pass-2 facts.
    pub accumulate: AccumulateReport,
    /// Timings of the survey and pass 2.
    pub timings: Timings,
}

/// Count the evidence of `cfg` on the whole grid (pass 2, after [`survey_for`]).
pub fn count_static(
    cfg: &StaticConfig,
    backend: Backend,
    progress: &indicatif::ProgressBar,
    survey: &Survey,
    survey_s: f64,
) -> Result<Counted> {
    let mut timings = Timings {
        survey_s,
        ..Timings::default()
    };
    // Sigma points only where there is a pose covariance to integrate over (docs/methods.md I.6):
    // for a log without one they would only repeat every beam six times.
    let sensor = evidence::SensorConfig {
        pose_uncertainty: cfg.source.sensor.pose_uncertainty && survey.scans_with_pose_cov > 0,
        ..cfg.source.sensor.clone()
    };
    let source = evidence::LogSource {
        path: &cfg.source.input,
        read: &cfg.source.read,
        sensor: &sensor,
    };
    let geometry = geometry_for(cfg, survey)?;
    check_memory(cfg, &geometry)?;

    let weight = if sensor.pose_uncertainty {
        1.0 / evidence::POSE_SIGMA_POINTS as f64
    } else {
        1.0
    };
    // With a fit, the scans come in two parts (evidence::FitPart) counted apart; the map is made
    // from their sum, which is exactly the counts of all scans.
    let parts: &[Option<FitPart>] = if cfg.fits() {
        &[Some(FitPart::Train), Some(FitPart::Valid)]
    } else {
        &[None]
    };
    progress.set_length(survey.scans * parts.len() as u64);
    let mut counted = Vec::new();
    let mut accumulate: Option<AccumulateReport> = None;
    for &part in parts {
        let t = Instant::now();
        let mut acc = Accumulator::new(backend, geometry, cfg.source.max_tile_cells)?;
        timings.setup_s += t.elapsed().as_secs_f64();
        let rep = evidence::accumulate_part(
            &source,
            &survey.no_return,
            &geometry,
            cfg.holdout_every,
            part,
            &mut acc,
            progress,
        )?;
        timings.prepare_s += rep.prepare_s;
        let t = Instant::now();
        let mut counts = acc.finish()?;
        counts.weight = weight;
        timings.traverse_s += rep.traverse_s + t.elapsed().as_secs_f64();
        counted.push(counts);
        accumulate = Some(match accumulate {
            None => rep,
            Some(a) => AccumulateReport {
                scans_used: a.scans_used + rep.scans_used,
                scans_held_out: a.scans_held_out,
                beams_used: a.beams_used + rep.beams_used,
                readings_dropped: a.readings_dropped + rep.readings_dropped,
                prepare_s: a.prepare_s + rep.prepare_s,
                traverse_s: a.traverse_s + rep.traverse_s,
                tiles: a.tiles,
            },
        });
    }
    let accumulate = accumulate.expect("at least one part");
    let (counts, fit_split) = if counted.len() == 2 {
        let valid = counted.pop().expect("two parts");
        let train = counted.pop().expect("two parts");
        (train.plus(&valid)?, Some(FitSplit { train, valid }))
    } else {
        (counted.pop().expect("one part"), None)
    };

    Ok(Counted {
        geometry,
        counts,
        fit_split,
        accumulate,
        timings,
    })
}

/// Run the job on `backend`. `progress` is advanced once per scan of pass 2.
pub fn run_static(
    cfg: &StaticConfig,
    backend: Backend,
    progress: &indicatif::ProgressBar,
) -> Result<StaticRun> {
    let (survey, survey_s) = survey_for(cfg)?;
    run_static_surveyed(cfg, backend, progress, survey, survey_s)
}

/// [`run_static`] after [`survey_for`] (`map static` surveys first to choose between a whole-grid
/// and a banded run).
pub fn run_static_surveyed(
    cfg: &StaticConfig,
    backend: Backend,
    progress: &indicatif::ProgressBar,
    survey: Survey,
    survey_s: f64,
) -> Result<StaticRun> {
    let Counted {
        counts,
        fit_split,
        accumulate,
        mut timings,
        ..
    } = count_static(cfg, backend, progress, &survey, survey_s)?;
    // The method stage: its fits, Newton steps and local-map passes report on the run's bar
    // (crate::progress); until the first does, a spinner with the stage's name.
    let _attached = crate::progress::attach(progress);
    if cfg.method != StaticMethod::Ogm {
        crate::progress::stage(format!(
            "{}: {}",
            cfg.method.name(),
            if cfg.fits() {
                "fitting hyperparameters, then solving"
            } else {
                "solving"
            }
        ));
    }
    let t = Instant::now();
    let (layers, method_report) =
        apply_method(cfg.method, &counts, fit_split.as_ref(), cfg, backend)?;
    timings.method_s = t.elapsed().as_secs_f64();
    Ok(StaticRun {
        layers,
        counts,
        survey,
        accumulate,
        timings,
        backend: backend.name(),
        device: backend.device_name(),
        method_report,
        fit_split,
    })
}

/// Grids up to this many cells get the exact variance of `mrf-predict` (about 0.5 s at 40 000).
pub const VARIANCE_EXACT_CELLS: usize = mrf::VARIANCE_EXACT_CELLS;

/// What a method reports besides its layers (`report.json`: `solver`, `grf`).
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct MethodReport {
    /// The MRF methods' solver report.
    pub solve: Option<SolveReport>,
    /// The GRF method's counts and timings.
    pub grf: Option<GrfReport>,
    /// The calibrated MRF methods' parameters, Newton iteration and variance.
    pub calibrated: Option<mrf::CalibratedReport>,
}

/// The calibrated MRF method's parameters for the run on `counts`: μ₀ by the moment rule (unless
/// given) and, with `--fit auto`, the fitted β, λ and registration spread (needs the run's fit
/// split). Shared by the whole-grid run and `fieldmap plan`, which fixes them for every tile.
pub fn calibrated_config(
    method: StaticMethod,
    counts: &Counts,
    split: Option<&FitSplit>,
    cfg: &StaticConfig,
    backend: Backend,
) -> Result<(MrfConfig, Option<fit::FitReport>)> {
    cfg.ogm.validate()?;
    cfg.mrf.validate()?;
    let mut mcfg = cfg.mrf;
    if !mcfg.fixed.mu0 {
        mcfg.mu0 = prior_moments(&BeamCounts::from_counts(counts), 0.0).0;
    }
    let fit = match (mcfg.fit, split) {
        (FitMode::Auto, Some(split)) => {
            let (fitted, rep) = fit::fit_mrf(split, &mcfg, backend, cfg.source.max_tile_cells)?;
            mcfg = fitted;
            Some(rep)
        }
        (FitMode::Auto, None) => {
            return Err(Error::Param(format!(
                "{}: --fit auto needs the run's fit split (made by run_static when the \
         method fits); pass --fit off with explicit values instead",
                method.name()
            )));
        }
        (FitMode::Off, _) => None,
    };
    Ok((mcfg, fit))
}

/// The calibrated `grf`'s configuration for the run: with `--fit auto` (bernoulli evidence) the
/// fitted ℓ, `s_f²` and registration spread (needs the run's fit split), else as given. Shared by
/// the whole-grid run and `fieldmap plan`.
pub fn calibrated_grf_config(
    split: Option<&FitSplit>,
    cfg: &StaticConfig,
    backend: Backend,
) -> Result<(GrfConfig, Option<fit::FitReport>)> {
    let gcfg = cfg.grf;
    if gcfg.evidence != EvidenceModel::Bernoulli || gcfg.fit != FitMode::Auto {
        return Ok((gcfg, None));
    }
    let split = split.ok_or_else(|| {
        Error::Param(
            "grf: --fit auto needs the run's fit split; pass --fit off with explicit values \
             instead"
                .into(),
        )
    })?;
    let (c, rep) = fit::fit_grf(split, &gcfg, backend)?;
    Ok((c, Some(rep)))
}

/// Run `method` on evidence `counts`: the method step of a static run, shared by `map static` and
/// `demo` (which maps one simulation with every method from the same counts).
pub fn apply_method(
    method: StaticMethod,
    counts: &Counts,
    split: Option<&FitSplit>,
    cfg: &StaticConfig,
    backend: Backend,
) -> Result<(LayerSet, MethodReport)> {
    Ok(match method {
        StaticMethod::Ogm => (ogm::ogm(counts, &cfg.ogm)?, MethodReport::default()),
        StaticMethod::Grf => {
            cfg.ogm.validate()?;
            let (gcfg, fitted) = calibrated_grf_config(split, cfg, backend)?;
            let (layers, mut rep) = grf::grf(
                counts,
                &cfg.ogm,
                &gcfg,
                backend,
                &indicatif::ProgressBar::hidden(),
            )?;
            rep.fit = fitted;
            (
                layers,
                MethodReport {
                    grf: Some(rep),
                    ..MethodReport::default()
                },
            )
        }
        StaticMethod::MrfFilter | StaticMethod::MrfPredict
            if cfg.mrf.evidence == EvidenceModel::Bernoulli =>
        {
            let (mcfg, fit) = calibrated_config(method, counts, split, cfg, backend)?;
            crate::progress::stage(format!(
                "{}: the map (Newton on {} cells, β {:.3})",
                method.name(),
                counts.geometry.len(),
                mcfg.j
            ));
            let (layers, mut rep) = mrf::calibrated_map(
                counts,
                &mcfg,
                cfg.ogm.break_even(),
                backend,
                cfg.source.max_tile_cells,
            )?;
            rep.fit = fit;
            (
                layers,
                MethodReport {
                    calibrated: Some(rep),
                    ..MethodReport::default()
                },
            )
        }
        StaticMethod::MrfFilter | StaticMethod::MrfPredict => {
            cfg.ogm.validate()?;
            cfg.mrf.validate()?;
            let sys = if method == StaticMethod::MrfFilter {
                mrf::filter_system(counts, &cfg.ogm, &cfg.mrf)
            } else {
                mrf::predict_system(counts, &cfg.ogm, &cfg.mrf)
            };
            let (x, report) = solver::solve_on(
                backend,
                &sys,
                None,
                &cfg.mrf.solve,
                cfg.source.max_tile_cells,
            )?;
            // The marginal posterior variance diag(H⁻¹) (D.2): exact through a sparse Cholesky and
            // selected inversion on small grids, the windowed approximation (a lower bound with a
            // measured error, see solver::variance) on large ones. The filter's is a constant (C.5).
            let variance = if method == StaticMethod::MrfPredict {
                Some(mrf::posterior_variance(
                    &sys,
                    solver::variance::DEFAULT_LOCAL_RADIUS,
                )?)
            } else {
                None
            };
            (
                mrf::layers(counts, &x, variance.as_deref()),
                MethodReport {
                    solve: Some(report),
                    ..MethodReport::default()
                },
            )
        }
    })
}

/// Write `map.exr`, `probability.png`, `map.pgm` + `map.yaml` and, last, `report.json` into `dir`.
/// Each file is written to a temporary name and renamed, so a failed run leaves no half-written file.
pub fn write_static_outputs(
    dir: &Path,
    cfg: &StaticConfig,
    run: &mut StaticRun,
    extra: serde_json::Value,
) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let t = Instant::now();
    let g = run.layers.geometry;
    let prob = run
        .layers
        .get("probability")
        .ok_or_else(|| Error::Param("method produced no probability layer".into()))?;
    let observed = run
        .layers
        .get("observed")
        .ok_or_else(|| Error::Param("method produced no observed layer".into()))?;
    output::exr::write_exr(&dir.join("map.exr"), &run.layers)?;
    let everywhere;
    let shown = if cfg.method.estimates_every_cell() {
        everywhere = vec![1.0f32; prob.len()];
        &everywhere[..]
    } else {
        observed
    };
    output::png::write_probability_png(&dir.join("probability.png"), &g, prob, shown)?;
    if let Some(var) = run.layers.get("variance") {
        let max = var
            .iter()
            .copied()
            .filter(|v| v.is_finite())
            .fold(f32::MIN_POSITIVE, f32::max);
        let scale = output::png::ColorScale::Viridis {
            min: 0.0,
            max,
            log: false,
        };
        output::png::write_layer_png(&dir.join("variance.png"), &g, var, scale)?;
    }
    let (ros_occupied, ros_free) = cfg.ros_thresholds();
    output::ros::write_ros_map(dir, "map", &g, prob, observed, ros_occupied, ros_free)?;
    run.timings.write_s = t.elapsed().as_secs_f64();
    let observed_cells = observed.iter().filter(|&&o| o > 0.0).count() as u64;
    let cell_visits = run.counts.hits.iter().map(|&v| v as u64).sum::<u64>()
        + run.counts.misses.iter().map(|&v| v as u64).sum::<u64>();
    let body = StaticReport::new(
        cfg,
        &run.survey,
        &run.accumulate,
        &g,
        observed_cells,
        cell_visits,
        StaticDetail::Whole {
            counts_weight: run.counts.weight,
            timings_s: &run.timings,
            solver: run.method_report.solve.as_ref(),
            grf: run.method_report.grf.as_ref(),
            calibrated: run.method_report.calibrated.as_ref(),
            extra,
        },
    );
    let backend = output::report::BackendRecord {
        used: run.backend,
        device: run.device.clone(),
        tiles: Some(run.accumulate.tiles),
    };
    body.into_run_report(cfg, &run.survey, g, backend)
        .write(dir)
}

/// A static run's own fields in `report.json` ([`output::report::RunReport`]'s `run`).
#[derive(Debug, serde::Serialize)]
pub struct StaticReport<'a> {
    /// The method.
    pub method: StaticMethod,
    /// Its parameters ([`StaticConfig::report_parameters`]).
    pub parameters: serde_json::Value,
    /// Cells: all, observed.
    pub cells: CellCounts,
    /// The ROS export's thresholds.
    pub ros: RosThresholds,
    /// The sensor rule: the no-return value and how it was found, and the configuration.
    pub sensor: SensorRecord<'a>,
    /// The reader's counts (messages skipped by type, malformed records).
    pub read_stats: &'a crate::log::ReadStats,
    /// Scans read.
    pub scans_read: u64,
    /// Scans integrated.
    pub scans_used: u64,
    /// Scans held out.
    pub scans_held_out: u64,
    /// Beams integrated.
    pub beams_used: u64,
    /// Readings dropped (NaN, negative, beyond range).
    pub readings_dropped: u64,
    /// Σ hits + misses.
    pub cell_visits: u64,
    /// What a whole-grid or a banded run adds.
    #[serde(flatten)]
    pub detail: StaticDetail<'a>,
}

/// Cells of a map.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct CellCounts {
    /// All.
    pub total: u64,
    /// With at least one hit or miss.
    pub observed: u64,
}

/// The ROS export's `occupied_thresh` and `free_thresh`.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct RosThresholds {
    /// Above it: occupied.
    pub occupied_thresh: f64,
    /// Below it: free.
    pub free_thresh: f64,
}

/// The sensor rule of a run.
#[derive(Debug, serde::Serialize)]
pub struct SensorRecord<'a> {
    /// The no-return value and how it was found.
    pub no_return: &'a crate::evidence::NoReturn,
    /// The sensor configuration.
    pub config: &'a crate::evidence::SensorConfig,
}

/// The fields only a whole-grid or only a banded (or merged tile) run has.
#[derive(Debug, serde::Serialize)]
#[serde(untagged)]
pub enum StaticDetail<'a> {
    /// A whole-grid run.
    Whole {
        /// The counts' weight (summed evidence: 1).
        counts_weight: f64,
        /// Seconds per stage.
        timings_s: &'a Timings,
        /// The MRF methods' solver.
        solver: Option<&'a SolveReport>,
        /// The GRF method's counts and timings.
        grf: Option<&'a GrfReport>,
        /// The calibrated methods' parameters, Newton iteration and variance.
        calibrated: Option<&'a mrf::CalibratedReport>,
        /// What the caller adds (demo truth, experiment rows; `null`: nothing).
        extra: serde_json::Value,
    },
    /// A banded run, or a tile job's merge.
    Banded {
        /// The preview and its scale.
        preview: Preview,
        /// Bands, solver figures, timings.
        banded: &'a crate::banded::BandedReport,
        /// A tile job's figures (`None`: a banded run).
        #[serde(skip_serializing_if = "Option::is_none")]
        tiled: Option<serde_json::Value>,
    },
}

/// A banded run's preview picture.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Preview {
    /// Its file name.
    pub file: &'static str,
    /// Map cells per preview pixel side.
    pub cells_per_pixel_side: u32,
}

impl<'a> StaticReport<'a> {
    /// The fields of `cfg`'s run over `survey` and the beams `acc`.
    pub fn new(
        cfg: &'a StaticConfig,
        survey: &'a Survey,
        acc: &AccumulateReport,
        geometry: &GridGeometry,
        observed_cells: u64,
        cell_visits: u64,
        detail: StaticDetail<'a>,
    ) -> Self {
        let (occupied_thresh, free_thresh) = cfg.ros_thresholds();
        StaticReport {
            method: cfg.method,
            parameters: cfg.report_parameters(),
            cells: CellCounts {
                total: geometry.len() as u64,
                observed: observed_cells,
            },
            ros: RosThresholds {
                occupied_thresh,
                free_thresh,
            },
            sensor: SensorRecord {
                no_return: &survey.no_return,
                config: &cfg.source.sensor,
            },
            read_stats: &survey.stats,
            scans_read: survey.scans,
            scans_used: acc.scans_used,
            scans_held_out: acc.scans_held_out,
            beams_used: acc.beams_used,
            readings_dropped: acc.readings_dropped,
            cell_visits,
            detail,
        }
    }

    /// The whole report: this run's input (`cfg.input`, its format from `survey`), grid and
    /// backend, then these fields.
    pub fn into_run_report(
        self,
        cfg: &StaticConfig,
        survey: &Survey,
        geometry: GridGeometry,
        backend: output::report::BackendRecord,
    ) -> output::report::RunReport<Self> {
        output::report::RunReport::new(
            vec![output::report::InputRecord::read(
                &cfg.source.input,
                &survey.stats.format,
            )],
            geometry,
            backend,
            self,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ros_thresholds_are_the_conventions_for_classical_maps_and_one_half_for_calibrated_ones() {
        let mut cfg = StaticConfig::new("log");
        assert_eq!(cfg.ros_thresholds(), (0.65, 0.196), "ogm: map_saver's");
        for method in [
            StaticMethod::MrfFilter,
            StaticMethod::MrfPredict,
            StaticMethod::Grf,
        ] {
            cfg.method = method;
            assert_eq!(cfg.ros_thresholds(), (0.5, 0.196), "{method:?} bernoulli");
        }
        cfg.grf.evidence = EvidenceModel::Summed;
        assert_eq!(cfg.ros_thresholds(), (0.65, 0.196), "grf summed");
        cfg.method = StaticMethod::MrfPredict;
        cfg.mrf.evidence = EvidenceModel::Summed;
        assert_eq!(cfg.ros_thresholds(), (0.65, 0.196), "mrf summed");
        cfg.ros_occupied = Some(0.8);
        cfg.ros_free = Some(0.1);
        assert_eq!(cfg.ros_thresholds(), (0.8, 0.1), "given values win");
    }
}
