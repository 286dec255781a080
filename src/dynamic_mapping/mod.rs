//! The dynamic mapping job end to end (the twin of [`crate::mapping`] for `map dynamic`): survey
//! the log, count the per-step evidence in bands of rows, code the sequences, fit the method
//! ([`crate::methods::dynamic::fit`]) and write the outputs. The method layer sees sequences only;
//! reading the log happens here.

pub mod detection;
pub mod experiment;

use std::path::Path;
use std::time::Instant;

use crate::error::{Error, Result};
use crate::evidence::Backend;
use crate::evidence::steps::{self, StepCounts};
use crate::grid::{GridGeometry, LayerSet, RowBand};
use crate::mapping::{StaticConfig, geometry_for, survey_for, survey_source};
use crate::methods::dynamic::emission::CountEmission;
use crate::methods::dynamic::hmm::{self, EmReport};
use crate::methods::dynamic::sequence::{Sequences, Step};
use crate::methods::dynamic::{DynamicConfig, DynamicMethod, DynamicRun, emission, fit, hmm_grf};
use crate::output;
use crate::output::png::ColorScale;

/// Build the sequences of `cfg` and fit the method.
pub fn run_dynamic(
    cfg: &DynamicConfig,
    backend: Backend,
    progress: &indicatif::ProgressBar,
) -> Result<DynamicRun> {
    let t = Instant::now();
    let plan = dynamic_bands(cfg)?;
    check_memory(cfg, &plan.geometry, plan.steps, plan.band_cells)?;
    let whole_emission = whole_grid_emission(cfg, backend, &plan, progress)?;
    let banded = plan.bands.len() > 1;
    if banded && cfg.method == DynamicMethod::HmmGrf {
        return run_hmm_grf_banded(cfg, backend, &plan, whole_emission.as_ref(), t, progress);
    }
    let mut layers: Option<LayerSet> = None;
    let (mut em, mut sequences_s) = (EmReport::default(), t.elapsed().as_secs_f64());
    let mut mrf_reports = Vec::new();
    let mut grf_reports = Vec::new();
    let mut last = None;
    let mut emission_used = None;
    let mut priors = Vec::new();
    let mut selection = hmm::Selection::default();
    // From the south (row 0) up: the bands' cells in the whole grid's order.
    for &band in &plan.bands {
        let f = fit_band(cfg, backend, &plan, band, whole_emission.as_ref(), progress)?;
        sequences_s += f.sequences_s;
        priors.push(f.prior_dynamic);
        mrf_reports.extend(f.mrf);
        grf_reports.extend(f.grf);
        let whole = layers.get_or_insert_with(|| empty_layers(plan.geometry, &f.layers));
        place_band(whole, band, &f.layers);
        em.merge(&f.em);
        if banded {
            selection.extend(&f.selection);
        }
        emission_used.get_or_insert(f.emission);
        last = Some(f.sequences);
    }
    let mut layers = layers.expect("at least one band");
    if banded && cfg.hmm.prior_dynamic.is_none() {
        // The prior share of dynamic cells of the whole grid, as one band of every cell fits it.
        let prior = selection.fit_prior();
        reselect(&mut layers, &selection, prior, cfg.hmm.p_dynamic_threshold);
        priors = vec![prior; plan.bands.len()];
    }
    let sequences = last.expect("at least one band");
    Ok(DynamicRun {
        steps: sequences.stats(),
        sequences: Some(sequences),
        layers,
        em,
        sequences_s,
        emission: emission_used.expect("at least one band"),
        prior_dynamic: priors,
        bands: plan.bands.len(),
        mrf: mrf_reports,
        grf: grf_reports,
    })
}

