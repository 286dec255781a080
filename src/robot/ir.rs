//! The IR range sensor model (docs/methods.md I.2, the thesis's Fig. 6.5) of a Sharp-type
//! triangulating distance sensor read by the mbed's 16-bit `AnalogIn::read_u16()`.
//!
//! ```text
//! volts        V = raw/65535 · v_ref                     (v_ref = 3.3 V on the mbed)
//! forward      V(d) = k0 + k1/(d + k2)                   (d in metres)
//! inverse      d(V) = k1/(V − k0) − k2
//! validity     d ∈ [d_min, d_max]:  V > V(d_min) → TooClose,  V ≤ k0 or d(V) > d_max → MaxRange
//! noise        σ_z(d) = σ0 + σ1 d²
//! ```
//! A Sharp sensor's output rises as the target approaches down to about `d_min` and then falls
//! again, so a voltage above `V(d_min)` is ambiguous (it could come from the far side of the peak
//! or from a target closer than `d_min`) and is discarded rather than guessed.
//!
//! Calibration ([`fit`]) minimises the **distance** residuals `Σ (d(V_i) − d_i)²` by
//! Levenberg–Marquardt over `(k0, k1, k2)`: the mapper consumes distances, so that is where the
//! error should be small. The start is the linear least-squares fit of `1/d` against `V` with
//! `k2 = 0` (the model is then exactly linear: `1/d = (V − k0)/k1`).
//!
//! Range noise ([`fit_noise`]) is fitted by least squares of `|d_meas − d_true|·√(π/2)` on
//! `[1, d²]`: for a zero-mean Gaussian residual `E|r| = σ√(2/π)`, so the scaled absolute residual
//! is an unbiased per-sample estimate of `σ(d)` that, unlike the squared residual, is linear in
//! `σ0, σ1` and not dominated by a few large errors.

use std::path::Path;

use nalgebra::{DMatrix, DVector};

use crate::error::{Error, Location, Result};

/// A calibrated IR range sensor (see the module docs for the equations).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IrCurve {
    /// Voltage offset `k0` (V): the asymptote at infinite distance.
    pub k0: f64,
    /// Scale `k1` (V·m).
    pub k1: f64,
    /// Distance offset `k2` (m).
    pub k2: f64,
    /// Nearest valid distance (m); closer readings are on the ambiguous branch.
    pub d_min: f64,
    /// Farthest valid distance (m); farther readings are max-range.
    pub d_max: f64,
    /// Constant part of the range noise σ (m).
    pub sigma0: f64,
    /// Quadratic part of the range noise σ (1/m).
    pub sigma1: f64,
    /// ADC reference voltage (V): full scale of `read_u16()`.
    pub v_ref: f64,
}

/// One interpreted IR reading.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum IrReading {
    /// A valid range (m), in `[d_min, d_max]`.
    Range(f64),
    /// Nothing within `d_max`.
    MaxRange,
    /// Above `V(d_min)`: the ambiguous near branch, discarded.
    TooClose,
}

/// A fitted inverse model `d(V) = k1/(V − k0) − k2`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InverseFit {
    /// Voltage offset (V).
    pub k0: f64,
    /// Scale (V·m).
    pub k1: f64,
    /// Distance offset (m).
    pub k2: f64,
    /// Root-mean-square distance residual of the fit (m).
    pub rms_m: f64,
    /// Levenberg–Marquardt iterations used.
    pub iterations: usize,
}

/// A typical-curve table `(distance m, volts)` for a GP2Y0A41SK0F-type sensor (4–30 cm) with the
/// shape of its datasheet's "analog output voltage vs distance" figure: the curve of this model
/// through ≈ 2.75 V at 4 cm, ≈ 1.3 V at 10 cm and ≈ 0.4 V at 30 cm, rounded to 10 mV. These are
/// typical-curve values, **not a calibration** of any particular sensor: calibrate real ones.
pub const GP2Y0A41_TYPICAL: [(f64, f64); 10] = [
    (0.04, 2.75),
    (0.05, 2.33),
    (0.06, 2.02),
    (0.08, 1.59),
    (0.10, 1.30),
    (0.12, 1.09),
    (0.15, 0.88),
    (0.20, 0.65),
    (0.25, 0.50),
    (0.30, 0.40),
];

