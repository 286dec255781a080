//! The command line (clap derive). Each subcommand's flags are validated into a library config
//! ([`crate::mapping::StaticConfig`], …) before any work starts; `run` is one `match`.

mod commands;
mod compare;
mod config;
mod demo;
mod jobs;
mod robot;
mod unused;

pub use self::jobs::{MergeArgs, PlanArgs, TileArgs};

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand};

use crate::evidence::BackendChoice;
use crate::methods::dynamic::hmm_mrf::PriorSpace;
use crate::methods::static_map::StaticMethod;
use crate::methods::static_map::beam_model::{EvidenceModel, SensorRates};
use crate::methods::static_map::grf::GrfKernel;
use crate::methods::static_map::grf_solve::GrfSolver;
use crate::methods::static_map::mrf::{FitMode, FixedParams, MrfConfig, NoiseModel};
use crate::solver::{SolveOptions, SolverKind};

pub use commands::run;

/// The flags on the command line `m` that its verb does not use: the verb (`static` or
/// `dynamic`, for its usage line) and a message naming them; `None` when all are used.
pub fn ignored_flags(m: &clap::ArgMatches) -> Option<(&'static str, String)> {
    let Some(("map", m)) = m.subcommand() else {
        return None;
    };
    match m.subcommand() {
        Some(("static", m)) => unused::unused_flags("static", m).map(|e| ("static", e)),
        Some(("dynamic", m)) => unused::unused_flags("dynamic", m).map(|e| ("dynamic", e)),
        _ => None,
    }
}

/// fieldmap: occupancy maps of static and dynamic environments from logged robot range data.
#[derive(Debug, Parser)]
#[command(name = "fieldmap", version, about, long_about = None)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// Subcommands (DESIGN.md's CLI verbs).
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Simulate the thesis-like scene, map it and score it against the truth (the quick start).
    Demo(DemoArgs),
    /// Build a map from a log.
    #[command(subcommand)]
    Map(MapCommand),
    /// Write simulated logs with ground truth.
    #[command(subcommand)]
    Simulate(SimulateCommand),
    /// Convert a CARMEN log (plain or .gz) to the native .fmlog.
    Convert(ConvertArgs),
    /// Score a map against ground truth or held-out beams.
    Eval(EvalArgs),
    /// Compare two maps layer by layer, streamed (any size): per layer the largest |a − b| and
    /// where, the cells whose bits differ and those beyond --tolerance. Exits 1 when a layer is
    /// beyond it or the grids or layer sets differ, as `cmp` does.
    /// A map may also be a digest (`fieldmap digest`'s JSON): then the other map is digested in
    /// the same bands and the bits compared band by band.
    Compare(CompareArgs),
    /// Write a map's fingerprint (~1 kB of JSON per band of rows: per layer a CRC-32 of the bits
    /// and sums), for `compare` against a later run without keeping this map.
    Digest(DigestArgs),
    /// Rewrite a static map's ROS export (map.pgm + map.yaml) at other thresholds, from its
    /// map.exr, without recomputing the map.
    Export(ExportArgs),
    /// Measure beam integration throughput, CPU vs GPU, on a log.
    Bench(BenchArgs),
    /// Record the robot's serial frames into an .fmlog (until Ctrl-C, --duration or disconnect).
    ///
    /// Each valid frame (CRC checked; duplicates dropped) is appended at once as one record
    /// (host time | raw frame), so the file is always a valid fmlog and a crash loses at most one
    /// frame. A disconnect (adapter unplugged, the other end closed) ends the capture normally,
    /// keeping everything written. At the end two lines go to stdout and nothing else: a summary
    /// ("captured N frames to OUT in S s: C CRC failures, B bad lengths, L lost, D duplicates,
    /// K bytes skipped, R SEQ restarts; disconnected (why)") and the same report as one JSON object
    /// {"output", "frames_written", "seconds", "disconnected", "disconnect_reason", "ended_by"
    /// (stopped | duration | disconnected), "parser": {"bytes_in", "frames_ok", "crc_failures",
    /// "bad_length", "bytes_skipped", "lost_frames", "duplicates", "seq_restarts"}}.
    Capture(CaptureArgs),
    /// Localise a captured run against its track: dead reckoning, UKF and unscented RTS smoother.
    ///
    /// Writes to --out DIR: `scans.fmlog` (the IR readings as one-beam scans at the smoothed poses
    /// with their covariances: `map static --input DIR/scans.fmlog` integrates them with the pose
    /// uncertainty), `scans_mean.fmlog` (the same at the mean poses, no covariance), `poses.csv`
    /// (per frame: dead reckoning, UKF, URTS means and the URTS covariance) and `report.json`
    /// (update counts; with --truth the RMSE of each estimate).
    Localize(LocalizeArgs),
    /// Print a shell completion script (bash, zsh, fish, elvish, powershell) to stdout, e.g.
    /// `fieldmap completions bash > ~/.local/share/bash-completion/completions/fieldmap`.
    Completions {
        /// The shell.
        shell: clap_complete::Shell,
    },
    /// Print the manual page (roff) to stdout, e.g. `fieldmap man > fieldmap.1; man ./fieldmap.1`.
    Man,
    /// List GPU adapters, their limits and features; with --input, describe a log instead (a
    /// bag's topics, types and counts, and what `map` would read from it).
    Info(InfoArgs),
    /// Plan a static map as tile jobs for a scheduler: writes JOB/manifest.json (and with --slurm
    /// the sbatch scripts), e.g. `fieldmap plan --job JOB -- --input LOG --method mrf-filter --out MAP`.
    Plan(PlanArgs),
    /// Run one tile of a planned job (--index, or SLURM_ARRAY_TASK_ID / JOB_COMPLETION_INDEX), or
    /// with --all every tile not done yet, --jobs at a time. A tile already done is skipped.
    Tile(TileArgs),
    /// Merge a job's tiles into the outputs of a single run (the plan's --out), streamed.
    Merge(MergeArgs),
}

