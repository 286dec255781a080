//! Output formats from the outside: files written by `fieldmap::output` read back with our readers
//! and with the format's own decoders (exr, png crates), orientation, geometry, ROS classes, and
//! the failure paths (atomic writes, corrupt inputs).

use std::fs::File;
use std::io::BufReader;
use std::path::Path;

use fieldmap::Error;
use fieldmap::grid::{GridGeometry, LayerSet};
use fieldmap::output::png::{UNKNOWN_RGB, upscale_factor};
use fieldmap::output::ros::map_server_cell;
use fieldmap::output::{
    ColorScale, ROS_FREE_THRESH, ROS_OCCUPIED_THRESH, RosCell, read_exr, read_ros_map,
    ros_classify, write_atomic, write_exr, write_layer_png, write_probability_png, write_ros_map,
};

/// SplitMix64: a deterministic, dependency-free source of test data.
struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    fn unit(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }
    fn below(&mut self, n: u64) -> u64 {
        self.next_u64() % n
    }
}

fn dir_entries(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

/// Decode a PNG: (width, height, RGB bytes top row first).
fn decode_png(path: &Path) -> (u32, u32, Vec<u8>) {
    let decoder = png::Decoder::new(BufReader::new(File::open(path).unwrap()));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!(info.color_type, png::ColorType::Rgb, "previews are RGB");
    assert_eq!(info.bit_depth, png::BitDepth::Eight, "previews are 8-bit");
    buf.truncate(info.buffer_size());
    (info.width, info.height, buf)
}

fn pixel(rgb: &[u8], width: u32, x: u32, y: u32) -> [u8; 3] {
    let i = 3 * (y as usize * width as usize + x as usize);
    [rgb[i], rgb[i + 1], rgb[i + 2]]
}

// ---------------------------------------------------------------- EXR

#[test]
fn exr_round_trip_of_random_non_square_grid_is_bit_exact() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("map.exr");
    let g = GridGeometry::new(-12.35, 4.2, 0.05, 37, 23).unwrap();
    let mut rng = Rng(7);
    let mut set = LayerSet::new(g);
    // Output order deliberately not alphabetical: EXR sorts channels, the reader must restore it.
    for name in ["probability", "logodds", "hits", "misses", "observed"] {
        let data = (0..g.len())
            .map(|_| f32::from_bits(rng.next_u64() as u32))
            .collect();
        set.push(name, data);
    }
    write_exr(&path, &set).unwrap();
    assert_eq!(dir_entries(dir.path()), ["map.exr"], "no temp file left");

    let back = read_exr(&path).unwrap();
    assert_eq!(back.geometry, g, "geometry is stored in the header");
    let names: Vec<&str> = back.layers.iter().map(|l| l.name.as_str()).collect();
    assert_eq!(
        names,
        ["probability", "logodds", "hits", "misses", "observed"],
        "names and order"
    );
    for (a, b) in set.layers.iter().zip(&back.layers) {
        let differing = a
            .data
            .iter()
            .zip(&b.data)
            .filter(|(x, y)| x.to_bits() != y.to_bits())
            .count();
        assert_eq!(differing, 0, "layer {}: {differing} values changed", a.name);
    }
}