impl IrCurve {
    /// A GP2Y0A41SK0F-type sensor (4–30 cm) on the mbed (3.3 V ADC reference). `(k0, k1, k2)`
    /// are [`fit`] of [`GP2Y0A41_TYPICAL`] (typical-curve values, not a calibration; a test
    /// checks they are that fit). The noise, 2 mm + 0.1·d², is a plausible guess (≈ 1 cm at
    /// 30 cm) until [`fit_noise`] is run on repeated readings.
    pub fn gp2y0a41() -> Self {
        IrCurve {
            k0: -0.144_110_079_363,
            k1: 0.174_481_522_780,
            k2: 0.020_591_346_657,
            d_min: 0.04,
            d_max: 0.30,
            sigma0: 0.002,
            sigma1: 0.1,
            v_ref: 3.3,
        }
    }

    /// The same sensor with its inverse model replaced by a fit.
    pub fn with_fit(mut self, fit: &InverseFit) -> Self {
        (self.k0, self.k1, self.k2) = (fit.k0, fit.k1, fit.k2);
        self
    }

    /// Check the parameters (e.g. after deserialising a file).
    pub fn validate(&self) -> Result<()> {
        let all = [
            self.k0,
            self.k1,
            self.k2,
            self.d_min,
            self.d_max,
            self.sigma0,
            self.sigma1,
            self.v_ref,
        ];
        if all.iter().any(|v| !v.is_finite()) {
            return Err(Error::Param(format!(
                "IR curve has non-finite values: {self:?}"
            )));
        }
        if self.k1 <= 0.0 {
            return Err(Error::Param(format!(
                "IR curve k1 = {} must be > 0 (voltage falls with distance)",
                self.k1
            )));
        }
        if !(self.d_min + self.k2 > 0.0 && self.d_min < self.d_max) {
            return Err(Error::Param(format!(
                "IR curve needs 0 < d_min + k2 and d_min < d_max, got d_min = {}, d_max = {}, k2 = {}",
                self.d_min, self.d_max, self.k2
            )));
        }
        if self.sigma0 < 0.0 || self.sigma1 < 0.0 || self.v_ref <= 0.0 {
            return Err(Error::Param(format!(
                "IR curve needs sigma0, sigma1 ≥ 0 and v_ref > 0, got {}, {}, {}",
                self.sigma0, self.sigma1, self.v_ref
            )));
        }
        Ok(())
    }

    /// ADC counts of `read_u16()` to volts.
    pub fn adc_to_volts(&self, raw: u16) -> f64 {
        f64::from(raw) / 65535.0 * self.v_ref
    }

    /// Forward model `V(d)`.
    pub fn volts(&self, d: f64) -> f64 {
        self.k0 + self.k1 / (d + self.k2)
    }

    /// Inverse model `d(V)`, without any validity check.
    pub fn distance(&self, v: f64) -> f64 {
        self.k1 / (v - self.k0) - self.k2
    }

    /// Range noise σ_z(d) (m).
    pub fn sigma(&self, d: f64) -> f64 {
        self.sigma0 + self.sigma1 * d * d
    }

    /// Interpret a raw ADC reading.
    pub fn reading(&self, raw: u16) -> IrReading {
        self.reading_volts(self.adc_to_volts(raw))
    }

    /// Interpret a voltage.
    pub fn reading_volts(&self, v: f64) -> IrReading {
        if v > self.volts(self.d_min) {
            return IrReading::TooClose;
        }
        if v <= self.k0 {
            return IrReading::MaxRange;
        }
        let d = self.distance(v);
        if d > self.d_max {
            IrReading::MaxRange
        } else {
            // V ≤ V(d_min) already means d ≥ d_min; the max only absorbs rounding.
            IrReading::Range(d.max(self.d_min))
        }
    }
}

