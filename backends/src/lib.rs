//! # trellis-backends — board profiles and target backends
//!
//! [`boards`] holds the board profiles (data under `backends/boards/`). One module per
//! target will follow — `tflite` (+ Edge TPU), `tensorrt`, `dpu` and `finn` — each with
//! options, a writer, an error enum, `emit` and `dump`; they arrive with their own issues.

pub mod boards;
