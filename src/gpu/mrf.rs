//! The MRF solvers on the GPU: SOR (4-colour) and Jacobi-preconditioned conjugate gradients for
//! `H x = b`, `H = diag(d) + c·L_w` (docs/methods.md §C–§D), in f32 over row bands with one-row halos —
//! the GPU twin of [`crate::solver::cpu::solve`] (f64, one band).
//!
//! * **Tiles.** The grid is cut into row bands, each with its own buffers, so every buffer fits one
//!   storage binding (`x`, `p` hold `(rows + 2)·width` values: [`MrfParams`]'s halo layout). Halo rows
//!   are exchanged between neighbouring bands with `copy_buffer_to_buffer`: after every colour of an
//!   SOR sweep (only the boundary row of the colour's parity changed, so one row per band pair), and
//!   before every `mrf_apply` / `mrf_residual` of CG. Each cell reads exactly what it would read in one
//!   band, so the result does not depend on the band size (only partial sums round differently).
//! * **Reductions.** `mrf_residual`, `mrf_apply` and `mrf_cg_step` write one partial `vec2` per
//!   workgroup straight into one shared buffer (band `j` at an aligned offset; the gaps stay zero), and
//!   `reduce_sum` folds it level after level (÷256) into one value on the GPU. The host reads back only
//!   that value (8 bytes; CG: plus its 32-byte state and the per-iteration `r·r` ring), and only at
//!   convergence checks.
//! * **SOR.** `check_every` sweeps × 4 colours × bands (+ halo copies) and the residual test go into
//!   one command encoder and one submission; then two sums are read back.
//! * **CG.** α, β, `r·z` and the stop flag live in a GPU [`CgState`] written by `mrf_cg_scalars`
//!   (one invocation) and read by `mrf_cg_step` / `mrf_cg_direction`: an iteration is one compute pass
//!   (after the `p` halo copies) and reads nothing back. Every `check_every` iterations the batch ends
//!   with the *true* residual `b − Hx` and one readback. The Jacobi preconditioner `1/diag(H)` is
//!   computed on the host in f64 ([`crate::solver::cpu::diagonal`]) and uploaded once.
//! * **f32 limits.** The achievable relative residual is ~1e-7..1e-5 (growing with size and
//!   conditioning). A tolerance below that never loops forever: SOR stops when the residual has not
//!   reached a new minimum for [`STAGNATION_CHECKS`] checks (at least ~200 sweeps); CG replaces its
//!   recursive residual by the true one (a restart) when the two drift apart by 10× and stops when
//!   a restart did not halve the true residual (or on the same no-new-minimum rule). Either way the
//!   report says `converged: false` with the residual reached.

use std::time::Instant;

use kernels_ref::mrf_cg_scalars::{
    BREAKDOWN, CONVERGED, CgParams, CgState, STAGE_ALPHA, STAGE_BETA, STAGE_START,
};
use kernels_ref::reduce_sum::ReduceParams;
use kernels_ref::types::MrfParams;

use super::{Gpu, KernelId, readback};

mod buffers;
mod mg;
pub mod once;

use crate::error::{Error, Result};
use crate::solver::system::{GridSystem, SolveOptions, SolveReport, SolverKind};
use buffers::{
    begin, bind, colour_cells, dispatch, f32s, range, storage_init, storage_zeroed, uniform,
};

/// Usage of every storage buffer here: bound to kernels, filled by uploads and halo copies, read back.
const STORAGE: wgpu::BufferUsages = wgpu::BufferUsages::STORAGE
    .union(wgpu::BufferUsages::COPY_SRC)
    .union(wgpu::BufferUsages::COPY_DST);

/// Checks without a new minimum of the true residual after which a solve counts as stagnated (f32
/// floor reached); at least `200 / check_every` checks, so never fewer than ~200 sweeps or iterations.
pub const STAGNATION_CHECKS: usize = 8;

/// A CG solve stops relying on its recursive residual once that is this far below the true one.
const DRIFT: f64 = 0.1;

