//! Methods end to end on the simulated scene with ground truth (docs/methods.md J.1, K): the claims
//! the README makes about each static method, measured.

use fieldmap::evidence::Backend;
use fieldmap::mapping::{StaticConfig, apply_method, run_static};
use fieldmap::methods::static_map::StaticMethod;
use fieldmap::methods::static_map::mrf::MrfConfig;
use fieldmap::{eval, sim};

struct Scored {
    observed: f64,
    unobserved: f64,
}

/// The thesis scene mapped with every method under the thesis's summed evidence (chapter 4).
fn score_all_summed() -> Vec<(StaticMethod, Scored)> {
    use fieldmap::methods::static_map::grf::GrfConfig;
    let dir = tempfile::tempdir().unwrap();
    let cfg_sim = sim::SimConfig::default();
    let (scene, scans) = sim::simulate_static(&cfg_sim).unwrap();
    let log = dir.path().join("sim.log");
    sim::write_carmen_robotlaser(&log, &scans, cfg_sim.seed).unwrap();
    let g = scene.geometry;
    let cfg = StaticConfig::on_grid(&log, &g);
    let run = run_static(&cfg, Backend::Cpu, &indicatif::ProgressBar::hidden()).unwrap();
    let truth: Vec<f32> = scene.occupied.iter().map(|&o| o as u8 as f32).collect();
    let inside: Vec<f32> = scene.inside.iter().map(|&o| o as u8 as f32).collect();
    let observed = run.layers.get("observed").unwrap().to_vec();
    let mut out = Vec::new();
    for method in [
        StaticMethod::Ogm,
        StaticMethod::MrfFilter,
        StaticMethod::MrfPredict,
        StaticMethod::Grf,
    ] {
        let mut c = cfg.clone();
        c.method = method;
        c.mrf = MrfConfig::summed(method);
        c.grf = GrfConfig::summed();
        let (layers, report) = apply_method(method, &run.counts, None, &c, Backend::Cpu).unwrap();
        if let Some(s) = &report.solve {
            assert!(s.converged, "{method:?}: solver did not converge: {s:?}");
        }
        let m = eval::eval_truth(
            layers.get("probability").unwrap(),
            &observed,
            &truth,
            &inside,
            0.05,
        )
        .unwrap();
        out.push((
            method,
            Scored {
                observed: m.mse_observed.unwrap(),
                unobserved: m.mse_unobserved.unwrap(),
            },
        ));
    }
    out
}

/// The seeds of the random-layout claims (issue 13's done-means): ten scenes nobody tuned to.
const LAYOUT_SEEDS: [u64; 10] = [1, 2, 3, 4, 5, 6, 7, 8, 9, 10];

