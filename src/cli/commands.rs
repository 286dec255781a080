//! One function per subcommand. Library errors get `anyhow` context naming what was being done.

use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use indicatif::ProgressBar;

use super::config::{
    in_input, map_static_config, progress, resolve_backend, spool_stdin, static_config,
};
use super::{
    Cli, Command, ConvertArgs, DemoArgs, EvalArgs, ExportArgs, InfoArgs, MapCommand,
    MapDynamicArgs, MapStaticArgs, SimDynamicArgs, SimStaticArgs, SimulateCommand,
};
use crate::banded;
use crate::evidence::{Backend, NoReturn, SensorConfig};
use crate::log::ReadOptions;
use crate::mapping::{
    StaticConfig, geometry_for, run_static, run_static_surveyed, survey_for, write_static_outputs,
};
use crate::methods::static_map::grf::GrfConfig;
use crate::methods::static_map::{StaticMethod, ogm::OgmParams};
use crate::{eval, output, sim};

/// Run a parsed command line.
pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Demo(a) => demo(a),
        Command::Map(MapCommand::Static(a)) => map_static(*a),
        Command::Map(MapCommand::Dynamic(a)) => map_dynamic(*a),
        Command::Simulate(SimulateCommand::Static(a)) => simulate_static(a),
        Command::Simulate(SimulateCommand::Dynamic(a)) => simulate_dynamic(a),
        Command::Simulate(SimulateCommand::Robot(a)) => {
            let cfg = crate::robot::sim::RobotSimConfig {
                laps: a.laps,
                seed: a.seed,
                ..Default::default()
            };
            let (track, port) = (a.track.as_deref(), a.port.as_deref());
            Ok(crate::robot::sim::simulate_robot_command(
                &a.out, track, &cfg, port, a.quiet,
            )?)
        }
        Command::Convert(a) => convert(a),
        Command::Eval(a) => eval_cmd(a),
        Command::Export(a) => export_cmd(a),
        Command::Bench(a) if a.hmm.is_some() => {
            let cells = a.hmm.unwrap_or(0);
            if !(1..=1 << 26).contains(&cells) || !(2..=65_535).contains(&a.hmm_steps) {
                bail!("--hmm takes 1 to 2^26 cells and --hmm-steps 2 to 65535");
            }
            crate::bench::run_hmm(cells, a.hmm_steps, a.hmm_gpu_iters.max(1))
        }
        Command::Bench(a) if a.hmm_mrf.is_some() => {
            let cells = a.hmm_mrf.unwrap_or(0);
            if !(1..=1 << 24).contains(&cells) || !(2..=65_535).contains(&a.hmm_steps) {
                bail!("--hmm-mrf takes 1 to 2^24 cells and --hmm-steps 2 to 65535");
            }
            crate::bench::run_hmm_mrf(cells, a.hmm_steps)
        }
        Command::Bench(a) if a.end_to_end => crate::bench::run_end_to_end(
            &a.input.unwrap_or_else(crate::bench::default_log),
            a.resolution,
            a.end_to_end_gpu,
        ),
        Command::Bench(a) if a.grf => crate::bench::run_grf(
            &a.input.unwrap_or_else(crate::bench::default_log),
            a.resolution,
            a.grf_refine.clamp(1, 64),
            a.grf_tiles.max(1),
            a.grf_ell,
        ),
        Command::Bench(a) => match a.mrf {
            Some(n) if (2..=16384).contains(&n) => {
                crate::bench::run_mrf(n, a.gs_budget.max(1), a.passes.max(1))
            }
            Some(n) => bail!("--mrf takes a grid side from 2 to 16384, got {n}"),
            None => crate::bench::run(
                &a.input.unwrap_or_else(crate::bench::default_log),
                a.resolution,
                a.repeat,
            ),
        },
        Command::Capture(a) => {
            crate::robot::capture::run_capture_cli(&a.port, a.baud, &a.out, a.duration, a.quiet)
        }
        Command::Localize(a) => super::robot::localize(&a),
        Command::Completions { shell } => {
            let mut cmd = <Cli as clap::CommandFactory>::command();
            clap_complete::generate(shell, &mut cmd, "fieldmap", &mut std::io::stdout());
            Ok(())
        }
        Command::Man => {
            let cmd = <Cli as clap::CommandFactory>::command();
            clap_mangen::Man::new(cmd)
                .render(&mut std::io::stdout())
                .context("writing the manual page")
        }
        Command::Plan(a) => super::jobs::plan(a),
        Command::Tile(a) => super::jobs::tile(a),
        Command::Merge(a) => super::jobs::merge(a),
        Command::Info(a) => match &a.input {
            Some(input) => describe_log(input, &a),
            None => info(),
        },
    }
}