/// `map` subcommands.
#[derive(Debug, Subcommand)]
pub enum MapCommand {
    /// A map of a static environment.
    Static(Box<MapStaticArgs>),
    /// A map of a dynamic environment: per-cell transition probabilities, expected durations, classes.
    Dynamic(Box<MapDynamicArgs>),
}

/// `simulate` subcommands.
#[derive(Debug, Subcommand)]
pub enum SimulateCommand {
    /// The static scene (docs/methods.md J.1): CARMEN log + ground truth.
    Static(SimStaticArgs),
    /// The dynamic scene: the thesis scene plus a door, boxes and furniture, or a random layout
    /// with boxes, that appear and disappear by known 2-state Markov chains (a step is one or more
    /// laps), and people walking; CARMEN log + per-cell truth.
    Dynamic(SimDynamicArgs),
    /// A line-following 3pi robot on a track (docs/methods.md J.3): serial frames (run.fmlog),
    /// true poses, the track and the truth grid of its walls.
    Robot(SimRobotArgs),
}

/// Flags shared by every command that reads a log and builds evidence.
#[derive(Debug, Clone, Args)]
pub struct EvidenceArgs {
    /// Cell side in metres.
    #[arg(long, default_value_t = 0.05)]
    pub resolution: f64,
    /// Grid bounds `min_x,min_y,max_x,max_y` in metres (default: fit poses and hit points).
    #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
    pub bounds: Option<Vec<f64>>,
    /// Margin around fitted bounds, metres.
    #[arg(long, default_value_t = 1.0)]
    pub margin: f64,
    /// Readings at or above this range (m) are "no return" (default: the log's max range, or the
    /// sensor's no-return code detected from the data).
    #[arg(long)]
    pub max_range: Option<f64>,
    /// No-return beams mark their ray free (up to --free-range) instead of being ignored.
    #[arg(long)]
    pub max_range_free: bool,
    /// Ignore the scans' pose covariances (`localize` writes them): integrate at the mean poses
    /// instead of over 6 sigma points of each pose (docs/methods.md I.6).
    #[arg(long)]
    pub mean_poses: bool,
    /// How far a no-return beam clears with --max-range-free (m).
    #[arg(long)]
    pub free_range: Option<f64>,
    /// Returns beyond this range (m) are clipped to it and count as free space only.
    #[arg(long)]
    pub usable_range: Option<f64>,
    /// Obstacle thickness α in metres (default: one cell).
    #[arg(long)]
    pub alpha: Option<f64>,
    /// p(occupied | hit) of the inverse sensor model.
    #[arg(long, default_value_t = 0.7)]
    pub p_occ: f64,
    /// p(occupied | beam passed through) of the inverse sensor model.
    #[arg(long, default_value_t = 0.35)]
    pub p_free: f64,
    /// Skip malformed records (and count them) instead of stopping at the first.
    #[arg(long)]
    pub lenient: bool,
    /// Bag topics.
    #[command(flatten)]
    pub bag: BagArgs,
    /// Leave out every N-th scan (scan index % N == 0), to score the map on them with `eval --heldout`.
    #[arg(long)]
    pub holdout: Option<u32>,
    /// GPU tiles of at most this many cells (default: one storage binding). For testing the tiling.
    #[arg(long, hide = true)]
    pub max_tile_cells: Option<u64>,
    /// Where to compute.
    #[arg(long, value_enum, default_value_t = BackendChoice::Auto)]
    pub backend: BackendChoice,
    /// No progress bar, no summary.
    #[arg(long, short)]
    pub quiet: bool,
    /// MRF parameters (mrf-filter, mrf-predict; --sigma2 and --noise also for grf).
    #[command(flatten)]
    pub mrf: MrfArgs,
    /// GRF parameters.
    #[command(flatten)]
    pub grf: GrfArgs,
}

