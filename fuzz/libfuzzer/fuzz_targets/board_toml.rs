#![no_main]
//! `cargo fuzz run board_toml`: see `trellis_fuzz::board_toml`.
libfuzzer_sys::fuzz_target!(|data: &[u8]| trellis_fuzz::board_toml(data));