/// Least-squares fit of `d(V) = k1/(V − k0) − k2` to calibration pairs `(d m, V)` (see the module
/// docs). Errors: fewer than 3 pairs, non-finite values, `d ≤ 0`, voltages that do not fall with
/// distance, and no convergence.
pub fn fit(pairs: &[(f64, f64)]) -> Result<InverseFit> {
    if pairs.len() < 3 {
        return Err(Error::Param(format!(
            "IR fit needs at least 3 (distance, volts) pairs, got {}",
            pairs.len()
        )));
    }
    if let Some(&(d, v)) = pairs
        .iter()
        .find(|(d, v)| !d.is_finite() || !v.is_finite() || *d <= 0.0)
    {
        return Err(Error::Param(format!(
            "IR fit needs finite pairs with distance > 0, got ({d}, {v})"
        )));
    }
    let n = pairs.len() as f64;
    let v_min = pairs.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
    let v_max = pairs.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max);
    if v_max - v_min <= 1e-9 * v_max.abs().max(1.0) {
        return Err(Error::Param(format!(
            "IR fit needs different voltages, all are ≈ {v_min} V"
        )));
    }

    // Start: 1/d = a V + c (k2 = 0), so k1 = 1/a, k0 = −c/a.
    let (mv, my) = pairs.iter().fold((0.0, 0.0), |(sv, sy), &(d, v)| {
        (sv + v / n, sy + 1.0 / d / n)
    });
    let (svv, svy) = pairs.iter().fold((0.0, 0.0), |(svv, svy), &(d, v)| {
        (svv + (v - mv) * (v - mv), svy + (v - mv) * (1.0 / d - my))
    });
    let a = svy / svv;
    if a <= 0.0 {
        return Err(Error::Param(
            "IR fit: the voltage does not fall with distance in these pairs (check the columns)"
                .into(),
        ));
    }
    let mut k0 = -(my - a * mv) / a;
    let mut k1 = 1.0 / a;
    if k0 >= v_min {
        // A poor linear start can put the pole inside the data; move it below and refit k1.
        k0 = v_min - 0.5 * (v_max - v_min);
        let (sdu, suu) = pairs.iter().fold((0.0, 0.0), |(sdu, suu), &(d, v)| {
            let u = 1.0 / (v - k0);
            (sdu + d * u, suu + u * u)
        });
        k1 = sdu / suu;
    }
    let mut p = DVector::from_vec(vec![k0, k1, 0.0]);

    let residuals = |p: &DVector<f64>| -> Option<DVector<f64>> {
        if p[0] >= v_min {
            return None; // the pole would sit inside the data
        }
        let r = DVector::from_iterator(
            pairs.len(),
            pairs.iter().map(|&(d, v)| p[1] / (v - p[0]) - p[2] - d),
        );
        r.iter().all(|x| x.is_finite()).then_some(r)
    };
    let d_scale = pairs.iter().map(|p| p.0 * p.0).sum::<f64>() / n;
    let mut r = residuals(&p).ok_or_else(|| Error::Param("IR fit: bad start".into()))?;
    let mut cost = r.norm_squared();
    let mut mu = 1e-3;
    const MAX_ITER: usize = 500;
    for it in 1..=MAX_ITER {
        // An exact fit (noiseless data): nothing left to reduce.
        if cost <= 1e-28 * d_scale * n {
            return finish(p, cost, n, it);
        }
        let j = DMatrix::from_fn(pairs.len(), 3, |i, c| {
            let u = 1.0 / (pairs[i].1 - p[0]);
            match c {
                0 => p[1] * u * u,
                1 => u,
                _ => -1.0,
            }
        });
        let jtj = j.transpose() * &j;
        let g = j.transpose() * &r;
        let mut accepted = false;
        while mu < 1e14 {
            let mut a = jtj.clone();
            for k in 0..3 {
                // Marquardt's scaling: the parameters differ by orders of magnitude.
                a[(k, k)] += mu * jtj[(k, k)].max(1e-300);
            }
            let Some(ch) = nalgebra::Cholesky::new(a) else {
                mu *= 10.0;
                continue;
            };
            let step = -ch.solve(&g);
            let cand = &p + &step;
            match residuals(&cand) {
                Some(rc) if rc.norm_squared() < cost => {
                    let c_new = rc.norm_squared();
                    let small_step = step.norm() <= 1e-12 * p.norm();
                    let small_gain = cost - c_new <= 1e-15 * cost;
                    (p, r, cost) = (cand, rc, c_new);
                    mu = (mu / 3.0).max(1e-12);
                    accepted = true;
                    if small_step || small_gain {
                        return finish(p, cost, n, it);
                    }
                    break;
                }
                _ => mu *= 10.0,
            }
        }
        if !accepted {
            // Even a tiny gradient step fails to lower the cost: a stationary point to rounding,
            // provided the gradient really is negligible there.
            let gn = g.norm();
            let scale = (j.norm() * r.norm()).max(1e-300);
            if gn <= 1e-6 * scale {
                return finish(p, cost, n, it);
            }
            return Err(Error::Param(format!(
                "IR fit did not converge: stuck at k0 = {}, k1 = {}, k2 = {} (gradient {gn:e})",
                p[0], p[1], p[2]
            )));
        }
    }
    Err(Error::Param(format!(
        "IR fit did not converge in {MAX_ITER} iterations (last k0 = {}, k1 = {}, k2 = {})",
        p[0], p[1], p[2]
    )))
}

