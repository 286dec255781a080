//! The GPU multigrid kernels (`shaders/mg_*.wgsl`) against their f64 references in `kernels_ref`, and
//! the GPU's `--solver mg` (V-cycle-preconditioned CG) against the CPU solution and Jacobi-CG.
//!
//! Inputs are seeded and rounded to f32 first (helpers of `super::mrf`). Tolerances, ε = 2⁻²³:
//! * `mg_restrict`: a sum of ≤ 4 f32 terms, `|gpu − ref| ≤ 4ε·Σ|terms|` (3 roundings);
//! * `mg_prolong`: one product and one add, `4ε·(|x| + |scale·x_c|)`;
//! * `mg_coarse_solve`: an `n`-term dot product summed in order, `(n + 1)ε·Σ|terms|` (the textbook
//!   bound of recursive summation);
//! * `mg_dot`: partials as the other reducing kernels (`1e-6·Σ|terms|`);
//! * `mg_direction`: `4ε` of the operand magnitudes; `β = 0` gives `p = z` bit for bit;
//! * cells a kernel must not write (other bands' coarse rows, halos) must be bit-identical.

use fieldmap::gpu::mrf::{once, solve_gpu};
use fieldmap::solver::{SolveOptions, SolverKind};
use kernels_ref::rng::SplitMix64;
use kernels_ref::types::MgParams;

use super::mrf::{
    BandView, CASES, EPS, cg_state, check, check_partials, f32r, random_field, random_system, to32,
};
use crate::common::gpu;

/// Bands of even rows (as the GPU multigrid plans them): one band, and ~4 bands.
fn even_splits(h: u32) -> Vec<Vec<(u32, u32)>> {
    let mut out = vec![vec![(0, h)]];
    if h > 3 {
        let rows = (h.div_ceil(4) + 1) & !1;
        out.push(
            (0..h.div_ceil(rows))
                .map(|j| (j * rows, rows.min(h - j * rows)))
                .collect(),
        );
    }
    out
}

fn transfer(w: u32, h: u32, row0: u32, rows: u32, scale: f32) -> MgParams {
    MgParams {
        width: w,
        height: h,
        row0,
        rows,
        coarse_width: w.div_ceil(2),
        scale,
        cells: w.div_ceil(2) * h.div_ceil(2),
        pad: 0,
    }
}

fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

#[test]
fn mg_restrict_matches_reference() {
    let gpu = gpu();
    for (case, &(w, h, _)) in CASES.iter().enumerate() {
        let mut rng = SplitMix64::new(8000 + case as u64);
        let (ws, wc, hc) = (w as usize, w.div_ceil(2) as usize, h.div_ceil(2) as usize);
        let r = random_field(ws * h as usize, &mut rng, -5.0, 5.0);
        let b0 = random_field(wc * hc, &mut rng, -1.0, 1.0);
        let x0 = random_field(wc * (hc + 2), &mut rng, -1.0, 1.0);
        let mut worst: f64 = 0.0;
        for split in even_splits(h) {
            for &(row0, rows) in &split {
                let p = transfer(w, h, row0, rows, 1.5);
                let rb = &r[row0 as usize * ws..(row0 + rows) as usize * ws];
                let (mut br, mut xr) = (b0.clone(), x0.clone());
                kernels_ref::mg_restrict(&p, rb, &mut br, &mut xr);
                let (mut bg, mut xg) = (to32(&b0), to32(&x0));
                once::mg_restrict(gpu, &p, &to32(rb), &mut bg, &mut xg).expect("mg_restrict");
                let what = format!("{w}×{h} band {row0}+{rows}");
                let (kc0, kc1) = p.coarse_rows();
                let mine = |kc: usize| (kc0 as usize..kc1 as usize).contains(&kc);
                let e = check(&format!("{what} b_c"), &f64s(&bg), &br, |i| {
                    let (kc, cc) = (i / wc, i % wc);
                    if !mine(kc) {
                        return f64::MIN_POSITIVE; // other bands' rows untouched
                    }
                    let mut mag = 0.0;
                    for k in 2 * kc..(2 * kc + 2).min((row0 + rows) as usize) {
                        for c in 2 * cc..(2 * cc + 2).min(ws) {
                            mag += r[k * ws + c].abs();
                        }
                    }
                    4.0 * EPS * mag + f64::MIN_POSITIVE
                });
                for (i, (&g, &want)) in xg.iter().zip(&xr).enumerate() {
                    assert!(
                        g.to_bits() == (want as f32).to_bits(),
                        "{what}: x_c[{i}] = {g}, want {want}"
                    );
                }
                worst = worst.max(e);
            }
        }
        eprintln!("mg_restrict {w}×{h}: worst {worst:.3} of tolerance");
    }
}