fn map_dynamic(a: MapDynamicArgs) -> Result<()> {
    use crate::methods::dynamic::{self, DynamicConfig, hmm::HmmConfig};
    let (input, _spooled) = spool_stdin(a.input)?;
    let base = static_config(input, StaticMethod::Ogm, &a.evidence)?;
    let grf = crate::methods::dynamic::hmm_grf::HmmGrfConfig {
        prior_mean: a.prior_mean,
        ..crate::methods::dynamic::hmm_grf::HmmGrfConfig::from_grf(&base.grf)
    };
    let cfg = DynamicConfig {
        base,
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
        mrf: crate::methods::dynamic::hmm_mrf::HmmMrfConfig {
            beta: a.prior_beta,
            space: a.prior_space,
            ..Default::default()
        },
        grf,
    };
    if cfg.method == dynamic::DynamicMethod::HmmGrf && cfg.base.grf.refine != 1 {
        bail!("hmm-grf predicts at the evidence resolution: --query-resolution does not apply");
    }
    let backend = resolve_backend(a.evidence.backend, a.evidence.quiet)?;
    let pb = progress(a.evidence.quiet, "dynamic map: scans");
    let input = cfg.base.input.clone();
    let context = |e| in_input(e, &input);
    let run = dynamic::run_dynamic(&cfg, backend, &pb).map_err(context)?;
    pb.finish_and_clear();
    let set = output::set::OutputSet::begin(&a.out)?;
    dynamic::write_dynamic_outputs(set.dir(), &cfg, &run, backend, serde_json::Value::Null)
        .with_context(|| format!("writing outputs to {}", a.out.display()))?;
    set.commit()
        .with_context(|| format!("moving the outputs into {}", a.out.display()))?;
    if !a.evidence.quiet {
        let g = run.layers.geometry;
        let e = &run.em;
        eprintln!(
            "{}: {} steps × {}×{} cells at {} m, {} observations; EM: {} cells, {} converged, \
             {:.1} iterations on average (max {}), {:.1} s; sequences {:.1} s → {}",
            cfg.base.input.display(),
            run.sequences.n_steps,
            g.width,
            g.height,
            g.resolution,
            e.observations,
            e.cells_estimated,
            e.cells_converged,
            e.iterations_mean,
            e.iterations_max,
            e.em_s,
            run.sequences_s,
            a.out.display()
        );
    }
    Ok(())
}

