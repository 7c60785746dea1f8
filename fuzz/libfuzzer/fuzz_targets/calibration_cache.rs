#![no_main]
//! `cargo fuzz run calibration_cache`: see `trellis_fuzz::calibration_cache`.
libfuzzer_sys::fuzz_target!(|data: &[u8]| trellis_fuzz::calibration_cache(data));
