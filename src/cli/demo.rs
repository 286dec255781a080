//! `fieldmap demo`: every method on simulated scenes and the real logs, with the baselines, the
//! seeds, the sweeps and the thesis's table 5.5 (`--full` for the long experiments).

use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use indicatif::ProgressBar;

use super::DemoArgs;
use super::config::{progress, resolve_backend};
use crate::evidence::Backend;
use crate::mapping::{SourceConfig, StaticConfig, run_static, write_static_outputs};
use crate::methods::static_map::StaticMethod;
use crate::methods::static_map::grf::GrfConfig;
use crate::{eval, output, sim};

/// The demo's parts: the default ones, or all with `--full`, or those of `--only`.
const DEMO_PARTS: [&str; 6] = [
    "static",
    "sweeps",
    "seeds",
    "dynamic",
    "table5_5",
    "detection",
];

pub(super) fn demo(a: DemoArgs) -> Result<()> {
    let t_all = Instant::now();
    let parts: Vec<String> = match (&a.only, a.full) {
        (Some(only), _) => {
            if let Some(bad) = only.iter().find(|p| !DEMO_PARTS.contains(&p.as_str())) {
                bail!(
                    "--only: unknown part `{bad}` (parts: {})",
                    DEMO_PARTS.join(", ")
                );
            }
            only.clone()
        }
        (None, true) => DEMO_PARTS.iter().map(|p| p.to_string()).collect(),
        (None, false) => vec!["static".into(), "dynamic".into()],
    };
    let part = |p: &str| parts.iter().any(|x| x == p);
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let backend = resolve_backend(a.backend, a.quiet)?;
    if part("static") || part("sweeps") {
        demo_static(&a, backend, part("sweeps"))?;
    }
    if part("seeds") {
        demo_seeds(&a.out.join("seeds"), backend, true)?;
    }
    if part("dynamic") || part("table5_5") {
        demo_dynamic(&a.out.join("dynamic"), backend, a.quiet, part("table5_5"))?;
    }
    if part("detection") {
        demo_detection(&a.out.join("detection"), backend, a.quiet)?;
    }
    if !a.full && a.only.is_none() {
        println!(
            "more: `fieldmap demo --full` adds the thesis's experiments (chapter 4's sweeps, ten \
             random layouts, Table 5.5, dynamic detection on ten scenes; about 20 minutes on 2 cores)"
        );
    }
    println!("demo total {:.2} s", t_all.elapsed().as_secs_f64());
    Ok(())
}