#[test]
fn exr_rows_are_north_up_and_geometry_defaults_without_attributes() {
    use exr::prelude::*;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("plain.exr");
    // A 3 x 2 image written by a foreign tool, top row (north) first: 1 2 3 / 4 5 6.
    let channel = AnyChannel::new("hits", FlatSamples::F32(vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]));
    let layer = exr::prelude::Layer::new(
        (3, 2),
        LayerAttributes::default(),
        Encoding::UNCOMPRESSED,
        AnyChannels::sort(SmallVec::from_vec(vec![channel])),
    );
    Image::from_layer(layer).write().to_file(&path).unwrap();

    let set = read_exr(&path).unwrap();
    assert_eq!(
        set.geometry,
        GridGeometry::new(0.0, 0.0, 1.0, 3, 2).unwrap(),
        "origin 0, resolution 1"
    );
    assert_eq!(
        set.get("hits").unwrap(),
        [4.0, 5.0, 6.0, 1.0, 2.0, 3.0],
        "row 0 of the grid is the south row"
    );

    // And our writer puts grid row 0 at the bottom of the image.
    let mut ours = LayerSet::new(GridGeometry::new(0.0, 0.0, 1.0, 2, 2).unwrap());
    ours.push("hits", vec![1.0, 0.0, 0.0, 0.0]); // south-west cell
    let ours_path = dir.path().join("ours.exr");
    write_exr(&ours_path, &ours).unwrap();
    let image = exr::prelude::read_first_flat_layer_from_file(&ours_path).unwrap();
    let samples: Vec<f32> = image.layer_data.channel_data.list[0]
        .sample_data
        .values_as_f32()
        .collect();
    assert_eq!(
        samples,
        [0.0, 0.0, 1.0, 0.0],
        "south-west cell is the image's bottom-left pixel"
    );
}

#[test]
fn exr_read_errors_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("missing.exr");
    let e = read_exr(&missing).unwrap_err();
    assert!(
        matches!(e, Error::Io { .. }) && e.to_string().contains("missing.exr"),
        "{e}"
    );
    let garbage = dir.path().join("garbage.exr");
    std::fs::write(&garbage, b"this is not an EXR file at all").unwrap();
    let e = read_exr(&garbage).unwrap_err();
    assert!(e.to_string().contains("garbage.exr"), "{e}");
}

// ---------------------------------------------------------------- PNG

#[test]
fn probability_png_is_north_up_with_unknown_distinct_from_half() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("p.png");
    let g = GridGeometry::new(10.0, -5.0, 0.1, 5, 3).unwrap();
    let mut p = vec![0.0f32; g.len()];
    let mut observed = vec![1.0f32; g.len()];
    p[g.index(0, 0)] = 1.0; // occupied, south-west corner
    p[g.index(2, 1)] = 0.5; // observed but undecided
    observed[g.index(4, 2)] = 0.0; // north-east corner never seen
    write_probability_png(&path, &g, &p, &observed).unwrap();

    let (w, h, rgb) = decode_png(&path);
    // A small grid is drawn 8 × 8 pixels per cell, the legend strip below it.
    let s = upscale_factor(&g);
    assert_eq!(s, 8);
    assert!(w >= 5 * s && h > 3 * s, "{w} x {h}");
    // The centre pixel of cell (column x, image row y from the top).
    let cell = |x: u32, y: u32| pixel(&rgb, w, x * s + s / 2, y * s + s / 2);
    assert_eq!(
        [pixel(&rgb, w, 0, 2 * s), pixel(&rgb, w, s - 1, 3 * s - 1)],
        [[0; 3]; 2],
        "the cell's whole block"
    );
    assert_eq!(
        cell(0, 2),
        [0, 0, 0],
        "occupied south-west cell is the bottom-left pixel"
    );
    assert_eq!(
        cell(4, 0),
        UNKNOWN_RGB,
        "unobserved north-east cell is the top-right pixel"
    );
    let half = cell(2, 1);
    assert_eq!(half, [128, 128, 128], "p = 0.5 is mid grey");
    assert_ne!(half, UNKNOWN_RGB, "unknown is distinguishable from p = 0.5");
    assert_eq!(cell(0, 0), [255, 255, 255], "free is white");
    // The legend: its ramp runs white (free) to black (occupied), and the unknown swatch is there.
    let legend: Vec<[u8; 3]> = (3 * s..h)
        .flat_map(|y| (0..w).map(move |x| (x, y)))
        .map(|(x, y)| pixel(&rgb, w, x, y))
        .collect();
    assert!(
        legend.contains(&[0; 3]) && legend.contains(&UNKNOWN_RGB),
        "legend drawn"
    );
    assert_eq!(dir_entries(dir.path()), ["p.png"], "no temp file left");
}