/// Parameters of the GRF method (docs/methods.md §E); `--sigma2` and `--noise` are shared with the MRF
/// methods.
#[derive(Debug, Clone, Args)]
pub struct GrfArgs {
    /// GRF covariance function (wendland and tensor-triangle are the compact kernels valid in 2-D;
    /// triangle is not positive definite in 2-D). Default wendland: its tiling is exact, and SE
    /// (the thesis's default) extrapolates poorly into unobserved space (see the README).
    #[arg(long, value_enum, default_value_t = GrfKernel::Wendland)]
    pub kernel: GrfKernel,
    /// GRF length-scale ℓ in metres (default: two cells for se and ou, three for the compact
    /// kernels, whose ℓ is the support radius).
    #[arg(long)]
    pub ell: Option<f64>,
    /// GRF signal variance s_f² (default: max(1, variance of the observations)).
    #[arg(long)]
    pub sf2: Option<f64>,
    /// GRF output resolution in metres: the evidence resolution divided by a whole number (e.g.
    /// 0.01 from 0.05 m evidence). Default: the evidence resolution.
    #[arg(long)]
    pub query_resolution: Option<f64>,
    /// Core side of a GRF local map, in evidence cells.
    /// Default: the cheapest by the recursion's cost model (8 at the evidence resolution, 4 at 5×).
    #[arg(long)]
    pub grf_tile: Option<u32>,
    /// GRF margin factor c: training points within c·ℓ of a local map's core (default: 3, and 5 for
    /// ou; 1.5 for the compact kernels under bernoulli evidence; the error it leaves is measured in
    /// the README).
    #[arg(long)]
    pub grf_margin: Option<f64>,
    /// How the CPU solves a local map: a dense Cholesky factorisation (faster) or the thesis's
    /// recursive update (the reference; the GPU always runs the recursion).
    #[arg(long, value_enum, default_value_t = GrfSolver::Cholesky)]
    pub grf_solver: GrfSolver,
}

/// Parameters of the MRF methods (docs/methods.md §C–§D, B.3b).
#[derive(Debug, Clone, Args)]
pub struct MrfArgs {
    /// Observation model of mrf-filter, mrf-predict and grf: the calibrated beam likelihood of the
    /// hit/miss counts (MAP by Newton, Laplace variance, predictive probability), or the thesis's
    /// summed log odds as a Gaussian observation (reproduces chapter 4).
    #[arg(long, value_enum, default_value_t = EvidenceModel::Bernoulli)]
    pub evidence: EvidenceModel,
    /// Fit the hyperparameters (β and the registration spread; grf: ℓ, s_f² and the spread) by
    /// held-out likelihood on the log's own scans, or use the given/default values as they are.
    /// Values given on the command line are never fitted. Bernoulli evidence only.
    #[arg(long, value_enum, default_value_t = FitMode::Auto)]
    pub fit: FitMode,
    /// Coupling β of neighbouring cells' log odds (the thesis's J, coupling reading). Default:
    /// fitted (bernoulli), 0.3 with --fit off; summed: 0.1 for mrf-filter, 1 for mrf-predict.
    #[arg(long)]
    pub j: Option<f64>,
    /// Registration-error spread σ in metres: each beam and its cells spread over a Gaussian of
    /// this σ before the fit (bernoulli). Default: fitted; 0 with --fit off.
    #[arg(long)]
    pub reg_sigma: Option<f64>,
    /// The sensor's false-hit rate ε_f in the beam likelihood: a beam through free space reports an
    /// end there with this probability (bernoulli). Default 0: not fitted (held-out beams do not
    /// identify it; README, "Sensor rates").
    #[arg(long)]
    pub false_hit: Option<f64>,
    /// The sensor's missed-hit rate ε_m: a beam into an obstacle passes with this probability
    /// (bernoulli). Default 0: not fitted (as --false-hit).
    #[arg(long)]
    pub missed_hit: Option<f64>,
    /// Observation noise variance σ² of the summed log-odds observation; under bernoulli evidence
    /// mrf-filter's singleton prior is 1/σ².
    #[arg(long, default_value_t = 1.0)]
    pub sigma2: f64,
    /// Neighbourhood: 1 (4 neighbours) or 2 (8 neighbours).
    #[arg(long, default_value_t = 2)]
    pub order: u8,
    /// Observation noise model of the summed evidence: the summed log odds, or the per-beam mean
    /// with σ²/n.
    #[arg(long, value_enum, default_value_t = NoiseModel::Summed)]
    pub noise: NoiseModel,
    /// Weak prior precision λ of mrf-predict towards μ₀ (default 1e-3 bernoulli, 1e-4 summed).
    #[arg(long)]
    pub lambda: Option<f64>,
    /// Prior mean μ₀ of the log odds (default: bernoulli, fitted; summed, 0 = p 0.5).
    #[arg(long, allow_negative_numbers = true)]
    pub mu0: Option<f64>,
    /// Linear solver: Jacobi-preconditioned CG, multigrid-preconditioned CG (fewest passes on large
    /// grids with unobserved regions), or SOR / Gauss–Seidel sweeps; all on both backends.
    /// Default: mg for the Newton steps of bernoulli evidence, cg for summed evidence.
    #[arg(long, value_enum)]
    pub solver: Option<SolverKind>,
    /// SOR relaxation factor (1 = Gauss–Seidel).
    #[arg(long, default_value_t = 1.0)]
    pub omega: f64,
    /// Stop at this relative residual ‖b − Hx‖/‖b‖ (the finest forcing term of Newton's steps).
    #[arg(long, default_value_t = 1e-6)]
    pub tol: f64,
    /// Give up after this many sweeps or iterations.
    #[arg(long, default_value_t = 100_000)]
    pub max_iters: usize,
}

