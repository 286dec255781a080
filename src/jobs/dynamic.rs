//! A dynamic map (`map dynamic`) as tile jobs. The tiles are the bands of rows the single run
//! processes one after another (its `--codes-budget-mib`). For `hmm` each band's HMMs are fitted
//! cell by cell, so a tile is exact; `hmm-grf` runs in two waves of the same tiles, EM and then
//! its GRF step and layers ([`super::hmm_grf`]). The merged outputs equal the single run's bit
//! for bit (`tests/jobs.rs`). What the single run fits to the whole grid, the jobs fit the same
//! way: `plan` fits the count emission to every band's counts ([`whole_grid_emission`]; with one
//! band, or a given emission, it fits that band, and for `hmm` writes it as its tile) and fixes
//! it in the manifest; each tile writes, beside its layers, its cells' model-selection record
//! (`NNNNN.sel`, [`Selection`]), from which `merge` fits the prior share of dynamic cells to the
//! whole grid and rewrites `p_dynamic` and `class` ([`reselect`]), as the single run does after
//! its last band.
//!
//! `hmm-mrf` couples every cell through its prior (it would need MAP-EM rounds across tiles, as
//! `mrf-predict`'s Schwarz rounds, and does not band even in one process); `plan` refuses it.
//!
//! The merge holds the whole grid's layers (~28 B per cell, as `map dynamic` does) and writes the
//! outputs of [`crate::dynamic_mapping::write_dynamic_outputs`].

use std::path::{Path, PathBuf};
use std::time::Instant;

use super::{FORMAT, MANIFEST, Manifest, TileRecord, TileSpec, check_input, stamp, tile_files};
use crate::banded::{self, BandedReport};
use crate::dynamic_mapping::{
    BandFit, DynamicBands, band_sequences, couples, dynamic_bands, empty_layers, fit_band,
    place_band, reselect, whole_grid_emission,
};
use crate::error::{Error, Location, Result};
use crate::evidence::{AccumulateReport, Backend};
use crate::grid::LayerSet;
use crate::methods::dynamic::emission::EmissionReport;
use crate::methods::dynamic::hmm::{EmReport, Selection};
use crate::methods::dynamic::sequence::StepStats;
use crate::methods::dynamic::{DynamicConfig, DynamicMethod, DynamicRun};
use crate::methods::static_map::StaticMethod;
use crate::output;

/// What `plan` fixed for every tile of a dynamic job.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DynamicFitted {
    /// The method (`hmm` or `hmm-grf`).
    pub method: DynamicMethod,
    /// The tile whose band fitted the emission, which plan wrote (one band, or a given
    /// emission); `None`: the emission is the whole grid's, fitted by plan band by band.
    pub fitted_tile: Option<usize>,
    /// The count emission (fitted to the whole grid's counts unless given).
    pub emission: EmissionReport,
}

/// A dynamic tile's own figures (its record's `dynamic`).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct DynamicTileReport {
    /// EM on the tile's cells.
    pub em: EmReport,
    /// The log's time steps.
    pub steps: StepStats,
    /// Seconds counting and coding the tile's sequences.
    pub sequences_s: f64,
    /// The prior share of dynamic cells of its layers (the band's own fit unless given; the
    /// merge refits it to the whole grid).
    pub prior_dynamic: f64,
    /// An `hmm-grf` tile's GRF work and EM times.
    #[serde(default)]
    pub hmm_grf: Option<super::hmm_grf::HmmGrfTile>,
}