#[test]
fn layer_png_colours_range_ends_and_nan() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("hits.png");
    let g = GridGeometry::new(0.0, 0.0, 1.0, 3, 1).unwrap();
    write_layer_png(
        &path,
        &g,
        &[0.0, f32::NAN, 10.0],
        ColorScale::Viridis {
            min: 0.0,
            max: 10.0,
            log: false,
        },
    )
    .unwrap();
    let (w, _, rgb) = decode_png(&path);
    let s = upscale_factor(&g);
    assert_eq!(
        pixel(&rgb, w, 0, 0),
        [68, 1, 84],
        "min is viridis' dark purple"
    );
    assert_eq!(pixel(&rgb, w, s, 0), UNKNOWN_RGB, "NaN is unknown");
    assert_eq!(
        pixel(&rgb, w, 2 * s, 0),
        [253, 231, 37],
        "max is viridis' yellow"
    );

    write_layer_png(
        &path,
        &g,
        &[0.0, 5.0, 10.0],
        ColorScale::Gray {
            min: 0.0,
            max: 10.0,
        },
    )
    .unwrap();
    let (w, _, rgb) = decode_png(&path);
    assert_eq!(
        [pixel(&rgb, w, 0, 0), pixel(&rgb, w, 2 * s, 0)],
        [[0; 3], [255; 3]],
        "grey ramp black → white"
    );

    let bad = write_layer_png(
        &path,
        &g,
        &[1.0; 3],
        ColorScale::Viridis {
            min: 0.0,
            max: 1.0,
            log: true,
        },
    );
    assert!(
        matches!(bad, Err(Error::Param(_))),
        "log scale from 0 is rejected: {bad:?}"
    );
    let short = write_layer_png(
        &path,
        &g,
        &[1.0; 2],
        ColorScale::Gray { min: 0.0, max: 1.0 },
    );
    assert!(
        matches!(short, Err(Error::Param(_))),
        "wrong length is rejected"
    );
}

#[test]
fn oversized_png_is_max_pooled_and_keeps_a_lone_obstacle() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("wide.png");
    // 16385 columns: one over the limit, so factor 2.
    let g = GridGeometry::new(0.0, 0.0, 0.05, 16385, 3).unwrap();
    let mut p = vec![0.0f32; g.len()];
    let observed = vec![1.0f32; g.len()];
    p[g.index(16384, 0)] = 1.0; // alone in its partial block at the east edge, south row
    write_probability_png(&path, &g, &p, &observed).unwrap();
    let (w, h, rgb) = decode_png(&path);
    assert_eq!(w, 8193, "ceil(16385 / 2)");
    assert!(h > 2, "ceil(3 / 2) map rows, then the legend");
    assert_eq!(
        pixel(&rgb, w, 8192, 1),
        [0, 0, 0],
        "max pooling keeps the obstacle, bottom-right of the map"
    );
    let black = rgb[..3 * 2 * w as usize]
        .chunks_exact(3)
        .filter(|px| *px == [0, 0, 0])
        .count();
    assert_eq!(black, 1, "exactly one occupied pixel in the map");
}

// ---------------------------------------------------------------- ROS

/// A random map with probabilities at and next to the thresholds, NaNs and unobserved cells.
fn random_map(g: &GridGeometry, seed: u64) -> (Vec<f32>, Vec<f32>) {
    let mut rng = Rng(seed);
    let special = [
        0.0,
        1.0,
        0.5,
        0.196,
        0.65,
        0.1959,
        0.1961,
        0.6499,
        0.6501,
        f32::NAN,
        0.19607843,
        205.0 / 255.0,
    ];
    let p = (0..g.len())
        .map(|_| {
            if rng.below(2) == 0 {
                special[rng.below(special.len() as u64) as usize]
            } else {
                rng.unit()
            }
        })
        .collect();
    let observed = (0..g.len())
        .map(|_| {
            if rng.below(5) == 0 {
                0.0
            } else {
                1.0 + rng.below(9) as f32
            }
        })
        .collect();
    (p, observed)
}

