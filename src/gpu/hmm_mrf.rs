//! `hmm-mrf`'s MAP-EM on the GPU (docs/methods.md §G): the state (log-odds parameters, E-step
//! statistics, gradient records) lives in device buffers for the whole run, and the four kernels
//! run on it — `hmm_stats` (E-step, in cell ranges whose codes fit one binding), `hmm_mrf_grad`,
//! `hmm_mrf_objective` (one line-search evaluation: only its per-workgroup partial sums come back)
//! and `hmm_mrf_step`. The driver (E-step, inner ascent, Algorithm 7) is the CPU's, in
//! `methods::dynamic::hmm_mrf`, through [`MapEmOps`].

use kernels_ref::types::{HmmMrfParams, HmmParams, HmmStats, hmm_code};
use wgpu::util::DeviceExt as _;

use super::evidence::LLVMPIPE_LOOP_LIMIT;
use super::{Gpu, KernelId, readback};
use crate::error::{Error, Result};
use crate::methods::dynamic::map_em::{MapEmOps, MapEmState};

/// One cell range of the E-step: its repacked codes and bind group.
struct StatsRange {
    bind: wgpu::BindGroup,
    groups: (u32, u32),
}

/// The device-side state of one MAP-EM run.
pub struct GpuMapEm {
    gpu: &'static Gpu,
    prior: HmmMrfParams,
    n_cells: usize,
    params_b: wgpu::Buffer,
    uv_b: wgpu::Buffer,
    stats_b: wgpu::Buffer,
    grad_b: wgpu::Buffer,
    partials_b: wgpu::Buffer,
    n_partials: u64,
    ranges: Vec<StatsRange>,
    grad_bind: wgpu::BindGroup,
    objective_bind: wgpu::BindGroup,
    step_bind: wgpu::BindGroup,
    cell_groups: (u32, u32),
    objective_groups: (u32, u32),
}

impl GpuMapEm {
    /// Upload codes (time-major, `p.words_per_step` words per step), the initial parameters and
    /// the E-step state (`rho1`, flags) of every cell.
    pub fn new(
        gpu: &'static Gpu,
        p: &HmmParams,
        codes: &[u32],
        prior: HmmMrfParams,
        uv: &[[f64; 2]],
        stats: &[HmmStats],
    ) -> Result<GpuMapEm> {
        Self::with_ranges(gpu, p, codes, prior, uv, stats, None)
    }