/// Plan `cfg` (a `map dynamic` configuration) into the job folder `job`: the tiles are the single
/// run's bands, the emission the whole grid's (with one band, or a given emission, the first band
/// is fitted here and written as its tile).
pub fn plan(
    cfg: &DynamicConfig,
    backend: Backend,
    job: &Path,
    map_args: Vec<String>,
    cwd: PathBuf,
    out: PathBuf,
    progress: &indicatif::ProgressBar,
) -> Result<Manifest> {
    if let Some(what) = couples(cfg.method) {
        return Err(Error::Param(format!(
            "{what}: its tiles would need an iteration across tiles, which fieldmap does not \
             build; run map dynamic in one process (dynamic jobs run --method hmm or hmm-grf)"
        )));
    }
    cfg.grf.validate()?;
    let grf = cfg.method == DynamicMethod::HmmGrf;
    let input = stamp(&cfg.source.input)?;
    let bands = dynamic_bands(cfg)?;
    let clock = Instant::now();
    let (emission, fitted) = match whole_grid_emission(cfg, backend, &bands, progress)? {
        Some(e) => (e, None),
        // One band, or an emission given: the first band's own. hmm-grf's tiles start from
        // EM, so only the emission is kept.
        None if grf => {
            let b = bands.bands[0];
            (
                band_sequences(cfg, backend, &bands, b, None, progress)?.1,
                None,
            )
        }
        None => {
            // hmm: the band is fitted whole, and written here as its tile.
            let f = fit_band(cfg, backend, &bands, bands.bands[0], None, progress)?;
            (f.emission.clone(), Some(f))
        }
    };
    let manifest = Manifest {
        format: FORMAT.into(),
        fieldmap_version: env!("CARGO_PKG_VERSION").into(),
        cwd,
        map_args,
        input,
        method: StaticMethod::Ogm,
        geometry: bands.geometry,
        band_rows: bands.bands[0].rows,
        halo_rows: 0,
        mu0: None,
        mrf: None,
        grf: None,
        schwarz: None,
        waves: if grf { 2 } else { 1 },
        dynamic: Some(DynamicFitted {
            method: cfg.method,
            fitted_tile: fitted.as_ref().map(|_| 0),
            emission,
        }),
        out,
        tiles: bands
            .bands
            .iter()
            .enumerate()
            .map(|(index, b)| TileSpec {
                index,
                row0: b.row0,
                rows: b.rows,
            })
            .collect(),
    };
    super::fresh_job_folder(job)?;
    output::report::write_json(&job.join(MANIFEST), &manifest)?;
    if let Some(f) = &fitted {
        write_tile(job, manifest.tiles[0], f, clock)?;
    }
    Ok(manifest)
}

/// The manifest's dynamic part, or an error for a static job.
pub fn fitted(m: &Manifest) -> Result<&DynamicFitted> {
    m.dynamic.as_ref().ok_or_else(|| {
        Error::Param("internal: a static job's tiles run through jobs::run_tile".into())
    })
}

/// What a dynamic tile job did.
#[derive(Debug, Clone)]
pub enum DynamicStep {
    /// Its layers were already written.
    Skipped,
    /// `hmm-grf`: it has done its EM wave; other tiles have not yet.
    Waiting,
    /// `hmm-grf`: it ran its EM wave.
    Em(Box<super::hmm_grf::EmRecord>),
    /// It wrote its layers.
    Done(Box<TileRecord>),
}

/// Run tile `index` of the dynamic job `m` (folder `job`; `cfg` parsed from its `map_args`): its
/// layers, or for `hmm-grf` its next wave.
pub fn run_tile(
    m: &Manifest,
    job: &Path,
    cfg: &DynamicConfig,
    backend: Backend,
    index: usize,
    progress: &indicatif::ProgressBar,
) -> Result<DynamicStep> {
    let clock = Instant::now();
    let d = fitted(m)?;
    let tile = m.tile(index)?;
    if super::tile_done(job, index) {
        return Ok(DynamicStep::Skipped);
    }
    check_input(m, &cfg.source)?;
    let bands = same_bands(m, cfg)?;
    if d.method == DynamicMethod::HmmGrf {
        return super::hmm_grf::step(m, job, cfg, backend, &bands, index, progress);
    }
    // The manifest's emission for every tile (the fitted one included, when it is rerun: the
    // emission it fitted gives it the same codes).
    let f = fit_band(
        cfg,
        backend,
        &bands,
        tile.band(),
        Some(&d.emission),
        progress,
    )?;
    write_tile(job, tile, &f, clock).map(|r| DynamicStep::Done(Box::new(r)))
}

/// The configuration's bands must be the manifest's tiles.
fn same_bands(m: &Manifest, cfg: &DynamicConfig) -> Result<DynamicBands> {
    let bands = dynamic_bands(cfg)?;
    let planned: Vec<_> = m.tiles.iter().map(TileSpec::band).collect();
    if bands.geometry != m.geometry || bands.bands != planned {
        return Err(Error::Param(format!(
            "the grid and bands are {:?} in {} bands, the manifest's {:?} in {}: plan the job again",
            bands.geometry,
            bands.bands.len(),
            m.geometry,
            planned.len()
        )));
    }
    Ok(bands)
}

/// A dynamic tile's model-selection record ([`Selection::to_bytes`]), beside its layers.
pub fn selection_file(job: &Path, index: usize) -> PathBuf {
    job.join("tiles").join(format!("{index:05}.sel"))
}

/// The tile's layers and model-selection record, then its record (which marks it done).
fn write_tile(job: &Path, tile: TileSpec, f: &BandFit, clock: Instant) -> Result<TileRecord> {
    let (exr, json) = tile_files(job, tile.index);
    output::write_exr(&exr, &f.layers)?;
    output::atomic::write_atomic_bytes(&selection_file(job, tile.index), &f.selection.to_bytes())?;
    let steps = f.sequences.stats();
    let record = TileRecord {
        tile,
        report: BandedReport::default(),
        accumulate: AccumulateReport::default(),
        beams: steps.beams,
        seconds: clock.elapsed().as_secs_f64(),
        peak_rss_bytes: banded::peak_rss_bytes(),
        schwarz_rounds: None,
        schwarz_last: None,
        dynamic: Some(DynamicTileReport {
            em: f.em.clone(),
            steps,
            sequences_s: f.sequences_s,
            prior_dynamic: f.prior_dynamic,
            hmm_grf: None,
        }),
    };
    output::report::write_json(&json, &record)?;
    Ok(record)
}