fn check_ros_round_trip(occupied_thresh: f64, free_thresh: f64, seed: u64) {
    let dir = tempfile::tempdir().unwrap();
    let g = GridGeometry::new(-20.05, 3.5, 0.025, 41, 29).unwrap();
    let (p, observed) = random_map(&g, seed);
    write_ros_map(
        dir.path(),
        "site",
        &g,
        &p,
        &observed,
        occupied_thresh,
        free_thresh,
    )
    .unwrap();
    assert_eq!(
        dir_entries(dir.path()),
        ["site.pgm", "site.yaml"],
        "image and yaml, no temp files"
    );

    let map = read_ros_map(&dir.path().join("site.yaml")).unwrap();
    assert_eq!(
        map.geometry, g,
        "origin, resolution and size reload exactly"
    );
    let mut counts = [0usize; 3];
    for (i, &got) in map.cells.iter().enumerate() {
        let want = ros_classify(p[i], observed[i] > 0.0, occupied_thresh, free_thresh);
        assert_eq!(
            got, want,
            "cell {i}: p = {}, observed = {}",
            p[i], observed[i]
        );
        if observed[i] == 0.0 {
            assert_eq!(
                got,
                RosCell::Unknown,
                "unobserved cell {i} must stay unknown"
            );
        }
        counts[got as usize] += 1;
    }
    assert!(
        counts.iter().all(|&n| n > 20),
        "all three classes exercised: {counts:?}"
    );
}

#[test]
fn ros_round_trip_keeps_every_cell_class() {
    check_ros_round_trip(ROS_OCCUPIED_THRESH, ROS_FREE_THRESH, 11);
    // The calibrated maps' export.
    check_ros_round_trip(
        fieldmap::output::ros::ROS_OCCUPIED_THRESH_CALIBRATED,
        ROS_FREE_THRESH,
        13,
    );
}

#[test]
fn ros_round_trip_with_thresholds_that_misread_205() {
    // free_thresh 0.25 reads map_saver's unknown value 205 (p = 0.196) as free.
    check_ros_round_trip(0.6, 0.25, 12);
}

#[test]
fn ros_threshold_boundaries_are_unknown() {
    for p in [0.5f32, 0.196, 0.65] {
        assert_eq!(
            ros_classify(p, true, ROS_OCCUPIED_THRESH, ROS_FREE_THRESH),
            RosCell::Unknown,
            "p = {p}"
        );
    }
    assert_eq!(
        map_server_cell(205, false, ROS_OCCUPIED_THRESH, ROS_FREE_THRESH),
        RosCell::Unknown
    );
    assert_eq!(
        map_server_cell(254, false, ROS_OCCUPIED_THRESH, ROS_FREE_THRESH),
        RosCell::Free
    );
    assert_eq!(
        map_server_cell(0, false, ROS_OCCUPIED_THRESH, ROS_FREE_THRESH),
        RosCell::Occupied
    );
}