/// The calibrated `mrf-predict` (defaults: fitted β and registration spread) against `ogm` on
/// randomised layouts: on cells the robot never observed its error stays at or below 0.15
/// (`unknown = 0.5` scores 0.25), and on observed cells at or below `ogm`'s, at every seed.
/// Measured (README, "Static maps that beat the grid"): unobserved 0.018–0.120, observed
/// 0.009–0.022 against `ogm`'s 0.016–0.030.
#[test]
fn calibrated_prediction_beats_the_grid_on_ten_random_layouts() {
    for seed in LAYOUT_SEEDS {
        let dir = tempfile::tempdir().unwrap();
        let cfg_sim = sim::SimConfig {
            seed,
            layout: sim::Layout::Random,
            ..sim::SimConfig::default()
        };
        let (scene, scans) = sim::simulate_static(&cfg_sim).unwrap();
        let log = dir.path().join("sim.log");
        sim::write_carmen_robotlaser(&log, &scans, cfg_sim.seed).unwrap();
        let mut cfg = StaticConfig::on_grid(&log, &scene.geometry);
        cfg.method = StaticMethod::MrfPredict;
        let run = run_static(&cfg, Backend::Cpu, &indicatif::ProgressBar::hidden()).unwrap();
        let (ogm, _) =
            apply_method(StaticMethod::Ogm, &run.counts, None, &cfg, Backend::Cpu).unwrap();
        let truth: Vec<f32> = scene.occupied.iter().map(|&o| o as u8 as f32).collect();
        let inside: Vec<f32> = scene.inside.iter().map(|&o| o as u8 as f32).collect();
        let observed = run.layers.get("observed").unwrap();
        let score = |l: &fieldmap::grid::LayerSet| {
            eval::eval_truth(
                l.get("probability").unwrap(),
                observed,
                &truth,
                &inside,
                0.05,
            )
            .unwrap()
        };
        let (m, o) = (score(&run.layers), score(&ogm));
        let fit = run.method_report.calibrated.as_ref().unwrap();
        eprintln!(
            "seed {seed}: mrf-predict observed {:.4} unobserved {:.4} | ogm observed {:.4} \
             (β {:.3}, σ_reg {} m)",
            m.mse_observed.unwrap(),
            m.mse_unobserved.unwrap(),
            o.mse_observed.unwrap(),
            fit.beta,
            fit.reg_sigma
        );
        assert!(
            m.mse_unobserved.unwrap() <= 0.15,
            "seed {seed}: unobserved error {:?}",
            m.mse_unobserved
        );
        assert!(
            m.mse_observed.unwrap() <= o.mse_observed.unwrap(),
            "seed {seed}: observed error {:?} against ogm's {:?}",
            m.mse_observed,
            o.mse_observed
        );
    }
}

#[test]
fn summed_evidence_filter_beats_ogm_on_observed_cells_and_prediction_beats_half_on_unobserved() {
    let s = score_all_summed();
    let get = |m: StaticMethod| &s.iter().find(|(k, _)| *k == m).unwrap().1;
    let (ogm, filter, predict, grf) = (
        get(StaticMethod::Ogm),
        get(StaticMethod::MrfFilter),
        get(StaticMethod::MrfPredict),
        get(StaticMethod::Grf),
    );
    // Measured (README): ogm 0.0196, mrf-filter 0.0124 on observed cells; mrf-predict 0.135 and
    // grf 0.221 vs 0.25 on unobserved cells.
    assert!(
        grf.unobserved < 0.25 * 0.95,
        "grf {} vs 0.25 (unknown = 0.5) on unobserved cells",
        grf.unobserved
    );
    assert!(
        grf.observed < 0.25 * 0.1,
        "grf {} on observed cells",
        grf.observed
    );
    assert!(
        filter.observed < ogm.observed,
        "filter {} vs ogm {} on observed cells",
        filter.observed,
        ogm.observed
    );
    assert!(
        predict.unobserved < 0.25 * 0.8,
        "prediction {} vs 0.25 (unknown = 0.5) on unobserved cells",
        predict.unobserved
    );
    assert!(
        (ogm.unobserved - 0.25).abs() < 1e-9,
        "ogm leaves unobserved cells at 0.5: {}",
        ogm.unobserved
    );
}