fn map_static(a: MapStaticArgs) -> Result<()> {
    let (input, _spooled) = spool_stdin(a.input.clone())?;
    let cfg = map_static_config(&a, input)?;
    let backend = resolve_backend(a.evidence.backend, a.evidence.quiet)?;
    let pb = progress(a.evidence.quiet, "mapping: scans");
    let input = cfg.input.clone();
    let context = |e| in_input(e, &input);
    let (survey, survey_s) = survey_for(&cfg).map_err(context)?;
    let geometry = geometry_for(&cfg, &survey).map_err(context)?;
    let band_rows = a.band_rows.or_else(|| {
        (geometry.len() > banded::BANDED_ABOVE_CELLS && cfg.method.bands())
            .then(|| banded::auto_band_rows(&geometry))
    });
    if let Some(rows) = band_rows {
        let set = output::set::OutputSet::begin(&a.out)?;
        let rep = banded::run_banded(&cfg, backend, rows, set.dir(), &pb, survey, survey_s)
            .map_err(context)?;
        set.commit()
            .with_context(|| format!("moving the outputs into {}", a.out.display()))?;
        pb.finish_and_clear();
        if !a.evidence.quiet {
            let t = rep.timings_s;
            eprintln!(
                "{}: {} beams → {}×{} cells at {} m in {} bands of {} rows (halo {}); peak memory {}",
                cfg.input.display(),
                rep.beams,
                geometry.width,
                geometry.height,
                geometry.resolution,
                rep.bands,
                rep.band_rows,
                rep.halo_rows,
                rep.peak_rss_bytes.map_or("unknown".into(), |b| format!(
                    "{:.2} GiB",
                    b as f64 / (1u64 << 30) as f64
                ))
            );
            eprintln!(
                "time: survey {:.1} s, beams {:.1} s, evidence {:.1} s, method {:.1} s, write {:.1} s → {}",
                t[0],
                t[1],
                t[2],
                t[3],
                t[4],
                a.out.display()
            );
        }
        return Ok(());
    }
    let mut run = run_static_surveyed(&cfg, backend, &pb, survey, survey_s).map_err(context)?;
    pb.finish_and_clear();
    let set = output::set::OutputSet::begin(&a.out)?;
    write_static_outputs(set.dir(), &cfg, &mut run, serde_json::Value::Null)
        .with_context(|| format!("writing outputs to {}", a.out.display()))?;
    set.commit()
        .with_context(|| format!("moving the outputs into {}", a.out.display()))?;
    if !a.evidence.quiet {
        let g = run.layers.geometry;
        let t = &run.timings;
        eprintln!(
            "{}: {} scans ({} held out), {} beams → {}×{} cells at {} m ({} tile(s)); no return: {}",
            cfg.input.display(),
            run.accumulate.scans_used,
            run.accumulate.scans_held_out,
            run.accumulate.beams_used,
            g.width,
            g.height,
            g.resolution,
            run.accumulate.tiles,
            run.survey.no_return.source
        );
        if let Some(note) = run.survey.stats.skipped_summary() {
            eprintln!("{note}");
        }
        eprintln!(
            "time: survey {:.3} s, setup {:.3} s, prepare {:.3} s, traverse {:.3} s, method {:.3} s, write {:.3} s → {}",
            t.survey_s,
            t.setup_s,
            t.prepare_s,
            t.traverse_s,
            t.method_s,
            t.write_s,
            a.out.display()
        );
    }
    Ok(())
}

