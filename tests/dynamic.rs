//! The dynamic map end to end on the simulated dynamic scene (door, boxes and furniture switching by
//! known Markov chains, one step per lap): the claims the README makes about `hmm`, measured.

use fieldmap::dynamic_mapping::run_dynamic;
use fieldmap::evidence::Backend;
use fieldmap::mapping::SourceConfig;
use fieldmap::methods::dynamic::hmm::{HmmConfig, class};
use fieldmap::methods::dynamic::sequence::Step;
use fieldmap::methods::dynamic::{DynamicConfig, DynamicMethod};
use fieldmap::{eval, sim};
use kernels_ref::types::hmm_code;

/// Simulate 100 laps, map with one step per lap, on the truth's grid.
type Run = (
    fieldmap::methods::dynamic::DynamicRun,
    sim::DynamicScene,
    sim::DynamicTruth,
);

fn dynamic_run(backend: Backend) -> Run {
    dynamic_run_with(backend, DynamicMethod::Hmm, None)
}

/// With the emission and the prior share of dynamic cells given: banded runs fit both on their
/// first band, so only then are they the whole run's cell for cell.
fn dynamic_run_budget(backend: Backend, codes_budget_bytes: Option<u64>) -> Run {
    let fixed = (
        fieldmap::methods::dynamic::emission::EmissionChoice::Fixed(Default::default()),
        Some(0.01),
    );
    dynamic_run_cfg(
        backend,
        DynamicMethod::Hmm,
        codes_budget_bytes,
        Some(fixed),
        None,
    )
}

/// `hmm` without the rate prior (maximum likelihood, the thesis's Algorithm 4): the baseline the
/// spatial priors are measured against in the thesis's sparse-cell experiment.
fn dynamic_run_ml(backend: Backend) -> Run {
    dynamic_run_cfg(backend, DynamicMethod::Hmm, None, None, Some((1.0, 1.0)))
}

fn dynamic_run_with(
    backend: Backend,
    method: DynamicMethod,
    codes_budget_bytes: Option<u64>,
) -> Run {
    dynamic_run_cfg(backend, method, codes_budget_bytes, None, None)
}

fn dynamic_run_cfg(
    backend: Backend,
    method: DynamicMethod,
    codes_budget_bytes: Option<u64>,
    fixed: Option<(
        fieldmap::methods::dynamic::emission::EmissionChoice,
        Option<f64>,
    )>,
    rate_prior: Option<(f64, f64)>,
) -> Run {
    let dir = tempfile::tempdir().unwrap();
    let cfg = sim::DynamicConfig::default();
    let (scene, scans) = sim::simulate_dynamic(&cfg).unwrap();
    let log = dir.path().join("sim.log");
    sim::write_carmen_robotlaser(&log, &scans, cfg.sim.seed).unwrap();
    let g = scene.base.geometry;
    let dcfg = DynamicConfig {
        source: SourceConfig::on_grid(&log, &g),
        method,
        step: Step::Scans(sim::scans_per_lap(&cfg)),
        hmm: HmmConfig {
            prior_dynamic: fixed.and_then(|f| f.1),
            rate_prior: rate_prior.unwrap_or(HmmConfig::default().rate_prior),
            ..HmmConfig::default()
        },
        emission: fixed.map_or(
            fieldmap::methods::dynamic::emission::EmissionChoice::Auto,
            |f| f.0,
        ),
        codes_budget_bytes,
        mrf: Default::default(),
        grf: Default::default(),
    };
    let run = run_dynamic(&dcfg, backend, &indicatif::ProgressBar::hidden()).unwrap();
    let truth = sim::dynamic_truth(&scene);
    (run, scene, truth)
}

fn truth_layers(t: &sim::DynamicTruth, scene: &sim::DynamicScene) -> fieldmap::grid::LayerSet {
    let mut set = fieldmap::grid::LayerSet::new(t.geometry);
    set.push("p01", t.p01.clone());
    set.push("p10", t.p10.clone());
    set.push("class", t.class.iter().map(|&c| c as f32).collect());
    set.push(
        "inside",
        scene.base.inside.iter().map(|&b| b as u8 as f32).collect(),
    );
    set
}

