//! Offline localisation of a captured run (docs/methods.md I.3–I.5, the thesis's §6.2 and §3.3): dead
//! reckoning, a UKF and an unscented RTS smoother over the robot's frames against a known
//! [`Track`], then the IR readings as one-beam scans with the smoothed poses and their covariances
//! (what `map static` integrates with pose uncertainty, I.6).
//!
//! State `X = (x, y, θ)` of the axle centre. Frame `k` is a sample at robot time `t_k` of the pose
//! `X_k`; its motor commands drive the robot from `t_k` to `t_{k+1}` (the mbed sets them right after
//! reading the sensors), so the prediction to frame `k` uses frame `k−1`'s commands over
//! `Δt = t_k − t_{k−1}` (from `T_MS`: lost frames just lengthen the step). Wheel speeds are the
//! track's nominal gains times the commands (the 3pi has no encoders: the gains' error is what the
//! filter must absorb, hence `q_xy`, `q_θ`). Corrections, each its own UKF update (sigma points
//! regenerated), gated at χ²(0.999):
//! 1. **line offset** (I.4.1) when the line is seen: `z = line_position·w_half`,
//!    `h(X) = (q(p_s) − p_s)·(−sin θ, cos θ)`, `p_s` the sensor array centre, `q` the closest point
//!    of the line; σ = 2 mm;
//! 2. **track mark** (I.4.3) on a frame flagged MARK: `z` = the mark nearest (along the line) to the
//!    predicted array centre, `h(X) = p_s`; σ = 5 mm — the along-track observability the line offset
//!    lacks;
//! 3. **IR range to known walls** (I.4.2), optional (`--ir-updates`): `h(X)` = the track's ray cast
//!    from the sensor pose, `z` the reading through the calibration curve, σ = σ_z(d). Off by
//!    default: the map is what the IR readings are for, and using them for both would count them
//!    twice (and a real arena's walls are what we do not know).
//!
//! Choices where the spec is open: start at the line's start pose with σ = 5 mm, 0.02 rad (the
//! robot is placed there); sigma points α = 1, β = 2, κ = 0 (λ = 0, non-negative mean weights).

use std::path::{Path, PathBuf};

use nalgebra::{DMatrix, DVector};

use super::frame::{Frame, flag, kind};
use super::ir::IrReading;
use super::track::Track;
use super::ukf::{SigmaParams, Ukf, chi2_999, motion, process_noise};
use crate::error::{Error, Location, Result};
use crate::scan::{Pose2, Scan};

/// Localisation parameters.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct LocalizeConfig {
    /// Sigma-point parameters.
    pub sigma: SigmaParams,
    /// Process noise of x and y, m²/s.
    pub q_xy: f64,
    /// Process noise of θ, rad²/s.
    pub q_theta: f64,
    /// Line-offset noise, m.
    pub sigma_line: f64,
    /// Track-mark noise, m.
    pub sigma_mark: f64,
    /// Use IR ranges to the track's walls as measurements too.
    pub ir_updates: bool,
    /// Initial standard deviations (x, y in m; θ in rad).
    pub initial_sigma: [f64; 3],
}

impl Default for LocalizeConfig {
    fn default() -> Self {
        LocalizeConfig {
            sigma: SigmaParams::default(),
            q_xy: 0.01f64.powi(2),
            q_theta: 0.05f64.powi(2),
            sigma_line: 0.002,
            sigma_mark: 0.005,
            ir_updates: false,
            initial_sigma: [0.005, 0.005, 0.02],
        }
    }
}

/// A pose estimate: mean `(x, y, θ)` and 3×3 covariance (row-major).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct PoseEstimate {
    /// Mean.
    pub mean: [f64; 3],
    /// Covariance, row-major.
    pub cov: [f64; 9],
}

/// Counters of a localisation run.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct LocalizeStats {
    /// Sensor frames used.
    pub frames: usize,
    /// Line-offset updates applied / gated.
    pub line_updates: usize,
    /// Line updates rejected by the gate.
    pub line_gated: usize,
    /// Mark updates applied.
    pub mark_updates: usize,
    /// Mark updates rejected by the gate.
    pub mark_gated: usize,
    /// IR updates applied.
    pub ir_updates: usize,
    /// IR updates rejected by the gate.
    pub ir_gated: usize,
    /// Frames whose `T_MS` did not advance (`Δt = 0` steps).
    pub zero_steps: usize,
}

