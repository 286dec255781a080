//! The multigrid V-cycle on the GPU: the preconditioner of `--solver mg` there, the GPU twin of
//! [`crate::solver::multigrid`] (same coarsening, smoother, correction scale; f32).
//!
//! * **Levels.** The fine level is the solver's row bands (each band gets the V-cycle's `z` and a
//!   residual buffer; bands start at even rows, so no 2×2 aggregate straddles two bands and
//!   `mg_restrict` / `mg_prolong` run per band). Every coarser level is one band: coarsening
//!   quarters the cells, so a fine grid that needs bands has a first coarse level of at most a
//!   quarter of the binding limit — a grid whose first coarse level still does not fit one binding
//!   (past ~130 M cells on lavapipe) is refused with a message naming `--solver cg`.
//! * **Coarsest level.** Coarsening goes on to at most [`COARSEST_DENSE`] cells (the CPU stops at
//!   4096 and factors sparsely); there `mg_coarse_solve` multiplies by the dense inverse, computed
//!   once per solve on the host in f64 from faer's sparse Cholesky factor. A dense product is one
//!   dispatch with no sequential dependency, where a triangular solve on the GPU would be `n` of them.
//! * **One application** (from `z = 0`, which the host clears and `mg_restrict` writes on the coarse
//!   levels): forward sweep (colours 0→3, ω = 1), residual, restriction, the coarser levels, the
//!   scaled prolongation, backward sweep (3→0) — symmetric, as CG's preconditioner must be (up to
//!   f32 rounding). On bands, halo rows of `z` are exchanged after every colour and after the
//!   prolongation, exactly as the SOR solver does for `x`.
//! * **Nothing is read back**: the V-cycle is encoded into the same submissions as the CG iteration.

use kernels_ref::types::{MgParams, MrfParams};
use wgpu::util::DeviceExt as _;

use super::Band;
use super::buffers::{
    begin, bind, colour_cells, dispatch, range, storage_init, storage_zeroed, uniform,
};
use crate::error::{Error, Result};
use crate::gpu::{Gpu, KernelId};
use crate::solver::exact;
use crate::solver::multigrid::{CORRECTION_SCALE, coarsen};
use crate::solver::system::GridSystem;

/// Stop coarsening on the GPU at this many cells: the coarsest level is a dense `n × n` product
/// (256 KiB of f32 at 256 cells; each invocation reads `n` words).
pub(super) const COARSEST_DENSE: usize = 256;

/// The V-cycle's buffers and bind groups of one fine band.
pub(super) struct MgBand {
    /// The V-cycle's output (halo layout): the preconditioned residual `z ≈ H⁻¹ r`.
    pub z: wgpu::Buffer,
    /// `mrf_sweep` on `(d, b = r, x = z)` per colour, ω = 1.
    sweep_bg: Vec<wgpu::BindGroup>,
    /// `mrf_residual` of the smoothed `z` against `r`.
    residual_bg: wgpu::BindGroup,
    restrict_bg: wgpu::BindGroup,
    restrict_groups: (u32, u32),
    prolong_bg: wgpu::BindGroup,
    /// `mg_dot`: `(r·r, r·z)` partials.
    pub dot_bg: wgpu::BindGroup,
    /// `mg_direction`: `p ← z + βp`.
    pub direction_bg: wgpu::BindGroup,
}

/// A coarse level (one band).
struct Level {
    groups: (u32, u32),
    sweep_groups: [(u32, u32); 4],
    sweep_bg: Vec<wgpu::BindGroup>,
    residual_bg: wgpu::BindGroup,
    /// Restriction into the next level (none on the coarsest).
    restrict: Option<(wgpu::BindGroup, (u32, u32))>,
    /// Prolongation of the next level's correction into this one (none on the coarsest).
    prolong_bg: Option<wgpu::BindGroup>,
    /// `mg_coarse_solve` (the coarsest only).
    coarse_bg: Option<wgpu::BindGroup>,
}

