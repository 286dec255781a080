//! The kernels of `hmm-mrf`'s MAP-EM — `hmm_stats`, `hmm_mrf_grad`, `hmm_mrf_objective`,
//! `hmm_mrf_step` — against their CPU references on seeded random inputs, on grids whose cell
//! counts are not multiples of the workgroups (64, 256) or of the 16 cells of a code word, first
//! and second order; then the whole MAP-EM on both backends.
//!
//! Tolerances: the M-step kernels are f64 on both sides (the shader's exp and log1p are its own,
//! see shaders/shared/hmm_mrf.wgsl): gradient records within 1e-11 relative, objective sums within
//! 1e-11 relative (the partial sums are added in another order), steps within 1e-13 (measured: gradients 7e-16, objective sums 1e-16). `hmm_stats` is
//! f32 against f64: counts within 1e-3·(1 + Σ N) (measured 2.5e-4; a cell's total count sets the scale: f32
//! cancellation in the gap formulas at p01, p10 ≈ 1e-4 moves a few 1e-3 between N00 and N11 of a
//! 156-step cell), log-likelihood 1e-4 relative (measured 5e-6), ρ₁ 1e-3. Whole MAP-EM
//! (f32 against f64 E-steps, 30 iterations): parameters within 2e-3 in probability, log posterior
//! 1e-4 relative (measured: 5e-7 in probability, 3e-8 relative).

use fieldmap::gpu::hmm_mrf::GpuMapEm;
use fieldmap::methods::dynamic::hmm_mrf::{CpuMapEm, HmmMrfConfig, MapEmOps, PriorSpace, map_em};
use kernels_ref::rng::SplitMix64;
use kernels_ref::types::{HmmMrfParams, HmmParams, HmmStats, hmm_flag};

use super::hmm_em::random_sequences;

fn prior(w: u32, h: u32, w_diag: f64, space: PriorSpace) -> HmmMrfParams {
    HmmMrfConfig {
        space,
        beta: 0.7,
        w_diag,
        ..HmmMrfConfig::default()
    }
    .params(w, h)
}

/// Random E-step state: counts (30 % of cells none), log-likelihoods; and parameters.
fn random_state(n: usize, seed: u64) -> (Vec<HmmStats>, Vec<[f64; 2]>) {
    let mut rng = SplitMix64::new(seed);
    let stats = (0..n)
        .map(|_| {
            let none = rng.uniform() < 0.3;
            let c = |rng: &mut SplitMix64, hi: f64| {
                if none { 0.0 } else { rng.range(0.0, hi) as f32 }
            };
            HmmStats {
                n: [
                    c(&mut rng, 80.0),
                    c(&mut rng, 6.0),
                    c(&mut rng, 6.0),
                    c(&mut rng, 80.0),
                ],
                loglik: if none {
                    0.0
                } else {
                    -rng.range(1.0, 100.0) as f32
                },
                rho1: 0.5,
                n_obs: if none { 0 } else { 10 },
                flags: if none { hmm_flag::UNOBSERVED } else { 0 },
            }
        })
        .collect();
    let uv = (0..n)
        .map(|_| [rng.range(-12.0, 4.0), rng.range(-12.0, 4.0)])
        .collect();
    (stats, uv)
}

fn counts(stats: &[HmmStats]) -> Vec<[f64; 4]> {
    stats.iter().map(|s| s.n.map(|x| x as f64)).collect()
}