/// The result: per sensor frame its time, dead reckoning, UKF and URTS estimates.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Localization {
    /// Sequence numbers.
    pub seq: Vec<u16>,
    /// Robot time, s (unwrapped).
    pub t: Vec<f64>,
    /// Dead reckoning (nominal gains, no corrections).
    pub dead_reckoning: Vec<[f64; 3]>,
    /// UKF (filtered).
    pub filtered: Vec<PoseEstimate>,
    /// URTS (smoothed).
    pub smoothed: Vec<PoseEstimate>,
    /// Counters.
    pub stats: LocalizeStats,
}

fn to_estimate(m: &DVector<f64>, p: &DMatrix<f64>) -> PoseEstimate {
    let mut cov = [0.0; 9];
    for r in 0..3 {
        for c in 0..3 {
            cov[3 * r + c] = p[(r, c)];
        }
    }
    PoseEstimate {
        mean: [m[0], m[1], m[2]],
        cov,
    }
}

/// Sensor-array centre of pose `x`.
fn array_centre(x: &DVector<f64>, d_s: f64) -> [f64; 2] {
    [x[0] + d_s * x[2].cos(), x[1] + d_s * x[2].sin()]
}

/// Robot time of every frame in seconds, `T_MS` unwrapped across its 2³² ms wrap; an error naming
/// the frame where time runs backwards.
fn frame_times(frames: &[Frame], source: &Path) -> Result<Vec<f64>> {
    let mut out = Vec::with_capacity(frames.len());
    let mut wraps = 0u64;
    for (k, f) in frames.iter().enumerate() {
        if k > 0 {
            let prev = frames[k - 1].t_ms;
            if f.t_ms < prev {
                // A wrap of the u32 millisecond counter (49.7 days) or a reset.
                if prev - f.t_ms > u32::MAX / 2 {
                    wraps += 1;
                } else {
                    return Err(Error::parse(
                        source,
                        Location::Line(k as u64 + 1),
                        format!(
                            "frame {} (seq {}): robot time goes back from {} ms to {} ms",
                            k + 1,
                            f.seq,
                            prev,
                            f.t_ms
                        ),
                    ));
                }
            }
        }
        out.push((wraps * (1u64 << 32) + f.t_ms as u64) as f64 / 1000.0);
    }
    Ok(out)
}