#[test]
fn ros_files_follow_map_server_conventions() {
    let dir = tempfile::tempdir().unwrap();
    let g = GridGeometry::new(-1.5, 2.25, 0.05, 3, 2).unwrap();
    // South row: occupied, free, unobserved; north row: free, free, free.
    let p = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    let observed = [1.0, 1.0, 0.0, 1.0, 1.0, 1.0];
    write_ros_map(
        dir.path(),
        "m",
        &g,
        &p,
        &observed,
        ROS_OCCUPIED_THRESH,
        ROS_FREE_THRESH,
    )
    .unwrap();
    let yaml = std::fs::read_to_string(dir.path().join("m.yaml")).unwrap();
    for line in [
        "image: m.pgm",
        "mode: trinary",
        "resolution: 0.05",
        "origin: [-1.5, 2.25, 0.0]",
        "negate: 0",
        "occupied_thresh: 0.65",
        "free_thresh: 0.196",
    ] {
        assert!(
            yaml.lines().any(|l| l == line),
            "yaml lacks {line:?}:\n{yaml}"
        );
    }
    let pgm = std::fs::read(dir.path().join("m.pgm")).unwrap();
    assert!(pgm.starts_with(b"P5\n"), "binary PGM");
    assert_eq!(
        &pgm[pgm.len() - 6..],
        [254, 254, 254, 0, 254, 205],
        "north row first; 0 / 254 / 205"
    );
}

#[test]
fn ros_reader_handles_negate_comments_and_maxval() {
    let dir = tempfile::tempdir().unwrap();
    let mut pgm = b"P5\n# made by hand\n2 1 # size\n255\n".to_vec();
    pgm.extend_from_slice(&[0, 255]);
    std::fs::write(dir.path().join("n.pgm"), &pgm).unwrap();
    std::fs::write(
        dir.path().join("n.yaml"),
        "# hand-written\nimage: \"n.pgm\"\nresolution: 0.5\norigin: [1.0, -2.0, 0.0]\nnegate: 1\noccupied_thresh: 0.65\nfree_thresh: 0.196\nextra_key: ignored\n",
    )
    .unwrap();
    let map = read_ros_map(&dir.path().join("n.yaml")).unwrap();
    assert_eq!(
        map.geometry,
        GridGeometry::new(1.0, -2.0, 0.5, 2, 1).unwrap()
    );
    assert_eq!(
        map.cells,
        [RosCell::Free, RosCell::Occupied],
        "negate 1: black is free, white occupied"
    );
}

#[test]
fn ros_bad_arguments_are_param_errors() {
    let dir = tempfile::tempdir().unwrap();
    let g = GridGeometry::new(0.0, 0.0, 1.0, 2, 2).unwrap();
    let (p, o) = (vec![0.0; 4], vec![1.0; 4]);
    for stem in ["", "a/b", "..", "x\ny"] {
        let r = write_ros_map(dir.path(), stem, &g, &p, &o, 0.65, 0.196);
        assert!(matches!(r, Err(Error::Param(_))), "stem {stem:?}: {r:?}");
    }
    let r = write_ros_map(dir.path(), "m", &g, &p, &o, 0.5, 0.5);
    assert!(
        matches!(r, Err(Error::Param(_))),
        "no pixel value reads as unknown: {r:?}"
    );
    let r = write_ros_map(dir.path(), "m", &g, &p[..3], &o, 0.65, 0.196);
    assert!(matches!(r, Err(Error::Param(_))), "wrong length: {r:?}");
    assert!(dir_entries(dir.path()).is_empty(), "nothing written");
}

/// Write `yaml` and `pgm` into a fresh directory and load the map.
fn load(
    yaml: &str,
    pgm: &[u8],
) -> (
    tempfile::TempDir,
    fieldmap::Result<fieldmap::output::RosMap>,
) {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("m.pgm"), pgm).unwrap();
    std::fs::write(dir.path().join("m.yaml"), yaml).unwrap();
    let r = read_ros_map(&dir.path().join("m.yaml"));
    (dir, r)
}