/// `hmm-grf` in bands of rows: EM band by band (step 1, cell by cell), the GRF step on the whole
/// grid's training values (what couples cells across local maps; it holds ~90 B per cell beside the
/// layers, [`HMM_GRF_BYTES_PER_CELL`], not the codes), then each band counted again for the chain's log-likelihood at the GRF's parameters
/// and its layers (a second pass over the log per band). Every stage sees what the whole-grid run
/// sees, so the map is the same bit for bit (tested).
fn run_hmm_grf_banded(
    cfg: &DynamicConfig,
    backend: Backend,
    plan: &DynamicBands,
    emission: Option<&emission::EmissionReport>,
    clock: Instant,
    progress: &indicatif::ProgressBar,
) -> Result<DynamicRun> {
    cfg.grf.validate()?;
    let mut sequences_s = clock.elapsed().as_secs_f64();
    let band_seqs = |band| band_sequences(cfg, backend, plan, band, emission, progress);
    let t_method = Instant::now();
    let n = plan.geometry.len();
    let (mut cells, mut counts) = (Vec::with_capacity(n), Vec::with_capacity(n));
    let mut em = EmReport::default();
    let (mut em_s, mut counts_s) = (0.0, 0.0);
    let mut emission_used = None;
    for &band in &plan.bands {
        let (seqs, e, s) = band_seqs(band)?;
        sequences_s += s;
        let st = hmm_grf::em_stage(&seqs, &cfg.hmm, backend, progress)?;
        cells.extend(st.cells);
        counts.extend(st.counts);
        em.merge(&st.report);
        em_s += st.em_s;
        counts_s += st.counts_s;
        emission_used.get_or_insert(e);
    }
    let (var, u, v) = hmm_grf::grf_stage(&plan.geometry, &mut cells, &counts, &cfg.grf, backend)?;
    drop(counts);
    let w = plan.geometry.width as usize;
    let mut layers: Option<LayerSet> = None;
    let mut selection = hmm::Selection::default();
    let mut last = None;
    for &band in &plan.bands {
        let (seqs, _, s) = band_seqs(band)?;
        sequences_s += s;
        let r = band.row0 as usize * w..(band.row0 + band.rows) as usize * w;
        hmm_grf::loglik_stage(&seqs, &mut cells[r.clone()]);
        let (mut part, _, sel) = hmm::layers(&seqs, &cells[r.clone()], &cfg.hmm, true);
        part.push(hmm_grf::U_VAR, var.u[r.clone()].to_vec());
        part.push(hmm_grf::V_VAR, var.v[r].to_vec());
        let whole = layers.get_or_insert_with(|| empty_layers(plan.geometry, &part));
        place_band(whole, band, &part);
        selection.extend(&sel);
        last = Some(seqs);
    }
    let mut layers = layers.expect("at least one band");
    let prior = cfg
        .hmm
        .prior_dynamic
        .unwrap_or_else(|| selection.fit_prior());
    reselect(&mut layers, &selection, prior, cfg.hmm.p_dynamic_threshold);
    let seconds = t_method.elapsed().as_secs_f64();
    let sequences = last.expect("at least one band");
    let report = hmm_grf::HmmGrfReport {
        u,
        v,
        em_s,
        counts_s,
        seconds,
        em: em.clone(),
    };
    Ok(DynamicRun {
        steps: sequences.stats(),
        sequences: Some(sequences),
        layers,
        // EM covers step 1; its time here is the whole method's, as for one band.
        em: EmReport {
            em_s: seconds,
            ..em
        },
        sequences_s,
        emission: emission_used.expect("at least one band"),
        prior_dynamic: vec![prior; plan.bands.len()],
        bands: plan.bands.len(),
        mrf: Vec::new(),
        grf: vec![report],
    })
}

/// Replace the `p_dynamic` and `class` layers of `layers` (a whole grid's) by those of
/// `selection` (the whole grid's cells) at prior share `prior`: a banded run's model selection at
/// the prior fitted to every band.
pub fn reselect(layers: &mut LayerSet, selection: &hmm::Selection, prior: f64, threshold: f64) {
    let (pd, class) = selection.classes(prior, threshold);
    for l in &mut layers.layers {
        match l.name.as_str() {
            "p_dynamic" => l.data.copy_from_slice(&pd),
            "class" => l.data.copy_from_slice(&class),
            _ => {}
        }
    }
}

