//! The calibrated static methods (docs/methods.md B.3b) on both backends, on a real log: the Newton
//! iteration's linear solves run on the GPU in f32 (Jacobi-CG) against the CPU's f64 multigrid-CG
//! for `mrf-predict`, and the GP regressions of `grf` run the recursion kernel on the GPU against
//! the CPU's Cholesky local maps.
//!
//! Tolerances: each Newton step's solve stops at a relative residual of 1e-6 (f32 cannot go much
//! lower), so the two iterations follow slightly different paths to the same mode; they stop when
//! no cell moves by more than the step tolerance (1e-3 log odds). The modes then agree to about
//! that: 5e-3 in log odds relative to the largest |x|, 5e-3 in either probability layer. The GRF
//! regressions agree to f32 output rounding per pass, which the Newton steps carry: 1e-3.

use fieldmap::evidence::Backend;
use fieldmap::mapping::{StaticConfig, apply_method, run_static};
use fieldmap::methods::static_map::StaticMethod;
use fieldmap::methods::static_map::grf::{GrfConfig, grf};
use fieldmap::methods::static_map::mrf::{FitMode, MrfConfig};

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .fold(0.0f32, |m, (x, y)| m.max((x - y).abs()))
}

#[test]
fn calibrated_mrf_predict_gpu_matches_cpu_on_a_real_log() {
    let gpu = Backend::Gpu(crate::common::gpu());
    let mut cfg = StaticConfig::new(crate::common::data(
        "intel-lab-gfs-corrected/intel-corrected.log.gz",
    ));
    cfg.source.resolution = 0.1;
    cfg.method = StaticMethod::MrfPredict;
    cfg.mrf = MrfConfig {
        fit: FitMode::Off,
        j: 0.08,
        ..MrfConfig::for_method(StaticMethod::MrfPredict)
    };
    let run = run_static(&cfg, Backend::Cpu, &indicatif::ProgressBar::hidden()).unwrap();
    let (g, grep) = apply_method(cfg.method, &run.counts, None, &cfg, gpu).unwrap();
    let (c, crep) = (&run.layers, run.method_report.calibrated.as_ref().unwrap());
    let grep = grep.calibrated.unwrap();
    assert!(
        crep.newton.converged && grep.newton.converged,
        "{crep:?} {grep:?}"
    );
    assert!(
        grep.newton.energy.windows(2).all(|e| e[1] <= e[0]),
        "GPU: the log posterior never decreases: {:?}",
        grep.newton.energy
    );
    let scale = c
        .get("logodds")
        .unwrap()
        .iter()
        .fold(1.0f32, |m, v| m.max(v.abs()));
    let dx = max_diff(c.get("logodds").unwrap(), g.get("logodds").unwrap());
    let dp = max_diff(c.get("probability").unwrap(), g.get("probability").unwrap());
    let db = max_diff(
        c.get("beam_probability").unwrap(),
        g.get("beam_probability").unwrap(),
    );
    eprintln!(
        "calibrated mrf-predict GPU vs CPU: max |Δx| {dx:.2e} (of {scale}), |Δp| {dp:.2e}, \
         |Δ beam p| {db:.2e}; Newton steps CPU {} GPU {}",
        crep.newton.steps, grep.newton.steps
    );
    assert!(dx <= 5e-3 * scale, "log odds differ by {dx}");
    assert!(
        dp <= 5e-3 && db <= 5e-3,
        "probabilities differ by {dp} / {db}"
    );
}

#[test]
fn calibrated_grf_gpu_matches_cpu_on_a_real_log() {
    let gpu = Backend::Gpu(crate::common::gpu());
    let mut cfg = StaticConfig::new(crate::common::data(
        "intel-lab-gfs-corrected/intel-corrected.log.gz",
    ));
    // A 12 m × 12 m window at 0.2 m, as the summed GRF's parity test (lavapipe runs f64 slowly).
    cfg.source.resolution = 0.2;
    cfg.source.bounds = Some([-6.0, -6.0, 6.0, 6.0]);
    let run = run_static(&cfg, Backend::Cpu, &indicatif::ProgressBar::hidden()).unwrap();
    let gcfg = GrfConfig {
        tile: Some(8),
        fit: FitMode::Off,
        ..GrfConfig::default()
    };
    let pb = indicatif::ProgressBar::hidden();
    let (cpu, crep) = grf(&run.counts, &cfg.ogm, &gcfg, Backend::Cpu, &pb).unwrap();
    let (gpu_l, grep) = grf(&run.counts, &cfg.ogm, &gcfg, gpu, &pb).unwrap();
    assert!(
        grep.tiles >= 49 && grep.observations > 1000,
        "local maps with data: {grep:?}"
    );
    let (cn, gn) = (crep.newton.unwrap(), grep.newton.unwrap());
    assert!(cn.converged && gn.converged, "{cn:?} {gn:?}");
    let scale = cpu
        .get("logodds")
        .unwrap()
        .iter()
        .fold(1.0f32, |m, v| m.max(v.abs()));
    for (name, tol) in [
        ("logodds", 1e-3 * scale),
        ("variance", 1e-3 * crep.sf2 as f32),
        ("probability", 1e-3),
        ("beam_probability", 1e-3),
    ] {
        let err = max_diff(cpu.get(name).unwrap(), gpu_l.get(name).unwrap());
        eprintln!("calibrated grf GPU vs CPU: max |Δ {name}| {err:.2e}");
        assert!(err <= tol, "{name}: GPU vs CPU {err} (tolerance {tol})");
    }
}
