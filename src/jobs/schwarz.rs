//! The rounds of a tiled `mrf-predict` job: the two-level Schwarz iteration of
//! [`crate::methods::static_map::schwarz`] as waves of tile jobs.
//!
//! Every wave runs every tile once; what a tile does is decided by the files of the job:
//! - round 1 starts from the whole-grid run's Newton start (per cell, from the counts);
//! - round `r + 1` starts from round `r`: the tile reads every tile's record of round `r` (its
//!   block sums and change) and the rows at the seams, computes the coarse step (the same in every
//!   tile: sequential arithmetic on the same bytes), and its ring rows of `z_r + P e_r`;
//! - when round `r` met the tolerance (or was the last allowed) the tile writes its layers instead,
//!   into `tiles/` like any other method's tile, and `merge` proceeds as for them.
//!
//! Files: `schwarz/counts/NNNNN.u32` (the tile's window counts, made once: later rounds do not read
//! the log again), `schwarz/rRRRR/NNNNN.f64` (the tile's own rows after round R, f64 little-endian,
//! south to north) and `schwarz/rRRRR/NNNNN.json` (its record, written last: the round is done
//! for the tile when it exists). A tile in round `r + 1` deletes its `.f64` of round `r − 1`, which no
//! tile reads any more. All writes are atomic, so a killed tile leaves nothing that counts, and a
//! rerun of a wave redoes only the tiles whose record is missing.

use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::time::Instant;

use super::{Manifest, TileRecord, TileSpec, check_input, tile_done, tile_files};
use crate::banded::{self, BandContext, BandedReport};
use crate::error::{Error, Location, Result};
use crate::evidence::{AccumulateReport, Backend, Counts};
use crate::grid::RowBand;
use crate::mapping::{StaticConfig, geometry_for, survey_for};
use crate::methods::static_map::beam_model::BeamCounts;
use crate::methods::static_map::laplace::NewtonOptions;
use crate::methods::static_map::mrf::MrfConfig;
use crate::methods::static_map::schwarz::{
    self, BlockSums, CoarseGrid, CoarseReport, SchwarzReport, Seam,
};
use crate::output;

/// What one tile did in one round (`schwarz/rRRRR/NNNNN.json`).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct RoundRecord {
    /// The round (1-based).
    pub round: usize,
    /// The tile.
    pub tile: TileSpec,
    /// Largest change of its rows in this round's local solve, log odds.
    pub change: f64,
    /// Its share of the coarse step after the round.
    pub sums: BlockSums,
    /// Newton steps of the local solve.
    pub newton_steps: usize,
    /// The coarse step that started this round (of round − 1; `None` for round 1).
    pub coarse_before: Option<CoarseReport>,
    /// Wall seconds of the tile job.
    pub seconds: f64,
    /// Peak resident memory of the tile's process, bytes.
    pub peak_rss_bytes: Option<u64>,
}

/// What a tile job did.
#[derive(Debug, Clone)]
pub enum Step {
    /// The tile's layers were already written.
    Skipped,
    /// The tile has done the current round; others have not yet.
    Waiting {
        /// The round in progress.
        round: usize,
    },
    /// The tile ran a round.
    Round {
        /// Its record.
        record: Box<RoundRecord>,
    },
    /// The iteration had converged (or run out of rounds): the tile wrote its layers.
    Final {
        /// Its record.
        record: Box<TileRecord>,
    },
}

/// The Schwarz options of job `m` (an iterating job's manifest has them).
fn schwarz_options(m: &Manifest) -> Result<crate::methods::static_map::schwarz::SchwarzOptions> {
    m.schwarz
        .ok_or_else(|| Error::Param("the manifest has no Schwarz options".into()))
}

/// The configuration every tile of job `m` runs: the run's, with the plan's fitted values and no fit.
pub fn fitted_config(m: &Manifest, cfg: &StaticConfig) -> Result<MrfConfig> {
    let f = m
        .mrf
        .ok_or_else(|| Error::Param("the manifest has no fitted mrf-predict parameters".into()))?;
    Ok(MrfConfig {
        fit: crate::methods::static_map::mrf::FitMode::Off,
        j: f.j,
        lambda: f.lambda,
        mu0: f.mu0,
        reg_sigma: f.reg_sigma,
        ..cfg.mrf
    })
}

/// Rows the counts of a tile's window reach beyond its ring: the registration spread's kernel
/// radius (`beam_model::registered`, `ceil(3σ)` cells).
pub fn registration_reach(reg_sigma: f64, resolution: f64) -> u32 {
    let s = reg_sigma / resolution;
    if s.is_nan() || s <= 0.0 {
        0
    } else {
        (3.0 * s).ceil() as u32
    }
}