#[test]
fn hmm_classifies_doors_and_boxes_dynamic_and_walls_static() {
    let (run, scene, truth) = dynamic_run(Backend::Cpu);
    assert_eq!(run.steps.n_steps, 100);
    let m = eval::eval_dynamic(&run.layers, &truth_layers(&truth, &scene), 20).unwrap();
    eprintln!("{m:#?}");
    eprintln!("EM: {:?}", run.em);
    let est = run.layers.get("class").unwrap();
    let g = scene.base.geometry;
    // Every object: most of the cells that were seen in both states (≥ 5 steps each) classified
    // dynamic, and their parameters near the truth. (A cell behind the object's front face is seen
    // only when the object is absent, so only as free: no method can tell its dynamics from its data.)
    let (seen_occ, seen_free) = (
        run.layers.get("steps_occupied").unwrap(),
        run.layers.get("steps_free").unwrap(),
    );
    // Steps that saw the cell occupied (0) / free (1) by a likelihood ratio above 10.
    let count = |i: usize, state: u32| {
        (if state == 1 {
            seen_occ[i]
        } else {
            seen_free[i]
        }) as usize
    };
    let (p01, p10) = (
        run.layers.get("p01").unwrap(),
        run.layers.get("p10").unwrap(),
    );
    let (mut err01, mut err10, mut n_err) = (0.0f64, 0.0f64, 0usize);
    for o in &scene.objects {
        let cells: Vec<usize> = o
            .cells
            .cells()
            .map(|(c, k)| g.index(c, k))
            .filter(|&i| count(i, 0) >= 5 && count(i, 1) >= 5)
            .collect();
        let dynamic = cells
            .iter()
            .filter(|&&i| est[i] as u8 == class::DYNAMIC)
            .count();
        let e01 = cells
            .iter()
            .map(|&i| (p01[i] as f64 - o.p01).abs())
            .sum::<f64>()
            / cells.len().max(1) as f64;
        let e10 = cells
            .iter()
            .map(|&i| (p10[i] as f64 - o.p10).abs())
            .sum::<f64>()
            / cells.len().max(1) as f64;
        eprintln!(
            "{}: {dynamic} of {} cells seen in both states are dynamic; MAE p01 {e01:.3}, p10 {e10:.3} \
             (truth {}, {})",
            o.name,
            cells.len(),
            o.p01,
            o.p10
        );
        assert!(!cells.is_empty(), "{}: never seen in both states", o.name);
        // Doors and boxes must be dynamic. The furniture's rates (0.05/0.05: expected duration 20
        // steps) sit at the default threshold D_th = 19.8 steps, and in 100 laps its history has
        // only a few switches: reported, not asserted.
        if o.kind != "furniture" {
            assert!(
                dynamic * 4 >= cells.len() * 3,
                "{}: only {dynamic} of {} cells dynamic",
                o.name,
                cells.len()
            );
            err01 += e01 * cells.len() as f64;
            err10 += e10 * cells.len() as f64;
            n_err += cells.len();
        }
    }
    let (e01, e10) = (err01 / n_err as f64, err10 / n_err as f64);
    eprintln!("doors and boxes, cells seen in both states: MAE p01 {e01:.3}, p10 {e10:.3}");
    assert!(
        e01 < 0.1 && e10 < 0.2,
        "dynamic-cell parameter errors {e01}, {e10}"
    );
    // Walls and static boxes seen as occupied (in ≥ 20 steps) must be static occupied, not dynamic;
    // free space seen in ≥ 20 steps static free.
    let tc = &truth.class;
    let share = |want_truth: u8, want: u8, code: u32| {
        let cells: Vec<usize> = (0..tc.len())
            .filter(|&i| scene.base.inside[i] && tc[i] == want_truth && count(i, code) >= 20)
            .collect();
        cells.iter().filter(|&&i| est[i] as u8 == want).count() as f64 / cells.len().max(1) as f64
    };
    let walls = share(class::STATIC_OCCUPIED, class::STATIC_OCCUPIED, 1);
    let free = share(class::STATIC_FREE, class::STATIC_FREE, 0);
    eprintln!("walls seen occupied: {walls:.3} static occupied; free space: {free:.3} static free");
    assert!(walls > 0.9, "walls static occupied: {walls}");
    assert!(free > 0.9, "free space static free: {free}");
}

