//! How readings are interpreted: the sensor's no-return value (detected or given), obstacle thickness,
//! the max-range-as-free switch, and the beam model each scan gets.
//!
//! No-return detection: each laser writes its own code when nothing comes back (81.91, 81.83, ~51.1,
//! 50.0, 32.767 m, 8.18–8.19 m in the logs of `data/`; see their SOURCE.md). Such a code is the
//! *most common per-scan maximum* of a log, because most scans contain at least one beam with no
//! return. So: take the mode of the per-scan maxima; if it falls in a known code's interval, every
//! reading at or above the interval's lower end is "no hit". Otherwise no reading is a no-return
//! (unless the log states a max range, as ROBOTLASER1 does, or the user passes `--max-range`).

use kernels_ref::beams::BeamModel;
use std::collections::BTreeMap;

use crate::scan::Scan;

/// Known no-return codes as `[lo, hi]` intervals (metres). Readings ≥ `lo` count as no return.
pub const NO_RETURN_CODES: &[(f64, f64)] = &[
    (8.18, 8.20),   // SICK LMS in 8 m mode (8.183–8.191)
    (32.70, 32.77), // 16-bit millimetre code 32.767 (and 32.763)
    (49.99, 50.01), // capped at 50 m
    (51.00, 51.20), // ~51.05–51.11 (ACES, Infinite Corridor)
    (81.80, 82.00), // SICK LMS 81.83 / 81.91
];

/// User-facing sensor options (CLI flags), resolved per log into a [`BeamModel`].
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SensorConfig {
    /// `--max-range`: readings at or above it are no return (overrides detection and the log's value).
    pub max_range: Option<f64>,
    /// `--max-range-free`: no-return beams mark their ray free up to [`SensorConfig::free_range`].
    pub max_range_is_free: bool,
    /// How far a free no-return beam clears (default: the no-return value, capped by the usable range).
    pub free_range: Option<f64>,
    /// `--usable-range`: returns beyond it are clipped to it and count as free only.
    pub usable_range: Option<f64>,
    /// Obstacle thickness α in metres (default: one cell).
    pub alpha: Option<f64>,
    /// Integrate every scan over its pose distribution by sigma points (docs/methods.md I.6; see
    /// [`super::scan_beams`]). `map static` turns it on when the log carries pose covariances
    /// (unless `--mean-poses`).
    #[serde(default)]
    pub pose_uncertainty: bool,
}

/// The no-return rule in force for a log, with where it came from (for report.json).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct NoReturn {
    /// Readings at or above this are no return; `None`: every reading is a return (except where a
    /// scan states its own max range).
    pub threshold: Option<f64>,
    /// How it was decided, in words.
    pub source: String,
}

impl SensorConfig {
    /// The beam model of one scan.
    pub fn model_for(&self, scan: &Scan, no_return: &NoReturn, resolution: f64) -> BeamModel {
        let nr = self
            .max_range
            .or_else(|| match (scan.sensor_max, no_return.threshold) {
                (Some(m), Some(t)) => Some((m as f64).min(t)),
                (Some(m), None) => Some(m as f64),
                (None, t) => t,
            })
            .unwrap_or(f64::INFINITY);
        let usable = self.usable_range.unwrap_or(f64::INFINITY);
        BeamModel {
            alpha: self.alpha.unwrap_or(resolution),
            no_return: nr,
            max_range_is_free: self.max_range_is_free,
            free_range: self.free_range.unwrap_or(nr).min(usable),
            usable_range: usable,
        }
    }
}

/// Pass-1 statistics: per-scan maxima and bounding boxes of hit points under each candidate rule.
#[derive(Debug)]
pub struct Detector {
    max_hist: BTreeMap<i64, u64>,
    scans: u64,
    pose_box: BBox,
    /// One box per candidate threshold: `candidates[j]` → `boxes[j]`; the last box has no threshold.
    candidates: Vec<f64>,
    boxes: Vec<BBox>,
    usable: f64,
    /// Per scan: its sensor position, source line and farthest return (for dropping outliers).
    poses: Vec<(f64, f64, u64, f32)>,
}

/// How far (metres) beyond the span of the central 98 % of poses, plus that span again, a pose must
/// lie to be dropped from the default bounds as an outlier (a corrupt pose at 1e5 m would otherwise
/// make the grid cover it, and a run allocate gigabytes for nothing).
pub const OUTLIER_POSE_MARGIN: f64 = 100.0;

#[derive(Debug, Clone, Copy)]
struct BBox([f64; 4]);

