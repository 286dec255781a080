//! Maps larger than one process as tile jobs (issue 17): `fieldmap plan` writes a job folder with a
//! manifest, `fieldmap tile JOB --index I` computes one tile, `fieldmap merge JOB` streams the
//! tiles into the same outputs a single banded run writes. A scheduler (Slurm job arrays, Ray, or
//! the local `tile --all --jobs N`) runs the tiles; fieldmap brings no cluster of its own.
//!
//! A tile is one row band of the banded run ([`crate::banded`]) with its halo: `ogm` per cell,
//! `mrf-filter` with the halo that bounds the filter's reach to [`crate::banded::HALO_EPSILON`].
//! `mrf-predict` and `grf` tiles iterate, one round per wave of tiles ([`schwarz`]); `merge`
//! answers [`Error::Pending`] (exit 75) until their last wave has written the layers.
//! Every tile job prepares the log's beams against the whole grid, counts its window and runs the
//! method there, exactly as the banded run does for that band, so the merged outputs equal the
//! banded run's (tested bit for bit: `tests/jobs.rs`). The parameters a run would derive from the
//! whole grid (the calibrated filter's μ₀, from the first band's window) are fixed in the manifest
//! by `plan`, so every tile uses the same value.
//!
//! A dynamic job (`plan --dynamic`: [`dynamic`]) tiles the bands of rows `map dynamic` processes
//! one after another; `hmm`'s cells are independent, so its tiles are exact too, and `hmm-grf`
//! runs two waves of them ([`hmm_grf`]: EM, then the GRF step and the layers), exact as well.
//!
//! Job folder: `manifest.json` (the `map static` arguments, the input's size and CRC-32, the grid,
//! the tiles with their halos, the fitted parameters), `tiles/NNNNN.exr` (a tile's layers) and
//! `tiles/NNNNN.json` (its record, written last: a tile is done when its record exists, so a
//! rerun skips it; both files are written atomically, so a killed tile leaves nothing that
//! counts), `slurm/` (with `plan --slurm`). Tiles check the input against the manifest's stamp
//! before they start.

pub mod dynamic;
pub mod hmm_grf;
pub mod schwarz;

use std::io::Read;
use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::banded::{self, BandContext, BandSink, BandedReport};
use crate::error::{Error, Location, Result};
use crate::evidence::{AccumulateReport, Backend};
use crate::grid::{GridGeometry, RowBand};
use crate::mapping::{
    SourceConfig, StaticConfig, calibrated_config, calibrated_grf_config, count_static,
    geometry_for, survey_for,
};
use crate::methods::static_map::StaticMethod;
use crate::methods::static_map::beam_model::EvidenceModel;
use crate::methods::static_map::schwarz::{CoarseReport, SchwarzOptions};
use crate::output;

/// The manifest's file name in a job folder.
pub const MANIFEST: &str = "manifest.json";

/// The manifest's format tag (checked when a job is loaded).
pub const FORMAT: &str = "fieldmap-job/3";

/// What `plan` fixed for every tile and for `merge`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Manifest {
    /// [`FORMAT`].
    pub format: String,
    /// The fieldmap that planned the job (tiles refuse another version).
    pub fieldmap_version: String,
    /// The folder relative paths in `map_args` are relative to.
    pub cwd: PathBuf,
    /// The `map static` arguments of the job, as given (tiles and merge parse them again).
    pub map_args: Vec<String>,
    /// The input log, stamped.
    pub input: InputStamp,
    /// The static method (`ogm` for a dynamic job, as its base configuration's: unused).
    pub method: StaticMethod,
    /// The whole grid.
    pub geometry: GridGeometry,
    /// Rows per tile (the last, southernmost, may be shorter).
    pub band_rows: u32,
    /// Halo rows above and below each tile.
    pub halo_rows: u32,
    /// The calibrated filter's μ₀ for every tile (`None` where the method has none).
    pub mu0: Option<f64>,
    /// The calibrated `mrf-predict`'s parameters, fitted once by `plan` (`None` for other methods).
    #[serde(default)]
    pub mrf: Option<MrfFitted>,
    /// The calibrated `grf`'s parameters and local-map plan, fixed by `plan` (`None` for other methods).
    #[serde(default)]
    pub grf: Option<crate::methods::static_map::grf_tiles::GrfFitted>,
    /// The Schwarz iteration of a `mrf-predict` or `grf` job (`None`: one wave of tiles, no rounds).
    #[serde(default)]
    pub schwarz: Option<SchwarzOptions>,
    /// Waves of tiles, at most, before every tile has its layers: 1, a Schwarz job's rounds + 1,
    /// an `hmm-grf` job's 2. A job of more waves answers `merge` with exit 75 until its last.
    pub waves: usize,
    /// A dynamic job's method and what its first band fixed (`None`: a static job; its
    /// `map_args` are then `map static`'s, else `map dynamic`'s).
    #[serde(default)]
    pub dynamic: Option<dynamic::DynamicFitted>,
    /// Where `merge` writes the outputs (`--out` of `map_args`, absolute).
    pub out: PathBuf,
    /// The tiles: a static job's north to south, a dynamic job's the single run's bands from row
    /// 0 (south) up.
    pub tiles: Vec<TileSpec>,
}

