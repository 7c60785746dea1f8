#![no_main]
//! `cargo fuzz run tflite_read`: see `trellis_fuzz::tflite_read`.
libfuzzer_sys::fuzz_target!(|data: &[u8]| trellis_fuzz::tflite_read(data));
