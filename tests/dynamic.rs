//! The dynamic map end to end on the simulated dynamic scene (door, boxes and furniture switching by
//! known Markov chains, one step per lap): the claims the README makes about `hmm`, measured.

use fieldmap::evidence::Backend;
use fieldmap::mapping::StaticConfig;
use fieldmap::methods::dynamic::hmm::{HmmConfig, class};
use fieldmap::methods::dynamic::sequence::Step;
use fieldmap::methods::dynamic::{DynamicConfig, DynamicMethod, run_dynamic};
use fieldmap::{eval, sim};
use kernels_ref::types::hmm_code;

/// Simulate 100 laps, map with one step per lap, on the truth's grid.
fn dynamic_run(
    backend: Backend,
) -> (
    fieldmap::methods::dynamic::DynamicRun,
    sim::DynamicScene,
    sim::DynamicTruth,
) {
    let dir = tempfile::tempdir().unwrap();
    let cfg = sim::DynamicConfig::default();
    let (scene, scans) = sim::simulate_dynamic(&cfg).unwrap();
    let log = dir.path().join("sim.log");
    sim::write_carmen_robotlaser(&log, &scans, cfg.sim.seed).unwrap();
    let g = scene.base.geometry;
    let (mx, my) = g.max_corner();
    let eps = g.resolution * 1e-3;
    let mut base = StaticConfig::new(&log);
    base.resolution = g.resolution;
    base.bounds = Some([g.origin_x + eps, g.origin_y + eps, mx - eps, my - eps]);
    base.sensor.max_range_is_free = true;
    let dcfg = DynamicConfig {
        base,
        method: DynamicMethod::Hmm,
        step: Step::Scans(sim::scans_per_lap(&cfg)),
        hmm: HmmConfig::default(),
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
    assert_eq!(run.sequences.n_steps, 100);
    let m = eval::eval_dynamic(&run.layers, &truth_layers(&truth, &scene), 20).unwrap();
    eprintln!("{m:#?}");
    eprintln!("EM: {:?}", run.em);
    let est = run.layers.get("class").unwrap();
    let g = scene.base.geometry;
    // Every object: most of the cells that were seen in both states (≥ 5 steps each) classified
    // dynamic, and their parameters near the truth. (A cell behind the object's front face is seen
    // only when the object is absent, so only as free: no method can tell its dynamics from its data.)
    let seqs = &run.sequences;
    let count = |i: usize, code: u32| {
        (0..seqs.n_steps)
            .filter(|&t| seqs.code(i as u32, t) == code)
            .count()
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
            .filter(|&i| count(i, hmm_code::FREE) >= 5 && count(i, hmm_code::OCCUPIED) >= 5)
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
    let walls = share(
        class::STATIC_OCCUPIED,
        class::STATIC_OCCUPIED,
        hmm_code::OCCUPIED,
    );
    let free = share(class::STATIC_FREE, class::STATIC_FREE, hmm_code::FREE);
    eprintln!("walls seen occupied: {walls:.3} static occupied; free space: {free:.3} static free");
    assert!(walls > 0.9, "walls static occupied: {walls}");
    assert!(free > 0.9, "free space static free: {free}");
}
