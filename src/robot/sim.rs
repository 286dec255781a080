//! The robot simulator (docs/methods.md J.3, I.1–I.4, I.7): a simulated 3pi follows the line of a
//! [`Track`] under the mbed program's PID line follower, and the frames it would send are recorded
//! beside the truth, so the capture, localisation and mapping pipeline runs without hardware.
//!
//! Every frame period (20 ms) at time `t_k = k·period`, with the true pose `X_k`:
//!
//! 1. **Line sensor**: the array centre `p_s = (x + d_s cos θ, y + d_s sin θ)`, the line's closest
//!    point `q`; the lateral offset `e = (q − p_s)·(−sin θ, cos θ)` (I.4.1, positive: the line is to
//!    the left); `line_position = e/w_half + N(0, line_noise²)` clipped to `[−1, 1]`, or
//!    [`LINE_LOST`] (and flag bit 0) when `|e| > w_half`.
//! 2. **Mark**: flag [`flag::MARK`] when the array centre's arc length passed a mark since the
//!    previous frame (and the line is not lost).
//! 3. **PID** (the mbed program, I.7): `power = kp·pos + ki·Σpos + kd·(pos − pos_prev)` on the
//!    line position as sent (the last seen side, ±1, while lost); `c_R = base + power`,
//!    `c_L = base − power`, clipped to `±max_command` and quantised to the frame's ·10000.
//! 4. **IR**: per sensor, the true range is the track's ray cast from the sensor pose along
//!    `θ + φ` (no wall within `ir_max_range` = 0.40 m: the range is taken as 0.40 m, a low
//!    voltage that reads as max-range); `V = V(d)`, `nsamp` ADC samples each with voltage noise
//!    `√nsamp·|dV/dd|·σ_z(d)` so that their mean has the curve's range noise `σ_z(d)`;
//!    `raw = round(mean of round(V/v_ref·65535))`.
//! 5. The frame `Frame { SENSOR, seq = k mod 2¹⁶, t_ms, ir, line, motor, nsamp, flags }`.
//! 6. **Motion**: the motor commands of frame `k` drive the robot from `t_k` to `t_{k+1}` (the
//!    mbed sets them right after reading the line): true wheel speeds `v = k_true·c·(1 + ε)`,
//!    `ε ~ N(0, slip_sigma²)` per wheel and step, through [`ukf::motion`] (the exact arc of I.3).
//!    The true gains `k_true` differ from the track's nominal `k_L`, `k_R` by a seeded 2–3 %
//!    each ([`true_gains`]), so dead reckoning with the nominal gains drifts.
//!
//! The run stops at the first frame at which the robot has gone `laps` times round (arc length of
//! its axle's projection on the line, unwrapped); that last frame carries zero motor commands.
//!
//! Files ([`write_robot_run`]): `run.fmlog` (the frames as `fieldmap capture` records them, host
//! time = robot time), `truth_poses.csv` (`seq,t_s,x,y,theta`, the true pose at each frame's
//! time), `track.toml` (the track used) and `truth.{exr,pgm,yaml}` (the walls rasterised on the
//! track's grid, [`Track::truth_grid`], as `simulate static` writes them, for `fieldmap eval`).

use std::io::Write as _;
use std::path::Path;

use kernels_ref::rng::SplitMix64;
use nalgebra::DVector;

use super::frame::{Frame, LINE_LOST, flag, kind};
use super::track::Track;
use super::ukf;
use crate::error::{Error, Result};

/// Simulator settings (the robot's nominal parameters live in the [`Track`]).
#[derive(Debug, Clone, PartialEq)]
pub struct RobotSimConfig {
    /// Laps to drive.
    pub laps: usize,
    /// Seed of the true gains and all noise.
    pub seed: u64,
    /// Base motor command of the follower.
    pub base_speed: f64,
    /// Largest motor command magnitude.
    pub max_command: f64,
    /// PID proportional gain (command per unit line position).
    pub kp: f64,
    /// PID integral gain (per frame).
    pub ki: f64,
    /// PID derivative gain (per frame difference).
    pub kd: f64,
    /// Relative error of each true wheel gain: its size is drawn from
    /// `[0.8, 1.2]·gain_error` with a random sign.
    pub gain_error: f64,
    /// Standard deviation of the per-step multiplicative wheel slip.
    pub slip_sigma: f64,
    /// Standard deviation of the line position noise (line-position units; ×`w_half` in metres).
    pub line_noise: f64,
    /// ADC samples averaged per IR reading.
    pub nsamp: u8,
    /// Farthest wall the IR sensors can see (m).
    pub ir_max_range: f64,
}

