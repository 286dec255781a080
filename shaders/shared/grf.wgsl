// The structs of the GRF kernel (grf_update). CPU twins: `GrfParams` and `GrfTile` in
// kernels_ref/src/types.rs. The covariance functions run on the host (kernels_ref::grf_update::
// grf_prior, shared by both backends), so the kernel itself is pure f64 arithmetic.

// Keep in sync with `GrfParams` in kernels_ref/src/types.rs (32 bytes).
struct GrfParams {
    n_tiles: u32,
    kernel: u32,
    ell: f32,
    sf2: f32,
    mu0: f32,
    k0: u32,
    k1: u32,
    pad: u32,
}

// Keep in sync with `GrfTile` in kernels_ref/src/types.rs (16 bytes).
struct GrfTile {
    point0: u32,
    n_train: u32,
    n_points: u32,
    scratch0: u32,
}
