//! `fieldmap bench`: beam integration throughput (the `beam_evidence` kernel), CPU vs GPU, measured in
//! one run on one log, with the bytes each beam moves set against this machine's memory bandwidth.
//! The criterion benches in `benches/` measure the same kernel; this command is for users' own logs.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use kernels_ref::beams::BeamFrame;
use kernels_ref::types::Beam;

use crate::evidence::{self, Accumulator, Backend, SensorConfig};
use crate::grid::GridGeometry;
use crate::log::{ReadOptions, open_scans};
use crate::mapping::{StaticConfig, geometry_for};
use crate::solver::GridSystem;
use rayon::prelude::*;

/// The Intel lab log of the repository's `data/` (the bench's default input).
pub fn default_log() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("data/intel-lab-gfs-corrected/intel-corrected.log.gz")
}

/// All beams of a log prepared against its fitted grid (default sensor options), for benchmarking.
pub fn load_beams(path: &Path, resolution: f64) -> crate::Result<(GridGeometry, Vec<Beam>, u64)> {
    let mut cfg = StaticConfig::new(path);
    cfg.source.resolution = resolution;
    let sensor = SensorConfig::default();
    let read = ReadOptions::default();
    let survey = evidence::survey(&evidence::LogSource {
        path,
        read: &read,
        sensor: &sensor,
    })?;
    let geometry = geometry_for(&cfg, &survey)?;
    let frame = BeamFrame {
        origin_x: geometry.origin_x,
        origin_y: geometry.origin_y,
        resolution,
    };
    let mut beams = Vec::new();
    for scan in open_scans(path, &ReadOptions::default())? {
        evidence::scan_beams(&scan?, &frame, &sensor, &survey.no_return, &mut beams);
    }
    Ok((geometry, beams, survey.scans))
}

/// Median seconds of `repeat` runs of `f`.
fn median(repeat: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    let mut t = Vec::with_capacity(repeat);
    for _ in 0..repeat.max(1) {
        let s = Instant::now();
        f()?;
        t.push(s.elapsed().as_secs_f64());
    }
    t.sort_by(f64::total_cmp);
    Ok(t[t.len() / 2])
}