    /// [`GpuMapEm::new`] with E-step ranges of at most `words_per_range` code words per step
    /// (`16·words_per_range` cells); tests force small ranges with it.
    pub fn with_ranges(
        gpu: &'static Gpu,
        p: &HmmParams,
        codes: &[u32],
        prior: HmmMrfParams,
        uv: &[[f64; 2]],
        stats: &[HmmStats],
        words_per_range: Option<usize>,
    ) -> Result<GpuMapEm> {
        use wgpu::BufferUsages as U;
        let stats_k = gpu.try_kernel(KernelId::HmmStats)?;
        let grad_k = gpu.try_kernel(KernelId::HmmMrfGrad)?;
        let objective_k = gpu.try_kernel(KernelId::HmmMrfObjective)?;
        let step_k = gpu.try_kernel(KernelId::HmmMrfStep)?;
        if gpu.info.device_type == wgpu::DeviceType::Cpu && p.n_steps > LLVMPIPE_LOOP_LIMIT {
            return Err(Error::Param(format!(
                "{} time steps: more than lavapipe's shader loop limit of {LLVMPIPE_LOOP_LIMIT}; \
                 use --backend cpu or a longer --step on this adapter",
                p.n_steps
            )));
        }
        let n = prior.n_cells as usize;
        let cap = gpu.max_binding_words() * 4;
        // The M-step kernels bind the whole grid: 32 B of gradient record per cell is the largest.
        if 32 * n as u64 > cap {
            return Err(Error::Param(format!(
                "hmm-mrf on the GPU binds the whole grid at 32 B per cell: {n} cells exceed this \
                 adapter's {} MiB storage binding; use --backend cpu",
                cap >> 20
            )));
        }
        let device = &gpu.device;
        let init = |label: &str, bytes: &[u8], usage: wgpu::BufferUsages| {
            device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents: bytes,
                usage,
            })
        };
        let params_b = init(
            "fieldmap.hmm_mrf.params",
            bytemuck::bytes_of(&prior),
            U::UNIFORM | U::COPY_DST,
        );
        let uv_b = init(
            "fieldmap.hmm_mrf.uv",
            bytemuck::cast_slice(uv),
            U::STORAGE | U::COPY_SRC,
        );
        let stats_b = init(
            "fieldmap.hmm_mrf.stats",
            bytemuck::cast_slice(stats),
            U::STORAGE | U::COPY_SRC,
        );
        let grad_b = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("fieldmap.hmm_mrf.grad"),
            size: (32 * n.max(1)) as u64,
            usage: U::STORAGE | U::COPY_SRC,
            mapped_at_creation: false,
        });
        let objective_groups = objective_k.workgroups_for(n as u32);
        let n_partials = objective_groups.0 as u64 * objective_groups.1 as u64;
        let partials_b = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("fieldmap.hmm_mrf.partials"),
            size: 32 * n_partials,
            usage: U::STORAGE | U::COPY_SRC,
            mapped_at_creation: false,
        });
        // E-step ranges: whole code words per step (16 cells), so that one range's codes fit a
        // binding; uv and stats are bound at the range's offset (16·c0 and 32·c0 bytes: multiples
        // of 256, every device's largest offset alignment).
        let per_word = hmm_code::PER_WORD as usize;
        let wps = p.words_per_step as usize;
        let steps = p.n_steps as usize;
        let words = ((cap / 4) as usize / steps.max(1))
            .min(cap as usize / (32 * per_word))
            .min(words_per_range.unwrap_or(usize::MAX))
            .clamp(1, wps.max(1));
        let mut ranges = Vec::new();
        for (c0, c1, rp, local) in super::hmm::code_ranges(p, codes, n, words) {
            let rp_b = init(
                "fieldmap.hmm_stats.params",
                bytemuck::bytes_of(&rp),
                U::UNIFORM,
            );
            let codes_b = init(
                "fieldmap.hmm_stats.codes",
                bytemuck::cast_slice(if local.is_empty() {
                    &[0u32][..]
                } else {
                    &local
                }),
                U::STORAGE,
            );
            fn window(
                b: &wgpu::Buffer,
                stride: u64,
                c0: usize,
                c1: usize,
            ) -> wgpu::BindingResource<'_> {
                wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: b,
                    offset: stride * c0 as u64,
                    size: wgpu::BufferSize::new(stride * (c1 - c0) as u64),
                })
            }
            let bind = stats_k.bind_resources(
                device,
                &[
                    rp_b.as_entire_binding(),
                    codes_b.as_entire_binding(),
                    window(&uv_b, 16, c0, c1),
                    window(&stats_b, 32, c0, c1),
                ],
            );
            ranges.push(StatsRange {
                bind,
                groups: stats_k.workgroups_for(rp.n_cells),
            });
        }
        Ok(GpuMapEm {
            gpu,
            prior,
            n_cells: n,
            grad_bind: grad_k.bind(device, &[&params_b, &stats_b, &uv_b, &grad_b]),
            objective_bind: objective_k
                .bind(device, &[&params_b, &stats_b, &uv_b, &grad_b, &partials_b]),
            step_bind: step_k.bind(device, &[&params_b, &grad_b, &uv_b]),
            cell_groups: grad_k.workgroups_for(n as u32),
            objective_groups,
            params_b,
            uv_b,
            stats_b,
            grad_b,
            partials_b,
            n_partials,
            ranges,
        })
    }

    fn dispatch(&self, id: KernelId, bind: &wgpu::BindGroup, groups: (u32, u32)) -> Result<()> {
        let kernel = self.gpu.try_kernel(id)?;
        let mut enc = self
            .gpu
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some(kernel.info.name),
            });
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some(kernel.info.name),
                timestamp_writes: None,
            });
            pass.set_pipeline(&kernel.pipeline);
            pass.set_bind_group(0, bind, &[]);
            pass.dispatch_workgroups(groups.0, groups.1, 1);
        }
        self.gpu.queue.submit([enc.finish()]);
        Ok(())
    }

    /// Block until the submitted kernels are done (for timings).
    pub fn wait(&self) -> Result<()> {
        readback::wait(&self.gpu.device)
    }

    /// The gradient records of the last [`MapEmOps::gradient`] (for the parity tests).
    pub fn read_gradient(&self) -> Result<Vec<[f64; 4]>> {
        let g = self.gpu;
        let bytes =
            readback::read_bytes(&g.device, &g.queue, &self.grad_b, 32 * self.n_cells as u64)?;
        Ok(bytemuck::pod_collect_to_vec(&bytes))
    }

    fn set_alpha(&mut self, alpha: f64) {
        if self.prior.alpha != alpha {
            self.prior.alpha = alpha;
            self.gpu
                .queue
                .write_buffer(&self.params_b, 0, bytemuck::bytes_of(&self.prior));
        }
    }
}