/// Cells × steps past the memory budget are processed in bands of rows, each from its own pass over
/// the log: the result must be the whole run's, cell for cell.
#[test]
fn hmm_in_bands_of_rows_equals_the_whole_run() {
    let (whole, _, _) = dynamic_run_budget(Backend::Cpu, None);
    // 100 steps × 100 cells a row = 2.5 kB of codes a row: 64 kB gives bands of 26 rows.
    let (banded, _, _) = dynamic_run_budget(Backend::Cpu, Some(64 << 10));
    assert_eq!(whole.bands, 1);
    assert!(banded.bands >= 4, "{} bands", banded.bands);
    for (w, b) in whole.layers.layers.iter().zip(&banded.layers.layers) {
        assert_eq!(w.name, b.name);
        let same = w
            .data
            .iter()
            .zip(&b.data)
            .all(|(x, y)| x == y || (x.is_nan() && y.is_nan()));
        assert!(
            same,
            "layer {} differs between banded and whole runs",
            w.name
        );
    }
    assert_eq!(whole.em.cells_estimated, banded.em.cells_estimated);
}

#[test]
fn hmm_on_the_gpu_matches_the_cpu_on_the_dynamic_scene() {
    let gpu = crate::common::gpu();
    let (cpu, _, _) = dynamic_run(Backend::Cpu);
    let (gpu, _, _) = dynamic_run(Backend::Gpu(gpu));
    let (c, g) = (
        cpu.layers.get("class").unwrap(),
        gpu.layers.get("class").unwrap(),
    );
    let differ = c.iter().zip(g).filter(|(a, b)| a != b).count();
    eprintln!("{differ} of {} cells change class", c.len());
    assert!(
        differ * 1000 <= c.len(),
        "{differ} of {} cells change class",
        c.len()
    );
    let (a, b) = (
        cpu.layers.get("p01").unwrap(),
        gpu.layers.get("p01").unwrap(),
    );
    let far = a
        .iter()
        .zip(b)
        .filter(|(x, y)| !x.is_nan() && (*x - *y).abs() > 1e-2)
        .count();
    assert!(
        far * 100 <= a.len(),
        "{far} cells' p01 differ by more than 0.01"
    );
}

