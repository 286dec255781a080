//! The MRF kernels (`shaders/mrf_*.wgsl`, `shaders/reduce_sum.wgsl`) against their f64 references in
//! `kernels_ref`, and the GPU solver (`fieldmap::gpu::mrf::solve_gpu`) against the CPU one.
//!
//! Inputs are seeded (`SplitMix64`) and rounded to f32 first, so both sides start from the same
//! numbers and the only differences are f32 rounding on the GPU. Tolerances, with ε = 2⁻²³ ≈ 1.2e-7:
//! * stencil outputs (`mrf_sweep`, `mrf_residual`, `mrf_apply`): `|gpu − ref| ≤ 4ε·mag`, `mag` the
//!   sum of the magnitudes of every term the cell's formula adds (≤ 10 terms; cancellation makes a
//!   relative-to-result bound meaningless for a residual near zero). Measured: ≤ 1.5ε·mag;
//! * element-wise updates (`mrf_cg_step`, `mrf_cg_direction`): `4ε` of the operand magnitudes
//!   (measured ≤ 0.9ε); `β = 0` must give `p = m·r` exactly (one correctly rounded product);
//! * sums (per-workgroup partials, totals, `reduce_sum` outputs): `|gpu − ref| ≤ 1e-6·Σ|terms|` (the
//!   16 + 16-term f32 sums of a workgroup are within ~31ε·Σ|terms| ≈ 4e-6 of the exact sum in the
//!   worst case, typically far less). Measured: ≤ 2e-7·Σ|terms|;
//! * cells a kernel must not write (other colours, halos) must be bit-identical.
//!
//! Every case prints its worst error relative to its tolerance (`--nocapture`).

use fieldmap::gpu::mrf::{once, solve_gpu};
use fieldmap::solver::{GridSystem, SolveOptions, SolverKind, cpu};
use kernels_ref::mrf_cg_scalars::{
    BREAKDOWN, CONVERGED, CgParams, CgState, RUNNING, STAGE_ALPHA, STAGE_BETA, STAGE_START,
};
use kernels_ref::mrf_common::neighbour_sum;
use kernels_ref::reduce_sum::{ReduceParams, WG_SIZE};
use kernels_ref::rng::SplitMix64;
use kernels_ref::types::MrfParams;

use crate::common::gpu;

pub(super) const EPS: f64 = f32::EPSILON as f64;

/// Sizes that are no multiple of the workgroup (256) or of each other, both neighbourhood orders.
pub(super) const CASES: [(u32, u32, f64); 6] = [
    (1, 1, 1.0),
    (13, 7, 1.0),
    (13, 7, 0.0),
    (97, 61, 1.0),
    (97, 61, 0.0),
    (301, 33, 1.0),
];

pub(super) fn f32r(v: f64) -> f64 {
    v as f32 as f64
}

/// A random SPD system (30 % nearly unobserved cells), every value exactly representable in f32.
pub(super) fn random_system(w: u32, h: u32, seed: u64, w_diag: f64) -> GridSystem {
    let mut rng = SplitMix64::new(seed);
    let n = (w * h) as usize;
    let d = (0..n)
        .map(|_| {
            f32r(if rng.uniform() < 0.3 {
                1e-3
            } else {
                rng.range(0.2, 3.0)
            })
        })
        .collect();
    let b = (0..n).map(|_| f32r(rng.range(-5.0, 5.0))).collect();
    GridSystem {
        width: w,
        height: h,
        coupling: 2.0,
        w_diag,
        d,
        b,
    }
}

pub(super) fn random_field(len: usize, rng: &mut SplitMix64, lo: f64, hi: f64) -> Vec<f64> {
    (0..len).map(|_| f32r(rng.range(lo, hi))).collect()
}