impl MrfArgs {
    /// The sensor rates given (missing ones 0).
    pub fn rates(&self) -> SensorRates {
        SensorRates {
            false_hit: self.false_hit.unwrap_or(0.0),
            missed_hit: self.missed_hit.unwrap_or(0.0),
        }
    }

    /// The library configuration for `method`.
    pub fn config(&self, method: StaticMethod) -> MrfConfig {
        let base = match self.evidence {
            EvidenceModel::Bernoulli => MrfConfig::for_method(method),
            EvidenceModel::Summed => MrfConfig::summed(method),
        };
        let bernoulli = self.evidence == EvidenceModel::Bernoulli;
        let default_solver = if bernoulli {
            SolverKind::Mg
        } else {
            SolverKind::Cg
        };
        let filter = method == StaticMethod::MrfFilter;
        MrfConfig {
            evidence: self.evidence,
            fit: if bernoulli { self.fit } else { FitMode::Off },
            j: self.j.unwrap_or(base.j),
            reg_sigma: self.reg_sigma.unwrap_or(0.0),
            fixed: FixedParams {
                beta: self.j.is_some(),
                reg_sigma: self.reg_sigma.is_some(),
                // mrf-predict's λ is a rule (weak enough to interpolate holes); mrf-filter's,
                // the strength of its local prior, is fitted.
                lambda: self.lambda.is_some() || !filter,
                mu0: self.mu0.is_some(),
                rates: self.false_hit.is_some() || self.missed_hit.is_some(),
            },
            rates: self.rates(),
            sigma2: self.sigma2,
            order: self.order,
            noise: self.noise,
            lambda: self.lambda.unwrap_or(if bernoulli && filter {
                1.0 / self.sigma2
            } else {
                base.lambda
            }),
            mu0: self.mu0.unwrap_or(base.mu0),
            solve: SolveOptions {
                kind: self.solver.unwrap_or(default_solver),
                omega: self.omega,
                tol: self.tol,
                max_iters: self.max_iters,
                ..SolveOptions::default()
            },
            ..base
        }
    }
}

/// `map static` flags.
#[derive(Debug, Args)]
pub struct MapStaticArgs {
    /// Method.
    #[arg(long, value_enum, default_value_t = StaticMethod::Ogm)]
    pub method: StaticMethod,
    /// The log: CARMEN text (.log, .clf), gzip-compressed CARMEN, .fmlog, or a ROS bag (ROS 1
    /// .bag, ROS 2 .mcap or .db3, or a rosbag2 folder); `-` reads it from stdin.
    #[arg(long)]
    pub input: PathBuf,
    /// Output folder (created if missing).
    #[arg(long)]
    pub out: PathBuf,
    /// Process the grid in row bands of this many rows (rounded up to a multiple of 16), streaming
    /// every output: for maps too large to hold (ogm, mrf-filter). Default: bands of about 32 Mi
    /// cells when the grid has more than 64 Mi cells, else the whole grid at once.
    #[arg(long)]
    pub band_rows: Option<u32>,
    /// `occupied_thresh` of the ROS export (map.pgm + map.yaml): cells with `probability` above it
    /// are obstacles. Default: 0.65 (map_saver's) for ogm and summed evidence, 0.5 for the
    /// calibrated maps, whose probability is a posterior (README, "Which layer for what").
    #[arg(long)]
    pub ros_occupied: Option<f64>,
    /// `free_thresh` of the ROS export: cells below it are free (default 0.196, map_saver's).
    #[arg(long)]
    pub ros_free: Option<f64>,
    /// Evidence flags.
    #[command(flatten)]
    pub evidence: EvidenceArgs,
}

/// `--emission`: `auto` or `Q_FREE,Q_OCC,KAPPA`.
#[derive(Debug, Clone, Copy)]
pub struct EmissionArg(pub crate::methods::dynamic::emission::EmissionChoice);

