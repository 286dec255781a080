// The parameters of the multigrid kernels (mg_restrict, mg_prolong, mg_coarse_solve). CPU twin:
// `MgParams` in kernels_ref/src/types.rs (32 bytes), which documents the layouts: a fine row band
// (r: rows × width, x: halo layout) and the whole grid one level down (2×2 aggregates).
struct MgParams {
    width: u32,
    height: u32,
    row0: u32,
    rows: u32,
    coarse_width: u32,
    scale: f32,
    cells: u32,
    pad: u32,
}
