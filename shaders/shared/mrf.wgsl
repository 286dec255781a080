// The structs shared by the MRF kernels (mrf_sweep, mrf_residual, mrf_apply, mrf_cg_*): the tile
// parameters and the conjugate-gradient state. CPU twins: `MrfParams` in kernels_ref/src/types.rs,
// `CgState` in kernels_ref/src/mrf_cg_scalars.rs. The stencil itself is in shared/mrf_stencil.wgsl.

// Keep in sync with `MrfParams` in kernels_ref/src/types.rs (32 bytes).
// Tile layout: d, b, r, q hold rows × width values; x and p hold (rows + 2) × width values, one halo
// row above and below, band-local row k at (k + 1)·width.
struct MrfParams {
    width: u32,
    height: u32,
    row0: u32,
    rows: u32,
    colour: u32,
    omega: f32,
    coupling: f32,
    w_diag: f32,
}

// Keep in sync with `CgState` in kernels_ref/src/mrf_cg_scalars.rs (32 bytes). Lives in a storage
// buffer: written only by mrf_cg_scalars (one invocation), read by mrf_cg_step / mrf_cg_direction.
struct CgState {
    rz: f32,
    alpha: f32,
    beta: f32,
    rr: f32,
    pq: f32,
    iter: u32,
    done: u32,
    pad: u32,
}
