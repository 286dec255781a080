//! Unscented Kalman filter and unscented Rauch–Tung–Striebel smoother (docs/methods.md I.5; thesis
//! eqs. 3.40–3.48; Wan & van der Merwe 2000, Julier 2002, Särkkä 2008), plus the robot's
//! differential-drive motion model (I.3).
//!
//! Naming follows the thesis: `R` is the **process** noise covariance, `Q` the **measurement**
//! noise covariance.
//!
//! Sigma points (scaled unscented transform), for a state of dimension `L`:
//! ```text
//! λ = α²(L + κ) − L
//! χ_0 = m,   χ_i = m + (√((L+λ)P))_i,   χ_{L+i} = m − (√((L+λ)P))_i      (i = 1..L, Cholesky columns)
//! w_m0 = λ/(L+λ),   w_c0 = λ/(L+λ) + 1 − α² + β,   w_mi = w_ci = 1/(2(L+λ))
//! ```
//! Defaults `α = 1, β = 2, κ = 0` (λ = 0, so all mean weights are non-negative).
//!
//! ```text
//! predict:  χ̄_i = F(χ_i);  m⁻ = Σ w_mi χ̄_i;  P⁻ = Σ w_ci (χ̄_i − m⁻)(χ̄_i − m⁻)ᵀ + R
//! correct:  χ = sigma(m⁻, P⁻);  Z_i = h(χ_i);  ẑ = Σ w_mi Z_i
//!           S = Σ w_ci (Z_i − ẑ)(Z_i − ẑ)ᵀ + Q;  C = Σ w_ci (χ_i − m⁻)(Z_i − ẑ)ᵀ
//!           ν = z − ẑ;  d² = νᵀ S⁻¹ ν;  skip if d² > gate
//!           K = C S⁻¹;  m⁺ = m⁻ + K ν;  P⁺ = P⁻ − K S Kᵀ
//! URTS (k = K−2 .. 0):
//!           χ = sigma(m⁺_k, P⁺_k);  χ̄_i = F_k(χ_i);  m̄ = Σ w_mi χ̄_i;  P̄ = Σ w_ci (χ̄_i − m̄)(…)ᵀ + R_k
//!           D = Σ w_ci (χ_i − m⁺_k)(χ̄_i − m̄)ᵀ;  G = D P̄⁻¹
//!           mˢ_k = m⁺_k + G (mˢ_{k+1} − m̄);  Pˢ_k = P⁺_k + G (Pˢ_{k+1} − P̄) Gᵀ
//! ```
//!
//! Angles: the state may have one angular component (`angle_state`, the robot's θ) and a
//! measurement any number (`z_angles`). For those components a weighted mean is the circular mean
//! `atan2(Σ w sin, Σ w cos)` and every difference (sigma point − mean, innovation, smoother
//! correction) is wrapped into (−π, π]; updated means are wrapped too. The circular mean is used
//! even with negative weights (α < 1): it is then no longer a true mean, but it agrees with the
//! linear mean whenever the spread is small, which is the regime where the UT is valid at all.
//! Without angular components every step is plain linear algebra, so on a linear-Gaussian model
//! the filter and the smoother reproduce the Kalman filter and the RTS smoother to rounding.
//!
//! Covariances are symmetrised after every update, and one that is not positive definite (so that
//! no Cholesky factor exists) is reported as [`Error::Param`], never a panic: on real data this
//! means the noise settings or the model are inconsistent, which the caller must hear about.

use std::f64::consts::{PI, TAU};

use nalgebra::{DMatrix, DVector};

use crate::error::{Error, Result};

/// Default process noise of the position per second, `(0.01 m)²/s` (I.3).
pub const Q_XY_DEFAULT: f64 = 0.01 * 0.01;
/// Default process noise of the heading per second, `(0.05 rad)²/s` (I.3).
pub const Q_THETA_DEFAULT: f64 = 0.05 * 0.05;

/// Wrap an angle into (−π, π].
pub fn wrap_angle(a: f64) -> f64 {
    if a > -PI && a <= PI {
        return a; // keep in-range angles bit-exact: the linear case must stay exact
    }
    let r = (a + PI).rem_euclid(TAU) - PI;
    // rem_euclid gives [−π, π); the half-open end is moved so that +π stays +π.
    if r <= -PI { r + TAU } else { r }
}

