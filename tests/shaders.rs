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
