//! A dynamic job of method `hmm-grf` (`plan --dynamic`): the banded single run's three stages
//! ([`crate::methods::dynamic::hmm_grf`]) as two waves of the same tiles.
//!
//! 1. **EM.** A tile counts and codes its band with the manifest's emission and runs
//!    [`hmm_grf::em_stage`]; it writes its cells and expected counts (`hmm-grf/NNNNN.cells`, 48 B
//!    a cell: the [`HmmCell`] and `N0·`, `N1·` as f64, NaN where unobserved) and then its record
//!    (`hmm-grf/NNNNN.json`: EM's report and the per-row [`Moments`] of both maps' training
//!    values), which marks the wave done for it.
//! 2. **The GRF step and the layers.** Once every tile has its EM record, a tile fixes both maps'
//!    [`FieldPlan`] from the rows' moments combined in row order (μ₀, `s_f²` and the local-map side
//!    of the whole grid, the same bits in every tile), reads the cells of the rows its local maps
//!    train on ([`grf::field_window`]; they are its neighbours' too), computes the local maps that
//!    reach into its band ([`hmm_grf::grf_stage_rows`]: each as the whole grid's run computes it),
//!    counts its band again for the chain log-likelihood ([`hmm_grf::loglik_stage`]) and writes its
//!    layers and model-selection record as an `hmm` tile does.
//!
//! A tile run before the EM wave is complete does nothing (it waits); `merge` answers
//! [`Error::Pending`] (exit 75) until every tile has its layers, so the Slurm merge job and the Ray
//! driver run the second wave as they run a Schwarz job's rounds. Tile rows of local maps that
//! straddle two bands are computed by both tiles; each counts the work of the tile rows that start
//! in its band only, so the merged report's work is the whole grid's.

use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::time::Instant;

use kernels_ref::types::HmmCell;

use super::dynamic::{DynamicStep, DynamicTileReport, fitted, selection_file};
use super::{Manifest, TileRecord, TileSpec, tile_files};
use crate::banded::{self, BandedReport};
use crate::dynamic_mapping::{DynamicBands, band_sequences};
use crate::error::{Error, Location, Result};
use crate::evidence::{AccumulateReport, Backend};
use crate::grid::RowBand;
use crate::methods::dynamic::DynamicConfig;
use crate::methods::dynamic::hmm::{self, EmReport};
use crate::methods::dynamic::hmm_grf::{
    self, FieldPlan, HmmGrfReport, Moments, row_moments, training_data,
};
use crate::methods::dynamic::sequence::StepStats;
use crate::methods::static_map::grf::{self, GrfReport};
use crate::output;

/// Cells of EM and their expected counts `[N0·, N1·]` (`None`: unobserved).
type CellsAndCounts = (Vec<HmmCell>, Vec<Option<[f64; 2]>>);

/// Bytes a cell takes in `hmm-grf/NNNNN.cells`.
const CELL_BYTES: usize = 48;

/// What a tile's EM wave did (`hmm-grf/NNNNN.json`).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct EmRecord {
    /// The tile.
    pub tile: TileSpec,
    /// EM on its cells.
    pub em: EmReport,
    /// Per row of the tile (south first), the moments of the training values of `u` and `v`.
    pub moments: [Vec<Moments>; 2],
    /// The log's time steps.
    pub steps: StepStats,
    /// Seconds counting and coding its sequences.
    pub sequences_s: f64,
    /// Seconds of EM.
    pub em_s: f64,
    /// Seconds of the expected counts.
    pub counts_s: f64,
    /// Wall seconds of the tile job.
    pub seconds: f64,
    /// Peak resident memory of its process, bytes.
    pub peak_rss_bytes: Option<u64>,
}

/// The work of one map's local maps that start in a tile's band (a tile record's
/// `dynamic.hmm_grf`; the merge adds them up into [`GrfReport`]).
#[derive(Debug, Clone, Copy, Default, serde::Serialize, serde::Deserialize)]
pub struct GrfWork {
    /// Local maps.
    pub tiles: usize,
    /// Those truncated.
    pub tiles_truncated: usize,
    /// Training points over them.
    pub observations: u64,
    /// The recursion's element updates.
    pub element_updates: f64,
    /// Its flops.
    pub flops: f64,
    /// Seconds in the update kernel.
    pub kernel_s: f64,
    /// Seconds of the map's regression in this tile.
    pub seconds: f64,
}