#[test]
fn corrupt_ros_files_are_errors_naming_file_and_place() {
    let good_yaml = "image: m.pgm\nresolution: 0.05\norigin: [0.0, 0.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n";
    let good_pgm = b"P5\n2 2\n255\n\x00\x00\xfe\xfe";
    assert!(load(good_yaml, good_pgm).1.is_ok(), "the baseline loads");

    let yaml_cases = [
        (
            good_yaml.replace("resolution: 0.05", "resolution: fast"),
            "m.yaml: line 2",
        ),
        (
            good_yaml.replace("resolution: 0.05", "resolution: -1"),
            "m.yaml: line 2",
        ),
        (
            good_yaml.replace("[0.0, 0.0, 0.0]", "[0.0, 0.0]"),
            "m.yaml: line 3",
        ),
        (
            good_yaml.replace("[0.0, 0.0, 0.0]", "[0.0, 0.0, 1.57]"),
            "m.yaml: line 3",
        ),
        (
            good_yaml.replace("[0.0, 0.0, 0.0]", "0.0, 0.0, 0.0"),
            "m.yaml: line 3",
        ),
        (
            good_yaml.replace("negate: 0", "negate: maybe"),
            "m.yaml: line 4",
        ),
        (
            good_yaml.replace("free_thresh: 0.196\n", ""),
            "missing key `free_thresh`",
        ),
        (format!("{good_yaml}mode: scale\n"), "m.yaml: line 7"),
        (format!("{good_yaml}garbage line\n"), "m.yaml: line 7"),
        (format!("{good_yaml}negate: 1\n"), "duplicate key"),
        ("\u{0}\u{1}binary".to_string(), "m.yaml"),
    ];
    for (yaml, want) in &yaml_cases {
        let (_dir, r) = load(yaml, good_pgm);
        let e = r.expect_err(yaml);
        assert!(
            e.to_string().contains(want),
            "yaml {yaml:?}: error {e} should contain {want:?}"
        );
    }

    let pgm_cases: [(&[u8], &str); 6] = [
        (b"P5\n2 2\n255\n\x00\x00\xfe", "truncated"),
        (b"P6\n2 2\n255\n\x00\x00\xfe\xfe", "m.pgm: byte offset 0"),
        (b"P5\n2 x\n255\n\x00\x00\xfe\xfe", "m.pgm: byte offset 5"),
        (b"P5\n2 2\n65535\n\x00\x00\xfe\xfe", "m.pgm: byte offset 7"),
        (b"P5\n2 2", "m.pgm"),
        (b"", "m.pgm"),
    ];
    for (pgm, want) in pgm_cases {
        let (_dir, r) = load(good_yaml, pgm);
        let e = r.expect_err(&String::from_utf8_lossy(pgm));
        assert!(
            e.to_string().contains(want),
            "pgm {pgm:?}: error {e} should contain {want:?}"
        );
    }

    let (_dir, r) = load(&good_yaml.replace("m.pgm", "other.pgm"), good_pgm);
    let e = r.unwrap_err();
    assert!(
        matches!(e, Error::Io { .. }) && e.to_string().contains("other.pgm"),
        "missing image: {e}"
    );
}

// ---------------------------------------------------------------- atomic writes

#[test]
fn failed_atomic_write_leaves_no_target_and_no_temp_file() {
    let dir = tempfile::tempdir().unwrap();
    let target = dir.path().join("out.exr");
    let r = write_atomic(&target, |w| {
        use std::io::Write;
        w.write_all(&[1u8; 100_000]).unwrap();
        Err(Error::Param("encoder gave up".into()))
    });
    assert!(matches!(r, Err(Error::Param(_))), "{r:?}");
    assert!(
        dir_entries(dir.path()).is_empty(),
        "left behind: {:?}",
        dir_entries(dir.path())
    );

    // A writer error in the middle of an EXR write (bad layer) also leaves nothing.
    let g = GridGeometry::new(0.0, 0.0, 1.0, 2, 2).unwrap();
    let mut set = LayerSet::new(g);
    set.push("a", vec![0.0; 4]);
    set.push("a", vec![0.0; 4]);
    assert!(write_exr(&target, &set).is_err(), "duplicate layer names");
    assert!(
        dir_entries(dir.path()).is_empty(),
        "left behind: {:?}",
        dir_entries(dir.path())
    );
}