/// The calibrated MRF parameters `plan` fixed (μ₀ by the moment rule, the rest by `--fit auto`,
/// or as given).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MrfFitted {
    /// β.
    pub j: f64,
    /// λ.
    pub lambda: f64,
    /// μ₀ (log odds).
    pub mu0: f64,
    /// Registration spread σ, metres.
    pub reg_sigma: f64,
}

impl Manifest {
    /// Tile `index`, or an error naming the job's range.
    pub fn tile(&self, index: usize) -> Result<TileSpec> {
        self.tiles.get(index).copied().ok_or_else(|| {
            Error::Param(format!(
                "tile index {index} out of range: the job has tiles 0..{}",
                self.tiles.len()
            ))
        })
    }
}

/// The input a job was planned on: tiles refuse a log that changed since.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct InputStamp {
    /// Absolute path.
    pub path: PathBuf,
    /// Size, bytes.
    pub bytes: u64,
    /// CRC-32 of the whole file.
    pub crc32: u32,
}

/// One tile: a row band of the grid (its halo is the manifest's).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct TileSpec {
    /// Index, 0 = the northernmost.
    pub index: usize,
    /// First grid row (row 0 south).
    pub row0: u32,
    /// Rows.
    pub rows: u32,
}

impl TileSpec {
    /// The tile's rows.
    pub fn band(&self) -> RowBand {
        RowBand {
            row0: self.row0,
            rows: self.rows,
        }
    }
}

/// What one tile did (`tiles/NNNNN.json`).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct TileRecord {
    /// The tile.
    pub tile: TileSpec,
    /// Its solver figures and timings (the banded run's fields, for this band).
    pub report: BandedReport,
    /// The beam preparation of its process (the same in every tile).
    pub accumulate: AccumulateReport,
    /// Beams held.
    pub beams: u64,
    /// Wall seconds of the tile job.
    pub seconds: f64,
    /// Peak resident memory of the tile's process, bytes.
    pub peak_rss_bytes: Option<u64>,
    /// Schwarz rounds before the layers (`mrf-predict` jobs).
    #[serde(default)]
    pub schwarz_rounds: Option<usize>,
    /// The coarse step of the last round (`mrf-predict` jobs).
    #[serde(default)]
    pub schwarz_last: Option<CoarseReport>,
    /// A dynamic tile's EM and steps (`report`, `accumulate` are then empty).
    #[serde(default)]
    pub dynamic: Option<dynamic::DynamicTileReport>,
}

/// Size and CRC-32 of `path`, streamed.
pub fn stamp(path: &Path) -> Result<InputStamp> {
    let abs = std::path::absolute(path).map_err(|e| Error::io(path, e))?;
    let mut f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut h = crc32fast::Hasher::new();
    let mut buf = vec![0u8; 1 << 20];
    let mut bytes = 0u64;
    loop {
        let n = f.read(&mut buf).map_err(|e| Error::io(path, e))?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
        bytes += n as u64;
    }
    Ok(InputStamp {
        path: abs,
        bytes,
        crc32: h.finalize(),
    })
}