fn finish(p: DVector<f64>, cost: f64, n: f64, iterations: usize) -> Result<InverseFit> {
    if p[1] <= 0.0 {
        return Err(Error::Param(format!(
            "IR fit gives k1 = {} ≤ 0: the pairs do not follow a falling curve",
            p[1]
        )));
    }
    Ok(InverseFit {
        k0: p[0],
        k1: p[1],
        k2: p[2],
        rms_m: (cost / n).sqrt(),
        iterations,
    })
}

/// Fit `σ_z(d) = σ0 + σ1 d²` to repeated readings `(true d, measured d)` by least squares of
/// `|measured − true|·√(π/2)` on `[1, d²]` (see the module docs). Both coefficients are kept
/// non-negative (a negative one would make σ negative somewhere in range): if the unconstrained
/// solution has one negative, the best fit with it at zero is returned. With a single distinct
/// distance only `σ0` is identifiable and `σ1 = 0`. Errors: fewer than 2 samples, non-finite values.
pub fn fit_noise(samples: &[(f64, f64)]) -> Result<(f64, f64)> {
    if samples.len() < 2 {
        return Err(Error::Param(format!(
            "IR noise fit needs at least 2 samples, got {}",
            samples.len()
        )));
    }
    if samples
        .iter()
        .any(|(a, b)| !a.is_finite() || !b.is_finite())
    {
        return Err(Error::Param("IR noise fit: non-finite sample".into()));
    }
    let k = (std::f64::consts::PI / 2.0).sqrt();
    let pts: Vec<(f64, f64)> = samples
        .iter()
        .map(|&(d, m)| (d * d, (m - d).abs() * k))
        .collect();
    let n = pts.len() as f64;
    let (sx, sy, sxx, sxy) = pts.iter().fold((0.0, 0.0, 0.0, 0.0), |a, &(x, y)| {
        (a.0 + x, a.1 + y, a.2 + x * x, a.3 + x * y)
    });
    let det = n * sxx - sx * sx;
    let only_s0 = (sy / n, 0.0);
    if det <= 1e-12 * n * sxx {
        return Ok(only_s0);
    }
    let s1 = (n * sxy - sx * sy) / det;
    let s0 = (sy - s1 * sx) / n;
    Ok(if s1 < 0.0 {
        only_s0
    } else if s0 < 0.0 {
        (0.0, sxy / sxx)
    } else {
        (s0, s1)
    })
}