/// The 0.999 quantile of the χ² distribution with `dim` degrees of freedom: the default
/// innovation gate. Tabulated for 1..=10 (13.8155 = −2 ln 0.001 for dim 2); beyond that the
/// Wilson–Hilferty approximation, which is within 0.6 % there (slightly high, i.e. a
/// slightly looser gate).
pub fn chi2_999(dim: usize) -> f64 {
    const TABLE: [f64; 10] = [
        10.8276, 13.8155, 16.2662, 18.4668, 20.5150, 22.4577, 24.3219, 26.1245, 27.8772, 29.5883,
    ];
    match dim {
        0 => 0.0,
        1..=10 => TABLE[dim - 1],
        _ => {
            let k = dim as f64;
            let z = 3.090_232_306_167_813; // standard normal 0.999 quantile
            let c = 2.0 / (9.0 * k);
            k * (1.0 - c + z * c.sqrt()).powi(3)
        }
    }
}

/// Parameters of the scaled unscented transform (thesis eqs. 3.44–3.48).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SigmaParams {
    /// Spread of the sigma points around the mean.
    pub alpha: f64,
    /// Prior knowledge of the distribution (2 is optimal for a Gaussian).
    pub beta: f64,
    /// Secondary scaling.
    pub kappa: f64,
}

impl Default for SigmaParams {
    fn default() -> Self {
        SigmaParams {
            alpha: 1.0,
            beta: 2.0,
            kappa: 0.0,
        }
    }
}

/// Sigma points with their mean and covariance weights.
#[derive(Debug, Clone)]
pub struct SigmaPoints {
    /// `χ_0 … χ_{2L}`.
    pub points: Vec<DVector<f64>>,
    /// Mean weights `w_m`.
    pub wm: Vec<f64>,
    /// Covariance weights `w_c`.
    pub wc: Vec<f64>,
}

impl SigmaParams {
    /// `λ` for a state of dimension `l`.
    pub fn lambda(&self, l: usize) -> f64 {
        let l = l as f64;
        self.alpha * self.alpha * (l + self.kappa) - l
    }

    /// Mean and covariance weights for dimension `l`; an error when `L + λ ≤ 0` (no real
    /// sigma points) or a parameter is not finite.
    pub fn weights(&self, l: usize) -> Result<(Vec<f64>, Vec<f64>)> {
        if !(self.alpha.is_finite() && self.beta.is_finite() && self.kappa.is_finite()) {
            return Err(Error::Param(format!(
                "UKF sigma parameters must be finite, got {self:?}"
            )));
        }
        let lam = self.lambda(l);
        let s = l as f64 + lam;
        if l == 0 || s <= 0.0 {
            return Err(Error::Param(format!(
                "UKF sigma parameters {self:?} give L + λ = α²(L + κ) = {s} ≤ 0 for L = {l}"
            )));
        }
        let wi = 1.0 / (2.0 * s);
        let mut wm = vec![wi; 2 * l + 1];
        let mut wc = wm.clone();
        wm[0] = lam / s;
        wc[0] = lam / s + 1.0 - self.alpha * self.alpha + self.beta;
        Ok((wm, wc))
    }
}

/// Lower Cholesky factor of a symmetric matrix, or an error naming what it was for.
fn cholesky(p: &DMatrix<f64>, what: &str) -> Result<nalgebra::Cholesky<f64, nalgebra::Dyn>> {
    if p.iter().any(|v| !v.is_finite()) {
        return Err(Error::Param(format!("{what} has non-finite entries")));
    }
    nalgebra::Cholesky::new(symmetrise(p.clone()))
        .ok_or_else(|| Error::Param(format!("{what} is not positive definite")))
}

/// `(P + Pᵀ)/2`: rounding in `P − K S Kᵀ` and in outer-product sums leaves tiny asymmetries that
/// would otherwise accumulate over a long trajectory.
fn symmetrise(p: DMatrix<f64>) -> DMatrix<f64> {
    let t = p.transpose();
    (p + t) * 0.5
}

/// Weighted mean of vectors, circular in the components listed in `angles`.
pub fn weighted_mean(points: &[DVector<f64>], w: &[f64], angles: &[usize]) -> DVector<f64> {
    let n = points.first().map_or(0, |p| p.len());
    let mut m = DVector::zeros(n);
    for (p, &wi) in points.iter().zip(w) {
        m.axpy(wi, p, 1.0);
    }
    for &a in angles {
        let (s, c) = points.iter().zip(w).fold((0.0, 0.0), |(s, c), (p, &wi)| {
            (s + wi * p[a].sin(), c + wi * p[a].cos())
        });
        m[a] = s.atan2(c);
    }
    m
}

