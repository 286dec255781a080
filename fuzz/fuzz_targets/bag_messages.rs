//! ROS 1 and CDR decoding of every message type the bag reader uses.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    fieldmap::log::fuzzing::bag_messages(data);
});
