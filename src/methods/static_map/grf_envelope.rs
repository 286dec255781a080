//! The local-map GP solve by an *envelope* (profile) Cholesky factorisation, for the compactly
//! supported kernels (Wendland — `grf`'s default —, the triangles): the third CPU solver beside the
//! dense factorisation ([`super::grf_solve`]) and the recursion (docs/methods.md E.3).
//!
//! Why: under a kernel that vanishes beyond ℓ, two training cells more than ℓ apart do not
//! covary, so with the training cells in row-major order the lower triangle of `A = K + diag(σ²)`
//! is zero left of an envelope about `ℓ·(cells per row)` wide, and so is its Cholesky factor (no
//! fill outside the envelope). A local map of `w × w` cells (`w = T + 2·margin`, margin 1.5ℓ) then
//! factors in `≈ M·b²` flops with `b ≈ ℓ·w·f` instead of `M³/3`: on the calibrated `grf`'s local
//! maps of real logs (ℓ ≈ 6 cells, `w` = 28, `M` up to 784) ~6× fewer flops. It is what makes `grf`
//! affordable on a 37 M-cell outdoor log (issue 13's campus line). Same posterior as the dense
//! factorisation to rounding (tested to 1e-9 against it and the recursion).
//!
//! Layout: row `i` of `L` holds columns `first[i] ..= i` contiguously, so each entry is one dot
//! product of two contiguous row pieces ("bordering" / row Cholesky), and the cross-covariance
//! solve `V = L⁻¹ K_T*` runs as axpys over contiguous rows of `V` (`M × Q`, row-major). The two
//! inner loops are written with independent accumulators so they vectorise; on x86-64 CPUs with
//! AVX2 and FMA a copy compiled for those runs (chosen at run time, as faer does for the dense
//! path), so the default build still runs on any x86-64. Results can differ in the last bits
//! between the two copies (fused multiply–add rounds once).

use kernels_ref::types::{GrfParams, grf_kernel};

/// The `y` distance (cells) at or beyond which the kernel is exactly zero, for the compact kernels.
pub fn y_support(p: &GrfParams) -> Option<f64> {
    match p.kernel {
        grf_kernel::WENDLAND | grf_kernel::TRIANGLE | grf_kernel::TENSOR_TRIANGLE => {
            Some(p.ell as f64)
        }
        _ => None,
    }
}

/// The envelope of `A` for training points `train` (in the order given; callers sort them
/// row-major): `first[i]`, the first column of row `i` with a non-zero covariance. `cov(i, j)`
/// is the kernel between training points `i` and `j`; `support` the kernel's [`y_support`].
pub fn envelope(train: &[[f32; 2]], support: f64, cov: impl Fn(usize, usize) -> f64) -> Vec<usize> {
    // Points with y more than the support below row i's cannot covary with it; the margin of
    // 0.01 cells absorbs f32 positions. Between the cut and `i`, skip exact zeros.
    (0..train.len())
        .map(|i| {
            let cut = train[i][1] as f64 - support - 0.01;
            let mut j = train[..i].partition_point(|q| (q[1] as f64) < cut);
            while j < i && cov(i, j) == 0.0 {
                j += 1;
            }
            j
        })
        .collect()
}

/// Flops of the envelope path (factor + the two solves) against the dense one, for the choice in
/// [`super::grf_solve::tile_cholesky`]: `Σ len² + 2·Q·Σ len` against `M³/3 + M²·Q`.
pub fn flops(first: &[usize], q: usize) -> (f64, f64) {
    let m = first.len() as f64;
    let (sq, sum) = first
        .iter()
        .enumerate()
        .fold((0.0, 0.0), |(sq, sum), (i, &f)| {
            let len = (i + 1 - f) as f64;
            (sq + len * len, sum + len)
        });
    (
        sq + 2.0 * q as f64 * sum,
        m * m * m / 3.0 + m * m * q as f64,
    )
}