#[test]
fn mg_prolong_matches_reference() {
    let gpu = gpu();
    for (case, &(w, h, _)) in CASES.iter().enumerate() {
        let mut rng = SplitMix64::new(8100 + case as u64);
        let (ws, wc, hc) = (w as usize, w.div_ceil(2) as usize, h.div_ceil(2) as usize);
        let xc = random_field(wc * (hc + 2), &mut rng, -3.0, 3.0);
        let xfull = random_field(ws * (h as usize + 2), &mut rng, -5.0, 5.0);
        let mut worst: f64 = 0.0;
        for split in even_splits(h) {
            for &(row0, rows) in &split {
                let p = transfer(w, h, row0, rows, 1.5);
                let a = row0 as usize * ws;
                let band = &xfull[a..a + (rows as usize + 2) * ws];
                let mut xr = band.to_vec();
                kernels_ref::mg_prolong(&p, &xc, &mut xr);
                let mut xg = to32(band);
                once::mg_prolong(gpu, &p, &to32(&xc), &mut xg).expect("mg_prolong");
                let what = format!("{w}×{h} band {row0}+{rows}");
                let own = ws..ws + rows as usize * ws;
                let e = check(&what, &f64s(&xg), &xr, |i| {
                    if !own.contains(&i) {
                        return f64::MIN_POSITIVE; // halos untouched
                    }
                    let (k, c) = (row0 as usize + i / ws - 1, i % ws);
                    let corr = 1.5 * xc[(k / 2 + 1) * wc + c / 2];
                    4.0 * EPS * (band[i].abs() + corr.abs()) + f64::MIN_POSITIVE
                });
                worst = worst.max(e);
            }
        }
        eprintln!("mg_prolong {w}×{h}: worst {worst:.3} of tolerance");
    }
}

#[test]
fn mg_coarse_solve_matches_reference() {
    let gpu = gpu();
    for (case, &(cw, n)) in [(1u32, 1u32), (7, 35), (13, 97), (16, 256), (17, 289)]
        .iter()
        .enumerate()
    {
        let mut rng = SplitMix64::new(8200 + case as u64);
        let nn = n as usize;
        // A symmetric matrix (the shader reads columns, the reference the same entries).
        let mut m = vec![0.0; nn * nn];
        for i in 0..nn {
            for j in 0..=i {
                let v = f32r(rng.range(-1.0, 1.0));
                m[i * nn + j] = v;
                m[j * nn + i] = v;
            }
        }
        let b = random_field(nn, &mut rng, -5.0, 5.0);
        let x0 = random_field(nn + 2 * cw as usize, &mut rng, -1.0, 1.0);
        let p = MgParams {
            coarse_width: cw,
            cells: n,
            ..MgParams::default()
        };
        let mut xr = x0.clone();
        kernels_ref::mg_coarse_solve(&p, &m, &b, &mut xr);
        let mut xg = to32(&x0);
        once::mg_coarse_solve(gpu, &p, &to32(&m), &to32(&b), &mut xg).expect("mg_coarse_solve");
        let cws = cw as usize;
        let e = check(&format!("n {n}"), &f64s(&xg), &xr, |i| {
            if i < cws || i >= cws + nn {
                return f64::MIN_POSITIVE; // halos untouched
            }
            let mag: f64 = (0..nn).map(|j| (m[j * nn + i - cws] * b[j]).abs()).sum();
            (nn as f64 + 1.0) * EPS * mag + f64::MIN_POSITIVE
        });
        eprintln!("mg_coarse_solve n {n}: worst {e:.3} of tolerance");
    }
}

#[test]
fn mg_dot_matches_reference() {
    let gpu = gpu();
    for (case, &(w, h, _)) in CASES.iter().enumerate() {
        let mut rng = SplitMix64::new(8300 + case as u64);
        let (ws, n) = (w as usize, (w * h) as usize);
        let sys = random_system(w, h, 83 + case as u64, 1.0);
        let r = random_field(n, &mut rng, -5.0, 5.0);
        let z = random_field(n + 2 * ws, &mut rng, -2.0, 2.0);
        let mut worst: f64 = 0.0;
        for split in super::mrf::splits(h) {
            for &(row0, rows) in &split {
                let v = BandView::new(&sys, row0, rows, 0, 1.0);
                let (rb, zb) = (&r[v.a..v.z], v.halo(&z, ws));
                let sums = kernels_ref::mg_dot(&v.p, rb, zb);
                let parts = once::mg_dot(gpu, &v.p, &to32(rb), &to32(zb)).expect("mg_dot");
                let terms: Vec<[f64; 2]> = rb
                    .iter()
                    .zip(&zb[ws..])
                    .map(|(r, z)| [r * r, r * z])
                    .collect();
                let what = format!("{w}×{h} band {row0}+{rows}");
                worst = worst.max(check_partials(&what, &parts, &terms, [sums.0, sums.1]));
            }
        }
        eprintln!("mg_dot {w}×{h}: worst {worst:.3} of tolerance");
    }
}