/// `hmm-mrf` against `hmm` on the simulated dynamic scene: on sparsely observed cells (1–19 of 100
/// steps) the prior's pooling must lower the parameter error; unobserved cells get predictions.
#[test]
///
/// Against `hmm` by maximum likelihood, as in the thesis: with its default Beta rate prior `hmm`
/// itself scores 0.135 on these sparse cells (measured; hmm-mrf 0.31, hmm-grf 0.16), so the rate
/// prior, not the spatial one, is what sparse cells need most here.
fn hmm_mrf_lowers_the_error_of_sparsely_observed_cells() {
    let (hmm, scene, truth) = dynamic_run_ml(Backend::Cpu);
    let (mrf, _, _) = dynamic_run_with(Backend::Cpu, DynamicMethod::HmmMrf, None);
    let posterior = &mrf.mrf[0].log_posterior;
    eprintln!(
        "hmm-mrf: {} EM iterations, log posterior {:?}",
        posterior.len(),
        &posterior[..posterior.len().min(5)]
    );
    assert!(
        posterior
            .windows(2)
            .all(|w| w[1] >= w[0] - 1e-9 * w[0].abs()),
        "the log posterior must not decrease: {posterior:?}"
    );
    let t = truth_layers(&truth, &scene);
    let score = |layers: &fieldmap::grid::LayerSet, lo, hi| {
        eval::eval_dynamic_between(layers, &t, lo, hi).unwrap()
    };
    for (name, lo, hi) in [
        ("sparse (1–19 steps)", 1, 20),
        ("well observed (≥ 20)", 20, u32::MAX),
        ("unobserved", 0, 1),
    ] {
        let (a, b) = (score(&hmm.layers, lo, hi), score(&mrf.layers, lo, hi));
        eprintln!(
            "{name}: hmm cells {} p01 free {:?} p10 occ {:?} dyn {:?}/{:?} acc {:.3}; hmm-mrf cells {} p01 free {:?} p10 occ {:?} dyn {:?}/{:?} acc {:.3}",
            a.well_observed,
            a.mae_p01_static_free,
            a.mae_p10_static_occupied,
            a.mae_p01_dynamic,
            a.mae_p10_dynamic,
            a.accuracy,
            b.well_observed,
            b.mae_p01_static_free,
            b.mae_p10_static_occupied,
            b.mae_p01_dynamic,
            b.mae_p10_dynamic,
            b.accuracy
        );
    }
    let (a, b) = (score(&hmm.layers, 1, 20), score(&mrf.layers, 1, 20));
    let mean = |m: &fieldmap::eval::DynamicMetrics| {
        [m.mae_p01_static_free, m.mae_p10_static_occupied]
            .iter()
            .flatten()
            .sum::<f64>()
    };
    assert!(
        mean(&b) < mean(&a),
        "sparse cells: hmm-mrf {} vs hmm {}",
        mean(&b),
        mean(&a)
    );
    let unobserved = score(&mrf.layers, 0, 1);
    assert!(
        unobserved.well_observed > 0,
        "unobserved cells get predictions"
    );
    assert!(
        unobserved.accuracy > 0.8,
        "predicted classes of unobserved cells: {}",
        unobserved.accuracy
    );
}