/// The banding of a dynamic run: the log's survey, the grid and the bands of rows its codes
/// budget allows (one band: all cells at once).
pub struct DynamicBands {
    /// The log's survey.
    pub survey: crate::evidence::Survey,
    /// The whole grid.
    pub geometry: GridGeometry,
    /// The log's time steps.
    pub steps: u64,
    /// Cells per band.
    pub band_cells: u64,
    /// The bands, from row 0 (south) up.
    pub bands: Vec<RowBand>,
}

/// The bands of `cfg`: counts take 2 B per cell-step and codes 1 B while both are held; past the
/// budget, cells are processed in bands of rows, each with its own pass over the log (the
/// layers, ~28 B per cell, are kept whole). Refuses to band the methods that couple cells.
pub fn dynamic_bands(cfg: &DynamicConfig) -> Result<DynamicBands> {
    cfg.hmm.validate()?;
    let (survey, _) = survey_source(&cfg.source)?;
    let geometry = geometry_for(&cfg.source, &survey)?;
    let steps = steps::count_steps(&cfg.source.input, &cfg.source.read, cfg.step)?;
    let band_cells = (cfg.codes_budget_bytes.unwrap_or(CODES_BUDGET_BYTES)
        / (BYTES_PER_CELL_STEP * steps.max(1)))
    .max(geometry.width as u64);
    let bands = crate::grid::row_bands(&geometry, band_cells);
    if let Some(what) = couples(cfg.method)
        && bands.len() > 1
    {
        return Err(Error::Param(format!(
            "{what} and cannot run in bands of rows: its {} × {steps} codes need more than \
             --codes-budget-mib allows",
            geometry.len()
        )));
    }
    Ok(DynamicBands {
        survey,
        geometry,
        steps,
        band_cells,
        bands,
    })
}

/// Why `method` cannot run in bands of rows (`None`: it can, cell by cell).
pub fn couples(method: DynamicMethod) -> Option<&'static str> {
    match method {
        DynamicMethod::Hmm => None,
        DynamicMethod::HmmMrf => Some("hmm-mrf couples every cell"),
        // The GRF step runs on the whole grid's training values between two passes over the
        // bands (`run_hmm_grf_banded`).
        DynamicMethod::HmmGrf => None,
    }
}

/// What one band of rows gave.
pub struct BandFit {
    /// The band's layers.
    pub layers: LayerSet,
    /// EM's report.
    pub em: EmReport,
    /// The emission used (fitted on this band's counts unless fixed).
    pub emission: emission::EmissionReport,
    /// The prior share of dynamic cells used (fitted on this band's cells unless given).
    pub prior_dynamic: f64,
    /// What the model selection needs per cell of the band.
    pub selection: hmm::Selection,
    /// `hmm-mrf`: MAP-EM's report.
    pub mrf: Option<crate::methods::dynamic::hmm_mrf::HmmMrfReport>,
    /// `hmm-grf`: the GRF step's report.
    pub grf: Option<hmm_grf::HmmGrfReport>,
    /// The band's sequences.
    pub sequences: Sequences,
    /// Seconds counting and coding them (the emission's fit included).
    pub sequences_s: f64,
}

/// One band's per-step counts: a pass over the log for its rows.
fn band_counts(
    cfg: &DynamicConfig,
    backend: Backend,
    plan: &DynamicBands,
    band: RowBand,
    progress: &indicatif::ProgressBar,
) -> Result<StepCounts> {
    let counts = steps::step_counts(
        &cfg.source.input,
        &cfg.source.read,
        &cfg.source.sensor,
        cfg.source.max_tile_cells,
        cfg.step,
        backend,
        progress,
        &plan.survey,
        plan.geometry,
        band,
    );
    progress.reset();
    counts
}

