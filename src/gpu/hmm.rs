//! `hmm_em` on the GPU: EM iterations of every cell's HMM, batched `check_every` per submission,
//! stopping when no cell is active — judged on the GPU by an atomic counter of cells still active
//! per iteration, so only that one word per batch is read back until the end. Cells are processed in
//! ranges whose code words fit one storage binding (the codes of a range are repacked from the
//! time-major whole-grid layout); ranges are independent, so each runs to its own convergence.

use kernels_ref::types::{HmmCell, HmmParams, hmm_code};
use wgpu::util::DeviceExt as _;

use super::evidence::LLVMPIPE_LOOP_LIMIT;
use super::{Gpu, KernelId, readback};
use crate::error::{Error, Result};

/// What a GPU EM run did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct EmRun {
    /// Most EM iterations any cell range ran.
    pub iterations: u32,
    /// Cells still active after the last iteration (0: all converged).
    pub active: u32,
}

/// Run EM on `cells` (`cells.len()` cells, codes time-major with `p.words_per_step` words per step
/// and `p.n_steps` steps) until every cell has converged or `max_iter` iterations; `p.n_cells` and
/// `p.slot` are set here. Same semantics as iterating [`kernels_ref::hmm_em`] on the CPU.
pub fn hmm_em_gpu(
    gpu: &'static Gpu,
    p: &HmmParams,
    codes: &[u32],
    cells: &mut [HmmCell],
    max_iter: u32,
    check_every: u32,
) -> Result<EmRun> {
    if gpu.info.device_type == wgpu::DeviceType::Cpu && p.n_steps > LLVMPIPE_LOOP_LIMIT {
        return Err(Error::Param(format!(
            "{} time steps: more than lavapipe's shader loop limit of {LLVMPIPE_LOOP_LIMIT}; use \
             --backend cpu or a longer --step on this adapter",
            p.n_steps
        )));
    }
    // Words per step of one range, so that codes (steps × words) and cells fit one binding each.
    let cap = gpu.max_binding_words() as usize;
    let per_word = hmm_code::PER_WORD as usize;
    let words = (cap / (p.n_steps as usize).max(1)).min(cap / (8 * per_word));
    hmm_em_gpu_ranges(gpu, p, codes, cells, max_iter, check_every, words)
}

/// [`hmm_em_gpu`] with ranges of at most `words_per_range` code words per step
/// (`16·words_per_range` cells); tests force small ranges with it.
pub fn hmm_em_gpu_ranges(
    gpu: &'static Gpu,
    p: &HmmParams,
    codes: &[u32],
    cells: &mut [HmmCell],
    max_iter: u32,
    check_every: u32,
    words_per_range: usize,
) -> Result<EmRun> {
    let kernel = gpu.kernel(KernelId::HmmEm);
    let check_every = check_every.clamp(1, 64);
    let mut run = EmRun::default();
    for (c0, c1, params, local) in code_ranges(p, codes, cells.len(), words_per_range) {
        let r = em_range(
            gpu,
            kernel,
            &params,
            &local,
            &mut cells[c0..c1],
            max_iter,
            check_every,
        )?;
        run.iterations = run.iterations.max(r.iterations);
        run.active += r.active;
    }
    Ok(run)
}

