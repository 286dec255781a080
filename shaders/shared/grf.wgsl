// The structs and covariance functions of the GRF kernel (grf_update). CPU twins: `GrfParams`,
// `GrfTile` and `grf_kernel` in kernels_ref/src/types.rs, `grf_covariance` in
// kernels_ref/src/grf_update.rs.

// Keep in sync with `GrfParams` in kernels_ref/src/types.rs (32 bytes).
struct GrfParams {
    n_tiles: u32,
    kernel: u32,
    ell: f32,
    sf2: f32,
    mu0: f32,
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

// Keep in sync with `GrfTile` in kernels_ref/src/types.rs (16 bytes).
struct GrfTile {
    point0: u32,
    n_train: u32,
    n_points: u32,
    scratch0: u32,
}

// Codes of `grf_kernel` in kernels_ref/src/types.rs.
const GRF_SE = 0u;
const GRF_OU = 1u;
const GRF_TRIANGLE = 2u;
const GRF_TENSOR_TRIANGLE = 3u;
const GRF_WENDLAND = 4u;

// C(a, b) of the covariance function `p.kernel` (points in evidence-cell units).
fn grf_covariance(p: GrfParams, a: vec2<f32>, b: vec2<f32>) -> f32 {
    let d = a - b;
    let d2 = dot(d, d);
    switch p.kernel {
        case GRF_OU: {
            return p.sf2 * exp(-sqrt(d2) / p.ell);
        }
        case GRF_TRIANGLE: {
            return p.sf2 * max(0.0, 1.0 - sqrt(d2) / p.ell);
        }
        case GRF_TENSOR_TRIANGLE: {
            return p.sf2 * max(0.0, 1.0 - abs(d.x) / p.ell) * max(0.0, 1.0 - abs(d.y) / p.ell);
        }
        case GRF_WENDLAND: {
            let r = sqrt(d2) / p.ell;
            let t = max(0.0, 1.0 - r);
            return p.sf2 * t * t * t * t * (4.0 * r + 1.0);
        }
        default: {
            return p.sf2 * exp(-d2 / (2.0 * p.ell * p.ell));
        }
    }
}