#[test]
fn mrf_solvers_match_the_exact_solution_on_a_real_map() {
    use fieldmap::methods::static_map::mrf::{filter_system, predict_system};
    use fieldmap::solver::{SolveOptions, SolverKind, cpu, exact};
    // The Intel lab at 0.1 m: 407 × 381 cells, 40 % of them never observed.
    let mut cfg = StaticConfig::new(crate::common::data(
        "intel-lab-gfs-corrected/intel-corrected.log.gz",
    ));
    cfg.source.resolution = 0.1;
    let run = run_static(&cfg, Backend::Cpu, &indicatif::ProgressBar::hidden()).unwrap();
    for (name, sys) in [
        (
            "filter",
            filter_system(
                &run.counts,
                &cfg.ogm,
                &MrfConfig::summed(StaticMethod::MrfFilter),
            ),
        ),
        (
            "predict",
            predict_system(
                &run.counts,
                &cfg.ogm,
                &MrfConfig::summed(StaticMethod::MrfPredict),
            ),
        ),
    ] {
        let x_exact = exact::solve_exact(&sys).unwrap();
        assert!(
            exact::rel_residual(&sys, &x_exact) < 1e-12,
            "{name}: exact solve"
        );
        let scale = x_exact.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        for kind in [SolverKind::Cg, SolverKind::Sor, SolverKind::Mg] {
            let opts = SolveOptions {
                kind,
                omega: 1.8,
                tol: 1e-6,
                max_iters: 200_000,
                check_every: 20,
            };
            let (x, rep) = cpu::solve(&sys, None, &opts).unwrap();
            let rel = exact::rel_residual(&sys, &x);
            assert!(
                rep.converged && rel <= 1e-6,
                "{name} {kind:?}: relative residual {rel} ({rep:?})"
            );
            let err = x
                .iter()
                .zip(&x_exact)
                .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()))
                / scale;
            eprintln!(
                "{name} {kind:?}: {} passes, residual {rel:.2e}, max error {err:.2e}",
                rep.stencil_passes
            );
            // A relative residual of 1e-6 bounds the error only by cond(H)·1e-6; measured ≤ 9.1e-5.
            assert!(
                err < 1e-3,
                "{name} {kind:?}: max error {err} relative to max |x| {scale}"
            );
        }
    }
}

#[test]
fn mrf_gpu_solver_matches_the_exact_solution_on_a_real_map_across_tiles() {
    use fieldmap::methods::static_map::mrf::filter_system;
    use fieldmap::solver::{SolveOptions, SolverKind, exact, solve_on};
    let gpu = Backend::Gpu(crate::common::gpu());
    let mut cfg = StaticConfig::new(crate::common::data(
        "intel-lab-gfs-corrected/intel-corrected.log.gz",
    ));
    cfg.source.resolution = 0.1;
    let run = run_static(&cfg, Backend::Cpu, &indicatif::ProgressBar::hidden()).unwrap();
    let sys = filter_system(
        &run.counts,
        &cfg.ogm,
        &MrfConfig::summed(StaticMethod::MrfFilter),
    );
    let x_exact = exact::solve_exact(&sys).unwrap();
    let scale = x_exact.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    // Bands of about a third of the grid: every halo exchange is exercised.
    let tile = Some(sys.len() as u64 / 3);
    for kind in [SolverKind::Cg, SolverKind::Sor, SolverKind::Mg] {
        let opts = SolveOptions {
            kind,
            omega: 1.5,
            tol: 1e-6,
            max_iters: 5000,
            check_every: 10,
        };
        let (x, rep) = solve_on(gpu, &sys, None, &opts, tile).unwrap();
        let rel = exact::rel_residual(&sys, &x);
        let err = x
            .iter()
            .zip(&x_exact)
            .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()))
            / scale;
        // f32 on the GPU: relative residual 1e-6 is within reach on this well-conditioned system;
        // the solution agrees with the f64 exact one to 1e-4 of its largest magnitude.
        assert!(
            rel < 2e-6 && err < 1e-4,
            "{kind:?}: residual {rel:.2e}, max error {err:.2e} ({rep:?})"
        );
        assert_eq!(rep.kind, kind, "the solver that ran");
    }
}

