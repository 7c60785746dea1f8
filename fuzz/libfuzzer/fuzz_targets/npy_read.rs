#![no_main]
//! `cargo fuzz run npy_read`: see `trellis_fuzz::npy_read`.
libfuzzer_sys::fuzz_target!(|data: &[u8]| trellis_fuzz::npy_read(data));