/// The coarse levels and what one application costs.
pub(super) struct Hierarchy {
    levels: Vec<Level>,
    /// Fine-grid stencil passes of one application (as [`crate::solver::multigrid::VCycle`]).
    pub passes: f64,
}

fn mg_uniform(gpu: &Gpu, p: &MgParams) -> wgpu::Buffer {
    uniform(&gpu.device, "fieldmap.mg.params", p)
}

/// The sweep bind groups (one per colour, ω = 1) and per-colour workgroups of a band.
fn sweeps(
    gpu: &Gpu,
    base: MrfParams,
    d: &wgpu::Buffer,
    b: &wgpu::Buffer,
    x: &wgpu::Buffer,
) -> (Vec<wgpu::BindGroup>, [(u32, u32); 4]) {
    let k = gpu.kernel(KernelId::MrfSweep);
    let mut groups = [(1, 1); 4];
    let bgs = (0..4)
        .map(|c| {
            let p = MrfParams {
                colour: c,
                omega: 1.0,
                ..base
            };
            groups[c as usize] = k.workgroups_for(colour_cells(&p));
            k.bind(
                &gpu.device,
                &[&uniform(&gpu.device, "fieldmap.mg.sweep", &p), d, b, x],
            )
        })
        .collect();
    (bgs, groups)
}

