//! Support code of the `trellis` command-line tool: `.npy` reading and writing, atomic
//! file output, profile rendering and SVG plots. The commands themselves live in `main.rs`
//! and its modules.

pub mod npy;
pub mod output;
pub mod plot;
pub mod profile;
pub mod progress;