pub(super) fn to32(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

/// Row bands `(row0, rows)`: the whole grid, and bands of `rows` rows.
fn bands(h: u32, rows: u32) -> Vec<(u32, u32)> {
    (0..h.div_ceil(rows))
        .map(|j| (j * rows, rows.min(h - j * rows)))
        .collect()
}

/// The band splits tested for a grid of height `h`: one band, and (for h > 2) about 3–5 bands.
pub(super) fn splits(h: u32) -> Vec<Vec<(u32, u32)>> {
    let mut out = vec![bands(h, h)];
    if h > 2 {
        out.push(bands(h, h.div_ceil(4).max(1)));
    }
    out
}

/// One band's view of full-grid arrays: `d`/`b` rows, and the halo-layout slice of `xfull` (the
/// full grid in halo layout, zero halos outside it).
pub(super) struct BandView {
    pub(super) p: MrfParams,
    pub(super) a: usize,
    pub(super) z: usize,
}

impl BandView {
    pub(super) fn new(sys: &GridSystem, row0: u32, rows: u32, colour: u32, omega: f64) -> BandView {
        let w = sys.width as usize;
        BandView {
            p: MrfParams {
                row0,
                rows,
                ..sys.params(colour, omega)
            },
            a: row0 as usize * w,
            z: (row0 + rows) as usize * w,
        }
    }
    pub(super) fn halo<'a>(&self, full: &'a [f64], w: usize) -> &'a [f64] {
        &full[self.a..self.z + 2 * w]
    }
}

/// `Σ_j w_ij |x_j|` around band-local cell `i`: the magnitude of the neighbour sum's terms.
fn abs_neighbours(p: &MrfParams, x: &[f64], i: usize) -> (f64, f64) {
    let w = p.width as usize;
    let ax: Vec<f64> = x.iter().map(|v| v.abs()).collect();
    neighbour_sum(p, &ax, (i % w) as u32, (i / w) as u32)
}

/// Worst `|a − b| / tol` over the pairs; panics (with `what` and the index) above 1.
#[track_caller]
pub(super) fn check(what: &str, gpu: &[f64], reference: &[f64], tol: impl Fn(usize) -> f64) -> f64 {
    assert_eq!(gpu.len(), reference.len(), "{what}: lengths");
    let mut worst: f64 = 0.0;
    for i in 0..gpu.len() {
        let (g, r, t) = (gpu[i], reference[i], tol(i));
        let e = (g - r).abs() / t;
        assert!(
            e <= 1.0,
            "{what}: index {i}: gpu {g} vs reference {r} (|Δ| = {:e}, tolerance {t:e})",
            (g - r).abs()
        );
        worst = worst.max(e);
    }
    worst
}

/// Per-workgroup sums of `terms` in f64 (what the GPU partials must equal), and of `|terms|`.
fn group_sums(terms: &[[f64; 2]]) -> (Vec<[f64; 2]>, Vec<[f64; 2]>) {
    terms
        .chunks(WG_SIZE)
        .map(|c| {
            let s = c.iter().fold([0.0; 2], |a, t| [a[0] + t[0], a[1] + t[1]]);
            let m = c
                .iter()
                .fold([0.0; 2], |a, t| [a[0] + t[0].abs(), a[1] + t[1].abs()]);
            (s, m)
        })
        .unzip()
}

/// GPU partials against per-workgroup f64 sums of `terms`; the GPU may have extra (fold) groups,
/// which must be zero. Also the grand totals against `totals`.
#[track_caller]
pub(super) fn check_partials(
    what: &str,
    gpu: &[[f32; 2]],
    terms: &[[f64; 2]],
    totals: [f64; 2],
) -> f64 {
    let (sums, mags) = group_sums(terms);
    assert!(
        gpu.len() >= sums.len(),
        "{what}: {} partials for {} workgroups",
        gpu.len(),
        sums.len()
    );
    let mut worst: f64 = 0.0;
    for (g, part) in gpu.iter().enumerate() {
        for c in 0..2 {
            let (s, m) = sums.get(g).map_or((0.0, 0.0), |s| (s[c], mags[g][c]));
            let e = (part[c] as f64 - s).abs() / (1e-6 * m).max(1e-30);
            assert!(e <= 1.0, "{what}: partial {g}.{c}: gpu {} vs {s}", part[c]);
            worst = worst.max(e);
        }
    }
    let mag_total: [f64; 2] = mags
        .iter()
        .fold([0.0; 2], |a, t| [a[0] + t[0], a[1] + t[1]]);
    for c in 0..2 {
        let total: f64 = gpu.iter().map(|p| p[c] as f64).sum();
        assert!(
            (total - totals[c]).abs() <= 1e-6 * mag_total[c] + 1e-30,
            "{what}: total {c}: gpu {total} vs reference {}",
            totals[c]
        );
    }
    worst
}

