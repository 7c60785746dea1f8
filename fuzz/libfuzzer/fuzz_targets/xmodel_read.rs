#![no_main]
//! `cargo fuzz run xmodel_read`: see `trellis_fuzz::xmodel_read`.
libfuzzer_sys::fuzz_target!(|data: &[u8]| trellis_fuzz::xmodel_read(data));