/// One band's sequences coded with `emission` (`None`: the one `--emission` chooses on the band's
/// counts), the emission used and the seconds counting and coding took.
pub fn band_sequences(
    cfg: &DynamicConfig,
    backend: Backend,
    plan: &DynamicBands,
    band: RowBand,
    emission: Option<&emission::EmissionReport>,
    progress: &indicatif::ProgressBar,
) -> Result<(Sequences, emission::EmissionReport, f64)> {
    let t = Instant::now();
    let counts = band_counts(cfg, backend, plan, band, progress)?;
    let e = match emission {
        Some(e) => e.clone(),
        None => emission::choose(cfg.emission, &counts)?,
    };
    let seqs = Sequences::from_counts(&counts, &e.emission);
    Ok((seqs, e, t.elapsed().as_secs_f64()))
}

/// Count, code and fit one band of `plan` with `emission` (a banded run's
/// [`whole_grid_emission`], or `None`: the band chooses it by `--emission`, as a run of one band
/// does). Its `p_dynamic` and `class` are at the band's own prior share of dynamic cells until
/// [`reselect`] puts them at the whole grid's.
pub fn fit_band(
    cfg: &DynamicConfig,
    backend: Backend,
    plan: &DynamicBands,
    band: RowBand,
    emission: Option<&emission::EmissionReport>,
    progress: &indicatif::ProgressBar,
) -> Result<BandFit> {
    let (seqs, em_choice, sequences_s) =
        band_sequences(cfg, backend, plan, band, emission, progress)?;
    let f = fit(&seqs, cfg, backend, &[], progress)?;
    Ok(BandFit {
        layers: f.layers,
        em: f.em,
        emission: em_choice,
        prior_dynamic: f.prior_dynamic,
        selection: f.selection,
        mrf: f.mrf,
        grf: f.grf,
        sequences: seqs,
        sequences_s,
    })
}

/// The emission of a banded run with `--emission auto`, fitted to the whole grid's counts band by
/// band: the histogram of hit/miss pairs summed over the bands (one pass over the log each), then
/// the cells [`emission::fit`] samples, from each band in turn (a second pass). The same emission,
/// bit for bit, as [`emission::fit`] of the whole grid's counts at once (tested), where fitting it
/// on one band would fit that band's part of the map (a sparse southern band fitted
/// q_free 0.22, κ 1 on the simulated scene). `None` for one band (the band's own fit is the whole
/// grid's) or a given emission. Costs two more passes over the log per band.
pub fn whole_grid_emission(
    cfg: &DynamicConfig,
    backend: Backend,
    plan: &DynamicBands,
    progress: &indicatif::ProgressBar,
) -> Result<Option<emission::EmissionReport>> {
    if plan.bands.len() < 2 || cfg.emission != emission::EmissionChoice::Auto {
        return Ok(None);
    }
    let t = Instant::now();
    let counts_of = |band| band_counts(cfg, backend, plan, band, progress);
    let mut hist = Vec::new();
    let mut weight = 1.0;
    for &band in &plan.bands {
        let counts = counts_of(band)?;
        weight = counts.weight;
        emission::merge_histograms(&mut hist, &emission::histogram(&counts));
    }
    emission::check_fittable(&hist)?;
    let probe = emission::PairTables::new(&hist, weight, None);
    let stride = emission::sample_stride(&hist, plan.geometry.len());
    let w = plan.geometry.width as usize;
    let mut cells = Vec::new();
    for &band in &plan.bands {
        let counts = counts_of(band)?;
        cells.extend(emission::sample_cells(
            &counts,
            &probe,
            stride,
            band.row0 as usize * w,
        ));
    }
    Ok(Some(emission::fit_sampled(&hist, weight, &cells, t)))
}