/// The static half: the thesis-like scene mapped by every calibrated method beside the baselines
/// (`ogm` unclamped and its σ = 1-cell blur) and "unknown = 0.5", scored against the truth; with
/// `full`, also the summed-evidence models of chapter 4 and the parameter sweeps.
fn demo_static(a: &DemoArgs, backend: Backend, full: bool) -> Result<()> {
    let sim_cfg = sim::SimConfig::default();
    let (scene, scans) = sim::simulate_static(&sim_cfg)?;
    let log = a.out.join("sim.log");
    sim::write_carmen_robotlaser(&log, &scans, sim_cfg.seed)?;
    sim::write_truth(&a.out, &scene)?;
    let g = scene.geometry;
    let mut cfg = StaticConfig::on_grid(&log, &g);
    // Count the fit's two scan parts once for all methods.
    cfg.count_fit_parts = true;
    let pb = progress(a.quiet, "ogm");
    let run = run_static(&cfg, backend, &pb)?;
    pb.finish_and_clear();
    anyhow::ensure!(
        run.layers.geometry.width == g.width && run.layers.geometry.height == g.height,
        "demo grid does not match the truth grid"
    );
    let truth_occ: Vec<f32> = scene.occupied.iter().map(|&o| o as u8 as f32).collect();
    let inside: Vec<f32> = scene.inside.iter().map(|&o| o as u8 as f32).collect();
    let observed = run
        .layers
        .get("observed")
        .expect("ogm writes observed")
        .to_vec();
    let half = vec![0.5f32; observed.len()];
    let prior = eval::eval_truth(&half, &observed, &truth_occ, &inside, 0.05)?;
    // AUC of the map's probability as a score for the true class, over the evaluation region.
    let region_auc = |p: &[f32]| {
        let (s, l): (Vec<f32>, Vec<bool>) = p
            .iter()
            .zip(&truth_occ)
            .zip(&inside)
            .filter(|(_, i)| **i > 0.0)
            .map(|((p, t), _)| (*p, *t > 0.5))
            .unzip();
        eval::auc(&s, &l)
    };
    let evidence_s =
        run.timings.survey_s + run.timings.setup_s + run.timings.prepare_s + run.timings.traverse_s;
    let mut rows = vec![(
        "unknown = 0.5".to_string(),
        prior.clone(),
        region_auc(&half),
        0.0,
    )];
    // The calibrated defaults (B.3b, hyperparameters fitted on the log), then the thesis's
    // summed-evidence models of chapter 4 for comparison.
    let baselines = {
        let f = |v: &[u32]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
        eval::baselines(
            &g,
            &f(&run.counts.hits),
            &f(&run.counts.misses),
            run.counts.weight,
            &cfg.ogm,
        )
    };
    for b in baselines.iter().filter(|b| b.name != "ogm") {
        let m = eval::eval_truth(&b.probability, &observed, &truth_occ, &inside, 0.05)?;
        rows.push((
            b.name.to_string(),
            m,
            region_auc(&b.probability),
            evidence_s,
        ));
    }
    let mut plans = vec![
        (StaticMethod::Ogm, false),
        (StaticMethod::MrfFilter, false),
        (StaticMethod::MrfPredict, false),
        (StaticMethod::Grf, false),
    ];
    if full {
        plans.extend([
            (StaticMethod::MrfFilter, true),
            (StaticMethod::MrfPredict, true),
            (StaticMethod::Grf, true),
        ]);
    }
    for (method, summed) in plans {
        let mut r = run.clone();
        let mut mcfg = cfg.clone();
        mcfg.method = method;
        let t = Instant::now();
        if summed {
            mcfg.mrf = crate::methods::static_map::mrf::MrfConfig::summed(method);
            mcfg.grf = GrfConfig::summed();
        } else {
            mcfg.mrf = crate::methods::static_map::mrf::MrfConfig::for_method(method);
        }
        let name = if summed {
            format!("{}-summed", method.name())
        } else {
            method.name().to_string()
        };
        let (layers, report) = crate::mapping::apply_method(
            method,
            &run.counts,
            run.fit_split.as_ref(),
            &mcfg,
            demo_backend(method, backend),
        )?;
        r.timings.method_s = t.elapsed().as_secs_f64();
        r.layers = layers;
        r.method_report = report;
        let p = r
            .layers
            .get("probability")
            .expect("every method writes probability");
        let m = eval::eval_truth(p, &observed, &truth_occ, &inside, 0.05)?;
        let auc = region_auc(p);
        let extra = serde_json::json!({ "demo": { "truth": m, "auc_truth": auc, "unknown_half": prior, "sim": &sim_cfg } });
        write_static_outputs(&a.out.join(&name), &mcfg, &mut r, extra)?;
        rows.push((name, m, auc, evidence_s + r.timings.method_s));
    }
    let sweeps = if full {
        demo_sweeps(
            &a.out.join("sweeps"),
            &run.counts,
            &cfg,
            backend,
            &observed,
            &truth_occ,
            &inside,
        )?
    } else {
        Vec::new()
    };
    let f = |v: Option<f64>| v.map_or("   –  ".to_string(), |v| format!("{v:.4}"));
    println!(
        "fieldmap demo: simulated static scene ({} scans × {} beams, {}×{} cells at {} m), backend {} ({})",
        scans.len(),
        sim_cfg.beams,
        g.width,
        g.height,
        g.resolution,
        run.backend,
        run.device
    );
    println!(
        "{:<14} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>8}",
        "method", "MSE obs", "MSE unobs", "acc obs", "acc unobs", "cover obs", "AUC", "time s"
    );
    for (name, m, auc, t) in &rows {
        println!(
            "{:<14} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>8.4}",
            name,
            f(m.mse_observed),
            f(m.mse_unobserved),
            f(m.accuracy_observed),
            f(m.accuracy_unobserved),
            f(m.coverage_observed),
            f(*auc),
            t
        );
    }
    if full {
        println!(
            "parameter sweeps (MSE on observed / unobserved cells; panels in {}):",
            a.out.join("sweeps").display()
        );
    }
    for (name, rows) in &sweeps {
        let cells: Vec<String> = rows
            .iter()
            .map(|(v, o, u)| format!("{v}: {o:.4}/{u:.4}"))
            .collect();
        println!("  {name:<18} {}", cells.join("  "));
    }
    println!(
        "cells in the evaluation region: {} observed, {} unobserved; times include evidence ({:.4} s); outputs in {}",
        prior.cells_observed,
        prior.cells_unobserved,
        evidence_s,
        a.out.display(),
    );
    Ok(())
}

