//! Support code of the `trellis` command-line tool: `.npy` reading and writing, atomic
//! file output and profile rendering. The commands themselves live in `main.rs`.

pub mod npy;
pub mod output;
pub mod profile;