/// Whole-grid layers named as `part`'s, every cell NaN.
pub fn empty_layers(geometry: GridGeometry, part: &LayerSet) -> LayerSet {
    let mut set = LayerSet::new(geometry);
    for l in &part.layers {
        set.push(&l.name, vec![f32::NAN; geometry.len()]);
    }
    set
}

/// Copy the layers of `band` (`part`, in `whole`'s layer order) into `whole`.
pub fn place_band(whole: &mut LayerSet, band: RowBand, part: &LayerSet) {
    let offset = band.row0 as usize * whole.geometry.width as usize;
    for (w, p) in whole.layers.iter_mut().zip(&part.layers) {
        w.data[offset..offset + p.data.len()].copy_from_slice(&p.data);
    }
}

/// Counts and codes held in memory at once by default: 2 GiB.
pub const CODES_BUDGET_BYTES: u64 = 2 << 30;

/// Bytes per cell a run holds whatever the banding: the output layers (9 × f32), the EM state
/// (32 B), the model-selection log-likelihoods and observation counts (12 B), the layers' copy
/// while they are written (a margin: 36 B), and a banded run's model-selection record of every
/// cell (18 B, [`hmm::Selection`]).
pub const BYTES_PER_CELL: u64 = 134;

/// What `hmm-grf` holds per cell beyond [`BYTES_PER_CELL`] for its GRF step on the whole grid:
/// the expected counts (24 B), the two variances (8 B) and the step's training values (24 B).
pub const HMM_GRF_BYTES_PER_CELL: u64 = 56;

/// Refuse, before allocating, a run that needs more memory than the machine has available
/// (`/proc/meminfo`'s `MemAvailable`; no check where it cannot be read): the whole-grid layers
/// ([`BYTES_PER_CELL`]) plus one band's counts and codes. The error names the grid, the bytes and
/// the flags that help.
fn check_memory(
    cfg: &DynamicConfig,
    geometry: &GridGeometry,
    steps: u64,
    band_cells: u64,
) -> Result<()> {
    let cells = geometry.len() as u64;
    let per_cell = BYTES_PER_CELL
        + if cfg.method == DynamicMethod::HmmGrf {
            HMM_GRF_BYTES_PER_CELL
        } else {
            0
        };
    let need = cells.saturating_mul(per_cell).saturating_add(
        band_cells
            .min(cells)
            .saturating_mul(BYTES_PER_CELL_STEP * steps),
    );
    let Some(avail) = crate::grid::available_memory() else {
        return Ok(());
    };
    if need <= avail {
        return Ok(());
    }
    let gib = |b: u64| b as f64 / (1u64 << 30) as f64;
    Err(Error::Grid(format!(
        "{}: a {} × {} grid at {} m ({} cells, {steps} steps) needs about {:.1} GiB, {:.1} GiB \
         are available: choose --bounds, a coarser --resolution or a longer --step{}",
        cfg.source.input.display(),
        geometry.width,
        geometry.height,
        geometry.resolution,
        cells,
        gib(need),
        gib(avail),
        if cfg.source.bounds.is_none() {
            " (the default bounds cover every pose and return of the log)"
        } else {
            ""
        }
    )))
}

/// Bytes per cell-step while a band's counts (2 B) are coded (1 B).
pub const BYTES_PER_CELL_STEP: u64 = 3;

/// Class colours of `class.png`, indexed by code: unobserved blue-grey (as in every preview), static
/// free white, static occupied black, dynamic orange.
pub const CLASS_RGB: [[u8; 3]; 4] = [
    output::png::UNKNOWN_RGB,
    [255, 255, 255],
    [0, 0, 0],
    [230, 120, 20],
];