fn round_dir(job: &Path, round: usize) -> PathBuf {
    job.join("schwarz").join(format!("r{round:04}"))
}

/// `schwarz/rRRRR/NNNNN.f64` and `.json` of tile `index` in `round`.
pub fn round_files(job: &Path, round: usize, index: usize) -> (PathBuf, PathBuf) {
    let d = round_dir(job, round);
    (
        d.join(format!("{index:05}.f64")),
        d.join(format!("{index:05}.json")),
    )
}

/// The rounds every tile has finished (0: none).
pub fn complete_rounds(m: &Manifest, job: &Path) -> usize {
    let mut r = 0;
    while m
        .tiles
        .iter()
        .all(|t| round_files(job, r + 1, t.index).1.exists())
    {
        r += 1;
    }
    r
}

fn read_record(job: &Path, round: usize, t: &TileSpec) -> Result<RoundRecord> {
    let path = round_files(job, round, t.index).1;
    let r: RoundRecord = output::report::read_json(&path, "a Schwarz round record")?;
    if r.tile != *t || r.round != round {
        return Err(Error::parse(
            &path,
            Location::File,
            format!(
                "the record is of tile {:?} round {}, expected {t:?} round {round}",
                r.tile, r.round
            ),
        ));
    }
    Ok(r)
}

