//! Fuzz target `convert`: see [`coordinator::fuzzing::convert`].
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| coordinator::fuzzing::convert(data));
