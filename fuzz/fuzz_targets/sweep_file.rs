//! Fuzz target `sweep_file`: see [`coordinator::fuzzing::sweep_file`].
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| coordinator::fuzzing::sweep_file(data));