/// Whole-grid and banded runs of `method` on the Intel log at 0.1 m: `(whole layers, banded layers
/// read back from the banded run's map.exr, the two output folders)`.
fn whole_and_banded(
    method: StaticMethod,
    mrf: MrfConfig,
    backend: Backend,
    dir: &std::path::Path,
) -> (fieldmap::grid::LayerSet, fieldmap::grid::LayerSet) {
    use fieldmap::mapping::{survey_for, write_static_outputs};
    let mut cfg = StaticConfig::new(crate::common::data(
        "intel-lab-gfs-corrected/intel-corrected.log.gz",
    ));
    cfg.source.resolution = 0.1;
    cfg.method = method;
    cfg.mrf = mrf;
    // Tight solves, so what differs is the banding, not where each solve stopped.
    cfg.mrf.solve.tol = 1e-11;
    cfg.mrf.newton_tol = 1e-9;
    let pb = indicatif::ProgressBar::hidden();
    let mut whole = run_static(&cfg, Backend::Cpu, &pb).unwrap();
    write_static_outputs(
        &dir.join("whole"),
        &cfg,
        &mut whole,
        serde_json::Value::Null,
    )
    .unwrap();
    let (survey, s) = survey_for(&cfg).unwrap();
    // 37 rows → bands of 48 (EXR blocks): 8 bands over the 381 rows, the last one short.
    let rep = fieldmap::banded::run_banded(&cfg, backend, 37, &dir.join("banded"), &pb, survey, s)
        .unwrap();
    assert_eq!(rep.band_rows, 48);
    assert!(rep.bands >= 7, "{rep:?}");
    let back = fieldmap::output::exr::read_exr(&dir.join("banded/map.exr")).unwrap();
    (whole.layers, back)
}

#[test]
fn banded_ogm_equals_the_whole_grid_run_on_both_backends() {
    for backend in [Backend::Cpu, Backend::Gpu(crate::common::gpu())] {
        let dir = tempfile::tempdir().unwrap();
        let (whole, banded) =
            whole_and_banded(StaticMethod::Ogm, MrfConfig::default(), backend, dir.path());
        assert_eq!(whole.geometry, banded.geometry);
        assert_eq!(
            whole.layers,
            banded.layers,
            "{}: every layer bit for bit",
            backend.name()
        );
        for f in ["map.pgm", "map.yaml"] {
            assert_eq!(
                std::fs::read(dir.path().join("whole").join(f)).unwrap(),
                std::fs::read(dir.path().join("banded").join(f)).unwrap(),
                "{f} byte for byte"
            );
        }
        let report: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.path().join("banded/report.json")).unwrap())
                .unwrap();
        assert!(report["banded"]["peak_rss_bytes"].as_u64().unwrap() > 0);
    }
}

/// The calibrated filter (no fit in bands: fixed β and spread) in bands against the whole grid:
/// each band's Newton runs on its window, so the two agree to the Newton and solver tolerances.
#[test]
fn banded_calibrated_mrf_filter_equals_the_whole_grid_run() {
    use fieldmap::methods::static_map::mrf::FitMode;
    let dir = tempfile::tempdir().unwrap();
    use fieldmap::methods::static_map::mrf::FixedParams;
    // μ₀ given: a banded run takes the rule's value from its first band, the whole run from all.
    let mrf = MrfConfig {
        fit: FitMode::Off,
        reg_sigma: 0.05,
        mu0: -3.0,
        fixed: FixedParams {
            mu0: true,
            ..FixedParams::default()
        },
        ..MrfConfig::for_method(StaticMethod::MrfFilter)
    };
    let (whole, banded) = whole_and_banded(StaticMethod::MrfFilter, mrf, Backend::Cpu, dir.path());
    for name in ["hits", "misses", "observed"] {
        assert_eq!(whole.get(name), banded.get(name), "{name}");
    }
    for (name, tol) in [
        ("logodds", 1e-4),
        ("probability", 1e-5),
        ("beam_probability", 1e-5),
    ] {
        let (a, b) = (whole.get(name).unwrap(), banded.get(name).unwrap());
        let err = a
            .iter()
            .zip(b)
            .fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
        eprintln!("calibrated banded filter: max |Δ {name}| {err:.2e}");
        assert!(err <= tol, "banded vs whole: max |Δ {name}| {err}");
    }
}