/// Plan `cfg` as tiles of `band_rows` rows (default [`banded::auto_band_rows`]) into the job folder `job` (created; an existing
/// manifest is replaced, with the tiles already done removed). `map_args` are the `map static`
/// arguments as given, `cwd` their folder, `out` the absolute output folder.
#[expect(
    clippy::too_many_arguments,
    reason = "the run's configuration and where the job goes"
)]
pub fn plan(
    cfg: &StaticConfig,
    backend: Backend,
    band_rows: Option<u32>,
    job: &Path,
    map_args: Vec<String>,
    cwd: PathBuf,
    out: PathBuf,
    schwarz_opts: SchwarzOptions,
    progress: &indicatif::ProgressBar,
) -> Result<Manifest> {
    // Refuse what cannot tile before reading the log.
    let iterated = match cfg.method {
        StaticMethod::Grf => {
            if cfg.grf.evidence != EvidenceModel::Bernoulli || cfg.grf.refine != 1 {
                return Err(Error::Param(
                    "grf tiles run the calibrated model (the default --evidence bernoulli) at \
                     the evidence resolution: neither --evidence summed nor --query-resolution \
                     is tiled"
                        .into(),
                ));
            }
            true
        }
        StaticMethod::MrfPredict => {
            if cfg.mrf.evidence != EvidenceModel::Bernoulli {
                return Err(Error::Param(
                    "mrf-predict tiles run the calibrated model (the default --evidence \
                     bernoulli); the thesis's summed evidence is not tiled"
                        .into(),
                ));
            }
            true
        }
        _ => {
            banded::halo_rows(cfg)?;
            false
        }
    };
    if iterated {
        schwarz_opts.validate()?;
    }
    let input = stamp(&cfg.source.input)?;
    let (survey, survey_s) = survey_for(cfg)?;
    let geometry = geometry_for(cfg, &survey)?;
    // The iterated methods: μ₀ and the fit from the whole grid's counts, once, for every tile;
    // their halo is the count window the tiles' solves need.
    let (halo, mrf, grf) = match cfg.method {
        StaticMethod::MrfPredict => {
            if geometry.len() <= crate::methods::static_map::mrf::VARIANCE_EXACT_CELLS {
                return Err(Error::Param(format!(
                    "a {}×{} grid is small enough for one process (the whole-grid run computes \
                     its exact variance): run map static instead of tiles",
                    geometry.width, geometry.height
                )));
            }
            let counted = count_static(cfg, backend, progress, &survey, survey_s)?;
            let (mcfg, _) = calibrated_config(
                cfg.method,
                &counted.counts,
                counted.fit_split.as_ref(),
                cfg,
                backend,
            )?;
            let reach = schwarz::registration_reach(mcfg.reg_sigma, geometry.resolution);
            let fitted = MrfFitted {
                j: mcfg.j,
                lambda: mcfg.lambda,
                mu0: mcfg.mu0,
                reg_sigma: mcfg.reg_sigma,
            };
            (schwarz_opts.overlap + 1 + reach, Some(fitted), None)
        }
        StaticMethod::Grf => {
            // And the local-map plan (core side, margin) of the whole grid.
            let counted = count_static(cfg, backend, progress, &survey, survey_s)?;
            let (gcfg, _) = calibrated_grf_config(counted.fit_split.as_ref(), cfg, backend)?;
            let beams =
                crate::methods::static_map::beam_model::BeamCounts::from_counts(&counted.counts)
                    .registered(gcfg.reg_sigma / geometry.resolution);
            let setup = crate::methods::static_map::grf_laplace::setup(&beams, &gcfg, backend);
            let fitted = crate::methods::static_map::grf_tiles::GrfFitted::of(
                &setup,
                gcfg.kernel,
                gcfg.reg_sigma,
            );
            let reach = schwarz::registration_reach(gcfg.reg_sigma, geometry.resolution);
            (
                schwarz_opts.overlap + fitted.margin + fitted.tile + reach,
                None,
                Some(fitted),
            )
        }
        _ => (banded::halo_rows(cfg)?, None, None),
    };
    let band_rows = band_rows.unwrap_or_else(|| banded::auto_band_rows(&geometry));
    let (rows, bands) = banded::bands_of(&geometry, band_rows);
    // μ₀ from the first band's window, as the banded run computes it (needs the beams).
    let needs_mu0 = cfg.method == StaticMethod::MrfFilter
        && cfg.mrf.evidence == crate::methods::static_map::beam_model::EvidenceModel::Bernoulli;
    let mu0 = if needs_mu0 {
        let ctx = BandContext::new(cfg, backend, geometry, &survey, progress)?;
        ctx.first_mu0(bands[0])?
    } else {
        None
    };
    let manifest = Manifest {
        format: FORMAT.into(),
        fieldmap_version: env!("CARGO_PKG_VERSION").into(),
        cwd,
        map_args,
        input,
        method: cfg.method,
        geometry,
        band_rows: rows,
        halo_rows: halo,
        mu0,
        mrf,
        grf,
        schwarz: iterated.then_some(schwarz_opts),
        waves: if iterated {
            schwarz_opts.max_rounds + 1
        } else {
            1
        },
        dynamic: None,
        out,
        tiles: bands
            .iter()
            .enumerate()
            .map(|(index, b)| TileSpec {
                index,
                row0: b.row0,
                rows: b.rows,
            })
            .collect(),
    };
    fresh_job_folder(job)?;
    output::report::write_json(&job.join(MANIFEST), &manifest)?;
    Ok(manifest)
}

