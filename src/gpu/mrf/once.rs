//! One dispatch of one MRF kernel on host arrays (upload, dispatch, read back): what the parity
//! tests compare with `kernels_ref`. Each function has the name of its kernel and takes the
//! reference's arguments in f32; partial sums come back per workgroup.

use kernels_ref::mrf_cg_scalars::{CgParams, CgState};
use kernels_ref::reduce_sum::ReduceParams;
use kernels_ref::types::{MgParams, MrfParams};

use super::buffers::{colour_cells, f32s, storage_init, storage_zeroed, uniform};
use crate::error::Result;
use crate::gpu::{Gpu, KernelId, readback};

fn run(gpu: &Gpu, id: KernelId, groups: (u32, u32), buffers: &[&wgpu::Buffer]) {
    let bg = gpu.kernel(id).bind(&gpu.device, buffers);
    let mut enc = gpu
        .device
        .create_command_encoder(&wgpu::CommandEncoderDescriptor {
            label: Some("fieldmap.mrf.once"),
        });
    {
        let mut pass = super::begin(&mut enc, gpu.kernel(id).info.name);
        super::dispatch(&mut pass, gpu, id, &bg, groups);
    }
    gpu.queue.submit([enc.finish()]);
}

fn read(gpu: &Gpu, buf: &wgpu::Buffer, words: usize) -> Result<Vec<f32>> {
    let bytes = readback::read_bytes(&gpu.device, &gpu.queue, buf, words as u64 * 4)?;
    Ok(f32s(&bytes))
}

fn pairs(v: Vec<f32>) -> Vec<[f32; 2]> {
    v.chunks_exact(2).map(|c| [c[0], c[1]]).collect()
}

fn cell_groups(gpu: &Gpu, id: KernelId, p: &MrfParams) -> (u32, u32) {
    gpu.kernel(id).workgroups_for(p.width * p.rows)
}

/// `mrf_sweep` of colour `p.colour` on one band: `x` in the halo layout, updated in place.
pub fn mrf_sweep(gpu: &Gpu, p: &MrfParams, d: &[f32], b: &[f32], x: &mut [f32]) -> Result<()> {
    let dev = &gpu.device;
    let (u, db, bb, xb) = (
        uniform(dev, "params", p),
        storage_init(dev, "d", d),
        storage_init(dev, "b", b),
        storage_init(dev, "x", x),
    );
    let groups = gpu
        .kernel(KernelId::MrfSweep)
        .workgroups_for(colour_cells(p));
    run(gpu, KernelId::MrfSweep, groups, &[&u, &db, &bb, &xb]);
    x.copy_from_slice(&read(gpu, &xb, x.len())?);
    Ok(())
}

/// `mrf_residual` on one band: writes `r`, returns the per-workgroup `(Σ r², Σ b²)`.
pub fn mrf_residual(
    gpu: &Gpu,
    p: &MrfParams,
    d: &[f32],
    b: &[f32],
    x: &[f32],
    r: &mut [f32],
) -> Result<Vec<[f32; 2]>> {
    let dev = &gpu.device;
    let groups = cell_groups(gpu, KernelId::MrfResidual, p);
    let np = (groups.0 * groups.1) as usize;
    let (u, db, bb, xb) = (
        uniform(dev, "params", p),
        storage_init(dev, "d", d),
        storage_init(dev, "b", b),
        storage_init(dev, "x", x),
    );
    let rb = storage_zeroed(dev, "r", r.len() as u64 * 4);
    let pb = storage_zeroed(dev, "partials", np as u64 * 8);
    run(
        gpu,
        KernelId::MrfResidual,
        groups,
        &[&u, &db, &bb, &xb, &rb, &pb],
    );
    r.copy_from_slice(&read(gpu, &rb, r.len())?);
    Ok(pairs(read(gpu, &pb, 2 * np)?))
}

/// `mrf_apply` on one band: writes `q = H p` (`p` in the halo layout), returns the
/// per-workgroup `(Σ p·q, 0)`.
pub fn mrf_apply(
    gpu: &Gpu,
    params: &MrfParams,
    d: &[f32],
    p: &[f32],
    q: &mut [f32],
) -> Result<Vec<[f32; 2]>> {
    let dev = &gpu.device;
    let groups = cell_groups(gpu, KernelId::MrfApply, params);
    let np = (groups.0 * groups.1) as usize;
    let (u, db, pb) = (
        uniform(dev, "params", params),
        storage_init(dev, "d", d),
        storage_init(dev, "p", p),
    );
    let qb = storage_zeroed(dev, "q", q.len() as u64 * 4);
    let part = storage_zeroed(dev, "partials", np as u64 * 8);
    run(gpu, KernelId::MrfApply, groups, &[&u, &db, &pb, &qb, &part]);
    q.copy_from_slice(&read(gpu, &qb, q.len())?);
    Ok(pairs(read(gpu, &part, 2 * np)?))
}