impl GrfWork {
    fn of(r: &GrfReport, seconds: f64) -> GrfWork {
        GrfWork {
            tiles: r.tiles,
            tiles_truncated: r.tiles_truncated,
            observations: r.observations,
            element_updates: r.element_updates,
            flops: r.flops,
            kernel_s: r.kernel_s,
            seconds,
        }
    }

    fn add_to(&self, r: &mut GrfReport) {
        r.tiles += self.tiles;
        r.tiles_truncated += self.tiles_truncated;
        r.observations += self.observations;
        r.element_updates += self.element_updates;
        r.flops += self.flops;
        r.kernel_s += self.kernel_s;
    }
}

/// A `hmm-grf` tile's own figures beyond an `hmm` tile's.
#[derive(Debug, Clone, Copy, Default, serde::Serialize, serde::Deserialize)]
pub struct HmmGrfTile {
    /// The work of both maps (`u`, `v`).
    pub work: [GrfWork; 2],
    /// Seconds of EM (wave 1).
    pub em_s: f64,
    /// Seconds of the expected counts (wave 1).
    pub counts_s: f64,
}

/// `hmm-grf/NNNNN.cells` and `.json` of tile `index`.
pub fn em_files(job: &Path, index: usize) -> (PathBuf, PathBuf) {
    let d = job.join("hmm-grf");
    (
        d.join(format!("{index:05}.cells")),
        d.join(format!("{index:05}.json")),
    )
}

/// Tiles whose EM record exists.
pub fn em_done(m: &Manifest, job: &Path) -> usize {
    m.tiles
        .iter()
        .filter(|t| em_files(job, t.index).1.exists())
        .count()
}

/// Run the next step of tile `index` of the `hmm-grf` job `m` (module docs), not done yet;
/// the input and `bands` (the configuration's) checked against the manifest by the caller.
pub fn step(
    m: &Manifest,
    job: &Path,
    cfg: &DynamicConfig,
    backend: Backend,
    bands: &DynamicBands,
    index: usize,
    progress: &indicatif::ProgressBar,
) -> Result<DynamicStep> {
    let clock = Instant::now();
    let tile = m.tile(index)?;
    let own = em_files(job, index).1;
    if !own.exists() {
        return em_wave(m, job, cfg, backend, bands, tile, clock, progress);
    }
    if em_done(m, job) < m.tiles.len() {
        return Ok(DynamicStep::Waiting);
    }
    grf_wave(m, job, cfg, backend, bands, tile, clock, progress)
}

#[expect(clippy::too_many_arguments, reason = "step's arguments")]
fn em_wave(
    m: &Manifest,
    job: &Path,
    cfg: &DynamicConfig,
    backend: Backend,
    bands: &DynamicBands,
    tile: TileSpec,
    clock: Instant,
    progress: &indicatif::ProgressBar,
) -> Result<DynamicStep> {
    let d = fitted(m)?;
    let (seqs, _, sequences_s) = band_sequences(
        cfg,
        backend,
        bands,
        tile.band(),
        Some(&d.emission),
        progress,
    )?;
    let st = hmm_grf::em_stage(&seqs, &cfg.hmm, backend, progress)?;
    let w = m.geometry.width as usize;
    let moments = std::array::from_fn(|k| row_moments(&training_data(&st.cells, &st.counts, k), w));
    let mut bytes = Vec::with_capacity(st.cells.len() * CELL_BYTES);
    for (c, n) in st.cells.iter().zip(&st.counts) {
        bytes.extend_from_slice(bytemuck::bytes_of(c));
        let [n0, n1] = n.unwrap_or([f64::NAN; 2]);
        bytes.extend_from_slice(&n0.to_le_bytes());
        bytes.extend_from_slice(&n1.to_le_bytes());
    }
    let (cells_path, json) = em_files(job, tile.index);
    let dir = cells_path.parent().expect("hmm-grf/");
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    output::write_atomic_bytes(&cells_path, &bytes)?;
    let record = EmRecord {
        tile,
        em: st.report,
        moments,
        steps: seqs.stats(),
        sequences_s,
        em_s: st.em_s,
        counts_s: st.counts_s,
        seconds: clock.elapsed().as_secs_f64(),
        peak_rss_bytes: banded::peak_rss_bytes(),
    };
    // The record last: its presence marks the wave done for the tile.
    output::report::write_json(&json, &record)?;
    Ok(DynamicStep::Em(Box::new(record)))
}