/// Create `job/tiles`, empty: a new plan invalidates every tile (and round) of the old one.
fn fresh_job_folder(job: &Path) -> Result<()> {
    let tiles = job.join("tiles");
    for old in [&tiles, &job.join("schwarz"), &job.join("hmm-grf")] {
        if old.exists() {
            std::fs::remove_dir_all(old).map_err(|e| Error::io(old, e))?;
        }
    }
    std::fs::create_dir_all(&tiles).map_err(|e| Error::io(&tiles, e))
}

/// The manifest of job folder `job`.
pub fn load(job: &Path) -> Result<Manifest> {
    let path = job.join(MANIFEST);
    let m: Manifest = output::report::read_json(&path, "a fieldmap job manifest")?;
    if m.format != FORMAT {
        return Err(Error::parse(
            &path,
            Location::File,
            format!("format {:?}, this fieldmap reads {FORMAT:?}", m.format),
        ));
    }
    if m.fieldmap_version != env!("CARGO_PKG_VERSION") {
        return Err(Error::Param(format!(
            "{} was planned by fieldmap {}, this is {}: plan the job again",
            path.display(),
            m.fieldmap_version,
            env!("CARGO_PKG_VERSION")
        )));
    }
    Ok(m)
}

/// `tiles/NNNNN.exr` and `tiles/NNNNN.json` of tile `index`.
pub fn tile_files(job: &Path, index: usize) -> (PathBuf, PathBuf) {
    let dir = job.join("tiles");
    (
        dir.join(format!("{index:05}.exr")),
        dir.join(format!("{index:05}.json")),
    )
}

/// Whether tile `index` is done (its record exists).
pub fn tile_done(job: &Path, index: usize) -> bool {
    tile_files(job, index).1.exists()
}

/// Run tile `index` of job `m` (folder `job`; `cfg` parsed from its `map_args`). `Ok(None)` if
/// it was already done (skipped), else its record.
pub fn run_tile(
    m: &Manifest,
    job: &Path,
    cfg: &StaticConfig,
    backend: Backend,
    index: usize,
    progress: &indicatif::ProgressBar,
) -> Result<Option<TileRecord>> {
    let clock = Instant::now();
    let tile = m.tile(index)?;
    if m.schwarz.is_some() || m.dynamic.is_some() {
        return Err(Error::Param(
            "internal: a Schwarz job's tiles run through jobs::schwarz::step, a dynamic job's \
             through jobs::dynamic::run_tile"
                .into(),
        ));
    }
    if tile_done(job, index) {
        return Ok(None);
    }
    check_input(m, cfg)?;
    let (survey, _) = survey_for(cfg)?;
    let geometry = geometry_for(cfg, &survey)?;
    if geometry != m.geometry {
        return Err(Error::Param(format!(
            "tile {index}: the grid is {geometry:?}, the manifest's {:?}: plan the job again",
            m.geometry
        )));
    }
    let mut ctx = BandContext::new(cfg, backend, geometry, &survey, progress)?;
    if ctx.halo != m.halo_rows {
        return Err(Error::Param(format!(
            "tile {index}: halo {} rows, the manifest's {}: plan the job again",
            ctx.halo, m.halo_rows
        )));
    }
    ctx.mu0 = m.mu0;
    let mut rep = BandedReport {
        solver_converged: true,
        ..BandedReport::default()
    };
    let layers = ctx.band_layers(tile.band(), &mut rep)?;
    // The tile's own totals in its record, as a banded run's sink counts them per band.
    if let (Some(h), Some(m), Some(o)) = (
        layers.get("hits"),
        layers.get("misses"),
        layers.get("observed"),
    ) {
        banded::count_band(h, m, o, &mut rep);
    }
    let (exr, json) = tile_files(job, index);
    output::write_exr(&exr, &layers)?;
    let record = TileRecord {
        tile,
        report: rep,
        accumulate: ctx.accumulate.clone(),
        beams: ctx.beams.len() as u64,
        seconds: clock.elapsed().as_secs_f64(),
        peak_rss_bytes: banded::peak_rss_bytes(),
        schwarz_rounds: None,
        schwarz_last: None,
        dynamic: None,
    };
    // The record last: its presence marks the tile done.
    output::report::write_json(&json, &record)?;
    Ok(Some(record))
}