impl BBox {
    const EMPTY: BBox = BBox([
        f64::INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::NEG_INFINITY,
    ]);
    fn add(&mut self, x: f64, y: f64) {
        let b = &mut self.0;
        b[0] = b[0].min(x);
        b[1] = b[1].min(y);
        b[2] = b[2].max(x);
        b[3] = b[3].max(y);
    }
    fn union(self, o: BBox) -> BBox {
        BBox([
            self.0[0].min(o.0[0]),
            self.0[1].min(o.0[1]),
            self.0[2].max(o.0[2]),
            self.0[3].max(o.0[3]),
        ])
    }
}

impl Detector {
    /// A detector for the given options (a user `--max-range` is the only candidate when given).
    pub fn new(sensor: &SensorConfig) -> Self {
        let candidates: Vec<f64> = match sensor.max_range {
            Some(m) => vec![m],
            None => NO_RETURN_CODES.iter().map(|c| c.0).collect(),
        };
        Detector {
            max_hist: BTreeMap::new(),
            scans: 0,
            pose_box: BBox::EMPTY,
            boxes: vec![BBox::EMPTY; candidates.len() + 1],
            candidates,
            usable: sensor.usable_range.unwrap_or(f64::INFINITY),
            poses: Vec::new(),
        }
    }

    /// Take one scan into account.
    pub fn add(&mut self, scan: &Scan) {
        self.scans += 1;
        let p = scan.sensor_pose;
        self.pose_box.add(p.x, p.y);
        let own_max = scan.sensor_max.map_or(f64::INFINITY, |m| m as f64);
        let mut max = 0.0f32;
        for (i, &z) in scan.ranges.iter().enumerate() {
            max = max.max(z);
            let z = z as f64;
            if z.is_nan() || z <= 0.0 || z >= own_max || z > self.usable {
                continue;
            }
            let a = scan.beam_angle(i);
            let (x, y) = (p.x + z * a.cos(), p.y + z * a.sin());
            for (j, &c) in self.candidates.iter().enumerate() {
                if z < c {
                    self.boxes[j].add(x, y);
                }
            }
            let last = self.boxes.len() - 1;
            self.boxes[last].add(x, y);
        }
        self.poses.push((p.x, p.y, scan.source_line, max));
        if !scan.ranges.is_empty() {
            *self
                .max_hist
                .entry((max as f64 * 100.0).round() as i64)
                .or_default() += 1;
        }
    }

    /// The source lines of outlier poses: beyond [`OUTLIER_POSE_MARGIN`] plus the span of the
    /// central 98 % of poses on either axis (none for a log of fewer than 100 scans: too few to
    /// tell an outlier from a trajectory), and the bounds of the other scans, their poses grown by
    /// their farthest reading (looser than the hit points' box, which cannot be recomputed).
    fn outliers(&self) -> Option<(Vec<u64>, BBox)> {
        let n = self.poses.len();
        if n < 100 {
            return None;
        }
        let fence = |axis: usize| -> (f64, f64) {
            let mut v: Vec<f64> = self
                .poses
                .iter()
                .map(|p| if axis == 0 { p.0 } else { p.1 })
                .filter(|v| v.is_finite())
                .collect();
            v.sort_by(f64::total_cmp);
            let (lo, hi) = (v[v.len() / 100], v[v.len() - 1 - v.len() / 100]);
            let m = hi - lo + OUTLIER_POSE_MARGIN;
            (lo - m, hi + m)
        };
        let (fx, fy) = (fence(0), fence(1));
        let inside =
            |p: &(f64, f64, u64, f32)| (fx.0..=fx.1).contains(&p.0) && (fy.0..=fy.1).contains(&p.1);
        let out: Vec<u64> = self
            .poses
            .iter()
            .filter(|p| !inside(p))
            .map(|p| p.2)
            .collect();
        if out.is_empty() {
            return None;
        }
        let mut b = BBox::EMPTY;
        for p in self.poses.iter().filter(|p| inside(p)) {
            let r = if p.3.is_finite() { p.3 as f64 } else { 0.0 }.min(self.usable);
            b.add(p.0 - r, p.1 - r);
            b.add(p.0 + r, p.1 + r);
        }
        Some((out, b))
    }

