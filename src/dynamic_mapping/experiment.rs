//! The thesis's dynamic-map experiments on a scene with ground truth (docs/methods.md §K and §N:
//! Table 5.5, Figs. 5.7–5.18, Tables 5.1–5.3), run by `fieldmap demo`: `hmm`, `hmm-mrf` (with the
//! default prior on probabilities, and with G.1's log-odds prior) and `hmm-grf` fitted to the same sequences and scored per group of cells — well observed (≥ 20
//! steps), sparsely observed (1–19), never observed, and **hidden**: truth-dynamic cells whose every
//! observation the experiment removes (30 % of the well-observed dynamic cells, seeded), so that
//! "unobserved cells inside a dynamic region" exist with a known answer. `hmm` says nothing there;
//! the spatial priors predict. Plus optimisation traces (parameters and log-likelihood derivatives
//! per EM iteration) of selected free, occupied and dynamic cells with their symbol counts, and
//! the estimated and predicted parameter maps side by side.

use std::path::Path;
use std::time::Instant;

use kernels_ref::rng::SplitMix64;

use super::write_dynamic_outputs;
use crate::error::{Error, Result};
use crate::eval::{DynamicMetrics, eval_dynamic_between, eval_dynamic_cells};
use crate::evidence::Backend;
use crate::grid::LayerSet;
use crate::methods::dynamic::hmm::class;
use crate::methods::dynamic::sequence::Sequences;
use crate::methods::dynamic::{DynamicConfig, DynamicMethod, DynamicRun, Fit, fit, trace};
use crate::output::plot::{Panel, SERIES_RGB, write_line_plots};

/// Fraction of the well-observed truth-dynamic cells whose observations are removed.
pub const HIDDEN_FRACTION: f64 = 0.3;
/// Steps a cell must be observed in to count as well observed.
pub const WELL_OBSERVED: u32 = 20;
/// EM iterations of the `hmm` traces.
pub const TRACE_ITERATIONS: u32 = 100;

/// One row of Table 5.5.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Row {
    /// The method, with the prior's space for `hmm-mrf` when it is not the default.
    pub label: String,
    /// Method.
    pub method: DynamicMethod,
    /// Backend it ran on.
    pub backend: String,
    /// Seconds fitting (sequences excluded).
    pub seconds: f64,
    /// EM iterations (most over cells for `hmm`).
    pub iterations: u32,
    /// Cells observed in ≥ [`WELL_OBSERVED`] steps.
    pub observed: DynamicMetrics,
    /// Cells observed in 1 to [`WELL_OBSERVED`] − 1 steps.
    pub sparse: DynamicMetrics,
    /// Cells inside the scene never observed in the log.
    pub unobserved: DynamicMetrics,
    /// The hidden truth-dynamic cells (`recall[DYNAMIC]`: the fraction predicted dynamic).
    pub hidden: DynamicMetrics,
    /// Detection scores on the observed cells (hidden cells have no observations, so they are not
    /// in the precision): what the spatial priors must not lower.
    pub detection: crate::eval::DetectionMetrics,
}

/// One traced cell (Tables 5.1–5.3, Figs. 5.7–5.12).
#[derive(Debug, Clone, serde::Serialize)]
pub struct TracedCell {
    /// "free, well observed" etc.
    pub label: String,
    /// Cell index, column, row.
    pub cell: u32,
    /// Column.
    pub col: u32,
    /// Row.
    pub row: u32,
    /// True `[p01, p10]`.
    pub truth: [f32; 2],
    /// Steps seen `[free, occupied, not observed]`.
    pub symbols: [u32; 3],
    /// `hmm`: per iteration `[p01, p10, ∂logL/∂p01, ∂logL/∂p10]`.
    pub hmm: Vec<[f64; 4]>,
    /// `hmm-mrf`: per EM iteration `[p01, p10, ∂F/∂p01, ∂F/∂p10]` (F: the log posterior).
    pub hmm_mrf: Vec<[f64; 4]>,
}

/// What [`run`] measured.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Experiment {
    /// Cells hidden.
    pub hidden_cells: usize,
    /// The hidden cells' mean true `[p01, p10]`: the error of calling them static (p = 0), the
    /// baseline a prediction has to beat.
    pub hidden_static_guess: [f64; 2],
    /// Table 5.5.
    pub rows: Vec<Row>,
    /// The traced cells.
    pub traces: Vec<TracedCell>,
}

fn layer<'a>(set: &'a LayerSet, name: &str) -> Result<&'a [f32]> {
    set.get(name)
        .ok_or_else(|| Error::Param(format!("the truth has no {name} layer")))
}

