//! The robot's serial frame stream, fed in two pieces split at the first byte's value.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let mut p = fieldmap::robot::parser::FrameParser::new();
    let mut out = Vec::new();
    let cut = data.first().map_or(0, |&b| b as usize).min(data.len());
    p.push(&data[..cut], &mut out);
    p.push(&data[cut..], &mut out);
});