/// Localise `frames` (sensor frames in capture order; other kinds are skipped) against `track`.
/// `source` names the run in errors (the frame index is its record's).
pub fn localize(
    frames: &[Frame],
    track: &Track,
    cfg: &LocalizeConfig,
    source: &Path,
) -> Result<Localization> {
    track
        .check()
        .map_err(|m| Error::Param(format!("track: {m}")))?;
    let frames: Vec<Frame> = frames
        .iter()
        .copied()
        .filter(|f| f.kind == kind::SENSOR)
        .collect();
    if frames.is_empty() {
        return Err(Error::parse(
            source,
            Location::File,
            "the run holds no sensor frames",
        ));
    }
    let t = frame_times(&frames, source)?;
    let r = &track.robot;
    let line = &track.line;
    let ukf = Ukf::new(cfg.sigma, Some(2));
    let speeds = |f: &Frame| {
        let c = f.motor_commands();
        (r.k_l * c[0], r.k_r * c[1])
    };
    let step = |k: usize, x: &DVector<f64>| {
        // From frame k to k + 1 under frame k's commands.
        let (vl, vr) = speeds(&frames[k]);
        motion(x, vl, vr, r.wheel_base, t[k + 1] - t[k])
    };
    let noise = |k: usize| process_noise(cfg.q_xy, cfg.q_theta, (t[k + 1] - t[k]).max(1e-6));

    let x0 = DVector::from_row_slice(&line.start);
    let p0 = DMatrix::from_diagonal(&DVector::from_iterator(
        3,
        cfg.initial_sigma.iter().map(|s| s * s),
    ));
    let mut stats = LocalizeStats {
        frames: frames.len(),
        ..Default::default()
    };
    let mut dead = vec![line.start];
    let mut xd = x0.clone();
    let (mut m, mut p) = (x0, p0);
    let mut filtered: Vec<(DVector<f64>, DMatrix<f64>)> = Vec::with_capacity(frames.len());
    let total = line.length();
    for (k, f) in frames.iter().enumerate() {
        if k > 0 {
            if t[k] == t[k - 1] {
                stats.zero_steps += 1;
            }
            xd = step(k - 1, &xd);
            dead.push([xd[0], xd[1], xd[2]]);
            (m, p) = ukf.predict(&m, &p, |x| step(k - 1, x), &noise(k - 1))?;
        }
        let at = |e: Error| match e {
            Error::Param(msg) => Error::parse(
                source,
                Location::Line(k as u64 + 1),
                format!("frame {} (seq {}): {msg}", k + 1, f.seq),
            ),
            e => e,
        };
        // 1. Line offset.
        if let Some(pos) = f.line_position() {
            let z = DVector::from_element(1, pos * r.w_half);
            let q = DMatrix::from_element(1, 1, cfg.sigma_line * cfg.sigma_line);
            let h = |x: &DVector<f64>| {
                let ps = array_centre(x, r.d_s);
                let c = line.closest(ps);
                let (s, co) = (x[2].sin(), x[2].cos());
                DVector::from_element(1, (c.point[0] - ps[0]) * -s + (c.point[1] - ps[1]) * co)
            };
            let c = ukf
                .correct(&m, &p, h, &z, &q, &[], Some(chi2_999(1)))
                .map_err(at)?;
            if c.applied {
                stats.line_updates += 1;
            } else {
                stats.line_gated += 1;
            }
            (m, p) = (c.m, c.p);
        }
        // 2. Track mark.
        if f.flags & flag::MARK != 0 && !track.marks.is_empty() {
            let s_pred = line.closest(array_centre(&m, r.d_s)).s;
            let ds = |a: f64| {
                let d = (a - s_pred).rem_euclid(total);
                d.min(total - d)
            };
            let mark = track
                .marks
                .iter()
                .copied()
                .min_by(|a, b| ds(*a).total_cmp(&ds(*b)))
                .expect("marks is not empty");
            let pm = line.pose_at(mark);
            let z = DVector::from_row_slice(&pm[..2]);
            let q = DMatrix::from_diagonal_element(2, 2, cfg.sigma_mark * cfg.sigma_mark);
            let h = |x: &DVector<f64>| DVector::from_row_slice(&array_centre(x, r.d_s));
            let c = ukf
                .correct(&m, &p, h, &z, &q, &[], Some(chi2_999(2)))
                .map_err(at)?;
            if c.applied {
                stats.mark_updates += 1;
            } else {
                stats.mark_gated += 1;
            }
            (m, p) = (c.m, c.p);
        }
        // 3. IR ranges to the known walls.
        if cfg.ir_updates {
            let curve = &track.ir.curve;
            for (j, mount) in track.ir.mounts.iter().enumerate() {
                let IrReading::Range(d) = curve.reading(f.ir[j]) else {
                    continue;
                };
                let far = curve.d_max;
                let h = |x: &DVector<f64>| {
                    let (o, a) = mount.world_pose(&[x[0], x[1], x[2]]);
                    DVector::from_element(1, track.ray_cast(o, a, far).unwrap_or(far))
                };
                let sz = curve.sigma(d);
                let z = DVector::from_element(1, d);
                let q = DMatrix::from_element(1, 1, sz * sz);
                let c = ukf
                    .correct(&m, &p, h, &z, &q, &[], Some(chi2_999(1)))
                    .map_err(at)?;
                if c.applied {
                    stats.ir_updates += 1;
                } else {
                    stats.ir_gated += 1;
                }
                (m, p) = (c.m, c.p);
            }
        }
        filtered.push((m.clone(), p.clone()));
    }
    let smoothed = ukf.urts(&filtered, step, noise)?;
    Ok(Localization {
        seq: frames.iter().map(|f| f.seq).collect(),
        t,
        dead_reckoning: dead,
        filtered: filtered.iter().map(|(m, p)| to_estimate(m, p)).collect(),
        smoothed: smoothed.iter().map(|(m, p)| to_estimate(m, p)).collect(),
        stats,
    })
}

/// Position and heading RMSE of one estimate against the truth.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct PoseError {
    /// Position RMSE, m.
    pub position_rmse: f64,
    /// Heading RMSE, rad.
    pub heading_rmse: f64,
    /// Largest position error, m.
    pub position_max: f64,
}