#[test]
fn mrf_sweep_matches_reference() {
    let gpu = gpu();
    for (case, &(w, h, wd)) in CASES.iter().enumerate() {
        let sys = random_system(w, h, 10 + case as u64, wd);
        let mut rng = SplitMix64::new(1000 + case as u64);
        let ws = w as usize;
        let xfull = random_field(sys.len() + 2 * ws, &mut rng, -5.0, 5.0);
        let omega = f32r(rng.range(1.0, 1.9));
        let mut worst: f64 = 0.0;
        for split in splits(h) {
            for &(row0, rows) in &split {
                for colour in 0..4 {
                    let v = BandView::new(&sys, row0, rows, colour, omega);
                    let p = v.p;
                    let (d, b) = (&sys.d[v.a..v.z], &sys.b[v.a..v.z]);
                    let mut xr = v.halo(&xfull, ws).to_vec();
                    kernels_ref::mrf_sweep(&p, d, b, &mut xr);
                    let mut xg = to32(v.halo(&xfull, ws));
                    once::mrf_sweep(gpu, &p, &to32(d), &to32(b), &mut xg).expect("mrf_sweep");
                    let xg: Vec<f64> = xg.iter().map(|&v| v as f64).collect();
                    let x0 = v.halo(&xfull, ws);
                    let what = format!("{w}×{h} w_diag {wd} band {row0}+{rows} colour {colour}");
                    let e = check(&what, &xg, &xr, |ix| {
                        let i = ix.wrapping_sub(ws);
                        let row = row0 as usize + i / ws;
                        if ix < ws
                            || i >= rows as usize * ws
                            || (i % ws) % 2 + 2 * (row % 2) != colour as usize
                        {
                            // Halos and cells of other colours: untouched, bit for bit.
                            return f64::MIN_POSITIVE;
                        }
                        let (s, wsum) = abs_neighbours(&p, x0, i);
                        let c = p.coupling as f64;
                        let den = d[i] + c * wsum;
                        let mag =
                            (1.0 - omega).abs() * x0[ix].abs() + omega * (b[i].abs() + c * s) / den;
                        4.0 * EPS * mag
                    });
                    worst = worst.max(e);
                }
            }
        }
        eprintln!("mrf_sweep {w}×{h} w_diag {wd}: worst error {worst:.3} of tolerance");
    }
}