impl Default for RobotSimConfig {
    fn default() -> Self {
        RobotSimConfig {
            laps: 3,
            seed: 1,
            base_speed: 0.25,
            max_command: 0.3,
            kp: 0.3,
            ki: 0.0,
            kd: 0.6,
            gain_error: 0.025,
            slip_sigma: 0.02,
            line_noise: 0.05,
            nsamp: 8,
            ir_max_range: 0.40,
        }
    }
}

impl RobotSimConfig {
    /// Check the settings.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Param(m));
        if self.laps == 0 || self.laps > 10_000 {
            return bad(format!("laps = {} must be in 1..=10000", self.laps));
        }
        if !(self.base_speed > 0.0
            && self.base_speed <= self.max_command
            && self.max_command <= 1.0)
        {
            return bad(format!(
                "need 0 < base_speed ({}) ≤ max_command ({}) ≤ 1",
                self.base_speed, self.max_command
            ));
        }
        for (n, v) in [
            ("kp", self.kp),
            ("ki", self.ki),
            ("kd", self.kd),
            ("gain_error", self.gain_error),
            ("slip_sigma", self.slip_sigma),
            ("line_noise", self.line_noise),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(format!("{n} = {v} must be finite and ≥ 0"));
            }
        }
        if self.gain_error >= 0.5 || self.slip_sigma >= 0.5 {
            return bad("gain_error and slip_sigma must be below 0.5".into());
        }
        if self.nsamp == 0 {
            return bad("nsamp must be ≥ 1".into());
        }
        if !(self.ir_max_range.is_finite() && self.ir_max_range > 0.0) {
            return bad(format!("ir_max_range = {} must be > 0", self.ir_max_range));
        }
        Ok(())
    }
}

/// A simulated run: the frames and the true pose `(t s, [x, y, θ])` at each frame's time.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotRun {
    /// The frames the robot sent, in order.
    pub frames: Vec<Frame>,
    /// The true pose at each frame's time (same length as `frames`).
    pub truth: Vec<(f64, [f64; 3])>,
}

/// The true wheel gains `[k_L, k_R]` (m/s per unit command) of a run with `cfg`: the track's
/// nominal gains, each off by a seeded `±[0.8, 1.2]·gain_error`.
pub fn true_gains(track: &Track, cfg: &RobotSimConfig) -> [f64; 2] {
    let mut rng = SplitMix64::new(cfg.seed ^ 0x6A09_E667_F3BC_C908);
    let mut draw = |k: f64| {
        let size = cfg.gain_error * rng.range(0.8, 1.2);
        let sign = if rng.uniform() < 0.5 { -1.0 } else { 1.0 };
        k * (1.0 + sign * size)
    };
    let kl = draw(track.robot.k_l);
    let kr = draw(track.robot.k_r);
    [kl, kr]
}

/// Arc-length difference `b − a` on a closed line of length `total`, wrapped to `[−total/2, total/2)`.
fn ds_wrapped(a: f64, b: f64, total: f64) -> f64 {
    (b - a + 0.5 * total).rem_euclid(total) - 0.5 * total
}

/// One IR reading: the raw mean ADC count for true range `d` (m).
fn ir_raw(curve: &super::ir::IrCurve, d: f64, nsamp: u8, rng: &mut SplitMix64) -> u16 {
    // On the ambiguous near branch the output falls again towards zero.
    let v = if d < curve.d_min {
        curve.volts(curve.d_min) * (d / curve.d_min).max(0.0)
    } else {
        curve.volts(d)
    };
    let slope = curve.k1 / (d.max(curve.d_min) + curve.k2).powi(2);
    let sigma_v = slope * curve.sigma(d.max(curve.d_min)) * f64::from(nsamp).sqrt();
    let mut sum = 0.0;
    for _ in 0..nsamp {
        let vs = v + sigma_v * rng.normal();
        sum += (vs / curve.v_ref * 65535.0).round().clamp(0.0, 65535.0);
    }
    (sum / f64::from(nsamp)).round() as u16
}

