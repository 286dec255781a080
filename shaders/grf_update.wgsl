// grf_update: the recursive, inversion-free Gaussian-process update (docs/methods.md E.3) of one local
// map per workgroup, in f64. Conditioning on one observation at a time: q = S[k,k] + σ_k²,
// e = y_k − m[k], m += S[:,k]·e/q, S −= S[:,k] S[k,:]/q. Only the rows of training points still to be
// conditioned on (R = S[train, P], in `scratch`) and the diagonal (`var`) are kept: exactly E.3 for
// the outputs (mean and variance of the test points); see kernels_ref/src/grf_update.rs.
// Why f64: the covariance-form update cancels large terms; with many nearby observations f32 lost
// all accuracy (relative errors of order 1 against the f64 reference on 300-point tiles).
// Inputs: params, tiles, obs ((y, σ²) per training point, indexed like the tile's points).
// In/out: scratch (the prior rows R₀ = C(train, P) from the host, n_train × n_points per tile at
// scratch0, overwritten), mean (μ₀ in, posterior out) and var (C(s, s) in, posterior out), both
// indexed like points: the training slots hold running values, the test slots the results

// Dispatch: one workgroup of WG_SIZE = 256 per tile (2-D grid of workgroups past 65535 tiles),
// observation steps params.k0 .. params.k1 per dispatch: the host splits the recursion into chunks
// so that no loop runs more than ~60 000 iterations per invocation (llvmpipe, i.e. lavapipe, stops
// any loop after 65 535 iterations per invocation, counting every entry of a nested loop; without
// chunks larger local maps came back half-conditioned). n_train ≤ GRF_MAX_TRAIN (the host caps it).
// The host clamps the variances at 0 after the last chunk. Needs SHADER_F64.
// CPU reference: kernels_ref/src/grf_update.rs.

#import grf

const WG_SIZE = 256u;
// Training points per tile: the column of the current observation is staged in workgroup memory
// (12 KiB of f64, inside the 16 KiB every device offers).
const GRF_MAX_TRAIN = 1536u;

@group(0) @binding(0) var<uniform> params: GrfParams;
@group(0) @binding(1) var<storage, read> tiles: array<GrfTile>;
@group(0) @binding(2) var<storage, read> obs: array<vec2<f64>>;
@group(0) @binding(3) var<storage, read_write> scratch: array<f64>;
@group(0) @binding(4) var<storage, read_write> mean: array<f64>;
@group(0) @binding(5) var<storage, read_write> var_out: array<f64>;

var<workgroup> col: array<f64, GRF_MAX_TRAIN>;
var<workgroup> tile_wg: GrfTile;
var<workgroup> q_wg: f64;
var<workgroup> e_wg: f64;

@compute @workgroup_size(WG_SIZE)
fn main(
    @builtin(workgroup_id) wg_id: vec3<u32>,
    @builtin(num_workgroups) n_wg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let wg = wg_id.y * n_wg.x + wg_id.x;
    if lid == 0u {
        if wg < params.n_tiles {
            tile_wg = tiles[wg];
        } else {
            tile_wg = GrfTile(0u, 0u, 0u, 0u);
        }
    }
    let t = workgroupUniformLoad(&tile_wg);
    let n = t.n_points;
    let m_train = min(t.n_train, GRF_MAX_TRAIN);
    let p0 = t.point0;
    let base = t.scratch0;
    let zero = f64(0.0);

    for (var k = params.k0; k < min(params.k1, m_train); k++) {
        let row = base + k * n;
        if lid == 0u {
            // Rounding can drive a conditioned variance below 0 (E.3: clamp it).
            q_wg = max(scratch[row + k], zero) + obs[p0 + k].y;
            e_wg = obs[p0 + k].x - mean[p0 + k];
        }
        // Stage the column of k in the rows still to come before they change.
        for (var i = k + 1u + lid; i < m_train; i += WG_SIZE) {
            col[i] = scratch[base + i * n + k];
        }
        workgroupBarrier();
        let q = q_wg;
        let e = e_wg;
        for (var j = lid; j < n; j += WG_SIZE) {
            let rk = scratch[row + j];
            mean[p0 + j] += rk * e / q;
            var_out[p0 + j] -= rk * rk / q;
        }
        let rows = m_train - k - 1u;
        for (var ix = lid; ix < rows * n; ix += WG_SIZE) {
            let i = ix / n;
            let j = ix - i * n;
            let dst = base + (k + 1u + i) * n + j;
            scratch[dst] -= col[k + 1u + i] / q * scratch[row + j];
        }
        storageBarrier();
        workgroupBarrier();
    }
}
