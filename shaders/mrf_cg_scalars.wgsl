// mrf_cg_scalars: the scalar part of a conjugate-gradient iteration, on the GPU so that an iteration
// needs no readback. One invocation reads the reduced sums red[0] (from reduce_sum) and updates the
// CG state buffer that mrf_cg_step / mrf_cg_direction read:
//   stage 0 START (red = (r·r, r·z) of a fresh residual): rr, rz; α = β = 0; done = rr < thresh.
//   stage 1 ALPHA (red = (p·Hp, ·)): α = rz / pq, or α = 0 and done = 2 if pq ≤ 0 or NaN (SPD H:
//                 only p = 0 gets there), or α = 0 if already done (later iterations are no-ops).
//   stage 2 BETA  (red = (r·r, r·z) after the step): iter += 1, history[(iter − 1) mod hist_len] = rr;
//                 done = 1 and β = 0 if rr < thresh, else β = rz_new / rz, rz = rz_new.
// `thresh` = (tol·‖b‖)² in f32, computed on the host; the host reads state + history at its checks.
// Dispatch: a single workgroup of one invocation (the work is a few flops; a bigger workgroup would
// only add invocations that must be masked off).
// CPU reference: kernels_ref/src/mrf_cg_scalars.rs.

#import mrf

// Keep in sync with `CgParams` in kernels_ref/src/mrf_cg_scalars.rs.
struct CgParams {
    stage: u32,
    thresh: f32,
    hist_len: u32,
    pad: u32,
}

@group(0) @binding(0) var<uniform> params: CgParams;
@group(0) @binding(1) var<storage, read> red: array<vec2<f32>>;
@group(0) @binding(2) var<storage, read_write> state: CgState;
@group(0) @binding(3) var<storage, read_write> history: array<f32>;

@compute @workgroup_size(1)
fn main() {
    var s = state;
    let v = red[0];
    if params.stage == 0u {
        s.rr = v.x;
        s.rz = v.y;
        s.alpha = 0.0;
        s.beta = 0.0;
        s.done = select(0u, 1u, v.x < params.thresh);
    } else if params.stage == 1u {
        s.pq = v.x;
        if s.done != 0u {
            s.alpha = 0.0;
        } else if v.x > 0.0 {
            s.alpha = s.rz / v.x;
        } else {
            s.alpha = 0.0;
            s.done = 2u;
        }
    } else {
        if s.done == 0u {
            s.iter += 1u;
            s.rr = v.x;
            history[(s.iter - 1u) % max(params.hist_len, 1u)] = v.x;
            if v.x < params.thresh {
                s.done = 1u;
                s.beta = 0.0;
            } else {
                s.beta = v.y / s.rz;
                s.rz = v.y;
            }
        }
    }
    state = s;
}