/// Drive the simulated robot round `track` (see the module docs).
///
/// Errors: [`Error::Param`] for a bad track or config, or a follower that does not finish the
/// laps within three times the time the nominal speed needs (it lost the line).
pub fn simulate_robot(track: &Track, cfg: &RobotSimConfig) -> Result<RobotRun> {
    track
        .check()
        .map_err(|m| Error::Param(format!("track: {m}")))?;
    cfg.validate()?;
    let r = &track.robot;
    let line = &track.line;
    let total = line.length();
    let dt = r.frame_period;
    let gains = true_gains(track, cfg);
    let mut rng = SplitMix64::new(cfg.seed);
    let nominal_speed = 0.5 * (r.k_l + r.k_r) * cfg.base_speed;
    let max_frames = (3.0 * cfg.laps as f64 * total / (nominal_speed * dt)).ceil() as usize + 100;

    let mut x = line.start;
    let mut progress = 0.0;
    let mut s_axle = line.closest([x[0], x[1]]).s;
    let mut s_sensor: Option<f64> = None;
    let mut integral = 0.0;
    let mut prev_pos: Option<f64> = None;
    let mut last_side = 0.0f64;
    let mut frames = Vec::new();
    let mut truth = Vec::new();
    for k in 0usize.. {
        if k >= max_frames {
            return Err(Error::Param(format!(
                "the simulated robot did not finish {} laps in {max_frames} frames ({:.2} laps done): \
                 the line follower lost the line",
                cfg.laps,
                progress / total
            )));
        }
        let t = k as f64 * dt;
        let done = progress >= cfg.laps as f64 * total;
        let (c, s) = (x[2].cos(), x[2].sin());
        let ps = [x[0] + r.d_s * c, x[1] + r.d_s * s];
        let cl = line.closest(ps);
        let e = (cl.point[0] - ps[0]) * -s + (cl.point[1] - ps[1]) * c;
        let noise = cfg.line_noise * rng.normal();
        let mut flags = 0u8;
        let line_raw = if e.abs() > r.w_half {
            flags |= flag::LINE_LOST;
            LINE_LOST
        } else {
            ((e / r.w_half + noise).clamp(-1.0, 1.0) * 10_000.0).round() as i16
        };
        if line_raw != LINE_LOST {
            if let Some(prev) = s_sensor {
                let ds = ds_wrapped(prev, cl.s, total);
                if ds > 0.0
                    && track.marks.iter().any(|&m| {
                        (m - prev).rem_euclid(total) > 0.0 && (m - prev).rem_euclid(total) <= ds
                    })
                {
                    flags |= flag::MARK;
                }
            }
            s_sensor = Some(cl.s);
        }
        // PID on the line position as the mbed reads it.
        let pos = if line_raw == LINE_LOST {
            last_side
        } else {
            let p = f64::from(line_raw) / 10_000.0;
            if p != 0.0 {
                last_side = p.signum();
            }
            p
        };
        integral += pos;
        let deriv = prev_pos.map_or(0.0, |q| pos - q);
        prev_pos = Some(pos);
        let power = cfg.kp * pos + cfg.ki * integral + cfg.kd * deriv;
        let quant = |v: f64| (v.clamp(-cfg.max_command, cfg.max_command) * 10_000.0).round() as i16;
        let motor = if done {
            [0, 0]
        } else {
            [quant(cfg.base_speed - power), quant(cfg.base_speed + power)]
        };
        let mut ir = [0u16; 2];
        for (j, m) in track.ir.mounts.iter().enumerate() {
            let (o, a) = m.world_pose(&x);
            let d = track
                .ray_cast(o, a, cfg.ir_max_range)
                .unwrap_or(cfg.ir_max_range);
            ir[j] = ir_raw(&track.ir.curve, d, cfg.nsamp, &mut rng);
        }
        frames.push(Frame {
            kind: kind::SENSOR,
            seq: (k % 65_536) as u16,
            t_ms: (t * 1000.0).round() as u32,
            ir,
            line: line_raw,
            motor,
            nsamp: cfg.nsamp,
            flags,
        });
        truth.push((t, x));
        if done {
            break;
        }
        let cmd = motor.map(|m| f64::from(m) / 10_000.0);
        let vl = gains[0] * cmd[0] * (1.0 + cfg.slip_sigma * rng.normal());
        let vr = gains[1] * cmd[1] * (1.0 + cfg.slip_sigma * rng.normal());
        let next = ukf::motion(&DVector::from_row_slice(&x), vl, vr, r.wheel_base, dt);
        x = [next[0], next[1], next[2]];
        let s_new = line.closest([x[0], x[1]]).s;
        progress += ds_wrapped(s_axle, s_new, total);
        s_axle = s_new;
    }
    Ok(RobotRun { frames, truth })
}