/// Read a calibration table: CSV lines `distance_m,volts`; an optional header line first, blank
/// lines and `#` comments are skipped. Any other malformed line is an error naming the file and
/// line.
pub fn read_calibration_csv(path: &Path) -> Result<Vec<(f64, f64)>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let mut out = Vec::new();
    let mut seen_data_or_header = false;
    for (i, line) in text.lines().enumerate() {
        let lineno = i as u64 + 1;
        let t = line.trim();
        if t.is_empty() || t.starts_with('#') {
            continue;
        }
        let first = !seen_data_or_header;
        seen_data_or_header = true;
        let fields: Vec<&str> = t.split(',').map(str::trim).collect();
        let err = |msg: String| Error::parse(path, Location::Line(lineno), msg);
        if fields.len() != 2 {
            return Err(err(format!(
                "expected 2 fields `distance_m,volts`, found {}",
                fields.len()
            )));
        }
        let parsed = (fields[0].parse::<f64>(), fields[1].parse::<f64>());
        let (d, v) = match parsed {
            (Ok(d), Ok(v)) => (d, v),
            _ if first && t.chars().any(|c| c.is_ascii_alphabetic()) => continue, // header
            (Err(_), _) => return Err(err(format!("distance `{}` is not a number", fields[0]))),
            (_, Err(_)) => return Err(err(format!("voltage `{}` is not a number", fields[1]))),
        };
        if !d.is_finite() || !v.is_finite() || d <= 0.0 {
            return Err(err(format!(
                "need a finite distance > 0 and a finite voltage, got {d}, {v}"
            )));
        }
        out.push((d, v));
    }
    Ok(out)
}

/// Plot a curve and its calibration pairs as a PNG: the left panel is `V(d)` on `[d_min/2,
/// 1.2 d_max]` (160 samples), the right one the measured and the model voltage at each
/// calibration pair (in order of distance) and the distance residual `d(V) − d` in mm.
pub fn plot_curve(curve: &IrCurve, pairs: &[(f64, f64)], path: &Path) -> Result<()> {
    use crate::output::plot::{Panel, SERIES_RGB, write_line_plots};
    let (lo, hi) = (0.5 * curve.d_min, 1.2 * curve.d_max);
    let dense: Vec<f64> = (0..160)
        .map(|i| curve.volts(lo + (hi - lo) * i as f64 / 159.0))
        .collect();
    let mut sorted = pairs.to_vec();
    sorted.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut panels = vec![Panel {
        title: format!("IR V(d), d = {lo:.3}..{hi:.3} m"),
        series: vec![("V(d)".into(), SERIES_RGB[0], dense)],
    }];
    if !sorted.is_empty() {
        panels.push(Panel {
            title: "calibration pairs by distance (V)".into(),
            series: vec![
                (
                    "measured".into(),
                    SERIES_RGB[1],
                    sorted.iter().map(|p| p.1).collect(),
                ),
                (
                    "model".into(),
                    SERIES_RGB[0],
                    sorted.iter().map(|p| curve.volts(p.0)).collect(),
                ),
            ],
        });
        panels.push(Panel {
            title: "distance residual d(V) - d (mm)".into(),
            series: vec![(
                "residual".into(),
                SERIES_RGB[3],
                sorted
                    .iter()
                    .map(|p| 1e3 * (curve.distance(p.1) - p.0))
                    .collect(),
            )],
        });
    }
    write_line_plots(path, &panels, 3)
}

#[cfg(test)]
mod tests {
    use super::*;
    use kernels_ref::rng::SplitMix64;

    fn pairs_of(k: (f64, f64, f64), ds: &[f64]) -> Vec<(f64, f64)> {
        ds.iter().map(|&d| (d, k.0 + k.1 / (d + k.2))).collect()
    }

    #[test]
    fn fit_recovers_known_parameters_from_noiseless_pairs() {
        let truth = (0.12, 0.11, 0.008);
        let ds: Vec<f64> = (0..12).map(|i| 0.04 + 0.025 * i as f64).collect();
        let f = fit(&pairs_of(truth, &ds)).unwrap();
        for (got, want) in [(f.k0, truth.0), (f.k1, truth.1), (f.k2, truth.2)] {
            assert!((got - want).abs() < 1e-8 * want.abs().max(1e-3), "{f:?}");
        }
        assert!(f.rms_m < 1e-10);
        // Also with a pole that the linear start puts on the wrong side, and a negative k2.
        let truth = (-0.3, 0.2, -0.01);
        let f = fit(&pairs_of(truth, &ds)).unwrap();
        assert!(
            (f.k0 - truth.0).abs() < 1e-7 && (f.k2 - truth.2).abs() < 1e-8,
            "{f:?}"
        );
    }

