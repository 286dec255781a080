// Shared by the M-step kernels of hmm-mrf (hmm_mrf_grad, hmm_mrf_objective, hmm_mrf_step;
// docs/methods.md G.2–G.4): the f64 parameters, the prior's space, the stencil of the Gaussian MRF prior, the
// preconditioned ascent direction, and f64 exp / log1p / sigmoid. CPU twins: HmmMrfParams in
// kernels_ref/src/types.rs, the functions of kernels_ref/src/hmm_mrf_grad.rs.
//
// Why hand-written f64 transcendentals: Vulkan's GLSL.std.450 Exp and Log take 16- and 32-bit
// floats only, and Algorithm 7's line search compares Q_MAP values (sums over a million cells)
// that differ in their 10th digit, beyond f32. exp: Cody–Waite reduction by ln 2, a degree-13
// Taylor polynomial (|r| ≤ ln2/2: truncation below 5e-18 relative) and ldexp (64-bit in
// GLSL.std.450); log: the f32 logarithm refined by a Halley step on e^y = w (cubic: 5e-7 → 1e-20).

// Keep in sync with `HmmMrfParams` in kernels_ref/src/types.rs (64 bytes).
struct HmmMrfParams {
    width: u32,
    height: u32,
    n_cells: u32,
    space: u32, // HMM_MRF_LOGIT or HMM_MRF_PROB: where the prior's energy lives (G.1)
    beta: f64,
    lambda: f64,
    mu_u: f64,
    mu_v: f64,
    w_diag: f64,
    alpha: f64,
}

const LN2_HI: f64 = 6.93147180369123816490e-01;
const LN2_LO: f64 = 1.90821492927058770002e-10;
const INV_LN2: f64 = 1.44269504088896338700e+00;

fn exp_f64(x_in: f64) -> f64 {
    if x_in < f64(-745.0) {
        return f64(0.0);
    }
    let x = min(x_in, f64(709.0));
    let k = round(x * INV_LN2);
    let r = (x - k * LN2_HI) - k * LN2_LO;
    var p = f64(1.6059043836821614599e-10); // 1/13!
    p = p * r + f64(2.0876756987868098979e-09); // 1/12!
    p = p * r + f64(2.5052108385441718775e-08);
    p = p * r + f64(2.7557319223985890653e-07);
    p = p * r + f64(2.7557319223985890653e-06);
    p = p * r + f64(2.4801587301587301587e-05);
    p = p * r + f64(1.9841269841269841270e-04);
    p = p * r + f64(1.3888888888888888889e-03);
    p = p * r + f64(8.3333333333333333333e-03);
    p = p * r + f64(4.1666666666666666667e-02);
    p = p * r + f64(1.6666666666666666667e-01);
    p = p * r + f64(0.5);
    p = p * r + f64(1.0);
    p = p * r + f64(1.0);
    return ldexp(p, i32(k));
}

// ln(1 + t) for t ≥ 0 (the objective needs t = e^{−|x|} ∈ (0, 1] only).
fn log1p_f64(t: f64) -> f64 {
    let w = f64(1.0) + t;
    if w == f64(1.0) {
        return t;
    }
    // Vulkan bounds f32 log's absolute error by 2^-21 on [0.5, 2]; one Halley step (error
    // e³/12) takes that below f64 rounding.
    var y = f64(log(f32(w)));
    let e = exp_f64(y);
    y += f64(2.0) * (w - e) / (w + e);
    // Goldberg: ln(w)·t/(w − 1) cancels the rounding of 1 + t.
    return y * t / (w - f64(1.0));
}

// (ln σ(x), ln(1 − σ(x))) without overflow: ln σ(−x) = ln σ(x) − x.
fn log_sigmoids_f64(x: f64) -> vec2<f64> {
    let l = -log1p_f64(exp_f64(-abs(x)));
    if x >= f64(0.0) {
        return vec2<f64>(l, l - x);
    }
    return vec2<f64>(l + x, l);
}

fn sigmoid_f64(x: f64) -> f64 {
    let e = exp_f64(-abs(x));
    let s = f64(1.0) / (f64(1.0) + e);
    return select(e * s, s, x >= f64(0.0));
}

// Values of HmmMrfParams.space (kernels_ref::types::hmm_mrf_space).
const HMM_MRF_LOGIT = 0u;
const HMM_MRF_PROB = 1u;

// The prior's variables f(x) for log-odds parameters x: x itself, or σ(x) in G.1's prob-space
// variant (the iterate stays in log odds; kernels_ref/src/hmm_mrf_grad.rs says why).
fn prior_value(x: vec2<f64>) -> vec2<f64> {
    if params.space == HMM_MRF_PROB {
        return vec2<f64>(sigmoid_f64(x.x), sigmoid_f64(x.y));
    }
    return x;
}

// Per-cell trust region of the ascent direction, in log odds (kernels_ref::hmm_mrf_grad::MAX_STEP
// says why: one line-search α for every cell).
const MAX_STEP: f64 = 4.0;

// The preconditioned ascent direction d = g ⊘ |h| of a gradient record (g_u, g_v, h_u, h_v), each
// component clamped to ±MAX_STEP; 0 where the curvature is 0 (a zeroed record: before the first
// gradient).
fn direction(g: vec4<f64>) -> vec2<f64> {
    let zero = f64(0.0);
    return vec2<f64>(
        select(clamp(g.x / abs(g.z), -MAX_STEP, MAX_STEP), zero, g.z == zero),
        select(clamp(g.y / abs(g.w), -MAX_STEP, MAX_STEP), zero, g.w == zero),
    );
}

// Neighbour `m` of the 8-neighbourhood: (dc, dk) and its pair weight — axial pairs weigh 1,
// diagonal pairs w_diag (0: first order). The first four are the axial ones; offsets 0, 2, 4, 5
// (right, up, up-right, up-left) are the half stencil that counts each pair once.
fn neighbour(m: u32) -> vec3<i32> {
    var offs = array<vec3<i32>, 8>(
        vec3<i32>(1, 0, 0),
        vec3<i32>(-1, 0, 0),
        vec3<i32>(0, 1, 0),
        vec3<i32>(0, -1, 0),
        vec3<i32>(1, 1, 1),
        vec3<i32>(-1, 1, 1),
        vec3<i32>(1, -1, 1),
        vec3<i32>(-1, -1, 1),
    );
    return offs[m];
}

// Linear index of neighbour `m` of cell (c, k), or −1 outside the grid.
fn neighbour_index(c: i32, k: i32, m: u32) -> i32 {
    let o = neighbour(m);
    let c2 = c + o.x;
    let k2 = k + o.y;
    if c2 < 0 || k2 < 0 || c2 >= i32(params.width) || k2 >= i32(params.height) {
        return -1;
    }
    return k2 * i32(params.width) + c2;
}

fn pair_weight(m: u32) -> f64 {
    return select(f64(1.0), params.w_diag, neighbour(m).z == 1);
}