/// Solve `H x = b` on the GPU in f32 from `x0` (zeros if `None`), with the semantics and report of
/// [`crate::solver::cpu::solve`]: SOR with `opts.omega` or Jacobi-preconditioned CG, stop when the
/// relative residual `‖b − Hx‖/‖b‖` is below `opts.tol` (tested every `opts.check_every` sweeps or
/// iterations), at `opts.max_iters`, or — when `opts.tol` is below what f32 reaches — when the
/// residual stagnates (then `converged: false`). `max_tile_cells` caps the cells of a row band (tests
/// of tiling; the device's binding size caps it anyway). Returns `x` converted to f64.
///
/// Report fields as on the CPU; `stencil_passes` counts sweeps (SOR), or CG iterations plus every
/// true-residual evaluation (start, restarts, checks). CG's `history` holds the initial true residual
/// and the recursive residual of every iteration, as on the CPU.
pub fn solve_gpu(
    gpu: &'static Gpu,
    sys: &GridSystem,
    x0: Option<&[f64]>,
    opts: &SolveOptions,
    max_tile_cells: Option<u64>,
) -> Result<(Vec<f64>, SolveReport)> {
    let t = Instant::now();
    let solver = Solver::new(gpu, sys, x0, opts, max_tile_cells)?;
    let mut report = match opts.kind {
        SolverKind::Sor => solver.sor(opts)?,
        SolverKind::Cg | SolverKind::Mg => solver.cg(sys, opts)?,
    };
    let x = solver.download()?;
    report.seconds = t.elapsed().as_secs_f64();
    Ok((x, report))
}

/// Cut `height` rows of `width` cells into bands of at most `max_tile_cells` cells whose halo-layout
/// buffers (`(rows + 2)·width` words) fit `cap_words`. Returns `(row0, rows)` per band.
fn plan_bands(
    width: u32,
    height: u32,
    cap_words: u64,
    max_tile_cells: Option<u64>,
    even: bool,
) -> Result<Vec<(u32, u32)>> {
    let w = width as u64;
    let fit = cap_words / w;
    if fit < 3 {
        return Err(Error::Param(format!(
            "grid width {width} is too wide for one GPU storage binding of {cap_words} words \
             (a band needs 3 rows of halo layout)"
        )));
    }
    let tile = max_tile_cells.map_or(cap_words, |m| m.min(cap_words));
    let mut rows_per = (tile / w).clamp(1, (fit - 2).min(height as u64)) as u32;
    if even && rows_per < height {
        // Multigrid: bands start at even rows, so no 2×2 aggregate straddles two bands.
        if fit < 4 {
            return Err(Error::Param(format!(
                "grid width {width} is too wide for the GPU multigrid (a band of 2 rows in halo \
                 layout exceeds one storage binding of {cap_words} words); use --solver cg"
            )));
        }
        rows_per = (rows_per & !1).max(2);
    }
    let mut out = Vec::new();
    let mut row0 = 0;
    while row0 < height {
        let rows = rows_per.min(height - row0);
        out.push((row0, rows));
        row0 += rows;
    }
    Ok(out)
}

/// The CG-only part of a band.
struct CgBand {
    /// Search direction, halo layout.
    p: wgpu::Buffer,
    apply_bg: wgpu::BindGroup,
    step_bg: wgpu::BindGroup,
    dir_bg: wgpu::BindGroup,
}

/// One row band: its own buffers (`x` with halos) and bind groups, built once per solve.
struct Band {
    row0: u32,
    rows: u32,
    /// Workgroups of a one-invocation-per-cell dispatch (one partial sum each).
    groups: (u32, u32),
    /// Workgroups of `mrf_sweep` per colour (one invocation per cell of the colour).
    sweep_groups: [(u32, u32); 4],
    x: wgpu::Buffer,
    sweep_bg: Vec<wgpu::BindGroup>,
    residual_bg: wgpu::BindGroup,
    cg: Option<CgBand>,
    /// Precisions and CG's residual (rows × width), kept for the multigrid's bind groups.
    d: wgpu::Buffer,
    r: wgpu::Buffer,
    /// The V-cycle's part (`--solver mg`).
    mg: Option<mg::MgBand>,
}

/// The reduction chain: level 0 holds every band's partials, each level ÷256, the last one value.
struct Reduction {
    levels: Vec<(wgpu::BindGroup, (u32, u32))>,
    /// One `vec2<f32>`: the reduced sums.
    out: wgpu::Buffer,
}

