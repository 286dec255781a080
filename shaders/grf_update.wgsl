// grf_update: the recursive, inversion-free Gaussian-process update (ALGORITHMS.md E.3) of one local
// map per workgroup. Conditioning on one observation at a time: q = S[k,k] + σ_k², e = y_k − m[k],
// m += S[:,k]·e/q, S −= S[:,k] S[k,:]/q. Only the rows of training points still to be conditioned on
// (R = S[train, P], in `scratch`) and the diagonal (`var`) are kept: exactly E.3 for the outputs
// (mean and variance of the test points); see kernels_ref/src/grf_update.rs.
// Inputs: params, tiles, points (cell units; per tile training points first), obs ((y, σ²) per
// training point, indexed like points). Working/out: scratch (n_train × n_points per tile at
// scratch0), mean and var (indexed like points: the training slots hold the running values, the
// test slots the results; variances clamped at 0).
// Dispatch: one workgroup of WG_SIZE = 256 per tile (2-D grid of workgroups past 65535 tiles);
// n_train ≤ GRF_MAX_TRAIN (the host caps it).
// CPU reference: kernels_ref/src/grf_update.rs (f64).

#import grf

const WG_SIZE = 256u;
// Training points per tile: the column of the current observation is staged in workgroup memory.
const GRF_MAX_TRAIN = 2048u;

@group(0) @binding(0) var<uniform> params: GrfParams;
@group(0) @binding(1) var<storage, read> tiles: array<GrfTile>;
@group(0) @binding(2) var<storage, read> points: array<vec2<f32>>;
@group(0) @binding(3) var<storage, read> obs: array<vec2<f32>>;
@group(0) @binding(4) var<storage, read_write> scratch: array<f32>;
@group(0) @binding(5) var<storage, read_write> mean: array<f32>;
@group(0) @binding(6) var<storage, read_write> var_out: array<f32>;

var<workgroup> col: array<f32, GRF_MAX_TRAIN>;
var<workgroup> tile_wg: GrfTile;
var<workgroup> q_wg: f32;
var<workgroup> e_wg: f32;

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

    // Prior: R[i][j] = C(s_i, s_j) for training rows i, m = μ₀, var = C(s, s).
    for (var ix = lid; ix < m_train * n; ix += WG_SIZE) {
        let i = ix / n;
        let j = ix - i * n;
        scratch[base + ix] = grf_covariance(params, points[p0 + i], points[p0 + j]);
    }
    for (var j = lid; j < n; j += WG_SIZE) {
        mean[p0 + j] = params.mu0;
        var_out[p0 + j] = grf_covariance(params, points[p0 + j], points[p0 + j]);
    }
    storageBarrier();
    workgroupBarrier();

    for (var k = 0u; k < m_train; k++) {
        let row = base + k * n;
        if lid == 0u {
            // Rounding can drive a conditioned variance below 0 (E.3: clamp it).
            q_wg = max(scratch[row + k], 0.0) + obs[p0 + k].y;
            e_wg = obs[p0 + k].x - mean[p0 + k];
        }
        // Stage the column of k in the rows still to come before they change.
        for (var i = k + 1u + lid; i < m_train; i += WG_SIZE) {
            col[i] = scratch[base + i * n + k];
        }
        workgroupBarrier();
        let q = q_wg;
        let g = e_wg / q;
        for (var j = lid; j < n; j += WG_SIZE) {
            let rk = scratch[row + j];
            mean[p0 + j] += rk * g;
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
    for (var j = m_train + lid; j < n; j += WG_SIZE) {
        var_out[p0 + j] = max(var_out[p0 + j], 0.0);
    }
}