/// Every tile of the dynamic job `m` (folder `job`) assembled into the run `map dynamic` would
/// have made (its sequences aside); the caller writes its outputs. Refuses, naming them, while
/// tiles are missing. Also returns the largest tile wall time and peak memory.
pub fn merge(
    m: &Manifest,
    job: &Path,
    cfg: &DynamicConfig,
) -> Result<(DynamicRun, f64, Option<u64>)> {
    let d = fitted(m)?;
    if m.waves > 1 && !m.tiles.iter().all(|t| super::tile_done(job, t.index)) {
        return Err(Error::Pending(format!(
            "{}: {} of {} tiles have done EM, {} have their layers: run the tiles again \
             (`fieldmap tile {} --all`, or another array) and merge after them",
            job.display(),
            super::hmm_grf::em_done(m, job),
            m.tiles.len(),
            m.tiles
                .iter()
                .filter(|t| super::tile_done(job, t.index))
                .count(),
            job.display()
        )));
    }
    super::require_tiles(m, job)?;
    // The prior share of dynamic cells is the whole grid's, as the single run fits it after its
    // last band (one tile: its own already).
    let refit = m.tiles.len() > 1 && cfg.hmm.prior_dynamic.is_none();
    let mut selection = Selection::default();
    let mut priors = Vec::new();
    let mut layers: Option<LayerSet> = None;
    let (mut em, mut sequences_s) = (EmReport::default(), 0.0);
    let mut steps = StepStats::default();
    let mut grf_tiles = Vec::new();
    let (mut seconds_max, mut rss_max) = (0.0f64, None::<u64>);
    for t in &m.tiles {
        let (record, part) = super::read_tile(m, job, t)?;
        let Some(r) = record.dynamic else {
            return Err(Error::parse(
                &tile_files(job, t.index).1,
                Location::File,
                "a static tile's record in a dynamic job: plan the job again",
            ));
        };
        let whole = layers.get_or_insert_with(|| empty_layers(m.geometry, &part));
        let names = |s: &LayerSet| s.layers.iter().map(|l| l.name.clone()).collect::<Vec<_>>();
        if names(whole) != names(&part) {
            return Err(Error::parse(
                &tile_files(job, t.index).0,
                Location::File,
                format!(
                    "layers {:?}, the first tile has {:?}",
                    names(&part),
                    names(whole)
                ),
            ));
        }
        place_band(whole, t.band(), &part);
        if refit {
            let path = selection_file(job, t.index);
            let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
            let cells = t.rows as usize * m.geometry.width as usize;
            let part = Selection::from_bytes(&bytes, cells).ok_or_else(|| {
                Error::parse(
                    &path,
                    Location::File,
                    format!(
                        "{} bytes, {cells} cells of {} B expected: rerun the tile",
                        bytes.len(),
                        Selection::CELL_BYTES
                    ),
                )
            })?;
            selection.extend(&part);
        }
        priors.push(r.prior_dynamic);
        grf_tiles.extend(r.hmm_grf);
        em.merge(&r.em);
        sequences_s += r.sequences_s;
        steps = r.steps;
        seconds_max = seconds_max.max(record.seconds);
        rss_max = rss_max.max(record.peak_rss_bytes);
    }
    let mut layers = layers.expect("a job has tiles");
    if refit {
        let prior = selection.fit_prior();
        reselect(&mut layers, &selection, prior, cfg.hmm.p_dynamic_threshold);
        priors = vec![prior; m.tiles.len()];
    }
    let mut grf = Vec::new();
    if d.method == DynamicMethod::HmmGrf {
        if grf_tiles.len() != m.tiles.len() {
            return Err(Error::Param(format!(
                "{}: {} of {} tile records have no hmm-grf figures: plan the job again",
                job.display(),
                m.tiles.len() - grf_tiles.len(),
                m.tiles.len()
            )));
        }
        let r = super::hmm_grf::report(m, job, cfg, &grf_tiles, &em)?;
        // EM covers step 1; its time is the whole method's, as in the single run.
        em.em_s = r.seconds;
        grf.push(r);
    }
    let run = DynamicRun {
        sequences: None,
        steps,
        layers,
        em,
        sequences_s,
        emission: d.emission.clone(),
        prior_dynamic: priors,
        bands: m.tiles.len(),
        mrf: Vec::new(),
        grf,
    };
    Ok((run, seconds_max, rss_max))
}