/// Dynamic detection on five random layouts × slow and fast rates with people walking (the test
/// `hmm_finds_what_moves_on_ten_random_scenes`): writes `detection/table.md`, each case's scene
/// and map; prints the table.
fn demo_detection(dir: &Path, backend: Backend, quiet: bool) -> Result<()> {
    use crate::dynamic_mapping::detection;
    let pb = progress(quiet, "detection");
    let rows = detection::detection_table(backend, dir, &pb)?;
    pb.finish_and_clear();
    let md = detection::detection_markdown(&rows);
    output::atomic::write_atomic_bytes(&dir.join("table.md"), md.as_bytes())?;
    println!(
        "dynamic detection (hmm) on random layouts, {} laps, {} people walking; precision with a \
         one-cell tolerance at object faces (strict: counted wrong):\n{md}",
        detection::DETECTION_LAPS,
        detection::DETECTION_PEOPLE
    );
    Ok(())
}

/// The ten random layouts of the static claims (the seeds of the test
/// `calibrated_prediction_beats_the_grid_on_ten_random_layouts`): each simulated, mapped on its
/// truth's grid with the defaults (hyperparameters fitted) and scored against the truth. Writes
/// `seeds/table.md` and each seed's scene and maps; prints the table.
fn demo_seeds(dir: &Path, backend: Backend, full: bool) -> Result<()> {
    const SEEDS: [u64; 10] = [1, 2, 3, 4, 5, 6, 7, 8, 9, 10];
    let mut methods = vec![StaticMethod::Ogm, StaticMethod::MrfPredict];
    if full {
        methods.extend([StaticMethod::MrfFilter, StaticMethod::Grf]);
    }
    let mut table = String::from(
        "| seed | grid | range (m) | observed / unobserved cells | method | MSE observed | MSE unobserved | time (s) |\n|---|---|---|---|---|---|---|---|\n",
    );
    for seed in SEEDS {
        let sim_cfg = sim::SimConfig {
            seed,
            layout: sim::Layout::Random,
            ..sim::SimConfig::default()
        };
        let (scene, scans) = sim::simulate_static(&sim_cfg)?;
        let sd = dir.join(format!("seed{seed}"));
        std::fs::create_dir_all(&sd).with_context(|| format!("creating {}", sd.display()))?;
        let log = sd.join("sim.log");
        sim::write_carmen_robotlaser(&log, &scans, seed)?;
        sim::write_truth(&sd, &scene)?;
        let g = scene.geometry;
        let mut cfg = StaticConfig::on_grid(&log, &g);
        cfg.count_fit_parts = true;
        let run = run_static(&cfg, Backend::Cpu, &ProgressBar::hidden())?;
        let truth: Vec<f32> = scene.occupied.iter().map(|&o| o as u8 as f32).collect();
        let inside: Vec<f32> = scene.inside.iter().map(|&o| o as u8 as f32).collect();
        let observed = run.layers.get("observed").expect("ogm writes observed");
        let range = scans.first().and_then(|s| s.sensor_max).unwrap_or(0.0);
        for &method in &methods {
            let mut mcfg = cfg.clone();
            mcfg.method = method;
            mcfg.mrf = crate::methods::static_map::mrf::MrfConfig::for_method(method);
            let t = Instant::now();
            let (layers, report) = crate::mapping::apply_method(
                method,
                &run.counts,
                run.fit_split.as_ref(),
                &mcfg,
                demo_backend(method, backend),
            )?;
            let secs = t.elapsed().as_secs_f64();
            let m = eval::eval_truth(
                layers.get("probability").expect("probability"),
                observed,
                &truth,
                &inside,
                0.05,
            )?;
            let mut r = run.clone();
            r.layers = layers;
            r.method_report = report;
            let extra = serde_json::json!({ "demo_seed": { "seed": seed, "truth": m } });
            write_static_outputs(&sd.join(method.name()), &mcfg, &mut r, extra)?;
            let _ = writeln!(
                table,
                "| {seed} | {}×{} | {range} | {} / {} | {} | {:.4} | {:.4} | {secs:.1} |",
                g.width,
                g.height,
                m.cells_observed,
                m.cells_unobserved,
                method.name(),
                m.mse_observed.unwrap_or(f64::NAN),
                m.mse_unobserved.unwrap_or(f64::NAN),
            );
        }
    }
    output::atomic::write_atomic_bytes(&dir.join("table.md"), table.as_bytes())?;
    println!(
        "random layouts (MSE against the truth; {}):",
        dir.join("table.md").display()
    );
    print!("{table}");
    Ok(())
}

