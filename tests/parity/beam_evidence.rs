//! `beam_evidence` (shaders/beam_evidence.wgsl) vs `kernels_ref::beam_evidence`: counts must be
//! identical (tolerance: exact; both only add and compare f32 values prepared once on the host).

use fieldmap::evidence::{Accumulator, Backend};
use fieldmap::grid::GridGeometry;
use kernels_ref::beams::{BeamFrame, BeamModel, prepare_beam};
use kernels_ref::rng::SplitMix64;
use kernels_ref::types::Beam;

use crate::common::gpu;

fn random_beams(n: usize, g: &GridGeometry, seed: u64) -> Vec<Beam> {
    let frame = BeamFrame {
        origin_x: g.origin_x,
        origin_y: g.origin_y,
        resolution: g.resolution,
    };
    let model = BeamModel {
        alpha: g.resolution,
        no_return: 20.0,
        max_range_is_free: true,
        free_range: 4.0,
        usable_range: 15.0,
    };
    let (mx, my) = g.max_corner();
    let mut rng = SplitMix64::new(seed);
    let mut out = Vec::with_capacity(n);
    while out.len() < n {
        // Start points a little outside the grid too, ranges past the no-return value too.
        let x = rng.range(g.origin_x - 1.0, mx + 1.0);
        let y = rng.range(g.origin_y - 1.0, my + 1.0);
        if let Some(b) = prepare_beam(
            &frame,
            &model,
            x,
            y,
            rng.range(-4.0, 4.0),
            rng.range(0.0, 25.0),
        ) {
            out.push(b);
        }
    }
    out
}

fn counts(
    backend: Backend,
    g: GridGeometry,
    beams: &[Beam],
    tile: Option<u64>,
) -> (Vec<u32>, Vec<u32>, usize) {
    let mut acc = Accumulator::new(backend, g, tile).expect("accumulator");
    acc.add(beams).expect("add beams");
    let tiles = acc.tiles();
    let c = acc.finish().expect("finish");
    (c.hits, c.misses, tiles)
}

#[track_caller]
fn assert_same(a: &[u32], b: &[u32], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    if let Some(i) = (0..a.len()).find(|&i| a[i] != b[i]) {
        let n = (0..a.len()).filter(|&i| a[i] != b[i]).count();
        panic!(
            "{what}: {n} cells differ, first at {i}: gpu {} vs cpu {}",
            a[i], b[i]
        );
    }
}

#[test]
fn beam_evidence_matches_reference() {
    let gpu = gpu();
    // Beam counts around the workgroup size (64) and grids that are no multiple of anything.
    for (case, (n, w, h)) in [
        (1, 7, 5),
        (63, 97, 61),
        (65, 128, 1),
        (1000, 1, 300),
        (4097, 301, 177),
    ]
    .into_iter()
    .enumerate()
    {
        let g = GridGeometry::new(-2.0, 1.5, 0.05, w, h).unwrap();
        let beams = random_beams(n, &g, 100 + case as u64);
        let (hc, mc, _) = counts(Backend::Cpu, g, &beams, None);
        let (hg, mg, _) = counts(Backend::Gpu(gpu), g, &beams, None);
        assert!(
            hc.iter().chain(&mc).any(|&v| v > 0) || n < 10,
            "case {case}: the beams touched nothing"
        );
        assert_same(&hg, &hc, &format!("case {case} hits"));
        assert_same(&mg, &mc, &format!("case {case} misses"));
    }
}

#[test]
fn beam_evidence_tiles_match_reference() {
    let gpu = gpu();
    let g = GridGeometry::new(0.0, 0.0, 0.03, 233, 149).unwrap();
    let beams = random_beams(20_000, &g, 9);
    let (hc, mc, _) = counts(Backend::Cpu, g, &beams, None);
    // Tiles of 7 rows (233·7 cells), and of one row, must give the same counts as one big binding.
    for tile in [233 * 7, 233, 233 * 149] {
        let (hg, mg, tiles) = counts(Backend::Gpu(gpu), g, &beams, Some(tile));
        assert!(
            tiles >= (233 * 149u64).div_ceil(tile) as usize,
            "tile {tile}: {tiles} tiles"
        );
        assert_same(&hg, &hc, &format!("tile {tile} hits"));
        assert_same(&mg, &mc, &format!("tile {tile} misses"));
    }
}
