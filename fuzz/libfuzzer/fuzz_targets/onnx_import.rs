#![no_main]
//! `cargo fuzz run onnx_import`: see `trellis_fuzz::onnx_import`.
libfuzzer_sys::fuzz_target!(|data: &[u8]| trellis_fuzz::onnx_import(data));