/// Every tile's EM record, checked against the manifest, in the manifest's order (south up).
pub fn em_records(m: &Manifest, job: &Path) -> Result<Vec<EmRecord>> {
    m.tiles
        .iter()
        .map(|t| {
            let path = em_files(job, t.index).1;
            let r: EmRecord = output::report::read_json(&path, "an hmm-grf EM record")?;
            let rows_ok = r.moments.iter().all(|v| v.len() == t.rows as usize);
            if r.tile != *t || !rows_ok {
                return Err(Error::parse(
                    &path,
                    Location::File,
                    format!(
                        "the record is of tile {:?} with {} rows of moments, expected {t:?}: \
                         plan the job again",
                        r.tile,
                        r.moments[0].len()
                    ),
                ));
            }
            Ok(r)
        })
        .collect()
}

/// Both maps' plans from the EM records: the rows' moments combined in row order.
pub fn plans(m: &Manifest, cfg: &DynamicConfig, records: &[EmRecord]) -> [FieldPlan; 2] {
    std::array::from_fn(|k| {
        let rows: Vec<Moments> = records
            .iter()
            .flat_map(|r| r.moments[k].iter().copied())
            .collect();
        FieldPlan::new(&cfg.grf, &m.geometry, &Moments::of_rows(&rows))
    })
}

/// The cells and expected counts of rows `rows`, from the EM files of the tiles they cross.
fn read_cells(m: &Manifest, job: &Path, rows: RowBand) -> Result<CellsAndCounts> {
    let w = m.geometry.width as usize;
    let (mut cells, mut counts) = (Vec::new(), Vec::new());
    let end = rows.row0 + rows.rows;
    for t in &m.tiles {
        let (lo, hi) = (rows.row0.max(t.row0), end.min(t.row0 + t.rows));
        if lo >= hi {
            continue;
        }
        let path = em_files(job, t.index).0;
        let mut f = std::fs::File::open(&path).map_err(|e| Error::io(&path, e))?;
        let len = f.metadata().map_err(|e| Error::io(&path, e))?.len();
        let want = (t.rows as usize * w * CELL_BYTES) as u64;
        if len != want {
            return Err(Error::parse(
                &path,
                Location::File,
                format!(
                    "{len} bytes, tile {} of {} rows holds {want}: rerun it",
                    t.index, t.rows
                ),
            ));
        }
        f.seek(SeekFrom::Start(
            ((lo - t.row0) as usize * w * CELL_BYTES) as u64,
        ))
        .map_err(|e| Error::io(&path, e))?;
        let mut buf = vec![0u8; (hi - lo) as usize * w * CELL_BYTES];
        f.read_exact(&mut buf).map_err(|e| Error::io(&path, e))?;
        for c in buf.chunks_exact(CELL_BYTES) {
            cells.push(bytemuck::pod_read_unaligned::<HmmCell>(&c[..32]));
            let n = |i: usize| f64::from_le_bytes(c[i..i + 8].try_into().expect("8 bytes"));
            let (n0, n1) = (n(32), n(40));
            counts.push((!n0.is_nan()).then_some([n0, n1]));
        }
    }
    // The manifest's tiles cover the grid, so the rows are all there; a gap would misplace cells.
    if cells.len() != rows.rows as usize * w {
        return Err(Error::Param(format!(
            "the job's tiles hold {} of the {} cells of rows {rows:?}: plan the job again",
            cells.len(),
            rows.rows as usize * w
        )));
    }
    Ok((cells, counts))
}