/// RMSE of `est` against `truth` (same length, same frames).
pub fn pose_error(est: &[[f64; 3]], truth: &[[f64; 3]]) -> PoseError {
    let n = est.len().min(truth.len()).max(1) as f64;
    let (mut sp, mut sh, mut mx) = (0.0, 0.0, 0.0f64);
    for (e, t) in est.iter().zip(truth) {
        let d2 = (e[0] - t[0]).powi(2) + (e[1] - t[1]).powi(2);
        sp += d2;
        mx = mx.max(d2.sqrt());
        sh += super::ukf::wrap_angle(e[2] - t[2]).powi(2);
    }
    PoseError {
        position_rmse: (sp / n).sqrt(),
        heading_rmse: (sh / n).sqrt(),
        position_max: mx,
    }
}

/// Read `truth_poses.csv` (`seq,t_s,x,y,theta`, as `simulate robot` writes it).
pub fn read_truth_csv(path: &Path) -> Result<Vec<(u16, [f64; 3])>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || (n == 0 && line.starts_with("seq")) {
            continue;
        }
        let bad = |m: &str| Error::parse(path, Location::Line(n as u64 + 1), m.to_string());
        let f: Vec<&str> = line.split(',').collect();
        if f.len() != 5 {
            return Err(bad("expected 5 fields: seq,t_s,x,y,theta"));
        }
        let seq: u16 = f[0].trim().parse().map_err(|_| bad("bad seq"))?;
        let mut v = [0.0f64; 3];
        for (i, s) in f[2..].iter().enumerate() {
            v[i] = s.trim().parse().map_err(|_| bad("bad number"))?;
            if !v[i].is_finite() {
                return Err(bad("non-finite pose"));
            }
        }
        out.push((seq, v));
    }
    Ok(out)
}

/// The IR readings of `frames` as one-beam scans (the map's input): sensor pose from the robot
/// pose `poses[k]` composed with the mount, and with `with_cov` its covariance `J P Jᵀ`
/// (`J = ∂ sensor pose / ∂ X`); max-range readings become no-return beams (range = `d_max` =
/// the scan's `sensor_max`), too-close ones are dropped.
pub fn ir_scans(
    frames: &[Frame],
    times: &[f64],
    poses: &[PoseEstimate],
    track: &Track,
    with_cov: bool,
) -> Vec<Scan> {
    let curve = &track.ir.curve;
    let frames = frames.iter().filter(|f| f.kind == kind::SENSOR);
    let mut out = Vec::new();
    for (k, ((f, &t), est)) in frames.zip(times).zip(poses).enumerate() {
        for (j, mount) in track.ir.mounts.iter().enumerate() {
            let range = match curve.reading(f.ir[j]) {
                IrReading::Range(d) => d.min(curve.d_max),
                IrReading::MaxRange => curve.d_max,
                IrReading::TooClose => continue,
            };
            let x = est.mean;
            let (o, a) = mount.world_pose(&x);
            let pose_cov = with_cov.then(|| {
                let (c, s) = (x[2].cos(), x[2].sin());
                let j = nalgebra::Matrix3::new(
                    1.0,
                    0.0,
                    -s * mount.x - c * mount.y,
                    0.0,
                    1.0,
                    c * mount.x - s * mount.y,
                    0.0,
                    0.0,
                    1.0,
                );
                let p = nalgebra::Matrix3::from_row_slice(&est.cov);
                let q = j * p * j.transpose();
                let mut out = [0.0; 9];
                for r in 0..3 {
                    for c in 0..3 {
                        out[3 * r + c] = 0.5 * (q[(r, c)] + q[(c, r)]);
                    }
                }
                out
            });
            out.push(Scan {
                source_line: k as u64 + 1,
                timestamp: t,
                sensor_pose: Pose2 {
                    x: o[0],
                    y: o[1],
                    theta: a,
                },
                pose_cov,
                angle_start: 0.0,
                angle_step: 0.0,
                sensor_max: Some(curve.d_max as f32),
                ranges: vec![range as f32],
            });
        }
    }
    out
}