#[test]
fn mg_direction_matches_reference() {
    let gpu = gpu();
    for (case, &(w, h, _)) in CASES.iter().enumerate() {
        let mut rng = SplitMix64::new(8400 + case as u64);
        let (ws, n) = (w as usize, (w * h) as usize);
        let sys = random_system(w, h, 84 + case as u64, 0.0);
        let z = random_field(n + 2 * ws, &mut rng, -5.0, 5.0);
        for beta in [f32r(rng.range(0.1, 0.9)) as f32, 0.0] {
            // β = 0 must ignore p entirely, even NaN (a restart after anything).
            let pfull: Vec<f64> = if beta == 0.0 {
                vec![f64::NAN; n + 2 * ws]
            } else {
                random_field(n + 2 * ws, &mut rng, -2.0, 2.0)
            };
            let state = cg_state(1.0, beta);
            let mut worst: f64 = 0.0;
            for split in super::mrf::splits(h) {
                for &(row0, rows) in &split {
                    let v = BandView::new(&sys, row0, rows, 0, 1.0);
                    let zb = v.halo(&z, ws);
                    let mut pr = v.halo(&pfull, ws).to_vec();
                    kernels_ref::mg_direction(&v.p, &state, zb, &mut pr);
                    let mut pg = to32(v.halo(&pfull, ws));
                    once::mg_direction(gpu, &v.p, &state, &to32(zb), &mut pg)
                        .expect("mg_direction");
                    let what = format!("{w}×{h} β {beta} band {row0}+{rows}");
                    let nb = v.z - v.a;
                    for (i, (&g, &want)) in pg.iter().zip(&pr).enumerate() {
                        let own = (ws..ws + nb).contains(&i);
                        if !own || beta == 0.0 {
                            // Halos untouched; β = 0: p = z exactly.
                            assert!(
                                g.to_bits() == (want as f32).to_bits(),
                                "{what}: p[{i}] = {g}, want {want}"
                            );
                        }
                    }
                    if beta != 0.0 {
                        let p0 = v.halo(&pfull, ws);
                        let e = check(&what, &f64s(&pg), &pr, |i| {
                            4.0 * EPS * (zb[i].abs() + (beta as f64 * p0[i]).abs())
                                + f64::MIN_POSITIVE
                        });
                        worst = worst.max(e);
                    }
                }
            }
            if beta != 0.0 {
                eprintln!("mg_direction {w}×{h} β {beta}: worst {worst:.3} of tolerance");
            }
        }
    }
}

/// The GPU V-cycle does what the CPU one does for CG: on the prediction problems of the bench, a
/// few tens of iterations where Jacobi-CG needs hundreds, whatever the banding.
#[test]
fn mg_solve_gpu_needs_far_fewer_iterations_than_jacobi_cg() {
    let gpu = gpu();
    for n in [129, 257] {
        let sys = fieldmap::bench::prediction_system(n, 5);
        let opts = SolveOptions {
            tol: 1e-5,
            max_iters: 20_000,
            check_every: 10,
            ..SolveOptions::default()
        };
        let cg = SolveOptions {
            kind: SolverKind::Cg,
            ..opts
        };
        let mg = SolveOptions {
            kind: SolverKind::Mg,
            ..opts
        };
        let (_, rc) = solve_gpu(gpu, &sys, None, &cg, None).expect("cg");
        let (_, rm) = solve_gpu(gpu, &sys, None, &mg, None).expect("mg");
        let (_, rt) = solve_gpu(gpu, &sys, None, &mg, Some(n as u64 * 37)).expect("mg tiles");
        eprintln!(
            "{n}²: GPU Jacobi-CG {} iterations, MG-PCG {} (tiled {}), passes {} / {}",
            rc.iterations, rm.iterations, rt.iterations, rc.stencil_passes, rm.stencil_passes
        );
        for r in [&rc, &rm, &rt] {
            assert!(r.converged, "{n}²: {r:?}");
        }
        assert_eq!(rm.kind, SolverKind::Mg, "{n}²: report kind");
        assert!(
            rm.iterations <= 30,
            "{n}²: MG took {} iterations",
            rm.iterations
        );
        assert!(
            4 * rm.iterations < rc.iterations && rt.iterations <= rm.iterations + 3,
            "{n}²: MG {} (tiled {}) vs Jacobi-CG {}",
            rm.iterations,
            rt.iterations,
            rc.iterations
        );
    }
}