    #[test]
    fn fit_recovers_known_parameters_from_noisy_pairs() {
        // 200 pairs at 4–30 cm with 5 mV of voltage noise (≈ 1.5 % of the signal at 30 cm).
        let truth = (0.12, 0.11, 0.008);
        let mut rng = SplitMix64::new(42);
        let pairs: Vec<(f64, f64)> = (0..200)
            .map(|_| {
                let d = rng.range(0.04, 0.30);
                (d, truth.0 + truth.1 / (d + truth.2) + 0.005 * rng.normal())
            })
            .collect();
        let f = fit(&pairs).unwrap();
        eprintln!("noisy fit {f:?}");
        // Tolerances: 0.02 V on k0, 3 % on k1, 1.5 mm on k2 (a few standard errors).
        assert!((f.k0 - truth.0).abs() < 0.02, "{f:?}");
        assert!((f.k1 - truth.1).abs() < 0.03 * truth.1, "{f:?}");
        assert!((f.k2 - truth.2).abs() < 0.0015, "{f:?}");
        // Distances from the fitted curve are within 2 mm of the true curve over the range.
        let (fc, tc) = (
            IrCurve::gp2y0a41().with_fit(&f),
            IrCurve {
                k0: truth.0,
                k1: truth.1,
                k2: truth.2,
                ..IrCurve::gp2y0a41()
            },
        );
        for i in 0..=26 {
            let d = 0.04 + 0.01 * i as f64;
            assert!((fc.distance(tc.volts(d)) - d).abs() < 0.002, "d = {d}");
        }
    }

    #[test]
    fn default_curve_is_the_fit_of_the_typical_table_and_has_the_datasheet_shape() {
        let f = fit(&GP2Y0A41_TYPICAL).unwrap();
        let c = IrCurve::gp2y0a41();
        c.validate().unwrap();
        eprintln!("GP2Y0A41 typical fit {f:?}");
        assert!((f.k0 - c.k0).abs() < 1e-8 && (f.k1 - c.k1).abs() < 1e-8);
        assert!((f.k2 - c.k2).abs() < 1e-8);
        assert!((c.volts(0.04) - 2.75).abs() < 0.1 && (c.volts(0.30) - 0.40).abs() < 0.05);
        assert!(f.rms_m < 0.001, "typical table fits to {} m", f.rms_m);
    }

    #[test]
    fn reading_branches() {
        let c = IrCurve::gp2y0a41();
        let raw = |v: f64| (v / c.v_ref * 65535.0).round() as u16;
        assert_eq!(c.reading(raw(3.2)), IrReading::TooClose);
        assert_eq!(c.reading(0), IrReading::MaxRange); // 0 V ≤ … far beyond d_max
        assert_eq!(c.reading(raw(0.2)), IrReading::MaxRange);
        match c.reading(raw(c.volts(0.15))) {
            IrReading::Range(d) => assert!((d - 0.15).abs() < 1e-4, "{d}"),
            other => panic!("{other:?}"),
        }
        // Exactly at d_min and d_max the reading is valid.
        assert_eq!(c.reading_volts(c.volts(c.d_min)), IrReading::Range(c.d_min));
        assert!(matches!(
            c.reading_volts(c.volts(c.d_max) + 1e-12),
            IrReading::Range(_)
        ));
        // With k0 > 0, a voltage at or below the asymptote is max-range, not a negative range.
        let c2 = IrCurve { k0: 0.3, ..c };
        assert_eq!(c2.reading_volts(0.25), IrReading::MaxRange);
        assert_eq!(c.adc_to_volts(65535), 3.3);
        assert!((c.sigma(0.3) - (0.002 + 0.1 * 0.09)).abs() < 1e-15);
    }

