//! Writers (and, for checking and re-use, readers) of everything fieldmap puts on disk.
//!
//! - [`exr`]: all layers at full f32 precision with the geometry in the header — the exchange format.
//! - [`png`]: north-up previews of the occupancy map or of any single layer.
//! - [`ros`]: `map_server` PGM + YAML maps for ROS navigation stacks.
//! - [`report`]: JSON summaries.
//!
//! Every file is written through [`atomic::write_atomic`] (temporary sibling, fsync, rename), so a
//! failed or killed run never leaves a half-written output behind; and a run's files appear
//! together ([`set::OutputSet`]: staged in a sibling folder, swapped in by one atomic rename). Images are north up: row 0 of
//! an image is the grid's northern row (grids keep row 0 south, see [`crate::grid`]).

pub mod atomic;
pub mod exr;
pub mod exr_blocks;
pub mod plot;
pub mod png;
pub mod report;
pub mod ros;
pub mod set;

pub use self::atomic::{write_atomic, write_atomic_bytes};
pub use self::exr::{read_exr, write_exr};
pub use self::png::{ColorScale, write_layer_png, write_probability_png};
pub use self::report::write_json;
pub use self::ros::{
    ROS_FREE_THRESH, ROS_OCCUPIED_THRESH, RosCell, RosMap, read_ros_map, ros_classify,
    write_ros_map,
};
