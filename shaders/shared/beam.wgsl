// One beam prepared for exact grid traversal. Keep in sync with `Beam` in kernels_ref/src/types.rs
// (the host computes every field; the kernel only adds and compares f32 values, so it matches the
// CPU reference bit for bit).
struct Beam {
    cell_x: i32,
    cell_y: i32,
    step_x: i32,
    step_y: i32,
    t_max_x: f32,
    t_max_y: f32,
    t_delta_x: f32,
    t_delta_y: f32,
    t_end: f32,
    t_hit2: f32,
    n_cells: u32,
    row_min: i32,
    row_max: i32,
}