/// One `reduce_sum` level over the first `params.n` pairs of `input`: one output per workgroup
/// dispatched (`⌈n/256⌉`, more past the 2-D fold).
pub fn reduce_sum(gpu: &Gpu, params: &ReduceParams, input: &[[f32; 2]]) -> Result<Vec<[f32; 2]>> {
    let dev = &gpu.device;
    let groups = gpu.kernel(KernelId::ReduceSum).workgroups_for(params.n);
    let no = (groups.0 * groups.1) as usize;
    let flat: Vec<f32> = input.iter().flatten().copied().collect();
    let (u, ib) = (
        uniform(dev, "params", params),
        storage_init(dev, "in", &flat),
    );
    let ob = storage_zeroed(dev, "out", no as u64 * 8);
    run(gpu, KernelId::ReduceSum, groups, &[&u, &ib, &ob]);
    Ok(pairs(read(gpu, &ob, 2 * no)?))
}

/// `mrf_cg_step` on one band (`p`, `x` in the halo layout): updates `x`, `r`, returns the
/// per-workgroup `(Σ r², Σ r²·minv)`.
#[expect(
    clippy::too_many_arguments,
    reason = "the kernel's bindings, one argument each, as in kernels_ref::mrf_cg_step"
)]
pub fn mrf_cg_step(
    gpu: &Gpu,
    params: &MrfParams,
    state: &CgState,
    minv: &[f32],
    p: &[f32],
    q: &[f32],
    x: &mut [f32],
    r: &mut [f32],
) -> Result<Vec<[f32; 2]>> {
    let dev = &gpu.device;
    let groups = cell_groups(gpu, KernelId::MrfCgStep, params);
    let np = (groups.0 * groups.1) as usize;
    let u = uniform(dev, "params", params);
    let sb = storage_init(
        dev,
        "state",
        bytemuck::cast_slice(bytemuck::bytes_of(state)),
    );
    let (mb, pb, qb, xb, rb) = (
        storage_init(dev, "minv", minv),
        storage_init(dev, "p", p),
        storage_init(dev, "q", q),
        storage_init(dev, "x", x),
        storage_init(dev, "r", r),
    );
    let part = storage_zeroed(dev, "partials", np as u64 * 8);
    run(
        gpu,
        KernelId::MrfCgStep,
        groups,
        &[&u, &sb, &mb, &pb, &qb, &xb, &rb, &part],
    );
    x.copy_from_slice(&read(gpu, &xb, x.len())?);
    r.copy_from_slice(&read(gpu, &rb, r.len())?);
    Ok(pairs(read(gpu, &part, 2 * np)?))
}

/// `mrf_cg_direction` on one band: updates the band's rows of `p` (halo layout).
pub fn mrf_cg_direction(
    gpu: &Gpu,
    params: &MrfParams,
    state: &CgState,
    minv: &[f32],
    r: &[f32],
    p: &mut [f32],
) -> Result<()> {
    let dev = &gpu.device;
    let groups = cell_groups(gpu, KernelId::MrfCgDirection, params);
    let u = uniform(dev, "params", params);
    let sb = storage_init(
        dev,
        "state",
        bytemuck::cast_slice(bytemuck::bytes_of(state)),
    );
    let (mb, rb, pb) = (
        storage_init(dev, "minv", minv),
        storage_init(dev, "r", r),
        storage_init(dev, "p", p),
    );
    run(
        gpu,
        KernelId::MrfCgDirection,
        groups,
        &[&u, &sb, &mb, &rb, &pb],
    );
    p.copy_from_slice(&read(gpu, &pb, p.len())?);
    Ok(())
}

/// `mg_restrict` on one fine band: writes the band's coarse rows of `b_c` and of `x_c` (halo layout).
pub fn mg_restrict(
    gpu: &Gpu,
    params: &MgParams,
    r: &[f32],
    b_c: &mut [f32],
    x_c: &mut [f32],
) -> Result<()> {
    let dev = &gpu.device;
    let (kc0, kc1) = params.coarse_rows();
    let groups = gpu
        .kernel(KernelId::MgRestrict)
        .workgroups_for((kc1 - kc0) * params.coarse_width);
    let u = uniform(dev, "params", params);
    let (rb, bb, xb) = (
        storage_init(dev, "r", r),
        storage_init(dev, "b_c", b_c),
        storage_init(dev, "x_c", x_c),
    );
    run(gpu, KernelId::MgRestrict, groups, &[&u, &rb, &bb, &xb]);
    b_c.copy_from_slice(&read(gpu, &bb, b_c.len())?);
    x_c.copy_from_slice(&read(gpu, &xb, x_c.len())?);
    Ok(())
}