/// Pick the traced cells: per class (free, occupied, dynamic) a well-observed one (observation
/// count nearest the class's median) and a sparse one (the most observed below 10 steps); static
/// cells only where every observation agrees with their class (a wall's edge cell, seen free as
/// often as occupied, would say more about the sensor than about EM).
fn pick_cells(seqs: &Sequences, tcls: &[f32], inside: &[f32]) -> Vec<(String, u32)> {
    let mut out = Vec::new();
    for (name, c) in [
        ("free", class::STATIC_FREE),
        ("occupied", class::STATIC_OCCUPIED),
        ("dynamic", class::DYNAMIC),
    ] {
        let consistent = |i: usize| {
            let [f, o, _] = trace::symbol_counts(seqs, i as u32);
            match c {
                class::STATIC_FREE => o == 0,
                class::STATIC_OCCUPIED => f == 0,
                _ => true,
            }
        };
        let of: Vec<(u32, u32)> = (0..tcls.len())
            .filter(|&i| inside[i] > 0.0 && tcls[i] as u8 == c && seqs.observed[i] > 0)
            .filter(|&i| consistent(i))
            .map(|i| (i as u32, seqs.observed[i]))
            .collect();
        let mut well: Vec<u32> = of
            .iter()
            .filter(|o| o.1 >= WELL_OBSERVED)
            .map(|o| o.1)
            .collect();
        well.sort_unstable();
        if let Some(&median) = well.get(well.len() / 2)
            && let Some(&(i, _)) = of.iter().find(|o| o.1 == median)
        {
            out.push((format!("{name}, well observed"), i));
        }
        if let Some(&(i, _)) = of
            .iter()
            .filter(|o| (1..10).contains(&o.1))
            .max_by_key(|o| (o.1, std::cmp::Reverse(o.0)))
        {
            out.push((format!("{name}, sparse"), i));
        }
    }
    out
}

/// Run the experiment on `seqs` against `truth` (layers p01, p10, class, inside), writing each
/// method's outputs, the traces (`traces.csv`, `traces_parameters.png`,
/// `traces_derivatives.png`) and `parameter_maps.png` into `dir`. `backend_for` picks each
/// method's backend.
pub fn run(
    seqs: &Sequences,
    emission: &super::emission::EmissionReport,
    truth: &LayerSet,
    base: &DynamicConfig,
    backend_for: &dyn Fn(DynamicMethod) -> Backend,
    dir: &Path,
    progress: &indicatif::ProgressBar,
) -> Result<Experiment> {
    let (tcls, inside) = (layer(truth, "class")?, layer(truth, "inside")?);
    let (t01, t10) = (layer(truth, "p01")?, layer(truth, "p10")?);
    if tcls.len() != seqs.geometry.len() {
        return Err(Error::Param(
            "the truth's grid is not the sequences'".into(),
        ));
    }
    let natural: Vec<bool> = (0..tcls.len())
        .map(|i| inside[i] > 0.0 && seqs.observed[i] == 0)
        .collect();
    let mut edited = seqs.clone();
    let mut rng = SplitMix64::new(2019);
    let mut hidden = vec![false; tcls.len()];
    for i in 0..tcls.len() {
        if inside[i] > 0.0
            && tcls[i] as u8 == class::DYNAMIC
            && seqs.observed[i] >= WELL_OBSERVED
            && rng.uniform() < HIDDEN_FRACTION
        {
            hidden[i] = true;
            edited.hide(i as u32);
        }
    }
    let picked = pick_cells(&edited, tcls, inside);
    let watch: Vec<usize> = picked.iter().map(|p| p.1 as usize).collect();
    let mut rows = Vec::new();
    let mut maps: Vec<(DynamicMethod, LayerSet)> = Vec::new();
    let mut mrf_trace = Vec::new();
    // hmm-mrf twice: with the default prior (on probabilities) and with G.1's log-odds prior, the
    // comparison that chose the default. Traces and parameter maps come from the first.
    let logit = crate::methods::dynamic::hmm_mrf::HmmMrfConfig {
        space: crate::methods::dynamic::hmm_mrf::PriorSpace::Logit,
        ..base.mrf
    };
    for (label, method, mrf) in [
        ("hmm", DynamicMethod::Hmm, base.mrf),
        ("hmm-mrf", DynamicMethod::HmmMrf, base.mrf),
        ("hmm-mrf logit", DynamicMethod::HmmMrf, logit),
        ("hmm-grf", DynamicMethod::HmmGrf, base.mrf),
    ] {
        let variant = label.contains(' ');
        let cfg = DynamicConfig {
            method,
            mrf,
            ..base.clone()
        };
        let backend = backend_for(method);
        progress.reset();
        let t = Instant::now();
        let Fit {
            layers,
            prior_dynamic,
            em,
            mrf,
            grf,
            ..
        } = fit(&edited, &cfg, backend, &watch, progress)?;
        let seconds = t.elapsed().as_secs_f64();
        if let Some(r) = &mrf
            && !variant
        {
            mrf_trace = r.trace.clone();
        }
        let row = Row {
            label: label.to_string(),
            method,
            backend: backend.device_name(),
            seconds,
            iterations: em.iterations_max,
            observed: eval_dynamic_between(&layers, truth, WELL_OBSERVED, u32::MAX)?,
            sparse: eval_dynamic_between(&layers, truth, 1, WELL_OBSERVED)?,
            unobserved: eval_dynamic_cells(&layers, truth, &natural)?,
            hidden: eval_dynamic_cells(&layers, truth, &hidden)?,
            detection: crate::eval::eval_detection(&layers, truth)?,
        };
        let run = DynamicRun {
            sequences: None,
            steps: edited.stats(),
            layers,
            em,
            sequences_s: 0.0,
            emission: emission.clone(),
            prior_dynamic: vec![prior_dynamic],
            bands: 1,
            mrf: mrf.into_iter().collect(),
            grf: grf.into_iter().collect(),
        };
        let name = label.replace(' ', "-");
        let extra = serde_json::json!({ "experiment": { "row": &row, "hidden_cells": hidden.iter().filter(|&&h| h).count() } });
        write_dynamic_outputs(&dir.join(&name), &cfg, &run, backend, extra)?;
        if !variant {
            maps.push((method, run.layers));
        }
        rows.push(row);
    }
    // Traces.
    let cells: Vec<u32> = picked.iter().map(|p| p.1).collect();
    let hmm_rows = trace::hmm_trace(&edited, &base.hmm, &cells, TRACE_ITERATIONS);
    let w = seqs.geometry.width;
    let traces: Vec<TracedCell> = picked
        .iter()
        .enumerate()
        .map(|(k, (label, i))| TracedCell {
            label: label.clone(),
            cell: *i,
            col: i % w,
            row: i / w,
            truth: [t01[*i as usize], t10[*i as usize]],
            symbols: trace::symbol_counts(&edited, *i),
            hmm: hmm_rows.iter().map(|r| r[k]).collect(),
            hmm_mrf: mrf_trace.iter().map(|r| r[k]).collect(),
        })
        .collect();
    write_traces(dir, &traces)?;
    // Estimated and predicted parameter maps: truth, hmm, hmm-mrf, hmm-grf; p01 above, p10 below.
    let truth01: Vec<f32> = t01.to_vec();
    let truth10: Vec<f32> = t10.to_vec();
    let mut panels: Vec<&[f32]> = vec![&truth01];
    let mut labels = vec!["truth p01".to_string()];
    let cli_name = |m: &crate::methods::dynamic::DynamicMethod| {
        clap::ValueEnum::to_possible_value(m).map_or(format!("{m:?}"), |v| v.get_name().to_owned())
    };
    for (name, l) in &maps {
        panels.push(l.get("p01").unwrap_or(&[]));
        labels.push(format!("{} p01", cli_name(name)));
    }
    panels.push(&truth10);
    labels.push("truth p10".into());
    for (name, l) in &maps {
        panels.push(l.get("p10").unwrap_or(&[]));
        labels.push(format!("{} p10", cli_name(name)));
    }
    if panels.iter().all(|p| p.len() == seqs.geometry.len()) {
        crate::output::png::write_panel_png(
            &dir.join("parameter_maps.png"),
            &seqs.geometry,
            &panels,
            &labels,
            4,
        )?;
    }
    let n_hidden = hidden.iter().filter(|&&h| h).count();
    let mean = |t: &[f32]| {
        (0..t.len())
            .filter(|&i| hidden[i])
            .map(|i| t[i] as f64)
            .sum::<f64>()
            / n_hidden.max(1) as f64
    };
    Ok(Experiment {
        hidden_cells: n_hidden,
        hidden_static_guess: [mean(t01), mean(t10)],
        rows,
        traces,
    })
}