/// `a − b`, wrapped in the components listed in `angles`.
pub fn residual(a: &DVector<f64>, b: &DVector<f64>, angles: &[usize]) -> DVector<f64> {
    let mut d = a - b;
    for &i in angles {
        d[i] = wrap_angle(d[i]);
    }
    d
}

/// Wrap the listed components of a vector in place.
fn wrap_components(v: &mut DVector<f64>, angles: &[usize]) {
    for &i in angles {
        v[i] = wrap_angle(v[i]);
    }
}

/// The outcome of [`Ukf::correct`].
#[derive(Debug, Clone)]
pub struct Correction {
    /// Posterior mean `m⁺` (the prior mean when gated).
    pub m: DVector<f64>,
    /// Posterior covariance `P⁺` (the prior covariance when gated).
    pub p: DMatrix<f64>,
    /// False when the gate rejected the measurement.
    pub applied: bool,
    /// Innovation `ν = z − ẑ` (angle components wrapped).
    pub innovation: DVector<f64>,
    /// Innovation covariance `S`.
    pub s: DMatrix<f64>,
    /// Squared Mahalanobis distance `νᵀ S⁻¹ ν`.
    pub d2: f64,
}

/// The result of an unscented transform.
#[derive(Debug, Clone)]
pub struct Transformed {
    /// The sigma points of the input distribution.
    pub sigma: SigmaPoints,
    /// Their images.
    pub images: Vec<DVector<f64>>,
    /// Weighted (circular where asked) mean of the images.
    pub mean: DVector<f64>,
    /// `Σ w_c (image − mean)(image − mean)ᵀ`, without any additive noise.
    pub cov: DMatrix<f64>,
}

/// An unscented Kalman filter / smoother configuration.
#[derive(Debug, Clone, Copy, Default)]
pub struct Ukf {
    /// Sigma-point parameters.
    pub params: SigmaParams,
    /// Index of the angular state component (the robot's θ), if any.
    pub angle_state: Option<usize>,
}

impl Ukf {
    /// A filter with the given sigma parameters and angular state component.
    pub fn new(params: SigmaParams, angle_state: Option<usize>) -> Self {
        Ukf {
            params,
            angle_state,
        }
    }

    /// The state components that are angles, as a slice.
    fn state_angles(&self) -> &[usize] {
        self.angle_state.as_slice()
    }

    /// Sigma points and weights of `N(m, P)`.
    pub fn sigma_points(&self, m: &DVector<f64>, p: &DMatrix<f64>) -> Result<SigmaPoints> {
        let l = m.len();
        if p.shape() != (l, l) {
            return Err(Error::Param(format!(
                "UKF covariance is {}×{} for a state of dimension {l}",
                p.nrows(),
                p.ncols()
            )));
        }
        if let Some(a) = self.angle_state
            && a >= l
        {
            return Err(Error::Param(format!(
                "UKF angle state index {a} out of range for dimension {l}"
            )));
        }
        let (wm, wc) = self.params.weights(l)?;
        let scale = l as f64 + self.params.lambda(l);
        let chol = cholesky(&(p * scale), "UKF state covariance")?;
        let lf = chol.l();
        let mut points = Vec::with_capacity(2 * l + 1);
        points.push(m.clone());
        for i in 0..l {
            points.push(m + lf.column(i));
        }
        for i in 0..l {
            points.push(m - lf.column(i));
        }
        Ok(SigmaPoints { points, wm, wc })
    }

    /// Unscented transform of `N(m, P)` through `f`; `out_angles` lists the angular components
    /// of `f`'s output (circular mean, wrapped deviations).
    pub fn transform(
        &self,
        m: &DVector<f64>,
        p: &DMatrix<f64>,
        f: impl Fn(&DVector<f64>) -> DVector<f64>,
        out_angles: &[usize],
    ) -> Result<Transformed> {
        let sigma = self.sigma_points(m, p)?;
        let images: Vec<DVector<f64>> = sigma.points.iter().map(&f).collect();
        let n = images[0].len();
        if images.iter().any(|y| y.len() != n) {
            return Err(Error::Param(
                "UKF model returned vectors of different lengths".into(),
            ));
        }
        if out_angles.iter().any(|&a| a >= n) {
            return Err(Error::Param(format!(
                "UKF angle index out of range for an output of dimension {n}"
            )));
        }
        let mean = weighted_mean(&images, &sigma.wm, out_angles);
        let mut cov = DMatrix::zeros(n, n);
        for (y, &w) in images.iter().zip(&sigma.wc) {
            let d = residual(y, &mean, out_angles);
            cov.ger(w, &d, &d, 1.0);
        }
        Ok(Transformed {
            sigma,
            images,
            mean,
            cov: symmetrise(cov),
        })
    }

