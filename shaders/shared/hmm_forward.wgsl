// The E-step of one cell's 2-state HMM (docs/methods.md F.4), f32, shared by hmm_em (EM per cell)
// and hmm_stats (the E-step of hmm-mrf's MAP-EM). Not the textbook forward–backward: runs of "not
// observed" steps are crossed in closed form (A^g = Π + λ^g (I − Π) for a 2-state chain, and the
// expected transition counts inside a gap given its end states), and the backward pass is replaced
// by forward smoothing of the sufficient statistics (per state j: T(j) = E[counts | s_t = j,
// o_0..t]), so the arithmetic follows the number of observations and no per-step storage is needed;
// the codes of every step are still read (one byte per step, time-major: the 4 cells of a word are
// neighbouring invocations, so reads coalesce). A code is the step's log-likelihood ratio ℓ of the
// cell's counts (the count emission, src/methods/dynamic/emission.rs), 0 = no evidence. The maths and its derivation:
// kernels_ref/src/hmm_em.rs (`stats_gaps`, the CPU reference, f64, tested against Rabiner's
// step-by-step forward–backward and brute force).
// The importing kernel declares `params: HmmParams` and `codes: array<u32>` (params.n_steps ×
// params.words_per_step words).
// f32 pitfalls handled: λ = 1 − (a + b) loses a + b ≈ 1e-6 (static cells), so λ^g and
// Σ_{u<g} λ^u go through log1p/expm1 (Goldberg's and Kahan's accurate forms).
// Loop: n_steps iterations per invocation (the host refuses more than llvmpipe's 65 535).

#import hmm

// What the E-step of one cell returns: expected transition counts n = (n00, n01, n10, n11),
// ln p(O | θ), γ₀(1) = P(s₀ = 1 | O) and the number of observed steps.
struct HmmForward {
    n: vec4<f32>,
    loglik: f32,
    gamma1: f32,
    n_obs: u32,
}

fn code_at(i: u32, t: u32) -> u32 {
    let w = codes[t * params.words_per_step + i / 4u];
    return (w >> (8u * (i % 4u))) & 0xffu;
}

// The step's log-likelihood ratio ℓ (sign-extended byte / HMM_SCALE).
fn code_llr(o: u32) -> f32 {
    return f32(bitcast<i32>(o << 24u) >> 24u) / HMM_SCALE;
}

// Emissions of both states normalised over the two: (σ(−ℓ) free, σ(ℓ) occupied), from one exp
// (the reference's `emissions_of`): z = e^{−|ℓ|}, σ(|ℓ|) = 1/(1 + z), σ(−|ℓ|) = z/(1 + z).
fn emissions(l: f32) -> vec2<f32> {
    let z = exp(-abs(l));
    let big = 1.0 / (1.0 + z);
    let small = z * big;
    return select(vec2<f32>(big, small), vec2<f32>(small, big), l >= 0.0);
}

// log(1 + x), accurate for small x (Goldberg): log(u)·x/(u − 1) with u = 1 + x rounded.
fn log1p_f(x: f32) -> f32 {
    let u = 1.0 + x;
    if u == 1.0 {
        return x;
    }
    return log(u) * x / (u - 1.0);
}

// exp(y) − 1, accurate for small y (Kahan): (u − 1)·y/log(u) with u = exp(y).
fn expm1_f(y: f32) -> f32 {
    let u = exp(y);
    if u == 1.0 {
        return y;
    }
    let um1 = u - 1.0;
    if um1 == -1.0 {
        return -1.0;
    }
    return um1 * y / log(u);
}

// (λ^g, Σ_{u<g} λ^u) for λ = 1 − s.
fn lambda_powers(s: f32, g: u32) -> vec2<f32> {
    if g == 0u {
        return vec2<f32>(1.0, 0.0);
    }
    if g == 1u {
        return vec2<f32>(1.0 - s, 1.0);
    }
    if s <= 1.0 {
        let l = log1p_f(-s) * f32(g);
        return vec2<f32>(exp(l), -expm1_f(l) / s);
    }
    let lam = 1.0 - s;
    var lg = exp(f32(g) * log(abs(lam)));
    if (g & 1u) == 1u {
        lg = -lg;
    }
    return vec2<f32>(lg, (1.0 - lg) / s);
}

