//! fmlog records, strict and lenient.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    fieldmap::log::fuzzing::fmlog(data, false);
    fieldmap::log::fuzzing::fmlog(data, true);
});