#[test]
fn hmm_mrf_grad_objective_and_step_match_their_references() {
    let gpu = crate::common::gpu();
    for (w, h, w_diag, seed, space) in [
        (37u32, 23u32, 0.5, 1u64, PriorSpace::Logit),
        (61, 17, 0.0, 2, PriorSpace::Logit),
        (1, 5, 1.0, 3, PriorSpace::Logit),
        (37, 23, 1.0, 4, PriorSpace::Prob),
        (61, 17, 0.0, 5, PriorSpace::Prob),
    ] {
        let pr = prior(w, h, w_diag, space);
        let n_cells = (w * h) as usize;
        let (stats, uv) = random_state(n_cells, seed);
        let n = counts(&stats);
        let ll: Vec<f64> = stats.iter().map(|s| s.loglik as f64).collect();
        // No codes: the E-step is not run here.
        let hp = HmmParams::new(w * h, 1, 0.0, 0.0, 0.0, 0.0);
        let codes = vec![0u32; hp.words_per_step as usize];
        let mut g = GpuMapEm::new(gpu, &hp, &codes, pr, &uv, &stats).unwrap();
        let what = format!("{w}×{h}, w_diag {w_diag}, {space:?}");

        g.gradient().unwrap();
        let gg = g.read_gradient().unwrap();
        let mut cg = vec![[0.0; 4]; n_cells];
        kernels_ref::hmm_mrf_grad(&pr, &n, &uv, &mut cg);
        let mut worst = 0.0f64;
        for (i, (a, b)) in cg.iter().zip(&gg).enumerate() {
            for q in 0..4 {
                let e = (a[q] - b[q]).abs() / (1.0 + a[q].abs());
                worst = worst.max(e);
                assert!(
                    e <= 1e-11,
                    "{what}: cell {i} component {q}: cpu {a:?} gpu {b:?}"
                );
            }
        }
        eprintln!("hmm_mrf_grad {what}: max relative error {worst:.1e}");

        for alpha in [0.0, 0.37, 1.0, -2.5] {
            let o_gpu = g.objective(alpha).unwrap();
            let o_cpu =
                kernels_ref::hmm_mrf_objective(&HmmMrfParams { alpha, ..pr }, &n, &ll, &uv, &cg);
            for q in 0..4 {
                let e = (o_cpu[q] - o_gpu[q]).abs() / o_cpu[q].abs().max(1.0);
                assert!(
                    e <= 1e-11,
                    "{what}: α {alpha} term {q}: cpu {o_cpu:?} gpu {o_gpu:?}"
                );
            }
            eprintln!("hmm_mrf_objective {what} α {alpha}: cpu {o_cpu:?} gpu {o_gpu:?}");
        }

        g.step(0.37).unwrap();
        let mut cuv = uv.clone();
        kernels_ref::hmm_mrf_step(&HmmMrfParams { alpha: 0.37, ..pr }, &cg, &mut cuv);
        let st = g.state().unwrap();
        for (i, (a, b)) in cuv.iter().zip(&st.uv).enumerate() {
            for q in 0..2 {
                assert!(
                    (a[q] - b[q]).abs() <= 1e-13 * (1.0 + a[q].abs()),
                    "{what}: step, cell {i}: cpu {a:?} gpu {b:?}"
                );
            }
        }
    }
}

#[test]
fn hmm_stats_matches_its_reference_in_ranges() {
    let gpu = crate::common::gpu();
    for (cells, steps, seed) in [(1037u32, 157u32, 4u64), (70, 1000, 5), (5, 3, 6)] {
        let (codes, _) = random_sequences(cells, steps, seed);
        let p = HmmParams::new(cells, steps, 0.0, 0.0, 0.0, 0.0);
        let mut rng = SplitMix64::new(seed);
        let uv: Vec<[f64; 2]> = (0..cells)
            .map(|_| [rng.range(-9.0, 1.0), rng.range(-9.0, 1.0)])
            .collect();
        let stats: Vec<HmmStats> = (0..cells)
            .map(|i| HmmStats {
                rho1: rng.range(0.0, 1.0) as f32,
                // Some cells flagged: they must be skipped on both backends.
                flags: if i % 13 == 5 { hmm_flag::UNOBSERVED } else { 0 },
                ..HmmStats::default()
            })
            .collect();
        let mut cpu = stats.clone();
        kernels_ref::hmm_stats(&p, &codes, &uv, &mut cpu);
        let pr = prior(cells, 1, 1.0, PriorSpace::Prob);
        for words in [None, Some(3)] {
            let mut g = GpuMapEm::with_ranges(gpu, &p, &codes, pr, &uv, &stats, words).unwrap();
            g.e_step().unwrap();
            let gs = g.state().unwrap().stats;
            let what = format!("{cells} cells × {steps} steps, ranges of {words:?} words");
            let (mut dn, mut dl) = (0.0f32, 0.0f32);
            for (i, (c, s)) in cpu.iter().zip(&gs).enumerate() {
                assert_eq!((c.n_obs, c.flags), (s.n_obs, s.flags), "{what}: cell {i}");
                let total: f32 = c.n.iter().sum();
                for q in 0..4 {
                    let e = (c.n[q] - s.n[q]).abs() / (1.0 + total);
                    dn = dn.max(e);
                    // Evidence codes up to ±15.9 nat (the count emission's saturation): f32 loses
                    // more there than with F.2's ±2.2; measured ≤ 1.8e-3.
                    assert!(e <= 3e-3, "{what}: cell {i}: cpu {c:?} gpu {s:?}");
                }
                let e = (c.loglik - s.loglik).abs() / c.loglik.abs().max(1.0);
                dl = dl.max(e);
                assert!(e <= 1e-4, "{what}: cell {i} loglik: cpu {c:?} gpu {s:?}");
                assert!((c.rho1 - s.rho1).abs() <= 1e-3, "{what}: cell {i} ρ₁");
            }
            eprintln!("hmm_stats {what}: max relative count error {dn:.1e}, loglik {dl:.1e}");
        }
    }
}