impl std::str::FromStr for EmissionArg {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        use crate::methods::dynamic::emission::{CountEmission, EmissionChoice};
        if s.trim() == "auto" {
            return Ok(EmissionArg(EmissionChoice::Auto));
        }
        let bad = || {
            format!("--emission takes `auto` or Q_FREE,Q_OCC,KAPPA (e.g. 0.05,0.6,8), got `{s}`")
        };
        let v: Vec<&str> = s.split(',').map(str::trim).collect();
        if v.len() != 3 {
            return Err(bad());
        }
        let f = |x: &str| x.parse::<f64>().map_err(|_| bad());
        let kappa = if v[2] == "inf" { None } else { Some(f(v[2])?) };
        let e = CountEmission {
            q_free: f(v[0])?,
            q_occ: f(v[1])?,
            kappa,
        };
        e.validate().map_err(|e| e.to_string())?;
        Ok(EmissionArg(EmissionChoice::Fixed(e)))
    }
}

/// `A,B` as two numbers.
fn parse_pair(s: &str) -> std::result::Result<(f64, f64), String> {
    let bad = || format!("expected two numbers `A,B`, got `{s}`");
    let (a, b) = s.split_once(',').ok_or_else(bad)?;
    Ok((
        a.trim().parse().map_err(|_| bad())?,
        b.trim().parse().map_err(|_| bad())?,
    ))
}

/// `map dynamic` flags.
#[derive(Debug, Args)]
pub struct MapDynamicArgs {
    /// Method.
    #[arg(long, value_enum, default_value_t = crate::methods::dynamic::DynamicMethod::Hmm)]
    pub method: crate::methods::dynamic::DynamicMethod,
    /// The log (as for `map static`, `-` for stdin); its timestamps or scan order define the time
    /// steps.
    #[arg(long)]
    pub input: PathBuf,
    /// Output folder (created if missing).
    #[arg(long)]
    pub out: PathBuf,
    /// Length of a time step: seconds (`30s`) or scans (`400scans`). Each cell's hits and misses
    /// are counted per step.
    #[arg(long)]
    pub step: crate::methods::dynamic::sequence::Step,
    /// The count emission (how likely a step's hits and misses are in each state): `auto` fits it
    /// to the log's counts (a beta-binomial mixture); or `Q_FREE,Q_OCC,KAPPA` — the mean hit rate of
    /// a free and of an occupied cell and the concentration κ (`inf`: Bernoulli counts).
    #[arg(long, default_value = "auto")]
    pub emission: EmissionArg,
    /// Beta prior `ALPHA,BETA` on every cell's p01 and p10 (MAP-EM; `1,1` is maximum likelihood).
    #[arg(long, default_value = "1.5,9", value_parser = parse_pair)]
    pub rate_prior: (f64, f64),
    /// Prior probability that a cell is dynamic, for the model selection (`p_dynamic`); default:
    /// fitted to the map's cells (empirical Bayes).
    #[arg(long)]
    pub prior_dynamic: Option<f64>,
    /// `p_dynamic` above which a cell is classed dynamic.
    #[arg(long, default_value_t = 0.5)]
    pub p_dynamic_threshold: f64,
    /// Most EM iterations per cell.
    #[arg(long, default_value_t = 1000)]
    pub em_max_iters: u32,
    /// Counts and codes held in memory at once, MiB (3 B per cell-step; default 2048): larger
    /// runs are processed in bands of rows, one pass over the log each.
    #[arg(long)]
    pub codes_budget_mib: Option<u64>,
    /// hmm-mrf: coupling β of the MRF prior over the transition maps.
    #[arg(long, default_value_t = 1.0)]
    pub prior_beta: f64,
    /// hmm-mrf: where the MRF prior's energy lives — on the transition probabilities (`prob`:
    /// small dynamic objects keep their dynamics, unobserved cells take their neighbours' mean
    /// probability) or on their log odds (`logit`: G.1's model; smooths harder).
    #[arg(long, value_enum, default_value_t = PriorSpace::Prob)]
    pub prior_space: PriorSpace,
    /// hmm-grf: prior mean of both log-odds transition maps, as a probability (default: each map's
    /// mean over the training cells). The GRF's kernel, ℓ, s_f², tile and margin are the static
    /// grf's flags (--kernel, --ell, --sf2, --grf-tile, --grf-margin).
    #[arg(long)]
    pub prior_mean: Option<f64>,
    /// Evidence flags (grid, sensor, backend; the static methods' parameters are unused).
    #[command(flatten)]
    pub evidence: EvidenceArgs,
}

