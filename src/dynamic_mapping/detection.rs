//! Dynamic detection across simulated scenes: the README's table "What `hmm` finds", and the test
//! that holds it to its bars.
//!
//! Each case is `simulate dynamic --layout random --seed S --rates R --people 2 --laps 60` (one
//! lap a step), mapped with `map dynamic --method hmm` on the truth's grid with the defaults (the
//! emission and the prior share of dynamic cells fitted to each log), and scored by
//! [`crate::eval::eval_detection`] against the simulator's truth. The seeds are fixed here, not
//! picked: the defaults were set before these scenes were drawn.

use std::path::Path;
use std::time::Instant;

use crate::error::Result;
use crate::eval::{DetectionMetrics, eval_detection};
use crate::evidence::Backend;
use crate::mapping::SourceConfig;
use crate::sim;

use super::run_dynamic;
use crate::methods::dynamic::sequence::Step;
use crate::methods::dynamic::{DynamicConfig, DynamicMethod};

/// The fixed list: five seeds × the two rate settings.
pub const DETECTION_SEEDS: [u64; 5] = [1, 2, 3, 4, 5];
/// Rate settings of [`DETECTION_SEEDS`].
pub const DETECTION_RATES: [sim::Rates; 2] = [sim::Rates::Slow, sim::Rates::Fast];
/// Laps (= steps) per case: with slow rates (0.05) an object changes about three times.
pub const DETECTION_LAPS: usize = 60;
/// People walking in every case.
pub const DETECTION_PEOPLE: usize = 2;

/// One case's scene and scores.
#[derive(Debug, Clone, serde::Serialize)]
pub struct DetectionRow {
    /// Simulator seed.
    pub seed: u64,
    /// Rate setting.
    pub rates: sim::Rates,
    /// Objects in the scene.
    pub objects: usize,
    /// Grid size in cells.
    pub cells: u64,
    /// Scans per step.
    pub scans_per_step: u64,
    /// The scores.
    pub detection: DetectionMetrics,
    /// Seconds of `run_dynamic` (counting, emission fit, EM, layers).
    pub seconds: f64,
}

/// Simulate, map and score one case; the log, the truth and the map go under `dir`.
pub fn detection_case(
    seed: u64,
    rates: sim::Rates,
    backend: Backend,
    dir: &Path,
) -> Result<DetectionRow> {
    let cfg = sim::DynamicConfig {
        sim: sim::SimConfig {
            seed,
            layout: sim::Layout::Random,
            laps: DETECTION_LAPS,
            ..sim::SimConfig::default()
        },
        rates,
        people: DETECTION_PEOPLE,
        ..sim::DynamicConfig::default()
    };
    let (scene, scans) = sim::simulate_dynamic(&cfg)?;
    std::fs::create_dir_all(dir).map_err(|e| crate::error::Error::io(dir, e))?;
    let log = dir.join("sim.log");
    sim::write_carmen_robotlaser(&log, &scans, seed)?;
    sim::write_dynamic_truth(dir, &scene, &cfg)?;
    let g = scene.base.geometry;
    let dcfg = DynamicConfig {
        source: SourceConfig::on_grid(&log, &g),
        method: DynamicMethod::Hmm,
        step: Step::Scans(sim::scans_per_step(&cfg)),
        hmm: Default::default(),
        emission: super::emission::EmissionChoice::Auto,
        codes_budget_bytes: None,
        mrf: Default::default(),
        grf: Default::default(),
    };
    let t = Instant::now();
    let run = run_dynamic(&dcfg, backend, &indicatif::ProgressBar::hidden())?;
    let seconds = t.elapsed().as_secs_f64();
    let truth = sim::read_dynamic_truth(dir)?;
    let detection = eval_detection(&run.layers, &truth)?;
    super::write_dynamic_outputs(
        &dir.join("hmm"),
        &dcfg,
        &run,
        backend,
        serde_json::json!({ "detection": &detection }),
    )?;
    Ok(DetectionRow {
        seed,
        rates,
        objects: scene.objects.len(),
        cells: g.len() as u64,
        scans_per_step: sim::scans_per_step(&cfg),
        detection,
        seconds,
    })
}

/// Every case of the fixed list, in order, each under `dir/seed<S>-<rates>`.
pub fn detection_table(
    backend: Backend,
    dir: &Path,
    progress: &indicatif::ProgressBar,
) -> Result<Vec<DetectionRow>> {
    progress.set_length((DETECTION_SEEDS.len() * DETECTION_RATES.len()) as u64);
    let mut rows = Vec::new();
    for seed in DETECTION_SEEDS {
        for rates in DETECTION_RATES {
            let name = format!("seed{seed}-{}", rates_name(rates));
            rows.push(detection_case(seed, rates, backend, &dir.join(name))?);
            progress.inc(1);
        }
    }
    Ok(rows)
}

fn rates_name(r: sim::Rates) -> &'static str {
    match r {
        sim::Rates::Mixed => "mixed",
        sim::Rates::Slow => "slow",
        sim::Rates::Fast => "fast",
    }
}

/// The rows as the README's markdown table.
pub fn detection_markdown(rows: &[DetectionRow]) -> String {
    let f = |v: Option<f64>| v.map_or("–".to_string(), |v| format!("{v:.3}"));
    let mut s = String::from(
        "| seed | rates | objects (dynamic cells) | precision | strict precision | recall (identifiable) | recall (all) | static accuracy | people's cells not dynamic | MAE p01 / p10 | time (s) |\n\
         |---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        let d = &r.detection;
        s.push_str(&format!(
            "| {} | {} | {} ({}) | {} | {} | {} ({}) | {} | {} | {} | {} / {} | {:.1} |\n",
            r.seed,
            rates_name(r.rates),
            r.objects,
            d.dynamic_cells,
            f(d.precision),
            f(d.precision_strict),
            f(d.recall_identifiable),
            d.identifiable,
            f(d.recall),
            d.static_accuracy.map_or("–".into(), |v| format!("{v:.4}")),
            f(d.transient_static_accuracy),
            f(d.mae_p01_identifiable),
            f(d.mae_p10_identifiable),
            r.seconds
        ));
    }
    s
}
