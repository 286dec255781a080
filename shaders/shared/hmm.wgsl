// The structs of the dynamic-map kernels (hmm_em, and hmm_stats of hmm-mrf; f32 only: the
// f64 parameters of the hmm_mrf_* kernels are in hmm_mrf.wgsl). CPU twins: `HmmParams`, `HmmCell`,
// `HmmStats`, `hmm_code` and `hmm_flag` in kernels_ref/src/types.rs.

// Keep in sync with `HmmParams` in kernels_ref/src/types.rs (32 bytes).
struct HmmParams {
    n_cells: u32,
    n_steps: u32,
    words_per_step: u32,
    slot: u32,
    prior_move: f32, // the Beta prior on p01 and p10: α − 1 …
    prior_stay: f32, // … and β − 1
    tol_ll: f32,
    tol_param: f32,
}

// Keep in sync with `HmmCell` in kernels_ref/src/types.rs (32 bytes).
struct HmmCell {
    a: f32,
    b: f32,
    rho1: f32,
    loglik: f32,
    iters: u32,
    flags: u32,
    n_obs: u32,
    pad: u32,
}

// Keep in sync with `HmmStats` in kernels_ref/src/types.rs (32 bytes).
struct HmmStats {
    n: vec4<f32>,
    loglik: f32,
    rho1: f32,
    n_obs: u32,
    flags: u32,
}

// Evidence codes: one byte per cell-step, the log-likelihood ratio ℓ of the step's counts in
// 1/HMM_SCALE nat as an i8; 0 = no evidence (kernels_ref::types::hmm_code).
const HMM_NONE = 0u;
const HMM_SCALE = 8.0;
const HMM_CONVERGED = 1u;
const HMM_UNOBSERVED = 2u;