/// The input must be the one planned on (size and CRC-32).
fn check_input(m: &Manifest, cfg: &impl AsRef<SourceConfig>) -> Result<()> {
    let cfg = cfg.as_ref();
    let now = stamp(&cfg.input)?;
    if now != m.input {
        return Err(Error::Param(format!(
            "{} changed since the job was planned ({} bytes, CRC-32 {:08x}; planned on {} bytes, \
             {:08x}): plan the job again",
            cfg.input.display(),
            now.bytes,
            now.crc32,
            m.input.bytes,
            m.input.crc32
        )));
    }
    Ok(())
}

/// Merge every tile of job `m` (folder `job`) into `dir`: `map.exr`, `map.pgm` + `map.yaml`,
/// `probability.png` and `report.json`, as the banded run writes them, one tile in memory at a
/// time. Refuses, naming them, while tiles are missing.
pub fn merge(
    m: &Manifest,
    job: &Path,
    cfg: &StaticConfig,
    backend: Backend,
    dir: &Path,
) -> Result<BandedReport> {
    let missing: Vec<String> = m
        .tiles
        .iter()
        .filter(|t| !tile_done(job, t.index))
        .map(|t| t.index.to_string())
        .collect();
    if !missing.is_empty() && m.schwarz.is_some() {
        let done = schwarz::complete_rounds(m, job);
        return Err(Error::Pending(format!(
            "{} has finished {done} Schwarz round(s) (at most {} before the layers): run the \
             tiles again (`fieldmap tile {} --all`, or another array) and merge after them",
            job.display(),
            m.schwarz.map_or(0, |s| s.max_rounds),
            job.display()
        )));
    }
    require_tiles(m, job)?;
    check_input(m, cfg)?;
    let (survey, survey_s) = survey_for(cfg)?;
    let mut rep = BandedReport {
        band_rows: m.band_rows,
        halo_rows: m.halo_rows,
        bands: m.tiles.len(),
        solver_converged: true,
        ..BandedReport::default()
    };
    rep.timings_s[0] = survey_s;
    let mut sink = BandSink::create(dir, cfg, &m.geometry)?;
    let mut accumulate = AccumulateReport::default();
    let (mut seconds_max, mut rss_max) = (0.0f64, None::<u64>);
    let mut finals = Vec::new();
    for t in &m.tiles {
        let (record, layers) = read_tile(m, job, t)?;
        sink.push(t.band(), &layers, &mut rep)?;
        let r = &record.report;
        rep.solver_iterations_max = rep.solver_iterations_max.max(r.solver_iterations_max);
        rep.solver_passes_total += r.solver_passes_total;
        rep.solver_rel_residual_max = rep.solver_rel_residual_max.max(r.solver_rel_residual_max);
        rep.solver_converged &= r.solver_converged;
        for k in 1..5 {
            rep.timings_s[k] += r.timings_s[k];
        }
        rep.beams = record.beams;
        accumulate = record.accumulate.clone();
        seconds_max = seconds_max.max(record.seconds);
        rss_max = rss_max.max(record.peak_rss_bytes);
        finals.push(record);
    }
    let schwarz = match m.schwarz {
        Some(_) => Some(schwarz::report(m, job, &finals)?),
        None => None,
    };
    let factor = sink.finish()?;
    rep.peak_rss_bytes = banded::peak_rss_bytes();
    let tiled = serde_json::json!({
        "job": std::path::absolute(job).unwrap_or_else(|_| job.to_path_buf()),
        "tiles": m.tiles.len(),
        "tile_seconds_max": seconds_max,
        "tile_peak_rss_bytes_max": rss_max,
        "mu0": m.mu0,
        "mrf": m.mrf,
        "schwarz": schwarz,
    });
    banded::write_banded_report(
        dir,
        cfg,
        backend,
        &m.geometry,
        &survey,
        &accumulate,
        factor,
        &rep,
        tiled,
    )?;
    Ok(rep)
}