    /// Time update: `(m⁻, P⁻)` from `(m⁺, P⁺)` through the transition `f` with process noise `r`.
    pub fn predict(
        &self,
        m: &DVector<f64>,
        p: &DMatrix<f64>,
        f: impl Fn(&DVector<f64>) -> DVector<f64>,
        r: &DMatrix<f64>,
    ) -> Result<(DVector<f64>, DMatrix<f64>)> {
        let t = self.transform(m, p, f, self.state_angles())?;
        if r.shape() != t.cov.shape() {
            return Err(Error::Param(format!(
                "UKF process noise is {}×{} for a state of dimension {}",
                r.nrows(),
                r.ncols(),
                t.mean.len()
            )));
        }
        Ok((t.mean, symmetrise(t.cov + r)))
    }

    /// Measurement update of `(m⁻, P⁻)` with `z` observed through `h` with noise `q`; the
    /// components of `z` listed in `z_angles` are angles. With `gate = Some(g)` the update is
    /// skipped when `d² > g` (see [`chi2_999`]).
    #[allow(
        clippy::too_many_arguments,
        reason = "the UKF update's own inputs: prior, model, measurement, noise, angles, gate"
    )]
    pub fn correct(
        &self,
        m: &DVector<f64>,
        p: &DMatrix<f64>,
        h: impl Fn(&DVector<f64>) -> DVector<f64>,
        z: &DVector<f64>,
        q: &DMatrix<f64>,
        z_angles: &[usize],
        gate: Option<f64>,
    ) -> Result<Correction> {
        let t = self.transform(m, p, h, z_angles)?;
        let nz = t.mean.len();
        if z.len() != nz || q.shape() != (nz, nz) {
            return Err(Error::Param(format!(
                "UKF measurement has dimension {} and noise {}×{} for a model of dimension {nz}",
                z.len(),
                q.nrows(),
                q.ncols()
            )));
        }
        let s = symmetrise(&t.cov + q);
        let mut c = DMatrix::zeros(m.len(), nz);
        for ((x, y), &w) in t.sigma.points.iter().zip(&t.images).zip(&t.sigma.wc) {
            let dx = residual(x, m, self.state_angles());
            let dz = residual(y, &t.mean, z_angles);
            c.ger(w, &dx, &dz, 1.0);
        }
        let nu = residual(z, &t.mean, z_angles);
        let chol = cholesky(&s, "UKF innovation covariance")?;
        let d2 = nu.dot(&chol.solve(&nu));
        if gate.is_some_and(|g| d2 > g) {
            return Ok(Correction {
                m: m.clone(),
                p: p.clone(),
                applied: false,
                innovation: nu,
                s,
                d2,
            });
        }
        // K = C S⁻¹, i.e. S Kᵀ = Cᵀ with S symmetric.
        let k = chol.solve(&c.transpose()).transpose();
        let mut m_post = m + &k * &nu;
        wrap_components(&mut m_post, self.state_angles());
        let p_post = symmetrise(p - &k * &s * k.transpose());
        Ok(Correction {
            m: m_post,
            p: p_post,
            applied: true,
            innovation: nu,
            s,
            d2,
        })
    }

    /// Unscented RTS smoother over filtered estimates `(m⁺_k, P⁺_k)`, k = 0..K−1. `f_k(k, x)` is
    /// the transition from step k to k+1 and `r_k(k)` its process noise (so `f_k(k, ·)` is the
    /// model the filter used to predict step k+1). Returns `(mˢ_k, Pˢ_k)`; the last equals the
    /// last filtered estimate.
    pub fn urts(
        &self,
        filtered: &[(DVector<f64>, DMatrix<f64>)],
        f_k: impl Fn(usize, &DVector<f64>) -> DVector<f64>,
        r_k: impl Fn(usize) -> DMatrix<f64>,
    ) -> Result<Vec<(DVector<f64>, DMatrix<f64>)>> {
        let Some(last) = filtered.last() else {
            return Ok(Vec::new());
        };
        let angles = self.state_angles();
        let mut out = vec![last.clone(); filtered.len()];
        for k in (0..filtered.len() - 1).rev() {
            let (mf, pf) = &filtered[k];
            let t = self.transform(mf, pf, |x| f_k(k, x), angles)?;
            let r = r_k(k);
            if r.shape() != t.cov.shape() {
                return Err(Error::Param(format!(
                    "URTS process noise of step {k} is {}×{} for a state of dimension {}",
                    r.nrows(),
                    r.ncols(),
                    mf.len()
                )));
            }
            let p_bar = symmetrise(&t.cov + r);
            let mut d = DMatrix::zeros(mf.len(), mf.len());
            for ((x, y), &w) in t.sigma.points.iter().zip(&t.images).zip(&t.sigma.wc) {
                let dx = residual(x, mf, angles);
                let dy = residual(y, &t.mean, angles);
                d.ger(w, &dx, &dy, 1.0);
            }
            // G = D P̄⁻¹, i.e. P̄ Gᵀ = Dᵀ with P̄ symmetric.
            let g = cholesky(&p_bar, "URTS predicted covariance")?
                .solve(&d.transpose())
                .transpose();
            let (ms_next, ps_next) = &out[k + 1];
            let mut ms = mf + &g * residual(ms_next, &t.mean, angles);
            wrap_components(&mut ms, angles);
            let ps = symmetrise(pf + &g * (ps_next - &p_bar) * g.transpose());
            out[k] = (ms, ps);
        }
        Ok(out)
    }
}