/// Memory bandwidth of this machine as a plain copy of 256 MiB (read + write bytes per second).
pub fn copy_bandwidth() -> f64 {
    let n = 32 << 20; // u64 words = 256 MiB
    let src = vec![1u64; n];
    let mut dst = vec![0u64; n];
    dst.copy_from_slice(&src); // fault the pages in first
    let best = (0..3)
        .map(|_| {
            let s = Instant::now();
            dst.copy_from_slice(std::hint::black_box(&src));
            std::hint::black_box(&dst);
            s.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min);
    2.0 * (n * 8) as f64 / best
}

/// Run the benchmark and print a table.
pub fn run(path: &Path, resolution: f64, repeat: usize) -> Result<()> {
    let (geometry, beams, scans) =
        load_beams(path, resolution).with_context(|| format!("loading {}", path.display()))?;
    let mut visits = 0u64;
    {
        let mut acc = Accumulator::new(Backend::Cpu, geometry, None)?;
        acc.add(&beams)?;
        let c = acc.finish()?;
        visits += c
            .hits
            .iter()
            .chain(&c.misses)
            .map(|&v| v as u64)
            .sum::<u64>();
    }
    let cpu_s = median(repeat, || {
        let mut acc = Accumulator::new(Backend::Cpu, geometry, None)?;
        acc.add(&beams)?;
        acc.finish()?;
        Ok(())
    })?;
    let bw = copy_bandwidth();
    let per_beam_cells = visits as f64 / beams.len() as f64;
    // Logical traffic: the 52-byte beam record, plus a 4-byte read and write per counter update.
    let bytes_per_beam = std::mem::size_of::<Beam>() as f64 + 8.0 * per_beam_cells;
    println!(
        "{}: {scans} scans, {} beams, {:.1} cells/beam, grid {}×{} at {resolution} m; copy bandwidth {:.1} GB/s",
        path.display(),
        beams.len(),
        per_beam_cells,
        geometry.width,
        geometry.height,
        bw / 1e9
    );
    println!(
        "{:<6} {:>12} {:>14} {:>16} {:>10} {:>10}",
        "backend", "time s", "beams/s", "cell visits/s", "GB/s", "of copy bw"
    );
    let row = |name: &str, s: f64| {
        let gbs = bytes_per_beam * beams.len() as f64 / s;
        println!(
            "{:<6} {:>12.4} {:>14.3e} {:>16.3e} {:>10.2} {:>9.1}%",
            name,
            s,
            beams.len() as f64 / s,
            visits as f64 / s,
            gbs / 1e9,
            100.0 * gbs / bw
        );
    };
    row("cpu", cpu_s);
    match Backend::resolve(crate::evidence::BackendChoice::Gpu) {
        Ok((gpu, _)) => {
            let gpu_s = median(repeat, || {
                let mut acc = Accumulator::new(gpu, geometry, None)?;
                acc.add(&beams)?;
                acc.finish()?;
                Ok(())
            })?;
            row("gpu", gpu_s);
            println!(
                "GPU/CPU throughput ratio: {:.2} (GPU: {})",
                cpu_s / gpu_s,
                gpu.device_name()
            );
        }
        Err(e) => println!("gpu: not measured ({e})"),
    }
    println!(
        "bytes per beam (logical): {bytes_per_beam:.0} = 52 B beam record + 8 B per counter update"
    );
    Ok(())
}

/// A prediction-like MRF system on an `n × n` grid (docs/methods.md D.1 with coupling 2β = 2): a smooth
/// random field thresholded into observed blobs (d = 1, about 60 % of cells), the rest unobserved
/// (d = λ = 1e-4) — holes of tens to hundreds of cells that plain Gauss–Seidel is slow to fill.
pub fn prediction_system(n: u32, seed: u64) -> GridSystem {
    let mut rng = kernels_ref::rng::SplitMix64::new(seed);
    let bumps: Vec<(f64, f64, f64)> = (0..64)
        .map(|_| {
            (
                rng.range(0.0, n as f64),
                rng.range(0.0, n as f64),
                rng.range(0.03, 0.12) * n as f64,
            )
        })
        .collect();
    let cells = (n as usize) * (n as usize);
    let mut d = vec![1e-4; cells];
    let mut b = vec![0.0; cells];
    d.par_chunks_mut(n as usize)
        .zip(b.par_chunks_mut(n as usize))
        .enumerate()
        .for_each(|(k, (d, b))| {
            for c in 0..n as usize {
                let f: f64 = bumps
                    .iter()
                    .map(|(x, y, r)| {
                        (-((c as f64 - x).powi(2) + (k as f64 - y).powi(2)) / (r * r)).exp()
                    })
                    .sum();
                if f > 0.3 {
                    d[c] = 1.0;
                    b[c] = if (c / 7 + k / 5) % 3 == 0 { 2.0 } else { -1.5 };
                }
            }
        });
    GridSystem {
        width: n,
        height: n,
        coupling: 2.0,
        w_diag: 1.0,
        d,
        b,
    }
}

/// `fieldmap bench --mrf N`: per-pass rates of the MRF solvers on [`prediction_system`]`(N)`, CPU vs
/// GPU in one run, bytes per cell update against the copy bandwidth, and the work (stencil passes)
/// that Gauss–Seidel, Jacobi-CG and MG-preconditioned CG need to reach a relative residual of 1e-6.
pub fn run_mrf(n: u32, gs_budget_factor: usize, passes: usize) -> Result<()> {
    use crate::solver::{SolveOptions, SolverKind, cpu};
    let sys = prediction_system(n, 7);
    let cells = sys.len() as f64;
    let observed = sys.d.iter().filter(|&&d| d >= 1.0).count() as f64 / cells;
    let bw = copy_bandwidth();
    println!(
        "MRF prediction system {n}×{n} ({:.0} % observed); copy bandwidth {:.1} GB/s",
        100.0 * observed,
        bw / 1e9
    );
    let gpu = Backend::resolve(crate::evidence::BackendChoice::Gpu)
        .ok()
        .map(|(g, _)| g);
    // Past 8192² the f64 CG vectors (8 arrays of 8 B per cell) no longer fit next to the GPU's copy
    // in 24 GiB: measure the sweeps only, which is what shows tiling across storage bindings.
    let big = n > 8192;
    let repeat = if n >= 4096 { 1 } else { 3 };
    mrf_kernel_table(&sys, gpu, passes, repeat, big, bw)?;
    if big {
        println!(
            "(grids over 8192²: SOR passes only; the work-to-convergence comparison runs up to 8192²)"
        );
        return Ok(());
    }
    // Work to convergence on the CPU (f64): CG and MG-preconditioned CG to 1e-6, then Gauss–Seidel
    // with a budget of `gs_budget_factor` × the faster one's passes. If GS has not converged by then,
    // the fast solver needed at least that factor less work.
    let fast = |kind| SolveOptions {
        kind,
        tol: 1e-6,
        max_iters: 1_000_000,
        check_every: 1,
        omega: 1.0,
    };
    let mut fast_reports = Vec::new();
    for (name, kind) in [("CG (Jacobi)", SolverKind::Cg), ("MG-PCG", SolverKind::Mg)] {
        let (_, rep) = cpu::solve(&sys, None, &fast(kind))?;
        println!(
            "to relative residual 1e-6: {name:<12} {} iterations, {} passes, {:.2} s, residual {:.2e}{}",
            rep.iterations,
            rep.stencil_passes,
            rep.seconds,
            rep.rel_residual,
            if rep.converged {
                ""
            } else {
                " (NOT converged)"
            }
        );
        fast_reports.push((name, rep));
    }
    // The same on the GPU (f32) next to the CPU, to 1e-5: what f32 reaches on every size.
    if let Some(g) = gpu {
        let f32_tol = |kind| SolveOptions {
            tol: 1e-5,
            check_every: 10,
            ..fast(kind)
        };
        let (_, cpu_mg) = cpu::solve(&sys, None, &f32_tol(SolverKind::Mg))?;
        for (name, kind) in [("CG (Jacobi)", SolverKind::Cg), ("MG-PCG", SolverKind::Mg)] {
            let (_, rep) = crate::solver::solve_on(g, &sys, None, &f32_tol(kind), None)?;
            println!(
                "to relative residual 1e-5: gpu {name:<12} {} iterations, {} passes, {:.2} s, \
                 residual {:.2e}{}; GPU/CPU (CPU MG-PCG {:.2} s, {} iterations): {:.3}",
                rep.iterations,
                rep.stencil_passes,
                rep.seconds,
                rep.rel_residual,
                if rep.converged {
                    ""
                } else {
                    " (NOT converged)"
                },
                cpu_mg.seconds,
                cpu_mg.iterations,
                cpu_mg.seconds / rep.seconds
            );
        }
    }
    let (best_name, best) = fast_reports
        .iter()
        .filter(|(_, r)| r.converged)
        .min_by_key(|(_, r)| r.stencil_passes)
        .ok_or_else(|| crate::Error::Param("no fast solver converged".into()))?;
    let budget = gs_budget_factor * best.stencil_passes;
    let gs_opts = SolveOptions {
        kind: SolverKind::Sor,
        omega: 1.0,
        tol: 1e-6,
        max_iters: budget,
        check_every: 50,
    };
    let (_, gs) = cpu::solve(&sys, None, &gs_opts)?;
    println!(
        "to relative residual 1e-6: Gauss–Seidel {} after {} sweeps ({:.2} s, residual {:.2e})",
        if gs.converged {
            "converged"
        } else {
            "NOT converged"
        },
        gs.stencil_passes,
        gs.seconds,
        gs.rel_residual
    );
    if gs.converged {
        println!(
            "work ratio GS/{best_name}: {:.1}",
            gs.stencil_passes as f64 / best.stencil_passes as f64
        );
    } else {
        println!(
            "work ratio GS/{best_name}: > {gs_budget_factor} (GS still at {:.2e} after {gs_budget_factor}× {best_name}'s passes)",
            gs.rel_residual
        );
    }
    Ok(())
}

/// Seconds per pass of `f(passes)`, from the difference of `2·passes` and `passes` runs: what a
/// call costs once (upload, allocation, read-back, the residual checks at its ends) cancels.
fn per_pass(repeat: usize, passes: usize, mut f: impl FnMut(usize) -> Result<()>) -> Result<f64> {
    let once = median(repeat, || f(passes))?;
    let twice = median(repeat, || f(2 * passes))?;
    Ok(((twice - once) / passes as f64).max(1e-9))
}

/// The MRF kernels' per-pass rates: the production CPU kernels (`crate::cpu`, f32 and f64), the
/// `kernels_ref` oracles they replace, and the GPU's sweep and CG iteration; logical bytes per cell
/// update against the copy bandwidth, and the GPU/CPU ratios at equal precision.
fn mrf_kernel_table(
    sys: &GridSystem,
    gpu: Option<Backend>,
    passes: usize,
    repeat: usize,
    big: bool,
    bw: f64,
) -> Result<()> {
    use crate::cpu::{self as prod, Order};
    use crate::solver::{SolveOptions, SolverKind, cpu, solve_on};
    let cells = sys.len() as f64;
    let w = sys.width as usize;
    let p = sys.params(0, 1.0);
    let d32: Vec<f32> = sys.d.iter().map(|&v| v as f32).collect();
    let b32: Vec<f32> = sys.b.iter().map(|&v| v as f32).collect();
    // Iterates of order one (as CG directions and late sweeps are): from zeros the first sweeps
    // leave values decaying into the holes, which reach f32's subnormal range and run ~10× slower
    // in every kernel that touches them — a property of those iterates, not of the kernels.
    let mut rng = kernels_ref::rng::SplitMix64::new(11);
    let mut x64: Vec<f64> = (0..sys.len() + 2 * w)
        .map(|_| rng.range(-1.0, 1.0))
        .collect();
    let mut x32: Vec<f32> = x64.iter().map(|&v| v as f32).collect();
    let mut r64 = vec![0.0f64; sys.len()];
    let mut r32 = vec![0.0f32; sys.len()];
    println!(
        "{:<13} {:<22} {:>10} {:>16} {:>8} {:>10}",
        "kernel", "backend", "ms/pass", "cell updates/s", "GB/s", "of copy bw"
    );
    let row = |kernel: &str, backend: &str, s: f64, bytes: f64| {
        let gbs = bytes * cells / s;
        println!(
            "{kernel:<13} {backend:<22} {:>10.2} {:>16.3e} {:>8.2} {:>9.1}%",
            s * 1e3,
            cells / s,
            gbs / 1e9,
            100.0 * gbs / bw
        );
        s
    };
    // mrf_sweep: d, b, x read and x written per cell (neighbours from cache): 4 words.
    let timed = |f: &mut dyn FnMut()| -> Result<f64> {
        f(); // pages in, caches warm
        Ok(median(repeat, || {
            for _ in 0..passes {
                f();
            }
            Ok(())
        })? / passes as f64)
    };
    let sweep32 = timed(&mut || prod::mrf_sweep(&p, Order::Forward, &d32, &b32, &mut x32))?;
    let sweep32 = row("mrf_sweep", "cpu f32", sweep32, 16.0);
    let sweep64 = timed(&mut || prod::mrf_sweep(&p, Order::Forward, &sys.d, &sys.b, &mut x64))?;
    row("mrf_sweep", "cpu f64", sweep64, 32.0);
    let reference = |f: &mut dyn FnMut()| -> Result<f64> {
        // The oracle is slow: one timed pass.
        f();
        median(1, || {
            f();
            Ok(())
        })
    };
    let ref_sweep = reference(&mut || {
        for colour in 0..4 {
            kernels_ref::mrf_sweep(&sys.params(colour, 1.0), &sys.d, &sys.b, &mut x64);
        }
    })?;
    row("mrf_sweep", "kernels_ref f64", ref_sweep, 32.0);
    // mrf_residual: d, b, x read, r written: 4 words; mrf_apply: d, p read, q written: 3 words.
    let res32 = timed(&mut || {
        prod::mrf_residual(&p, &d32, &b32, &x32, &mut r32);
    })?;
    row("mrf_residual", "cpu f32", res32, 16.0);
    let res64 = timed(&mut || {
        prod::mrf_residual(&p, &sys.d, &sys.b, &x64, &mut r64);
    })?;
    row("mrf_residual", "cpu f64", res64, 32.0);
    let app32 = timed(&mut || {
        prod::mrf_apply(&p, &d32, &x32, &mut r32);
    })?;
    row("mrf_apply", "cpu f32", app32, 12.0);
    let app64 = timed(&mut || {
        prod::mrf_apply(&p, &sys.d, &x64, &mut r64);
    })?;
    row("mrf_apply", "cpu f64", app64, 24.0);
    drop((x32, r32, d32, b32));
    let solver = |kind| {
        move |k: usize| SolveOptions {
            kind,
            omega: 1.0,
            tol: 0.0,
            max_iters: k,
            check_every: k,
        }
    };
    // A CG iteration: the product (d, p read; q written) and the updates of x, r, z, p: ~10 words.
    let cg_opts = solver(SolverKind::Cg);
    let cg64 = (!big)
        .then(|| {
            per_pass(repeat, passes, |k| {
                std::hint::black_box(cpu::solve(sys, None, &cg_opts(k))?);
                Ok(())
            })
        })
        .transpose()?;
    if let Some(s) = cg64 {
        row("CG iteration", "cpu f64 (solver)", s, 80.0);
    }
    if let Some(g) = gpu {
        let name = g.device_name();
        let sor_opts = solver(SolverKind::Sor);
        let gs = per_pass(repeat, passes, |k| {
            std::hint::black_box(solve_on(g, sys, None, &sor_opts(k), None)?);
            Ok(())
        })?;
        row("mrf_sweep", "gpu f32", gs, 16.0);
        println!(
            "mrf_sweep     GPU/CPU (f32 both) {:.2} ({name})",
            sweep32 / gs
        );
        if let Some(cg64) = cg64 {
            let gc = per_pass(repeat, passes, |k| {
                std::hint::black_box(solve_on(g, sys, None, &cg_opts(k), None)?);
                Ok(())
            })?;
            row("CG iteration", "gpu f32 (solver)", gc, 40.0);
            println!(
                "CG iteration  GPU (f32) / CPU (f64) {:.2} ({name})",
                cg64 / gc
            );
        }
    }
    println!(
        "(production = crate::cpu, in place; kernels_ref = the oracles; gpu rows from the difference of {} and {} passes, so upload and read-back cancel)",
        passes,
        2 * passes
    );
    Ok(())
}

/// What this build's CPU code can reach in f64 flops/s on all cores: independent multiply–add
/// chains (2 flops each) that the compiler vectorises with the baseline SIMD of the target (SSE2
/// on generic x86-64: this build does not use AVX or FMA, which the hardware may have).
pub fn peak_flops() -> f64 {
    const LANES: usize = 32;
    const STEPS: usize = 1 << 22;
    let threads = rayon::current_num_threads();
    let clock = Instant::now();
    let sum: f64 = (0..threads)
        .into_par_iter()
        .map(|t| {
            let mut acc = [1.0f64 + t as f64 * 1e-9; LANES];
            let (a, b) = (std::hint::black_box(0.999_999), std::hint::black_box(1e-6));
            for _ in 0..STEPS {
                for x in acc.iter_mut() {
                    *x = *x * a + b;
                }
            }
            acc.iter().sum::<f64>()
        })
        .sum();
    std::hint::black_box(sum);
    (threads * LANES * STEPS * 2) as f64 / clock.elapsed().as_secs_f64()
}

/// The envelope path's flops over a batch of local maps (the dense count where a local map takes
/// the dense path), and how many take the envelope: the rule of `grf_solve::tile_cholesky`.
fn envelope_count(lm: &crate::methods::static_map::grf::LocalMaps) -> (f64, usize) {
    use crate::methods::static_map::grf_envelope::flops;
    use crate::methods::static_map::grf_solve::envelope_choice;
    let mut total = (0.0, 0);
    for t in lm.tiles.iter().take(lm.params.n_tiles as usize) {
        let pts = &lm.points[t.point0 as usize..(t.point0 + t.n_points) as usize];
        let (train, q) = (
            &pts[..t.n_train as usize],
            (t.n_points - t.n_train) as usize,
        );
        let (m, qf) = (t.n_train as f64, q as f64);
        let dense = m * m * m / 3.0 + m * m + m * m * qf + 4.0 * m * qf;
        let env = envelope_choice(&lm.params, train, q, |i, j| {
            kernels_ref::grf_update::grf_covariance(&lm.params, train[i], train[j])
        })
        .map(|(_, first)| flops(&first, q).0);
        total.0 += env.unwrap_or(dense);
        total.1 += env.is_some() as usize;
    }
    total
}

/// `fieldmap bench --grf`: the `grf_update` kernel (the recursive GP update of docs/methods.md E.3)
/// on real local maps of `path` at `resolution`, refined `refine` times, with the default `grf`
/// parameters: local updates/s and flops/s CPU vs GPU in one run, against [`peak_flops`].
pub fn run_grf(
    path: &Path,
    resolution: f64,
    refine: u32,
    min_tiles: usize,
    ell_cells: Option<f64>,
) -> Result<()> {
    use crate::methods::static_map::grf::{GrfConfig, local_maps};
    let mut cfg = StaticConfig::new(path);
    cfg.source.resolution = resolution;
    let run = crate::mapping::run_static(&cfg, Backend::Cpu, &indicatif::ProgressBar::hidden())
        .with_context(|| format!("mapping {}", path.display()))?;
    let grf_cfg = GrfConfig {
        refine,
        ell: ell_cells.map(|c| c * resolution),
        ..GrfConfig::default()
    };
    let lm = local_maps(&run.counts, &cfg.ogm, &grf_cfg, min_tiles)?;
    let r = &lm.report;
    let peak = peak_flops();
    println!(
        "grf_update on {} at {resolution} m, ρ = {refine}: {} local maps (T = {}, margin {} cells, \
         {:?} ℓ = {} cells), {} observations, {:.3e} element updates, {:.3e} flops",
        path.display(),
        r.tiles,
        r.tile,
        r.margin_cells,
        grf_cfg.kernel,
        r.ell_cells,
        r.observations,
        r.element_updates,
        r.flops
    );
    println!(
        "this build's f64 peak (multiply–add chains, {} threads): {:.2} GFLOP/s",
        rayon::current_num_threads(),
        peak / 1e9
    );
    println!(
        "{:<6} {:>10} {:>16} {:>14} {:>12} {:>10}",
        "backend", "time s", "obs. updates/s", "element upd/s", "GFLOP/s", "of peak"
    );
    let n = lm.points.len();
    // `flops`: the solver's own count (the recursion's `r.flops`, or the Cholesky count below).
    let row = |name: &str, s: f64, flops: f64| {
        println!(
            "{:<6} {:>10.3} {:>16.3e} {:>14.3e} {:>12.2} {:>9.1}%",
            name,
            s,
            r.observations as f64 / s,
            r.element_updates / s,
            flops / s / 1e9,
            100.0 * flops / s / peak
        );
    };
    // Cholesky per local map of M training and Q test points: M³/3 (factor) + M² (solve for the
    // residual) + M²·Q (solve for the cross-covariances) + 4M·Q (mean and variance), multiply and
    // add counted separately as for the recursion. Element updates are the recursion's, so that
    // column compares the two solvers on the same work.
    let chol_flops: f64 = lm
        .tiles
        .iter()
        .take(lm.params.n_tiles as usize)
        .map(|t| {
            let (m, q) = (t.n_train as f64, (t.n_points - t.n_train) as f64);
            m * m * m / 3.0 + m * m + m * m * q + 4.0 * m * q
        })
        .sum();
    let (env_flops, env_tiles) = envelope_count(&lm);
    let (mut mean, mut var) = (vec![0.0f32; n], vec![0.0f32; n]);
    let cpu_s = median(3, || {
        kernels_ref::grf_update(
            &lm.params, &lm.tiles, &lm.points, &lm.obs, &mut mean, &mut var,
        );
        Ok(())
    })?;
    row("cpu", cpu_s, r.flops);
    // The same local maps by dense Cholesky, and by the CPU's default (the envelope factorisation
    // where the compact kernel makes it cheaper, grf_envelope.rs).
    use crate::methods::static_map::grf_solve::{Layout, grf_update_cholesky};
    let by_layout = |layout: Layout| -> Result<(f64, Vec<f32>)> {
        let (mut cm, mut cv) = (vec![0.0f32; n], vec![0.0f32; n]);
        let s = median(3, || {
            grf_update_cholesky(
                &lm.params,
                &lm.tiles,
                &lm.points,
                &lm.obs,
                &mut cm,
                &mut cv,
                Some(refine),
                layout,
                true,
            );
            Ok(())
        })?;
        Ok((s, cm))
    };
    let (chol_s, cm) = by_layout(Layout::Dense)?;
    row("dense", chol_s, chol_flops);
    let (env_s, em) = by_layout(Layout::Envelope)?;
    row("envel.", env_s, env_flops);
    // The default: the large local maps by blocked band (grf_band.rs), the rest as above.
    let (band_s, bm) = by_layout(Layout::Auto)?;
    row("band", band_s, env_flops);
    let max_diff = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()))
    };
    println!(
        "dense Cholesky / recursion speed-up on the CPU: {:.2}× (max |mean difference| {:.2e}; \
         its own count {chol_flops:.3e} flops: M³/3 + M² + M²Q + 4MQ per local map)",
        cpu_s / chol_s,
        max_diff(&mean, &cm)
    );
    println!(
        "envelope (where it pays, {env_share:.0} % of local maps) / dense: {:.2}× \
         (max |mean difference| {:.2e}; own count {env_flops:.3e} flops: Σ len² + 2Q·Σ len)",
        chol_s / env_s,
        max_diff(&cm, &em),
        env_share = 100.0 * env_tiles as f64 / lm.params.n_tiles.max(1) as f64
    );
    println!(
        "default (blocked band for local maps of ≥ {} training points) / envelope: {:.2}× (max \
         |mean difference| {:.2e}; the envelope's flop count, the band's padding not counted)",
        crate::methods::static_map::grf_band::MIN_POINTS,
        env_s / band_s,
        max_diff(&em, &bm)
    );
    match Backend::resolve(crate::evidence::BackendChoice::Gpu) {
        Ok((Backend::Gpu(gpu), _)) if gpu.try_kernel(crate::gpu::KernelId::GrfUpdate).is_ok() => {
            let (mut gm, mut gv) = (vec![0.0f32; n], vec![0.0f32; n]);
            let gpu_s = median(3, || {
                crate::gpu::grf::grf_update_gpu(
                    gpu, &lm.params, &lm.tiles, &lm.points, &lm.obs, &mut gm, &mut gv,
                )?;
                Ok(())
            })?;
            row("gpu", gpu_s, r.flops);
            let diff = mean
                .iter()
                .zip(&gm)
                .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
            println!(
                "GPU/CPU throughput ratio: {:.3} (GPU: {}); max |mean difference| {diff:.2e}",
                cpu_s / gpu_s,
                Backend::Gpu(gpu).device_name()
            );
        }
        Ok(_) => {
            println!("gpu: not measured (the adapter lacks SHADER_F64, which grf_update needs)")
        }
        Err(e) => println!("gpu: not measured ({e})"),
    }
    println!(
        "flops per observation update: {:.0} (2 per element update: the rank-1 downdate of the \
         training rows, plus the mean update)",
        r.flops / r.observations as f64
    );
    Ok(())
}