/// Tile `t`'s record and layers, checked against the manifest (the record's tile, the layers'
/// size); errors name the file.
fn read_tile(
    m: &Manifest,
    job: &Path,
    t: &TileSpec,
) -> Result<(TileRecord, crate::grid::LayerSet)> {
    let (exr, json) = tile_files(job, t.index);
    let record: TileRecord = output::report::read_json(&json, "a tile record")?;
    if record.tile != *t {
        return Err(Error::parse(
            &json,
            Location::File,
            format!(
                "the record is of tile {:?}, the manifest's {t:?}",
                record.tile
            ),
        ));
    }
    let layers = output::read_exr(&exr)?;
    let want = m.geometry.rows(t.band());
    if layers.geometry.width != want.width || layers.geometry.height != want.height {
        return Err(Error::parse(
            &exr,
            Location::File,
            format!(
                "{}×{} cells, tile {} is {}×{}",
                layers.geometry.width, layers.geometry.height, t.index, want.width, want.height
            ),
        ));
    }
    Ok((record, layers))
}

/// Every tile of `m` done, or an error naming the missing ones.
fn require_tiles(m: &Manifest, job: &Path) -> Result<()> {
    let missing: Vec<String> = m
        .tiles
        .iter()
        .filter(|t| !tile_done(job, t.index))
        .map(|t| t.index.to_string())
        .collect();
    if missing.is_empty() {
        return Ok(());
    }
    Err(Error::Param(format!(
        "{} of {} tiles not done yet (indices {}): run `fieldmap tile {} --index I` for them",
        missing.len(),
        m.tiles.len(),
        missing.join(", "),
        job.display()
    )))
}

