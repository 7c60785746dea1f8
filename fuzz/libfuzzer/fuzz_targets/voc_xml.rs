#![no_main]
//! `cargo fuzz run voc_xml`: see `trellis_fuzz::voc_xml`.
libfuzzer_sys::fuzz_target!(|data: &[u8]| trellis_fuzz::voc_xml(data));