impl MapEmOps for GpuMapEm {
    fn e_step(&mut self) -> Result<()> {
        for r in &self.ranges {
            self.dispatch(KernelId::HmmStats, &r.bind, r.groups)?;
        }
        Ok(())
    }

    fn gradient(&mut self) -> Result<()> {
        self.dispatch(KernelId::HmmMrfGrad, &self.grad_bind, self.cell_groups)
    }

    fn objective(&mut self, alpha: f64) -> Result<[f64; 4]> {
        self.set_alpha(alpha);
        self.dispatch(
            KernelId::HmmMrfObjective,
            &self.objective_bind,
            self.objective_groups,
        )?;
        let g = self.gpu;
        let bytes =
            readback::read_bytes(&g.device, &g.queue, &self.partials_b, 32 * self.n_partials)?;
        let partials: Vec<[f64; 4]> = bytemuck::pod_collect_to_vec(&bytes);
        Ok(partials.iter().fold([0.0; 4], |a, b| {
            [a[0] + b[0], a[1] + b[1], a[2] + b[2], a[3].max(b[3])]
        }))
    }

    fn step(&mut self, alpha: f64) -> Result<()> {
        self.set_alpha(alpha);
        self.dispatch(KernelId::HmmMrfStep, &self.step_bind, self.cell_groups)
    }

    fn watch(&mut self, cells: &[usize]) -> Result<Vec<[f64; 4]>> {
        let g = self.gpu;
        let uv = readback::read_bytes(&g.device, &g.queue, &self.uv_b, 16 * self.n_cells as u64)?;
        let uv: Vec<[f64; 2]> = bytemuck::pod_collect_to_vec(&uv);
        let grad = self.read_gradient()?;
        Ok(cells
            .iter()
            .map(|&i| [uv[i][0], uv[i][1], grad[i][0], grad[i][1]])
            .collect())
    }

    fn state(&mut self) -> Result<MapEmState> {
        let g = self.gpu;
        let uv = readback::read_bytes(&g.device, &g.queue, &self.uv_b, 16 * self.n_cells as u64)?;
        let st =
            readback::read_bytes(&g.device, &g.queue, &self.stats_b, 32 * self.n_cells as u64)?;
        Ok(MapEmState {
            uv: bytemuck::pod_collect_to_vec(&uv),
            stats: bytemuck::pod_collect_to_vec(&st),
        })
    }
}