/// End-to-end static mapping on one log, all methods with their defaults (hyperparameters fitted),
/// every 10th scan held out, in one run on the CPU: wall time of `run_static` (both passes over
/// the log, the fit, the method) per method, its fit's share, and the held-out scores, beside
/// `ogm` (`fieldmap bench --end-to-end`).
pub fn run_end_to_end(path: &Path, resolution: f64, with_gpu: bool) -> Result<()> {
    use crate::methods::static_map::StaticMethod;
    println!(
        "end to end on {} at {resolution} m, every 10th scan held out, {} CPU threads:",
        path.display(),
        rayon::current_num_threads()
    );
    let mut runs = vec![
        (Backend::Cpu, StaticMethod::Ogm),
        (Backend::Cpu, StaticMethod::MrfPredict),
        (Backend::Cpu, StaticMethod::Grf),
    ];
    if with_gpu {
        let (gpu, _) = Backend::resolve(crate::evidence::BackendChoice::Gpu)?;
        println!("gpu rows: {}", gpu.device_name());
        runs.push((gpu, StaticMethod::Ogm));
        runs.push((gpu, StaticMethod::MrfPredict));
    }
    println!(
        "{:<12} {:<4} {:>10} {:>10} {:>10} {:>8} {:>9}",
        "method", "", "total s", "fit s", "method s", "AUC", "log loss"
    );
    let mut ogm_s = None;
    for (backend, method) in runs {
        let mut cfg = StaticConfig::new(path);
        cfg.source.resolution = resolution;
        cfg.method = method;
        cfg.holdout_every = Some(10);
        cfg.mrf = crate::methods::static_map::mrf::MrfConfig::for_method(method);
        let t = Instant::now();
        let run = crate::mapping::run_static(&cfg, backend, &indicatif::ProgressBar::hidden())
            .with_context(|| format!("mapping {}", path.display()))?;
        let total = t.elapsed().as_secs_f64();
        let fit_s = run
            .method_report
            .calibrated
            .as_ref()
            .and_then(|c| c.fit.as_ref())
            .or(run.method_report.grf.as_ref().and_then(|g| g.fit.as_ref()))
            .map_or(0.0, |f| f.seconds);
        let m = crate::eval::eval_heldout(
            &run.layers,
            path,
            &cfg.source.read,
            &crate::evidence::SensorConfig {
                pose_uncertainty: false,
                ..cfg.source.sensor.clone()
            },
            &run.survey.no_return,
            10,
        )?;
        let f = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.4}"));
        println!(
            "{:<12} {:<4} {:>10.2} {:>10.2} {:>10.2} {:>8} {:>9}",
            method.name(),
            backend.name(),
            total,
            fit_s,
            run.timings.method_s,
            f(m.auc),
            f(m.log_loss)
        );
        // Each backend against its own ogm.
        if method == StaticMethod::Ogm {
            ogm_s = Some(total);
        } else if let Some(o) = ogm_s {
            println!("{:<17} {:.0}× ogm's time", "", total / o);
        }
    }
    Ok(())
}

