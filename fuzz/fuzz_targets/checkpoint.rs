//! Fuzz target `checkpoint`: see [`coordinator::fuzzing::checkpoint`].
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| coordinator::fuzzing::checkpoint(data));
