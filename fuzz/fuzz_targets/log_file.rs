//! Any file given as --input: format detection, gzip, fmlog, ROS 1 bag, MCAP, sqlite3 db3.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    fieldmap::log::fuzzing::log_file(data);
});
