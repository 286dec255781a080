//! CPU reference of `shaders/hmm_mrf_step.wgsl`: the accepted step of `hmm-mrf`'s M-step
//! (docs/methods.md G.3), `θ ← θ + α d` with `d = g ⊘ |h|` the preconditioned direction of the last
//! gradient records.

use rayon::prelude::*;

use crate::hmm_mrf_grad::direction;
use crate::types::HmmMrfParams;

/// `uv[i] += p.alpha · d(grad[i])` for every cell.
pub fn hmm_mrf_step(p: &HmmMrfParams, grad: &[[f64; 4]], uv: &mut [[f64; 2]]) {
    uv[..p.n_cells as usize]
        .par_iter_mut()
        .zip(grad)
        .for_each(|(x, g)| {
            let d = direction(g);
            x[0] += p.alpha * d[0];
            x[1] += p.alpha * d[1];
        });
}
