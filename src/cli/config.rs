//! From the command line to a validated configuration: the shared glue of the subcommands (the
//! backend choice, stdin spooling, `map static`'s configuration, progress bars, error context),
//! below both `commands` and `jobs`.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use super::{EvidenceArgs, MapDynamicArgs, MapStaticArgs};
use crate::evidence::{Backend, BackendChoice, SensorConfig};
use crate::log::ReadOptions;
use crate::mapping::{SourceConfig, StaticConfig};
use crate::methods::static_map::beam_model::EvidenceModel;
use crate::methods::static_map::grf::{self, GrfConfig};
use crate::methods::static_map::mrf::FitMode;
use crate::methods::static_map::{StaticMethod, ogm::OgmParams};
use crate::output;

/// A progress bar on stderr, hidden when quiet (indicatif also hides it when stderr is no terminal).
pub(crate) fn progress(quiet: bool, what: &str) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::with_draw_target(Some(0), ProgressDrawTarget::stderr());
    pb.set_style(
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} ({per_sec}, eta {eta})")
            .expect("static template")
            .progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    pb
}

pub(super) fn resolve_backend(choice: BackendChoice, quiet: bool) -> Result<Backend> {
    let (backend, note) = Backend::resolve(choice).context("--backend gpu")?;
    if let Some(n) = note {
        // Falling back is news even in quiet mode: the user asked for `auto`, not for the CPU.
        eprintln!("note: {n}");
    }
    if !quiet {
        eprintln!("backend: {} — {}", backend.name(), backend.device_name());
    }
    Ok(backend)
}

/// `--input -`: the log from stdin, spooled to a temporary file (mapping reads a log more than
/// once: the survey, the evidence, the fit's split), removed when the guard drops.
pub(super) struct Spooled(Option<PathBuf>);

impl Drop for Spooled {
    fn drop(&mut self) {
        if let Some(p) = &self.0 {
            let _ = std::fs::remove_file(p);
        }
    }
}

pub(super) fn spool_stdin(input: PathBuf) -> Result<(PathBuf, Spooled)> {
    if input.as_os_str() != "-" {
        return Ok((input, Spooled(None)));
    }
    let path = std::env::temp_dir().join(format!(".fieldmap-stdin-{}.log", std::process::id()));
    let guard = Spooled(Some(path.clone()));
    let mut f = std::fs::File::create(&path)
        .with_context(|| format!("spooling stdin to {}", path.display()))?;
    let n = std::io::copy(&mut std::io::stdin().lock(), &mut f)
        .with_context(|| format!("spooling stdin to {}", path.display()))?;
    if n == 0 {
        bail!(
            "--input -: stdin is empty (pipe a log into it: `zcat log.gz | fieldmap … --input -`)"
        );
    }
    Ok((path, guard))
}