/// The posterior of `Q` test points given `M` training points (module docs): `first` from
/// [`envelope`], `a(i, j)` the entries of `A = K + diag(σ²)` (`j ≤ i`, within the envelope),
/// `resid[i] = y_i − μ₀`, `kts(i, t)` the covariance of training point `i` and test point `t`, `c0`
/// the prior variance. Returns `(mean − μ₀, variance)` per test point, or `None` if `A` is not
/// positive definite in floating point.
///
/// `variance: false` (Newton's intermediate regressions, which use only the mean) skips
/// `V = L⁻¹ K_T*` — the `2·Q·Σ len` part of the flops, most of them — and forms the mean as
/// `K_*Tᵀ α` with `α = L⁻ᵀ L⁻¹ (y − μ₀)` (two envelope solves, then the products over the training
/// points `near(t)` of each test point `t`: those within the kernel's support in y, a contiguous
/// range of the row-major order, so the skipped terms are exact zeros); the variances are then
/// returned as `c0` (the prior's), which the caller must not use.
///
/// This is the envelope factorisation itself: the small local maps run it, the large ones (at
/// least [`super::grf_band::MIN_POINTS`] training points) the blocked band factorisation of
/// [`super::grf_band`], same results to rounding (the choice: `grf_solve::envelope_solve`); it is
/// the band's oracle.
#[expect(
    clippy::too_many_arguments,
    reason = "the posterior's inputs, as closures"
)]
pub fn posterior_envelope(
    first: &[usize],
    a: impl Fn(usize, usize) -> f64,
    resid: &[f64],
    q: usize,
    kts: impl Fn(usize, usize) -> f64,
    c0: f64,
    variance: bool,
    near: impl Fn(usize) -> std::ops::Range<usize>,
) -> Option<(Vec<f64>, Vec<f64>)> {
    let m = first.len();
    let mut start = Vec::with_capacity(m + 1);
    start.push(0);
    for (i, &f) in first.iter().enumerate() {
        start.push(start[i] + i + 1 - f);
    }
    let mut l = vec![0.0; start[m]];
    for i in 0..m {
        for j in first[i]..=i {
            l[start[i] + j - first[i]] = a(i, j);
        }
    }
    let mut v = vec![0.0; if variance { m * q } else { 0 }];
    if variance {
        for i in 0..m {
            for t in 0..q {
                v[i * q + t] = kts(i, t);
            }
        }
    }
    let mut r = resid.to_vec();
    let mut out = (vec![0.0; q], vec![c0; q]);
    let ok = {
        let mut job = Job {
            first,
            start: &start,
            l: &mut l,
            r: &mut r,
            v: &mut v,
            q: if variance { q } else { 0 },
            mean: &mut out.0,
            var: &mut out.1,
        };
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                // SAFETY: the CPU has the features this copy is compiled for (checked just above).
                unsafe { job.run_avx2_fma() }
            } else {
                job.run::<false>()
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            job.run::<false>()
        }
    };
    if ok && !variance {
        // α = L⁻ᵀ (L⁻¹ r): back substitution, row i of L scattering into the rows of its envelope.
        let mut alpha = r;
        for i in (0..m).rev() {
            let row = &l[start[i]..start[i + 1]];
            let fi = first[i];
            alpha[i] /= row[i - fi];
            let ai = alpha[i];
            for k in fi..i {
                alpha[k] -= row[k - fi] * ai;
            }
        }
        for (t, mt) in out.0.iter_mut().enumerate() {
            let mut s = 0.0;
            for i in near(t) {
                s += kts(i, t) * alpha[i];
            }
            *mt = s;
        }
    }
    ok.then_some(out)
}

/// The numeric part of [`posterior`], compiled twice (plain and AVX2 + FMA).
struct Job<'a> {
    first: &'a [usize],
    start: &'a [usize],
    l: &'a mut [f64],
    r: &'a mut [f64],
    v: &'a mut [f64],
    q: usize,
    mean: &'a mut [f64],
    var: &'a mut [f64],
}