/// Write `map.exr` (every layer), the previews (`p01.png`, `p10.png`, `occupancy.png`, `p_dynamic.png`,
/// `expected_duration.png` on a log scale, `observations.png`, `class.png` with a legend, and for
/// `hmm-grf` `logit_p01_var.png`, `logit_p10_var.png`) and `report.json` into `dir`, each atomically.
pub fn write_dynamic_outputs(
    dir: &Path,
    cfg: &DynamicConfig,
    run: &DynamicRun,
    backend: Backend,
    extra: serde_json::Value,
) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let t = Instant::now();
    let set = &run.layers;
    let g = set.geometry;
    let layer = |name: &str| {
        set.get(name)
            .ok_or_else(|| Error::Param(format!("the method produced no {name} layer")))
    };
    output::exr::write_exr(&dir.join("map.exr"), set)?;
    let unit = ColorScale::Viridis {
        min: 0.0,
        max: 1.0,
        log: false,
    };
    for name in ["p01", "p10", "occupancy", "p_dynamic"] {
        output::png::write_layer_png(&dir.join(format!("{name}.png")), &g, layer(name)?, unit)?;
    }
    // Durations span from 1 step to "forever" (static cells): log scale clipped at 10·ζ (F.5).
    let zeta = run.steps.n_steps.max(2) as f32;
    let dur: Vec<f32> = layer("expected_duration")?
        .iter()
        .map(|&d| {
            if d.is_nan() {
                d
            } else {
                d.clamp(1.0, 10.0 * zeta)
            }
        })
        .collect();
    output::png::write_layer_png(
        &dir.join("expected_duration.png"),
        &g,
        &dur,
        ColorScale::Viridis {
            min: 1.0,
            max: 10.0 * zeta,
            log: true,
        },
    )?;
    // hmm-grf's posterior variances of the log-odds maps: 0 to the largest (at most s_f² where
    // nothing is known).
    for name in [hmm_grf::U_VAR, hmm_grf::V_VAR] {
        if let Some(v) = set.get(name) {
            let max = v
                .iter()
                .copied()
                .filter(|x| x.is_finite())
                .fold(1e-6f32, f32::max);
            output::png::write_layer_png(
                &dir.join(format!("{name}.png")),
                &g,
                v,
                ColorScale::Viridis {
                    min: 0.0,
                    max,
                    log: false,
                },
            )?;
        }
    }
    let obs = layer("observations")?;
    let obs_max = obs.iter().copied().fold(1.0f32, f32::max);
    output::png::write_layer_png(
        &dir.join("observations.png"),
        &g,
        obs,
        ColorScale::Viridis {
            min: 0.0,
            max: obs_max,
            log: false,
        },
    )?;
    let classes: Vec<u8> = layer("class")?.iter().map(|&c| c as u8).collect();
    let legend: Vec<(&str, [u8; 3])> = hmm::class::NAMES
        .iter()
        .zip(CLASS_RGB)
        .map(|(n, c)| (*n, c))
        .collect();
    output::png::write_class_png(&dir.join("class.png"), &g, &classes, &CLASS_RGB, &legend)?;
    let mut counts = [0u64; 4];
    for &c in &classes {
        counts[(c as usize).min(3)] += 1;
    }
    let write_s = t.elapsed().as_secs_f64();
    let body = DynamicReport {
        method: cfg.method,
        parameters: cfg,
        steps: StepsRecord {
            count: run.steps.n_steps,
            step: cfg.step,
            scans_per_step: &run.steps.scans_per_step,
            scans_out_of_order: run.steps.scans_out_of_order,
        },
        beams_used: run.steps.beams,
        bands: run.bands,
        duration_threshold_steps: cfg.hmm.duration_threshold(run.steps.n_steps),
        classes: hmm::class::NAMES
            .iter()
            .zip(counts)
            .map(|(n, c)| (*n, c))
            .collect(),
        em: &run.em,
        emission: &run.emission,
        prior_dynamic: &run.prior_dynamic,
        hmm_mrf: &run.mrf,
        hmm_grf: &run.grf,
        timings_s: DynamicTimings {
            sequences: run.sequences_s,
            em: run.em.em_s,
            write: write_s,
        },
        extra,
    };
    let input = output::report::InputRecord {
        path: cfg.source.input.clone(),
        bytes: None,
        format: None,
    };
    let backend = output::report::BackendRecord {
        used: backend.name(),
        device: backend.device_name(),
        tiles: None,
    };
    output::report::RunReport::new(vec![input], g, backend, body).write(dir)
}

