#![no_main]
//! `cargo fuzz run quantized_json`: see `trellis_fuzz::quantized_json`.
libfuzzer_sys::fuzz_target!(|data: &[u8]| trellis_fuzz::quantized_json(data));