/// The Slurm scripts of a job (`plan --slurm`): `slurm/tiles.sbatch` (a job array over the tiles,
/// at most `throttle` at once, each `fieldmap tile JOB --index $SLURM_ARRAY_TASK_ID`),
/// `slurm/merge.sbatch` and `slurm/submit.sh`, which submits the array and then the merge with
/// `--dependency=afterok` on it. `exe`: the fieldmap binary the nodes run.
pub fn write_slurm(
    m: &Manifest,
    job: &Path,
    exe: &Path,
    throttle: u32,
    ask: SlurmResources<'_>,
) -> Result<PathBuf> {
    let SlurmResources { gpu, mem, cpus } = ask;
    if cpus == Some(0) {
        return Err(Error::Param("--slurm-cpus must be at least 1".into()));
    }
    let job = std::path::absolute(job).map_err(|e| Error::io(job, e))?;
    let dir = job.join("slurm");
    std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
    let q = |p: &Path| shell_quote(&p.display().to_string());
    let mut head = String::from("#!/bin/bash\n");
    head += "#SBATCH --job-name=fieldmap-tiles\n";
    head += &format!(
        "#SBATCH --array=0-{}%{}\n",
        m.tiles.len().saturating_sub(1),
        throttle.max(1)
    );
    head += &format!("#SBATCH --output={}/tile-%a.log\n", dir.display());
    if gpu {
        head += "#SBATCH --gres=gpu:1\n";
    }
    if let Some(mem) = mem {
        head += &format!("#SBATCH --mem={mem}\n");
    }
    if let Some(n) = cpus {
        head += &format!("#SBATCH --cpus-per-task={n}\n");
    }
    head += "#SBATCH --requeue\n";
    // Without CPU binding (TaskPlugin=task/none) a task sees every core of the node: its thread
    // count must come from the request.
    let threads = cpus.map_or(String::new(), |n| format!("export RAYON_NUM_THREADS={n}\n"));
    let tiles = format!(
        "{head}set -euo pipefail\n{threads}exec {} tile {} --index \"$SLURM_ARRAY_TASK_ID\" --quiet\n",
        q(exe),
        q(&job)
    );
    // A job of several waves (Schwarz rounds, hmm-grf's EM then GRF) has its merge find the
    // next wave pending (exit 75) until the last:
    // it then submits the next wave of tiles and itself after them.
    let run_merge = if m.waves > 1 {
        format!(
            "set -uo pipefail\nrc=0\n{} merge {} --quiet || rc=$?\nif [ \"$rc\" -eq 75 ]; then\n  \
             cd {}\n  array=$(sbatch --parsable tiles.sbatch) || exit 1\n  \
             sbatch --parsable --dependency=afterok:\"${{array%%;*}}\" merge.sbatch || exit 1\n  \
             exit 0\nfi\nexit \"$rc\"\n",
            q(exe),
            q(&job),
            q(&dir)
        )
    } else {
        format!(
            "set -euo pipefail\nexec {} merge {} --quiet\n",
            q(exe),
            q(&job)
        )
    };
    let merge = format!(
        "#!/bin/bash\n#SBATCH --job-name=fieldmap-merge\n#SBATCH --output={}/merge-%j.log\n{}{run_merge}",
        dir.display(),
        mem.map_or(String::new(), |m| format!("#SBATCH --mem={m}\n")),
    );
    let submit = format!(
        "#!/bin/bash\n# Submit the tiles as a job array, then the merge once all of them succeeded.\n\
         set -euo pipefail\ncd {}\narray=$(sbatch --parsable tiles.sbatch)\n\
         merge=$(sbatch --parsable --dependency=afterok:\"${{array%%;*}}\" merge.sbatch)\n\
         echo \"tiles: job $array, merge: job $merge\"\n",
        q(&dir)
    );
    for (name, text) in [
        ("tiles.sbatch", tiles),
        ("merge.sbatch", merge),
        ("submit.sh", submit),
    ] {
        let path = dir.join(name);
        output::write_atomic_bytes(&path, text.as_bytes())?;
        set_executable(&path)?;
    }
    Ok(dir.join("submit.sh"))
}

/// What each Slurm task asks for (`plan --slurm-gpu`, `--slurm-mem`, `--slurm-cpus`).
#[derive(Debug, Clone, Copy, Default)]
pub struct SlurmResources<'a> {
    /// One GPU per tile (`--gres=gpu:1`).
    pub gpu: bool,
    /// Memory per task (`--mem`), for the tiles and the merge.
    pub mem: Option<&'a str>,
    /// CPUs per tile (`--cpus-per-task`, and the tile's `RAYON_NUM_THREADS`).
    pub cpus: Option<u32>,
}

fn set_executable(path: &Path) -> Result<()> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o755))
            .map_err(|e| Error::io(path, e))?;
    }
    Ok(())
}

/// `s` as one word for bash.
fn shell_quote(s: &str) -> String {
    if s.bytes()
        .all(|b| b.is_ascii_alphanumeric() || b"/._-+:=@%,".contains(&b))
    {
        s.to_string()
    } else {
        format!("'{}'", s.replace('\'', r"'\''"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shell_words_survive_quoting() {
        assert_eq!(shell_quote("/a/b-c_d.e"), "/a/b-c_d.e");
        assert_eq!(shell_quote("a b"), "'a b'");
        assert_eq!(shell_quote("it's"), r"'it'\''s'");
    }

    #[test]
    fn a_stamp_is_size_and_crc() {
        let dir = std::env::temp_dir().join(format!("fieldmap-stamp-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("x");
        std::fs::write(&f, b"123456789").unwrap();
        let s = stamp(&f).unwrap();
        // CRC-32 (IEEE) of "123456789", the standard check value.
        assert_eq!((s.bytes, s.crc32), (9, 0xcbf4_3926));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