/// `traces.csv` and the two trace figures.
fn write_traces(dir: &Path, traces: &[TracedCell]) -> Result<()> {
    let mut csv = String::from("cell,label,method,iteration,p01,p10,d_p01,d_p10\n");
    for t in traces {
        for (method, rows) in [("hmm", &t.hmm), ("hmm-mrf", &t.hmm_mrf)] {
            for (k, r) in rows.iter().enumerate() {
                csv.push_str(&format!(
                    "{},{},{method},{k},{},{},{},{}\n",
                    t.cell, t.label, r[0], r[1], r[2], r[3]
                ));
            }
        }
    }
    crate::output::write_atomic_bytes(&dir.join("traces.csv"), csv.as_bytes())?;
    for (file, q, what) in [
        ("traces_parameters.png", 0usize, ""),
        ("traces_derivatives.png", 2usize, "dF/d"),
    ] {
        let mut panels = Vec::new();
        for t in traces {
            for (p, name) in [(0usize, "p01"), (1, "p10")] {
                let s = |rows: &Vec<[f64; 4]>| rows.iter().map(|r| r[q + p]).collect::<Vec<f64>>();
                let mut series = vec![
                    ("hmm".to_string(), SERIES_RGB[0], s(&t.hmm)),
                    ("hmm-mrf".to_string(), SERIES_RGB[1], s(&t.hmm_mrf)),
                ];
                if q == 0 {
                    let truth = t.truth[p] as f64;
                    series.push(("truth".into(), SERIES_RGB[2], vec![truth; t.hmm.len()]));
                }
                panels.push(Panel {
                    title: format!(
                        "{} ({} {} {}): {what}{name}",
                        t.label, t.symbols[0], t.symbols[1], t.symbols[2]
                    ),
                    series,
                });
            }
        }
        write_line_plots(&dir.join(file), &panels, 2)?;
    }
    Ok(())
}