/// `hmm-grf` against `hmm` on the simulated dynamic scene: on sparsely observed cells (1–19 of 100
/// steps, the same definition as for `hmm-mrf`) the GRF step must lower the parameter error, and
/// never-observed cells must get finite predictions with finite positive posterior variances.
#[test]
fn hmm_grf_lowers_the_error_of_sparsely_observed_cells_and_predicts_unobserved_ones() {
    use fieldmap::methods::dynamic::hmm_grf::{U_VAR, V_VAR};
    let t0 = std::time::Instant::now();
    let (hmm, scene, truth) = dynamic_run_ml(Backend::Cpu);
    let hmm_s = t0.elapsed().as_secs_f64();
    let t0 = std::time::Instant::now();
    let (grf, _, _) = dynamic_run_with(Backend::Cpu, DynamicMethod::HmmGrf, None);
    let grf_s = t0.elapsed().as_secs_f64();
    let r = &grf.grf[0];
    eprintln!(
        "hmm-grf: EM {:.2} s, counts {:.2} s, GRF u {:.2} s / v {:.2} s ({} / {} training cells, \
         μ₀ {:.2} / {:.2}, s_f² {:.2} / {:.2}, median σ² {:.3} / {:.3}, {} tiles of {}), total {:.2} s; \
         whole runs (with sequences): hmm {hmm_s:.2} s, hmm-grf {grf_s:.2} s",
        r.em_s,
        r.counts_s,
        r.u.seconds,
        r.v.seconds,
        r.u.training,
        r.v.training,
        r.u.mu0,
        r.v.mu0,
        r.u.sf2,
        r.v.sf2,
        r.u.noise_median,
        r.v.noise_median,
        r.u.grf.tiles,
        r.u.grf.tile,
        r.seconds
    );
    let t = truth_layers(&truth, &scene);
    let score = |layers: &fieldmap::grid::LayerSet, lo, hi| {
        eval::eval_dynamic_between(layers, &t, lo, hi).unwrap()
    };
    for (name, lo, hi) in [
        ("sparse (1–19 steps)", 1, 20),
        ("well observed (≥ 20)", 20, u32::MAX),
        ("unobserved", 0, 1),
    ] {
        let (a, b) = (score(&hmm.layers, lo, hi), score(&grf.layers, lo, hi));
        eprintln!(
            "{name}: hmm cells {} p01 free {:?} p10 occ {:?} dyn {:?}/{:?} acc {:.3}; hmm-grf cells {} p01 free {:?} p10 occ {:?} dyn {:?}/{:?} acc {:.3}",
            a.well_observed,
            a.mae_p01_static_free,
            a.mae_p10_static_occupied,
            a.mae_p01_dynamic,
            a.mae_p10_dynamic,
            a.accuracy,
            b.well_observed,
            b.mae_p01_static_free,
            b.mae_p10_static_occupied,
            b.mae_p01_dynamic,
            b.mae_p10_dynamic,
            b.accuracy
        );
    }
    let (a, b) = (score(&hmm.layers, 1, 20), score(&grf.layers, 1, 20));
    let sum = |m: &fieldmap::eval::DynamicMetrics| {
        [m.mae_p01_static_free, m.mae_p10_static_occupied]
            .iter()
            .flatten()
            .sum::<f64>()
    };
    // Against maximum-likelihood hmm (the thesis's comparison; see the hmm-mrf test for the
    // default MAP hmm).
    assert!(
        sum(&b) < 0.7 * sum(&a),
        "sparse cells: hmm-grf {} vs hmm {}",
        sum(&b),
        sum(&a)
    );
    let p10 = b.mae_p10_static_occupied.unwrap();
    assert!(p10 < 0.5, "sparse cells' p10 on static occupied: {p10}");
    assert!(
        b.accuracy > a.accuracy - 0.01,
        "sparse cells' class accuracy: hmm-grf {} vs hmm {}",
        b.accuracy,
        a.accuracy
    );
    // Unobserved cells: predictions everywhere, finite, with 0 < variance ≤ about s_f².
    let obs = grf.layers.get("observations").unwrap();
    let unobserved: Vec<usize> = (0..obs.len()).filter(|&i| obs[i] == 0.0).collect();
    assert!(!unobserved.is_empty());
    for name in ["p01", "p10"] {
        let p = grf.layers.get(name).unwrap();
        assert!(
            unobserved
                .iter()
                .all(|&i| p[i].is_finite() && p[i] > 0.0 && p[i] < 1.0),
            "{name} of unobserved cells"
        );
    }
    for (name, sf2) in [(U_VAR, r.u.sf2), (V_VAR, r.v.sf2)] {
        let v = grf.layers.get(name).unwrap();
        let bad = unobserved
            .iter()
            .filter(|&&i| !(v[i].is_finite() && v[i] > 0.0 && v[i] as f64 <= sf2 * 1.0001))
            .count();
        assert_eq!(
            bad, 0,
            "{name}: {bad} unobserved cells without a variance in (0, s_f²]"
        );
        let mean = unobserved.iter().map(|&i| v[i] as f64).sum::<f64>() / unobserved.len() as f64;
        eprintln!("{name}: mean over unobserved cells {mean:.3} (s_f² {sf2:.3})");
    }
    let unobs = score(&grf.layers, 0, 1);
    assert!(unobs.well_observed > 0, "unobserved cells get predictions");
    assert!(
        unobs.accuracy > 0.8,
        "predicted classes of unobserved cells: {}",
        unobs.accuracy
    );
}

