//! One function per subcommand. Library errors get `anyhow` context naming what was being done.

use std::path::Path;

use anyhow::{Context, Result, bail};

use super::config::{
    in_input, map_dynamic_config, map_static_config, progress, resolve_backend, spool_stdin,
};
use super::{
    Cli, Command, ConvertArgs, EvalArgs, ExportArgs, InfoArgs, MapCommand, MapDynamicArgs,
    MapStaticArgs, SimDynamicArgs, SimStaticArgs, SimulateCommand,
};
use crate::banded;
use crate::evidence::{NoReturn, SensorConfig};
use crate::log::ReadOptions;
use crate::mapping::{geometry_for, run_static_surveyed, survey_for, write_static_outputs};
use crate::methods::static_map::ogm::OgmParams;
use crate::{eval, output, sim};

/// Run a parsed command line.
pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Demo(a) => super::demo::demo(a),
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
        Command::Compare(a) => super::compare::compare_cmd(a),
        Command::Digest(a) => super::compare::digest_cmd(a),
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
    let (input, _spooled) = spool_stdin(a.input.clone())?;
    let cfg = map_dynamic_config(&a, input)?;
    let backend = resolve_backend(a.evidence.backend, a.evidence.quiet)?;
    let pb = progress(a.evidence.quiet, "dynamic map: scans");
    let input = cfg.source.input.clone();
    let context = |e| in_input(e, &input);
    let run = crate::dynamic_mapping::run_dynamic(&cfg, backend, &pb).map_err(context)?;
    pb.finish_and_clear();
    let set = output::set::OutputSet::begin(&a.out)?;
    crate::dynamic_mapping::write_dynamic_outputs(
        set.dir(),
        &cfg,
        &run,
        backend,
        serde_json::Value::Null,
    )
    .with_context(|| format!("writing outputs to {}", a.out.display()))?;
    set.commit()
        .with_context(|| format!("moving the outputs into {}", a.out.display()))?;
    if !a.evidence.quiet {
        let g = run.layers.geometry;
        let e = &run.em;
        eprintln!(
            "{}: {} steps × {}×{} cells at {} m, {} observations; EM: {} cells, {} converged, \
             {:.1} iterations on average (max {}), {:.1} s; sequences {:.1} s → {}",
            cfg.source.input.display(),
            run.steps.n_steps,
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
    let input = cfg.source.input.clone();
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
                cfg.source.input.display(),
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
            cfg.source.input.display(),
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