/// `simulate dynamic` flags.
#[derive(Debug, Args)]
pub struct SimDynamicArgs {
    /// Output folder: sim.log, truth.{exr,pgm,yaml} (the static scene), truth_dynamic.{exr,json}.
    #[arg(long)]
    pub out: PathBuf,
    /// Random seed (beam noise and object histories).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Beams per scan over the field of view.
    #[arg(long, default_value_t = 19)]
    pub beams: usize,
    /// Laps of the trajectory.
    #[arg(long, default_value_t = 100)]
    pub laps: usize,
    /// Laps per time step of the objects' Markov chains (objects keep their state this long).
    #[arg(long, default_value_t = 1)]
    pub laps_per_step: usize,
    /// The scene: the thesis scene with its four objects, or a layout drawn from the seed with
    /// 6–10 boxes beside the path.
    #[arg(long, value_enum, default_value_t = crate::sim::Layout::Thesis)]
    pub layout: crate::sim::Layout,
    /// The objects' rates per step: mixed (thesis: per object; random: 0.05–0.3 drawn), slow
    /// (p01 = p10 = 0.05) or fast (0.3).
    #[arg(long, value_enum, default_value_t = crate::sim::Rates::Mixed)]
    pub rates: crate::sim::Rates,
    /// Side range of a random layout's boxes in cells, `MIN,MAX` (1–8).
    #[arg(long, default_value = "1,3", value_parser = parse_sides)]
    pub object_sides: (u32, u32),
    /// People walking tracks through the scene (transient: static free in the truth).
    #[arg(long, default_value_t = 0)]
    pub people: usize,
    /// No summary.
    #[arg(long, short)]
    pub quiet: bool,
}

/// `MIN,MAX` as two whole numbers.
fn parse_sides(s: &str) -> std::result::Result<(u32, u32), String> {
    let (a, b) = s
        .split_once(',')
        .ok_or_else(|| format!("expected MIN,MAX, got {s:?}"))?;
    let n = |v: &str| {
        v.trim()
            .parse::<u32>()
            .map_err(|e| format!("{v:?} in {s:?}: {e}"))
    };
    Ok((n(a)?, n(b)?))
}

/// `simulate robot` flags.
#[derive(Debug, Args)]
pub struct SimRobotArgs {
    /// Output folder: run.fmlog, truth_poses.csv, track.toml, truth.{exr,pgm,yaml}.
    #[arg(long)]
    pub out: PathBuf,
    /// Track file (TOML; default: the builtin arena).
    #[arg(long)]
    pub track: Option<PathBuf>,
    /// Laps to drive.
    #[arg(long, default_value_t = 3)]
    pub laps: usize,
    /// Random seed (true wheel gains and all noise).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Also write the frames in real time (20 ms each) to this serial device, e.g. a pseudo-terminal.
    #[arg(long)]
    pub port: Option<PathBuf>,
    /// No summary.
    #[arg(long, short)]
    pub quiet: bool,
}

/// `simulate static` flags.
#[derive(Debug, Args)]
pub struct SimStaticArgs {
    /// Output folder: sim.log (CARMEN ROBOTLASER1) and truth.{exr,pgm,yaml}.
    #[arg(long)]
    pub out: PathBuf,
    /// Random seed: the beam noise, and with --layout random the scene itself (rooms, doors,
    /// furniture, never-entered rooms, sensor range).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// The scene: one drawn from the seed, or the fixed scene of the thesis's chapter 4 (the demo's).
    #[arg(long, value_enum, default_value_t = crate::sim::Layout::Random)]
    pub layout: crate::sim::Layout,
    /// Beams per scan over the field of view.
    #[arg(long, default_value_t = 19)]
    pub beams: usize,
    /// Laps of the trajectory.
    #[arg(long, default_value_t = 1)]
    pub laps: usize,
    /// The IR-like preset (2 beams at ±90°).
    #[arg(long)]
    pub ir: bool,
    /// Registration error σ (m): each logged pose is the true one plus N(0, σ²) in x and y.
    #[arg(long, default_value_t = 0.0)]
    pub pose_noise: f64,
    /// No summary.
    #[arg(long, short)]
    pub quiet: bool,
}

/// `demo` flags.
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Output folder: the simulated log, truth, and the map.
    #[arg(long, default_value = "out/demo")]
    pub out: PathBuf,
    /// Random seed of the simulation.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Where to compute.
    #[arg(long, value_enum, default_value_t = BackendChoice::Auto)]
    pub backend: BackendChoice,
    /// No progress bar.
    #[arg(long, short)]
    pub quiet: bool,
    /// Also the thesis's experiments (about 20 minutes on 2 cores): the summed-evidence models and
    /// the parameter sweeps of chapter 4, the ten random layouts with every method, Table 5.5
    /// (hmm, hmm-mrf, hmm-grf with traces and parameter maps) and the dynamic-detection table on
    /// ten random scenes. Without it the demo answers in about a minute: the static methods and
    /// baselines on the thesis-like scene, and the HMM classification of its dynamic twin.
    #[arg(long)]
    pub full: bool,
    /// Only these parts (comma-separated: static, sweeps, seeds, dynamic, table5_5, detection);
    /// for tests.
    #[arg(long, hide = true, value_delimiter = ',')]
    pub only: Option<Vec<String>>,
}

