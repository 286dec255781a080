//! `plan`, `tile` and `merge`: a static or dynamic map as tile jobs (`crate::jobs`). The job's
//! `map static` (or, with `plan --dynamic`, `map dynamic`) arguments are kept verbatim in the
//! manifest and parsed again by every tile and by the merge, with the same parser and validation
//! as the map command itself.

use std::path::{Path, PathBuf};
use std::process::{Child, Command};

use anyhow::{Context, Result, bail};
use clap::{Args, CommandFactory, FromArgMatches, Parser};

use super::config::{in_input, map_dynamic_config, map_static_config, progress, resolve_backend};
use super::{MapDynamicArgs, MapStaticArgs};
use crate::evidence::Backend;
use crate::jobs::dynamic::DynamicStep;
use crate::jobs::{self, Manifest};
use crate::mapping::StaticConfig;
use crate::methods::dynamic::DynamicConfig;
use crate::methods::static_map::schwarz::{self, SchwarzOptions};

/// `fieldmap plan`.
#[derive(Debug, Args)]
pub struct PlanArgs {
    /// Job folder to write: manifest.json, tiles/ (the tiles' results), slurm/ (with --slurm).
    #[arg(long)]
    pub job: PathBuf,
    /// Rows per tile (rounded up to a multiple of 16). Default: --band-rows of the map arguments,
    /// else tiles of about 32 Mi cells (as banded runs).
    #[arg(long)]
    pub tile_rows: Option<u32>,
    /// The map arguments are `map dynamic`'s (method hmm or hmm-grf). The tiles are the bands of
    /// rows that map dynamic would process one after another (set by its --codes-budget-mib);
    /// plan fits the emission to every band's counts, and merge the prior share of dynamic cells
    /// to every tile's cells. hmm-grf runs two waves of tiles (EM, then the GRF step and the
    /// layers): merge exits 75 until the second is done.
    #[arg(long, conflicts_with = "tile_rows")]
    pub dynamic: bool,
    /// Also write Slurm scripts: JOB/slurm/tiles.sbatch (a job array over the tiles),
    /// merge.sbatch and submit.sh (the array, then the merge with --dependency=afterok).
    #[arg(long)]
    pub slurm: bool,
    /// With --slurm: at most this many tiles at once (the array's `%` throttle).
    #[arg(long, default_value_t = 16)]
    pub slurm_throttle: u32,
    /// With --slurm: ask for one GPU per tile (`--gres=gpu:1`).
    #[arg(long)]
    pub slurm_gpu: bool,
    /// With --slurm: memory per task (`--mem`, e.g. 8G); default the cluster's.
    #[arg(long)]
    pub slurm_mem: Option<String>,
    /// With --slurm: CPUs per tile (`--cpus-per-task`, and the tile's thread count,
    /// RAYON_NUM_THREADS, so that a cluster without CPU binding does not run a thread per core
    /// of the node in every task); default the cluster's, and a thread per CPU the task sees.
    #[arg(long)]
    pub slurm_cpus: Option<u32>,
    /// mrf-predict: overlap rows on each side of a tile's local solve (at least 23).
    #[arg(long, default_value_t = schwarz::DEFAULT_OVERLAP)]
    pub schwarz_overlap: u32,
    /// mrf-predict: side of the coarse correction's blocks, cells.
    #[arg(long, default_value_t = schwarz::DEFAULT_BLOCK)]
    pub schwarz_block: u32,
    /// mrf-predict: stop when a round moves no cell by more than this (log odds).
    #[arg(long, default_value_t = schwarz::DEFAULT_TOL)]
    pub schwarz_tol: f64,
    /// mrf-predict: most Schwarz rounds (waves of tiles) before the layers.
    #[arg(long, default_value_t = schwarz::DEFAULT_MAX_ROUNDS)]
    pub schwarz_max_rounds: usize,
    /// Quiet: no progress, no summary.
    #[arg(long)]
    pub quiet: bool,
    /// The job's `map static` arguments (with --dynamic, `map dynamic`'s), after `--` (`--input`
    /// a file, not stdin).
    #[arg(last = true, required = true)]
    pub map_args: Vec<String>,
}