/// The dynamic half of the demo: the simulated dynamic scene (100 laps, one step per lap), `map
/// dynamic --method hmm` on it, its previews (the thesis's Figs 5.4–5.6 and 5.19: observations,
/// p01/p10, expected duration, class) and the HMM row of Table 5.5 against the truth.
fn demo_dynamic(dir: &Path, backend: Backend, quiet: bool, table_5_5: bool) -> Result<()> {
    use crate::methods::dynamic::{DynamicConfig, DynamicMethod, hmm, sequence::Step};
    let cfg = sim::DynamicConfig::default();
    let (scene, scans) = sim::simulate_dynamic(&cfg)?;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let log = dir.join("sim.log");
    sim::write_carmen_robotlaser(&log, &scans, cfg.sim.seed)?;
    sim::write_dynamic_truth(dir, &scene, &cfg)?;
    let g = scene.base.geometry;
    let dcfg = DynamicConfig {
        source: SourceConfig::on_grid(&log, &g),
        method: DynamicMethod::Hmm,
        step: Step::Scans(sim::scans_per_lap(&cfg)),
        hmm: hmm::HmmConfig::default(),
        emission: crate::methods::dynamic::emission::EmissionChoice::Auto,
        codes_budget_bytes: None,
        mrf: Default::default(),
        grf: Default::default(),
    };
    let pb = progress(quiet, "hmm");
    let t = Instant::now();
    let run = crate::dynamic_mapping::run_dynamic(&dcfg, backend, &pb)?;
    let secs = t.elapsed().as_secs_f64();
    pb.finish_and_clear();
    let truth = sim::read_dynamic_truth(dir)?;
    let m = eval::eval_dynamic(&run.layers, &truth, DEMO_WELL_OBSERVED)?;
    let extra = serde_json::json!({ "demo": { "truth": m } });
    crate::dynamic_mapping::write_dynamic_outputs(&dir.join("hmm"), &dcfg, &run, backend, extra)?;
    let f = |v: Option<f64>| v.map_or("  –  ".to_string(), |v| format!("{v:.4}"));
    println!(
        "dynamic scene: {} laps × {} scans, objects switching by known Markov chains; one step per lap; \
         cells observed in ≥ {DEMO_WELL_OBSERVED} steps: {}",
        cfg.sim.laps,
        sim::scans_per_lap(&cfg),
        m.well_observed
    );
    println!(
        "{:<6} {:>12} {:>12} {:>16} {:>18} {:>9} {:>8}",
        "method",
        "MAE p01 dyn",
        "MAE p10 dyn",
        "MAE p01 st.free",
        "MAE p10 st.occ",
        "accuracy",
        "time s"
    );
    println!(
        "{:<6} {:>12} {:>12} {:>16} {:>18} {:>9.4} {:>8.3}",
        "hmm",
        f(m.mae_p01_dynamic),
        f(m.mae_p10_dynamic),
        f(m.mae_p01_static_free),
        f(m.mae_p10_static_occupied),
        m.accuracy,
        secs
    );
    println!(
        "confusion (rows truth, columns estimate: unobserved, static free, static occupied, dynamic):"
    );
    for (name, row) in hmm::class::NAMES.iter().zip(&m.confusion).skip(1) {
        println!("  {name:<16} {row:?}");
    }
    println!(
        "  ({} cells never observed, {} observed in fewer steps); EM {} cells, {:.1} iterations on average",
        m.unobserved, m.sparsely_observed, run.em.cells_estimated, run.em.iterations_mean
    );
    if !table_5_5 {
        return Ok(());
    }
    demo_table_5_5(
        &dir.join("table5_5"),
        run.sequences
            .as_ref()
            .expect("run_dynamic keeps the sequences"),
        &run.emission,
        &truth,
        &dcfg,
        backend,
        quiet,
    )
}