/// Write `scans` as an `.fmlog` atomically (temporary file, then rename).
pub fn write_scans(path: &Path, scans: &[Scan]) -> Result<()> {
    let mut tmp = PathBuf::from(path);
    tmp.set_extension("fmlog.tmp");
    let mut w = crate::log::fmlog::FmlogWriter::create(&tmp)?;
    for s in scans {
        w.append_scan(s)?;
    }
    w.finish()?;
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

/// `poses.csv`: per frame the dead-reckoning, UKF and URTS means and the URTS covariance.
pub fn poses_csv(l: &Localization) -> String {
    let mut s = String::from(
        "seq,t_s,dr_x,dr_y,dr_theta,ukf_x,ukf_y,ukf_theta,urts_x,urts_y,urts_theta,\
         urts_cxx,urts_cxy,urts_cxt,urts_cyy,urts_cyt,urts_ctt\n",
    );
    for k in 0..l.t.len() {
        let (d, f, m) = (l.dead_reckoning[k], l.filtered[k].mean, &l.smoothed[k]);
        let c = m.cov;
        s.push_str(&format!(
            "{},{:.3},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.3e},{:.3e},{:.3e},{:.3e},{:.3e},{:.3e}\n",
            l.seq[k], l.t[k], d[0], d[1], d[2], f[0], f[1], f[2], m.mean[0], m.mean[1], m.mean[2],
            c[0], c[1], c[2], c[4], c[5], c[8]
        ));
    }
    s
}

/// What `fieldmap localize` reports (`report.json`).
#[derive(Debug, Clone, serde::Serialize)]
pub struct LocalizeReport {
    /// The run.
    pub run: PathBuf,
    /// Parameters.
    pub config: LocalizeConfig,
    /// Counters.
    pub stats: LocalizeStats,
    /// Scans written (IR readings kept).
    pub scans: usize,
    /// With `--truth`: dead reckoning, UKF, URTS errors.
    pub dead_reckoning: Option<PoseError>,
    /// UKF error.
    pub filter: Option<PoseError>,
    /// URTS error.
    pub smoother: Option<PoseError>,
    /// Mean URTS position standard deviation, m (√(trace of the xy block / 2)).
    pub smoother_mean_sigma: f64,
}

/// Localise `run` against `track` and write the outputs into `out` (see `fieldmap localize
/// --help`). Returns the report.
pub fn localize_run(
    run: &Path,
    track: &Path,
    out: &Path,
    truth: Option<&Path>,
    cfg: &LocalizeConfig,
) -> Result<LocalizeReport> {
    let track = Track::load(track)?;
    let (captured, _) = super::capture::read_frames(run)?;
    let frames: Vec<Frame> = captured.iter().map(|c| c.frame).collect();
    let l = localize(&frames, &track, cfg, run)?;
    let errors = match truth {
        None => None,
        Some(p) => {
            let t = read_truth_csv(p)?;
            // Match by position, checking the sequence numbers agree.
            if t.len() != l.seq.len() || t.iter().zip(&l.seq).any(|(a, b)| a.0 != *b) {
                return Err(Error::parse(
                    p,
                    Location::File,
                    format!(
                        "{} truth poses do not match the run's {} sensor frames (by seq)",
                        t.len(),
                        l.seq.len()
                    ),
                ));
            }
            let tp: Vec<[f64; 3]> = t.iter().map(|r| r.1).collect();
            let means = |v: &[PoseEstimate]| v.iter().map(|e| e.mean).collect::<Vec<_>>();
            Some((
                pose_error(&l.dead_reckoning, &tp),
                pose_error(&means(&l.filtered), &tp),
                pose_error(&means(&l.smoothed), &tp),
            ))
        }
    };
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let sensor: Vec<Frame> = frames
        .iter()
        .copied()
        .filter(|f| f.kind == kind::SENSOR)
        .collect();
    let scans = ir_scans(&sensor, &l.t, &l.smoothed, &track, true);
    write_scans(&out.join("scans.fmlog"), &scans)?;
    write_scans(
        &out.join("scans_mean.fmlog"),
        &ir_scans(&sensor, &l.t, &l.smoothed, &track, false),
    )?;
    crate::output::atomic::write_atomic_bytes(&out.join("poses.csv"), poses_csv(&l).as_bytes())?;
    let n = l.smoothed.len().max(1) as f64;
    let report = LocalizeReport {
        run: run.to_path_buf(),
        config: *cfg,
        stats: l.stats,
        scans: scans.len(),
        dead_reckoning: errors.map(|e| e.0),
        filter: errors.map(|e| e.1),
        smoother: errors.map(|e| e.2),
        smoother_mean_sigma: l
            .smoothed
            .iter()
            .map(|e| (0.5 * (e.cov[0] + e.cov[4])).sqrt())
            .sum::<f64>()
            / n,
    };
    crate::output::report::write_json(&out.join("report.json"), &report)?;
    Ok(report)
}