/// Random time-major observation codes for `cells × steps` (the `hmm_em` benchmark input): each
/// cell a 2-state chain with random rates seen through random-strength evidence with 10 % of it
/// wrong, observed in each step with a
/// probability drawn per cell from {1 %, 10 %, 30 %, 100 %} — sparse like real logs, with dense
/// cells. Returns the codes and the number of observations.
pub fn random_sequences(cells: u32, steps: u32, seed: u64) -> (Vec<u32>, u64) {
    use kernels_ref::types::hmm_code;
    let wps = cells.div_ceil(hmm_code::PER_WORD) as usize;
    let per_word = hmm_code::PER_WORD as usize;
    // Cells in parallel by words: each word column is independent.
    let columns: Vec<(Vec<u32>, u64)> = (0..wps)
        .into_par_iter()
        .map(|w| {
            let mut rng =
                kernels_ref::rng::SplitMix64::new(seed ^ (w as u64).wrapping_mul(0x9e37_79b9));
            let mut col = vec![0u32; steps as usize];
            let mut n = 0u64;
            for l in 0..per_word {
                let i = w * per_word + l;
                let (a, b) = (rng.range(0.001, 0.3), rng.range(0.001, 0.3));
                let p_obs = [0.01, 0.1, 0.3, 1.0][(rng.uniform() * 4.0) as usize];
                let mut s = rng.uniform() < 0.5;
                for word in col.iter_mut() {
                    let code = if i >= cells as usize || rng.uniform() >= p_obs {
                        hmm_code::NONE
                    } else {
                        n += 1;
                        // A step's evidence: ±(0.5 … 6) nat towards the state, 10 % of steps
                        // pointing the wrong way.
                        let l = rng.range(0.5, 6.0);
                        hmm_code::encode(if s ^ (rng.uniform() < 0.1) { l } else { -l })
                    };
                    *word |= code << (hmm_code::BITS as usize * l);
                    s = if s {
                        rng.uniform() >= b
                    } else {
                        rng.uniform() < a
                    };
                }
            }
            (col, n)
        })
        .collect();
    let mut codes = vec![0u32; wps * steps as usize];
    let mut total = 0;
    for (w, (col, n)) in columns.into_iter().enumerate() {
        for (t, v) in col.into_iter().enumerate() {
            codes[t * wps + w] = v;
        }
        total += n;
    }
    (codes, total)
}