/// Table 5.5 of the thesis on the dynamic scene: `hmm`, `hmm-mrf` and `hmm-grf` on the same
/// sequences with 30 % of the well-observed dynamic cells hidden, scored per group of cells;
/// optimisation traces of selected cells (Tables 5.1–5.3, Figs 5.7–5.12) and the parameter maps.
fn demo_table_5_5(
    dir: &Path,
    seqs: &crate::methods::dynamic::sequence::Sequences,
    emission: &crate::methods::dynamic::emission::EmissionReport,
    truth: &crate::grid::LayerSet,
    base: &crate::methods::dynamic::DynamicConfig,
    backend: Backend,
    quiet: bool,
) -> Result<()> {
    use crate::dynamic_mapping::experiment;
    use crate::methods::dynamic::DynamicMethod;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let pb = progress(quiet, "table 5.5");
    // The priors' M-steps are f64 (hmm-mrf's kernels, the GRF update): on lavapipe the CPU
    // reference is several times faster, so they run there; a real GPU keeps them.
    let backend_for = |m: DynamicMethod| match backend {
        Backend::Gpu(g)
            if m != DynamicMethod::Hmm && g.info.device_type == wgpu::DeviceType::Cpu =>
        {
            Backend::Cpu
        }
        b => b,
    };
    let x = experiment::run(seqs, emission, truth, base, &backend_for, dir, &pb)?;
    pb.finish_and_clear();
    crate::output::report::write_json(&dir.join("experiment.json"), &serde_json::to_value(&x)?)?;
    println!(
        "Table 5.5 (dynamic scene, {} well-observed dynamic cells hidden; MAE of p01 on static free, \
         p10 on static occupied cells, p01/p10 on dynamic ones; acc = class accuracy):",
        x.hidden_cells
    );
    println!(
        "{:<14} {:>22} {:>22} {:>14} {:>28} {:>18} {:>8}",
        "method",
        "observed ≥20 fr/occ acc",
        "sparse 1–19 fr/occ acc",
        "unobs. acc",
        "hidden dyn p01/p10 %dyn",
        "obs. prec (strict)",
        "time s"
    );
    let f = |v: Option<f64>| v.map_or("–".to_string(), |v| format!("{v:.3}"));
    for r in &x.rows {
        let acc = |m: &crate::eval::DynamicMetrics| {
            if m.well_observed == 0 {
                "–".to_string()
            } else {
                format!("{:.3}", m.accuracy)
            }
        };
        let dyn_share = r.hidden.recall[crate::methods::dynamic::hmm::class::DYNAMIC as usize]
            .map_or("–".into(), |v| format!("{:.0}%", 100.0 * v));
        println!(
            "{:<14} {:>22} {:>22} {:>14} {:>28} {:>18} {:>8.2}",
            r.label,
            format!(
                "{}/{} {}",
                f(r.observed.mae_p01_static_free),
                f(r.observed.mae_p10_static_occupied),
                acc(&r.observed)
            ),
            format!(
                "{}/{} {}",
                f(r.sparse.mae_p01_static_free),
                f(r.sparse.mae_p10_static_occupied),
                acc(&r.sparse)
            ),
            acc(&r.unobserved),
            format!(
                "{}/{} {}",
                f(r.hidden.mae_p01_dynamic),
                f(r.hidden.mae_p10_dynamic),
                dyn_share
            ),
            format!(
                "{} ({})",
                f(r.detection.precision),
                f(r.detection.precision_strict)
            ),
            r.seconds
        );
    }
    println!(
        "  (hidden cells called static would err by {:.3}/{:.3}; hmm has no estimate there)",
        x.hidden_static_guess[0], x.hidden_static_guess[1]
    );
    println!(
        "traced cells (Tables 5.1–5.3: steps seen free / occupied / not observed; final p01, p10):"
    );
    for t in &x.traces {
        let last = |v: &Vec<[f64; 4]>| {
            v.last()
                .map_or("–".into(), |r| format!("{:.3}/{:.3}", r[0], r[1]))
        };
        println!(
            "  {:<24} cell ({:>3},{:>3}) {:>3} {:>3} {:>3}   truth {:.3}/{:.3}  hmm {}  hmm-mrf {}",
            t.label,
            t.col,
            t.row,
            t.symbols[0],
            t.symbols[1],
            t.symbols[2],
            t.truth[0],
            t.truth[1],
            last(&t.hmm),
            last(&t.hmm_mrf)
        );
    }
    println!(
        "  (traces_parameters.png, traces_derivatives.png, parameter_maps.png in {})",
        dir.display()
    );
    Ok(())
}