#[test]
fn mrf_residual_matches_reference() {
    let gpu = gpu();
    for (case, &(w, h, wd)) in CASES.iter().enumerate() {
        let sys = random_system(w, h, 20 + case as u64, wd);
        let mut rng = SplitMix64::new(2000 + case as u64);
        let ws = w as usize;
        let xfull = random_field(sys.len() + 2 * ws, &mut rng, -5.0, 5.0);
        let (mut worst_r, mut worst_s): (f64, f64) = (0.0, 0.0);
        for split in splits(h) {
            for &(row0, rows) in &split {
                let v = BandView::new(&sys, row0, rows, 0, 1.0);
                let p = v.p;
                let (d, b, x) = (&sys.d[v.a..v.z], &sys.b[v.a..v.z], v.halo(&xfull, ws));
                let n = v.z - v.a;
                let mut rr = vec![0.0; n];
                let totals = kernels_ref::mrf_residual(&p, d, b, x, &mut rr);
                let mut rg = vec![0f32; n];
                let parts = once::mrf_residual(gpu, &p, &to32(d), &to32(b), &to32(x), &mut rg)
                    .expect("mrf_residual");
                let rg: Vec<f64> = rg.iter().map(|&v| v as f64).collect();
                let what = format!("{w}×{h} w_diag {wd} band {row0}+{rows}");
                let c = p.coupling as f64;
                let e = check(&format!("{what} r"), &rg, &rr, |i| {
                    let (s, wsum) = abs_neighbours(&p, x, i);
                    4.0 * EPS * (b[i].abs() + (d[i] + c * wsum) * x[i + ws].abs() + c * s)
                });
                worst_r = worst_r.max(e);
                let terms: Vec<[f64; 2]> = (0..n).map(|i| [rr[i] * rr[i], b[i] * b[i]]).collect();
                let e = check_partials(
                    &format!("{what} partials"),
                    &parts,
                    &terms,
                    [totals.0, totals.1],
                );
                worst_s = worst_s.max(e);
            }
        }
        eprintln!(
            "mrf_residual {w}×{h} w_diag {wd}: worst r {worst_r:.3}, sums {worst_s:.3} of tolerance"
        );
    }
}

#[test]
fn mrf_apply_matches_reference() {
    let gpu = gpu();
    for (case, &(w, h, wd)) in CASES.iter().enumerate() {
        let sys = random_system(w, h, 30 + case as u64, wd);
        let mut rng = SplitMix64::new(3000 + case as u64);
        let ws = w as usize;
        let pfull = random_field(sys.len() + 2 * ws, &mut rng, -5.0, 5.0);
        let (mut worst_q, mut worst_s): (f64, f64) = (0.0, 0.0);
        for split in splits(h) {
            for &(row0, rows) in &split {
                let v = BandView::new(&sys, row0, rows, 0, 1.0);
                let prm = v.p;
                let (d, p) = (&sys.d[v.a..v.z], v.halo(&pfull, ws));
                let n = v.z - v.a;
                let mut qr = vec![0.0; n];
                let pq = kernels_ref::mrf_apply(&prm, d, p, &mut qr);
                let mut qg = vec![0f32; n];
                let parts = once::mrf_apply(gpu, &prm, &to32(d), &to32(p), &mut qg).expect("apply");
                let qg: Vec<f64> = qg.iter().map(|&v| v as f64).collect();
                let what = format!("{w}×{h} w_diag {wd} band {row0}+{rows}");
                let c = prm.coupling as f64;
                let e = check(&format!("{what} q"), &qg, &qr, |i| {
                    let (s, wsum) = abs_neighbours(&prm, p, i);
                    4.0 * EPS * ((d[i] + c * wsum) * p[i + ws].abs() + c * s)
                });
                worst_q = worst_q.max(e);
                let terms: Vec<[f64; 2]> = (0..n).map(|i| [p[i + ws] * qr[i], 0.0]).collect();
                let e = check_partials(&format!("{what} partials"), &parts, &terms, [pq, 0.0]);
                worst_s = worst_s.max(e);
            }
        }
        eprintln!(
            "mrf_apply {w}×{h} w_diag {wd}: worst q {worst_q:.3}, sums {worst_s:.3} of tolerance"
        );
    }
}