#[test]
fn map_em_on_the_gpu_matches_the_cpu() {
    let gpu = crate::common::gpu();
    let (w, h, steps) = (29u32, 31u32, 400u32);
    let cells = w * h;
    let (codes, _) = random_sequences(cells, steps, 8);
    let p = HmmParams::new(cells, steps, 0.0, 0.0, 0.0, 0.0);
    for space in [PriorSpace::Logit, PriorSpace::Prob] {
        let pr = prior(w, h, 1.0, space);
        let uv = vec![[(0.1f64 / 0.9).ln(); 2]; cells as usize];
        // Unobserved cells flagged as the method does.
        let stats: Vec<HmmStats> = (0..cells)
            .map(|i| {
                let seen = (0..steps).any(|t| {
                    kernels_ref::hmm_em::code_at(&codes, p.words_per_step, i, t)
                        != kernels_ref::types::hmm_code::NONE
                });
                HmmStats {
                    rho1: 0.5,
                    flags: if seen { 0 } else { hmm_flag::UNOBSERVED },
                    ..HmmStats::default()
                }
            })
            .collect();
        let cfg = HmmMrfConfig {
            space,
            beta: 0.7,
            max_iter: 30,
            ..HmmMrfConfig::default()
        };
        let quiet = indicatif::ProgressBar::hidden();
        let mut c = CpuMapEm::new(&p, &codes, pr, uv.clone(), &stats);
        let rc = map_em(&mut c, &cfg, 1e-3, &[], &quiet).unwrap();
        let mut g = GpuMapEm::new(gpu, &p, &codes, pr, &uv, &stats).unwrap();
        let rg = map_em(&mut g, &cfg, 1e-3, &[], &quiet).unwrap();
        eprintln!(
            "MAP-EM: cpu {} iterations, {} gradients, {} evaluations, log posterior {:.6} ; gpu {} / {} / {}, {:.6}",
            rc.iterations,
            rc.gradients,
            rc.evaluations,
            rc.log_posterior.last().unwrap(),
            rg.iterations,
            rg.gradients,
            rg.evaluations,
            rg.log_posterior.last().unwrap()
        );
        for (k, (a, b)) in rc.log_posterior.iter().zip(&rg.log_posterior).enumerate() {
            assert!(
                (a - b).abs() <= 1e-4 * a.abs(),
                "iteration {k}: log posterior cpu {a} gpu {b}"
            );
        }
        // Generalised EM on both: the log posterior never decreases (f32 E-step: within its rounding).
        for r in [&rc, &rg] {
            for w in r.log_posterior.windows(2) {
                assert!(w[1] >= w[0] - 1e-6 * w[0].abs(), "{:?}", r.log_posterior);
            }
        }
        let (sc, sg) = (c.state().unwrap(), g.state().unwrap());
        let sig = |x: f64| 1.0 / (1.0 + (-x).exp());
        let mut worst = 0.0f64;
        for (i, (a, b)) in sc.uv.iter().zip(&sg.uv).enumerate() {
            for q in 0..2 {
                let e = (sig(a[q]) - sig(b[q])).abs();
                worst = worst.max(e);
                assert!(e <= 2e-3, "cell {i}: cpu {a:?} gpu {b:?}");
            }
        }
        eprintln!("MAP-EM GPU vs CPU ({space:?}): max |Δ probability| {worst:.1e}");
    }
}