/// Steps a cell must be observed in to count as well observed in the demo's scores.
const DEMO_WELL_OBSERVED: u32 = 20;

/// The backend the demo runs `method` on: `grf` on the CPU when the GPU is lavapipe, whose f64
/// arithmetic (the GRF kernel's) is emulated and far slower than the CPU reference; a real GPU
/// keeps it.
fn demo_backend(method: StaticMethod, backend: Backend) -> Backend {
    match backend {
        Backend::Gpu(g)
            if method == StaticMethod::Grf && g.info.device_type == wgpu::DeviceType::Cpu =>
        {
            Backend::Cpu
        }
        b => b,
    }
}

/// The label of one panel of a sweep's PNG: the method and the swept value.
fn sweep_label(sweep: &str, value: &str) -> String {
    match sweep {
        "mrf_filter_j" => format!("mrf-filter J = {value}"),
        "mrf_filter_sigma2" => format!("mrf-filter sigma2 = {value}"),
        "mrf_predict_sigma2" => format!("mrf-predict sigma2 = {value}"),
        "grf_kernel" => format!("grf kernel {value}"),
        "grf_ell_se" => format!("grf se ell = {value}"),
        "grf_ell_wendland" => format!("grf wendland ell = {value}"),
        other => format!("{other} {value}"),
    }
}