/// Dead reckoning from `start` with the track's **nominal** gains: the pose at each frame's time,
/// frame `k`'s motor commands driving from its time to frame `k + 1`'s (the simulator's
/// convention, and the mbed's).
pub fn dead_reckon(track: &Track, frames: &[Frame], start: [f64; 3]) -> Vec<[f64; 3]> {
    let r = &track.robot;
    let mut out = Vec::with_capacity(frames.len());
    let mut x = start;
    for (i, f) in frames.iter().enumerate() {
        if i > 0 {
            let p = &frames[i - 1];
            let dt = f64::from(f.t_ms.wrapping_sub(p.t_ms)) / 1000.0;
            let c = p.motor_commands();
            let n = ukf::motion(
                &DVector::from_row_slice(&x),
                r.k_l * c[0],
                r.k_r * c[1],
                r.wheel_base,
                dt,
            );
            x = [n[0], n[1], n[2]];
        }
        out.push(x);
    }
    out
}

/// Laps driven by a sequence of true poses: the unwrapped arc length of their projections on the
/// line, over its length.
pub fn laps_completed(track: &Track, truth: &[(f64, [f64; 3])]) -> f64 {
    let line = &track.line;
    let total = line.length();
    let mut progress = 0.0;
    let mut prev: Option<f64> = None;
    for (_, x) in truth {
        let s = line.closest([x[0], x[1]]).s;
        if let Some(p) = prev {
            progress += ds_wrapped(p, s, total);
        }
        prev = Some(s);
    }
    progress / total
}

/// Distance (m) between the last dead-reckoned pose (nominal gains, from the true start) and the
/// last true pose.
pub fn dead_reckoning_drift(track: &Track, run: &RobotRun) -> f64 {
    let (Some(first), Some(last)) = (run.truth.first(), run.truth.last()) else {
        return 0.0;
    };
    let dr = dead_reckon(track, &run.frames, first.1);
    let end = dr.last().copied().unwrap_or(first.1);
    (end[0] - last.1[0]).hypot(end[1] - last.1[1])
}

/// Write `run.fmlog`, `truth_poses.csv`, `track.toml` and `truth.{exr,pgm,yaml}` into `dir`
/// (created if missing), each atomically (see the module docs for the formats).
pub fn write_robot_run(dir: &Path, track: &Track, run: &RobotRun) -> Result<()> {
    if run.frames.len() != run.truth.len() {
        return Err(Error::Param(format!(
            "a run with {} frames and {} true poses",
            run.frames.len(),
            run.truth.len()
        )));
    }
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    write_fmlog(&dir.join("run.fmlog"), &run.frames)?;
    let csv = dir.join("truth_poses.csv");
    crate::output::write_atomic(&csv, |w| {
        let io = |e| Error::io(&csv, e);
        writeln!(w, "seq,t_s,x,y,theta").map_err(io)?;
        for (f, (t, x)) in run.frames.iter().zip(&run.truth) {
            writeln!(w, "{},{t:.3},{},{},{}", f.seq, x[0], x[1], x[2]).map_err(io)?;
        }
        Ok(())
    })?;
    track.save(&dir.join("track.toml"))?;
    let (geometry, occupied, inside) = track.truth_grid()?;
    crate::sim::write_truth(
        dir,
        &crate::sim::StaticScene {
            geometry,
            occupied,
            inside,
        },
    )
}

