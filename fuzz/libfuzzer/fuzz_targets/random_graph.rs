#![no_main]
//! `cargo fuzz run random_graph`: see `trellis_fuzz::random_graph`.
libfuzzer_sys::fuzz_target!(|data: &[u8]| trellis_fuzz::random_graph(data));
