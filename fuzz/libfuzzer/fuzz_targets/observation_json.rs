#![no_main]
//! `cargo fuzz run observation_json`: see `trellis_fuzz::observation_json`.
libfuzzer_sys::fuzz_target!(|data: &[u8]| trellis_fuzz::observation_json(data));