impl Reduction {
    fn new(gpu: &Gpu, level0: &wgpu::Buffer, n0: u32) -> Reduction {
        let device = &gpu.device;
        let kernel = gpu.kernel(KernelId::ReduceSum);
        let mut levels = Vec::new();
        let mut input = level0.clone();
        let mut n = n0;
        loop {
            let groups = kernel.workgroups_for(n);
            let outs = groups.0 * groups.1;
            let out = storage_zeroed(device, "fieldmap.reduce_sum.out", outs as u64 * 8);
            let params = uniform(
                device,
                "fieldmap.reduce_sum.params",
                &ReduceParams {
                    n,
                    ..Default::default()
                },
            );
            levels.push((kernel.bind(device, &[&params, &input, &out]), groups));
            input = out;
            if outs == 1 {
                break;
            }
            n = outs;
        }
        Reduction { levels, out: input }
    }

    fn encode(&self, gpu: &Gpu, pass: &mut wgpu::ComputePass<'_>) {
        for (bg, groups) in &self.levels {
            dispatch(pass, gpu, KernelId::ReduceSum, bg, *groups);
        }
    }
}

/// The CG state on the GPU and the buffer its checks are read back through.
struct CgGlobal {
    state: wgpu::Buffer,
    history: wgpu::Buffer,
    hist_len: u32,
    /// Bind groups of `mrf_cg_scalars` for STAGE_START, STAGE_ALPHA, STAGE_BETA.
    scalars_bg: Vec<wgpu::BindGroup>,
    /// `state (32 B) | start residual sums (8 B) | check residual sums (8 B) | pad | history`.
    report: wgpu::Buffer,
}

const REPORT_START: u64 = 32;
const REPORT_CHECK: u64 = 40;
const REPORT_HISTORY: u64 = 64;

/// Everything one solve keeps on the GPU.
struct Solver {
    gpu: &'static Gpu,
    width: u32,
    bands: Vec<Band>,
    reduction: Reduction,
    cg: Option<CgGlobal>,
    /// The multigrid hierarchy (`--solver mg`).
    mg: Option<mg::Hierarchy>,
}