/// `mg_prolong` on one fine band: updates the band's rows of `x` (halo layout).
pub fn mg_prolong(gpu: &Gpu, params: &MgParams, x_c: &[f32], x: &mut [f32]) -> Result<()> {
    let dev = &gpu.device;
    let groups = gpu
        .kernel(KernelId::MgProlong)
        .workgroups_for(params.rows * params.width);
    let u = uniform(dev, "params", params);
    let (cb, xb) = (storage_init(dev, "x_c", x_c), storage_init(dev, "x", x));
    run(gpu, KernelId::MgProlong, groups, &[&u, &cb, &xb]);
    x.copy_from_slice(&read(gpu, &xb, x.len())?);
    Ok(())
}

/// `mg_coarse_solve`: writes `x` (halo layout) from the dense inverse `minv` and `b`.
pub fn mg_coarse_solve(
    gpu: &Gpu,
    params: &MgParams,
    minv: &[f32],
    b: &[f32],
    x: &mut [f32],
) -> Result<()> {
    let dev = &gpu.device;
    let groups = gpu
        .kernel(KernelId::MgCoarseSolve)
        .workgroups_for(params.cells);
    let u = uniform(dev, "params", params);
    let (mb, bb, xb) = (
        storage_init(dev, "minv", minv),
        storage_init(dev, "b", b),
        storage_init(dev, "x", x),
    );
    run(gpu, KernelId::MgCoarseSolve, groups, &[&u, &mb, &bb, &xb]);
    x.copy_from_slice(&read(gpu, &xb, x.len())?);
    Ok(())
}

/// `mg_dot` on one band: the per-workgroup partials `(Σ r², Σ r·z)`.
pub fn mg_dot(gpu: &Gpu, params: &MrfParams, r: &[f32], z: &[f32]) -> Result<Vec<[f32; 2]>> {
    let dev = &gpu.device;
    let groups = cell_groups(gpu, KernelId::MgDot, params);
    let np = (groups.0 * groups.1) as usize;
    let u = uniform(dev, "params", params);
    let (rb, zb) = (storage_init(dev, "r", r), storage_init(dev, "z", z));
    let part = storage_zeroed(dev, "partials", np as u64 * 8);
    run(gpu, KernelId::MgDot, groups, &[&u, &rb, &zb, &part]);
    Ok(pairs(read(gpu, &part, 2 * np)?))
}

/// `mg_direction` on one band: updates the band's rows of `p` (halo layout).
pub fn mg_direction(
    gpu: &Gpu,
    params: &MrfParams,
    state: &CgState,
    z: &[f32],
    p: &mut [f32],
) -> Result<()> {
    let dev = &gpu.device;
    let groups = cell_groups(gpu, KernelId::MgDirection, params);
    let u = uniform(dev, "params", params);
    let sb = storage_init(
        dev,
        "state",
        bytemuck::cast_slice(bytemuck::bytes_of(state)),
    );
    let (zb, pb) = (storage_init(dev, "z", z), storage_init(dev, "p", p));
    run(gpu, KernelId::MgDirection, groups, &[&u, &sb, &zb, &pb]);
    p.copy_from_slice(&read(gpu, &pb, p.len())?);
    Ok(())
}

/// `mrf_cg_scalars` (one invocation) on the reduced sums `red`: updates `state` and `history`.
pub fn mrf_cg_scalars(
    gpu: &Gpu,
    params: &CgParams,
    red: [f32; 2],
    state: &mut CgState,
    history: &mut [f32],
) -> Result<()> {
    let dev = &gpu.device;
    let u = uniform(dev, "params", params);
    let redb = storage_init(dev, "red", &red);
    let sb = storage_init(
        dev,
        "state",
        bytemuck::cast_slice(bytemuck::bytes_of(state)),
    );
    let hb = storage_init(dev, "history", history);
    run(gpu, KernelId::MrfCgScalars, (1, 1), &[&u, &redb, &sb, &hb]);
    let words = read(gpu, &sb, size_of::<CgState>() / 4)?;
    *state = bytemuck::pod_read_unaligned(bytemuck::cast_slice(&words));
    history.copy_from_slice(&read(gpu, &hb, history.len())?);
    Ok(())
}
