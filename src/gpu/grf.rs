//! `grf_update` on the GPU, in f64: local maps (tiles) in batches that fit one storage binding each,
//! one workgroup per tile. The host computes each tile's prior rows `C(train, P)` with the same
//! function as the CPU reference (`kernels_ref::grf_update::grf_prior`) and uploads them; the kernel
//! runs the recursion on them in place; only the test points' mean and variance come back.

use kernels_ref::types::{GrfParams, GrfTile};
use wgpu::util::DeviceExt as _;

use super::{Gpu, KernelId, readback};
use crate::error::{Error, Result};

/// Loop iterations one invocation may run per dispatch: under llvmpipe's 65 535 (see the shader).
const LOOP_BUDGET: u64 = 60_000;

/// Training points per tile the kernel can take (`GRF_MAX_TRAIN` in shaders/grf_update.wgsl).
pub const GRF_MAX_TRAIN: u32 = 1536;

/// [`kernels_ref::grf_update`] on the GPU (f64, needs `SHADER_F64`): same inputs, same outputs
/// (test slots of `mean` and `var`). Tiles must be stored in point order (each tile's `point0` after
/// the previous tile's points); `scratch0` is ignored (batches get their own scratch layout).
pub fn grf_update_gpu(
    gpu: &'static Gpu,
    p: &GrfParams,
    tiles: &[GrfTile],
    points: &[[f32; 2]],
    obs: &[[f32; 2]],
    mean: &mut [f32],
    var: &mut [f32],
) -> Result<()> {
    gpu.try_kernel(KernelId::GrfUpdate)?;
    // f64 words per binding.
    let cap = gpu.max_binding_words() / 2;
    let tiles = &tiles[..(p.n_tiles as usize).min(tiles.len())];
    let mut start = 0;
    while start < tiles.len() {
        // Grow the batch while its scratch and its points fit one binding each.
        let (mut end, mut scratch, first) = (start, 0u64, tiles[start].point0 as u64);
        while end < tiles.len() {
            let t = &tiles[end];
            if t.n_train > GRF_MAX_TRAIN {
                return Err(Error::Param(format!(
                    "grf: a local map has {} training points, the GPU kernel takes {GRF_MAX_TRAIN}",
                    t.n_train
                )));
            }
            let s = t.n_train as u64 * t.n_points as u64;
            let pts = (t.point0 + t.n_points) as u64 - first;
            if end > start && (scratch + s > cap || 2 * pts > cap) {
                break;
            }
            if s > cap {
                return Err(Error::Param(format!(
                    "grf: one local map needs {s} scratch values, more than one binding holds ({cap})"
                )));
            }
            scratch += s;
            end += 1;
        }
        run_batch(gpu, p, &tiles[start..end], points, obs, mean, var)?;
        start = end;
    }
    Ok(())
}