    #[test]
    fn fit_errors() {
        let msg = |r: Result<InverseFit>| match r {
            Err(Error::Param(m)) => m,
            other => panic!("{other:?}"),
        };
        assert!(msg(fit(&[(0.1, 1.0), (0.2, 0.6)])).contains("at least 3"));
        assert!(msg(fit(&[(0.1, 1.0), (0.2, f64::NAN), (0.3, 0.4)])).contains("finite"));
        assert!(msg(fit(&[(0.1, 1.0), (0.0, 0.7), (0.3, 0.4)])).contains("distance > 0"));
        assert!(msg(fit(&[(0.1, 1.0), (0.2, 1.0), (0.3, 1.0)])).contains("different voltages"));
        assert!(msg(fit(&[(0.1, 0.4), (0.2, 0.7), (0.3, 1.0)])).contains("does not fall"));
    }

    #[test]
    fn noise_fit_recovers_sigma0_and_sigma1() {
        let (s0, s1) = (0.002, 0.1);
        let mut rng = SplitMix64::new(9);
        let samples: Vec<(f64, f64)> = (0..20000)
            .map(|_| {
                let d = rng.range(0.04, 0.30);
                (d, d + (s0 + s1 * d * d) * rng.normal())
            })
            .collect();
        let (f0, f1) = fit_noise(&samples).unwrap();
        eprintln!("noise fit σ0 = {f0}, σ1 = {f1}");
        // 20 000 samples: a few % on each.
        assert!(
            (f0 - s0).abs() < 0.1 * s0 && (f1 - s1).abs() < 0.05 * s1,
            "{f0} {f1}"
        );
        assert_eq!(fit_noise(&[(0.1, 0.11), (0.1, 0.09)]).unwrap().1, 0.0);
        assert!(fit_noise(&[(0.1, 0.1)]).is_err());
    }

    #[test]
    fn csv_reads_pairs_and_names_the_bad_line() {
        let dir = tempfile::tempdir().unwrap();
        let good = dir.path().join("cal.csv");
        std::fs::write(
            &good,
            "distance_m,volts\n0.04, 2.75\n\n# comment\n0.10,1.28\n",
        )
        .unwrap();
        assert_eq!(
            read_calibration_csv(&good).unwrap(),
            vec![(0.04, 2.75), (0.10, 1.28)]
        );
        for (body, line, what) in [
            ("distance_m,volts\n0.04,2.75\n0.1,abc\n", 3, "voltage"),
            ("0.04,2.75\n0.1\n", 2, "2 fields"),
            ("0.04,2.75\ndistance,volts\n", 2, "distance"),
            ("0.04,2.75\n-0.1,1.0\n", 2, "distance > 0"),
            ("0.04,2.75\n0.1,NaN\n", 2, "finite"),
        ] {
            let p = dir.path().join("bad.csv");
            std::fs::write(&p, body).unwrap();
            match read_calibration_csv(&p) {
                Err(e @ Error::Parse { .. }) => {
                    let s = e.to_string();
                    assert!(
                        s.contains("bad.csv")
                            && s.contains(&format!("line {line}"))
                            && s.contains(what),
                        "{s}"
                    );
                }
                other => panic!("{body:?}: {other:?}"),
            }
        }
        assert!(matches!(
            read_calibration_csv(&dir.path().join("missing.csv")),
            Err(Error::Io { .. })
        ));
    }

    #[test]
    fn curve_serde_round_trip_rejects_unknown_fields() {
        let c = IrCurve::gp2y0a41();
        let s = serde_json::to_string(&c).unwrap();
        assert_eq!(serde_json::from_str::<IrCurve>(&s).unwrap(), c);
        let extra = s.replacen('{', "{\"gain\":1.0,", 1);
        assert!(serde_json::from_str::<IrCurve>(&extra).is_err());
    }

    #[test]
    fn plot_is_written() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("ir.png");
        plot_curve(&IrCurve::gp2y0a41(), &GP2Y0A41_TYPICAL, &p).unwrap();
        assert!(std::fs::metadata(&p).unwrap().len() > 100);
    }
}
