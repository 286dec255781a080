// mrf_sweep: one colour of a 4-colour SOR sweep of H x = b (H = diag(d) + c·L_w, free boundary) on
// one tile (row band): every cell of colour `params.colour` — (col mod 2) + 2·(global row mod 2) —
// gets x_i ← (1−ω)·x_i + ω·(b_i + c·Σ_j w_ij x_j) / (d_i + c·Σ_j w_ij), the relaxed conditional mean.
// Inputs: params, d, b (rows × width). In/out: x (halo layout, (rows + 2) × width; halos read only).
// Cells of one colour are never neighbours (not even diagonally), so all of them update in parallel
// and the result equals the sequential Gauss–Seidel order within the colour.
// Dispatch: one invocation per cell *of the colour* (≈ rows·width/4; the others would only exit), 1-D
// workgroups of 256 (a 1-D index keeps every lane busy for any width, even 1; 2-D grid of workgroups
// past 65535 groups). Invocation j → band-local row k0 + 2·(j / nc), column c0 + 2·(j % nc).
// CPU reference: kernels_ref/src/mrf_sweep.rs (which loops over all cells and skips other colours).

#import mrf_stencil

const WG_SIZE = 256u;

@group(0) @binding(0) var<uniform> params: MrfParams;
@group(0) @binding(1) var<storage, read> d: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read_write> x: array<f32>;

fn mrf_load(ix: u32) -> f32 {
    return x[ix];
}

@compute @workgroup_size(WG_SIZE)
fn main(
    @builtin(workgroup_id) wg_id: vec3<u32>,
    @builtin(num_workgroups) n_wg: vec3<u32>,
    @builtin(local_invocation_index) local_ix: u32,
) {
    let j = (wg_id.y * n_wg.x + wg_id.x) * WG_SIZE + local_ix;
    // Cells of the colour: columns c0, c0 + 2, …; band-local rows k0, k0 + 2, … with
    // (row0 + k0) mod 2 == colour / 2.
    let c0 = params.colour & 1u;
    let k0 = ((params.colour >> 1u) + params.row0) & 1u;
    let nc = (params.width + 1u - c0) / 2u;
    let nr = select(0u, (params.rows + 1u - k0) / 2u, params.rows > k0);
    if j >= nc * nr {
        return;
    }
    let k = k0 + 2u * (j / nc);
    let col = c0 + 2u * (j % nc);
    let i = k * params.width + col;
    let ns = neighbour_sum(params, col, k);
    let xi = x[i + params.width];
    let gs = (b[i] + params.coupling * ns.x) / (d[i] + params.coupling * ns.y);
    x[i + params.width] = (1.0 - params.omega) * xi + params.omega * gs;
}