#[test]
fn banded_mrf_filter_equals_the_whole_grid_solve() {
    let dir = tempfile::tempdir().unwrap();
    let (whole, banded) = whole_and_banded(
        StaticMethod::MrfFilter,
        MrfConfig::summed(StaticMethod::MrfFilter),
        Backend::Cpu,
        dir.path(),
    );
    for name in ["hits", "misses", "observed"] {
        assert_eq!(whole.get(name), banded.get(name), "{name}");
    }
    let (a, b) = (
        whole.get("logodds").unwrap(),
        banded.get("logodds").unwrap(),
    );
    let scale = a.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    let err = a
        .iter()
        .zip(b)
        .fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
    // The halo bounds the banding error by 1e-9 relative; what is left is f32 output rounding.
    assert!(
        err <= 4.0 * f32::EPSILON * scale,
        "banded vs whole: max |Δ log odds| {err} (max |x| {scale})"
    );
}

#[test]
fn mrf_predict_refuses_to_band_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = StaticConfig::new(crate::common::data(
        "intel-lab-gfs-corrected/intel-corrected.log.gz",
    ));
    cfg.method = StaticMethod::MrfPredict;
    let (survey, s) = fieldmap::mapping::survey_for(&cfg).unwrap();
    let out = dir.path().join("out");
    let err = fieldmap::banded::run_banded(
        &cfg,
        Backend::Cpu,
        64,
        &out,
        &indicatif::ProgressBar::hidden(),
        survey,
        s,
    )
    .unwrap_err();
    assert!(err.to_string().contains("cannot run in bands"), "{err}");
    assert!(!out.exists());
}

/// E.4's "choice of local map": a local map sees the observed cells within its margin only, so the
/// tile size may change a result by the margin's truncation error and no more. Measured on the
/// simulated scene (summed log odds up to ±96), tiles 4 and 8 against 16: Wendland at its default
/// margin 3ℓ differs by ≤ 0.0089 log odds, ≤ 2.2e-3 in p (the spec's support-wide margin c = 1 is
/// not exact with noisy data: 0.28); SE truncated at 3ℓ differs by up to 3.5 log odds, 0.70 in p
/// (p99 0.63), in unobserved cells where SE extrapolates, and still 0.25 at 8ℓ — which is why the
/// default kernel is Wendland.
#[test]
fn grf_does_not_depend_on_the_local_map_size_beyond_the_margin_error() {
    use fieldmap::methods::static_map::grf::{GrfConfig, GrfKernel, grf};
    let dir = tempfile::tempdir().unwrap();
    let cfg_sim = sim::SimConfig::default();
    let (scene, scans) = sim::simulate_static(&cfg_sim).unwrap();
    let log = dir.path().join("sim.log");
    sim::write_carmen_robotlaser(&log, &scans, cfg_sim.seed).unwrap();
    let g = scene.geometry;
    let cfg = StaticConfig::on_grid(&log, &g);
    let pb = indicatif::ProgressBar::hidden();
    let run = run_static(&cfg, Backend::Cpu, &pb).unwrap();
    let sigmoid = |x: f32| 1.0 / (1.0 + (-x).exp());
    // (kernel, margin factor, bound on max |Δ log odds| / max |x|, bound on max |Δp|)
    let cases = [
        (GrfKernel::Wendland, None, 2e-4, 4e-3),
        (GrfKernel::Wendland, Some(1.0), 4e-3, 0.07),
        (GrfKernel::Se, None, 0.06, 0.75),
    ];
    for (kernel, margin_factor, tol_x, tol_p) in cases {
        let maps: Vec<Vec<f32>> = [4, 8, 16]
            .iter()
            .map(|&tile| {
                let c = GrfConfig {
                    kernel,
                    tile: Some(tile),
                    margin_factor,
                    ..GrfConfig::summed()
                };
                let (l, _) = grf(&run.counts, &cfg.ogm, &c, Backend::Cpu, &pb).unwrap();
                l.get("logodds").unwrap().to_vec()
            })
            .collect();
        let scale = maps[2].iter().fold(1.0f32, |m, v| m.max(v.abs()));
        for other in &maps[..2] {
            let (mut dx, mut dp) = (0.0f32, 0.0f32);
            for (a, b) in other.iter().zip(&maps[2]) {
                dx = dx.max((a - b).abs());
                dp = dp.max((sigmoid(*a) - sigmoid(*b)).abs());
            }
            eprintln!(
                "{kernel:?} c={margin_factor:?}: max |Δ log odds| {dx:.3e} of {scale}, max |Δp| {dp:.3e}"
            );
            assert!(
                dx <= tol_x * scale && dp <= tol_p,
                "{kernel:?} (margin factor {margin_factor:?}): tile sizes differ by {dx} log odds \
                 (max |x| {scale}), {dp} in p"
            );
        }
    }
}