/// `fieldmap tile`.
#[derive(Debug, Args)]
pub struct TileArgs {
    /// The job folder (from `fieldmap plan`).
    pub job: PathBuf,
    /// The tile to run. Default: SLURM_ARRAY_TASK_ID, else JOB_COMPLETION_INDEX (Kubernetes
    /// indexed jobs), unless --all.
    #[arg(long, conflicts_with = "all")]
    pub index: Option<usize>,
    /// Run every tile not done yet, as child processes of this binary, --jobs at a time.
    #[arg(long)]
    pub all: bool,
    /// With --all: tiles at once.
    #[arg(long, default_value_t = 1, requires = "all")]
    pub jobs: usize,
    /// Quiet: no progress, no summary.
    #[arg(long)]
    pub quiet: bool,
}

/// `fieldmap merge`.
#[derive(Debug, Args)]
pub struct MergeArgs {
    /// The job folder (from `fieldmap plan`).
    pub job: PathBuf,
    /// Quiet: no summary.
    #[arg(long)]
    pub quiet: bool,
}

/// `map static`'s parser, for the manifest's arguments.
#[derive(Debug, Parser)]
#[command(name = "fieldmap map static", no_binary_name = true)]
struct MapArgsOnly {
    #[command(flatten)]
    a: MapStaticArgs,
}

fn parse_map_args(args: &[String]) -> Result<MapStaticArgs> {
    parse_job_args::<MapArgsOnly>("static", args).map(|m| m.a)
}

/// A job's `map VERB` arguments parsed by `P`, refused (naming them) where the method would
/// ignore flags, as on the command line (`super::unused`).
fn parse_job_args<P: CommandFactory + FromArgMatches>(verb: &str, args: &[String]) -> Result<P> {
    let what = format!("the job's map {verb} arguments");
    let m = P::command()
        .try_get_matches_from(args)
        .map_err(|e| anyhow::anyhow!("{what}: {e}"))?;
    if let Some(msg) = super::unused::unused_flags(verb, &m) {
        anyhow::bail!("{what}: {msg}");
    }
    P::from_arg_matches(&m).map_err(|e| anyhow::anyhow!("{what}: {e}"))
}

/// `map dynamic`'s parser, for a dynamic job's arguments.
#[derive(Debug, Parser)]
#[command(name = "fieldmap map dynamic", no_binary_name = true)]
struct MapDynamicArgsOnly {
    #[command(flatten)]
    a: MapDynamicArgs,
}

fn parse_dynamic_args(args: &[String]) -> Result<MapDynamicArgs> {
    parse_job_args::<MapDynamicArgsOnly>("dynamic", args).map(|m| m.a)
}

/// A dynamic job's configuration and backend, its relative paths resolved in the plan's folder.
fn dynamic_job_config(m: &Manifest, quiet: bool) -> Result<(DynamicConfig, Backend)> {
    let mut a = parse_dynamic_args(&m.map_args)?;
    let input = m.cwd.join(&a.input);
    a.evidence.quiet |= quiet;
    let cfg = map_dynamic_config(&a, input)?;
    let backend = resolve_backend(a.evidence.backend, a.evidence.quiet)?;
    Ok((cfg, backend))
}

/// The job's configuration and backend, its relative paths resolved in the plan's folder.
fn job_config(m: &Manifest, quiet: bool) -> Result<(MapStaticArgs, StaticConfig, Backend)> {
    let mut a = parse_map_args(&m.map_args)?;
    let input = m.cwd.join(&a.input);
    a.evidence.quiet |= quiet;
    let cfg = map_static_config(&a, input)?;
    let backend = resolve_backend(a.evidence.backend, a.evidence.quiet)?;
    Ok((a, cfg, backend))
}

pub(super) fn plan(p: PlanArgs) -> Result<()> {
    let m = if p.dynamic {
        plan_dynamic(&p)?
    } else {
        plan_static(&p)?
    };
    let submit = if p.slurm {
        let exe = std::env::current_exe().context("the fieldmap binary's path")?;
        Some(jobs::write_slurm(
            &m,
            &p.job,
            &exe,
            p.slurm_throttle,
            jobs::SlurmResources {
                gpu: p.slurm_gpu,
                mem: p.slurm_mem.as_deref(),
                cpus: p.slurm_cpus,
            },
        )?)
    } else {
        None
    };
    if !p.quiet {
        eprintln!(
            "{}: {} tiles of {} rows (halo {}) over {}×{} cells → {}",
            p.job.display(),
            m.tiles.len(),
            m.band_rows,
            m.halo_rows,
            m.geometry.width,
            m.geometry.height,
            m.out.display()
        );
        match submit {
            Some(s) => eprintln!("submit: {}", s.display()),
            None => eprintln!(
                "run: fieldmap tile {} --all --jobs N (or --index I per tile), then fieldmap \
                 merge {}",
                p.job.display(),
                p.job.display()
            ),
        }
    }
    Ok(())
}

