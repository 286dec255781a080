//! `beam_evidence` on the GPU: counters stay resident on the device (one pair of buffers per row
//! band, each within one storage binding), beams stream through in batches, and the counts are read
//! back once at the end.

use kernels_ref::types::{Beam, EvidenceParams};

use super::{Gpu, KernelId, readback};
use crate::error::Result;
use crate::grid::{GridGeometry, RowBand, row_bands};

struct Band {
    band: RowBand,
    hits: wgpu::Buffer,
    misses: wgpu::Buffer,
    params: wgpu::Buffer,
}

/// GPU accumulator of per-cell hit and miss counts.
pub struct GpuEvidence {
    gpu: &'static Gpu,
    geometry: GridGeometry,
    bands: Vec<Band>,
    beams: wgpu::Buffer,
    beam_capacity: u32,
}

/// Iterations after which llvmpipe ends a shader loop silently (measured on lavapipe here: Mesa bounds
/// every loop of its LLVM shaders).
pub const LLVMPIPE_LOOP_LIMIT: u32 = 65_535;

/// Beams per upload: 1 Mi beams = 52 MiB, well inside a 128 MiB binding.
pub const BEAM_BATCH: usize = 1 << 20;

impl GpuEvidence {
    /// Counters for the rows `window` of `geometry` (beams are prepared against the whole grid), cut
    /// into row bands of at most `max_tile_cells` cells (capped by the device's binding size: 32 Mi
    /// cells on lavapipe's 128 MiB).
    pub fn new(
        gpu: &'static Gpu,
        geometry: GridGeometry,
        window: RowBand,
        max_tile_cells: Option<u64>,
    ) -> Result<Self> {
        let geometry = geometry.rows(window);
        let cap = gpu.max_binding_words();
        let tile = max_tile_cells
            .map_or(cap, |m| m.min(cap))
            .max(geometry.width as u64);
        let device = &gpu.device;
        let bands = row_bands(&geometry, tile)
            .into_iter()
            .map(|band| RowBand {
                row0: band.row0 + window.row0,
                rows: band.rows,
            })
            .map(|band| {
                let size = (band.rows as u64 * geometry.width as u64 * 4).max(4);
                let counter = |name: &str| {
                    device.create_buffer(&wgpu::BufferDescriptor {
                        label: Some(name),
                        size,
                        usage: wgpu::BufferUsages::STORAGE
                            | wgpu::BufferUsages::COPY_SRC
                            | wgpu::BufferUsages::COPY_DST,
                        // New buffers are zero-initialised by wgpu.
                        mapped_at_creation: false,
                    })
                };
                let params = device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("fieldmap.beam_evidence.params"),
                    size: std::mem::size_of::<EvidenceParams>() as u64,
                    usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                });
                Band {
                    band,
                    hits: counter("fieldmap.hits"),
                    misses: counter("fieldmap.misses"),
                    params,
                }
            })
            .collect();
        let beam_capacity = BEAM_BATCH as u32;
        let beams = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("fieldmap.beams"),
            size: beam_capacity as u64 * std::mem::size_of::<Beam>() as u64,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        Ok(GpuEvidence {
            gpu,
            geometry,
            bands,
            beams,
            beam_capacity,
        })
    }

    /// The grid the counters cover (the window's rows).
    pub fn geometry(&self) -> GridGeometry {
        self.geometry
    }

    /// Number of row bands (tiles) the grid was cut into.
    pub fn tiles(&self) -> usize {
        self.bands.len()
    }

    /// Count the cells of `beams`; blocks until the GPU has consumed them (the beam buffer is reused).
    pub fn add(&mut self, beams: &[Beam]) -> Result<()> {
        // llvmpipe (lavapipe) stops any shader loop after 65 535 iterations; the traversal loop runs
        // once per cell of a beam, so longer beams would be cut short silently there.
        if self.gpu.info.device_type == wgpu::DeviceType::Cpu
            && let Some(b) = beams.iter().find(|b| b.n_cells > LLVMPIPE_LOOP_LIMIT)
        {
            return Err(crate::Error::Param(format!(
                "a beam crosses up to {} cells, more than lavapipe's shader loop limit of \
                 {LLVMPIPE_LOOP_LIMIT}: use --backend cpu (or a coarser --resolution) on this adapter",
                b.n_cells
            )));
        }
        let kernel = self.gpu.kernel(KernelId::BeamEvidence);
        let (device, queue) = (&self.gpu.device, &self.gpu.queue);
        for chunk in beams.chunks(self.beam_capacity as usize) {
            queue.write_buffer(&self.beams, 0, bytemuck::cast_slice(chunk));
            let mut enc = device.create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("fieldmap.evidence"),
            });
            let groups = kernel.workgroups_for(chunk.len() as u32);
            let mut bind_groups = Vec::with_capacity(self.bands.len());
            for b in &self.bands {
                let p = EvidenceParams {
                    width: self.geometry.width,
                    row0: b.band.row0,
                    rows: b.band.rows,
                    n_beams: chunk.len() as u32,
                };
                queue.write_buffer(&b.params, 0, bytemuck::bytes_of(&p));
                bind_groups
                    .push(kernel.bind(device, &[&b.params, &self.beams, &b.hits, &b.misses]));
            }
            {
                let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some("fieldmap.beam_evidence"),
                    timestamp_writes: None,
                });
                pass.set_pipeline(&kernel.pipeline);
                for bg in &bind_groups {
                    pass.set_bind_group(0, bg, &[]);
                    pass.dispatch_workgroups(groups.0, groups.1, 1);
                }
            }
            queue.submit([enc.finish()]);
            // The next chunk overwrites the beam buffer: wait so the queue never holds two batches.
            readback::wait(device)?;
        }
        Ok(())
    }

    /// Read the counters back: `(hits, misses)` over the window, its row 0 first (south).
    pub fn finish(self) -> Result<(Vec<u32>, Vec<u32>)> {
        let n = self.geometry.len();
        let (mut hits, mut misses) = (Vec::with_capacity(n), Vec::with_capacity(n));
        for b in &self.bands {
            let bytes = b.band.rows as u64 * self.geometry.width as u64 * 4;
            let h = readback::read_bytes(&self.gpu.device, &self.gpu.queue, &b.hits, bytes)?;
            let m = readback::read_bytes(&self.gpu.device, &self.gpu.queue, &b.misses, bytes)?;
            hits.extend(bytemuck::pod_collect_to_vec::<u8, u32>(&h));
            misses.extend(bytemuck::pod_collect_to_vec::<u8, u32>(&m));
        }
        Ok((hits, misses))
    }
}