/// The cell ranges of at most `words_per_range` code words per step over `n_cells` cells: per range
/// its cells `c0..c1`, its parameters (`n_cells`, `words_per_step` of the range) and its codes
/// repacked from the time-major whole-grid layout. `hmm_em` and `hmm-mrf`'s E-step share it.
pub(super) fn code_ranges<'a>(
    p: &'a HmmParams,
    codes: &'a [u32],
    n_cells: usize,
    words_per_range: usize,
) -> impl Iterator<Item = (usize, usize, HmmParams, Vec<u32>)> + 'a {
    let per_word = hmm_code::PER_WORD as usize;
    let wps = p.words_per_step as usize;
    let steps = p.n_steps as usize;
    let words = words_per_range.clamp(1, wps.max(1));
    (0..wps)
        .step_by(words)
        .map(move |w0| (w0, (w0 + words).min(wps)))
        .map(move |(w0, w1)| (w0, w1, w0 * per_word, (w1 * per_word).min(n_cells)))
        .take_while(|&(_, _, c0, c1)| c0 < c1)
        .map(move |(w0, w1, c0, c1)| {
            let local: Vec<u32> = if w0 == 0 && w1 == wps {
                codes[..steps * wps].to_vec()
            } else {
                (0..steps)
                    .flat_map(|t| codes[t * wps + w0..t * wps + w1].iter().copied())
                    .collect()
            };
            let params = HmmParams {
                n_cells: (c1 - c0) as u32,
                words_per_step: (w1 - w0) as u32,
                ..*p
            };
            (c0, c1, params, local)
        })
}

fn em_range(
    gpu: &'static Gpu,
    kernel: &super::Kernel,
    p: &HmmParams,
    codes: &[u32],
    cells: &mut [HmmCell],
    max_iter: u32,
    check_every: u32,
) -> Result<EmRun> {
    use wgpu::BufferUsages as U;
    let device = &gpu.device;
    let init = |label: &str, bytes: &[u8], usage: wgpu::BufferUsages| {
        device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some(label),
            contents: bytes,
            usage,
        })
    };
    let codes_b = init(
        "fieldmap.hmm.codes",
        bytemuck::cast_slice(if codes.is_empty() { &[0u32][..] } else { codes }),
        U::STORAGE,
    );
    let cells_b = init(
        "fieldmap.hmm.cells",
        bytemuck::cast_slice(cells),
        U::STORAGE | U::COPY_SRC,
    );
    let counters = vec![0u32; check_every as usize];
    let active_b = init(
        "fieldmap.hmm.active",
        bytemuck::cast_slice(&counters),
        U::STORAGE | U::COPY_SRC | U::COPY_DST,
    );
    // One uniform per slot: iteration k of a batch counts its active cells in active[k].
    let bind_groups: Vec<wgpu::BindGroup> = (0..check_every)
        .map(|slot| {
            let u = init(
                "fieldmap.hmm.params",
                bytemuck::bytes_of(&HmmParams { slot, ..*p }),
                U::UNIFORM,
            );
            kernel.bind(device, &[&u, &codes_b, &cells_b, &active_b])
        })
        .collect();
    let groups = kernel.workgroups_for(p.n_cells);
    let mut run = EmRun {
        iterations: 0,
        active: p.n_cells,
    };
    while run.iterations < max_iter && run.active > 0 {
        let batch = check_every.min(max_iter - run.iterations);
        let mut enc = device.create_command_encoder(&wgpu::CommandEncoderDescriptor {
            label: Some("fieldmap.hmm_em"),
        });
        enc.clear_buffer(&active_b, 0, None);
        for bg in &bind_groups[..batch as usize] {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("fieldmap.hmm_em"),
                timestamp_writes: None,
            });
            pass.set_pipeline(&kernel.pipeline);
            pass.set_bind_group(0, bg, &[]);
            pass.dispatch_workgroups(groups.0, groups.1, 1);
        }
        gpu.queue.submit([enc.finish()]);
        let bytes = readback::read_bytes(device, &gpu.queue, &active_b, 4 * batch as u64)?;
        let counts: Vec<u32> = bytemuck::pod_collect_to_vec(&bytes);
        run.iterations += batch;
        run.active = *counts.last().unwrap_or(&0);
    }
    let bytes = readback::read_bytes(
        device,
        &gpu.queue,
        &cells_b,
        std::mem::size_of_val(cells) as u64,
    )?;
    cells.copy_from_slice(&bytemuck::pod_collect_to_vec::<u8, HmmCell>(&bytes));
    Ok(run)
}
