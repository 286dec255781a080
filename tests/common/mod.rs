//! Helpers shared by the integration tests: the GPU (never skipped silently), seeded inputs, data paths.

use std::path::PathBuf;

use fieldmap::gpu::Gpu;

/// The process's GPU. No adapter is a test *failure* naming the fix, never a silent skip; and the
/// adapter must be Vulkan (wgpu falls back to GL without f64 or subgroups when Vulkan cannot load).
pub(crate) fn gpu() -> &'static Gpu {
    let g = match Gpu::shared() {
        Ok(g) => g,
        Err(e) => panic!(
            "GPU tests need a Vulkan adapter: {e}. On Debian: `apt-get install mesa-vulkan-drivers libvulkan1` \
             (lavapipe) and `export WGPU_BACKEND=vulkan`; .ci/run does this."
        ),
    };
    assert_eq!(
        g.info.backend,
        wgpu::Backend::Vulkan,
        "expected the Vulkan backend, got {}",
        g.describe()
    );
    g
}

/// `data/<rel>` in the repository (the public logs, each with its SOURCE.md). Missing data is a failure.
pub(crate) fn data(rel: &str) -> PathBuf {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("data")
        .join(rel);
    assert!(
        p.exists(),
        "test data {} is missing: it belongs in the repository's data/ folder",
        p.display()
    );
    p
}