/// A dynamic run's own fields in `report.json` ([`output::report::RunReport`]'s `run`).
#[derive(Debug, serde::Serialize)]
pub struct DynamicReport<'a> {
    /// The method.
    pub method: DynamicMethod,
    /// Its configuration.
    pub parameters: &'a DynamicConfig,
    /// The time steps.
    pub steps: StepsRecord<'a>,
    /// Beams traversed.
    pub beams_used: u64,
    /// Bands of rows the cells were processed in.
    pub bands: usize,
    /// Expected duration (steps) below which a cell the priors predicted is classed dynamic.
    pub duration_threshold_steps: f64,
    /// Cells per class.
    pub classes: std::collections::BTreeMap<&'static str, u64>,
    /// EM's report.
    pub em: &'a EmReport,
    /// The emission and how it was chosen.
    pub emission: &'a emission::EmissionReport,
    /// The prior share of dynamic cells, per band.
    pub prior_dynamic: &'a [f64],
    /// `hmm-mrf`: MAP-EM's report per band.
    pub hmm_mrf: &'a [crate::methods::dynamic::hmm_mrf::HmmMrfReport],
    /// `hmm-grf`: the GRF step's report per band.
    pub hmm_grf: &'a [hmm_grf::HmmGrfReport],
    /// Seconds per stage.
    pub timings_s: DynamicTimings,
    /// What the caller adds (a tile job's `tiled`, experiment rows; `null`: nothing).
    pub extra: serde_json::Value,
}

/// A dynamic run's time steps in its report.
#[derive(Debug, serde::Serialize)]
pub struct StepsRecord<'a> {
    /// Steps.
    pub count: u32,
    /// Their length.
    pub step: Step,
    /// Scans per step.
    pub scans_per_step: &'a [u32],
    /// Scans whose timestamp went backwards.
    pub scans_out_of_order: u64,
}

/// A dynamic run's seconds per stage.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct DynamicTimings {
    /// Counting and coding the sequences.
    pub sequences: f64,
    /// EM (and the priors').
    pub em: f64,
    /// Writing the outputs.
    pub write: f64,
}

/// Count the beams of `cfg.input` per step and code them under `emission` (every row of the grid
/// `cfg` describes): the sequences tests and experiments start from.
pub fn build_sequences(
    cfg: &StaticConfig,
    step: Step,
    emission: &CountEmission,
    backend: Backend,
    progress: &indicatif::ProgressBar,
) -> Result<Sequences> {
    let counts = build_counts(cfg, step, backend, progress, None)?;
    Ok(Sequences::from_counts(&counts, emission))
}

/// The per-step counts of `cfg.input` in the rows `window` (`None`: all) of `cfg`'s grid.
pub fn build_counts(
    cfg: &StaticConfig,
    step: Step,
    backend: Backend,
    progress: &indicatif::ProgressBar,
    window: Option<RowBand>,
) -> Result<StepCounts> {
    let (survey, _) = survey_for(cfg)?;
    let geometry = geometry_for(cfg, &survey)?;
    let window = window.unwrap_or(RowBand {
        row0: 0,
        rows: geometry.height,
    });
    steps::step_counts(
        &cfg.source.input,
        &cfg.source.read,
        &cfg.source.sensor,
        cfg.source.max_tile_cells,
        step,
        backend,
        progress,
        &survey,
        geometry,
        window,
    )
}