/// The hyperparameter fit against a sweep (issue 13): on three random layouts with a registration
/// error of half a cell (σ = 0.05 m at 0.1 m), the fitted β and registration spread land near the
/// best fixed values of a grid sweep scored on the log's *evaluation* scans (every 10th, which the
/// fit never sees: it validates on every 10th of the others) — within a factor of 2 for β and half
/// a cell for σ_reg. Measured: fitted β 0.089 / 0.110 / 0.082 against the sweep's 0.08 / 0.16 /
/// 0.08, σ_reg 0 at every seed against the sweep's 0 / 0 / 0.035 m.
#[test]
fn fitted_hyperparameters_land_near_the_best_swept_values() {
    use fieldmap::methods::static_map::mrf::FitMode;
    for seed in [1u64, 2, 3] {
        let dir = tempfile::tempdir().unwrap();
        let cfg_sim = sim::SimConfig {
            seed,
            layout: sim::Layout::Random,
            pose_noise: 0.05,
            ..sim::SimConfig::default()
        };
        let (scene, scans) = sim::simulate_static(&cfg_sim).unwrap();
        let log = dir.path().join("sim.log");
        sim::write_carmen_robotlaser(&log, &scans, cfg_sim.seed).unwrap();
        let mut cfg = StaticConfig::on_grid(&log, &scene.geometry);
        cfg.method = StaticMethod::MrfPredict;
        cfg.holdout_every = Some(10);
        let run = run_static(&cfg, Backend::Cpu, &indicatif::ProgressBar::hidden()).unwrap();
        let fitted = run.method_report.calibrated.as_ref().unwrap();
        let labels = eval::heldout_labels(
            &scene.geometry,
            &log,
            &cfg.source.read,
            &fieldmap::evidence::SensorConfig {
                pose_uncertainty: false,
                ..cfg.source.sensor.clone()
            },
            &run.survey.no_return,
            10,
        )
        .unwrap();
        let mut best = (f64::INFINITY, 0.0, 0.0);
        for beta in [0.01, 0.02, 0.04, 0.08, 0.16, 0.32] {
            for reg in [0.0, 0.035, 0.07, 0.1] {
                let mut c = cfg.clone();
                c.mrf = MrfConfig {
                    fit: FitMode::Off,
                    j: beta,
                    reg_sigma: reg,
                    ..cfg.mrf
                };
                let (l, _) = apply_method(
                    StaticMethod::MrfPredict,
                    &run.counts,
                    None,
                    &c,
                    Backend::Cpu,
                )
                .unwrap();
                let m = eval::score_heldout(
                    &labels,
                    l.get("beam_probability").unwrap(),
                    l.get("probability"),
                    None,
                    None,
                )
                .unwrap();
                let ll = m.log_loss.unwrap();
                if ll < best.0 {
                    best = (ll, beta, reg);
                }
            }
        }
        eprintln!(
            "seed {seed}: fitted β {:.3} σ_reg {:.3} m; sweep best β {} σ_reg {} m (log loss {:.5})",
            fitted.beta, fitted.reg_sigma, best.1, best.2, best.0
        );
        let ratio = (fitted.beta / best.1).max(best.1 / fitted.beta);
        assert!(ratio <= 2.0, "seed {seed}: β {} vs {}", fitted.beta, best.1);
        assert!(
            (fitted.reg_sigma - best.2).abs() <= 0.05 + 1e-9,
            "seed {seed}: σ_reg {} vs {}",
            fitted.reg_sigma,
            best.2
        );
    }
}