impl Solver {
    fn new(
        gpu: &'static Gpu,
        sys: &GridSystem,
        x0: Option<&[f64]>,
        opts: &SolveOptions,
        max_tile_cells: Option<u64>,
    ) -> Result<Solver> {
        let n = sys.len();
        if sys.width == 0 || sys.height == 0 || sys.d.len() != n || sys.b.len() != n {
            return Err(Error::Param(format!(
                "grid system {}×{} with {} precisions and {} right-hand sides",
                sys.width,
                sys.height,
                sys.d.len(),
                sys.b.len()
            )));
        }
        if let Some(x0) = x0
            && x0.len() < n
        {
            return Err(Error::Param(format!(
                "initial guess has {} values for {n} cells",
                x0.len()
            )));
        }
        let device = &gpu.device;
        let w = sys.width as usize;
        let plan = plan_bands(
            sys.width,
            sys.height,
            gpu.max_binding_words(),
            max_tile_cells,
            opts.kind == SolverKind::Mg,
        )?;
        let cell_kernel = gpu.kernel(KernelId::MrfResidual);
        for id in [
            KernelId::MrfApply,
            KernelId::MrfCgStep,
            KernelId::MrfCgDirection,
            KernelId::ReduceSum,
        ] {
            debug_assert_eq!(
                gpu.kernel(id).info.workgroup_size,
                cell_kernel.info.workgroup_size,
                "per-cell kernels share one workgroup size (one partial per workgroup)"
            );
        }
        // Each band's partial sums live in one shared level-0 buffer at an aligned offset; the
        // alignment gaps are never written and stay zero.
        let align = (gpu.limits.min_storage_buffer_offset_alignment as u64).max(8);
        let mut offsets = Vec::with_capacity(plan.len());
        let mut end = 0u64;
        for &(_, rows) in &plan {
            let g = cell_kernel.workgroups_for(rows * sys.width);
            let off = end.next_multiple_of(align);
            offsets.push(off);
            end = off + (g.0 * g.1) as u64 * 8;
        }
        let level0 = storage_zeroed(device, "fieldmap.mrf.partials", end);

        let is_cg = matches!(opts.kind, SolverKind::Cg | SolverKind::Mg);
        let hist_len = opts.check_every.clamp(1, 1 << 20) as u32;
        let cg_state = is_cg.then(|| {
            (
                storage_zeroed(device, "fieldmap.mrf.cg_state", size_of::<CgState>() as u64),
                storage_zeroed(device, "fieldmap.mrf.cg_history", hist_len as u64 * 4),
            )
        });
        // The Jacobi preconditioner; multigrid uses its own (`mg`), so it skips this.
        let inv_diag: Vec<f32> = if opts.kind == SolverKind::Cg {
            crate::solver::cpu::diagonal(sys)
                .into_iter()
                .map(|h| (1.0 / h) as f32)
                .collect()
        } else {
            Vec::new()
        };
        // Full-grid halo layout of x0 in f32: band j's x is its rows row0 .. row0 + rows + 2, so the
        // halos start consistent with the neighbouring bands (and zero outside the grid).
        let mut xfull = vec![0f32; n + 2 * w];
        if let Some(x0) = x0 {
            for (dst, &src) in xfull[w..w + n].iter_mut().zip(x0) {
                *dst = src as f32;
            }
        }
        let d32: Vec<f32> = sys.d.iter().map(|&v| v as f32).collect();
        let b32: Vec<f32> = sys.b.iter().map(|&v| v as f32).collect();

        let mut bands = Vec::with_capacity(plan.len());
        for (&(row0, rows), &offset) in plan.iter().zip(&offsets) {
            let (a, z) = (row0 as usize * w, (row0 + rows) as usize * w);
            let cells = rows * sys.width;
            let groups = cell_kernel.workgroups_for(cells);
            let part = || range(&level0, offset, (groups.0 * groups.1) as u64 * 8);
            let params: Vec<MrfParams> = (0..4)
                .map(|colour| MrfParams {
                    row0,
                    rows,
                    ..sys.params(colour, opts.omega)
                })
                .collect();
            let mut sweep_groups = [(1, 1); 4];
            for (g, p) in sweep_groups.iter_mut().zip(&params) {
                *g = gpu
                    .kernel(KernelId::MrfSweep)
                    .workgroups_for(colour_cells(p));
            }
            let ubufs: Vec<wgpu::Buffer> = params
                .iter()
                .map(|p| uniform(device, "fieldmap.mrf.params", p))
                .collect();
            let d = storage_init(device, "fieldmap.mrf.d", &d32[a..z]);
            let b = storage_init(device, "fieldmap.mrf.b", &b32[a..z]);
            let x = storage_init(device, "fieldmap.mrf.x", &xfull[a..z + 2 * w]);
            let r = storage_zeroed(device, "fieldmap.mrf.r", cells as u64 * 4);
            let sweep_bg = if is_cg {
                Vec::new()
            } else {
                let k = gpu.kernel(KernelId::MrfSweep);
                ubufs
                    .iter()
                    .map(|u| k.bind(device, &[u, &d, &b, &x]))
                    .collect()
            };
            let residual_bg = bind(
                gpu,
                KernelId::MrfResidual,
                &[
                    ubufs[0].as_entire_binding(),
                    d.as_entire_binding(),
                    b.as_entire_binding(),
                    x.as_entire_binding(),
                    r.as_entire_binding(),
                    part(),
                ],
            );
            let cg = cg_state.as_ref().map(|(state, _)| {
                // Multigrid: `mrf_cg_step`'s Jacobi sum goes unused (`mg_dot` replaces it), so any
                // read-only buffer of the band's size fills the binding; `d` is there already.
                let minv = if opts.kind == SolverKind::Mg {
                    d.clone()
                } else {
                    storage_init(device, "fieldmap.mrf.minv", &inv_diag[a..z])
                };
                let p = storage_zeroed(device, "fieldmap.mrf.p", (cells as u64 + 2 * w as u64) * 4);
                let q = storage_zeroed(device, "fieldmap.mrf.q", cells as u64 * 4);
                let apply_bg = bind(
                    gpu,
                    KernelId::MrfApply,
                    &[
                        ubufs[0].as_entire_binding(),
                        d.as_entire_binding(),
                        p.as_entire_binding(),
                        q.as_entire_binding(),
                        part(),
                    ],
                );
                let step_bg = bind(
                    gpu,
                    KernelId::MrfCgStep,
                    &[
                        ubufs[0].as_entire_binding(),
                        state.as_entire_binding(),
                        minv.as_entire_binding(),
                        p.as_entire_binding(),
                        q.as_entire_binding(),
                        x.as_entire_binding(),
                        r.as_entire_binding(),
                        part(),
                    ],
                );
                let dir_bg = gpu
                    .kernel(KernelId::MrfCgDirection)
                    .bind(device, &[&ubufs[0], state, &minv, &r, &p]);
                CgBand {
                    p,
                    apply_bg,
                    step_bg,
                    dir_bg,
                }
            });
            bands.push(Band {
                row0,
                rows,
                groups,
                sweep_groups,
                x,
                sweep_bg,
                residual_bg,
                cg,
                d,
                r,
                mg: None,
            });
        }
        let reduction = Reduction::new(gpu, &level0, (end / 8) as u32);

        let cg = cg_state.map(|(state, history)| {
            let bnorm = sys.b.iter().map(|v| v * v).sum::<f64>().sqrt();
            let scale = if bnorm > 0.0 { bnorm } else { 1.0 };
            let thresh = (opts.tol * scale).powi(2) as f32;
            let k = gpu.kernel(KernelId::MrfCgScalars);
            let scalars_bg = [STAGE_START, STAGE_ALPHA, STAGE_BETA]
                .into_iter()
                .map(|stage| {
                    let u = uniform(
                        device,
                        "fieldmap.mrf_cg_scalars.params",
                        &CgParams {
                            stage,
                            thresh,
                            hist_len,
                            pad: 0,
                        },
                    );
                    k.bind(device, &[&u, &reduction.out, &state, &history])
                })
                .collect();
            let report = storage_zeroed(
                device,
                "fieldmap.mrf.cg_report",
                REPORT_HISTORY + hist_len as u64 * 4,
            );
            CgGlobal {
                state,
                history,
                hist_len,
                scalars_bg,
                report,
            }
        });
        let mut mg = None;
        if opts.kind == SolverKind::Mg {
            let state = &cg.as_ref().expect("CG state").state;
            let (h, parts) = mg::Hierarchy::build(gpu, sys, &bands, &offsets, state, &level0)?;
            for (band, part) in bands.iter_mut().zip(parts) {
                band.mg = Some(part);
            }
            mg = Some(h);
        }
        Ok(Solver {
            gpu,
            width: sys.width,
            bands,
            reduction,
            cg,
            mg,
        })
    }

