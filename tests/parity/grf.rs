//! `grf_update`: the GPU kernel (f64) against its reference (f64) on seeded random local maps, with
//! sizes that are not multiples of the 256-invocation workgroup, several tiles per dispatch and
//! forced batching; and the tiled `grf` method on a real map against the whole-map reference.

use fieldmap::evidence::Backend;
use fieldmap::gpu::grf::grf_update_gpu;
use kernels_ref::grf_update;
use kernels_ref::rng::SplitMix64;
use kernels_ref::types::{GrfParams, GrfTile, grf_kernel};

// Tolerances: the GPU kernel runs in f64 (see shaders/grf_update.wgsl for why), on the prior the host
// computes with the reference's own function, so it agrees with the reference to f64 rounding:
// 1e-9 relative on raw tiles; 1e-6 of the layer's scale on the f32 output layers.

/// Random tiles `(n_train, n_test)` laid out one after another, points in a 20-cell box.
fn random_tiles(sizes: &[(u32, u32)], seed: u64) -> (Vec<GrfTile>, Vec<[f32; 2]>, Vec<[f32; 2]>) {
    let mut rng = SplitMix64::new(seed);
    let (mut tiles, mut pts, mut obs) = (Vec::new(), Vec::new(), Vec::new());
    for &(m, t) in sizes {
        tiles.push(GrfTile {
            point0: pts.len() as u32,
            n_train: m,
            n_points: m + t,
            scratch0: 0,
        });
        for i in 0..m + t {
            pts.push([rng.range(0.0, 20.0) as f32, rng.range(0.0, 20.0) as f32]);
            obs.push(if i < m {
                [rng.range(-30.0, 30.0) as f32, rng.range(0.5, 2.0) as f32]
            } else {
                [0.0, 0.0]
            });
        }
    }
    (tiles, pts, obs)
}

#[test]
fn grf_update_matches_reference() {
    let gpu = crate::common::gpu();
    // Sizes around the workgroup (255, 257) and far from it; empty tiles and tiles without data.
    let sizes = [
        (0, 7),
        (1, 1),
        (37, 255),
        (257, 3),
        (130, 517),
        (200, 600),
        (2, 0),
    ];
    for kernel in [
        grf_kernel::SE,
        grf_kernel::OU,
        grf_kernel::TENSOR_TRIANGLE,
        grf_kernel::WENDLAND,
    ] {
        let (tiles, pts, obs) = random_tiles(&sizes, 40 + kernel as u64);
        let p = GrfParams {
            n_tiles: tiles.len() as u32,
            kernel,
            ell: 3.0,
            sf2: 200.0,
            mu0: 0.0,
            ..GrfParams::default()
        };
        let n = pts.len();
        let (mut mr, mut vr) = (vec![0.0; n], vec![0.0; n]);
        grf_update(&p, &tiles, &pts, &obs, &mut mr, &mut vr);
        let (mut mg, mut vg) = (vec![0.0; n], vec![0.0; n]);
        grf_update_gpu(gpu, &p, &tiles, &pts, &obs, &mut mg, &mut vg).unwrap();
        let mut worst = (0.0f32, 0.0f32);
        for t in &tiles {
            for j in (t.point0 + t.n_train) as usize..(t.point0 + t.n_points) as usize {
                // Both in f64 (the same prior from the host, the same operations): relative to the
                // signal scale (sf2 = 200, |y| ≤ 30).
                let em = (mr[j] - mg[j]).abs() / 30.0;
                let ev = (vr[j] - vg[j]).abs() / 200.0;
                worst = (worst.0.max(em), worst.1.max(ev));
            }
        }
        assert!(
            worst.0 < 1e-9 && worst.1 < 1e-9,
            "kernel {kernel}: worst relative mean error {:.2e}, variance error {:.2e}",
            worst.0,
            worst.1
        );
    }
}

/// Local maps whose recursion runs more than 65 535 loop iterations per invocation: llvmpipe
/// (lavapipe) stops such loops silently, so these came back half-conditioned until the host split
/// the recursion into chunks of steps (shaders/grf_update.wgsl).
#[test]
fn grf_update_matches_reference_past_the_loop_budget() {
    let gpu = crate::common::gpu();
    for sizes in [[(300, 100)], [(500, 100)], [(100, 4000)]] {
        let (tiles, pts, obs) = random_tiles(&sizes, 1);
        let p = GrfParams {
            n_tiles: 1,
            kernel: grf_kernel::SE,
            ell: 3.0,
            sf2: 200.0,
            ..GrfParams::default()
        };
        let n = pts.len();
        let (mut mr, mut vr) = (vec![0.0; n], vec![0.0; n]);
        grf_update(&p, &tiles, &pts, &obs, &mut mr, &mut vr);
        let (mut mg, mut vg) = (vec![0.0; n], vec![0.0; n]);
        grf_update_gpu(gpu, &p, &tiles, &pts, &obs, &mut mg, &mut vg).unwrap();
        let m = sizes[0].0 as usize;
        let worst = (m..n).fold(0.0f32, |w, j| {
            w.max((mr[j] - mg[j]).abs() / 30.0)
                .max((vr[j] - vg[j]).abs() / 200.0)
        });
        assert!(
            worst < 1e-6,
            "{sizes:?}: worst relative difference {worst:.2e}"
        );
    }
}

#[test]
fn grf_method_gpu_matches_cpu_on_a_real_map() {
    use fieldmap::mapping::{StaticConfig, run_static};
    use fieldmap::methods::static_map::grf::{GrfConfig, grf};
    let gpu = Backend::Gpu(crate::common::gpu());
    let mut cfg = StaticConfig::new(crate::common::data(
        "intel-lab-gfs-corrected/intel-corrected.log.gz",
    ));
    // A 12 m × 12 m window of the lab at 0.2 m (60 × 60 cells, 64 local maps of 8 × 8): every
    // tile shape (interior, edge, corner), kept small because lavapipe runs f64 slowly.
    cfg.source.resolution = 0.2;
    cfg.source.bounds = Some([-6.0, -6.0, 6.0, 6.0]);
    let run = run_static(&cfg, Backend::Cpu, &indicatif::ProgressBar::hidden()).unwrap();
    // The summed evidence: one GP regression, the recursion on both backends.
    let gcfg = GrfConfig {
        refine: 2,
        tile: Some(8),
        solver: fieldmap::methods::static_map::grf_solve::GrfSolver::Recursive,
        ..GrfConfig::summed()
    };
    let pb = indicatif::ProgressBar::hidden();
    let (cpu, _) = grf(&run.counts, &cfg.ogm, &gcfg, Backend::Cpu, &pb).unwrap();
    let (gpu_l, rep) = grf(&run.counts, &cfg.ogm, &gcfg, gpu, &pb).unwrap();
    assert!(rep.tiles >= 49 && rep.observations > 1000, "{rep:?}");
    let scale = cpu
        .get("logodds")
        .unwrap()
        .iter()
        .fold(1.0f32, |m, v| m.max(v.abs()));
    for (name, s) in [("logodds", scale), ("variance", rep.sf2 as f32)] {
        let (a, b) = (cpu.get(name).unwrap(), gpu_l.get(name).unwrap());
        let err = a
            .iter()
            .zip(b)
            .fold(0.0f32, |m, (x, y)| m.max((x - y).abs()))
            / s;
        assert!(err < 1e-6, "{name}: GPU vs CPU max error {err:.2e} of {s}");
    }
}
