//! Build step: preprocess and naga-validate every `shaders/*.wgsl`, so a WGSL error fails `cargo build`
//! with the file and span, and generate `$OUT_DIR/kernels.rs`: one table of kernels (name, source,
//! workgroup size, reflected bindings) from which the GPU module builds every pipeline in one loop.
//!
//! Preprocessing is one directive: a line `#import name` appends `shaders/shared/name.wgsl` to the
//! kernel (once per kernel). That is the whole module system; it keeps shared structs in one place.

use std::collections::BTreeSet;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

fn main() {
    let root =
        PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").expect("cargo sets CARGO_MANIFEST_DIR"));
    let shader_dir = root.join("shaders");
    println!("cargo:rerun-if-changed=shaders");
    let mut entries: Vec<PathBuf> = std::fs::read_dir(&shader_dir)
        .expect("shaders/ exists")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "wgsl"))
        .collect();
    entries.sort();

    let mut errors = Vec::new();
    let mut table = String::new();
    let mut ids = String::new();
    for path in &entries {
        println!("cargo:rerun-if-changed={}", path.display());
        let name = path.file_stem().unwrap().to_string_lossy().to_string();
        let display = format!("shaders/{name}.wgsl");
        let source = match preprocess(path, &shader_dir.join("shared"), &mut BTreeSet::new()) {
            Ok(s) => s,
            Err(e) => {
                errors.push(format!("{display}: {e}"));
                continue;
            }
        };
        let module = match naga::front::wgsl::parse_str(&source) {
            Ok(m) => m,
            Err(e) => {
                errors.push(e.emit_to_string_with_path(&source, &display));
                continue;
            }
        };
        let mut validator = naga::valid::Validator::new(
            naga::valid::ValidationFlags::all(),
            naga::valid::Capabilities::all(),
        );
        if let Err(e) = validator.validate(&module) {
            errors.push(e.emit_to_string_with_path(&source, &display));
            continue;
        }
        let Some(ep) = module.entry_points.iter().find(|ep| ep.name == "main") else {
            errors.push(format!("{display}: no entry point named `main`"));
            continue;
        };
        // Reflect bindings of group 0, sorted by binding index.
        let mut bindings = Vec::new();
        for (_, var) in module.global_variables.iter() {
            let Some(rb) = &var.binding else { continue };
            if rb.group != 0 {
                errors.push(format!("{display}: only @group(0) is supported"));
            }
            let kind = match var.space {
                naga::AddressSpace::Uniform => "Uniform",
                naga::AddressSpace::Storage { access }
                    if access.contains(naga::StorageAccess::STORE) =>
                {
                    "Storage"
                }
                naga::AddressSpace::Storage { .. } => "StorageRead",
                other => {
                    errors.push(format!("{display}: unsupported address space {other:?}"));
                    continue;
                }
            };
            let ty = &module.types[var.ty].inner;
            // Runtime-sized arrays report the stride of one element; everything else its full size.
            let size = match ty {
                naga::TypeInner::Array {
                    stride,
                    size: naga::ArraySize::Dynamic,
                    ..
                } => *stride,
                other => other.size(module.to_ctx()),
            };
            let label = var.name.clone().unwrap_or_default();
            bindings.push((rb.binding, kind, size, label));
        }
        bindings.sort();
        let mut b = String::new();
        for (i, (binding, kind, size, label)) in bindings.iter().enumerate() {
            if *binding as usize != i {
                errors.push(format!("{display}: bindings must be 0..n without gaps"));
            }
            write!(
                b,
                "Binding {{ kind: BindKind::{kind}, size: {size}, name: {label:?} }}, "
            )
            .unwrap();
        }
        let [x, y, z] = ep.workgroup_size;
        // Kernels with f64 arithmetic need the device feature SHADER_F64.
        let needs_f64 = module
            .types
            .iter()
            .any(|(_, t)| matches!(t.inner, naga::TypeInner::Scalar(s) if s == naga::Scalar::F64));
        writeln!(
            table,
            "    KernelInfo {{ name: {name:?}, wgsl: {source:?}, workgroup_size: [{x}, {y}, {z}], bindings: &[{b}], needs_f64: {needs_f64} }},"
        )
        .unwrap();
        writeln!(ids, "    /// `shaders/{name}.wgsl`\n    {},", camel(&name)).unwrap();
    }
    if !errors.is_empty() {
        for e in &errors {
            for line in e.lines() {
                println!("cargo:warning={line}");
            }
        }
        panic!(
            "{} shader(s) failed validation:\n{}",
            errors.len(),
            errors.join("\n")
        );
    }
    let out = format!(
        "/// Every kernel of `shaders/`, in file-name order; index with [`KernelId`].\n\
         pub const KERNELS: &[KernelInfo] = &[\n{table}];\n\n\
         /// One id per kernel, in the order of [`KERNELS`].\n\
         #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]\n\
         pub enum KernelId {{\n{ids}}}\n"
    );
    let dest = Path::new(&std::env::var("OUT_DIR").expect("cargo sets OUT_DIR")).join("kernels.rs");
    std::fs::write(dest, out).expect("write kernels.rs");
}

fn preprocess(path: &Path, shared: &Path, seen: &mut BTreeSet<String>) -> Result<String, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    // WGSL module-scope declarations may come in any order, so imports are appended *after* the
    // file: the kernel's own lines keep their numbers and naga's spans point at the right line.
    let mut out = String::new();
    let mut appended = String::new();
    for (n, line) in text.lines().enumerate() {
        if let Some(name) = line.trim().strip_prefix("#import ") {
            let name = name.trim().to_string();
            if seen.insert(name.clone()) {
                let p = shared.join(format!("{name}.wgsl"));
                println!("cargo:rerun-if-changed={}", p.display());
                let sub = preprocess(&p, shared, seen)
                    .map_err(|e| format!("line {}: #import {name}: {e}", n + 1))?;
                appended.push_str(&format!(
                    "\n// ---- #import {name} (shaders/shared/{name}.wgsl) ----\n"
                ));
                appended.push_str(&sub);
            }
            out.push_str("// (imported below)\n");
        } else {
            out.push_str(line);
            out.push('\n');
        }
    }
    out.push_str(&appended);
    Ok(out)
}

fn camel(s: &str) -> String {
    s.split('_')
        .map(|w| {
            let mut c = w.chars();
            c.next()
                .map(|f| f.to_ascii_uppercase().to_string() + c.as_str())
                .unwrap_or_default()
        })
        .collect()
}