/// The frames as an fmlog of robot-frame records (host time = robot time), written to a temporary
/// sibling and renamed over `path`.
fn write_fmlog(path: &Path, frames: &[Frame]) -> Result<()> {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = path.with_file_name(format!(".{name}.tmp-{}", std::process::id()));
    let result = (|| {
        let mut w = crate::log::fmlog::FmlogWriter::create(&tmp)?;
        for f in frames {
            w.append_robot_frame(f.time_s(), &f.encode())?;
        }
        w.finish()?;
        std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.map_err(|e| match e {
        Error::Io { error, .. } => Error::io(path, error),
        e => e,
    })
}

/// Write the frames' bytes to the serial device `port` (115200 baud) in real time, one frame per
/// `period` seconds after the first, as the robot's radio would.
pub fn stream_to_port(port: &Path, frames: &[Frame], period: f64) -> Result<()> {
    let name = port.to_string_lossy().into_owned();
    let io = |e: std::io::Error| Error::io(port, e);
    let mut dev = serialport::new(&name, 115_200)
        .timeout(std::time::Duration::from_secs(1))
        .open()
        .map_err(|e| io(e.into()))?;
    let t0 = std::time::Instant::now();
    for (k, f) in frames.iter().enumerate() {
        let due = t0 + std::time::Duration::from_secs_f64(k as f64 * period);
        if let Some(wait) = due.checked_duration_since(std::time::Instant::now()) {
            std::thread::sleep(wait);
        }
        dev.write_all(&f.encode()).map_err(io)?;
        dev.flush().map_err(io)?;
    }
    Ok(())
}

/// `fieldmap simulate robot`: simulate on `track_path` (default [`Track::builtin`]), write the run
/// into `out`, then stream it to `port` if given; prints a one-line summary unless `quiet`.
pub fn simulate_robot_command(
    out: &Path,
    track_path: Option<&Path>,
    cfg: &RobotSimConfig,
    port: Option<&Path>,
    quiet: bool,
) -> Result<()> {
    let track = match track_path {
        Some(p) => Track::load(p)?,
        None => Track::builtin(),
    };
    let run = simulate_robot(&track, cfg)?;
    write_robot_run(out, &track, &run)?;
    let gains = true_gains(&track, cfg);
    let summary = format!(
        "simulate robot: {} frames, {:.2} laps, {:.1} s of robot time; dead reckoning with the nominal \
         gains ends {:.3} m from the truth (true gains {:.4}/{:.4} m/s vs nominal {:.4}/{:.4}) -> {}",
        run.frames.len(),
        laps_completed(&track, &run.truth),
        run.truth.last().map_or(0.0, |t| t.0),
        dead_reckoning_drift(&track, &run),
        gains[0],
        gains[1],
        track.robot.k_l,
        track.robot.k_r,
        out.display()
    );
    if let Some(p) = port {
        if !quiet {
            println!(
                "streaming {} frames to {} ({:.1} s)",
                run.frames.len(),
                p.display(),
                run.frames.len() as f64 * track.robot.frame_period
            );
        }
        stream_to_port(p, &run.frames, track.robot.frame_period)?;
    }
    if !quiet {
        println!("{summary}");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::ir::IrReading;

    fn run(seed: u64, laps: usize) -> (Track, RobotRun) {
        let t = Track::builtin();
        let cfg = RobotSimConfig {
            seed,
            laps,
            ..RobotSimConfig::default()
        };
        let r = simulate_robot(&t, &cfg).unwrap();
        (t, r)
    }

    #[test]
    fn deterministic_given_the_seed() {
        let (_, a) = run(7, 1);
        let (_, b) = run(7, 1);
        assert_eq!(a, b);
        let (_, c) = run(8, 1);
        assert_ne!(a.frames, c.frames, "another seed, another run");
    }

    #[test]
    fn follows_the_line_and_completes_the_laps() {
        let (t, r) = run(1, 3);
        assert_eq!(r.frames.len(), r.truth.len());
        let w = t.robot.w_half;
        let mut within = 0;
        let mut marks = 0;
        for (f, (_, x)) in r.frames.iter().zip(&r.truth) {
            let ps = [
                x[0] + t.robot.d_s * x[2].cos(),
                x[1] + t.robot.d_s * x[2].sin(),
            ];
            let c = t.line.closest(ps);
            if c.offset.abs() <= w {
                within += 1;
            }
            if f.flags & flag::MARK != 0 {
                marks += 1;
            }
        }
        let frac = within as f64 / r.frames.len() as f64;
        assert!(frac >= 0.99, "within ±w_half for {frac:.4} of frames");
        let lost = r
            .frames
            .iter()
            .filter(|f| f.line_position().is_none())
            .count();
        assert!(lost * 100 <= r.frames.len(), "{lost} frames lost the line");
        let laps = laps_completed(&t, &r.truth);
        assert!((laps - 3.0).abs() < 0.05, "{laps} laps");
        assert_eq!(marks, 6, "two marks a lap, three laps");
        // Frame bookkeeping: 20 ms apart, seq counting, last frame stopped.
        for (k, f) in r.frames.iter().enumerate() {
            assert_eq!(f.t_ms as usize, 20 * k);
            assert_eq!(f.seq as usize, k % 65_536);
            assert_eq!(f.nsamp, 8);
            assert_eq!(f.kind, kind::SENSOR);
        }
        assert_eq!(r.frames.last().unwrap().motor, [0, 0]);
        // All commands within ±0.3.
        assert!(
            r.frames
                .iter()
                .all(|f| f.motor.iter().all(|m| m.abs() <= 3000))
        );
    }

    #[test]
    fn ir_ranges_match_the_truth_within_three_sigma() {
        let (t, r) = run(2, 1);
        let curve = &t.ir.curve;
        let (mut n, mut ok, mut maxrange) = (0, 0, 0);
        for (f, (_, x)) in r.frames.iter().zip(&r.truth) {
            for (j, m) in t.ir.mounts.iter().enumerate() {
                let (o, a) = m.world_pose(x);
                let d = t.ray_cast(o, a, 0.40);
                match d {
                    Some(d)
                        if d >= curve.d_min
                            && d <= curve.d_max - 3.0 * curve.sigma(curve.d_max) =>
                    {
                        n += 1;
                        if let IrReading::Range(z) = curve.reading(f.ir[j])
                            && (z - d).abs() <= 3.0 * curve.sigma(d)
                        {
                            ok += 1;
                        }
                    }
                    None => {
                        maxrange += 1;
                        assert_eq!(
                            curve.reading(f.ir[j]),
                            IrReading::MaxRange,
                            "no wall within 0.40 m reads as max-range"
                        );
                    }
                    _ => {}
                }
            }
        }
        assert!(n > 1000, "{n} in-range readings");
        let frac = ok as f64 / n as f64;
        assert!(
            frac >= 0.99,
            "{frac:.4} of {n} readings within 3σ ({maxrange} max-range)"
        );
    }

    #[test]
    fn dead_reckoning_with_nominal_gains_drifts() {
        let (t, r) = run(1, 3);
        let drift = dead_reckoning_drift(&t, &r);
        assert!(drift > 0.02, "drift {drift} m");
        // With the true gains and no slip, dead reckoning reproduces the truth.
        let cfg = RobotSimConfig {
            laps: 1,
            slip_sigma: 0.0,
            ..RobotSimConfig::default()
        };
        let mut t2 = t.clone();
        let run = simulate_robot(&t2, &cfg).unwrap();
        [t2.robot.k_l, t2.robot.k_r] = true_gains(&t, &cfg);
        let dr = dead_reckon(&t2, &run.frames, run.truth[0].1);
        for (a, (_, b)) in dr.iter().zip(&run.truth) {
            assert!((a[0] - b[0]).hypot(a[1] - b[1]) < 1e-9, "{a:?} vs {b:?}");
        }
    }

    #[test]
    fn writes_the_files() {
        let (t, r) = run(3, 1);
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("run");
        write_robot_run(&out, &t, &r).unwrap();
        let csv = std::fs::read_to_string(out.join("truth_poses.csv")).unwrap();
        let mut lines = csv.lines();
        assert_eq!(lines.next(), Some("seq,t_s,x,y,theta"));
        assert_eq!(lines.count(), r.frames.len());
        assert_eq!(Track::load(&out.join("track.toml")).unwrap(), t);
        let truth = crate::sim::read_truth(&out).unwrap();
        assert_eq!(truth.geometry, t.grid.geometry().unwrap());
        for f in ["truth.pgm", "truth.yaml", "run.fmlog"] {
            assert!(out.join(f).exists(), "{f}");
        }
        let bytes = std::fs::read(out.join("run.fmlog")).unwrap();
        // Header + per frame: u32 len, kind, f64 host time, 24 frame bytes, u32 CRC.
        assert_eq!(bytes.len(), 16 + r.frames.len() * (4 + 1 + 8 + 24 + 4));
        let names: Vec<_> = std::fs::read_dir(&out)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with('.'))
            .collect();
        assert!(names.is_empty(), "no temporary files left: {names:?}");
    }

    #[test]
    fn a_missing_port_is_an_error_naming_it() {
        let (_, r) = run(3, 1);
        let e = stream_to_port(Path::new("/no/such/tty"), &r.frames[..2], 0.02)
            .unwrap_err()
            .to_string();
        assert!(e.contains("/no/such/tty"), "{e}");
    }
}