impl Hierarchy {
    /// Build the coarse levels of `sys` and the V-cycle's part of every fine band (built for CG:
    /// `state` is the CG state, band `j`'s partial sums start at `offsets[j]` of `level0`).
    pub(super) fn build(
        gpu: &Gpu,
        sys: &GridSystem,
        bands: &[Band],
        offsets: &[u64],
        state: &wgpu::Buffer,
        level0: &wgpu::Buffer,
    ) -> Result<(Hierarchy, Vec<MgBand>)> {
        let device = &gpu.device;
        let cell_kernel = gpu.kernel(KernelId::MrfResidual);
        let n = sys.len() as f64;
        let mut systems = vec![coarsen(sys)];
        while systems.last().expect("a level").len() > COARSEST_DENSE {
            let next = coarsen(systems.last().expect("a level"));
            systems.push(next);
        }
        let first = &systems[0];
        if first.len() as u64 + 2 * first.width as u64 > gpu.max_binding_words() {
            return Err(Error::Param(format!(
                "grid {}×{} is too large for the GPU multigrid (its first coarse level {}×{} needs \
                 more than one storage binding); use --solver cg",
                sys.width, sys.height, first.width, first.height
            )));
        }
        // Per coarse level: b, x (halo layout), r, partials scratch.
        let bufs: Vec<[wgpu::Buffer; 4]> = systems
            .iter()
            .map(|s| {
                let (cells, w) = (s.len() as u64, s.width as u64);
                let g = cell_kernel.workgroups_for(s.len() as u32);
                [
                    storage_zeroed(device, "fieldmap.mg.b", cells * 4),
                    storage_zeroed(device, "fieldmap.mg.x", (cells + 2 * w) * 4),
                    storage_zeroed(device, "fieldmap.mg.r", cells * 4),
                    storage_zeroed(device, "fieldmap.mg.partials", (g.0 * g.1) as u64 * 8),
                ]
            })
            .collect();
        let ds: Vec<wgpu::Buffer> = systems
            .iter()
            .map(|s| {
                let d32: Vec<f32> = s.d.iter().map(|&v| v as f32).collect();
                storage_init(device, "fieldmap.mg.d", &d32)
            })
            .collect();
        let transfer = |fine: &GridSystem, row0: u32, rows: u32, coarse: &GridSystem| MgParams {
            width: fine.width,
            height: fine.height,
            row0,
            rows,
            coarse_width: coarse.width,
            scale: CORRECTION_SCALE as f32,
            cells: coarse.len() as u32,
            pad: 0,
        };

        // The fine bands.
        let mut mg_bands = Vec::with_capacity(bands.len());
        for (band, &offset) in bands.iter().zip(offsets) {
            let p = &band.cg.as_ref().expect("a CG band").p;
            let cells = band.rows * sys.width;
            let w = sys.width as u64;
            let z = storage_zeroed(device, "fieldmap.mg.z", (cells as u64 + 2 * w) * 4);
            let res = storage_zeroed(device, "fieldmap.mg.res", cells as u64 * 4);
            let base = MrfParams {
                row0: band.row0,
                rows: band.rows,
                ..sys.params(0, 1.0)
            };
            let (sweep_bg, _) = sweeps(gpu, base, &band.d, &band.r, &z);
            let u = uniform(device, "fieldmap.mg.params", &base);
            let part = range(level0, offset, (band.groups.0 * band.groups.1) as u64 * 8);
            let residual_bg = bind(
                gpu,
                KernelId::MrfResidual,
                &[
                    u.as_entire_binding(),
                    band.d.as_entire_binding(),
                    band.r.as_entire_binding(),
                    z.as_entire_binding(),
                    res.as_entire_binding(),
                    part.clone(),
                ],
            );
            let tp = transfer(sys, band.row0, band.rows, first);
            let (kc0, kc1) = tp.coarse_rows();
            let tu = mg_uniform(gpu, &tp);
            let restrict_bg = gpu
                .kernel(KernelId::MgRestrict)
                .bind(device, &[&tu, &res, &bufs[0][0], &bufs[0][1]]);
            let restrict_groups = gpu
                .kernel(KernelId::MgRestrict)
                .workgroups_for((kc1 - kc0) * first.width);
            let prolong_bg = gpu
                .kernel(KernelId::MgProlong)
                .bind(device, &[&tu, &bufs[0][1], &z]);
            let dot_bg = bind(
                gpu,
                KernelId::MgDot,
                &[
                    u.as_entire_binding(),
                    band.r.as_entire_binding(),
                    z.as_entire_binding(),
                    part,
                ],
            );
            let direction_bg = gpu
                .kernel(KernelId::MgDirection)
                .bind(device, &[&u, state, &z, p]);
            mg_bands.push(MgBand {
                z,
                sweep_bg,
                residual_bg,
                restrict_bg,
                restrict_groups,
                prolong_bg,
                dot_bg,
                direction_bg,
            });
        }

        // The coarse levels.
        let last = systems.len() - 1;
        let mut levels = Vec::with_capacity(systems.len());
        for (l, s) in systems.iter().enumerate() {
            let [b, x, r, partials] = &bufs[l];
            let (sweep_bg, sweep_groups) = sweeps(gpu, s.params(0, 1.0), &ds[l], b, x);
            let u = uniform(device, "fieldmap.mg.params", &s.params(0, 1.0));
            let groups = cell_kernel.workgroups_for(s.len() as u32);
            let residual_bg = gpu
                .kernel(KernelId::MrfResidual)
                .bind(device, &[&u, &ds[l], b, x, r, partials]);
            let (mut restrict, mut prolong_bg, mut coarse_bg) = (None, None, None);
            if l < last {
                let c = &systems[l + 1];
                let tu = mg_uniform(gpu, &transfer(s, 0, s.height, c));
                let k = gpu.kernel(KernelId::MgRestrict);
                restrict = Some((
                    k.bind(device, &[&tu, r, &bufs[l + 1][0], &bufs[l + 1][1]]),
                    k.workgroups_for(c.len() as u32),
                ));
                prolong_bg = Some(
                    gpu.kernel(KernelId::MgProlong)
                        .bind(device, &[&tu, &bufs[l + 1][1], x]),
                );
            } else {
                let minv = dense_inverse(s)?;
                let minv = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                    label: Some("fieldmap.mg.minv"),
                    contents: bytemuck::cast_slice(&minv),
                    usage: wgpu::BufferUsages::STORAGE,
                });
                let cp = MgParams {
                    width: s.width,
                    height: s.height,
                    coarse_width: s.width,
                    cells: s.len() as u32,
                    ..MgParams::default()
                };
                coarse_bg = Some(
                    gpu.kernel(KernelId::MgCoarseSolve)
                        .bind(device, &[&mg_uniform(gpu, &cp), &minv, b, x]),
                );
            }
            levels.push(Level {
                groups,
                sweep_groups,
                sweep_bg,
                residual_bg,
                restrict,
                prolong_bg,
                coarse_bg,
            });
        }
        // Two sweeps and a residual on every level but the coarsest, as the CPU counts.
        let passes = 3.0 * (n + systems[..last].iter().map(|s| s.len() as f64).sum::<f64>()) / n;
        Ok((Hierarchy { levels, passes }, mg_bands))
    }
}