/// Differential-drive motion (I.3) of the state `(x, y, θ)` over `dt` seconds with wheel speeds
/// `v_l`, `v_r` (m/s) and wheel separation `wheel_base` (m): the exact arc of constant `v` and
/// `ω`, and the straight line when `|ω| < 1e-9` (where `v/ω` would lose all precision).
pub fn motion(x: &DVector<f64>, v_l: f64, v_r: f64, wheel_base: f64, dt: f64) -> DVector<f64> {
    let v = 0.5 * (v_r + v_l);
    let w = (v_r - v_l) / wheel_base;
    let th = x[2];
    let mut out = x.clone();
    if w.abs() < 1e-9 {
        out[0] += v * dt * th.cos();
        out[1] += v * dt * th.sin();
        out[2] = wrap_angle(th);
    } else {
        let th1 = th + w * dt;
        out[0] += v / w * (th1.sin() - th.sin());
        out[1] -= v / w * (th1.cos() - th.cos());
        out[2] = wrap_angle(th1);
    }
    out
}

/// Process noise of the motion model over `dt` seconds: `diag(q_xy, q_xy, q_θ)·dt` (a random walk
/// whose variance grows with time, the defaults being [`Q_XY_DEFAULT`], [`Q_THETA_DEFAULT`]).
pub fn process_noise(q_xy: f64, q_theta: f64, dt: f64) -> DMatrix<f64> {
    DMatrix::from_diagonal(&DVector::from_vec(vec![q_xy * dt, q_xy * dt, q_theta * dt]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use kernels_ref::rng::SplitMix64;

    fn rel(a: &DMatrix<f64>, b: &DMatrix<f64>) -> f64 {
        (a - b).norm() / b.norm().max(1e-300)
    }

    fn relv(a: &DVector<f64>, b: &DVector<f64>) -> f64 {
        (a - b).norm() / b.norm().max(1e-300)
    }

    fn randn(rng: &mut SplitMix64, r: usize, c: usize) -> DMatrix<f64> {
        DMatrix::from_fn(r, c, |_, _| rng.normal())
    }

    /// A random SPD matrix `B Bᵀ·s + floor·I`.
    fn spd(rng: &mut SplitMix64, n: usize, s: f64, floor: f64) -> DMatrix<f64> {
        let b = randn(rng, n, n);
        &b * b.transpose() * s + DMatrix::identity(n, n) * floor
    }

    struct Linear {
        a: DMatrix<f64>,
        u: Vec<DVector<f64>>, // input of the transition into step k (u[0] unused)
        h: DMatrix<f64>,
        r: DMatrix<f64>,
        q: DMatrix<f64>,
        z: Vec<DVector<f64>>,
        m0: DVector<f64>,
        p0: DMatrix<f64>,
    }

    fn linear_system(seed: u64, n: usize, nz: usize, steps: usize) -> Linear {
        let mut rng = SplitMix64::new(seed);
        // A near a rotation-like contraction: stable, well conditioned.
        let a = DMatrix::identity(n, n) * 0.9 + randn(&mut rng, n, n) * (0.2 / (n as f64).sqrt());
        let h = randn(&mut rng, nz, n);
        let r = spd(&mut rng, n, 0.05, 0.01);
        let q = spd(&mut rng, nz, 0.1, 0.05);
        let m0 = DVector::from_fn(n, |_, _| rng.normal());
        let p0 = spd(&mut rng, n, 0.5, 0.1);
        let u: Vec<DVector<f64>> = (0..steps)
            .map(|_| DVector::from_fn(n, |_, _| rng.normal() * 0.3))
            .collect();
        let lr = nalgebra::Cholesky::new(r.clone()).unwrap().l();
        let lq = nalgebra::Cholesky::new(q.clone()).unwrap().l();
        let mut x = &m0
            + nalgebra::Cholesky::new(p0.clone()).unwrap().l() * randn(&mut rng, n, 1).column(0);
        let mut z = Vec::new();
        for (k, uk) in u.iter().enumerate() {
            if k > 0 {
                x = &a * &x + uk + &lr * randn(&mut rng, n, 1).column(0);
            }
            z.push(&h * &x + &lq * randn(&mut rng, nz, 1).column(0));
        }
        Linear {
            a,
            u,
            h,
            r,
            q,
            z,
            m0,
            p0,
        }
    }

    type Est = Vec<(DVector<f64>, DMatrix<f64>)>;

    /// Textbook Kalman filter and RTS smoother (step 0 is corrected without a prediction).
    fn kalman(s: &Linear) -> (Est, Est) {
        let mut filt: Est = Vec::new();
        for k in 0..s.z.len() {
            let (mp, pp) = if k == 0 {
                (s.m0.clone(), s.p0.clone())
            } else {
                let (m, p) = &filt[k - 1];
                (&s.a * m + &s.u[k], &s.a * p * s.a.transpose() + &s.r)
            };
            let sm = &s.h * &pp * s.h.transpose() + &s.q;
            let k_gain = &pp * s.h.transpose() * sm.clone().try_inverse().unwrap();
            let m = &mp + &k_gain * (&s.z[k] - &s.h * &mp);
            let p = &pp - &k_gain * &sm * k_gain.transpose();
            filt.push((m, p));
        }
        let mut smooth = filt.clone();
        for k in (0..filt.len() - 1).rev() {
            let (m, p) = &filt[k];
            let mp = &s.a * m + &s.u[k + 1];
            let pp = &s.a * p * s.a.transpose() + &s.r;
            let g = p * s.a.transpose() * pp.clone().try_inverse().unwrap();
            let ms = m + &g * (&smooth[k + 1].0 - mp);
            let ps = p + &g * (&smooth[k + 1].1 - pp) * g.transpose();
            smooth[k] = (ms, ps);
        }
        (filt, smooth)
    }

    fn unscented(s: &Linear, ukf: &Ukf) -> (Est, Est) {
        let mut filt: Est = Vec::new();
        for k in 0..s.z.len() {
            let (mp, pp) = if k == 0 {
                (s.m0.clone(), s.p0.clone())
            } else {
                let (m, p) = &filt[k - 1];
                ukf.predict(m, p, |x| &s.a * x + &s.u[k], &s.r).unwrap()
            };
            let c = ukf
                .correct(&mp, &pp, |x| &s.h * x, &s.z[k], &s.q, &[], None)
                .unwrap();
            assert!(c.applied);
            filt.push((c.m, c.p));
        }
        let smooth = ukf
            .urts(&filt, |k, x| &s.a * x + &s.u[k + 1], |_| s.r.clone())
            .unwrap();
        (filt, smooth)
    }

    #[test]
    fn ukf_and_urts_equal_kalman_and_rts_on_linear_gaussian_systems() {
        let configs = [
            SigmaParams::default(),
            SigmaParams {
                alpha: 0.5,
                beta: 2.0,
                kappa: 1.0,
            },
        ];
        let mut worst: f64 = 0.0;
        for (seed, (n, nz)) in [(3, 1), (3, 2), (4, 1), (4, 2)].into_iter().enumerate() {
            let sys = linear_system(100 + seed as u64, n, nz, 50);
            let (kf, rts) = kalman(&sys);
            for params in configs {
                let (uf, us) = unscented(&sys, &Ukf::new(params, None));
                for k in 0..50 {
                    for (e, o) in [(&uf[k], &kf[k]), (&us[k], &rts[k])] {
                        let err = relv(&e.0, &o.0).max(rel(&e.1, &o.1));
                        worst = worst.max(err);
                        assert!(
                            err < 1e-9,
                            "n={n} nz={nz} {params:?} step {k}: relative error {err:e}"
                        );
                    }
                }
            }
        }
        eprintln!("UKF/URTS vs KF/RTS worst relative error {worst:e}");
    }

    #[test]
    fn smoother_covariance_is_no_larger_than_filter_covariance() {
        let sys = linear_system(7, 4, 2, 50);
        let (uf, us) = unscented(&sys, &Ukf::default());
        for k in 0..50 {
            let (tf, ts) = (uf[k].1.trace(), us[k].1.trace());
            assert!(ts <= tf * (1.0 + 1e-12), "step {k}: {ts} > {tf}");
            if k < 49 {
                assert!(
                    ts < tf,
                    "step {k}: smoothing must help before the last step"
                );
            }
        }
    }

    #[test]
    fn unscented_transform_of_a_linear_map_is_exact() {
        let mut rng = SplitMix64::new(3);
        for params in [
            SigmaParams::default(),
            SigmaParams {
                alpha: 0.5,
                beta: 2.0,
                kappa: 1.0,
            },
            SigmaParams {
                alpha: 0.1,
                beta: 2.0,
                kappa: 0.0,
            },
        ] {
            let a = randn(&mut rng, 2, 3);
            let b = DVector::from_fn(2, |_, _| rng.normal());
            let m = DVector::from_fn(3, |_, _| rng.normal());
            let p = spd(&mut rng, 3, 1.0, 0.1);
            let t = Ukf::new(params, None)
                .transform(&m, &p, |x| &a * x + &b, &[])
                .unwrap();
            assert!(relv(&t.mean, &(&a * &m + &b)) < 1e-12);
            assert!(rel(&t.cov, &(&a * &p * a.transpose())) < 1e-12);
        }
    }

    fn robot_ukf() -> Ukf {
        Ukf::new(SigmaParams::default(), Some(2))
    }

    #[test]
    fn circular_mean_of_headings_near_the_cut_is_near_pi() {
        // Sigma points at π ± 0.0416 wrap to ≈ 3.1 and ≈ −3.1: the mean is π, not 0.
        let m = DVector::from_vec(vec![0.0, 0.0, PI]);
        let p = DMatrix::from_diagonal(&DVector::from_vec(vec![
            1e-4,
            1e-4,
            0.0416f64.powi(2) / 3.0,
        ]));
        let ukf = robot_ukf();
        let sp = ukf.sigma_points(&m, &p).unwrap();
        let wrapped: Vec<f64> = sp.points.iter().map(|x| wrap_angle(x[2])).collect();
        assert!(wrapped.iter().any(|&t| (t - 3.1).abs() < 0.01));
        assert!(wrapped.iter().any(|&t| (t + 3.1).abs() < 0.01));
        let (mp, pp) = ukf
            .predict(
                &m,
                &p,
                |x| motion(x, 0.0, 0.0, 0.1, 0.02),
                &DMatrix::zeros(3, 3),
            )
            .unwrap();
        assert!(PI - mp[2].abs() < 1e-9, "mean heading {}", mp[2]);
        // The spread is the original one, not that of points 6.2 rad apart.
        assert!((pp[(2, 2)] - p[(2, 2)]).abs() < 1e-9);
        // Direct: weights on 3.1 and −3.1.
        let pts = [3.1, -3.1].map(|t| DVector::from_vec(vec![t]));
        let mean = weighted_mean(&pts, &[0.5, 0.5], &[0]);
        assert!((mean[0].abs() - PI).abs() < 1e-12);
    }

    #[test]
    fn angle_innovations_are_wrapped() {
        let ukf = robot_ukf();
        let m = DVector::from_vec(vec![0.0, 0.0, 0.0]);
        let p = DMatrix::identity(3, 3) * 0.01;
        let z = DVector::from_vec(vec![6.2]);
        let q = DMatrix::from_element(1, 1, 0.01);
        let c = ukf
            .correct(
                &m,
                &p,
                |x| DVector::from_vec(vec![x[2]]),
                &z,
                &q,
                &[0],
                None,
            )
            .unwrap();
        assert!((c.innovation[0] - (6.2 - TAU)).abs() < 1e-12);
        assert!((c.innovation[0] + 0.0832).abs() < 1e-4);
        // The heading moves by half the wrapped innovation (P_θθ = Q), i.e. slightly negative.
        assert!((c.m[2] - 0.5 * (6.2 - TAU)).abs() < 1e-12);
    }

    #[test]
    fn prediction_across_the_cut_keeps_the_heading_in_range() {
        let ukf = robot_ukf();
        let m = DVector::from_vec(vec![0.0, 0.0, 3.1]);
        let p = DMatrix::from_diagonal(&DVector::from_vec(vec![1e-4, 1e-4, 1e-3]));
        // ω = 0.2/0.1 = 2 rad/s for 0.1 s: θ → 3.3 ≡ 3.3 − 2π.
        let (mp, _) = ukf
            .predict(
                &m,
                &p,
                |x| motion(x, 0.1, 0.3, 0.1, 0.1),
                &process_noise(Q_XY_DEFAULT, Q_THETA_DEFAULT, 0.1),
            )
            .unwrap();
        assert!(mp[2] > -PI && mp[2] <= PI);
        assert!((mp[2] - wrap_angle(3.3)).abs() < 1e-3, "{}", mp[2]);
        assert!(wrap_angle(PI) == PI && wrap_angle(-PI) == PI);
        assert!((wrap_angle(3.0 * PI + 0.1) - (-PI + 0.1)).abs() < 1e-12);
    }

    #[test]
    fn gate_skips_a_ten_sigma_outlier_and_applies_a_one_sigma_reading() {
        let ukf = Ukf::default();
        let m = DVector::from_vec(vec![1.0, 2.0]);
        let p = DMatrix::identity(2, 2) * 0.5;
        let q = DMatrix::from_element(1, 1, 0.5);
        let h = |x: &DVector<f64>| DVector::from_vec(vec![x[0]]);
        let gate = Some(chi2_999(1));
        // S = 0.5 + 0.5 = 1, so σ_ν = 1.
        let far = ukf
            .correct(&m, &p, h, &DVector::from_vec(vec![11.0]), &q, &[], gate)
            .unwrap();
        assert!(!far.applied && (far.d2 - 100.0).abs() < 1e-9 && far.m == m && far.p == p);
        let near = ukf
            .correct(&m, &p, h, &DVector::from_vec(vec![2.0]), &q, &[], gate)
            .unwrap();
        assert!(near.applied && (near.d2 - 1.0).abs() < 1e-9);
        assert!((near.m[0] - 1.5).abs() < 1e-12 && (near.p[(0, 0)] - 0.25).abs() < 1e-12);
        assert!((chi2_999(2) - 13.8155).abs() < 1e-4 && (chi2_999(3) - 16.266).abs() < 1e-3);
        assert!((chi2_999(11) / 31.264 - 1.0).abs() < 0.006);
        assert!((chi2_999(20) / 45.315 - 1.0).abs() < 0.006);
    }

    #[test]
    fn bad_covariances_and_parameters_are_errors() {
        let ukf = Ukf::default();
        let m = DVector::from_vec(vec![0.0, 0.0]);
        let p = DMatrix::from_row_slice(2, 2, &[1.0, 2.0, 2.0, 1.0]);
        assert!(matches!(
            ukf.predict(&m, &p, |x| x.clone(), &DMatrix::zeros(2, 2)),
            Err(Error::Param(_))
        ));
        let bad = Ukf::new(
            SigmaParams {
                alpha: 1.0,
                beta: 2.0,
                kappa: -3.0,
            },
            None,
        );
        assert!(bad.sigma_points(&m, &DMatrix::identity(2, 2)).is_err());
        assert!(
            Ukf::new(SigmaParams::default(), Some(5))
                .sigma_points(&m, &DMatrix::identity(2, 2))
                .is_err()
        );
    }

    #[test]
    fn motion_of_a_full_circle_returns_to_the_start_and_straight_motion_is_straight() {
        let start = DVector::from_vec(vec![0.3, -0.2, 0.7]);
        // ω = (0.2 − 0.1)/0.1 = 1 rad/s; 2π s in 100 steps.
        let mut x = start.clone();
        let dt = TAU / 100.0;
        for _ in 0..100 {
            x = motion(&x, 0.1, 0.2, 0.1, dt);
            assert!(x[2] > -PI && x[2] <= PI);
        }
        assert!((&x - &start).norm() < 1e-12, "{x}");
        // Half way round the robot is 2r = 2v/ω = 0.3 m across, to its left.
        let half = (0..50).fold(start.clone(), |x, _| motion(&x, 0.1, 0.2, 0.1, dt));
        let left = DVector::from_vec(vec![-(0.7f64).sin(), 0.7f64.cos()]);
        assert!((half.rows(0, 2) - start.rows(0, 2) - left * 0.3).norm() < 1e-12);
        let s = motion(&start, 0.25, 0.25, 0.1, 2.0);
        assert!((s[0] - (0.3 + 0.5 * 0.7f64.cos())).abs() < 1e-15);
        assert!((s[1] - (-0.2 + 0.5 * 0.7f64.sin())).abs() < 1e-15);
        assert_eq!(s[2], 0.7);
        let r = process_noise(Q_XY_DEFAULT, Q_THETA_DEFAULT, 0.02);
        assert!((r[(0, 0)] - 2e-6).abs() < 1e-18 && (r[(2, 2)] - 5e-5).abs() < 1e-18);
    }
}