fn delta(p: u32, q: u32) -> f32 {
    return select(0.0, 1.0, p == q);
}

// The E-step of cell `i` at p01 = a, p10 = b, P(s₀ = 1) = rho1.
fn hmm_forward(i: u32, a: f32, b: f32, rho1: f32) -> HmmForward {
    let s = a + b;
    let pi = vec2<f32>(b / s, a / s);
    var at: array<vec2<f32>, 2>;
    at[0] = vec2<f32>(1.0 - a, a);
    at[1] = vec2<f32>(b, 1.0 - b);
    // t_[j][q]: q = n00, n01, n10, n11, [s0 = 0], [s0 = 1], conditional on the current state j.
    var t_: array<array<f32, 6>, 2>;
    for (var q = 0u; q < 6u; q++) {
        t_[0][q] = 0.0;
        t_[1][q] = 0.0;
    }
    t_[0][4] = 1.0;
    t_[1][5] = 1.0;
    var alpha = vec2<f32>(1.0 - rho1, rho1);
    var loglik = 0.0;
    var n_obs = 0u;
    var last = 0u;
    for (var step = 0u; step < params.n_steps; step++) {
        let o = code_at(i, step);
        if o == HMM_NONE {
            continue;
        }
        if step > 0u {
            let g = step - last;
            let pw = lambda_powers(s, g);
            let pw1 = lambda_powers(s, g - 1u);
            let gf = f32(g);
            var p: array<vec2<f32>, 2>;
            for (var x = 0u; x < 2u; x++) {
                for (var y = 0u; y < 2u; y++) {
                    p[x][y] = pi[y] + pw.x * (delta(x, y) - pi[y]);
                }
            }
            let pred = vec2<f32>(
                alpha[0] * p[0][0] + alpha[1] * p[1][0],
                alpha[0] * p[0][1] + alpha[1] * p[1][1],
            );
            var nt: array<array<f32, 6>, 2>;
            for (var j = 0u; j < 2u; j++) {
                for (var q = 0u; q < 6u; q++) {
                    nt[j][q] = 0.0;
                }
                for (var x = 0u; x < 2u; x++) {
                    let w = alpha[x] * p[x][j] / pred[j];
                    for (var q = 0u; q < 6u; q++) {
                        nt[j][q] += w * t_[x][q];
                    }
                    // Expected transitions inside the gap, x → j (see gap_counts in the reference).
                    let ax = alpha[x] / pred[j];
                    for (var ii = 0u; ii < 2u; ii++) {
                        for (var k = 0u; k < 2u; k++) {
                            let dxi = delta(x, ii) - pi[ii];
                            let dky = delta(k, j) - pi[j];
                            let total = gf * pi[ii] * pi[j] + (pi[ii] * dky + dxi * pi[j]) * pw.y
                                + dxi * dky * gf * pw1.x;
                            nt[j][ii * 2u + k] += ax * at[ii][k] * total;
                        }
                    }
                }
            }
            t_ = nt;
            alpha = pred;
        }
        alpha *= emissions(code_llr(o));
        let c = alpha[0] + alpha[1];
        alpha /= c;
        loglik += log(c);
        n_obs += 1u;
        last = step;
    }
    var out: HmmForward;
    out.n_obs = n_obs;
    out.loglik = loglik;
    if n_obs == 0u {
        return out;
    }
    // The tail after the last observation: free-running transitions from each end state.
    let tail = params.n_steps - 1u - last;
    var n = array<f32, 4>(0.0, 0.0, 0.0, 0.0);
    var gamma1 = 0.0;
    let pwt = lambda_powers(s, tail);
    for (var j = 0u; j < 2u; j++) {
        for (var ii = 0u; ii < 2u; ii++) {
            for (var k = 0u; k < 2u; k++) {
                var h = 0.0;
                if tail > 0u {
                    h = at[ii][k] * (f32(tail) * pi[ii] + (delta(j, ii) - pi[ii]) * pwt.y);
                }
                n[ii * 2u + k] += alpha[j] * (t_[j][ii * 2u + k] + h);
            }
        }
        gamma1 += alpha[j] * t_[j][5];
    }
    out.n = vec4<f32>(n[0], n[1], n[2], n[3]);
    out.gamma1 = gamma1;
    return out;
}