/// `H⁻¹` of a small grid system, f32, from faer's sparse Cholesky factor (f64).
fn dense_inverse(s: &GridSystem) -> Result<Vec<f32>> {
    use faer::linalg::solvers::Solve;
    let n = s.len();
    let llt = exact::assemble(s)?
        .sp_cholesky(faer::Side::Lower)
        .map_err(exact::llt_error)?;
    let mut eye = vec![0.0; n * n];
    for i in 0..n {
        eye[i * n + i] = 1.0;
    }
    llt.solve_in_place(faer::MatMut::from_column_major_slice_mut(&mut eye, n, n));
    Ok(eye.into_iter().map(|v| v as f32).collect())
}

impl super::Solver {
    /// Encode one V-cycle: `z ≈ H⁻¹ r` on every band (CG's `r`), from `z = 0`.
    pub(super) fn encode_vcycle(&self, enc: &mut wgpu::CommandEncoder) {
        let h = self.mg.as_ref().expect("solver built for MG");
        let gpu = self.gpu;
        fn z_of(b: &Band) -> &wgpu::Buffer {
            &b.mg.as_ref().expect("MG band").z
        }
        for band in &self.bands {
            enc.clear_buffer(z_of(band), 0, None);
        }
        self.encode_band_sweeps(
            enc,
            |b| &b.mg.as_ref().expect("MG band").sweep_bg,
            z_of,
            &[0, 1, 2, 3],
        );
        {
            let mut pass = begin(enc, "fieldmap.mg.down");
            for band in &self.bands {
                let m = band.mg.as_ref().expect("MG band");
                dispatch(
                    &mut pass,
                    gpu,
                    KernelId::MrfResidual,
                    &m.residual_bg,
                    band.groups,
                );
                dispatch(
                    &mut pass,
                    gpu,
                    KernelId::MgRestrict,
                    &m.restrict_bg,
                    m.restrict_groups,
                );
            }
            for l in &h.levels {
                if let Some(bg) = &l.coarse_bg {
                    dispatch(&mut pass, gpu, KernelId::MgCoarseSolve, bg, l.groups);
                    break;
                }
                for c in 0..4 {
                    dispatch(
                        &mut pass,
                        gpu,
                        KernelId::MrfSweep,
                        &l.sweep_bg[c],
                        l.sweep_groups[c],
                    );
                }
                dispatch(
                    &mut pass,
                    gpu,
                    KernelId::MrfResidual,
                    &l.residual_bg,
                    l.groups,
                );
                let (bg, groups) = l.restrict.as_ref().expect("restriction below the coarsest");
                dispatch(&mut pass, gpu, KernelId::MgRestrict, bg, *groups);
            }
            for l in h.levels.iter().rev().skip(1) {
                let bg = l
                    .prolong_bg
                    .as_ref()
                    .expect("prolongation below the coarsest");
                dispatch(&mut pass, gpu, KernelId::MgProlong, bg, l.groups);
                for c in (0..4).rev() {
                    dispatch(
                        &mut pass,
                        gpu,
                        KernelId::MrfSweep,
                        &l.sweep_bg[c],
                        l.sweep_groups[c],
                    );
                }
            }
            for band in &self.bands {
                let m = band.mg.as_ref().expect("MG band");
                dispatch(
                    &mut pass,
                    gpu,
                    KernelId::MgProlong,
                    &m.prolong_bg,
                    band.groups,
                );
            }
        }
        self.encode_halo(enc, z_of, None);
        self.encode_band_sweeps(
            enc,
            |b| &b.mg.as_ref().expect("MG band").sweep_bg,
            z_of,
            &[3, 2, 1, 0],
        );
    }
}
