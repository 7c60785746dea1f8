#![no_main]
//! `cargo fuzz run deploy_toml`: see `trellis_fuzz::deploy_toml`.
libfuzzer_sys::fuzz_target!(|data: &[u8]| trellis_fuzz::deploy_toml(data));
