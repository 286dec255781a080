//! A dynamic map (`map dynamic`, method `hmm`) as tile jobs. The tiles are the bands of rows the
//! single run processes one after another (its `--codes-budget-mib`): each band's HMMs are fitted
//! cell by cell, so a tile is exact, and the merged outputs equal the single run's bit for bit
//! (`tests/jobs.rs`). The single run fits the count emission to the whole grid, band by band
//! ([`whole_grid_emission`]), and the prior share of dynamic cells on its first band with counts
//! enough (from the south), and keeps both for the others; `plan` does the same (it fits that band,
//! which it therefore writes as its tile, done) and fixes both in the manifest for the other tiles.
//!
//! `hmm-mrf` and `hmm-grf` couple every cell through their priors: `plan` refuses them (they need
//! an iteration across tiles, as `mrf-predict`'s Schwarz rounds, which is not built).
//!
//! The merge holds the whole grid's layers (~28 B per cell, as `map dynamic` does) and writes the
//! outputs of [`crate::dynamic_mapping::write_dynamic_outputs`].

use std::path::{Path, PathBuf};
use std::time::Instant;

use super::{FORMAT, MANIFEST, Manifest, TileRecord, TileSpec, check_input, stamp, tile_files};
use crate::banded::{self, BandedReport};
use crate::dynamic_mapping::{
    BandFit, DynamicBands, Shared, couples, dynamic_bands, empty_layers, fit_band, place_band,
    whole_grid_emission,
};
use crate::error::{Error, Location, Result};
use crate::evidence::{AccumulateReport, Backend};
use crate::grid::LayerSet;
use crate::methods::dynamic::emission::EmissionReport;
use crate::methods::dynamic::hmm::EmReport;
use crate::methods::dynamic::sequence::StepStats;
use crate::methods::dynamic::{DynamicConfig, DynamicMethod, DynamicRun};
use crate::methods::static_map::StaticMethod;
use crate::output;

/// What `plan` fixed for every tile of a dynamic job.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DynamicFitted {
    /// The method (`hmm`).
    pub method: DynamicMethod,
    /// The tile whose band fitted the emission and the prior (plan wrote it).
    pub fitted_tile: usize,
    /// The count emission (fitted to the whole grid's counts unless given).
    pub emission: EmissionReport,
    /// The prior share of dynamic cells of that band (its cells' fit unless given).
    pub prior_dynamic: f64,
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
}

/// Plan `cfg` (a `map dynamic` configuration) into the job folder `job`: the tiles are the single
/// run's bands; the one that fits the emission is fitted here and written as its tile.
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
             build; run map dynamic in one process (dynamic jobs run --method hmm)"
        )));
    }
    let input = stamp(&cfg.source.input)?;
    let bands = dynamic_bands(cfg)?;
    let whole = whole_grid_emission(cfg, backend, &bands, progress)?;
    let mut clock = Instant::now();
    let mut fitted = None;
    for (k, band) in bands.bands.iter().enumerate() {
        let last = k + 1 == bands.bands.len();
        let shared = Shared {
            emission: whole.as_ref(),
            prior_dynamic: None,
        };
        if let Some(f) = fit_band(cfg, backend, &bands, *band, shared, !last, progress)? {
            fitted = Some((k, f));
            break;
        }
        clock = Instant::now();
    }
    let (k, first) = fitted.expect("the last band fits or fails");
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
        dynamic: Some(DynamicFitted {
            method: cfg.method,
            fitted_tile: k,
            emission: first.emission.clone(),
            prior_dynamic: first.prior_dynamic,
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
    write_tile(job, manifest.tiles[k], &first, clock)?;
    Ok(manifest)
}

/// The manifest's dynamic part, or an error for a static job.
pub fn fitted(m: &Manifest) -> Result<&DynamicFitted> {
    m.dynamic.as_ref().ok_or_else(|| {
        Error::Param("internal: a static job's tiles run through jobs::run_tile".into())
    })
}

/// Run tile `index` of the dynamic job `m` (folder `job`; `cfg` parsed from its `map_args`).
/// `Ok(None)` if it was already done (skipped), else its record.
pub fn run_tile(
    m: &Manifest,
    job: &Path,
    cfg: &DynamicConfig,
    backend: Backend,
    index: usize,
    progress: &indicatif::ProgressBar,
) -> Result<Option<TileRecord>> {
    let clock = Instant::now();
    let d = fitted(m)?;
    let tile = m.tile(index)?;
    if super::tile_done(job, index) {
        return Ok(None);
    }
    check_input(m, &cfg.source)?;
    let bands = same_bands(m, cfg)?;
    // The fitted band's emission and prior for every tile (that tile included, when it is rerun:
    // the values it fitted give it the same codes and classes).
    let fixed = Shared {
        emission: Some(&d.emission),
        prior_dynamic: Some(d.prior_dynamic),
    };
    let f = fit_band(cfg, backend, &bands, tile.band(), fixed, false, progress)?
        .expect("a fixed emission never defers");
    write_tile(job, tile, &f, clock).map(Some)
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

/// The tile's layers, then its record (which marks it done).
fn write_tile(job: &Path, tile: TileSpec, f: &BandFit, clock: Instant) -> Result<TileRecord> {
    let (exr, json) = tile_files(job, tile.index);
    output::write_exr(&exr, &f.layers)?;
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
        }),
    };
    output::report::write_json(&json, &record)?;
    Ok(record)
}

/// Every tile of the dynamic job `m` (folder `job`) assembled into the run `map dynamic` would
/// have made (its sequences aside); the caller writes its outputs. Refuses, naming them, while
/// tiles are missing. Also returns the largest tile wall time and peak memory.
pub fn merge(m: &Manifest, job: &Path) -> Result<(DynamicRun, f64, Option<u64>)> {
    let d = fitted(m)?;
    super::require_tiles(m, job)?;
    let mut layers: Option<LayerSet> = None;
    let (mut em, mut sequences_s) = (EmReport::default(), 0.0);
    let mut steps = StepStats::default();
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
        em.merge(&r.em);
        sequences_s += r.sequences_s;
        steps = r.steps;
        seconds_max = seconds_max.max(record.seconds);
        rss_max = rss_max.max(record.peak_rss_bytes);
    }
    let run = DynamicRun {
        sequences: None,
        steps,
        layers: layers.expect("a job has tiles"),
        em,
        sequences_s,
        emission: d.emission.clone(),
        prior_dynamic: vec![d.prior_dynamic; m.tiles.len()],
        bands: m.tiles.len(),
        mrf: Vec::new(),
        grf: Vec::new(),
    };
    Ok((run, seconds_max, rss_max))
}