#[test]
fn reduce_sum_matches_reference() {
    let gpu = gpu();
    for (case, n) in [1usize, 2, 255, 256, 257, 1000, 65_537, 300_001]
        .into_iter()
        .enumerate()
    {
        let mut rng = SplitMix64::new(4000 + case as u64);
        // Entries past n are garbage that must not be summed.
        let input: Vec<[f64; 2]> = (0..n + 300)
            .map(|i| {
                if i < n {
                    [f32r(rng.range(-3.0, 7.0)), f32r(rng.range(0.0, 1e3))]
                } else {
                    [1e30, -1e30]
                }
            })
            .collect();
        let params = ReduceParams {
            n: n as u32,
            ..Default::default()
        };
        let in32: Vec<[f32; 2]> = input.iter().map(|v| [v[0] as f32, v[1] as f32]).collect();
        let out = once::reduce_sum(gpu, &params, &in32).expect("reduce_sum");
        assert_eq!(out.len(), n.div_ceil(WG_SIZE), "n = {n}: outputs");
        let mut reference = vec![[0.0; 2]; out.len()];
        kernels_ref::reduce_sum(&params, &input, &mut reference);
        let terms = &input[..n];
        let totals = reference
            .iter()
            .fold([0.0; 2], |a, t| [a[0] + t[0], a[1] + t[1]]);
        let worst = check_partials(&format!("reduce_sum n = {n}"), &out, terms, totals);
        eprintln!("reduce_sum n = {n}: worst {worst:.3} of tolerance");
    }
}

pub(super) fn cg_state(alpha: f32, beta: f32) -> CgState {
    CgState {
        rz: 3.5,
        alpha,
        beta,
        rr: 2.0,
        pq: 1.0,
        iter: 7,
        done: RUNNING,
        pad: 0,
    }
}

#[test]
fn mrf_cg_step_matches_reference() {
    let gpu = gpu();
    for (case, &(w, h, _)) in CASES.iter().enumerate() {
        let mut rng = SplitMix64::new(5000 + case as u64);
        let (ws, n) = (w as usize, (w * h) as usize);
        let sys = random_system(w, h, 50 + case as u64, 1.0);
        let minv: Vec<f64> = cpu::diagonal(&sys).iter().map(|v| f32r(1.0 / v)).collect();
        let pfull = random_field(n + 2 * ws, &mut rng, -2.0, 2.0);
        let q = random_field(n, &mut rng, -30.0, 30.0);
        let xfull = random_field(n + 2 * ws, &mut rng, -5.0, 5.0);
        let r0 = random_field(n, &mut rng, -5.0, 5.0);
        for alpha in [f32r(rng.range(0.05, 2.0)) as f32, 0.0] {
            let state = cg_state(alpha, 0.5);
            let mut worst: f64 = 0.0;
            for split in splits(h) {
                for &(row0, rows) in &split {
                    let v = BandView::new(&sys, row0, rows, 0, 1.0);
                    let (a, z) = (v.a, v.z);
                    let (m, p, qq) = (&minv[a..z], v.halo(&pfull, ws), &q[a..z]);
                    let (mut xr, mut rr) = (v.halo(&xfull, ws).to_vec(), r0[a..z].to_vec());
                    let sums = kernels_ref::mrf_cg_step(&v.p, &state, m, p, qq, &mut xr, &mut rr);
                    let (mut xg, mut rg) = (to32(v.halo(&xfull, ws)), to32(&r0[a..z]));
                    let parts = once::mrf_cg_step(
                        gpu,
                        &v.p,
                        &state,
                        &to32(m),
                        &to32(p),
                        &to32(qq),
                        &mut xg,
                        &mut rg,
                    )
                    .expect("mrf_cg_step");
                    let what = format!("{w}×{h} α {alpha} band {row0}+{rows}");
                    let al = alpha as f64;
                    let xg: Vec<f64> = xg.iter().map(|&v| v as f64).collect();
                    let rg: Vec<f64> = rg.iter().map(|&v| v as f64).collect();
                    let x0 = v.halo(&xfull, ws);
                    let e1 = check(&format!("{what} x"), &xg, &xr, |i| {
                        if i < ws || i >= ws + z - a {
                            return f64::MIN_POSITIVE; // halos untouched
                        }
                        4.0 * EPS * (x0[i].abs() + (al * p[i]).abs()) + f64::MIN_POSITIVE
                    });
                    let e2 = check(&format!("{what} r"), &rg, &rr, |i| {
                        4.0 * EPS * (r0[a + i].abs() + (al * qq[i]).abs()) + f64::MIN_POSITIVE
                    });
                    let terms: Vec<[f64; 2]> =
                        rr.iter().zip(m).map(|(r, m)| [r * r, r * r * m]).collect();
                    let e3 = check_partials(
                        &format!("{what} partials"),
                        &parts,
                        &terms,
                        [sums.0, sums.1],
                    );
                    worst = worst.max(e1).max(e2).max(e3);
                }
            }
            eprintln!("mrf_cg_step {w}×{h} α {alpha}: worst {worst:.3} of tolerance");
        }
    }
}

