//! CPU reference of `shaders/mrf_cg_scalars.wgsl`: the scalar part of a Jacobi-preconditioned
//! conjugate-gradient iteration, kept on the GPU (one invocation) so that an iteration reads nothing
//! back. It turns the reduced sums of `reduce_sum` into `α`, `β` and the stop flag of [`CgState`],
//! which `mrf_cg_step` and `mrf_cg_direction` read.

use bytemuck::{Pod, Zeroable};

/// `CgParams::stage`: a fresh residual, `red = (r·r, r·z)`: set `rr`, `rz`; `α = β = 0`.
pub const STAGE_START: u32 = 0;
/// `CgParams::stage`: after `mrf_apply`, `red = (p·Hp, ·)`: `α = rz / pq`.
pub const STAGE_ALPHA: u32 = 1;
/// `CgParams::stage`: after `mrf_cg_step`, `red = (r·r, r·z)`: count the iteration, test, `β`.
pub const STAGE_BETA: u32 = 2;

/// `CgState::done`: iterating.
pub const RUNNING: u32 = 0;
/// `CgState::done`: the (recursive) residual fell below the threshold; later iterations are no-ops.
pub const CONVERGED: u32 = 1;
/// `CgState::done`: `p·Hp ≤ 0` or NaN (for SPD `H` only at an exact solution); iterations stop.
pub const BREAKDOWN: u32 = 2;

/// The conjugate-gradient state, one per solve, in a GPU storage buffer. Keep in sync with
/// `struct CgState` in `shaders/shared/mrf.wgsl` (32 bytes).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct CgState {
    /// `r·z` of the current residual (`z = r / diag(H)`).
    pub rz: f32,
    /// Step length of the current iteration (0: no-op).
    pub alpha: f32,
    /// Direction update factor (0: restart, `p = z`).
    pub beta: f32,
    /// `r·r` of the latest (recursive) residual.
    pub rr: f32,
    /// `p·Hp` of the latest direction.
    pub pq: f32,
    /// Iterations done (counted by [`STAGE_BETA`]).
    pub iter: u32,
    /// [`RUNNING`], [`CONVERGED`] or [`BREAKDOWN`].
    pub done: u32,
    /// Padding.
    pub pad: u32,
}

/// Per-dispatch parameters of `mrf_cg_scalars`. Keep in sync with `struct CgParams` in
/// `shaders/mrf_cg_scalars.wgsl` (16 bytes).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct CgParams {
    /// [`STAGE_START`], [`STAGE_ALPHA`] or [`STAGE_BETA`].
    pub stage: u32,
    /// Stop when `r·r` falls below this: `(tol·‖b‖)²`.
    pub thresh: f32,
    /// Length of the `history` ring (`r·r` of iteration `i` at `(i − 1) mod hist_len`).
    pub hist_len: u32,
    /// Padding.
    pub pad: u32,
}

/// Apply one stage to `state` from the reduced sums `red` (the first value of the last
/// `reduce_sum` level); [`STAGE_BETA`] also records `r·r` in `history`.
pub fn mrf_cg_scalars(params: &CgParams, red: [f64; 2], state: &mut CgState, history: &mut [f32]) {
    let mut s = *state;
    let (v0, v1) = (red[0], red[1]);
    let thresh = params.thresh as f64;
    match params.stage {
        STAGE_START => {
            s.rr = v0 as f32;
            s.rz = v1 as f32;
            s.alpha = 0.0;
            s.beta = 0.0;
            s.done = if v0 < thresh { CONVERGED } else { RUNNING };
        }
        STAGE_ALPHA => {
            s.pq = v0 as f32;
            if s.done != RUNNING {
                s.alpha = 0.0;
            } else if v0 > 0.0 {
                s.alpha = (s.rz as f64 / v0) as f32;
            } else {
                s.alpha = 0.0;
                s.done = BREAKDOWN;
            }
        }
        _ => {
            if s.done == RUNNING {
                s.iter += 1;
                s.rr = v0 as f32;
                history[((s.iter - 1) % params.hist_len.max(1)) as usize] = v0 as f32;
                if v0 < thresh {
                    s.done = CONVERGED;
                    s.beta = 0.0;
                } else {
                    s.beta = (v1 / s.rz as f64) as f32;
                    s.rz = v1 as f32;
                }
            }
        }
    }
    *state = s;
}