fn run_batch(
    gpu: &'static Gpu,
    p: &GrfParams,
    tiles: &[GrfTile],
    points: &[[f32; 2]],
    obs: &[[f32; 2]],
    mean: &mut [f32],
    var: &mut [f32],
) -> Result<()> {
    use rayon::prelude::*;
    let device = &gpu.device;
    let first = tiles[0].point0 as usize;
    let last = tiles
        .last()
        .map_or(first, |t| (t.point0 + t.n_points) as usize);
    let n_points = last - first;
    let mut scratch0 = 0u32;
    let local: Vec<GrfTile> = tiles
        .iter()
        .map(|t| {
            let l = GrfTile {
                point0: t.point0 - first as u32,
                scratch0,
                ..*t
            };
            scratch0 += t.n_train * t.n_points;
            l
        })
        .collect();
    let params = GrfParams {
        n_tiles: tiles.len() as u32,
        ..*p
    };
    // The priors, computed on the host exactly as the reference does.
    let priors: Vec<(Vec<f64>, Vec<f64>)> = tiles
        .par_iter()
        .map(|t| kernels_ref::grf_update::grf_prior(p, t, points))
        .collect();
    let mut scratch = Vec::with_capacity(scratch0 as usize);
    let mut var0 = vec![0.0f64; n_points];
    for (t, (r, v)) in tiles.iter().zip(&priors) {
        scratch.extend_from_slice(r);
        let a = t.point0 as usize - first;
        var0[a..a + v.len()].copy_from_slice(v);
    }
    drop(priors);
    // obs is indexed like points; only training slots are meaningful, the rest are zeros.
    let mut obs_b = vec![[0.0f64; 2]; n_points];
    for t in tiles {
        let a = t.point0 as usize;
        for i in 0..t.n_train as usize {
            obs_b[a - first + i] = [obs[a + i][0] as f64, obs[a + i][1] as f64];
        }
    }
    let mean0 = vec![p.mu0 as f64; n_points];
    let init = |label: &str, bytes: &[u8], usage: wgpu::BufferUsages| {
        device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some(label),
            contents: bytes,
            usage,
        })
    };
    use wgpu::BufferUsages as U;
    let tiles_b = init(
        "fieldmap.grf.tiles",
        bytemuck::cast_slice(&local),
        U::STORAGE,
    );
    let obs_buf = init("fieldmap.grf.obs", bytemuck::cast_slice(&obs_b), U::STORAGE);
    let scratch_b = init(
        "fieldmap.grf.scratch",
        bytemuck::cast_slice(if scratch.is_empty() {
            &[0.0f64][..]
        } else {
            &scratch
        }),
        U::STORAGE,
    );
    drop(scratch);
    let mean_b = init(
        "fieldmap.grf.mean",
        bytemuck::cast_slice(&mean0),
        U::STORAGE | U::COPY_SRC,
    );
    let var_b = init(
        "fieldmap.grf.var",
        bytemuck::cast_slice(&var0),
        U::STORAGE | U::COPY_SRC,
    );
    let kernel = gpu.try_kernel(KernelId::GrfUpdate)?;
    // Chunks of observation steps, each within the loop budget of one invocation (see the shader).
    let m_max = tiles.iter().map(|t| t.n_train).max().unwrap_or(0) as u64;
    let n_max = tiles.iter().map(|t| t.n_points).max().unwrap_or(0) as u64;
    let wg = kernel.info.workgroup_size[0] as u64;
    let per_step = (m_max * n_max).div_ceil(wg) + n_max.div_ceil(wg) + m_max.div_ceil(wg) + 1;
    if per_step > LOOP_BUDGET {
        return Err(Error::Param(format!(
            "grf: a local map of {m_max} observations and {n_max} points exceeds one GPU step's \
             loop budget; use a smaller --grf-tile or --query-resolution"
        )));
    }
    let steps = (LOOP_BUDGET / per_step).max(1) as u32;
    let mut enc = device.create_command_encoder(&wgpu::CommandEncoderDescriptor {
        label: Some("fieldmap.grf"),
    });
    let mut k0 = 0u32;
    while k0 < m_max as u32 {
        let chunk = GrfParams {
            k0,
            k1: k0.saturating_add(steps),
            ..params
        };
        let params_b = init(
            "fieldmap.grf.params",
            bytemuck::bytes_of(&chunk),
            U::UNIFORM,
        );
        let bg = kernel.bind(
            device,
            &[&params_b, &tiles_b, &obs_buf, &scratch_b, &mean_b, &var_b],
        );
        let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some("fieldmap.grf_update"),
            timestamp_writes: None,
        });
        pass.set_pipeline(&kernel.pipeline);
        pass.set_bind_group(0, &bg, &[]);
        let groups = kernel.workgroups_for(tiles.len() as u32 * kernel.info.workgroup_size[0]);
        pass.dispatch_workgroups(groups.0, groups.1, 1);
        drop(pass);
        k0 = chunk.k1;
    }
    gpu.queue.submit([enc.finish()]);
    let bytes = 8 * n_points as u64;
    let m = readback::read_bytes(device, &gpu.queue, &mean_b, bytes)?;
    let v = readback::read_bytes(device, &gpu.queue, &var_b, bytes)?;
    let (m, v): (Vec<f64>, Vec<f64>) = (
        bytemuck::pod_collect_to_vec(&m),
        bytemuck::pod_collect_to_vec(&v),
    );
    for t in tiles {
        for j in (t.point0 + t.n_train) as usize..(t.point0 + t.n_points) as usize {
            mean[j] = m[j - first] as f32;
            var[j] = v[j - first].max(0.0) as f32;
        }
    }
    Ok(())
}