#[test]
fn mrf_cg_direction_matches_reference() {
    let gpu = gpu();
    for (case, &(w, h, _)) in CASES.iter().enumerate() {
        let mut rng = SplitMix64::new(6000 + case as u64);
        let (ws, n) = (w as usize, (w * h) as usize);
        let sys = random_system(w, h, 60 + case as u64, 0.0);
        let minv: Vec<f64> = cpu::diagonal(&sys).iter().map(|v| f32r(1.0 / v)).collect();
        let r = random_field(n, &mut rng, -5.0, 5.0);
        for beta in [f32r(rng.range(0.1, 0.9)) as f32, 0.0] {
            // β = 0 must ignore p entirely, even NaN (a restart after anything).
            let pfull: Vec<f64> = if beta == 0.0 {
                vec![f64::NAN; n + 2 * ws]
            } else {
                random_field(n + 2 * ws, &mut rng, -2.0, 2.0)
            };
            let state = cg_state(1.0, beta);
            let mut worst: f64 = 0.0;
            for split in splits(h) {
                for &(row0, rows) in &split {
                    let v = BandView::new(&sys, row0, rows, 0, 1.0);
                    let (m, rr) = (&minv[v.a..v.z], &r[v.a..v.z]);
                    let mut pr = v.halo(&pfull, ws).to_vec();
                    kernels_ref::mrf_cg_direction(&v.p, &state, m, rr, &mut pr);
                    let mut pg = to32(v.halo(&pfull, ws));
                    once::mrf_cg_direction(gpu, &v.p, &state, &to32(m), &to32(rr), &mut pg)
                        .expect("mrf_cg_direction");
                    let what = format!("{w}×{h} β {beta} band {row0}+{rows}");
                    let nb = v.z - v.a;
                    for i in (0..ws).chain(ws + nb..2 * ws + nb) {
                        assert!(
                            pg[i].to_bits() == (pr[i] as f32).to_bits(),
                            "{what}: halo {i} written"
                        );
                    }
                    let own = ws..ws + nb;
                    if beta == 0.0 {
                        // One correctly rounded f32 product: exactly the f64 product rounded.
                        for i in 0..nb {
                            let want = (m[i] * rr[i]) as f32;
                            assert!(
                                pg[ws + i].to_bits() == want.to_bits(),
                                "{what}: cell {i}: p = {} instead of m·r = {want}",
                                pg[ws + i]
                            );
                        }
                        continue;
                    }
                    let pg: Vec<f64> = pg.iter().map(|&v| v as f64).collect();
                    let p0 = v.halo(&pfull, ws);
                    let e = check(&what, &pg[own.clone()], &pr[own], |i| {
                        4.0 * EPS * ((m[i] * rr[i]).abs() + (beta as f64 * p0[i + ws]).abs())
                            + f64::MIN_POSITIVE
                    });
                    worst = worst.max(e);
                }
            }
            if beta != 0.0 {
                eprintln!("mrf_cg_direction {w}×{h} β {beta}: worst {worst:.3} of tolerance");
            }
        }
    }
}