/// `convert` arguments.
#[derive(Debug, Args)]
pub struct ConvertArgs {
    /// Input log (CARMEN text, .gz, .fmlog, or a ROS bag: .bag, .mcap, .db3 or a rosbag2 folder;
    /// `-` for stdin).
    pub input: PathBuf,
    /// Output .fmlog.
    pub output: PathBuf,
    /// Skip malformed records instead of stopping.
    #[arg(long)]
    pub lenient: bool,
    /// Bag topics.
    #[command(flatten)]
    pub bag: BagArgs,
}

/// Which topics of a ROS bag to read (other logs ignore them).
#[derive(Debug, Clone, Args)]
pub struct BagArgs {
    /// ROS bags: the LaserScan or MultiEchoLaserScan topic (default: the bag's only one).
    #[arg(long)]
    pub scan_topic: Option<String>,
    /// ROS bags: where the laser's pose comes from — `tf:FIXED_FRAME` (the TF chain to the
    /// laser's frame at each scan's stamp), `odom:TOPIC` (nav_msgs/Odometry) or `pose:TOPIC`
    /// (PoseStamped / PoseWithCovarianceStamped, covariances feed pose-uncertain mapping), both
    /// composed with the TF base → laser. Default: tf:map, else tf:odom with a warning.
    #[arg(long)]
    pub pose_source: Option<crate::log::bag::PoseSource>,
}

impl BagArgs {
    /// The reader's options.
    pub fn options(&self) -> crate::log::bag::BagOptions {
        crate::log::bag::BagOptions {
            scan_topic: self.scan_topic.clone(),
            pose_source: self.pose_source.clone(),
        }
    }
}

/// `eval` flags.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// A map folder written by `map static` (map.exr, report.json).
    #[arg(long)]
    pub map: PathBuf,
    /// A ground-truth folder (truth.exr), e.g. from `simulate static`.
    #[arg(long, conflicts_with = "heldout", required_unless_present = "heldout")]
    pub truth: Option<PathBuf>,
    /// The log whose held-out scans score the map (occupied label at hit cells, free along beams).
    #[arg(long)]
    pub heldout: Option<PathBuf>,
    /// Which scans are held out (index % N == 0); default: the map's own --holdout.
    #[arg(long)]
    pub holdout: Option<u32>,
    /// Write the metrics as JSON here (atomically) besides printing them.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// With --heldout: also score, in the same run and on the same labels, the baselines made from
    /// the map's own counts — `ogm`, the unclamped `ogm` and a σ = 1-cell blur of the unclamped
    /// probability — and print one table (AUC, log loss, share of held-out beam ends on cells with
    /// p > 0.5 and on cells the ROS export marks occupied).
    #[arg(long, requires = "heldout")]
    pub baselines: bool,
}

/// `compare` flags.
#[derive(Debug, Args)]
pub struct CompareArgs {
    /// A map folder (its map.exr) or an .exr file.
    pub a: PathBuf,
    /// The other map.
    pub b: PathBuf,
    /// Largest |a − b| allowed per cell (NaN on one side only is always beyond it).
    #[arg(long, default_value_t = 0.0)]
    pub tolerance: f64,
    /// Write the comparison as JSON here (atomically) besides printing it.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Quiet: no progress bar.
    #[arg(long)]
    pub quiet: bool,
}

/// `digest` flags.
#[derive(Debug, Args)]
pub struct DigestArgs {
    /// A map folder (its map.exr) or an .exr file.
    pub map: PathBuf,
    /// Where to write the digest (JSON, atomically).
    #[arg(long)]
    pub out: PathBuf,
    /// Rows per band (from the north edge; a multiple of 16, the EXR block height). The default
    /// is the tile and band height of 65 536-wide grids.
    #[arg(long, default_value_t = crate::banded::DIGEST_BAND_ROWS)]
    pub band_rows: u32,
    /// Quiet: no progress bar.
    #[arg(long)]
    pub quiet: bool,
}

/// `info` flags.
#[derive(Debug, Args)]
pub struct InfoArgs {
    /// A log to describe (any format `map` reads).
    #[arg(long)]
    pub input: Option<PathBuf>,
    /// Bag topics (as `map` would be given them).
    #[command(flatten)]
    pub bag: BagArgs,
    /// Print the description as JSON.
    #[arg(long)]
    pub json: bool,
}

/// `export` flags.
#[derive(Debug, Args)]
pub struct ExportArgs {
    /// A map folder written by `map static` (map.exr, report.json).
    #[arg(long)]
    pub map: PathBuf,
    /// `occupied_thresh` (default: the method's, as `map static --ros-occupied`).
    #[arg(long)]
    pub ros_occupied: Option<f64>,
    /// `free_thresh` (default 0.196).
    #[arg(long)]
    pub ros_free: Option<f64>,
}