fn f64_bytes(v: &[f64]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// Rows `part` of tile `t`'s values in `path` (`width` columns, rows from `t.row0` north).
fn read_rows(path: &Path, width: u32, t: &TileSpec, part: RowBand) -> Result<Vec<f64>> {
    let w = width as u64;
    let want = t.rows as u64 * w * 8;
    let mut f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let len = f.metadata().map_err(|e| Error::io(path, e))?.len();
    if len != want {
        return Err(Error::parse(
            path,
            Location::File,
            format!("{len} bytes, a tile of {} rows holds {want}", t.rows),
        ));
    }
    f.seek(SeekFrom::Start((part.row0 - t.row0) as u64 * w * 8))
        .map_err(|e| Error::io(path, e))?;
    let mut buf = vec![0u8; part.rows as usize * width as usize * 8];
    f.read_exact(&mut buf).map_err(|e| Error::io(path, e))?;
    Ok(buf
        .chunks_exact(8)
        .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")))
        .collect())
}

fn intersect(a: RowBand, b: RowBand) -> Option<RowBand> {
    let lo = a.row0.max(b.row0);
    let hi = (a.row0 + a.rows).min(b.row0 + b.rows);
    (lo < hi).then(|| RowBand {
        row0: lo,
        rows: hi - lo,
    })
}

/// What counting a tile's window read from the log (`schwarz/counts/NNNNN.json`).
#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
struct Counted {
    accumulate: AccumulateReport,
    beams: u64,
}

/// The tile's window counts, from its cache or counted from the log (then cached).
fn window_counts(
    m: &Manifest,
    job: &Path,
    cfg: &StaticConfig,
    backend: Backend,
    tile: &TileSpec,
    progress: &indicatif::ProgressBar,
) -> Result<(Counts, RowBand, Counted)> {
    let dir = job.join("schwarz").join("counts");
    let path = dir.join(format!("{:05}.u32", tile.index));
    let facts = dir.join(format!("{:05}.json", tile.index));
    let geometry = m.geometry;
    let window = {
        let lo = tile.row0.saturating_sub(m.halo_rows);
        let hi = (tile.row0 + tile.rows + m.halo_rows).min(geometry.height);
        RowBand {
            row0: lo,
            rows: hi - lo,
        }
    };
    let n = window.rows as usize * geometry.width as usize;
    if let Ok(bytes) = std::fs::read(&path) {
        if bytes.len() != 8 * n {
            return Err(Error::parse(
                &path,
                Location::File,
                format!("{} bytes, the tile's window holds {}", bytes.len(), 8 * n),
            ));
        }
        let v: Vec<u32> = bytes
            .chunks_exact(4)
            .map(|b| u32::from_le_bytes(b.try_into().expect("4 bytes")))
            .collect();
        let counted: Counted = output::report::read_json(&facts, "a tile's counting record")?;
        return Ok((
            Counts {
                geometry: geometry.rows(window),
                hits: v[..n].to_vec(),
                misses: v[n..].to_vec(),
                weight: 1.0,
            },
            window,
            counted,
        ));
    }
    check_input(m, cfg)?;
    let (survey, _) = survey_for(cfg)?;
    let g = geometry_for(cfg, &survey)?;
    if g != geometry {
        return Err(Error::Param(format!(
            "tile {}: the grid is {g:?}, the manifest's {geometry:?}: plan the job again",
            tile.index
        )));
    }
    let ctx = BandContext::with_halo(cfg, backend, geometry, &survey, progress, m.halo_rows)?;
    debug_assert_eq!(ctx.window(tile.band()), window);
    let counts = ctx.window_counts(window)?;
    std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
    let bytes: Vec<u8> = counts
        .hits
        .iter()
        .chain(&counts.misses)
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let counted = Counted {
        accumulate: ctx.accumulate.clone(),
        beams: ctx.beams.len() as u64,
    };
    // The record first: the counts' presence implies it.
    output::report::write_json(&facts, &counted)?;
    output::write_atomic_bytes(&path, &bytes)?;
    Ok((counts, window, counted))
}

/// The iterate on rows `ring` after round `round` (≥ 1) and the coarse step that produced it, with
/// the round's largest local change.
fn iterate_after(
    m: &Manifest,
    job: &Path,
    grid: &CoarseGrid,
    mcfg: &MrfConfig,
    round: usize,
    ring: RowBand,
) -> Result<(Vec<f64>, CoarseReport, f64)> {
    let w = m.geometry.width;
    let records: Vec<RoundRecord> = m
        .tiles
        .iter()
        .map(|t| read_record(job, round, t))
        .collect::<Result<_>>()?;
    let change = records.iter().fold(0.0f64, |a, r| a.max(r.change));
    let mut sorted: Vec<&TileSpec> = m.tiles.iter().collect();
    sorted.sort_by_key(|t| t.row0);
    let row = |t: &TileSpec, r: u32| {
        read_rows(
            &round_files(job, round, t.index).0,
            w,
            t,
            RowBand { row0: r, rows: 1 },
        )
    };
    let mut rows = Vec::new();
    for p in sorted.windows(2) {
        rows.push((p[1].row0, row(p[0], p[1].row0 - 1)?, row(p[1], p[1].row0)?));
    }
    let seams: Vec<Seam<'_>> = rows
        .iter()
        .map(|(r, s, n)| Seam {
            north_row: *r,
            south: s,
            north: n,
        })
        .collect();
    let sums: Vec<(RowBand, &BlockSums)> =
        records.iter().map(|r| (r.tile.band(), &r.sums)).collect();
    let (e, coarse) = schwarz::coarse_correction(grid, &mcfg.model().prior, &sums, &seams)?;
    let mut x = read_iterate(m, job, round, ring)?;
    grid.prolong(&e, ring, &mut x);
    Ok((x, coarse, change))
}

/// Run the next step of tile `index` of the Schwarz job `m` (module docs).
pub fn step(
    m: &Manifest,
    job: &Path,
    cfg: &StaticConfig,
    backend: Backend,
    index: usize,
    progress: &indicatif::ProgressBar,
) -> Result<Step> {
    let clock = Instant::now();
    let tile = m.tile(index)?;
    if tile_done(job, index) {
        return Ok(Step::Skipped);
    }
    let opts = schwarz_options(m)?;
    let done = complete_rounds(m, job);
    if round_files(job, done + 1, index).1.exists() {
        return Ok(Step::Waiting { round: done + 1 });
    }
    let g = m.geometry;
    let t_ev = Instant::now();
    let (counts, cwin, counted) = window_counts(m, job, cfg, backend, &tile, progress)?;
    if m.method == crate::methods::static_map::StaticMethod::Grf {
        return grf_step(
            m, job, cfg, backend, tile, done, counts, cwin, counted, clock,
        );
    }
    let mcfg = fitted_config(m, cfg)?;
    let model = mcfg.model();
    let win = schwarz::windows(g.height, tile.band(), opts.overlap);
    let beams = BeamCounts::from_counts(&counts).registered(mcfg.reg_sigma / g.resolution);
    let evidence_s = t_ev.elapsed().as_secs_f64();
    let solve_beams = schwarz::beams_rows(&beams, &g, cwin, win.solve);
    let tiles: Vec<RowBand> = m.tiles.iter().map(|t| t.band()).collect();
    let grid = CoarseGrid::new(&g, &tiles, opts.block)?;
    let t_m = Instant::now();
    let (x_ring, coarse, converged) = if done == 0 {
        let ring_beams = schwarz::beams_rows(&beams, &g, cwin, win.ring);
        (schwarz::start(&ring_beams, &model), None, false)
    } else {
        let (x, coarse, change) = iterate_after(m, job, &grid, &mcfg, done, win.ring)?;
        let met = change < opts.tol && coarse.step_max < opts.tol;
        (x, Some(coarse), met)
    };
    if converged || done >= opts.max_rounds {
        let own = counts_rows(&counts, cwin, tile.band());
        let layers = schwarz::tile_layers(
            &g,
            &win,
            &own,
            &solve_beams,
            &x_ring,
            &model,
            cfg.ogm.break_even(),
        )?;
        let timings = [evidence_s, t_m.elapsed().as_secs_f64()];
        return finish(
            job, tile, layers, converged, done, coarse, counted, timings, clock,
        );
    }
    let newton = NewtonOptions {
        solve: mcfg.solve,
        step_tol: mcfg.newton_tol,
        ..NewtonOptions::default()
    };
    let r = schwarz::tile_round(
        &grid,
        &g,
        &win,
        &solve_beams,
        &x_ring,
        &model,
        &opts.local_newton(&newton),
        backend,
        cfg.source.max_tile_cells,
    )?;
    write_round(
        job,
        tile,
        done + 1,
        r.z,
        r.change,
        r.sums,
        r.newton.steps,
        coarse,
        clock,
    )
}

/// Write tile `tile`'s round `round`: its values, then its record (which marks it done); drop its
/// values of round − 2, which no tile reads any more.
#[expect(clippy::too_many_arguments, reason = "the record's fields")]
fn write_round(
    job: &Path,
    tile: TileSpec,
    round: usize,
    z: Vec<f64>,
    change: f64,
    sums: BlockSums,
    newton_steps: usize,
    coarse_before: Option<CoarseReport>,
    clock: Instant,
) -> Result<Step> {
    let (f64_path, json) = round_files(job, round, tile.index);
    let dir = round_dir(job, round);
    std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
    output::write_atomic_bytes(&f64_path, &f64_bytes(&z))?;
    let record = RoundRecord {
        round,
        tile,
        change,
        sums,
        newton_steps,
        coarse_before,
        seconds: clock.elapsed().as_secs_f64(),
        peak_rss_bytes: banded::peak_rss_bytes(),
    };
    output::report::write_json(&json, &record)?;
    if round >= 3 {
        // Every tile has finished round − 1, the last round to read round − 2's values.
        let _ = std::fs::remove_file(round_files(job, round - 2, tile.index).0);
    }
    Ok(Step::Round {
        record: Box::new(record),
    })
}

/// Write tile `tile`'s layers and its final record (`tiles/`, as any method's tile).
/// `timings`: evidence and method seconds.
#[expect(clippy::too_many_arguments, reason = "the record's fields")]
fn finish(
    job: &Path,
    tile: TileSpec,
    layers: crate::grid::LayerSet,
    converged: bool,
    rounds: usize,
    coarse: Option<CoarseReport>,
    counted: Counted,
    timings: [f64; 2],
    clock: Instant,
) -> Result<Step> {
    let (exr, json) = tile_files(job, tile.index);
    output::write_exr(&exr, &layers)?;
    let mut timings_s = [0.0; 5];
    timings_s[2] = timings[0];
    timings_s[3] = timings[1];
    let record = TileRecord {
        tile,
        report: BandedReport {
            solver_converged: converged,
            timings_s,
            ..BandedReport::default()
        },
        accumulate: counted.accumulate,
        beams: counted.beams,
        seconds: clock.elapsed().as_secs_f64(),
        peak_rss_bytes: banded::peak_rss_bytes(),
        schwarz_rounds: Some(rounds),
        schwarz_last: coarse,
        dynamic: None,
    };
    output::report::write_json(&json, &record)?;
    Ok(Step::Final {
        record: Box::new(record),
    })
}

/// The values of rows `rows` after round `round`, from the tiles' files.
fn read_iterate(m: &Manifest, job: &Path, round: usize, rows: RowBand) -> Result<Vec<f64>> {
    let mut sorted: Vec<&TileSpec> = m.tiles.iter().collect();
    sorted.sort_by_key(|t| t.row0);
    let mut x = Vec::with_capacity(rows.rows as usize * m.geometry.width as usize);
    for t in sorted {
        if let Some(part) = intersect(rows, t.band()) {
            x.extend(read_rows(
                &round_files(job, round, t.index).0,
                m.geometry.width,
                t,
                part,
            )?);
        }
    }
    Ok(x)
}

/// A `grf` tile's step (module docs of `methods::static_map::grf_tiles`): no coarse level, the
/// round's iterate on the regression window read from the tiles' files.
#[expect(clippy::too_many_arguments, reason = "the step's state")]
fn grf_step(
    m: &Manifest,
    job: &Path,
    cfg: &StaticConfig,
    backend: Backend,
    tile: TileSpec,
    done: usize,
    counts: Counts,
    cwin: RowBand,
    counted: Counted,
    clock: Instant,
) -> Result<Step> {
    use crate::methods::static_map::grf_tiles;
    let opts = schwarz_options(m)?;
    let fitted = m
        .grf
        .ok_or_else(|| Error::Param("the manifest has no fitted grf parameters".into()))?;
    let g = m.geometry;
    let setup = fitted.setup(backend);
    let win = grf_tiles::windows(
        g.height,
        tile.band(),
        opts.overlap,
        fitted.tile,
        fitted.margin,
    );
    let t_ev = Instant::now();
    let beams = BeamCounts::from_counts(&counts).registered(fitted.reg_sigma / g.resolution);
    let beams = schwarz::beams_rows(&beams, &g, cwin, win.regress);
    let evidence_s = t_ev.elapsed().as_secs_f64();
    let t_m = Instant::now();
    let (x, converged) = if done == 0 {
        (
            crate::methods::static_map::grf_laplace::start(&beams, setup.mu0),
            false,
        )
    } else {
        let change = m
            .tiles
            .iter()
            .map(|t| read_record(job, done, t).map(|r| r.change))
            .collect::<Result<Vec<f64>>>()?
            .into_iter()
            .fold(0.0f64, f64::max);
        (read_iterate(m, job, done, win.regress)?, change < opts.tol)
    };
    if converged || done >= opts.max_rounds {
        let own = counts_rows(&counts, cwin, tile.band());
        let layers =
            grf_tiles::tile_layers(&g, &win, &own, &beams, &x, &setup, cfg.ogm.break_even())?;
        let timings = [evidence_s, t_m.elapsed().as_secs_f64()];
        return finish(
            job, tile, layers, converged, done, None, counted, timings, clock,
        );
    }
    let (z, change, steps) = grf_tiles::tile_round(&g, &win, &beams, &x, &setup)?;
    write_round(
        job,
        tile,
        done + 1,
        z,
        change,
        BlockSums::default(),
        steps,
        None,
        clock,
    )
}

/// Rows `part` of counts laid out on rows `of`.
fn counts_rows(c: &Counts, of: RowBand, part: RowBand) -> Counts {
    let w = c.geometry.width as usize;
    let k0 = (part.row0 - of.row0) as usize * w;
    let k1 = k0 + part.rows as usize * w;
    Counts {
        geometry: c.geometry.rows(RowBand {
            row0: part.row0 - of.row0,
            rows: part.rows,
        }),
        hits: c.hits[k0..k1].to_vec(),
        misses: c.misses[k0..k1].to_vec(),
        weight: c.weight,
    }
}

/// The whole iteration's report from the job's records (for `merge`), with the tiles' final records.
pub fn report(m: &Manifest, job: &Path, finals: &[TileRecord]) -> Result<SchwarzReport> {
    let opts = schwarz_options(m)?;
    let rounds = finals
        .iter()
        .filter_map(|r| r.schwarz_rounds)
        .max()
        .unwrap_or(0);
    let mut rep = SchwarzReport {
        tol: opts.tol,
        ..SchwarzReport::default()
    };
    for r in 1..=rounds {
        let recs: Vec<RoundRecord> = m
            .tiles
            .iter()
            .map(|t| read_record(job, r, t))
            .collect::<Result<_>>()?;
        let change = recs.iter().fold(0.0f64, |a, x| a.max(x.change));
        let steps = recs.iter().map(|x| x.newton_steps).max().unwrap_or(0);
        let coarse = if r < rounds {
            read_record(job, r + 1, &m.tiles[0])?.coarse_before
        } else {
            finals.first().and_then(|f| f.schwarz_last.clone())
        }
        .unwrap_or_default();
        rep.push(change, coarse, steps);
        rep.tile_seconds_max
            .push(recs.iter().fold(0.0f64, |a, x| a.max(x.seconds)));
        rep.tile_peak_rss_bytes_max
            .push(recs.iter().map(|x| x.peak_rss_bytes).max().flatten());
    }
    if m.method == crate::methods::static_map::StaticMethod::Grf {
        rep.coarse.clear(); // grf has no coarse level
    }
    Ok(rep)
}
