//! Support code of the `trellis` command-line tool: progress bars on the terminal and
//! profile rendering, the `--max-memory` spellings. `.npy` files, atomic output and plots are the pipeline library's
//! (re-exported here under their old paths). The commands live in `main.rs` and its
//! modules.

pub use trellis_pipeline::{npy, output, plot};

pub mod memory;
pub mod profile;
pub mod progress;

pub use memory::{MemoryLimit, parse_memory};