    /// The no-return rule, the bounds `[min_x, min_y, max_x, max_y]` of poses and hit points under
    /// it and the source lines of the outlier poses left out of them (see [`Self::outliers`]).
    pub fn finish(self, sensor: &SensorConfig) -> (NoReturn, [f64; 4], Vec<u64>) {
        let (rule, j) = if let Some(m) = sensor.max_range {
            (
                NoReturn {
                    threshold: Some(m),
                    source: format!("--max-range {m} m"),
                },
                Some(0),
            )
        } else {
            let mode = self
                .max_hist
                .iter()
                .max_by_key(|(v, n)| (**n, -**v))
                .map(|(v, n)| (*v as f64 / 100.0, *n));
            match mode.and_then(|(v, n)| {
                NO_RETURN_CODES
                    .iter()
                    .position(|c| v >= c.0 - 1e-9 && v <= c.1)
                    .map(|j| (v, n, j))
            }) {
                Some((v, n, j)) => (
                    NoReturn {
                        threshold: Some(NO_RETURN_CODES[j].0),
                        source: format!(
                            "detected: {v} m is the maximum of {n} of {} scans, a known no-return code; readings >= {} m are no return",
                            self.scans, NO_RETURN_CODES[j].0
                        ),
                    },
                    Some(j),
                ),
                None => (
                    NoReturn {
                        threshold: None,
                        source: match mode {
                            Some((v, n)) => format!(
                                "none detected (most common scan maximum {v} m in {n} of {} scans is no known code); every reading below a scan's own max range is a return",
                                self.scans
                            ),
                            None => "none detected (no readings)".into(),
                        },
                    },
                    None,
                ),
            }
        };
        let hits = match j {
            Some(j) => self.boxes[j],
            None => self.boxes[self.boxes.len() - 1],
        };
        let b = self.pose_box.union(hits);
        match self.outliers() {
            Some((out, inliers)) => {
                // The exact box, clipped to the inliers' reach.
                let c = BBox([
                    b.0[0].max(inliers.0[0]),
                    b.0[1].max(inliers.0[1]),
                    b.0[2].min(inliers.0[2]),
                    b.0[3].min(inliers.0[3]),
                ]);
                (rule, c.0, out)
            }
            None => (rule, b.0, Vec::new()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scan::Pose2;

    fn scan(ranges: Vec<f32>) -> Scan {
        Scan {
            source_line: 1,
            timestamp: 0.0,
            sensor_pose: Pose2::new(0.0, 0.0, 0.0),
            pose_cov: None,
            angle_start: -std::f64::consts::FRAC_PI_2,
            angle_step: std::f64::consts::PI / (ranges.len() as f64 - 1.0),
            sensor_max: None,
            ranges,
        }
    }

    #[test]
    fn detects_the_common_no_return_code_and_ignores_it_for_bounds() {
        let cfg = SensorConfig::default();
        let mut d = Detector::new(&cfg);
        for i in 0..20 {
            d.add(&scan(vec![1.0, 2.0 + i as f32 * 0.01, 81.83]));
        }
        d.add(&scan(vec![1.0, 70.0, 2.0])); // one genuine long return
        let (rule, b, _) = d.finish(&cfg);
        assert_eq!(rule.threshold, Some(81.80), "{}", rule.source);
        assert!(
            b[2] < 75.0 && b[2] > 60.0 && b[3] <= 2.3,
            "bounds {b:?} must include the 70 m return but no 81.83 m one"
        );
    }

    #[test]
    fn no_code_means_every_reading_is_a_return() {
        let cfg = SensorConfig::default();
        let mut d = Detector::new(&cfg);
        d.add(&scan(vec![1.0, 4.2, 3.0]));
        d.add(&scan(vec![1.0, 5.0, 3.0]));
        let (rule, _, _) = d.finish(&cfg);
        assert_eq!(rule.threshold, None, "{}", rule.source);
    }

    /// A trajectory of 300 poses along 30 m with one corrupt pose at 1e5 m: the default bounds
    /// leave it out (and say which scan it was); without the outlier nothing is dropped.
    #[test]
    fn an_outlier_pose_is_left_out_of_the_bounds() {
        let cfg = SensorConfig::default();
        let mut d = Detector::new(&cfg);
        let mut clean = Detector::new(&cfg);
        for i in 0..300u64 {
            let mut s = scan(vec![2.0, 2.0, 2.0]);
            s.source_line = i + 1;
            s.sensor_pose = Pose2::new(i as f64 * 0.1, 0.0, 0.0);
            clean.add(&s);
            if i == 150 {
                s.sensor_pose.x = 1e5;
            }
            d.add(&s);
        }
        let (_, b, out) = d.finish(&cfg);
        assert_eq!(out, vec![151], "the outlier's line");
        assert!(
            b[2] < 40.0 && b[0] > -5.0,
            "bounds {b:?} without the outlier"
        );
        let (_, bc, none) = clean.finish(&cfg);
        assert!(none.is_empty());
        assert!((bc[2] - 31.9).abs() < 0.2, "{bc:?}");
    }
}