#[test]
fn mrf_cg_scalars_matches_reference() {
    let gpu = gpu();
    let base = CgState {
        rz: 4.0,
        alpha: 0.25,
        beta: 0.5,
        rr: 9.0,
        pq: 2.0,
        iter: 5,
        done: RUNNING,
        pad: 0,
    };
    let hist_len = 4;
    // (stage, red, done before): every branch of every stage.
    let cases = [
        (STAGE_START, [3.0f32, 1.5], RUNNING),
        (STAGE_START, [1e-9, 1.5], BREAKDOWN), // below thresh: converged at once
        (STAGE_ALPHA, [3.0, 0.0], RUNNING),
        (STAGE_ALPHA, [0.0, 0.0], RUNNING),      // breakdown
        (STAGE_ALPHA, [f32::NAN, 0.0], RUNNING), // breakdown
        (STAGE_ALPHA, [3.0, 0.0], CONVERGED),    // done: α = 0
        (STAGE_BETA, [2.5, 1.75], RUNNING),
        (STAGE_BETA, [1e-9, 1.75], RUNNING),  // converged
        (STAGE_BETA, [2.5, 1.75], BREAKDOWN), // done: no-op
    ];
    for (stage, red, done) in cases {
        let params = CgParams {
            stage,
            thresh: 1e-6,
            hist_len,
            pad: 0,
        };
        let mut sr = CgState { done, ..base };
        let mut hr = vec![-1f32; hist_len as usize];
        kernels_ref::mrf_cg_scalars(&params, [red[0] as f64, red[1] as f64], &mut sr, &mut hr);
        let mut sg = CgState { done, ..base };
        let mut hg = vec![-1f32; hist_len as usize];
        once::mrf_cg_scalars(gpu, &params, red, &mut sg, &mut hg).expect("mrf_cg_scalars");
        let what = format!("stage {stage} red {red:?} done {done}");
        assert_eq!(
            (sg.iter, sg.done, sg.pad),
            (sr.iter, sr.done, sr.pad),
            "{what}: counters"
        );
        for (name, g, r) in [
            ("rz", sg.rz, sr.rz),
            ("alpha", sg.alpha, sr.alpha),
            ("beta", sg.beta, sr.beta),
            ("rr", sg.rr, sr.rr),
        ] {
            // Divisions: WGSL allows 2.5 ulp.
            assert!(
                (g - r).abs() <= 4.0 * f32::EPSILON * r.abs(),
                "{what}: {name} gpu {g} vs reference {r}"
            );
        }
        assert!(
            sg.pq.to_bits() == sr.pq.to_bits() || (sg.pq.is_nan() && sr.pq.is_nan()),
            "{what}: pq {} vs {}",
            sg.pq,
            sr.pq
        );
        assert_eq!(hg, hr, "{what}: history");
    }
}

pub(super) fn max_abs(v: &[f64]) -> f64 {
    v.iter().fold(0.0, |m, x| m.max(x.abs()))
}

pub(super) fn max_diff(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max)
}

/// Tolerance of a GPU solution against the f64 one: `max |x_gpu − x_cpu| ≤ 1e-4·max|x_cpu|` (f32
/// solve to a relative residual of 1e-5 on systems with condition numbers ~10²–10³).
pub(super) const SOLVE_TOL: f64 = 1e-4;