impl Job<'_> {
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn run_avx2_fma(&mut self) -> bool {
        self.run::<true>()
    }

    /// Factor `A = L Lᵀ` two rows at a time, then row by row `r ← L⁻¹ r`, `V ← L⁻¹ V`, mean
    /// `Vᵀ r`, variance `c0 − ‖V_:t‖²`. `false` if a pivot is not positive. Two rows per pass:
    /// calibrated `grf` on the Intel log 81.7/86.0 → 66.9/71.3 s end to end (alternating runs).
    #[inline(always)]
    fn run<const FMA: bool>(&mut self) -> bool {
        let (first, start, q) = (self.first, self.start, self.q);
        let m = first.len();
        // The factor, two rows per pass: rows i and i + 1 read row j once for both of their entries
        // in column j (the dot products are short, so loads and per-entry overhead dominate).
        let mut i = 0;
        while i < m {
            if i + 1 == m {
                if !factor_row::<FMA>(self.l, first, start, i) {
                    return false;
                }
                i += 1;
                continue;
            }
            let (fa, fb) = (first[i], first[i + 1]);
            let (done, rest) = self.l.split_at_mut(start[i]);
            let (ra, rb) = rest[..start[i + 2] - start[i]].split_at_mut(start[i + 1] - start[i]);
            for j in fa.min(fb)..i {
                // L[x][j] = (A[x][j] − Σ_{k ∈ [max(fx, fj), j)} L[x][k] L[j][k]) / L[j][j]
                let fj = first[j];
                let lj = &done[start[j]..start[j + 1]];
                let (ka, kb) = (fa.max(fj), fb.max(fj));
                let (sa, sb) = if j >= fa && j >= fb {
                    let k0 = ka.max(kb);
                    let (mut sa, mut sb) = dot2::<FMA>(
                        &ra[k0 - fa..j - fa],
                        &rb[k0 - fb..j - fb],
                        &lj[k0 - fj..j - fj],
                    );
                    sa += dot::<FMA>(&ra[ka - fa..k0 - fa], &lj[ka - fj..k0 - fj]);
                    sb += dot::<FMA>(&rb[kb - fb..k0 - fb], &lj[kb - fj..k0 - fj]);
                    (sa, sb)
                } else if j >= fa {
                    (dot::<FMA>(&ra[ka - fa..j - fa], &lj[ka - fj..j - fj]), 0.0)
                } else {
                    (0.0, dot::<FMA>(&rb[kb - fb..j - fb], &lj[kb - fj..j - fj]))
                };
                let ljj = lj[j - fj];
                if j >= fa {
                    ra[j - fa] = (ra[j - fa] - sa) / ljj;
                }
                if j >= fb {
                    rb[j - fb] = (rb[j - fb] - sb) / ljj;
                }
            }
            // Row i's pivot, then row i + 1's column i (it needs row i final), then its pivot.
            let d = ra[i - fa] - dot::<FMA>(&ra[..i - fa], &ra[..i - fa]);
            if !(d > 0.0 && d.is_finite()) {
                return false;
            }
            ra[i - fa] = d.sqrt();
            if i >= fb {
                let k0 = fa.max(fb);
                let s = dot::<FMA>(&rb[k0 - fb..i - fb], &ra[k0 - fa..i - fa]);
                rb[i - fb] = (rb[i - fb] - s) / ra[i - fa];
            }
            let d = rb[i + 1 - fb] - dot::<FMA>(&rb[..i + 1 - fb], &rb[..i + 1 - fb]);
            if !(d > 0.0 && d.is_finite()) {
                return false;
            }
            rb[i + 1 - fb] = d.sqrt();
            i += 2;
        }
        for i in 0..m {
            let fi = first[i];
            let row = &self.l[start[i]..start[i + 1]];
            let lii = row[i - fi];
            // Forward substitution of this row for r and V (rows < i are final).
            let s = dot::<FMA>(&row[..i - fi], &self.r[fi..i]);
            self.r[i] = (self.r[i] - s) / lii;
            let (vdone, vrest) = self.v.split_at_mut(i * q);
            let vi = &mut vrest[..q];
            for k in fi..i {
                axpy::<FMA>(vi, -row[k - fi], &vdone[k * q..(k + 1) * q]);
            }
            let inv = 1.0 / lii;
            for x in vi.iter_mut() {
                *x *= inv;
            }
            axpy::<FMA>(self.mean, self.r[i], vi);
            for (s, &x) in self.var.iter_mut().zip(vi.iter()) {
                *s = if FMA { (-x).mul_add(x, *s) } else { *s - x * x };
            }
        }
        true
    }
}

/// One row of the envelope factor (row `i`; rows below it final): `false` if its pivot is not
/// positive.
#[inline(always)]
fn factor_row<const FMA: bool>(l: &mut [f64], first: &[usize], start: &[usize], i: usize) -> bool {
    let fi = first[i];
    let (done, rest) = l.split_at_mut(start[i]);
    let row = &mut rest[..i + 1 - fi];
    for j in fi..i {
        let fj = first[j];
        let k0 = fi.max(fj);
        let lj = &done[start[j]..start[j + 1]];
        let s = dot::<FMA>(&row[k0 - fi..j - fi], &lj[k0 - fj..j - fj]);
        row[j - fi] = (row[j - fi] - s) / lj[j - fj];
    }
    let d = row[i - fi] - dot::<FMA>(&row[..i - fi], &row[..i - fi]);
    if !(d > 0.0 && d.is_finite()) {
        return false;
    }
    row[i - fi] = d.sqrt();
    true
}

