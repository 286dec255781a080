//! The GPU backend: one wgpu device per process, made once ([`Gpu::shared`]), the kernel table that
//! `build.rs` generated from `shaders/`, and the evidence pipeline on top of it.
//!
//! Only this module touches wgpu; all `map_async`/`poll` calls live in [`readback`], so an upgrade of
//! the pinned wgpu (30) touches few lines.

pub mod evidence;
pub mod grf;
pub mod hmm;
pub mod hmm_mrf;
pub mod kernels;
pub mod mrf;
pub mod readback;

use std::sync::OnceLock;

use crate::error::{Error, Result};
pub use kernels::{Kernel, KernelId};

/// What to tell a user who asked for the GPU and has none.
pub const NO_ADAPTER_FIX: &str = "install a Vulkan driver (Debian/Ubuntu: `apt-get install mesa-vulkan-drivers \
libvulkan1` gives lavapipe, a software Vulkan; on a GPU machine, the vendor's driver), keep WGPU_BACKEND unset or \
`vulkan`, check with `fieldmap info`, or run with `--backend cpu`";

/// The process-wide GPU context: adapter, device, queue, and one compiled pipeline per kernel.
pub struct Gpu {
    /// The adapter the device was made from.
    pub adapter: wgpu::Adapter,
    /// The device.
    pub device: wgpu::Device,
    /// Its queue.
    pub queue: wgpu::Queue,
    /// Adapter name, backend, driver: reported in every GPU number.
    pub info: wgpu::AdapterInfo,
    /// Limits granted to the device (the adapter's own: we ask for the largest bindings it has).
    pub limits: wgpu::Limits,
    kernels: Vec<Option<Kernel>>,
}

static SHARED: OnceLock<std::result::Result<Gpu, String>> = OnceLock::new();

impl Gpu {
    /// The process's GPU, created on first use. `WGPU_ADAPTER_NAME` (substring, case-insensitive)
    /// picks an adapter when several exist; `WGPU_BACKEND` is honoured by wgpu itself.
    pub fn shared() -> Result<&'static Gpu> {
        SHARED
            .get_or_init(|| {
                // Keep the reason only: the error is rebuilt below, and its prefix must not repeat.
                pollster::block_on(Gpu::create()).map_err(|e| match e {
                    Error::NoAdapter(why) => why,
                    other => other.to_string(),
                })
            })
            .as_ref()
            .map_err(|e| Error::NoAdapter(e.clone()))
    }

    /// A short description: "llvmpipe (LLVM 15.0.6, 256 bits) (Vulkan, Cpu)".
    pub fn describe(&self) -> String {
        describe(&self.info)
    }

    /// The compiled kernel `id` (an f32 kernel: every device has them; see [`Gpu::try_kernel`]).
    pub fn kernel(&self, id: KernelId) -> &Kernel {
        self.kernels[id as usize]
            .as_ref()
            .expect("f32 kernels are compiled on every device")
    }

    /// The compiled kernel `id`, or an error naming the missing device feature (f64 kernels).
    pub fn try_kernel(&self, id: KernelId) -> Result<&Kernel> {
        self.kernels[id as usize].as_ref().ok_or_else(|| {
            Error::Gpu(format!(
                "{}: kernel {id:?} needs f64 shaders (SHADER_F64), which this adapter lacks; \
                 use --backend cpu",
                self.describe()
            ))
        })
    }

    /// The largest number of u32 counters one storage binding may hold on this device.
    pub fn max_binding_words(&self) -> u64 {
        self.limits
            .max_storage_buffer_binding_size
            .min(self.limits.max_buffer_size)
            / 4
    }

    async fn create() -> Result<Gpu> {
        let instance =
            wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle().with_env());
        let backends = wgpu::Backends::from_env().unwrap_or(wgpu::Backends::all());
        let adapters = instance.enumerate_adapters(backends).await;
        if adapters.is_empty() {
            return Err(Error::NoAdapter(format!(
                "wgpu found no adapter; {NO_ADAPTER_FIX}"
            )));
        }
        let wanted = std::env::var("WGPU_ADAPTER_NAME")
            .ok()
            .map(|s| s.to_lowercase());
        let mut candidates: Vec<wgpu::Adapter> = adapters
            .into_iter()
            .filter(|a| {
                wanted
                    .as_ref()
                    .is_none_or(|w| a.get_info().name.to_lowercase().contains(w))
            })
            .filter(|a| {
                a.get_downlevel_capabilities()
                    .flags
                    .contains(wgpu::DownlevelFlags::COMPUTE_SHADERS)
            })
            .collect();
        // Prefer real GPUs over software ones.
        candidates.sort_by_key(|a| match a.get_info().device_type {
            wgpu::DeviceType::DiscreteGpu => 0,
            wgpu::DeviceType::IntegratedGpu => 1,
            wgpu::DeviceType::VirtualGpu => 2,
            wgpu::DeviceType::Cpu => 3,
            wgpu::DeviceType::Other => 4,
        });
        let Some(adapter) = candidates.into_iter().next() else {
            return Err(Error::NoAdapter(format!(
                "no adapter with compute shaders{}; {NO_ADAPTER_FIX}",
                wanted
                    .map(|w| format!(" matching WGPU_ADAPTER_NAME={w:?}"))
                    .unwrap_or_default()
            )));
        };
        let info = adapter.get_info();
        let limits = adapter.limits();
        let (device, queue) = adapter
            .request_device(&wgpu::DeviceDescriptor {
                label: Some("fieldmap"),
                // f64 only where the adapter has it: the GRF kernel needs it, the others do not.
                required_features: adapter.features() & wgpu::Features::SHADER_F64,
                required_limits: limits.clone(),
                experimental_features: wgpu::ExperimentalFeatures::disabled(),
                memory_hints: wgpu::MemoryHints::Performance,
                trace: wgpu::Trace::Off,
            })
            .await
            .map_err(|e| {
                Error::NoAdapter(format!("{}: request_device failed: {e}", describe(&info)))
            })?;
        let kernels = kernels::build_all(&device).await?;
        Ok(Gpu {
            adapter,
            device,
            queue,
            info,
            limits,
            kernels,
        })
    }
}

/// "name (backend, device type)".
pub fn describe(info: &wgpu::AdapterInfo) -> String {
    format!("{} ({:?}, {:?})", info.name, info.backend, info.device_type)
}

/// Every adapter wgpu can see, with its limits and features, for `fieldmap info`.
pub fn list_adapters() -> Vec<(wgpu::AdapterInfo, wgpu::Limits, wgpu::Features)> {
    let instance =
        wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle().with_env());
    let backends = wgpu::Backends::from_env().unwrap_or(wgpu::Backends::all());
    pollster::block_on(instance.enumerate_adapters(backends))
        .into_iter()
        .map(|a| (a.get_info(), a.limits(), a.features()))
        .collect()
}