#[test]
fn mrf_solve_gpu_matches_cpu() {
    let gpu = gpu();
    for (case, &(w, h, wd)) in [(1, 1, 1.0), (13, 7, 1.0), (40, 31, 0.0), (97, 61, 1.0)]
        .iter()
        .enumerate()
    {
        let sys = random_system(w, h, 70 + case as u64, wd);
        let exact = SolveOptions {
            tol: 1e-11,
            check_every: 1,
            ..SolveOptions::default()
        };
        let (xc, rc) = cpu::solve(&sys, None, &exact).unwrap();
        assert!(rc.converged, "{w}×{h}: CPU reference did not converge");
        let scale = max_abs(&xc);
        // Several bands of 2–5 rows (3–5 bands for h > 7), and one band.
        let tiles = Some(w as u64 * h.div_ceil(4).max(2) as u64);
        for (kind, omega) in [
            (SolverKind::Sor, 1.6),
            (SolverKind::Cg, 1.0),
            (SolverKind::Mg, 1.0),
        ] {
            let opts = SolveOptions {
                kind,
                omega,
                tol: 1e-5,
                max_iters: 20_000,
                check_every: 10,
            };
            let (x1, r1) = solve_gpu(gpu, &sys, None, &opts, None).expect("solve");
            let (xt, rt) = solve_gpu(gpu, &sys, None, &opts, tiles).expect("tiled solve");
            let what = format!("{w}×{h} w_diag {wd} {kind:?}");
            for (r, label) in [(&r1, "one band"), (&rt, "tiles")] {
                assert!(
                    r.converged && r.rel_residual < opts.tol,
                    "{what} {label}: {r:?}"
                );
                assert!(r.iterations > 0 || sys.len() == 1, "{what}: no iterations");
                assert_eq!(r.history.first().map(|h| h.0), Some(0), "{what}: history");
            }
            let (e1, et, e1t) = (max_diff(&x1, &xc), max_diff(&xt, &xc), max_diff(&x1, &xt));
            eprintln!(
                "solve {what}: {} / {} iterations, rel residual {:.2e} / {:.2e}; max |Δx|/max|x|: \
                 gpu−cpu {:.2e}, tiles−cpu {:.2e}, tiles−one band {:.2e}",
                r1.iterations,
                rt.iterations,
                r1.rel_residual,
                rt.rel_residual,
                e1 / scale,
                et / scale,
                e1t / scale
            );
            assert!(e1 <= SOLVE_TOL * scale, "{what}: gpu vs cpu {e1}");
            assert!(et <= SOLVE_TOL * scale, "{what}: tiled gpu vs cpu {et}");
            assert!(e1t <= SOLVE_TOL * scale, "{what}: tiled vs one band {e1t}");
        }
        // A fixed number of SOR sweeps reads exactly the same f32 values in every tiling: the halo
        // exchange must make the result bit-identical, whatever the band size.
        if h > 2 {
            let fixed = SolveOptions {
                kind: SolverKind::Sor,
                omega: 1.3,
                tol: 0.0,
                max_iters: 23,
                check_every: 7,
            };
            let (x1, r1) = solve_gpu(gpu, &sys, None, &fixed, None).expect("solve");
            let (x3, r3) = solve_gpu(gpu, &sys, None, &fixed, Some(w as u64 * 3)).expect("solve");
            assert_eq!(
                (r1.iterations, r3.iterations),
                (23, 23),
                "{w}×{h}: fixed sweeps"
            );
            assert!(
                x1 == x3,
                "{w}×{h}: 3-row bands changed SOR by {}",
                max_diff(&x1, &x3)
            );
        }
    }
}

#[test]
fn mrf_solve_gpu_stops_below_f32_precision() {
    let gpu = gpu();
    let sys = random_system(37, 23, 90, 1.0);
    for kind in [SolverKind::Sor, SolverKind::Cg, SolverKind::Mg] {
        let opts = SolveOptions {
            kind,
            omega: 1.5,
            tol: 1e-12,
            max_iters: 50_000,
            check_every: 5,
        };
        let (x, r) = solve_gpu(gpu, &sys, None, &opts, Some(37 * 6)).expect("solve");
        eprintln!(
            "{kind:?} to tol 1e-12: stopped after {} iterations at {:.2e}",
            r.iterations, r.rel_residual
        );
        assert!(!r.converged, "{kind:?}: f32 cannot reach 1e-12: {r:?}");
        assert!(
            r.iterations < 5_000,
            "{kind:?}: no stagnation stop ({} iterations)",
            r.iterations
        );
        assert!(
            r.rel_residual < 1e-5 && x.iter().all(|v| v.is_finite()),
            "{kind:?}: residual {}",
            r.rel_residual
        );
        // Starting from the answer converges at once to a looser tolerance.
        let loose = SolveOptions { tol: 1e-4, ..opts };
        let (_, r0) = solve_gpu(gpu, &sys, Some(&x), &loose, None).expect("warm start");
        assert!(
            r0.converged && r0.iterations == 0,
            "{kind:?} warm start: {r0:?}"
        );
    }
}