fn plan_dynamic(p: &PlanArgs) -> Result<Manifest> {
    let mut a = parse_dynamic_args(&p.map_args)?;
    if a.input.as_os_str() == "-" {
        bail!("plan: --input - (stdin) cannot be read by every tile: give the log as a file");
    }
    a.evidence.quiet |= p.quiet;
    let cwd = std::env::current_dir().context("the current folder")?;
    let cfg = map_dynamic_config(&a, a.input.clone())?;
    let backend = resolve_backend(a.evidence.backend, a.evidence.quiet)?;
    let input = cfg.source.input.clone();
    let pb = progress(a.evidence.quiet, "plan: the fitted band's scans");
    let out = cwd.join(&a.out);
    let m = jobs::dynamic::plan(&cfg, backend, &p.job, p.map_args.clone(), cwd, out, &pb)
        .map_err(|e| in_input(e, &input))?;
    pb.finish_and_clear();
    Ok(m)
}

fn plan_static(p: &PlanArgs) -> Result<Manifest> {
    let mut a = parse_map_args(&p.map_args)?;
    if a.input.as_os_str() == "-" {
        bail!("plan: --input - (stdin) cannot be read by every tile: give the log as a file");
    }
    a.evidence.quiet |= p.quiet;
    let cwd = std::env::current_dir().context("the current folder")?;
    let cfg = map_static_config(&a, a.input.clone())?;
    let backend = resolve_backend(a.evidence.backend, a.evidence.quiet)?;
    let input = cfg.source.input.clone();
    let context = |e| in_input(e, &input);
    let pb = progress(a.evidence.quiet, "plan: scans");
    let out = cwd.join(&a.out);
    let m = jobs::plan(
        &cfg,
        backend,
        p.tile_rows.or(a.band_rows),
        &p.job,
        p.map_args.clone(),
        cwd,
        out,
        SchwarzOptions {
            overlap: p.schwarz_overlap,
            block: p.schwarz_block,
            tol: p.schwarz_tol,
            max_rounds: p.schwarz_max_rounds,
        },
        &pb,
    )
    .map_err(context)?;
    pb.finish_and_clear();
    Ok(m)
}

/// The tile index from the flags or the scheduler's environment.
fn tile_index(t: &TileArgs) -> Result<usize> {
    if let Some(i) = t.index {
        return Ok(i);
    }
    for var in ["SLURM_ARRAY_TASK_ID", "JOB_COMPLETION_INDEX"] {
        if let Ok(v) = std::env::var(var) {
            return v
                .trim()
                .parse()
                .with_context(|| format!("{var}={v:?} is not a tile index"));
        }
    }
    bail!(
        "which tile? give --index I (or set SLURM_ARRAY_TASK_ID / JOB_COMPLETION_INDEX), or --all"
    )
}

/// The job folder, absolute (the map arguments are resolved in the plan's folder).
fn job_dir(job: &Path) -> Result<(PathBuf, Manifest)> {
    let dir = std::path::absolute(job).with_context(|| format!("{}", job.display()))?;
    let m = jobs::load(&dir)?;
    Ok((dir, m))
}