    fn encoder(&self) -> wgpu::CommandEncoder {
        self.gpu
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("fieldmap.mrf"),
            })
    }

    /// Copy the boundary rows of `field` (halo layout) between neighbouring bands: a band's last row
    /// into the next band's bottom halo, the next band's first row into its top halo. With
    /// `parity = Some(q)` only rows of global parity `q` (the rows a colour step changed).
    fn encode_halo(
        &self,
        enc: &mut wgpu::CommandEncoder,
        field: fn(&Band) -> &wgpu::Buffer,
        parity: Option<u32>,
    ) {
        let row = self.width as u64 * 4;
        for pair in self.bands.windows(2) {
            let (lo, hi) = (&pair[0], &pair[1]);
            let last = lo.row0 + lo.rows - 1;
            if parity.is_none_or(|q| last & 1 == q) {
                enc.copy_buffer_to_buffer(field(lo), lo.rows as u64 * row, field(hi), 0, row);
            }
            if parity.is_none_or(|q| (last + 1) & 1 == q) {
                enc.copy_buffer_to_buffer(
                    field(hi),
                    row,
                    field(lo),
                    (lo.rows as u64 + 1) * row,
                    row,
                );
            }
        }
    }

    /// `sweeps` SOR sweeps: 4 colours × bands, with the halo copies after every colour.
    fn encode_sweeps(&self, enc: &mut wgpu::CommandEncoder, sweeps: usize) {
        for _ in 0..sweeps {
            self.encode_band_sweeps(enc, |b| &b.sweep_bg, |b| &b.x, &[0, 1, 2, 3]);
        }
    }

    /// One sweep over the colours in `order` on every band (`bgs`: a band's `mrf_sweep` bind group
    /// per colour, updating `field`), with the halo copies of `field` after every colour.
    fn encode_band_sweeps(
        &self,
        enc: &mut wgpu::CommandEncoder,
        bgs: fn(&Band) -> &Vec<wgpu::BindGroup>,
        field: fn(&Band) -> &wgpu::Buffer,
        order: &[usize],
    ) {
        let gpu = self.gpu;
        if let [band] = self.bands.as_slice() {
            // One band has no halos to exchange: one pass (wgpu orders the dispatches).
            let mut pass = begin(enc, "fieldmap.mrf_sweep");
            for &c in order {
                dispatch(
                    &mut pass,
                    gpu,
                    KernelId::MrfSweep,
                    &bgs(band)[c],
                    band.sweep_groups[c],
                );
            }
            return;
        }
        for &c in order {
            {
                let mut pass = begin(enc, "fieldmap.mrf_sweep");
                for band in &self.bands {
                    dispatch(
                        &mut pass,
                        gpu,
                        KernelId::MrfSweep,
                        &bgs(band)[c],
                        band.sweep_groups[c],
                    );
                }
            }
            self.encode_halo(enc, field, Some(c as u32 >> 1));
        }
    }

    /// `r = b − Hx` on every band and the reduction of `(Σ r², Σ b²)` into `reduction.out`
    /// (the halos of `x` must be current).
    fn encode_residual(&self, pass: &mut wgpu::ComputePass<'_>) {
        for band in &self.bands {
            dispatch(
                pass,
                self.gpu,
                KernelId::MrfResidual,
                &band.residual_bg,
                band.groups,
            );
        }
        self.reduction.encode(self.gpu, pass);
    }

    fn submit(&self, enc: wgpu::CommandEncoder) {
        self.gpu.queue.submit([enc.finish()]);
    }

    /// The two reduced sums (8 bytes read back).
    fn read_sums(&self) -> Result<[f64; 2]> {
        let bytes =
            readback::read_bytes(&self.gpu.device, &self.gpu.queue, &self.reduction.out, 8)?;
        let v = f32s(&bytes);
        Ok([v[0] as f64, v[1] as f64])
    }

    fn sor(&self, opts: &SolveOptions) -> Result<SolveReport> {
        let rel_of = |s: [f64; 2]| {
            if s[1] > 0.0 {
                (s[0] / s[1]).sqrt()
            } else {
                s[0].sqrt()
            }
        };
        let mut enc = self.encoder();
        self.encode_residual(&mut begin(&mut enc, "fieldmap.mrf_residual"));
        self.submit(enc);
        let mut rel = rel_of(self.read_sums()?);
        let mut history = vec![(0, rel)];
        let every = opts.check_every.max(1);
        let patience = STAGNATION_CHECKS.max(200usize.div_ceil(every));
        let (mut best, mut since_best) = (rel, 0);
        let mut it = 0;
        while rel >= opts.tol && it < opts.max_iters {
            let k = every.min(opts.max_iters - it);
            // One submission: k sweeps (4 colours, halo copies) and the residual test.
            let mut enc = self.encoder();
            self.encode_sweeps(&mut enc, k);
            self.encode_residual(&mut begin(&mut enc, "fieldmap.mrf_residual"));
            self.submit(enc);
            rel = rel_of(self.read_sums()?);
            it += k;
            history.push((it, rel));
            if rel < best {
                (best, since_best) = (rel, 0);
            } else {
                since_best += 1;
                if since_best >= patience {
                    break; // f32 floor: more sweeps only shuffle rounding errors.
                }
            }
        }
        Ok(SolveReport {
            kind: SolverKind::Sor,
            iterations: it,
            stencil_passes: it,
            rel_residual: rel,
            converged: rel < opts.tol,
            seconds: 0.0,
            history,
        })
    }

    /// One CG iteration, no readback: `p` halos; `q = Hp`, `p·q`; α; `x`, `r` update, `r·r`, `r·z`;
    /// β; `p = z + βp`.
    fn encode_cg_iteration(&self, enc: &mut wgpu::CommandEncoder, cg: &CgGlobal) {
        let gpu = self.gpu;
        fn p_of(b: &Band) -> &wgpu::Buffer {
            &b.cg.as_ref().expect("CG band").p
        }
        self.encode_halo(enc, p_of, None);
        {
            let mut pass = begin(enc, "fieldmap.mrf_cg");
            for band in &self.bands {
                let c = band.cg.as_ref().expect("CG band");
                dispatch(&mut pass, gpu, KernelId::MrfApply, &c.apply_bg, band.groups);
            }
            self.encode_scalars(&mut pass, cg, STAGE_ALPHA);
        }
        self.encode_cg_update(enc, cg, STAGE_BETA);
    }

    /// The reduction of the partial sums just written, then `mrf_cg_scalars` at `stage`.
    fn encode_scalars(&self, pass: &mut wgpu::ComputePass<'_>, cg: &CgGlobal, stage: u32) {
        self.reduction.encode(self.gpu, pass);
        dispatch(
            pass,
            self.gpu,
            KernelId::MrfCgScalars,
            &cg.scalars_bg[stage as usize],
            (1, 1),
        );
    }

    /// `mrf_cg_step` on every band, the reduction of `(r·r, r·z)`, `mrf_cg_scalars` at `stage`,
    /// the new direction on every band. Jacobi (`z = m·r`): `mrf_cg_step` sums `r·z` and
    /// `mrf_cg_direction` forms `p`, one pass. Multigrid: `mrf_cg_step` updates `x` and `r` (its
    /// Jacobi sums go unused), a V-cycle gives `z`, then `mg_dot` and `mg_direction`.
    fn encode_cg_update(&self, enc: &mut wgpu::CommandEncoder, cg: &CgGlobal, stage: u32) {
        let gpu = self.gpu;
        let mut pass = begin(enc, "fieldmap.mrf_cg");
        for band in &self.bands {
            let c = band.cg.as_ref().expect("CG band");
            dispatch(&mut pass, gpu, KernelId::MrfCgStep, &c.step_bg, band.groups);
        }
        if self.mg.is_some() {
            drop(pass);
            self.encode_vcycle(enc);
            pass = begin(enc, "fieldmap.mrf_cg");
            for band in &self.bands {
                let m = band.mg.as_ref().expect("MG band");
                dispatch(&mut pass, gpu, KernelId::MgDot, &m.dot_bg, band.groups);
            }
        }
        self.encode_scalars(&mut pass, cg, stage);
        for band in &self.bands {
            match &band.mg {
                Some(m) => dispatch(
                    &mut pass,
                    gpu,
                    KernelId::MgDirection,
                    &m.direction_bg,
                    band.groups,
                ),
                None => {
                    let c = band.cg.as_ref().expect("CG band");
                    dispatch(
                        &mut pass,
                        gpu,
                        KernelId::MrfCgDirection,
                        &c.dir_bg,
                        band.groups,
                    );
                }
            }
        }
    }

    fn cg(&self, sys: &GridSystem, opts: &SolveOptions) -> Result<SolveReport> {
        let cg = self.cg.as_ref().expect("solver built for CG");
        let (device, queue) = (&self.gpu.device, &self.gpu.queue);
        let bnorm = sys.b.iter().map(|v| v * v).sum::<f64>().sqrt();
        let scale = if bnorm > 0.0 { bnorm } else { 1.0 };
        let rel_of = |rr: f32| (rr.max(0.0) as f64).sqrt() / scale;
        let every = cg.hist_len as usize;
        let patience = STAGNATION_CHECKS.max(200usize.div_ceil(every));
        let mut history = Vec::new();
        // Fine-grid stencil passes of one preconditioner application (Jacobi: none).
        let vcycle = self.mg.as_ref().map_or(0.0, |h| h.passes);
        let (mut it, mut passes) = (0usize, 0.0f64);
        let mut restart = true;
        let (mut restart_rel, mut best, mut since_best) = (f64::INFINITY, f64::INFINITY, 0);
        let rel = loop {
            let mut enc = self.encoder();
            if restart {
                // (Re)start from the true residual: r = b − Hx, p = z, rz = r·z (residual
                // replacement when the recursive r has drifted from b − Hx in f32).
                let fresh = CgState {
                    iter: it as u32,
                    ..Default::default()
                };
                queue.write_buffer(&cg.state, 0, bytemuck::bytes_of(&fresh));
                self.encode_halo(&mut enc, |b| &b.x, None);
                self.encode_residual(&mut begin(&mut enc, "fieldmap.mrf_residual"));
                enc.copy_buffer_to_buffer(&self.reduction.out, 0, &cg.report, REPORT_START, 8);
                // α = 0: mrf_cg_step only sums (r·r, r·z); START sets rz; β = 0 gives p = z.
                self.encode_cg_update(&mut enc, cg, STAGE_START);
                passes += 1.0 + vcycle;
            }
            let k = every.min(opts.max_iters.saturating_sub(it));
            for _ in 0..k {
                self.encode_cg_iteration(&mut enc, cg);
            }
            passes += k as f64 * (1.0 + vcycle) + 1.0;
            // The check: the true residual (x halos first), state and the r·r ring, one readback.
            self.encode_halo(&mut enc, |b| &b.x, None);
            self.encode_residual(&mut begin(&mut enc, "fieldmap.mrf_residual"));
            enc.copy_buffer_to_buffer(&self.reduction.out, 0, &cg.report, REPORT_CHECK, 8);
            enc.copy_buffer_to_buffer(&cg.state, 0, &cg.report, 0, size_of::<CgState>() as u64);
            enc.copy_buffer_to_buffer(
                &cg.history,
                0,
                &cg.report,
                REPORT_HISTORY,
                cg.hist_len as u64 * 4,
            );
            self.submit(enc);
            let bytes = readback::read_bytes(
                device,
                queue,
                &cg.report,
                REPORT_HISTORY + cg.hist_len as u64 * 4,
            )?;
            let st: CgState = bytemuck::pod_read_unaligned(&bytes[..size_of::<CgState>()]);
            let words = f32s(&bytes);
            let start_rel = rel_of(words[REPORT_START as usize / 4]);
            let true_rel = rel_of(words[REPORT_CHECK as usize / 4]);
            let ring = &words[REPORT_HISTORY as usize / 4..];
            if restart {
                if history.is_empty() {
                    history.push((0, start_rel));
                    best = start_rel;
                }
                restart_rel = start_rel;
            }
            for i in it + 1..=st.iter as usize {
                history.push((i, rel_of(ring[(i - 1) % every])));
            }
            it = st.iter as usize;
            restart = false;
            if true_rel < opts.tol
                || !true_rel.is_finite()
                || st.done == BREAKDOWN
                || it >= opts.max_iters
            {
                break true_rel;
            }
            if true_rel < best {
                (best, since_best) = (true_rel, 0);
            } else {
                since_best += 1;
                if since_best >= patience {
                    break true_rel;
                }
            }
            if st.done == CONVERGED || rel_of(st.rr) < DRIFT * true_rel {
                // The recursive residual says "done" or has drifted below the true one: restart
                // from the true residual if the last restart paid off, else f32 has stagnated.
                if true_rel < 0.5 * restart_rel {
                    restart = true;
                } else {
                    break true_rel;
                }
            }
        };
        Ok(SolveReport {
            kind: if self.mg.is_some() {
                SolverKind::Mg
            } else {
                SolverKind::Cg
            },
            iterations: it,
            stencil_passes: passes.ceil() as usize,
            rel_residual: rel,
            converged: rel < opts.tol,
            seconds: 0.0,
            history,
        })
    }

    /// Read `x` back (band rows only, no halos), as f64.
    fn download(&self) -> Result<Vec<f64>> {
        let w = self.width as usize;
        let mut out = Vec::new();
        for band in &self.bands {
            let bytes = readback::read_bytes(
                &self.gpu.device,
                &self.gpu.queue,
                &band.x,
                (band.rows as u64 + 1) * w as u64 * 4,
            )?;
            out.extend(f32s(&bytes)[w..].iter().map(|&v| v as f64));
        }
        Ok(out)
    }
}
