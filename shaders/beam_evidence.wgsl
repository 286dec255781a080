// beam_evidence: exact grid traversal (Amanatides–Woo) of each beam; adds one to `hits` or `misses`
// of every cell of the bound tile (row band) that the beam passes through.
// Inputs: params, beams. Outputs: hits, misses (u32 atomics: exact and order-independent).
// Dispatch: one invocation per beam, workgroups of 64, 2-D grid of workgroups for > 65535 groups.
// CPU reference: kernels_ref/src/beam_evidence.rs (keep the loop body line-for-line comparable).

#import beam

const WG_SIZE = 64u;

// Keep in sync with `EvidenceParams` in kernels_ref/src/types.rs.
struct EvidenceParams {
    width: u32,
    row0: u32,
    rows: u32,
    n_beams: u32,
}

@group(0) @binding(0) var<uniform> params: EvidenceParams;
@group(0) @binding(1) var<storage, read> beams: array<Beam>;
@group(0) @binding(2) var<storage, read_write> hits: array<atomic<u32>>;
@group(0) @binding(3) var<storage, read_write> misses: array<atomic<u32>>;

@compute @workgroup_size(WG_SIZE)
fn main(
    @builtin(workgroup_id) wg_id: vec3<u32>,
    @builtin(num_workgroups) n_wg: vec3<u32>,
    @builtin(local_invocation_index) local_ix: u32,
) {
    let beam_ix = (wg_id.y * n_wg.x + wg_id.x) * WG_SIZE + local_ix;
    if beam_ix >= params.n_beams {
        return;
    }
    let b = beams[beam_ix];
    let row0 = i32(params.row0);
    let row_end = i32(params.row0 + params.rows);
    if b.row_max < row0 || b.row_min >= row_end {
        return;
    }
    let width = i32(params.width);
    var cx = b.cell_x;
    var cy = b.cell_y;
    var t_max_x = b.t_max_x;
    var t_max_y = b.t_max_y;
    var t = 0.0;
    for (var i = 0u; i < b.n_cells; i++) {
        let t_next = min(min(t_max_x, t_max_y), b.t_end);
        let r = cy - row0;
        if cx >= 0 && cx < width && r >= 0 && cy < row_end {
            let ix = u32(r * width + cx);
            // Mid-parameter (t + t_next)/2 within α/2 of the reading ⇔ t + t_next > 2z − α.
            if t + t_next > b.t_hit2 {
                atomicAdd(&hits[ix], 1u);
            } else {
                atomicAdd(&misses[ix], 1u);
            }
        }
        if t_next >= b.t_end {
            break;
        }
        if t_max_x < t_max_y {
            cx += b.step_x;
            t = t_max_x;
            t_max_x += b.t_delta_x;
        } else {
            cy += b.step_y;
            t = t_max_y;
            t_max_y += b.t_delta_y;
        }
    }
}