pub(super) fn static_config(
    input: PathBuf,
    method: StaticMethod,
    e: &EvidenceArgs,
) -> Result<StaticConfig> {
    let bounds = match &e.bounds {
        Some(b) if b.len() == 4 => Some([b[0], b[1], b[2], b[3]]),
        Some(b) => bail!(
            "--bounds takes 4 numbers min_x,min_y,max_x,max_y, got {}",
            b.len()
        ),
        None => None,
    };
    for (name, v) in [
        ("--max-range", e.max_range),
        ("--free-range", e.free_range),
        ("--usable-range", e.usable_range),
        ("--alpha", e.alpha),
    ] {
        if let Some(v) = v
            && !(v.is_finite() && v > 0.0)
        {
            bail!("{name} must be a positive number of metres, got {v}");
        }
    }
    if !(e.resolution.is_finite() && e.resolution > 0.0) {
        bail!(
            "--resolution must be a positive number of metres, got {}",
            e.resolution
        );
    }
    if e.holdout == Some(0) {
        bail!("--holdout must be at least 1");
    }
    if !input.exists() {
        return Err(crate::error::Error::io(
            &input,
            std::io::Error::new(std::io::ErrorKind::NotFound, "no such file"),
        )
        .into());
    }
    Ok(StaticConfig {
        source: SourceConfig {
            input,
            resolution: e.resolution,
            bounds,
            margin: e.margin,
            sensor: SensorConfig {
                max_range: e.max_range,
                max_range_is_free: e.max_range_free,
                free_range: e.free_range,
                usable_range: e.usable_range,
                alpha: e.alpha,
                pose_uncertainty: !e.mean_poses,
            },
            read: ReadOptions {
                lenient: e.lenient,
                bag: e.bag.options(),
            },
            max_tile_cells: e.max_tile_cells,
        },
        method,
        holdout_every: e.holdout,
        mrf: e.mrf.config(method),
        count_fit_parts: false,
        ros_occupied: None,
        ros_free: None,
        grf: GrfConfig {
            evidence: e.mrf.evidence,
            fit: if e.mrf.evidence == EvidenceModel::Bernoulli {
                e.mrf.fit
            } else {
                FitMode::Off
            },
            reg_sigma: e.mrf.reg_sigma.unwrap_or(0.0),
            rates: e.mrf.rates(),
            fixed: grf::GrfFixed {
                ell: e.grf.ell.is_some(),
                sf2: e.grf.sf2.is_some(),
                reg_sigma: e.mrf.reg_sigma.is_some(),
                mu0: e.mrf.mu0.is_some(),
                rates: e.mrf.false_hit.is_some() || e.mrf.missed_hit.is_some(),
            },
            mu0: e.mrf.mu0.unwrap_or(0.0),
            kernel: e.grf.kernel,
            ell: e.grf.ell,
            sf2: e.grf.sf2,
            sigma2: e.mrf.sigma2,
            noise: e.mrf.noise,
            tile: e.grf.grf_tile,
            margin_factor: e.grf.grf_margin,
            solver: e.grf.grf_solver,
            refine: grf::refine_for(e.resolution, e.grf.query_resolution)?,
        },
        ogm: OgmParams {
            p_occ: e.p_occ,
            p_free: e.p_free,
            ..OgmParams::default()
        },
    })
}

/// A library error of a run on `input`, with "mapping INPUT" in front unless it names a file
/// itself (parse and I/O errors do: the path would be printed twice).
pub(super) fn in_input(e: crate::Error, input: &Path) -> anyhow::Error {
    let names_a_file = matches!(e, crate::Error::Parse { .. } | crate::Error::Io { .. });
    let e = anyhow::Error::from(e);
    if names_a_file {
        e
    } else {
        e.context(format!("mapping {}", input.display()))
    }
}

/// The validated configuration of `map static`'s arguments on `input` (the log, or its spool).
pub(super) fn map_static_config(a: &MapStaticArgs, input: PathBuf) -> Result<StaticConfig> {
    let mut cfg = static_config(input, a.method, &a.evidence)?;
    cfg.ros_occupied = a.ros_occupied;
    cfg.ros_free = a.ros_free;
    let (occupied, free) = cfg.ros_thresholds();
    output::ros::check_thresholds(occupied, free).context("--ros-occupied / --ros-free")?;
    Ok(cfg)
}

/// `map dynamic`'s configuration (`input`: the log, stdin already spooled).
pub(super) fn map_dynamic_config(
    a: &MapDynamicArgs,
    input: PathBuf,
) -> Result<crate::methods::dynamic::DynamicConfig> {
    use crate::methods::dynamic::{DynamicConfig, DynamicMethod, hmm::HmmConfig, hmm_grf, hmm_mrf};
    // The evidence flags' source and GRF parts (the static methods' other flags do not apply).
    let flags = static_config(input, StaticMethod::Ogm, &a.evidence)?;
    if a.method == DynamicMethod::HmmGrf && flags.grf.refine != 1 {
        bail!("hmm-grf predicts at the evidence resolution: --query-resolution does not apply");
    }
    let grf = hmm_grf::HmmGrfConfig {
        prior_mean: a.prior_mean,
        ..hmm_grf::HmmGrfConfig::from_grf(&flags.grf)
    };
    Ok(DynamicConfig {
        source: flags.source,
        method: a.method,
        step: a.step,
        hmm: HmmConfig {
            rate_prior: a.rate_prior,
            prior_dynamic: a.prior_dynamic,
            p_dynamic_threshold: a.p_dynamic_threshold,
            max_iter: a.em_max_iters,
            ..HmmConfig::default()
        },
        emission: a.emission.0,
        codes_budget_bytes: a.codes_budget_mib.map(|m| m << 20),
        mrf: hmm_mrf::HmmMrfConfig {
            beta: a.prior_beta,
            space: a.prior_space,
            ..Default::default()
        },
        grf,
    })
}