/// `(Σ a_k y_k, Σ b_k y_k)`: two of [`dot`] sharing the loads of `y` (same partial-sum order).
#[inline(always)]
fn dot2<const FMA: bool>(a: &[f64], b: &[f64], y: &[f64]) -> (f64, f64) {
    let n = y.len().min(a.len()).min(b.len());
    let (a, b, y) = (&a[..n], &b[..n], &y[..n]);
    let mut acc = [[0.0f64; 8]; 2];
    let (ca, cb, cy) = (a.chunks_exact(8), b.chunks_exact(8), y.chunks_exact(8));
    let (ra, rb, ry) = (ca.remainder(), cb.remainder(), cy.remainder());
    for ((x, z), w) in ca.zip(cb).zip(cy) {
        for k in 0..8 {
            if FMA {
                acc[0][k] = x[k].mul_add(w[k], acc[0][k]);
                acc[1][k] = z[k].mul_add(w[k], acc[1][k]);
            } else {
                acc[0][k] += x[k] * w[k];
                acc[1][k] += z[k] * w[k];
            }
        }
    }
    let fold = |c: &[f64; 8]| ((c[0] + c[4]) + (c[1] + c[5])) + ((c[2] + c[6]) + (c[3] + c[7]));
    let (mut sa, mut sb) = (fold(&acc[0]), fold(&acc[1]));
    for ((x, z), w) in ra.iter().zip(rb).zip(ry) {
        sa += x * w;
        sb += z * w;
    }
    (sa, sb)
}

/// `Σ a_k b_k` with eight independent partial sums (so it vectorises).
#[inline(always)]
pub(super) fn dot<const FMA: bool>(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0.0f64; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            acc[k] = if FMA {
                x[k].mul_add(y[k], acc[k])
            } else {
                acc[k] + x[k] * y[k]
            };
        }
    }
    let mut s = ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
    for (x, y) in ra.iter().zip(rb) {
        s += x * y;
    }
    s
}

/// `y ← y + a·x`.
#[inline(always)]
fn axpy<const FMA: bool>(y: &mut [f64], a: f64, x: &[f64]) {
    for (y, &x) in y.iter_mut().zip(x) {
        *y = if FMA { a.mul_add(x, *y) } else { *y + a * x };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dot_and_axpy_match_the_plain_loops_at_every_length() {
        for n in [0, 1, 7, 8, 9, 31, 100] {
            let a: Vec<f64> = (0..n).map(|k| (k as f64 * 0.37).sin()).collect();
            let b: Vec<f64> = (0..n).map(|k| (k as f64 * 0.11).cos()).collect();
            let want: f64 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
            for got in [dot::<false>(&a, &b), dot::<true>(&a, &b)] {
                assert!((got - want).abs() < 1e-12 * (1.0 + want.abs()), "n {n}");
            }
            // dot2 is two dots sharing one operand, in the same order: bit for bit.
            let c: Vec<f64> = a.iter().map(|x| 1.0 - 2.0 * x).collect();
            assert_eq!(
                dot2::<false>(&a, &c, &b),
                (dot::<false>(&a, &b), dot::<false>(&c, &b)),
                "n {n}"
            );
            assert_eq!(
                dot2::<true>(&a, &c, &b),
                (dot::<true>(&a, &b), dot::<true>(&c, &b)),
                "n {n}"
            );
            let mut y = b.clone();
            axpy::<true>(&mut y, 0.5, &a);
            for k in 0..n {
                assert!((y[k] - (b[k] + 0.5 * a[k])).abs() < 1e-15);
            }
        }
    }

    #[test]
    fn the_envelope_holds_every_nonzero_covariance() {
        let p = GrfParams {
            kernel: grf_kernel::WENDLAND,
            ell: 2.5,
            sf2: 1.0,
            ..GrfParams::default()
        };
        let mut pts = Vec::new();
        for r in 0..9 {
            for c in 0..7 {
                if (r * 7 + c) % 3 != 1 {
                    pts.push([c as f32 + 0.5, r as f32 + 0.5]);
                }
            }
        }
        let cov = |i: usize, j: usize| kernels_ref::grf_update::grf_covariance(&p, pts[i], pts[j]);
        let first = envelope(&pts, y_support(&p).unwrap(), cov);
        for (i, &f) in first.iter().enumerate() {
            for j in 0..f {
                assert_eq!(cov(i, j), 0.0, "({i}, {j}) left of the envelope");
            }
            assert!(f == i || cov(i, f) != 0.0);
        }
        // Narrower than the dense triangle: ~2.5 rows of 7 columns of 2/3 density, not 63.
        let (env, dense) = flops(&first, 16);
        assert!(env < 0.5 * dense, "{env} vs {dense}");
    }
}
