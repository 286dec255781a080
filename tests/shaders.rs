//! The kernel table: every shader has a CPU reference of the same name, and the Rust mirrors of WGSL
//! structs have the sizes naga reflects (a drifted field would corrupt every dispatch silently).

use fieldmap::gpu::kernels::{BindKind, KERNELS};

#[test]
fn every_shader_has_a_reference_of_the_same_name() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut on_disk: Vec<String> = std::fs::read_dir(root.join("shaders"))
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "wgsl"))
        .map(|p| p.file_stem().unwrap().to_string_lossy().into_owned())
        .collect();
    on_disk.sort();
    let table: Vec<&str> = KERNELS.iter().map(|k| k.name).collect();
    assert_eq!(
        on_disk, table,
        "build.rs must put every shaders/*.wgsl in the table"
    );
    for k in KERNELS {
        let r = root.join("kernels_ref/src").join(format!("{}.rs", k.name));
        assert!(
            r.exists(),
            "shaders/{}.wgsl has no CPU reference {}",
            k.name,
            r.display()
        );
        assert!(k.wgsl.contains("fn main("), "{}: entry point main", k.name);
    }
}

#[test]
fn beam_evidence_bindings_match_rust_structs() {
    let k = KERNELS
        .iter()
        .find(|k| k.name == "beam_evidence")
        .expect("beam_evidence kernel");
    let kinds: Vec<BindKind> = k.bindings.iter().map(|b| b.kind).collect();
    assert_eq!(
        kinds,
        [
            BindKind::Uniform,
            BindKind::StorageRead,
            BindKind::Storage,
            BindKind::Storage
        ],
        "binding kinds"
    );
    assert_eq!(
        k.bindings[0].size as usize,
        size_of::<kernels_ref::types::EvidenceParams>(),
        "EvidenceParams size"
    );
    assert_eq!(
        k.bindings[1].size as usize,
        size_of::<kernels_ref::types::Beam>(),
        "Beam stride"
    );
    assert_eq!(k.bindings[2].size, 4, "hits are u32");
    assert_eq!(
        k.workgroup_size,
        [64, 1, 1],
        "workgroup size the host assumes"
    );
}

#[test]
fn mrf_bindings_match_rust_structs() {
    use kernels_ref::mrf_cg_scalars::{CgParams, CgState};
    use kernels_ref::reduce_sum::{ReduceParams, WG_SIZE};
    use kernels_ref::types::{MgParams, MrfParams};
    let kernel = |name: &str| {
        KERNELS
            .iter()
            .find(|k| k.name == name)
            .unwrap_or_else(|| panic!("{name} kernel"))
    };
    // (kernel, binding, expected size): MrfParams in every stencil kernel, the CG structs, and the
    // f32 / vec2<f32> strides the host uploads.
    let mrf = size_of::<MrfParams>() as u32;
    let checks: &[(&str, usize, u32)] = &[
        ("mrf_sweep", 0, mrf),
        ("mrf_sweep", 3, 4),
        ("mrf_residual", 0, mrf),
        ("mrf_residual", 5, 8),
        ("mrf_apply", 0, mrf),
        ("mrf_apply", 4, 8),
        ("mrf_cg_step", 0, mrf),
        ("mrf_cg_step", 1, size_of::<CgState>() as u32),
        ("mrf_cg_step", 7, 8),
        ("mrf_cg_direction", 0, mrf),
        ("mrf_cg_direction", 1, size_of::<CgState>() as u32),
        ("mrf_cg_scalars", 0, size_of::<CgParams>() as u32),
        ("mrf_cg_scalars", 1, 8),
        ("mrf_cg_scalars", 2, size_of::<CgState>() as u32),
        ("reduce_sum", 0, size_of::<ReduceParams>() as u32),
        ("reduce_sum", 1, 8),
        ("reduce_sum", 2, 8),
        ("mg_restrict", 0, size_of::<MgParams>() as u32),
        ("mg_restrict", 3, 4),
        ("mg_prolong", 0, size_of::<MgParams>() as u32),
        ("mg_coarse_solve", 0, size_of::<MgParams>() as u32),
        ("mg_dot", 0, mrf),
        ("mg_dot", 3, 8),
        ("mg_direction", 0, mrf),
        ("mg_direction", 1, size_of::<CgState>() as u32),
    ];
    for &(name, binding, size) in checks {
        assert_eq!(
            kernel(name).bindings[binding].size,
            size,
            "{name} binding {binding} ({})",
            kernel(name).bindings[binding].name
        );
    }
    assert_eq!(size_of::<MrfParams>(), 32, "MrfParams is 8 words");
    assert_eq!(size_of::<MgParams>(), 32, "MgParams is 8 words");
    assert_eq!(
        kernel("mrf_sweep").bindings[0].kind,
        BindKind::Uniform,
        "params"
    );
    assert_eq!(kernel("mrf_sweep").bindings[3].kind, BindKind::Storage, "x");
    // One partial sum per workgroup: the reducing kernels share the host's workgroup size.
    for name in [
        "mrf_residual",
        "mrf_apply",
        "mrf_cg_step",
        "mrf_cg_direction",
        "mrf_sweep",
        "reduce_sum",
    ] {
        assert_eq!(
            kernel(name).workgroup_size,
            [WG_SIZE as u32, 1, 1],
            "{name} workgroup size"
        );
    }
    assert_eq!(kernel("mrf_cg_scalars").workgroup_size, [1, 1, 1]);
}

#[test]
fn hmm_bindings_match_rust_structs() {
    use kernels_ref::types::{HmmCell, HmmParams};
    let k = KERNELS
        .iter()
        .find(|k| k.name == "hmm_em")
        .expect("hmm_em kernel");
    assert_eq!(
        k.bindings[0].size,
        size_of::<HmmParams>() as u32,
        "HmmParams"
    );
    assert_eq!(
        k.bindings[2].size,
        size_of::<HmmCell>() as u32,
        "HmmCell stride"
    );
    assert_eq!(k.bindings[3].size, 4, "active counters are u32");
}
