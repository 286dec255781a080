//! CARMEN text logs, strict and lenient.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    fieldmap::log::fuzzing::carmen_text(data, false);
    fieldmap::log::fuzzing::carmen_text(data, true);
});