/// `fieldmap bench --hmm CELLS --hmm-steps STEPS`: one EM iteration of `hmm_em` over
/// [`random_sequences`], CPU vs GPU in one run: cell-steps/s, observations/s, and the bytes an
/// iteration moves (every step's 2-bit codes plus the 32-byte cell state read and written) against
/// the copy bandwidth.
pub fn run_hmm(cells: u32, steps: u32, gpu_iters: u32) -> Result<()> {
    use kernels_ref::types::{HmmCell, HmmParams};
    let clock = Instant::now();
    let (codes, observations) = random_sequences(cells, steps, 5);
    let p = HmmParams::new(cells, steps, 0.5, 8.0, 0.0, 0.0);
    let init = || vec![HmmCell::start(0.1, 0.1); cells as usize];
    let bw = copy_bandwidth();
    let cell_steps = cells as f64 * steps as f64;
    let bytes = 4.0 * codes.len() as f64 + 64.0 * cells as f64;
    println!(
        "hmm_em: {cells} cells × {steps} steps, {observations} observations ({:.1} % of cell-steps), \
         codes {:.0} MB (built in {:.1} s); copy bandwidth {:.1} GB/s",
        100.0 * observations as f64 / cell_steps,
        4.0 * codes.len() as f64 / 1e6,
        clock.elapsed().as_secs_f64(),
        bw / 1e9
    );
    println!(
        "{:<6} {:>12} {:>16} {:>16} {:>10} {:>10}",
        "backend", "s/iteration", "cell-steps/s", "observations/s", "GB/s", "of copy bw"
    );
    let row = |name: &str, s: f64| {
        println!(
            "{:<6} {:>12.3} {:>16.3e} {:>16.3e} {:>10.2} {:>9.1}%",
            name,
            s,
            cell_steps / s,
            observations as f64 / s,
            bytes / s / 1e9,
            100.0 * bytes / s / bw
        );
    };
    // The production path lists each cell's observed steps once per EM run (`map dynamic`
    // iterates up to `--max-iter` times over them): timed apart, and amortised below.
    let clock = Instant::now();
    let obs = crate::cpu::hmm_em::Observations::new(&p, &codes);
    let list_s = clock.elapsed().as_secs_f64();
    let mut cpu = init();
    crate::cpu::hmm_em(&p, &obs, &mut cpu); // warm-up: pages, thread pool
    let mut cpu = init();
    let cpu_s = median(3, || {
        crate::cpu::hmm_em(&p, &obs, &mut cpu);
        Ok(())
    })?;
    row("cpu", cpu_s);
    // The oracle the production kernel replaced (`kernels_ref::hmm_em`), for the ratio.
    let mut reference = init();
    let ref_s = median(1, || {
        kernels_ref::hmm_em(&p, &codes, &mut reference);
        Ok(())
    })?;
    row("ref", ref_s);
    match Backend::resolve(crate::evidence::BackendChoice::Gpu) {
        Ok((Backend::Gpu(gpu), _)) => {
            let mut g = init();
            let t = Instant::now();
            crate::gpu::hmm::hmm_em_gpu(gpu, &p, &codes, &mut g, gpu_iters, gpu_iters)?;
            let gpu_s = t.elapsed().as_secs_f64() / gpu_iters as f64;
            row("gpu", gpu_s);
            println!(
                "GPU/CPU throughput ratio: {:.3} (GPU: {}; {gpu_iters} iterations in one call, \
                 upload and read-back included)",
                cpu_s / gpu_s,
                Backend::Gpu(gpu).device_name()
            );
        }
        Ok(_) => unreachable!("BackendChoice::Gpu resolves to a GPU or fails"),
        Err(e) => println!("gpu: not measured ({e})"),
    }
    println!(
        "cpu: observation lists built in {list_s:.3} s ({:.0} MB, {:.1} B per observation): \
         {:.3e} obs/s over one iteration with the build, {:.3e} over 10",
        obs.bytes() as f64 / 1e6,
        obs.bytes() as f64 / observations as f64,
        observations as f64 / (cpu_s + list_s),
        observations as f64 / (cpu_s + list_s / 10.0),
    );
    println!(
        "bytes per iteration: {:.0} MB = 1 B per cell-step (the step's coded log-likelihood ratio) + 64 B per cell; {:.1} B per observation",
        bytes / 1e6,
        bytes / observations as f64
    );
    Ok(())
}