/// One parameter sweep: `(setting, MSE observed, MSE unobserved)` per setting.
type Sweep = (&'static str, Vec<(String, f64, f64)>);

/// The thesis's parameter sweeps on the simulated scene: `mrf-filter` over the coupling J (σ² = 1)
/// and over σ² (J = 0.1), `mrf-predict` over σ² (J = 1) (Figs 4.10–4.12); `grf` over the covariance
/// function (Fig. 4.14) and over ℓ ∈ {0.5, 1, 2, 3, 5}·r (Fig. 4.16). Each sweep is written as a PNG
/// panel (one map per setting, left to right) and returned as a table.
fn demo_sweeps(
    dir: &Path,
    counts: &crate::evidence::Counts,
    cfg: &StaticConfig,
    backend: Backend,
    observed: &[f32],
    truth: &[f32],
    inside: &[f32],
) -> Result<Vec<Sweep>> {
    use crate::methods::static_map::grf::GrfKernel;
    use crate::methods::static_map::mrf::MrfConfig;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let with = |method: StaticMethod, f: &dyn Fn(&mut StaticConfig)| {
        // The thesis's sweeps: its summed evidence (chapter 4).
        let mut c = cfg.clone();
        c.method = method;
        c.mrf = MrfConfig::summed(method);
        c.grf = GrfConfig::summed();
        f(&mut c);
        c
    };
    let sigmas = [0.1, 0.5, 1.0, 2.0, 5.0, 10.0];
    let r = counts.geometry.resolution;
    let plans: Vec<(&'static str, Vec<(String, StaticConfig)>)> = vec![
        (
            "mrf_filter_j",
            [0.01, 0.03, 0.1, 0.3, 1.0, 3.0]
                .iter()
                .map(|&v| {
                    (
                        format!("{v}"),
                        with(StaticMethod::MrfFilter, &|c| c.mrf.j = v),
                    )
                })
                .collect(),
        ),
        (
            "mrf_filter_sigma2",
            sigmas
                .iter()
                .map(|&v| {
                    (
                        format!("{v}"),
                        with(StaticMethod::MrfFilter, &|c| c.mrf.sigma2 = v),
                    )
                })
                .collect(),
        ),
        (
            "mrf_predict_sigma2",
            sigmas
                .iter()
                .map(|&v| {
                    (
                        format!("{v}"),
                        with(StaticMethod::MrfPredict, &|c| c.mrf.sigma2 = v),
                    )
                })
                .collect(),
        ),
        (
            "grf_kernel",
            [
                GrfKernel::Se,
                GrfKernel::Ou,
                GrfKernel::Wendland,
                GrfKernel::TensorTriangle,
                GrfKernel::Triangle,
            ]
            .iter()
            .map(|&k| {
                // ℓ = 3r for every kernel: the compact ones need a support of a few cells.
                let c = with(StaticMethod::Grf, &|c| {
                    c.grf.kernel = k;
                    c.grf.ell = Some(3.0 * r);
                });
                (format!("{k:?}"), c)
            })
            .collect(),
        ),
        // Fig. 4.16's ℓ sweep (SE), and the support radius of the default Wendland kernel.
        (
            "grf_ell_se",
            [0.5, 1.0, 2.0, 3.0, 5.0]
                .iter()
                .map(|&v| {
                    let c = with(StaticMethod::Grf, &|c| {
                        c.grf.kernel = GrfKernel::Se;
                        c.grf.ell = Some(v * r);
                    });
                    (format!("{v}r"), c)
                })
                .collect(),
        ),
        (
            "grf_ell_wendland",
            [2.0, 3.0, 4.0, 5.0, 7.0]
                .iter()
                .map(|&v| {
                    let c = with(StaticMethod::Grf, &|c| {
                        c.grf.kernel = GrfKernel::Wendland;
                        c.grf.ell = Some(v * r);
                    });
                    (format!("{v}r"), c)
                })
                .collect(),
        ),
    ];
    let mut out = Vec::new();
    for (name, settings) in plans {
        let mut maps = Vec::new();
        let mut rows = Vec::new();
        let mut labels = Vec::new();
        for (label, c) in settings {
            let b = demo_backend(c.method, backend);
            let (layers, _) = crate::mapping::apply_method(c.method, counts, None, &c, b)?;
            let p = layers
                .get("probability")
                .expect("every method writes probability")
                .to_vec();
            let m = eval::eval_truth(&p, observed, truth, inside, 0.05)?;
            labels.push(sweep_label(name, &label));
            rows.push((
                label,
                m.mse_observed.unwrap_or(f64::NAN),
                m.mse_unobserved.unwrap_or(f64::NAN),
            ));
            maps.push(p);
        }
        let refs: Vec<&[f32]> = maps.iter().map(|m| m.as_slice()).collect();
        output::png::write_panel_png(
            &dir.join(format!("{name}.png")),
            &counts.geometry,
            &refs,
            &labels,
            refs.len(),
        )?;
        out.push((name, rows));
    }
    Ok(out)
}
