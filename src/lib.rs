//! Support code of the `trellis` command-line tool: `.npy` reading and writing and atomic
//! file output. The commands themselves live in `main.rs`.

pub mod npy;
pub mod output;