pub(super) fn tile(t: TileArgs) -> Result<()> {
    let (dir, m) = job_dir(&t.job)?;
    if t.all {
        return tile_all(&dir, &m, t.jobs.max(1), t.quiet);
    }
    let index = tile_index(&t)?;
    if m.dynamic.is_some() {
        return tile_dynamic(&dir, &m, index, t.quiet);
    }
    let (_, cfg, backend) = job_config(&m, t.quiet)?;
    let pb = progress(t.quiet, &format!("tile {index}: scans"));
    let input = cfg.source.input.clone();
    if m.schwarz.is_some() {
        let step = jobs::schwarz::step(&m, &dir, &cfg, backend, index, &pb)
            .map_err(|e| in_input(e, &input))
            .with_context(|| format!("tile {index} of {}", dir.display()))?;
        pb.finish_and_clear();
        if !t.quiet {
            match step {
                jobs::schwarz::Step::Skipped => eprintln!("tile {index}: already done, skipped"),
                jobs::schwarz::Step::Waiting { round } => eprintln!(
                    "tile {index}: round {round} done, waiting for the other tiles' (run them)"
                ),
                jobs::schwarz::Step::Round { record } => eprintln!(
                    "tile {index}: Schwarz round {} in {:.1} s, largest change {:.2e}",
                    record.round, record.seconds, record.change
                ),
                jobs::schwarz::Step::Final { record } => eprintln!(
                    "tile {index}: layers after {} round(s) in {:.1} s",
                    record.schwarz_rounds.unwrap_or(0),
                    record.seconds
                ),
            }
        }
        return Ok(());
    }
    let done = jobs::run_tile(&m, &dir, &cfg, backend, index, &pb)
        .map_err(|e| in_input(e, &input))
        .with_context(|| format!("tile {index} of {}", dir.display()))?;
    pb.finish_and_clear();
    tile_summary(index, done, t.quiet);
    Ok(())
}

fn tile_dynamic(dir: &Path, m: &Manifest, index: usize, quiet: bool) -> Result<()> {
    let (cfg, backend) = dynamic_job_config(m, quiet)?;
    let pb = progress(quiet, &format!("tile {index}: scans"));
    let input = cfg.source.input.clone();
    let step = jobs::dynamic::run_tile(m, dir, &cfg, backend, index, &pb)
        .map_err(|e| in_input(e, &input))
        .with_context(|| format!("tile {index} of {}", dir.display()))?;
    pb.finish_and_clear();
    match step {
        DynamicStep::Skipped => tile_summary(index, None, quiet),
        DynamicStep::Done(r) => tile_summary(index, Some(*r), quiet),
        DynamicStep::Waiting if !quiet => eprintln!(
            "tile {index}: EM done, waiting for the other tiles' (run them, then this again)"
        ),
        DynamicStep::Em(r) if !quiet => eprintln!(
            "tile {index}: EM on rows {}..{} in {:.1} s; its GRF step and layers run in the next wave",
            r.tile.row0,
            r.tile.row0 + r.tile.rows,
            r.seconds
        ),
        _ => {}
    }
    Ok(())
}

/// A tile's wall time and peak memory, or that it was skipped.
fn tile_summary(index: usize, done: Option<jobs::TileRecord>, quiet: bool) {
    if !quiet {
        match done {
            Some(r) => eprintln!(
                "tile {index}: rows {}..{} in {:.1} s, peak memory {}",
                r.tile.row0,
                r.tile.row0 + r.tile.rows,
                r.seconds,
                r.peak_rss_bytes.map_or("unknown".into(), |b| format!(
                    "{:.2} GiB",
                    b as f64 / (1u64 << 30) as f64
                ))
            ),
            None => eprintln!("tile {index}: already done, skipped"),
        }
    }
}

/// Every tile not done yet, `jobs` child processes at a time (`fieldmap tile JOB --index I`); for
/// a job of several waves (a Schwarz job's rounds, `hmm-grf`'s EM then GRF step), wave after wave
/// until every tile has written its layers.
fn tile_all(dir: &Path, m: &Manifest, jobs: usize, quiet: bool) -> Result<()> {
    if m.waves <= 1 {
        return tile_wave(dir, m, jobs, quiet);
    }
    let all_done = || m.tiles.iter().all(|t| jobs::tile_done(dir, t.index));
    for _ in 0..m.waves {
        if all_done() {
            break;
        }
        tile_wave(dir, m, jobs, true)?;
        if !quiet {
            if m.schwarz.is_some() {
                eprintln!(
                    "Schwarz: {} round(s) done",
                    jobs::schwarz::complete_rounds(m, dir)
                );
            } else {
                eprintln!(
                    "hmm-grf: EM done in {} of {} tiles",
                    jobs::hmm_grf::em_done(m, dir),
                    m.tiles.len()
                );
            }
        }
    }
    if !all_done() {
        bail!(
            "{}: tiles still without layers after {} waves",
            dir.display(),
            m.waves
        );
    }
    if !quiet {
        eprintln!(
            "all {} tiles have their layers; merge: fieldmap merge {}",
            m.tiles.len(),
            dir.display()
        );
    }
    Ok(())
}

