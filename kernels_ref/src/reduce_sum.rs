//! CPU reference of `shaders/reduce_sum.wgsl`: one level of the GPU reduction of partial sums,
//! `out[g] = Σ in[g·256 .. g·256 + 256)` over pairs of sums, in the summation order of
//! `shaders/shared/reduce.wgsl` ([`workgroup_sum`]); the GPU runs it level after level until one
//! value remains. In f64 (the oracle); the GPU sums in f32.

use bytemuck::{Pod, Zeroable};

/// Invocations per workgroup of every reducing kernel (`WG_SIZE` of `shaders/shared/reduce.wgsl`):
/// one partial per 256 cells or inputs.
pub const WG_SIZE: usize = 256;

/// Per-dispatch parameters of `reduce_sum`. Keep in sync with `struct ReduceParams` in
/// `shaders/reduce_sum.wgsl` (16 bytes: a uniform struct).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Pod, Zeroable)]
pub struct ReduceParams {
    /// Valid inputs; inputs at or past `n` count as zero.
    pub n: u32,
    /// Padding (uniform structs are 16-byte multiples).
    pub pad0: u32,
    /// Padding.
    pub pad1: u32,
    /// Padding.
    pub pad2: u32,
}

/// Lanes of the first stage of `workgroup_sum` (`WG_LANES` of `shaders/shared/reduce.wgsl`).
pub const WG_LANES: usize = 16;

/// `workgroup_sum` of `shaders/shared/reduce.wgsl` over one workgroup's `WG_SIZE` values, in its
/// order: lane `l < 16` sums `v[l], v[l + 16], …, v[l + 240]`, then lane 0 sums the 16 lane sums.
pub fn workgroup_sum(v: &[[f64; 2]; WG_SIZE]) -> [f64; 2] {
    let mut lanes = [[0.0; 2]; WG_LANES];
    for (l, lane) in lanes.iter_mut().enumerate() {
        for j in 0..WG_SIZE / WG_LANES {
            let x = v[l + WG_LANES * j];
            lane[0] += x[0];
            lane[1] += x[1];
        }
    }
    lanes
        .iter()
        .fold([0.0; 2], |t, l| [t[0] + l[0], t[1] + l[1]])
}

/// One level: `output[g]` = sum of `input[g·WG_SIZE ..][..WG_SIZE]` (entries at or past `params.n`
/// as zero) for every `g < output.len()` (the workgroups dispatched).
pub fn reduce_sum(params: &ReduceParams, input: &[[f64; 2]], output: &mut [[f64; 2]]) {
    let n = params.n as usize;
    assert!(input.len() >= n, "reduce_sum: input shorter than n");
    for (g, out) in output.iter_mut().enumerate() {
        let mut v = [[0.0; 2]; WG_SIZE];
        for (l, slot) in v.iter_mut().enumerate() {
            let i = g * WG_SIZE + l;
            if i < n {
                *slot = input[i];
            }
        }
        *out = workgroup_sum(&v);
    }
}