/// `hmm-grf` on the GPU (EM and the GRF step) against the CPU, on a small random map (the
/// simulated scene's GRF step takes minutes on lavapipe's emulated f64): the same classes and
/// parameters but for f32 EM rounding.
#[test]
fn hmm_grf_on_the_gpu_matches_the_cpu() {
    use fieldmap::grid::GridGeometry;
    use fieldmap::methods::dynamic::hmm_grf::{HmmGrfConfig, V_VAR, run_hmm_grf};
    use fieldmap::methods::dynamic::sequence::Sequences;
    let gpu = crate::common::gpu();
    let g = GridGeometry::new(0.0, 0.0, 0.05, 24, 20).unwrap();
    let steps = 60;
    let mut seqs = Sequences::empty(g, steps);
    let mut rng = kernels_ref::rng::SplitMix64::new(3);
    for i in 0..g.len() as u32 {
        // A dynamic blob in the middle, static elsewhere; some cells sparse, some never seen.
        let (c, r) = (i % g.width, i / g.width);
        let dynamic = (8..16).contains(&c) && (6..14).contains(&r);
        let (a, b) = if dynamic { (0.2, 0.3) } else { (0.01, 0.02) };
        let seen = [0.0, 0.05, 0.6][(rng.uniform() * 3.0) as usize];
        let mut s = rng.uniform() < a / (a + b);
        for t in 0..steps {
            if rng.uniform() < seen {
                let occ = if s {
                    rng.uniform() < 0.9
                } else {
                    rng.uniform() >= 0.9
                };
                // ±ln 9: the evidence of F.2's 0.9 / 0.9 emission matrix.
                seqs.set(
                    i,
                    t,
                    hmm_code::encode(if occ { 9f64.ln() } else { -(9f64.ln()) }),
                );
            }
            s = if s {
                rng.uniform() >= b
            } else {
                rng.uniform() < a
            };
        }
    }
    let (hmm, cfg, pb) = (
        HmmConfig::default(),
        HmmGrfConfig::default(),
        indicatif::ProgressBar::hidden(),
    );
    let (c, vc, _) = run_hmm_grf(&seqs, &hmm, &cfg, Backend::Cpu, &pb).unwrap();
    let (g_, vg, rep) = run_hmm_grf(&seqs, &hmm, &cfg, Backend::Gpu(gpu), &pb).unwrap();
    eprintln!(
        "GPU: {} / {} training cells",
        rep.u.training, rep.v.training
    );
    assert!(rep.u.training > 100 && rep.v.training > 10);
    let close = |x: f32, y: f32| (x - y).abs() <= 1e-2 * (1.0 + x.abs());
    let far_a = c.iter().zip(&g_).filter(|(x, y)| !close(x.a, y.a)).count();
    let far_b = c.iter().zip(&g_).filter(|(x, y)| !close(x.b, y.b)).count();
    let far_v =
        vc.v.iter()
            .zip(&vg.v)
            .filter(|(x, y)| !close(**x, **y))
            .count();
    eprintln!("{far_a} / {far_b} cells' p01 / p10 and {far_v} {V_VAR} differ by more than 1 %");
    let n = c.len();
    assert!(far_a * 50 <= n && far_b * 50 <= n && far_v * 50 <= n);
}

/// The README's table "What `hmm` finds": five random layouts × slow and fast rates, two people
/// walking, 60 laps each. Bars from the issue: dynamic precision ≥ 0.8 (one-cell tolerance at
/// object faces, see `DetectionMetrics::border_cells`), recall on identifiable dynamic cells
/// ≥ 0.9, accuracy on static cells ≥ 0.98.
#[test]
fn hmm_finds_what_moves_on_ten_random_scenes() {
    use fieldmap::dynamic_mapping::detection;
    let dir = tempfile::tempdir().unwrap();
    let rows =
        detection::detection_table(Backend::Cpu, dir.path(), &indicatif::ProgressBar::hidden())
            .unwrap();
    println!("{}", detection::detection_markdown(&rows));
    assert_eq!(rows.len(), 10);
    for r in &rows {
        let d = &r.detection;
        let what = format!("seed {} {:?}: {d:?}", r.seed, r.rates);
        assert!(
            d.identifiable >= 10,
            "{what}: too few identifiable cells to judge"
        );
        assert!(d.precision.unwrap() >= 0.8, "precision, {what}");
        assert!(
            d.recall_identifiable.unwrap() >= 0.9,
            "identifiable recall, {what}"
        );
        assert!(
            d.static_accuracy.unwrap() >= 0.98,
            "static accuracy, {what}"
        );
        assert!(d.transient_cells > 0, "{what}: the people were seen");
        assert!(
            d.mae_p01_identifiable.unwrap() < 0.15 && d.mae_p10_identifiable.unwrap() < 0.15,
            "{what}"
        );
    }
}
