//! `hmm_em`: the GPU kernel (f32) against its reference (f64 inside, f32 state) on seeded random
//! observation sequences — cell counts that are not multiples of the 64-invocation workgroup or of
//! the 4 cells of a code word, sparse and dense sequences, cells cut into ranges — after the same
//! number of EM iterations, and to convergence.
//!
//! Tolerance: f32 against f64 arithmetic over a few hundred observations per cell and 10 EM
//! iterations; measured max |Δa|, |Δb| below 2e-4 and |ΔlogL| below 1e-4 relative. Bounds: 1e-3 on
//! the probabilities, 1e-3 relative on the log-likelihood.

use fieldmap::gpu::hmm::{hmm_em_gpu, hmm_em_gpu_ranges};
use kernels_ref::rng::SplitMix64;
use kernels_ref::types::{HmmCell, HmmParams, hmm_code, hmm_flag};

/// `cells × steps` codes: each cell a random 2-state chain seen through random-strength evidence
/// with 10 % of it wrong, observed at a cell-specific rate (some never).
pub(super) fn random_sequences(cells: u32, steps: u32, seed: u64) -> (Vec<u32>, u32) {
    let mut rng = SplitMix64::new(seed);
    let wps = cells.div_ceil(hmm_code::PER_WORD);
    let mut codes = vec![0u32; (wps * steps) as usize];
    for i in 0..cells {
        let (a, b) = (rng.range(0.001, 0.5), rng.range(0.001, 0.5));
        let p_obs = [0.0, 0.02, 0.3, 1.0][(rng.uniform() * 4.0) as usize];
        let mut s = rng.uniform() < 0.5;
        for t in 0..steps {
            let code = if rng.uniform() >= p_obs {
                hmm_code::NONE
            } else {
                // A log-likelihood ratio of 0.5 … 8 nat towards the state (saturated codes
                // included), 10 % of steps pointing the wrong way.
                let l = rng.range(0.5, 20.0).min(16.0);
                hmm_code::encode(if s ^ (rng.uniform() < 0.1) { l } else { -l })
            };
            codes[(t * wps + i / hmm_code::PER_WORD) as usize] |=
                code << (hmm_code::BITS * (i % hmm_code::PER_WORD));
            s = if s {
                rng.uniform() >= b
            } else {
                rng.uniform() < a
            };
        }
    }
    (codes, wps)
}

fn initial(cells: u32) -> Vec<HmmCell> {
    (0..cells).map(|_| HmmCell::start(0.1, 0.1)).collect()
}

fn compare(cpu: &[HmmCell], gpu: &[HmmCell], what: &str) {
    let (mut da, mut dl) = (0.0f32, 0.0f32);
    for (i, (c, g)) in cpu.iter().zip(gpu).enumerate() {
        assert_eq!(
            c.flags & hmm_flag::UNOBSERVED,
            g.flags & hmm_flag::UNOBSERVED,
            "{what}: cell {i}"
        );
        assert_eq!(c.n_obs, g.n_obs, "{what}: cell {i} observations");
        if c.flags & hmm_flag::UNOBSERVED != 0 {
            continue;
        }
        da = da
            .max((c.a - g.a).abs())
            .max((c.b - g.b).abs())
            .max((c.rho1 - g.rho1).abs());
        dl = dl.max((c.loglik - g.loglik).abs() / c.loglik.abs().max(1.0));
        assert!(
            (c.a - g.a).abs() <= 1e-3
                && (c.b - g.b).abs() <= 1e-3
                && (c.rho1 - g.rho1).abs() <= 1e-3,
            "{what}: cell {i}: cpu {c:?} gpu {g:?}"
        );
        assert!(
            (c.loglik - g.loglik).abs() <= 1e-3 * c.loglik.abs().max(1.0),
            "{what}: cell {i} log-likelihood: cpu {c:?} gpu {g:?}"
        );
    }
    eprintln!("{what}: max |Δ parameter| {da:.2e}, max relative |Δ logL| {dl:.2e}");
}

#[test]
fn hmm_em_matches_reference_after_the_same_iterations() {
    let gpu = crate::common::gpu();
    for (cells, steps, seed) in [(1037u32, 157u32, 1u64), (70, 1000, 2), (5, 3, 3)] {
        let (codes, _) = random_sequences(cells, steps, seed);
        // Tolerances 0: no cell converges, so both run exactly 10 iterations.
        let p = HmmParams::new(cells, steps, 0.5, 8.0, 0.0, 0.0);
        let mut cpu = initial(cells);
        for _ in 0..10 {
            kernels_ref::hmm_em(&p, &codes, &mut cpu);
        }
        let mut g = initial(cells);
        let run = hmm_em_gpu(gpu, &p, &codes, &mut g, 10, 4).unwrap();
        assert_eq!(run.iterations, 10);
        compare(&cpu, &g, &format!("{cells} cells × {steps} steps"));
        // The same in ranges of 3 words (48 cells): cells are independent.
        let mut r = initial(cells);
        hmm_em_gpu_ranges(gpu, &p, &codes, &mut r, 10, 3, 3).unwrap();
        compare(&g, &r, &format!("{cells} cells × {steps} steps, ranges"));
    }
}

#[test]
fn hmm_em_converges_on_both_backends_to_the_same_estimates() {
    let gpu = crate::common::gpu();
    let (cells, steps) = (777u32, 300u32);
    let (codes, _) = random_sequences(cells, steps, 9);
    let p = HmmParams::new(cells, steps, 0.5, 8.0, 1e-6, 1e-5);
    let mut cpu = initial(cells);
    let mut iters = 0;
    while iters < 1000 && kernels_ref::hmm_em(&p, &codes, &mut cpu) > 0 {
        iters += 1;
    }
    let mut g = initial(cells);
    let run = hmm_em_gpu(gpu, &p, &codes, &mut g, 1000, 8).unwrap();
    let converged = |v: &[HmmCell]| {
        v.iter()
            .filter(|c| c.flags & hmm_flag::CONVERGED != 0)
            .count()
    };
    eprintln!(
        "cpu: {} iterations, {} converged; gpu: {} iterations, {} converged",
        iters + 1,
        converged(&cpu),
        run.iterations,
        converged(&g)
    );
    // Converged estimates agree to a looser bound: f32 and f64 may stop an iteration apart on flat
    // likelihoods (poorly identified parameters move by up to tol_param per iteration there).
    let mut worse = 0;
    for (c, gg) in cpu.iter().zip(&g) {
        if c.flags & hmm_flag::UNOBSERVED == 0
            && ((c.a - gg.a).abs() > 1e-2 || (c.b - gg.b).abs() > 1e-2)
        {
            worse += 1;
        }
    }
    assert!(
        worse * 100 <= cells as usize,
        "{worse} cells differ by more than 0.01"
    );
}