/// One wave: each tile without its layers once, `jobs` child processes at a time.
fn tile_wave(dir: &Path, m: &Manifest, jobs: usize, quiet: bool) -> Result<()> {
    let exe = std::env::current_exe().context("the fieldmap binary's path")?;
    let mut todo: Vec<usize> = (0..m.tiles.len())
        .filter(|&i| !jobs::tile_done(dir, i))
        .rev()
        .collect();
    let total = todo.len();
    let mut running: Vec<(usize, Child)> = Vec::new();
    let mut failed = Vec::new();
    while !todo.is_empty() || !running.is_empty() {
        while running.len() < jobs
            && let Some(i) = todo.pop()
        {
            let child = Command::new(&exe)
                .arg("tile")
                .arg(dir)
                .arg("--index")
                .arg(i.to_string())
                .arg("--quiet")
                .spawn()
                .with_context(|| format!("starting tile {i}"))?;
            running.push((i, child));
        }
        // Whichever child ends first frees its slot.
        let mut ended = None;
        while ended.is_none() {
            for (k, (i, child)) in running.iter_mut().enumerate() {
                if let Some(status) = child
                    .try_wait()
                    .with_context(|| format!("waiting for tile {i}"))?
                {
                    ended = Some((k, status));
                    break;
                }
            }
            if ended.is_none() {
                std::thread::sleep(std::time::Duration::from_millis(20));
            }
        }
        let (k, status) = ended.expect("a child ended");
        let (i, _) = running.remove(k);
        if !status.success() {
            failed.push(i);
        } else if !quiet {
            eprintln!("tile {i} done");
        }
    }
    if !failed.is_empty() {
        bail!(
            "{} of {total} tiles failed (indices {:?}); rerun `fieldmap tile {} --all`: tiles done are skipped",
            failed.len(),
            failed,
            dir.display()
        );
    }
    if !quiet {
        eprintln!(
            "{total} tiles run, {} already done; merge: fieldmap merge {}",
            m.tiles.len() - total,
            dir.display()
        );
    }
    Ok(())
}

pub(super) fn merge(g: MergeArgs) -> Result<()> {
    let (dir, m) = job_dir(&g.job)?;
    if m.dynamic.is_some() {
        return merge_dynamic(&dir, &m, g.quiet);
    }
    let (_, cfg, backend) = job_config(&m, g.quiet)?;
    let input = cfg.source.input.clone();
    let set = crate::output::set::OutputSet::begin(&m.out)?;
    let rep = jobs::merge(&m, &dir, &cfg, backend, set.dir()).map_err(|e| in_input(e, &input))?;
    set.commit()
        .with_context(|| format!("moving the outputs into {}", m.out.display()))?;
    if !g.quiet {
        eprintln!(
            "{}: {} tiles merged → {} ({} observed cells)",
            dir.display(),
            rep.bands,
            m.out.display(),
            rep.observed_cells
        );
    }
    Ok(())
}

fn merge_dynamic(dir: &Path, m: &Manifest, quiet: bool) -> Result<()> {
    let (cfg, backend) = dynamic_job_config(m, quiet)?;
    let input = cfg.source.input.clone();
    let (run, seconds_max, rss_max) =
        jobs::dynamic::merge(m, dir, &cfg).map_err(|e| in_input(e, &input))?;
    let set = crate::output::set::OutputSet::begin(&m.out)?;
    let tiled = serde_json::json!({ "tiled": {
        "job": dir,
        "tiles": m.tiles.len(),
        "tile_seconds_max": seconds_max,
        "tile_peak_rss_bytes_max": rss_max,
        "merge_peak_rss_bytes": crate::banded::peak_rss_bytes(),
    }});
    crate::dynamic_mapping::write_dynamic_outputs(set.dir(), &cfg, &run, backend, tiled)
        .with_context(|| format!("writing outputs to {}", m.out.display()))?;
    set.commit()
        .with_context(|| format!("moving the outputs into {}", m.out.display()))?;
    if !quiet {
        eprintln!(
            "{}: {} tiles merged → {} ({} cells estimated)",
            dir.display(),
            m.tiles.len(),
            m.out.display(),
            run.em.cells_estimated
        );
    }
    Ok(())
}