#[expect(clippy::too_many_arguments, reason = "step's arguments")]
fn grf_wave(
    m: &Manifest,
    job: &Path,
    cfg: &DynamicConfig,
    backend: Backend,
    bands: &DynamicBands,
    tile: TileSpec,
    clock: Instant,
    progress: &indicatif::ProgressBar,
) -> Result<DynamicStep> {
    let d = fitted(m)?;
    let records = em_records(m, job)?;
    let plans = plans(m, cfg, &records);
    let band = tile.band();
    let g = m.geometry;
    let window = hmm_grf::stage_window(&g, band, &plans);
    let (cells, counts) = read_cells(m, job, window)?;
    let t = Instant::now();
    let (mut own, var, reps) =
        hmm_grf::grf_stage_rows(&g, window, &cells, &counts, band, &plans, backend)?;
    let grf_s = t.elapsed().as_secs_f64();
    drop((cells, counts));
    let (seqs, _, sequences_s) =
        band_sequences(cfg, backend, bands, band, Some(&d.emission), progress)?;
    hmm_grf::loglik_stage(&seqs, &mut own);
    let (mut layers, prior_dynamic, selection) = hmm::layers(&seqs, &own, &cfg.hmm, true);
    layers.push(hmm_grf::U_VAR, var.u);
    layers.push(hmm_grf::V_VAR, var.v);
    let em = &records[tile.index];
    let (exr, json) = tile_files(job, tile.index);
    output::write_exr(&exr, &layers)?;
    output::atomic::write_atomic_bytes(&selection_file(job, tile.index), &selection.to_bytes())?;
    // The tile times the step of both maps together: each map's report gets half.
    let record = TileRecord {
        tile,
        report: BandedReport::default(),
        accumulate: AccumulateReport::default(),
        beams: em.steps.beams,
        seconds: clock.elapsed().as_secs_f64(),
        peak_rss_bytes: banded::peak_rss_bytes(),
        schwarz_rounds: None,
        schwarz_last: None,
        dynamic: Some(DynamicTileReport {
            em: em.em.clone(),
            steps: seqs.stats(),
            sequences_s: em.sequences_s + sequences_s,
            prior_dynamic,
            hmm_grf: Some(HmmGrfTile {
                work: [
                    GrfWork::of(&reps[0], grf_s / 2.0),
                    GrfWork::of(&reps[1], grf_s / 2.0),
                ],
                em_s: em.em_s,
                counts_s: em.counts_s,
            }),
        }),
    };
    output::report::write_json(&json, &record)?;
    Ok(DynamicStep::Done(Box::new(record)))
}

/// The `hmm-grf` report of the whole job, from its EM records and tile records (`tiles`, in the
/// manifest's order): the plans' μ₀, `s_f²` and training cells, the median noise of every
/// training value (read from the EM files), the tiles' work added up.
pub fn report(
    m: &Manifest,
    job: &Path,
    cfg: &DynamicConfig,
    tiles: &[HmmGrfTile],
    em: &EmReport,
) -> Result<HmmGrfReport> {
    let records = em_records(m, job)?;
    let plans = plans(m, cfg, &records);
    let mut noise: [Vec<f64>; 2] = Default::default();
    for t in &m.tiles {
        let (cells, counts) = read_cells(m, job, t.band())?;
        for (k, v) in noise.iter_mut().enumerate() {
            v.extend(
                training_data(&cells, &counts, k)
                    .iter()
                    .flatten()
                    .map(|d| d.1),
            );
        }
    }
    let [nu, nv] = noise;
    let field = |k: usize, noise: Vec<f64>| {
        let p = &plans[k];
        let mut rep = grf::field_report(p.params, p.tile, p.margin);
        let mut seconds = 0.0;
        for t in tiles {
            t.work[k].add_to(&mut rep);
            seconds += t.work[k].seconds;
        }
        p.report(hmm_grf::median(noise), rep, seconds)
    };
    let (u, v) = (field(0, nu), field(1, nv));
    let em_s = tiles.iter().map(|t| t.em_s).sum::<f64>();
    let counts_s = tiles.iter().map(|t| t.counts_s).sum::<f64>();
    Ok(HmmGrfReport {
        seconds: em_s + counts_s + u.seconds + v.seconds,
        u,
        v,
        em_s,
        counts_s,
        em: em.clone(),
    })
}
