//! `grf_update` on the GPU: local maps (tiles) in batches that fit one storage binding each, one
//! workgroup per tile, the recursion's working rows resident in a scratch buffer; only the test
//! points' mean and variance come back.

use kernels_ref::types::{GrfParams, GrfTile};
use wgpu::util::DeviceExt as _;

use super::{Gpu, KernelId, readback};
use crate::error::{Error, Result};

/// Training points per tile the kernel can take (`GRF_MAX_TRAIN` in shaders/grf_update.wgsl).
pub const GRF_MAX_TRAIN: u32 = 2048;

/// [`kernels_ref::grf_update`] on the GPU, in f32: same inputs, same outputs (test slots of `mean`
/// and `var`). Tiles must be stored in point order (each tile's `point0` after the previous tile's
/// points); `scratch0` is ignored (batches get their own scratch layout).
pub fn grf_update_gpu(
    gpu: &'static Gpu,
    p: &GrfParams,
    tiles: &[GrfTile],
    points: &[[f32; 2]],
    obs: &[[f32; 2]],
    mean: &mut [f32],
    var: &mut [f32],
) -> Result<()> {
    let cap = gpu.max_binding_words();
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
    let device = &gpu.device;
    let first = tiles[0].point0 as usize;
    let last = tiles.last().map_or(first, |t| (t.point0 + t.n_points) as usize);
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
    let n_points = last - first;
    // obs is indexed like points; only training slots are meaningful, the rest are zeros.
    let mut obs_b = vec![[0.0f32; 2]; n_points];
    for t in tiles {
        let a = t.point0 as usize;
        obs_b[a - first..a - first + t.n_train as usize]
            .copy_from_slice(&obs[a..a + t.n_train as usize]);
    }
    let storage = |label: &str, bytes: &[u8]| {
        device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some(label),
            contents: bytes,
            usage: wgpu::BufferUsages::STORAGE,
        })
    };
    let params_b = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some("fieldmap.grf.params"),
        contents: bytemuck::bytes_of(&params),
        usage: wgpu::BufferUsages::UNIFORM,
    });
    let tiles_b = storage("fieldmap.grf.tiles", bytemuck::cast_slice(&local));
    let points_b = storage(
        "fieldmap.grf.points",
        bytemuck::cast_slice(&points[first..last]),
    );
    let obs_buf = storage("fieldmap.grf.obs", bytemuck::cast_slice(&obs_b));
    let rw = |label: &str, words: u64| {
        device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: words.max(1) * 4,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        })
    };
    let scratch_b = rw("fieldmap.grf.scratch", scratch0 as u64);
    let mean_b = rw("fieldmap.grf.mean", n_points as u64);
    let var_b = rw("fieldmap.grf.var", n_points as u64);
    let kernel = gpu.kernel(KernelId::GrfUpdate);
    let bg = kernel.bind(
        device,
        &[
            &params_b, &tiles_b, &points_b, &obs_buf, &scratch_b, &mean_b, &var_b,
        ],
    );
    let mut enc = device.create_command_encoder(&wgpu::CommandEncoderDescriptor {
        label: Some("fieldmap.grf"),
    });
    {
        let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some("fieldmap.grf_update"),
            timestamp_writes: None,
        });
        pass.set_pipeline(&kernel.pipeline);
        pass.set_bind_group(0, &bg, &[]);
        let groups = kernel.workgroups_for(tiles.len() as u32 * kernel.info.workgroup_size[0]);
        pass.dispatch_workgroups(groups.0, groups.1, 1);
    }
    gpu.queue.submit([enc.finish()]);
    let bytes = 4 * n_points as u64;
    let m = readback::read_bytes(device, &gpu.queue, &mean_b, bytes)?;
    let v = readback::read_bytes(device, &gpu.queue, &var_b, bytes)?;
    let (m, v): (Vec<f32>, Vec<f32>) = (
        bytemuck::pod_collect_to_vec(&m),
        bytemuck::pod_collect_to_vec(&v),
    );
    for t in tiles {
        let a = (t.point0 + t.n_train) as usize;
        let b = (t.point0 + t.n_points) as usize;
        mean[a..b].copy_from_slice(&m[a - first..b - first]);
        var[a..b].copy_from_slice(&v[a - first..b - first]);
    }
    Ok(())
}