fn simulate_static(a: SimStaticArgs) -> Result<()> {
    let mut cfg = if a.ir {
        sim::SimConfig::ir_like()
    } else {
        sim::SimConfig::default()
    };
    cfg.seed = a.seed;
    cfg.layout = a.layout;
    cfg.pose_noise = a.pose_noise;
    if !a.ir {
        cfg.beams = a.beams;
    }
    cfg.laps = a.laps;
    if cfg.beams < 2 || cfg.laps == 0 {
        bail!("--beams must be at least 2 and --laps at least 1");
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let (scene, scans) = sim::simulate_static(&cfg)?;
    sim::write_carmen_robotlaser(&a.out.join("sim.log"), &scans, cfg.seed)?;
    sim::write_truth(&a.out, &scene)?;
    if !a.quiet {
        let g = scene.geometry;
        let (mx, my) = g.max_corner();
        let eps = g.resolution * 1e-3;
        // Rounded to the µm so that the command reads cleanly (13.1999, not 13.199900000000001).
        let um = |v: f64| (v * 1e6).round() / 1e6;
        eprintln!(
            "{} scans of {} beams ({} m range) → {}; map it on the truth's grid with\n  \
             fieldmap map static --input {} --resolution {} --bounds {},{},{},{} --max-range-free --out MAP",
            scans.len(),
            cfg.beams,
            scans
                .first()
                .and_then(|s| s.sensor_max)
                .unwrap_or(cfg.z_max as f32),
            a.out.join("sim.log").display(),
            a.out.join("sim.log").display(),
            g.resolution,
            um(g.origin_x + eps),
            um(g.origin_y + eps),
            um(mx - eps),
            um(my - eps)
        );
    }
    Ok(())
}

fn simulate_dynamic(a: SimDynamicArgs) -> Result<()> {
    let cfg = sim::DynamicConfig {
        sim: sim::SimConfig {
            seed: a.seed,
            beams: a.beams,
            laps: a.laps,
            layout: a.layout,
            ..sim::SimConfig::default()
        },
        rates: a.rates,
        laps_per_step: a.laps_per_step,
        people: a.people,
        object_sides: a.object_sides,
    };
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let (scene, scans) = sim::simulate_dynamic(&cfg)?;
    sim::write_carmen_robotlaser(&a.out.join("sim.log"), &scans, cfg.sim.seed)?;
    sim::write_dynamic_truth(&a.out, &scene, &cfg)?;
    if !a.quiet {
        let g = scene.base.geometry;
        let (mx, my) = g.max_corner();
        let eps = g.resolution * 1e-3;
        let um = |v: f64| (v * 1e6).round() / 1e6;
        // Once: on a random layout it draws the layout and its trajectory again.
        let per_step = sim::scans_per_step(&cfg);
        eprintln!(
            "{} scans of {} beams, {} steps of {} scans ({:.1} s), {} objects, {} people → {}\n  \
             map it on the truth's grid with\n  fieldmap map dynamic --input {} --step {}scans \
             --resolution {} --bounds {},{},{},{} --max-range-free --out MAP",
            scans.len(),
            cfg.sim.beams,
            cfg.steps(),
            per_step,
            per_step as f64 * sim::SCAN_PERIOD,
            scene.objects.len(),
            scene.walkers.len(),
            a.out.join("sim.log").display(),
            a.out.join("sim.log").display(),
            per_step,
            g.resolution,
            um(g.origin_x + eps),
            um(g.origin_y + eps),
            um(mx - eps),
            um(my - eps)
        );
    }
    Ok(())
}

fn convert(a: ConvertArgs) -> Result<()> {
    let (input, _spooled) = spool_stdin(a.input.clone())?;
    let stats = crate::log::convert_to_fmlog(
        &input,
        &a.output,
        &ReadOptions {
            lenient: a.lenient,
            bag: a.bag.options(),
        },
    )
    .with_context(|| format!("converting {} to {}", a.input.display(), a.output.display()))?;
    eprintln!(
        "{} scans → {} ({} odom, {} param, {} unknown message types, {} malformed skipped)",
        stats.scans,
        a.output.display(),
        stats.odom,
        stats.params,
        stats.unknown.values().sum::<u64>(),
        stats.bad_records_skipped
    );
    if let Some(note) = stats.skipped_summary() {
        eprintln!("{note}");
    }
    Ok(())
}

/// What `eval` needs from a map folder's report.json.
fn map_report(dir: &Path) -> Result<serde_json::Value> {
    let p = dir.join("report.json");
    let text = std::fs::read_to_string(&p)
        .with_context(|| format!("{}: a map folder holds report.json", p.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}: not valid JSON", p.display()))
}

/// `export`: the ROS files again from map.exr, at the given thresholds or the method's defaults
/// (decided from report.json as `map static` decides them); report.json's `ros` entry follows.
fn export_cmd(a: ExportArgs) -> Result<()> {
    let mut report = map_report(&a.map)?;
    let method = report["method"].as_str().unwrap_or_default().to_string();
    let evidence = |m: &str| report["parameters"][m]["evidence"].as_str() == Some("bernoulli");
    let calibrated = match method.as_str() {
        "ogm" => false,
        "mrf-filter" | "mrf-predict" => evidence("mrf"),
        "grf" => evidence("grf"),
        other => bail!(
            "{}: export rewrites static maps' ROS files; this map's method is `{other}`",
            a.map.join("report.json").display()
        ),
    };
    let occupied = a
        .ros_occupied
        .unwrap_or_else(|| output::ros::default_occupied_thresh(calibrated));
    let free = a.ros_free.unwrap_or(output::ros::ROS_FREE_THRESH);
    output::ros::check_thresholds(occupied, free).context("--ros-occupied / --ros-free")?;
    let exr = a.map.join("map.exr");
    let map = output::exr::read_exr(&exr)?;
    let layer = |name: &str| {
        map.get(name)
            .with_context(|| format!("{}: no `{name}` layer", exr.display()))
    };
    let (prob, observed) = (layer("probability")?, layer("observed")?);
    output::ros::write_ros_map(&a.map, "map", &map.geometry, prob, observed, occupied, free)?;
    report["ros"] = serde_json::json!({ "occupied_thresh": occupied, "free_thresh": free });
    output::report::write_json(&a.map.join("report.json"), &report)?;
    let ros = prob
        .iter()
        .zip(observed)
        .filter(|&(&p, &o)| {
            output::ros::ros_classify(p, o > 0.0, occupied, free) == output::ros::RosCell::Occupied
        })
        .count();
    println!(
        "{}: map.pgm + map.yaml ({method}, occupied_thresh {occupied}, free_thresh {free}): {ros} occupied cells",
        a.map.display()
    );
    Ok(())
}

fn eval_cmd(a: EvalArgs) -> Result<()> {
    let map = output::exr::read_exr(&a.map.join("map.exr"))
        .with_context(|| format!("reading the map in {}", a.map.display()))?;
    // A dynamic map (a `class` layer) against a dynamic truth: detection scores.
    if let (Some(truth_dir), true) = (&a.truth, map.get("class").is_some()) {
        let truth = sim::read_dynamic_truth(truth_dir)
            .with_context(|| format!("reading truth_dynamic.exr in {}", truth_dir.display()))?;
        let d = eval::eval_detection(&map, &truth)?;
        let m = eval::eval_dynamic(&map, &truth, 1)?;
        let value = serde_json::json!({ "detection": d, "parameters": m });
        println!("{}", serde_json::to_string_pretty(&value)?);
        if let Some(path) = &a.json {
            output::report::write_json(path, &value)?;
        }
        return Ok(());
    }
    let prob = map
        .get("probability")
        .context("map.exr has no probability channel")?;
    let value = if let Some(truth_dir) = &a.truth {
        let truth = sim::read_truth(truth_dir)
            .with_context(|| format!("reading the truth in {}", truth_dir.display()))?;
        if truth.geometry.width != map.geometry.width
            || truth.geometry.height != map.geometry.height
        {
            bail!(
                "the map is {}×{} cells but the truth is {}×{}: map with --bounds and --resolution of the truth",
                map.geometry.width,
                map.geometry.height,
                truth.geometry.width,
                truth.geometry.height
            );
        }
        let observed = map
            .get("observed")
            .context("map.exr has no observed channel")?;
        let m = eval::eval_truth(
            prob,
            observed,
            truth
                .get("occupancy")
                .context("truth.exr has no occupancy channel")?,
            truth
                .get("inside")
                .context("truth.exr has no inside channel")?,
            0.05,
        )?;
        println!("{}", serde_json::to_string_pretty(&m)?);
        serde_json::to_value(&m)?
    } else {
        let log = a
            .heldout
            .as_ref()
            .expect("clap requires --truth or --heldout");
        let report = map_report(&a.map)?;
        let every = a
            .holdout
            .or_else(|| {
                report["parameters"]["holdout_every"]
                    .as_u64()
                    .map(|v| v as u32)
            })
            .context("no --holdout given and the map was not built with --holdout")?;
        let sensor: SensorConfig = serde_json::from_value(report["sensor"]["config"].clone())
            .context("report.json: sensor.config")?;
        let no_return: NoReturn = serde_json::from_value(report["sensor"]["no_return"].clone())
            .context("report.json: sensor.no_return")?;
        // The log is read as the map read it (a bag's topics and pose source).
        let read: ReadOptions =
            serde_json::from_value(report["parameters"]["read"].clone()).unwrap_or_default();
        let labels = eval::heldout_labels(&map.geometry, log, &read, &sensor, &no_return, every)
            .with_context(|| format!("scoring on held-out scans of {}", log.display()))?;
        // The map's own ROS export, as a planner loads it.
        let yaml = a.map.join("map.yaml");
        let ros_occupied: Option<Vec<bool>> = if yaml.exists() {
            let ros = output::ros::read_ros_map(&yaml)?;
            (ros.geometry.width == map.geometry.width && ros.geometry.height == map.geometry.height)
                .then(|| {
                    ros.cells
                        .iter()
                        .map(|&c| c == output::ros::RosCell::Occupied)
                        .collect()
                })
        } else {
            None
        };
        // Held-out beams score the map's prediction of beams: a calibrated map's beam layer
        // (occupancy through the sensor's rates), any other map's probability.
        let beam = map.get("beam_probability").unwrap_or(prob);
        let m = eval::score_heldout(
            &labels,
            beam,
            Some(prob),
            map.get("observed"),
            ros_occupied.as_deref(),
        )?;
        if a.baselines {
            let (hits, misses) = match (map.get("hits"), map.get("misses")) {
                (Some(h), Some(m)) => (h, m),
                _ => bail!("map.exr has no hits/misses channels to build the baselines from"),
            };
            let ogm: OgmParams = serde_json::from_value(report["parameters"]["ogm"].clone())
                .context("report.json: parameters.ogm")?;
            let weight = report["counts_weight"].as_f64().unwrap_or(1.0);
            let method = report["method"].as_str().unwrap_or("map").to_string();
            let mut rows = vec![(method, m)];
            for b in eval::baselines(&map.geometry, hits, misses, weight, &ogm) {
                let mb = eval::score_heldout(
                    &labels,
                    &b.probability,
                    None,
                    map.get("observed"),
                    Some(&b.ros_occupied),
                )?;
                rows.push((b.name.to_string(), mb));
            }
            println!(
                "{:<16} {:>8} {:>9} {:>10} {:>12} {:>14}",
                "map", "AUC", "log loss", "hits p>0.5", "hits in ROS", "passes in ROS"
            );
            let f = |v: Option<f64>, d: usize| v.map_or("-".to_string(), |v| format!("{v:.d$}"));
            for (name, r) in &rows {
                println!(
                    "{:<16} {:>8} {:>9} {:>10} {:>12} {:>14}",
                    name,
                    f(r.auc, 4),
                    f(r.log_loss, 4),
                    f(r.hits_above_half, 3),
                    f(r.hits_marked_occupied, 3),
                    f(r.passes_marked_occupied, 4)
                );
            }
            // A list, in order: the map first, then the baselines.
            let maps: Vec<serde_json::Value> = rows
                .iter()
                .map(|(name, r)| serde_json::json!({ "map": name, "metrics": r }))
                .collect();
            serde_json::json!({ "holdout_every": every, "maps": maps })
        } else {
            println!("{}", serde_json::to_string_pretty(&m)?);
            serde_json::to_value(&m)?
        }
    };
    if let Some(p) = &a.json {
        output::report::write_json(p, &value)?;
    }
    Ok(())
}

/// The demo's parts: the default ones, or all with `--full`, or those of `--only`.
const DEMO_PARTS: [&str; 6] = [
    "static",
    "sweeps",
    "seeds",
    "dynamic",
    "table5_5",
    "detection",
];

fn demo(a: DemoArgs) -> Result<()> {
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
    use crate::methods::dynamic::detection;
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
    use crate::methods::dynamic::{self, DynamicConfig, DynamicMethod, hmm, sequence::Step};
    let cfg = sim::DynamicConfig::default();
    let (scene, scans) = sim::simulate_dynamic(&cfg)?;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let log = dir.join("sim.log");
    sim::write_carmen_robotlaser(&log, &scans, cfg.sim.seed)?;
    sim::write_dynamic_truth(dir, &scene, &cfg)?;
    let g = scene.base.geometry;
    let base = StaticConfig::on_grid(&log, &g);
    let dcfg = DynamicConfig {
        base,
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
    let run = dynamic::run_dynamic(&dcfg, backend, &pb)?;
    let secs = t.elapsed().as_secs_f64();
    pb.finish_and_clear();
    let truth = sim::read_dynamic_truth(dir)?;
    let m = eval::eval_dynamic(&run.layers, &truth, DEMO_WELL_OBSERVED)?;
    let extra = serde_json::json!({ "demo": { "truth": m } });
    dynamic::write_dynamic_outputs(&dir.join("hmm"), &dcfg, &run, backend, extra)?;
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
        &run.sequences,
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
    use crate::methods::dynamic::{DynamicMethod, experiment};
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

/// `info --input LOG`: a bag's topics and what `map` would use; another log's record counts.
fn describe_log(input: &Path, a: &InfoArgs) -> Result<()> {
    let read = ReadOptions {
        lenient: false,
        bag: a.bag.options(),
    };
    let storage = crate::log::bag::storage_file(input)?;
    if crate::log::bag::sniff(&storage)?.is_some() {
        let info = crate::log::bag::bag_info(input, &read)?;
        if a.json {
            println!("{}", serde_json::to_string_pretty(&info)?);
            return Ok(());
        }
        println!("{}: {} bag", input.display(), info.format);
        let w = info
            .topics
            .iter()
            .map(|t| t.topic.len())
            .max()
            .unwrap_or(5)
            .max(5);
        let tw = info
            .topics
            .iter()
            .map(|t| t.type_name.len())
            .max()
            .unwrap_or(4)
            .max(4);
        println!("  {:<w$}  {:<tw$}  {:>9}", "topic", "type", "messages");
        for t in &info.topics {
            println!("  {:<w$}  {:<tw$}  {:>9}", t.topic, t.type_name, t.count);
        }
        println!("  TF frames: {}", info.frames.join(", "));
        match (&info.scan_topic, &info.pose_source, &info.problem) {
            (Some(s), Some(p), _) => {
                println!("map would read scans from {s}, poses from {p}")
            }
            (_, _, Some(problem)) => println!("map cannot read it as it is: {problem}"),
            _ => {}
        }
        for w in &info.warnings {
            println!("warning: {w}");
        }
        return Ok(());
    }
    let mut r = crate::log::open_scans(input, &read)?;
    let scans = r.try_fold(0u64, |n, s| s.map(|_| n + 1))?;
    let stats = r.stats();
    if a.json {
        println!("{}", serde_json::to_string_pretty(stats)?);
    } else {
        println!(
            "{}: {} log, {} scans, {} odometry messages, {} lines",
            input.display(),
            stats.format,
            scans,
            stats.odom,
            stats.lines
        );
    }
    Ok(())
}

fn info() -> Result<()> {
    let adapters = crate::gpu::list_adapters();
    if adapters.is_empty() {
        println!("no GPU adapter found: {}", crate::gpu::NO_ADAPTER_FIX);
    }
    for (i, (info, limits, features)) in adapters.iter().enumerate() {
        println!("adapter {i}: {}", crate::gpu::describe(info));
        println!("  driver: {} {}", info.driver, info.driver_info);
        println!(
            "  limits: max_storage_buffer_binding_size {} MiB, max_buffer_size {} MiB, max_compute_workgroups_per_dimension {}, max_compute_invocations_per_workgroup {}, subgroup size {}..{}",
            limits.max_storage_buffer_binding_size >> 20,
            limits.max_buffer_size >> 20,
            limits.max_compute_workgroups_per_dimension,
            limits.max_compute_invocations_per_workgroup,
            info.subgroup_min_size,
            info.subgroup_max_size,
        );
        let f = |name: &str, flag: wgpu::Features| {
            format!(
                "{name}={}",
                if features.contains(flag) { "yes" } else { "no" }
            )
        };
        println!(
            "  features: {} {} {} {}",
            f("SHADER_F64", wgpu::Features::SHADER_F64),
            f("SHADER_INT64", wgpu::Features::SHADER_INT64),
            f("SUBGROUP", wgpu::Features::SUBGROUP),
            f("TIMESTAMP_QUERY", wgpu::Features::TIMESTAMP_QUERY)
        );
    }
    match crate::gpu::Gpu::shared() {
        Ok(g) => println!("fieldmap would use: {}", g.describe()),
        Err(e) => println!("fieldmap cannot use a GPU: {e}"),
    }
    Ok(())
}