/// `bench` flags.
#[derive(Debug, Args)]
pub struct BenchArgs {
    /// Log to integrate (default: the Intel lab log in the repository's data/).
    #[arg(long)]
    pub input: Option<PathBuf>,
    /// Cell side in metres.
    #[arg(long, default_value_t = 0.05)]
    pub resolution: f64,
    /// Timed repetitions per backend (the median is reported).
    #[arg(long, default_value_t = 5)]
    pub repeat: usize,
    /// Instead: benchmark the MRF solvers on an N × N prediction system (e.g. 1024).
    #[arg(long)]
    pub mrf: Option<u32>,
    /// With --mrf: Gauss–Seidel's budget, in multiples of the fast solver's passes to 1e-6.
    #[arg(long, default_value_t = 10)]
    pub gs_budget: usize,
    /// With --mrf: passes per timed run.
    #[arg(long, default_value_t = 10)]
    pub passes: usize,
    /// Instead: benchmark the GRF local update (`grf_update`) on real local maps of the log.
    #[arg(long, conflicts_with = "mrf")]
    pub grf: bool,
    /// Instead: time `map static` end to end on the log (ogm, mrf-predict, grf with their
    /// defaults, hyperparameters fitted, every 10th scan held out and scored), CPU, one run.
    #[arg(long, conflicts_with_all = ["mrf", "grf"])]
    pub end_to_end: bool,
    /// With --end-to-end: also run `ogm` and `mrf-predict` on the GPU backend (`grf`'s GPU path is
    /// the thesis's recursion, hours on lavapipe: not run).
    #[arg(long, requires = "end_to_end")]
    pub end_to_end_gpu: bool,
    /// With --grf: test points per evidence cell side ρ (5: a 0.01 m map from 0.05 m evidence).
    #[arg(long, default_value_t = 1)]
    pub grf_refine: u32,
    /// With --grf: local maps in the timed batch.
    #[arg(long, default_value_t = 256)]
    pub grf_tiles: usize,
    /// With --grf: the kernel's length scale ℓ in cells (default the kernel's default, 3; the
    /// calibrated `grf` fits ~6 on the real logs, where local maps are 4× larger).
    #[arg(long)]
    pub grf_ell: Option<f64>,
    /// Instead: benchmark one EM iteration of the per-cell HMM (`hmm_em`) on this many cells of
    /// random sequences (e.g. 1000000).
    #[arg(long, conflicts_with_all = ["mrf", "grf"])]
    pub hmm: Option<u32>,
    /// With --hmm: time steps per cell.
    #[arg(long, default_value_t = 1000)]
    pub hmm_steps: u32,
    /// With --hmm: EM iterations in the timed GPU call.
    #[arg(long, default_value_t = 3)]
    pub hmm_gpu_iters: u32,
    /// Instead: benchmark one MAP-EM iteration of `hmm-mrf` (E-step, gradients, line-search
    /// evaluations, steps) on about this many cells (a square grid) of random sequences of
    /// --hmm-steps steps (e.g. 1000000).
    #[arg(long, conflicts_with_all = ["mrf", "grf", "hmm"])]
    pub hmm_mrf: Option<u32>,
}

/// `localize` flags.
#[derive(Debug, Args)]
pub struct LocalizeArgs {
    /// The run: an .fmlog of robot frames (`fieldmap capture` or `simulate robot`).
    pub run: PathBuf,
    /// The track file (line, marks, walls, robot and IR parameters), as `simulate robot` writes it.
    #[arg(long)]
    pub track: PathBuf,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Ground-truth poses (`truth_poses.csv` of `simulate robot`): report pose RMSEs.
    #[arg(long)]
    pub truth: Option<PathBuf>,
    /// Also correct with the IR ranges to the track's walls (off: the map is built from them).
    #[arg(long)]
    pub ir_updates: bool,
    /// Sigma-point spread α (β = 2, κ = 0).
    #[arg(long, default_value_t = 1.0)]
    pub alpha: f64,
    /// No summary.
    #[arg(long, short)]
    pub quiet: bool,
}

/// `capture` flags.
#[derive(Debug, Args)]
pub struct CaptureArgs {
    /// Serial port of the robot's radio (e.g. /dev/ttyUSB0; a pseudo-terminal works too).
    #[arg(long)]
    pub port: String,
    /// Baud rate.
    #[arg(long, default_value_t = 115_200)]
    pub baud: u32,
    /// Output .fmlog (created or truncated; written as frames arrive).
    #[arg(long)]
    pub out: PathBuf,
    /// Stop after this many seconds (default: until Ctrl-C or disconnect).
    #[arg(long)]
    pub duration: Option<f64>,
    /// No live status line on stderr (the final summary is still printed).
    #[arg(long, short)]
    pub quiet: bool,
}