/// `fieldmap bench --hmm-mrf N`: one MAP-EM iteration of `hmm-mrf` (G.3) on a square grid of about
/// `cells` cells of random sequences, CPU (the references, rayon) against GPU (the WGSL kernels),
/// per kernel and whole: the E-step (`hmm_stats`), a gradient (`hmm_mrf_grad`), a line-search
/// evaluation (`hmm_mrf_objective`, with its read-back of partial sums), a step (`hmm_mrf_step`),
/// then one iteration as `map dynamic --method hmm-mrf` runs it (E-step, log posterior, up to 20
/// ascent steps with Algorithm 7).
pub fn run_hmm_mrf(cells: u32, steps: u32) -> Result<()> {
    use crate::methods::dynamic::hmm_mrf::{CpuMapEm, HmmMrfConfig, MapEmOps, map_em};
    use kernels_ref::types::{HmmParams, HmmStats};
    let w = (cells as f64).sqrt().ceil() as u32;
    let h = cells.div_ceil(w);
    let n = w * h;
    let clock = Instant::now();
    let (codes, observations) = random_sequences(n, steps, 5);
    let p = HmmParams::new(n, steps, 0.5, 8.0, 0.0, 0.0);
    let cfg = HmmMrfConfig {
        max_iter: 1,
        ..HmmMrfConfig::default()
    };
    let logit = |p: f64| (p / (1.0 - p)).ln();
    let prior = cfg.params(w, h);
    let uv = vec![[logit(0.1), logit(0.1)]; n as usize];
    let stats = vec![
        HmmStats {
            rho1: 0.5,
            ..HmmStats::default()
        };
        n as usize
    ];
    let bw = copy_bandwidth();
    println!(
        "hmm-mrf MAP-EM: {w} × {h} = {n} cells × {steps} steps, {observations} observations, codes \
         {:.0} MB (built in {:.1} s); copy bandwidth {:.1} GB/s",
        4.0 * codes.len() as f64 / 1e6,
        clock.elapsed().as_secs_f64(),
        bw / 1e9
    );
    // Bytes each kernel moves per cell (neighbours' reads hit cache) and flops per cell, counted
    // from the shaders: see benches/PERFORMANCE.md.
    let cell = n as f64;
    let kernels: [(&str, f64, f64); 4] = [
        (
            "hmm_stats",
            4.0 * codes.len() as f64 / cell + 16.0 + 64.0,
            0.0,
        ),
        ("hmm_mrf_grad", 16.0 + 32.0 + 32.0, 150.0),
        ("hmm_mrf_objective", 16.0 + 32.0 + 32.0, 260.0),
        ("hmm_mrf_step", 16.0 + 32.0 + 16.0, 8.0),
    ];
    let quiet = indicatif::ProgressBar::hidden();
    type Row = ([f64; 4], f64, u64, u64);
    let measure =
        |ops: &mut dyn MapEmOps, sync: &dyn Fn() -> crate::error::Result<()>| -> Result<Row> {
            let e = median(1, || {
                ops.e_step()?;
                Ok(sync()?)
            })?;
            let g = median(3, || {
                ops.gradient()?;
                Ok(sync()?)
            })?;
            let o = median(5, || {
                ops.objective(0.25)?;
                Ok(())
            })?;
            let s = median(3, || {
                ops.step(0.0)?;
                Ok(sync()?)
            })?;
            let t = Instant::now();
            let r = map_em(ops, &cfg, 1e-6 * (1.0 + steps as f64), &[], &quiet)?;
            Ok((
                [e, g, o, s],
                t.elapsed().as_secs_f64(),
                r.gradients,
                r.evaluations,
            ))
        };
    let mut cpu_ops = CpuMapEm::new(&p, &codes, prior, uv.clone(), &stats);
    let cpu = measure(&mut cpu_ops, &|| Ok(()))?;
    drop(cpu_ops);
    let gpu = match Backend::resolve(crate::evidence::BackendChoice::Gpu) {
        Ok((Backend::Gpu(g), _)) => {
            let mut ops = crate::gpu::hmm_mrf::GpuMapEm::new(g, &p, &codes, prior, &uv, &stats)?;
            let r = measure(&mut ops, &|| crate::gpu::readback::wait(&g.device))?;
            Some((r, Backend::Gpu(g).device_name()))
        }
        Ok(_) => unreachable!("BackendChoice::Gpu resolves to a GPU or fails"),
        Err(e) => {
            println!("gpu: not measured ({e})");
            None
        }
    };
    println!(
        "{:<18} {:>7} {:>11} {:>13} {:>9} {:>8} {:>9} {:>11}",
        "kernel", "backend", "ms", "cells/s", "GB/s", "of copy", "GFLOP/s", "GPU/CPU"
    );
    for (k, (name, bytes, flops)) in kernels.iter().enumerate() {
        let row = |backend: &str, s: f64, ratio: Option<f64>| {
            println!(
                "{:<18} {:>7} {:>11.2} {:>13.3e} {:>9.2} {:>7.1}% {:>9.2} {:>11}",
                name,
                backend,
                1e3 * s,
                cell / s,
                bytes * cell / s / 1e9,
                100.0 * bytes * cell / s / bw,
                flops * cell / s / 1e9,
                ratio.map(|r| format!("{r:.3}")).unwrap_or_default()
            );
        };
        row("cpu", cpu.0[k], None);
        if let Some((g, _)) = &gpu {
            row("gpu", g.0[k], Some(cpu.0[k] / g.0[k]));
        }
    }
    let iteration = |name: &str, r: &Row| {
        println!(
            "one MAP-EM iteration, {name}: {:.2} s ({} gradients, {} line-search evaluations)",
            r.1, r.2, r.3
        );
    };
    iteration("cpu", &cpu);
    if let Some((g, device)) = &gpu {
        iteration("gpu", g);
        println!(
            "GPU/CPU throughput ratio of the iteration: {:.3} (GPU: {device})",
            cpu.1 / g.1
        );
    }
    Ok(())
}
