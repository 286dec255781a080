//! Buffer, binding and dispatch helpers shared by the GPU MRF solvers ([`super`], [`super::mg`])
//! and the one-shot kernels of the parity tests ([`super::once`]).

use std::num::NonZeroU64;

use kernels_ref::types::MrfParams;
use wgpu::util::DeviceExt as _;

use super::STORAGE;
use crate::gpu::{Gpu, KernelId};

pub(super) fn storage_init(device: &wgpu::Device, label: &str, data: &[f32]) -> wgpu::Buffer {
    device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some(label),
        contents: bytemuck::cast_slice(data),
        usage: STORAGE,
    })
}

pub(super) fn storage_zeroed(device: &wgpu::Device, label: &str, bytes: u64) -> wgpu::Buffer {
    // wgpu zero-initialises new buffers.
    device.create_buffer(&wgpu::BufferDescriptor {
        label: Some(label),
        size: bytes.max(4).next_multiple_of(4),
        usage: STORAGE,
        mapped_at_creation: false,
    })
}

pub(super) fn uniform<T: bytemuck::Pod>(
    device: &wgpu::Device,
    label: &str,
    value: &T,
) -> wgpu::Buffer {
    device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some(label),
        contents: bytemuck::bytes_of(value),
        usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
    })
}

/// A bind group of kernel `id` from explicit resources (buffer ranges for the partial sums).
pub(super) fn bind(
    gpu: &Gpu,
    id: KernelId,
    resources: &[wgpu::BindingResource<'_>],
) -> wgpu::BindGroup {
    gpu.kernel(id).bind_resources(&gpu.device, resources)
}

pub(super) fn range(buffer: &wgpu::Buffer, offset: u64, bytes: u64) -> wgpu::BindingResource<'_> {
    wgpu::BindingResource::Buffer(wgpu::BufferBinding {
        buffer,
        offset,
        size: NonZeroU64::new(bytes),
    })
}

pub(super) fn dispatch(
    pass: &mut wgpu::ComputePass<'_>,
    gpu: &Gpu,
    id: KernelId,
    bg: &wgpu::BindGroup,
    groups: (u32, u32),
) {
    pass.set_pipeline(&gpu.kernel(id).pipeline);
    pass.set_bind_group(0, bg, &[]);
    pass.dispatch_workgroups(groups.0, groups.1, 1);
}

pub(super) fn begin<'e>(enc: &'e mut wgpu::CommandEncoder, label: &str) -> wgpu::ComputePass<'e> {
    enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
        label: Some(label),
        timestamp_writes: None,
    })
}

/// Invocations of `mrf_sweep` for `colour` on a band: the cells of that colour (as in the shader).
pub(super) fn colour_cells(p: &MrfParams) -> u32 {
    let c0 = p.colour & 1;
    let k0 = ((p.colour >> 1) + p.row0) & 1;
    let nc = (p.width + 1 - c0) / 2;
    let nr = if p.rows > k0 {
        (p.rows + 1 - k0) / 2
    } else {
        0
    };
    nc * nr
}

pub(super) fn f32s(bytes: &[u8]) -> Vec<f32> {
    bytemuck::pod_collect_to_vec(bytes)
}
